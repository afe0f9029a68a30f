"""Learned-channel benchmark: latency of one control step and closed-loop throughput.

    .venv/bin/python benchmarks/verify.py --run RUN [--paper-run RUN] [--batches 1,256,1024] [--steps 2000]

Needs a trained run (`teleop-jax train`; the network-causal recipe by default). Measures, in one
process on this machine, on the run's training disturbance with held-out operator inputs:

* the latency of one loop step with the learned channel for one trajectory, as a controller calls
  it (`sim.realtime.Stepper`: jitted, dispatch included; p50 / p99 over 2 000 calls), in a fresh
  process started on one core as a real-time loop runs (`--one-core`) and in this one on every
  core: the figure for a 1 kHz control loop (target p99 ≤ 200 µs); and the same step's cost inside
  a compiled rollout (batch 1, amortised);
* closed-loop trajectory-steps per second (`simulate_tally`: every step's statistics, nothing
  recorded) at each batch for the learned channel and the modified wave channel, each with and
  without the passivity controller, compile time apart (targets at batch 1 024: 1e5 without the
  controller, 3e4 with it);
* for a causal run, at the largest batch, the same closed loop with each hybrid part (the
  LSTM-KMeans-RF forest with its K-Means, Prophet) taken out of every member: what each part costs
  per step (an ablation of time; the outputs change);
* XLA's FLOP count of one batched loop step per trajectory, and how far the best rate is from the
  machine's matmul rate;
* from the measured rates, what the main condition of the full verify (1 024 rollouts × 60 s under
  the training disturbance, learned ± controller) costs: an extrapolation, labelled so.

With `--paper-run`, the paper recipe's window channel is measured beside it (it is slow).
Writes benchmarks/results/verify.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if "--one-core" in sys.argv:                   # before JAX starts: XLA sizes its pools from the cores
    from teleop_jax.sim.realtime import use_one_core

    use_one_core()

import jax
import jax.numpy as jnp

from common import timed, write_results
from teleop_jax import registry
from teleop_jax.evaluate import Setup, build_drive
from teleop_jax.data.dataset import load_dataset
from teleop_jax.recipes import channel_of_run
from teleop_jax.sim import PassivityControlled, params_from_dict, simulate_tally
from teleop_jax.sim.loop import init_state, step
from teleop_jax.verify import causal as evidence
from teleop_jax.verify import closed_loop


def matmul_rate():
    a = jnp.ones((1024, 1024), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    _, best = timed(lambda: mm(a))
    return 2 * 1024 ** 3 / best


def step_flops(channel, params, config, batch):
    state = init_state(config, batch, channel)
    one = jnp.ones((batch,), config.dtype)
    args = (state, jnp.int32(5), one, 0.1 * one, 0.1 * one, jnp.zeros((batch, 2), config.dtype))
    fn = jax.jit(lambda s, k, f, tf, tb, n: step(config, params.astype(config.dtype), channel, s, k, f, tf, tb, n))
    cost = fn.lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan"))) / batch


def without_part(channel, part: str):
    """The causal channel with every member's `part` ("forest": LSTM-KMeans-RF's K-Means and forest;
    "prophet": Prophet-LSTM's Prophet) taken out: for what that part costs per loop step. Its
    outputs differ from the trained channel's; only its time is of interest."""
    sides = {name: dataclasses.replace(side, members=tuple(dataclasses.replace(m, **{part: None}) for m in side.members))
             for name, side in (("master", channel.master), ("slave", channel.slave))}
    return channel.replace(**sides)


def part_costs(channel, params, drive, config, steps: int, rounds: int = 4) -> dict:
    """Closed-loop seconds of the learned channel at this batch, whole and without each hybrid part
    it has, and each part's share of the whole (an ablation of time, not of accuracy). The variants
    are timed in turn, `rounds` times, best of each: on a shared machine the speed drifts by tens of
    per cent within a minute, and drift then reaches every variant alike."""
    batch = drive.force.shape[0]
    members = channel.master.members + channel.slave.members
    rows = {"whole": channel}
    rows.update({f"without {part}": without_part(channel, part) for part in ("forest", "prophet")
                 if any(getattr(m, part) is not None for m in members)})
    runs = {name: (lambda ch=ch: simulate_tally(params, drive, config, ch)) for name, ch in rows.items()}
    for run in runs.values():
        jax.block_until_ready(run())                                            # compile
    best = {name: float("inf") for name in runs}
    for _ in range(rounds):
        for name, run in runs.items():
            start = time.perf_counter()
            jax.block_until_ready(run())
            best[name] = min(best[name], time.perf_counter() - start)
    out = {name: {"run_s": s, "steps_per_s": batch * steps / s} for name, s in best.items()}
    for name in list(out)[1:]:
        out[name]["share_of_whole"] = 1 - out[name]["run_s"] / out["whole"]["run_s"]
    return out


