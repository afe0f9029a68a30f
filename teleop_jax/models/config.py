"""Hyperparameters of the learned channel, with the paper's Table 4 values as defaults.

Table 4 fixes the architecture knobs (units, dropout, filters, kernel, clusters, trees, depth,
the meta-learner's boosting settings). It does not give the optimiser settings; those defaults
(Adam, learning rate 1e-3, batch 64, up to 50 epochs, patience 5, best weights restored) are the
Keras defaults the paper's TensorFlow code most likely used, and are ours, not the paper's.

Every dataclass is frozen (hashable): the network and training configs key the compiled
training programs, so two fits with equal configs and shapes reuse one compile.
Named sets of these configs (`paper`, `small`, and `tiny` for the tests) are in `presets.py`.
"""

from __future__ import annotations

import dataclasses

from teleop_jax.errors import UserError

N_INPUTS = 3      # disturbed M1, disturbed N2, delay T_d
N_OUTPUTS = 2     # ideal N1, ideal M2

ACTIVATIONS = ("tanh", "relu", "sigmoid", "gelu", "linear")


def _positive(cfg, *names):
    for name in names:
        value = getattr(cfg, name)
        if not (isinstance(value, int) and value > 0):
            raise UserError(f"{type(cfg).__name__}.{name} must be a positive integer, got {value!r}")


def _dropout(rate):
    if not 0.0 <= rate < 1.0:
        raise UserError(f"dropout must be in [0, 1), got {rate}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optax (Adam) training with early stopping on a validation slice."""

    learning_rate: float = 1e-3
    batch_size: int = 64
    max_epochs: int = 50
    patience: int = 5            # epochs without improvement of the validation MSE before stopping
    min_delta: float = 0.0       # an improvement must beat the best by more than this
    eval_batch: int = 1024       # rows per chunk when predicting / computing the validation loss
    seed: int = 0

    def __post_init__(self):
        _positive(self, "batch_size", "max_epochs", "patience", "eval_batch")
        if not self.learning_rate > 0:
            raise UserError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.min_delta < 0:
            raise UserError(f"min_delta must be >= 0, got {self.min_delta}")


@dataclasses.dataclass(frozen=True)
class LSTMConfig:
    """LSTM regressor: LSTM(units) → last hidden state → dropout → Dense(n_out)."""

    units: int = 64
    dropout: float = 0.3
    activation: str = "tanh"

    def __post_init__(self):
        _positive(self, "units")
        _dropout(self.dropout)
        if self.activation not in ACTIVATIONS:
            raise UserError(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")


@dataclasses.dataclass(frozen=True)
class CNNLSTMConfig:
    """Conv1D(filters, kernel, ReLU, 'valid') → max-pool → LSTM(units) → dropout → Dense(dense_units, ReLU)
    → Dense(n_out)."""

    filters: int = 64
    kernel_size: int = 5
    pool_size: int = 2
    units: int = 100
    dropout: float = 0.3
    dense_units: int = 50        # the paper says "Dense layers" without sizes; ours

    def __post_init__(self):
        _positive(self, "filters", "kernel_size", "pool_size", "units", "dense_units")
        _dropout(self.dropout)

    def min_window(self) -> int:
        return self.kernel_size + self.pool_size - 1


@dataclasses.dataclass(frozen=True)
class ProphetConfig:
    """Prophet on the inputs at each window's last step as extra regressors.

    The calendar seasonalities (daily, weekly, yearly) are switched off: the timeline is in
    seconds of simulated time and they mean nothing there. `seasonalities` adds custom ones as
    (name, period in seconds, Fourier order). With none, `seasonality_mode='multiplicative'`
    (Table 4) governs the regressors: y = trend(t) · (1 + Σ β_i x_i); `regressor_mode` overrides it.
    """

    seasonality_mode: str = "multiplicative"
    regressor_mode: str | None = None            # None: follow seasonality_mode
    growth: str = "linear"
    seasonalities: tuple = ()                    # ((name, period_s, fourier_order), ...)
    changepoint_prior_scale: float = 0.05
    n_changepoints: int = 25

    def __post_init__(self):
        for name in ("seasonality_mode",) + (("regressor_mode",) if self.regressor_mode is not None else ()):
            if getattr(self, name) not in ("additive", "multiplicative"):
                raise UserError(f"{name} must be 'additive' or 'multiplicative', got {getattr(self, name)!r}")
        if self.growth not in ("linear", "flat"):
            raise UserError(f"growth must be 'linear' or 'flat', got {self.growth!r}")


@dataclasses.dataclass(frozen=True)
class ProphetLSTMConfig:
    """Algorithm 1: per output, Prophet, then an LSTM on Prophet's residuals."""

    prophet: ProphetConfig = ProphetConfig()
    lstm: LSTMConfig = LSTMConfig()
    train: TrainConfig = TrainConfig()
    dt: float = 1.0              # seconds between consecutive rows when no times are given


@dataclasses.dataclass(frozen=True)
class LSTMKMRFConfig:
    """Algorithm 3: LSTM; K-Means on inputs + LSTM predictions; random forest on the LSTM's residuals.

    The tabular features of a window are its inputs at the last `tab_lags` steps (flattened),
    then the LSTM's predictions (and, for the forest, the cluster label)."""

    lstm: LSTMConfig = LSTMConfig()
    train: TrainConfig = TrainConfig()
    n_clusters: int = 5
    n_estimators: int = 150
    max_depth: int | None = 20
    tab_lags: int = 1
    n_jobs: int | None = 1       # random-forest threads (None/1: one; -1: all cores)
    random_state: int = 0

    def __post_init__(self):
        _positive(self, "n_clusters", "n_estimators", "tab_lags")


@dataclasses.dataclass(frozen=True)
class CNNLSTMLearnerConfig:
    """Algorithm 2: one CNN-LSTM network for both outputs."""

    net: CNNLSTMConfig = CNNLSTMConfig()
    train: TrainConfig = TrainConfig()


@dataclasses.dataclass(frozen=True)
class MetaConfig:
    """The XGBoost meta-learner (Table 4)."""

    n_estimators: int = 200
    learning_rate: float = 0.05
    max_depth: int = 5
    subsample: float = 0.8
    tree_method: str = "hist"
    n_jobs: int | None = 1
    random_state: int = 0

    def __post_init__(self):
        _positive(self, "n_estimators", "max_depth")
        if not 0 < self.subsample <= 1:
            raise UserError(f"subsample must be in (0, 1], got {self.subsample}")
