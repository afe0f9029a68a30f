"""Position against force tracking in contact, and why force tracking there follows the slave's travel.

    python benchmarks/contact_tradeoff.py --run RUN [--run RUN ...] [--data PATH.h5]
        [--rollouts 128] [--duration 20] [--pass-time 0.02] [--seed 0] [--condition NAME]

`verify`'s contact condition (K_e = 0.19 N/m under the training disturbance, rigid-free operator)
on its held-out forces and draws of `--seed` (0: the rollouts `verify` and
`noise_rejection.py` report), every channel inside the passivity controller: the modified wave
channel, observed-wave at `--pass-time`, and each `--run` behind the held-noise observer at
`--pass-time` (the deployment of `verify --observer`). ``RUN@G`` / ``RUN@GM:GS`` scale a run's
residual gains (`common.learned_channel`).

Per channel, pooled over the healthy rollouts and their steps: the RMS of x_m − x_s and of
F_h − F_e (what `verify` reports), and the RMS of x_m, x_s, F_h and F_e. With a rigid-free operator
F_h is the commanded force F* whatever the channel, so F_h − F_e = F* − K_e·x_s: force tracking
can only get better by the slave pressing further into the wall, and the RMS of F_h is the error
of a slave that never touches it. The figure shows the three planes this puts each channel in:
position against force tracking (the issue's target box shaded), the slave's travel against
force tracking, and the master's travel against the slave's. `--condition` picks another of
verify's contact conditions without wall damping (F_e = K_e·x_s), e.g. 'contact, operator
impedance': there F_h depends on the channel, and the travel the force target needs is each
row's at its own F_h.
Writes benchmarks/results/contact_tradeoff.json and .png.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

from common import add_run_arguments, data_config, deployed_runs, write_results  # noqa: E402
from teleop_jax import registry  # noqa: E402
from teleop_jax.evaluate import build_drive  # noqa: E402
from teleop_jax.plotting.closed_loop import plot_contact_tradeoff  # noqa: E402
from teleop_jax.sim import DelayLineChannel, modified_wave, params_from_dict, simulate  # noqa: E402
from teleop_jax.sim.observer import in_the_loop  # noqa: E402
from teleop_jax.verify.closed_loop import (CONTACT_SIGNALS, contact_row, default_conditions,  # noqa: E402
                                          held_out_rollouts, slave_travel_needed)

WAVE = "modified-wave+pc"       # the channel the targets are relative to


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_arguments(parser)
    parser.add_argument("--rollouts", type=int, default=128)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--pass-time", type=float, default=0.02, help="the observer's pass time [s]")
    parser.add_argument("--seed", type=int, default=0, help="held-out rollouts of this seed (0: verify's reported)")
    parser.add_argument("--condition", default="training disturbance, contact",
                        help="which of verify's contact conditions without wall damping (default: %(default)s)")
    parser.add_argument("--out", default="benchmarks/results/contact_tradeoff.json")
    parser.add_argument("--plot", default="benchmarks/results/contact_tradeoff.png")
    args = parser.parse_args()
    if args.rollouts < 1 or not args.duration > 0:
        parser.error("--rollouts must be >= 1 and --duration > 0")

    cfg = data_config(args.data)
    _, extra = default_conditions(cfg)
    # F_e = K_e·x_s (what `slave_travel_needed` assumes): no wall damping
    usable = [c.name for c in extra if c.env_stiffness > 0 and not c.env_damping]
    if args.condition not in usable:
        parser.error(f"--condition must be one of {usable}, got {args.condition!r}")
    condition = next(c for c in extra if c.name == args.condition)
    observed = in_the_loop(DelayLineChannel(modified_wave), pass_time=args.pass_time, sample_time=cfg.noise_sample_time)
    channels = {WAVE: registry.make(WAVE), "observed-wave+pc": observed}
    channels |= deployed_runs(args.run, cfg, args.pass_time)
    setup, force = held_out_rollouts(cfg, args.rollouts, args.duration, args.seed)
    drive = build_drive(force, [condition], setup)
    config = setup.sim_config([condition], record=CONTACT_SIGNALS)
    plant = params_from_dict(dict(cfg.params)).replace(**condition.plant())
    start, rows = time.perf_counter(), []
    for name, channel in channels.items():
        t0 = time.perf_counter()
        records, status = simulate(plant, drive, config, channel)
        row = {"channel": name, **contact_row(records, status), "seconds": time.perf_counter() - t0}
        rows.append(row)
        print(f"{name:40s} position {row['position_rms_m']:.3f} m, force {row['force_rms_N']:.2f} N; "
              f"RMS x_m {row['x_m_rms_m']:.2f} m, x_s {row['x_s_rms_m']:.2f} m, F_e {row['F_e_rms_N']:.3f} N "
              f"(F_h {row['F_h_rms_N']:.2f} N, alignment {row['alignment']:.3f}; {row['seconds']:.0f} s)", flush=True)
    wave, stiffness = rows[0], condition.env_stiffness
    target = {"position_rms_m": 0.5 * wave["position_rms_m"], "force_rms_N": wave["force_rms_N"]}
    for row in rows:
        row["x_s_rms_needed_m"] = slave_travel_needed(row, target["force_rms_N"], stiffness)
    # Where both targets can hold: the slave travels at least what the force target needs at the
    # best alignment measured, and |x_m| ≥ |x_s| − |x_m − x_s| (triangle inequality) then asks the
    # master to travel at least that less the position target.
    best = max(rows, key=lambda row: row["alignment"])
    target["x_s_rms_m"] = best["x_s_rms_needed_m"]
    target["x_m_rms_m"] = target["x_s_rms_m"] - target["position_rms_m"]
    target["alignment"] = best["alignment"]
    print(f"targets: position <= {target['position_rms_m']:.3f} m, force <= {target['force_rms_N']:.2f} N; "
          f"at the best alignment measured ({best['alignment']:.3f}, {best['channel']}) the force target needs RMS "
          f"x_s >= {target['x_s_rms_m']:.2f} m, and with the position target RMS x_m >= {target['x_m_rms_m']:.2f} m "
          f"(measured: x_m {min(r['x_m_rms_m'] for r in rows):.2f}–{max(r['x_m_rms_m'] for r in rows):.2f} m)")
    operator = (f"operator B_h = {condition.operator_damping:g} N·s/m, K_h = {condition.operator_stiffness:g} N/m"
                if condition.operator_damping or condition.operator_stiffness else "rigid-free operator (F_h = F*)")
    title = (f"{condition.name}, K_e = {stiffness:g} N/m (T0 {condition.delay:g} s, jitter variance "
             f"{condition.jitter_variance:g} s², noise power {condition.noise_power:g}), {operator}: "
             f"{args.rollouts} held-out rollouts × {args.duration:g} s "
             f"(seed {args.seed}), every channel inside the passivity controller; runs and observed-wave behind the "
             f"observer at τ = {args.pass_time:g} s")
    plot_contact_tradeoff(rows, target, args.plot, title)
    print(f"wrote {args.plot}")
    write_results(args.out, {"dataset": args.data or "paper preset", "runs": args.run, "seed": args.seed,
                             "rollouts": args.rollouts, "duration_s": args.duration, "pass_time_s": args.pass_time,
                             "condition": condition.as_dict(), "target": target, "load": os.getloadavg(),
                             "seconds": time.perf_counter() - start, "rows": rows})


if __name__ == "__main__":
    main()
