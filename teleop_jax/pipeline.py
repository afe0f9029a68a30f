"""The pipeline's stages as typed functions.

`teleop-jax demo` runs them in order into one run folder, `teleop-jax paper` runs the learning and
sweep stages and then its own, and each command (`generate`, `tune`, `train`, `verify`, `sweep`,
`paper`) is one stage behind its argument parser. A stage checks its outputs before any work
(`teleop_jax.io.atomic.check_output`), writes every file through the atomic writer, raises
`UserError` for a user's mistake and returns a dict of what it did.

Overwriting (the one rule of every command, see the README's "Outputs"): an output that exists is
only replaced with ``overwrite=True`` (``--overwrite``); the resumable stages (sweep, design, the
demo, a tuning study) continue their own earlier output instead, and ``fresh`` starts them over.

Stages: `responses`, `generate_data`, `tune`, `train`, `verify`, `sweep`, `paper`, and `demo`.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from .errors import UserError

STAGES = ("responses", "data", "tune", "train", "verify", "sweep", "paper")


def check_dataset_file(path: Path, hint: str) -> None:
    """A dataset path that names a file (`hint`: what to do instead, e.g. "pass --data")."""
    if Path(path).is_dir():
        raise UserError(f"dataset {path} is a folder, not a dataset file (PATH.h5 of `teleop-jax generate`); {hint}")
    if not Path(path).is_file():
        raise UserError(f"dataset {path} not found ({hint})")


def _say(quiet: bool = False, prefix: str = "", stream=None):
    """A progress printer (stderr unless `stream`), or nothing when `quiet`."""
    if quiet:
        return lambda message: None
    return lambda message: print(f"{prefix}{message}", file=stream or sys.stderr, flush=True)


# =========================================================================== responses

DEMO_INPUTS = [
    ("step", "step:amplitude=100,t0=1"),
    ("sine", "sine:amplitude=100,frequency=0.2"),
    ("chirp", "chirp:amplitude=100,f0=0.05,f1=1"),
    ("spline", "random-spline:amplitude=100"),
]
PAPER_JITTER = (0.001, 2.0)          # variance s², sample time s
PAPER_NOISE = (1.0, 0.1)             # power, sample time s


def responses_settings(duration: float, seed: int) -> dict:
    return {"duration_s": float(duration), "seed": int(seed), "inputs": [spec for _, spec in DEMO_INPUTS],
            "jitter": list(PAPER_JITTER), "noise": list(PAPER_NOISE), "delay_s": 0.1}


def responses_done(out: Path, duration: float, seed: int) -> bool:
    """True when `out` holds the responses of these settings (the demo keeps them then)."""
    from .io.jsonfile import read_json

    path = Path(out) / "summary.json"
    if not path.is_file() or not (Path(out) / "report.md").is_file():
        return False
    try:
        return read_json(path).get("settings") == responses_settings(duration, seed)
    except UserError:
        return False


def responses(out, *, duration: float = 20.0, seed: int = 0, quiet: bool = False) -> dict:
    """The paper preset, ideal (constant 0.1 s delay, no noise) against disturbed (the paper's jitter
    and in-loop noise), for a step, a sine, a chirp and a random spline of 100 N: one npz and one
    figure per input, `summary.json` and `report.md` in `out`."""
    from .io.atomic import save_npz, write_text
    from .io.jsonfile import write_json
    from .plotting.rollout import plot_rollout
    from .scenario import build_scenario, divergence_message, run_scenario

    out = Path(out)
    say = _say(quiet, "[demo] ", sys.stdout)
    rows, summary = [], {}
    start = time.perf_counter()
    for label, spec in DEMO_INPUTS:
        common = dict(force=spec, duration=duration, dt=1e-3, delay=0.1, seed=seed)
        ideal = build_scenario(**common)
        disturbed = build_scenario(**common, jitter=PAPER_JITTER, noise=PAPER_NOISE)
        tick = time.perf_counter()
        ideal_rec, ideal_status = run_scenario(ideal, seed)
        dist_rec, dist_status = run_scenario(disturbed, seed)
        elapsed = time.perf_counter() - tick
        for status in (ideal_status, dist_status):
            message = divergence_message(status, ideal.config.dt)
            if message:
                raise UserError(f"demo input {label}: {message}")
        save_npz(out / f"{label}.npz", {**{f"ideal_{k}": v for k, v in ideal_rec.items()},
                                         **{f"disturbed_{k}": v for k, v in dist_rec.items()}})
        plot_rollout(dist_rec, 0, title=f"{label}: disturbed (solid) vs ideal (dashed)", compare=ideal_rec,
                     path=out / f"{label}.png", status=int(dist_status[0]), dt=ideal.config.dt)
        pos_err = lambda r: float(np.sqrt(np.mean((r["x_m"][0] - r["x_s"][0]) ** 2)))  # noqa: E731
        n_err = float(np.sqrt(np.mean((dist_rec["N1"][0] - ideal_rec["N1"][0]) ** 2)))
        m_err = float(np.sqrt(np.mean((dist_rec["M2"][0] - ideal_rec["M2"][0]) ** 2)))
        entry = dict(force=spec, ideal_tracking_rms_m=pos_err(ideal_rec), disturbed_tracking_rms_m=pos_err(dist_rec),
                     ideal_min_energy_J=min(0.0, float(ideal_rec["E"][0].min())),     # E(0) = 0 counts
                     disturbed_min_energy_J=min(0.0, float(dist_rec["E"][0].min())),
                     n1_rms_disturbed_vs_ideal=n_err, m2_rms_disturbed_vs_ideal=m_err, seconds=elapsed)
        summary[label] = entry
        rows.append(f"| {label} | `{spec}` | {entry['ideal_tracking_rms_m']:.4g} | {entry['disturbed_tracking_rms_m']:.4g} "
                    f"| {entry['ideal_min_energy_J']:.3g} | {entry['disturbed_min_energy_J']:.3g} | {n_err:.3g} "
                    f"| {m_err:.3g} | ![{label}]({label}.png) |")
        say(f"responses: {label:<7} ideal + disturbed simulated in {elapsed:.2f} s")
    total = time.perf_counter() - start
    write_json(out / "summary.json", {"settings": responses_settings(duration, seed), "inputs": summary})
    report = [
        "# Responses: ideal against disturbed", "",
        f"Paper preset (modified wave channel, b = 62.1208), {duration:g} s per input at dt = 1 ms.",
        "Ideal: constant one-way delay 0.1 s, no noise. Disturbed: delay 0.1 s + N(0, 0.001 s²) held 2 s,",
        "band-limited white noise of power 1 and sample time 0.1 s on M1 and N2, in the loop.", "",
        "Tracking is the RMS of x_m − x_s; min E is the minimum over t of the channel energy",
        "E(t) = ∫₀ᵗ(M1·N1 − M2·N2)dτ, E(0) = 0 included: 0 means the channel stayed passive over the whole",
        "rollout (it never gave back more energy than it had absorbed), a negative value is the most energy",
        "it generated;",
        "the last two columns are the RMS deviation of the disturbed N1, M2 from the ideal ones.", "",
        "| input | force | tracking ideal [m] | tracking disturbed [m] | min E ideal [J] | min E disturbed [J] "
        "| N1 dev [N] | M2 dev [N] | plot |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows, "",
        f"Total wall time {total:.1f} s (including compilation). Arrays: `<input>.npz`; numbers: `summary.json`.", "",
    ]
    write_text(out / "report.md", "\n".join(report))
    return summary


# =========================================================================== data

def generate_data(config, out, *, overwrite: bool = False, plot_dir=None, report=None, progress: bool = True,
                  devices: int | None = None, compression: str = "gzip") -> dict:
    """Generate the dataset of `config` into `out` (HDF5); returns its `data info` summary. With
    `plot_dir`, the split figure and an ideal-vs-disturbed overlay go there; with `report`, a
    Markdown report of the summary and the figures is written to that path."""
    from .data.dataset import format_summary, generate_dataset, summarize
    from .io.atomic import check_output, write_text

    out = check_output(out, overwrite=overwrite, what="dataset")
    if report is not None:
        check_output(report, overwrite=True, what="report")
    update, close = _generate_progress(config, progress)
    timings: dict = {}
    try:
        generate_dataset(config, out, n_devices=devices, compression=compression, overwrite=overwrite,
                         progress=update, timings=timings)
    finally:
        close()
    summary = summarize(out)
    summary["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    if plot_dir is not None:
        summary["figures"] = data_figures(out, Path(plot_dir))
    if report is not None:
        report = Path(report)
        figures = [Path(f) for f in summary.get("figures", [])]
        lines = [f"# Dataset `{out.name}`", "", "`teleop-jax data info` of the file:", "", "```",
                 format_summary(summary), "```", ""]
        for fig in figures:
            rel = fig.relative_to(report.parent) if fig.is_relative_to(report.parent) else fig
            lines += [f"![{fig.stem}]({rel})", ""]
        write_text(report, "\n".join(lines))
    if summary["healthy_trajectories"] == 0:
        raise UserError(f"every one of the {summary['trajectories']} trajectories diverged "
                        f"(ideal {summary['diverged']['ideal']}, disturbed {summary['diverged']['disturbed']}): "
                        "the loop is unstable with these parameters; the dataset holds no windows")
    return summary


def _generate_progress(config, enabled: bool):
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=config.n_trajectories, unit="traj", desc="generate", file=sys.stderr, dynamic_ncols=True)
    start = time.perf_counter()
    done = {"steps": 0}

    def update(n_traj, n_steps):
        done["steps"] += n_steps
        bar.update(n_traj)
        rate = done["steps"] / max(time.perf_counter() - start, 1e-9)
        bar.set_postfix_str(f"{rate / 1e6:.2f} M steps/s")

    return update, bar.close


def data_figures(path: Path, folder: Path) -> list[str]:
    """The split figure and the overlay of trajectory 0 of a dataset, as PNGs in `folder`."""
    from .data.dataset import load_dataset
    from .data.windows import band_bounds
    from .plotting.data import plot_overlay, plot_splits

    ds = load_dataset(path, verify=False)
    c = ds.config
    inputs, targets, names_in, names_out = ds.learning_arrays()
    bands = band_bounds(c.n_trajectories * c.n_records, c.test_fraction, c.validation_fraction, c.n_folds)
    stem = Path(path).stem
    split_png, overlay_png = folder / f"{stem}_splits.png", folder / f"{stem}_overlay.png"
    plot_splits(inputs, targets, bands, c.sample_time, split_png, names_in, names_out,
                title=f"{stem}: {c.n_trajectories} trajectories x {c.duration:g} s, noise power {c.noise_power:g}")
    plot_overlay(ds.arrays, c.sample_time, 0, overlay_png,
                 title=f"{stem}: trajectory 0 ({ds.kind_names[int(ds.kinds[0])]}), ideal vs disturbed",
                 status=int(ds.arrays["status/disturbed"][0]), dt=c.dt)
    return [str(split_png), str(overlay_png)]


# =========================================================================== tune

def tune(data, out, *, learner: str = "cnn_lstm", trials: int, recipe: str = "causal", preset: str = "small",
         storage: str | None = None, study: str | None = None, window: int | None = None, stride: int | None = None,
         seed: int | None = None, heartbeat: int = 30, overwrite: bool = False, quiet: bool = False) -> dict:
    """Run the Optuna study of one learner until it holds `trials` complete trials (a rerun continues
    it) and write the best parameters to `out` (JSON, or TOML for a .toml name) for `train --params`.
    `recipe`: ``causal`` tunes a member of the network-causal channel (`teleop_jax.learned.tune`),
    ``paper`` a base learner of the paper's recipe. The storage defaults to
    ``sqlite:///<out's folder>/optuna.db``."""
    import warnings

    import jax
    import optuna

    from .ensemble import run as runlib
    from .ensemble import tuning
    from .io.atomic import check_output

    if learner not in tuning.TUNABLE:
        raise UserError(f"unknown learner {learner!r}; choose from {', '.join(tuning.TUNABLE)}")
    if recipe not in ("causal", "paper"):
        raise UserError(f"unknown recipe {recipe!r}; choose causal or paper")
    if trials < 1:
        raise UserError(f"trials must be >= 1, got {trials}")
    out = check_output(out, overwrite=overwrite, what="best-parameters file")
    url = storage or f"sqlite:///{out.parent / 'optuna.db'}"
    if url.startswith("sqlite:///"):
        check_output(Path(url[len("sqlite:///"):]), overwrite=True, what="study storage")
        Path(url[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    name = study or (f"teleop-jax-causal-{learner}" if recipe == "causal" else f"teleop-jax-{learner}")

    ds, prep = runlib.load_data(data, window, stride)
    bar = None
    if recipe == "causal":
        from .learned import config as causal_config
        from .learned import tune as causal_tune

        def epoch(text):                        # every epoch on the bar: a trial takes minutes
            if bar is not None:
                bar.set_postfix_str(text)

        objective = causal_tune.make_objective(learner, causal_config.preset(preset), ds, prep, progress=epoch)
    else:
        scalers = runlib.Scalers.of(prep)
        fit = runlib.split(ds, prep, "fit", scalers)
        val = runlib.split(ds, prep, "validation", scalers)
        objective = tuning.make_objective(learner, preset, (fit.X, fit.y, fit.t, val.X, val.y, val.t))

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    handle = tuning.open_storage(url, heartbeat)
    the_study = tuning.load_or_create(handle, name, seed)
    before = tuning.n_complete(the_study)
    missing = trials - before
    _say(quiet)(f"study {name!r} in {tuning.safe_url(url)}: {before} complete trial(s), target {trials}")
    if missing > 0:
        if not quiet:
            from tqdm import tqdm

            bar = tqdm(total=missing, unit="trial", desc="tune: complete trials", file=sys.stderr, dynamic_ncols=True)
            bar.set_postfix_str("first trial: compiling")

        def count(study_, trial):
            # Each trial compiles its own programs, and every XLA:CPU executable keeps about ten
            # memory mappings; a long study would reach the kernel's limit (vm.max_map_count, 65 530
            # by default) and crash in LLVM. The next trial's shapes differ anyway: drop them.
            jax.clear_caches()
            if bar is not None and trial.state == optuna.trial.TrialState.COMPLETE:
                bar.update(1)
                bar.set_postfix_str(f"best {study_.best_value:.4g}")

        callbacks = [optuna.study.MaxTrialsCallback(trials, states=(optuna.trial.TrialState.COMPLETE,)), count]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                # at most 3 attempts per missing trial (pruned or failed ones do not count as complete)
                the_study.optimize(objective, n_trials=3 * missing, callbacks=callbacks, catch=(),
                                   show_progress_bar=False, gc_after_trial=False)
        finally:
            if bar is not None:
                bar.close()
    complete = tuning.n_complete(the_study)
    if complete == 0:
        raise UserError(f"study {name!r} holds no complete trial (all pruned or failed)")
    body = tuning.write_best(the_study, learner, preset, out, url, recipe)
    body["complete_trials"] = complete
    return body


# =========================================================================== train

class _Progress:
    """tqdm bars: stages (learners + meta), epochs of each network program, out-of-fold folds."""

    def __init__(self, quiet: bool, n_stages: int):
        self.quiet = quiet
        self.stages = self._bar(total=n_stages, desc="stack", unit="stage", position=0)
        self.inner = None
        self.started = False

    def _bar(self, **kw):
        from tqdm.auto import tqdm

        return tqdm(disable=self.quiet, file=sys.stderr, leave=False, dynamic_ncols=True, **kw)

    def open(self, desc, total, unit):
        self.close_inner()
        self.inner = self._bar(total=total, desc=desc, unit=unit, position=1)
        return self.inner

    def close_inner(self):
        if self.inner is not None:
            self.inner.close()
            self.inner = None

    def epoch_hook(self, desc, max_epochs, n_members):
        state = {"bar": None}

        def hook(epoch, active, value=None):
            if state["bar"] is None or state["bar"] is not self.inner:
                state["bar"] = self.open(f"{desc} epochs ({n_members} members)", max_epochs, "epoch")
            if active and epoch + 1 > state["bar"].n:
                state["bar"].update(epoch + 1 - state["bar"].n)
        return hook

    def close(self):
        self.close_inner()
        self.stages.close()


def _registry(progress: _Progress, configs: dict, n_folds: int):
    """The learners, wrapped so that training shows an epoch bar and out-of-fold prediction a fold bar."""
    from .models import train as train_lib
    from .models.learners import LEARNERS, Learner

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


def train(data, out, *, recipe: str = "causal", preset: str = "small", params=None, learners=None, folds: int = 5,
          gap: int | None = None, window: int | None = None, stride: int | None = None, seed: int = 0,
          overwrite: bool = False, quiet: bool = False) -> dict:
    """Fit the learned channel on `data` and write the run folder `out` atomically (models, manifest,
    metrics.json, metrics.md). `recipe`: ``causal`` (`teleop_jax.learned`: each side knows only what
    has arrived) or ``paper`` (the paper's stacked regression on both ports' current windows).
    `params`: a parameter file (JSON / TOML, e.g. tune's)."""
    # named after the flags here, before the dataset is read (deeper down they surface as "no window")
    for flag, value, low in (("--folds", folds, 2), ("--window", window, 1), ("--stride", stride, 1),
                             ("--gap", gap, 0)):
        if value is not None and value < low:
            why = " (contiguous folds: one is held out while the others fit)" if flag == "--folds" else ""
            raise UserError(f"{flag} must be an integer >= {low}, got {value}{why}")
    if recipe == "causal":
        return _train_causal(data, out, preset=preset, params=params, learners=learners, folds=folds, window=window,
                             stride=stride, seed=seed, overwrite=overwrite, quiet=quiet)
    if recipe != "paper":
        raise UserError(f"unknown recipe {recipe!r}; choose causal or paper")
    return _train_paper(data, out, preset=preset, params=params, learners=learners, folds=folds, gap=gap,
                        window=window, stride=stride, seed=seed, overwrite=overwrite, quiet=quiet)


def _train_causal(data, out, *, preset, params, learners, folds, window, stride, seed, overwrite, quiet) -> dict:
    """The network-causal recipe (`teleop_jax.learned`)."""
    import dataclasses

    from .ensemble import run as runlib
    from .io.atomic import check_output
    from .learned import config as causal_config
    from .learned import run as causal
    from .models import presets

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
    note = _say(quiet)

    def say(message):
        note(f"[train {time.perf_counter() - start:7.1f} s] {message}")

    return causal.train(ds, prep, cfg, out, preset=preset, progress=say)


def _train_paper(data, out, *, preset, params, learners, folds, gap, window, stride, seed, overwrite, quiet) -> dict:
    """The paper recipe: the stacked ensemble of Algorithms 1 to 5 on both ports' current windows."""
    from . import __version__
    from .ensemble import run as runlib
    from .ensemble.artifacts import save_stack
    from .ensemble.stacking import DEFAULT_LEARNERS, StackConfig, fit_stack
    from .io.atomic import atomic_dir, check_output, write_bytes, write_text
    from .io.jsonfile import to_jsonable, write_json
    from .models import presets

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
    _say(quiet)(f"data: {data}: fit {fit.X.shape[0]}, validation {val.X.shape[0]}, test {test.X.shape[0]} windows "
                f"of {w} (stride {stride}); {stack_cfg.n_folds} folds, gap {gap}; preset {preset}")

    progress = _Progress(quiet, len(learners) + 2)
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
    run_info = {"format": runlib.RUN_FORMAT, "version": runlib.RUN_VERSION, "teleop_jax": __version__,
                "preset": preset, "seed": seed, "learners": list(learners), "dataset": dataset,
                "scalers": scalers.to_dict(), "stack": presets.config_dict(stack_cfg),
                "configs": {n: presets.config_dict(configs[n]) for n in learners},
                "params_file": None if params is None else str(params), "overrides": overrides,
                "baselines_sha256": runlib.sha256(ridge_data)}
    result = {"preset": preset, "dataset": dataset, "train_s": train_s, "stage_s": stack.timings, "test": report}
    # Built in a hidden sibling folder and renamed at the end: a killed run leaves no folder that
    # looks like a complete run.
    with atomic_dir(out) as partial:
        save_stack(stack, partial, extra={"run": run_info, "test_metrics": to_jsonable(report["metrics"])})
        write_bytes(partial / runlib.BASELINES, ridge_data)
        write_json(partial / runlib.METRICS_JSON, result)
        write_text(partial / runlib.METRICS_MD, runlib.markdown(result))
    return result


# =========================================================================== verify

def verify(run_dir, *, data=None, out=None, quick: bool = False, rollouts: int | None = None,
           duration: float | None = None, extra_rollouts: int | None = None, extra_duration: float | None = None,
           seed: int = 0, trust: tuple | None = None, observer: bool = False,
           observer_pass_time: float | str | None = None, select_gains: bool = False, overwrite: bool = False,
           quiet: bool = False) -> dict:
    """Evidence about a trained channel, and the channel in the closed loop beside the modified wave
    channel (with `observer`, also behind the held-noise observer, beside `observed-wave`); writes
    verify.json, verify.md and the figures into `out` (default: the run folder).
    `rollouts` × `duration` size the main closed-loop conditions, `extra_rollouts` × `extra_duration`
    the others (defaults by recipe, see `_sizes`). `observer_pass_time` [s] is the learned
    channel's behind the observer (None: observed-wave's), or ``"auto"``: chosen by
    `closed_loop.select_pass_time` on rollouts of seed `seed` + 1, not the report's own. `trust`
    replaces a causal run's own lateness range of its residual (`CausalChannel.with_trust`; None
    keeps it). `select_gains` (a causal run behind the observer) first chooses how much of each
    side's residual to deploy (`closed_loop.select_residual_gains`, on those same rollouts) and
    runs the closed loop with it."""
    from .io.atomic import check_output
    from .learned.load import recipe_of

    for n in (rollouts, extra_rollouts):
        if n is not None and n < 1:
            raise UserError("--rollouts / --extra-rollouts must be >= 1")
    for d in (duration, extra_duration):
        if d is not None and not d > 0:
            raise UserError("--duration / --extra-duration must be > 0")
    if trust is not None:
        from .learned.model import check_trust

        trust = check_trust(trust)
    out_dir = Path(out) if out else Path(run_dir)
    check_output(out_dir / "verify.json", overwrite=overwrite, what="verification")
    kw = dict(data=data, out=out_dir, quick=quick, sizes=(rollouts, duration, extra_rollouts, extra_duration),
              seed=seed, observer=_observer_setting(observer, observer_pass_time), quiet=quiet)
    if select_gains and kw["observer"] is False:
        raise UserError("--select-gains chooses the residual gains behind the observer: add --observer or "
                        "--observer-pass-time")
    if recipe_of(run_dir) == "causal":
        return _verify_causal(run_dir, trust=trust, select_gains=select_gains, **kw)
    if trust is not None or select_gains:
        raise UserError("--trust and --select-gains apply to network-causal runs only (a paper-recipe run has no "
                        "residual on a law)")
    return _verify_paper(run_dir, **kw)


def _sizes(sizes, cfg, quick: bool, causal: bool) -> dict:
    """(rollouts, seconds) of the main and the extra closed-loop conditions."""
    rollouts, duration, extra_rollouts, extra_duration = sizes
    if quick:
        main = (rollouts or QUICK_ROLLOUTS, duration or min(QUICK_DURATION_S, cfg.duration))
        extra = main
    elif causal:
        main = (rollouts or 1024, duration or 60.0)
        extra = (extra_rollouts or 128, extra_duration or 20.0)
    else:       # the paper recipe's window channel is slow in the loop (docs/verify.md)
        main = (rollouts or 16, duration or cfg.duration)
        extra = (extra_rollouts or main[0], extra_duration or main[1])
    return {"main": main, "extra": extra}


def _stage_timer(quiet: bool):
    start = time.perf_counter()
    stages, last = {}, [start, None]
    note = _say(quiet, "verify: ")

    def say(message):
        now = time.perf_counter()
        if last[1] is not None:
            stages[last[1]] = stages.get(last[1], 0.0) + now - last[0]
        last[0], last[1] = now, message.split(":")[0]
        note(message)
    return say, stages, start


def _verify_causal(run_dir, *, data, out: Path, quick: bool, sizes, seed: int, observer, quiet: bool,
                   trust, select_gains: bool = False) -> dict:
    import jax

    from .ensemble import run as runlib
    from .evaluate import Setup
    from .learned import run as causal
    from .learned.data import causal_data
    from .sim import SimConfig, params_from_dict
    from .verify import causal as evidence
    from .verify import closed_loop, report

    say, stages, start = _stage_timer(quiet)
    channel, manifest = causal.load(run_dir)
    channel = channel.with_trust(trust)
    info = manifest["dataset"]
    data = Path(data or info["path"])
    check_dataset_file(data, "pass --data: the run's dataset or one like it")
    ds, prep = runlib.load_data(data, info["window"], info["stride"])
    cfg = ds.config
    sizes = _sizes(sizes, cfg, quick, causal=True)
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
    result["closed_loop"] = _closed_loop(cfg, channel, sizes, quick, seed, say, out, observer, select_gains)
    say("report")
    result["stage_s"], result["seconds"] = stages, time.perf_counter() - start
    result["plots"] = list(result["closed_loop"]["plots"])
    report.write(result, out)
    return result


def _verify_paper(run_dir, *, data, out: Path, quick: bool, sizes, seed: int, observer, quiet: bool) -> dict:
    import jax

    from .ensemble import run as runlib
    from .ensemble.stacking import predict_stack
    from .learned.load import channel_of_run
    from .plotting.verify import plot_jacobians
    from .verify import report
    from .verify.ensemble_jax import EnsembleJax

    say, stages, start = _stage_timer(quiet)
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
        _say(quiet)(f"note: {data} is not the run's dataset (content hash differs); its test split is used")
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

    loop = _closed_loop(cfg, channel_of_run(str(run_dir), cfg.dt), _sizes(sizes, cfg, quick, False), quick, seed,
                        say, out, observer)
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


def _observer_setting(observer: bool, pass_time) -> bool | float | str:
    """False (no observer), the learned channel's pass time behind it in s, or "auto"."""
    from .sim.observer import PASS_TIME

    if not observer:
        return False
    if pass_time is None or pass_time == "auto":
        return PASS_TIME if pass_time is None else pass_time
    try:
        value = float(pass_time)
    except (TypeError, ValueError):
        value = math.nan
    if not value >= 0:
        raise UserError(f"the observer's pass time is a number of seconds >= 0 or 'auto', got {pass_time!r}")
    return value


def _closed_loop(cfg, learned, sizes: dict, quick: bool, seed: int, say, out: Path, observer=False,
                 select_gains: bool = False) -> dict:
    """The run's channel beside the modified wave channel, each with and without the controller,
    under the default conditions on held-out inputs: the main conditions at ``sizes["main"]``
    (rollouts, seconds), the others at ``sizes["extra"]``; the worst learned rollouts plotted.
    With `observer` (False, the learned channel's pass time in s, or "auto": `select_pass_time`
    on the main size's rollouts of seed `seed` + 1, at most 64), also the run's channel behind the
    held-noise observer, and `observed-wave`; with `select_gains` then also the factors on the
    run's residual gains (`select_residual_gains`, the same rollouts), which every row of the run's
    channel uses."""
    from .learned.load import NOT_CAUSAL
    from .plotting.closed_loop import plot_rollout_per_channel, plot_tracking
    from .sim import params_from_dict
    from .sim.observer import PASS_TIME
    from .verify import closed_loop

    groups = dict(zip(("main", "extra"), closed_loop.default_conditions(cfg, quick)))
    params = params_from_dict(dict(cfg.params))
    selection = gain_selection = None
    # both choices are made on the main size's rollouts (at most 64) of another seed than the report's
    chooser = dict(rollouts=min(sizes["main"][0], closed_loop.SELECTION_ROLLOUTS), duration=sizes["main"][1],
                   seed=seed + closed_loop.SELECTION_SEED, progress=say)
    on_what = f"on {chooser['rollouts']} rollouts × {chooser['duration']:g} s of seed {chooser['seed']}"
    if observer == "auto":
        say(f"observer: its pass time for the run's channel, {on_what}")
        selection = closed_loop.select_pass_time(learned, cfg, params, **chooser)
        observer = selection["pass_time"]
    if select_gains:
        say(f"residual gains: how much of each side's residual to deploy, {on_what}")
        gain_selection = closed_loop.select_residual_gains(learned, cfg, params, pass_time=observer, **chooser)
        learned = learned.scaled_residuals(gain_selection["factors"]["master"], gain_selection["factors"]["slave"])
    on = observer is not False
    channels = closed_loop.compared_channels(learned, observer_sample_time=cfg.noise_sample_time if on else None,
                                             observer_pass_time=observer if on else PASS_TIME)
    force_seed = int(cfg.seed) + closed_loop.FORCE_SEED + int(seed)
    notes = {} if learned.causal else {"learned": NOT_CAUSAL}
    if gain_selection:
        g = gain_selection["factors"]
        notes["learned"] = (f"residual gains × {g['master']:g} (master), × {g['slave']:g} (slave): chosen among "
                            f"factors {', '.join(format(x, 'g') for x in closed_loop.GAIN_FACTORS)} per side on "
                            f"{gain_selection['rollouts']} rollouts × {gain_selection['duration_s']:g} s of seed "
                            f"{gain_selection['seed']}, behind the observer inside the controller, by the worst "
                            "rollout; every row of the run's channel (bare, behind the observer) deploys them")
    if on:
        obs = channels[closed_loop.OBSERVED]
        tried = ", ".join(format(r["pass_time"], "g") for r in selection["rows"]) if selection else ""
        chosen = "" if selection is None else (
            f" (chosen among {tried} s on {selection['rollouts']} rollouts × {selection['duration_s']:g} s of seed "
            f"{selection['seed']}, inside the controller, by its worst rollout)")
        notes[closed_loop.OBSERVED] = (f"behind the held-noise observer: the run's channel on each port's clean estimate "
                                       f"plus its noise high-passed at {obs.pass_time:g} s{chosen}, with a "
                                       f"{obs.charge:g} J energy reserve per port (docs/channels.md); `observed-wave` "
                                       f"is the modified wave law behind it, at the same pass time")
    loop = {"rows": [], "pc_effect": [], "force_seed": force_seed, "sizes": {}, "notes": notes, "plots": [],
            "seconds": 0.0, "pass_time_selection": selection, "gain_selection": gain_selection}
    for group, conditions in groups.items():
        if not conditions:
            continue
        n_rollouts, duration = sizes[group]
        setup, force = closed_loop.held_out_rollouts(cfg, n_rollouts, duration, seed)
        part = closed_loop.run(channels, conditions, force, params, setup, progress=say)
        for r in part["rows"]:
            r["duration_s"] = duration
        loop["rows"] += part["rows"]
        loop["pc_effect"] += part["pc_effect"]
        loop["sizes"][group] = {"rollouts": n_rollouts, "duration_s": duration}
        loop["seconds"] += part["seconds"]
        for w in part["worst"]:
            name = f"verify_worst_rollout_{len(loop['plots'])}.png"
            plot_rollout_per_channel(w, out / name, title=f"worst learned rollout (#{w['index']} of {n_rollouts}) "
                                                          f"under {w['condition'].describe()}: every channel on "
                                                          "its inputs and draws")
            loop["plots"].append(name)
    plot_tracking(loop["rows"], out / "verify_tracking.png",
                  title="closed-loop tracking on held-out inputs (" + "; ".join(
                      f"{k}: {v['rollouts']} rollouts × {v['duration_s']:g} s" for k, v in loop["sizes"].items()) + ")")
    loop["plots"].append("verify_tracking.png")
    if params.env_stiffness == 0 and params.env_damping == 0:
        loop["free_space_note"] = ("In free space F_e = 0, so the force RMS there is the RMS of the operator force "
                                   "F_h (equal for every channel without operator impedance); the contact and "
                                   "operator-impedance conditions tell the channels apart in force.")
    return loop


QUICK_ROLLOUTS = 4            # verify --quick: closed-loop rollouts per condition
QUICK_DURATION_S = 1.0        # verify --quick: closed-loop rollout length (at most the dataset's)


def passive_shares_line(result: dict) -> str:
    """'closed loop: the learned channel was passive in 50 % of its rollouts under <condition>; ...'"""
    parts = [f"{100 * r['share_passive']:.0f} % of its rollouts under {r['condition']}"
             for r in result["closed_loop"]["rows"] if r["channel"] == "learned"]
    return "closed loop: the learned channel was passive in " + "; ".join(parts)


# =========================================================================== sweep

def sweep(config_path, out, *, fresh: bool = False, quiet: bool = False) -> dict:
    """The sweep of a config file into `out`: one file per finished (channel, stiffness) group (a
    rerun with the same config keeps them; `fresh` redoes all), then sweep.json, sweep.md and
    sweep.png."""
    import dataclasses
    import hashlib
    import json

    from .io.atomic import check_output, write_text
    from .io.jsonfile import read_json, write_json
    from .plotting.sweep import plot_sweep
    from .sweep import load_sweep_config, run_group

    config = load_sweep_config(config_path)
    out = check_output(out, overwrite=True, folder=True, what="sweep folder")
    say = (lambda m: None) if quiet else (lambda m: print(m, flush=True))
    settings = json.dumps(dataclasses.asdict(config), sort_keys=True)
    digest = hashlib.sha256(settings.encode()).hexdigest()[:16]
    groups = [(c, k) for c in config.channels for k in config.env_stiffness]
    group_file = lambda channel, stiffness: out / "groups" / f"{channel}__Ke{stiffness:g}.json"  # noqa: E731
    _check_sweep_resume(out, digest, config_path, fresh, [group_file(c, k) for c, k in groups])
    rows, start = [], time.perf_counter()
    for index, (channel, stiffness) in enumerate(groups, 1):
        path = group_file(channel, stiffness)
        if path.exists() and not fresh:
            try:
                saved = read_json(path)
            except UserError:                       # a half-written file of a killed run: redo it
                saved = {}
            if isinstance(saved, dict) and saved.get("config_hash") == digest:
                rows += saved["rows"]
                say(f"[sweep {index}/{len(groups)}] {channel}, K_e={stiffness:g}: done earlier, kept")
                continue
        tick = time.perf_counter()
        group_rows = run_group(config, channel, stiffness)
        write_json(path, {"config_hash": digest, "rows": group_rows}, indent=1)
        rows += read_json(path)["rows"]             # as stored (non-finite numbers are null), as a resume reads them
        n_traj = len(config.conditions()) * config.n_inputs
        say(f"[sweep {index}/{len(groups)}] {channel}, K_e={stiffness:g}: {n_traj} rollouts of "
            f"{config.duration:g} s in {time.perf_counter() - tick:.1f} s")
    result = {"config": dataclasses.asdict(config), "config_hash": digest, "rows": rows,
              "wall_s": time.perf_counter() - start}
    write_json(out / "sweep.json", result, indent=1)
    write_text(out / "sweep.md", sweep_markdown(config, rows))
    plot_sweep(rows, [out / "sweep.png"], title=_sweep_title(config))
    say(f"[sweep] wrote {out / 'sweep.json'}, {out / 'sweep.md'} and {out / 'sweep.png'}")
    return result


def _check_sweep_resume(out: Path, digest: str, config_path, fresh: bool, group_files: list[Path]) -> None:
    """A sweep folder is resumed only by the config that made it: results (sweep.json, the files of
    this config's groups) of another config are never replaced without `fresh` (the README's rule
    for resumable outputs). With `fresh` the old sweep.json goes at once, so that a fresh run
    killed half-way resumes with its own config."""
    from .io.jsonfile import read_json

    if fresh:
        (out / "sweep.json").unlink(missing_ok=True)
        return
    for path in [out / "sweep.json", *group_files]:
        try:
            saved = read_json(path) if path.is_file() else {}
        except UserError:                           # a half-written file of a killed run: redone anyway
            continue
        if isinstance(saved, dict) and saved.get("config_hash") not in (None, digest):
            raise UserError(f"sweep folder {out} holds results of another config than {config_path}; pass --fresh "
                            "to replace them, or choose another --out")


def _sweep_title(config) -> str:
    return (f"{config.n_inputs} operator inputs ({config.force}) of {config.duration:g} s per condition, "
            f"noise {config.noise_mode}")


def _cell(value, spec: str) -> str:
    return "–" if value is None or (isinstance(value, float) and not math.isfinite(value)) else format(value, spec)


def sweep_markdown(config, rows) -> str:
    contact = any(r["env_stiffness"] != 0 for r in rows)
    lines = ["# Sweep", "",
             f"{config.n_inputs} operator inputs (`{config.force}`) of {config.duration:g} s per condition, "
             f"noise mode {config.noise_mode}. Position and force tracking are RMS of x_m − x_s and F_h − F_e, "
             "pooled over every step of the healthy rollouts (– when every rollout diverged); min E is the lowest "
             "channel energy E(t) over all rollouts and times, E(0) = 0 included (0: no rollout's channel ever gave "
             "back more energy than it had absorbed; negative: the most energy one generated); passive is the share "
             "of rollouts whose energy never went below −10⁻⁶·max(1 J, max|E|) (float rounding) and that did not "
             "diverge (`teleop_jax/evaluate.py`, the definitions verify uses).", ""]
    if any(r["env_stiffness"] == 0 for r in rows):
        lines += ["In free space (K_e = 0, and the paper's operator without impedance) F_e = 0 and F_h = F_h*, "
                  "so the force RMS there is the RMS of the operator's force itself, the same for every channel: "
                  "it says nothing about the channel. "
                  + ("Only the rows with K_e > 0 (contact) compare force tracking." if contact else
                     "This sweep has no contact rows (K_e > 0), so its force column compares nothing."), ""]
    lines += ["| channel | K_e [N/m] | delay [s] | jitter var [s²] | noise power | position RMS [m] | force RMS [N] "
              "| min E [J] | passive | diverged |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['channel']} | {r['env_stiffness']:g} | {r['delay']:g} | {r['jitter_variance']:g} "
                     f"| {r['noise_power']:g} | {_cell(r['position_rms_m'], '.4g')} | {_cell(r['force_rms_N'], '.4g')} "
                     f"| {_cell(r['min_energy_J'], '.3g')} | {r['share_passive']:.0%} | {r['share_diverged']:.0%} |")
    return "\n".join(lines) + "\n"


# =========================================================================== paper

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


def paper_pipeline(out, *, quick: bool = False, seed: int = 0, quiet: bool = False) -> tuple[Path, Path, Path]:
    """The demo's learning and sweep stages into ``out/pipeline`` (finished stages kept): (run, dataset,
    sweep folder). `quick`: tiny sizes (about a minute)."""
    from .io.atomic import write_text

    root = Path(out) / "pipeline"
    sweep_config = None
    if quick:
        sweep_config = root / "sweep-quick.toml"
        write_text(sweep_config, QUICK_SWEEP)
    demo(root, stages=("data", "tune", "train", "verify", "sweep"), duration=1.0, seed=seed,
         tune_trials=1 if quick else 3, learn_preset="tiny" if quick else "small",
         data_overrides=QUICK_DATA if quick else {}, sweep_config=sweep_config, quiet=quiet)
    return root / "run", root / "data" / "small.h5", root / "sweep"


def _predictions(run_dir: Path, data_path: Path | None):
    """Test-split targets, base-learner (member) and stacked predictions, wave-channel outputs, in
    newtons, of a run of either recipe. The dataset is the run's own (as its manifest records it)
    unless `data_path` is given."""
    from .ensemble import run as runlib
    from .ensemble.stacking import predict_stack
    from .learned.load import recipe_of

    if recipe_of(run_dir) == "causal":
        return _predictions_causal(run_dir, data_path)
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


def _predictions_causal(run_dir: Path, data_path: Path | None):
    from .ensemble import run as runlib
    from .io.jsonfile import read_json
    from .learned import run as causal
    from .learned.data import causal_data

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


def _split_figure(ds, stem: str) -> list[str]:
    """The paper's dataset-split figure (train, test, the folds, the validation slice)."""
    from . import publish
    from .data.windows import band_bounds
    from .plotting.data import plot_splits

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
    from . import publish
    from .io.atomic import check_output, copy_file, write_text
    from .io.jsonfile import read_json, write_json
    from .plotting.sweep import plot_sweep
    from .verify import report as verify_report

    start = time.perf_counter()
    out = Path(out)
    check_output(out / "paper.json", overwrite=overwrite, what="paper output")
    run_dir = Path(run_dir)
    say = _say(quiet, "[paper] ")
    if sweep_dir is not None and not (Path(sweep_dir) / "sweep.json").is_file():
        raise UserError(f"--sweep {sweep_dir}: no sweep.json there (not a folder of `teleop-jax sweep`)")
    p = _predictions(run_dir, Path(data) if data else None)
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

    recipe = p["recipe"]
    tables("table2", publish.table2(stored["test"]["metrics"], recipe))
    if recipe == "causal":
        train_s = {name: sum(side["timings_s"].get(name, 0.0) for side in stored["sides"].values())
                   for name in ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm")}
        train_s["total"] = stored["train_s"]
        tables("table3", publish.table3(train_s, {"stack": stored["test"]["inference_s"]}, recipe))
    else:
        tables("table3", publish.table3(stored["train_s"], dict(stored["test"]["inference_s"])))
    stability = _paper_stability(verify_result)
    tables("stability", publish.stability_table(stability))

    say("figures")
    stem = lambda n: str(out / n)  # noqa: E731
    names = lambda paths: [Path(x).name for x in paths]  # noqa: E731
    written["fig_splits"] = names(_split_figure(p["ds"], stem("fig_splits")))
    labels = publish.LEARNER_LABELS if recipe == "paper" else publish.CAUSAL_LABELS
    written["fig_base_predictions"] = names(publish.plot_predictions(
        p["t"], p["target"], {labels[n]: v for n, v in p["base"].items()}, stem("fig_base_predictions"),
        "Base learners on the test set (the meta-learner's features)"))
    written["fig_meta_predictions"] = names(publish.plot_predictions(
        p["t"], p["target"], {labels["stack"]: p["stack"]}, stem("fig_meta_predictions"),
        "Meta-learner's final predictions on the test set" if recipe == "paper"
        else "The network-causal channel's outputs on the test set (its streaming function)"))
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
        write_text(out / "verify.md", verify_report.markdown(verify_result, figure_names=renamed))
        written["verify"] = ["verify.md"]

    total = time.perf_counter() - start
    lines = ["# The paper's tables and figures, from our runs", "",
             f"Run `{run_dir}` ({'paper recipe, not network-causal: it reads the remote port current sample' if recipe == 'paper' else 'network-causal recipe'}; "
             f"dataset `{data_path}`, {p['target'].shape[0]} test samples). "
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
    body = {"run": str(run_dir), "data": str(data_path), "files": written, "stability": stability, "wall_s": total}
    write_json(out / "paper.json", body)
    return body


# =========================================================================== demo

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
    from .io.atomic import write_text

    if sweep_config:
        return Path(sweep_config)
    shipped = Path(__file__).resolve().parents[1] / "sweeps" / "small.toml"
    if shipped.is_file():
        return shipped
    path = out / "sweep-small.toml"
    write_text(path, SMALL_SWEEP)
    return path


def demo(out, *, stages=STAGES, duration: float = 20.0, seed: int = 0, tune_trials: int = 3,
         learn_preset: str = "small", data_overrides: dict | None = None, sweep_config=None, fresh: bool = False,
         quiet: bool = False) -> dict:
    """The whole pipeline on the small preset, each stage in a subfolder of `out`, and `report.md`
    linking each stage's report. A stage whose output is complete (for the responses: of the same
    duration and seed) is kept, so a killed demo rerun resumes; `fresh` redoes all."""
    from .data.config import config_from_dict, preset
    from .io.atomic import check_output, write_text
    from .io.jsonfile import read_json, write_json

    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        raise UserError(f"unknown stage(s) {unknown}; choose from {','.join(STAGES)}")
    stages = [s for s in STAGES if s in stages]          # in pipeline order
    out = check_output(out, overwrite=True, folder=True, what="demo folder")
    if "verify" in stages and "train" not in stages and not (out / "run" / "metrics.json").exists():
        raise UserError("stage verify needs a trained run: add stage train")
    say = _say(quiet, "[demo] ", sys.stdout)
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
            if fresh and db.exists():
                db.unlink()
            tune(data, best, learner="cnn_lstm", recipe="causal", preset=learn_preset, trials=tune_trials,
                 storage=f"sqlite:///{db}", seed=seed, overwrite=True, quiet=quiet)
        elif stage == "train":
            train(data, run_dir, recipe="causal", preset=learn_preset, params=best if best.exists() else None,
                  seed=seed, overwrite=True, quiet=quiet)
        elif stage == "verify":
            verify(run_dir, data=data, quick=True, seed=seed, overwrite=True, quiet=quiet)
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
    report = ["# teleop-jax demo", "",
              "The whole pipeline on the embedded small default. Each stage's own report:", "",
              "| stage | report | what | wall time [s] |", "|---|---|---|---|", *rows, "",
              f"This run: {total:.1f} s; the times above are each stage's last real run (a stage whose "
              "output was complete is kept, not rerun).", ""]
    write_text(out / "report.md", "\n".join(report))
    say(f"wrote {out / 'report.md'} in {total:.1f} s")
    return {"stages_s": timings, "total_s": total, "report": str(out / "report.md")}
