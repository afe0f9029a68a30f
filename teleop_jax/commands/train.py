"""`teleop-jax train`: fit the stacked learned channel on a dataset and write a run folder."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from ..errors import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="fit the stacked learned channel (K folds, refit, XGBoost meta) on a dataset",
                       description="Fit the three base learners (5 contiguous folds + refit each) and the XGBoost "
                                   "meta-learner, score them and the baselines on the test split, and write the "
                                   "models, metrics.json and metrics.md into a run folder. See docs/learn.md.")
    p.add_argument("--data", required=True, metavar="PATH.h5", help="dataset written by `teleop-jax generate`")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder to write (new or empty)")
    p.add_argument("--preset", default="small", choices=["small", "paper", "tiny"],
                   help="learner configs: small (minutes on 2 cores), paper (Table 4), tiny (tests)")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="parameter overrides (JSON or TOML, e.g. the best parameters written by `tune`)")
    p.add_argument("--learners", default=None, metavar="A,B",
                   help="subset of prophet_lstm,lstm_kmeans_rf,cnn_lstm (default: all three)")
    p.add_argument("--folds", type=int, default=5, help="contiguous folds for the out-of-fold meta-features")
    p.add_argument("--gap", type=int, default=None,
                   help="rows dropped either side of a held-out fold (default ceil(window / stride) - 1: no shared sample)")
    p.add_argument("--window", type=int, default=None, help="window length (default: the dataset's)")
    p.add_argument("--stride", type=int, default=None, help="window stride (default: the dataset's)")
    p.add_argument("--seed", type=int, default=0, help="seed of every learner")
    p.add_argument("--quiet", action="store_true", help="no progress bars and no summary")
    p.set_defaults(func=run)


class Progress:
    """tqdm bars: stages (learners + meta), epochs of each network program, out-of-fold folds."""

    def __init__(self, quiet: bool, n_stages: int):
        self.quiet = quiet
        self.stages = self._bar(total=n_stages, desc="stack", unit="stage", position=0)
        self.inner = None
        self.started = False

    def _bar(self, **kw):
        from tqdm.auto import tqdm

        return tqdm(disable=self.quiet, file=sys.stderr, leave=False, dynamic_ncols=True, **kw)

    def open(self, desc, total, unit):
        self.close_inner()
        self.inner = self._bar(total=total, desc=desc, unit=unit, position=1)
        return self.inner

    def close_inner(self):
        if self.inner is not None:
            self.inner.close()
            self.inner = None

    def epoch_hook(self, desc, max_epochs, n_members):
        state = {"bar": None}

        def hook(epoch, active, value=None):
            if state["bar"] is None or state["bar"] is not self.inner:
                state["bar"] = self.open(f"{desc} epochs ({n_members} members)", max_epochs, "epoch")
            if active and epoch + 1 > state["bar"].n:
                state["bar"].update(epoch + 1 - state["bar"].n)
        return hook

    def close(self):
        self.close_inner()
        self.stages.close()


def _registry(progress: Progress, configs: dict, n_folds: int):
    """The learners, wrapped so that training shows an epoch bar and out-of-fold prediction a fold bar."""
    from ..models import train as train_lib
    from ..models.learners import LEARNERS, Learner

    out = {}
    for name, learner in LEARNERS.items():
        def fit_members(X, y, masks, X_val, y_val, config=None, _name=name, _learner=learner, **kw):
            config = config or configs[_name]
            n_nets = masks.shape[0] * (2 if _name == "prophet_lstm" else 1)
            if progress.started:
                progress.stages.update(1)
            progress.started = True
            progress.stages.set_description(f"stack: {_name}")
            hook = progress.epoch_hook(_name, config.train.max_epochs, n_nets)
            with train_lib.epoch_progress(hook):
                models = _learner.fit_members(X, y, masks, X_val, y_val, config, **kw)
            progress.open(f"{_name} out-of-fold", n_folds, "fold")
            return models

        def predict(model, X, t=None, _learner=learner):
            pred = _learner.predict(model, X, t=t)
            if progress.inner is not None:
                progress.inner.update(1)
            return pred

        out[name] = Learner(name, fit_members, predict, learner.config_type)
    return out


def run(args) -> int:
    from .. import __version__
    from ..ensemble import run as runlib
    from ..ensemble.stacking import DEFAULT_LEARNERS, StackConfig, fit_stack
    from ..ensemble.artifacts import save_stack
    from ..io.atomic import atomic_dir, write_bytes, write_text
    from ..io.jsonfile import to_jsonable, write_json
    from ..models import presets

    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{out} exists and is not an empty folder; a run goes to a new or empty folder")
    learners = tuple(DEFAULT_LEARNERS if args.learners is None else [s.strip() for s in args.learners.split(",") if s.strip()])
    bad = [n for n in learners if n not in DEFAULT_LEARNERS]
    if bad or not learners:
        raise UserError(f"unknown learner(s) {bad}; choose from {', '.join(DEFAULT_LEARNERS)}")
    configs = presets.learner_configs(args.preset, args.seed)
    overrides = presets.read_params(args.params) if args.params else {}
    configs = presets.with_overrides(configs, overrides)
    stack_over = overrides.get("stack", {})

    ds, prep = runlib.load_data(args.data, args.window, args.stride)
    w, stride = prep.splits.window, prep.splits.stride
    gap = args.gap if args.gap is not None else max(0, math.ceil(w / stride) - 1)
    stack_cfg = StackConfig(n_folds=args.folds, gap=gap, dt=ds.config.sample_time, meta=configs["meta"])
    stack_cfg = presets.apply_overrides(stack_cfg, stack_over, "stack") if stack_over else stack_cfg
    scalers = runlib.Scalers.of(prep)
    fit = runlib.split(ds, prep, "fit", scalers)
    val = runlib.split(ds, prep, "validation", scalers)
    test = runlib.split(ds, prep, "test", scalers)
    if not args.quiet:
        print(f"data: {args.data}: fit {fit.X.shape[0]}, validation {val.X.shape[0]}, test {test.X.shape[0]} windows "
              f"of {w} (stride {stride}); {stack_cfg.n_folds} folds, gap {gap}; preset {args.preset}", file=sys.stderr)

    progress = Progress(args.quiet, len(learners) + 2)
    registry = _registry(progress, configs, stack_cfg.n_folds)

    def say(message):
        if message == "meta-learner":
            progress.stages.update(1)
            progress.stages.set_description("stack: meta-learner")

    start = time.perf_counter()
    try:
        stack = fit_stack(fit.X, fit.y, val.X, val.y, {n: configs[n] for n in learners}, stack_cfg, learners=learners,
                          t=fit.t, t_val=val.t, registry=registry, progress=say)
        progress.stages.update(1)
        progress.stages.set_description("stack: ridge baseline")
        t0 = time.perf_counter()
        ridge = runlib.fit_ridge(fit.X, fit.y)
        ridge_s = time.perf_counter() - t0
        progress.stages.set_description("stack: test scores")
        report = runlib.score(stack, test, scalers, ridge)
        progress.stages.update(1)
    finally:
        progress.close()
    total = time.perf_counter() - start
    train_s = {name: stack.timings[f"{name}.fit"] + stack.timings[f"{name}.oof_predict"] for name in learners}
    train_s.update(meta=stack.timings["meta.fit"], ridge_baseline=ridge_s, total=total)
    train_s["stack"] = sum(train_s[n] for n in learners) + train_s["meta"]

    ridge_data = runlib.ridge_bytes(*ridge)
    dataset = {"path": str(args.data), "content_hash": ds.meta["content_hash"], "window": w, "stride": stride,
               "sample_time": ds.config.sample_time, "rows": {"fit": int(fit.X.shape[0]),
                                                              "validation": int(val.X.shape[0]),
                                                              "test": int(test.X.shape[0])}}
    run_info = {"format": runlib.RUN_FORMAT, "version": runlib.RUN_VERSION, "teleop_jax": __version__,
                "preset": args.preset, "seed": args.seed, "learners": list(learners), "dataset": dataset,
                "scalers": scalers.to_dict(), "stack": presets.config_dict(stack_cfg),
                "configs": {n: presets.config_dict(configs[n]) for n in learners},
                "params_file": args.params, "overrides": overrides,
                "baselines_sha256": runlib._sha(ridge_data)}
    result = {"preset": args.preset, "dataset": dataset, "train_s": train_s, "stage_s": stack.timings,
              "test": report}
    # Written into a hidden sibling folder and renamed at the end: a killed run leaves no folder
    # that looks like a complete run.
    with atomic_dir(out) as partial:
        save_stack(stack, partial, extra={"run": run_info, "test_metrics": to_jsonable(report["metrics"])})
        write_bytes(partial / runlib.BASELINES, ridge_data)
        write_json(partial / runlib.METRICS_JSON, result)
        write_text(partial / runlib.METRICS_MD, runlib.markdown(result))
    if not args.quiet:
        m = report["metrics"]
        r2 = lambda k: "/".join(f"{m[k]['standardised'][o]['r2']:.4f}" for o in runlib.OUTPUT_NAMES)  # noqa: E731
        print(f"wrote {out}: test R² (N1/M2) stack {r2('stack')}, "
              + ", ".join(f"{n} {r2(n)}" for n in learners)
              + f", ridge {r2('ridge_baseline')}, wave channel {r2('wave_baseline')}; trained in {total:.1f} s")
    return 0
