"""What keeping the paper's noise out of the loop buys in tracking, and what it costs in passivity.

    python benchmarks/noise_rejection.py [--data PATH.h5] [--run RUN] [--taus 0,0.05,...,inf]
        [--frontier-rollouts 256] [--frontier-duration 20] [--rollouts 1024] [--duration 60]
        [--extra-rollouts 128] [--extra-duration 20] [--skip-curve] [--quick]
        [--run-pass-time auto|S] [--select-rollouts 64] [--select-duration 60]
        [--only NAME,...] [--condition NAME ...]

The held-noise observer (`teleop_jax.sim.observer`) estimates the held noise on each port from
that port's own history and passes on the clean estimate plus the noise high-passed at time
constant τ. Two parts, every channel on the same held-out operator inputs and draws as `verify`
(`verify.closed_loop.held_out_rollouts`):

1. **The τ curve**: under the training disturbance, `observed_wave(pass_time=τ)` for each τ in
   `--taus`, with the registered energy reserve (charge 50 J, floor 10 J) and without one, each
   bare and inside the passivity controller (with the per-port budgets the observer asks for,
   `PassivityControlled.around`): position-tracking RMS, the share of passive rollouts and the
   lowest energy, beside the modified wave channel with and without the controller. τ = 0 passes
   no noise, τ = inf all of it (the modified wave channel itself).
2. **The scenarios** of `verify` (the training disturbance at `--rollouts` × `--duration`, the
   issue's size; `default_conditions`' others at `--extra-rollouts` × `--extra-duration`; the
   ones named by `--condition`, if given) for the registered `observed-wave` and the modified wave
   channel, each with and without the controller; with `--run`, also the run's
   channel bare and behind the observer (`verify --observer`'s channels). Its pass time there is
   `--run-pass-time`; `auto` (the default) first chooses it for that channel
   (`verify.closed_loop.select_pass_time`: inside the controller, on `--select-rollouts` ×
   `--select-duration` rollouts of seed `--seed` + 1, never the reported ones). `--only` keeps
   the named channels (the learned channel can be slow in the loop: per 1 024 × 60 s, about
   50 min for a run that blends every member, 10 min for one that selects one). Factors on the
   run's residual gains: `--run RUN@GM:GS` (`benchmarks/common.learned_channel`); the ones a
   run deploys are its deployment's choice (`teleop-jax deploy`, the channel `deployed`).

The dataset's config (delay, jitter, noise, plant) comes from `--data`, else the `paper` preset.
Writes benchmarks/results/noise_rejection.json, the curve (noise_rejection.png) and the scenario
bars (noise_rejection_scenarios.png).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

from common import data_config, learned_channel, write_results  # noqa: E402
from teleop_jax import registry  # noqa: E402
from teleop_jax.evaluate import evaluate, public  # noqa: E402
from teleop_jax.plotting.closed_loop import plot_pass_time_curve, plot_tracking  # noqa: E402
from teleop_jax.sim import PassivityControlled, params_from_dict  # noqa: E402
from teleop_jax.sim.observer import PASS_TIME, observed_wave  # noqa: E402
from teleop_jax.verify.closed_loop import (SELECTION_ROLLOUTS, SELECTION_SEED, compared_channels,  # noqa: E402
                                          default_conditions, held_out_rollouts, select_pass_time)

PC = registry.PC_SUFFIX
# (key in the results, channel-name suffix, controller suffix)
VARIANTS = (("bare", "", ""), ("pc", "", PC), ("bare_no_reserve", " no reserve", ""), ("pc_no_reserve", " no reserve", PC))
SUMMARY = ("position_rms_m", "position_rms_worst_m", "share_passive", "min_energy_J", "share_diverged", "force_rms_N")


def _rows(channels, conditions, n, duration, cfg, params, seed):
    setup, force = held_out_rollouts(cfg, n, duration, seed)
    rows = evaluate(channels, conditions, force, params, setup, progress=lambda m: print(m, flush=True))
    return [dict(public(r), condition=conditions[j % len(conditions)].name, rollouts=n, duration_s=duration)
            for j, r in enumerate(rows)]


def pass_time_curve(taus, cfg, params, n, duration, seed) -> dict:
    """Part 1: per τ, the observer with the registered energy reserve and without one, each bare and
    inside the controller, and the wave channel's two rows."""
    main, _ = default_conditions(cfg)
    channels = {"modified-wave": registry.make("modified-wave"), "modified-wave" + PC: registry.make("modified-wave" + PC)}
    for tau in taus:
        for variant, observed in (("", observed_wave(pass_time=tau)),
                                  (" no reserve", observed_wave(pass_time=tau, charge=0.0, floor=-math.inf))):
            channels[f"tau={tau:g}{variant}"] = observed
            channels[f"tau={tau:g}{variant}" + PC] = PassivityControlled.around(observed)
    rows = _rows(channels, main, n, duration, cfg, params, seed)
    by = {r["channel"]: r for r in rows}
    pick = lambda name: {k: by[name][k] for k in SUMMARY}
    return {"condition": main[0].name, "rollouts": n, "duration_s": duration,
            "wave": pick("modified-wave"), "wave_pc": pick("modified-wave" + PC),
            "taus": [{"tau_s": tau if math.isfinite(tau) else "inf",
                      **{key: pick(f"tau={tau:g}{variant}" + pc) for key, variant, pc in VARIANTS}}
                     for tau in taus]}


