"""Stage `finetune`: a network-causal run fine-tuned in closed loop through the simulator, compared
with its offline fit on held-out rollouts, and written as a new run folder."""

from __future__ import annotations

import dataclasses
import io
import sys
import time
from pathlib import Path

from ..errors import UserError
from ..io import run_folder
from ..io.files import read_bytes, remove
from ..io.jsonfile import dumps, read_json, to_jsonable

CHECKPOINT = ".finetune-checkpoint.npz"


def checkpoint_path(out: Path) -> Path:
    """Inside the output folder-to-be: a killed run leaves `out` holding only this file (resumed by a
    rerun); the finished run replaces the folder as a whole, so its checkpoint goes with it."""
    return Path(out) / CHECKPOINT


def finetune(source, out, cfg, *, data=None, report_rollouts: int = 32, report_duration: float = 10.0,
             no_controller: bool = False, fresh: bool = False, command: str = "", settings_toml: str = "",
             quiet: bool = False) -> dict:
    """Fine-tune the causal run `source` with `cfg` (`learned.finetune.FinetuneConfig`) and write the
    run folder `out`: the source's files with the fine-tuned parameters, its re-scored metrics and
    finetune.json / .md / .png / .toml. A checkpoint after every iteration sits inside `out`
    (`CHECKPOINT`): rerunning resumes unless `fresh`. Returns the comparison, the result and the
    elapsed seconds."""
    # JAX and the learned channel load here, not at import: `teleop-jax --help` imports the stages
    import jax

    from .. import registry
    from ..ensemble import run as runlib
    from ..learned import finetune as ft
    from ..learned import finetune_report as ft_report
    from ..learned import run as causal
    from ..learned.data import causal_data
    from ..learned.load import causal_channel
    from ..sim import params_from_dict

    source, out = Path(source), Path(out)
    start = time.perf_counter()

    def say(message):
        if not quiet:
            print(f"[finetune {time.perf_counter() - start:7.1f} s] {message}", file=sys.stderr, flush=True)

    # the cached loader: repeated commands in one process (tests) share the compiled programs
    channel, manifest = causal_channel(str(source)), run_folder.read_manifest(source)
    fingerprint = ft.fingerprint(read_bytes(source / run_folder.MANIFEST), cfg)
    ckpt = checkpoint_path(out)
    if ckpt.exists() and not fresh:
        ft.check_checkpoint(ckpt, fingerprint, cfg)          # before the slow part: refused at once
    info = manifest["dataset"]
    data = data or info["path"]
    if not Path(data).is_file():
        raise UserError(f"dataset {data} not found: fine-tuning draws the run's training disturbance from it and "
                        "re-scores its test metrics (pass --data)")
    ds, prep = runlib.load_data(data, info["window"], info["stride"])
    if ds.meta["content_hash"] != info["content_hash"]:
        raise UserError(f"{data} is not the dataset {source} was trained on (content hash differs)")
    dcfg = cfg.data_config(ds.config)          # the dataset's disturbance, on the settings' packet network if given
    plant = params_from_dict(dict(dcfg.params))
    trainable = ft.trainable_summary(channel, cfg.learn)
    say("learnable: " + "; ".join(f"{side} ({s['combination']}): {s['learnable']} parameters, gradients reach "
                                  f"{', '.join(s['in_reach_of_gradients']) or 'none'}"
                                  for side, s in trainable.items()))
    result = ft.run(channel, dcfg, plant, cfg, checkpoint=ckpt, fingerprint_=fingerprint, fresh=fresh,
                    progress=say)
    tuned = channel.replace(params=jax.tree.map(lambda a: a.astype("float32"), result["params"]))

    say(f"comparison: {report_rollouts} held-out rollouts × {report_duration:g} s per condition")

    # both as they run in the loop (behind the observer where it was fine-tuned there), each ± controller
    # (the +pc rows are the deployment `--inside-controller` tunes)
    bare, controlled = (dataclasses.replace(cfg, inside_controller=inside) for inside in (False, True))
    references = ["modified-wave"] + ["observed-wave"] * (cfg.observer_pass_time is not None)
    channels = {}
    for label, value in {"offline": channel, "fine-tuned": tuned}.items():
        channels[label] = ft.deployed(value, dcfg, bare)
        if not no_controller:
            channels[label + registry.PC_SUFFIX] = ft.deployed(value, dcfg, controlled)
    for name in references:
        channels[name] = registry.make(name, noise_sample_time=dcfg.noise_sample_time)
        if not no_controller:
            channels[name + registry.PC_SUFFIX] = registry.make(name + registry.PC_SUFFIX,
                                                                noise_sample_time=dcfg.noise_sample_time)
    comparison = ft_report.compare(channels, dcfg, plant, report_rollouts, report_duration, progress=say)

    say("offline test metrics of the fine-tuned channel")
    cdata = causal_data(ds, prep, manifest["config"]["n_folds"])
    rescored = causal.score(tuned, cdata, prep.target_scaler)
    old_metrics = read_json(source / causal.METRICS_JSON)
    disturbance = (f"T0 {dcfg.delay:g} s, jitter variance {dcfg.jitter_variance:g} s² held "
                   f"{dcfg.jitter_sample_time:g} s, noise power {dcfg.noise_power:g} held "
                   f"{dcfg.noise_sample_time:g} s, {dcfg.noise_mode}"
                   + (f", {dcfg.network.describe(dcfg.dt)}" if dcfg.network is not None else ""))
    record = {"source": str(source), "source_manifest_sha256": run_folder.sha256(read_bytes(source / run_folder.MANIFEST)),
              "config": cfg.as_dict(), "trainable": trainable, "history": result["history"],
              "best_iteration": result["best_iteration"], "held_out_before": result["before"],
              "held_out_after": result["after"], "seconds": result["seconds"], "command": command}
    report = {"source": str(source), "command": command, "config": cfg.as_dict(), "disturbance": disturbance,
              "eval_seconds": cfg.eval_seconds, "trainable": trainable,
              "result": {k: v for k, v in result.items() if k != "params"}, "comparison": comparison,
              "offline_metrics": {"before": old_metrics["test"]["metrics"], "after": rescored["metrics"]}}

    # the run keeps its manifest's layout: members the loop left out (pruned) are written back unchanged
    full, _ = causal.load(source, prune=False)
    written = {side: getattr(full, side).unpruned(full.params[side], tuned.params[side]) for side in full.params}
    files = _files(source, cfg, written, result, report, old_metrics, rescored, record)
    files["finetune.toml"] = settings_toml.encode()       # how this run was made
    causal.save_derived(source, out, files, {"finetune": record})
    remove(ckpt)
    return {"comparison": comparison, "result": result, "seconds": time.perf_counter() - start}


