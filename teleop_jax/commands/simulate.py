"""`teleop-jax simulate`: one batched rollout of the four-channel loop from the command line."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserError

SIGNAL_HELP = "t,x_m,v_m,x_s,v_s,F_h,F_e,M1,M2,N1,N2,T_f,T_b,E"


def add_common_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper", help="parameter preset: 'paper' or a params.toml file")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override one parameter, e.g. --set env_stiffness=0.1 (repeatable)")
    p.add_argument("--channel", default="modified-wave", help="modified-wave (default), wave or pure-delay")
    p.add_argument("--dt", type=float, default=1e-3, help="time step [s] (default 1e-3)")
    p.add_argument("--delay", default="0.1",
                   help="one-way delay [s] in both directions, or a .npy of shape (N,) or (B, N)")
    p.add_argument("--max-delay", type=float, default=None,
                   help="delay-line capacity [s] (default: 2 s, or the largest delay given)")
    p.add_argument("--delay-jitter", default=None, metavar="VARIANCE[,SAMPLE_TIME]",
                   help="Gaussian delay jitter: variance [s^2] drawn every SAMPLE_TIME s (default 2), e.g. 0.001,2")
    p.add_argument("--noise", default=None, metavar="POWER[,SAMPLE_TIME[,MODE]]",
                   help="band-limited white noise on M1 and N2, e.g. 1,0.1,in_loop (mode in_loop or measurement)")
    p.add_argument("--passivity-control", action="store_true",
                   help="wrap the channel in a time-domain passivity observer / controller (Hannaford & Ryu)")
    p.add_argument("--seed", type=int, default=0, help="random seed for forces, jitter and noise")
    p.add_argument("--x64", action="store_true", help="simulate in float64")


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="roll out the four-channel loop (batched) and save / plot it",
                       description="Roll out the delayed four-channel loop for a batch of operator forces.")
    add_common_flags(p)
    p.add_argument("--duration", type=float, default=None, help="simulated time [s] (default 20, or the force file's)")
    p.add_argument("--force", default="step:amplitude=1,t0=1",
                   help="generator spec (step:amplitude=1,t0=1; sine:amplitude=1,frequency=0.2; chirp:...; "
                        "random-spline:amplitude=100; random-mixture:...) or a .npy/.csv of shape (N,) or (B, N)")
    p.add_argument("--batch", type=int, default=None, help="number of trajectories (default 1, or the file's B)")
    p.add_argument("--record", default=None, metavar="SIGNALS", help=f"comma-separated subset of {SIGNAL_HELP}")
    p.add_argument("--decimate", type=int, default=1, help="record every k-th step")
    p.add_argument("--out", default=None, metavar="FILE.npz", help="save the recorded signals and status")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="plot trajectory 0")
    p.set_defaults(func=run)


@dataclass
class Scenario:
    """Parsed simulation settings, before anything is compiled."""

    params: object
    config: object
    force: np.ndarray          # (B, N)
    delay: np.ndarray | None   # (B, N) per-step delay profile, or None for a constant
    delay_value: float
    jitter: tuple[float, float] | None
    noise: tuple[float, float] | None


def parse_pair(text: str | None, what: str, default_second: float, allow_mode: bool = False):
    if text is None:
        return None, None
    parts = [s.strip() for s in text.split(",")]
    mode = None
    if allow_mode and len(parts) == 3:
        mode = parts.pop()
    if len(parts) not in (1, 2):
        raise UserError(f"--{what}: expected VALUE[,SAMPLE_TIME{',MODE' if allow_mode else ''}], got {text!r}")
    try:
        values = [float(v) for v in parts] + ([default_second] if len(parts) == 1 else [])
    except ValueError:
        raise UserError(f"--{what}: not a number in {text!r}") from None
    if not all(math.isfinite(v) for v in values) or values[0] < 0 or values[1] <= 0:
        raise UserError(f"--{what}: need a value >= 0 and a sample time > 0, got {text!r}")
    return (values[0], values[1]), mode


def parse_overrides(items: list[str]) -> dict[str, str]:
    overrides = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq:
            raise UserError(f"--set expects NAME=VALUE, got {item!r}")
        overrides[name.strip()] = value.strip()
    return overrides


def load_params(preset: str, overrides: list[str]):
    from ..sim import load_preset, params_from_dict

    return params_from_dict(parse_overrides(overrides), base=load_preset(preset))


def build_scenario(args) -> Scenario:
    from ..sim import CHANNEL_NAMES, SimConfig

    if not (args.dt > 0 and math.isfinite(args.dt)):
        raise UserError(f"--dt must be > 0, got {args.dt}")
    if args.channel not in CHANNEL_NAMES or args.channel == "learned":
        raise UserError(f"unknown channel {args.channel!r}; choose from modified-wave, wave, pure-delay")
    params = load_params(args.preset, args.set)
    jitter, _ = parse_pair(args.delay_jitter, "delay-jitter", 2.0)
    noise, mode = parse_pair(args.noise, "noise", 0.1, allow_mode=True)
    mode = mode or "in_loop"

    force = _force_array(args)
    batch, n_steps = force.shape
    delay, delay_value = _delay_profile(args.delay, batch, n_steps)
    largest = float(np.max(delay)) if delay is not None else delay_value
    if jitter is not None:
        largest += 5 * math.sqrt(jitter[0])
    max_delay = args.max_delay if args.max_delay is not None else max(2.0, largest)
    if delay is not None and float(np.max(delay)) > max_delay or delay is None and delay_value > max_delay:
        raise UserError(f"delay {largest:.6g} s is beyond the delay buffer of {max_delay:.6g} s (--max-delay)")
    record = tuple(s.strip() for s in args.record.split(",")) if args.record else None
    try:
        config = SimConfig(n_steps=n_steps, dt=args.dt, max_delay=max_delay, channel=args.channel,
                           noise_mode=mode, decimate=args.decimate, dtype="float64" if args.x64 else "float32",
                           passivity_control=args.passivity_control,
                           **({"record": record} if record else {}))
    except ValueError as err:
        raise UserError(str(err)) from None
    return Scenario(params, config, force, delay, delay_value, jitter, noise)


def _force_array(args) -> np.ndarray:
    import jax

    from ..signals import parse_force_spec
    from ..signals.forces import draw

    path = Path(args.force)
    if path.suffix in (".npy", ".csv", ".txt"):
        from ..io.inputs import load_array

        force = load_array(path, "force")
        force = force[None] if force.ndim == 1 else force
        if args.duration is not None and abs(force.shape[1] * args.dt - args.duration) > 0.5 * args.dt:
            raise UserError(f"force file {path} has {force.shape[1]} samples = {force.shape[1] * args.dt:g} s "
                            f"at dt={args.dt:g}, but --duration is {args.duration:g} s")
        if args.batch is not None and args.batch != force.shape[0]:
            if force.shape[0] != 1:
                raise UserError(f"force file {path} has batch {force.shape[0]}, but --batch is {args.batch}")
            force = np.repeat(force, args.batch, axis=0)
        return force
    duration = 20.0 if args.duration is None else args.duration
    if not (duration > 0 and math.isfinite(duration)):
        raise UserError(f"--duration must be > 0, got {duration}")
    batch = 1 if args.batch is None else args.batch
    if batch < 1:
        raise UserError(f"--batch must be >= 1, got {batch}")
    n_steps = int(round(duration / args.dt))
    if n_steps < 1:
        raise UserError(f"--duration {duration} s is shorter than one step of {args.dt} s")
    try:
        generator = parse_force_spec(args.force)
    except ValueError as err:
        raise UserError(str(err)) from None
    t = jax.numpy.asarray(np.arange(n_steps) * args.dt)
    force = np.asarray(draw(generator, jax.random.PRNGKey(args.seed), batch, t), dtype=np.float64)
    if not np.all(np.isfinite(force)):
        raise UserError(f"force spec {args.force!r} produced NaN or inf")
    return force


def _delay_profile(text: str, batch: int, n_steps: int):
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is not None:
        if not (math.isfinite(value) and value >= 0):
            raise UserError(f"--delay must be a finite delay >= 0 s, got {text}")
        return None, value
    from ..io.inputs import load_array

    delay = load_array(text, "delay")
    if delay.shape[-1] != n_steps:
        raise UserError(f"delay file {text} has {delay.shape[-1]} steps, the force has {n_steps}")
    if delay.ndim == 2 and delay.shape[0] not in (1, batch):
        raise UserError(f"delay file {text} has batch {delay.shape[0]}, the force has {batch}")
    if np.any(delay < 0):
        raise UserError(f"delay file {text} contains negative delays")
    return np.broadcast_to(delay.reshape(-1, n_steps), (batch, n_steps)), float("nan")


def build_drive(scenario: Scenario, seed: int):
    """The Drive of a scenario: constant or file delay, plus optional jitter and noise draws."""
    import jax
    import jax.numpy as jnp

    from ..signals import make_drive
    from ..sim import Held

    key = jax.random.PRNGKey(seed + 1)
    jitter_variance, jitter_time = scenario.jitter or (0.0, 2.0)
    noise_power, noise_time = scenario.noise or (0.0, 0.1)
    if scenario.delay is None:
        return make_drive(key, scenario.force, scenario.config.dt, delay=scenario.delay_value,
                          jitter_variance=jitter_variance, jitter_sample_time=jitter_time,
                          noise_power=noise_power, noise_sample_time=noise_time)
    drive = make_drive(key, scenario.force, scenario.config.dt, delay=0.0, noise_power=noise_power,
                       noise_sample_time=noise_time)
    delay = jnp.asarray(scenario.delay)
    if jitter_variance > 0:  # jitter on top of the user's profile, held like the paper's
        hold = max(1, int(round(jitter_time / scenario.config.dt)))
        draws = jax.random.normal(jax.random.fold_in(key, 7), (delay.shape[0], math.ceil(delay.shape[1] / hold)))
        steps = jnp.arange(delay.shape[1]) // hold
        delay = jnp.maximum(delay + math.sqrt(jitter_variance) * draws[:, steps], scenario.config.dt)
    line = Held(delay, hold_steps=1)
    return drive.replace(delay_forward=line, delay_backward=line)


def run_scenario(scenario: Scenario, seed: int):
    """Simulate; returns numpy records and the status array."""
    import jax

    from ..sim import simulate

    drive = build_drive(scenario, seed)
    records, status = simulate(scenario.params, drive, scenario.config)
    records = jax.tree.map(np.asarray, records)
    return records, np.asarray(status)


def divergence_message(status: np.ndarray, dt: float) -> str | None:
    bad = np.flatnonzero(status >= 0)
    if bad.size == 0:
        return None
    first = int(bad[0])
    step = int(status[first])
    return (f"{bad.size} of {status.size} trajectories diverged (trajectory {first} at step {step}, "
            f"t = {step * dt:.4g} s): the loop is unstable with these parameters")


def run(args) -> int:
    from ..io.atomic import save_npz

    scenario = build_scenario(args)
    records, status = run_scenario(scenario, args.seed)
    n_traj = status.size
    if args.out:
        arrays = {name: (value[0] if n_traj == 1 and value.ndim > 1 else value) for name, value in records.items()}
        arrays["status"] = status[0] if n_traj == 1 else status
        save_npz(args.out, arrays)
        print(f"wrote {args.out} ({n_traj} trajector{'y' if n_traj == 1 else 'ies'}, {scenario.config.n_records} samples)")
    if args.plot:
        from ..plotting.rollout import plot_rollout

        if "t" not in records:
            raise UserError("--plot needs 't' among the recorded signals")
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_rollout(records, 0, title=f"{args.channel}, delay {args.delay} s", path=args.plot)
        print(f"wrote {args.plot}")
    message = divergence_message(status, scenario.config.dt)
    if message:
        raise UserError(message)
    summary = {name: float(np.asarray(records[name])[..., -1].mean()) for name in ("x_m", "x_s", "E") if name in records}
    print("ok: " + ", ".join(f"final mean {k} = {v:.6g}" for k, v in summary.items()))
    return 0
