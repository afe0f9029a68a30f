"""One side of the network-causal channel as a streaming JAX function: residual members and their combination.

A `Side` holds everything one side learned: the feature and target standardisation, the linear
member (ridge on the last `window` feature rows: the residual members' base; when the side has
``filter_poles``, the linear column is a second ridge, ``hist_w``, on the window and the states of
a bank of first-order low-pass filters of the standardised rows), the residual members and the
combination. `Side.step(params, carry, u, t, local)` is one control step for a batch:
the new feature row u (B, 5) in raw units goes into the side's ring of the last `window` rows;
every member reads the ring (the filter bank, when the side has one, moves one step:
`filter_update`, O(1)); the result is the side's residual (B,) in physical units, added by the
channel to the exact analytic output. The residual is ``residual_gain`` times the sum,
de-standardised, of ``local_w · local(k)`` and the members' combination. ``local_w · local(k)`` is a learned gain on
this step's own port sample (M1(k) at the master, N2(k) at the slave: known to that side, and
affine, so the loop's implicit solve stays exact; it lets the side react to a noise jump in its
own port within the step). The members' combination depends on the past only. ``residual_gain``
(1 as fitted) is one scalar on the whole residual for closed-loop fine-tuning to move: at 0 the
side is the exact wave law, so fine-tuning can keep as much of the learned part as the loop
wants. `Side.sequence` is the same step scanned over whole trajectories (offline metrics,
out-of-fold predictions): the offline numbers are those of the streaming function. Where the
received sample is later than the training data had it, the residual fades out
(`Side.trust_weight`), leaving the exact wave law.

Members, each predicting on top of the linear member (so a member whose own part is zero *is*
the linear member; with a filter bank, the window-only ridge ``lin_w``):

* ``prophet_lstm``: Prophet of (t, u(k)) — a per-step function of time and the current
  features, evaluated exactly as `Prophet.predict` — plus a streaming LSTM on its residual;
* ``lstm_kmeans_rf``: a streaming LSTM; K-Means on [the last `tab_lags` rows, LSTM output]; a
  random forest on [those, the cluster] predicts the LSTM's residual;
* ``cnn_lstm``: the streaming CNN-LSTM;
* ``gbt``: gradient-boosted trees (XGBoost, evaluated as node arrays by `XGBTrees`) on hand
  features of the received history (`gbt_features`: the newest row and its differences to
  earlier rows of the window).

The filter bank: per pole a_j = exp(−dt/τ_j) and feature f, s_j(k) = a_j s_j(k−1) + (1 − a_j) u_f(k)
on the standardised rows, from the rest row at k = −1 (the loop at rest, as the ring starts). It
gives the linear member a history of ~τ_max at the cost of J·F numbers per step instead of a ring
as long; the fit computes the states with this same function (`Side.history`).

Combinations (chosen on a held-out slice by `fit.py`): ``select`` one column of [local (the
local gain alone), linear, members...], ``blend`` (non-negative weights), or ``xgboost`` on the
columns (the paper's meta). Every column is strictly causal; the local gain is added outside.

Learned parameters that gradients can move (linear weights, network parameters, blend weights)
are array leaves of `params`; the rest (trees, Prophet, cluster centres, configs) are static.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import UserError
from ..sim.received import LATENESS

COMBINATIONS = ("select", "blend", "xgboost")


def check_trust(trust) -> tuple:
    """`trust` as a tuple, () or (full, none) with 0 <= full < none; a clear error otherwise."""
    try:
        values = tuple(float(x) for x in trust)
    except (TypeError, ValueError):
        values = None
    if values is None or values and not (len(values) == 2 and 0 <= values[0] < values[1]):
        raise UserError(f"trust must be () or two numbers 0 <= full < none (standard deviations of the training "
                        f"lateness above its mean), got {trust!r}")
    return values


@dataclasses.dataclass(eq=False)
class Member:
    """A residual member's static parts: its network module, and for the hybrids their fitted
    non-differentiable pieces (JAX evaluators from `verify.ensemble_jax`)."""

    name: str
    net: Any                       # a streaming linen module (`networks.py`)
    prophet: Any = None            # `ProphetEval` evaluator of (u_std(k), t) (prophet_lstm)
    gbt: Any = None                # `XGBTrees` evaluator of `gbt_features` (gbt; no network)
    centres: Any = None            # (C, D) K-Means centres (lstm_kmeans_rf)
    forest: Any = None             # `ForestEval` evaluator (lstm_kmeans_rf)
    tab_lags: int = 1


@dataclasses.dataclass(eq=False)
class Side:
    """The static structure of one side; `params` (a dict of arrays) travels separately."""

    name: str                      # "master" (residual of N1) or "slave" (residual of M2)
    window: int                    # R feature rows kept
    members: tuple                 # Member, in column order after the linear member
    combination: str = "select"
    choice: int = 0                # column of `select`
    meta: Any = None               # `XGBTrees` evaluator (xgboost)
    trust: tuple = ()              # (full, none): lateness range of the residual (`trust_weight`); () everywhere

    # ------------------------------------------------------------------ state
    def init_carry(self, batch: int, params) -> dict:
        """At rest (raw zeros), in the dtype of the side's parameters (float32 as trained; float64
        for the gradient checks of `finetune`)."""
        dtype = jnp.result_type(params["mean"])
        ring = jnp.zeros((batch, self.window, params["mean"].shape[0]), dtype)
        carry = {"ring": ring, "nets": {m.name: m.net.init_carry(batch, dtype) for m in self.members if m.net is not None}}
        if "filter_poles" in params:
            rest = ((0.0 - params["mean"]) / params["scale"]).astype(dtype)
            carry["filters"] = jnp.broadcast_to(rest[None, None], (batch, params["filter_poles"].shape[0],
                                                                   rest.shape[0]))
        return carry

    # ------------------------------------------------------------------ one step
    def history_step(self, params, carry, u):
        """({"ring", and "filters" when the side has a filter bank}, the standardised window (B, R, F))
        after the newest raw row u (B, F): what every member reads."""
        ring = jnp.concatenate([carry["ring"][:, 1:], u[:, None].astype(carry["ring"].dtype)], axis=1)
        window = (ring - params["mean"][None, None]) / params["scale"][None, None]
        new = {"ring": ring}
        if "filter_poles" in params:
            new["filters"] = filter_update(carry["filters"], window[:, -1], params["filter_poles"])
        return new, window

    def history(self, params, U):
        """Over whole trajectories U (B, N, F) raw, from rest: (the gradient-boosted member's inputs
        (B, N, D), the filter states (B, N, J, F) or None), by the arithmetic of `history_step`
        itself, so that the fit's trees and linear member read the very values the loop computes."""
        U = jnp.asarray(U, jnp.float32)
        carry = self.init_carry(U.shape[0], params)
        carry = {k: v for k, v in carry.items() if k != "nets"}

        def one(carry, u):
            carry, window = self.history_step(params, carry, u)
            return carry, (gbt_features(window), carry.get("filters"))

        _, (x, filters) = jax.lax.scan(one, carry, jnp.swapaxes(U, 0, 1))
        return jnp.swapaxes(x, 0, 1), (None if filters is None else jnp.swapaxes(filters, 0, 1))

    def columns(self, params, carry, u, t):
        """(new carry, columns (B, 2 + J)) in standardised residual units, each strictly causal:
        [local (nothing beyond the local gain), linear, members...]."""
        new, window = self.history_step(params, carry, u)
        flat = window.reshape(window.shape[0], -1)
        linear = base = flat @ params["lin_w"] + params["lin_b"]           # the members' base
        if "filters" in new:                                              # the linear column: with the filters
            flat = jnp.concatenate([flat, new["filters"].reshape(flat.shape[0], -1)], axis=1)
            linear = flat @ params["hist_w"] + params["hist_b"]
        cols, nets = [jnp.zeros_like(linear), linear], {}
        for m in self.members:
            if m.gbt is not None:
                x = gbt_features(window)
                cols.append(base + jax.vmap(lambda v: m.gbt(v)[0])(x).astype(base.dtype))
                continue
            nets[m.name], part = m.net.apply({"params": params["nets"][m.name]}, carry["nets"][m.name], window)
            if m.prophet is not None:
                times = jnp.broadcast_to(t, window.shape[:1])
                part = part + jax.vmap(lambda x, ti: m.prophet(x, ti).astype(jnp.float32))(window[:, -1, :], times)
            if m.forest is not None:
                aug = jnp.concatenate([window[:, -m.tab_lags:, :].reshape(window.shape[0], -1), part[:, None]], axis=1)
                rf_in = jnp.concatenate([aug, cluster_labels(aug, m.centres).astype(jnp.float32)[:, None]], axis=1)
                part = part + jax.vmap(lambda x: m.forest(x)[0].astype(jnp.float32))(rf_in)
            cols.append(base + part)
        return dict(new, nets=nets), jnp.stack(cols, axis=1)

    def combine(self, params, cols):
        if self.combination == "select":
            return cols[:, self.choice]
        if self.combination == "blend":
            return cols @ params["blend"]
        return jax.vmap(lambda x: self.meta(x)[0])(cols)

    def local_term(self, params, local):
        """The learned gain on this step's own port sample, standardised (`local` may be `Affine`)."""
        return (local - params["local_mean"]) * (params["local_w"] / params["local_scale"])

    def residual(self, params, combined, local, u):
        """The physical residual of a combined column, times the side's `residual_gain`, weighted by
        `trust_weight` on the rows u."""
        r = (self.local_term(params, local) + combined) * params["out_scale"] + params["out_mean"]
        r = r * params["residual_gain"]
        return r * self.trust_weight(params, u) if self.trust else r

    def trust_weight(self, params, u):
        """The share of the residual kept for feature rows u (..., 5) raw: 1 while the received
        sample's lateness is at most `trust[0]` standard deviations of the training lateness above
        its mean, falling linearly to 0 at `trust[1]`. Beyond the delays it was trained on (twice
        the nominal delay, say) the residual is an extrapolation; without it the channel is the
        exact modified wave law. The lateness is known to the side (time stamps): still causal."""
        if not self.trust:
            return jnp.ones(u.shape[:-1], u.dtype)
        full, none = self.trust
        z = (u[..., LATENESS] - params["mean"][LATENESS]) / params["scale"][LATENESS]
        return jnp.clip((none - z) / (none - full), 0.0, 1.0).astype(u.dtype)

    def step(self, params, carry, u, t, local):
        """(new carry, residual (B,) in physical units; `Affine` when `local` is)."""
        carry, cols = self.columns(params, carry, u, t)
        return carry, self.residual(params, self.combine(params, cols), local, u)

    def _kept_columns(self, params) -> list[int]:
        """The columns `pruned` keeps: local and linear, and the members the combination uses."""
        if self.combination == "select":
            used = {self.choice}
        else:
            used = {j for j, w in enumerate(np.asarray(params["blend"])) if w != 0}
        return [j for j in range(2 + len(self.members)) if j < 2 or j in used]

    def pruned(self, params) -> tuple["Side", dict]:
        """This side without the members its combination ignores (a `select` of one column, a
        blend's zero weights): the same output, less work per control step."""
        if self.combination == "xgboost":
            return self, params
        keep = self._kept_columns(params)
        members = tuple(self.members[j - 2] for j in keep if j >= 2)
        out = dict(params, nets={m.name: params["nets"][m.name] for m in members if m.name in params["nets"]})
        choice = keep.index(self.choice) if self.combination == "select" else 0
        if self.combination == "blend":
            out["blend"] = jnp.asarray(np.asarray(params["blend"])[keep])
        return dataclasses.replace(self, members=members, choice=choice), out

    def unpruned(self, params, moved) -> dict:
        """This side's full `params` with the values of `moved`, the parameters of
        ``self.pruned(params)`` after they changed (fine-tuning): the inverse of `pruned` on the
        parameters, so a run keeps the layout its manifest describes. The members left out, and
        a blend's zero weights, stay as they were."""
        if self.combination == "xgboost":
            return moved
        out = dict(params, **{k: v for k, v in moved.items() if k != "nets"})
        out["nets"] = dict(params["nets"], **moved["nets"])
        if self.combination == "blend":              # `pruned` shortened it to the kept columns
            keep = np.asarray(self._kept_columns(params))
            out["blend"] = jnp.asarray(params["blend"]).at[keep].set(jnp.asarray(moved["blend"]))
        return out

    # ------------------------------------------------------------------ whole trajectories
    def sequence(self, params, U, local, t0, dt, *, columns: bool = False):
        """The streaming function over trajectories U (B, N, 5) raw, with the own port's samples
        `local` (B, N), from k = 0, Prophet's clock at t0 + k·dt (t0 (B,)): the residual (B, N)
        physical, trust-weighted, or with `columns` the standardised columns (B, N, 2 + J),
        unweighted."""
        U = jnp.asarray(U, jnp.float32)
        batch, n = U.shape[:2]

        def one(carry, xs):
            k, u, loc = xs
            carry, cols = self.columns(params, carry, u, t0 + k * dt)
            if columns:
                return carry, cols
            return carry, self.residual(params, self.combine(params, cols), loc, u)

        xs = (jnp.arange(n), jnp.swapaxes(U, 0, 1), jnp.swapaxes(jnp.asarray(local, jnp.float32), 0, 1))
        _, out = jax.lax.scan(one, self.init_carry(batch, params), xs)
        return jnp.swapaxes(out, 0, 1)


