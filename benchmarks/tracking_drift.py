"""Does a channel's position tracking drift over the horizon? Position error per time window.

    python benchmarks/tracking_drift.py --run RUN [--run RUN@G | RUN@GM:GS ...] [--data PATH.h5]
        [--rollouts 128] [--duration 60] [--window 10] [--pass-time 0.02] [--seed 1]

Every channel runs inside the passivity controller, on `verify`'s held-out forces and draws of
`--seed` (`verify.closed_loop.held_out_rollouts`), under the training disturbance: the modified
wave channel, observed-wave, and each `--run` behind the held-noise observer at `--pass-time`
(the deployment of `verify --observer`). ``RUN@G`` multiplies both sides' residual gains by G
(`learned.model.Side`: at 0 the exact wave law), ``RUN@GM:GS`` the master's by GM and the slave's
by GS, to see how much of each learned residual the loop wants. Per channel and window: the RMS
of x_m − x_s and the mean over rollouts of the window's |mean of x_m − x_s| (the slow offset). A
channel whose offset grows with time drifts, and then a pooled RMS depends on the horizon it is
measured over. Writes
benchmarks/results/tracking_drift.json and .png.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

import numpy as np  # noqa: E402

from common import add_run_arguments, data_config, deployed_runs, write_results  # noqa: E402
from teleop_jax import registry  # noqa: E402
from teleop_jax.evaluate import build_drive  # noqa: E402
from teleop_jax.plotting.closed_loop import plot_drift  # noqa: E402
from teleop_jax.sim import params_from_dict, simulate  # noqa: E402
from teleop_jax.verify.closed_loop import default_conditions, held_out_rollouts  # noqa: E402


def windows(error, steps: int, dt: float) -> dict:
    """Per window of `steps` steps of error (B, N): its centre, the pooled RMS, the mean |offset|."""
    k = error.shape[1] // steps
    e = error[:, :k * steps].reshape(error.shape[0], k, steps)
    return {"window_centre_s": ((np.arange(k) + 0.5) * steps * dt).tolist(),
            "position_rms_m": np.sqrt((e ** 2).mean(axis=(0, 2))).tolist(),
            "mean_abs_offset_m": np.abs(e.mean(axis=2)).mean(axis=0).tolist()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_arguments(parser)
    parser.add_argument("--rollouts", type=int, default=128)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--window", type=float, default=10.0, help="seconds per window")
    parser.add_argument("--pass-time", type=float, default=0.02, help="the observer's pass time for the runs [s]")
    parser.add_argument("--seed", type=int, default=1,
                        help="held-out rollouts of this seed (1: not verify's reported 0)")
    parser.add_argument("--out", default="benchmarks/results/tracking_drift.json")
    parser.add_argument("--plot", default="benchmarks/results/tracking_drift.png")
    args = parser.parse_args()
    if args.rollouts < 1 or not 0 < args.window <= args.duration:
        parser.error("--rollouts must be >= 1 and 0 < --window <= --duration")

    cfg = data_config(args.data)
    main_condition, _ = default_conditions(cfg)
    channels = {"modified-wave+pc": registry.make("modified-wave+pc"),
                "observed-wave+pc": registry.make("observed-wave+pc", noise_sample_time=cfg.noise_sample_time)}
    channels |= deployed_runs(args.run, cfg, args.pass_time, suffix=", behind the observer+pc")
    setup, force = held_out_rollouts(cfg, args.rollouts, args.duration, args.seed)
    drive = build_drive(force, main_condition, setup)
    config = setup.sim_config(main_condition, record=("x_m", "x_s"))
    plant = params_from_dict(dict(cfg.params)).replace(**main_condition[0].plant())
    steps = int(round(args.window / cfg.dt))
    start, rows = time.perf_counter(), []
    for name, channel in channels.items():
        t0 = time.perf_counter()
        records, status = simulate(plant, drive, config, channel)
        error = np.asarray(records["x_m"], np.float64) - np.asarray(records["x_s"], np.float64)
        healthy = np.asarray(status) < 0
        per_rollout = np.sqrt(np.nanmean(error ** 2, axis=1))
        row = {"channel": name, "pooled_position_rms_m": float(np.sqrt(np.nanmean(error[healthy] ** 2))),
               "worst_rollout_m": float(np.nanmax(per_rollout)), "share_diverged": float(1 - healthy.mean()),
               **windows(error[healthy], steps, cfg.dt), "seconds": time.perf_counter() - t0}
        rows.append(row)
        print(f"{name:50s} pooled {row['pooled_position_rms_m']:.4f} m, worst {row['worst_rollout_m']:.3f} m; per "
              f"{args.window:g} s: RMS " + " ".join(f"{x:.3f}" for x in row["position_rms_m"]) + ", |offset| "
              + " ".join(f"{x:.3f}" for x in row["mean_abs_offset_m"]) + f" ({row['seconds']:.0f} s)", flush=True)
    title = (f"position tracking per {args.window:g} s window, {args.rollouts} × {args.duration:g} s under the "
             f"training disturbance (verify's held-out rollouts, seed {args.seed}), every channel inside the "
             f"passivity controller; runs behind the observer at τ = {args.pass_time:g} s")
    plot_drift(rows, args.plot, title)
    print(f"wrote {args.plot}")
    write_results(args.out, {"dataset": args.data or "paper preset", "runs": args.run, "seed": args.seed,
                             "rollouts": args.rollouts, "duration_s": args.duration, "window_s": args.window,
                             "pass_time_s": args.pass_time, "load": os.getloadavg(),
                             "seconds": time.perf_counter() - start, "rows": rows})


if __name__ == "__main__":
    main()
