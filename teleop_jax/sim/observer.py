"""A causal observer of the paper's held port noise, as a wrapper around any channel.

**What it estimates.** The paper's disturbance adds Simulink's band-limited white noise to M1 and
N2: a fresh draw every `sample_time` (0.1 s), held in between, on a clock that starts at t = 0
(`signals.profiles`). Such noise changes a port signal only *at* its sample instants, by a jump of
typical size σ√2 (4.5 for the paper's σ = 3.16), while the clean port signal moves by about one
step's worth of its slope. So each side can estimate the noise on its own port from that port's
history alone:

* between sample instants the estimate n̂ is held, and the clean port is ``y − n̂``;
* at a sample instant the clean port is extrapolated linearly from its last two estimates, and the
  estimate becomes ``n̂ = y − clean``. The step's implicit solve then sees the extrapolated value,
  so the jump moves nothing in that step either.

**What it passes on.** `inner` sees ``clean + HP_τ(n̂)``: the clean estimate plus the noise
estimate high-passed with time constant τ (`pass_time`; ``HP_τ(n̂) = n̂ − LP_τ(n̂)``, LP a
first-order low-pass). τ = 0 passes no noise, τ = ∞ all of it (`inner` itself).

Why pass any. Under the wave law the master moves to cancel ``b·n`` (M1 = c + n with c ≈ −n), so
the noise's slow part displaces it: that is the position-tracking error. A channel that passes no
noise moves the devices as if there were none, but the energy at its ports, counted on the noisy
signals it receives, then holds a term ``∫ n·N1``: a zero-mean random walk that takes a bare
channel below zero energy early in most rollouts. The high-passed part brings in energy on
average (``E[n·HP(n)] > 0``) while the devices, whose positions respond below about 0.16 Hz,
barely move with it.

**The energy reserve.** Each port also keeps its own net input energy (``∫M1·N1`` at the
master, ``−∫M2·N2`` at the slave) and passes *all* of its noise (the inner law's own, passive
behaviour) until that reserve reaches `charge`, and again from any sample instant where it has
fallen below `floor` until it reaches `charge` (the defaults, 0 and −∞, never pass it all). The
reserve then absorbs the random walk, so the channel stays passive on its own, and the passivity
controller around it rarely has to act. That matters: where it must, it damps or cuts N1 on most
steps and the loop decouples (tracking errors of tens of metres). The switch is decided from the
port's own past energy, and only at sample instants.

Registered as ``observed-wave`` (`observed_wave`; `behind_observer` puts any channel behind it):
the modified wave law behind the observer with τ = 0.1 s, charge 50 J, floor 10 J (chosen on
held-out rollouts of another seed than verify's; the curve over τ is
`benchmarks/noise_rejection.py`). The observer uses nothing but its own port, so a causal
channel stays causal, and it is affine in this step's port input, so an affine channel stays affine.

**What it relies on**, stated plainly: the noise is piecewise constant on a clock the channel
knows (its sample time and phase). That is the paper's noise model and this simulator's, not a
property of sensor noise in general. Where the port signal itself jumps at a sample instant — an
operator force that is not zero at t = 0, or a force step within a few milliseconds of an instant
— the extrapolation is off, and the error stays in n̂ for good (the estimate is a running sum of
jump estimates); through C1's integral part it reads as a position offset of the same size in
metres. That is why the observer tracks worse than the plain law on the ideal network.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

from .channels import DelayLineChannel, Ports, Wrapper, freeze, modified_wave
from .passivity import PassivityControlled
from .step import hold_steps


@struct.dataclass
class ObserverState:
    inner: Any
    noise: Any       # (B, 2) the estimate n̂ of the held noise on (M1, N2)
    last: Any        # (B, 2) the clean estimates of (M1, N2) one step back
    before: Any      # (B, 2) two steps back
    slow: Any        # (B, 2) n̂ low-passed with time constant τ (what is not passed on)
    reserve: Any     # (B, 2) the net energy that has entered the channel at each port [J]
    passing: Any     # (B, 2) 1 while a port passes all of its noise (building its reserve), else 0


@struct.dataclass
class HeldNoiseObserver(Wrapper):
    """`inner` fed with the clean estimates of M1 and N2 plus their noise estimates high-passed
    with time constant `pass_time` [s]; each port passes all its noise while its energy reserve
    is being built (`charge`, `floor` in J; see the module doc). Parameters are leaves: new
    values, or gradients, retrace nothing."""

    inner: Any
    pass_time: Any = 0.0
    charge: Any = 0.0
    floor: Any = -jnp.inf
    sample_time: float = struct.field(pytree_node=False, default=0.1)   # the noise's hold [s]

    # Each port's reserve is its own input energy, so the passivity controller budgets each port
    # by its own input (`PassivityControlled`, "Shares"); with the default, all-to-the-other-port
    # budgets the master's is soon spent and the controller damps the noise back in.
    controller_shares = (1.0, 1.0)

    def init(self, batch: int, config) -> ObserverState:
        zero = jnp.zeros((batch, 2), config.dtype)
        return ObserverState(self.inner.init(batch, config), zero, zero, zero, zero, zero, zero + 1.0)

    def hold_steps(self, dt: float) -> int:
        return hold_steps(self.sample_time, dt)       # the noise's own rounding

    def kept(self, passing, dt: float):
        """(B, 2) the share of the low-passed noise kept per step: exp(−dt/τ), 1 while passing."""
        return jnp.maximum(passing, jnp.exp(-dt / jnp.maximum(jnp.asarray(self.pass_time), 1e-30)))

    def outputs(self, params, state: ObserverState, ports: Ports):
        # 1 at a sample instant of the noise, else 0: multiplying keeps the port input affine
        fresh = (ports.k % self.hold_steps(ports.dt) == 0).astype(state.noise.dtype)
        charged = jnp.where(state.reserve >= self.charge, 0.0, state.passing)
        switched = jnp.where(state.reserve < self.floor, 1.0, charged)
        passing = jnp.where(fresh > 0, switched, state.passing)
        extrapolated = 2.0 * state.last - state.before
        ports_in = (ports.m1, ports.n2)
        clean = [(y - state.noise[:, i]) * (1.0 - fresh) + extrapolated[:, i] * fresh for i, y in enumerate(ports_in)]
        # clean + HP(n̂) = clean + kept·(n̂ − slow_before), with n̂ = y − clean
        # and slow = kept·slow_before + (1 − kept)·n̂ (`update`)
        kept = self.kept(passing, ports.dt)
        m1, n2 = (c * (1.0 - kept[:, i]) + (y - state.slow[:, i]) * kept[:, i]
                  for i, (c, y) in enumerate(zip(clean, ports_in)))
        n1, m2, memo = self.inner.outputs(params, state.inner, ports._replace(m1=m1, n2=n2))
        shown = {name: memo[name] for name in ("rx_m", "rx_s") if name in memo}
        return n1, m2, dict(shown, inner=memo, clean=clean, m1=m1, n2=n2, passing=passing, kept=kept)

    def update(self, params, state: ObserverState, memo, ports: Ports, keep) -> ObserverState:
        clean = jnp.stack(memo["clean"], axis=-1)
        noise = jnp.stack([ports.m1, ports.n2], axis=-1) - clean
        kept = memo["kept"]
        # while a port passes everything its low-pass restarts from zero (nothing is withheld)
        slow = jnp.where(memo["passing"] > 0, 0.0, state.slow * kept + noise * (1.0 - kept))
        power = jnp.stack([ports.m1 * ports.n1, -ports.m2 * ports.n2], axis=-1)
        inner = self.inner.update(params, state.inner, memo["inner"], ports._replace(m1=memo["m1"], n2=memo["n2"]),
                                  keep)
        new = (noise, clean, state.last, slow, state.reserve + ports.dt * power, memo["passing"])
        old = (state.noise, state.last, state.before, state.slow, state.reserve, state.passing)
        return ObserverState(inner, *freeze(keep, new, old))

    def damping(self, state: ObserverState, memo, system):
        return self.inner.damping(state.inner, memo["inner"], system)


PASS_TIME = 0.1     # s: observed-wave's pass time (and `behind_observer`'s default)


def behind_observer(channel, pass_time=PASS_TIME, charge=50.0, floor=10.0, sample_time: float = 0.1) -> HeldNoiseObserver:
    """`channel` behind the observer with the registered settings (module doc)."""
    return HeldNoiseObserver(channel, pass_time=pass_time, charge=charge, floor=floor, sample_time=float(sample_time))


def in_the_loop(channel, *, pass_time: float | None, sample_time: float, controller: bool = True):
    """`channel` placed as it is deployed: behind the observer at `pass_time` on the noise clock
    `sample_time` (None: not behind it), inside the two-port passivity controller (`controller`)."""
    if pass_time is not None:
        channel = behind_observer(channel, pass_time=float(pass_time), sample_time=sample_time)
    return PassivityControlled.around(channel) if controller else channel


def observed_wave(**settings) -> HeldNoiseObserver:
    """The registry's ``observed-wave``: the modified wave law behind the observer."""
    return behind_observer(DelayLineChannel(modified_wave), **settings)
