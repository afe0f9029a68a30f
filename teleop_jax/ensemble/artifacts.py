"""Fitted learners and stacks to disk and back, in formats that load without running code.

No pickle anywhere:

* Flax parameters: `flax.serialization.msgpack_serialize` of the parameter tree (``*.msgpack``).
* Prophet: `prophet.serialize.model_to_json` (``*.json``).
* XGBoost meta-learner: the booster's UBJSON (``meta.ubj``), loaded into a fresh `XGBRegressor`.
* scikit-learn K-Means and random forest: written as plain arrays (``*.npz``, read with
  ``allow_pickle=False``; an array file cannot carry code, and these arrays are what a JAX
  evaluation of the trees needs) — the cluster centres; each tree's children, split feature,
  threshold and leaf values — and loaded into `KMeansArrays` / `ForestArrays`
  (`teleop_jax.models.trees`), which reproduce scikit-learn's `predict` exactly.

A folder holds one artifact: ``manifest.json`` (format, version, kind, configs, library versions,
every file with its SHA-256) plus the files it names (`teleop_jax.io.manifest`, in the run-folder
format of `teleop_jax.io.run_folder`). Loading checks the
format, version and every digest first: a folder of another kind, another version, or with a
missing or altered file is a `UserError` naming the problem.
"""

from __future__ import annotations

import dataclasses
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from flax import serialization

from teleop_jax.ensemble.stacking import StackedModel
from teleop_jax.errors import UserError
from teleop_jax.io.manifest import ManifestReader, ManifestWriter, new_dir, read_manifest
from teleop_jax.io.run_folder import write_folder
from teleop_jax.models import config as cfg
from teleop_jax.models.learners import CNNLSTMModel, LSTMKMRFModel, NetModel, ProphetLSTMModel, prophet_quiet
from teleop_jax.models.trees import ForestArrays, KMeansArrays

FORMAT = "teleop-jax.learned-channel"
VERSION = 1


def _config_dict(c):
    return {"type": type(c).__name__, **{f.name: getattr(c, f.name) for f in dataclasses.fields(c)}}


_CONFIG_TYPES = {t.__name__: t for t in (cfg.LSTMConfig, cfg.CNNLSTMConfig)}


def _config_from(d):
    d = dict(d)
    kind = d.pop("type")
    if kind not in _CONFIG_TYPES:
        raise UserError(f"unknown network config type {kind!r} in the manifest")
    return _CONFIG_TYPES[kind](**d)


def _save_net(out: ManifestWriter, rel: str, net: NetModel) -> dict:
    out.bytes(rel, serialization.msgpack_serialize({"params": net.params}))
    return {"file": rel, "net": _config_dict(net.net), "window": net.window, "eval_batch": net.eval_batch,
            "best_val": net.best_val, "best_epoch": net.best_epoch, "epochs": net.epochs}


def _load_net(inp: ManifestReader, d: dict) -> NetModel:
    params = serialization.msgpack_restore(inp.bytes(d["file"]))["params"]
    best_val = float("nan") if d["best_val"] is None else float(d["best_val"])   # JSON has no NaN: null
    return NetModel(_config_from(d["net"]), params, int(d["window"]), int(d["eval_batch"]), best_val,
                    int(d["best_epoch"]), int(d["epochs"]))


def _save_learner(out: ManifestWriter, prefix: str, name: str, model) -> dict:
    if name == "cnn_lstm" and isinstance(model, CNNLSTMModel):
        return {"net": _save_net(out, f"{prefix}/cnn_lstm.msgpack", model.net), "window": model.window}
    if name == "lstm_kmeans_rf" and isinstance(model, LSTMKMRFModel):
        return {"lstm": _save_net(out, f"{prefix}/lstm.msgpack", model.lstm),
                "kmeans": out.npz(f"{prefix}/kmeans.npz", KMeansArrays.from_sklearn(model.kmeans).arrays()),
                "forest": out.npz(f"{prefix}/forest.npz", ForestArrays.from_sklearn(model.forest).arrays()),
                "tab_lags": model.tab_lags, "window": model.window}
    if name == "prophet_lstm" and isinstance(model, ProphetLSTMModel):
        from prophet.serialize import model_to_json

        outs = []
        for d, (pm, ch, lstm) in enumerate(zip(model.prophets, model.regressors, model.lstms)):
            outs.append({"prophet": out.bytes(f"{prefix}/prophet_{d}.json", model_to_json(pm).encode()),
                         "regressors": [int(c) for c in ch],
                         "lstm": _save_net(out, f"{prefix}/lstm_{d}.msgpack", lstm)})
        return {"outputs": outs, "window": model.window, "dt": model.dt, "t_end": model.t_end}
    raise UserError(f"cannot save a {type(model).__name__} as learner {name!r}")


