"""Benchmark: gradient design vs the paper's gains vs a gradient-free Optuna search at equal wall time.

    .venv/bin/python benchmarks/design.py                      # the issue's size: 1024 conditions × 20 s
    .venv/bin/python benchmarks/design.py --per-env 16 --duration 6 --iterations 10   # a quick run

The baseline (CMA-ES by default) runs until its evaluations have used the gradient run's wall time,
once per seed in `--baseline-seeds`. Prints a summary and writes benchmarks/results/design.json:
the objective of the paper's gains, the best feasible objective of each method, the objective
against rollouts and wall time, each baseline's best at the gradient's wall time and at its
rollouts, and the wall time the gradient method needed to reach each baseline's best objective.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import best_curve  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-env", type=int, default=256, help="conditions per environment (4 environments)")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--iterations", type=int, default=20, help="gradient iterations")
    ap.add_argument("--baseline-seeds", type=int, default=1,
                    help="baseline runs (seeds 0, 1, ...), each for the gradient's wall time")
    ap.add_argument("--chunk", type=int, default=64, help="conditions per environment per gradient chunk")
    ap.add_argument("--decimate", type=int, default=10)
    ap.add_argument("--sampler", default="cmaes", choices=["cmaes", "tpe"])
    ap.add_argument("--block", type=int, default=0, help="SimConfig.block for the rollouts (0: the step loop)")
    ap.add_argument("--tracking", default="exact", choices=["exact", "penalty"],
                    help="steady-state tracking: c1_i solved from the other gains, or a penalised constraint")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "design.json"))
    args = ap.parse_args(argv)

    from teleop_jax.design import DesignProblem, config_from_dict, config_to_dict
    from teleop_jax.design.baseline import run_baseline
    from teleop_jax.design.optimise import GradientDesign
    from teleop_jax.design.report import evaluate_params
    from teleop_jax.sim import paper_params

    table = {
        "problem": {"duration": args.duration, "decimate": args.decimate,
                    "environments": [[0.0, 0.0], [0.0, 0.5], [0.0, 1.0], [0.5, 10.0]],
                    "conditions_per_environment": args.per_env, "chunk": min(args.chunk, args.per_env),
                    "delays": [0.1], "jitter_variances": [0.0, 0.001], "noise_powers": [0.0, 1e-6],
                    "quiet_fraction": 0.3, "seed": 0, "block": args.block},
        "optimiser": {"iterations": args.iterations, "checkpoint_every": 1000},
        "design": {"tracking": args.tracking},
    }
    config = config_from_dict(table)
    t0 = time.perf_counter()
    problem = DesignProblem(config)
    setup = time.perf_counter() - t0
    say = lambda line: print(line, flush=True)
    say(f"{problem.n_conditions} conditions x {args.duration:g} s, dt {config.problem.dt:g} s; setup {setup:.1f} s")

    t0 = time.perf_counter()
    paper = evaluate_params(problem, paper_params())
    paper_wall = time.perf_counter() - t0
    say(f"paper gains: loss {paper['loss']:.5g}, objective {paper['objective']:.5g}, "
        + ("feasible" if paper["feasible"] else "infeasible: " + "; ".join(paper["infeasible_reasons"]))
        + f" ({paper_wall:.1f} s incl. compile)")

    t0 = time.perf_counter()
    problem.value_and_grad(problem.start())        # compile the gradient program (not counted below)
    grad_compile = time.perf_counter() - t0
    say(f"gradient program compiled and run once in {grad_compile:.1f} s (not counted)")
    grad = GradientDesign(problem, progress=say).run()
    bases = [run_baseline(problem, None, args.sampler, seed, progress=say, wall_budget=grad["wall_time"])
             for seed in range(args.baseline_seeds)]

    def best_by(curve, key, limit):
        """Best feasible objective among the rows with `key` <= limit (inf: none feasible yet)."""
        return min((r["best_feasible"] for r in curve if r[key] <= limit), default=float("inf"))

    def first_reaching(curve, target, key):
        return next((r[key] for r in curve if r["best_feasible"] <= target), None)

    def step_check(best):
        """A 100 N step from t = 0.5 s, 20 s at the nominal delay: final x_m, x_s in free space, and the
        status in every environment of the problem (the issue's check of the designed gains)."""
        if best is None:
            return None
        import jax
        from teleop_jax.signals import forces, make_drive
        from teleop_jax.sim import SimConfig, simulate

        params = problem.params(np.asarray(best["u"], np.float32))
        n = 20_000
        force = forces.step(jax.numpy.arange(n) * 1e-3, 100.0, 0.5)[None]
        drive = make_drive(jax.random.PRNGKey(0), force, 1e-3, delay=0.1)
        cfg = SimConfig(n_steps=n, max_delay=0.5, record=("x_m", "x_s"))
        out = {}
        for be, ke in config.problem.environments:
            rec, status = simulate(params.replace(env_damping=be, env_stiffness=ke), drive, cfg)
            x_m, x_s = float(rec["x_m"][0, -1]), float(rec["x_s"][0, -1])
            out[f"B_e={be:g}, K_e={ke:g}"] = dict(x_m=x_m, x_s=x_s, status=int(status[0]),
                                                  relative_mismatch=abs(x_m - x_s) / max(abs(x_m), 1e-12))
        return out

    g_curve = best_curve(grad["history"])
    baselines = []
    for seed, base in enumerate(bases):
        curve = best_curve(base["history"])
        target = base["best"]["objective"] if base["best"] else None
        baselines.append(dict(
            seed=seed, trials=base["trials"], best=base["best"], rollouts=base["rollouts"],
            wall_time=base["wall_time"], curve=curve,
            best_at_gradient_rollouts=best_by(curve, "rollouts", grad["rollouts"]),
            gradient_best_at_baseline_wall_time=best_by(g_curve, "wall_time", base["wall_time"]),
            gradient_wall_time_to_reach_best=None if target is None else first_reaching(g_curve, target, "wall_time"),
            gradient_rollouts_to_reach_best=None if target is None else first_reaching(g_curve, target, "rollouts")))
    result = dict(
        machine=dict(platform=platform.platform(), cpus=os.cpu_count(), python=platform.python_version()),
        size=dict(conditions=problem.n_conditions, duration_s=args.duration, dt=config.problem.dt,
                  decimate=args.decimate, iterations=args.iterations, sampler=args.sampler),
        config=config_to_dict(config),
        paper=dict(loss=paper["loss"], objective=paper["objective"], feasible=paper["feasible"],
                   infeasible_reasons=paper["infeasible_reasons"]),
        compile_s=dict(forward_and_paper=paper_wall, gradient=grad_compile),
        gradient=dict(best=grad["best"], rollouts=grad["rollouts"], wall_time=grad["wall_time"], curve=g_curve),
        baselines=baselines,
        step_100N=dict(gradient=step_check(grad["best"]), baseline=step_check(bases[0]["best"])),
        load=os.getloadavg(),
    )
    out = Path(args.out)
    from teleop_jax.io.atomic import write_text

    out.parent.mkdir(parents=True, exist_ok=True)
    write_text(out, json.dumps(result, indent=1, default=float))
    gb = grad["best"]
    objective = lambda best: best["objective"] if best else float("nan")
    say("")
    say(f"paper gains      objective {paper['objective']:.5g}  {'feasible' if paper['feasible'] else 'INFEASIBLE'}")
    say(f"gradient design  best feasible {objective(gb):.5g}  {grad['rollouts']} rollouts  {grad['wall_time']:.1f} s")
    for b in baselines:
        reach = b["gradient_wall_time_to_reach_best"]
        say(f"{args.sampler} seed {b['seed']}   best feasible {objective(b['best']):.5g}  {b['trials']} trials  "
            f"{b['wall_time']:.1f} s (found at {b['best']['wall_time'] if b['best'] else float('nan'):.1f} s; "
            f"{b['best_at_gradient_rollouts']:.5g} at the gradient's rollouts); the gradient reaches it "
            + ("never" if reach is None else f"at {reach:.1f} s"))
    for who in ("gradient", "baseline"):
        check = result["step_100N"][who]
        if check:
            say(f"{who}: 100 N step, 20 s: " + "; ".join(f"{k}: x_m {v['x_m']:.4g} m, x_s {v['x_s']:.4g} m, "
                                                          f"{'ok' if v['status'] < 0 else 'diverged'}" for k, v in check.items()))
    say(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
