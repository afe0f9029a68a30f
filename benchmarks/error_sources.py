"""Where the tracking error under the training disturbance comes from.

    python benchmarks/error_sources.py [--run RUN] [--data PATH.h5] [--rollouts 32] [--duration 10]
        [--trust FULL NONE | --trust off] [--pass-time S] [--env-stiffness K]

Takes the dataset's training disturbance apart (`verify.closed_loop.error_source_conditions`):
the ideal network, jitter only, noise only, the whole disturbance, and the whole disturbance with
the noise on one port only (M1 at the master, N2 at the slave). Every condition has the same
held-out operator inputs and the same draws, so a difference between two rows is that part's
effect alone. Channels: the modified wave channel, observed-wave (the wave law behind the
held-noise observer) and, with `--run`, the run's channel with and without the passivity
controller, and with `--pass-time` also behind the observer at that pass time inside the
controller (the deployment of `verify --observer`). With `--env-stiffness K` every condition is
in contact with K_e = K N/m (0.19 is `verify`'s contact): the ideal network's row is then what
each channel's position error in contact is without any disturbance, the floor that removing
the disturbance alone could reach.

Also, per channel, how much of the noise on M1 reaches the master's output N1 *in closed loop*:
the RMS of N1(whole disturbance) − N1(noise on N2 only) over the first `--records` rollouts,
beside the RMS of b·n_M1, what the modified wave law N1 = b·M1 + … passes on before the loop
reacts. The dataset's config (its delay, jitter, noise, plant) comes from `--data`, else the
`paper` preset. Writes benchmarks/results/error_sources.json and the tracking figure
benchmarks/results/error_sources.png (`--plot`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from common import data_config, write_results  # noqa: E402
from teleop_jax import registry  # noqa: E402
from teleop_jax.commands.verify import add_trust_argument, trust_of  # noqa: E402
from teleop_jax.evaluate import build_drive, evaluate, public, records_of  # noqa: E402
from teleop_jax.plotting.closed_loop import plot_tracking  # noqa: E402
from teleop_jax.sim import PassivityControlled, params_from_dict  # noqa: E402
from teleop_jax.sim.observer import in_the_loop  # noqa: E402
from teleop_jax.verify.closed_loop import (CONTACT_SUFFIX, OBSERVED, error_source_conditions,  # noqa: E402
                                          held_out_rollouts)


def noise_reaching_n1(channels, conditions, force, params, setup, n: int) -> dict:
    """Per channel: RMS of N1(whole disturbance) − N1(noise on N2 only) [N] over rollouts 0..n−1,
    and the RMS of b·n_M1 on the same rollouts (what the wave law's local term carries)."""
    whole, n2_only = (next(c for c in conditions if c.name.removesuffix(CONTACT_SUFFIX) == name)
                      for name in ("training disturbance", "training disturbance, noise on N2 only"))
    indices = list(range(n))
    a = records_of(channels, whole, force, params, setup, indices, record=("N1",))
    b = records_of(channels, n2_only, force, params, setup, indices, record=("N1",))
    # The draws of a rollout depend on its place in the batch: build the whole batch's drive, as records_of does.
    noise = np.asarray(build_drive(jnp.asarray(force, jnp.float32), [whole], setup).noise.values[:n, :, 0])
    out = {"b_times_noise_rms_N": float(params.b * np.sqrt(np.mean(noise ** 2)))}
    for label in channels:
        diff = np.asarray(a[label][0]["N1"], np.float64) - np.asarray(b[label][0]["N1"], np.float64)
        out[label] = float(np.sqrt(np.nanmean(diff ** 2)))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a trained run folder: its channel is measured beside the wave channel")
    parser.add_argument("--data", help="the dataset whose disturbance and plant to take apart (default: the paper preset)")
    parser.add_argument("--rollouts", type=int, default=32)
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per rollout")
    parser.add_argument("--records", type=int, default=8, help="rollouts recorded for the N1 noise figure")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pass-time", type=float,
                        help="also the run behind the held-noise observer at this pass time [s], inside the controller")
    parser.add_argument("--env-stiffness", type=float, default=0.0,
                        help="K_e [N/m] of every condition (0: free space; 0.19: verify's contact)")
    add_trust_argument(parser)
    parser.add_argument("--out", default="benchmarks/results/error_sources.json")
    parser.add_argument("--plot", default="benchmarks/results/error_sources.png", help="the tracking figure")
    args = parser.parse_args()
    trust = trust_of(args.trust)

    cfg = data_config(args.data)
    channels = {"modified-wave": registry.make("modified-wave"),
                "observed-wave": registry.make("observed-wave", noise_sample_time=cfg.noise_sample_time)}
    if args.run:
        from teleop_jax.recipes import channel_of_run
        learned = channel_of_run(args.run, cfg.dt)
        learned = learned.with_trust(trust)
        channels = {"learned": learned, "learned" + registry.PC_SUFFIX: PassivityControlled(learned), **channels}
        if args.pass_time is not None:
            observed = in_the_loop(learned, pass_time=args.pass_time, sample_time=cfg.noise_sample_time)
            channels = {OBSERVED + registry.PC_SUFFIX: observed, **channels}
    elif args.pass_time is not None:
        parser.error("--pass-time needs --run")
    conditions = error_source_conditions(cfg, args.env_stiffness)
    params = params_from_dict(dict(cfg.params))
    setup, force = held_out_rollouts(cfg, args.rollouts, args.duration, args.seed)
    start = time.perf_counter()
    rows = evaluate(channels, conditions, force, params, setup, progress=lambda m: print(m, flush=True))
    reaching = noise_reaching_n1(channels, conditions, force, params, setup, min(args.records, args.rollouts))
    seconds = time.perf_counter() - start

    print(f"\nposition RMS x_m − x_s [m] ({args.rollouts} held-out rollouts × {args.duration:g} s, same draws):")
    print(f"{'condition':42s}" + "".join(f"{label:>22s}" for label in channels))
    for i, c in enumerate(conditions):
        cells = [rows[j * len(conditions) + i] for j in range(len(channels))]
        print(f"{c.name:42s}" + "".join(f"{r['position_rms_m']:>12.4f} ({r['share_passive']:>4.0%} pass.)"
                                         for r in cells))
    print(f"\nnoise on M1 reaching N1 in closed loop, RMS [N] (b·n_M1: {reaching['b_times_noise_rms_N']:.1f} N): "
          + ", ".join(f"{label} {reaching[label]:.1f}" for label in channels))
    public_rows = [dict(public(r), condition=conditions[j % len(conditions)].name) for j, r in enumerate(rows)]
    where = f"contact, K_e = {args.env_stiffness:g} N/m" if args.env_stiffness else "free space"
    plot_tracking(public_rows, args.plot, title=f"Where the tracking error comes from ({where}): {args.rollouts} "
                                                f"held-out rollouts × {args.duration:g} s per condition, same draws")
    print(f"wrote {args.plot}")
    write_results(args.out, {
        "dataset": args.data or "paper preset", "run": args.run, "rollouts": args.rollouts, "duration_s": args.duration,
        "seed": args.seed, "trust": list(learned.trust) if args.run else None, "pass_time_s": args.pass_time,
        "env_stiffness": args.env_stiffness, "load": os.getloadavg(),
        "seconds": seconds,
        "conditions": [c.as_dict() for c in conditions],
        "rows": public_rows,
        "noise_reaching_N1_rms_N": reaching})


if __name__ == "__main__":
    main()
