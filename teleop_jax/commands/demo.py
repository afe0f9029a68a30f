"""`teleop-jax demo`: the main job on an embedded default.

Simulates the paper preset, ideal (constant 0.1 s delay, no noise) and disturbed (the paper's
delay jitter and band-limited noise), for a few operator inputs, and writes a run folder with a
Markdown report and plots.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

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
    p.add_argument("--duration", type=float, default=20.0, help="simulated time per input [s]")
    p.add_argument("--seed", type=int, default=0)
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


def run(args) -> int:
    from ..io.atomic import save_npz, write_text
    from ..plotting.rollout import plot_rollout
    from .simulate import divergence_message, run_scenario

    out = Path(args.out)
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
        print(f"[demo] {label:<7} ideal + disturbed simulated in {elapsed:.2f} s", flush=True)
    total = time.perf_counter() - start
    write_text(out / "summary.json", json.dumps(summary, indent=2))
    report = [
        "# teleop-jax demo", "",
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
    print(f"[demo] wrote {out / 'report.md'} in {total:.1f} s")
    return 0
