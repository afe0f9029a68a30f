"""`teleop-jax simulate`: one batched rollout of the four-channel loop from the command line."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..io.atomic import FIGURE_SUFFIXES, check_distinct, check_output, save_npz
from ..io.inputs import load_array

SIGNAL_HELP = "t,x_m,v_m,x_s,v_s,F_h,F_e,M1,M2,N1,N2,T_f,T_b,E (and age_f,age_b: the age of what each side holds)"
UNITS = {"x_m": "m", "x_s": "m", "v_m": "m/s", "v_s": "m/s", "E": "J", "F_h": "N", "F_e": "N", "T_f": "s",
         "T_b": "s", "M1": "N", "M2": "N", "N1": "N", "N2": "N", "t": "s", "age_f": "s", "age_b": "s"}
DEFAULT_DELAY = "0.1"


# the command's line in `teleop-jax --help`
HELP = "roll out the four-channel loop (batched) and save / plot it"


def param_names_help() -> str:
    from ..sim.params import PARAM_NAMES

    return ", ".join(PARAM_NAMES)


def add_network_flags(p: argparse.ArgumentParser, what: str = "") -> None:
    """--packet-period K and --loss P[,BURST]: the packet network's flags, one spelling for every
    command that takes them (`network_settings` reads them)."""
    p.add_argument("--packet-period", type=int, default=None, metavar="K",
                   help=f"send a packet every K steps in each direction{what} (a packet network: each side holds the "
                        "newest packet that has arrived; records age_f, age_b)")
    p.add_argument("--loss", default=None, metavar="P[,BURST]",
                   help="packet loss rate P in [0, 1) per direction (Bernoulli), or with BURST, Gilbert-Elliott losses "
                        "in bursts of BURST packets on average (implies --packet-period 1 unless given)")


def network_settings(args) -> dict:
    """The flags of `add_network_flags` as the settings ``packet_period``, ``loss``, ``burst`` of a
    config (`data.config.network_of`), {} when neither is given. One-line errors."""
    if args.packet_period is None and args.loss is None:
        return {}
    period = 1 if args.packet_period is None else args.packet_period
    if period < 1:
        raise UserError(f"--packet-period must be a whole number of steps >= 1, got {period}")
    rate, burst = parse_loss_values(args.loss) if args.loss is not None else (0.0, 0.0)
    return {"packet_period": period, "loss": rate, "burst": burst}


def add_common_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper",
                   help="parameter preset: 'paper', 'designed' (the gains of `teleop-jax design` for stiff "
                        "contact, docs/design.md) or a params.toml file")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override one parameter (repeatable), e.g. --set env_stiffness=0.1; names: "
                        + param_names_help())
    p.add_argument("--channel", default="modified-wave",
                   help="a registered channel: modified-wave, wave, pure-delay, fir-wave, observed-wave, or learned "
                        "(with --run)")
    p.add_argument("--run", default=None, metavar="RUN",
                   help="a folder of `teleop-jax train`: the trained channel for --channel learned")
    p.add_argument("--dt", type=float, default=1e-3,
                   help="time step [s]; at most 0.1 s (the loop's fastest pole is a few ms; above 0.01 s a warning)")
    p.add_argument("--delay", default=None,
                   help=f"one-way delay [s] in both directions (default {DEFAULT_DELAY}), or a .npy / .csv of shape "
                        "(N,) or (B, N)")
    p.add_argument("--max-delay", type=float, default=None,
                   help="delay-line capacity [s] (default: 2 s, or the largest delay given)")
    p.add_argument("--delay-jitter", default=None, metavar="VARIANCE[,SAMPLE_TIME]",
                   help="Gaussian delay jitter: variance [s^2] drawn every SAMPLE_TIME s (default 2), e.g. 0.001,2")
    p.add_argument("--noise", default=None, metavar="POWER[,SAMPLE_TIME[,MODE]]",
                   help="band-limited white noise on M1 and N2, e.g. 1,0.1,in_loop (mode in_loop or measurement)")
    add_network_flags(p)
    p.add_argument("--network", default=None, metavar="TRACE.csv",
                   help="a measured network trace, one row per packet of one direction (used for both): send time "
                        "[s], delay [s], lost (0/1); replaces --delay, --delay-jitter, --packet-period and --loss")
    p.add_argument("--passivity-control", action="store_true",
                   help="wrap the channel in a time-domain passivity observer / controller (Hannaford & Ryu)")
    p.add_argument("--seed", type=int, default=0, help="random seed for forces, jitter and noise")
    p.add_argument("--x64", action="store_true", help="simulate in float64")


def add_parser(sub) -> None:
    from ..signals.forces import kinds

    p = sub.add_parser("simulate", help=HELP,
                       description="Roll out the delayed four-channel loop for a batch of operator forces.")
    add_common_flags(p)
    p.add_argument("--duration", type=float, default=None, help="simulated time [s] (default 20, or the force file's)")
    p.add_argument("--force", default="step:amplitude=1,t0=1",
                   help="operator force: a generator spec KIND[:key=value,...] with KIND one of "
                        f"{', '.join(kinds())} (e.g. sine:amplitude=1,frequency=0.2; random-spline:amplitude=100), "
                        "or a .npy / .csv file of shape (N,) or (B, N) at --dt")
    p.add_argument("--batch", type=int, default=None, help="number of trajectories (default 1, or the file's B)")
    p.add_argument("--record", default=None, metavar="SIGNALS", help=f"comma-separated subset of {SIGNAL_HELP}")
    p.add_argument("--decimate", type=int, default=1,
                   help="record every k-th step; k must divide the number of steps (duration / dt)")
    p.add_argument("--out", default=None, metavar="FILE.npz", help="save the recorded signals and status")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="plot trajectory 0")
    p.add_argument("--overwrite", action="store_true", help="replace existing --out / --plot files")
    p.set_defaults(func=run)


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


def _is_file_arg(text: str) -> bool:
    """A file name rather than a generator spec: an array suffix, or a path that exists."""
    return Path(text).suffix.lower() in (".npy", ".csv", ".txt", ".npz") or Path(text).is_file()


def parse_loss_values(text: str) -> tuple[float, float]:
    """``--loss P[,BURST]`` as (rate, mean burst; 0 for Bernoulli), checked as `parse_loss` checks it."""
    parts = [s.strip() for s in text.split(",")]
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise UserError(f"--loss: not a number in {text!r}; expected P[,BURST]") from None
    if len(values) not in (1, 2):
        raise UserError(f"--loss: expected P[,BURST], got {text!r}")
    rate, burst = values[0], (values[1] if len(values) == 2 else 0.0)
    _loss_model(rate, burst, len(values) == 2)
    return rate, burst


def _loss_model(rate: float, burst: float, bursts: bool):
    from ..sim.packets import Bernoulli, GilbertElliott

    try:
        return GilbertElliott(rate, burst) if bursts else Bernoulli(rate)
    except UserError as err:
        raise UserError(f"--loss: {err}") from None


def parse_loss(text: str):
    """The loss model of ``--loss P[,BURST]``: Bernoulli at P, or Gilbert-Elliott with mean burst BURST."""
    rate, burst = parse_loss_values(text)
    return _loss_model(rate, burst, "," in text)


def network_from_args(args):
    """The packet network of the flags (`sim.packets`), or None for the interpolated lines."""
    from ..data.config import network_of
    from ..sim.packets import Trace

    if getattr(args, "network", None):
        clash = [flag for flag, value in (("--delay", args.delay), ("--delay-jitter", args.delay_jitter),
                                          ("--packet-period", args.packet_period), ("--loss", args.loss)) if value]
        if clash:
            raise UserError(f"--network gives the delays, send times and losses: drop {', '.join(clash)}")
        return Trace.from_rows(load_array(args.network, "network trace"), what=f"network trace file {args.network}")
    settings = network_settings(args)
    return network_of(**settings) if settings else None


def scenario_from_args(args):
    """The `Scenario` of the simulate flags: files read here (the file boundary), the rest typed."""
    from ..scenario import build_scenario

    if not (args.dt > 0 and math.isfinite(args.dt)):
        raise UserError(f"--dt must be > 0, got {args.dt}")
    if args.max_delay is not None and not (math.isfinite(args.max_delay) and args.max_delay > 0):
        raise UserError(f"--max-delay must be a delay-line capacity > 0 s, got {args.max_delay:g}")
    if args.decimate < 1:
        raise UserError(f"--decimate must be >= 1, got {args.decimate}")
    jitter, _ = parse_pair(args.delay_jitter, "delay-jitter", 2.0)
    noise, mode = parse_pair(args.noise, "noise", 0.1, allow_mode=True)
    if getattr(args, "run", None) and args.channel.removesuffix("+pc") not in ("learned", "deployed"):
        raise UserError(f"--run goes with --channel learned or deployed; channel {args.channel} does not read a run")
    network = network_from_args(args)
    force = load_array(args.force, "force") if _is_file_arg(args.force) else args.force
    delay_text = DEFAULT_DELAY if args.delay is None else args.delay
    try:
        delay = float(delay_text)
    except ValueError:
        if not _is_file_arg(delay_text):
            raise UserError(f"--delay {delay_text!r} is neither a number of seconds nor a .npy / .csv file") from None
        delay = load_array(delay_text, "delay")
    else:
        if not (math.isfinite(delay) and delay >= 0):
            raise UserError(f"--delay must be a finite delay >= 0 s, got {delay_text}")
    record = tuple(s.strip() for s in args.record.split(",")) if args.record else None
    try:
        return build_scenario(force=force, dt=args.dt, duration=args.duration, batch=args.batch, delay=delay,
                              max_delay=args.max_delay, jitter=jitter, noise=noise, noise_mode=mode or "in_loop",
                              channel=args.channel, run=getattr(args, "run", None), preset=args.preset,
                              overrides=parse_overrides(args.set),
                              record=record, decimate=args.decimate, x64=args.x64,
                              passivity_control=args.passivity_control, seed=args.seed,
                              force_name=f"force file {args.force}", delay_name=f"delay file {delay_text}",
                              network=network)
    except UserError as err:
        text = str(err)
        if text.startswith("decimate "):
            text = "--" + text
        raise UserError(text) from None


def plot_title(args, n_traj: int, network: str | None = None) -> str:
    """What was simulated, so that two figures of two runs never share a title."""
    channel = args.channel + (" inside the passivity controller" if args.passivity_control else "")
    if args.run:
        channel += f" (run {Path(args.run).name})"
    if getattr(args, "network", None):
        parts = [channel, network]                  # a trace: its delays are the trace's
    else:
        parts = [channel, f"delay {args.delay or DEFAULT_DELAY} s"] + ([network] if network else [])
    parts += [f"{flag} {value}" for flag, value in (("jitter", args.delay_jitter), ("noise", args.noise))
              if value is not None]
    parts.append(f"force {args.force}")
    parts += ([f"preset {args.preset}"] if args.preset != "paper" else []) + list(args.set)
    return ", ".join(parts) + (f"; trajectory 0 of {n_traj}" if n_traj > 1 else "")


def summary_line(records: dict) -> str:
    """`ok: ...` with the final mean of the positions and the channel energy, with units."""
    names = [n for n in ("x_m", "x_s", "E") if n in records]
    parts = [f"final mean {n} = {float(np.asarray(records[n])[..., -1].mean()):.6g} {UNITS[n]}" for n in names]
    return "ok: " + (", ".join(parts) if parts else "simulated")


def run(args) -> int:
    from ..scenario import divergence_message, run_scenario

    check_distinct(("--out", args.out), ("--plot", args.plot))          # before any work
    if args.out:
        check_output(args.out, overwrite=args.overwrite, what="--out", suffixes=(".npz",))
    if args.plot:
        check_output(args.plot, overwrite=args.overwrite, what="--plot", suffixes=FIGURE_SUFFIXES)
    if args.plot and args.record and "t" not in [s.strip() for s in args.record.split(",")]:
        raise UserError("--plot needs 't' among the recorded signals (--record)")
    scenario = scenario_from_args(args)
    for note in scenario.warnings:
        print(f"teleop-jax simulate: warning: --{note}", file=sys.stderr)
    records, status = run_scenario(scenario, args.seed)
    n_traj = status.size
    if args.out:
        arrays = {name: (value[0] if n_traj == 1 and value.ndim > 1 else value) for name, value in records.items()}
        arrays["status"] = status[0] if n_traj == 1 else status
        save_npz(args.out, arrays)
        print(f"wrote {args.out} ({n_traj} trajector{'y' if n_traj == 1 else 'ies'}, {scenario.config.n_records} samples)")
    if args.plot:
        from ..plotting.rollout import plot_rollout

        network = scenario.network.describe(scenario.config.dt) if scenario.network is not None else None
        plot_rollout(records, 0, title=plot_title(args, n_traj, network), path=args.plot, status=int(status[0]),
                     dt=scenario.config.dt)
        print(f"wrote {args.plot}")
    message = divergence_message(status, scenario.config.dt)
    if message:
        raise UserError(message)
    print(summary_line(records))
    return 0
