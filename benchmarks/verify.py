"""Learned-channel benchmark: streaming latency of the whole ensemble and closed-loop throughput.

    .venv/bin/python benchmarks/verify.py --run RUN --data DATA.h5 [--batches 16,256,1024] [--steps 500]

Needs a trained run (`teleop-jax train`). Measures, in one process on this machine:
* the latency of one jitted stack evaluation on one window (p50 / p99 over 300 calls): the figure
  that decides whether the channel fits a 1 kHz haptic loop (target p99 < 1 ms);
* closed-loop trajectory-steps per second with the ensemble as the simulator's channel (the paper's
  training disturbance, no passivity controller, only E recorded) at each batch, beside the
  modified wave channel on the same drive, compile apart;
* from the best learned rate, the time 1 024 rollouts × 60 s at 1 kHz would take: an
  extrapolation, labelled as such (the issue's target is "minutes").
Writes benchmarks/results/verify.json.
"""

from __future__ import annotations

import argparse
import os
import platform

import jax

from common import timed, write_results
from teleop_jax.ensemble import run as runlib
from teleop_jax.sim import SimConfig, params_from_dict, simulate
from teleop_jax.verify import closed_loop, report
from teleop_jax.verify.ensemble_jax import EnsembleJax


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--batches", default="16,256,1024")
    parser.add_argument("--steps", type=int, default=500, help="closed-loop steps per rollout (dt of the dataset)")
    parser.add_argument("--out", default="benchmarks/results/verify.json")
    args = parser.parse_args()
    batches = [int(b) for b in args.batches.split(",")]

    stack, info, _, _ = runlib.read_run(args.run)
    ds, prep = runlib.load_data(args.data, info["dataset"]["window"], info["dataset"]["stride"])
    scalers = runlib.Scalers(**info["scalers"])
    test = runlib.split(ds, prep, "test", scalers)
    ens = EnsembleJax(stack)
    cfg = ds.config
    results = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__},
               "run": str(args.run), "window": int(stack.window), "dt": float(cfg.dt)}

    lat = report.latency(ens, test.X[0], test.t[0])
    results["latency"] = lat
    print(f"latency  one stack call, batch 1: p50 {lat['p50_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms", flush=True)

    params = params_from_dict(dict(cfg.params))
    force = closed_loop.held_out_forces(cfg, max(batches), int(cfg.seed) + 20_000, args.steps)
    drive_all = closed_loop.condition_drive(jax.random.PRNGKey(0), force, cfg.dt, delay=cfg.delay,
                                            jitter_variance=cfg.jitter_variance,
                                            jitter_sample_time=cfg.jitter_sample_time, noise_power=cfg.noise_power,
                                            noise_sample_time=cfg.noise_sample_time)
    channel = closed_loop.learned_channel(ens, scalers, float(cfg.delay), cfg.dt)
    max_delay = float(cfg.max_delay)
    loop = {}
    for b in batches:
        drive = jax.tree.map(lambda a: a[:b], drive_all)
        row = {}
        for name in ("learned", "modified-wave"):
            sim_cfg = SimConfig(n_steps=args.steps, dt=cfg.dt, max_delay=max_delay, channel=name,
                                noise_mode=cfg.noise_mode, record=("E",))
            first, best = timed(lambda: simulate(params, drive, sim_cfg, channel if name == "learned" else None), repeats=2)
            row[name] = {"compile_and_first_run_s": first, "run_s": best, "steps_per_s": b * args.steps / best}
        loop[str(b)] = row
        print(f"closed   batch {b:5d}: learned {row['learned']['steps_per_s']:.3g} trajectory-steps/s, "
              f"modified wave {row['modified-wave']['steps_per_s']:.3g}", flush=True)
    results["closed_loop"] = {"steps": args.steps, "by_batch": loop}
    best_rate = max(r["learned"]["steps_per_s"] for r in loop.values())
    target_steps = 1024 * 60_000
    results["extrapolated_1024x60s_s"] = {"value": target_steps / best_rate,
                                          "note": "1 024 x 60 s at 1 kHz divided by the best measured learned rate; "
                                                  "an extrapolation, not a measurement"}
    print(f"extrapolated: 1024 rollouts x 60 s would take {target_steps / best_rate / 60:.1f} min", flush=True)

    write_results(args.out, results)


if __name__ == "__main__":
    main()
