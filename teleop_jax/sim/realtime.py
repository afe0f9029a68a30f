"""One loop step at a time, at the latency of a 1 kHz control loop.

`rollout` compiles a whole horizon into one program; a controller on a real device instead calls
one step per control period with the inputs of that period. `Stepper` is that call:

    stepper = Stepper(config, params, channel)          # batch 1 by default
    state = stepper.init()
    for k in range(n):
        state, y = stepper(state, k, f_star, t_f, t_b, noise)   # y: (len(stepper.signals), batch)
    loop_state = stepper.unpack(state)                  # the simulator's LoopState, for inspection

It is `sim.loop.step`, unchanged, with two things around it that are pure overhead otherwise:

* the state travels as one flat buffer per dtype, donated to the next call, and the recorded
  signals as one array, so that a call moves 3 + 1 buffers instead of the state's ~20 leaves;
* `use_one_core()` keeps the process on one core, and must run before JAX starts: XLA:CPU sizes
  its thread pool from the cores the process may use then. A step of one trajectory is a few
  dozen small kernels, and on a 2-core pool the runtime hands them between threads; the handoffs
  cost more than the kernels (measured on the learned channel, `benchmarks/verify.py`: p50 160 µs
  and p99 355 µs on 2 cores, 50 µs and 127 µs on one). A real-time loop runs on an isolated
  core anyway.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from .step import init_state, step


class Stepper:
    """`step(config, params, channel, ...)` for `batch` trajectories as one jitted call on flat buffers.

    The recorded signals are `config.record` without `t`, in that order (`self.signals`)."""

    def __init__(self, config, params, channel, batch: int = 1):
        self.config, self.batch = config, batch
        self.signals = tuple(name for name in config.record if name != "t")
        leaves, self._tree = jax.tree.flatten(init_state(config, batch, channel))
        self._layout = [(leaf.shape, jnp.dtype(leaf.dtype)) for leaf in leaves]
        self._dtypes = sorted({dtype for _, dtype in self._layout}, key=str)
        params = params.astype(config.dtype)

        def flat_step(buffers, k, f_star, t_f, t_b, noise):
            new, record = step(config, params, channel, self.unpack(buffers), k, f_star, t_f, t_b, noise)
            outputs = jnp.stack([record[name] for name in self.signals]) if self.signals else jnp.zeros((0, batch))
            return self._pack(jax.tree.leaves(new)), outputs

        self._step = jax.jit(flat_step, donate_argnums=0)
        self._init = self._pack(leaves)

    def _pack(self, leaves):
        return tuple(jnp.concatenate([jnp.ravel(leaf) for leaf, (_, dtype) in zip(leaves, self._layout) if dtype == d])
                     for d in self._dtypes)

    def init(self):
        """The loop at rest (fresh buffers: the call donates the ones it is given)."""
        return tuple(jnp.array(b, copy=True) for b in self._init)

    def unpack(self, buffers):
        """The flat buffers back as the simulator's `LoopState`."""
        offset = {d: 0 for d in self._dtypes}
        leaves = []
        for shape, dtype in self._layout:
            i, n = self._dtypes.index(dtype), int(np.prod(shape, dtype=np.int64))
            leaves.append(buffers[i][offset[dtype]:offset[dtype] + n].reshape(shape))
            offset[dtype] += n
        return jax.tree.unflatten(self._tree, leaves)

    def __call__(self, buffers, k, f_star, t_f, t_b, noise):
        """One step at t_k = k·dt: (B,) force, delays and (B, 2) noise in; new buffers and the signals out."""
        return self._step(buffers, np.int32(k), f_star, t_f, t_b, noise)


def use_one_core(core: int | None = None) -> int:
    """Restrict this process to one core (default: the last it may use) before JAX starts, so that
    XLA:CPU's pools have one thread. Linux only; raises once JAX's CPU client exists, where it
    would no longer change the pools."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError("use_one_core() must run before the first JAX computation: XLA's thread pools exist")
    if not hasattr(os, "sched_setaffinity"):
        raise RuntimeError("use_one_core() needs per-process CPU affinity (Linux)")
    core = max(os.sched_getaffinity(0)) if core is None else core
    os.sched_setaffinity(0, {core})
    return core
