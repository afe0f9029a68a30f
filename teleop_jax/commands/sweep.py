"""`teleop-jax sweep CONFIG`: a grid of delay, jitter, noise and stiffness, channels side by side."""

from __future__ import annotations

from ..pipeline import sweep


# the command's line in `teleop-jax --help`
HELP = "sweep delay / jitter / noise / stiffness over the channels, with resume"


def add_parser(sub) -> None:
    p = sub.add_parser("sweep", help=HELP,
                       description=__doc__.splitlines()[0] + " A rerun with the same config keeps the finished "
                                   "(channel, stiffness) groups in OUT/groups.")
    p.add_argument("config", help="a sweep TOML file (see sweeps/small.toml and sweeps/README.md for its keys)")
    p.add_argument("--out", default="runs/sweep", help="output folder")
    p.add_argument("--fresh", action="store_true", help="ignore finished groups of an earlier run")
    p.set_defaults(func=run)


def run(args) -> int:
    sweep(args.config, args.out, fresh=args.fresh)
    return 0
