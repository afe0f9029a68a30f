"""A network-causal training run end to end: dataset → both sides → test metrics → run folder, and back.

The run folder (`io/run_folder.py`: written under a hidden name and renamed at the end) holds
``manifest.json`` (format, version, recipe, dataset hash, config, each side's structure, every
file's SHA-256) and
per side: ``{side}.params.npz`` (standardisation, linear member, blend weights, residual gain),
``{side}.nets.msgpack`` (the networks), ``{side}.prophet.json`` (the Prophet model),
``{side}.trees.npz`` (K-Means centres and the forest as arrays), ``{side}.gbt.ubj`` (the
gradient-boosted member's trees), ``{side}.meta.ubj`` (the XGBoost combination when chosen); plus ``metrics.json`` and ``metrics.md``. Nothing is pickled; a
missing or altered file is a one-line error.

Test metrics are those of the streaming channel itself (each side's function scanned over the
test trajectories from their first step), at the samples the paper recipe scores, beside:
each column alone (the linear member and the members), the analytic part alone (modified wave
through playout buffers, no learning), and the dataset channel's own output under the
disturbance (the wave channel, what the paper recipe calls `wave_baseline`).
"""

from __future__ import annotations

import io
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from .. import __version__
from ..io import run_folder
from ..io.jsonfile import dumps
from ..models.config import MetaConfig, ProphetConfig
from ..models.evaluators import ForestEval, ProphetEval, XGBTrees
from ..models.learners import prophet_quiet
from ..models.metrics import block_bootstrap_r2, evaluate
from ..models.presets import config_dict
from ..models.trees import ForestArrays
from ..sim import received as feat
from .channel import CausalChannel
from .config import CausalConfig
from .data import CausalData, causal_data
from .fit import _net, check, fit_side
from .model import Member, Side
from .train import SequenceConfig

CAUSAL_VERSION = 2
RECIPE = "causal"
METRICS_JSON, METRICS_MD = "metrics.json", "metrics.md"


# --------------------------------------------------------------------------- scoring

def test_predictions(channel: CausalChannel, data: CausalData, columns: bool = True) -> dict:
    """Physical predictions (n, 2) of (N1, M2) at the test steps: the stack, every column and the
    baselines, the streaming functions scanned over the test trajectories. A member that one side's
    channel has pruned (its combination ignores it) has no column there, so only the columns both
    sides have are returned."""
    traj = np.unique(data.test_steps[:, 0])
    where = {t: i for i, t in enumerate(traj)}
    rows = np.array([where[t] for t in data.test_steps[:, 0]])
    steps = data.test_steps[:, 1]
    out = {}
    per_side = {}
    for name in feat.SIDES:
        side: Side = getattr(channel, name)
        params = channel.params[name]
        sd = data.sides[name]
        U, local, t0 = jnp.asarray(sd.U[traj]), jnp.asarray(sd.local[traj]), jnp.asarray(data.t0[traj])
        residual = np.asarray(side.sequence(params, U, local, t0, data.dt))[rows, steps]
        cols = np.asarray(side.sequence(params, U, local, t0, data.dt, columns=True))[rows, steps] if columns else None
        analytic = sd.analytic[traj][rows, steps]
        local_term = np.asarray(side.local_term(params, sd.local[traj][rows, steps]))
        trusted = np.asarray(side.trust_weight(params, U))[rows, steps]
        per_side[name] = dict(stack=analytic + residual, analytic=analytic, wave=sd.wave[traj][rows, steps],
                              target=sd.target[traj][rows, steps])
        if cols is not None:
            names = ["local", "linear"] + [m.name for m in side.members]
            for j, n in enumerate(names):
                # summed in the order runs before the trust range were scored in, so that their
                # stored metrics still reproduce bit for bit (trusted is exactly 1 there)
                per_side[name][n] = (analytic + trusted * (local_term + cols[:, j]) * float(params["out_scale"])
                                     + trusted * float(params["out_mean"]))
    for key in per_side["master"]:
        if key in per_side["slave"]:
            out[key] = np.stack([per_side["master"][key], per_side["slave"][key]], axis=1)
    return out


