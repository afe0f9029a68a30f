"""Optuna objective for one member of the network-causal recipe (`teleop-jax tune --recipe causal`).

A trial fits the linear member and the tuned member on both sides with two folds (the out-of-fold
columns are not needed to score a member; two is the least `fit_side` takes) and returns the mean
over the sides of the member's validation RMSE on standardised residual targets. The networks'
epochs run from Python, so the per-epoch validation MSE reaches Optuna's pruner while the trial
trains, and a pruned trial stops there.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from ..errors import UserError
from ..models.presets import apply_overrides
from .config import MEMBERS, CausalConfig
from .data import causal_data
from ..sim.received import SIDES
from .fit import fit_side


# The search space, once: each tuned member's own parameters (trial parameter -> config field,
# beyond the common window, learning rate and chunk), the categorical choices, the numeric ranges
# and which of those are sampled on a log scale.
SPACE = {"cnn_lstm": {"units": "cnn_units", "filters": "cnn_filters", "kernel": "cnn_kernel"},
         "lstm_kmeans_rf": {"units": "lstm_units", "n_clusters": "n_clusters", "n_estimators": "n_estimators",
                            "max_depth": "max_depth"},
         "prophet_lstm": {"units": "prophet_lstm_units"}}
CHOICES = {"window": (16, 32, 64), "chunk": (128, 256, 512), "kernel": (3, 5, 7)}
RANGES = {"learning_rate": (3e-4, 1e-2), "units": (8, 64), "filters": (4, 32), "n_clusters": (2, 8),
          "n_estimators": (10, 60), "max_depth": (4, 14), "changepoint_prior_scale": (1e-3, 0.5)}
LOG = {"learning_rate", "units", "filters", "n_estimators", "changepoint_prior_scale"}


def _check_member(learner: str) -> None:
    if learner not in SPACE:
        raise UserError(f"unknown causal member {learner!r}; choose from {', '.join(MEMBERS)}")


def suggest(trial, learner: str) -> dict:
    """Nested overrides of a `CausalConfig` for one trial (the `train --params` "causal" table)."""
    _check_member(learner)

    def pick(name):
        if name in CHOICES:
            return trial.suggest_categorical(name, list(CHOICES[name]))
        low, high = RANGES[name]
        draw = trial.suggest_float if isinstance(low, float) else trial.suggest_int
        return draw(name, low, high, log=name in LOG)

    out = {"window": pick("window"), "train": {"learning_rate": pick("learning_rate"), "chunk": pick("chunk")}}
    out |= {field: pick(name) for name, field in SPACE[learner].items()}
    if learner == "prophet_lstm":
        out["prophet"] = {"changepoint_prior_scale": pick("changepoint_prior_scale")}
    return out


def preset_trial(learner: str, base: CausalConfig) -> dict | None:
    """The trial parameters of the preset `base` itself, for a study's first trial (so that its best
    is never worse on the objective than training with the preset untuned), or None where a value
    lies outside `suggest`'s space (the `tiny` preset's window of 8, say)."""
    _check_member(learner)
    params = {"window": base.window, "learning_rate": base.train.learning_rate, "chunk": base.train.chunk}
    params |= {name: getattr(base, field) for name, field in SPACE[learner].items()}
    if learner == "prophet_lstm":
        params["changepoint_prior_scale"] = base.prophet.changepoint_prior_scale
    inside = all(v in CHOICES[k] if k in CHOICES else RANGES[k][0] <= v <= RANGES[k][1] for k, v in params.items())
    return params if inside else None


def make_objective(learner: str, base: CausalConfig, ds, prep, progress=None):
    """The Optuna objective of one member; `progress(text)` hears every epoch of every trial (a
    trial takes minutes: a bar of complete trials alone would stay still that long)."""
    import optuna

    data = causal_data(ds, prep, 2)
    base = dataclasses.replace(base, members=(learner,), n_folds=2, combinations=("select",), tolerance=0.0)

    def objective(trial):
        cfg = apply_overrides(base, suggest(trial, learner), "causal")
        trial.set_user_attr("worker", f"{os.uname().nodename}:{os.getpid()}")
        start = time.perf_counter()
        steps = {"n": 0}

        def report(message, side):               # "…: epoch E, validation MSE lo..hi" from the trainer
            if ": epoch " in message and learner in message:
                if progress is not None:
                    progress(f"trial {trial.number}, {side}: {message[message.index('epoch'):]}")
                low = float(message.rsplit("MSE ", 1)[1].split("..")[0])
                trial.report(low, steps["n"])
                steps["n"] += 1
                if trial.should_prune():
                    raise optuna.TrialPruned()

        scores = [fit_side(side, data.sides[side], data, cfg,
                           progress=lambda message, side=side: report(message, side)).report["validation_mse"]
                  [f"select:{learner}"] for side in SIDES]
        rmse = np.sqrt(np.asarray(scores, np.float64))
        for side, value in zip(SIDES, rmse):
            trial.set_user_attr(f"rmse_{side}", float(value))
        trial.set_user_attr("seconds", time.perf_counter() - start)
        value = float(rmse.mean())
        if not np.isfinite(value):
            raise optuna.TrialPruned()
        return value

    return objective


def overrides_from_params(learner: str, params: dict) -> dict:
    import optuna

    return suggest(optuna.trial.FixedTrial(params), learner)
