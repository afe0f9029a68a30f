"""Splits, windows, scaling and the outlier rule (numpy; no disk, no JAX).

The timeline. Trajectories are laid end to end in index order into one timeline of
``B * N`` samples (the paper's dataset-split figure: bands over the full signals). The splits are
contiguous bands of it:

    [ fold 0 | fold 1 | ... | fold K-1 | validation | test ]
    \\_______________ fit ______________/
    \\_____________________ training (85 %) ______/

* test: the last ``test_fraction`` of the timeline;
* validation: the last ``validation_fraction`` of the training part (early stopping);
* folds: K equal contiguous bands of the remaining "fit" part (out-of-fold meta-features).

A window is ``window`` consecutive samples of one trajectory inside one band: no window straddles
a band boundary or two trajectories, so bands share no sample. Its target is the ideal (N1, M2)
at the window's last sample, the same instant as the last input sample (a channel model maps
its input history up to now to its outputs now). Windows are (trajectory, start) index pairs;
`gather` materialises them.

Scaling (standardisation) and the outlier rule are fit on the fit part only (training minus
validation; never the test part). The outlier rule: per channel, with q and Q the `quantile` and
1 − `quantile` quantiles of the fit samples (default 0.1 % and 99.9 %), the fences are
``[q − m (Q − q), Q + m (Q − q)]`` (default m = 0.5). A window is an outlier when any of its input
samples or its target lies outside its channel's fences; outlier windows are removed from every
band (the rule is fit on training data, applied to all). The rule is a safety net for glitches
and near-divergent runs: it must not cut the regular transients that the noise's sample-and-hold
switching causes in M1 (a Tukey IQR rule does, because those spikes are rare and large), so its
central range is wide and its margin generous.
Trajectories whose ideal or disturbed rollout diverged contribute no window.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import UserError


@dataclasses.dataclass(frozen=True)
class Splits:
    """Band boundaries on the timeline (half-open sample ranges) and the windows of each band."""

    n_trajectories: int
    n_samples: int                       # per trajectory
    window: int
    stride: int
    bands: dict                          # name -> (start, stop) on the timeline
    windows: dict                        # name -> (n, 2) int64 (trajectory, start sample)
    keep: np.ndarray | None = None       # (B, N − window + 1) usable window starts, None: all

    @property
    def n_folds(self) -> int:
        return sum(1 for name in self.bands if name.startswith("fold"))

    def fold_train(self, k: int) -> np.ndarray:
        """Windows to train fold model k on: the fit part minus fold k, no window touching fold k."""
        if not 0 <= k < self.n_folds:
            raise ValueError(f"fold {k} out of range 0..{self.n_folds - 1}")
        start, stop = self.bands["fit"]
        held_start, held_stop = self.bands[f"fold{k}"]
        parts = [self._windows_in(start, held_start), self._windows_in(held_stop, stop)]
        return np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)

    def _windows_in(self, start, stop) -> np.ndarray:
        return band_windows(start, stop, self.n_samples, self.window, self.stride, self.keep)

    def counts(self) -> dict[str, int]:
        return {name: int(w.shape[0]) for name, w in self.windows.items()}


def band_windows(start: int, stop: int, n_samples: int, window: int, stride: int, keep=None) -> np.ndarray:
    """All windows inside timeline range [start, stop): (n, 2) of (trajectory, start sample).

    Window starts are anchored at the beginning of each trajectory's piece of the band.
    `keep` (B, n_samples − window + 1) bool, when given, drops windows marked False.
    """
    out = []
    first_traj, last_traj = start // n_samples, (stop - 1) // n_samples
    for traj in range(first_traj, last_traj + 1):
        lo = max(start, traj * n_samples) - traj * n_samples
        hi = min(stop, (traj + 1) * n_samples) - traj * n_samples
        starts = np.arange(lo, hi - window + 1, stride, dtype=np.int64)
        if keep is not None and starts.size:
            starts = starts[keep[traj, starts]]
        if starts.size:
            out.append(np.stack([np.full_like(starts, traj), starts], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2), np.int64)


def band_bounds(n_total: int, test_fraction: float, validation_fraction: float, n_folds: int) -> dict:
    test_start = int(round((1.0 - test_fraction) * n_total))
    val_start = test_start - int(round(validation_fraction * test_start))
    bands = {"training": (0, test_start), "fit": (0, val_start), "validation": (val_start, test_start),
             "test": (test_start, n_total)}
    edges = np.linspace(0, val_start, n_folds + 1).round().astype(np.int64)
    for k in range(n_folds):
        bands[f"fold{k}"] = (int(edges[k]), int(edges[k + 1]))
    return bands


def make_splits(n_trajectories: int, n_samples: int, window: int, stride: int = 1, test_fraction: float = 0.15,
                validation_fraction: float = 0.10, n_folds: int = 5, keep=None, require_windows: bool = True) -> Splits:
    """Bands and windows for B trajectories of N samples. `keep` (B, N − window + 1) bool marks
    usable window starts (healthy trajectory, no outlier); None keeps every window. With
    `require_windows`, a split left without any window is an error."""
    if window > n_samples:
        raise UserError(f"window {window} is longer than a trajectory ({n_samples} samples)")
    bands = band_bounds(n_trajectories * n_samples, test_fraction, validation_fraction, n_folds)
    windows = {name: band_windows(*bands[name], n_samples, window, stride, keep) for name in bands}
    for name in ("fit", "validation", "test") + tuple(f"fold{k}" for k in range(n_folds)):
        if require_windows and name in windows and windows[name].shape[0] == 0:
            raise UserError(f"split {name!r} holds no window of {window} samples: more or longer "
                             "trajectories, or a shorter window, are needed")
    return Splits(n_trajectories, n_samples, window, stride, bands, windows, keep)


def band_samples(bands: dict, name: str, n_samples: int):
    """(trajectory, sample) index arrays of every sample of band `name`."""
    start, stop = bands[name]
    flat = np.arange(start, stop, dtype=np.int64)
    return flat // n_samples, flat % n_samples


def gather(inputs: np.ndarray, targets: np.ndarray, windows: np.ndarray, window: int):
    """Input windows (n, window, C_in) and targets at each window's last sample (n, C_out)."""
    traj, start = windows[:, 0], windows[:, 1]
    steps = start[:, None] + np.arange(window)[None]
    return inputs[traj[:, None], steps], targets[traj, start + window - 1]