def _share(name: str, row: dict) -> str:
    if "share_of_whole" not in row:
        return ""
    share, part = 100 * row["share_of_whole"], name.removeprefix("without ")
    if share < 0:
        return f" (slower without {part}, by {-share:.0f} %: its own cost is below what taking it out resolves)"
    return f" ({share:.0f} % of the step is {part})"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--paper-run", default=None, help="a paper-recipe run to measure beside (slow)")
    parser.add_argument("--batches", default="1,256,1024")
    parser.add_argument("--steps", type=int, default=2000, help="closed-loop steps per rollout")
    parser.add_argument("--out", default="benchmarks/results/verify.json")
    parser.add_argument("--latency-only", action="store_true", help="only the latency, as JSON to --out")
    parser.add_argument("--one-core", action="store_true", help="run this process on one core (a real-time loop's)")
    args = parser.parse_args()
    batches = [int(b) for b in args.batches.split(",")]

    learned = channel_of_run(args.run, None)
    from teleop_jax.io import run_folder

    manifest = run_folder.read_manifest(args.run)
    cfg = load_dataset(manifest["dataset"]["path"], verify=False, signals=()).config
    params = params_from_dict(dict(cfg.params))
    results = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                           "load_average_start": os.getloadavg()},
               "run": str(args.run), "recipe": manifest.get("recipe", "paper"), "dt": float(cfg.dt),
               "steps": args.steps}
    condition = closed_loop.default_conditions(cfg, True)[0][0]
    setup = Setup(duration=args.steps * cfg.dt, dt=cfg.dt, jitter_sample_time=cfg.jitter_sample_time,
                  noise_sample_time=cfg.noise_sample_time, noise_mode=cfg.noise_mode, seed=1)
    sim_cfg = setup.sim_config([condition])

    lat = evidence.latency(learned, params, sim_cfg, n_calls=2000)
    if args.latency_only:
        write_results(args.out, lat)
        return
    # the real-time figure: a fresh process started on one core, beside this one's on every core
    with tempfile.TemporaryDirectory() as tmp:
        child = [sys.executable, __file__, "--run", args.run, "--steps", str(args.steps), "--latency-only",
                 "--one-core", "--out", os.path.join(tmp, "latency.json")]
        subprocess.run(child, check=True)
        one_core = json.loads(Path(tmp, "latency.json").read_text())
    results["latency"] = {"one_core": one_core, "all_cores": lat}
    for name, v in results["latency"].items():
        print(f"latency  one loop step, one trajectory, process on {v['cores']} core(s): p50 {v['p50_us']:.0f} µs, "
              f"p99 {v['p99_us']:.0f} µs (target p99 <= 200 µs)", flush=True)

    force = closed_loop.held_out_forces(cfg, max(batches), int(cfg.seed) + 20_000, setup.n_steps)
    drive_all = build_drive(force, [condition], setup)
    compared = {"learned": learned, "learned+pc": PassivityControlled(learned),
                "modified-wave": registry.make("modified-wave"), "modified-wave+pc": registry.make("modified-wave+pc")}
    if args.paper_run:
        compared["paper-recipe window channel"] = channel_of_run(args.paper_run, None)
    loop = {}
    for b in batches:
        drive = jax.tree.map(lambda a: a[:b], drive_all)
        row = {}
        for name, ch in compared.items():
            if name.startswith("paper") and b > 256:
                continue
            first, best = timed(lambda: simulate_tally(params, drive, sim_cfg, ch), repeats=2)
            row[name] = {"compile_and_first_run_s": first, "run_s": best, "steps_per_s": b * args.steps / best,
                         "load_average": os.getloadavg()[0]}
        loop[str(b)] = row
        print(f"closed   batch {b:5d}: " + ", ".join(f"{n} {v['steps_per_s']:.3g}" for n, v in row.items())
              + " trajectory-steps/s", flush=True)
    results["closed_loop"] = loop
    results["amortised_step_us_batch_1"] = {n: 1e6 / v["steps_per_s"] for n, v in loop.get("1", {}).items()}

    if results["recipe"] == "causal":               # its sides' members: what each hybrid part costs
        b = max(batches)
        costs = part_costs(learned, params, jax.tree.map(lambda a: a[:b], drive_all), sim_cfg, args.steps)
        results["part_costs"] = {"batch": b, "note": "learned closed loop with each hybrid part taken out of every "
                                                     "member: its time, not its accuracy", **costs}
        print(f"parts    batch {b:5d}: " + ", ".join(f"{n} {v['steps_per_s']:.3g} steps/s" + _share(n, v)
                                                  for n, v in costs.items()), flush=True)

    flops = step_flops(learned, params, sim_cfg, 1024)
    rate = matmul_rate()
    best = max(v["learned"]["steps_per_s"] for v in loop.values())
    results["roofline"] = {"flops_per_trajectory_step": flops, "matmul_flop_per_s": rate,
                           "compute_ceiling_steps_per_s": rate / flops, "best_learned_steps_per_s": best,
                           "share_of_ceiling": best * flops / rate}
    print(f"roofline: XLA counts {flops:.3g} FLOPs per trajectory-step of the learned loop; at the matmul rate "
          f"{rate / 1e9:.0f} GFLOP/s the compute ceiling is {rate / flops:.3g} steps/s; best measured {best:.3g} "
          f"({100 * best * flops / rate:.0f} %)", flush=True)

    b = str(max(batches))
    full = 1024 * 60_000                             # the training disturbance, 1 024 × 60 s
    seconds = full * (1 / loop[b]["learned"]["steps_per_s"] + 1 / loop[b]["learned+pc"]["steps_per_s"]
                      + 1 / loop[b]["modified-wave"]["steps_per_s"] + 1 / loop[b]["modified-wave+pc"]["steps_per_s"])
    results["extrapolated_full_verify_main_s"] = {
        "value": seconds, "note": "1 024 rollouts × 60 s for learned, learned+pc and the modified wave channel "
                                  "± pc, at the measured batch-1024 rates: an extrapolation (the full verify "
                                  "measures itself)"}
    print(f"extrapolated: the main condition of a full verify would take {seconds / 60:.1f} min", flush=True)
    results["machine"]["load_average_end"] = os.getloadavg()
    write_results(args.out, results)


if __name__ == "__main__":
    main()
