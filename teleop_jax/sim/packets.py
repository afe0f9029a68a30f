"""Packet lines: a network that sends packets at a rate, loses some, lets some overtake others, and
leaves each side holding the newest sample that has arrived (docs/model.md, "Packet lines").

**What a packet line is.** The lines of a channel (`channels.Lines`) store every value sent, one
row per step. A packet network changes only *which* sample a side reads at step k: the one of
the newest packet that has arrived by then, the largest send step s with ``s·dt + T(s) ≤ k·dt``
among the packets sent (every `period` steps) and not lost. Its age ``k − s`` (whole steps) is all a
side needs, and it is known before the run: the send steps, the delays and the loss draws are
data. So a network is precomputed into a `Packets` value of the drive — per receive step, the age
of what each side holds — and the loop hands every channel that age in place of the delay
(`Ports.t_f`, `Ports.t_b`). A read of a line at a whole-step age is a gather of one sample
(`delay.read` does no interpolation there), so:

* zero-order hold and reordering (newest wins) are a cumulative maximum over arrival events
  (`newest_arrived`), computed once per drive, never in the step loop;
* every channel runs on packet lines unchanged — the passivity controller's cumulative energies
  ride in the same packets as the data, so a lost packet only delays what the other side knows
  of them;
* the outputs stay differentiable in the gains and the signals (the read is a gather of them); the
  ages, being whole steps drawn as data, have no useful derivative;
* with ``period`` 1, no loss and a delay of whole steps, the age is the delay and the packet line
  gives the interpolated line's samples.

Before a side's first arrival it holds the lines' rest value 0, "sent at step −1": age k + 1.
A channel that reads a history of a line (`sim.fir.FIRWaveChannel`'s taps) reads samples
s − 1, s − 2, … of the sender's line, as if each packet carried the sender's last values.

**Loss models** are values with ``draw(key, n) -> lost (n,) bool``: `Bernoulli` and
`GilbertElliott` (a good state that loses nothing and a bad state that loses everything, set by
the mean loss rate and the mean burst length in packets). **Networks** are values with
``apply(key, drive, dt) -> drive``: `PacketNetwork` (a send period and a loss model, the drive's
own delays) and `Trace` (a measured per-packet trace of one direction, used for both).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..errors import UserError
from .step import Held

WHOLE_STEP = 1e-3   # a delay within this many steps above a whole step arrives at that step (float rounding)


@struct.dataclass
class Packets:
    """Per receive step, the age in whole steps of what each side holds: the slave holds the
    sample the master sent at step ``k − age_forward[:, k]``, the master the one the slave sent at
    ``k − age_backward[:, k]``. (B, N) each; part of the `loop.Drive`."""

    age_forward: Any
    age_backward: Any


# --------------------------------------------------------------------------- loss models

@dataclasses.dataclass(frozen=True)
class Bernoulli:
    """Each packet lost with probability `rate`, independently (mean burst 1 / (1 − rate) packets)."""

    rate: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.rate) and 0.0 <= self.rate < 1.0):
            raise UserError(f"loss rate must be in [0, 1), got {self.rate}")

    @property
    def mean_burst(self) -> float:
        return 1.0 / (1.0 - self.rate)

    def draw(self, key, n: int):
        """(n,) bool: which of n consecutive packets are lost."""
        if self.rate == 0.0:
            return jnp.zeros((n,), bool)
        return jax.random.uniform(key, (n,)) < self.rate


@dataclasses.dataclass(frozen=True)
class GilbertElliott:
    """Losses in bursts: a two-state Markov chain over packets, the good state losing none and the
    bad state losing all, with mean loss rate `rate` (the bad state's stationary share) and mean
    burst length `burst` packets (the bad state's mean sojourn). The chain starts in its stationary
    distribution. Transitions: bad → good with probability 1 / burst, good → bad with
    rate / ((1 − rate)·burst), which needs ``burst ≥ rate / (1 − rate)``."""

    rate: float
    burst: float

    def __post_init__(self):
        Bernoulli(self.rate)                                      # the rate's own check
        if not (math.isfinite(self.burst) and self.burst >= 1.0):
            raise UserError(f"mean burst length must be >= 1 packet, got {self.burst}")
        if self.burst < self.rate / (1.0 - self.rate):
            raise UserError(f"a mean loss rate of {self.rate:g} needs mean bursts of at least "
                            f"{self.rate / (1.0 - self.rate):.3g} packets, got {self.burst:g}")

    @property
    def mean_burst(self) -> float:
        return float(self.burst)

    def draw(self, key, n: int):
        """(n,) bool: which of n consecutive packets are lost."""
        if self.rate == 0.0:
            return jnp.zeros((n,), bool)
        recover = 1.0 / self.burst
        enter = self.rate / ((1.0 - self.rate) * self.burst)
        u = jax.random.uniform(key, (n,))

        def advance(bad, u):
            bad = jnp.where(bad, u >= recover, u < enter)
            return bad, bad

        first = u[0] < self.rate
        _, rest = jax.lax.scan(advance, first, u[1:])
        return jnp.concatenate([first[None], rest])


def loss_statistics(lost) -> tuple[float, float]:
    """(realised loss rate, mean burst length in packets) of a (n,) or (rows, n) lost-flag array
    (bursts counted per row; a burst cut by a row's end counts as it stands)."""
    lost = np.atleast_2d(np.asarray(lost, bool))
    starts = lost & ~np.pad(lost, ((0, 0), (1, 0)))[:, :-1]
    bursts = int(starts.sum())
    total = int(lost.sum())
    return total / lost.size, (total / bursts if bursts else 0.0)


# --------------------------------------------------------------------------- the schedule

def arrival_steps(send_step, delay, dt: float):
    """The first receive step of each packet: the smallest k with ``s·dt + T ≤ k·dt``."""
    return send_step + jnp.ceil(delay / dt - WHOLE_STEP).astype(jnp.int32)


def newest_arrived(send_step, delay, delivered, n_steps: int, dt: float):
    """(n_steps,) int32: per receive step k, the send step of the newest packet that has arrived by
    k, −1 before the first. `send_step` (P,) int, `delay` (P,) seconds, `delivered` (P,) bool (sent
    and not lost). One direction of one trajectory; `jax.vmap` it over a batch.

    Newest wins: a packet that arrives after a newer one changes nothing (the maximum), and the
    newest is held until a newer one arrives (the cumulative maximum)."""
    arrival = jnp.where(delivered, arrival_steps(send_step, delay, dt), n_steps)       # n_steps: never
    latest = jnp.full((n_steps,), -1, jnp.int32).at[arrival].max(send_step.astype(jnp.int32), mode="drop")
    return jax.lax.cummax(latest)


def ages(newest):
    """The age in steps of what a side holds, from `newest_arrived` (k + 1 before the first arrival)."""
    return jnp.arange(newest.shape[-1], dtype=jnp.int32) - newest


def per_step(held, n_steps: int):
    """(B, n_steps) values of a `loop.Held` table at every step."""
    index = jnp.minimum(jnp.arange(n_steps) // held.hold_steps, held.values.shape[1] - 1)
    return held.values[:, index]


# --------------------------------------------------------------------------- networks

@dataclasses.dataclass(frozen=True)
class PacketNetwork:
    """Each direction sends a packet every `period` steps (at steps 0, period, 2·period, …) with the
    drive's delay of its send step; `loss` decides which are lost, with draws of their own per
    direction and trajectory."""

    period: int = 1
    loss: Any = Bernoulli(0.0)

    def __post_init__(self):
        if not (isinstance(self.period, (int, np.integer)) and not isinstance(self.period, bool) and self.period >= 1):
            raise UserError(f"packet period must be a whole number of steps >= 1, got {self.period!r}")
        if not callable(getattr(self.loss, "draw", None)):
            raise UserError(f"loss model {self.loss!r} has no draw(key, n) method")

    def describe(self, dt: float | None = None) -> str:
        loss = self.loss
        text = (f"Gilbert–Elliott {loss.rate:.0%} loss, mean burst {loss.burst:g}"
                if isinstance(loss, GilbertElliott) else f"{getattr(loss, 'rate', 0.0):.0%} loss")
        every = f"{self.period} step{'s' if self.period > 1 else ''}" if dt is None else f"{self.period * dt * 1e3:g} ms"
        return f"packets every {every}, {text}"

    def lost(self, key, batch: int, n_packets: int):
        """(2, B, P) bool: the loss draws of the forward and the backward direction."""
        keys = jax.random.split(key, 2 * batch)
        flags = jax.vmap(lambda k: self.loss.draw(k, n_packets))(keys)
        return flags.reshape(2, batch, n_packets)

    def packets(self, key, drive, dt: float) -> Packets:
        batch, n_steps = drive.force.shape
        send = jnp.arange(0, n_steps, self.period, dtype=jnp.int32)
        lost = self.lost(key, batch, send.shape[0])
        age_of = jax.vmap(lambda delay, lost: ages(newest_arrived(send, delay[send], ~lost, n_steps, dt)))
        return Packets(age_of(per_step(drive.delay_forward, n_steps), lost[0]),
                       age_of(per_step(drive.delay_backward, n_steps), lost[1]))

    def apply(self, key, drive, dt: float):
        """`drive` on this network: its delays kept, its `packets` drawn from `key`."""
        return drive.replace(packets=self.packets(key, drive, dt))


def capped(packets: Packets, max_delay: float, dt: float) -> Packets:
    """`packets` with every age capped at the oldest sample a delay line of `max_delay` keeps
    (``⌊max_delay/dt⌋`` steps), float32: a side holding an older sample reads that one, and the
    recorded age is the one applied. For programs compiled with a fixed line capacity (`generate`,
    `finetune`), where a rare long burst of losses must not stop the run."""
    cap = float(math.floor(max_delay / dt + 1e-9))
    clip = lambda age: jnp.minimum(jnp.asarray(age, jnp.float32), cap)
    return Packets(clip(packets.age_forward), clip(packets.age_backward))


TRACE_COLUMNS = "send time [s], delay [s], lost (0/1)"


@dataclasses.dataclass(frozen=True)
class Trace:
    """A measured network trace of one direction, one packet per row, used for both directions and
    every trajectory: send times [s] (increasing), delays [s] (≥ 0) and lost flags. Send times are
    rounded to the nearest step; the recorded delay T_f = T_b at step k is the delay of the newest
    packet sent by k (the first packet's before it)."""

    send_time: np.ndarray
    delay: np.ndarray
    lost: np.ndarray

    @classmethod
    def from_rows(cls, rows, what: str = "network trace") -> "Trace":
        """A trace from a (P, 3) array (a (3,) array is one packet), every problem a one-line `UserError`."""
        rows = np.asarray(rows, np.float64)
        if rows.ndim == 1 and rows.size == 3:
            rows = rows[None]
        if rows.ndim != 2 or rows.shape[1] != 3:
            got = rows.shape[1] if rows.ndim == 2 else 1
            raise UserError(f"{what}: expected 3 columns ({TRACE_COLUMNS}), got {got}")
        if not np.isfinite(rows).all():
            row = int(np.argwhere(~np.isfinite(rows))[0, 0])
            raise UserError(f"{what}: row {row + 1} holds NaN or inf")
        send, delay, lost = rows.T
        if send[0] < 0:
            raise UserError(f"{what}: row 1 has a negative send time ({send[0]:g} s)")
        back = np.flatnonzero(np.diff(send) <= 0)
        if back.size:
            i = int(back[0]) + 1
            raise UserError(f"{what}: send times must increase, but row {i + 1} (t = {send[i]:g} s) follows "
                            f"t = {send[i - 1]:g} s")
        if (delay < 0).any():
            i = int(np.flatnonzero(delay < 0)[0])
            raise UserError(f"{what}: row {i + 1} has a negative delay ({delay[i]:g} s)")
        if not np.isin(lost, (0.0, 1.0)).all():
            i = int(np.flatnonzero(~np.isin(lost, (0.0, 1.0)))[0])
            raise UserError(f"{what}: row {i + 1}: lost must be 0 or 1, got {lost[i]:g}")
        return cls(send, delay, lost.astype(bool))

    def send_steps(self, dt: float, what: str = "network trace") -> np.ndarray:
        steps = np.rint(self.send_time / dt).astype(np.int64)
        same = np.flatnonzero(np.diff(steps) == 0)
        if same.size:
            i = int(same[0]) + 1
            raise UserError(f"{what}: rows {i} and {i + 1} are sent in the same step of {dt:g} s")
        return steps

    def delay_profile(self, n_steps: int, dt: float) -> np.ndarray:
        """(n_steps,) the delay of the newest packet sent by each step [s]."""
        steps = self.send_steps(dt)
        index = np.searchsorted(steps, np.arange(n_steps), side="right") - 1
        return self.delay[np.maximum(index, 0)]

    def age_steps(self, n_steps: int, dt: float) -> np.ndarray:
        """(n_steps,) the age in steps of what the receiver holds (`newest_arrived`)."""
        steps = self.send_steps(dt)
        inside = steps < n_steps
        newest = newest_arrived(jnp.asarray(steps[inside], jnp.int32), jnp.asarray(self.delay[inside]),
                                jnp.asarray(~self.lost[inside]), n_steps, dt)
        return np.asarray(ages(newest))

    def max_age(self, n_steps: int, dt: float) -> float:
        return float(self.age_steps(n_steps, dt).max()) * dt

    def describe(self, dt: float | None = None) -> str:
        return f"a network trace of {self.send_time.size} packets ({self.lost.mean():.1%} lost)"

    def apply(self, key, drive, dt: float):
        """`drive` on this trace: its delays and packets replaced by the trace's (`key` unused)."""
        del key
        batch, n_steps = drive.force.shape
        delay = jnp.broadcast_to(jnp.asarray(self.delay_profile(n_steps, dt)), (batch, n_steps))
        age = jnp.broadcast_to(jnp.asarray(self.age_steps(n_steps, dt)), (batch, n_steps))
        line = Held(delay, hold_steps=1)
        return drive.replace(delay_forward=line, delay_backward=line, packets=Packets(age, age))
