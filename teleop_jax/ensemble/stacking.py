"""Stacking (Algorithms 4 and 5): out-of-fold meta-features, refit base learners, XGBoost meta-learner.

Rows are windows in time order (the fit part of the timeline). Folds are K contiguous,
time-ordered bands of rows (`contiguous_folds`). For each base learner, one `fit_members` call
trains K + 1 members — member k on every row outside fold k (and outside `gap` rows either side
of it), member K on every row (the refit of Algorithm 4's last line) — so each network trains
its K fold models and its refit as one vmapped program. Fold model k predicts fold k's rows: the
out-of-fold predictions, (n, 2) per learner, side by side form the meta-features (n, 2 L). The
XGBoost meta-learner maps them to (N1, M2). `predict_stack` sends new windows through the refit
learners, then the meta-learner (Algorithm 5).

Overlapping windows. With stride-1 windows of length w, rows i and i + w − 1 share an input
sample; a fold model trained on rows just outside fold k has seen inputs of fold k's first and
last windows (and the targets of neighbouring rows are one sample apart). `gap` drops that many
rows either side of the held-out fold from the fold's training rows; ``gap = ceil(w / stride) − 1``
makes fold models share no sample with their held-out rows. The paper does not say; the default
0 is plain K-fold, as Algorithm 4 is written.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from teleop_jax.errors import UserError
from teleop_jax.models import checks
from teleop_jax.models.config import N_INPUTS, N_OUTPUTS, MetaConfig
from teleop_jax.models.learners import LEARNERS, fit_times, predict_times
from teleop_jax.models.metrics import evaluate

DEFAULT_LEARNERS = ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm")


@dataclasses.dataclass(frozen=True)
class StackConfig:
    n_folds: int = 5
    gap: int = 0                   # rows dropped either side of a held-out fold (see module doc)
    dt: float = 1.0                # seconds per row when no times are given (Prophet's clock)
    meta: MetaConfig = MetaConfig()

    def __post_init__(self):
        if not (isinstance(self.n_folds, int) and self.n_folds >= 2):
            raise UserError(f"n_folds must be an integer >= 2, got {self.n_folds!r}")
        if not (isinstance(self.gap, int) and self.gap >= 0):
            raise UserError(f"gap must be an integer >= 0, got {self.gap!r}")


@dataclasses.dataclass
class StackedModel:
    learner_names: tuple
    base_models: dict              # name -> refit model (trained on every training row)
    meta: object                   # xgboost.XGBRegressor
    oof: np.ndarray                # (n, 2 L) out-of-fold meta-features the meta-learner was fit on
    fold_of: np.ndarray            # (n,) fold of each training row
    t_end: float                   # last time seen in fit (for predictions without t)
    dt: float
    window: int
    timings: dict                  # seconds: per learner (K folds + refit), OOF predictions, meta
    fold_models: dict | None = None

    def feature_names(self):
        return [f"{name}:{out}" for name in self.learner_names for out in ("N1", "M2")]


def timeline_times(windows, n_samples: int, window: int, dt: float) -> np.ndarray:
    """Times (s) of each window's last sample on the timeline of trajectories laid end to end,
    from the data pipeline's (trajectory, start) window index pairs: Prophet's clock for `t`."""
    windows = np.asarray(windows, np.int64)
    if windows.ndim != 2 or windows.shape[1] != 2:
        raise UserError(f"windows must be (n, 2) (trajectory, start) pairs, got shape {windows.shape}")
    return ((windows[:, 0] * n_samples + windows[:, 1] + window - 1) * float(dt)).astype(np.float64)


def contiguous_folds(n: int, n_folds: int, gap: int = 0):
    """K contiguous time-ordered folds of n rows: fold_of (n,) int, train_masks (K, n) bool with
    train_masks[k] False on fold k and on `gap` rows either side of it."""
    if n_folds < 2:
        raise UserError(f"need at least 2 folds, got {n_folds}")
    if n < n_folds:
        raise UserError(f"{n} rows cannot make {n_folds} folds")
    edges = np.linspace(0, n, n_folds + 1).round().astype(np.int64)
    fold_of = np.repeat(np.arange(n_folds), np.diff(edges))
    rows = np.arange(n)
    masks = np.stack([(rows < edges[k] - gap) | (rows >= edges[k + 1] + gap) for k in range(n_folds)])
    empty = np.flatnonzero(~masks.any(axis=1))
    if empty.size:
        raise UserError(f"fold(s) {empty.tolist()} leave no training row (n={n}, folds={n_folds}, gap={gap})")
    return fold_of, masks


def meta_regressor(cfg: MetaConfig):
    """The XGBoost regressor of `cfg` (the paper's meta-learner; the causal recipe's combination and
    its gradient-boosted member use it too)."""
    from xgboost import XGBRegressor

    return XGBRegressor(n_estimators=cfg.n_estimators, learning_rate=cfg.learning_rate, max_depth=cfg.max_depth,
                        subsample=cfg.subsample, tree_method=cfg.tree_method, n_jobs=cfg.n_jobs,
                        random_state=cfg.random_state)


def fit_stack(X, y, X_val, y_val, learner_configs: dict | None = None, config: StackConfig | None = None, *,
              learners=DEFAULT_LEARNERS, t=None, t_val=None, keep_fold_models: bool = False,
              registry=None, progress=None) -> StackedModel:
    """Algorithm 4 then the meta-learner's fit. X (n, w, 3) training windows in time order, y (n, 2);
    X_val / y_val the validation slice (early stopping of every network). `learner_configs` maps a
    learner name to its config (missing: the Table 4 defaults). `registry` maps names to learners
    (default `LEARNERS`; tests pass stand-ins). `progress(message)` is called per stage."""
    config = config or StackConfig()
    learner_configs = dict(learner_configs or {})
    registry = LEARNERS if registry is None else registry
    X = checks.windows(X, "X", n_channels=N_INPUTS)
    y = checks.targets(y, X.shape[0], "y", n_outputs=N_OUTPUTS)
    X_val = checks.windows(X_val, "X_val", n_channels=N_INPUTS, window=X.shape[1], window_of="X has windows of")
    y_val = checks.targets(y_val, X_val.shape[0], "y_val", n_outputs=N_OUTPUTS)
    unknown = [name for name in learners if name not in registry]
    if unknown or not learners:
        raise UserError(f"unknown learner(s) {unknown}; known: {sorted(registry)}")
    n, n_val, K = X.shape[0], X_val.shape[0], config.n_folds
    t, t_val = fit_times(t, t_val, n, n_val, config.dt)
    fold_of, masks = contiguous_folds(n, K, config.gap)
    members = np.concatenate([masks, np.ones((1, n), bool)])
    say = progress or (lambda message: None)

    oof = np.full((n, N_OUTPUTS * len(learners)), np.nan, np.float32)
    base, folds, timings = {}, {}, {}
    for j, name in enumerate(learners):
        learner = registry[name]
        say(f"{name}: {K} folds + refit")
        start = time.perf_counter()
        models = learner.fit_members(X, y, members, X_val, y_val, learner_configs.get(name), t=t, t_val=t_val)
        timings[f"{name}.fit"] = time.perf_counter() - start
        start = time.perf_counter()
        for k in range(K):
            rows = fold_of == k
            oof[rows, N_OUTPUTS * j:N_OUTPUTS * (j + 1)] = learner.predict(models[k], X[rows], t=t[rows])
        timings[f"{name}.oof_predict"] = time.perf_counter() - start
        base[name] = models[K]
        if keep_fold_models:
            folds[name] = models[:K]
    if not np.isfinite(oof).all():
        raise RuntimeError("a base learner returned non-finite out-of-fold predictions")
    say("meta-learner")
    start = time.perf_counter()
    meta = meta_regressor(config.meta).fit(oof, y)
    timings["meta.fit"] = time.perf_counter() - start
    return StackedModel(tuple(learners), base, meta, oof, fold_of, float(max(t.max(), t_val.max())), config.dt,
                        X.shape[1], timings, folds if keep_fold_models else None)


def meta_features(model: StackedModel, X, t=None, registry=None) -> np.ndarray:
    """(n, 2 L) predictions of the refit base learners, the meta-learner's inputs."""
    registry = LEARNERS if registry is None else registry
    X = checks.windows(X, "X", n_channels=N_INPUTS, window=model.window)
    t = predict_times(model, X.shape[0], t)
    return np.concatenate([registry[name].predict(model.base_models[name], X, t=t) for name in model.learner_names],
                          axis=1).astype(np.float32)


