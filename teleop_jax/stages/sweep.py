"""Stage `sweep`: a resumable grid of conditions over the channels, its table and figure."""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path

from ..errors import UserError
from ..io.atomic import check_output, write_text
from ..io.files import remove
from ..io.jsonfile import read_json, write_json


def sweep(config_path, out, *, fresh: bool = False, quiet: bool = False) -> dict:
    """The sweep of a config file into `out`: one file per finished (channel, stiffness) group (a
    rerun with the same config keeps them; `fresh` redoes all), then sweep.json, sweep.md and
    sweep.png."""
    from ..plotting.sweep import plot_sweep
    from ..sweep import load_sweep_config, run_group

    config = load_sweep_config(config_path)
    out = check_output(out, overwrite=True, folder=True, what="sweep folder")
    say = (lambda m: None) if quiet else (lambda m: print(m, flush=True))
    settings = json.dumps(config.settings(), sort_keys=True)
    digest = hashlib.sha256(settings.encode()).hexdigest()[:16]
    groups = [(c, k) for c in config.channels for k in config.env_stiffness]
    group_file = lambda channel, stiffness: out / "groups" / f"{channel}__Ke{stiffness:g}.json"  # noqa: E731
    _check_sweep_resume(out, digest, config_path, fresh, [group_file(c, k) for c, k in groups])
    rows, start = [], time.perf_counter()
    for index, (channel, stiffness) in enumerate(groups, 1):
        path = group_file(channel, stiffness)
        if path.exists() and not fresh:
            try:
                saved = read_json(path)
            except UserError:                       # a half-written file of a killed run: redo it
                saved = {}
            if isinstance(saved, dict) and saved.get("config_hash") == digest:
                rows += saved["rows"]
                say(f"[sweep {index}/{len(groups)}] {channel}, K_e={stiffness:g}: done earlier, kept")
                continue
        tick = time.perf_counter()
        group_rows = run_group(config, channel, stiffness)
        write_json(path, {"config_hash": digest, "rows": group_rows}, indent=1)
        rows += read_json(path)["rows"]             # as stored (non-finite numbers are null), as a resume reads them
        n_traj = len(config.conditions()) * config.n_inputs
        say(f"[sweep {index}/{len(groups)}] {channel}, K_e={stiffness:g}: {n_traj} rollouts of "
            f"{config.duration:g} s in {time.perf_counter() - tick:.1f} s")
    result = {"config": config.settings(), "config_hash": digest, "rows": rows,
              "wall_s": time.perf_counter() - start}
    write_json(out / "sweep.json", result, indent=1)
    write_text(out / "sweep.md", sweep_markdown(config, rows))
    plot_sweep(rows, [out / "sweep.png"], title=_sweep_title(config))
    say(f"[sweep] wrote {out / 'sweep.json'}, {out / 'sweep.md'} and {out / 'sweep.png'}")
    return result


def _check_sweep_resume(out: Path, digest: str, config_path, fresh: bool, group_files: list[Path]) -> None:
    """A sweep folder is resumed only by the config that made it: results (sweep.json, the files of
    this config's groups) of another config are never replaced without `fresh` (the README's rule
    for resumable outputs). With `fresh` the old sweep.json goes at once, so that a fresh run
    killed half-way resumes with its own config."""
    if fresh:
        remove(out / "sweep.json")
        return
    for path in [out / "sweep.json", *group_files]:
        try:
            saved = read_json(path) if path.is_file() else {}
        except UserError:                           # a half-written file of a killed run: redone anyway
            continue
        if isinstance(saved, dict) and saved.get("config_hash") not in (None, digest):
            raise UserError(f"sweep folder {out} holds results of another config than {config_path}; pass --fresh "
                            "to replace them, or choose another --out")


def _sweep_title(config) -> str:
    return (f"{config.n_inputs} operator inputs ({config.force}) of {config.duration:g} s per condition, "
            f"noise {config.noise_mode}")


def _cell(value, spec: str) -> str:
    return "–" if value is None or (isinstance(value, float) and not math.isfinite(value)) else format(value, spec)


def sweep_markdown(config, rows) -> str:
    contact = any(r["env_stiffness"] != 0 for r in rows)
    lines = ["# Sweep", "",
             f"{config.n_inputs} operator inputs (`{config.force}`) of {config.duration:g} s per condition, "
             f"noise mode {config.noise_mode}. Position and force tracking are RMS of x_m − x_s and F_h − F_e, "
             "pooled over every step of the healthy rollouts (– when every rollout diverged); min E is the lowest "
             "channel energy E(t) over all rollouts and times, E(0) = 0 included (0: no rollout's channel ever gave "
             "back more energy than it had absorbed; negative: the most energy one generated); passive is the share "
             "of rollouts whose energy never went below −10⁻⁶·max(1 J, max|E|) (float rounding) and that did not "
             "diverge (`teleop_jax/evaluate.py`, the definitions verify uses).", ""]
    if any(r["env_stiffness"] == 0 for r in rows):
        lines += ["In free space (K_e = 0, and the paper's operator without impedance) F_e = 0 and F_h = F_h*, "
                  "so the force RMS there is the RMS of the operator's force itself, the same for every channel: "
                  "it says nothing about the channel. "
                  + ("Only the rows with K_e > 0 (contact) compare force tracking." if contact else
                     "This sweep has no contact rows (K_e > 0), so its force column compares nothing."), ""]
    packets = any("packet_period" in r for r in rows)
    if packets:
        lines += ["Network: `lines` is the interpolated delay line; `P/p/B` a packet every P steps, a share p of "
                  "the packets lost per direction, in bursts of B packets on average (Gilbert–Elliott; B 0: "
                  "Bernoulli), each side holding the newest packet that has arrived.", ""]
    lines += ["| channel | K_e [N/m] | delay [s] | jitter var [s²] | noise power | " + ("network | " if packets else "")
              + "position RMS [m] | force RMS [N] | min E [J] | passive | diverged |",
              "|---|---|---|---|---|" + ("---|" if packets else "") + "---|---|---|---|---|"]
    for r in rows:
        network = ""
        if packets:
            network = (f"{r['packet_period']}/{r['loss']:g}/{r['burst']:g} | " if r.get("packet_period")
                       else "lines | ")
        lines.append(f"| {r['channel']} | {r['env_stiffness']:g} | {r['delay']:g} | {r['jitter_variance']:g} "
                     f"| {r['noise_power']:g} | {network}{_cell(r['position_rms_m'], '.4g')} "
                     f"| {_cell(r['force_rms_N'], '.4g')} "
                     f"| {_cell(r['min_energy_J'], '.3g')} | {r['share_passive']:.0%} | {r['share_diverged']:.0%} |")
    return "\n".join(lines) + "\n"
