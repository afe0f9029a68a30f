"""Helpers shared by the benchmark scripts (run as `python benchmarks/NAME.py`)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax


def timed(fn, repeats: int = 3):
    """(first call incl. compile, best of `repeats` later calls) in seconds."""
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return first, best


def data_config(path=None):
    """The config (delay, jitter, noise, plant) of the dataset at `path`, else the `paper` preset's."""
    if path:
        from teleop_jax.data.dataset import load_dataset

        return load_dataset(path, verify=False, signals=()).config
    from teleop_jax.data.config import preset

    return preset("paper")


def learned_channel(spec: str, dt: float):
    """(channel, label) of a run spec ``RUN``, ``RUN@G`` (both sides' residual gains times G) or
    ``RUN@GM:GS`` (the master's times GM, the slave's times GS; `learned.model.Side`: at 0 a side is
    the exact wave law), to see how much of each learned residual the loop wants."""
    from teleop_jax.recipes import channel_of_run

    path, _, text = spec.partition("@")
    channel, label = channel_of_run(path, dt), Path(path).name
    if not text:
        return channel, label
    try:
        parts = [float(x) for x in text.split(":")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2):
        raise SystemExit(f"--run {spec}: after @ give one factor G or master:slave factors GM:GS")
    return channel.scaled_residuals(parts[0], parts[-1]), label + gains_label(parts[0], parts[-1])


def add_run_arguments(parser) -> None:
    """`--run` (repeatable, as `learned_channel` reads it) and `--data`, for the scripts that put
    runs beside the wave channels in closed loop."""
    parser.add_argument("--run", action="append", default=[], metavar="RUN[@G|@GM:GS]",
                        help="a network-causal run, optionally with factors on its residual gains (repeatable)")
    parser.add_argument("--data", help="the dataset whose disturbance and plant to use (default: the paper preset)")


def deployed_runs(specs, data_config, pass_time: float, suffix: str = "") -> dict:
    """{label + suffix: channel} of each run spec as `verify --observer` deploys it: behind the
    held-noise observer at `pass_time` s, on the dataset's noise clock, inside the passivity controller."""
    from teleop_jax.sim.observer import in_the_loop

    out = {}
    for spec in specs:
        learned, label = learned_channel(spec, data_config.dt)
        out[label + suffix] = in_the_loop(learned, pass_time=pass_time, sample_time=data_config.noise_sample_time)
    return out


def gains_label(master: float, slave: float) -> str:
    """What a channel label gets when its residual gains are scaled by these factors."""
    return f", residual gains × {master:g} master, × {slave:g} slave"


def write_results(path, results: dict) -> None:
    """Atomically write `results` as JSON to `path` and say so."""
    from teleop_jax.io.atomic import write_text

    out = Path(path)
    write_text(out, json.dumps(results, indent=2))
    print(f"wrote {out}")


def best_curve(history: list) -> list:
    """A design run's history (gradient iterations, line-search trials or baseline trials) as the
    curve the design benchmarks store: each row with the best feasible objective so far."""
    best, out = float("inf"), []
    for r in history:
        if r["feasible"] and r["objective"] < best:
            best = r["objective"]
        out.append(dict(rollouts=r["rollouts"], wall_time=r["wall_time"], loss=r["loss"],
                        objective=r["objective"], feasible=r["feasible"], best_feasible=best))
    return out
