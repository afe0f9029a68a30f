"""JAX evaluators of fitted models, rebuilt from their stored numbers with no call back into the
library that fitted them: a linen network applied deterministically, a random forest as node
arrays, XGBoost trees parsed from the booster's JSON, Prophet's `yhat` without uncertainty samples.
What each reproduces, and to what precision: `teleop_jax/verify/ensemble_jax.py`, which composes
them into the paper recipe's stack; the network-causal channel (`teleop_jax.learned`) uses them
for its members."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from teleop_jax.dtypes import wide_float
from teleop_jax.errors import UserError
from teleop_jax.models import networks as nets
from teleop_jax.models.learners import prophet_quiet
from teleop_jax.models.trees import ForestArrays, tree_depth, walk_forest

_DAYS_1970_TO_2000 = 10957          # pd.Timestamp("2000-01-01") − pd.Timestamp("1970-01-01"), days


# --------------------------------------------------------------------------- networks

class NetEval:
    def __init__(self, net_model):
        params = net_model.params
        self.module = nets.build(net_model.net, nets.n_outputs(params))
        self.params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
        self.config = net_model.net

    def __call__(self, window):
        """(window, 3) → (n_out,), float32, deterministic."""
        return self.module.apply({"params": self.params}, window.astype(jnp.float32)[None])[0]


# --------------------------------------------------------------------------- trees

class ForestEval:
    """scikit-learn regression forest (`ForestArrays`): mean over trees of the reached leaf's values,
    walked by `teleop_jax.models.trees.walk_forest` (the NumPy predictor's walk, here on jnp arrays)."""

    def __init__(self, forest):
        forest = ForestArrays.from_sklearn(forest)
        self.depth = forest.depth
        self.left = jnp.asarray(forest.left, jnp.int32)
        self.right = jnp.asarray(forest.right, jnp.int32)
        self.feature = jnp.asarray(forest.split_feature, jnp.int32)
        self.threshold = jnp.asarray(forest.threshold32)
        self.value = jnp.asarray(forest.value, wide_float())
        self.roots = jnp.asarray(forest.roots, jnp.int32)
        self.n_trees = forest.n_estimators

    def leaves(self, x):
        """Leaf index reached in each tree, (n_trees,), for one float32 input row x (n_features,)."""
        return walk_forest(jnp, self.left, self.right, self.feature, self.threshold, self.roots,
                           x.astype(jnp.float32)[None], self.depth)[0]

    def __call__(self, x):
        return jnp.mean(self.value[self.leaves(x)], axis=0)          # (n_outputs,), wide float


_IDENTITY_OBJECTIVES = ("reg:squarederror", "reg:absoluteerror", "reg:pseudohubererror")


def _parse_floats(text):
    text = str(text).strip().strip("[]")
    return np.asarray([float(v) for v in text.split(",") if v.strip()], np.float32)


class XGBTrees:
    """An XGBoost `gbtree` regressor as node arrays: per target, base_score + Σ leaf values."""

    def __init__(self, booster, n_targets: int):
        model = json.loads(bytes(booster.save_raw("json")))
        learner = model["learner"]
        objective = learner["objective"]["name"]
        if objective not in _IDENTITY_OBJECTIVES:
            raise UserError(f"the meta-learner's objective {objective!r} has no identity link; not supported")
        gb = learner["gradient_booster"]
        if gb.get("name", "gbtree") != "gbtree":
            raise UserError(f"the meta-learner's booster {gb.get('name')!r} is not supported (gbtree only)")
        base = _parse_floats(learner["learner_model_param"]["base_score"])
        self.base_score = jnp.asarray(np.broadcast_to(base, (n_targets,)).copy(), jnp.float32)
        trees = gb["model"]["trees"]
        info = np.asarray(gb["model"]["tree_info"], np.int64)
        offsets = np.cumsum([0] + [len(t["left_children"]) for t in trees])
        left, right, feature, cond, default_left, roots = [], [], [], [], [], []
        for t, off in zip(trees, offsets[:-1]):
            lc, rc = np.asarray(t["left_children"], np.int64), np.asarray(t["right_children"], np.int64)
            leaf = lc == -1
            left.append(np.where(leaf, -1, lc + off))
            right.append(np.where(leaf, -1, rc + off))
            feature.append(np.where(leaf, 0, np.asarray(t["split_indices"], np.int64)))
            cond.append(np.asarray(t["split_conditions"], np.float32))
            default_left.append(np.asarray(t["default_left"], bool))
            roots.append(off)
            if any(s != 0 for s in t.get("split_type", [])):
                raise UserError("the meta-learner has categorical splits; not supported")
        left, right = np.concatenate(left), np.concatenate(right)
        self.depth = tree_depth(left, right, roots)
        self.left, self.right = jnp.asarray(left, jnp.int32), jnp.asarray(right, jnp.int32)
        self.feature = jnp.asarray(np.concatenate(feature), jnp.int32)
        self.cond = jnp.asarray(np.concatenate(cond), jnp.float32)       # leaves: the leaf value
        self.default_left = jnp.asarray(np.concatenate(default_left))
        self.roots = jnp.asarray(roots, jnp.int32)
        self.onehot = jnp.asarray(info[:, None] == np.arange(n_targets)[None, :], jnp.float32)  # (trees, targets)
        self.n_trees = len(trees)

    def __call__(self, x):
        """(n_features,) float32 → (n_targets,) float32."""
        x = x.astype(jnp.float32)

        node = self.roots
        for _ in range(max(self.depth, 1)):        # unrolled: one fused body, no loop per level
            inner = self.left[node] != -1
            v = x[self.feature[node]]
            go_left = jnp.where(jnp.isnan(v), self.default_left[node], v < self.cond[node])
            node = jnp.where(inner, jnp.where(go_left, self.left[node], self.right[node]), node)
        leaf = self.cond[node]                                            # (trees,)
        return self.base_score + jnp.sum(leaf[:, None] * self.onehot, axis=0)


# --------------------------------------------------------------------------- Prophet

class ProphetEval:
    """One fitted Prophet's yhat as a function of (t seconds, regressor values)."""

    def __init__(self, pm, channels):
        import pandas as pd

        if pm.growth not in ("linear", "flat"):
            raise UserError(f"Prophet growth {pm.growth!r} is not supported (linear or flat)")
        if pm.logistic_floor or pm.holidays is not None or getattr(pm, "country_holidays", None):
            raise UserError("Prophet holidays / logistic floor are not supported")
        if any(p.get("condition_name") for p in pm.seasonalities.values()):
            raise UserError("conditional Prophet seasonalities are not supported")
        wide = np.float64
        self.growth = pm.growth
        self.channels = [int(c) for c in channels]
        self.k = float(np.nanmean(pm.params["k"]))
        self.m = float(np.nanmean(pm.params["m"]))
        self.deltas = np.nanmean(pm.params["delta"], axis=0).astype(wide)
        self.changepoints = np.asarray(pm.changepoints_t, wide)
        self.y_scale = float(pm.y_scale)
        self.floor = 0.0 if pm.scaling == "absmax" else float(pm.y_min)
        self.start_s = float((pm.start - pd.Timestamp("2000-01-01")).total_seconds())
        self.t_scale_s = float(pm.t_scale.total_seconds())
        # Column order and modes exactly as Prophet builds them, from a one-row frame.
        row = {"ds": [pm.start]}
        for name in pm.extra_regressors:
            row[name] = [0.0]

        with prophet_quiet():
            df = pm.setup_dataframe(pd.DataFrame(row))
            features, _, component_cols, _ = pm.make_all_seasonality_features(df)
        columns = list(features.columns)
        beta = np.nanmean(np.asarray(pm.params["beta"], wide), axis=0)
        mult = component_cols["multiplicative_terms"].to_numpy(wide)
        add = component_cols["additive_terms"].to_numpy(wide)
        # seasonal features: (phase offset r, multiple (i+1)/period_s, sin?) per column
        phase, rate, is_sin, is_fourier = [], [], [], []
        reg_index = []
        for col in columns:
            if col in pm.extra_regressors:
                phase.append(0.0), rate.append(0.0), is_sin.append(False), is_fourier.append(False)
                reg_index.append(list(pm.extra_regressors).index(col))
                continue
            name, j = col.rsplit("_delim_", 1)
            props = pm.seasonalities[name]
            j = int(j) - 1
            order = j // 2 + 1
            period_days = float(props["period"])
            phase.append(float(np.mod(order * _DAYS_1970_TO_2000 / period_days, 1.0)))
            rate.append(order / (period_days * 86400.0))
            is_sin.append(j % 2 == 0)
            is_fourier.append(True)
            reg_index.append(0)
        self.n_features = len(columns)
        reg_names = list(pm.extra_regressors)
        self.reg_mu = np.asarray([pm.extra_regressors[n]["mu"] for n in reg_names], wide)
        self.reg_std = np.asarray([pm.extra_regressors[n]["std"] for n in reg_names], wide)
        # regressor name x{c} → input channel c
        self.reg_channel = [int(n[1:]) for n in reg_names]
        self.beta_mult = beta * mult
        self.beta_add = beta * add
        self.phase, self.rate = np.asarray(phase, wide), np.asarray(rate, wide)
        self.is_sin, self.is_fourier = np.asarray(is_sin), np.asarray(is_fourier)
        self.reg_index = np.asarray(reg_index, np.int64)

    def features(self, x_last, t):
        """The seasonal / regressor feature row (n_features,) at time t (s) with last inputs x_last (3,)."""
        dt = wide_float()
        t = jnp.asarray(t, dt)
        if self.reg_mu.size:
            regs = (jnp.stack([x_last[c] for c in self.reg_channel]).astype(dt) - jnp.asarray(self.reg_mu, dt)) \
                / jnp.asarray(self.reg_std, dt)
            reg_col = regs[jnp.asarray(self.reg_index)]
        else:
            reg_col = jnp.zeros((self.n_features,), dt)
        arg = 2 * jnp.pi * (jnp.asarray(self.phase, dt) + jnp.asarray(self.rate, dt) * t)
        fourier = jnp.where(jnp.asarray(self.is_sin), jnp.sin(arg), jnp.cos(arg))
        return jnp.where(jnp.asarray(self.is_fourier), fourier, reg_col)

    def trend(self, t):
        dt = wide_float()
        tt = (jnp.asarray(t, dt) - self.start_s) / self.t_scale_s
        if self.growth == "flat":
            base = jnp.asarray(self.m, dt)
        else:
            on = (jnp.asarray(self.changepoints, dt) <= tt).astype(dt)
            d = jnp.asarray(self.deltas, dt) * on
            base = (self.k + jnp.sum(d)) * tt + (self.m + jnp.sum(d * -jnp.asarray(self.changepoints, dt)))
        return base * self.y_scale + self.floor

    def __call__(self, x_last, t):
        """yhat (scalar, wide float) for last-step inputs x_last (3,) at time t."""
        dt = wide_float()
        feats = self.features(x_last, t)
        mult = jnp.sum(feats * jnp.asarray(self.beta_mult, dt))
        add = jnp.sum(feats * jnp.asarray(self.beta_add, dt)) * self.y_scale
        return self.trend(t) * (1 + mult) + add

    def gradient(self, t):
        """∂yhat/∂x_last (3,) at time t: Prophet is affine in its regressors, so this is exact."""
        return jax.grad(lambda x: self(x, t))(jnp.zeros((3,), wide_float()))
