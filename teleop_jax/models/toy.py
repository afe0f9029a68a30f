"""A small synthetic channel-like problem for tests and examples (not the simulator's data).

Two smooth "ideal" signals, their noisy copies as the disturbed inputs, a slowly varying delay
channel; targets are the ideal N1-like and M2-like signals at each window's last step. Everything
is standardised. Rows are stride-1 windows in time order.
"""

from __future__ import annotations

import numpy as np


def toy_windows(n_samples: int = 560, window: int = 16, noise: float = 0.4, seed: int = 0):
    """X (n, window, 3) float32 and y (n, 2) float32 with n = n_samples − window + 1."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_samples) * 0.02
    c1 = np.sin(2 * np.pi * 0.5 * t) + 0.5 * np.sin(2 * np.pi * 1.3 * t + 1.0)
    c2 = np.cos(2 * np.pi * 0.7 * t) + 0.3 * t / t.max()
    delay = 0.05 + 0.01 * np.convolve(rng.standard_normal(n_samples), np.ones(25) / 25, "same")
    inputs = np.stack([c1 + noise * rng.standard_normal(n_samples), c2 + noise * rng.standard_normal(n_samples),
                       delay], axis=1)
    targets = np.stack([c1, 0.8 * c2 + 0.2 * c1], axis=1)
    inputs = (inputs - inputs.mean(0)) / inputs.std(0)
    targets = (targets - targets.mean(0)) / targets.std(0)
    starts = np.arange(n_samples - window + 1)
    X = inputs[starts[:, None] + np.arange(window)[None, :]].astype(np.float32)
    y = targets[starts + window - 1].astype(np.float32)
    return X, y


def toy_split(n_train: int = 320, n_val: int = 80, **kw):
    """(X, y) for train, validation and test: consecutive blocks of the toy timeline."""
    X, y = toy_windows(**kw)
    a, b = n_train, n_train + n_val
    return (X[:a], y[:a]), (X[a:b], y[a:b]), (X[b:], y[b:])
