"""`teleop-jax train`: fit the stacked learned channel on a dataset and write a run folder."""

from __future__ import annotations

from .. import recipes
from ..errors import UserError
from ..pipeline import train


# the command's line in `teleop-jax --help`
HELP = "fit the learned channel (network-causal by default) on a dataset"


def add_parser(sub) -> None:
    p = sub.add_parser("train", help=HELP,
                       description="Fit the learned channel and write a run folder (models, metrics.json, "
                                   "metrics.md). Recipe 'causal' (default): two sides fed by the delay lines, each "
                                   "an exact modified-wave part plus residual members (linear, Prophet-LSTM, "
                                   "LSTM-KMeans-RF, CNN-LSTM, streaming, trained in sequence mode over every sample) "
                                   "combined as chosen on the validation slice. Recipe 'paper': the paper's offline "
                                   "regression from both ports' current windows (not network-causal), 5 contiguous "
                                   "folds + refit, XGBoost meta-learner. See docs/learn.md.")
    p.add_argument("--recipe", default="causal", choices=["causal", "paper"],
                   help="causal (a channel each side of which knows only what has arrived) or paper "
                        "(reproduces the paper's Tables 2 and 3; reads the remote port's current sample)")
    p.add_argument("--data", required=True, metavar="PATH.h5", help="dataset written by `teleop-jax generate`")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder to write (new or empty)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder (once the new one is done)")
    p.add_argument("--preset", default="small", choices=["small", "paper", "tiny"],
                   help="learner configs: small (minutes on 2 cores), paper (Table 4), tiny (tests)")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="parameter overrides (JSON or TOML, e.g. the best parameters written by `tune`)")
    p.add_argument("--learners", default=None, metavar="A,B",
                   help="subset of prophet_lstm,lstm_kmeans_rf,cnn_lstm (default: all three)")
    p.add_argument("--folds", type=int, default=5, help="contiguous folds for the out-of-fold predictions")
    p.add_argument("--gap", type=int, default=None,
                   help="paper recipe: rows dropped either side of a held-out fold (default ceil(window / stride) - 1: "
                        "no shared sample); causal recipe: always the side's window of steps")
    p.add_argument("--window", type=int, default=None,
                   help="paper recipe: window length; causal recipe: the test windows whose last samples are scored "
                        "(default: the dataset's)")
    p.add_argument("--stride", type=int, default=None, help="window stride (default: the dataset's)")
    p.add_argument("--seed", type=int, default=0, help="seed of every learner")
    p.add_argument("--deploy", default="default", metavar="FILE|off",
                   help="causal recipe: after the fit, deploy the run (`teleop-jax deploy`: fine-tuning inside the "
                        "controller, then the residual kept only where it beats its analytic part on held-out "
                        "rollouts) with the settings of FILE; 'default': configs/deploy.toml's; 'off': the fit alone")
    p.add_argument("--quiet", action="store_true", help="no progress bars and no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    learners = None if args.learners is None else [s.strip() for s in args.learners.split(",") if s.strip()]
    if learners is not None and not learners:
        raise UserError("--learners names no learner")
    result = train(args.data, args.out, recipe=args.recipe, preset=args.preset, params=args.params, learners=learners,
                   folds=args.folds, gap=args.gap, window=args.window, stride=args.stride, seed=args.seed,
                   overwrite=args.overwrite, quiet=args.quiet, deploy=args.deploy)
    if not args.quiet:
        print(f"wrote {args.out}: {recipes.named(args.recipe).summary(result)}")
    return 0
