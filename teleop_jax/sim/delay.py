"""Variable transport delay: a ring buffer of static length read at a dynamic, fractional delay.

The buffer holds the samples before the current step. A read at delay T (seconds) interpolates
linearly between the two samples around t − T, as Simulink's variable transport delay does, so the
output is differentiable in T. When T < dt the newer of the two samples is the current one, which
the caller passes in (it is not in the buffer yet): a zero delay is an algebraic feedthrough.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def buffer_length(max_delay: float, dt: float) -> int:
    """Slots to read any delay in [0, max_delay] at time step dt, rounded up to a power of two so
    that the ring index is a bit mask rather than an integer division (which is slow per lane)."""
    needed = int(math.ceil(max_delay / dt - 1e-9)) + 2
    return 1 << (needed - 1).bit_length()


class LineView:
    """What stands in for a ring buffer while the line adjoint (`sim.adjoint`) traces a step: it
    gives each read its two samples and takes what the step stores, so that no (L, B) array is
    differentiated. `shape` is the buffer's."""

    shape: tuple[int, int]

    def samples(self, step, whole):
        raise NotImplementedError

    def store(self, step, value):
        raise NotImplementedError


def read(buffer, step, delay, dt, current):
    """Values at t_step − delay for a batch of lines.

    `buffer` is (L, B): row `j % L` holds sample j of every line, for j in [step − L, step − 1].
    `delay` and `current` (the sample at `step`, not yet written) are (B,).
    """
    return read_lag(buffer, step, delay / dt, current)


def read_lag(buffer, step, lag, current):
    """`read` at a lag in steps: (B,), or (B, K) for K reads of each line (`current` then 0)."""
    lag = jnp.clip(lag, 0.0, buffer.shape[0] - 1.0)
    whole = jnp.floor(lag)
    frac = lag - whole
    whole = whole.astype(jnp.int32)
    now = whole == 0
    newer, older = samples(buffer, step, whole)
    past = jnp.where(now, 0.0, (1.0 - frac) * newer) + frac * older
    return current * jnp.where(now, 1.0 - frac, 0.0) + past


def samples(buffer, step, whole):
    """Samples step − whole and step − whole − 1 of every line (the first is stale where whole = 0:
    the current sample is not in the buffer yet)."""
    if isinstance(buffer, LineView):
        return buffer.samples(step, whole)
    lane = lanes(buffer.shape[1], whole.ndim)
    mask = buffer.shape[0] - 1
    return buffer[(step - whole) & mask, lane], buffer[(step - whole - 1) & mask, lane]


def lanes(batch: int, ndim: int):
    """The lane index of every element of a (B,) or (B, K) array of reads."""
    return jnp.arange(batch).reshape((-1,) + (1,) * (ndim - 1))


def write(buffer, step, value):
    """Store the (B,) samples of `step` in their row."""
    if isinstance(buffer, LineView):
        return buffer.store(step, value)
    return jax.lax.dynamic_update_slice_in_dim(buffer, value[None], step & (buffer.shape[0] - 1), axis=0)
