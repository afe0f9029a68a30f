"""Delay / jitter / noise / stiffness sweeps of the channels, side by side.

The built-in channels, and with `run = "RUN"` in the config the learned ensemble of a trained run
(`learned`, and `learned+pc` inside the passivity controller) as the simulator's channel.

Pure numerics: a grid of conditions becomes one batched rollout per (channel, stiffness) group —
conditions × operator inputs along the batch axis — and each condition is summarised by tracking
errors, the channel's integral passivity and divergence. `teleop_jax.commands.sweep` adds the
files, resume and plots.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .errors import UserError
from .io.toml import read_toml
from .signals import band_limited_noise, parse_force_spec
from .signals import forces as force_lib
from .sim import BUILTIN_CHANNELS, Drive, Held, SimConfig, load_preset, params_from_dict, simulate

PC_SUFFIX = "+pc"  # "modified-wave+pc": the channel inside the passivity observer / controller
LEARNED = "learned"  # the stacked ensemble of the config's `run`


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    channels: tuple[str, ...] = ("pure-delay", "wave", "modified-wave", "modified-wave+pc")
    delays: tuple[float, ...] = (0.05, 0.1, 0.2, 0.5)
    jitter_variances: tuple[float, ...] = (0.0, 0.001)
    noise_powers: tuple[float, ...] = (0.0, 1.0)
    env_stiffness: tuple[float, ...] = (0.0,)
    n_inputs: int = 8
    force: str = "random-mixture:amplitude=100"
    duration: float = 20.0
    dt: float = 1e-3
    jitter_sample_time: float = 2.0
    noise_sample_time: float = 0.1
    noise_mode: str = "in_loop"
    preset: str = "paper"
    decimate: int = 1  # the energy minimum is taken over recorded samples only
    seed: int = 0
    run: str = ""      # a trained run folder, for the channels "learned" and "learned+pc"

    def __post_init__(self):
        for name in self.channels:
            base = name.removesuffix(PC_SUFFIX)
            if base not in BUILTIN_CHANNELS and base != LEARNED:
                raise UserError(f"sweep: unknown channel {name!r}; use {', '.join(BUILTIN_CHANNELS)} or {LEARNED} "
                                f"(append {PC_SUFFIX!r} for the passivity controller)")
            if base == LEARNED and not self.run:
                raise UserError(f"sweep: channel {name!r} needs run = \"RUN\" (a folder of `teleop-jax train`)")
        for field, low in (("delays", 0.0), ("jitter_variances", 0.0), ("noise_powers", 0.0)):
            values = getattr(self, field)
            if not values or any(not math.isfinite(v) or v < low for v in values):
                raise UserError(f"sweep: {field} must be a non-empty list of finite values >= {low}, got {list(values)}")
        if self.n_inputs < 1 or not (self.duration > 0) or not (self.dt > 0):
            raise UserError("sweep: n_inputs >= 1, duration > 0 and dt > 0 are required")
        if self.noise_mode not in ("in_loop", "measurement"):
            raise UserError(f"sweep: noise_mode must be 'in_loop' or 'measurement', got {self.noise_mode!r}")
        if not (isinstance(self.decimate, int) and self.decimate >= 1):
            raise UserError(f"sweep: decimate must be an integer >= 1, got {self.decimate!r}")
        if round(self.duration / self.dt) % self.decimate:
            raise UserError(f"sweep: decimate={self.decimate} must divide the {round(self.duration / self.dt)} steps")
        parse_force_spec(self.force)  # fails early on a bad spec

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def conditions(self) -> list[dict]:
        return [dict(delay=d, jitter_variance=j, noise_power=p)
                for d, j, p in itertools.product(self.delays, self.jitter_variances, self.noise_powers)]


def load_sweep_config(path) -> SweepConfig:
    table = read_toml(path, "sweep config")
    table = table.get("sweep", table)
    known = {f.name for f in dataclasses.fields(SweepConfig)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise UserError(f"sweep config {path}: unknown key(s) {unknown}; known: {', '.join(sorted(known))}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
    return SweepConfig(**values)


def group_drive(config: SweepConfig, conditions: list[dict]) -> Drive:
    """Conditions × inputs on the batch axis (condition-major); the same inputs and noise draws
    for every condition and channel, so channels are compared on identical disturbances."""
    n = config.n_steps
    t = jnp.arange(n) * config.dt
    forces = force_lib.draw(parse_force_spec(config.force), jax.random.PRNGKey(config.seed), config.n_inputs, t)
    hold = max(1, int(round(config.jitter_sample_time / config.dt)))
    standard = jax.random.normal(jax.random.PRNGKey(config.seed + 1), (config.n_inputs, math.ceil(n / hold)))
    noise_keys = jax.random.split(jax.random.PRNGKey(config.seed + 2), config.n_inputs)
    unit_noise = jax.vmap(lambda k: band_limited_noise(k, 1.0, config.noise_sample_time, config.dt, n))(noise_keys)
    # The paper's variable delay, T = max(T0 + T_d, dt) with T_d ~ N(0, variance) held `hold` steps.
    delay = Held(jnp.concatenate([jnp.maximum(c["delay"] + math.sqrt(c["jitter_variance"]) * standard, config.dt)
                                  if c["jitter_variance"] > 0 else jnp.full(standard.shape, c["delay"])
                                  for c in conditions]), hold)
    noise = Held(jnp.concatenate([math.sqrt(c["noise_power"]) * unit_noise.values for c in conditions]),
                 unit_noise.hold_steps)
    return Drive(jnp.tile(forces, (len(conditions), 1)), delay, delay, noise)


def summarise(records, status, n_conditions: int, n_inputs: int) -> list[dict]:
    """Per condition: RMS position and force tracking, worst min-energy, passive and diverged shares."""
    status = np.asarray(status).reshape(n_conditions, n_inputs)
    get = lambda name: np.asarray(records[name], dtype=np.float64).reshape(n_conditions, n_inputs, -1)
    position, force, energy = get("x_m") - get("x_s"), get("F_h") - get("F_e"), get("E")
    rows = []
    for i in range(n_conditions):
        ok = status[i] < 0
        rms = lambda e: float(np.sqrt(np.mean(e[i][ok] ** 2))) if ok.any() else float("nan")
        min_energy = np.nanmin(np.where(np.isfinite(energy[i]), energy[i], np.nan), axis=1)
        rows.append(dict(position_rms_m=rms(position), force_rms_N=rms(force),
                         min_energy_J=float(np.nanmin(min_energy)),
                         share_passive=float(np.mean((min_energy >= 0) & ok)),
                         share_diverged=float(np.mean(~ok))))
    return rows


@functools.lru_cache(maxsize=2)
def learned_channel_of(run: str, dt: float):
    """The stacked ensemble of a trained run as a simulator channel (see `verify.closed_loop`)."""
    from .ensemble import run as runlib
    from .data.dataset import load_dataset
    from .verify.closed_loop import learned_channel
    from .verify.ensemble_jax import EnsembleJax

    stack, info, _, _ = runlib.read_run(run)
    sample_time = float(info["dataset"]["sample_time"])
    if abs(sample_time - dt) > 1e-12:
        raise UserError(f"sweep: the learned channel of {run} was trained at a sample time of {sample_time} s; "
                        f"set dt = {sample_time}")
    data_path = info["dataset"]["path"]
    try:
        nominal_delay = float(load_dataset(data_path, verify=False, signals=()).config.delay)
    except UserError as err:
        raise UserError(f"sweep: the learned channel needs its training dataset for the nominal delay: {err}") from None
    return learned_channel(EnsembleJax(stack), runlib.Scalers(**info["scalers"]), nominal_delay, dt)


def run_group(config: SweepConfig, channel: str, stiffness: float) -> list[dict]:
    """One compiled, batched rollout for every condition of the grid with one channel and stiffness."""
    conditions = config.conditions()
    params = params_from_dict({"env_stiffness": stiffness}, base=load_preset(config.preset))
    max_delay = max(config.delays) + 5 * math.sqrt(max(config.jitter_variances)) + 2 * config.dt
    base = channel.removesuffix(PC_SUFFIX)
    sim_config = SimConfig(n_steps=config.n_steps, dt=config.dt, max_delay=max_delay,
                           channel=base, noise_mode=config.noise_mode,
                           record=("x_m", "x_s", "F_h", "F_e", "E"), decimate=config.decimate,
                           passivity_control=channel.endswith(PC_SUFFIX))
    learned = learned_channel_of(config.run, config.dt) if base == LEARNED else None
    records, status = simulate(params, group_drive(config, conditions), sim_config, learned)
    rows = summarise(records, status, len(conditions), config.n_inputs)
    return [dict(channel=channel, env_stiffness=stiffness, **c, **r) for c, r in zip(conditions, rows)]
