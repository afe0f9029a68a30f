"""Stage `responses`: the paper preset's ideal against disturbed responses for a few operator inputs."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..io.atomic import save_npz, write_text
from ..io.jsonfile import read_json, write_json
from ..progress import printer

DEMO_INPUTS = [
    ("step", "step:amplitude=100,t0=1"),
    ("sine", "sine:amplitude=100,frequency=0.2"),
    ("chirp", "chirp:amplitude=100,f0=0.05,f1=1"),
    ("spline", "random-spline:amplitude=100"),
]
PAPER_JITTER = (0.001, 2.0)          # variance s², sample time s
PAPER_NOISE = (1.0, 0.1)             # power, sample time s


def responses_settings(duration: float, seed: int) -> dict:
    return {"duration_s": float(duration), "seed": int(seed), "inputs": [spec for _, spec in DEMO_INPUTS],
            "jitter": list(PAPER_JITTER), "noise": list(PAPER_NOISE), "delay_s": 0.1}


def responses_done(out: Path, duration: float, seed: int) -> bool:
    """True when `out` holds the responses of these settings (the demo keeps them then)."""
    path = Path(out) / "summary.json"
    if not path.is_file() or not (Path(out) / "report.md").is_file():
        return False
    try:
        return read_json(path).get("settings") == responses_settings(duration, seed)
    except UserError:
        return False


def responses(out, *, duration: float = 20.0, seed: int = 0, quiet: bool = False) -> dict:
    """The paper preset, ideal (constant 0.1 s delay, no noise) against disturbed (the paper's jitter
    and in-loop noise), for a step, a sine, a chirp and a random spline of 100 N: one npz and one
    figure per input, `summary.json` and `report.md` in `out`."""
    from ..plotting.rollout import plot_rollout
    from ..scenario import build_scenario, divergence_message, run_scenario

    out = Path(out)
    say = printer(quiet, "[demo] ", sys.stdout)
    rows, summary = [], {}
    start = time.perf_counter()
    for label, spec in DEMO_INPUTS:
        common = dict(force=spec, duration=duration, dt=1e-3, delay=0.1, seed=seed)
        ideal = build_scenario(**common)
        disturbed = build_scenario(**common, jitter=PAPER_JITTER, noise=PAPER_NOISE)
        tick = time.perf_counter()
        ideal_rec, ideal_status = run_scenario(ideal, seed)
        dist_rec, dist_status = run_scenario(disturbed, seed)
        elapsed = time.perf_counter() - tick
        for status in (ideal_status, dist_status):
            message = divergence_message(status, ideal.config.dt)
            if message:
                raise UserError(f"demo input {label}: {message}")
        save_npz(out / f"{label}.npz", {**{f"ideal_{k}": v for k, v in ideal_rec.items()},
                                         **{f"disturbed_{k}": v for k, v in dist_rec.items()}})
        plot_rollout(dist_rec, 0, title=f"{label}: disturbed (solid) vs ideal (dashed)", compare=ideal_rec,
                     path=out / f"{label}.png", status=int(dist_status[0]), dt=ideal.config.dt)
        pos_err = lambda r: float(np.sqrt(np.mean((r["x_m"][0] - r["x_s"][0]) ** 2)))  # noqa: E731
        n_err = float(np.sqrt(np.mean((dist_rec["N1"][0] - ideal_rec["N1"][0]) ** 2)))
        m_err = float(np.sqrt(np.mean((dist_rec["M2"][0] - ideal_rec["M2"][0]) ** 2)))
        entry = dict(force=spec, ideal_tracking_rms_m=pos_err(ideal_rec), disturbed_tracking_rms_m=pos_err(dist_rec),
                     ideal_min_energy_J=min(0.0, float(ideal_rec["E"][0].min())),     # E(0) = 0 counts
                     disturbed_min_energy_J=min(0.0, float(dist_rec["E"][0].min())),
                     n1_rms_disturbed_vs_ideal=n_err, m2_rms_disturbed_vs_ideal=m_err, seconds=elapsed)
        summary[label] = entry
        rows.append(f"| {label} | `{spec}` | {entry['ideal_tracking_rms_m']:.4g} | {entry['disturbed_tracking_rms_m']:.4g} "
                    f"| {entry['ideal_min_energy_J']:.3g} | {entry['disturbed_min_energy_J']:.3g} | {n_err:.3g} "
                    f"| {m_err:.3g} | ![{label}]({label}.png) |")
        say(f"responses: {label:<7} ideal + disturbed simulated in {elapsed:.2f} s")
    total = time.perf_counter() - start
    write_json(out / "summary.json", {"settings": responses_settings(duration, seed), "inputs": summary})
    report = [
        "# Responses: ideal against disturbed", "",
        f"Paper preset (modified wave channel, b = 62.1208), {duration:g} s per input at dt = 1 ms.",
        "Ideal: constant one-way delay 0.1 s, no noise. Disturbed: delay 0.1 s + N(0, 0.001 s²) held 2 s,",
        "band-limited white noise of power 1 and sample time 0.1 s on M1 and N2, in the loop.", "",
        "Tracking is the RMS of x_m − x_s; min E is the minimum over t of the channel energy",
        "E(t) = ∫₀ᵗ(M1·N1 − M2·N2)dτ, E(0) = 0 included: 0 means the channel stayed passive over the whole",
        "rollout (it never gave back more energy than it had absorbed), a negative value is the most energy",
        "it generated;",
        "the last two columns are the RMS deviation of the disturbed N1, M2 from the ideal ones.", "",
        "| input | force | tracking ideal [m] | tracking disturbed [m] | min E ideal [J] | min E disturbed [J] "
        "| N1 dev [N] | M2 dev [N] | plot |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows, "",
        f"Total wall time {total:.1f} s (including compilation). Arrays: `<input>.npz`; numbers: `summary.json`.", "",
    ]
    write_text(out / "report.md", "\n".join(report))
    return summary
