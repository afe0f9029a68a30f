"""teleop-jax: delayed bilateral teleoperation in JAX — simulate, learn the channel, verify."""

import os as _os
import sys as _sys
import warnings as _warnings

__version__ = "0.1.0"

# XLA:CPU runs a while loop (every `lax.scan`: the simulator's step loop, the learned channel, the
# recurrent networks) as one kernel launch per fused operation per iteration, unless the loop moves
# fewer bytes than this option, in which case the whole loop is compiled into one function. XLA's
# default (1 KiB) leaves every loop of this package on the per-kernel path; the threshold below
# hoists them all. Measured on 2 cores (docs/performance.md): the step loop 9x faster at batch 1,
# up to 2.5x at batch 256. A loop the one-function emitter cannot take stays on the per-kernel
# path: one that holds a scatter (the line adjoint keeps its scatters out of its inner loop). Set the
# option in XLA_FLAGS yourself (XLA's default:
# `--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024`) and it is left alone;
# so is any other `xla_backend_extra_options` (the flag takes one list).
LOOP_HOISTING_OPTION = "xla_cpu_small_while_loop_byte_threshold"
LOOP_HOISTING_BYTES = 10**15


def _hoist_loops() -> None:
    flags = _os.environ.get("XLA_FLAGS", "")
    if "xla_backend_extra_options" in flags:
        return
    _os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_extra_options={LOOP_HOISTING_OPTION}={LOOP_HOISTING_BYTES}".strip()
    if "jax" in _sys.modules:
        try:
            from jax._src import xla_bridge

            started = xla_bridge.backends_are_initialized()
        except (ImportError, AttributeError):
            started = False
        if started:
            _warnings.warn("teleop_jax was imported after JAX had started its backend, so XLA:CPU keeps its "
                           "per-kernel loops (several times slower at small batches): import teleop_jax "
                           "before running anything with JAX", RuntimeWarning, stacklevel=3)


_hoist_loops()
