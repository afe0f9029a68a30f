"""The verification numbers of a run, and the report they go into.

What each number is (see docs/verify.md):

* **Paper's metrics** (Algorithm 6, Table "Stability and Passivity Analysis of the Meta-Model"),
  computed as the paper defines them, on the test meta-features with the XGBoost library itself:
  - "Lipschitz estimate" L: max ‖f(x₁) − f(x₂)‖ / ‖x₁ − x₂‖ over random pairs of test
    meta-features, overall and per output; "Avg. Lipschitz" is the mean of the per-output values
    (the paper's 0.4467 = (0.860 + 0.033) / 2). Any sampled ratio is a **lower bound** on the
    Lipschitz constant; the meta-learner is piecewise constant (trees), so its true constant is
    infinite (it jumps), whatever the sample says.
  - "passivity ratio": the share of test samples with ‖y‖ ≤ ‖u‖ (u the meta-features, y the
    output). That is **sample-wise non-expansiveness**, not passivity: it says nothing about
    energy over time (the closed-loop check does).
* **Jacobian spectral norms** σ_max(∂f/∂x) of the differentiable members, by power iteration
  (`jvp` / `vjp`) at every test window (a subsample with --quick): max, mean, percentiles. Each is
  a **lower bound** on that member's Lipschitz constant (local gains actually reached). Prophet's
  regression part is affine in the regressors: its Jacobian is the exact 2 × 3 matrix of
  coefficients, so its norm is exact (lower = upper bound) at each t.
* **Upper bounds** where computable: products of layer spectral norms for chains of linear maps and
  1-Lipschitz activations. The LSTM layers are not bounded (a sound bound over a 20–100 step
  recurrence grows geometrically with the window and is vacuous), so no member containing an LSTM
  gets an upper bound: the report says "not computed" and lists the factors that are bounded
  (convolution, max-pool = 1, ReLU = 1, dense layers).
* **Modulus of continuity** ω(δ) of the tree models (random-forest member, XGBoost meta-learner,
  whole stack), piecewise constant so their Jacobian is zero almost everywhere: max ‖f(x + δu) −
  f(x)‖ over test points and random unit directions u, a **lower bound** on ω(δ).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from .closed_loop import markdown as closed_loop_markdown
from .lipschitz import (jacobian_spectral_norm, jacobian_spectral_norms, modulus_of_continuity_lower_bound,
                        sampled_lipschitz_lower_bound)
from .passivity import non_expansive_share
from teleop_jax.dtypes import wide_float
from teleop_jax.io.atomic import write_text
from teleop_jax.io.jsonfile import write_json
from teleop_jax.models.networks import dense_layers

PERCENTILES = (5, 25, 50, 75, 95, 99)
DELTAS = (0.01, 0.1, 0.5)


def distribution(values) -> dict:
    v = np.asarray(values, np.float64)
    out = {"n": int(v.size), "max": float(v.max()), "mean": float(v.mean())}
    out.update({f"p{p}": float(np.percentile(v, p)) for p in PERCENTILES})
    return out


# --------------------------------------------------------------------------- the paper's metrics

def paper_metrics(meta_predict, meta_features, key, n_pairs: int = 10_000) -> dict:
    """Algorithm 6 on the test meta-features. `meta_predict` maps (n, 2L) → (n, 2) (the library's)."""
    f = lambda x: jnp.asarray(meta_predict(np.asarray(x, np.float32)), wide_float()).reshape(-1, 2)
    feats = jnp.asarray(meta_features)
    overall, per_output = sampled_lipschitz_lower_bound(f, feats, key, n_pairs)
    per_output = np.asarray(per_output, np.float64)
    ratio = float(non_expansive_share(feats, f(feats)))
    return {"lipschitz_estimate": {"kind": "lower bound (sampled ratio over random pairs)", "n_pairs": int(n_pairs),
                                   "avg": float(per_output.mean()), "N1": float(per_output[0]),
                                   "M2": float(per_output[1]), "overall_norm": float(overall)},
            "passivity_ratio": {"kind": "sample-wise non-expansiveness ||y|| <= ||u||, not passivity",
                                "value": ratio, "n_samples": int(feats.shape[0])}}


def sampled_lipschitz(f_batch, inputs, key, n_pairs) -> dict:
    overall, per_output = sampled_lipschitz_lower_bound(f_batch, jnp.asarray(inputs), key, n_pairs)
    per_output = np.asarray(per_output, np.float64)
    return {"kind": "lower bound", "overall_norm": float(overall), "N1": float(per_output[0]),
            "M2": float(per_output[1]), "avg": float(per_output.mean()), "n_pairs": int(n_pairs)}


# --------------------------------------------------------------------------- Jacobians and bounds

def _spectral(matrix) -> float:
    return float(np.linalg.norm(np.asarray(matrix, np.float64).reshape(matrix.shape[0], -1)
                                if np.ndim(matrix) > 2 else np.asarray(matrix, np.float64), ord=2))


def _conv_norm(kernel, length, key) -> float:
    """Spectral norm of a 'valid' 1-D convolution (no bias) over `length` steps, exact for a linear map
    up to power-iteration convergence (200 iterations)."""
    k = jnp.asarray(kernel, jnp.float32)
    conv = nn.Conv(k.shape[-1], (k.shape[0],), padding="VALID", use_bias=False)
    lin = lambda x: conv.apply({"params": {"kernel": k}}, x[None])[0]
    return float(jacobian_spectral_norm(lin, jnp.zeros((length, k.shape[1]), jnp.float32), key, n_iter=200))


def network_bounds(name: str, net, window: int, key) -> dict:
    """Layer factors that are bounded, and the overall upper bound (None when an LSTM is inside)."""
    p = net.params
    factors = {}
    if "Conv_0" in p:
        factors["Conv_0 (exact norm of the linear map)"] = _conv_norm(p["Conv_0"]["kernel"], window, key)
        factors["ReLU, max-pool"] = 1.0
    dense = dense_layers(p)
    for d in dense:
        factors[f"{d} (‖W‖₂)"] = _spectral(np.asarray(p[d]["kernel"]))
    if len(dense) > 1:
        factors["ReLU"] = 1.0
    has_lstm = any(k.startswith("LSTM") for k in p)
    bounded = float(np.prod(list(factors.values()))) if factors else float("nan")
    return {"upper_bound": None if has_lstm else bounded,
            "upper_bound_note": ("not computed: the LSTM layer is not bounded; the product of the other "
                                 "layers' factors is given, the LSTM's gain would multiply it") if has_lstm else
                                "product of layer spectral norms",
            "bounded_factors": factors, "product_of_bounded_factors": bounded}


_NORMS = {}


def _network_norms(net, points, key, n_iter):
    """σ_max at every point for one network; networks with the same module share one compile
    (the parameters are an argument, not constants)."""
    cache_key = (net.module, n_iter)
    if cache_key not in _NORMS:
        module = net.module

        def norms(params, pts, k):
            f = lambda x: module.apply({"params": params}, x.astype(jnp.float32)[None])[0]
            return jacobian_spectral_norms(f, pts, k, n_iter)
        _NORMS[cache_key] = jax.jit(norms)
    return _chunked(lambda pts, k: _NORMS[cache_key](net.params, pts, k), points, key)


def _chunked(fn, points, key, *rest, chunk: int = 1024):
    """fn(points[i:i+chunk], key_i, *rest[i:i+chunk]) over chunks (bounded memory on large test sets),
    the last chunk padded so that one compile serves all."""
    n = points.shape[0]
    if n <= chunk:
        return fn(points, key, *rest)
    out = []
    for j, i in enumerate(range(0, n, chunk)):
        parts = [a[i:i + chunk] for a in (points, *rest)]
        m = parts[0].shape[0]
        if m < chunk:
            parts = [jnp.concatenate([a, jnp.repeat(a[-1:], chunk - m, axis=0)]) for a in parts]
        out.append(fn(parts[0], jax.random.fold_in(key, j), *parts[1:])[:m])
    return jnp.concatenate(out)


def jacobian_section(ens, X, t, key, n_iter: int = 50) -> dict:
    """σ_max of the Jacobian (window → outputs) of every network and differentiable member."""
    X = jnp.asarray(X, jnp.float32)
    t = np.asarray(t, np.float64)
    out = {}
    keys = jax.random.split(key, len(ens.networks) + 3)
    for i, (name, net) in enumerate(ens.networks.items()):
        start = time.perf_counter()
        norms = _network_norms(net, X, keys[i], n_iter)
        entry = {"kind": "lower bound (local gains at test windows)", "sigma_max": distribution(norms)}
        entry.update(network_bounds(name, net, ens.window, keys[-1]))
        ub = entry["upper_bound"]
        entry["gap"] = None if ub is None else ub / max(entry["sigma_max"]["max"], 1e-30)
        entry["seconds"] = time.perf_counter() - start
        out[name] = entry
    if "prophet_lstm" in ens.members:
        member = ens.members["prophet_lstm"]
        tw = jnp.asarray(t, wide_float())
        start = time.perf_counter()
        member_norms = jax.jit(lambda pts, k, tt: jax.vmap(
            lambda x, ti, ki: jacobian_spectral_norm(lambda w: member(w, ti), x, ki, n_iter))(
                pts, tt, jax.random.split(k, pts.shape[0])))
        norms = _chunked(member_norms, X, keys[-2], tw)
        out["prophet_lstm (member: Prophet + residual LSTMs)"] = {
            "kind": "lower bound", "sigma_max": distribution(norms), "upper_bound": None,
            "upper_bound_note": "not computed (contains LSTMs)", "gap": None, "seconds": time.perf_counter() - start}
        # Prophet's regression part: exact Jacobian (2 × 3) w.r.t. the last input row, per t
        uniq = np.unique(t)
        wide = wide_float()
        grad_at = jax.jit(jax.vmap(lambda tt: jnp.stack([pr.gradient(tt) for pr in ens.prophets])))
        grads = np.asarray(grad_at(jnp.asarray(uniq, wide)))                       # (n_t, 2, 3)
        exact = np.asarray([np.linalg.norm(g.astype(np.float64), ord=2) for g in grads])
        out["prophet (regression part)"] = {
            "kind": "exact (affine in the regressors): lower = upper bound",
            "sigma_max": distribution(exact), "upper_bound": float(exact.max()), "gap": 1.0,
            "coefficients_at_first_t": grads[0].tolist()}
    return out


def modulus_section(ens, X, t, meta_features, key, deltas=DELTAS, n_directions: int = 8) -> dict:
    """ω(δ) lower bounds of the piecewise-constant parts."""
    X = jnp.asarray(X, jnp.float32)
    tw = jnp.asarray(t, wide_float())
    k1, k2, k3 = jax.random.split(key, 3)
    out = {}
    if "lstm_kmeans_rf" in ens.members:
        m = ens.members["lstm_kmeans_rf"]
        f = jax.jit(jax.vmap(lambda x: m(x, 0.0)))
        out["lstm_kmeans_rf (member, window → output)"] = _omega(f, X, deltas, k1, n_directions)
    meta = jax.jit(jax.vmap(ens.meta))
    out["xgboost meta-learner (meta-features → output)"] = _omega(meta, jnp.asarray(meta_features, jnp.float32),
                                                                 deltas, k2, n_directions)
    stack = jax.jit(jax.vmap(lambda x, tt: ens(x, tt)))
    out["stack (window → output)"] = _omega(lambda x: stack(x, tw[:x.shape[0]]), X, deltas, k3, n_directions)
    return out


def _omega(f, inputs, deltas, key, n_directions):
    vals = modulus_of_continuity_lower_bound(f, inputs, list(deltas), key, n_directions)
    return {"kind": "lower bound on ω(δ) = sup ‖f(x) − f(x′)‖, ‖x − x′‖ ≤ δ",
            "omega": {str(d): float(v) for d, v in zip(deltas, np.asarray(vals))},
            "n_points": int(inputs.shape[0]), "n_directions": int(n_directions)}


def latency(ens, window, t, n_calls: int = 300) -> dict:
    """Streaming latency of one call of the whole stack on one window, jitted (seconds)."""
    f = jax.jit(lambda x, tt: ens(x, tt))
    x = jnp.asarray(window, jnp.float32)
    tt = jnp.asarray(t, wide_float())
    f(x, tt).block_until_ready()
    times = []
    for _ in range(n_calls):
        s = time.perf_counter()
        f(x, tt).block_until_ready()
        times.append(time.perf_counter() - s)
    times = np.asarray(times)
    return {"p50_ms": 1e3 * float(np.percentile(times, 50)), "p99_ms": 1e3 * float(np.percentile(times, 99)),
            "n_calls": int(n_calls), "note": "one window, batch 1, jitted, host CPU"}


# --------------------------------------------------------------------------- report assembly

def _f(v, spec=".4g"):
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def markdown(result: dict, figure_names: dict | None = None) -> str:
    """verify.md of a paper-recipe verification result (as `teleop-jax verify` computes it or
    verify.json holds it; a causal run's is `verify.causal.report_markdown`). `figure_names` renames
    the figures it links (`teleop-jax paper` copies them as fig_*.png)."""
    r = result
    renamed = figure_names or {}
    fig = lambda name: renamed.get(name, name)  # noqa: E731
    lines = [f"# Verification of run `{r['run']}`", "",
             f"Dataset `{r['dataset']}`, {r['n_test']} test windows of {r['window']} steps"
             f"{' (subsample of ' + str(r['n_jacobian']) + ' for the Jacobians)' if r['n_jacobian'] < r['n_test'] else ''}; "
             f"{'quick' if r['quick'] else 'full'} mode, seed {r['seed']}, {r['seconds']:.1f} s.", ""]
    c = r["equivalence"]
    lines += ["## The ensemble as one JAX function", "",
              "Max |JAX − library| on the test windows (standardised units):", "",
              "| part | max abs difference | max abs value |", "|---|---|---|"]
    for k, v in c.items():
        lines.append(f"| {k} | {_f(v['max_abs_diff'], '.3g')} | {_f(v['max_abs_value'], '.3g')} |")
    p = r["paper_metrics"]
    L, pr = p["lipschitz_estimate"], p["passivity_ratio"]
    lines += ["", "## The paper's metrics (Algorithm 6), on the test meta-features", "",
              "| metric | value | what it is |", "|---|---|---|",
              f"| Avg. Lipschitz (L) | {_f(L['avg'])} | mean of the per-output sampled ratios: a lower bound |",
              f"| L for output 1 (N1) | {_f(L['N1'])} | sampled, {L['n_pairs']} pairs: lower bound |",
              f"| L for output 2 (M2) | {_f(L['M2'])} | sampled: lower bound |",
              f"| L (vector norm) | {_f(L['overall_norm'])} | sampled: lower bound |",
              f"| Passivity ratio | {100 * pr['value']:.2f} % | share with ‖y‖ ≤ ‖u‖: sample-wise non-expansiveness, "
              "not passivity |", "",
              "The meta-learner is a sum of trees, piecewise constant: its true Lipschitz constant is infinite "
              "(see ω(δ) below); a sampled ratio only says how far apart sampled points are on average.", ""]
    s = r["stack_lipschitz"]
    lines += [f"Whole stack, window → output (sampled, {s['n_pairs']} pairs, lower bound): N1 {_f(s['N1'])}, "
              f"M2 {_f(s['M2'])}, avg {_f(s['avg'])}, vector {_f(s['overall_norm'])}.", ""]
    lines += ["## Jacobian spectral norms (power iteration, window → output)", "",
              "| part | kind | max σ | p50 | p95 | p99 | upper bound | gap (upper / max σ) |",
              "|---|---|---|---|---|---|---|---|"]
    for k, v in r["jacobians"].items():
        d = v["sigma_max"]
        ub = v.get("upper_bound")
        lines.append(f"| {k} | {v['kind'].split(' (')[0]} | {_f(d['max'])} | {_f(d['p50'])} | {_f(d['p95'])} | "
                     f"{_f(d['p99'])} | {_f(ub) if ub is not None else 'not computed'} | {_f(v.get('gap'))} |")
    lines.append("")
    for k, v in r["jacobians"].items():
        if v.get("bounded_factors"):
            fac = ", ".join(f"{a} {_f(b)}" for a, b in v["bounded_factors"].items())
            lines.append(f"* {k}: {v['upper_bound_note']}; bounded factors: {fac} "
                         f"(product {_f(v['product_of_bounded_factors'])}).")
    lines += ["", "## Modulus of continuity of the tree parts (lower bounds on ω(δ))", "",
              "| part | " + " | ".join(f"ω({d})" for d in DELTAS) + " |", "|---|" + "---|" * len(DELTAS)]
    for k, v in r["modulus"].items():
        lines.append(f"| {k} | " + " | ".join(_f(v["omega"][str(d)]) for d in DELTAS) + " |")
    loop = closed_loop_markdown(r["closed_loop"])
    for old, new in renamed.items():                     # the figures as the reader finds them
        loop = [line.replace(f"]({old})", f"]({new})") for line in loop]
    lines += [""] + loop
    lines += ["", f"Jacobian spectral norms per network: [{fig('verify_jacobians.png')}]({fig('verify_jacobians.png')})"]
    lat = r.get("latency")
    if lat:
        lines += ["", f"Streaming latency of one stack evaluation (one window, jitted, this CPU): p50 "
                      f"{lat['p50_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms over {lat['n_calls']} calls. A simulator "
                      "step evaluates the channel more than once (the linearised implicit solve: two jvps and an "
                      "evaluation, and again per passivity-controller pass), so this is not the cost of a loop step."]
    lines.append("")
    return "\n".join(lines)


def write(result: dict, out_dir, render=markdown) -> None:
    """verify.json and verify.md (`render(result)`: the recipe's markdown)."""
    out = Path(out_dir)
    write_json(out / "verify.json", result)
    write_text(out / "verify.md", render(result))
