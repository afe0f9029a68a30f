"""Delay / jitter / noise / stiffness / packet-network sweeps of the channels, side by side.

Any registered channel (`teleop_jax.registry`), with ``+pc`` for the passivity controller; with
``run = "RUN"`` in the config the learned channel of a trained run (`learned`, `learned+pc`).

Pure numerics: a grid of conditions, run through the one evaluation layer (`teleop_jax.evaluate`:
one drive builder, one summary) per (channel, stiffness) group. `teleop_jax.commands.sweep` adds
the files, resume and plots.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp

from . import registry
from .errors import UserError
from .evaluate import Condition, Setup, evaluate, public
from .io.toml import read_toml
from .signals import parse_force_spec
from .sim import load_preset


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    channels: tuple[str, ...] = ("pure-delay", "wave", "modified-wave", "modified-wave+pc")
    delays: tuple[float, ...] = (0.05, 0.1, 0.2, 0.5)
    jitter_variances: tuple[float, ...] = (0.0, 0.001)
    noise_powers: tuple[float, ...] = (0.0, 1.0)
    env_stiffness: tuple[float, ...] = (0.0,)
    # packet-network axes, the dataset config's keys (`data.config.network_of`) as lists: the send
    # period in steps (0: the interpolated lines), the loss rate, the mean burst length in packets
    # (0: Bernoulli). A period of 0 takes only loss 0 and burst 0, a loss of 0 only burst 0 (the grid
    # skips the other points there).
    packet_period: tuple[int, ...] = (0,)
    loss: tuple[float, ...] = (0.0,)
    burst: tuple[float, ...] = (0.0,)
    n_inputs: int = 8
    force: str = "random-mixture:amplitude=100"
    duration: float = 20.0
    dt: float = 1e-3
    jitter_sample_time: float = 2.0
    noise_sample_time: float = 0.1
    noise_mode: str = "in_loop"
    preset: str = "paper"
    seed: int = 0
    run: str = ""      # a trained run folder, for the channels "learned" and "learned+pc"

    def __post_init__(self):
        for name in self.channels:
            registry.check_name(name)
            if registry.needs_run(name) and not self.run:
                raise UserError(f"sweep: channel {name!r} needs run = \"RUN\" (a folder of `teleop-jax train`)")
        for field, low in (("delays", 0.0), ("jitter_variances", 0.0), ("noise_powers", 0.0), ("env_stiffness", 0.0)):
            values = getattr(self, field)
            if not values or any(not math.isfinite(v) or v < low for v in values):
                raise UserError(f"sweep: {field} must be a non-empty list of finite values >= {low}, got {list(values)}")
        for field in NETWORK_AXES:
            if not getattr(self, field):
                raise UserError(f"sweep: {field} must be a non-empty list, got []")
        try:
            networks = self.networks()
        except UserError as err:
            raise UserError(f"sweep: {err}") from None
        if not networks:
            raise UserError("sweep: packet_period 0 (the interpolated lines) takes loss 0 and burst 0 only; "
                            "give a packet_period >= 1 for the losses")
        if self.n_inputs < 1 or not (self.duration > 0) or not (self.dt > 0):
            raise UserError("sweep: n_inputs >= 1, duration > 0 and dt > 0 are required")
        parse_force_spec(self.force)  # fails early on a bad spec

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def networks(self) -> list[tuple[tuple, object]]:
        """((packet_period, loss, burst), network or None) of every point of the network axes; at
        period 0 only (0, 0, 0), the interpolated lines; at loss 0 only burst 0 (bursts of nothing
        lost are the same network)."""
        from .data.config import network_of

        points = []
        for period, loss, burst in itertools.product(self.packet_period, self.loss, self.burst):
            if (period == 0 and (loss or burst)) or (loss == 0 and burst):      # no loss: no bursts either
                continue
            points.append(((period, loss, burst), network_of(period, loss, burst)))
        return points

    def conditions(self, stiffness: float = 0.0) -> list[Condition]:
        return [Condition(delay=d, jitter_variance=j, noise_power=p, env_stiffness=stiffness, network=net)
                for d, j, p, (_, net) in itertools.product(self.delays, self.jitter_variances, self.noise_powers,
                                                           self.networks())]

    def grid(self) -> list[dict]:
        """The network axes' values of every condition of `conditions`, in the same order."""
        return [dict(zip(NETWORK_AXES, point)) for _, _, _, (point, _) in
                itertools.product(self.delays, self.jitter_variances, self.noise_powers, self.networks())]

    def settings(self) -> dict:
        """The config as a dict for its hash and sweep.json; without the network axes when they are at
        their defaults (so a sweep folder made before them resumes)."""
        out = dataclasses.asdict(self)
        if all(getattr(self, f) == (v,) for f, v in zip(NETWORK_AXES, (0, 0.0, 0.0))):
            for field in NETWORK_AXES:
                del out[field]
        return out

    def setup(self) -> Setup:
        return Setup(duration=self.duration, dt=self.dt, jitter_sample_time=self.jitter_sample_time,
                     noise_sample_time=self.noise_sample_time, noise_mode=self.noise_mode, seed=self.seed + 1)

    def forces(self):
        """(n_inputs, n_steps) operator inputs, the same for every channel and condition."""
        t = jnp.arange(self.n_steps) * self.dt
        keys = jax.random.split(jax.random.PRNGKey(self.seed), self.n_inputs)
        return jax.vmap(lambda k: parse_force_spec(self.force)(k, t))(keys)


def load_sweep_config(path) -> SweepConfig:
    table = read_toml(path, "sweep config")
    table = table.get("sweep", table)
    known = {f.name for f in dataclasses.fields(SweepConfig)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise UserError(f"sweep config {path}: unknown key(s) {unknown}; known: {', '.join(sorted(known))}")
    values = {k: tuple(v) if isinstance(v, list) else (v,) if k in NETWORK_AXES else v for k, v in table.items()}
    return SweepConfig(**values)


def run_group(config: SweepConfig, channel: str, stiffness: float, progress=None) -> list[dict]:
    """Every condition of the grid for one channel at one environment stiffness (one batched,
    compiled rollout with every condition on the batch axis)."""
    value = registry.make(channel, run=config.run, dt=config.dt, noise_sample_time=config.noise_sample_time)
    rows = evaluate({channel: value}, config.conditions(stiffness), config.forces(), load_preset(config.preset),
                    config.setup(), progress=progress)
    keep = ("delay", "jitter_variance", "noise_power", "env_stiffness")
    with_network = len(config.networks()) > 1 or config.networks()[0][1] is not None
    return [dict(channel=channel, **{k: r[k] for k in keep}, **(point if with_network else {}),
                 **{k: v for k, v in public(r).items() if k not in keep + ("channel",) and k in SUMMARY})
            for r, point in zip(rows, config.grid())]


NETWORK_AXES = ("packet_period", "loss", "burst")
SUMMARY = ("n", "position_rms_m", "position_rms_worst_m", "force_rms_N", "force_rms_worst_N", "min_energy_J",
           "median_min_energy_J", "share_passive", "share_diverged")