def _load_learner(inp: ManifestReader, name: str, d: dict):
    if name == "cnn_lstm":
        return CNNLSTMModel(_load_net(inp, d["net"]), int(d["window"]))
    if name == "lstm_kmeans_rf":
        km = KMeansArrays(**inp.npz(d["kmeans"]))
        forest = ForestArrays(**inp.npz(d["forest"]))
        return LSTMKMRFModel(_load_net(inp, d["lstm"]), km, forest, int(d["tab_lags"]), int(d["window"]))
    if name == "prophet_lstm":
        from prophet.serialize import model_from_json

        outs = d["outputs"]
        with prophet_quiet():
            prophets = [model_from_json(inp.bytes(o["prophet"]).decode()) for o in outs]
        return ProphetLSTMModel(prophets,
                                [list(o["regressors"]) for o in outs], [_load_net(inp, o["lstm"]) for o in outs],
                                int(d["window"]), float(d["dt"]), float(d["t_end"]))
    raise UserError(f"unknown learner {name!r} in the manifest")


def _versions() -> dict:
    out = {}
    for pkg in ("teleop-jax", "jax", "flax", "numpy", "prophet", "xgboost", "scikit-learn"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _manifest(kind: str, body: dict, extra: dict | None) -> dict:
    return ManifestWriter.manifest(FORMAT, VERSION, kind, {"versions": _versions(), **body}, extra)


def _read(path, kind: str):
    return read_manifest(path, FORMAT, VERSION, kind, what="learned-channel artifact")


# --------------------------------------------------------------------------- public API

def save_learner(model, name: str, path, *, extra: dict | None = None) -> Path:
    """Write one fitted base learner (`name` as in `LEARNERS`) to a new or empty folder."""
    new_dir(path)
    out = ManifestWriter()
    body = {"learner": name, "model": _save_learner(out, name, name, model)}
    return write_folder(path, out.data, _manifest("learner", body, extra))


def load_learner(path):
    """(name, model) of a folder written by `save_learner`."""
    manifest, inp = _read(path, "learner")
    return manifest["learner"], _load_learner(inp, manifest["learner"], manifest["model"])


def save_stack(model, path, *, extra: dict | None = None) -> Path:
    """Write a fitted `StackedModel` to a new or empty folder (`stack_files`)."""
    new_dir(path)
    return write_folder(path, *stack_files(model, extra=extra))


def stack_files(model, *, extra: dict | None = None) -> tuple[dict, dict]:
    """(files name → bytes, manifest without its files table) of a fitted `StackedModel`: every
    refit base learner, the meta-learner, the OOF features. A paper-recipe run folder is these
    files and this manifest, with its own files beside them (`recipes/paper.py`)."""
    out = ManifestWriter()
    learners = {name: _save_learner(out, name, name, model.base_models[name]) for name in model.learner_names}
    out.bytes("meta.ubj", bytes(model.meta.get_booster().save_raw("ubj")))
    out.npz("oof.npz", {"oof": model.oof, "fold_of": model.fold_of})
    body = {"learners": list(model.learner_names), "base": learners, "meta": "meta.ubj", "t_end": model.t_end,
            "dt": model.dt, "window": model.window, "timings": model.timings,
            "meta_params": {k: v for k, v in model.meta.get_params().items() if isinstance(v, (int, float, str))}}
    return out.data, _manifest("stack", body, extra)


def load_stack(path):
    """The `StackedModel` of a folder written by `save_stack` (fold models are not kept)."""
    from xgboost import XGBRegressor


    manifest, inp = _read(path, "stack")
    base = {name: _load_learner(inp, name, manifest["base"][name]) for name in manifest["learners"]}
    meta = XGBRegressor()
    meta.load_model(bytearray(inp.bytes(manifest["meta"])))
    oof = inp.npz("oof.npz")
    return StackedModel(tuple(manifest["learners"]), base, meta, oof["oof"], oof["fold_of"], float(manifest["t_end"]),
                        float(manifest["dt"]), int(manifest["window"]), dict(manifest["timings"]))
