"""Strict numerics for the tests: float64 available and rank promotion raising.

The simulator still defaults to float32 (SimConfig.dtype); tests that compare against float64
references ask for it explicitly.
"""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
