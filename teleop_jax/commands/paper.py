"""`teleop-jax paper`: every table and figure of the paper, regenerated from our own runs.

Without `--run`, it first runs the pipeline (`demo`'s data, tune, train, verify and sweep stages)
into `OUT/pipeline`; with `--run RUN` it uses a trained run (its dataset from the run's manifest
or `--data`, its `verify.json` if present, the sweep of `--sweep` if given). Writes into `--out`:

* `table2.md/.tex` (test metrics), `table3.md/.tex` (training and inference times),
  `stability.md/.tex` (the paper's stability table), each of our numbers beside the paper's;
* `fig_splits`, `fig_base_predictions`, `fig_meta_predictions`, `fig_baseline` (the modified wave
  channel's response against the targets), `fig_sweep`, as PNG and PDF, plus the closed-loop
  figures of the verification; `README.md` linking all of it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from ..errors import UserError

QUICK_SWEEP = """[sweep]
channels = ["wave", "modified-wave", "modified-wave+pc"]
delays = [0.1, 0.2]
jitter_variances = [0.001]
noise_powers = [0.0, 1.0]
env_stiffness = [0.0]
n_inputs = 2
force = "random-mixture:amplitude=100"
duration = 2.0
dt = 0.001
"""


def add_parser(sub) -> None:
    p = sub.add_parser("paper", help="regenerate the paper's tables and figures from our own runs",
                       description=__doc__.splitlines()[0])
    p.add_argument("--out", default="paper/out", help="output folder (default paper/out)")
    p.add_argument("--run", default=None, metavar="RUN", help="a trained run folder (default: run the pipeline)")
    p.add_argument("--data", default=None, metavar="PATH.h5", help="the run's dataset (default: the run's own)")
    p.add_argument("--sweep", default=None, metavar="DIR", help="a sweep folder (with --run)")
    p.add_argument("--quick", action="store_true", help="tiny pipeline (seconds to a minute), for tests")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def _pipeline(args, out: Path) -> tuple[Path, Path, Path]:
    """Runs demo's learning and sweep stages into out/pipeline; (run, dataset, sweep folder)."""
    from . import demo

    root = out / "pipeline"
    sweep_config = None
    if args.quick:
        sweep_config = root / "sweep-quick.toml"
        root.mkdir(parents=True, exist_ok=True)
        sweep_config.write_text(QUICK_SWEEP)
    ns = argparse.Namespace(out=str(root), duration=1.0, seed=args.seed, stages="data,tune,train,verify,sweep",
                            tune_trials=1 if args.quick else 3, learn_preset="tiny" if args.quick else "small",
                            data_set=["duration=1.0", "window=20", "stride=10"] if args.quick else [],
                            sweep_config=str(sweep_config) if sweep_config else None, fresh=False)
    demo.run(ns)
    return root / "run", root / "data" / "small.h5", root / "sweep"


def _predictions(run_dir: Path, data_path: Path | None):
    """Test-split targets, base-learner and stacked predictions, wave-channel outputs, in newtons.
    The dataset is the run's own (as its manifest records it) unless `data_path` is given."""
    from ..ensemble import run as runlib
    from ..ensemble.stacking import predict_stack

    stack, info, _, stored = runlib.read_run(run_dir)
    data_path = Path(data_path or info["dataset"]["path"])
    if not data_path.is_file():
        raise UserError(f"dataset {data_path} not found; pass --data")
    ds, prep = runlib.load_data(data_path, info["dataset"]["window"], info["dataset"]["stride"])
    if ds.meta.get("content_hash") != info["dataset"]["content_hash"]:
        raise UserError(f"{data_path} is not the dataset {run_dir} was trained on (content hash differs)")
    scalers = runlib.Scalers(**info["scalers"])
    test = runlib.split(ds, prep, "test", scalers)
    pred, feats = predict_stack(stack, test.X, t=test.t, return_base=True)
    phys = lambda z: z * scalers.out_scale + scalers.out_mean  # noqa: E731
    base = {name: phys(feats[:, 2 * j:2 * j + 2]) for j, name in enumerate(stack.learner_names)}
    return dict(t=test.t, target=test.y_phys, stack=phys(pred), base=base, wave=test.y_wave, stored=stored, ds=ds, data=data_path,
                prep=prep)


def _split_figure(ds, stem: str) -> list[str]:
    """The paper's dataset-split figure (train, test, the folds, the validation slice)."""
    from .. import publish
    from ..data.windows import band_bounds
    from ..plotting.data import plot_splits

    c = ds.config
    inputs, targets, names_in, names_out = ds.learning_arrays()
    bands = band_bounds(c.n_trajectories * c.n_records, c.test_fraction, c.validation_fraction, c.n_folds)
    fig = plot_splits(inputs, targets, bands, c.sample_time, None, names_in, names_out,
                      title=f"dataset splits: {c.n_trajectories} trajectories x {c.duration:g} s")
    return publish.save_figure(fig, stem)


def _paper_stability(verify: dict) -> dict:
    """The paper's stability numbers out of a verify.json (`paper_metrics`), or {} when absent."""
    p = verify.get("paper_metrics")
    if not p:
        return {}
    lip, ratio = p["lipschitz_estimate"], p["passivity_ratio"]
    return {"lipschitz_mean": lip["avg"], "lipschitz_N1": lip["N1"], "lipschitz_M2": lip["M2"],
            "passivity_ratio": ratio["value"], "n_test": ratio["n_samples"]}


