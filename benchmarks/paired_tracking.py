"""Is the learned channel's tracking different from the wave channel's, beyond the sampling noise?

    python benchmarks/paired_tracking.py --run RUN --data paper.h5 [--rollouts 128] [--duration 10] [--seed 1]
        [--trust FULL NONE | --trust off]

The learned channel inside the passivity controller and the modified wave channel on the same
held-out rollouts (verify's force and draw seeds, offset by `--seed`; seed 0 gives verify's own
rollouts), under the training disturbance, the ideal network, twice the delay and ten times the
noise. Per condition: both pooled position RMS, their ratio, and the paired difference of the
per-rollout mean squares (learned − wave) with its standard error: the pooled RMS² is the mean of
the per-rollout mean squares (every rollout has the same number of steps), so a difference of
more than about two standard errors is not sampling noise. Writes benchmarks/results/paired_tracking.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

import numpy as np  # noqa: E402

from common import write_results  # noqa: E402
from teleop_jax import registry  # noqa: E402
from teleop_jax.commands.verify import add_trust_argument, trust_of  # noqa: E402
from teleop_jax.data.dataset import load_dataset  # noqa: E402
from teleop_jax.evaluate import evaluate  # noqa: E402
from teleop_jax.recipes import channel_of_run  # noqa: E402
from teleop_jax.sim import PassivityControlled, params_from_dict  # noqa: E402
from teleop_jax.verify.closed_loop import default_conditions, held_out_rollouts  # noqa: E402

COMPARED = ("training disturbance", "ideal network", "twice the delay", "ten times the noise")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a network-causal run folder")
    parser.add_argument("--data", required=True, help="its dataset (the disturbance and plant)")
    parser.add_argument("--rollouts", type=int, default=128)
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per rollout")
    parser.add_argument("--seed", type=int, default=1, help="offset of verify's seeds (0: verify's own rollouts)")
    add_trust_argument(parser)
    parser.add_argument("--out", default="benchmarks/results/paired_tracking.json")
    args = parser.parse_args()
    trust = trust_of(args.trust)

    cfg = load_dataset(args.data, verify=False, signals=()).config
    main_conditions, extra = default_conditions(cfg)
    conditions = [c for c in main_conditions + extra if c.name in COMPARED]
    learned = channel_of_run(args.run, cfg.dt)
    learned = learned.with_trust(trust)
    channels = {"learned" + registry.PC_SUFFIX: PassivityControlled(learned), "modified-wave": registry.make("modified-wave")}
    setup, force = held_out_rollouts(cfg, args.rollouts, args.duration, args.seed)
    start = time.perf_counter()
    rows = evaluate(channels, conditions, force, params_from_dict(dict(cfg.params)), setup,
                    progress=lambda m: print(m, flush=True))
    results = []
    for i, c in enumerate(conditions):
        a, b = rows[i], rows[len(conditions) + i]
        diff = a["_position_rms"] ** 2 - b["_position_rms"] ** 2
        results.append(dict(condition=c.name, learned_pc_position_rms_m=a["position_rms_m"],
                            wave_position_rms_m=b["position_rms_m"], ratio=a["position_rms_m"] / b["position_rms_m"],
                            mean_square_difference_m2=float(diff.mean()),
                            standard_error_m2=float(diff.std(ddof=1) / np.sqrt(diff.size)),
                            share_rollouts_learned_worse=float(np.mean(diff > 0)),
                            learned_pc_share_passive=a["share_passive"]))
        r = results[-1]
        print(f"{c.name:22s} learned + PC {r['learned_pc_position_rms_m']:.4f} m, wave {r['wave_position_rms_m']:.4f} m, "
              f"ratio {r['ratio']:.4f}; paired mean-square difference {r['mean_square_difference_m2']:+.4f} ± "
              f"{r['standard_error_m2']:.4f} m² (SE); learned worse in {r['share_rollouts_learned_worse']:.0%} of rollouts")
    write_results(args.out, dict(run=args.run, dataset=args.data, rollouts=args.rollouts, duration_s=args.duration,
                                 seed=args.seed, trust=list(learned.trust), seconds=time.perf_counter() - start,
                                 load=os.getloadavg(), results=results))


if __name__ == "__main__":
    main()
