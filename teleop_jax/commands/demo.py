"""`teleop-jax demo`: the main job, the whole pipeline on the embedded small default.

Stages, each into its own subfolder of one run folder, with one `report.md` linking them:

1. responses: the paper preset simulated ideal (constant 0.1 s delay, no noise) and disturbed (the
   paper's delay jitter and band-limited noise) for a few operator inputs;
2. data: `generate --preset small`;
3. tune: a short Optuna study (SQLite file in the run folder) for the CNN-LSTM;
4. train: the stacked learned channel with the tuned parameters (`train --preset small`);
5. verify: `verify --quick` of that run (Lipschitz and passivity evidence, closed loop);
6. sweep: a `sweeps/small.toml` delay / noise sweep of the built-in channels;
7. paper: the paper's tables and figures from this run (`teleop-jax paper`).

A stage whose output is already complete is kept (rerun after a kill to resume); `--fresh` redoes all.
"""

from __future__ import annotations

from ..errors import UserError
from ..pipeline import STAGES, demo
from .generate import field_names_help


# the command's line in `teleop-jax --help`
HELP = "the main job on the embedded small default: a run folder with report and plots"


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help=HELP,
                       description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/demo", help="run folder")
    p.add_argument("--duration", type=float, default=20.0, help="simulated time per input of the responses stage [s]")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of every stage: the responses' jitter and noise, the dataset, the tuning study, "
                        "the learners and the verification's held-out inputs")
    p.add_argument("--stages", default=",".join(STAGES), metavar="A,B",
                   help=f"stages to run, in pipeline order (default all: {','.join(STAGES)})")
    p.add_argument("--tune-trials", type=int, default=2, help="complete Optuna trials of the short tuning study")
    p.add_argument("--learn-preset", default="small", choices=["small", "tiny"],
                   help="learner sizes for tune and train (tiny: seconds, for tests)")
    p.add_argument("--data-set", action="append", default=[], metavar="NAME=VALUE",
                   help="dataset config override, as generate --set (repeatable); names: " + field_names_help())
    p.add_argument("--sweep-config", default=None, metavar="FILE.toml",
                   help="sweep config (default: the shipped sweeps/small.toml, or its values if not found)")
    p.add_argument("--fresh", action="store_true", help="redo every stage, even finished ones")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..data.config import parse_overrides

    if args.tune_trials < 1:                     # here, not after the responses and data stages
        raise UserError(f"--tune-trials must be >= 1, got {args.tune_trials}")
    if not args.duration > 0:
        raise UserError(f"--duration must be > 0 s, got {args.duration:g}")
    demo(args.out, stages=[s.strip() for s in args.stages.split(",") if s.strip()], duration=args.duration,
         seed=args.seed, tune_trials=args.tune_trials, learn_preset=args.learn_preset,
         data_overrides=parse_overrides(args.data_set), sweep_config=args.sweep_config, fresh=args.fresh)
    return 0
