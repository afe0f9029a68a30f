"""The 2-port communication channel as a value the loop takes.

Port signals: M1 enters at the master, M2 leaves at the slave; N2 enters at the slave, N1 leaves at
the master. Power into the channel is ``M1·N1 − M2·N2``.

**The protocol.** A channel is a PyTree (arrays are leaves, settings are static fields) with

* ``affine`` (bool): its outputs are affine in this step's port inputs (M1, N2). Then the loop
  evaluates it once per step on symbolic inputs (`affine.Affine`) and solves the implicit step
  exactly; otherwise the loop linearises it with `jax.jvp` (a Rosenbrock–Euler step).
* ``causal`` (bool): each side uses only its own port and what has arrived over the network (see
  "Network causality" in docs/model.md). The tests check it for every registered channel.
* ``init(batch, config) -> state``: delay lines, recurrent carries, ring buffers, at rest.
* ``outputs(params, state, ports) -> (n1, m2, memo)``: this step's outputs at both ports, and a
  dict of what `update` needs (values sent down the lines, new carries). The loop evaluates every
  `Affine` in `memo` at the solved velocities. Optional entries ``"rx_m"`` and ``"rx_s"``: what
  the master and the slave received over the network this step (recordable signals).
* ``update(params, state, memo, ports, keep) -> state``: the next state; here `ports` carries the
  solved values of this step, outputs `n1`, `m2` included. `keep` (B,) is False for a trajectory
  that has diverged: its state must stay frozen (`freeze`).
* ``damping(state, memo, system) -> PortAction``: the passivity controller's hook
  (`passivity.PassivityControlled`): this step's outputs become
  ``(1 − master_scale)·(N1 + alpha·M1)`` and ``(1 − slave_scale)·M2``. Plain channels do nothing.

A channel's delay lines are `Lines` in its state, read only through `delay.read` / `delay.read_lag`
and written once per step through `delay.write` (`write_lines`): in reverse mode the line adjoint
(`adjoint.py`) hands the channel views in place of the buffers.

`ChannelBase` gives the defaults, `Wrapper` those of a channel around an ``inner`` one
(`passivity.PassivityControlled`, `observer.HeldNoiseObserver`). The built-in laws are
`DelayLineChannel`s: one ring buffer per direction, read at the step's delays (`delay.read`),
and a law that maps the current inputs and the readers to (N1, M2) and the values to send. Equations: Chen et al., IEEE Access 2018,
eqs. 4, 5, 18, 19, 30, 31. `WindowChannel` is a function of the last `window` samples of both
ports (the paper's offline recipe as a channel; not network-causal).

Names exist only in the registry (`teleop_jax.registry`) that the CLI and the configs use; a
researcher adds a channel with one class and one registry entry.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from . import delay as delay_line


class Ports(NamedTuple):
    """What a channel sees at step k: the port inputs (`Affine` in the unknown velocities for an
    affine channel), this step's delays (B,) in seconds at which each side reads its lines (the
    network's delays; on a packet network the age of the newest packet each side holds, whole
    steps: `packets.py`), the step index and the time step. In
    `update`, every field holds the solved value and `n1`, `m2` the outputs the ports got."""

    k: Any
    m1: Any
    n2: Any
    t_f: Any
    t_b: Any
    dt: float
    n1: Any = None
    m2: Any = None


class PortAction(NamedTuple):
    """What the passivity controller does to this step's outputs:
    ``N1 ← (1 − master_scale)·(N1 + alpha·M1)`` and ``M2 ← (1 − slave_scale)·M2``."""

    alpha: Any = 0.0
    master_scale: Any = 0.0
    slave_scale: Any = 0.0


class StepSystem(NamedTuple):
    """The implicit step as the passivity controller sees it: the two residuals and the port
    signals as `Affine` expressions in the unknown velocities (exact for an affine channel, the
    linearisation otherwise), the channel energy before the step and the time step."""

    master: Any
    slave: Any
    m1: Any
    n1: Any
    m2: Any
    n2: Any
    energy: Any
    dt: float


def freeze(keep, new, old):
    """`new` where `keep`, else `old`, for batch-first leaves of any rank."""
    return jax.tree.map(lambda a, b: jnp.where(keep.reshape(keep.shape + (1,) * (a.ndim - 1)), a, b), new, old)


class ChannelBase:
    """Defaults of the protocol: affine, causal, no state, no damping."""

    affine = True
    causal = True
    # Trajectories a forward evaluation steps together (`SimConfig.chunk`, used by `evaluate`):
    # small groups keep a delay-line channel's lines in cache (3x faster at batch 1 024 with the
    # passivity controller); 0, the whole batch, for a channel whose step is matrix products.
    group = 128
    # (κ_m, κ_s) for the passivity controller around this channel (`passivity.PassivityControlled`)
    controller_shares = (0.0, 0.0)

    def init(self, batch: int, config):
        return ()

    def update(self, params, state, memo, ports: Ports, keep):
        return state

    def damping(self, state, memo, system: StepSystem) -> PortAction:
        return PortAction()


class Wrapper(ChannelBase):
    """A channel around another, its field `inner`: affine, causal and grouped as `inner` is."""

    @property
    def affine(self):
        return self.inner.affine

    @property
    def causal(self):
        return self.inner.causal

    @property
    def group(self):
        return getattr(self.inner, "group", 0)


# --------------------------------------------------------------------------- delay-line laws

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


# The analytic laws by name: what a dataset is generated with, and the registry's built-in channels
# (`teleop_jax.registry`, which also names the learned and composed ones).
LAWS = {"modified-wave": modified_wave, "wave": original_wave, "pure-delay": pure_delay}


@struct.dataclass
class Lines:
    """One ring buffer per direction, (L, B): row j % L holds the value sent at step j."""

    forward: Any
    backward: Any


def empty_lines(batch: int, config) -> Lines:
    line = jnp.zeros((config.buffer_length, batch), config.dtype)
    return Lines(line, line)


def write_lines(lines: Lines, k, forward, backward, keep) -> Lines:
    """Store this step's sent values (zeros for a diverged trajectory, whose records are NaN)."""
    return Lines(delay_line.write(lines.forward, k, jnp.where(keep, forward, 0.0)),
                 delay_line.write(lines.backward, k, jnp.where(keep, backward, 0.0)))