@dataclasses.dataclass(frozen=True)
class Scaler:
    """Per-channel standardisation ``(x - mean) / scale``."""

    mean: np.ndarray
    scale: np.ndarray

    def transform(self, x):
        return (x - self.mean) / self.scale

    def inverse(self, x):
        return x * self.scale + self.mean

    def to_dict(self):
        return {"mean": self.mean.tolist(), "scale": self.scale.tolist()}


def fit_scaler(values: np.ndarray) -> Scaler:
    """Mean and standard deviation of (n, C) samples (a channel with no spread gets scale 1)."""
    values = np.asarray(values, np.float64)
    mean, std = values.mean(axis=0), values.std(axis=0)
    return Scaler(mean.astype(np.float32), np.where(std > 0, std, 1.0).astype(np.float32))


@dataclasses.dataclass(frozen=True)
class OutlierRule:
    """Fences per channel: a sample is an outlier outside [low, high]."""

    low: np.ndarray
    high: np.ndarray
    margin: float

    def outliers(self, x: np.ndarray) -> np.ndarray:
        """Bool mask of x's shape without the channel axis: any channel outside its fence."""
        return np.any((x < self.low) | (x > self.high), axis=-1)

    def to_dict(self):
        return {"low": self.low.tolist(), "high": self.high.tolist(), "margin": self.margin}


def fit_outlier_rule(values: np.ndarray, quantile: float = 0.001, margin: float = 0.5,
                     enabled: bool = True) -> OutlierRule:
    """Fences from (n, C) training samples (see the module docstring); `enabled=False` gives
    infinite fences. A tiny extra margin keeps a constant channel from flagging rounding."""
    values = np.asarray(values, np.float64)
    if not enabled:
        inf = np.full(values.shape[-1], np.inf)
        return OutlierRule(-inf, inf, float(margin))
    low, high = np.quantile(values, [quantile, 1.0 - quantile], axis=0)
    spread = high - low
    eps = 1e-6 * (1.0 + np.max(np.abs(values), axis=0))
    return OutlierRule(low - margin * spread - eps, high + margin * spread + eps, float(margin))