# Steps after each redraw of the held in-loop noise counted as its kick (the fast pole of b·C1 is a
# few milliseconds).
KICK_STEPS = 3
CONDITIONS = {
    "late": "the sample the ideal target needs had not arrived (delay above T0): no causal channel knows it",
    "noise_kick": f"the first {KICK_STEPS} steps after a redraw of the in-loop noise",
}


def error_breakdown(pred: dict, y, data: CausalData, models=("stack", "linear", "wave")) -> dict:
    """Where each output's test error falls: on late steps (`CONDITIONS`) and on noise kicks.

    Per output and condition: the fraction of test steps in it and, per model, R² on all steps, the
    share of the squared error on those steps, and the R² the model would have if they erred only as
    much as its other steps do on average (what removing that cause alone could give)."""
    steps = data.test_steps[:, 1]
    kick = (steps % data.noise_hold < KICK_STEPS) if data.noise_hold else np.zeros(steps.shape, bool)
    out = {}
    for j, (side, name) in enumerate((("master", "N1"), ("slave", "M2"))):
        masks = {"late": data.sides[side].U[data.test_steps[:, 0], steps, feat.LATENESS] > 0, "noise_kick": kick}
        target = np.asarray(y[:, j], np.float64)
        ss_tot = float(np.sum((target - target.mean()) ** 2))
        squared = {model: (np.asarray(pred[model][:, j], np.float64) - target) ** 2 for model in models}
        out[name] = {}
        for condition, mask in masks.items():
            entry = {"fraction": float(mask.mean()), "models": {}}
            for model, sq in squared.items():
                others = float(sq[~mask].mean()) if (~mask).any() else 0.0
                entry["models"][model] = {
                    "r2": 1.0 - float(sq.sum()) / ss_tot,
                    "error_share": float(sq[mask].sum() / sq.sum()) if sq.sum() > 0 else 0.0,
                    "r2_as_other_steps": 1.0 - others * sq.size / ss_tot,
                }
            out[name][condition] = entry
    return out


def score(channel: CausalChannel, data: CausalData, target_scaler) -> dict:
    start = time.perf_counter()
    pred = test_predictions(channel, data)
    seconds = time.perf_counter() - start
    y = pred.pop("target")
    metrics = {k: evaluate(y, v, mean=target_scaler.mean, scale=target_scaler.scale) for k, v in pred.items()}
    block = bootstrap_block(data)
    for k, ci in block_bootstrap_r2(y, pred, block, n_boot=BOOTSTRAP["resamples"], seed=BOOTSTRAP["seed"]).items():
        metrics[k]["r2_ci95"] = ci
    return {"metrics": metrics, "n_steps": int(y.shape[0]), "inference_s": seconds,
            "error_breakdown": error_breakdown(pred, y, data),
            "bootstrap": dict(BOOTSTRAP, block_steps=block, level=0.95,
                              method="moving-block bootstrap over the scored test steps in time order, percentile "
                                     "interval, the same resamples for every model")}


# The offline R² intervals (`score`): blocks of about 0.1 s of scored test steps, 1 000 resamples.
BOOTSTRAP = {"block_s": 0.1, "resamples": 1000, "seed": 0}


def bootstrap_block(data: CausalData) -> int:
    """Scored test steps per bootstrap block: `BOOTSTRAP["block_s"]` at their spacing in time (the
    test windows' stride)."""
    steps = data.test_steps
    same = steps[1:, 0] == steps[:-1, 0]
    gaps = (steps[1:, 1] - steps[:-1, 1])[same]
    spacing = float(np.median(gaps[gaps > 0])) if (gaps > 0).any() else 1.0
    return max(1, int(round(BOOTSTRAP["block_s"] / (spacing * data.dt))))


# --------------------------------------------------------------------------- save / load

def _arrays_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def params_files(name: str, p: dict) -> dict:
    """The files of one side's array parameters: ``{name}.params.npz`` (everything but the
    networks) and ``{name}.nets.msgpack`` (the networks), name → bytes."""
    return {f"{name}.params.npz": _arrays_bytes({k: v for k, v in p.items() if k != "nets"}),
            f"{name}.nets.msgpack": serialization.msgpack_serialize(jax.tree.map(np.asarray, p["nets"]))}


