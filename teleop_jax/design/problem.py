"""The design objective and constraints, as pure JAX functions of the designed parameters.

A design is a point `u` in the unit box [0, 1]^d (one coordinate per designed parameter, mapped
linearly or logarithmically onto its bounds), so the optimisers share one parametrisation and the
gain bounds can never be violated. For each design the whole batch of conditions is simulated
(environment groups by `vmap`, conditions within a group as the simulator's batch) and scored:

transparency (the objective J, all terms dimensionless; NMSE = normalised mean-square error)
  position  mean over conditions of log(1 + NMSE), NMSE = Σ(x_m − x_s)² / Σx_m²
  force     mean over conditions of log(1 + NMSE), NMSE = Σ(F_h − F_e)² / ΣF_h² (contact conditions; 0 in free space)
  impedance Lawrence's transparency Z_t = Z_e: mean over a log frequency grid, environments and
            nominal delays of |Z_t − Z_e|² / (|Z_t| + |Z_e| + |Z_m|)², with Z_t(jω) = F_h/V_h solved
            exactly from the loop equations at constant delay (e^{−jωT})
  steady state log(1 + (x_m − x_s)² / x_m²) at steady state under a constant operator force, solved
            exactly from the loop equations (all velocities zero, delays constant: every line read
            returns what was sent), mean over the environments without stiffness
constraints (margins >= 0 is feasible)
  divergence   no rollout diverges (status == −1)
  passivity    min_t E(t) + tolerance >= 0 on every rollout
  decay        once the operator force stops, v_m, v_s and x_m − x_s decay at a rate >= min_decay_rate:
               σ = −log(rms over the last quarter of the tail / max(rms while forced, rms over its first quarter)) / t_late
               (noise-free conditions; a signal below decay_floor of its peak counts as decayed)
  steady state |x_m − x_s| / |x_m| <= steady_state_tolerance at steady state in the environments
               without stiffness
  bounds       by construction (the unit box)
The optimised loss is J plus penalties, linear in the violations (exact-penalty style): the relative
passivity violation (through tanh), the decay-rate shortfall (for a diverged rollout, its growth
rate before the divergence takes the place of the decay rate), and a constant per diverged rollout.
A diverged rollout's transparency terms are taken over its finite part, before the divergence.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .. import registry
from ..evaluate import Condition, Setup, build_drive
from ..signals import forces as force_lib
from ..sim import Drive, Held, Params, SimConfig, load_preset, rollout
from .config import BaselineConfig, DesignConfig, OptimiserConfig
from .summary import objective_text, summarise  # noqa: F401
from .statics import impedance_mismatch, steady_state_positions, transmitted_impedance  # noqa: F401

RECORD = ("x_m", "x_s", "v_m", "v_s", "F_h", "F_e", "E")
_TINY = 1e-12


# ----------------------------------------------------------------------------- parametrisation
@dataclasses.dataclass(frozen=True)
class Space:
    """Map between unit coordinates u ∈ [0, 1]^d and the designed parameter values."""

    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    log: tuple[bool, ...]

    @classmethod
    def from_config(cls, config: DesignConfig) -> "Space":
        names = tuple(config.params) + config.tap_names
        bounds = [config.bound(n) for n in names]
        return cls(names, tuple(b.low for b in bounds), tuple(b.high for b in bounds),
                   tuple(b.scale == "log" for b in bounds))

    @property
    def dim(self) -> int:
        return len(self.names)

    def to_values(self, u):
        u = jnp.asarray(u)
        lo, hi, lg = (jnp.asarray(a, u.dtype) for a in (self.low, self.high, self.log))
        linear = lo + (hi - lo) * u
        logged = jnp.exp(jnp.log(jnp.where(lg > 0, lo, 1.0)) + (jnp.log(jnp.where(lg > 0, hi, 2.0))
                                                                - jnp.log(jnp.where(lg > 0, lo, 1.0))) * u)
        return jnp.where(lg > 0, logged, linear)

    def to_unit(self, values) -> np.ndarray:
        """Unit coordinates of the given values (outside [0, 1] where a value is out of bounds)."""
        v = np.asarray(values, np.float64)
        lo, hi, lg = np.asarray(self.low), np.asarray(self.high), np.asarray(self.log)
        with np.errstate(divide="ignore", invalid="ignore"):
            logged = (np.log(np.where(v > 0, v, np.nan)) - np.log(np.where(lg, lo, 1.0))) / (
                np.log(np.where(lg, hi, 2.0)) - np.log(np.where(lg, lo, 1.0)))
        return np.where(lg, logged, (v - lo) / (hi - lo))

    def values_of(self, params: Params) -> np.ndarray:
        """The parameters' values; FIR taps (not parameters) at the identity filter (1, 0, …, 0)."""
        return np.array([float(getattr(params, n)) if not n.startswith("fir_") else float(n == "fir_0")
                         for n in self.names])

    def apply(self, base: Params, u) -> Params:
        values = self.to_values(u)
        return base.replace(**{n: values[i] for i, n in enumerate(self.names) if not n.startswith("fir_")})

    def taps(self, u):
        """The FIR taps of the design (empty when the problem has none)."""
        values = self.to_values(u)
        return jnp.stack([values[i] for i, n in enumerate(self.names) if n.startswith("fir_")]) if any(
            n.startswith("fir_") for n in self.names) else None

    def bound_margins(self, values) -> dict[str, float]:
        """Per parameter min(value − low, high − value) (>= 0 inside the box)."""
        return {n: float(min(v - lo, hi - v)) for n, v, lo, hi in zip(self.names, values, self.low, self.high)}


