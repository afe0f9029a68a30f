"""Render docs/results.md, the project's current figures, from the benchmark scripts' outputs.

    python benchmarks/results_page.py                  # reads benchmarks/results/*.json, writes docs/results.md
    python benchmarks/results_page.py --results DIR --out FILE

Each benchmark script keeps one result file in benchmarks/results/ (its default `--out`); this
page is rendered from those files alone, so rerunning a script and then this command brings the
page up to date. A file that is missing is listed as "not run"; one whose shape is not what this
page expects says so in its row. Needs no JAX: only the standard library and `teleop_jax.io`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:          # run as `python benchmarks/results_page.py` from a checkout
    sys.path.insert(0, str(ROOT))

from teleop_jax.io.atomic import write_text  # noqa: E402


def num(x, digits: int = 3) -> str:
    """A figure with `digits` significant digits; NaN and infinities as words."""
    x = float(x)
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    if 1e3 <= abs(x) < 1e6:
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


def rate(x) -> str:
    """A rate (trajectory-steps per second) as 1.21e6."""
    return f"{float(x):.0f}" if float(x) < 1e4 else f"{float(x):.2e}".replace("e+0", "e").replace("e+", "e")


def pct(x) -> str:
    return f"{100 * float(x):.1f} %"


def label(path: str) -> str:
    """A run's name: the last part of its folder (the JSON records where it was run)."""
    return Path(str(path)).name or str(path)


@dataclass(frozen=True)
class Benchmark:
    name: str                          # section title
    script: str                        # benchmarks/NAME.py
    command: str                       # what reproduces the file
    file: str                          # its result file, in benchmarks/results/
    figures: Callable[[dict], list]    # (figure, value) rows from the parsed file
    note: str = ""                     # one line under the table: what the figures need


# ---- what each benchmark's file says ------------------------------------------------------------

def _simulator(d):
    rows = []
    for key, what in (("jax", "step loop"), ("jax_sharded_2_devices_time_major", "step loop, time-major, 2 devices"),
                      ("jax_chunked_time_major", "groups of 128, time-major"),
                      ("jax_chunked_E_only", "E only, groups of 128"), ("jax_block", "block path (block 50)"),
                      ("compiled_numba", "compiled loop (Numba)"), ("numpy", "NumPy reference loop")):
        if key in d:
            for batch, r in d[key].items():
                rows.append((f"{what}, batch {batch}", f"{rate(r['steps_per_s'])} trajectory-steps/s"))
    if "long_rollout" in d:
        r = d["long_rollout"]
        rows.append((f"long rollout, {r['batch']} × {num(r['seconds_simulated'])} s",
                     f"{num(r['wall_s'])} s wall, peak RSS {num(r['peak_rss_gib'])} GiB"))
    if "check_block_vs_step" in d:
        rows.append(("block path against the step loop, largest relative difference",
                     num(max(d["check_block_vs_step"]["max_relative_difference"].values()), 2)))
    return rows


def _gradient(d):
    rows = []
    for name, r in d["runs"].items():
        what = {"0": "step loop with the line adjoint", "0 (JAX's transpose)": "step loop, JAX's own transpose",
                "50": "block path (block 50)"}.get(name, name)
        rows.append((f"{what}: value_and_grad / forward",
                     f"{num(r['value_and_grad_s'])} s / {num(r['forward_s'])} s = {num(r['ratio'])}×, "
                     f"gradient compile {num(r['gradient_compile_s'], 2)} s"))
    return rows


def _design(d):
    g = d["gradient"]
    rows = [(f"gradient design, {d['size']['conditions']} conditions × {num(d['size']['duration_s'])} s",
             f"J = {num(g['best']['objective'], 4)} in {num(g['wall_time'])} s ({g['best']['iteration']} iterations)")]
    for b in d.get("baselines", []):
        rows.append((f"CMA-ES, seed {b['seed']}, same wall time",
                     f"J = {num(b['best']['objective'], 4)} ({b['trials']} trials); the gradient reached that at "
                     f"{num(b['gradient_wall_time_to_reach_best'])} s, CMA-ES at {num(b['best']['wall_time'])} s"))
    return rows


def _design_fir(d):
    return [(f"{d['parameters']} parameters ({d['fir_taps']}-tap FIR), {d['conditions']} conditions × "
             f"{num(d['duration_s'])} s", f"gradient J = {num(d['gradient']['best']['objective'])} in "
             f"{num(d['gradient']['wall_time'])} s; CMA-ES {num(d['cmaes']['best']['objective'])} "
             f"({d['cmaes']['trials']} trials, same wall time)")]


