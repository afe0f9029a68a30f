"""The network-causal recipe (`teleop_jax.learned`): each side knows only its own port and what
has arrived; the exact modified wave law through playout buffers plus learned residuals."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax

from .. import deploy as deployment
from ..ensemble import run as runlib
from ..errors import UserError
from ..evaluate import Setup
from ..io.atomic import check_output
from ..io.inputs import check_dataset_file
from ..io.jsonfile import read_json
from ..learned import config as causal_config
from ..learned import run as causal
from ..learned import tune as causal_tune
from ..learned.data import causal_data
from ..learned.load import causal_channel
from ..learned.tune import overrides_from_params
from ..models import presets
from ..progress import printer, stage_timer
from ..publish import CAUSAL_LABELS
from ..sim import SimConfig, params_from_dict
from ..verify import closed_loop, report
from ..verify import causal as evidence
from ..verify.causal import report_markdown
from . import Recipe, suite


def fit(data, out, *, preset, params, learners, folds, window, stride, seed, overwrite, quiet) -> dict:
    """Fit the network-causal channel and write its run folder."""
    out = check_output(out, overwrite=overwrite, folder=True, what="run folder")
    cfg = causal_config.preset(preset, seed)
    changes = {"n_folds": folds}
    if learners is not None:
        changes["members"] = tuple(learners)
    try:
        cfg = dataclasses.replace(cfg, **changes)
    except (TypeError, ValueError) as err:
        raise UserError(str(err)) from None
    if params:
        table = presets.read_params(params)
        if "causal" not in table:
            raise UserError(f"{params} holds no 'causal' table (parameters of the paper recipe? use "
                            "--recipe paper, or tune with --recipe causal)")
        cfg = presets.apply_overrides(cfg, table["causal"], "causal")
    ds, prep = runlib.load_data(data, window, stride)
    start = time.perf_counter()
    note = printer(quiet)

    def say(message):
        note(f"[train {time.perf_counter() - start:7.1f} s] {message}")

    return causal.train(ds, prep, cfg, out, preset=preset, progress=say)


def train(data, out, *, preset, params, learners, folds, gap, window, stride, seed, overwrite, quiet,
          deploy=None) -> dict:
    """`fit`, then the run's deployment (`teleop_jax.deploy`) with the settings of `deploy`: a
    `DeploySettings`, a TOML file, ``"default"`` for ``configs/deploy.toml``'s; None or ``"off"``:
    the fit alone. `gap` is the paper recipe's (here a held-out fold's gap is the side's window)."""
    settings = deploy if isinstance(deploy, deployment.DeploySettings) else (
        None if deploy in (None, "off") else deployment.read_settings(None if deploy == "default" else deploy))
    if settings is not None:
        deployment.check_settings(settings)             # a bad file is refused before the fit
    result = fit(data, out, preset=preset, params=params, learners=learners, folds=folds, window=window,
                 stride=stride, seed=seed, overwrite=overwrite, quiet=quiet)
    if settings is not None:
        result["deployment"] = deployment.deploy(out, settings=settings, data=data, quiet=quiet)
    return result