def scenarios(cfg, params, n, duration, n_extra, extra_duration, seed, learned=None, pass_time=PASS_TIME,
              only=None, conditions=None) -> list[dict]:
    """Part 2: verify's conditions for observed-wave and the modified wave channel, ± controller;
    with a `learned` channel, verify --observer's channels (it bare and behind the observer too,
    there at `pass_time`); `only`: the channel names to keep, `conditions` the condition names."""
    main, extra = default_conditions(cfg)
    if conditions:
        unknown = set(conditions) - {c.name for c in main + extra}
        if unknown:
            raise SystemExit(f"--condition: no condition {sorted(unknown)}; there are "
                             + "; ".join(c.name for c in main + extra))
        main, extra = ([c for c in group if c.name in conditions] for group in (main, extra))
    if learned is not None:
        channels = compared_channels(learned, observer_sample_time=cfg.noise_sample_time, observer_pass_time=pass_time)
    else:
        channels = {name + pc: registry.make(name + pc, noise_sample_time=cfg.noise_sample_time)
                    for name in ("observed-wave", "modified-wave") for pc in ("", PC)}
    if only:
        unknown = set(only) - set(channels)
        if unknown:
            raise SystemExit(f"--only: no channel {sorted(unknown)}; there are {', '.join(channels)}")
        channels = {k: v for k, v in channels.items() if k in only}
    return ((_rows(channels, main, n, duration, cfg, params, seed) if main else [])
            + (_rows(channels, extra, n_extra, extra_duration, cfg, params, seed) if n_extra and extra else []))


def scenario_title(rows, args, pass_time=None, run_label=None) -> str:
    sizes: dict = {}
    for r in rows:                                   # each condition once, grouped by its size
        sizes.setdefault((r["rollouts"], r["duration_s"]), {})[r["condition"]] = None
    names = {r["channel"] for r in rows}
    has = lambda prefix: any(n.startswith(prefix) for n in names)
    shown = [f"the run {run_label}"] * bool(run_label and (has("learned") or has("observed-learned")))
    shown += ["observed-wave"] * has("observed-wave")
    behind = [who for who, prefix in (("the run's channel", "observed-learned"), ("observed-wave", "observed-wave"))
              if has(prefix)]
    run = " and ".join(shown) or "the channels"
    if behind:       # only what is in the rows (`--only` may leave the observed channels out)
        at = f" at τ = {pass_time:g} s" if pass_time is not None else ""
        run += f" ({' and '.join(behind)} behind the observer{at})"
    return (f"{run} beside the modified wave channel, verify's held-out rollouts (seed {args.seed}): "
            + "; ".join(f"{' / '.join(names)}: {n} × {d:g} s" for (n, d), names in sizes.items()))