@struct.dataclass
class DelayLineChannel(ChannelBase):
    """A channel law over two delay lines: ``law(b, m1, n2, read_forward, read_backward) ->
    (n1, m2, sent_forward, sent_backward)``, where ``read_forward(current)`` is the forward line at
    delay T_f (``current``, the value this step sends, is the newer interpolation point when
    T_f < dt), likewise backward. The slave's outputs read only the forward line and its own port,
    the master's only the backward line and its own port, so the law is network-causal when it is
    written in that shape (the built-in ones are)."""

    law: Callable = struct.field(pytree_node=False, default=modified_wave)

    def init(self, batch: int, config) -> Lines:
        return empty_lines(batch, config)

    def outputs(self, params, state: Lines, ports: Ports):
        received = {}

        def reader(line, delay, name):
            def read(current):
                received[name] = delay_line.read(line, ports.k, delay, ports.dt, current)
                return received[name]
            return read

        n1, m2, forward, backward = self.law(params.b, ports.m1, ports.n2, reader(state.forward, ports.t_f, "rx_s"),
                                             reader(state.backward, ports.t_b, "rx_m"))
        return n1, m2, dict(received, forward=forward, backward=backward)

    def update(self, params, state: Lines, memo, ports: Ports, keep) -> Lines:
        return write_lines(state, ports.k, memo["forward"], memo["backward"], keep)


# --------------------------------------------------------------------------- a window of both ports

@struct.dataclass
class WindowState:
    history: Any   # (B, window − 1, 4) the previous rows of (M1, N2, T_f, T_b), oldest first
    own: Any       # the function's own state, batch-first


@struct.dataclass
class WindowChannel(ChannelBase):
    """A channel given by a function of the last `window` samples of both ports.

    ``apply(params, history, state) -> (n1, m2, new_state)`` for one trajectory, where `history`
    is ``(window, 4)``: columns M1, N2, T_f, T_b (delays in seconds), oldest row first, the last
    row the current step. Rows before t = 0 are zeros. `params` are array leaves (differentiable;
    new values do not retrace); `apply` and `window` are static; `init_state` is the function's
    own state at t = 0 (any PyTree, e.g. a step counter; ``()`` if none).

    The master's N1 may depend on N2 now, and the slave's M2 on M1 now: samples that have not
    crossed the network. This is the paper's offline recipe as a channel — **not network-causal**
    — and, being nonlinear, it is linearised by the loop (two `jvp`s per step).
    """

    params: Any
    init_state: Any = ()
    apply: Callable = struct.field(pytree_node=False, default=None)
    window: int = struct.field(pytree_node=False, default=100)
    affine = False
    causal = False
    group = 0

    def init(self, batch: int, config) -> WindowState:
        history = jnp.zeros((batch, self.window - 1, 4), config.dtype)
        own = jax.tree.map(lambda a: jnp.broadcast_to(a, (batch, *jnp.shape(a))), self.init_state)
        return WindowState(history, own)

    def outputs(self, params, state: WindowState, ports: Ports):
        current = jnp.stack([ports.m1, ports.n2, ports.t_f, ports.t_b], axis=-1)[:, None]
        window = jnp.concatenate([state.history, current], axis=1)
        n1, m2, own = jax.vmap(self.apply, in_axes=(None, 0, 0))(self.params, window, state.own)
        return n1, m2, dict(current=current, own=own)

    def update(self, params, state: WindowState, memo, ports: Ports, keep) -> WindowState:
        history = jnp.concatenate([state.history, memo["current"]], axis=1)[:, 1:]
        return freeze(keep, WindowState(history, memo["own"]), state)
