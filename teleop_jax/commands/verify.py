"""`teleop-jax verify RUN`: Lipschitz and passivity evidence for a run, and its stack in the closed loop."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import UserError
from ..io.atomic import write_text
from ..pipeline import QUICK_DURATION_S, QUICK_ROLLOUTS, passive_shares_line, verify
from ..recipes.suite import DEFAULTS, SIZES
from . import settings


# the command's line in `teleop-jax --help`
HELP = "Lipschitz / passivity evidence of a training run, and its stack in the loop"


# What `--config FILE` ([verify]) and `--set KEY=VALUE` set: {key: (what it is[, type])}. The
# defaults are the table [verify] of teleop_jax/verify/default.toml (a key missing there is unset).
_HELP = {
    "rollouts": (f"closed-loop rollouts under the training disturbance (with --quick also in contact); "
                 f"unset: {QUICK_ROLLOUTS} with --quick, {SIZES['main_rollouts']} for a causal run, "
                 f"{SIZES['paper_rollouts']} for a paper-recipe run", int),
    "duration": (f"their length in s; unset: {QUICK_DURATION_S:g} with --quick, {SIZES['main_duration_s']:g} for a "
                 "causal run, the dataset's trajectory length for a paper-recipe run", float),
    "extra_rollouts": ("rollouts per other condition (contact, ideal network, twice the delay, ten times the "
                       "noise, operator impedance, contact with it, stiff contact on the designed gains); "
                       f"unset: {SIZES['extra_rollouts']} for a causal run (not run with --quick)", int),
    "extra_duration": (f"their length in s; unset: {SIZES['extra_duration_s']:g}", float),
    "trust": ("a causal run's residual trusted up to FULL standard deviations of the training lateness above "
              "its mean, fading to none at NONE: [FULL, NONE], or \"off\" (everywhere); unset: the run's own",),
    "observer": ("also run the channel behind the held-noise observer, and observed-wave, each with and "
                 "without the controller (docs/channels.md)",),
    "observer_pass_time": ("the run's channel's pass time behind the observer in s (implies observer), or "
                           "\"auto\": of 0, 0.01, 0.02, 0.05 and 0.1 s the one whose worst rollout tracks "
                           "best inside the controller, on up to 64 rollouts of seed SEED + 1",),
    "packet_period": ("the packet-loss conditions' packets: one every this many steps each way (the dataset "
                      "config's key)", int),
    "loss": ("their loss rates, one closed-loop condition (at the extra size) per rate, [] for none",),
    "burst": ("their mean burst length in packets (Gilbert-Elliott; 0: Bernoulli losses)", float),
}


def _settings() -> dict:
    """{key: (default, what it is[, type])} for `settings`: the defaults from default.toml."""
    defaults = DEFAULTS["verify"]
    unknown = sorted(set(defaults) - set(_HELP))
    if unknown:
        raise RuntimeError(f"teleop_jax/verify/default.toml [verify]: unknown setting(s) {unknown}")
    return {key: (defaults.get(key),) + about for key, about in _HELP.items()}


SETTINGS = _settings()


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
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling and of the held-out inputs")
    settings.add_arguments(p, "verify", SETTINGS)
    p.add_argument("--overwrite", action="store_true", help="replace an existing verify.json / verify.md in --out")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def add_trust_argument(p) -> None:
    """The `--trust` flag of the benchmark scripts that evaluate a run with another range (verify: `--set trust=...`)."""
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
    if not isinstance(values, (list, tuple)):
        values = [values]
    if values == ["off"]:
        return ()
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    if not numbers or len(values) != 2 or not 0 <= values[0] < values[1]:
        raise UserError(f"trust takes two numbers 0 <= FULL < NONE (standard deviations of the training lateness) "
                        f"or the word off, got {' '.join(f'{v:g}' if isinstance(v, float) else str(v) for v in values)}")
    return tuple(float(v) for v in values)


def networks_of(packet_period, loss, burst, name: str) -> list:
    """The packet networks of the settings ``packet_period``, ``loss`` (a list of rates, or one) and
    ``burst`` (`data.config.network_of`, the dataset config's keys): one per loss rate."""
    from ..data.config import network_of

    rates = loss if isinstance(loss, (list, tuple)) else [loss]
    if any(isinstance(r, bool) or not isinstance(r, (int, float)) for r in rates):
        raise UserError(f"{name} setting loss is a list of loss rates, got {loss!r}")
    try:
        return [network_of(packet_period, float(r), float(burst)) for r in rates]
    except UserError as err:
        raise UserError(f"{name} settings packet_period, loss, burst: {err}") from None


def run(args) -> int:
    resolved = settings.resolve(args, "verify", SETTINGS)
    trust = args.trust
    result = verify(args.run_dir, data=args.data, out=args.out, quick=args.quick, rollouts=args.rollouts,
                    duration=args.duration, extra_rollouts=args.extra_rollouts, extra_duration=args.extra_duration,
                    seed=args.seed, trust=trust_of(["off"] if trust == "off" else trust),
                    observer=args.observer or args.observer_pass_time is not None,
                    observer_pass_time=args.observer_pass_time,
                    networks=networks_of(args.packet_period, args.loss, args.burst, "verify"),
                    overwrite=args.overwrite,
                    quiet=args.quiet)
    out = Path(args.out) if args.out else Path(args.run_dir)
    write_text(out / "verify.toml", settings.to_toml("verify", resolved))     # how this report was made
    if not args.quiet:
        print(f"wrote {out / 'verify.json'} and verify.md in {result['seconds']:.1f} s")
        if result.get("recipe") != "causal":
            L, ratio = result["paper_metrics"]["lipschitz_estimate"], result["paper_metrics"]["passivity_ratio"]
            print(f"paper's metrics: Avg. Lipschitz {L['avg']:.4g} (sampled: a lower bound); passivity ratio "
                  f"{100 * ratio['value']:.1f} % (share of samples with |y| <= |u|, not passivity)")
        print(passive_shares_line(result))
    return 0
