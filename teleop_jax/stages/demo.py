"""Stage `demo`: the whole pipeline on the embedded small default, one folder and one report; and the
paper command's pipeline."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..errors import UserError
from ..io.atomic import check_output, write_text
from ..io.files import remove
from ..io.jsonfile import read_json, write_json
from ..progress import printer
from . import STAGES
from .data import generate_data
from .paper import paper
from .responses import responses, responses_done
from .sweep import sweep
from .train import train
from .tune import tune
from .verify import verify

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
QUICK_DATA = {"n_trajectories": "8", "duration": "1.0", "window": "20", "stride": "10"}

# The demo's dataset: the small preset with more of it. The causal recipe learns what the noise
# does to the loop, and 8 trajectories × 2 s (160 noise draws) are too few to generalise from.
DEMO_DATA = {"n_trajectories": 16, "duration": 4.0}


def _demo_deploy(learn_preset: str):
    """The recipe of `configs/deploy.toml` at the demo's size (fewer fine-tuning steps, a smaller
    selection); at the tests' `tiny` learners, a token one that runs every step."""
    from ..deploy import DeploySettings, Selection

    base = DeploySettings()
    if learn_preset == "tiny":
        return DeploySettings(pass_time=base.pass_time, selection=Selection(factors=(0.0, 1.0), rollouts=2, duration=0.5),
                              finetune=dict(base.finetune, iterations=1, batch=2, horizon=0.3, eval_rollouts=2))
    # 10 fine-tuning steps: each costs ~7 s at this size, and 20 took the demo past 10 minutes on 2
    # cores (656 s idle) for a held-out loss 0.7 % lower
    return DeploySettings(pass_time=base.pass_time, finetune=dict(base.finetune, iterations=10, eval_rollouts=8),
                          selection=Selection(rollouts=16, duration=10.0))


DEMO_VERIFY = {"small": (32, 10.0)}      # closed-loop rollouts × s of the demo's verify (else verify --quick's)


def paper_pipeline(out, *, quick: bool = False, seed: int = 0, quiet: bool = False) -> tuple[Path, Path, Path]:
    """The demo's learning and sweep stages into ``out/pipeline`` (finished stages kept): (run, dataset,
    sweep folder). `quick`: tiny sizes (about a minute)."""
    root = Path(out) / "pipeline"
    sweep_config = None
    if quick:
        sweep_config = root / "sweep-quick.toml"
        write_text(sweep_config, QUICK_SWEEP)
    demo(root, stages=("data", "tune", "train", "verify", "sweep"), duration=1.0, seed=seed,
         tune_trials=1 if quick else 3, learn_preset="tiny" if quick else "small",
         data_overrides=QUICK_DATA if quick else {}, sweep_config=sweep_config, quiet=quiet)
    return root / "run", root / "data" / "small.h5", root / "sweep"


REPORTS = {  # stage: (its report in the run folder, what it holds)
    "responses": ("responses/report.md", "ideal vs disturbed closed-loop responses, paper preset"),
    "data": ("data/report.md", "the dataset (HDF5): its summary, split figure and overlay"),
    "tune": ("tune/best.json", "best parameters of the causal CNN-LSTM member from a short Optuna study"),
    "train": ("run/metrics.md", "test metrics of the network-causal channel, its members and the baselines"),
    "verify": ("run/verify.md", "Lipschitz and passivity evidence, closed loop with the learned channel"),
    "sweep": ("sweep/sweep.md", "delay / noise sweep of the built-in channels"),
    "paper": ("paper/README.md", "the paper's tables and figures from this run, beside the paper's"),
}

# sweeps/small.toml's values: SweepConfig's defaults with 10 s rollouts (for an install without the
# source tree's sweeps/ folder).
SMALL_SWEEP = "[sweep]\nduration = 10.0\n"


def _sweep_config(sweep_config, out: Path) -> Path:
    """The given sweep config, else the shipped sweeps/small.toml when it is here (a source
    checkout), else the same values written into the run folder."""
    if sweep_config:
        return Path(sweep_config)
    shipped = Path(__file__).resolve().parents[1] / "sweeps" / "small.toml"
    if shipped.is_file():
        return shipped
    path = out / "sweep-small.toml"
    write_text(path, SMALL_SWEEP)
    return path


