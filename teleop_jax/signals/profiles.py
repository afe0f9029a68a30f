"""Delay and noise profiles as `Held` tables (pure JAX, vmappable over keys)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ..sim.loop import Drive, Held, hold_steps


def constant_delay(delay: float, n_steps: int) -> Held:
    """The same one-way delay T (s) at every step."""
    return Held(jnp.full((1,), delay), hold_steps=n_steps)


def jitter_delay(key, nominal, variance: float, sample_time: float, dt: float, n_steps: int) -> Held:
    """The paper's variable delay: T = max(T0 + T_d, dt), T_d ~ N(0, variance) drawn every sample_time.
    T0 is a nominal delay (s), or a per-step profile (n_steps,) with T_d held on top of it."""
    hold = hold_steps(sample_time, dt)
    deviation = math.sqrt(variance) * jax.random.normal(key, (math.ceil(n_steps / hold),))
    if jnp.ndim(nominal) == 0:
        return Held(jnp.maximum(nominal + deviation, dt), hold_steps=hold)
    return Held(jnp.maximum(nominal + deviation[jnp.arange(n_steps) // hold], dt), hold_steps=1)


def delay_from_array(values) -> Held:
    """A user delay profile: the one-way delay (s) at every step, shape (n_steps,)."""
    return Held(jnp.asarray(values), hold_steps=1)


def band_limited_noise(key, power: float, sample_time: float, dt: float, n_steps: int) -> Held:
    """Simulink's band-limited white noise on (M1, N2): N(0, power / sample_time) held for sample_time."""
    hold = hold_steps(sample_time, dt)
    draws = jax.random.normal(key, (math.ceil(n_steps / hold), 2))
    return Held(math.sqrt(power / sample_time) * draws, hold_steps=hold)


def no_noise(n_steps: int) -> Held:
    return Held(jnp.zeros((1, 2)), hold_steps=n_steps)


def trajectory_draw_keys(key, batch: int):
    """(batch, 3) keys, per trajectory, of its forward delay, backward delay and noise draws, from one
    key. They depend on `key` and the batch only: drives made with one key for different conditions
    share their random numbers."""
    forward, backward, noise = (jax.random.split(k, batch) for k in jax.random.split(key, 3))
    return jnp.stack([forward, backward, noise], axis=1)


def held_drive(keys, force, dt: float, *, delay=0.1, jitter_variance: float = 0.0,
               jitter_sample_time: float = 2.0, noise_power: float = 0.0, noise_sample_time: float = 0.1,
               independent_directions: bool = False, full_tables: bool = False):
    """The drive of forces (B, N) with each trajectory's draws from its own keys (B, 3) (forward
    delay, backward delay, noise: `trajectory_draw_keys`, or a dataset's per-trajectory keys): the
    jitter and noise tables are drawn here and nowhere else (`jitter_delay`, `band_limited_noise`).
    `delay` is a nominal delay (s) or per-step profiles (B, N). `make_drive` documents the rest."""
    force = jnp.asarray(force)
    batch, n_steps = force.shape
    profile = jnp.ndim(delay) > 0
    if jitter_variance > 0:
        draw = jax.vmap(lambda k, nominal: jitter_delay(k, nominal, jitter_variance, jitter_sample_time, dt, n_steps),
                        in_axes=(0, 0 if profile else None))
        forward = draw(keys[:, 0], delay)
        backward = draw(keys[:, 1], delay) if independent_directions else forward
    elif profile:
        forward = backward = Held(jnp.asarray(delay), hold_steps=1)
    elif full_tables:
        hold = hold_steps(jitter_sample_time, dt)
        forward = backward = Held(jnp.full((batch, math.ceil(n_steps / hold)), delay), hold_steps=hold)
    else:
        forward = backward = Held(jnp.full((batch, 1), delay), hold_steps=n_steps)
    if noise_power > 0:
        noise = jax.vmap(lambda k: band_limited_noise(k, noise_power, noise_sample_time, dt, n_steps))(keys[:, 2])
    elif full_tables:
        hold = hold_steps(noise_sample_time, dt)
        noise = Held(jnp.zeros((batch, math.ceil(n_steps / hold), 2)), hold_steps=hold)
    else:
        noise = Held(jnp.zeros((batch, 1, 2)), hold_steps=n_steps)
    return Drive(force, forward, backward, noise)


def make_drive(key, force, dt: float, *, delay: float = 0.1, jitter_variance: float = 0.0,
               jitter_sample_time: float = 2.0, noise_power: float = 0.0, noise_sample_time: float = 0.1,
               independent_directions: bool = False, full_tables: bool = False):
    """A batch of drives for forces (B, N): nominal delay with optional held Gaussian jitter, and
    optional band-limited noise, each trajectory with its own draws from `key`
    (`trajectory_draw_keys`). The simulator's shorthand for one condition; the scenario layer's
    builder (`evaluate.build_drive`) makes its drives with the same `held_drive`.

    Both directions share one delay profile unless `independent_directions`. A constant delay is
    used as given (zero included: an algebraic feedthrough); a jittered one is the paper's
    ``max(T0 + T_d, dt)``. The draws depend on `key` and the shapes only, scaled by the standard
    deviations: drives made with one key for different conditions share their random numbers.
    With `full_tables`, a constant delay or zero noise is still a table of the jittered / noisy
    shape, so that drives of different conditions stack into one batch.
    """
    batch = jnp.shape(force)[0]
    return held_drive(trajectory_draw_keys(key, batch), force, dt, delay=delay, jitter_variance=jitter_variance,
                      jitter_sample_time=jitter_sample_time, noise_power=noise_power,
                      noise_sample_time=noise_sample_time, independent_directions=independent_directions,
                      full_tables=full_tables)
