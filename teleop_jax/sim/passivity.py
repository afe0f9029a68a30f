"""The time-domain passivity controller as a wrapper around any channel.

Two-port, network-causal time-domain passivity (the energy-flow form of Ryu, Kwon & Hannaford,
"Stable teleoperation with time-domain passivity control", IEEE T-RA 2004, and of Artigas, Ryu,
Preusche & Hirzinger, "Network representation and passivity of delayed teleoperation systems",
IROS 2011). Each port has an observer and a controller of its own:

* The observer at a port splits the power entering the channel there, ``P_m = M1·N1`` at the
  master and ``P_s = −M2·N2`` at the slave, into cumulative input and output energies
  ``W_in = ∫max(P, 0)``, ``W_out = ∫max(−P, 0)``.
* Each side sends its ``W_in`` to the other over the network, on a delay line of its own with the
  same delays as the data (read at ``max(T, dt)``: strictly from the past), and keeps the largest
  value received so far.
* The controller at a port lets out no more energy than has entered at the other port and has
  arrived: ``W_out_m(t) ≤ W_in_s(t − T_b)`` and ``W_out_s(t) ≤ W_in_m(t − T_f)``. Then
  ``E = W_in_m − W_out_m + W_in_s − W_out_s ≥ [W_in_m(t) − W_in_m(t − T_f)] + [W_in_s(t) − W_in_s(t − T_b)] ≥ 0``
  at every step, whatever the inner channel does, and neither controller needs anything that has
  not crossed the network: a causal channel stays causal.

**Shares.** The bounds above hand all of a port's input energy to the other port. A channel
whose port power changes sign quickly — one that keeps the noise on its inputs out of its outputs
(`observer.py`), so that ``n·N1`` swings both ways — then runs out of budget at that port although
far more energy has entered the channel than left it, and the controller damps the noise back in.
With shares κ_m, κ_s ∈ [0, 1] the bounds are
``W_out_m(t) ≤ κ_m·W_in_m(t) + (1 − κ_s)·W_in_s(t − T_b)`` and
``W_out_s(t) ≤ κ_s·W_in_s(t) + (1 − κ_m)·W_in_m(t − T_f)``. Their sum is at most
``W_in_m(t) + W_in_s(t)``, because input energies only grow, so E ≥ 0 still holds at every step, and
each side still needs only its own energies and what has arrived. κ_m = κ_s = 0 are the bounds
above; κ_m = κ_s = 1 make each port passive on its own. A channel names the shares it wants in
``controller_shares`` (`PassivityControlled.around`, which the registry's ``+pc`` uses).

How each controller acts, chosen for the four-channel loop's port conventions:

* Master: series damping, ``N1 ← N1 + α·M1`` with α ≥ 0 (at the master ``−N1`` is a force on the
  device and ``M1 ≈ v_m + x_m``, so this is physical damping). Where no damping up to
  `max_damping` meets the bound (near rest, M1 ≈ 0 leaves damping nothing to act on), the
  output is scaled instead, ``N1 ← (1 − γ_m)·N1``, which always can (γ_m = 1 sends nothing).
* Slave: output scaling, ``M2 ← (1 − γ)·M2`` with γ ∈ [0, 1]. Parallel damping (``M2 − β·N2``,
  the textbook choice for an admittance port) would push the slave along its own velocity here
  (``N2 ≈ −v_s`` through C4 = −(1 + 1/s)), i.e. inject mechanical energy, and it makes the
  implicit step singular for large β; scaling always has a solution (γ = 1 sends no command).

All are computed in closed form for the step: the loop hands over the implicit step as affine
expressions (`StepSystem`), so the port power as a function of α (or γ) is a ratio of
polynomials and the smallest α (γ) that meets the bound is a root of a quadratic, taken with a
relative margin of 1e-6 against rounding. For an affine, causal channel the
two ports' equations are decoupled within a step and the result is exact; for a channel that
couples them within the step (zero delay, `WindowChannel`) each port is solved with the other
port's undamped velocity, which is an approximation. α is capped at `max_damping`; a bound
missed at the cap shows as negative energy in the record.

The port energies are compensated sums (`rounding.py`), and each budget keeps a margin of
`BUDGET_ROUNDING_UNITS` rounding units of the energies it is computed from, so the bounds hold for
the exact integrals of the port powers, not only for their float32 sums: with plain sums a long
rollout at thousands of joules let out millijoules that rounding had added.

Cost in tracking is what the closed-loop reports measure: the controller only acts on steps that
would break a bound, and then by the least amount that keeps it.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

from . import delay as delay_line
from .affine import solve
from .channels import Lines, PortAction, Ports, StepSystem, Wrapper, empty_lines, freeze, write_lines
from .rounding import add_compensated


@struct.dataclass
class Energies:
    """Per port, cumulative input / output energy (J), and the other port's input energy as
    received (the largest value that has arrived)."""

    in_m: Any
    out_m: Any
    in_s: Any
    out_s: Any
    received_m: Any   # W_in_s as the master knows it
    received_s: Any   # W_in_m as the slave knows it
    # the rounding of in_m, out_m, in_s, out_s, carried by their compensated sums (`rounding.py`):
    # without it the float32 budgets drift by millijoules over a long rollout, and so does E
    rounding: Any


@struct.dataclass
class PCState:
    inner: Any
    lines: Lines       # forward: W_in_m, backward: W_in_s
    energy: Energies


SAFETY = 1e-6    # relative margin on the closed-form roots, against rounding
BUDGET_ROUNDING_UNITS = 4   # margin on each port's energy budget, in units of its energies' rounding


def _smallest_root(a2, a1, a0, low, high):
    """Smallest root in (low, high] of a2·x² + a1·x + a0 with a0 < 0 at x = 0 (elementwise); `high`
    where there is none. Uses the cancellation-free form of the quadratic formula."""
    disc = jnp.maximum(a1 * a1 - 4.0 * a2 * a0, 0.0)
    # Each square root and quotient only where it is taken and its slope finite: a where still
    # multiplies the untaken side's slope by a zero cotangent, and an infinite slope (sqrt at 0, a
    # quotient far past `high` that the clip discards) made the whole gradient NaN.
    root = jnp.where(disc > 0, jnp.sqrt(jnp.where(disc > 0, disc, 1.0)), 0.0)
    num = jnp.where(a1 >= 0, -2.0 * a0, root - a1)
    den = jnp.where(a1 >= 0, a1 + root, 2.0 * a2)
    inside = (den > 0) & (num < high * den)        # else no positive root, or one past `high`
    plus = jnp.where(inside, num / jnp.where(inside, den, 1.0), high)
    return jnp.clip(plus, low, high)


def master_damping(a, c, p, q, g, h, budget_rate, max_damping):
    """Smallest α ≥ 0 with ``M1·(N1 + α M1) ≥ −budget_rate`` at the solution of ``a + c v + α M1(v) = 0``,
    where ``M1 = p + q v`` and ``N1 = g + h v`` (the master's residual, flow and effort along v_m).
    Returns (α, met): `met` is False where even α = `max_damping` leaves the bound broken (near
    rest, where M1 ≈ 0 and damping has nothing to act on)."""
    m0 = p * c - q * a
    n0 = g * c - h * a
    k = g * q - h * p + m0
    f = lambda x: m0 * (n0 + x * k) + budget_rate * (c + x * q) ** 2   # ∝ P(α) + budget, × (c + α q)² > 0
    violated = f(0.0) < 0
    alpha = _smallest_root(budget_rate * q * q, m0 * k + 2 * budget_rate * c * q, jnp.where(violated, f(0.0), -1.0),
                           0.0, max_damping)
    # a margin against rounding, continuous in the root: a threshold here (nudge where f < 0) can
    # be evaluated differently in two of XLA's fusions of the same step, and the step's energy and
    # its records would then disagree
    alpha = jnp.minimum(alpha * (1 + SAFETY), max_damping)
    met = f(alpha) >= 0
    return jnp.where(violated, alpha, 0.0), ~violated | met


def slave_scaling(a, c, p, q, g, h, budget_rate):
    """Smallest γ ∈ [0, 1] with ``−(1 − γ) M2 · N2 ≥ −budget_rate`` at the solution of
    ``a + c v + γ M2(v) = 0``, where ``M2 = g + h v`` and ``N2 = p + q v`` (along v_s)."""
    m0 = g * c - h * a
    n0 = p * c - q * a
    el = p * h - q * g
    f = lambda x: budget_rate * (c + x * h) ** 2 - (1 - x) * m0 * (n0 + x * el)
    violated = f(0.0) < 0
    gamma = _smallest_root(budget_rate * h * h + m0 * el, 2 * budget_rate * c * h - m0 * (el - n0),
                           jnp.where(violated, f(0.0), -1.0), 0.0, 1.0)
    gamma = jnp.minimum(gamma * (1 + SAFETY) + SAFETY ** 2, 1.0)       # continuous margin (see master_damping)
    return jnp.where(violated, gamma, 0.0)


def _share(factor: float, energy):
    """factor·energy, with the factors 0 and 1 left out of the program (the default shares compile
    to the plain bounds)."""
    return 0.0 if factor == 0 else energy if factor == 1 else factor * energy


def _budget(allowed, out):
    """The energy a port may still let out, `allowed − out`, less a margin of a few rounding units of
    the energies it is computed from: each is a float sum within half a unit of its exact value
    (`rounding.py`), and the bound must hold for the exact values, not just the rounded ones."""
    margin = BUDGET_ROUNDING_UNITS * jnp.finfo(out.dtype).eps * (allowed + out)      # both ≥ 0
    return jnp.maximum(allowed - out - margin, 0.0)


PC_SUFFIX = "+pc"   # a channel's name with it: that channel inside the controller (`teleop_jax.registry`)


@struct.dataclass
class PassivityControlled(Wrapper):
    """`inner` inside the two-port passivity observer / controller (see the module doc)."""

    inner: Any
    max_damping: float = struct.field(pytree_node=False, default=1e4)   # cap on α [N·s/m]
    # κ_m, κ_s: the share of a port's own input energy that port may let out again; the rest is
    # the other port's budget (module doc, "Shares"). 0 and 0 are the bounds of Ryu and Artigas.
    master_share: float = struct.field(pytree_node=False, default=0.0)
    slave_share: float = struct.field(pytree_node=False, default=0.0)

    @classmethod
    def around(cls, channel, **options):
        """`channel` inside the controller with the shares it asks for (`controller_shares`)."""
        master, slave = channel.controller_shares
        return cls(channel, master_share=master, slave_share=slave, **options)

    def init(self, batch: int, config) -> PCState:
        zero = jnp.zeros((batch,), config.dtype)
        return PCState(self.inner.init(batch, config), empty_lines(batch, config),
                       Energies(*([zero] * 6), rounding=(zero,) * 4))

    def outputs(self, params, state: PCState, ports: Ports):
        n1, m2, memo = self.inner.outputs(params, state.inner, ports)
        read = lambda line, delay: delay_line.read(line, ports.k, jnp.maximum(delay, ports.dt), ports.dt, 0.0)
        e = state.energy
        received_m = jnp.maximum(e.received_m, read(state.lines.backward, ports.t_b))
        received_s = jnp.maximum(e.received_s, read(state.lines.forward, ports.t_f))
        shown = {name: memo[name] for name in ("rx_m", "rx_s") if name in memo}
        return n1, m2, dict(shown, inner=memo, received_m=received_m, received_s=received_s)

    def damping(self, state: PCState, memo, system: StepSystem):
        e, dt = state.energy, system.dt
        v_m, v_s = solve(system.master, system.slave)          # undamped, for the other port's velocity
        along_m = lambda x: (x.c + x.s * v_s, x.a)              # (constant, slope) along v_m
        along_s = lambda x: (x.c + x.a * v_m, x.s)
        km, ks = self.master_share, self.slave_share
        budget_m = _budget(_share(km, e.in_m) + _share(1.0 - ks, memo["received_m"]), e.out_m) / dt
        budget_s = _budget(_share(ks, e.in_s) + _share(1.0 - km, memo["received_s"]), e.out_s) / dt
        alpha, met = master_damping(*along_m(system.master), *along_m(system.m1), *along_m(system.n1), budget_m,
                                    self.max_damping)
        # the fallback: output scaling, the slave's form with (M2, N2) → (−N1, M1) (power M1·(1 − γ)·N1)
        neg = lambda x: (-x[0], -x[1])
        gamma_m = slave_scaling(*along_m(system.master), *along_m(system.m1), *neg(along_m(system.n1)), budget_m)
        gamma = slave_scaling(*along_s(system.slave), *along_s(system.n2), *along_s(system.m2), budget_s)
        return PortAction(jnp.where(met, alpha, 0.0), jnp.where(met, 0.0, gamma_m), gamma)

    def update(self, params, state: PCState, memo, ports: Ports, keep) -> PCState:
        e, dt = state.energy, ports.dt
        p_m, p_s = ports.m1 * ports.n1, -ports.m2 * ports.n2
        flows = (jnp.maximum(p_m, 0.0), jnp.maximum(-p_m, 0.0), jnp.maximum(p_s, 0.0), jnp.maximum(-p_s, 0.0))
        sums = [add_compensated(total, error, dt * flow)
                for total, error, flow in zip((e.in_m, e.out_m, e.in_s, e.out_s), e.rounding, flows)]
        energy = Energies(*(total for total, _ in sums), memo["received_m"], memo["received_s"],
                          rounding=tuple(error for _, error in sums))
        energy = freeze(keep, energy, e)
        lines = write_lines(state.lines, ports.k, energy.in_m, energy.in_s, keep)
        return PCState(self.inner.update(params, state.inner, memo["inner"], ports, keep), lines, energy)