def _fit_intervals(run_dir: Path) -> list[str]:
    """The fit's offline test table with each R²'s 95 % interval (`learned.run.score`), when the
    run's metrics.json holds them."""
    from ..io.jsonfile import read_json

    try:
        result = read_json(run_dir / "metrics.json") if (run_dir / "metrics.json").is_file() else None
    except UserError:
        return []
    test = (result or {}).get("test", {})
    m, boot = test.get("metrics", {}), test.get("bootstrap")
    if not boot:
        return []
    from ..learned.run import LABELS, MODELS

    cell = lambda name, out: (f"{100 * m[name]['standardised'][out]['r2']:.2f} % "  # noqa: E731
                              f"[{100 * m[name]['r2_ci95'][out][0]:.2f}, {100 * m[name]['r2_ci95'][out][1]:.2f}]")
    rows = [f"| {LABELS.get(name, name)} | {cell(name, 'N1')} | {cell(name, 'M2')} |"
            for name in MODELS if name in m and "r2_ci95" in m[name] and name != "local"]
    return [f"Offline test R² [95 % interval] of the fit, before its deployment ({test['n_steps']} scored test "
            f"steps; moving-block bootstrap, blocks of about {boot['block_s']:g} s, {boot['resamples']} resamples):",
            "", "| model | R² N1 | R² M2 |", "|---|---|---|", *rows, ""]


def _headline(run_dir: Path) -> list[str]:
    """The demo's result first: the deployed channel against the modified wave channel and the best
    analytic channel, offline (deploy.json) and in closed loop (verify's leaderboard)."""
    lines = []
    try:
        deployment = read_json(run_dir / "deploy.json") if (run_dir / "deploy.json").is_file() else None
        verified = read_json(run_dir / "verify.json") if (run_dir / "verify.json").is_file() else None
    except UserError:
        return lines
    if deployment:
        from ..deploy import describe

        off = deployment["offline"]
        r2 = lambda k: f"N1 {100 * off[k]['N1']:.2f} %, M2 {100 * off[k]['M2']:.2f} %" if k in off else "–"  # noqa: E731
        lines += [f"**Deployed channel**: {describe(deployment)}.", "",
                  f"Offline test R²: deployed {r2('stack')}; its analytic part {r2('analytic')}; the wave channel "
                  f"{r2('wave')}.", ""]
    lines += _fit_intervals(run_dir)
    board = (verified or {}).get("closed_loop", {}).get("leaderboard") or []
    shown = [e for e in board if e["channel"] in ("deployed", "modified-wave+pc")
             or e["channel"].startswith("observed-wave") and e["channel"].endswith("+pc")]
    if shown:
        sizes = verified["closed_loop"]["sizes"]
        size = "; ".join(f"{v['rollouts']} rollouts × {v['duration_s']:g} s" for v in sizes.values())
        cell = lambda x: "–" if x["ratio"] is None else f"{x['ratio']:.3f} [{x['low']:.3f}, {x['high']:.3f}]"  # noqa: E731
        lines += [f"Closed loop on held-out operator forces ({size}), position tracking RMS relative to the "
                  "modified wave channel on the same rollouts (paired 95 % interval; below 1 is better):", "",
                  "| condition | channel | position ratio | passive |", "|---|---|---|---|"]
        lines += [f"| {e['condition']} | {e['channel']} | {cell(e['position'])} | {100 * e['share_passive']:.0f} % |"
                  for e in shown]
        lines += ["", "Every channel of the comparison: [run/verify.md](run/verify.md) (the leaderboard).", ""]
    return lines