def _generate(d):
    rows = []
    if "paper" in d:
        p = d["paper"]
        rows.append(("`generate --preset paper` end to end",
                     f"{num(p['wall_s_end_to_end'])} s wall, {p['test_windows']} test windows, "
                     f"{num(p['file_mib'])} MiB file, peak RSS {num(p['peak_rss_mib'])} MiB"))
    if "large" in d:
        r = d["large"]
        rows.append((f"streamed dataset, {r['n_trajectories']} × {num(r['duration_s'])} s",
                     f"{num(r['wall_s'])} s wall, {num(r['file_gib'])} GiB, peak RSS {num(r['peak_rss_mib'])} MiB"))
    return rows


def _verify(d):
    lat = d["latency"]
    rows = [("one loop step, learned channel, batch 1, one core",
             f"p50 {num(lat['one_core']['p50_us'])} µs, p99 {num(lat['one_core']['p99_us'])} µs")]
    for batch in ("1", "1024"):
        r = d["closed_loop"].get(batch, {})
        if r:
            rows.append((f"closed loop, batch {batch}",
                         ", ".join(f"{ch} {rate(v['steps_per_s'])}" for ch, v in r.items()) + " trajectory-steps/s"))
    if "extrapolated_full_verify_main_s" in d:
        rows.append(("full verify's main condition, extrapolated",
                     f"{num(d['extrapolated_full_verify_main_s']['value'] / 60, 2)} min"))
    return rows


def _rows_by(rows, *keys):
    return {tuple(r[k] for k in keys): r for r in rows}


def _noise_rejection(d):
    curve = d["curve"]
    best = min(curve["taus"], key=lambda t: t["pc"]["position_rms_m"])
    rows = [(f"observer pass time τ with the lowest RMS ({curve['rollouts']} × {num(curve['duration_s'])} s, "
             "inside the controller)",
             f"τ = {num(best['tau_s'])} s: {num(best['pc']['position_rms_m'])} m against "
             f"{num(curve['wave_pc']['position_rms_m'])} m for modified-wave+pc")]
    by = _rows_by(d["scenarios"], "name", "channel")
    for (name, channel), r in by.items():
        if channel != "observed-wave+pc":
            continue
        wave = by.get((name, "modified-wave+pc"))
        against = f" against {num(wave['position_rms_m'])} m for modified-wave+pc" if wave else ""
        rows.append((f"{name}, {r['n']} rollouts", f"observed-wave+pc {num(r['position_rms_m'])} m{against}, "
                     f"{pct(r['share_passive'])} passive"))
    return rows


def _contact_tradeoff(d):
    target = d["target"]
    rows = [(f"{label(r['channel'])}", f"position {num(r['position_rms_m'])} m, force {num(r['force_rms_N'], 4)} N, "
             f"slave travel {num(r['x_s_rms_m'])} m, alignment {num(r['alignment'], 2)}") for r in d["rows"]]
    rows.append(("what both targets need", f"slave travel ≥ {num(target['x_s_rms_m'])} m, master travel ≥ "
                 f"{num(target['x_m_rms_m'])} m"))
    return rows


def _error_sources(d):
    return [(f"{r['name']}: {r['channel']}", f"{num(r['position_rms_m'])} m, {pct(r['share_passive'])} passive")
            for r in d["rows"]]


def _float_rounding(d):
    return [(f"{d['condition']}, {d['channel']}, {dtype}",
             f"{pct(r['share_passive'])} passive, min E {num(r['min_energy_J'], 2)} J, position "
             f"{num(r['position_rms_m'], 4)} m") for dtype, r in d["rows"].items()]


def _paired_tracking(d):
    return [(r["condition"], f"learned+pc {num(r['learned_pc_position_rms_m'])} m against the wave's "
             f"{num(r['wave_position_rms_m'])} m; paired difference {num(r['mean_square_difference_m2'], 2)} ± "
             f"{num(r['standard_error_m2'], 2)} m²") for r in d["results"]]


def _paper_recipe_cost(d):
    rows = [(r["learner"], f"{num(r['per_member_window_ms'])} ms per member-window, "
             f"{num(r['recipe_epoch_min'])} min per recipe epoch") for r in d["learners"]]
    rows.append(("the paper recipe at the paper's scale", f"{num(d['epoch_min'])} min per epoch: "
                 f"{num(d['fewest_epochs_h'], 2)} h at the fewest epochs, {num(d['max_epochs_h'], 2)} h at 50"))
    return rows


