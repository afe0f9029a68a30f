"""`teleop-jax finetune RUN --out NEW_RUN`: fine-tune a network-causal run in closed loop through the simulator."""

from __future__ import annotations

import shlex
from pathlib import Path

from ..errors import UserError
from ..io import run_folder
from ..stages.finetune import CHECKPOINT, checkpoint_path, finetune  # noqa: F401  (checkpoint_path: for tests)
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




def run(args) -> int:
    from ..learned import finetune as ft
    from ..learned import run as causal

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
    frozen = ("lin_w", "lin_b", "hist_w", "hist_b", "local_w") * args.freeze_linear + (ft.GAIN,) * args.freeze_gain
    learn = tuple(k for k in ft.LEARNABLE if k not in frozen)
    cfg = ft.FinetuneConfig(iterations=args.iterations, batch=args.batch, horizon=args.horizon,
                            learning_rate=args.learning_rate, gain_learning_rate=args.gain_learning_rate,
                            seed=args.seed, eval_rollouts=args.eval_rollouts, eval_horizon=args.eval_horizon,
                            learn=learn, observer_pass_time=args.observer_pass_time, target=args.target,
                            force_weight=args.force_weight, contact_share=args.contact_share,
                            operator_share=args.operator_share, inside_controller=args.inside_controller,
                            packet_period=args.packet_period, loss=args.loss, burst=args.burst)
    done = finetune(source, out, cfg, data=args.data, report_rollouts=args.report_rollouts,
                    report_duration=args.report_duration, no_controller=args.no_controller, fresh=args.fresh,
                    command=_command(args, resolved), settings_toml=settings.to_toml("finetune", resolved),
                    quiet=args.quiet)
    if not args.quiet:
        result, comparison = done["result"], done["comparison"]
        b, a = result["before"], result["after"]
        row = lambda label, name: next(r for r in comparison["rows"] if r["channel"] == label and r["name"] == name)
        name = comparison["rows"][0]["name"]
        print(f"wrote {out}: held-out loss {b['loss']:.4g} -> {a['loss']:.4g} (iteration {result['best_iteration']} "
              f"kept); position RMS under the {name}: offline {row('offline', name)['position_rms_m']:.4g} m, "
              f"fine-tuned {row('fine-tuned', name)['position_rms_m']:.4g} m, modified wave "
              f"{row('modified-wave', name)['position_rms_m']:.4g} m; {done['seconds']:.0f} s")
    return 0


def _command(args, resolved: dict) -> str:
    """The command line that reproduces this run (every setting spelled out)."""
    words = ["teleop-jax", "finetune", str(args.run_dir), "--out", str(args.out), "--iterations", str(args.iterations),
             "--seed", str(args.seed)]
    for key, value in resolved.items():
        if value is not None:
            words += ["--set", f"{key}={settings.toml_value(value)}"]
    words += ["--data", str(args.data)] if args.data else []
    return " ".join(shlex.quote(w) for w in words)
