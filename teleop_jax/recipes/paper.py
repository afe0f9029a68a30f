"""The paper's recipe (Algorithms 1 to 5, Table 4): a stacked ensemble on both ports' current
windows. Not network-causal: it reads the remote port's current sample."""

from __future__ import annotations

import functools
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import __version__
from ..data.dataset import load_dataset
from ..dtypes import wide_float
from ..ensemble import tuning
from ..ensemble import run as runlib
from ..ensemble.artifacts import stack_files
from ..ensemble.stacking import DEFAULT_LEARNERS, StackConfig, fit_stack, predict_stack
from ..ensemble.tuning import best_params as paper_params
from ..errors import UserError
from ..io import run_folder
from ..io.atomic import check_output
from ..io.inputs import check_dataset_file
from ..io.jsonfile import dumps, to_jsonable
from ..learned.load import check_sample_time
from ..models import presets
from ..models import train as train_lib
from ..models.learners import Learner, LEARNERS
from ..plotting.verify import plot_jacobians
from ..progress import Progress, printer, stage_timer
from ..publish import LEARNER_LABELS
from ..sim import WindowChannel
from ..verify import report
from ..verify.ensemble_jax import EnsembleJax
from ..verify.report import markdown
from . import Recipe, suite


def _registry(progress: Progress, configs: dict, n_folds: int):
    """The learners, wrapped so that training shows an epoch bar and out-of-fold prediction a fold bar."""
    out = {}
    for name, learner in LEARNERS.items():
        def fit_members(X, y, masks, X_val, y_val, config=None, _name=name, _learner=learner, **kw):
            config = config or configs[_name]
            n_nets = masks.shape[0] * (2 if _name == "prophet_lstm" else 1)
            if progress.started:
                progress.stages.update(1)
            progress.started = True
            progress.stages.set_description(f"stack: {_name}")
            hook = progress.epoch_hook(_name, config.train.max_epochs, n_nets)
            with train_lib.epoch_progress(hook):
                models = _learner.fit_members(X, y, masks, X_val, y_val, config, **kw)
            progress.open(f"{_name} out-of-fold", n_folds, "fold")
            return models

        def predict(model, X, t=None, _learner=learner):
            pred = _learner.predict(model, X, t=t)
            if progress.inner is not None:
                progress.inner.update(1)
            return pred

        out[name] = Learner(name, fit_members, predict, learner.config_type)
    return out


