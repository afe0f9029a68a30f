"""`teleop-jax finetune RUN --out NEW_RUN`: fine-tune a network-causal run in closed loop through the simulator."""

from __future__ import annotations

import dataclasses
import io
import shlex
import sys
import time
from pathlib import Path

from ..errors import UserError
from ..io.files import read_bytes, remove
from ..io.jsonfile import dumps, read_json, to_jsonable
from . import settings


# the command's line in `teleop-jax --help`
HELP = "fine-tune a network-causal run in closed loop (gradients through the loop)"


# What `--config FILE` ([finetune], e.g. configs/finetune-*.toml) and `--set KEY=VALUE` set:
# {key: (default, what it is)}; `learned.finetune.FinetuneConfig` has the same defaults.
SETTINGS = {
    "batch": (8, "closed-loop rollouts per step"),
    "horizon": (3.0, "seconds per rollout"),
    "learning_rate": (3e-4, "Adam learning rate (1e-3 was unstable on the paper dataset, docs/learn.md)"),
    "gain_learning_rate": (5e-2, "Adam learning rate of each side's residual gain (1 as fitted, 0 the exact wave law)"),
    "eval_rollouts": (16, "rollouts of the fixed held-out selection set"),
    "eval_horizon": (0.0, "seconds per rollout of the selection set (0: the training horizon)"),
    "target": ("ideal", "what the tracking terms measure: ideal (each signal against the ideal response), "
                        "transparency (the loop's own tracking, relative to the ideal master's signal), wave (that "
                        "tracking relative to the modified wave channel's on the same rollout)"),
    "contact_share": (0.5, "share of every batch and of the selection set in contact (K_e = 0.19 N/m)"),
    "operator_share": (0.0, "share with verify's operator impedance (F_h then depends on the channel)"),
    "force_weight": (1.0, "weight of the loss's force term (the position term has weight 1)"),
    "freeze_linear": (False, "keep the linear member and the local gain as fitted"),
    "freeze_gain": (False, "keep the residual gains at 1 (as fitted)"),
    "report_rollouts": (32, "held-out rollouts per condition of the final comparison"),
    "report_duration": (10.0, "their length in seconds"),
    "observer_pass_time": (None, "fine-tune behind the held-noise observer at this pass time in s (unset: bare)"),
    "inside_controller": (False, "fine-tune inside the two-port passivity controller, as it is deployed"),
    "packet_period": (None, "fine-tune on a packet network: a packet every this many steps each way (0: the "
                            "interpolated lines; unset: the dataset's own network, if it has one)", int),
    "loss": (0.0, "with packet_period: the share of packets lost per direction", float),
    "burst": (0.0, "with packet_period: their mean burst length in packets (Gilbert-Elliott; 0: Bernoulli)", float),
    "no_controller": (False, "leave the channels inside the passivity controller out of the comparison"),
}


def add_parser(sub) -> None:
    p = sub.add_parser("finetune", help=HELP,
                       description="Start from the offline fit of a network-causal run and minimise a closed-loop "
                                   "transparency loss (position and force tracking against the ideal, constant-delay "
                                   "response) with a passivity penalty, by gradients through batched rollouts under "
                                   "the run's training disturbance (optax Adam, gradient clipping). The iterate best "
                                   "on a fixed held-out set is kept. Checkpoints after every iteration: rerun the "
                                   "same command to resume. Writes a new run folder (loadable by verify, sweep, "
                                   "simulate --channel learned) with finetune.md / finetune.json / finetune.png "
                                   "comparing offline-only and fine-tuned on the same held-out rollouts beside the "
                                   "modified wave channel. See docs/learn.md.")
    p.add_argument("run_dir", metavar="RUN", help="network-causal run folder written by `teleop-jax train`")
    p.add_argument("--out", required=True, metavar="NEW_RUN", help="run folder to write (new or empty)")
    p.add_argument("--iterations", type=int, default=40,
                   help="optimiser steps in all (default 40; a resumed run tops up to this)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training batches (forces and disturbance draws)")
    settings.add_arguments(p, "finetune", SETTINGS)
    p.add_argument("--data", default=None, metavar="PATH.h5", help="the run's dataset (default: the path it recorded)")
    p.add_argument("--fresh", action="store_true", help="ignore (and replace) a checkpoint of an earlier attempt")
    p.add_argument("--quiet", action="store_true", help="no progress lines and no summary")
    p.set_defaults(func=run)


CHECKPOINT = ".finetune-checkpoint.npz"


def checkpoint_path(out: Path) -> Path:
    """Inside the output folder-to-be: a killed run leaves `out` holding only this file (resumed by a
    rerun); the finished run replaces the folder as a whole, so its checkpoint goes with it."""
    return out / CHECKPOINT


