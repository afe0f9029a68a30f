"""The design problem as configuration: conditions, objective weights, constraints, bounds, optimiser.

Everything is read from one TOML file (see `configs/design-small.toml` and `docs/design.md`); any
table or key left out takes the default below. Unknown keys are errors, so a typo never silently
falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from ..registry import check_name, needs_run
from ..errors import UserError
from ..io.toml import read_toml
from ..sim import PARAM_NAMES

# The four-channel gains (with their PI parts) and the wave impedance: designed by default.
CONTROLLER_PARAMS: tuple[str, ...] = ("c1_p", "c1_i", "c2", "c3", "c4_p", "c4_i", "c5", "c6", "b")
# The local controllers: designable on request.
LOCAL_PARAMS: tuple[str, ...] = ("cm_p", "cm_i", "cs_p", "cs_i")
DESIGNABLE: tuple[str, ...] = CONTROLLER_PARAMS + LOCAL_PARAMS

# Default box for each designable parameter: (low, high, scale). Every paper value lies inside but c5.
DEFAULT_BOUNDS: dict[str, tuple[float, float, str]] = {
    "c1_p": (0.0, 5.0, "linear"),
    "c1_i": (0.0, 5.0, "linear"),
    "c2": (-2.0, 2.0, "linear"),
    "c3": (-0.05, 0.05, "linear"),
    "c4_p": (-5.0, 0.0, "linear"),
    "c4_i": (-5.0, 0.0, "linear"),
    "c5": (-2.0, 2.0, "linear"),   # the paper's −5.8165 lies outside: (1 + C5) < 0 destabilises any contact
    "c6": (-0.5, 2.0, "linear"),
    "b": (1.0, 200.0, "log"),
    "cm_p": (0.0, 5.0, "linear"),
    "cm_i": (0.0, 10.0, "linear"),
    "cs_p": (0.0, 5.0, "linear"),
    "cs_i": (0.0, 10.0, "linear"),
}

FORCE_KINDS = ("step", "sine", "spline")


@dataclasses.dataclass(frozen=True)
class Bound:
    low: float
    high: float
    scale: str = "linear"  # "linear" or "log": how the optimisers' unit coordinate maps to the value

    def __post_init__(self):
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise UserError(f"bound [{self.low}, {self.high}] must be finite with low < high")
        if self.scale not in ("linear", "log"):
            raise UserError(f"bound scale must be 'linear' or 'log', got {self.scale!r}")
        if self.scale == "log" and self.low <= 0:
            raise UserError(f"a log-scaled bound needs low > 0, got {self.low}")


TAP_BOUND = Bound(-1.0, 1.5)   # every FIR tap (the identity filter h = (1, 0, …) lies inside)


@dataclasses.dataclass(frozen=True)
class ProblemConfig:
    """The batch of conditions every design is scored on (the robust-design expectation)."""

    duration: float = 4.0                # s per rollout
    dt: float = 1e-3
    max_delay: float = 0.5               # s: delay-line length (must cover nominal delay + jitter)
    channel: str = "modified-wave"
    noise_mode: str = "in_loop"
    preset: str = "paper"                # plant and start point: a preset name or a params TOML
    environments: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.0, 1.0), (0.5, 10.0))  # (B_e, K_e)
    conditions_per_environment: int = 8
    delays: tuple[float, ...] = (0.1,)   # nominal one-way delays, s
    jitter_variances: tuple[float, ...] = (0.0, 0.001)   # s², held for jitter_sample_time
    jitter_sample_time: float = 2.0
    noise_powers: tuple[float, ...] = (0.0,)             # band-limited noise power on M1, N2
    noise_sample_time: float = 0.1
    forces: tuple[str, ...] = FORCE_KINDS
    force_amplitude: float = 1.0         # N (peak)
    quiet_fraction: float = 0.3          # the last fraction of each rollout has no operator force
    divergence_threshold: float = 1e6    # a rollout whose |state| passes this has diverged (larger: float32 gradients overflow)
    dtype: str = "float32"               # "float64" needs x64 (the CLI's --x64)
    decimate: int = 1                    # score on every r-th step (the loop still steps at dt)
    chunk: int = 0                       # conditions per environment per gradient chunk (0: all at once)
    block: int = 0                       # SimConfig.block: steps per block of the simulator (0: one at a time)
    seed: int = 0

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def n_conditions(self) -> int:
        return len(self.environments) * self.conditions_per_environment


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """Weights of the transparency terms (all terms are dimensionless)."""

    position: float = 1.0       # normalised mean-square x_m − x_s
    force: float = 1.0          # normalised mean-square F_h − F_e (contact conditions only)
    impedance: float = 0.5      # Lawrence: relative |Z_t − Z_e|² over a frequency grid, nominal delays
    steady_state: float = 1.0   # log(1 + (x_m − x_s)² / x_m²) at steady state under a constant force, mean over environments without stiffness
    frequency_min: float = 0.05 # Hz
    frequency_max: float = 5.0
    n_frequencies: int = 16


@dataclasses.dataclass(frozen=True)
class ConstraintConfig:
    passivity_tolerance: float = 1e-6    # J: min_t E(t) >= -tolerance on every rollout
    min_decay_rate: float = 0.1          # 1/s: velocities and x_m − x_s decay at least this fast once the force stops
    decay_floor: float = 1e-3            # a signal below this fraction of its peak counts as decayed
    decay_buffer: float = 0.02           # 1/s: the penalty starts this far inside the boundary (keeps iterates feasible)
    decay_scale: float = 0.2             # 1/s: a decay-rate shortfall of this size costs one penalty
    penalty: float = 10.0                # per rollout: penalty·(tanh(passivity violation) + decay shortfall / decay_scale)
    divergence_penalty: float = 5.0      # per diverged rollout
    steady_state_tolerance: float = 0.01 # |x_m − x_s| / |x_m| at steady state under a constant force, environments without stiffness


@dataclasses.dataclass(frozen=True)
class OptimiserConfig:
    method: str = "normalized-gd"        # or "adam"
    iterations: int = 40
    learning_rate: float = 0.05          # in unit coordinates (each parameter's box is [0, 1])
    max_step_scale: float = 8.0          # an accepted step grows the next ×1.5, up to this multiple of learning_rate
    checkpoint_every: int = 5


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    sampler: str = "cmaes"               # "cmaes" or "tpe"
    trials: int = 0                      # 0: as much evaluation time as the gradient design used
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class DesignConfig:
    problem: ProblemConfig = ProblemConfig()
    objective: ObjectiveConfig = ObjectiveConfig()
    constraints: ConstraintConfig = ConstraintConfig()
    optimiser: OptimiserConfig = OptimiserConfig()
    baseline: BaselineConfig = BaselineConfig()
    params: tuple[str, ...] = CONTROLLER_PARAMS
    bounds: tuple[tuple[str, Bound], ...] = ()
    fir_taps: int = 0          # > 0: also design a K-tap FIR filter on the slave's received wave (sim.fir)
    tracking: str = "penalty"  # "exact": C1's integral gain solved so that x_s = x_m at steady state in free space

    @property
    def tap_names(self) -> tuple[str, ...]:
        return tuple(f"fir_{k}" for k in range(self.fir_taps))

    def bound(self, name: str) -> Bound:
        if name.startswith("fir_"):
            return TAP_BOUND
        return dict(self.bounds)[name]

    def validate(self) -> "DesignConfig":
        p = self.problem

        check_name(p.channel)
        if needs_run(p.channel):
            raise UserError("problem.channel: a design needs an analytic channel, not a trained one")
        if p.dt <= 0 or p.duration <= 0 or p.n_steps < 10:
            raise UserError(f"problem: need dt > 0 and duration >= 10·dt, got dt={p.dt}, duration={p.duration}")
        if not p.environments:
            raise UserError("problem.environments must list at least one [B_e, K_e] pair")
        for env in p.environments:
            if len(env) != 2 or min(env) < 0:
                raise UserError(f"problem.environments: each entry is [B_e >= 0, K_e >= 0], got {list(env)}")
        if p.conditions_per_environment < 1:
            raise UserError("problem.conditions_per_environment must be >= 1")
        if p.chunk and p.conditions_per_environment % p.chunk:
            raise UserError(f"problem.chunk={p.chunk} must divide conditions_per_environment={p.conditions_per_environment}")
        if p.block < 0 or (p.block and p.block % p.decimate):
            raise UserError(f"problem.block={p.block} must be 0 or a multiple of decimate={p.decimate}")
        if p.decimate < 1 or p.n_steps % p.decimate:
            raise UserError(f"problem.decimate={p.decimate} must be >= 1 and divide n_steps={p.n_steps}")
        if not p.delays or min(p.delays) < 0:
            raise UserError("problem.delays must be a non-empty list of delays >= 0 s")
        worst = max(p.delays) + 4.0 * math.sqrt(max(p.jitter_variances or (0.0,)))
        if worst > p.max_delay:
            raise UserError(f"problem.max_delay={p.max_delay} s is shorter than the largest delay plus 4σ jitter ({worst:.3f} s)")
        if any(v < 0 for v in p.jitter_variances) or any(v < 0 for v in p.noise_powers):
            raise UserError("problem: jitter variances and noise powers must be >= 0")
        unknown = sorted(set(p.forces) - set(FORCE_KINDS))
        if unknown or not p.forces:
            raise UserError(f"problem.forces: unknown kind(s) {unknown}; choose from {', '.join(FORCE_KINDS)}")
        if not 0.05 <= p.quiet_fraction <= 0.8:
            raise UserError(f"problem.quiet_fraction must be in [0.05, 0.8], got {p.quiet_fraction}")
        if int(p.quiet_fraction * p.n_steps) // p.decimate < 40:
            raise UserError("problem: the quiet tail must be at least 40 steps to measure the decay")
        o = self.objective
        if min(o.position, o.force, o.impedance, o.steady_state) < 0 or o.position + o.force + o.impedance <= 0:
            raise UserError("objective weights must be >= 0 and not all zero")
        if not 0 < o.frequency_min < o.frequency_max or o.n_frequencies < 1:
            raise UserError("objective: need 0 < frequency_min < frequency_max and n_frequencies >= 1")
        c = self.constraints
        if (c.passivity_tolerance < 0 or c.min_decay_rate < 0 or c.penalty < 0 or c.divergence_penalty < 0
                or c.decay_scale <= 0 or c.steady_state_tolerance <= 0):
            raise UserError("constraints: tolerances, rates and penalties must be >= 0")
        opt = self.optimiser
        if opt.method not in ("adam", "normalized-gd"):
            raise UserError(f"optimiser.method must be 'adam' or 'normalized-gd', got {opt.method!r}")
        if opt.iterations < 0 or opt.learning_rate <= 0 or opt.checkpoint_every < 1 or opt.max_step_scale < 1:
            raise UserError("optimiser: need iterations >= 0, learning_rate > 0, checkpoint_every >= 1, "
                            "max_step_scale >= 1")
        if self.baseline.sampler not in ("cmaes", "tpe"):
            raise UserError(f"baseline.sampler must be 'cmaes' or 'tpe', got {self.baseline.sampler!r}")
        if self.fir_taps < 0 or (self.fir_taps and p.channel != "modified-wave"):
            raise UserError("design.fir_taps must be >= 0, and the FIR filter shapes the modified-wave channel "
                            f"(problem.channel = 'modified-wave', got {p.channel!r})")
        bad = sorted(set(self.params) - set(DESIGNABLE))
        if bad or not self.params or len(set(self.params)) != len(self.params):
            raise UserError(f"design params: unknown or repeated {bad or list(self.params)}; designable: {', '.join(DESIGNABLE)}")
        return self


_SECTIONS = {"problem": ProblemConfig, "objective": ObjectiveConfig, "constraints": ConstraintConfig,
             "optimiser": OptimiserConfig, "baseline": BaselineConfig}


def _section(cls, table: dict, where: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise UserError(f"[{where}]: unknown key(s) {unknown}; known: {', '.join(fields)}")
    values = {}
    for name, value in table.items():
        default = fields[name].default
        try:
            if name == "environments":
                value = tuple((float(e[0]), float(e[1])) if len(e) == 2 else tuple(e) for e in value)
            elif isinstance(default, tuple):
                value = tuple(type(default[0])(v) if default else v for v in value)
            elif isinstance(default, bool):
                value = bool(value)
            elif isinstance(default, (int, float)) and not isinstance(default, bool):
                if isinstance(default, int) and float(value) != int(value):
                    raise ValueError
                value = type(default)(value)
            elif isinstance(default, str):
                value = str(value)
        except (TypeError, ValueError):
            raise UserError(f"[{where}] {name}: bad value {value!r}") from None
        values[name] = value
    return cls(**values)


def config_from_dict(table: dict) -> DesignConfig:
    unknown = sorted(set(table) - set(_SECTIONS) - {"design", "bounds"})
    if unknown:
        raise UserError(f"design config: unknown table(s) {unknown}; known: {', '.join([*_SECTIONS, 'design', 'bounds'])}")
    sections = {name: _section(cls, table.get(name, {}), name) for name, cls in _SECTIONS.items()}
    design = dict(table.get("design", {}))
    bad = sorted(set(design) - {"params", "local_controllers", "fir_taps", "tracking"})
    if bad:
        raise UserError(f"[design]: unknown key(s) {bad}; known: params, local_controllers, fir_taps, tracking")
    tracking = str(design.get("tracking", "penalty"))
    if tracking not in ("penalty", "exact"):
        raise UserError(f"[design] tracking must be 'penalty' or 'exact', got {tracking!r}")
    params = tuple(design.get("params", CONTROLLER_PARAMS))
    if design.get("local_controllers", False):
        params = params + tuple(n for n in LOCAL_PARAMS if n not in params)
    if tracking == "exact":    # c1_i follows from the others
        params = tuple(n for n in params if n != "c1_i")
    bounds = {name: Bound(*DEFAULT_BOUNDS[name]) for name in DESIGNABLE}
    for name, value in table.get("bounds", {}).items():
        if name not in DESIGNABLE:
            raise UserError(f"[bounds]: {name!r} is not designable; designable: {', '.join(DESIGNABLE)}")
        try:
            if isinstance(value, dict):
                bounds[name] = Bound(float(value["low"]), float(value["high"]), str(value.get("scale", "linear")))
            else:
                bounds[name] = Bound(float(value[0]), float(value[1]), str(value[2]) if len(value) > 2 else "linear")
        except (KeyError, IndexError, TypeError, ValueError) as err:
            raise UserError(f"[bounds] {name}: expected [low, high] or [low, high, 'log'], got {value!r} ({err})") from None
    return DesignConfig(**sections, params=params, bounds=tuple(bounds.items()),
                        fir_taps=int(design.get("fir_taps", 0)), tracking=tracking).validate()


def load_config(path: str | Path | None) -> DesignConfig:
    if path is None:
        return config_from_dict({})
    return config_from_dict(read_toml(path, "design config"))


def config_to_dict(config: DesignConfig) -> dict:
    """A plain dict (JSON-able) of the whole configuration, for reports and checkpoints."""
    out = {name: dataclasses.asdict(getattr(config, name)) for name in _SECTIONS}
    out["design"] = {"params": list(config.params), "fir_taps": config.fir_taps, "tracking": config.tracking}
    out["bounds"] = {name: [b.low, b.high, b.scale] for name, b in config.bounds}
    return out


assert set(DESIGNABLE) <= set(PARAM_NAMES)
