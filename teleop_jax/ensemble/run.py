"""A training run end to end: dataset → stack → metrics (Tables 2 and 3) → run folder, and back.

Used by `teleop-jax train` and `teleop-jax predict`. A run folder (`io/run_folder.py`) holds the
stack's artifacts (`ensemble/artifacts.py`: ``manifest.json`` and the model files), ``baselines.npz``
(the ridge filter's coefficients), ``metrics.json`` and ``metrics.md``, every file with its SHA-256
in the manifest, whose ``recipe`` is ``paper``. Its ``extra.run`` records what
`predict` needs to rebuild the same test rows: the dataset's content hash, window, stride, the
scalers (float32 values, exact in JSON), the presets and configs.

Baselines scored next to the learners, on the same test windows:

* ``wave_baseline``: what the modified wave channel itself delivers under the disturbance — the
  dataset's *disturbed* rollout N1 / M2 at each window's last sample, against the ideal targets.
  This is the number to beat.
* ``ridge_baseline``: a plain linear filter, ridge regression (alpha 1) from the flattened
  standardised window to the standardised targets.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np

from teleop_jax.data.dataset import load_dataset
from teleop_jax.data.windows import Scaler, gather
from teleop_jax.ensemble.artifacts import load_stack
from teleop_jax.ensemble.stacking import score_stack, timeline_times
from teleop_jax.errors import UserError
from teleop_jax.io import run_folder
from teleop_jax.io.jsonfile import read_json
from teleop_jax.models import metrics as metrics_lib

RUN_VERSION = 1      # of the run record (manifest extra.run); the stack artifact has its own version
METRICS_JSON = "metrics.json"
METRICS_MD = "metrics.md"
BASELINES = "baselines.npz"
OUTPUT_NAMES = ("N1", "M2")


class Split:
    """One split's rows: standardised windows X, targets y, Prophet times t, wave-channel outputs."""

    def __init__(self, X, y, t, y_wave, y_phys):
        self.X, self.y, self.t, self.y_wave, self.y_phys = X, y, t, y_wave, y_phys


class Scalers:
    """The run's two scalers (`teleop_jax.data.Scaler`, fit on the fit part): `inputs` for the
    windows (M1, N2, T_d), `targets` for (N1, M2). Stored in the run manifest as float32 lists
    (``in_mean``, ``in_scale``, ``out_mean``, ``out_scale``), exact in JSON."""

    def __init__(self, in_mean, in_scale, out_mean, out_scale):
        f = lambda v: np.asarray(v, np.float32)  # noqa: E731
        self.inputs = Scaler(f(in_mean), f(in_scale))
        self.targets = Scaler(f(out_mean), f(out_scale))

    @classmethod
    def of(cls, prep):
        return cls(prep.input_scaler.mean, prep.input_scaler.scale, prep.target_scaler.mean, prep.target_scaler.scale)

    # the four arrays by name (the manifest's keys; the closed loop reads them so)
    in_mean = property(lambda self: self.inputs.mean)
    in_scale = property(lambda self: self.inputs.scale)
    out_mean = property(lambda self: self.targets.mean)
    out_scale = property(lambda self: self.targets.scale)

    def to_dict(self):
        return {k: getattr(self, k).tolist() for k in ("in_mean", "in_scale", "out_mean", "out_scale")}


def load_data(path, window: int | None = None, stride: int | None = None):
    """(dataset, prepared) with the dataset's own preprocessing, window / stride overridable."""
    ds = load_dataset(path)
    overrides = {k: v for k, v in (("window", window), ("stride", stride)) if v is not None}
    prep = ds.prepare(**overrides)
    if prep.input_scaler.mean.shape[0] != 3:
        raise UserError(f"{path}: the learners take 3 inputs (M1, N2, T_d); this dataset has "
                        f"{prep.input_scaler.mean.shape[0]} (independent_directions?)")
    return ds, prep


def split(ds, prep, name: str, scalers: Scalers) -> Split:
    """The rows of split `name`, standardised with `scalers` (the run's, not necessarily `prep`'s)."""
    windows = prep.splits.windows[name]
    if windows.shape[0] == 0:
        raise UserError(f"{ds.path}: split {name!r} holds no window")
    w = prep.splits.window
    x, y = gather(prep.inputs, prep.targets, windows, w)
    X = scalers.inputs.transform(x).astype(np.float32)
    yz = scalers.targets.transform(y).astype(np.float32)
    traj, end = windows[:, 0], windows[:, 1] + w - 1
    wave = np.stack([ds.arrays["disturbed/N1"][traj, end], ds.arrays["disturbed/M2"][traj, end]], axis=1)
    t = timeline_times(windows, prep.splits.n_samples, w, ds.config.sample_time)
    return Split(X, yz, t, wave.astype(np.float32), y.astype(np.float32))


# --------------------------------------------------------------------------- ridge baseline

def fit_ridge(X, y, alpha: float = 1.0):
    """(coef (2, w·3), intercept (2,)) of ridge regression on flattened windows (float64)."""
    from sklearn.linear_model import Ridge

    r = Ridge(alpha=alpha).fit(X.reshape(X.shape[0], -1).astype(np.float64), y.astype(np.float64))
    return np.asarray(r.coef_, np.float64), np.asarray(r.intercept_, np.float64)


