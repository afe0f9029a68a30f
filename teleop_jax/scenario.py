"""One rollout from user-level settings: the library behind `teleop-jax simulate` and the demo's
responses.

`build_scenario` turns typed settings (a force spec or array, a delay value or per-step profile,
optional held jitter and band-limited noise, parameters) into a `Scenario`, checking everything
before anything is compiled; `run_scenario` simulates it and returns numpy records.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from . import evaluate
from .errors import UserError
from .evaluate import Condition, Setup

MAX_DT = 0.1        # s: a larger step cannot represent the loop at all (error)
WARN_DT = 0.01      # s: the channel's feedback pole is a few ms; a larger step is inaccurate (warning)


@dataclasses.dataclass
class Scenario:
    """Checked simulation settings, before anything is compiled."""

    params: object
    config: object              # SimConfig
    channel: object             # the channel value (`teleop_jax.registry.make`)
    force: np.ndarray           # (B, N)
    delay: np.ndarray | None    # (B, N) per-step delay profile, or None for a constant
    delay_value: float
    jitter: tuple[float, float] | None    # (variance s², sample time s)
    noise: tuple[float, float] | None     # (power, sample time s)
    warnings: tuple[str, ...] = ()        # what is allowed but doubtful (a coarse dt)
    network: object = None                # None: interpolated lines; else a packet network (`sim.packets`)


def check_dt(dt: float, name: str = "dt") -> str | None:
    """A step the loop can be simulated with: above MAX_DT an error; above WARN_DT the warning to
    show (returned); else None."""
    if not (math.isfinite(dt) and dt > 0):
        raise UserError(f"{name} must be > 0, got {dt}")
    if dt > MAX_DT:
        raise UserError(f"{name} {dt:g} s is far too coarse for this loop (its fastest pole is a few ms): "
                        f"use at most {MAX_DT:g} s; 1e-3 s is the paper's")
    if dt > WARN_DT:
        return (f"{name} {dt:g} s is coarse for this loop (its fastest pole is a few ms): expect inaccurate "
                "responses; 1e-3 s is the paper's")
    return None


def params_of(preset: str = "paper", overrides: dict | None = None):
    """The paper preset (or a params.toml) with `overrides` (name → value) applied."""
    from .sim import load_preset, params_from_dict

    return params_from_dict(dict(overrides or {}), base=load_preset(preset))


def force_array(force, *, dt: float, duration: float | None, batch: int | None, seed: int,
                what: str = "force") -> np.ndarray:
    """(B, N) float64 operator forces: a generator spec drawn `batch` times (default 1) over `duration`
    (default 20 s), or a given (N,) / (B, N) array (its length fixes the duration)."""
    import jax

    from .signals import parse_force_spec
    from .signals.forces import draw

    if not isinstance(force, str):
        values = np.asarray(force, np.float64)
        values = values[None] if values.ndim == 1 else values
        if duration is not None and abs(values.shape[1] * dt - duration) > 0.5 * dt:
            raise UserError(f"{what} has {values.shape[1]} samples = {values.shape[1] * dt:g} s at dt={dt:g}, "
                            f"but the duration is {duration:g} s")
        if batch is not None and batch != values.shape[0]:
            if values.shape[0] != 1:
                raise UserError(f"{what} has batch {values.shape[0]}, but the batch is {batch}")
            values = np.repeat(values, batch, axis=0)
        return values
    duration = 20.0 if duration is None else duration
    if not (duration > 0 and math.isfinite(duration)):
        raise UserError(f"duration must be > 0, got {duration}")
    batch = 1 if batch is None else batch
    if batch < 1:
        raise UserError(f"batch must be >= 1, got {batch}")
    n_steps = int(round(duration / dt))
    if n_steps < 1:
        raise UserError(f"duration {duration} s is shorter than one step of {dt} s")
    generator = parse_force_spec(force)
    t = jax.numpy.asarray(np.arange(n_steps) * dt)
    values = np.asarray(draw(generator, jax.random.PRNGKey(seed), batch, t), dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise UserError(f"force spec {force!r} produced NaN or inf")
    return values


def delay_profile(delay, batch: int, n_steps: int, what: str = "delay"):
    """(profile (B, N) or None, constant value or nan) of a delay: a constant (s) or an (N,) / (B, N) array."""
    if np.ndim(delay) == 0:
        value = float(delay)
        if not (math.isfinite(value) and value >= 0):
            raise UserError(f"{what} must be a finite delay >= 0 s, got {delay}")
        return None, value
    profile = np.asarray(delay, np.float64)
    if profile.shape[-1] != n_steps:
        raise UserError(f"{what} has {profile.shape[-1]} steps, the force has {n_steps}")
    if profile.ndim == 2 and profile.shape[0] not in (1, batch):
        raise UserError(f"{what} has batch {profile.shape[0]}, the force has {batch}")
    if np.any(profile < 0):
        raise UserError(f"{what} contains negative delays")
    return np.broadcast_to(profile.reshape(-1, n_steps), (batch, n_steps)), float("nan")


def build_scenario(*, force, dt: float = 1e-3, duration: float | None = None, batch: int | None = None,
                   delay=0.1, max_delay: float | None = None, jitter: tuple[float, float] | None = None,
                   noise: tuple[float, float] | None = None, noise_mode: str = "in_loop",
                   channel: str = "modified-wave", run: str | None = None, preset: str = "paper",
                   overrides: dict | None = None,
                   record: tuple[str, ...] | None = None, decimate: int = 1, x64: bool = False,
                   passivity_control: bool = False, seed: int = 0, force_name: str = "force",
                   delay_name: str = "delay", network=None) -> Scenario:
    """Every setting checked (a `UserError` names the first bad one) and the forces drawn.

    `force`: a generator spec (``step:amplitude=1,t0=1``) or an (N,) / (B, N) array at `dt`;
    `delay`: a one-way delay in s (both directions) or an (N,) / (B, N) per-step profile;
    `jitter`: (variance s², sample time s) of held Gaussian delay jitter; `noise`: (power, sample
    time s) of band-limited white noise on M1 and N2; `channel`: a registered channel name
    (`teleop_jax.registry`; `learned` needs `run`, a training run folder), inside the passivity
    controller with `passivity_control`; `network`: a packet network (`sim.packets.PacketNetwork`
    or `Trace`; None, the interpolated lines), whose ages are recorded too (`age_f`, `age_b`) when
    `record` is not given; `max_delay`: the delay-line capacity (default 2 s or the largest delay
    given, jitter included, or the oldest sample a trace leaves a side holding). `force_name` /
    `delay_name` name a given array in messages (e.g. the file it came from)."""
    from . import registry
    from .sim import SimConfig
    from .sim.loop import AGE_SIGNALS, SIGNALS
    from .sim.packets import Trace

    notes = tuple(w for w in (check_dt(dt),) if w)
    spec = registry.check_name(channel + (registry.PC_SUFFIX if passivity_control else ""))
    if max_delay is not None and not (math.isfinite(max_delay) and max_delay > 0):
        raise UserError(f"max_delay must be a delay-line capacity > 0 s, got {max_delay}")
    for name, pair in (("jitter", jitter), ("noise", noise)):
        if pair is not None and not (all(math.isfinite(v) for v in pair) and pair[0] >= 0 and pair[1] > 0):
            raise UserError(f"{name}: need a value >= 0 and a sample time > 0, got {pair}")
    if not (isinstance(decimate, int) and decimate >= 1):
        raise UserError(f"decimate must be an integer >= 1, got {decimate}")
    params = params_of(preset, overrides)
    if isinstance(force, str):                  # before the forces are drawn: they alone can fill the memory
        n_signals = len(record) if record else 14
        check_memory(batch or 1, int(round((20.0 if duration is None else duration) / dt)), n_signals, decimate,
                     8 if x64 else 4)
    values = force_array(force, dt=dt, duration=duration, batch=batch, seed=seed, what=force_name)
    check_force_range(values, x64, force if isinstance(force, str) else force_name)
    n_batch, n_steps = values.shape
    if n_steps % decimate:
        raise UserError(f"decimate {decimate} must divide the number of steps {n_steps} "
                        f"(duration / dt); e.g. {_divisor_near(n_steps, decimate)}")
    profile, value = delay_profile(delay, n_batch, n_steps, what=delay_name if np.ndim(delay) else "delay")
    applied = largest = float(np.max(profile)) if profile is not None else value
    if jitter is not None:
        largest += 5 * math.sqrt(jitter[0])
    if isinstance(network, Trace):          # the trace's delays replace `delay` (`Trace.apply`)
        applied = largest = max(float(network.delay.max()), network.max_age(n_steps, dt))
        profile, value = None, 0.0
    capacity = max_delay if max_delay is not None else max(2.0, largest)
    if network is not None and not record:
        record = SIGNALS + AGE_SIGNALS
    if applied > capacity:
        raise UserError(f"delay {largest:.6g} s is beyond the delay buffer of {capacity:.6g} s (max_delay)")
    try:
        config = SimConfig(n_steps=n_steps, dt=dt, max_delay=capacity, noise_mode=noise_mode, decimate=decimate,
                           dtype="float64" if x64 else "float32", **({"record": tuple(record)} if record else {}))
    except ValueError as err:               # SimConfig's own checks (record names, noise mode)
        raise UserError(str(err)) from None
    value_of_channel = registry.make(spec, run=run, dt=dt, **({"noise_sample_time": noise[1]} if noise else {}))
    return Scenario(params, config, value_of_channel, values, profile, value, jitter, noise, notes, network)


def check_force_range(values: np.ndarray, x64: bool, what: str) -> None:
    """Refuses a force whose square (the scale of the loop's energy) would overflow the float type:
    such a rollout ends in inf, which would otherwise read as an unstable loop."""
    dtype = np.float64 if x64 else np.float32
    limit = math.sqrt(float(np.finfo(dtype).max)) / 100
    peak = float(np.max(np.abs(values))) if values.size else 0.0
    if peak > limit:
        raise UserError(f"{what}: the force reaches {peak:.3g} N, too large for {np.dtype(dtype).name} (the loop's "
                        f"energy, about force², would overflow; at most {limit:.2g} N): use a smaller amplitude"
                        + ("" if x64 else " or --x64"))


def available_memory() -> int:
    """Bytes a rollout may use: the accelerator's memory, else the host's available memory."""
    import jax

    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if stats.get("bytes_limit"):
            return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as fh:
            info = dict(line.split(":", 1) for line in fh)
        return int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_memory(batch: int, n_steps: int, n_signals: int, decimate: int, itemsize: int) -> None:
    """Refuses a rollout whose arrays would not fit: the forces (float64 on the host and a copy on
    the device), about four drive signals per step (delays, noise), the recorded signals (on the
    device and their host copy). A rough lower bound: a refused run would fail for sure."""
    if batch < 1 or n_steps < 1:
        return                                  # force_array names the bad value
    per_step = 8 + itemsize * (1 + 4) + 2 * itemsize * n_signals / decimate
    need = batch * n_steps * per_step
    have = available_memory()
    if need > have:
        raise UserError(f"{batch} trajector{'y' if batch == 1 else 'ies'} of {n_steps} steps need about "
                        f"{need / 2**30:.1f} GiB of memory, {have / 2**30:.1f} GiB is available: use a smaller "
                        "batch or duration, record fewer signals or decimate")


def _divisor_near(n: int, k: int) -> int:
    divisors = [d for d in range(1, n + 1) if n % d == 0]
    return min(divisors, key=lambda d: (abs(d - k), d))


def build_drive(scenario: Scenario, seed: int):
    """The Drive of a scenario (`evaluate.build_drive`, draws from ``seed + 1``): its constant or
    per-step delay with the jitter held on top, its noise, on its packet network if it has one."""
    jitter_variance, jitter_time = scenario.jitter or (0.0, 2.0)
    noise_power, noise_time = scenario.noise or (0.0, 0.1)
    config = scenario.config
    setup = Setup(duration=config.n_steps * config.dt, dt=config.dt, jitter_sample_time=jitter_time,
                  noise_sample_time=noise_time, noise_mode=config.noise_mode, seed=seed + 1, dtype=config.dtype)
    condition = Condition(delay=0.0 if scenario.delay is not None else scenario.delay_value,
                          jitter_variance=jitter_variance, noise_power=noise_power, network=scenario.network)
    return evaluate.build_drive(scenario.force, [condition], setup, delay_profile=scenario.delay)


def run_scenario(scenario: Scenario, seed: int):
    """Simulate; returns numpy records and the status array (−1 healthy, else the first diverged step)."""
    import jax

    from .sim import simulate

    records, status = simulate(scenario.params, build_drive(scenario, seed), scenario.config, scenario.channel)
    return jax.tree.map(np.asarray, records), np.asarray(status)


def divergence_message(status: np.ndarray, dt: float) -> str | None:
    bad = np.flatnonzero(status >= 0)
    if bad.size == 0:
        return None
    first = int(bad[0])
    step = int(status[first])
    return (f"{bad.size} of {status.size} trajectories diverged (trajectory {first} at step {step}, "
            f"t = {step * dt:.4g} s): the loop is unstable with these parameters")