def fit(data, out, *, preset, params, learners, folds, gap, window, stride, seed, overwrite, quiet) -> dict:
    """The paper recipe: the stacked ensemble of Algorithms 1 to 5 on both ports' current windows."""
    out = check_output(out, overwrite=overwrite, folder=True, what="run folder")
    learners = tuple(DEFAULT_LEARNERS if learners is None else learners)
    bad = [n for n in learners if n not in DEFAULT_LEARNERS]
    if bad or not learners:
        raise UserError(f"unknown learner(s) {bad}; choose from {', '.join(DEFAULT_LEARNERS)}")
    configs = presets.learner_configs(preset, seed)
    overrides = presets.read_params(params) if params else {}
    configs = presets.with_overrides(configs, overrides)
    stack_over = overrides.get("stack", {})

    ds, prep = runlib.load_data(data, window, stride)
    w, stride = prep.splits.window, prep.splits.stride
    gap = gap if gap is not None else max(0, math.ceil(w / stride) - 1)
    stack_cfg = StackConfig(n_folds=folds, gap=gap, dt=ds.config.sample_time, meta=configs["meta"])
    stack_cfg = presets.apply_overrides(stack_cfg, stack_over, "stack") if stack_over else stack_cfg
    scalers = runlib.Scalers.of(prep)
    fit = runlib.split(ds, prep, "fit", scalers)
    val = runlib.split(ds, prep, "validation", scalers)
    test = runlib.split(ds, prep, "test", scalers)
    printer(quiet)(f"data: {data}: fit {fit.X.shape[0]}, validation {val.X.shape[0]}, test {test.X.shape[0]} windows "
                f"of {w} (stride {stride}); {stack_cfg.n_folds} folds, gap {gap}; preset {preset}")

    progress = Progress(quiet, len(learners) + 2)
    registry = _registry(progress, configs, stack_cfg.n_folds)

    def said(message):
        if message == "meta-learner":
            progress.stages.update(1)
            progress.stages.set_description("stack: meta-learner")

    start = time.perf_counter()
    try:
        stack = fit_stack(fit.X, fit.y, val.X, val.y, {n: configs[n] for n in learners}, stack_cfg, learners=learners,
                          t=fit.t, t_val=val.t, registry=registry, progress=said)
        progress.stages.update(1)
        progress.stages.set_description("stack: ridge baseline")
        t0 = time.perf_counter()
        ridge = runlib.fit_ridge(fit.X, fit.y)
        ridge_s = time.perf_counter() - t0
        progress.stages.set_description("stack: test scores")
        report = runlib.score(stack, test, scalers, ridge)
        progress.stages.update(1)
    finally:
        progress.close()
    total = time.perf_counter() - start
    train_s = {name: stack.timings[f"{name}.fit"] + stack.timings[f"{name}.oof_predict"] for name in learners}
    train_s.update(meta=stack.timings["meta.fit"], ridge_baseline=ridge_s, total=total)
    train_s["stack"] = sum(train_s[n] for n in learners) + train_s["meta"]

    ridge_data = runlib.ridge_bytes(*ridge)
    dataset = {"path": str(data), "content_hash": ds.meta["content_hash"], "window": w, "stride": stride,
               "sample_time": ds.config.sample_time, "rows": {"fit": int(fit.X.shape[0]),
                                                              "validation": int(val.X.shape[0]),
                                                              "test": int(test.X.shape[0])}}
    run_info = {"format": run_folder.RUN_FORMAT, "version": runlib.RUN_VERSION, "teleop_jax": __version__,
                "preset": preset, "seed": seed, "learners": list(learners), "dataset": dataset,
                "scalers": scalers.to_dict(), "stack": presets.config_dict(stack_cfg),
                "configs": {n: presets.config_dict(configs[n]) for n in learners},
                "params_file": None if params is None else str(params), "overrides": overrides,
                "baselines_sha256": run_folder.sha256(ridge_data)}     # what runs before the files table read
    result = {"preset": preset, "dataset": dataset, "train_s": train_s, "stage_s": stack.timings, "test": report}
    # The stack artifact's layout (its manifest labelled as the artifact), with the run's files
    # beside the model files and the recipe named as in a causal run's manifest.
    files, manifest = stack_files(stack, extra={"run": run_info, "test_metrics": to_jsonable(report["metrics"])})
    files.update({runlib.BASELINES: ridge_data, runlib.METRICS_JSON: dumps(to_jsonable(result)).encode(),
                  runlib.METRICS_MD: runlib.markdown(result).encode()})
    run_folder.write_folder(out, files, dict(manifest, recipe="paper"))
    return result


def train(data, out, *, preset, params, learners, folds, gap, window, stride, seed, overwrite, quiet,
          deploy=None) -> dict:
    """`fit`; a paper-recipe run has no analytic part to deploy on (`deploy` must be None, "off" or
    the CLI's "default")."""
    if deploy not in (None, "off", "default"):
        raise UserError("--deploy applies to the causal recipe (a paper-recipe run has no analytic part): "
                        "pass --deploy off")
    return fit(data, out, preset=preset, params=params, learners=learners, folds=folds, gap=gap, window=window,
               stride=stride, seed=seed, overwrite=overwrite, quiet=quiet)


