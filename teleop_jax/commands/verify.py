"""`teleop-jax verify RUN`: Lipschitz and passivity evidence for a run, and its stack in the closed loop."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import UserError
from ..pipeline import QUICK_DURATION_S, QUICK_ROLLOUTS


# the command's line in `teleop-jax --help`
HELP = "Lipschitz / passivity evidence of a training run, and its stack in the loop"


def add_parser(sub) -> None:
    p = sub.add_parser("verify", help=HELP,
                       description="Evidence about a trained channel of either recipe. Both: the paper's Lipschitz "
                                   "estimate (a lower bound) and passivity ratio (sample-wise non-expansiveness), "
                                   "Jacobian spectral norms by power iteration, and the closed loop: the run's "
                                   "channel as the simulator's channel on held-out operator inputs, beside the "
                                   "modified wave channel, each with and without the two-port passivity "
                                   "controller (integral passivity of every rollout, tracking). A causal run also "
                                   "gets the check that the loop runs the trained function and the latency of one "
                                   "loop step; a paper-recipe run (not network-causal) the check of its JAX "
                                   "rebuild against the libraries and ω(δ) of its trees. Writes verify.json, "
                                   "verify.md and PNG plots. See docs/verify.md.")
    p.add_argument("run_dir", metavar="RUN", help="run folder written by `teleop-jax train`")
    p.add_argument("--data", default=None, metavar="PATH.h5", help="dataset (default: the run's own, as recorded)")
    p.add_argument("--out", default=None, metavar="DIR", help="where the report goes (default: RUN)")
    p.add_argument("--quick", action="store_true",
                   help=f"subsample and shorten everything: {QUICK_ROLLOUTS} rollouts of {QUICK_DURATION_S:g} s per "
                        "condition, 2 conditions (free space and contact), fewer Jacobian windows (about a minute on 2 "
                        "cores, most of it compiling)")
    p.add_argument("--rollouts", type=int, default=None,
                   help="closed-loop rollouts under the training disturbance (with --quick: also in contact); "
                        f"default {QUICK_ROLLOUTS} with --quick, 1024 for a causal run, 16 for a paper-recipe run")
    p.add_argument("--duration", type=float, default=None,
                   help=f"their length in s (default {QUICK_DURATION_S:g} with --quick, 60 for a causal run, the "
                        "dataset's trajectory length for a paper-recipe run)")
    p.add_argument("--extra-rollouts", type=int, default=None,
                   help="rollouts per other condition (contact, ideal network, twice the delay, ten times the "
                        "noise, operator impedance, contact with it, stiff contact on the designed gains); "
                        "default 128 for a causal run (not run with --quick)")
    p.add_argument("--extra-duration", type=float, default=None, help="their length in s (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling and of the held-out inputs")
    add_trust_argument(p)
    p.add_argument("--observer", action="store_true",
                   help="also run the channel behind the held-noise observer, and the observed-wave channel, each "
                        "with and without the controller (docs/channels.md)")
    p.add_argument("--observer-pass-time", default=None, metavar="S|auto",
                   help="the run's channel's pass time behind the observer in s (implies --observer; default 0.1, "
                        "observed-wave's), or `auto`: of 0, 0.01, 0.02, 0.05 and 0.1 s the one whose worst "
                        "rollout tracks best for this channel inside the controller, on up to 64 rollouts of seed "
                        "SEED + 1, not those of the report")
    p.add_argument("--select-gains", action="store_true",
                   help="a network-causal run behind the observer: first choose how much of each side's learned "
                        "residual to deploy (factors 0, 0.5, 1 on its gain; 0 is the exact wave law) by the worst "
                        "rollout on the pass time's selection rollouts, then run every closed loop with it")
    p.add_argument("--overwrite", action="store_true", help="replace an existing verify.json / verify.md in --out")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def add_trust_argument(p) -> None:
    p.add_argument("--trust", nargs="+", default=None, metavar="Z", type=_trust_word,
                   help="a causal run's residual trusted up to FULL standard deviations of the training lateness "
                        "above its mean, fading to none at NONE (`--trust 3 4`, the default of new runs), or "
                        "`--trust off` (everywhere, as runs before the setting); default: the run's own")


def _trust_word(word: str):
    if word == "off":
        return word
    try:
        return float(word)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'off', got {word!r}") from None


def trust_of(values) -> tuple | None:
    """--trust's values as `CausalChannel.with_trust` takes them (None: the run's own)."""
    if values is None:
        return None
    if values == ["off"]:
        return ()
    if "off" in values or len(values) != 2 or not 0 <= values[0] < values[1]:
        raise UserError(f"--trust takes two numbers 0 <= FULL < NONE (standard deviations of the training lateness) "
                        f"or the word off, got {' '.join(f'{v:g}' if isinstance(v, float) else v for v in values)}")
    return tuple(values)


def run(args) -> int:
    from ..pipeline import passive_shares_line, verify

    result = verify(args.run_dir, data=args.data, out=args.out, quick=args.quick, rollouts=args.rollouts,
                    duration=args.duration, extra_rollouts=args.extra_rollouts, extra_duration=args.extra_duration,
                    seed=args.seed, trust=trust_of(args.trust),
                    observer=args.observer or args.observer_pass_time is not None,
                    observer_pass_time=args.observer_pass_time, select_gains=args.select_gains,
                    overwrite=args.overwrite,
                    quiet=args.quiet)
    if not args.quiet:
        out = Path(args.out) if args.out else Path(args.run_dir)
        print(f"wrote {out / 'verify.json'} and verify.md in {result['seconds']:.1f} s")
        if result.get("recipe") != "causal":
            L, ratio = result["paper_metrics"]["lipschitz_estimate"], result["paper_metrics"]["passivity_ratio"]
            print(f"paper's metrics: Avg. Lipschitz {L['avg']:.4g} (sampled: a lower bound); passivity ratio "
                  f"{100 * ratio['value']:.1f} % (share of samples with |y| <= |u|, not passivity)")
        print(passive_shares_line(result))
    return 0