def read_params_files(name: str, files: dict) -> dict:
    """One side's array parameters back from the files of `params_files` (name → bytes)."""
    with np.load(io.BytesIO(files[f"{name}.params.npz"]), allow_pickle=False) as z:
        p = {k: jnp.asarray(z[k]) for k in z.files}
    p["nets"] = jax.tree.map(jnp.asarray, serialization.msgpack_restore(files[f"{name}.nets.msgpack"]))
    return p


def _side_files(fitted) -> tuple[dict, dict]:
    """(files name → bytes, structure) of one fitted side."""
    side: Side = fitted.side
    p = fitted.params
    files = params_files(side.name, p)
    structure = {"combination": side.combination, "choice": side.choice, "members": [m.name for m in side.members],
                 "report": fitted.report}
    for m in side.members:
        piece = fitted.pieces[m.name]
        if m.prophet is not None:
            from prophet.serialize import model_to_json

            files[f"{side.name}.{m.name}.prophet.json"] = model_to_json(piece["prophet_model"]).encode()
            structure[f"{m.name}.prophet_channels"] = list(piece["prophet_channels"])
        if m.gbt is not None:
            files[f"{side.name}.{m.name}.ubj"] = bytes(piece["gbt"].get_booster().save_raw("ubj"))
        if m.forest is not None:
            files[f"{side.name}.{m.name}.trees.npz"] = _arrays_bytes(
                {"centres": piece["centres"], **{f"forest_{k}": v for k, v in piece["forest"].items()}})
    if side.combination == "xgboost":
        files[f"{side.name}.meta.ubj"] = bytes(fitted.xgb.get_booster().save_raw("ubj"))
    return files, structure


def save(out, fitted_sides: dict, info: dict, result: dict) -> Path:
    """The run folder (`io.run_folder.write`: atomic, every file's SHA-256 in the manifest); an
    existing `out` is replaced (the caller has checked that it may be)."""
    files, sides = {}, {}
    for name, fitted in fitted_sides.items():
        f, s = _side_files(fitted)
        files.update(f)
        sides[name] = s
    files[METRICS_JSON] = dumps(result).encode()
    files[METRICS_MD] = markdown(result).encode()
    return run_folder.write(out, files, dict(info, sides=sides), recipe=RECIPE, version=CAUSAL_VERSION)


def save_derived(source, out, files: dict, manifest_updates: dict, drop=()) -> Path:
    """A run folder `out` derived from the causal run `source` (e.g. with fine-tuned parameters,
    `params_files`): the source's files (each checked against its SHA-256), with `files` (name →
    bytes) replacing or joining them, `manifest_updates` merged into its manifest, and the files
    named in `drop` left out. Written as `save` writes, the SHA-256s recomputed."""
    manifest = run_folder.read_manifest(source)
    data = run_folder.read_files(source, {n: d for n, d in manifest["files"].items() if n not in drop})
    data.update(files)
    return run_folder.write_folder(out, data, dict(manifest, **manifest_updates))


def is_causal(manifest: dict) -> bool:
    return manifest.get("recipe") == RECIPE


def load(path, prune: bool = True) -> tuple[CausalChannel, dict]:
    """(channel, manifest) of a causal run folder; every file's SHA-256 checked first. With
    `prune` (the default, for the loop) members the combinations ignore are left out; without it
    every member stays (to score each one)."""
    manifest, data = run_folder.read(path, recipe=RECIPE, version=CAUSAL_VERSION)
    cfg = config_from_dict(manifest["config"])
    sides = {}
    params = {}
    for name in feat.SIDES:
        s = manifest["sides"][name]
        p = read_params_files(name, data)
        p.setdefault("residual_gain", jnp.float32(1.0))   # runs written before it existed: the same channel
        members = []
        for m in s["members"]:
            prophet = centres = forest = None
            if f"{name}.{m}.prophet.json" in data:
                from prophet.serialize import model_from_json

                with prophet_quiet():
                    pm = model_from_json(data[f"{name}.{m}.prophet.json"].decode())
                prophet = ProphetEval(pm, s[f"{m}.prophet_channels"])
            if f"{name}.{m}.trees.npz" in data:
                with np.load(io.BytesIO(data[f"{name}.{m}.trees.npz"]), allow_pickle=False) as z:
                    centres = z["centres"]
                    forest = ForestEval(ForestArrays(*(z[f"forest_{k}"] for k in ("left", "right", "feature",
                                                                                  "threshold", "value", "roots"))))
            gbt = None
            if f"{name}.{m}.ubj" in data:
                gbt = XGBTrees(_booster(data[f"{name}.{m}.ubj"]), 1)
            members.append(Member(m, _net(m, cfg), prophet=prophet, centres=centres, forest=forest, gbt=gbt,
                                  tab_lags=cfg.tab_lags))
        meta = None
        if s["combination"] == "xgboost":
            meta = XGBTrees(_booster(data[f"{name}.meta.ubj"]), 1)
        sides[name] = Side(name, cfg.window, tuple(members), s["combination"], int(s["choice"]), meta, cfg.trust)
        params[name] = p
    channel = CausalChannel(params, sides["master"], sides["slave"], float(manifest["nominal"]),
                            float(manifest["t_offset"]))
    return (channel.pruned() if prune else channel), manifest


