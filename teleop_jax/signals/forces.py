"""Operator-force generators F_h*(t): step, sine, multi-sine, chirp, smooth spline, random mixtures.

Each generator is a pure function of a time vector (and a key where random), so a batch of forces
is a `jax.vmap` over keys. `parse_force_spec` turns a CLI spec such as ``step:amplitude=1,t0=1``
into a generator.
"""

from __future__ import annotations

import inspect
import math
from typing import Callable

import jax
import jax.numpy as jnp

from ..errors import UserError


def step(t, amplitude=1.0, t0=1.0):
    return jnp.where(t >= t0, amplitude, 0.0) * jnp.ones_like(t)


def sine(t, amplitude=1.0, frequency=0.2, phase=0.0, offset=0.0):
    return offset + amplitude * jnp.sin(2 * jnp.pi * frequency * t + phase)


def multisine(t, amplitudes, frequencies, phases):
    """Sum of sines; amplitudes, frequencies (Hz), phases (rad) are arrays of one length."""
    arg = 2 * jnp.pi * jnp.asarray(frequencies)[:, None] * t[None] + jnp.asarray(phases)[:, None]
    return jnp.sum(jnp.asarray(amplitudes)[:, None] * jnp.sin(arg), axis=0)


def chirp(t, amplitude=1.0, f0=0.05, f1=1.0, t1=None):
    """Linear chirp from f0 to f1 (Hz) over [0, t1] (default: the whole time vector)."""
    t1 = t[-1] if t1 is None else t1
    rate = (f1 - f0) / t1
    return amplitude * jnp.sin(2 * jnp.pi * (f0 * t + 0.5 * rate * t**2))


def spline_through(t, knot_times, knot_values):
    """C¹ cubic (Catmull–Rom) through the knots, uniform knot spacing; constant outside."""
    spacing = knot_times[1] - knot_times[0]
    padded = jnp.concatenate([knot_values[:1], knot_values, knot_values[-1:]])
    s = jnp.clip((t - knot_times[0]) / spacing, 0.0, knot_values.shape[0] - 1 - 1e-6)
    i = jnp.floor(s).astype(jnp.int32)
    u = s - i
    p0, p1, p2, p3 = padded[i], padded[i + 1], padded[i + 2], padded[i + 3]
    return 0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2
                  + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3)


def random_spline(key, t, amplitude=1.0, knot_spacing=2.0):
    """Smooth random force: a spline through uniform random knots in [−amplitude, amplitude]."""
    n_knots = max(2, int(math.ceil(float(t[-1] - t[0]) / knot_spacing)) + 1)
    knot_times = t[0] + knot_spacing * jnp.arange(n_knots)
    values = jax.random.uniform(key, (n_knots,), minval=-amplitude, maxval=amplitude)
    return spline_through(t, knot_times, values.at[0].set(0.0))


def random_step(key, t, amplitude=1.0):
    k1, k2 = jax.random.split(key)
    level = jax.random.uniform(k1, (), minval=-amplitude, maxval=amplitude)
    t0 = jax.random.uniform(k2, (), minval=0.0, maxval=0.5 * t[-1])
    return step(t, level, t0)


def random_sine(key, t, amplitude=1.0, min_frequency=0.05, max_frequency=1.0):
    k1, k2, k3 = jax.random.split(key, 3)
    amp = jax.random.uniform(k1, (), minval=0.2 * amplitude, maxval=amplitude)
    freq = jnp.exp(jax.random.uniform(k2, (), minval=math.log(min_frequency), maxval=math.log(max_frequency)))
    phase = jax.random.uniform(k3, (), maxval=2 * jnp.pi)
    return sine(t, amp, freq, phase)


def random_multisine(key, t, amplitude=1.0, n_tones=3, min_frequency=0.05, max_frequency=1.0):
    k1, k2, k3 = jax.random.split(key, 3)
    amps = jax.random.uniform(k1, (n_tones,), minval=0.1, maxval=1.0)
    amps = amplitude * amps / jnp.sum(amps)
    freqs = jnp.exp(jax.random.uniform(k2, (n_tones,), minval=math.log(min_frequency), maxval=math.log(max_frequency)))
    phases = jax.random.uniform(k3, (n_tones,), maxval=2 * jnp.pi)
    return multisine(t, amps, freqs, phases)


