"""The three base learners of the stacked channel, each a `fit` / `predict` pair on plain arrays.

Inputs are windows ``X`` (n, window, 3) of (disturbed M1, disturbed N2, delay T_d), targets ``y``
(n, 2) the ideal (N1, M2) **at each window's last step** — the same instant as the last input
sample, the alignment of `teleop_jax.data.windows` (a channel model maps its input history up to
now to its outputs now; no look-ahead and no forecast horizon). Whatever scaling the caller
applied (the data pipeline standardises inputs and targets on the fit part) is kept: predictions
come back in the units of ``y``.

Every learner also has ``fit_members(X, y, train_masks, X_val, y_val, config)``: M models at once,
member m trained on the rows ``train_masks[m]`` selects, their networks trained as one vmapped
program (`train.py`). `fit` is one member holding every row. The stacking ensemble uses it with
the K fold masks plus an all-rows member (the refit) — K + 1 models, one compile per network.

Prophet needs a time for each row (``t``, seconds of the timeline, of the window's last sample).
Without ``t``, row i of the training windows is at ``i · dt``, the validation rows follow, and
`predict` without ``t`` continues after the last validation row. The other learners ignore ``t``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import warnings

import jax
import numpy as np

from . import checks, train
from .config import (N_INPUTS, N_OUTPUTS, CNNLSTMLearnerConfig, LSTMKMRFConfig, ProphetConfig,
                     ProphetLSTMConfig)

_PROPHET_EPOCH = "2000-01-01"
# Prophet logs "Importing plotly failed. Interactive plots will not work." at import when plotly is
# absent; we never plot with it.
logging.getLogger("prophet.plot").disabled = True


# --------------------------------------------------------------------------- networks as models

@dataclasses.dataclass
class NetModel:
    """A trained network: its config, parameters (a pytree of numpy arrays) and training record."""

    net: object
    params: dict
    window: int
    eval_batch: int = 1024
    best_val: float = float("nan")
    best_epoch: int = -1
    epochs: int = 0

    def __call__(self, x):
        return train.predict(self.net, self.params, x, eval_batch=self.eval_batch)


def _train_nets(net, tc, x, y, masks, x_val, y_val, seed_offset=0):
    keys = train.member_keys(tc.seed, masks.shape[0], seed_offset)
    res = train.train_members(net, tc, x, y, masks, x_val, y_val, keys=keys)
    models = [NetModel(net, res.member(m), x.shape[1], tc.eval_batch, float(res.best_val[m]),
                       int(res.best_epoch[m]), int(res.epochs[m])) for m in range(masks.shape[0])]
    return models, res


def _predict_stacked(models, x):
    """(M, n, d) predictions of M same-config networks on shared windows, one vmapped call."""
    stacked = jax.tree.map(lambda *a: np.stack(a), *[m.params for m in models])
    return train.predict(models[0].net, stacked, x, eval_batch=models[0].eval_batch, stacked=True)


# --------------------------------------------------------------------------- common input handling

def _inputs(X, y, masks, X_val, y_val, min_window):
    X = checks.windows(X, "X", n_channels=N_INPUTS, min_window=min_window)
    y = checks.targets(y, X.shape[0], "y", n_outputs=N_OUTPUTS)
    X_val = checks.windows(X_val, "X_val", n_channels=N_INPUTS, window=X.shape[1], window_of="X has windows of")
    y_val = checks.targets(y_val, X_val.shape[0], "y_val", n_outputs=N_OUTPUTS)
    masks = checks.masks(masks, X.shape[0]) if masks is not None else np.ones((1, X.shape[0]), bool)
    return X, y, masks, X_val, y_val


def _check_predict(model, X):
    return checks.windows(X, "X", n_channels=N_INPUTS, window=model.window)


def _all_rows(fit_members):
    def fit(X, y, X_val, y_val, config=None, **kw):
        return fit_members(X, y, None, X_val, y_val, config, **kw)[0]
    fit.__doc__ = f"One model on every row (see `{fit_members.__name__}`)."
    return fit


# --------------------------------------------------------------------------- CNN-LSTM (Algorithm 2)

@dataclasses.dataclass
class CNNLSTMModel:
    net: NetModel
    window: int


def cnn_lstm_fit_members(X, y, train_masks, X_val, y_val, config: CNNLSTMLearnerConfig | None = None,
                         **_ignored):
    """Algorithm 2: one CNN-LSTM for both outputs, per member."""
    config = config or CNNLSTMLearnerConfig()
    X, y, masks, X_val, y_val = _inputs(X, y, train_masks, X_val, y_val, config.net.min_window())
    nets, _ = _train_nets(config.net, config.train, X, y, masks, X_val, y_val)
    return [CNNLSTMModel(n, X.shape[1]) for n in nets]


def cnn_lstm_predict(model: CNNLSTMModel, X, t=None) -> np.ndarray:
    return model.net(_check_predict(model, X))


cnn_lstm_fit = _all_rows(cnn_lstm_fit_members)


# --------------------------------------------------------------------------- LSTM-KMeans-RF (Algorithm 3)

@dataclasses.dataclass
class LSTMKMRFModel:
    lstm: NetModel
    kmeans: object
    forest: object
    tab_lags: int
    window: int


def _tabular(X, lags):
    """The inputs at the last `lags` steps of each window, flattened (n, lags · channels)."""
    return X[:, -lags:, :].reshape(X.shape[0], -1)


def lstm_kmeans_rf_fit_members(X, y, train_masks, X_val, y_val, config: LSTMKMRFConfig | None = None,
                               **_ignored):
    """Algorithm 3 per member: LSTM; K-Means on [inputs, LSTM predictions]; a random forest on the
    LSTM's training residuals from [inputs, predictions, cluster label]. The LSTMs of all members
    train as one vmapped program."""
    from sklearn.cluster import KMeans
    from sklearn.ensemble import RandomForestRegressor

    config = config or LSTMKMRFConfig()
    X, y, masks, X_val, y_val = _inputs(X, y, train_masks, X_val, y_val, 1)
    if config.tab_lags > X.shape[1]:
        raise checks.UserError(f"tab_lags {config.tab_lags} exceeds the window ({X.shape[1]} steps)")
    nets, _ = _train_nets(config.lstm, config.train, X, y, masks, X_val, y_val)
    p_all = _predict_stacked(nets, X)                                  # (M, n, 2)
    tab = _tabular(X, config.tab_lags)
    models = []
    for m, net in enumerate(nets):
        rows = masks[m]
        aug = np.concatenate([tab[rows], p_all[m][rows]], axis=1)
        n_clusters = min(config.n_clusters, int(rows.sum()))
        km = KMeans(n_clusters=n_clusters, random_state=config.random_state).fit(aug)
        rf_in = np.concatenate([aug, km.labels_[:, None].astype(np.float32)], axis=1)
        forest = RandomForestRegressor(n_estimators=config.n_estimators, max_depth=config.max_depth,
                                       n_jobs=config.n_jobs, random_state=config.random_state)
        forest.fit(rf_in, y[rows] - p_all[m][rows])
        models.append(LSTMKMRFModel(net, km, forest, config.tab_lags, X.shape[1]))
    return models


def lstm_kmeans_rf_predict(model: LSTMKMRFModel, X, t=None) -> np.ndarray:
    X = _check_predict(model, X)
    p = model.lstm(X)
    aug = np.concatenate([_tabular(X, model.tab_lags), p], axis=1)
    labels = model.kmeans.predict(aug.astype(model.kmeans.cluster_centers_.dtype))
    rf_in = np.concatenate([aug, labels[:, None].astype(np.float32)], axis=1)
    return (p + model.forest.predict(rf_in).reshape(p.shape)).astype(np.float32)


lstm_kmeans_rf_fit = _all_rows(lstm_kmeans_rf_fit_members)


# --------------------------------------------------------------------------- Prophet-LSTM (Algorithm 1)

@dataclasses.dataclass
class ProphetLSTMModel:
    prophets: list          # one Prophet per output
    regressors: list        # per output: the input channels used as regressors (constant ones dropped)
    lstms: list             # one residual LSTM (NetModel, 1 output) per output
    window: int
    dt: float
    t_end: float            # last time seen in fit (training or validation rows)


def _frame(t, x_last, channels):
    import pandas as pd

    df = pd.DataFrame({"ds": pd.Timestamp(_PROPHET_EPOCH) + pd.to_timedelta(np.asarray(t, np.float64), unit="s")})
    for c in channels:
        df[f"x{c}"] = x_last[:, c].astype(np.float64)
    return df


@contextlib.contextmanager
def prophet_quiet():
    """Silence the pandas-3 deprecation warnings Prophet 1.5 raises inside its own code."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*(inplace keyword|'convert_dates' keyword).*")
        yield


