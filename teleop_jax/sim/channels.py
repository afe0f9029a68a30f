"""The 2-port communication channels.

Port signals: M1 enters at the master, M2 leaves at the slave; N2 enters at the slave, N1 leaves at
the master. Each built-in channel is a pure function of the current inputs (M1, N2), the wave
impedance b, and two delay-line readers; it returns (N1, M2) and the values it sends down the
forward (master → slave) and backward (slave → master) lines this step. Equations: Chen et al.,
IEEE Access 2018, eqs. 4, 5, 18, 19, 30, 31 (see the model spec).

A learned channel is any function of the last `window` steps of its inputs (M1, N2, T_f, T_b)
and a state of its own: see `LearnedChannel`.
"""

from __future__ import annotations

from typing import Any, Callable

from flax import struct


def modified_wave(b, m1, n2, read_forward, read_backward):
    """N1 = b·M1 + N2(t − T_b);  M2 = (N1(t − T_f) − N2) / b. The lines carry N1 and N2."""
    n1 = b * m1 + read_backward(n2)
    m2 = (read_forward(n1) - n2) / b
    return n1, m2, n1, n2


def original_wave(b, m1, n2, read_forward, read_backward):
    """N1 = N2(t − T) + b(M1 − M1(t − T));  M2 = M1(t − T) + (N2 − N2(t − T)) / b. Lines carry M1, N2."""
    m1_delayed = read_forward(m1)
    n2_delayed = read_backward(n2)
    n1 = n2_delayed + b * (m1 - m1_delayed)
    m2 = m1_delayed + (n2 - n2_delayed) / b
    return n1, m2, m1, n2


def pure_delay(b, m1, n2, read_forward, read_backward):
    """N1 = N2(t − T_b);  M2 = M1(t − T_f). Not passive; unstable with the paper's gains."""
    del b
    return read_backward(n2), read_forward(m1), m1, n2


BUILTIN_CHANNELS: dict[str, Callable] = {
    "modified-wave": modified_wave,
    "wave": original_wave,
    "pure-delay": pure_delay,
}
CHANNEL_NAMES = (*BUILTIN_CHANNELS, "learned")


@struct.dataclass
class LearnedChannel:
    """A channel given by a function of its input history.

    ``apply(params, history, state) -> (n1, m2, new_state)`` where `history` has shape
    ``(window, 4)``: columns M1, N2, T_f, T_b (delays in seconds), oldest row first, and the last
    row is the current step (so the function may feed the current inputs through). Steps before
    t = 0 are zeros. `params` are array leaves (differentiable, changing them does not retrace);
    `apply` and `window` are static. `init_state` is the function's own state at t = 0 (any PyTree,
    for example an LSTM carry; an empty tuple if it has none).
    """

    params: Any
    init_state: Any = ()
    apply: Callable = struct.field(pytree_node=False, default=None)
    window: int = struct.field(pytree_node=False, default=100)
