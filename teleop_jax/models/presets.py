"""Named sets of learner configs for `teleop-jax train` / `tune`, and parameter overrides.

* ``paper``: the paper's Table 4 (the config dataclasses' defaults) and the Table 4 meta-learner.
* ``small``: minutes on 2 cores for `generate --preset small` data: small networks, few epochs,
  few trees. Prophet's trend is ``flat`` there (see docs/learn.md: a linear trend extrapolated
  backwards into an earlier fold spoils the out-of-fold meta-features).
* ``tiny``: the tests' sizes (seconds).

Overrides (``train --params FILE``, written by ``tune``) are nested tables keyed by learner name,
then by config field, e.g. ``{"cnn_lstm": {"net": {"units": 32}, "train": {"learning_rate": 0.003}}}``;
``"meta"`` and ``"stack"`` address the meta-learner and the stacking settings. Unknown names are
errors.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from teleop_jax.errors import UserError
from teleop_jax.io.jsonfile import read_json
from teleop_jax.io.toml import read_toml

from .config import (CNNLSTMConfig, CNNLSTMLearnerConfig, LSTMConfig, LSTMKMRFConfig, MetaConfig,
                     ProphetConfig, ProphetLSTMConfig, TrainConfig)

PRESETS = ("small", "paper", "tiny")


def learner_configs(preset: str, seed: int = 0) -> dict:
    """{learner name: config, "meta": MetaConfig} of a preset."""
    if preset == "paper":
        tc = TrainConfig(seed=seed)
        return {"prophet_lstm": ProphetLSTMConfig(train=tc),
                "lstm_kmeans_rf": LSTMKMRFConfig(train=tc, random_state=seed),
                "cnn_lstm": CNNLSTMLearnerConfig(train=tc),
                "meta": MetaConfig(random_state=seed)}
    if preset == "small":
        tc = TrainConfig(learning_rate=3e-3, batch_size=64, max_epochs=8, patience=3, eval_batch=512, seed=seed)
        return {"prophet_lstm": ProphetLSTMConfig(prophet=ProphetConfig(growth="flat", n_changepoints=5),
                                                  lstm=LSTMConfig(units=16), train=tc),
                "lstm_kmeans_rf": LSTMKMRFConfig(lstm=LSTMConfig(units=24), train=tc, n_clusters=5,
                                                 n_estimators=30, max_depth=12, random_state=seed),
                "cnn_lstm": CNNLSTMLearnerConfig(net=CNNLSTMConfig(filters=16, kernel_size=5, units=24,
                                                                   dense_units=16), train=tc),
                "meta": MetaConfig(n_estimators=100, learning_rate=0.1, max_depth=4, random_state=seed)}
    if preset == "tiny":
        tc = TrainConfig(learning_rate=1e-2, batch_size=32, max_epochs=5, patience=3, eval_batch=256, seed=seed)
        return {"prophet_lstm": ProphetLSTMConfig(prophet=ProphetConfig(growth="flat", n_changepoints=3),
                                                  lstm=LSTMConfig(units=8), train=tc),
                "lstm_kmeans_rf": LSTMKMRFConfig(lstm=LSTMConfig(units=8), train=tc, n_clusters=3,
                                                 n_estimators=5, max_depth=6, random_state=seed),
                "cnn_lstm": CNNLSTMLearnerConfig(net=CNNLSTMConfig(filters=8, kernel_size=3, units=8,
                                                                   dense_units=8), train=tc),
                "meta": MetaConfig(n_estimators=10, learning_rate=0.3, max_depth=3, random_state=seed)}
    raise UserError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")


def apply_overrides(config, overrides: dict, where: str = ""):
    """`config` (a frozen dataclass) with the nested `overrides` applied (a new object)."""
    if not isinstance(overrides, dict):
        raise UserError(f"parameters for {where or type(config).__name__} must be a table, got {overrides!r}")
    fields = {f.name: f for f in dataclasses.fields(config)}
    changes = {}
    for name, value in overrides.items():
        path = f"{where}.{name}" if where else name
        if name not in fields:
            raise UserError(f"unknown parameter {path!r}; known: {', '.join(fields)}")
        current = getattr(config, name)
        if dataclasses.is_dataclass(current):
            changes[name] = apply_overrides(current, value, path)
        else:
            if isinstance(current, tuple) and isinstance(value, list):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            changes[name] = value
    try:
        return dataclasses.replace(config, **changes)
    except (TypeError, ValueError) as err:
        raise UserError(f"bad parameter for {where or type(config).__name__}: {err}") from None


def read_params(path) -> dict:
    """A parameter file: JSON (``.json``) or TOML. As written by `tune`, the overrides may sit under
    a ``"params"`` key next to other information (study, value)."""
    path = Path(path)
    if path.suffix == ".json":
        data = read_json(path, "parameter file")
    else:
        data = read_toml(path, "parameter file")
    if not isinstance(data, dict):
        raise UserError(f"parameter file {path} must hold a table")
    return data.get("params", data)


def with_overrides(configs: dict, overrides: dict) -> dict:
    """Apply `{name: nested overrides}` to the configs of `learner_configs` (plus "stack")."""
    out = dict(configs)
    for name, values in overrides.items():
        if name == "stack":
            continue
        if name not in out:
            raise UserError(f"parameters for unknown learner {name!r}; known: {', '.join(sorted(out))}")
        out[name] = apply_overrides(out[name], values, name)
    return out


def config_dict(c):
    """A config dataclass as a plain, JSON-able nested dict."""
    if dataclasses.is_dataclass(c):
        return {f.name: config_dict(getattr(c, f.name)) for f in dataclasses.fields(c)}
    if isinstance(c, tuple):
        return [config_dict(v) for v in c]
    return c