# ----------------------------------------------------------------------------- conditions
@struct.dataclass
class Conditions:
    """The batch every design is scored on: G environment groups × K conditions each."""

    force: Any            # (G, K, N)
    delay_forward: Any    # (G, K, Hd) s, held for jitter hold steps
    delay_backward: Any
    noise: Any            # (G, K, Hn, 2)
    env_damping: Any      # (G,)
    env_stiffness: Any    # (G,)
    noise_free: Any       # (G, K) bool: the decay constraint is measured here
    delay_hold: int = struct.field(pytree_node=False, default=1)
    noise_hold: int = struct.field(pytree_node=False, default=1)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.force.shape[:2])

    def take(self, start: int, stop: int) -> "Conditions":
        """Conditions [start, stop) of every group (a gradient chunk)."""
        cut = lambda a: a[:, start:stop]
        return self.replace(force=cut(self.force), delay_forward=cut(self.delay_forward),
                            delay_backward=cut(self.delay_backward), noise=cut(self.noise),
                            noise_free=cut(self.noise_free))


def _force(kind: str, key, t, amplitude: float, active: float):
    k1, k2, k3 = jax.random.split(key, 3)
    if kind == "step":
        level = amplitude * jax.random.uniform(k1, (), minval=0.5, maxval=1.0) * jnp.where(
            jax.random.bernoulli(k2), 1.0, -1.0)
        t0 = jax.random.uniform(k3, (), minval=0.05 * active, maxval=0.3 * active)
        f = force_lib.step(t, level, t0)
    elif kind == "sine":
        freq = jnp.exp(jax.random.uniform(k1, (), minval=math.log(0.1), maxval=math.log(1.0)))
        f = force_lib.sine(t, amplitude, freq)
    else:  # spline
        f = force_lib.random_spline(k1, t, amplitude, knot_spacing=max(0.25, active / 6.0))
    return jnp.where(t < active, f, 0.0)


