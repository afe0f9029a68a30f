"""Benchmark: gradient design against CMA-ES at equal wall time, on the many-parameter problem
(the four-channel gains left free by exact steady-state tracking, eight, and a 32-tap FIR shaping
filter on the slave's received wave: 40 parameters, `teleop_jax.sim.fir`).

    python benchmarks/design_fir.py                       # writes benchmarks/results/design-fir.json
    python benchmarks/design_fir.py --fir-taps 0 --out /tmp/design-9-equal-wall.json

The gradient method runs `--iterations` iterations; its wall time (compile excluded) is the
budget CMA-ES gets: trials until its own evaluations have used that much wall time.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fir-taps", type=int, default=32)
    ap.add_argument("--per-env", type=int, default=32)
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--iterations", type=int, default=15)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or Path(__file__).resolve().parent / "results" / "design-fir.json")

    from common import best_curve, write_results
    from teleop_jax.design import DesignProblem, config_from_dict, config_to_dict
    from teleop_jax.design.baseline import run_baseline
    from teleop_jax.design.optimise import GradientDesign

    table = {"problem": {"duration": args.duration, "decimate": 10, "quiet_fraction": 0.5,
                         "environments": [[0.0, 0.0], [0.0, 1.0]], "conditions_per_environment": args.per_env,
                         "delays": [0.1], "jitter_variances": [0.0, 0.001], "seed": 0},
             "optimiser": {"iterations": args.iterations, "checkpoint_every": 1000},
             "design": {"fir_taps": args.fir_taps, "tracking": "exact"}}
    config = config_from_dict(table)
    problem = DesignProblem(config)
    say = lambda line: print(line, flush=True)
    u0 = problem.start()
    t0 = time.perf_counter(); problem.value(u0); forward_first = time.perf_counter() - t0
    t0 = time.perf_counter(); problem.value(u0); forward = time.perf_counter() - t0
    t0 = time.perf_counter(); problem.value_and_grad(u0); grad_first = time.perf_counter() - t0
    t0 = time.perf_counter(); problem.value_and_grad(u0); grad = time.perf_counter() - t0
    say(f"{problem.space.dim} parameters, {problem.n_conditions} conditions x {args.duration:g} s: forward {forward:.2f} s "
        f"(first {forward_first:.1f} s), value_and_grad {grad:.2f} s (first {grad_first:.1f} s)")
    g = GradientDesign(problem, progress=say).run()
    say(f"gradient: {g['wall_time']:.1f} s -> CMA-ES gets as much evaluation time "
        f"(about {g['wall_time'] / forward:.0f} trials at the forward time measured above)")
    b = run_baseline(problem, None, "cmaes", 0, progress=lambda line: None, wall_budget=g["wall_time"])
    trials = b["trials"]
    best = lambda r: r["best"]["objective"] if r["best"] else float("nan")
    result = dict(parameters=problem.space.dim, fir_taps=args.fir_taps, conditions=problem.n_conditions,
                  duration_s=args.duration, forward_s=forward, value_and_grad_s=grad,
                  compile_s=dict(forward=forward_first - forward, gradient=grad_first - grad),
                  gradient=dict(iterations=args.iterations, wall_time=g["wall_time"], best=g["best"],
                                curve=best_curve(g["history"])),
                  cmaes=dict(trials=trials, wall_time=b["wall_time"], best=b["best"], curve=best_curve(b["history"])),
                  config=config_to_dict(config), load=os.getloadavg())
    say(f"equal wall time ({g['wall_time']:.0f} s vs {b['wall_time']:.0f} s): gradient best feasible J {best(g):.5g}, "
        f"CMA-ES ({trials} trials) {best(b):.5g}  (load {os.getloadavg()[0]:.2f})")
    write_results(out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