def _tracking_drift(d):
    return [(label(r["channel"]), f"pooled {num(r['pooled_position_rms_m'])} m; mean |x_m − x_s| per "
             f"{num(d['window_s'])} s window " + " → ".join(num(x, 2) for x in r["mean_abs_offset_m"]) + " m")
            for r in d["rows"]]


def _packet_loss(d):
    """Per network, each channel's position RMS, its paired ratio to the reference (the modified wave
    channel inside the controller) and the share passive; then the loss models' realised statistics
    and the packet line's cost."""
    out = []
    for r in d.get("rows", []):
        q = r.get("position_ratio_to_reference")
        ratio = f" (×{num(q['ratio'])} [{num(q['low'])}, {num(q['high'])}] of modified-wave+pc)" if q else ""
        out.append((f"{r['network']}: {label(r['channel'])}",
                    f"position RMS {num(r['position_rms_m'])} m{ratio}; passive {100 * r['share_passive']:.0f} %, "
                    f"diverged {100 * r['share_diverged']:.0f} %"))
    for s in d.get("loss_statistics", []):
        out.append((f"realised loss, {s['model']} {num(s['rate'])}, mean burst {num(s['mean_burst'])}",
                    f"rate {num(s['realised_rate'], 4)}, mean burst {num(s['realised_mean_burst'], 4)} over "
                    f"{s['packets']} packets"))
    for k, v in d.get("cost", {}).get("ratio_to_interpolated", {}).items():
        out.append((f"step time, {k}", f"×{num(v)} of the interpolated line's at batch {d['cost']['batch']}, "
                                       "every signal recorded"))
    return out


def _leaderboard(d):
    """Per condition, the deployment's paired ratios to the modified wave channel beside the best
    analytic channel's; then the full verify's wall time."""
    out = []
    for r in d.get("rows", []):
        dep, best = r.get("deployed"), r["best_analytic"]
        if dep is None:
            continue
        iv = lambda x: f"×{x['ratio']:.3f} [{x['low']:.3f}, {x['high']:.3f}]"     # noqa: E731
        fallback = f" (fallback: {r['fallback']})" if r.get("fallback") else ""
        force = r.get("best_analytic_force", best)
        out.append((f"{r['condition']} ({dep['rollouts']} rollouts)",
                    f"deployed position {iv(dep['position'])}, force {iv(dep['force'])}, passive "
                    f"{100 * dep['share_passive']:.0f} %{fallback}; best analytic position: {best['channel']} "
                    f"×{best['position']['ratio']:.3f}; force: {force['channel']} ×{force['force']['ratio']:.3f}"))
    if d.get("note"):
        out.insert(0, ("the run", d["note"]))
    if d.get("verify_s") is not None:
        out.append(("full verify, wall time", f"{num(d['verify_s'] / 60, 3)} min (target "
                                              f"{num(d['verify_target_s'] / 60)} min)"))
    return out


BENCHMARKS = (
    Benchmark("Simulator throughput", "simulator.py", "python benchmarks/simulator.py", "simulator.json", _simulator,
              "the paper's disturbed scenario, every signal recorded, float32, dt = 1 ms, 2 000 steps; best of 3"),
    Benchmark("Reverse mode", "gradient.py", "python benchmarks/gradient.py", "gradient.json", _gradient,
              "value_and_grad of a tracking loss through a 20 s rollout, 256 trajectories"),
    Benchmark("Controller design", "design.py", "python benchmarks/design.py --baseline-seeds 3", "design.json",
              _design, "gradient design against CMA-ES at equal wall time"),
    Benchmark("Design with a shaping filter", "design_fir.py", "python benchmarks/design_fir.py", "design-fir.json",
              _design_fir),
    Benchmark("Dataset generation", "generate.py", "python benchmarks/generate.py", "generate.json", _generate),
    Benchmark("Learned channel in the loop", "verify.py", "python benchmarks/verify.py --run runs/demo/run",
              "verify.json", _verify, "the demo's network-causal run"),
    Benchmark("Held-noise observer", "noise_rejection.py", "python benchmarks/noise_rejection.py",
              "noise_rejection.json", _noise_rejection, "observed-wave against the modified wave channel, "
              "verify's conditions, paper preset"),
    Benchmark("Position against force in contact", "contact_tradeoff.py",
              "python benchmarks/contact_tradeoff.py --data DATA.h5 --run RUN ...", "contact_tradeoff.json",
              _contact_tradeoff, "needs trained runs; rows are named by run folder"),
    Benchmark("Where the tracking error comes from", "error_sources.py",
              "python benchmarks/error_sources.py --data DATA.h5 --run RUN", "error_sources.json", _error_sources,
              "needs a trained run"),
    Benchmark("Float32 against float64", "float_rounding.py",
              "python benchmarks/float_rounding.py --data DATA.h5 --run RUN", "float_rounding.json", _float_rounding,
              "needs a trained run"),
    Benchmark("Paired tracking", "paired_tracking.py", "python benchmarks/paired_tracking.py --data DATA.h5 --run RUN",
              "paired_tracking.json", _paired_tracking, "needs a trained run"),
    Benchmark("Paper recipe's training cost", "paper_recipe_cost.py", "python benchmarks/paper_recipe_cost.py",
              "paper_recipe_cost.json", _paper_recipe_cost),
    Benchmark("Tracking drift over a minute", "tracking_drift.py",
              "python benchmarks/tracking_drift.py --data DATA.h5 --run RUN ...", "tracking_drift.json",
              _tracking_drift, "needs trained runs"),
    Benchmark("Packet loss", "packet_loss.py", "python benchmarks/packet_loss.py", "packet_loss.json", _packet_loss),
    Benchmark("Deployed channel: the leaderboard", "leaderboard.py", "python benchmarks/leaderboard.py --run RUN",
              "leaderboard.json", _leaderboard, "a paper-preset run with its deployment, full `verify`; ratios to "
              "the modified wave channel on the same rollouts, paired 95 % intervals"),
)


