"""`teleop-jax deploy RUN`: fine-tune a network-causal run inside the controller and keep of its residual only what helps."""

from __future__ import annotations

HELP = "make a network-causal run's deployment (train does it by default)"


def add_parser(sub) -> None:
    p = sub.add_parser("deploy", help=HELP,
                       description="Fine-tune the run in closed loop inside the two-port passivity controller "
                                   "behind the held-noise observer, then choose on held-out closed-loop rollouts how "
                                   "much of each side's residual to keep, the analytic part (the modified wave law "
                                   "through the playout buffers) always a candidate: the deployment is never worse "
                                   "than it there. Records the deployment in the run folder (manifest, deploy.md); "
                                   "`--channel deployed --run RUN` runs it. See docs/deploy.md.")
    p.add_argument("run_dir", metavar="RUN", help="network-causal run folder written by `teleop-jax train`")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="deploy settings (TOML: [deploy], [finetune], [selection]; default: configs/deploy.toml's)")
    p.add_argument("--data", default=None, metavar="PATH.h5", help="the run's dataset (default: the path it recorded)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..deploy import deploy, describe, read_settings

    record = deploy(args.run_dir, settings=read_settings(args.config), data=args.data, quiet=args.quiet)
    if not args.quiet:
        print(f"wrote the deployment of {args.run_dir}: {describe(record)} ({record['seconds']:.0f} s)")
    return 0
