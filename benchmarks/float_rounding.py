"""Whether a channel's dips below zero energy are float32 rounding: the same held-out rollouts of one
of verify's conditions in float32 and in float64, the channel energy's minimum per rollout.

`evaluate` calls a rollout passive if min E ≥ −1e-6 · max(1 J, max |E|), about eight float32
rounding units of E. Plain float32 sums drift by √n units: over 20 000 steps at thousands of joules
(ten times the noise) the running energy and the passivity controller's port energies were off by
millijoules, and a channel passive in exact arithmetic failed in float32 (86 % passive against
100 % in float64, on 2026-12-20). The simulator now keeps those sums compensated
(`teleop_jax/sim/rounding.py`); this benchmark is the check that float32 and float64 agree. A
rollout below zero in float64 as well is not rounding.

Both precisions run on one drive (`evaluate` builds it in float32). JAX's random draws change when
x64 is on, which float64 needs from the start, so these rollouts are not bit for bit those of a
float32-only tool such as `noise_rejection.py`, only drawn the same way.

    python benchmarks/float_rounding.py --run RUN --data paper.h5            # ten times the noise
    python benchmarks/float_rounding.py --run RUN --data paper.h5 --channel observed-learned+pc \\
        --pass-time 0.02 --condition "twice the delay" --rollouts 128 --duration 20

Writes benchmarks/results/float_rounding.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)      # before any array exists: float64 rollouts need it

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

import numpy as np  # noqa: E402

from common import data_config, write_results  # noqa: E402
from teleop_jax.evaluate import evaluate, passive_tolerance, public  # noqa: E402
from teleop_jax.learned.finetune import cast  # noqa: E402
from teleop_jax.sim import params_from_dict  # noqa: E402
from teleop_jax.sim.observer import PASS_TIME  # noqa: E402
from teleop_jax.verify.closed_loop import compared_channels, default_conditions, held_out_rollouts  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a trained run (its channel, as `verify --observer` builds it)")
    parser.add_argument("--data", help="the dataset whose disturbance and plant to use (default: the paper preset)")
    parser.add_argument("--channel", default="observed-learned+pc", help="one of verify --observer's channels")
    parser.add_argument("--pass-time", type=float, default=PASS_TIME, help="the learned channel's, behind the observer [s]")
    parser.add_argument("--condition", default="ten times the noise", help="one of verify's conditions, by name")
    parser.add_argument("--rollouts", type=int, default=128)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/results/float_rounding.json")
    args = parser.parse_args()

    from teleop_jax.recipes import channel_of_run

    cfg = data_config(args.data)
    params = params_from_dict(dict(cfg.params))
    channels = compared_channels(channel_of_run(args.run, cfg.dt), observer_sample_time=cfg.noise_sample_time,
                                 observer_pass_time=args.pass_time)
    if args.channel not in channels:
        parser.error(f"--channel: no {args.channel!r}; there are {', '.join(channels)}")
    every_condition = sum(default_conditions(cfg), [])
    conditions = [c for c in every_condition if c.name == args.condition]
    if not conditions:
        parser.error(f"--condition: no {args.condition!r}; there are {', '.join(c.name for c in every_condition)}")
    setup, force = held_out_rollouts(cfg, args.rollouts, args.duration, args.seed)
    start, rows, min_energy = time.perf_counter(), {}, {}
    for dtype in ("float32", "float64"):
        channel = channels[args.channel] if dtype == "float32" else cast(channels[args.channel], np.float64)
        row = evaluate({args.channel: channel}, conditions[:1], force, params, dataclasses.replace(setup, dtype=dtype),
                       progress=lambda m: print(m, flush=True))[0]
        rows[dtype], min_energy[dtype] = public(row), row["_min_energy"]
        print(f"{dtype}: position RMS {row['position_rms_m']:.4f} m, {row['share_passive']:.1%} passive, "
              f"min E {row['min_energy_J']:.3g} J", flush=True)
    floor = -passive_tolerance(1.0)                # −1 µJ
    below = np.flatnonzero(min_energy["float32"] < floor)
    worst = below[np.argsort(min_energy["float32"][below])][:10]
    print("rollouts below -1 µJ in float32 (worst 10): min E float32 / float64 [J]")
    for i in worst:
        print(f"  {i:4d}  {min_energy['float32'][i]: .3e}  {min_energy['float64'][i]: .3e}")
    write_results(args.out, {"run": args.run, "dataset": args.data or "paper preset", "channel": args.channel,
                             "pass_time_s": args.pass_time, "condition": args.condition, "rollouts": args.rollouts,
                             "duration_s": args.duration, "seed": args.seed, "load": os.getloadavg(),
                             "seconds": time.perf_counter() - start, "rows": rows,
                             "below_minus_1uJ_in_float32": [{"rollout": int(i), "float32_J": float(min_energy["float32"][i]),
                                                        "float64_J": float(min_energy["float64"][i])} for i in below],
                             "below_minus_1uJ_in_float64": int(np.sum(min_energy["float64"] < floor))})


if __name__ == "__main__":
    main()