# ---- the page -----------------------------------------------------------------------------------

def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _machine(d: dict) -> str:
    m = d.get("machine") if isinstance(d, dict) else None
    if not isinstance(m, dict):
        return ""
    cpus = m.get("cpu_count", m.get("cpus"))
    parts = [f"{cpus} CPUs" if cpus else "", f"JAX {m['jax']}" if m.get("jax") else "",
             "no GPU" if str(m.get("gpu", "")).startswith("none") else ""]
    return ", ".join(p for p in parts if p)


def render(results_dir, benchmarks=BENCHMARKS) -> str:
    """The Markdown page for the result files in `results_dir`."""
    results_dir = Path(results_dir)
    lines = ["# Results", "",
             "The project's current figures, one section per benchmark script. This page is generated: "
             "do not edit it, rerun the benchmark and then `python benchmarks/results_page.py`. Each "
             "script keeps one result file in `benchmarks/results/`; a script whose file is absent is "
             "listed as *not run*. Figures were measured on a shared 2-core CPU machine without a GPU "
             "unless a row says otherwise; runs minutes apart differ by up to ±30 %, so compare figures "
             "of one file with each other rather than across files. How each figure is measured: the "
             "script's docstring and the doc it links.", "",
             "| benchmark | script | reproduce | result file | status |", "|---|---|---|---|---|"]
    parsed = {}
    for b in benchmarks:
        path = results_dir / b.file
        if not path.is_file():
            status = "not run"
        else:
            try:
                parsed[b.file] = json.loads(path.read_text())
                status = "ok"
            except (OSError, ValueError) as err:
                status = f"unreadable ({type(err).__name__})"
        lines.append(f"| [{b.name}](#{_anchor(b.name)}) | `benchmarks/{b.script}` | `{_cell(b.command)}` | "
                     f"`benchmarks/results/{b.file}` | {status} |")
    for b in benchmarks:
        lines += ["", f"## {b.name}", "", f"`{b.command}` → `benchmarks/results/{b.file}`"
                  + (f": {b.note}." if b.note else "")]
        if b.file not in parsed:
            lines += ["", "| figure | value | from |", "|---|---|---|",
                      f"| {_cell(b.name)} | not run | `{b.script}` |"]
            continue
        data = parsed[b.file]
        try:
            rows = b.figures(data)
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as err:
            rows = [("(the file's shape)", f"not what this page reads: {type(err).__name__} {err}")]
        machine = _machine(data)
        if machine:
            lines += ["", f"Measured on: {machine}."]
        lines += ["", "| figure | value | from |", "|---|---|---|"]
        lines += [f"| {_cell(f)} | {_cell(v)} | `{b.script}` |" for f, v in rows]
    return "\n".join(lines) + "\n"


def _anchor(title: str) -> str:
    """GitHub's anchor of a heading."""
    keep = "".join(c for c in title.lower() if c.isalnum() or c in " -_")
    return keep.replace(" ", "-")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=str(ROOT / "benchmarks" / "results"), help="the result files' folder")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results.md"), help="the page to write")
    args = ap.parse_args(argv)
    write_text(args.out, render(args.results))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
