"""`teleop-jax generate`: batched ideal / disturbed dataset generation into an on-disk store."""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import UserError
from ..io.atomic import check_output
from ..io.jsonfile import dumps
from ..pipeline import generate_data


# the command's line in `teleop-jax --help`
HELP = "generate an ideal / disturbed dataset (batched, sharded over local devices)"


def field_names_help() -> str:
    from ..data.config import FIELD_NAMES

    return ", ".join(n for n in FIELD_NAMES if n != "params") + ", params.<parameter> (a plant parameter)"


def add_parser(sub) -> None:
    p = sub.add_parser(
        "generate", help=HELP,
        description="Simulate every operator input in the ideal and the disturbed scenario (one batched "
                    "call per chunk, spread over all local JAX devices) and stream the rollouts into an "
                    "HDF5 dataset. See docs/data.md.")
    p.add_argument("--preset", default=None, help="small (tests, demo) or paper (the paper's scale); default small")
    p.add_argument("--config", default=None, metavar="FILE.toml", help="TOML dataset config (may name a preset)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override one config field (repeatable), e.g. --set n_trajectories=64 or "
                        "--set kinds=step:1,sine:2; names: " + field_names_help())
    p.add_argument("--seed", type=int, default=None, help="random seed (overrides the config)")
    p.add_argument("--noise-power", default=None, metavar="P[,P...]",
                   help="noise power; several values sweep it (then --out must contain {noise_power})")
    from .simulate import add_network_flags

    add_network_flags(p, " in the disturbed scenario")
    p.add_argument("--out", required=True, metavar="PATH.h5", help="dataset file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument("--compression", default="gzip", choices=["gzip", "lzf", "none"], help="HDF5 compression")
    p.add_argument("--devices", type=int, default=None, help="local devices to shard over (default: all)")
    p.add_argument("--distributed", action="store_true",
                   help="several hosts: call jax.distributed.initialize (autodetected on SLURM / TPU pods, else "
                        "give --coordinator, --num-processes, --process-id); run the same command on every host, "
                        "process 0 writes the file")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="with --distributed: process 0's address")
    p.add_argument("--num-processes", type=int, default=None, help="with --distributed: number of processes")
    p.add_argument("--process-id", type=int, default=None, help="with --distributed: this process's rank")
    p.add_argument("--plot", default=None, metavar="DIR", help="write the split figure and an overlay PNG here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def build_configs(args) -> list:
    from ..data.config import config_from_dict, load_config, parse_overrides, preset

    from .simulate import network_settings

    overrides = {**parse_overrides(args.set), **network_settings(args)}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.config is not None:
        if args.preset is not None:
            raise UserError("give either --preset or --config (a config file may name its preset)")
        base = load_config(args.config)
    else:
        base = preset(args.preset or "small")
    config = config_from_dict({**base.to_dict(), **overrides}) if overrides else base
    if args.noise_power is None:
        return [config]
    try:
        powers = [float(v) for v in args.noise_power.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--noise-power expects numbers, got {args.noise_power!r}") from None
    if len(powers) > 1 and "{noise_power}" not in args.out:
        raise UserError("a noise-power sweep writes one dataset per value: put {noise_power} in --out")
    return [config.replace(noise_power=p) for p in powers]


def run(args) -> int:
    from ..data.dataset import format_summary, generate_dataset

    configs = build_configs(args)           # every config is validated before any work starts
    outs = [Path(args.out.replace("{noise_power}", f"{c.noise_power:g}")) for c in configs]
    writer = True
    if args.distributed:
        writer = _initialize_distributed(args)
    elif any(v is not None for v in (args.coordinator, args.num_processes, args.process_id)):
        raise UserError("--coordinator, --num-processes and --process-id need --distributed")
    if writer:
        for out in outs:
            check_output(out, overwrite=args.overwrite, what="dataset")
        if args.plot:
            check_output(Path(args.plot), overwrite=True, folder=True, what="--plot folder")
    if args.devices is not None:
        import jax
        if not 1 <= args.devices <= len(jax.local_devices()):
            raise UserError(f"--devices must be in 1..{len(jax.local_devices())}, got {args.devices}")
    results = []
    for config, out in zip(configs, outs):
        if not writer:                      # another host's process: simulate its share, write nothing
            generate_dataset(config, out, n_devices=args.devices, compression=args.compression,
                             overwrite=args.overwrite)
            continue
        summary = generate_data(config, out, overwrite=args.overwrite, plot_dir=args.plot,
                                progress=not args.no_progress, devices=args.devices, compression=args.compression)
        results.append(summary)
        diverged = summary["trajectories"] - summary["healthy_trajectories"]
        if diverged:
            print(f"teleop-jax generate: warning: {diverged} of {summary['trajectories']} trajectories diverged "
                  f"(ideal {summary['diverged']['ideal']}, disturbed {summary['diverged']['disturbed']}); "
                  "they are stored with their status and give no window", file=sys.stderr)
        if not args.json:
            print(format_summary(summary))
            t = summary["timings_s"]
            print(f"time         {t['total_s']:.2f} s total, simulate {t.get('simulate_s', 0):.2f} s "
                  f"(first chunk incl. compile {t.get('first_chunk_s', 0):.2f} s), write {t['write_s']:.2f} s")
            for fig in summary.get("figures", []):
                print(f"figure       {fig}")
    if args.json and writer:
        print(dumps(results if len(results) > 1 else results[0], sort_keys=False))
    return 0


def _initialize_distributed(args) -> bool:
    """jax.distributed.initialize from the flags (or autodetection); True on the writing process 0."""
    import jax

    kwargs = {}
    if args.coordinator is not None:
        kwargs["coordinator_address"] = args.coordinator
    if args.num_processes is not None:
        kwargs["num_processes"] = args.num_processes
    if args.process_id is not None:
        kwargs["process_id"] = args.process_id
    try:
        jax.distributed.initialize(**kwargs)
    except (RuntimeError, ValueError) as err:
        raise UserError(f"jax.distributed.initialize failed: {str(err).splitlines()[0]}") from None
    return jax.process_index() == 0