def build_conditions(config: DesignConfig) -> tuple[Conditions, list[dict]]:
    """The conditions and a description of each (for the report), deterministic in problem.seed:
    condition i's force and draws from its own key ``fold_in(PRNGKey(seed), i)``, its drive from
    `evaluate.build_drive` (both directions share one delay profile)."""
    p = config.problem
    n = p.n_steps
    t = jnp.arange(n) * p.dt
    active = (1.0 - p.quiet_fraction) * p.duration
    cells = [(d, j, w) for d in p.delays for j in p.jitter_variances for w in p.noise_powers]
    setup = Setup(duration=p.duration, dt=p.dt, jitter_sample_time=p.jitter_sample_time,
                  noise_sample_time=p.noise_sample_time, noise_mode=p.noise_mode)
    root = jax.random.PRNGKey(p.seed)
    G, K = len(p.environments), p.conditions_per_environment
    drives, quiet, info = [], [], []
    for g, (be, ke) in enumerate(p.environments):
        for k in range(K):
            delay, jitter, power = cells[k % len(cells)]
            kind = p.forces[(k // len(cells)) % len(p.forces)]
            kf, *draw_keys = jax.random.split(jax.random.fold_in(root, g * K + k), 4)
            force = _force(kind, kf, t, p.force_amplitude, active)
            condition = Condition(delay=delay, jitter_variance=jitter, noise_power=power)
            drives.append(build_drive(force[None], [condition], setup, keys=jnp.stack(draw_keys)[None]))
            quiet.append(power == 0.0)
            info.append(dict(group=g, env_damping=be, env_stiffness=ke, delay=delay, jitter_variance=jitter,
                             noise_power=power, force=kind))
    shape = lambda xs: jnp.concatenate(xs).reshape(G, K, *xs[0].shape[1:]).astype(jnp.float32)
    conditions = Conditions(
        force=shape([d.force for d in drives]), delay_forward=shape([d.delay_forward.values for d in drives]),
        delay_backward=shape([d.delay_backward.values for d in drives]),
        noise=shape([d.noise.values for d in drives]),
        env_damping=jnp.asarray([e[0] for e in p.environments], jnp.float32),
        env_stiffness=jnp.asarray([e[1] for e in p.environments], jnp.float32),
        noise_free=jnp.asarray(quiet).reshape(G, K), delay_hold=drives[0].delay_forward.hold_steps,
        noise_hold=drives[0].noise.hold_steps)
    return conditions, info


def sim_config(config: DesignConfig) -> SimConfig:
    p = config.problem
    return SimConfig(n_steps=p.n_steps, dt=p.dt, max_delay=p.max_delay, noise_mode=p.noise_mode, record=RECORD, decimate=p.decimate,
                     divergence_threshold=p.divergence_threshold, dtype=p.dtype, block=p.block)


def base_params(config: DesignConfig) -> Params:
    """The plant (and the start of the design): the problem's preset with free-space environment."""
    return load_preset(config.problem.preset).replace(env_damping=0.0, env_stiffness=0.0)


# ----------------------------------------------------------------------------- metrics
def design_channel(config: DesignConfig, u=None):
    """The channel the design is for (a registry name in the config); with `design.fir_taps`, the
    modified wave channel with the design's FIR taps (`sim.fir`)."""
    if config.fir_taps:
        from ..sim.fir import FIRWaveChannel, identity_taps

        taps = identity_taps(config.fir_taps) if u is None else Space.from_config(config).taps(u)
        return FIRWaveChannel(taps)
    return registry.make(config.problem.channel)


def _simulate_groups(params: Params, conditions: Conditions, sim: SimConfig, channel):
    def group(be, ke, force, dfw, dbw, noise):
        drive = Drive(force, Held(dfw, conditions.delay_hold), Held(dbw, conditions.delay_hold),
                      Held(noise, conditions.noise_hold))
        return rollout(params.replace(env_damping=be, env_stiffness=ke), drive, sim, channel)

    args = (conditions.env_damping, conditions.env_stiffness, conditions.force, conditions.delay_forward,
            conditions.delay_backward, conditions.noise)
    if sim.block:   # the block path's per-block choice is a lax.switch, which vmap would turn into a select
        return jax.lax.map(lambda a: group(*a), args)
    return jax.vmap(group)(*args)


def _nmse(error, reference):
    """Σ error² / Σ reference², scaled first so that large (growing) signals cannot overflow."""
    scale = jnp.maximum(jnp.max(jnp.abs(reference), -1, keepdims=True), jnp.max(jnp.abs(error), -1, keepdims=True))
    scale = jnp.maximum(scale, _TINY)
    return jnp.sum((error / scale) ** 2, -1) / (jnp.sum((reference / scale) ** 2, -1) + _TINY)


def _growth_rate(z, finite, dt_rec, cap):
    """Least-squares slope (1/s) of log of the running peak of z over the finite samples below `cap`.

    ≈ the growth rate λ of an unstable response, whatever its length, so it is a smooth measure
    for a rollout that diverged part way (where the records end). Samples above `cap` (close to
    the divergence) are left out: their gradients are dominated by float32 round-off."""
    finite = finite & (z <= cap)
    envelope = jax.lax.cummax(jnp.where(finite, z, 0.0), axis=z.ndim - 1)
    top = jax.lax.stop_gradient(jnp.max(envelope, -1, keepdims=True))
    log_env = jnp.log(jnp.maximum(envelope, 1e-9 * top + 1e-30))
    w = finite.astype(z.dtype)
    t = jnp.broadcast_to(jnp.arange(z.shape[-1], dtype=z.dtype) * dt_rec, z.shape)
    count = jnp.maximum(jnp.sum(w, -1, keepdims=True), 1.0)
    t_mean = jnp.sum(w * t, -1, keepdims=True) / count
    l_mean = jnp.sum(w * log_env, -1, keepdims=True) / count
    cov = jnp.sum(w * (t - t_mean) * (log_env - l_mean), -1)
    var = jnp.sum(w * (t - t_mean) ** 2, -1)
    return cov / jnp.maximum(var, _TINY)


def rollout_metrics(records: dict, status, conditions: Conditions, config: DesignConfig):
    """Per-condition metrics (G, K) from the records of one batch of rollouts."""
    p, c = config.problem, config.constraints
    diverged = status >= 0
    finite = jnp.isfinite(records["x_m"])
    safe = {k: jnp.where(jnp.isfinite(v), v, 0.0) for k, v in records.items()}
    x_m, x_s, v_m, v_s, f_h, f_e, energy = (safe[k] for k in RECORD)
    e_pos = _nmse(x_m - x_s, x_m)
    e_force = _nmse(f_h - f_e, f_h)
    # Passivity: min over t of the channel energy (0 before the first sample).
    e_min = jnp.minimum(jnp.min(jnp.where(finite, energy, jnp.inf), -1), 0.0)
    e_max = jnp.max(jnp.where(finite, jnp.abs(energy), 0.0), -1)
    passivity_margin = e_min + c.passivity_tolerance
    # Decay once the force has stopped: the RMS over the last quarter of the quiet tail against the
    # larger of the RMS while the force acts and the RMS over the first quarter of the tail, as a
    # rate: σ = −log(rms_late / rms_reference) / t_late, t_late being the
    # time from the force stopping to the middle of that window. A stable response gives σ > 0; an
    # unstable one σ ≈ −(growth rate), so the margin is smooth across the stability boundary.
    n = x_m.shape[-1]
    dt_rec = p.dt * p.decimate
    q0 = int(round((1.0 - p.quiet_fraction) * n))
    a = n - max((n - q0) // 4, 1)
    t_late = ((a + n) / 2 - q0) * dt_rec
    rates = []
    for sig in (v_m, v_s, x_m - x_s):
        scale = jnp.maximum(jnp.max(jnp.abs(sig), -1, keepdims=True), _TINY)
        sig = sig / scale                                # peak 1: nothing overflows below
        rms = lambda x: jnp.sqrt(jnp.mean(x**2, -1) + 1e-24)   # (+ε: finite gradient at 0)
        reference = jnp.maximum(rms(sig[..., :q0]), rms(sig[..., q0:q0 + (n - a)]))
        late = rms(sig[..., a:])
        ratio = jnp.maximum(late, c.decay_floor) / jnp.maximum(reference, c.decay_floor)
        rates.append(-jnp.log(ratio) / t_late)
    rates = jnp.stack(rates)
    decay_rate = jnp.min(rates, 0)
    # The loss sees a soft minimum (temperature 0.02 1/s), so it is smooth where two signals'
    # rates cross; the reported margin uses the exact minimum.
    soft_rate = -0.02 * jax.nn.logsumexp(-rates / 0.02, axis=0)
    # A diverged rollout has no tail: use minus its growth rate before the divergence instead.
    growth = _growth_rate(jnp.abs(x_m) + jnp.abs(x_s) + jnp.abs(v_m) + jnp.abs(v_s), finite, dt_rec,
                          1e-3 * p.divergence_threshold)
    decay_rate = jnp.where(diverged, -jnp.maximum(growth, 0.0), decay_rate)
    soft_rate = jnp.where(diverged, -jnp.maximum(growth, 0.0), soft_rate)
    measured = conditions.noise_free | diverged
    decay_margin = jnp.where(measured, decay_rate - c.min_decay_rate, jnp.inf)
    soft_margin = jnp.where(measured, soft_rate - c.min_decay_rate, jnp.inf)
    return dict(diverged=diverged, status=status, position=e_pos, force=e_force, energy_min=e_min,
                energy_max=e_max, passivity_margin=passivity_margin, decay_rate=decay_rate,
                decay_margin=decay_margin, soft_decay_margin=soft_margin, growth=growth)


def loss_terms(metrics: dict, conditions: Conditions, config: DesignConfig):
    """Per-condition (G, K) transparency and penalty terms; the loss is their mean (+ impedance)."""
    o, c = config.objective, config.constraints
    contact = ((conditions.env_damping > 0) | (conditions.env_stiffness > 0))[:, None]
    healthy = ~metrics["diverged"]
    # log(1 + NMSE) ≈ NMSE for a good design and stays well scaled for a bad one. A diverged
    # rollout is scored on its finite part (its records before the divergence).
    transparency = (o.position * jnp.log1p(metrics["position"])
                    + o.force * jnp.where(contact, jnp.log1p(metrics["force"]), 0.0))
    # ... but only its growth rate (below) steers the gradient: the rest of a diverging
    # trajectory's gradient is swamped by round-off near the divergence.
    transparency = jnp.where(healthy, transparency, jax.lax.stop_gradient(transparency))
    # Exact-penalty style: linear in the violation from the boundary on. The decay shortfall of an
    # unstable response grows with its growth rate, so the penalty's gradient points to stability.
    pass_violation = jax.nn.relu(-metrics["passivity_margin"]) / (metrics["energy_max"] + c.passivity_tolerance + _TINY)
    margin = jnp.where(jnp.isfinite(metrics["soft_decay_margin"]), metrics["soft_decay_margin"], 1.0)
    # softplus with a 0.01 1/s corner instead of relu: smooth at the (buffered) boundary.
    decay_violation = 0.01 * jax.nn.softplus((c.decay_buffer - margin) / 0.01) / c.decay_scale
    penalty = c.penalty * (jnp.where(healthy, jnp.tanh(pass_violation), 0.0) + decay_violation)
    divergence = jnp.where(healthy, 0.0, c.divergence_penalty)
    return transparency, penalty + divergence


# ----------------------------------------------------------------------------- impedance (Lawrence)
def _chunk_loss(u, conditions: Conditions, base: Params, config: DesignConfig, n_conditions: int):
    """Sum over a chunk of conditions of the per-condition loss terms, / the number of all conditions."""
    params = design_params(base, u, config)
    records, status = _simulate_groups(params, conditions, sim_config(config), design_channel(config, u))
    metrics = rollout_metrics(records, status, conditions, config)
    transparency, penalty = loss_terms(metrics, conditions, config)
    total = jnp.sum(transparency + penalty) / n_conditions
    return total, dict(metrics, transparency=transparency, penalty=penalty)


def design_params(base: Params, u, config: DesignConfig) -> Params:
    """The parameters of design u; with ``design.tracking = "exact"``, C1's integral gain c1_i is
    solved (Newton, unrolled, so gradients flow) so that x_s = x_m at steady state in free space."""
    params = Space.from_config(config).apply(base, u)
    if config.tracking != "exact":
        return params
    channel = design_channel(config, u)
    law = channel.steady_law() if hasattr(channel, "steady_law") else channel.law

    def gap(c1_i):
        x = steady_state_positions(params.replace(c1_i=c1_i), law, 0.0, 0.0)
        return (x[1] - x[0]) / x[0]

    c1_i = jnp.asarray(params.c1_i, jnp.float32)
    for _ in range(8):
        value, slope = jax.value_and_grad(gap)(c1_i)
        c1_i = c1_i - value / slope
    return params.replace(c1_i=c1_i)


def steady_state_mismatch(params: Params, config: DesignConfig, u=None):
    """Per environment, |x_m − x_s| / |x_m| at steady state (`steady_state_positions`)."""
    channel = design_channel(config, u)
    law = channel.steady_law() if hasattr(channel, "steady_law") else channel.law
    values = []
    for be, ke in config.problem.environments:
        x = steady_state_positions(params, law, be, ke)
        values.append(jnp.abs(x[0] - x[1]) / (jnp.abs(x[0]) + _TINY))
    return jnp.stack(values)


def _static_terms(params: Params, config: DesignConfig, u=None):
    """The parameter-only terms: impedance objective, steady-state objective and its penalty."""
    o, c = config.objective, config.constraints
    mismatch = steady_state_mismatch(params, config, u)
    free = _free(config)
    steady = jnp.sum(jnp.where(free, jnp.log1p(mismatch**2), 0.0)) / jnp.maximum(jnp.sum(free), 1)
    objective = o.impedance * impedance_mismatch(params, config) + o.steady_state * steady
    # Exact-penalty style, from 90 % of the tolerance on (smooth there), so iterates stay feasible;
    # the constraint holds in the environments without stiffness (where a constant force has a
    # steady state to track).
    excess = 0.05 * jax.nn.softplus((mismatch / c.steady_state_tolerance - 0.9) / 0.05)
    return objective, c.penalty * jnp.sum(jnp.where(_free(config), excess, 0.0)), mismatch


def _free(config: DesignConfig):
    return jnp.asarray([ke == 0 for _, ke in config.problem.environments])


def _impedance_loss(u, base: Params, config: DesignConfig):
    params = design_params(base, u, config)
    objective, penalty, _ = _static_terms(params, config, u)
    return objective + penalty, (objective, penalty)


# Module-level jits with the (hashable, frozen) configuration static: a new DesignProblem with the
# same configuration reuses the compiled programs.
_STATIC = ("config", "n_conditions")
_chunk_value = jax.jit(_chunk_loss, static_argnames=_STATIC)
_chunk_value_and_grad = jax.jit(jax.value_and_grad(_chunk_loss, has_aux=True), static_argnames=_STATIC)
_impedance_value = jax.jit(_impedance_loss, static_argnames=("config",))
_impedance_value_and_grad = jax.jit(jax.value_and_grad(_impedance_loss, has_aux=True), static_argnames=("config",))


class DesignProblem:
    """Compiled evaluators of one design configuration.

    `value_and_grad(u)` and `value(u)` return ``(loss, summary)``: the penalised loss and a dict of
    numpy metrics (objective J, its terms, constraint margins, feasibility, rollouts used).
    """

    def __init__(self, config: DesignConfig):
        self.config = config
        self.space = Space.from_config(config)
        self.base = base_params(config)
        self.sim = sim_config(config)
        self.conditions, self.info = build_conditions(config)
        G, K = self.conditions.shape
        self.n_conditions = G * K
        chunk = config.problem.chunk or K
        self.chunks = [(i, i + chunk) for i in range(0, K, chunk)]
        # The compiled programs depend on what is scored, not on how it is optimised.
        self._key = dataclasses.replace(config, optimiser=OptimiserConfig(), baseline=BaselineConfig())

    # pure pieces -------------------------------------------------------------
    def params(self, u) -> Params:
        return design_params(self.base, jnp.asarray(u, jnp.float32), self.config)

    # evaluators --------------------------------------------------------------
    def _evaluate(self, u, with_grad: bool):
        u = jnp.asarray(u, jnp.float32)
        total, grad, parts = 0.0, jnp.zeros_like(u), []
        for start, stop in self.chunks:
            chunk = self.conditions.take(start, stop)
            if with_grad:
                (value, aux), g = _chunk_value_and_grad(u, chunk, self.base, self._key, self.n_conditions)
                grad = grad + g
            else:
                value, aux = _chunk_value(u, chunk, self.base, self._key, self.n_conditions)
            total = total + value
            parts.append(jax.device_get(aux))
        if with_grad:
            (static, (imp, steady_penalty)), g = _impedance_value_and_grad(u, self.base, self._key)
            grad = grad + g
        else:
            static, (imp, steady_penalty) = _impedance_value(u, self.base, self._key)
        loss = float(total + static)
        metrics = {k: np.concatenate([np.asarray(p_[k]) for p_ in parts], axis=1) for k in parts[0]}
        mismatch = np.asarray(steady_state_mismatch(self.params(u), self.config, jnp.asarray(u, jnp.float32)))
        summary = summarise(metrics, float(imp), loss, self.space, u, self.config, mismatch, float(steady_penalty))
        if self.config.tracking == "exact":
            summary["params"]["c1_i"] = float(self.params(u).c1_i)
        return loss, (np.asarray(grad, np.float64) if with_grad else None), summary

    def value_and_grad(self, u):
        return self._evaluate(u, True)

    def value(self, u):
        loss, _, summary = self._evaluate(u, False)
        return loss, summary

    def start(self) -> np.ndarray:
        """Unit coordinates of the preset's values (may lie outside the box)."""
        return self.space.to_unit(self.space.values_of(self.base))
