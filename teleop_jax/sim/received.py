"""What each side of the network-causal learned channel knows at step k, and its exact analytic part.

The channel is two computers joined by a network. What travels (design choice):

* forward (master → slave): the master's wave output ``w(k) = b·M1(k) + N2_rx(k)``, time-stamped;
* backward (slave → master): ``N2(k)``, time-stamped.

Time stamps let a receiver read its line at any delay D ≥ T (what has arrived): each side reads
at ``D = max(T, T0)``, a **playout buffer** at the nominal delay T0 of the training data. A packet
that arrives early waits until it is T0 old (so under jitter the ideal, constant-delay timing is
kept); a late one is used as soon as it arrives. With T0 ≥ dt every read is strictly from the
past.

The analytic part of the outputs is Chen's modified wave law on those reads, exact:

    N1(k) = b·M1(k) + N2(k − D_b)            (master)
    M2(k) = (w(k − D_f) − N2(k)) / b          (slave)

At a constant delay T0 this *is* the modified wave channel. The learned part adds a residual to
each output that depends only on what that side knew before this step's own sample: its own
port's past and what it has received (`FEATURES`), so N1 stays affine in M1(k) and M2 in N2(k):
the loop solves the implicit step exactly with one channel evaluation.

Per side, five features per step (raw units; the models standardise them):

    master: M1(k−1), N2_rx(k), late_b(k), T_b(k) − T0, late_b(k)·(N2_rx(k) − N2_rx(k−1))/dt
    slave:  N2(k−1), w_rx(k),  late_f(k), T_f(k) − T0, late_f(k)·(w_rx(k) − w_rx(k−1))/dt

with ``late = max(T − T0, 0)``: how far the received sample lags the ideal one. The last feature
is the first-order extrapolation a late sample needs (a linear model can use it).

`replay` runs exactly these reads and writes over recorded port signals (open loop); the dataset
stores its result (`N2_rx`, `w_rx`), and `from_received` makes the features of every step from
the file: the inputs the training data give each side are the ones the channel computes in the loop.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from . import delay as delay_line
from .channels import Lines, empty_lines, freeze, write_lines

FEATURES = {
    "master": ("M1(k-1)", "N2 received", "lateness T_b", "T_b - T0", "lateness x dN2 received/dt"),
    "slave": ("N2(k-1)", "w received", "lateness T_f", "T_f - T0", "lateness x dw received/dt"),
}
N_FEATURES = 5
SIDES = ("master", "slave")


@struct.dataclass
class Received:
    """The per-side memory of the features: the lines and the previous step's own and received samples."""

    lines: Lines          # forward: w, backward: N2
    m1: Any               # M1(k−1)
    n2: Any               # N2(k−1)
    rx_m: Any             # N2 as the master received it at k−1
    rx_s: Any             # w as the slave received it at k−1


def init_received(batch: int, config) -> Received:
    zero = jnp.zeros((batch,), config.dtype)
    return Received(empty_lines(batch, config), zero, zero, zero, zero)


def read_received(state: Received, k, t_f, t_b, nominal: float, dt: float):
    """(N2 at the master, w at the slave), each read at max(T, T0): strictly from the past."""
    rx_m = delay_line.read(state.lines.backward, k, jnp.maximum(t_b, nominal), dt, 0.0)
    rx_s = delay_line.read(state.lines.forward, k, jnp.maximum(t_f, nominal), dt, 0.0)
    return rx_m, rx_s


LATENESS = 2  # the column of max(T − T0, 0) in a feature row (below)


def feature_rows(prev_m1, prev_n2, rx_m, prev_rx_m, rx_s, prev_rx_s, t_f, t_b, nominal: float, dt: float):
    """(u_master, u_slave), (..., 5) each in raw units (see the module doc), from this step's reads
    and the previous step's own and received samples."""
    late_b, late_f = jnp.maximum(t_b - nominal, 0.0), jnp.maximum(t_f - nominal, 0.0)
    u_m = jnp.stack([prev_m1, rx_m, late_b, t_b - nominal, late_b * (rx_m - prev_rx_m) / dt], axis=-1)
    u_s = jnp.stack([prev_n2, rx_s, late_f, t_f - nominal, late_f * (rx_s - prev_rx_s) / dt], axis=-1)
    return u_m, u_s


def features(state: Received, rx_m, rx_s, t_f, t_b, nominal: float, dt: float):
    """This step's feature rows in the loop (B, 5) each."""
    return feature_rows(state.m1, state.n2, rx_m, state.rx_m, rx_s, state.rx_s, t_f, t_b, nominal, dt)


def from_received(m1, n2, n2_rx, w_rx, t_f, t_b, *, b: float, nominal: float, dt: float):
    """Both sides' features (B, N, 5) and analytic outputs (B, N) from stored trajectories: the
    port signals, what each side received (`replay`'s reads, kept in the dataset) and the delays.
    The same arithmetic as the loop's, on the same values."""
    prev = lambda x: jnp.concatenate([jnp.zeros_like(x[:, :1]), x[:, :-1]], axis=1)
    m1, n2, n2_rx, w_rx, t_f, t_b = (jnp.asarray(a, jnp.float32) for a in (m1, n2, n2_rx, w_rx, t_f, t_b))
    u_m, u_s = feature_rows(prev(m1), prev(n2), n2_rx, prev(n2_rx), w_rx, prev(w_rx), t_f, t_b, nominal, dt)
    a_m, a_s, _ = analytic(b, m1, n2, n2_rx, w_rx)
    return {"u_master": u_m, "u_slave": u_s, "a_master": a_m, "a_slave": a_s}


def analytic(b, m1, n2, rx_m, rx_s):
    """The modified wave law on the playout reads: (N1, M2, w). `m1`, `n2` may be `Affine`."""
    w = b * m1 + rx_m
    return w, (rx_s - n2) / b, w


def advance(state: Received, k, m1, n2, w, rx_m, rx_s, keep) -> Received:
    """Send w forward and N2 backward, remember this step's samples (frozen where not `keep`)."""
    m1, n2, rx_m, rx_s = freeze(keep, (m1, n2, rx_m, rx_s), (state.m1, state.n2, state.rx_m, state.rx_s))
    return Received(write_lines(state.lines, k, w, n2, keep), m1, n2, rx_m, rx_s)


def replay(m1, n2, t_f, t_b, *, b: float, nominal: float, dt: float, config):
    """Open-loop replay over recorded port signals (B, N) each: what each side receives at every
    step, read from its lines exactly as the channel reads them in the loop.

    Returns ``(n2_rx, w_rx)`` (B, N): N2 as the master's playout buffer delivers it and the
    master's wave output w as the slave's delivers it (`from_received` turns them into features)."""
    dtype = config.dtype
    m1, n2, t_f, t_b = (jnp.asarray(a, dtype) for a in (m1, n2, t_f, t_b))
    batch = m1.shape[0]
    keep = jnp.ones((batch,), bool)

    def one(state, xs):
        k, m1_k, n2_k, tf_k, tb_k = xs
        rx_m, rx_s = read_received(state, k, tf_k, tb_k, nominal, dt)
        _, _, w = analytic(b, m1_k, n2_k, rx_m, rx_s)
        return advance(state, k, m1_k, n2_k, w, rx_m, rx_s, keep), (rx_m, rx_s)

    steps = jnp.arange(m1.shape[1], dtype=jnp.int32)
    _, (rx_m, rx_s) = jax.lax.scan(one, init_received(batch, config), (steps, m1.T, n2.T, t_f.T, t_b.T))
    return rx_m.T, rx_s.T
