"""Strict numerics for the tests: float64 available and rank promotion raising.

The simulator still defaults to float32 (SimConfig.dtype); tests that compare against float64
references ask for it explicitly. Tolerances per dtype live in `TOL`.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

TOL = {"float64": dict(rtol=1e-9, atol=1e-11), "float32": dict(rtol=1e-4, atol=1e-6)}
