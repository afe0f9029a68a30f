"""Lipschitz constants of a map f: R^n → R^m, from below and from above.

- `sampled_lipschitz_lower_bound`: max ‖f(x) − f(x′)‖ / ‖x − x′‖ over random pairs of samples, the
  paper's "Lipschitz estimate". Any such ratio is a lower bound on the true constant.
- `jacobian_spectral_norm(s)`: the largest singular value of the Jacobian at a point, by power
  iteration on JᵀJ with one `jvp` and one `vjp` per iteration (no Jacobian is formed). The maximum
  over points is again a lower bound on the Lipschitz constant (of a differentiable f).
- `product_of_norms_upper_bound`: for a composition of linear maps and 1-Lipschitz activations,
  the product of the layers' spectral norms bounds the constant from above.
- `modulus_of_continuity_lower_bound`: for piecewise-constant models (trees) whose Jacobian is zero
  almost everywhere: max |f(x) − f(x + δu)| over sampled points and unit directions u, a lower
  bound on ω(δ) = sup_{‖x−x′‖≤δ} ‖f(x) − f(x′)‖.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def sampled_lipschitz_lower_bound(f, inputs, key, n_pairs: int = 10_000):
    """(overall, per output) max ratio over `n_pairs` random pairs of rows of `inputs` (N, n).

    `f` maps a batch (N, n) to (N, m). Pairs of identical rows are skipped.
    """
    i_key, j_key = jax.random.split(key)
    n = inputs.shape[0]
    i = jax.random.randint(i_key, (n_pairs,), 0, n)
    j = jax.random.randint(j_key, (n_pairs,), 0, n)
    x, x2 = inputs[i], inputs[j]
    y, y2 = f(x), f(x2)
    dx = jnp.linalg.norm((x - x2).reshape(n_pairs, -1), axis=1)
    valid = dx > 0
    dy = (y - y2).reshape(n_pairs, -1)
    safe = jnp.where(valid, dx, 1.0)
    overall = jnp.max(jnp.where(valid, jnp.linalg.norm(dy, axis=1) / safe, 0.0))
    per_output = jnp.max(jnp.where(valid[:, None], jnp.abs(dy) / safe[:, None], 0.0), axis=0)
    return overall, per_output


def jacobian_spectral_norm(f, x, key, n_iter: int = 50):
    """σ_max of ∂f/∂x at one point `x` (any shape), by power iteration on JᵀJ."""
    _, vjp = jax.vjp(f, x)
    jvp = lambda v: jax.jvp(f, (x,), (v,))[1]
    v = jax.random.normal(key, x.shape, x.dtype)
    v = v / jnp.linalg.norm(v)

    def iterate(v, _):
        w = vjp(jvp(v))[0]
        return w / (jnp.linalg.norm(w) + 1e-30), None

    v, _ = jax.lax.scan(iterate, v, None, length=n_iter)
    return jnp.linalg.norm(jvp(v))


def jacobian_spectral_norms(f, points, key, n_iter: int = 50):
    """σ_max of the Jacobian at every point of `points` (N, ...), vmapped: the distribution."""
    keys = jax.random.split(key, points.shape[0])
    return jax.vmap(lambda x, k: jacobian_spectral_norm(f, x, k, n_iter))(points, keys)


def product_of_norms_upper_bound(matrices) -> jax.Array:
    """Π ‖W_i‖₂ for a chain x ↦ W_L σ(… σ(W_1 x)) with 1-Lipschitz σ: an upper bound."""
    # on the host: an SVD on XLA:CPU is a LAPACK call that can deadlock its intra-op pool when two
    # run at once (see models/networks._orthogonal)
    return jnp.asarray(np.prod([np.linalg.norm(np.asarray(w, np.float64), ord=2) for w in matrices]))


def modulus_of_continuity_lower_bound(f, inputs, deltas, key, n_directions: int = 8):
    """For each δ: max over rows x of `inputs` (N, n) and random unit u of ‖f(x + δu) − f(x)‖."""
    u = jax.random.normal(key, (n_directions,) + inputs.shape[1:], inputs.dtype)
    u = u / jnp.linalg.norm(u.reshape(n_directions, -1), axis=1).reshape((n_directions,) + (1,) * (inputs.ndim - 1))
    base = f(inputs)
    result = []
    for delta in deltas:
        moved = jnp.stack([f(inputs + delta * direction[None]) for direction in u])  # (D, N, m)
        gap = jnp.linalg.norm((moved - base[None]).reshape(n_directions, inputs.shape[0], -1), axis=-1)
        result.append(jnp.max(gap))
    return jnp.stack(result)
