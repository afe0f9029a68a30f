"""Float widths in one place."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def wide_float():
    """The widest float JAX computes in right now: `jnp.float64` with x64 on, else `jnp.float32`.

    For times and sums that should keep the most precision available (Prophet's clock, the
    forest's mean over trees) without forcing x64 on."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
