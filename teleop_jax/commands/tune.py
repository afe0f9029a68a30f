"""`teleop-jax tune`: an Optuna TPE study of one base learner's hyperparameters, in a persistent storage.

``--trials N`` is the number of COMPLETE trials the study should hold: a rerun only runs what is
missing (`optuna.study.MaxTrialsCallback`); see `teleop_jax.ensemble.tuning` for the study, its
storage, pruning and the handling of killed workers.
"""

from __future__ import annotations

from pathlib import Path

from ..pipeline import tune



# the command's line in `teleop-jax --help`
HELP = "Optuna TPE study of one base learner's hyperparameters (resumable, shared)"


def add_parser(sub) -> None:
    from ..ensemble.tuning import TUNABLE

    p = sub.add_parser("tune", help=HELP,
                       description="Tune one base learner on validation RMSE with Optuna (TPE sampler, median "
                                   "pruner) in a persistent storage; rerun to continue, run several workers on one "
                                   "study to share it. Writes the best parameters for `train --params`.")
    p.add_argument("--data", required=True, metavar="PATH.h5", help="dataset written by `teleop-jax generate`")
    p.add_argument("--learner", required=True, choices=TUNABLE, help="base learner (member) to tune")
    p.add_argument("--recipe", default="causal", choices=["causal", "paper"],
                   help="causal (a member of the network-causal channel, scored on its validation RMSE on both "
                        "sides; pruned per epoch) or paper (a base learner of the paper's recipe)")
    p.add_argument("--trials", type=int, required=True, help="complete trials the study should hold in the end")
    p.add_argument("--storage", default=None, metavar="URL",
                   help="Optuna storage URL (default sqlite:///optuna.db in the --out folder, e.g. "
                        "sqlite:///RUN/optuna.db or postgresql://user@127.0.0.1:5432/db)")
    p.add_argument("--study", default=None, metavar="NAME", help="study name (default teleop-jax-LEARNER)")
    p.add_argument("--out", default=None, metavar="FILE.json",
                   help="best parameters, JSON or .toml (default best-LEARNER.json next to a SQLite storage, else here)")
    p.add_argument("--preset", default="small", choices=["small", "paper", "tiny"],
                   help="base configs (epochs, the knobs not tuned)")
    p.add_argument("--window", type=int, default=None, help="window length (default: the dataset's)")
    p.add_argument("--stride", type=int, default=None, help="window stride (default: the dataset's)")
    p.add_argument("--seed", type=int, default=None, help="TPE sampler seed (default: random)")
    p.add_argument("--heartbeat", type=int, default=30, metavar="S",
                   help="trial heartbeat interval in seconds (0: off); a trial silent for 4x this is stale")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)


def default_out(learner: str, storage: str | None) -> Path:
    """best-LEARNER.json next to a SQLite storage (default ./optuna.db), else here."""
    if storage is None or storage.startswith("sqlite:///"):
        db = Path(storage[len("sqlite:///"):]) if storage else Path("optuna.db")
        return db.parent / f"best-{learner}.json"
    return Path(f"best-{learner}.json")


def run(args) -> int:
    out = Path(args.out) if args.out is not None else default_out(args.learner, args.storage)
    body = tune(args.data, out, learner=args.learner, trials=args.trials, recipe=args.recipe, preset=args.preset,
                storage=args.storage, study=args.study, window=args.window, stride=args.stride, seed=args.seed,
                heartbeat=args.heartbeat, overwrite=args.overwrite, quiet=args.quiet)
    if not args.quiet:
        print(f"{body['complete_trials']} complete trial(s); best validation RMSE {body['value']:.5g} "
              f"(trial {body['trial']}); wrote {out} (use: teleop-jax train --params {out})")
    return 0