def window_has(bad: np.ndarray, window: int) -> np.ndarray:
    """(B, N) bool per sample → (B, N − window + 1) bool: does window [s, s + window) contain one?"""
    counts = np.concatenate([np.zeros((bad.shape[0], 1), np.int64), np.cumsum(bad, axis=1, dtype=np.int64)], axis=1)
    return (counts[:, window:] - counts[:, :-window]) > 0


@dataclasses.dataclass
class Prepared:
    """A dataset ready for learning: splits, fitted scalers and outlier rule, and the arrays."""

    inputs: np.ndarray                   # (B, N, C_in) raw
    targets: np.ndarray                  # (B, N, C_out) raw
    input_names: list
    target_names: list
    splits: Splits
    input_scaler: Scaler
    target_scaler: Scaler
    outlier_rule: OutlierRule
    outlier_windows: dict                # split name -> windows dropped by the outlier rule
    n_diverged_trajectories: int

    def get(self, name: str, scaled: bool = True):
        """(X, y) for a split: 'fit', 'validation', 'test', 'training', 'foldK'."""
        return self.take(self.splits.windows[name], scaled)

    def fold_train(self, k: int, scaled: bool = True):
        return self.take(self.splits.fold_train(k), scaled)

    def take(self, windows: np.ndarray, scaled: bool = True):
        x, y = gather(self.inputs, self.targets, windows, self.splits.window)
        if scaled:
            x, y = self.input_scaler.transform(x), self.target_scaler.transform(y)
        return x.astype(np.float32), y.astype(np.float32)


def prepare(inputs: np.ndarray, targets: np.ndarray, healthy: np.ndarray, *, window: int, stride: int = 1,
            test_fraction: float = 0.15, validation_fraction: float = 0.10, n_folds: int = 5,
            drop_outliers: bool = True, outlier_quantile: float = 0.001, outlier_margin: float = 0.5,
            input_names=None, target_names=None) -> Prepared:
    """Splits, then scalers and outlier fences fit on the fit part's healthy samples only."""
    n_traj, n_samples = inputs.shape[:2]
    healthy = np.asarray(healthy, bool)
    bands = band_bounds(n_traj * n_samples, test_fraction, validation_fraction, n_folds)
    traj, sample = band_samples(bands, "fit", n_samples)
    use = healthy[traj]
    fit_x, fit_y = inputs[traj[use], sample[use]], targets[traj[use], sample[use]]
    if fit_x.shape[0] == 0:
        raise UserError("no healthy training sample: every trajectory of the fit part diverged")
    both = np.concatenate([fit_x, fit_y], axis=-1)
    rule = fit_outlier_rule(both, outlier_quantile, outlier_margin, drop_outliers)
    c_in = inputs.shape[-1]
    in_rule = OutlierRule(rule.low[:c_in], rule.high[:c_in], rule.margin)
    out_rule = OutlierRule(rule.low[c_in:], rule.high[c_in:], rule.margin)
    bad_input = in_rule.outliers(inputs)                          # (B, N)
    bad_target = out_rule.outliers(targets)                       # (B, N)
    bad_window = window_has(bad_input, window) | bad_target[:, window - 1:]
    keep = ~bad_window & healthy[:, None]
    geometry = (n_traj, n_samples, window, stride, test_fraction, validation_fraction, n_folds)
    make_splits(*geometry)  # raises when a split cannot hold a single window at all
    splits = make_splits(*geometry, keep, require_windows=False)
    unfiltered = make_splits(*geometry, np.broadcast_to(healthy[:, None], keep.shape), require_windows=False)
    dropped = {name: unfiltered.counts()[name] - count for name, count in splits.counts().items()}
    # scalers: healthy fit samples that are not themselves outliers
    clean = ~(in_rule.outliers(fit_x) | out_rule.outliers(fit_y))
    return Prepared(inputs, targets, list(input_names or []), list(target_names or []), splits,
                    fit_scaler(fit_x[clean]), fit_scaler(fit_y[clean]), rule, dropped,
                    int((~healthy).sum()))