def _booster(raw: bytes):
    from xgboost import XGBRegressor

    reg = XGBRegressor()
    reg.load_model(bytearray(raw))
    return reg.get_booster()


def config_from_dict(d: dict) -> CausalConfig:
    d = dict(d)
    d["prophet"] = ProphetConfig(**{k: (tuple(tuple(x) for x in v) if k == "seasonalities" else v)
                                    for k, v in d["prophet"].items()})
    d["train"] = SequenceConfig(**d["train"])
    d["meta"] = MetaConfig(**d["meta"])
    if "gbt" in d:                             # a run written before the gradient-boosted member: the default
        d["gbt"] = MetaConfig(**d["gbt"])
    d["filter_taus"] = tuple(d.get("filter_taus", ()))     # a run written before the filter bank had none
    d["members"] = tuple(d["members"])
    d["combinations"] = tuple(d["combinations"])
    d["trust"] = tuple(d.get("trust", ()))     # a run written before the field trusted its residual everywhere
    return CausalConfig(**d)


# --------------------------------------------------------------------------- train

def train(ds, prep, cfg: CausalConfig, out, *, preset: str = "", progress=None) -> dict:
    """Fit both sides on a dataset, score them on the test steps and write the run folder."""
    say = progress or (lambda message: None)
    start = time.perf_counter()
    data = causal_data(ds, prep, cfg.n_folds)
    fitted, checks = {}, {}
    for name in feat.SIDES:
        fitted[name] = fit_side(name, data.sides[name], data, cfg, progress=say)
        val_traj = np.flatnonzero((data.bands["validation"] & data.usable).any(axis=1))[:4]
        checks[name] = check(fitted[name], data.sides[name], data, val_traj)
        say(f"{name}: streaming function reproduces the fitted columns to {checks[name]:.2g} (standardised)")
    B, N = data.shape
    t_offset = float(data.t0[-1] + N * data.dt)
    channel = CausalChannel({n: fitted[n].params for n in feat.SIDES}, fitted["master"].side, fitted["slave"].side,
                            data.nominal, t_offset)
    train_s = time.perf_counter() - start
    say("test scores (the streaming channel over the test trajectories)")
    report = score(channel, data, prep.target_scaler)
    dataset = {"path": str(ds.path), "content_hash": ds.meta["content_hash"], "window": prep.splits.window,
               "stride": prep.splits.stride, "sample_time": ds.config.sample_time,
               "steps": {"fit": int((data.bands["fit"] & data.usable).sum()),
                         "validation": int((data.bands["validation"] & data.usable).sum()),
                         "test": report["n_steps"]}}
    result = {"recipe": RECIPE, "preset": preset, "dataset": dataset, "train_s": train_s,
              "sides": {n: fitted[n].report for n in feat.SIDES}, "streaming_check": checks, "test": report}
    info = {"teleop_jax": __version__, "preset": preset, "dataset": dataset, "config": config_dict(cfg),
            "nominal": data.nominal, "t_offset": t_offset,
            "target_scaler": {"mean": prep.target_scaler.mean.tolist(), "scale": prep.target_scaler.scale.tolist()}}
    save(out, fitted, info, result)
    return result