def ridge_predict(coef, intercept, X):
    return (X.reshape(X.shape[0], -1).astype(np.float64) @ coef.T + intercept).astype(np.float32)


def ridge_bytes(coef, intercept) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, ridge_coef=coef, ridge_intercept=intercept)
    return buf.getvalue()


# --------------------------------------------------------------------------- scoring

def score(stack, data: Split, scalers: Scalers, ridge, registry=None) -> dict:
    """Test metrics of the stack and every refit base learner (`stacking.score_stack`) and of both
    baselines, with inference seconds per learner. The same code runs in `train` and `predict`, so
    the numbers agree."""
    report = score_stack(stack, data.X, data.y, mean=scalers.out_mean, scale=scalers.out_scale, t=data.t,
                         registry=registry)
    out, inference = report["metrics"], report["inference_s"]
    start = time.perf_counter()
    out["ridge_baseline"] = metrics_lib.evaluate(data.y, ridge_predict(*ridge, data.X), mean=scalers.out_mean,
                                                 scale=scalers.out_scale, standardised_input=True)
    inference["ridge_baseline"] = time.perf_counter() - start
    out["wave_baseline"] = metrics_lib.evaluate(data.y_phys, data.y_wave, mean=scalers.out_mean,
                                                scale=scalers.out_scale)
    return report


def metrics_only(report: dict) -> dict:
    """The deterministic part of a test report (no timings): what `predict` must reproduce."""
    return json.loads(json.dumps(report["metrics"]))


def markdown(result: dict) -> str:
    """Tables 2 and 3 as Markdown: metrics per output and model, then times."""
    test = result["test"]
    m = test["metrics"]
    order = [k for k in ("stack", "prophet_lstm", "lstm_kmeans_rf", "cnn_lstm", "ridge_baseline", "wave_baseline")
             if k in m]
    lines = [f"# Learned channel: test metrics ({test['n_rows']} windows)", "",
             f"Dataset `{result['dataset']['path']}` (content hash {result['dataset']['content_hash'][:12]}…), "
             f"window {result['dataset']['window']}, stride {result['dataset']['stride']}, preset "
             f"`{result['preset']}`.", "",
             "Standardised: targets z-scored with the fit part's scaler; the paper's percentages are 100 × these.",
             "", "**Paper recipe — not network-causal: reads the remote port's current sample.** The model maps "
             "both ports' current windows to (N1, M2); as a channel it would see what has not crossed the network "
             "yet. The network-causal recipe is `train --recipe causal` (the default).", ""]
    for units in ("standardised", "physical"):
        lines += [f"## {units.capitalize()} units", "",
                  "| model | output | RMSE | MAE | MSE | R² |", "|---|---|---|---|---|---|"]
        for name in order:
            for out in OUTPUT_NAMES:
                v = m[name][units][out]
                lines.append(f"| {name} | {out} | {v['rmse']:.5g} | {v['mae']:.5g} | {v['mse']:.5g} | {v['r2']:.5f} |")
        lines.append("")
    lines += ["## Times (seconds)", "", "| model | training | test inference |", "|---|---|---|"]
    train_s = result["train_s"]
    for name in order:
        if name == "wave_baseline":
            continue
        lines.append(f"| {name} | {train_s.get(name, float('nan')):.3f} | {test['inference_s'].get(name, float('nan')):.4f} |")
    lines += ["", f"Stacked inference per window: {1e3 * test['inference_per_window_s']:.4f} ms "
                  f"(batch of {test['n_rows']}). Total training: {train_s['total']:.1f} s.", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- run folder

def read_run(path):
    """(stack, run info, ridge, stored metrics) of a run folder; any problem is a one-line UserError.

    Runs written before the manifest listed every file (only the stack's) still load: their
    ``baselines.npz`` is checked against the run record's ``baselines_sha256``."""
    root = Path(path)
    manifest = run_folder.read_manifest(root)
    run = (manifest.get("extra") or {}).get("run")
    if not isinstance(run, dict) or run.get("format") != run_folder.RUN_FORMAT:
        raise UserError(f"{root} is not a teleop-jax training run (its manifest has no run record)")
    if run.get("version") != RUN_VERSION:
        raise UserError(f"{root} was written as run format version {run.get('version')} "
                        f"(teleop-jax {run.get('teleop_jax')}); this teleop-jax reads version {RUN_VERSION}")
    stack = load_stack(root)                     # checks format, version and every listed file's SHA-256
    listed = manifest.get("files", {})
    data = run_folder.read_files(root, {BASELINES: listed.get(BASELINES, run["baselines_sha256"])})
    with np.load(io.BytesIO(data[BASELINES]), allow_pickle=False) as z:
        ridge = (z["ridge_coef"], z["ridge_intercept"])
    if not (root / METRICS_JSON).is_file():
        raise UserError(f"{root}: file {METRICS_JSON} named in the manifest is missing")
    stored = read_json(root / METRICS_JSON)
    return stack, run, ridge, stored
