"""Packet loss: tracking and passivity of every registry channel, with and without the passivity
controller, on a packet network (`teleop_jax.sim.packets`), and what a packet line costs.

    python benchmarks/packet_loss.py [--rollouts 128] [--duration 20] [--run RUN ...] [--data PATH.h5]
        [--cost-batch 4096] [--cost-steps 2000] [--quick]

1. **Tracking and passivity.** Verify's held-out rollouts (`verify.closed_loop.held_out_rollouts`:
   operator forces never trained on, draws of their own) under the training disturbance (the
   paper's held delay jitter and in-loop band-limited noise), each on a packet network with packets
   every 1 ms and every 10 ms and Bernoulli loss of 0, 10 and 30 % or Gilbert–Elliott loss of 10 %
   in bursts of 10 packets on average, each direction with its own draws (the same draws for every
   channel), and on the interpolated delay line for reference. Every registry channel (the
   learned one with `--run`) bare and inside the controller (``+pc``): position and force tracking
   RMS, the share of passive rollouts and of diverged ones (`evaluate.summarise`'s definitions),
   and for the controlled channels what the controller costs in tracking (controlled RMS / bare
   RMS, where both are healthy).
2. **Cost.** The step loop's rate (trajectory-steps per second, best of `ROUNDS` interleaved rounds,
   compile apart) at
   `--cost-batch` × `--cost-steps` with every signal recorded (`sim.SIGNALS`, the ages too on the
   packet line), the simulator benchmark's scenario (`benchmarks/simulator.py`: modified wave
   channel, jitter, noise, a random force mixture), on the interpolated line and on packet lines,
   measured in the same run: the ratio is the packet line's step time over the interpolated line's.

Writes benchmarks/results/packet_loss.json and benchmarks/results/packet_loss.png and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

import jax  # noqa: E402
import numpy as np  # noqa: E402

from common import add_run_arguments, data_config, learned_channel, write_results  # noqa: E402
from teleop_jax import registry  # noqa: E402
from teleop_jax.deploy import deployed_of_run  # noqa: E402
from teleop_jax.evaluate import Condition, build_drive, evaluate, public  # noqa: E402
from teleop_jax.io.run_folder import read_manifest  # noqa: E402
from teleop_jax.plotting.packets import plot_packet_loss  # noqa: E402
from teleop_jax.sim import SIGNALS, PassivityControlled, SimConfig, paper_params, params_from_dict, simulate  # noqa: E402
from teleop_jax.sim.loop import AGE_SIGNALS  # noqa: E402
from teleop_jax.sim.packets import Bernoulli, GilbertElliott, PacketNetwork  # noqa: E402
from teleop_jax.verify.closed_loop import held_out_rollouts  # noqa: E402
from teleop_jax.verify.leaderboard import paired_ratio  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
PERIODS_MS = (1, 10)
LOSSES = (("bernoulli", Bernoulli(0.0)), ("bernoulli", Bernoulli(0.1)), ("bernoulli", Bernoulli(0.3)),
          ("gilbert-elliott", GilbertElliott(0.1, 10.0)))
CAPACITY = 2.0      # s: the lines hold the oldest sample a side may hold (a draw beyond it is refused)
LOSS_SEED = 30_000
REFERENCE = "modified-wave" + registry.PC_SUFFIX   # what the paired ratios are relative to
ROUNDS = 7          # timed rounds of the cost measurement  # the loss draws' key, the same for every channel (common random numbers)


def channels_of(runs, dt: float) -> dict:
    """{label: (channel, base label, controlled)}: every registry channel bare and inside the controller."""
    out = {}
    names = [n for n in registry.REGISTRY if not registry.needs_run(n)]
    for name in names:
        channel = registry.make(name, dt=dt)
        out[name] = (channel, name, False)
        out[name + registry.PC_SUFFIX] = (PassivityControlled.around(channel), name, True)
    for spec in runs:
        channel, label = learned_channel(spec, dt)
        out[label] = (channel, label, False)
        out[label + registry.PC_SUFFIX] = (PassivityControlled.around(channel), label, True)
        run = spec.partition("@")[0]
        if read_manifest(run).get("deployment"):
            # The deployment runs inside the controller already: it has no bare twin.
            out[label + ", deployed"] = (deployed_of_run(run, dt), label + ", deployed", True)
    return out


def conditions_of(cfg, dt: float) -> list:
    """The training disturbance on the interpolated line (for reference), then on every network."""
    train = dict(delay=cfg.delay, jitter_variance=cfg.jitter_variance, noise_power=cfg.noise_power)
    out = [Condition(**train, name="interpolated line")]
    for period_ms in PERIODS_MS:
        for _, loss in LOSSES:
            network = PacketNetwork(int(round(period_ms * 1e-3 / dt)), loss)
            out.append(Condition(**train, network=network, name=network.describe(dt)))
    return out


def tracking(args, cfg, params) -> list[dict]:
    """`evaluate` of every channel under every condition: one row per (channel, condition)."""
    setup, force = held_out_rollouts(cfg, args.rollouts, args.duration, seed=0)
    conditions = conditions_of(cfg, setup.dt)
    channels = channels_of(args.run, setup.dt)
    rows = evaluate({label: channel for label, (channel, _, _) in channels.items()}, conditions, force, params, setup,
                    progress=lambda message: print(message, flush=True))
    oldest = {}
    for c in conditions[1:]:
        packets = build_drive(force, [c], setup).packets
        oldest[c.name] = max(float(np.max(packets.age_forward)), float(np.max(packets.age_backward))) * setup.dt
    out = []
    by = {(r["channel"], r["name"]): r for r in rows}
    for raw in rows:
        row = public(raw)
        if raw["channel"] != REFERENCE:          # paired over the same rollouts and loss draws
            ref = by[(REFERENCE, raw["name"])]
            row["position_ratio_to_reference"] = paired_ratio(raw, ref, "_position_sq")
        _, base, controlled = channels[row["channel"]]
        network = next(c.network for c in conditions if c.name == row["name"])
        loss = None if network is None else network.loss
        row.update(base=base, controlled=controlled, network=row["name"],
                   period_ms=None if network is None else network.period * setup.dt * 1e3,
                   loss=None if network is None else ("gilbert-elliott" if isinstance(loss, GilbertElliott)
                                                      else "bernoulli"),
                   rate=None if network is None else loss.rate, burst=None if network is None else loss.mean_burst,
                   oldest_held_sample_s=oldest.get(row["name"]))
        out.append(row)
    for row in out:                                               # what the controller costs in tracking
        if row["controlled"]:
            bare = next((r for r in out if r["base"] == row["base"] and not r["controlled"]
                         and r["network"] == row["network"]), None)
            if bare is None:
                continue
            for key, name in (("position_rms_m", "position_cost_ratio"), ("force_rms_N", "force_cost_ratio")):
                ok = math.isfinite(bare[key]) and math.isfinite(row[key]) and bare[key] > 0
                row[name] = row[key] / bare[key] if ok else None
    return out, setup


def realised_loss() -> list[dict]:
    """The loss models' realised statistics over 10^6 packets per direction."""
    from teleop_jax.sim.packets import loss_statistics

    out = []
    for _, loss in LOSSES[1:]:
        rate, burst = loss_statistics(loss.draw(jax.random.PRNGKey(LOSS_SEED), 10 ** 6))
        out.append(dict(model=type(loss).__name__, rate=loss.rate, mean_burst=loss.mean_burst, packets=10 ** 6,
                        realised_rate=rate, realised_mean_burst=burst))
    return out