def _quiet_stan():
    """Keep cmdstanpy's per-fit INFO lines ("Chain [1] start processing") off the console;
    warnings and errors still show."""
    from cmdstanpy.utils.logging import get_logger

    for handler in get_logger().handlers:
        handler.setLevel(logging.WARNING)


def fit_prophet(cfg: ProphetConfig, t, x_last, y_d):
    """(model, regressor columns): a Prophet fit of one output `y_d` on times `t` with the input
    columns of `x_last` that vary as regressors (both recipes' Prophet-LSTM members use it)."""
    from prophet import Prophet

    _quiet_stan()
    channels = [c for c in range(x_last.shape[1]) if np.ptp(x_last[:, c]) > 0]
    m = Prophet(growth=cfg.growth, seasonality_mode=cfg.seasonality_mode, daily_seasonality=False,
                weekly_seasonality=False, yearly_seasonality=False, uncertainty_samples=0,
                n_changepoints=cfg.n_changepoints, changepoint_prior_scale=cfg.changepoint_prior_scale)
    for name, period_s, order in cfg.seasonalities:
        m.add_seasonality(name=name, period=float(period_s) / 86400.0, fourier_order=int(order))
    for c in channels:
        m.add_regressor(f"x{c}", mode=cfg.regressor_mode)
    df = _frame(t, x_last, channels)
    df["y"] = np.asarray(y_d, np.float64)
    with prophet_quiet():
        m.fit(df)
    return m, channels


