"""The network-causal learned channel as a value the simulator takes (`sim.channels` protocol).

Two sides joined by the delay lines (`sim/received.py`): each side reads what has arrived through a
playout buffer at the training data's nominal delay, computes the exact modified-wave output on
it, and adds its learned residual (`model.Side`), which depends only on what that side knew
before this step's own port sample. So the channel is **causal** (the causality tests hold for
it) and **affine** in this step's port inputs: the loop evaluates it once per step and solves the
implicit step exactly, with no linearisation; the passivity controller wraps it like any channel.

Per step and trajectory the work is O(1): a feature row, a ring of `window` rows, one step of
each recurrent member, the trees on one row. Prophet's clock runs at ``t_offset + k·dt``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
from flax import struct

from ..sim import received as feat
from ..sim.channels import ChannelBase, Ports, freeze
from .model import Side, check_trust


@struct.dataclass
class CausalState:
    received: feat.Received
    master: Any           # the master side's carry (ring, network carries)
    slave: Any


@struct.dataclass
class CausalChannel(ChannelBase):
    """`params` = {"master": side params, "slave": side params} (array leaves: gradients move them);
    the sides' structure, the nominal delay and the clock are static."""

    params: Any
    master: Any = struct.field(pytree_node=False, default=None)     # model.Side
    slave: Any = struct.field(pytree_node=False, default=None)
    nominal: float = struct.field(pytree_node=False, default=0.1)
    t_offset: float = struct.field(pytree_node=False, default=0.0)
    affine = True
    causal = True
    group = 0          # its networks' matrix products want the whole batch (20 % slower in groups of 128)

    def init(self, batch: int, config) -> CausalState:
        return CausalState(feat.init_received(batch, config), self.master.init_carry(batch, self.params["master"]),
                           self.slave.init_carry(batch, self.params["slave"]))

    def outputs(self, params, state: CausalState, ports: Ports):
        rx_m, rx_s = feat.read_received(state.received, ports.k, ports.t_f, ports.t_b, self.nominal, ports.dt)
        u_m, u_s = feat.features(state.received, rx_m, rx_s, ports.t_f, ports.t_b, self.nominal, ports.dt)
        t = self.t_offset + ports.k * ports.dt
        carry_m, r_m = self.master.step(self.params["master"], state.master, u_m, t, ports.m1)
        carry_s, r_s = self.slave.step(self.params["slave"], state.slave, u_s, t, ports.n2)
        n1, m2, w = feat.analytic(params.b, ports.m1, ports.n2, rx_m, rx_s)
        return n1 + r_m, m2 + r_s, dict(rx_m=rx_m, rx_s=rx_s, w=w, master=carry_m, slave=carry_s)

    def update(self, params, state: CausalState, memo, ports: Ports, keep) -> CausalState:
        received = feat.advance(state.received, ports.k, ports.m1, ports.n2, memo["w"], memo["rx_m"], memo["rx_s"], keep)
        return CausalState(received, freeze(keep, memo["master"], state.master), freeze(keep, memo["slave"], state.slave))

    def pruned(self) -> "CausalChannel":
        """The same channel without members the combinations ignore (`model.Side.pruned`)."""
        (master, pm), (slave, ps) = self.master.pruned(self.params["master"]), self.slave.pruned(self.params["slave"])
        return self.replace(params={"master": pm, "slave": ps}, master=master, slave=slave)

    def with_trust(self, trust) -> "CausalChannel":
        """The same channel with both sides' residuals trusted over `trust` (`model.Side.trust_weight`;
        () everywhere; None keeps the run's own): a setting of where to deploy the residual, not of
        what was learned."""
        if trust is None:
            return self
        trust = check_trust(trust)
        return self.replace(master=dataclasses.replace(self.master, trust=trust),
                            slave=dataclasses.replace(self.slave, trust=trust))

    def scaled_residuals(self, master: float = 1.0, slave: float = 1.0) -> "CausalChannel":
        """The same channel with each side's `residual_gain` times its factor (`model.Side`: at 0
        that side is the exact modified wave law through its playout buffer)."""
        factors = {"master": master, "slave": slave}
        return self.replace(params={side: dict(p, residual_gain=p["residual_gain"] * factors[side])
                                    for side, p in self.params.items()})

    @property
    def trust(self) -> tuple:
        return self.master.trust

    def residuals(self, U_master, m1, U_slave, n2, t0, dt):
        """Offline: both sides' residuals (B, N) over feature sequences and port samples, the same function."""
        return (self.master.sequence(self.params["master"], U_master, m1, t0, dt),
                self.slave.sequence(self.params["slave"], U_slave, n2, t0, dt))


def zero_residual_channel(nominal: float) -> "CausalChannel":
    """The analytic part alone (no learning): the modified wave law through playout buffers at T0."""
    zero, one = jnp.float32(0.0), jnp.float32(1.0)
    zeros = jnp.zeros(feat.N_FEATURES, jnp.float32)          # float32 as trained, also under --x64
    empty = {"mean": zeros, "scale": jnp.ones(feat.N_FEATURES, jnp.float32), "out_mean": zero,
             "out_scale": zero, "lin_w": zeros, "lin_b": zero, "local_w": zero,
             "local_mean": zero, "local_scale": one, "residual_gain": one, "nets": {}}
    sides = {name: Side(name, 1, ()) for name in feat.SIDES}
    return CausalChannel({name: empty for name in feat.SIDES}, sides["master"], sides["slave"], float(nominal))