def verify(run_dir, *, data, out: Path, quick: bool, sizes, seed: int, observer, quiet: bool, trust=None,
           networks=None) -> dict:
    say, stages, start = stage_timer(quiet)
    stack, info, _ridge, _stored = runlib.read_run(run_dir)
    data = Path(data or info["dataset"]["path"])
    check_dataset_file(data, "pass --data: the run's dataset or one like it")
    ds, prep = runlib.load_data(data, info["dataset"]["window"], info["dataset"]["stride"])
    cfg = ds.config
    if cfg.decimate != 1:
        raise UserError(f"{data} was decimated (sample time {cfg.sample_time} s, dt {cfg.dt} s); the learned channel "
                        "sees one row per simulator step, so the closed-loop check needs decimate = 1")
    scalers = runlib.Scalers(**info["scalers"])
    test = runlib.split(ds, prep, "test", scalers)
    same_data = ds.meta["content_hash"] == info["dataset"]["content_hash"]
    if not same_data:
        printer(quiet)(f"note: {data} is not the run's dataset (content hash differs); its test split is used")
    key = jax.random.PRNGKey(seed)
    k_paper, k_stack, k_jac, k_mod = jax.random.split(key, 4)

    say(f"rebuilding the stack in JAX and checking it on {test.X.shape[0]} test windows")
    ens = EnsembleJax(stack)
    ref, ref_feats = predict_stack(stack, test.X, test.t, return_base=True)
    mine, feats = ens.predict(test.X, test.t, return_base=True)
    equivalence = {}
    for j, name in enumerate(stack.learner_names):
        a, b = feats[:, 2 * j:2 * j + 2], ref_feats[:, 2 * j:2 * j + 2]
        equivalence[name] = {"max_abs_diff": float(np.max(np.abs(a - b))), "max_abs_value": float(np.max(np.abs(b)))}
    meta_on_lib = np.asarray(jax.vmap(ens.meta)(jax.numpy.asarray(ref_feats)))
    equivalence["xgboost meta (on the library's meta-features)"] = {
        "max_abs_diff": float(np.max(np.abs(meta_on_lib - ref))), "max_abs_value": float(np.max(np.abs(ref)))}
    equivalence["stack"] = {"max_abs_diff": float(np.max(np.abs(mine - ref))), "max_abs_value": float(np.max(np.abs(ref)))}

    n_pairs = 2_000 if quick else 10_000
    say("paper metrics (Algorithm 6) and the sampled Lipschitz ratio of the stack")
    paper_m = report.paper_metrics(stack.meta.predict, ref_feats, k_paper, n_pairs)
    t_fixed = float(np.median(test.t))        # Prophet's clock held fixed: a function of the window alone
    stack_batch = lambda x: jax.numpy.asarray(ens.predict(np.asarray(x), np.full(x.shape[0], t_fixed))).reshape(-1, 2)  # noqa: E731
    stack_lip = report.sampled_lipschitz(stack_batch, test.X, k_stack, n_pairs)
    stack_lip["t_fixed"] = t_fixed

    rng = np.random.default_rng(seed)
    n_test = test.X.shape[0]
    n_jac = min(n_test, 32 if quick else n_test)
    rows = np.sort(rng.choice(n_test, n_jac, replace=False))
    say(f"Jacobians: spectral norms at {n_jac} windows")
    jac = report.jacobian_section(ens, test.X[rows], test.t[rows], k_jac, n_iter=30 if quick else 50)
    n_mod = min(n_test, 64 if quick else 256)
    mrows = np.sort(rng.choice(n_test, n_mod, replace=False))
    say(f"modulus: of continuity of the trees at {n_mod} points")
    modulus = report.modulus_section(ens, test.X[mrows], test.t[mrows], ref_feats[mrows], k_mod,
                                     n_directions=4 if quick else 8)
    say("latency: of one stack call")
    lat = report.latency(ens, test.X[0], test.t[0], n_calls=100 if quick else 500)

    loop = suite.run_closed_loop(cfg, channel(str(run_dir), cfg.dt), suite.sizes_of(sizes, cfg, quick, False), quick, seed,
                        say, out, observer, networks=networks)
    plots = list(loop["plots"])
    plot_jacobians(jac, out / "verify_jacobians.png",
                   title=f"Jacobian spectral norms of the stack's networks, run {run_dir}")
    plots.append("verify_jacobians.png")

    say("report")
    result = {"stage_s": stages, "run": str(run_dir), "dataset": str(data), "same_dataset": same_data,
              "quick": quick, "seed": seed,
              "n_test": int(n_test), "n_jacobian": int(n_jac), "window": int(stack.window), "dt": float(cfg.dt),
              "equivalence": equivalence, "paper_metrics": paper_m, "stack_lipschitz": stack_lip,
              "jacobians": jac, "modulus": modulus, "latency": lat, "closed_loop": loop, "plots": plots,
              "seconds": time.perf_counter() - start}
    report.write(result, out)
    return result


def predictions(run_dir: Path, data_path: Path | None):
    """Test-split targets, base-learner (member) and stacked predictions, wave-channel outputs, in
    newtons. The dataset is the run's own (as its manifest records it)
    unless `data_path` is given."""
    stack, info, _, stored = runlib.read_run(run_dir)
    data_path = Path(data_path or info["dataset"]["path"])
    check_dataset_file(data_path, "pass --data")
    ds, prep = runlib.load_data(data_path, info["dataset"]["window"], info["dataset"]["stride"])
    if ds.meta.get("content_hash") != info["dataset"]["content_hash"]:
        raise UserError(f"{data_path} is not the dataset {run_dir} was trained on (content hash differs)")
    scalers = runlib.Scalers(**info["scalers"])
    test = runlib.split(ds, prep, "test", scalers)
    pred, feats = predict_stack(stack, test.X, t=test.t, return_base=True)
    phys = scalers.targets.inverse
    base = {name: phys(feats[:, 2 * j:2 * j + 2]) for j, name in enumerate(stack.learner_names)}
    return dict(t=test.t, target=test.y_phys, stack=phys(pred), base=base, wave=test.y_wave, stored=stored, ds=ds,
                data=data_path, prep=prep, recipe="paper")


