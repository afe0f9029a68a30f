"""Variable transport delay: a ring buffer of static length read at a dynamic, fractional delay.

The buffer holds the samples before the current step. A read at delay T (seconds) interpolates
linearly between the two samples around t − T, as Simulink's variable transport delay does, so the
output is differentiable in T. When T < dt the newer of the two samples is the current one, which
the caller passes in (it is not in the buffer yet): a zero delay is an algebraic feedthrough.
"""

from __future__ import annotations

import math

import jax.numpy as jnp


def buffer_length(max_delay: float, dt: float) -> int:
    """Slots needed to read any delay in [0, max_delay] at time step dt."""
    return int(math.ceil(max_delay / dt - 1e-9)) + 2


def read(buffer, step, delay, dt, current):
    """Value at t_step − delay. `buffer[j % L]` holds sample j for j in [step − L, step − 1]."""
    length = buffer.shape[0]
    lag = jnp.clip(delay / dt, 0.0, length - 1.0)
    whole = jnp.floor(lag)
    frac = lag - whole
    whole = whole.astype(jnp.int32)
    newer = jnp.where(whole == 0, current, buffer[(step - whole) % length])
    older = buffer[(step - whole - 1) % length]
    return (1.0 - frac) * newer + frac * older


def write(buffer, step, value):
    return buffer.at[step % buffer.shape[0]].set(value)
