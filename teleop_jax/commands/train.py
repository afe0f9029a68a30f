"""`teleop-jax train`: fit the stacked learned channel on a dataset and write a run folder."""

from __future__ import annotations

from ..errors import UserError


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
    p.add_argument("--quiet", action="store_true", help="no progress bars and no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..ensemble import run as runlib
    from ..pipeline import train

    learners = None if args.learners is None else [s.strip() for s in args.learners.split(",") if s.strip()]
    if learners is not None and not learners:
        raise UserError("--learners names no learner")
    result = train(args.data, args.out, recipe=args.recipe, preset=args.preset, params=args.params, learners=learners,
                   folds=args.folds, gap=args.gap, window=args.window, stride=args.stride, seed=args.seed,
                   overwrite=args.overwrite, quiet=args.quiet)
    if not args.quiet and args.recipe == "causal":
        m = result["test"]["metrics"]
        r2 = lambda k: "/".join(f"{m[k]['standardised'][o]['r2']:.4f}" for o in ("N1", "M2"))  # noqa: E731
        print(f"wrote {args.out}: test R² (N1/M2) stack {r2('stack')}, linear {r2('linear')}, analytic part "
              f"{r2('analytic')}, wave channel {r2('wave')}; trained in {result['train_s']:.1f} s")
    elif not args.quiet:
        m = result["test"]["metrics"]
        r2 = lambda k: "/".join(f"{m[k]['standardised'][o]['r2']:.4f}" for o in runlib.OUTPUT_NAMES)  # noqa: E731
        names = [n for n in m if n not in ("stack", "ridge_baseline", "wave_baseline")]
        print(f"wrote {args.out}: test R² (N1/M2) stack {r2('stack')}, " + ", ".join(f"{n} {r2(n)}" for n in names)
              + f", ridge {r2('ridge_baseline')}, wave channel {r2('wave_baseline')}; "
              f"trained in {result['train_s']['total']:.1f} s")
    return 0