@functools.lru_cache(maxsize=4)
def channel(run: str, dt: float | None = None):
    """The paper-recipe run's stack as a `WindowChannel` (`paper_window_channel`; cached)."""
    stack, info, _, _ = runlib.read_run(run)
    sample_time = float(info["dataset"]["sample_time"])
    check_sample_time(run, sample_time, dt)
    try:
        nominal_delay = float(load_dataset(info["dataset"]["path"], verify=False, signals=()).config.delay)
    except UserError as err:
        raise UserError(f"the learned channel needs its training dataset for the nominal delay: {err}") from None
    return paper_window_channel(EnsembleJax(stack), runlib.Scalers(**info["scalers"]), nominal_delay, sample_time)


def paper_window_channel(ensemble, scalers, t0_nominal: float, dt: float, t_offset: float | None = None) -> WindowChannel:
    """The paper-recipe stack (`verify.ensemble_jax.EnsembleJax`) as a channel, physical units in
    and out. At step k the window holds the last `window` rows of (M1, N2, T_f, T_b) at the ports,
    current step last. The learner's inputs are built as the dataset builds them
    (`data.generate.learning_arrays`): (M1, N2, T_d = T_f − T0), standardised with the run's
    scaler; the outputs are de-standardised. Rows before t = 0 are the loop at rest (M1 = N2 = 0,
    T_d the current one). Prophet's clock continues the learner's timeline: the window ending at
    step k is at ``t_offset + k·dt``, ``t_offset = t_end + dt`` by default."""
    w = ensemble.window
    in_mean = jnp.asarray(scalers.in_mean, jnp.float32)
    in_scale = jnp.asarray(scalers.in_scale, jnp.float32)
    out_mean = jnp.asarray(scalers.out_mean, jnp.float32)
    out_scale = jnp.asarray(scalers.out_scale, jnp.float32)
    t_offset = ensemble.t_end + dt if t_offset is None else float(t_offset)
    rows = jnp.arange(w, dtype=jnp.int32)

    def apply(params, history, k):
        dtype = history.dtype
        valid = (k - (w - 1) + rows) >= 0                          # (w,) rows at t >= 0
        t_f = history[:, 2]
        t_d = jnp.where(valid, t_f, t_f[-1]) - t0_nominal
        m1 = jnp.where(valid, history[:, 0], 0.0)
        n2 = jnp.where(valid, history[:, 1], 0.0)
        x = jnp.stack([m1, n2, t_d], axis=-1).astype(jnp.float32)
        z = (x - in_mean[None, :]) / in_scale[None, :]
        t = t_offset + k.astype(wide_float()) * dt
        y = ensemble(z, t) * out_scale + out_mean
        y = y.astype(dtype)
        return y[0], y[1], k + 1

    return WindowChannel(params=(), init_state=jnp.int32(0), apply=apply, window=w)


def objective(learner: str, preset: str, ds, prep, progress=None):
    scalers = runlib.Scalers.of(prep)
    fit_split = runlib.split(ds, prep, "fit", scalers)
    val = runlib.split(ds, prep, "validation", scalers)
    return tuning.make_objective(learner, preset, (fit_split.X, fit_split.y, fit_split.t, val.X, val.y, val.t))


def best_params(learner: str, trial_params: dict, preset: str) -> dict:
    return paper_params(learner, trial_params, preset)


def times(stored: dict) -> tuple[dict, dict]:
    return stored["train_s"], dict(stored["test"]["inference_s"])


def summary(result: dict) -> str:
    m = result["test"]["metrics"]
    r2 = lambda k: "/".join(f"{m[k]['standardised'][o]['r2']:.4f}" for o in runlib.OUTPUT_NAMES)  # noqa: E731
    names = [n for n in m if n not in ("stack", "ridge_baseline", "wave_baseline")]
    return (f"test R² (N1/M2) stack {r2('stack')}, " + ", ".join(f"{n} {r2(n)}" for n in names)
            + f", ridge {r2('ridge_baseline')}, wave channel {r2('wave_baseline')}; "
            f"trained in {result['train_s']['total']:.1f} s")


def _recipe():
    return Recipe(name="paper", train=train, verify=verify, predictions=predictions, objective=objective,
                  best_params=best_params, first_trial=lambda learner, preset: None, times=times, summary=summary,
                  channel=channel,
                  verify_markdown=markdown, study_prefix="teleop-jax-", learner_labels=LEARNER_LABELS,
                  description="paper recipe, not network-causal: it reads the remote port current sample",
                  stack_title="Meta-learner's final predictions on the test set", residual=False,
                  network_causal=False)


RECIPE = _recipe()
