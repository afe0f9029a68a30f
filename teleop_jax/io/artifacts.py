"""Fitted learners and stacks to disk and back, in formats that load without running code.

No pickle anywhere:

* Flax parameters: `flax.serialization.msgpack_serialize` of the parameter tree (``*.msgpack``).
* Prophet: `prophet.serialize.model_to_json` (``*.json``).
* XGBoost meta-learner: the booster's UBJSON (``meta.ubj``), loaded into a fresh `XGBRegressor`.
* scikit-learn K-Means and random forest: written as plain arrays rather than through skops (an
  array file cannot carry code, and these arrays are what a JAX evaluation of the trees needs) (``*.npz``, read with ``allow_pickle=False``) — the cluster centres; each
  tree's children, split feature, threshold and leaf values — and loaded into `KMeansArrays` /
  `ForestArrays`, small numpy predictors that reproduce scikit-learn's `predict` (same float32
  split tests, same tree-order float64 mean; nearest centre as Lloyd's labelling computes it).

A folder holds one artifact: ``manifest.json`` (format, version, kind, configs, library versions,
every file with its SHA-256) plus the files it names. Loading checks the format, version and every
digest first: a folder of another kind, another version, or with a missing or altered file is a
`UserError` naming the problem.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from teleop_jax.errors import UserError
from teleop_jax.io.jsonfile import read_json
from teleop_jax.models import config as cfg
from teleop_jax.models.learners import CNNLSTMModel, LSTMKMRFModel, NetModel, ProphetLSTMModel, prophet_quiet

FORMAT = "teleop-jax.learned-channel"
VERSION = 1
MANIFEST = "manifest.json"


# --------------------------------------------------------------------------- numpy predictors

class KMeansArrays:
    """Nearest-centre labels from the centres alone (the prediction of a fitted `KMeans`)."""

    def __init__(self, cluster_centers):
        self.cluster_centers_ = np.asarray(cluster_centers)
        self.n_clusters = self.cluster_centers_.shape[0]

    @classmethod
    def from_sklearn(cls, km):
        return km if isinstance(km, cls) else cls(km.cluster_centers_)

    def predict(self, X):
        c = self.cluster_centers_
        X = np.asarray(X, c.dtype)
        # as scikit-learn's Lloyd labelling: ||c||² − 2 x·c (||x||² does not change the argmin)
        d = np.einsum("ij,ij->i", c, c)[None, :] - 2.0 * (X @ c.T)
        return np.argmin(d, axis=1).astype(np.int32)

    def arrays(self):
        return {"cluster_centers": self.cluster_centers_}


class ForestArrays:
    """A fitted regression forest as flat node arrays; `predict` = mean over trees of leaf values."""

    def __init__(self, left, right, feature, threshold, value, roots):
        self.left, self.right = np.asarray(left, np.int64), np.asarray(right, np.int64)
        self.feature, self.threshold = np.asarray(feature, np.int64), np.asarray(threshold, np.float64)
        self.value = np.asarray(value, np.float64)             # (nodes, n_outputs)
        self.roots = np.asarray(roots, np.int64)               # first node of each tree
        self.n_estimators = len(self.roots)

    @classmethod
    def from_sklearn(cls, forest):
        if isinstance(forest, cls):
            return forest
        parts, offset, roots = {k: [] for k in ("left", "right", "feature", "threshold", "value")}, 0, []
        for est in forest.estimators_:
            t = est.tree_
            roots.append(offset)
            leaf = t.children_left == -1
            parts["left"].append(np.where(leaf, -1, t.children_left + offset))
            parts["right"].append(np.where(leaf, -1, t.children_right + offset))
            parts["feature"].append(t.feature)
            parts["threshold"].append(t.threshold)
            parts["value"].append(t.value[:, :, 0])
            offset += t.node_count
        return cls(*(np.concatenate(parts[k]) for k in ("left", "right", "feature", "threshold", "value")), roots)

    def predict(self, X):
        X = np.asarray(X, np.float32)                          # scikit-learn's trees split float32 inputs
        rows = np.arange(X.shape[0])
        total = np.zeros((X.shape[0], self.value.shape[1]), np.float64)
        for root in self.roots:
            node = np.full(X.shape[0], root, np.int64)
            while True:
                left = self.left[node]
                inner = left != -1
                if not inner.any():
                    break
                go_left = X[rows, self.feature[node]] <= self.threshold[node]
                node = np.where(inner, np.where(go_left, left, self.right[node]), node)
            total += self.value[node]
        total /= self.n_estimators
        return total[:, 0] if total.shape[1] == 1 else total

    def arrays(self):
        return {"left": self.left, "right": self.right, "feature": self.feature, "threshold": self.threshold,
                "value": self.value, "roots": self.roots}


# --------------------------------------------------------------------------- writer / reader

def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class _Out:
    def __init__(self, root: Path):
        self.root, self.files = root, {}

    def bytes(self, rel: str, data: bytes):
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        self.files[rel] = _sha(path)
        return rel

    def npz(self, rel: str, arrays: dict):
        import io

        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return self.bytes(rel, buf.getvalue())


class _In:
    def __init__(self, root: Path, files: dict):
        self.root, self.files = root, files

    def bytes(self, rel: str) -> bytes:
        if rel not in self.files:
            raise UserError(f"{self.root}: manifest names no file {rel!r}")
        return (self.root / rel).read_bytes()

    def npz(self, rel: str) -> dict:
        import io

        with np.load(io.BytesIO(self.bytes(rel)), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}


def _config_dict(c):
    return {"type": type(c).__name__, **{f.name: getattr(c, f.name) for f in dataclasses.fields(c)}}


_CONFIG_TYPES = {t.__name__: t for t in (cfg.LSTMConfig, cfg.CNNLSTMConfig)}


def _config_from(d):
    d = dict(d)
    kind = d.pop("type")
    if kind not in _CONFIG_TYPES:
        raise UserError(f"unknown network config type {kind!r} in the manifest")
    return _CONFIG_TYPES[kind](**d)


def _save_net(out: _Out, rel: str, net: NetModel) -> dict:
    from flax import serialization

    out.bytes(rel, serialization.msgpack_serialize({"params": net.params}))
    return {"file": rel, "net": _config_dict(net.net), "window": net.window, "eval_batch": net.eval_batch,
            "best_val": net.best_val, "best_epoch": net.best_epoch, "epochs": net.epochs}


def _load_net(inp: _In, d: dict) -> NetModel:
    from flax import serialization

    params = serialization.msgpack_restore(inp.bytes(d["file"]))["params"]
    return NetModel(_config_from(d["net"]), params, int(d["window"]), int(d["eval_batch"]), float(d["best_val"]),
                    int(d["best_epoch"]), int(d["epochs"]))


def _save_learner(out: _Out, prefix: str, name: str, model) -> dict:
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


def _load_learner(inp: _In, name: str, d: dict):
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
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("teleop-jax", "jax", "flax", "numpy", "prophet", "xgboost", "scikit-learn"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _write_manifest(root: Path, out: _Out, kind: str, body: dict, extra: dict | None):
    manifest = {"format": FORMAT, "version": VERSION, "kind": kind, "versions": _versions(), **body,
                "extra": extra or {}, "files": out.files}
    (root / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True, default=_json_default))
    return root


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _new_dir(path) -> Path:
    root = Path(path)
    if root.exists() and any(root.iterdir()):
        raise UserError(f"{root} exists and is not empty; artifacts go to a new or empty folder")
    root.mkdir(parents=True, exist_ok=True)
    return root


def _read_manifest(path, kind: str):
    root = Path(path)
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise UserError(f"{root} is not a learned-channel artifact folder (no {MANIFEST})")
    manifest = read_json(mpath)
    if manifest.get("format") != FORMAT:
        raise UserError(f"{root} holds {manifest.get('format')!r}, not a {FORMAT} artifact")
    if manifest.get("version") != VERSION:
        raise UserError(f"{root} was written in artifact format version {manifest.get('version')}; this "
                        f"teleop-jax reads version {VERSION}")
    if manifest.get("kind") != kind:
        raise UserError(f"{root} holds a {manifest.get('kind')!r} artifact, not a {kind!r}")
    for rel, digest in manifest.get("files", {}).items():
        f = root / rel
        if not f.is_file():
            raise UserError(f"{root}: file {rel} named in the manifest is missing")
        if _sha(f) != digest:
            raise UserError(f"{root}: file {rel} does not match its SHA-256 in the manifest (altered or corrupt)")
    return root, manifest


# --------------------------------------------------------------------------- public API

def save_learner(model, name: str, path, *, extra: dict | None = None) -> Path:
    """Write one fitted base learner (`name` as in `LEARNERS`) to a new or empty folder."""
    root = _new_dir(path)
    out = _Out(root)
    body = {"learner": name, "model": _save_learner(out, name, name, model)}
    return _write_manifest(root, out, "learner", body, extra)


def load_learner(path):
    """(name, model) of a folder written by `save_learner`."""
    root, manifest = _read_manifest(path, "learner")
    return manifest["learner"], _load_learner(_In(root, manifest["files"]), manifest["learner"], manifest["model"])


def save_stack(model, path, *, extra: dict | None = None) -> Path:
    """Write a fitted `StackedModel`: every refit base learner, the meta-learner, the OOF features."""
    root = _new_dir(path)
    out = _Out(root)
    learners = {name: _save_learner(out, name, name, model.base_models[name]) for name in model.learner_names}
    out.bytes("meta.ubj", bytes(model.meta.get_booster().save_raw("ubj")))
    out.npz("oof.npz", {"oof": model.oof, "fold_of": model.fold_of})
    body = {"learners": list(model.learner_names), "base": learners, "meta": "meta.ubj", "t_end": model.t_end,
            "dt": model.dt, "window": model.window, "timings": model.timings,
            "meta_params": {k: v for k, v in model.meta.get_params().items() if isinstance(v, (int, float, str))}}
    return _write_manifest(root, out, "stack", body, extra)


def load_stack(path):
    """The `StackedModel` of a folder written by `save_stack` (fold models are not kept)."""
    from xgboost import XGBRegressor

    from teleop_jax.ensemble.stacking import StackedModel

    root, manifest = _read_manifest(path, "stack")
    inp = _In(root, manifest["files"])
    base = {name: _load_learner(inp, name, manifest["base"][name]) for name in manifest["learners"]}
    meta = XGBRegressor()
    meta.load_model(bytearray(inp.bytes(manifest["meta"])))
    oof = inp.npz("oof.npz")
    return StackedModel(tuple(manifest["learners"]), base, meta, oof["oof"], oof["fold_of"], float(manifest["t_end"]),
                        float(manifest["dt"]), int(manifest["window"]), dict(manifest["timings"]))
