"""Hyperparameter tuning of one base learner: an Optuna TPE study in a persistent storage.

The objective fits the learner on the dataset's fit part (early stopping on the validation part)
and returns the validation RMSE on standardised targets (mean over N1 and M2). The study lives in
an `optuna.storages.RDBStorage` given by URL (SQLite file by default; ``postgresql://...`` for
several machines), created or loaded by name (``load_if_exists``), so a killed and rerun study
keeps every finished trial and several worker processes share one study. With a heartbeat, a trial
left RUNNING by a killed worker is marked FAIL after the grace period by the next worker and
re-queued once with the same parameters (`RetryHeartbeatStaleTrialCallback`).

Pruning: the network's validation MSE after every epoch is reported as the trial's intermediate
value (from inside the compiled training program, through a host callback); Optuna's median pruner
decides after the network has trained (the epoch loop runs in one XLA program that a callback
cannot stop), so a pruned trial skips what follows it: scoring, and for LSTM-KMeans-RF the
K-Means and forest. `teleop_jax.pipeline.tune` runs a study to a number of complete trials.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import time
import warnings
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..io.atomic import write_text
from ..io.files import file_lock
from ..io.jsonfile import dumps
from ..models import presets
from ..models import train as train_lib
from ..models.learners import LEARNERS

TUNABLE = ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm")


# --------------------------------------------------------------------------- search space

def _net_common(trial, preset):
    big = preset == "paper"
    return {"units": trial.suggest_int("units", 8, 128 if big else 64, log=True),
            "dropout": trial.suggest_float("dropout", 0.0, 0.5)}


def _train_common(trial):
    return {"learning_rate": trial.suggest_float("learning_rate", 1e-4, 3e-2, log=True),
            "batch_size": trial.suggest_categorical("batch_size", [32, 64, 128, 256])}


def suggest(trial, learner: str, preset: str = "small") -> dict:
    """Nested overrides of one learner's config for a trial (the `train --params` format)."""
    net = _net_common(trial, preset)
    tr = _train_common(trial)
    if learner == "cnn_lstm":
        net.update(filters=trial.suggest_int("filters", 8, 64, log=True),
                   kernel_size=trial.suggest_categorical("kernel_size", [3, 5, 7]),
                   dense_units=trial.suggest_int("dense_units", 8, 64, log=True))
        return {"net": net, "train": tr}
    if learner == "lstm_kmeans_rf":
        return {"lstm": net, "train": tr,
                "n_clusters": trial.suggest_int("n_clusters", 2, 8),
                "n_estimators": trial.suggest_int("n_estimators", 10, 150, log=True),
                "max_depth": trial.suggest_int("max_depth", 4, 20),
                "tab_lags": trial.suggest_int("tab_lags", 1, 4)}
    if learner == "prophet_lstm":
        return {"lstm": net, "train": tr,
                "prophet": {"changepoint_prior_scale": trial.suggest_float("changepoint_prior_scale", 1e-3, 0.5,
                                                                           log=True),
                            "growth": trial.suggest_categorical("growth", ["flat", "linear"]),
                            "seasonality_mode": trial.suggest_categorical("seasonality_mode",
                                                                          ["additive", "multiplicative"])}}
    raise UserError(f"unknown learner {learner!r}; choose from {', '.join(TUNABLE)}")


def overrides_from_params(learner: str, params: dict, preset: str = "small") -> dict:
    """The nested overrides of a finished trial's flat `params` (replays `suggest`)."""
    import optuna

    return suggest(optuna.trial.FixedTrial(params), learner, preset)


# --------------------------------------------------------------------------- storage

_CREATION_RACE = ("already exists", "UNIQUE constraint failed", "duplicate key")


@contextlib.contextmanager
def _creation_lock(url: str):
    """For a SQLite file, an exclusive lock on a sibling file while the storage opens (and maybe
    creates its schema), so that workers starting together do not race; a no-op for servers.
    The lock file is removed by its holder before it lets go (a waiter that then holds the lock
    of a removed file sees so and takes the new one), so a clean exit leaves no ``.lock`` behind."""
    path = url[len("sqlite:///"):] if url.startswith("sqlite:///") else ""
    if not path or path == ":memory:":
        yield
        return
    with file_lock(Path(path).with_name(Path(path).name + ".lock")):
        yield