def verify(run_dir, *, data, out: Path, quick: bool, sizes, seed: int, observer, quiet: bool,
           trust, networks=None) -> dict:
    say, stages, start = stage_timer(quiet)
    channel, manifest = causal.load(run_dir)
    channel = channel.with_trust(trust)
    info = manifest["dataset"]
    data = Path(data or info["path"])
    check_dataset_file(data, "pass --data: the run's dataset or one like it")
    ds, prep = runlib.load_data(data, info["window"], info["stride"])
    cfg = ds.config
    sizes = suite.sizes_of(sizes, cfg, quick, causal=True)
    params = params_from_dict(dict(cfg.params))
    k_paper, k_jac = jax.random.split(jax.random.PRNGKey(seed))
    cdata = causal_data(ds, prep, manifest["config"]["n_folds"])
    main, _ = closed_loop.default_conditions(cfg, True)
    setup = Setup(duration=min(1.0, cfg.duration), dt=cfg.dt, jitter_sample_time=cfg.jitter_sample_time,
                  noise_sample_time=cfg.noise_sample_time, noise_mode=cfg.noise_mode, seed=int(cfg.seed) + 30_000)
    say("equivalence: the channel in the loop against the trained sequence functions")
    force = closed_loop.held_out_forces(cfg, 4, int(cfg.seed) + closed_loop.FORCE_SEED + int(seed), setup.n_steps)
    result = {"recipe": "causal", "run": str(run_dir), "dataset": str(data),
              "same_dataset": ds.meta["content_hash"] == info["content_hash"], "quick": quick, "seed": seed,
              "dt": float(cfg.dt), "trust": list(channel.trust),
              "equivalence": evidence.equivalence(channel, force, params, setup, main[0])}
    say("paper metrics: (Algorithm 6) on the combination of the test columns")
    result["paper_metrics"] = evidence.paper_metrics(channel, cdata, k_paper, 2_000 if quick else 10_000)
    say("Jacobians: of the streaming residuals")
    result["jacobians"] = evidence.jacobians(channel, cdata, k_jac, 16 if quick else 128)
    say("latency: of one loop step")
    result["latency"] = evidence.latency(channel, params, SimConfig(n_steps=1, dt=cfg.dt, max_delay=cfg.max_delay))
    deployed = None
    if manifest.get("deployment"):
        deployed = deployment.deployed_of_run(str(run_dir), cfg.dt)
    result["closed_loop"] = suite.run_closed_loop(cfg, channel, sizes, quick, seed, say, out, observer, deployed,
                                                  networks=networks)
    say("report")
    result["stage_s"], result["seconds"] = stages, time.perf_counter() - start
    result["plots"] = list(result["closed_loop"]["plots"])
    report.write(result, out, evidence.report_markdown)
    return result


def predictions(run_dir: Path, data_path: Path | None):
    channel, manifest = causal.load(run_dir, prune=False)
    info = manifest["dataset"]
    data_path = Path(data_path or info["path"])
    check_dataset_file(data_path, "pass --data")
    ds, prep = runlib.load_data(data_path, info["window"], info["stride"])
    if ds.meta.get("content_hash") != info["content_hash"]:
        raise UserError(f"{data_path} is not the dataset {run_dir} was trained on (content hash differs)")
    data = causal_data(ds, prep, manifest["config"]["n_folds"])
    pred = causal.test_predictions(channel, data)
    members = [m.name for m in channel.master.members]
    c = ds.config
    t = (data.test_steps[:, 0] * c.n_records + data.test_steps[:, 1]) * c.sample_time
    return dict(t=t, target=pred["target"], stack=pred["stack"], base={n: pred[n] for n in members}, wave=pred["wave"],
                stored=read_json(Path(run_dir) / causal.METRICS_JSON), ds=ds, data=data_path, prep=prep,
                recipe="causal")


def objective(learner: str, preset: str, ds, prep, progress=None):
    return causal_tune.make_objective(learner, causal_config.preset(preset), ds, prep, progress=progress)


def best_params(learner: str, trial_params: dict, preset: str) -> dict:
    return {"causal": overrides_from_params(learner, trial_params)}


def first_trial(learner: str, preset: str) -> dict | None:
    return causal_tune.preset_trial(learner, causal_config.preset(preset))


def times(stored: dict) -> tuple[dict, dict]:
    """Per member, the training time summed over both sides, and the total; the streaming channel's
    test inference time."""
    train_s = {name: sum(side["timings_s"].get(name, 0.0) for side in stored["sides"].values())
               for name in ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm")}
    train_s["total"] = stored["train_s"]
    return train_s, {"stack": stored["test"]["inference_s"]}


def summary(result: dict) -> str:
    m = result["test"]["metrics"]
    r2 = lambda k: "/".join(f"{m[k]['standardised'][o]['r2']:.4f}" for o in ("N1", "M2"))  # noqa: E731
    line = (f"test R² (N1/M2) stack {r2('stack')}, linear {r2('linear')}, analytic part {r2('analytic')}, wave "
            f"channel {r2('wave')}; trained in {result['train_s']:.1f} s")
    if result.get("deployment"):
        line += f"\ndeployed: {deployment.describe(result['deployment'])} (deploy.md)"
    return line


def _recipe():
    return Recipe(name="causal", train=train, verify=verify, predictions=predictions, objective=objective,
                  best_params=best_params, first_trial=first_trial, times=times, summary=summary,
                  channel=causal_channel,
                  verify_markdown=report_markdown, study_prefix="teleop-jax-causal-", learner_labels=CAUSAL_LABELS,
                  description="network-causal recipe",
                  stack_title="The network-causal channel's outputs on the test set (its streaming function)",
                  residual=True, network_causal=True)


RECIPE = _recipe()
