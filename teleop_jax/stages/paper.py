"""Stage `paper`: the paper's tables and figures regenerated from a run (and a sweep), beside the paper's."""

from __future__ import annotations

import time
from pathlib import Path

from .. import recipes
from ..errors import UserError
from ..io.atomic import check_output, copy_file, write_text
from ..io.files import read_text
from ..io.jsonfile import read_json, write_json
from ..progress import printer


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


def _paper_stability(verify_result: dict) -> dict:
    """The paper's stability numbers out of a verify.json (`paper_metrics`), or {} when absent."""
    p = verify_result.get("paper_metrics")
    if not p:
        return {}
    lip, ratio = p["lipschitz_estimate"], p["passivity_ratio"]
    return {"lipschitz_mean": lip["avg"], "lipschitz_N1": lip["N1"], "lipschitz_M2": lip["M2"],
            "passivity_ratio": ratio["value"], "n_test": ratio["n_samples"]}


def paper(run_dir, out, *, data=None, sweep_dir=None, overwrite: bool = False, quiet: bool = False) -> dict:
    """The paper's tables and figures from a trained run (and a sweep folder), each of our numbers
    beside the paper's, into `out` (README.md links all of it; paper.json lists it). The inputs are
    read and checked before `out` is created, so a broken run leaves no folder behind."""
    from .. import publish
    from ..plotting.sweep import plot_sweep

    start = time.perf_counter()
    out = Path(out)
    check_output(out / "paper.json", overwrite=overwrite, what="paper output")
    run_dir = Path(run_dir)
    say = printer(quiet, "[paper] ")
    if sweep_dir is not None and not (Path(sweep_dir) / "sweep.json").is_file():
        raise UserError(f"--sweep {sweep_dir}: no sweep.json there (not a folder of `teleop-jax sweep`)")
    recipe = recipes.of_run(run_dir)
    p = recipe.predictions(run_dir, Path(data) if data else None)
    sweep = None if sweep_dir is None else read_json(Path(sweep_dir) / "sweep.json")
    verify_path = run_dir / "verify.json"
    verify_result = read_json(verify_path) if verify_path.is_file() else {}
    data_path = p["data"]
    say(f"run {run_dir}, dataset {data_path}")
    stored = p["stored"]
    written = {}

    def tables(name, pair):
        write_text(out / f"{name}.md", pair[0])
        write_text(out / f"{name}.tex", pair[1])
        written[name] = [f"{name}.md", f"{name}.tex"]

    tables("table2", publish.table2(stored["test"]["metrics"], recipe.network_causal))
    tables("table3", publish.table3(*recipe.times(stored), recipe.network_causal))
    stability = _paper_stability(verify_result)
    tables("stability", publish.stability_table(stability))

    say("figures")
    stem = lambda n: str(out / n)  # noqa: E731
    names = lambda paths: [Path(x).name for x in paths]  # noqa: E731
    written["fig_splits"] = names(_split_figure(p["ds"], stem("fig_splits")))
    labels = recipe.learner_labels
    written["fig_base_predictions"] = names(publish.plot_predictions(
        p["t"], p["target"], {labels[n]: v for n, v in p["base"].items()}, stem("fig_base_predictions"),
        "Base learners on the test set (the meta-learner's features)"))
    written["fig_meta_predictions"] = names(publish.plot_predictions(
        p["t"], p["target"], {labels["stack"]: p["stack"]}, stem("fig_meta_predictions"),
        recipe.stack_title))
    written["fig_baseline"] = names(publish.plot_predictions(
        p["t"], p["target"], {"modified wave channel, disturbed": p["wave"]}, stem("fig_baseline"),
        "The modified wave channel's response on the test part against the targets"))
    if sweep is not None:
        c = sweep["config"]
        plot_sweep(sweep["rows"], [out / "fig_sweep.png", out / "fig_sweep.pdf"],
                   title=f"{c['n_inputs']} operator inputs ({c['force']}) of {c['duration']:g} s per condition")
        written["fig_sweep"] = ["fig_sweep.png", "fig_sweep.pdf"]
        copy_file(Path(sweep_dir) / "sweep.md", out / "sweep.md")
        written["sweep"] = ["sweep.md"]
    renamed = {}
    for png in sorted(run_dir.glob("verify*.png")):
        copy_file(png, out / f"fig_{png.name}")
        written.setdefault("fig_verify", []).append(f"fig_{png.name}")
        renamed[png.name] = f"fig_{png.name}"
    if verify_result:
        # verify.md again, from verify.json, naming the figures as they are called here
        write_text(out / "verify.md", recipe.verify_markdown(verify_result, figure_names=renamed))
        written["verify"] = ["verify.md"]
        board = verify_result.get("closed_loop", {}).get("leaderboard")
        if board:                    # the one table: every channel against the modified wave channel
            from ..verify.leaderboard import markdown as leaderboard_markdown

            write_text(out / "leaderboard.md", "\n".join(leaderboard_markdown(board)))
            written["leaderboard"] = ["leaderboard.md"]

    total = time.perf_counter() - start
    lines = ["# The paper's tables and figures, from our runs", "",
             f"Run `{run_dir}` ({recipe.description}; "
             f"dataset `{data_path}`, {p['target'].shape[0]} test samples). "
             "Percentages are 100 × the metric on z-scored targets, as the paper's read. "
             "The Lipschitz numbers are sampled ratios, so lower bounds; the passivity ratio is sample-wise "
             "non-expansiveness, not passivity (the closed-loop energy in verify.md is).", ""]
    for title, key in (("Table 2: performance comparison", "table2"), ("Table 3: training durations", "table3"),
                       ("Stability and passivity of the meta-model", "stability")):
        lines += [f"## {title}", "", read_text(out / f"{key}.md"), f"LaTeX: [{key}.tex]({key}.tex)", ""]
    if not stability:
        lines += ["(No verify.json in the run: run `teleop-jax verify RUN` for the stability numbers.)", ""]
    lines += ["## Figures", ""]
    for key, files in written.items():
        if key.startswith("fig_"):
            png = [f for f in files if f.endswith(".png")]
            lines += [f"### {key[4:].replace('_', ' ')}", "", *[f"![{key}]({f})" for f in png],
                      " · ".join(f"[{f}]({f})" for f in files), ""]
    for key in ("leaderboard", "sweep", "verify"):
        if key in written:
            lines += [f"[{key}.md]({key}.md)", ""]
    lines += [f"Written in {total:.1f} s."]
    write_text(out / "README.md", "\n".join(lines) + "\n")
    body = {"run": str(run_dir), "data": str(data_path), "files": written, "stability": stability, "wall_s": total}
    write_json(out / "paper.json", body)
    return body