def random_chirp(key, t, amplitude=1.0, min_frequency=0.05, max_frequency=1.0):
    k1, k2 = jax.random.split(key)
    f0 = jax.random.uniform(k1, (), minval=min_frequency, maxval=0.5 * (min_frequency + max_frequency))
    f1 = jax.random.uniform(k2, (), minval=0.5 * (min_frequency + max_frequency), maxval=max_frequency)
    return chirp(t, amplitude, f0, f1)


RANDOM_KINDS: dict[str, Callable] = {
    "step": random_step,
    "sine": random_sine,
    "multisine": random_multisine,
    "chirp": random_chirp,
    "spline": random_spline,
}


def random_mixture(key, t, amplitude=1.0, kinds=("step", "sine", "spline")):
    """A random convex combination of one signal of each kind, scaled to peak `amplitude`.

    The Dirichlet(1, …, 1) weights are drawn as normalised exponentials (the same law; the gamma
    sampler behind `jax.random.dirichlet` takes seconds to compile), and the weighted sum is
    elementwise, so a force's bits do not depend on the batch it is drawn in (a matmul's rounding
    would).
    """
    keys = jax.random.split(key, len(kinds) + 1)
    exponentials = jax.random.exponential(keys[0], (len(kinds),))
    weights = exponentials / jnp.sum(exponentials)
    mix = jnp.zeros_like(jnp.asarray(t))
    for weight, kind, k in zip(weights, kinds, keys[1:]):
        mix = mix + weight * RANDOM_KINDS[kind](k, t, 1.0)
    return amplitude * mix / jnp.maximum(jnp.max(jnp.abs(mix)), 1e-9)


RANDOM_KINDS["mixture"] = random_mixture

DETERMINISTIC = {"step": step, "sine": sine, "chirp": chirp}


def kinds() -> list[str]:
    """Every generator name: the deterministic ones and ``random-<kind>``."""
    return sorted(DETERMINISTIC) + [f"random-{k}" for k in RANDOM_KINDS]


def generator(kind: str, **kwargs) -> Callable:
    """``f(key, t) -> force`` of one generator by name (see `kinds`) with keyword arguments; the one
    place a force generator is made (CLI specs, the dataset's operator inputs, sweeps).

    Deterministic kinds (step, sine, chirp) ignore the key; ``random-<kind>`` draws one per key.
    An argument whose default is an integer (``n_tones``) is taken as an integer."""
    if kind in DETERMINISTIC:
        fn = DETERMINISTIC[kind]
        kwargs = _check_kwargs(kind, fn, kwargs)
        return lambda key, t: fn(t, **kwargs)
    if kind.startswith("random-") and kind[len("random-"):] in RANDOM_KINDS:
        fn = RANDOM_KINDS[kind[len("random-"):]]
        kwargs = _check_kwargs(kind, fn, kwargs)
        return lambda key, t: fn(key, t, **kwargs)
    raise UserError(f"unknown force kind {kind!r}; choose from {', '.join(kinds())}")


def parse_force_spec(spec: str) -> Callable:
    """``kind:key=value,...`` (e.g. ``step:amplitude=1,t0=1``) → ``f(key, t) -> force``."""
    kind, _, arg_text = spec.partition(":")
    kwargs: dict[str, float] = {}
    for item in filter(None, arg_text.split(",")):
        name, eq, value = item.partition("=")
        if not eq:
            raise UserError(f"force spec {spec!r}: expected key=value, got {item!r}")
        try:
            kwargs[name.strip()] = float(value)
        except ValueError:
            raise UserError(f"force spec {spec!r}: {name.strip()} must be a number, got {value!r}") from None
    try:
        return generator(kind.strip(), **kwargs)
    except UserError as err:
        raise UserError(f"force spec {spec!r}: {err}") from None


def draw(gen: Callable, key, batch: int, t):
    """(batch, len(t)) forces of generator `gen`, one per key of ``split(key, batch)`` (vmapped)."""
    return jax.vmap(lambda k: gen(k, t))(jax.random.split(key, batch))


def _check_kwargs(kind, fn, kwargs) -> dict:
    params = {name: p for name, p in inspect.signature(fn).parameters.items() if name not in ("t", "key")}
    bad = sorted(set(kwargs) - set(params))
    if bad:
        raise UserError(f"unknown argument(s) {bad} for {kind}; allowed: {', '.join(params)}")
    out = {}
    for name, value in kwargs.items():
        default = params[name].default
        if isinstance(default, int) and not isinstance(default, bool):
            if float(value) != int(value) or int(value) < 1:
                raise UserError(f"{name} of {kind} must be a positive integer, got {value!r}")
            value = int(value)
        out[name] = value
    return out