def _files(source, cfg, params, result, report, old_metrics, rescored, record) -> dict:
    """What the new run folder gets beside the source's files: the parameter files of `params`
    (per side, in the source's layout), the re-scored metrics (with a line saying the run was
    fine-tuned) and finetune.json / .md / .png."""
    from ..learned import finetune as ft
    from ..learned import finetune_report as ft_report
    from ..learned import run as causal
    from ..plotting.finetune import plot_history

    files = {}
    for side in ("master", "slave"):
        files.update(causal.params_files(side, params[side]))
    metrics = dict(old_metrics, test=rescored, finetune={k: record[k] for k in (
        "source", "config", "best_iteration", "held_out_before", "held_out_after", "seconds")})
    md = causal.markdown(metrics).split("\n")
    md[1:1] = ["", f"Fine-tuned in closed loop (`teleop-jax finetune`, from `{source}`; {cfg.iterations} iterations, "
                   f"iterate {result['best_iteration']} kept): the metrics below are the fine-tuned channel's. "
                   f"Offline fit before: stack R² N1 {_r2(old_metrics, 'N1')}, M2 {_r2(old_metrics, 'M2')}. "
                   "See finetune.md."]
    png = io.BytesIO()
    plot_history(result["history"], result["best_iteration"], png,
                 title=f"closed-loop fine-tuning of {source.name}: {cfg.batch} rollouts × {cfg.horizon:g} s per step",
                 weights=cfg.weights, reference=result.get("modified_wave"), scale=ft.TARGET_SCALE[cfg.target])
    files[causal.METRICS_JSON] = dumps(to_jsonable(metrics)).encode()
    files[causal.METRICS_MD] = "\n".join(md).encode()
    files["finetune.json"] = dumps(to_jsonable(report)).encode()
    files["finetune.md"] = ft_report.markdown(report).encode()
    files["finetune.png"] = png.getvalue()
    return files


def _r2(metrics: dict, output: str) -> str:
    return f"{metrics['test']['metrics']['stack']['standardised'][output]['r2']:.5f}"