def run(args) -> int:
    from .. import publish
    from ..io.atomic import write_text
    from ..io.jsonfile import read_json
    from ..sweep import SweepConfig
    from .sweep import _plot as plot_sweep

    start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.run is None:
        if args.data or args.sweep:
            raise UserError("--data and --sweep go with --run")
        run_dir, data_path, sweep_dir = _pipeline(args, out)
    else:
        run_dir = Path(args.run)
        data_path = Path(args.data) if args.data else None
        sweep_dir = Path(args.sweep) if args.sweep else None

    say = lambda m: print(f"[paper] {m}", file=sys.stderr, flush=True)  # noqa: E731
    p = _predictions(run_dir, data_path)
    data_path = p["data"]
    say(f"run {run_dir}, dataset {data_path}")
    stored = p["stored"]
    written = {}

    def tables(name, pair):
        write_text(out / f"{name}.md", pair[0])
        write_text(out / f"{name}.tex", pair[1])
        written[name] = [f"{name}.md", f"{name}.tex"]

    tables("table2", publish.table2(stored["test"]["metrics"]))
    inference = dict(stored["test"]["inference_s"])
    tables("table3", publish.table3(stored["train_s"], inference))
    verify_path = run_dir / "verify.json"
    verify = read_json(verify_path) if verify_path.is_file() else {}
    stability = _paper_stability(verify)
    tables("stability", publish.stability_table(stability))

    say("figures")
    stem = lambda n: str(out / n)  # noqa: E731
    names = lambda paths: [Path(x).name for x in paths]  # noqa: E731
    written["fig_splits"] = names(_split_figure(p["ds"], stem("fig_splits")))
    labels = publish.LEARNER_LABELS
    written["fig_base_predictions"] = names(publish.plot_predictions(
        p["t"], p["target"], {labels[n]: v for n, v in p["base"].items()}, stem("fig_base_predictions"),
        "Base learners on the test set (the meta-learner's features)"))
    written["fig_meta_predictions"] = names(publish.plot_predictions(
        p["t"], p["target"], {labels["stack"]: p["stack"]}, stem("fig_meta_predictions"),
        "Meta-learner's final predictions on the test set"))
    written["fig_baseline"] = names(publish.plot_predictions(
        p["t"], p["target"], {"modified wave channel, disturbed": p["wave"]}, stem("fig_baseline"),
        "The modified wave channel's response on the test part against the targets"))
    if sweep_dir is not None and (sweep_dir / "sweep.json").is_file():
        sweep = read_json(sweep_dir / "sweep.json")
        config = SweepConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in sweep["config"].items()})
        plot_sweep(config, sweep["rows"], out, names=("fig_sweep.png", "fig_sweep.pdf"))
        written["fig_sweep"] = ["fig_sweep.png", "fig_sweep.pdf"]
        shutil.copyfile(sweep_dir / "sweep.md", out / "sweep.md")
        written["sweep"] = ["sweep.md"]
    for png in sorted(run_dir.glob("verify*.png")):
        shutil.copyfile(png, out / f"fig_{png.name}")
        written.setdefault("fig_verify", []).append(f"fig_{png.name}")
    if (run_dir / "verify.md").is_file():
        shutil.copyfile(run_dir / "verify.md", out / "verify.md")
        written["verify"] = ["verify.md"]

    total = time.perf_counter() - start
    lines = ["# The paper's tables and figures, from our runs", "",
             f"Run `{run_dir}` (dataset `{data_path}`, {p['target'].shape[0]} test windows). "
             "Percentages are 100 × the metric on z-scored targets, as the paper's read. "
             "The Lipschitz numbers are sampled ratios, so lower bounds; the passivity ratio is sample-wise "
             "non-expansiveness, not passivity (the closed-loop energy in verify.md is).", ""]
    for title, key in (("Table 2: performance comparison", "table2"), ("Table 3: training durations", "table3"),
                       ("Stability and passivity of the meta-model", "stability")):
        lines += [f"## {title}", "", (out / f"{key}.md").read_text(), f"LaTeX: [{key}.tex]({key}.tex)", ""]
    if not stability:
        lines += ["(No verify.json in the run: run `teleop-jax verify RUN` for the stability numbers.)", ""]
    lines += ["## Figures", ""]
    for key, files in written.items():
        if key.startswith("fig_"):
            png = [f for f in files if f.endswith(".png")]
            lines += [f"### {key[4:].replace('_', ' ')}", "", *[f"![{key}]({f})" for f in png],
                      " · ".join(f"[{f}]({f})" for f in files), ""]
    for key in ("sweep", "verify"):
        if key in written:
            lines += [f"[{key}.md]({key}.md)", ""]
    lines += [f"Written in {total:.1f} s."]
    write_text(out / "README.md", "\n".join(lines) + "\n")
    write_text(out / "paper.json", json.dumps({"run": str(run_dir), "data": str(data_path), "files": written,
                                               "stability": stability, "wall_s": total}, indent=2))
    print(f"[paper] wrote {out / 'README.md'} in {total:.1f} s")
    return 0