def run(args) -> int:
    import jax

    from ..ensemble import run as runlib
    from ..io import run_folder
    from ..learned import finetune as ft
    from ..learned import finetune_report as ft_report
    from ..learned import run as causal
    from ..learned.data import causal_data
    from ..learned.load import causal_channel
    from ..sim import params_from_dict

    resolved = settings.resolve(args, "finetune", SETTINGS)
    source, out = Path(args.run_dir), Path(args.out)
    if args.iterations < 1:
        raise UserError(f"--iterations must be >= 1, got {args.iterations}: with none the \"fine-tuned\" run would "
                        "be its source unchanged")
    if not causal.is_causal(run_folder.read_manifest(source)):
        raise UserError(f"{source} is a paper-recipe run (a window of both ports, not network-causal): fine-tuning "
                        "needs a run of `train --recipe causal`")
    if out.exists() and (not out.is_dir() or any(p.name != CHECKPOINT for p in out.iterdir())):
        raise UserError(f"{out} exists and is not an empty folder; a run goes to a new or empty folder")
    if out.resolve() == source.resolve():
        raise UserError("--out must differ from RUN")
    if args.report_rollouts < 1 or not args.report_duration > 0:
        raise UserError("--report-rollouts must be >= 1 and --report-duration > 0")
    if args.inside_controller and args.no_controller:
        raise UserError("--no-controller would leave out of the comparison the +pc rows that --inside-controller tunes")
    start = time.perf_counter()

    def say(message):
        if not args.quiet:
            print(f"[finetune {time.perf_counter() - start:7.1f} s] {message}", file=sys.stderr, flush=True)

    # the cached loader: repeated commands in one process (tests) share the compiled programs
    channel, manifest = causal_channel(str(source)), run_folder.read_manifest(source)
    frozen = ("lin_w", "lin_b", "hist_w", "hist_b", "local_w") * args.freeze_linear + (ft.GAIN,) * args.freeze_gain
    learn = tuple(k for k in ft.LEARNABLE if k not in frozen)
    cfg = ft.FinetuneConfig(iterations=args.iterations, batch=args.batch, horizon=args.horizon,
                            learning_rate=args.learning_rate, gain_learning_rate=args.gain_learning_rate,
                            seed=args.seed, eval_rollouts=args.eval_rollouts, eval_horizon=args.eval_horizon,
                            learn=learn, observer_pass_time=args.observer_pass_time, target=args.target,
                            force_weight=args.force_weight, contact_share=args.contact_share,
                            operator_share=args.operator_share, inside_controller=args.inside_controller,
                            packet_period=args.packet_period, loss=args.loss, burst=args.burst)
    fingerprint = ft.fingerprint(read_bytes(source / run_folder.MANIFEST), cfg)
    ckpt = checkpoint_path(out)
    if ckpt.exists() and not args.fresh:
        ft.check_checkpoint(ckpt, fingerprint, cfg)          # before the slow part: refused at once
    info = manifest["dataset"]
    data = args.data or info["path"]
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
    result = ft.run(channel, dcfg, plant, cfg, checkpoint=ckpt, fingerprint_=fingerprint, fresh=args.fresh,
                    progress=say)
    tuned = channel.replace(params=jax.tree.map(lambda a: a.astype("float32"), result["params"]))

    say(f"comparison: {args.report_rollouts} held-out rollouts × {args.report_duration:g} s per condition")
    from .. import registry

    # both as they run in the loop (behind the observer where it was fine-tuned there), each ± controller
    # (the +pc rows are the deployment `--inside-controller` tunes)
    bare, controlled = (dataclasses.replace(cfg, inside_controller=inside) for inside in (False, True))
    references = ["modified-wave"] + ["observed-wave"] * (cfg.observer_pass_time is not None)
    channels = {}
    for label, value in {"offline": channel, "fine-tuned": tuned}.items():
        channels[label] = ft.deployed(value, dcfg, bare)
        if not args.no_controller:
            channels[label + registry.PC_SUFFIX] = ft.deployed(value, dcfg, controlled)
    for name in references:
        channels[name] = registry.make(name, noise_sample_time=dcfg.noise_sample_time)
        if not args.no_controller:
            channels[name + registry.PC_SUFFIX] = registry.make(name + registry.PC_SUFFIX,
                                                                noise_sample_time=dcfg.noise_sample_time)
    comparison = ft_report.compare(channels, dcfg, plant, args.report_rollouts, args.report_duration, progress=say)

    say("offline test metrics of the fine-tuned channel")
    cdata = causal_data(ds, prep, manifest["config"]["n_folds"])
    rescored = causal.score(tuned, cdata, prep.target_scaler)
    old_metrics = read_json(source / causal.METRICS_JSON)
    command = _command(args, resolved)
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
    files["finetune.toml"] = settings.to_toml("finetune", resolved).encode()       # how this run was made
    causal.save_derived(source, out, files, {"finetune": record})
    remove(ckpt)
    if not args.quiet:
        b, a = result["before"], result["after"]
        row = lambda label, name: next(r for r in comparison["rows"] if r["channel"] == label and r["name"] == name)
        name = comparison["rows"][0]["name"]
        print(f"wrote {out}: held-out loss {b['loss']:.4g} -> {a['loss']:.4g} (iteration {result['best_iteration']} "
              f"kept); position RMS under the {name}: offline {row('offline', name)['position_rms_m']:.4g} m, "
              f"fine-tuned {row('fine-tuned', name)['position_rms_m']:.4g} m, modified wave "
              f"{row('modified-wave', name)['position_rms_m']:.4g} m; {time.perf_counter() - start:.0f} s")
    return 0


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


def _command(args, resolved: dict) -> str:
    """The command line that reproduces this run (every setting spelled out)."""
    words = ["teleop-jax", "finetune", str(args.run_dir), "--out", str(args.out), "--iterations", str(args.iterations),
             "--seed", str(args.seed)]
    for key, value in resolved.items():
        if value is not None:
            words += ["--set", f"{key}={settings.toml_value(value)}"]
    words += ["--data", str(args.data)] if args.data else []
    return " ".join(shlex.quote(w) for w in words)


def _r2(metrics: dict, output: str) -> str:
    return f"{metrics['test']['metrics']['stack']['standardised'][output]['r2']:.5f}"