def cost(batch: int, n_steps: int) -> dict:
    """The step loop at batch × n_steps, every signal recorded, interpolated line against packet lines."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from simulator import drive_for

    params = paper_params()
    drive = drive_for(batch, n_steps)
    config = SimConfig(n_steps=n_steps, dt=1e-3, max_delay=CAPACITY, record=SIGNALS)
    with_ages = dataclasses.replace(config, record=SIGNALS + AGE_SIGNALS)
    out = dict(batch=batch, n_steps=n_steps, signals=len(SIGNALS), scenario="benchmarks/simulator.py's: modified "
               "wave, delay 0.1 s + held jitter N(0, 0.001 s^2), in-loop noise P=1, random force mixture, float32")
    runs = [("interpolated line", drive, config)]
    for period, loss in ((1, Bernoulli(0.0)), (10, GilbertElliott(0.1, 10.0))):
        on_net = PacketNetwork(period, loss).apply(jax.random.PRNGKey(LOSS_SEED), drive, 1e-3)
        label = PacketNetwork(period, loss).describe(1e-3)
        runs.append((label, on_net, config))
        runs.append((label + ", ages recorded too", on_net, with_ages))
    # Compiled first, then timed in interleaved rounds (best of `ROUNDS` each): the machine is
    # shared, and a burst of load then hits every variant alike rather than one.
    calls = {label: (lambda d=d, c=c: simulate(params, d, c)[1]) for label, d, c in runs}
    first = {}
    for label, call in calls.items():
        start = time.perf_counter()
        jax.block_until_ready(call())
        first[label] = time.perf_counter() - start
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(ROUNDS):
        for label, call in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(call())
            best[label] = min(best[label], time.perf_counter() - start)
    for label in calls:
        out[label] = dict(compile_and_first_run_s=first[label], run_s=best[label],
                          steps_per_s=batch * n_steps / best[label], load=os.getloadavg()[0])
        print(f"cost   {label:<64} {batch * n_steps / best[label]:.3g} trajectory-steps/s "
              f"(best of {ROUNDS}: {best[label]:.3f} s; load {os.getloadavg()[0]:.2f})", flush=True)
    base = out["interpolated line"]["run_s"]
    out["ratio_to_interpolated"] = {label: out[label]["run_s"] / base for label, _, _ in runs[1:]}
    return out


def print_table(rows):
    print(f"| channel | network | position RMS [m] | position / {REFERENCE}'s [95 % paired] | force RMS [N] | passive | "
          "diverged | controller's cost (position, force) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |")
    for r in rows:
        cost_ = ""
        if r["controlled"]:
            fmt = lambda x: f"×{x:.3g}" if x is not None else "—"
            cost_ = f"{fmt(r.get('position_cost_ratio'))}, {fmt(r.get('force_cost_ratio'))}"
        q = r.get("position_ratio_to_reference")
        ratio = f"{q['ratio']:.3f} [{q['low']:.3f}, {q['high']:.3f}]" if q else "1"
        print(f"| {r['channel']} | {r['network']} | {r['position_rms_m']:.4g} | {ratio} | {r['force_rms_N']:.4g} | "
              f"{100 * r['share_passive']:.0f} % | {100 * r['share_diverged']:.0f} % | {cost_} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=128)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--cost-batch", type=int, default=4096)
    parser.add_argument("--cost-steps", type=int, default=2000)
    parser.add_argument("--skip-cost", action="store_true", help="no cost measurement")
    parser.add_argument("--cost-only", action="store_true", help="only the cost measurement (prints; writes nothing)")
    parser.add_argument("--replot", action="store_true", help="only the figure and the table, from the JSON of --out")
    parser.add_argument("--quick", action="store_true", help="8 rollouts x 2 s, cost at 256 x 500 (smoke check)")
    add_run_arguments(parser)
    parser.add_argument("--out", default=str(OUT / "packet_loss.json"))
    args = parser.parse_args()
    if args.quick:
        args.rollouts, args.duration, args.cost_batch, args.cost_steps = 8, 2.0, 256, 500
    out = Path(args.out)
    if args.replot:
        from teleop_jax.io.jsonfile import read_json

        report(read_json(out), out.with_suffix(".png"))
        return
    cfg = data_config(args.data)
    params = params_from_dict(dict(cfg.params))
    results = dict(machine=dict(cpu_count=os.cpu_count(), jax=jax.__version__, load_at_start=os.getloadavg()),
                   rollouts=args.rollouts, duration_s=args.duration, capacity_s=CAPACITY,
                   learned="none: pass --run RUN for a trained channel" if not args.run else list(args.run))
    results["loss_statistics"] = realised_loss()
    for s in results["loss_statistics"]:
        print(f"loss   {s['model']} rate {s['rate']:g}, mean burst {s['mean_burst']:.3g}: realised "
              f"{s['realised_rate']:.4f}, mean burst {s['realised_mean_burst']:.3f} over {s['packets']} packets")
    if not args.skip_cost:
        results["cost"] = cost(args.cost_batch, args.cost_steps)
        if args.cost_only:
            print(results["cost"]["ratio_to_interpolated"])
            return
    rows, setup = tracking(args, cfg, params)
    results["rows"] = rows
    results["condition"] = setup_text(setup, cfg)
    results["machine"]["load_at_end"] = os.getloadavg()
    write_results(out, results)
    report(results, out.with_suffix(".png"))


def setup_text(setup, cfg) -> str:
    return (f"held-out rollouts x {setup.duration:g} s, training disturbance: delay {cfg.delay:g} s + held jitter "
            f"N(0, {cfg.jitter_variance:g} s^2) every {setup.jitter_sample_time:g} s, {setup.noise_mode} noise power "
            f"{cfg.noise_power:g} every {setup.noise_sample_time:g} s, free space")


def report(results: dict, png) -> None:
    """The figure and the table of a results dict."""
    rows, n, duration = results["rows"], results["rollouts"], results["duration_s"]
    plot_packet_loss([r for r in rows if r["period_ms"] is not None], png, free_space=True, reference=REFERENCE,
                     title=f"{n} held-out rollouts × {duration:g} s under the training disturbance (delay 0.1 s + "
                           "held jitter, in-loop noise), free space\ndashed: inside the passivity controller; band: "
                           "paired 95 % interval")
    print(f"wrote {png}")
    print(f"\n{n} {results.get('condition', '')}")
    print_table(rows)
    if "cost" in results:
        c = results["cost"]
        print(f"\ncost: packet line step time / interpolated line's at batch {c['batch']} x {c['n_steps']} steps, "
              "every signal recorded: " + "; ".join(f"{k}: {v:.2f}" for k, v in c["ratio_to_interpolated"].items()))


if __name__ == "__main__":
    main()
