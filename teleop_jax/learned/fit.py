"""Fitting one side of the network-causal channel: the linear member, the residual members, the combination.

For side s (master: residual of N1, slave: residual of M2) the target at step k is the ideal
output minus the exact analytic output, standardised on the fit part. Members are trained as
K + 1 copies (`data.fold_masks`): copy k on the fit part minus fold k (and a gap of `window`
steps either side, so that no copy trains on a target next to one it is later asked to
predict), copy K on the whole fit part (the refit, the one that ships).

1. **Linear member**: ridge on this step's own port sample (the *local gain*, kept outside the
   members: the one term that may use the current sample) and the last `window` standardised
   feature rows, closed form: the base of the residual members. With `filter_taus`, the linear
   *column* is a second ridge (on the target beyond the local gain) on the window and the states
   of a bank of first-order low-pass filters of the rows (`Side.history`: a history of ~max τ at
   O(1) per step); the members stay on the window-only base (on top of the filter-bank ridge
   they learn worse, measured).
2. **Residual members** on top of it (each member's own target is the residual of its copy's
   linear member): Prophet-LSTM (Prophet of (t, u(k)), then a streaming LSTM on what is left),
   LSTM-KMeans-RF (streaming LSTM; K-Means on [last rows, LSTM output]; a random forest on the
   LSTM's residual), CNN-LSTM; the networks trained in sequence mode (`train.py`); ``gbt``:
   XGBoost on hand features of the received history (`model.gbt_features`), no network.
3. **Out-of-fold columns**: copy k's prediction on fold k, for [linear, members...].
4. **Combination**, chosen on the validation slice (never on the rows it was fitted on):
   ``select`` each column alone (the analytic part with no residual is a column too), ``blend`` (non-negative least squares on the out-of-fold
   columns) and ``xgboost`` (the paper's meta-learner on them). The one with the lowest
   validation MSE ships; since every single column is a candidate, the stack is never worse on
   that slice than its best member, the linear member and the analytic law included.

Everything is then assembled as a `model.Side` and its streaming function is checked against the
columns computed here (`check`), so the offline numbers are the channel's.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from .config import CausalConfig
from .data import CausalData, SideData, fold_masks
from .model import Member, Side, cluster_labels
from .networks import CNNLSTMNet, LSTMNet
from .train import predict_members, train_members

F32 = np.float32


def _windows(U_pad, traj, steps, window: int):
    """(n, window, F) feature windows ending at `steps` of trajectories `traj` (U_pad has
    window − 1 rest rows in front)."""
    return U_pad[traj[:, None], steps[:, None] + np.arange(window)[None]]


def _pad(U_std, rest, window: int):
    front = np.broadcast_to(rest.astype(F32), (U_std.shape[0], window - 1, U_std.shape[2]))
    return np.concatenate([front, U_std], axis=1)


def _rows(mask):
    traj, step = np.nonzero(mask)
    return traj.astype(np.int64), step.astype(np.int64)


def _linear_inputs(U_pad, extra, t, s, window: int):
    """(n, R·F + E) inputs of the linear member at rows (t, s): the flattened window, then the
    extra columns (the filter-bank states, `extra` (B, N, E)) when there are any."""
    x = _windows(U_pad, t, s, window).reshape(t.size, -1)
    return x if extra is None else np.concatenate([x, extra[t, s]], axis=1)


def fit_linear(U_pad, L, Y, masks, window: int, alpha: float, chunk: int = 20_000, extra=None):
    """Ridge per member on [the standardised own port sample now, the flattened window, `extra`]
    (unpenalised intercept): (local gain (M,), w (M, R·F + E), b (M,))."""
    M = masks.shape[0]
    d = window * U_pad.shape[2] + (0 if extra is None else extra.shape[2])
    gram = np.zeros((M, d + 2, d + 2))
    rhs = np.zeros((M, d + 2))
    traj, step = _rows(masks.any(axis=0))
    for i in range(0, traj.size, chunk):
        t, s = traj[i:i + chunk], step[i:i + chunk]
        x = np.concatenate([L[t, s][:, None], _linear_inputs(U_pad, extra, t, s, window),
                            np.ones((t.size, 1), F32)], axis=1).astype(np.float64)
        y = (Y[t, s] if Y.ndim == 2 else Y[:, t, s]).astype(np.float64)          # Y (B, N) or one per member
        for m in range(M):
            xm = x[masks[m, t, s]]
            gram[m] += xm.T @ xm                                                  # BLAS, not einsum
            rhs[m] += xm.T @ (y if Y.ndim == 2 else y[m])[masks[m, t, s]]
    reg = alpha * np.eye(d + 2)
    reg[-1, -1] = 0.0
    theta = np.stack([np.linalg.solve(gram[m] + reg, rhs[m]) for m in range(M)])
    return theta[:, 0].astype(F32), theta[:, 1:d + 1].astype(F32), theta[:, d + 1].astype(F32)


def predict_linear(U_pad, w, b, window: int, shape, chunk: int = 20_000, extra=None):
    """(M, B, N) linear-member outputs at every step."""
    B, N = shape
    traj, step = _rows(np.ones((B, N), bool))
    out = np.empty((w.shape[0], B * N), F32)
    for i in range(0, traj.size, chunk):
        x = _linear_inputs(U_pad, extra, traj[i:i + chunk], step[i:i + chunk], window)
        out[:, i:i + chunk] = (x @ w.T + b).T
    return out.reshape(-1, B, N)


@dataclasses.dataclass
class FittedSide:
    side: Side
    params: dict
    report: dict                   # JSON-able: combination, validation scores, epochs, timings
    pieces: dict                   # member -> its refit's fitted pieces (Prophet model, forest arrays, centres)
    columns: np.ndarray            # the refit's columns (B, N, 2 + J), standardised
    xgb: object = None             # the XGBoost combination, when chosen


def _prophet_parts(cfg: CausalConfig, U_std, target, masks, t, rows_cap: int = 0):
    """Per member copy: Prophet on (t, u(k)) fitted to its target; ([(model, channels, evaluator)],
    (M, B, N) predictions)."""
    from ..models.learners import fit_prophet
    from ..models.evaluators import ProphetEval

    B, N, F = U_std.shape
    flat_u = U_std.reshape(B * N, F)
    flat_t = t.reshape(B * N)
    prophets, preds = [], []
    for m in range(masks.shape[0]):
        rows = np.flatnonzero(masks[m].reshape(-1))
        pm, channels = fit_prophet(cfg.prophet, flat_t[rows], flat_u[rows], target[m].reshape(-1)[rows])
        evaluator = ProphetEval(pm, channels)
        f = jax.jit(jax.vmap(lambda x, tt: evaluator(x, tt).astype(jnp.float32)))
        pred = np.concatenate([np.asarray(f(jnp.asarray(flat_u[i:i + 65536]), jnp.asarray(flat_t[i:i + 65536])))
                               for i in range(0, B * N, 65536)])
        prophets.append((pm, channels, evaluator))
        preds.append(pred.reshape(B, N))
    return prophets, np.stack(preds)


def _trees(cfg: CausalConfig, U_pad, lstm_out, target, masks, shape, seed: int):
    """Per copy: K-Means on [last tab_lags rows, LSTM output], a forest on the LSTM's residual
    from [those, the cluster]; (centres, forests, (M, B, N) forest predictions)."""
    from sklearn.cluster import KMeans
    from sklearn.ensemble import RandomForestRegressor

    from ..models.trees import ForestArrays

    B, N = shape
    traj, step = _rows(np.ones((B, N), bool))
    lags = _windows(U_pad, traj, step, cfg.window)[:, -cfg.tab_lags:, :].reshape(B * N, -1)
    rng = np.random.default_rng(seed)
    centres, forests, preds = [], [], []
    for m in range(masks.shape[0]):
        aug = np.concatenate([lags, lstm_out[m].reshape(-1, 1)], axis=1).astype(F32)
        rows = np.flatnonzero(masks[m].reshape(-1))
        if cfg.forest_rows and rows.size > cfg.forest_rows:
            rows = np.sort(rng.choice(rows, cfg.forest_rows, replace=False))
        km = KMeans(n_clusters=min(cfg.n_clusters, rows.size), random_state=seed, n_init=3).fit(aug[rows])
        labels = np.asarray(jax.jit(cluster_labels)(jnp.asarray(aug), jnp.asarray(km.cluster_centers_, jnp.float32)))
        rf_in = np.concatenate([aug, labels[:, None].astype(F32)], axis=1)
        forest = RandomForestRegressor(n_estimators=cfg.n_estimators, max_depth=cfg.max_depth, n_jobs=-1,
                                       random_state=seed).fit(rf_in[rows], target[m].reshape(-1)[rows] -
                                                              lstm_out[m].reshape(-1)[rows])
        arrays = ForestArrays.from_sklearn(forest)
        centres.append(np.asarray(km.cluster_centers_, F32))
        forests.append(arrays)
        preds.append(arrays.predict(rf_in).astype(F32).reshape(B, N))
    return centres, forests, np.stack(preds)


def _net(name: str, cfg: CausalConfig):
    if name == "gbt":
        return None
    if name == "cnn_lstm":
        return CNNLSTMNet(cfg.cnn_filters, cfg.cnn_kernel, cfg.cnn_pool, cfg.cnn_units, cfg.dropout, cfg.cnn_dense)
    units = cfg.prophet_lstm_units if name == "prophet_lstm" else cfg.lstm_units
    return LSTMNet(units, cfg.dropout)


def _mse(a, b):
    return float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))


COST = {"local": 0, "linear": 1, "prophet_lstm": 2, "lstm_kmeans_rf": 3, "cnn_lstm": 4, "gbt": 5, "blend": 6,
        "xgboost": 7}


def _gbt_parts(cfg: CausalConfig, X, target, masks, seed: int):
    """Per copy: XGBoost on the inputs X (B·N, D) of `Side.history` fitted to its target (the residual of its linear
    member); ([regressors], (M, B, N) predictions)."""
    from ..ensemble.stacking import meta_regressor

    M, B, N = target.shape
    rng = np.random.default_rng(seed)
    regs, preds = [], []
    for m in range(M):
        rows = np.flatnonzero(masks[m].reshape(-1))
        if cfg.gbt_rows and rows.size > cfg.gbt_rows:
            rows = np.sort(rng.choice(rows, cfg.gbt_rows, replace=False))
        reg = meta_regressor(cfg.gbt).fit(X[rows], target[m].reshape(-1)[rows])
        regs.append(reg)
        preds.append(reg.predict(X).astype(F32).reshape(B, N))
    return regs, np.stack(preds)


def choose_combination(cols_oof, y_oof, cols_val, y_val, names, cfg: CausalConfig):
    """Candidates fitted on the out-of-fold columns, scored on the validation slice. The best wins,
    unless a cheaper one is within `cfg.tolerance` of it and no worse than the best single column.
    Returns (kind, choice, blend weights or None, xgboost model or None, scores)."""
    from scipy.optimize import nnls

    scores = {f"select:{n}": _mse(cols_val[:, j], y_val) for j, n in enumerate(names)}
    blend = xgb = None
    if "blend" in cfg.combinations:
        blend, _ = nnls(cols_oof.astype(np.float64), y_oof.astype(np.float64))
        scores["blend"] = _mse(cols_val @ blend, y_val)
    if "xgboost" in cfg.combinations:
        from ..ensemble.stacking import meta_regressor

        xgb = meta_regressor(cfg.meta).fit(cols_oof, y_oof)
        scores["xgboost"] = _mse(xgb.predict(cols_val), y_val)
    best = min(scores.values())
    best_member = min(v for k, v in scores.items() if k.startswith("select:"))
    admissible = [k for k, v in scores.items() if v <= best * (1 + cfg.tolerance) and v <= best_member]
    chosen = min(admissible, key=lambda k: (COST.get(k.partition(":")[2] or k, 9), scores[k]))
    kind, _, column = chosen.partition(":")
    return kind, (names.index(column) if column else 0), blend, xgb, scores


def fit_side(name: str, sd: SideData, data: CausalData, cfg: CausalConfig, progress=None) -> FittedSide:
    """Fit one side (see the module doc). `progress(message)` per stage."""
    from ..models.evaluators import ForestEval, XGBTrees

    say = progress or (lambda message: None)
    timings = {}
    B, N = data.shape
    K = data.n_folds
    masks = fold_masks(data, gap=cfg.window)                                     # (K + 1, B, N)
    fit = masks[-1]
    val = data.bands["validation"] & data.usable
    residual = sd.target - sd.analytic
    mean = sd.U[fit].mean(axis=0)
    scale = sd.U[fit].std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    out_mean, out_scale = float(residual[fit].mean()), float(residual[fit].std() or 1.0)
    local_mean, local_scale = float(sd.local[fit].mean()), float(sd.local[fit].std() or 1.0)
    U_std = ((sd.U - mean) / scale).astype(F32)
    L_std = ((sd.local - local_mean) / local_scale).astype(F32)
    Y = ((residual - out_mean) / out_scale).astype(F32)
    rest = ((0.0 - mean) / scale).astype(F32)
    U_pad = _pad(U_std, rest, cfg.window)
    t = data.t0[:, None] + np.arange(N)[None] * data.dt

    start = time.perf_counter()
    poles = extra = None
    history = {"mean": jnp.asarray(mean, jnp.float32), "scale": jnp.asarray(scale, jnp.float32)}
    if cfg.filter_taus:
        poles = np.exp(-data.dt / np.asarray(cfg.filter_taus, np.float64)).astype(F32)
        history["filter_poles"] = jnp.asarray(poles)
    # the filter states and the trees' inputs as the side itself computes them, bit for bit
    X_gbt, filters = Side(name, cfg.window, ()).history(history, sd.U)
    X_gbt = np.asarray(X_gbt).reshape(B * N, -1)
    if filters is not None:
        extra = np.asarray(filters).reshape(B, N, -1)
    say(f"{name}: linear member (ridge on the own port sample, {cfg.window} feature rows"
        + (f" and {len(cfg.filter_taus)} low-pass filters of them" if poles is not None else "")
        + f", {K} folds + refit)")
    local_w, lin_w, lin_b = fit_linear(U_pad, L_std, Y, masks, cfg.window, cfg.ridge_alpha)
    base = predict_linear(U_pad, lin_w, lin_b, cfg.window, (B, N))
    Y = Y[None] - local_w[:, None, None] * L_std[None]                       # (K + 1, B, N): beyond the local gain
    linear = base
    if extra is not None:        # the linear column with the filter states, beside the members' base
        _, hist_w, hist_b = fit_linear(U_pad, np.zeros_like(L_std), Y, masks, cfg.window, cfg.ridge_alpha,
                                       extra=extra)
        linear = predict_linear(U_pad, hist_w, hist_b, cfg.window, (B, N), extra=extra)
    timings["linear"] = time.perf_counter() - start

    val_rows = np.flatnonzero(val.any(axis=1))
    W_val = np.broadcast_to(val[val_rows], (K + 1, val_rows.size, N)).astype(F32)
    names, columns, members, net_params, reports, pieces = ["local", "linear"], [np.zeros_like(linear), linear], [], \
        {}, {}, {}
    for member in cfg.members:
        start = time.perf_counter()
        target = Y - base
        if member == "gbt":
            say(f"{name}: {member}: {K + 1} gradient-boosted tree fits ({cfg.gbt.n_estimators} trees of depth "
                f"{cfg.gbt.max_depth})")
            regs, part = _gbt_parts(cfg, X_gbt, target, masks, cfg.train.seed)
            columns.append(base + part)
            names.append(member)
            members.append(Member(member, None, gbt=XGBTrees(regs[-1].get_booster(), 1)))
            reports[member] = {"seconds": time.perf_counter() - start}
            pieces[member] = {"gbt": regs[-1]}
            timings[member] = time.perf_counter() - start
            continue
        net = _net(member, cfg)
        prophets = centres = forests = None
        prophet_pred = 0.0
        if member == "prophet_lstm":
            say(f"{name}: {member}: {K + 1} Prophet fits on {int(fit.sum())} steps")
            prophets, prophet_pred = _prophet_parts(cfg, U_std, target, masks, t)
            target = target - prophet_pred
        say(f"{name}: {member}: {K + 1} streaming networks in sequence mode")
        res = train_members(net, cfg.train, U_std, target, masks.astype(F32), val_rows, W_val, rest, cfg.window,
                            progress=lambda e, v: say(f"{name}: {member}: epoch {e + 1}, validation MSE "
                                                      f"{np.min(v):.4g}..{np.max(v):.4g}"))
        part = predict_members(net, cfg.train, res.params, U_std, rest, cfg.window)
        if member == "lstm_kmeans_rf":
            say(f"{name}: {member}: K-Means and forests")
            centres, forests, rf = _trees(cfg, U_pad, part, target, masks, (B, N), cfg.train.seed)
            part = part + rf
        columns.append(base + prophet_pred + part)
        names.append(member)
        members.append(Member(member, net, prophet=prophets[-1][2] if prophets else None,
                              centres=centres[-1] if centres else None,
                              forest=ForestEval(forests[-1]) if forests else None, tab_lags=cfg.tab_lags))
        net_params[member] = res.member(K)
        reports[member] = {"epochs": res.epochs.tolist(), "best_epoch": res.best_epoch.tolist(),
                           "best_validation_mse": res.best_val.tolist(), "seconds": time.perf_counter() - start}
        pieces[member] = {"forest": forests[-1].arrays() if forests else None,
                          "centres": centres[-1] if centres else None,
                          "prophet_model": prophets[-1][0] if prophets else None,
                          "prophet_channels": prophets[-1][1] if prophets else None}
        timings[member] = time.perf_counter() - start

    cols = np.stack(columns, axis=-1)                                          # (K + 1, B, N, 2 + J)
    fold_of = np.full((B, N), -1)
    for k in range(K):
        fold_of[data.bands[f"fold{k}"] & fit] = k
    oof_traj, oof_step = _rows(fold_of >= 0)
    cols_oof = cols[fold_of[oof_traj, oof_step], oof_traj, oof_step]
    val_traj, val_step = _rows(val)
    cols_val = cols[K, val_traj, val_step]
    y_oof = Y[fold_of[oof_traj, oof_step], oof_traj, oof_step]
    kind, choice, blend, xgb, scores = choose_combination(cols_oof, y_oof, cols_val, Y[K, val_traj, val_step], names,
                                                          cfg)
    say(f"{name}: combination {kind}{':' + names[choice] if kind == 'select' else ''} "
        f"(validation MSE " + ", ".join(f"{k} {v:.4g}" for k, v in scores.items()) + ")")
    params = {"mean": jnp.asarray(mean, jnp.float32), "scale": jnp.asarray(scale, jnp.float32),
              "out_mean": jnp.float32(out_mean), "out_scale": jnp.float32(out_scale),
              "lin_w": jnp.asarray(lin_w[K]), "lin_b": jnp.float32(lin_b[K]), "local_w": jnp.float32(local_w[K]),
              "local_mean": jnp.float32(local_mean), "local_scale": jnp.float32(local_scale),
              "residual_gain": jnp.float32(1.0), "nets": jax.tree.map(jnp.asarray, net_params)}
    if poles is not None:
        params.update(filter_poles=jnp.asarray(poles), hist_w=jnp.asarray(hist_w[K]), hist_b=jnp.float32(hist_b[K]))
    if kind == "blend":
        params["blend"] = jnp.asarray(blend, jnp.float32)
    side = Side(name, cfg.window, tuple(members), kind, choice, XGBTrees(xgb.get_booster(), 1) if kind == "xgboost"
                else None, cfg.trust)
    report = {"combination": kind, "choice": names[choice] if kind == "select" else None,
              "blend_weights": dict(zip(names, blend.tolist())) if blend is not None else None,
              "validation_mse": scores, "columns": names, "timings_s": timings,
              "members": reports, "n_fit_steps": int(fit.sum()), "n_validation_steps": int(val.sum())}
    return FittedSide(side, params, report, pieces, cols[K], xgb if kind == "xgboost" else None)


def check(fitted: FittedSide, sd: SideData, data: CausalData, rows) -> float:
    """Max |streaming − fitted| of the columns over trajectories `rows` (standardised units): the
    streaming side function reproduces what the fit computed, step by step."""
    cols = fitted.side.sequence(fitted.params, jnp.asarray(sd.U[rows]), jnp.asarray(sd.local[rows]),
                                jnp.asarray(data.t0[rows]), data.dt, columns=True)
    return float(np.max(np.abs(np.asarray(cols) - fitted.columns[rows])))