MODELS = ("stack", "linear", "prophet_lstm", "lstm_kmeans_rf", "cnn_lstm", "gbt", "local", "analytic", "wave")
LABELS = {"stack": "stack (causal)", "linear": "linear member (ridge on causal inputs)",
          "gbt": "gradient-boosted trees on features of the received history",
          "local": "analytic part + learned local gain",
          "analytic": "analytic part alone (modified wave, playout at T0)", "wave": "wave channel (no learning)"}


def markdown(result: dict) -> str:
    test = result["test"]
    m = test["metrics"]
    ds = result["dataset"]
    lines = [f"# Network-causal learned channel: test metrics ({test['n_steps']} steps)", "",
             f"Dataset `{ds['path']}` (content hash {ds['content_hash'][:12]}…), preset `{result['preset']}`; "
             f"scored at the last sample of each test window of {ds['window']} (stride {ds['stride']}), the "
             "samples the paper recipe scores. Every number is the streaming channel's own output.", "",
             "Combination per side: " + ", ".join(
                 f"{n} {s['combination']}" + (f" ({s['choice']})" if s["choice"] else "")
                 for n, s in result["sides"].items()), ""]
    boot = test.get("bootstrap")
    if boot:
        lines += [f"R² [low, high]: the 95 % interval of a moving-block bootstrap over the {test['n_steps']} scored "
                  f"test steps (blocks of {boot['block_steps']} steps, about {boot['block_s']:g} s; "
                  f"{boot['resamples']} resamples, seed {boot['seed']}, the same for every model).", ""]
    ci = lambda name, out: (f" [{m[name]['r2_ci95'][out][0]:.5f}, {m[name]['r2_ci95'][out][1]:.5f}]"  # noqa: E731
                            if "r2_ci95" in m[name] else "")
    for units in ("standardised", "physical"):
        lines += [f"## {units.capitalize()} units", "", "| model | output | RMSE | MAE | R² |", "|---|---|---|---|---|"]
        for name in MODELS:
            if name not in m:
                continue
            for out in ("N1", "M2"):
                v = m[name][units][out]
                lines.append(f"| {LABELS.get(name, name)} | {out} | {v['rmse']:.5g} | {v['mae']:.5g} | "
                             f"{v['r2']:.5f}{ci(name, out)} |")
        lines.append("")
    if "local" in m:
        lines += [f"*{LABELS['local']}* is a diagnostic, not a channel: the local gain is the current-sample "
                  "coefficient of the linear member's one ridge regression, fitted jointly with the weights on the "
                  "past window (and an intercept), which carries nearly the same information; alone, without the "
                  "weights it was balanced against, it over- or under-corrects, so it can score below the analytic "
                  "part alone. The linear member is the gain with its weights.", ""]
    if "error_breakdown" in test:
        lines += ["## Where the error falls", "",
                  "Per output, the test steps on which " + "; or ".join(f"**{k}**: {v}" for k, v in CONDITIONS.items())
                  + ". Their share of each model's squared error, and its R² if they erred only as much as its "
                  "other steps.", "",
                  "| output | condition | steps | model | R² | error share | R² with them at the other steps' error |",
                  "|---|---|---|---|---|---|---|"]
        for out, conditions in test["error_breakdown"].items():
            for condition, entry in conditions.items():
                for name, v in entry["models"].items():
                    lines.append(f"| {out} | {condition} | {100 * entry['fraction']:.1f} % | {LABELS.get(name, name)} | "
                                 f"{100 * v['r2']:.3f} % | {100 * v['error_share']:.1f} % | "
                                 f"{100 * v['r2_as_other_steps']:.3f} % |")
        lines.append("")
        if any(c["noise_kick"]["fraction"] == 0 for c in test["error_breakdown"].values()):
            lines += [f"**noise_kick covers 0 % of the scored steps**: at stride {ds['stride']} no test window ends in "
                      f"the first {KICK_STEPS} steps after a noise redraw, so these test scores never see the "
                      "kicks, the steps hardest to predict, and are optimistic by construction (train with "
                      "`--stride 1` to score every step).", ""]
    lines += [f"Training: {result['train_s']:.1f} s. Test inference (whole trajectories, streaming): "
              f"{test['inference_s']:.2f} s.", ""]
    return "\n".join(lines)
