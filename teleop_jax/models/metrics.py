"""Regression metrics per output (the paper's Tables 2 and 3): RMSE, MAE, MSE, R².

`evaluate` reports them in physical units and on standardised targets (z-scored with the
training scaler's mean and standard deviation). The paper's percentages read as
100 × the standardised RMSE / MAE / MSE, and 100 × R² (R² is the same in both units: it is
invariant to a per-output affine map).
"""

from __future__ import annotations

import numpy as np

from teleop_jax.data.windows import Scaler
from teleop_jax.errors import UserError

DEFAULT_NAMES = ("N1", "M2")


def _pair(y_true, y_pred):
    y_true = np.asarray(y_true, np.float64)
    y_pred = np.asarray(y_pred, np.float64)
    if y_true.ndim == 1:
        y_true = y_true[:, None]
    if y_pred.ndim == 1:
        y_pred = y_pred[:, None]
    if y_true.shape != y_pred.shape or y_true.ndim != 2:
        raise UserError(f"y_true {y_true.shape} and y_pred {y_pred.shape} must both be (n, outputs)")
    if y_true.shape[0] == 0:
        raise UserError("no rows to score")
    for name, a in (("y_true", y_true), ("y_pred", y_pred)):
        if not np.isfinite(a).all():
            raise UserError(f"{name} holds non-finite values")
    return y_true, y_pred


def per_output(y_true, y_pred, names=DEFAULT_NAMES) -> dict:
    """{name: {"rmse", "mae", "mse", "r2"}} per output column. R² = 1 − SS_res / SS_tot (NaN for
    a constant target)."""
    y_true, y_pred = _pair(y_true, y_pred)
    names = list(names)[: y_true.shape[1]] + [f"y{i}" for i in range(len(names), y_true.shape[1])]
    err = y_pred - y_true
    mse = np.mean(err ** 2, axis=0)
    ss_tot = np.sum((y_true - y_true.mean(axis=0)) ** 2, axis=0)
    ss_res = np.sum(err ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)
    return {name: {"rmse": float(np.sqrt(mse[i])), "mae": float(np.mean(np.abs(err[:, i]))), "mse": float(mse[i]),
                   "r2": float(r2[i])} for i, name in enumerate(names)}


def evaluate(y_true, y_pred, *, mean, scale, names=DEFAULT_NAMES, standardised_input: bool = False) -> dict:
    """Metrics in physical units and on standardised targets.

    `mean` and `scale` are the target scaler's per-output mean and standard deviation. By default
    y_true / y_pred are physical; with `standardised_input` they are z-scores (the learners'
    units when the pipeline scaled the targets)."""
    y_true, y_pred = _pair(y_true, y_pred)
    mean = np.asarray(mean, np.float64).reshape(-1)
    scale = np.asarray(scale, np.float64).reshape(-1)
    if mean.shape != (y_true.shape[1],) or scale.shape != (y_true.shape[1],):
        raise UserError(f"mean and scale need one value per output ({y_true.shape[1]})")
    if not (scale > 0).all():
        raise UserError("scale must be positive")
    scaler = Scaler(mean, scale)
    if standardised_input:
        z_true, z_pred = y_true, y_pred
        y_true, y_pred = scaler.inverse(y_true), scaler.inverse(y_pred)
    else:
        z_true, z_pred = scaler.transform(y_true), scaler.transform(y_pred)
    return {"physical": per_output(y_true, y_pred, names), "standardised": per_output(z_true, z_pred, names)}


def block_bootstrap_r2(y_true, y_preds: dict, block: int, *, n_boot: int = 1000, seed: int = 0, level: float = 0.95,
                       names=DEFAULT_NAMES) -> dict:
    """Percentile intervals of R² per model and output by a moving-block bootstrap over the rows
    (in time order): each resample joins ceil(n / block) blocks of `block` consecutive rows, drawn
    with replacement from the n − block + 1 starts, so that the error's correlation in time stays in
    each block. Every model is scored on the same resamples (the intervals are paired), with a fixed
    `seed`. Returns {model: {output: [low, high]}}."""
    y = np.asarray(y_true, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    n = y.shape[0]
    if n < 2:
        raise UserError("a bootstrap interval needs at least 2 rows")
    names = list(names)[: y.shape[1]] + [f"y{i}" for i in range(len(names), y.shape[1])]
    length = int(min(max(int(block), 1), n))
    starts = np.random.default_rng(seed).integers(0, n - length + 1, size=(n_boot, -(-n // length)))
    total = starts.shape[1] * length

    def block_sums(x):                                   # (n − length + 1, outputs): the sum of each block
        c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
        return (c[length:] - c[:-length])[starts].sum(axis=1)        # (n_boot, outputs) per resample

    s_y, s_yy = block_sums(y), block_sums(y * y)
    ss_tot = s_yy - s_y * s_y / total
    tail = 100 * (1 - level) / 2
    out = {}
    for model, pred in y_preds.items():
        p = np.asarray(pred, np.float64)
        p = p[:, None] if p.ndim == 1 else p
        with np.errstate(divide="ignore", invalid="ignore"):
            r2 = 1.0 - block_sums((p - y) ** 2) / ss_tot
        lo, hi = np.nanpercentile(r2, [tail, 100 - tail], axis=0)
        out[model] = {name: [float(lo[i]), float(hi[i])] for i, name in enumerate(names)}
    return out