def _prophet_predict(m, channels, t, x_last):
    """Prophet's yhat per row, in the rows' order. (`Prophet.predict` returns its rows sorted by
    time, with a stable sort: sorting them stably first and undoing the permutation after keeps
    every prediction on its own row, ties and unsorted times included.)"""
    t = np.asarray(t, np.float64)
    order = np.argsort(t, kind="stable")
    with prophet_quiet():
        yhat = m.predict(_frame(t[order], x_last[order], channels))["yhat"].to_numpy(np.float32)
    out = np.empty_like(yhat)
    out[order] = yhat
    return out


def times_after(t_last: float, dt: float, n: int) -> np.ndarray:
    """Times (s) of `n` rows that follow a row at `t_last`, `dt` apart: Prophet's clock for rows given
    without times (validation rows after the training rows; predictions after the last fit row)."""
    return t_last + dt * np.arange(1, n + 1, dtype=np.float64)


def fit_times(t, t_val, n: int, n_val: int, dt: float):
    """(t, t_val) of training and validation rows: as given (checked), or row i of the training rows at
    ``i · dt`` and the validation rows right after them."""
    t = np.arange(n, dtype=np.float64) * dt if t is None else checks.times(t, n, "t")
    t_val = times_after(t.max(), dt, n_val) if t_val is None else checks.times(t_val, n_val, "t_val")
    return t, t_val


def predict_times(model, n: int, t=None) -> np.ndarray:
    """Times of `n` rows to predict: `t` (checked), or the rows right after the model's last fit row."""
    return times_after(model.t_end, model.dt, n) if t is None else checks.times(t, n)