def open_storage(url: str, heartbeat: int = 30):
    """An RDBStorage for `url`; SQLite waits for locks (several workers) instead of failing."""
    import optuna

    kwargs = {}
    if url.startswith("sqlite"):
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": 120}}
    attempts = 10
    for attempt in range(attempts):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                if heartbeat and heartbeat > 0:
                    kwargs.update(heartbeat_interval=heartbeat, grace_period=4 * heartbeat,
                                  heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                                      max_retry=1))
                with _creation_lock(url):
                    return optuna.storages.RDBStorage(url, **kwargs)
        except ImportError as err:
            hint = " (PostgreSQL needs the psycopg driver: pip install 'psycopg[binary]')" if "postgres" in url else ""
            raise UserError(f"cannot open storage {safe_url(url)}: {err}{hint}") from None
        except Exception as err:  # sqlalchemy errors: bad URL, server down, unwritable file
            # Two workers opening a new storage at once race to create its tables; the loser
            # finds them made by the winner on the next try.
            if any(m in str(err) for m in _CREATION_RACE) and attempt < attempts - 1:
                time.sleep(0.2 * (attempt + 1))
                continue
            raise UserError(f"cannot open storage {safe_url(url)}: {str(err).splitlines()[0]}") from None


def safe_url(url: str) -> str:
    """The URL without a password."""
    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", url)


def load_or_create(storage, name: str, seed=None):
    import optuna

    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=5, constant_liar=True)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=1)
    return optuna.create_study(storage=storage, study_name=name, direction="minimize", sampler=sampler,
                               pruner=pruner, load_if_exists=True)


def n_complete(study) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))


# --------------------------------------------------------------------------- objective

def make_objective(learner: str, preset: str, data, quiet: bool = True):
    """Objective of one learner on (fit, validation) `data` = (Xf, yf, tf, Xv, yv, tv)."""
    import optuna


    Xf, yf, tf, Xv, yv, tv = data
    base = presets.learner_configs(preset)[learner]

    def objective(trial):
        overrides = suggest(trial, learner, preset)
        config = presets.apply_overrides(base, overrides, learner)
        trial.set_user_attr("worker", f"{os.uname().nodename}:{os.getpid()}")
        values: dict = {}

        def hook(epoch, active, value):          # members in order: average them per epoch
            if active:
                values.setdefault(epoch, []).append(value)

        start = time.perf_counter()
        with train_lib.epoch_progress(hook):
            model = LEARNERS[learner].fit(Xf, yf, Xv, yv, config, t=tf, t_val=tv)
        for epoch in sorted(values):
            trial.report(float(np.mean(values[epoch])), epoch)
        if values and trial.should_prune():
            raise optuna.TrialPruned()
        pred = LEARNERS[learner].predict(model, Xv, t=tv)
        rmse = np.sqrt(np.mean((np.asarray(pred, np.float64) - yv) ** 2, axis=0))
        trial.set_user_attr("rmse_N1", float(rmse[0]))
        trial.set_user_attr("rmse_M2", float(rmse[1]))
        trial.set_user_attr("seconds", time.perf_counter() - start)
        value = float(rmse.mean())
        if not np.isfinite(value):
            raise optuna.TrialPruned()
        return value

    return objective


# What a study minimises, written beside its best value (the number alone has no unit).
VALUE_MEANING = {
    "causal": "validation RMSE of the member's prediction of each side's residual target, mean of the master's and "
              "the slave's, in standardised units (1 = the target's standard deviation; lower is better)",
    "paper": "validation RMSE of the learner's prediction of N1 and M2, mean of the two, in standardised units "
             "(1 = the target's standard deviation; lower is better)",
}


def best_params(learner: str, trial_params: dict, preset: str) -> dict:
    """A trial's parameters as the paper recipe's `train --params` table: one table per learner."""
    return {learner: overrides_from_params(learner, trial_params, preset)}


def write_best(study, learner: str, preset: str, path: Path, storage_url: str, recipe: str = "paper",
               params_of=best_params) -> dict:
    """The best trial's parameters, in the `train --params` format (`params_of(learner,
    trial params, preset)`: the recipe's), to `path` (.json or .toml)."""
    best = study.best_trial
    params = params_of(learner, best.params, preset)
    body = {"learner": learner, "recipe": recipe, "study": study.study_name, "storage": safe_url(storage_url),
            "preset": preset, "value": best.value, "value_meaning": VALUE_MEANING[recipe], "trial": best.number,
            "trial_params": best.params, "params": params}
    write_text(path, _toml(body) if Path(path).suffix == ".toml" else dumps(body))
    return body


def _toml(body: dict) -> str:
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        return repr(v)

    lines, tables = [], []

    def walk(prefix, d):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if prefix:
            tables.append((prefix, scalars))
        else:
            lines.extend(f"{k} = {value(v)}" for k, v in scalars.items())
        for k, v in d.items():
            if isinstance(v, dict):
                walk(f"{prefix}.{k}" if prefix else k, v)

    walk("", body)
    for name, scalars in tables:
        lines += ["", f"[{name}]"] + [f"{k} = {value(v)}" for k, v in scalars.items()]
    return "\n".join(lines) + "\n"


