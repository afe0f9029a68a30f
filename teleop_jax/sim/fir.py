"""A many-parameter design problem: a K-tap FIR shaping filter on the wave the slave receives.

`FIRWaveChannel` is the modified wave channel (Chen et al. 2018) with the slave's received wave
filtered: ``M2 = (Σ_k h_k · N1(t − T_f − k·dt) − N2) / b``; the master side is the modified law's
``N1 = b·M1 + N2(t − T_b)``. The taps are array leaves (designable, no retracing when they
change); ``h = (1, 0, …, 0)`` is the modified wave channel itself. The slave reads only the
forward line and its own port, so the channel is network-causal; it is affine, so the loop solves
its step exactly. Passivity is not built in (a filter with gain above 1 at some frequency can
generate energy): the design's passivity constraint, measured on every rollout, decides.

Registered as ``fir-wave`` (32 taps, identity filter) in `teleop_jax.registry`; the design
problem designs the taps with ``[design] fir_taps = K``. The delay line must hold T_f + (K − 1)·dt
(`SimConfig.max_delay`): reads past it are clipped to the oldest sample, as for any delay. It
takes the step loop (it is not a plain `DelayLineChannel`), one gather of K − 1 samples per step.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

from . import delay as delay_line
from .channels import ChannelBase, Lines, Ports, empty_lines, write_lines


def identity_taps(n: int, dtype=jnp.float32):
    return jnp.zeros((n,), dtype).at[0].set(1.0)


@struct.dataclass
class FIRWaveChannel(ChannelBase):
    taps: Any

    def init(self, batch: int, config) -> Lines:
        return empty_lines(batch, config)

    def outputs(self, params, state: Lines, ports: Ports):
        rx_m = delay_line.read(state.backward, ports.k, ports.t_b, ports.dt, ports.n2)
        n1 = params.b * ports.m1 + rx_m
        taps = jnp.asarray(self.taps, jnp.result_type(ports.t_f))
        # Tap 0 may be read at a delay below one step (this step's own N1 is then its newer point).
        first = delay_line.read(state.forward, ports.k, ports.t_f, ports.dt, n1)
        rx_s = taps[0] * first + self._later_taps(state.forward, ports, taps)
        m2 = (rx_s - ports.n2) / params.b
        return n1, m2, dict(rx_m=rx_m, rx_s=rx_s, forward=n1, backward=ports.n2)

    @staticmethod
    def _later_taps(line, ports: Ports, taps):
        """Σ_{k>=1} h_k · line(t − T_f − k·dt), all taps read in one gather (each at least a step back)."""
        if taps.shape[0] < 2:
            return 0.0
        k = jnp.arange(1, taps.shape[0], dtype=taps.dtype)
        return delay_line.read_lag(line, ports.k, ports.t_f[:, None] / ports.dt + k[None, :], 0.0) @ taps[1:]

    def update(self, params, state: Lines, memo, ports: Ports, keep) -> Lines:
        return write_lines(state, ports.k, memo["forward"], memo["backward"], keep)

    def steady_law(self):
        """The law at steady state (constant delays: every read returns the value sent)."""
        gain = jnp.sum(self.taps)

        def law(b, m1, n2, read_forward, read_backward):
            n1 = b * m1 + read_backward(n2)
            return n1, (gain * read_forward(n1) - n2) / b, n1, n2
        return law
