"""Input validation shared by the learners: clear errors instead of NaN losses or shape crashes."""

from __future__ import annotations

import numpy as np

from teleop_jax.errors import UserError


def windows(x, name: str = "X", *, n_channels: int | None = None, window: int | None = None,
            min_window: int = 1, window_of: str = "the model was fit on windows of") -> np.ndarray:
    """(n, window, channels) finite float windows, as float32. `window`, when given, is the
    length they must have (`window_of` says where it comes from, for the error)."""
    x = np.asarray(x)
    if x.ndim != 3:
        raise UserError(f"{name} must be windows of shape (n, window, channels), got shape {x.shape}")
    if not np.issubdtype(x.dtype, np.number) or np.issubdtype(x.dtype, np.complexfloating):
        raise UserError(f"{name} must be real numbers, got dtype {x.dtype}")
    n, w, c = x.shape
    if n == 0:
        raise UserError(f"{name} holds no window")
    if n_channels is not None and c != n_channels:
        raise UserError(f"{name} must have {n_channels} channels (disturbed M1, N2, T_d) on its last axis, "
                        f"got {c} (shape {x.shape})")
    if window is not None and w != window:
        raise UserError(f"{name} has windows of {w} steps but {window_of} {window}")
    if w < min_window:
        raise UserError(f"{name} has windows of {w} steps; this model needs at least {min_window}")
    _finite(x, name)
    return x.astype(np.float32, copy=False)


def targets(y, n: int, name: str = "y", *, n_outputs: int | None = None) -> np.ndarray:
    """(n, outputs) finite float targets, as float32."""
    y = np.asarray(y)
    if y.ndim != 2:
        raise UserError(f"{name} must have shape (n, outputs), got {y.shape}")
    if y.shape[0] != n:
        raise UserError(f"{name} has {y.shape[0]} rows but its windows have {n}")
    if n_outputs is not None and y.shape[1] != n_outputs:
        raise UserError(f"{name} must have {n_outputs} outputs (ideal N1, M2), got {y.shape[1]}")
    _finite(y, name)
    return y.astype(np.float32, copy=False)


def times(t, n: int, name: str = "t") -> np.ndarray:
    t = np.asarray(t, np.float64)
    if t.shape != (n,):
        raise UserError(f"{name} must have shape ({n},), got {t.shape}")
    _finite(t, name)
    return t


def masks(m, n: int, name: str = "train_masks") -> np.ndarray:
    m = np.asarray(m)
    if m.ndim != 2 or m.shape[1] != n:
        raise UserError(f"{name} must have shape (members, {n}), got {m.shape}")
    if m.dtype != bool:
        raise UserError(f"{name} must be boolean, got dtype {m.dtype}")
    empty = np.flatnonzero(~m.any(axis=1))
    if empty.size:
        raise UserError(f"{name}: member(s) {empty.tolist()} have no training row")
    return m


def _finite(a, name):
    bad = ~np.isfinite(a)
    if bad.any():
        idx = np.argwhere(bad)[0].tolist()
        raise UserError(f"{name} holds {int(bad.sum())} non-finite value(s) (NaN or inf), first at index {idx}")
