"""`teleop-jax predict`: reload a run folder and score its stack on a dataset's test split."""

from __future__ import annotations

import sys

from ..errors import UserError
from ..io.atomic import check_output
from ..io.jsonfile import read_json, to_jsonable


# the command's line in `teleop-jax --help`
HELP = "reload a training run and score it on a dataset's test split"


def add_parser(sub) -> None:
    p = sub.add_parser("predict", help=HELP,
                       description="Reload the models of a `teleop-jax train` run folder (no code is executed "
                                   "from it), rebuild the test windows with the run's window, stride and scalers, "
                                   "and score the stack, its base learners and the baselines. On the run's own "
                                   "dataset the metrics equal the stored ones exactly.")
    p.add_argument("run_dir", metavar="RUN", help="run folder written by `teleop-jax train`")
    p.add_argument("--data", required=True, metavar="PATH.h5", help="dataset (normally the run's own)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the scores as JSON")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)


def _diff(a, b, path=""):
    """Paths where nested dicts a and b differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{path}.{k}" if path else k)
        return out
    return [] if a == b else [path]


def run(args) -> int:
    from ..recipes import of_run

    if args.json:                                   # before the scoring, not after it
        check_output(args.json, overwrite=args.overwrite, what="--json")
    return run_causal(args) if of_run(args.run_dir).name == "causal" else run_paper(args)


def _report(args, same_data: bool, metrics: dict, stored: dict, payload: dict, line: str) -> int:
    """Compare with the stored metrics, write --json, print; an unreproduced run is an error."""
    expected = stored.get("test", {}).get("metrics")
    differ = _diff(metrics, expected) if expected is not None else ["(no stored metrics)"]
    if args.json:
        from ..io.jsonfile import write_json

        write_json(args.json, {"same_dataset": same_data, "reproduced": not differ, **payload})
    if not args.quiet:
        print(line)
        if not same_data:
            print(f"note: {args.data} is not the run's dataset (content hash differs); scores are new",
                  file=sys.stderr)
        elif differ:
            print(f"warning: {len(differ)} metric(s) differ from the run's metrics.json, e.g. {differ[0]}",
                  file=sys.stderr)
        else:
            print("reproduced: every test metric equals the run's metrics.json exactly")
    if same_data and differ:
        raise UserError(f"the test metrics of {args.run_dir} were not reproduced ({len(differ)} differ, "
                        f"e.g. {differ[0]})")
    return 0


def run_causal(args) -> int:
    from ..ensemble import run as runlib
    from ..learned import run as causal
    from ..learned.data import causal_data

    channel, manifest = causal.load(args.run_dir, prune=False)
    stored = read_json(f"{args.run_dir}/{causal.METRICS_JSON}")
    info = manifest["dataset"]
    ds, prep = runlib.load_data(args.data, info["window"], info["stride"])
    same_data = ds.meta["content_hash"] == info["content_hash"]
    data = causal_data(ds, prep, manifest["config"]["n_folds"])
    report = causal.score(channel, data, prep.target_scaler)
    metrics = to_jsonable(report["metrics"])
    m = metrics
    r2 = lambda k: "/".join(f"{m[k]['standardised'][o]['r2']:.6f}" for o in ("N1", "M2"))  # noqa: E731
    line = (f"test ({report['n_steps']} steps) R² (N1/M2): stack {r2('stack')}, linear {r2('linear')}, "
            f"analytic part {r2('analytic')}, wave channel {r2('wave')} (network-causal run)")
    breakdown = report["error_breakdown"]
    for out, conditions in breakdown.items():
        line += f"\n{out}: " + "; ".join(
            f"{condition} steps ({100 * e['fraction']:.1f} %) carry {100 * e['models']['stack']['error_share']:.1f} % "
            f"of the stack's squared error (R² {100 * e['models']['stack']['r2_as_other_steps']:.3f} % if they erred "
            "like the others)" for condition, e in conditions.items())
    return _report(args, same_data, metrics, stored,
                   {"metrics": metrics, "n_steps": report["n_steps"], "error_breakdown": breakdown}, line)


def run_paper(args) -> int:
    from ..ensemble import run as runlib

    stack, info, ridge, stored = runlib.read_run(args.run_dir)
    ds, prep = runlib.load_data(args.data, info["dataset"]["window"], info["dataset"]["stride"])
    same_data = ds.meta["content_hash"] == info["dataset"]["content_hash"]
    scalers = runlib.Scalers(**info["scalers"])
    test = runlib.split(ds, prep, "test", scalers)
    report = runlib.score(stack, test, scalers, ridge)
    metrics = to_jsonable(runlib.metrics_only(report))
    m = metrics
    r2 = lambda k: "/".join(f"{m[k]['standardised'][o]['r2']:.6f}" for o in runlib.OUTPUT_NAMES)  # noqa: E731
    line = (f"test ({report['n_rows']} windows) R² (N1/M2): stack {r2('stack')}, "
            + ", ".join(f"{n} {r2(n)}" for n in stack.learner_names)
            + f", ridge {r2('ridge_baseline')}, wave channel {r2('wave_baseline')}; "
            f"stacked inference {1e3 * report['inference_per_window_s']:.4f} ms per window "
            "(paper recipe: not network-causal)")
    return _report(args, same_data, metrics, stored, {"test": to_jsonable(report)}, line)
