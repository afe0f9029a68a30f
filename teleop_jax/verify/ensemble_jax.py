"""The stacked learned channel of a run as one pure JAX function of a standardised window.

`EnsembleJax(stack)` rebuilds every fitted piece of a `StackedModel` (as `load_stack` returns it)
from its stored numbers, with no call back into scikit-learn, Prophet or XGBoost:

* the networks (Prophet-LSTM's two residual LSTMs, LSTM-KMeans-RF's LSTM, the CNN-LSTM): the same
  linen modules applied with the stored parameters, deterministic (no dropout);
* K-Means: nearest centre, by the labelling formula scikit-learn's Lloyd step uses
  (‖c‖² − 2 x·c, float32, first index on ties);
* the random forest: every tree as node arrays (children, split feature, threshold, leaf values),
  walked by a fixed-depth loop of gathers (depth = the deepest tree), leaf values averaged over the
  trees in float64 where x64 is on. scikit-learn splits float32 inputs with `x <= threshold` in
  float64; the thresholds are rounded *down* to float32 here, which gives the same decision for
  every float32 x and works without x64;
* the XGBoost meta-learner: its trees parsed from `booster.save_raw("json")`: `x < split_condition`
  in float32 (missing values follow `default_left`, never used here), leaves summed per target
  (`tree_info`) plus the per-target `base_score` of `learner_model_param` (XGBoost ≥ 2 stores a
  vector "[b1,b2]" for two targets; a scalar is broadcast). Only `gbtree` with an identity link
  (`reg:squarederror`, `reg:absoluteerror`, `reg:pseudohubererror`) is supported;
* Prophet, per output, exactly as `Prophet.predict` computes `yhat` without uncertainty samples:
  ``t̃ = (t − start) / t_scale``; trend piecewise linear ``(k + Σ_{s_j ≤ t̃} δ_j) t̃ + (m − Σ_{s_j ≤ t̃} δ_j s_j)``
  (or flat ``m``), times ``y_scale``, plus ``floor`` (0 for absmax scaling, y_min for minmax);
  Fourier seasonalities ``sin / cos(2π (i+1) d / P)`` with d the days since 1970-01-01 of the
  Prophet timestamp (2000-01-01 + t seconds, the learner's epoch); extra regressors standardised
  with their fitted ``mu`` / ``std``; ``yhat = trend · (1 + Σ multiplicative) + y_scale · Σ additive``.
  Logistic growth, holidays and conditional seasonalities are not supported (the learner never
  makes them) and raise. The seasonal phase is reduced with the epoch offset taken out in
  float64 first (Prophet itself evaluates ``sin`` at ~6·10⁹ rad for a 1 s period, so it carries
  ~1e-6 rad of rounding of its own; this is the only place where the two can differ beyond float
  rounding, and only when a seasonality is configured — none is by default).

Units: inputs are windows standardised with the run's input scaler, (window, 3) of (M1, N2, T_d),
oldest row first; the output is the standardised (N1, M2) at the window's last step, as
`predict_stack` returns them. Prophet needs the time ``t`` (seconds) of that last step on the
learner's clock: the timeline of all trajectories laid end to end (`stacking.timeline_times`:
``(trajectory · n_samples + start + window − 1) · dt``). The flat trend of the default configs
makes Prophet independent of t; with a linear trend t matters, and the closed loop
(`closed_loop.py`) uses ``t = t0 + k · dt`` with ``t0`` its documented offset.

`EnsembleJax.__call__(window, t)` is the whole stack for one window; `predict(X, t)` is a jitted
vmapped batch with the layout of `predict_stack(..., return_base=True)`. The parts are exposed for
the verification: `members[name](window, t)`, `meta(features)`, `prophet_part(x_last, t)`,
`networks` (name → (module, params)).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np

from teleop_jax.dtypes import wide_float
from teleop_jax.errors import UserError
from teleop_jax.models.learners import predict_times
from teleop_jax.models.evaluators import ForestEval, NetEval, ProphetEval, XGBTrees

# --------------------------------------------------------------------------- the stack

class EnsembleJax:
    """The stacked predictor of a `StackedModel` as pure JAX functions (see the module doc)."""

    def __init__(self, stack):
        self.window = int(stack.window)
        self.learner_names = tuple(stack.learner_names)
        self.dt, self.t_end = float(stack.dt), float(stack.t_end)
        self.networks = {}
        self.members = {}
        for name in self.learner_names:
            model = stack.base_models[name]
            if name == "cnn_lstm":
                net = NetEval(model.net)
                self.networks["cnn_lstm"] = net
                self.members[name] = self._cnn_lstm(net)
            elif name == "lstm_kmeans_rf":
                net = NetEval(model.lstm)
                self.networks["lstm_kmeans_rf.lstm"] = net
                self.kmeans_centres = np.asarray(model.kmeans.cluster_centers_)
                self.forest = ForestEval(model.forest)
                self.members[name] = self._lstm_kmeans_rf(net, self.kmeans_centres, self.forest, int(model.tab_lags))
            elif name == "prophet_lstm":
                self.prophets = [ProphetEval(pm, ch) for pm, ch in zip(model.prophets, model.regressors)]
                lstms = [NetEval(n) for n in model.lstms]
                for d, n in enumerate(lstms):
                    self.networks[f"prophet_lstm.lstm_{d}"] = n
                self.members[name] = self._prophet_lstm(self.prophets, lstms)
            else:
                raise UserError(f"unknown learner {name!r}")
        self.meta_trees = XGBTrees(stack.meta.get_booster(), 2)
        self._batch = jax.jit(jax.vmap(lambda x, t: self.stack_and_features(x, t)))

    # members: (window (w, 3), t) → (2,) float32, standardised (N1, M2)
    @staticmethod
    def _cnn_lstm(net):
        return lambda window, t=0.0: net(window)

    @staticmethod
    def _lstm_kmeans_rf(net, centres, forest, lags):
        c = jnp.asarray(centres)
        c_norm = jnp.asarray(np.einsum("ij,ij->i", centres, centres))

        def member(window, t=0.0):
            p = net(window)                                               # (2,) float32
            aug = jnp.concatenate([window[-lags:, :].reshape(-1).astype(jnp.float32), p])
            x = aug.astype(c.dtype)
            label = jnp.argmin(c_norm - 2.0 * jnp.dot(c, x, precision=jax.lax.Precision.HIGHEST))
            rf_in = jnp.concatenate([aug, label.astype(jnp.float32)[None]])
            return (p.astype(wide_float()) + forest(rf_in)).astype(jnp.float32)
        return member

    @staticmethod
    def _prophet_lstm(prophets, lstms):
        def member(window, t=0.0):
            last = window[-1, :]
            outs = [pr(last, t).astype(jnp.float32) + net(window)[0] for pr, net in zip(prophets, lstms)]
            return jnp.stack(outs)
        return member

    def prophet_part(self, x_last, t):
        """Prophet's yhat per output (2,), as float32 (the learner casts it so)."""
        return jnp.stack([pr(x_last, t).astype(jnp.float32) for pr in self.prophets])

    def features(self, window, t=0.0):
        """Meta-features (2 L,) float32: the refit learners' predictions side by side."""
        return jnp.concatenate([self.members[name](window, t) for name in self.learner_names]).astype(jnp.float32)

    def meta(self, features):
        return self.meta_trees(features)

    def stack_and_features(self, window, t=0.0):
        f = self.features(window, t)
        return self.meta(f), f

    def __call__(self, window, t=0.0):
        """The stacked prediction (2,) for one standardised window (window, 3) at time t."""
        return self.meta(self.features(window, t))

    def predict(self, X, t=None, *, return_base: bool = False, chunk: int = 256):
        """Batch (n, window, 3) → (n, 2) [, meta-features (n, 2 L)], as `predict_stack`. Without `t`,
        the rows follow the last fit row (the learners' convention)."""
        X = np.asarray(X, np.float32)
        n = X.shape[0]
        t = predict_times(self, n, t)
        outs, feats = [], []
        for i in range(0, n, chunk):
            xs, ts = X[i:i + chunk], t[i:i + chunk]
            pad = chunk - xs.shape[0] if n > chunk else 0
            if pad:
                xs = np.concatenate([xs, np.repeat(xs[-1:], pad, 0)])
                ts = np.concatenate([ts, np.repeat(ts[-1:], pad, 0)])
            o, f = self._batch(jnp.asarray(xs), jnp.asarray(ts, wide_float()))
            k = xs.shape[0] - pad
            outs.append(np.asarray(o)[:k])
            feats.append(np.asarray(f)[:k])
        out, feat = np.concatenate(outs), np.concatenate(feats)
        return (out, feat) if return_base else out