def prophet_lstm_fit_members(X, y, train_masks, X_val, y_val, config: ProphetLSTMConfig | None = None,
                             *, t=None, t_val=None):
    """Algorithm 1 per member: for each output d, Prophet on (t, inputs at the window's last step)
    fit to y_d, then an LSTM on windows → Prophet's residual y_d − P_d. The 2 · M residual LSTMs
    (member m, output d at index 2m + d) train as one vmapped program, each with early stopping on
    the validation residuals of its own Prophet."""
    config = config or ProphetLSTMConfig()
    X, y, masks, X_val, y_val = _inputs(X, y, train_masks, X_val, y_val, 1)
    n, n_val, M = X.shape[0], X_val.shape[0], masks.shape[0]
    t, t_val = fit_times(t, t_val, n, n_val, config.dt)
    last, last_val = X[:, -1, :], X_val[:, -1, :]
    prophets, regressors = [], []
    res = np.empty((2 * M, n, 1), np.float32)
    res_val = np.empty((2 * M, n_val, 1), np.float32)
    for m in range(M):
        rows = masks[m]
        for d in range(N_OUTPUTS):
            pm, ch = fit_prophet(config.prophet, t[rows], last[rows], y[rows, d])
            prophets.append(pm)
            regressors.append(ch)
            res[2 * m + d, :, 0] = y[:, d] - _prophet_predict(pm, ch, t, last)
            res_val[2 * m + d, :, 0] = y_val[:, d] - _prophet_predict(pm, ch, t_val, last_val)
    nets, _ = _train_nets(config.lstm, config.train, X, res, np.repeat(masks, N_OUTPUTS, axis=0), X_val,
                          res_val)
    t_end = float(max(t.max(), t_val.max()))
    return [ProphetLSTMModel(prophets[2 * m:2 * m + 2], regressors[2 * m:2 * m + 2], nets[2 * m:2 * m + 2],
                             X.shape[1], config.dt, t_end) for m in range(M)]


def prophet_lstm_predict(model: ProphetLSTMModel, X, t=None) -> np.ndarray:
    """Σ Prophet + residual LSTM per output. Without `t`, the rows follow the last fit row."""
    X = _check_predict(model, X)
    n = X.shape[0]
    t = predict_times(model, n, t)
    last = X[:, -1, :]
    out = np.empty((n, N_OUTPUTS), np.float32)
    for d in range(N_OUTPUTS):
        out[:, d] = _prophet_predict(model.prophets[d], model.regressors[d], t, last) + model.lstms[d](X)[:, 0]
    return out


def prophet_only_predict(model: ProphetLSTMModel, X, t=None) -> np.ndarray:
    """Prophet's part alone (diagnostics: how much the residual LSTM adds)."""
    X = _check_predict(model, X)
    t = predict_times(model, X.shape[0], t)
    return np.stack([_prophet_predict(model.prophets[d], model.regressors[d], t, X[:, -1, :])
                     for d in range(N_OUTPUTS)], axis=1)


prophet_lstm_fit = _all_rows(prophet_lstm_fit_members)


# --------------------------------------------------------------------------- registry

@dataclasses.dataclass(frozen=True)
class Learner:
    name: str
    fit_members: object
    predict: object
    config_type: type

    def fit(self, X, y, X_val, y_val, config=None, **kw):
        return self.fit_members(X, y, None, X_val, y_val, config, **kw)[0]


LEARNERS = {
    "prophet_lstm": Learner("prophet_lstm", prophet_lstm_fit_members, prophet_lstm_predict, ProphetLSTMConfig),
    "lstm_kmeans_rf": Learner("lstm_kmeans_rf", lstm_kmeans_rf_fit_members, lstm_kmeans_rf_predict,
                              LSTMKMRFConfig),
    "cnn_lstm": Learner("cnn_lstm", cnn_lstm_fit_members, cnn_lstm_predict, CNNLSTMLearnerConfig),
}
