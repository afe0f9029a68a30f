"""`teleop-jax design`: gradient-based controller design through the differentiable simulator."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from ..errors import UserError
from ..io.atomic import check_output, write_text
from ..io.files import make_dirs
from ..io.jsonfile import write_json


# the command's line in `teleop-jax --help`
HELP = "design the four-channel gains by gradient descent through the simulator"


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "design", help=HELP,
        description="Optimise the controller gains (C1..C6 with their PI parts, b, optionally the local "
                    "controllers) for transparency over a batch of delay / noise / environment conditions, "
                    "subject to passivity, stability and gain bounds. Writes DIR/params.toml (a preset for "
                    "`simulate --preset`) only when the design is feasible, plus a report.")
    parser.add_argument("--config", help="design configuration (TOML); default: built-in defaults")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--iterations", type=int, help="override optimiser.iterations")
    parser.add_argument("--baseline", action="store_true",
                        help="also run the gradient-free Optuna baseline "
                             "(baseline.trials; 0: for the gradient run's wall time)")
    parser.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint and start over")
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(func=run)


def _write_json(path: Path, data) -> None:
    write_json(path, data, indent=1, sort_keys=False)


def run(args) -> int:
    # before anything is imported or compiled: a design resumes its own folder, so it may exist
    out = check_output(args.out, overwrite=True, folder=True, what="--out")
    if args.iterations is not None and args.iterations < 1:
        raise UserError(f"--iterations must be >= 1, got {args.iterations} (with none there is no design to write)")
    say = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    say("design: loading JAX and compiling the rollouts (the first lines take a while) ...")

    from ..design import DesignProblem, config_to_dict, load_config
    from ..design.baseline import run_baseline
    from ..design.optimise import GradientDesign
    from ..design.report import evaluate_params, responses
    from ..sim import params_to_toml

    config = load_config(args.config)
    if args.iterations is not None:
        config = dataclasses.replace(config, optimiser=dataclasses.replace(config.optimiser, iterations=args.iterations))
    make_dirs(out)

    problem = DesignProblem(config)
    say(f"design: {problem.n_conditions} conditions x {config.problem.duration:g} s, "
        f"{len(problem.chunks)} chunk(s); designing {', '.join(problem.space.names)}")
    start_summary = evaluate_params(problem, problem.base)
    say(f"start ({config.problem.preset}): loss {start_summary['loss']:.5g}, "
        + ("feasible" if start_summary["feasible"] else "infeasible: " + "; ".join(start_summary["infeasible_reasons"])))

    design = GradientDesign(problem, checkpoint=out / "checkpoint.json", progress=say)
    if design.load_or_init(fresh=args.fresh):
        say(f"resuming from {out / 'checkpoint.json'} at iteration {design.state['iteration']}")
    state = design.run()

    baseline = None
    if args.baseline:
        # trials = 0: as much evaluation time as the gradient run took (equal wall time)
        trials = config.baseline.trials or None
        baseline = run_baseline(problem, trials, config.baseline.sampler, config.baseline.seed, progress=say,
                                wall_budget=None if trials else state["wall_time"])

    best = state["best"]
    report = dict(config=config_to_dict(config), start=start_summary, conditions=problem.info,
                  gradient=dict(iterations=state["iteration"], rollouts=state["rollouts"],
                                wall_time=state["wall_time"], stop_reason=state["stop_reason"], best=best),
                  baseline=None if baseline is None else {k: v for k, v in baseline.items() if k != "history"},
                  feasible=best is not None)
    designs = {"start": problem.base}
    if best is not None:
        designed = problem.params(best["u"])
        final = evaluate_params(problem, designed)
        report["design"] = final
        designs["designed"] = designed
        write_text(out / "params.toml", params_to_toml(designed.replace(env_damping=0.0, env_stiffness=0.0)))
    if baseline is not None and baseline["best"] is not None:
        # The gradient-free search's best feasible design, for comparison (params.toml stays the
        # gradient design's).
        write_text(out / "baseline-params.toml", params_to_toml(
            problem.params(baseline["best"]["u"]).replace(env_damping=0.0, env_stiffness=0.0)))
    _write_json(out / "history.json", dict(gradient=state["history"],
                                           baseline=None if baseline is None else baseline["history"]))
    _write_json(out / "report.json", report)
    if not args.no_plots:
        from ..plotting.design import plot_history, plot_responses

        histories = {config.optimiser.method: state["history"]}
        if baseline is not None:
            histories[baseline["sampler"]] = baseline["history"]
        plot_history(histories, out / "history.png")
        plot_responses(responses(problem, designs), out / "responses.png")
    write_text(out / "report.md", _markdown(report))
    if best is None:
        print(f"teleop-jax design: no feasible design found in {state['iteration']} iterations; "
              f"see {out / 'report.md'} (no params.toml written)", file=sys.stderr)
        return 1
    print(f"feasible design: objective {best['objective']:.5g} (start: "
          f"{'%.5g' % start_summary['objective'] if start_summary['feasible'] else 'infeasible'}); "
          f"wrote {out / 'params.toml'}")
    return 0


def _fmt(x) -> str:
    return f"{x:.5g}" if isinstance(x, float) else str(x)


COLUMNS = [
    "Columns (`teleop_jax.design.problem` has the formulas): **objective** J, the transparency the design "
    "lowers: the weighted sum (the config's weights) of the terms position, force, impedance and steady_state "
    "(dimensionless; NaN if a rollout diverged); **loss** J plus the penalties of violated constraints, what the "
    "optimiser minimises; **position_nmse** / **force_nmse** the mean over conditions of log(1 + NMSE) of "
    "x_m − x_s and F_h − F_e; **impedance** the distance of the transmitted impedance from the environment's; "
    "**steady_state** log(1 + squared relative steady-state position error); **diverged** rollouts that "
    "diverged. Margins, >= 0 where feasible: **passivity_margin** [J] min_t E(t) plus its tolerance on the worst "
    "rollout; **decay_rate** [1/s] the slowest decay once the force stops, **decay_margin** [1/s] its excess over "
    "the required rate; **steady_state_margin** the tolerance less the relative steady-state error; "
    "**bound_margin** the smallest distance of a designed parameter from its bounds, in its units (0: at a bound).",
]


def _markdown(report: dict) -> str:
    lines = ["# teleop-jax design report", ""]
    rows = [("start", report["start"])]
    if "design" in report:
        rows.append(("designed", report["design"]))
    keys = ["feasible", "objective", "loss", "position_nmse", "force_nmse", "impedance", "steady_state", "diverged",
            "passivity_margin", "decay_rate", "decay_margin", "steady_state_margin", "bound_margin"]
    lines += ["| design | " + " | ".join(keys) + " |", "|" + " --- |" * (len(keys) + 1)]
    for name, s in rows:
        lines.append(f"| {name} | " + " | ".join(_fmt(s[k]) for k in keys) + " |")
    lines += ["", *COLUMNS, ""]
    if not report["start"]["feasible"]:
        lines.append("Start is infeasible: " + "; ".join(report["start"]["infeasible_reasons"]) + ".")
    g = report["gradient"]
    lines += ["", f"Gradient design: {g['iterations']} iterations (a gradient and a line search of forward "
              f"evaluations each), {g['rollouts']} rollouts, {g['wall_time']:.1f} s"
              + (f"; {g['stop_reason']}." if g["stop_reason"] else ".")]
    if report["baseline"]:
        b = report["baseline"]
        bb = b["best"]
        lines.append(f"Baseline ({b['sampler']}): {b['trials']} trials, {b['rollouts']} rollouts, {b['wall_time']:.1f} s; "
                     + (f"best feasible objective {bb['objective']:.5g} at {bb['rollouts']} rollouts." if bb else "no feasible trial."))
    if "design" in report:
        lines += ["", "## Designed parameters", "", "| name | start | designed |", "| --- | --- | --- |"]
        for name, value in report["design"]["params"].items():
            lines.append(f"| {name} | {report['start']['params'][name]:.6g} | {value:.6g} |")
    else:
        lines += ["", "**No feasible design was found; no params.toml was written.**"]
    lines += ["", "Figures: history.png (objective vs rollouts and wall time), responses.png (before / after)."]
    return "\n".join(lines) + "\n"
