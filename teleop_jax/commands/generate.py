"""`teleop-jax generate`: batched ideal / disturbed dataset generation into an on-disk store."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..errors import UserError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "generate", help="generate an ideal / disturbed dataset (batched, sharded over local devices)",
        description="Simulate every operator input in the ideal and the disturbed scenario (one batched "
                    "call per chunk, spread over all local JAX devices) and stream the rollouts into an "
                    "HDF5 dataset. See docs/data.md.")
    p.add_argument("--preset", default=None, help="small (tests, demo) or paper (the paper's scale); default small")
    p.add_argument("--config", default=None, metavar="FILE.toml", help="TOML dataset config (may name a preset)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override one config field, e.g. --set n_trajectories=64 (repeatable)")
    p.add_argument("--seed", type=int, default=None, help="random seed (overrides the config)")
    p.add_argument("--noise-power", default=None, metavar="P[,P...]",
                   help="noise power; several values sweep it (then --out must contain {noise_power})")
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


def _overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq or not name.strip():
            raise UserError(f"--set expects NAME=VALUE, got {item!r}")
        name, value = name.strip(), value.strip()
        if name.startswith("params."):
            out.setdefault("params", {})[name[len("params."):]] = value
        elif name == "kinds":  # kinds=step:1,sine:2
            kinds = {}
            for part in filter(None, value.split(",")):
                kind, _, weight = part.partition(":")
                kinds[kind.strip()] = weight or 1.0
            out["kinds"] = kinds
        else:
            out[name] = value
    return out


def build_configs(args) -> list:
    from ..data.config import config_from_dict, load_config, preset

    overrides = _overrides(args.set)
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


def _progress_bar(config, enabled: bool):
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=config.n_trajectories, unit="traj", desc="generate", file=sys.stderr, dynamic_ncols=True)
    start = time.perf_counter()
    done = {"steps": 0}

    def update(n_traj, n_steps):
        done["steps"] += n_steps
        bar.update(n_traj)
        rate = done["steps"] / max(time.perf_counter() - start, 1e-9)
        bar.set_postfix_str(f"{rate / 1e6:.2f} M steps/s")

    return update, bar.close


def run(args) -> int:
    from ..data.dataset import generate_dataset
    from .data import format_summary, summarize

    configs = build_configs(args)           # every config is validated before any work starts
    outs = [Path(args.out.replace("{noise_power}", f"{c.noise_power:g}")) for c in configs]
    writer = True
    if args.distributed:
        writer = _initialize_distributed(args)
    elif any(v is not None for v in (args.coordinator, args.num_processes, args.process_id)):
        raise UserError("--coordinator, --num-processes and --process-id need --distributed")
    for out in outs:
        if writer and out.exists() and not args.overwrite:
            raise UserError(f"{out} exists; pass --overwrite to replace it")
    if args.devices is not None:
        import jax
        if not 1 <= args.devices <= len(jax.local_devices()):
            raise UserError(f"--devices must be in 1..{len(jax.local_devices())}, got {args.devices}")
    results = []
    for config, out in zip(configs, outs):
        update, close = _progress_bar(config, writer and not args.no_progress)
        timings: dict = {}
        try:
            generate_dataset(config, out, n_devices=args.devices, compression=args.compression,
                     overwrite=args.overwrite, progress=update, timings=timings)
        finally:
            close()
        if not writer:
            continue
        summary = summarize(out)
        summary["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        if args.plot:
            summary["figures"] = write_figures(out, Path(args.plot))
        results.append(summary)
        diverged = summary["trajectories"] - summary["healthy_trajectories"]
        if summary["healthy_trajectories"] == 0:
            raise UserError(f"every one of the {summary['trajectories']} trajectories diverged "
                            f"(ideal {summary['diverged']['ideal']}, disturbed {summary['diverged']['disturbed']}): "
                            "the loop is unstable with these parameters; the dataset holds no windows")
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
        print(json.dumps(results if len(results) > 1 else results[0], indent=2))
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


def write_figures(path: Path, folder: Path) -> list[str]:
    from ..data.windows import band_bounds
    from ..data.dataset import load_dataset
    from ..plotting.data import plot_overlay, plot_splits

    folder.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(path, verify=False)
    c = ds.config
    inputs, targets, names_in, names_out = ds.learning_arrays()
    bands = band_bounds(c.n_trajectories * c.n_records, c.test_fraction, c.validation_fraction, c.n_folds)
    stem = path.stem
    split_png, overlay_png = folder / f"{stem}_splits.png", folder / f"{stem}_overlay.png"
    plot_splits(inputs, targets, bands, c.sample_time, split_png, names_in, names_out,
                title=f"{stem}: {c.n_trajectories} trajectories x {c.duration:g} s, noise power {c.noise_power:g}")
    plot_overlay(ds.arrays, c.sample_time, 0, overlay_png,
                 title=f"{stem}: trajectory 0 ({ds.kind_names[int(ds.kinds[0])]}), ideal vs disturbed")
    return [str(split_png), str(overlay_png)]
