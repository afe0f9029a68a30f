"""`teleop-jax demo`: the main job, the whole pipeline on the embedded small default.

Stages, each into its own subfolder of one run folder, with one `report.md` linking them:

1. responses: the paper preset simulated ideal (constant 0.1 s delay, no noise) and disturbed (the
   paper's delay jitter and band-limited noise) for a few operator inputs;
2. data: `generate --preset small`;
3. tune: a short Optuna study (SQLite file in the run folder) for the CNN-LSTM;
4. train: the stacked learned channel with the tuned parameters (`train --preset small`);
5. verify: `verify --quick` of that run (Lipschitz and passivity evidence, closed loop);
6. sweep: a `sweeps/small.toml` delay / noise sweep of the built-in channels;
7. paper: the paper's tables and figures from this run (`teleop-jax paper`).

A stage whose output is already complete is kept (rerun after a kill to resume); `--fresh` redoes all.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

STAGES = ("responses", "data", "tune", "train", "verify", "sweep", "paper")
REPORTS = {  # stage: (its report in the run folder, what it holds)
    "responses": ("responses/report.md", "ideal vs disturbed closed-loop responses, paper preset"),
    "data": ("data/", "the dataset (HDF5) with its split figure and overlay"),
    "tune": ("tune/best.json", "best CNN-LSTM parameters of the short Optuna study"),
    "train": ("run/metrics.md", "test metrics of the stack, its base learners and the baselines"),
    "verify": ("run/verify.md", "Lipschitz and passivity evidence, closed loop with the learned channel"),
    "sweep": ("sweep/sweep.md", "delay / noise sweep of the built-in channels"),
    "paper": ("paper/README.md", "the paper's tables and figures from this run, beside the paper's"),
}

DEMO_INPUTS = [
    ("step", "step:amplitude=100,t0=1"),
    ("sine", "sine:amplitude=100,frequency=0.2"),
    ("chirp", "chirp:amplitude=100,f0=0.05,f1=1"),
    ("spline", "random-spline:amplitude=100"),
]


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="the main job on the embedded small default: a run folder with report and plots",
                       description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/demo", help="run folder (default runs/demo)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated time per demo input [s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stages", default=",".join(STAGES), metavar="A,B",
                   help=f"stages to run, in pipeline order (default all: {','.join(STAGES)})")
    p.add_argument("--tune-trials", type=int, default=3, help="Optuna trials of the short tuning study")
    p.add_argument("--learn-preset", default="small", choices=["small", "tiny"],
                   help="learner sizes for tune and train (tiny: seconds, for tests)")
    p.add_argument("--data-set", action="append", default=[], metavar="NAME=VALUE",
                   help="dataset config override passed to generate (repeatable)")
    p.add_argument("--sweep-config", default=None, metavar="FILE.toml",
                   help="sweep config (default: the shipped sweeps/small.toml, or its values if not found)")
    p.add_argument("--fresh", action="store_true", help="redo every stage, even finished ones")
    p.set_defaults(func=run)


def _scenarios(duration: float, seed: int):
    import argparse

    from .simulate import build_scenario

    base = dict(preset="paper", set=[], channel="modified-wave", dt=1e-3, delay="0.1", max_delay=None,
                passivity_control=False,
                seed=seed, x64=False, duration=duration, batch=None, record=None, decimate=1)
    for label, spec in DEMO_INPUTS:
        ideal = build_scenario(argparse.Namespace(**base, force=spec, delay_jitter=None, noise=None))
        disturbed = build_scenario(argparse.Namespace(**base, force=spec, delay_jitter="0.001,2", noise="1,0.1,in_loop"))
        yield label, spec, ideal, disturbed


def _responses(args, out: Path) -> dict:
    from ..io.atomic import save_npz, write_text
    from ..plotting.rollout import plot_rollout
    from .simulate import divergence_message, run_scenario

    out.mkdir(parents=True, exist_ok=True)
    rows, summary = [], {}
    start = time.perf_counter()
    for label, spec, ideal, disturbed in _scenarios(args.duration, args.seed):
        tick = time.perf_counter()
        ideal_rec, ideal_status = run_scenario(ideal, args.seed)
        dist_rec, dist_status = run_scenario(disturbed, args.seed)
        elapsed = time.perf_counter() - tick
        for status in (ideal_status, dist_status):
            message = divergence_message(status, ideal.config.dt)
            if message:
                raise ValueError(f"demo input {label}: {message}")
        save_npz(out / f"{label}.npz", {**{f"ideal_{k}": v for k, v in ideal_rec.items()},
                                         **{f"disturbed_{k}": v for k, v in dist_rec.items()}})
        plot_rollout(dist_rec, 0, title=f"{label}: disturbed (solid) vs ideal (dashed)", compare=ideal_rec,
                     path=out / f"{label}.png")
        pos_err = lambda r: float(np.sqrt(np.mean((r["x_m"][0] - r["x_s"][0]) ** 2)))
        n_err = float(np.sqrt(np.mean((dist_rec["N1"][0] - ideal_rec["N1"][0]) ** 2)))
        m_err = float(np.sqrt(np.mean((dist_rec["M2"][0] - ideal_rec["M2"][0]) ** 2)))
        entry = dict(force=spec, ideal_tracking_rms_m=pos_err(ideal_rec), disturbed_tracking_rms_m=pos_err(dist_rec),
                     ideal_min_energy_J=float(ideal_rec["E"][0].min()), disturbed_min_energy_J=float(dist_rec["E"][0].min()),
                     n1_rms_disturbed_vs_ideal=n_err, m2_rms_disturbed_vs_ideal=m_err, seconds=elapsed)
        summary[label] = entry
        rows.append(f"| {label} | `{spec}` | {entry['ideal_tracking_rms_m']:.4g} | {entry['disturbed_tracking_rms_m']:.4g} "
                    f"| {entry['ideal_min_energy_J']:.3g} | {entry['disturbed_min_energy_J']:.3g} | {n_err:.3g} | {m_err:.3g} "
                    f"| ![{label}]({label}.png) |")
        print(f"[demo] responses: {label:<7} ideal + disturbed simulated in {elapsed:.2f} s", flush=True)
    total = time.perf_counter() - start
    write_text(out / "summary.json", json.dumps(summary, indent=2))
    report = [
        "# Responses: ideal against disturbed", "",
        f"Paper preset (modified wave channel, b = 62.1208), {args.duration:g} s per input at dt = 1 ms.",
        "Ideal: constant one-way delay 0.1 s, no noise. Disturbed: delay 0.1 s + N(0, 0.001 s²) held 2 s,",
        "band-limited white noise of power 1 and sample time 0.1 s on M1 and N2, in the loop.", "",
        "Tracking is the RMS of x_m − x_s; min E is the minimum over t of the channel energy",
        "∫(M1·N1 − M2·N2)dt (≥ 0 means the channel stayed passive over the whole rollout);",
        "the last two columns are the RMS deviation of the disturbed N1, M2 from the ideal ones.", "",
        "| input | force | tracking ideal [m] | tracking disturbed [m] | min E ideal [J] | min E disturbed [J] "
        "| N1 dev [N] | M2 dev [N] | plot |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows, "",
        f"Total wall time {total:.1f} s (including compilation). Arrays: `<input>.npz`; numbers: `summary.json`.", "",
    ]
    write_text(out / "report.md", "\n".join(report))
    return summary


# --------------------------------------------------------------------------- the pipeline

def _cli(stage: str, argv: list[str]) -> None:
    from ..cli import main
    from ..errors import UserError

    print(f"[demo] {stage}: teleop-jax {' '.join(argv)}", flush=True)
    if main(argv) != 0:
        raise UserError(f"stage {stage} failed (command above); fix it and rerun the demo to resume")


def _sweep_config(args, out: Path) -> Path:
    """The shipped sweeps/small.toml when it is here (a source checkout), else the same values."""
    if args.sweep_config:
        return Path(args.sweep_config)
    shipped = Path(__file__).resolve().parents[2] / "sweeps" / "small.toml"
    if shipped.is_file():
        return shipped
    from ..io.atomic import write_text

    path = out / "sweep-small.toml"
    write_text(path, SMALL_SWEEP)
    return path


# sweeps/small.toml's values: SweepConfig's defaults with 10 s rollouts (for an install without the
# source tree's sweeps/ folder).
SMALL_SWEEP = "[sweep]\nduration = 10.0\n"


def run(args) -> int:
    import shutil

    from ..errors import UserError
    from ..io.atomic import write_text

    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        raise UserError(f"unknown stage(s) {unknown}; choose from {','.join(STAGES)}")
    if "verify" in stages and "train" not in stages and not (Path(args.out) / "run" / "metrics.json").exists():
        raise UserError("stage verify needs a trained run: add stage train")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data, best, run_dir = out / "data" / "small.h5", out / "tune" / "best.json", out / "run"
    finished = {"data": data, "tune": best, "train": run_dir / "metrics.json", "verify": run_dir / "verify.json"}
    timings = {}
    start = time.perf_counter()
    for index, stage in enumerate(s for s in STAGES if s in stages):
        tick = time.perf_counter()
        if stage in finished and finished[stage].exists() and not args.fresh:
            print(f"[demo] stage {index + 1}/{len(stages)}: {stage}: finished earlier, kept", flush=True)
            continue
        print(f"[demo] stage {index + 1}/{len(stages)}: {stage}", flush=True)
        if stage == "responses":
            _responses(args, out / "responses")
        elif stage == "data":
            sets = [a for kv in args.data_set for a in ("--set", kv)]
            _cli(stage, ["generate", "--preset", "small", *sets, "--seed", str(args.seed), "--out", str(data),
                         "--overwrite", "--plot", str(out / "data"), "--no-progress"])
        elif stage == "tune":
            db = out / "tune" / "optuna.db"
            if args.fresh and db.exists():
                db.unlink()
            db.parent.mkdir(parents=True, exist_ok=True)
            _cli(stage, ["tune", "--data", str(data), "--learner", "cnn_lstm", "--preset", args.learn_preset,
                         "--trials", str(args.tune_trials), "--storage", f"sqlite:///{db}", "--seed", str(args.seed),
                         "--out", str(best)])
        elif stage == "train":
            shutil.rmtree(run_dir, ignore_errors=True)
            params = ["--params", str(best)] if best.exists() else []
            _cli(stage, ["train", "--data", str(data), "--out", str(run_dir), "--preset", args.learn_preset,
                         *params, "--seed", str(args.seed)])
        elif stage == "verify":
            _cli(stage, ["verify", str(run_dir), "--data", str(data), "--quick", "--seed", str(args.seed)])
        elif stage == "sweep":
            _cli(stage, ["sweep", str(_sweep_config(args, out)), "--out", str(out / "sweep"),
                         *(["--fresh"] if args.fresh else [])])
        elif stage == "paper":
            sweep = ["--sweep", str(out / "sweep")] if (out / "sweep" / "sweep.json").is_file() else []
            _cli(stage, ["paper", "--run", str(run_dir), "--data", str(data), *sweep, "--out", str(out / "paper")])
        timings[stage] = time.perf_counter() - tick
        print(f"[demo] stage {stage} done in {timings[stage]:.1f} s", flush=True)
    total = time.perf_counter() - start
    # A run of some stages keeps the report rows (and times) of stages finished earlier.
    try:
        earlier = json.loads((out / "demo.json").read_text())["stages_s"]
    except (OSError, ValueError, KeyError):
        earlier = {}
    timings = {**earlier, **timings}
    write_text(out / "demo.json", json.dumps({"stages_s": timings, "total_s": sum(timings.values())}, indent=2))
    rows = [f"| {name} | [{path}]({path}) | {what} | {timings[name]:.1f} |"
            for name, (path, what) in REPORTS.items() if name in timings and (out / path).exists()]
    report = ["# teleop-jax demo", "",
              "The whole pipeline on the embedded small default. Each stage's own report:", "",
              "| stage | report | what | wall time [s] |", "|---|---|---|---|", *rows, "",
              f"This run: {total:.1f} s; the times above are each stage's last real run (a stage whose "
              "output was complete is kept, not rerun).", ""]
    write_text(out / "report.md", "\n".join(report))
    print(f"[demo] wrote {out / 'report.md'} in {total:.1f} s", flush=True)
    return 0