def _print_curve(curve):
    print(f"\n{curve['condition']}, {curve['rollouts']} rollouts × {curve['duration_s']:g} s: position RMS [m] "
          f"(share passive, lowest E [J])")
    cell = lambda r: f"{r['position_rms_m']:8.4f} ({r['share_passive']:6.1%}, {r['min_energy_J']:9.3g})"
    print(f"{'':14s}" + "".join(f"{key:>31s}" for key, _, _ in VARIANTS))
    print(f"{'modified wave':14s}{cell(curve['wave']):>31s}{cell(curve['wave_pc']):>31s}")
    for t in curve["taus"]:
        print(f"{'τ = ' + str(t['tau_s']) + ' s':14s}" + "".join(f"{cell(t[key]):>31s}" for key, _, _ in VARIANTS))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="the dataset whose disturbance and plant to use (default: the paper preset)")
    parser.add_argument("--run", metavar="RUN[@G|@GM:GS]",
                        help="a trained run: the scenarios then also hold its channel, bare and behind the observer "
                             "(as `verify --observer`); slow, size them with --rollouts. RUN@G scales both residual "
                             "gains by G, RUN@GM:GS each side's (as in tracking_drift.py)")
    parser.add_argument("--taus", default="0,0.02,0.05,0.1,0.2,0.3,0.5,1,inf", help="pass times τ [s], comma-separated")
    parser.add_argument("--frontier-rollouts", type=int, default=256)
    parser.add_argument("--frontier-duration", type=float, default=20.0)
    parser.add_argument("--rollouts", type=int, default=1024, help="scenario rollouts under the training disturbance")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--extra-rollouts", type=int, default=128, help="per other scenario (0: none)")
    parser.add_argument("--extra-duration", type=float, default=20.0)
    parser.add_argument("--skip-curve", action="store_true", help="the scenarios only (part 2)")
    parser.add_argument("--run-pass-time", default="auto", metavar="auto|S",
                        help="the run's pass time behind the observer (default auto: chosen on other rollouts)")
    parser.add_argument("--select-rollouts", type=int, default=SELECTION_ROLLOUTS)
    parser.add_argument("--select-duration", type=float, default=60.0)
    parser.add_argument("--only", default=None, metavar="NAME,...", help="scenario channels to keep")
    parser.add_argument("--condition", action="append", default=[], metavar="NAME",
                        help="a scenario condition to keep (repeatable; default: all), e.g. 'contact, operator "
                             "impedance'; the training disturbance runs at --rollouts × --duration, the others at "
                             "--extra-rollouts × --extra-duration")
    parser.add_argument("--quick", action="store_true", help="32 × 10 s everywhere, for a look")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/results/noise_rejection.json")
    parser.add_argument("--plot", default="benchmarks/results/noise_rejection.png")
    parser.add_argument("--scenario-plot", default="benchmarks/results/noise_rejection_scenarios.png")
    args = parser.parse_args()
    if args.quick:
        args.frontier_rollouts = args.rollouts = args.extra_rollouts = 32
        args.frontier_duration = args.duration = args.extra_duration = 10.0
    taus = [float(t) for t in args.taus.split(",")]
    if any(math.isnan(t) or t < 0 for t in taus):
        parser.error("--taus must be non-negative (inf allowed)")

    cfg = data_config(args.data)
    params = params_from_dict(dict(cfg.params))
    start = time.perf_counter()
    curve = None
    if not args.skip_curve:
        curve = pass_time_curve(taus, cfg, params, args.frontier_rollouts, args.frontier_duration, args.seed)
        _print_curve(curve)
        plot_pass_time_curve(curve, args.plot)
        print(f"wrote {args.plot}")
    learned, pass_time, selection, run_label = None, PASS_TIME, None, None
    if args.run:
        learned, run_label = learned_channel(args.run, cfg.dt)
        if args.run_pass_time == "auto":
            selection = select_pass_time(learned, cfg, params, rollouts=args.select_rollouts,
                                         duration=args.select_duration, seed=args.seed + SELECTION_SEED,
                                         progress=lambda m: print(m, flush=True))
            pass_time = selection["pass_time"]
            tried = ", ".join(f"{r['pass_time']:g} s {r['position_rms_m']:.4f} / {r['position_rms_worst_m']:.3f} m"
                              for r in selection["rows"])
            print(f"pass time of the run behind the observer, inside the controller (position RMS pooled / worst "
                  f"rollout): {tried}; chosen by the worst, {pass_time:g} s")
        else:
            pass_time = float(args.run_pass_time)
    rows = scenarios(cfg, params, args.rollouts, args.duration, args.extra_rollouts, args.extra_duration, args.seed,
                     learned, pass_time, args.only.split(",") if args.only else None, args.condition)
    print("\nscenarios: position RMS [m], force RMS [N], share passive")
    for r in rows:
        print(f"  {r['condition']:34s} {r['channel']:20s} {r['rollouts']:5d} × {r['duration_s']:4g} s  "
              f"{r['position_rms_m']:8.4f} {r['force_rms_N']:9.3f} {r['share_passive']:5.0%}")
    plot_tracking(rows, args.scenario_plot, title=scenario_title(rows, args, pass_time, run_label))
    print(f"wrote {args.scenario_plot}")
    write_results(args.out, {"dataset": args.data or "paper preset", "run": args.run, "seed": args.seed,
                             "load": os.getloadavg(), "seconds": time.perf_counter() - start, "curve": curve,
                             "run_pass_time": pass_time if args.run else None, "pass_time_selection": selection,
                             "scenarios": rows})


if __name__ == "__main__":
    main()