def filter_update(states, u, poles):
    """One step of the filter bank: states (B, J, F), the newest standardised row u (B, F), poles
    (J,) → a_j s_j + (1 − a_j) u."""
    a = poles.astype(states.dtype)[None, :, None]
    return a * states + (1 - a) * u.astype(states.dtype)[:, None, :]


GBT_LAGS = (1, 2, 4, 8, 16, 31)     # the gradient-boosted member's differences, in steps back (those < window)


def gbt_features(window):
    """The gradient-boosted member's inputs (B, D) from the side's window of standardised rows, all
    strictly causal: the newest row and its differences to the rows `GBT_LAGS` steps back. Only
    subtractions of the window's rows, so the fit reads the same bits at every batch size (a
    tree's split never falls between the fit's value and the loop's; the filter states, which XLA
    rounds differently at different batch sizes, measured, are left to the linear member)."""
    newest = window[:, -1]
    lags = [lag for lag in GBT_LAGS if lag < window.shape[1]]
    return jnp.concatenate([newest] + [newest - window[:, -1 - lag] for lag in lags], axis=1)


def cluster_labels(aug, centres):
    """The nearest K-Means centre of each row (B, D), as scikit-learn's Lloyd labelling ranks
    them (‖c‖² − 2 x·c); the fit labels its training rows with this same function."""
    c = jnp.asarray(centres, jnp.float32)
    return jnp.argmin(jnp.sum(c * c, axis=1)[None] - 2.0 * jnp.dot(aug, c.T, precision="highest"), axis=1)


def rest_row(params) -> np.ndarray:
    """The standardised feature row of the loop at rest (raw zeros)."""
    return np.asarray((0.0 - params["mean"]) / params["scale"], np.float32)


def linear_part(params, U_std_windows):
    """The linear member on standardised windows (n, R, F) → (n,)."""
    return U_std_windows.reshape(U_std_windows.shape[0], -1) @ params["lin_w"] + params["lin_b"]