def predict_stack(model: StackedModel, X, t=None, registry=None, *, return_base: bool = False):
    """Algorithm 5: refit base learners → meta-features → XGBoost → (n, 2). With `return_base`,
    also the meta-features (n, 2 L)."""
    feats = meta_features(model, X, t, registry)
    out = np.asarray(model.meta.predict(feats), np.float32).reshape(-1, N_OUTPUTS)
    return (out, feats) if return_base else out


def score_stack(model: StackedModel, X, y, *, mean, scale, standardised_input: bool = True, t=None,
                registry=None) -> dict:
    """Tables 2 and 3 for one split, the one scorer (`teleop-jax train` and `predict` use it through
    `ensemble.run.score`): metrics (physical and standardised) of every refit base learner and of the
    stacked predictor, and the inference seconds of each learner, of the meta-learner and of the
    whole stack. `mean` / `scale` are the target scaler's; y (and the predictions) are z-scores when
    `standardised_input` (the pipeline's default), physical otherwise.

    Returns {"metrics": {learner: ..., "stack": ...}, "inference_s": {learner: s, "meta": s,
    "stack": s}, "inference_per_window_s", "n_rows"}."""
    registry = LEARNERS if registry is None else registry
    X = checks.windows(X, "X", n_channels=N_INPUTS, window=model.window)
    y = checks.targets(y, X.shape[0], "y", n_outputs=N_OUTPUTS)
    t = predict_times(model, X.shape[0], t)
    score = lambda pred: evaluate(y, pred, mean=mean, scale=scale, standardised_input=standardised_input)  # noqa: E731
    metrics, inference, feats = {}, {}, []
    for name in model.learner_names:
        start = time.perf_counter()
        pred = registry[name].predict(model.base_models[name], X, t=t)
        inference[name] = time.perf_counter() - start
        feats.append(np.asarray(pred, np.float32))
        metrics[name] = score(pred)
    start = time.perf_counter()
    stacked = np.asarray(model.meta.predict(np.concatenate(feats, axis=1)), np.float32).reshape(-1, N_OUTPUTS)
    inference["meta"] = time.perf_counter() - start
    inference["stack"] = sum(inference.values())
    metrics["stack"] = score(stacked)
    n = X.shape[0]
    return {"metrics": metrics, "inference_s": inference, "inference_per_window_s": inference["stack"] / n,
            "n_rows": n}