def demo(out, *, stages=STAGES, duration: float = 20.0, seed: int = 0, tune_trials: int = 2,
         learn_preset: str = "small", data_overrides: dict | None = None, sweep_config=None, fresh: bool = False,
         quiet: bool = False, deploy=None) -> dict:
    """The whole pipeline on the small preset, each stage in a subfolder of `out`, and `report.md`
    linking each stage's report. A stage whose output is complete (for the responses: of the same
    duration and seed) is kept, so a killed demo rerun resumes; `fresh` redoes all. `deploy`: the
    run's deploy settings (default `_demo_deploy(learn_preset)`; "off": the fit alone)."""
    from ..data.config import config_from_dict, preset

    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        raise UserError(f"unknown stage(s) {unknown}; choose from {','.join(STAGES)}")
    stages = [s for s in STAGES if s in stages]          # in pipeline order
    out = check_output(out, overwrite=True, folder=True, what="demo folder")
    if "verify" in stages and "train" not in stages and not (out / "run" / "metrics.json").exists():
        raise UserError("stage verify needs a trained run: add stage train")
    say = printer(quiet, "[demo] ", sys.stdout)
    data, best, run_dir = out / "data" / "small.h5", out / "tune" / "best.json", out / "run"
    finished = {"data": lambda: data.exists() and (out / "data" / "report.md").exists(),
                "tune": best.exists, "train": (run_dir / "metrics.json").exists,
                "verify": (run_dir / "verify.json").exists,
                "responses": lambda: responses_done(out / "responses", duration, seed)}
    data_config = config_from_dict({**preset("small").to_dict(), **DEMO_DATA, **dict(data_overrides or {}),
                                    "seed": seed})
    timings = {}
    start = time.perf_counter()
    for index, stage in enumerate(stages):
        tick = time.perf_counter()
        if stage in finished and finished[stage]() and not fresh:
            say(f"stage {index + 1}/{len(stages)}: {stage}: finished earlier, kept")
            continue
        say(f"stage {index + 1}/{len(stages)}: {stage}")
        if stage == "responses":
            responses(out / "responses", duration=duration, seed=seed, quiet=quiet)
        elif stage == "data":
            generate_data(data_config, data, overwrite=True, plot_dir=out / "data", report=out / "data" / "report.md",
                          progress=False)
        elif stage == "tune":
            db = out / "tune" / "optuna.db"
            if fresh:
                remove(db)
            tune(data, best, learner="cnn_lstm", recipe="causal", preset=learn_preset, trials=tune_trials,
                 storage=f"sqlite:///{db}", seed=seed, overwrite=True, quiet=quiet)
        elif stage == "train":
            train(data, run_dir, recipe="causal", preset=learn_preset, params=best if best.exists() else None,
                  seed=seed, overwrite=True, quiet=quiet, deploy=_demo_deploy(learn_preset) if deploy is None else deploy)
        elif stage == "verify":
            rollouts, seconds = DEMO_VERIFY.get(learn_preset, (None, None))
            verify(run_dir, data=data, quick=True, rollouts=rollouts, duration=seconds, seed=seed, overwrite=True,
                   quiet=quiet)
        elif stage == "sweep":
            sweep(_sweep_config(sweep_config, out), out / "sweep", fresh=fresh, quiet=quiet)
        elif stage == "paper":
            has_sweep = (out / "sweep" / "sweep.json").is_file()
            paper(run_dir, out / "paper", data=data, sweep_dir=out / "sweep" if has_sweep else None, overwrite=True,
                  quiet=quiet)
        timings[stage] = time.perf_counter() - tick
        say(f"stage {stage} done in {timings[stage]:.1f} s")
    total = time.perf_counter() - start
    # A run of some stages keeps the report rows (and times) of stages finished earlier.
    try:
        earlier = read_json(out / "demo.json")["stages_s"] if (out / "demo.json").is_file() else {}
    except (UserError, KeyError, TypeError):
        earlier = {}
    timings = {**earlier, **timings}
    write_json(out / "demo.json", {"stages_s": timings, "total_s": sum(timings.values())})
    rows = [f"| {name} | [{path}]({path}) | {what} | {timings[name]:.1f} |"
            for name, (path, what) in REPORTS.items() if name in timings and (out / path).exists()]
    report = ["# teleop-jax demo", "", *_headline(run_dir),
              "The whole pipeline on the embedded small default. Each stage's own report:", "",
              "| stage | report | what | wall time [s] |", "|---|---|---|---|", *rows, "",
              f"This run: {total:.1f} s; the times above are each stage's last real run (a stage whose "
              "output was complete is kept, not rerun).", ""]
    write_text(out / "report.md", "\n".join(report))
    say(f"wrote {out / 'report.md'} in {total:.1f} s")
    return {"stages_s": timings, "total_s": total, "report": str(out / "report.md")}
