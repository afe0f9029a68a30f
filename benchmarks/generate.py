"""Benchmark of dataset generation (issue 3): wall time, peak memory and the simulator's share.

    .venv/bin/python benchmarks/generate.py                 # paper preset + the large streamed case
    .venv/bin/python benchmarks/generate.py --case paper    # only the paper preset
    .venv/bin/python benchmarks/generate.py --case large --large-trajectories 512   # a smaller large case

Every case runs in its own fresh process (so imports, compilation and peak memory are its own):
* ``paper``: ``generate --preset paper`` end to end as the CLI does it (import, compile, simulate,
  write, verify-and-summarise), then a second, warm generation in the same process to split the
  compile time from the run time. Peak memory is the process's maximum resident set size.
* ``large``: 4096 trajectories x 60 s at 1 ms (``record = "learning"``, 128 trajectories per
  chunk, lzf compression) streamed to disk; peak RSS must stay under 4 GiB. By default the next
  chunk is simulated while the current one is written (``--no-prefetch``: strictly in turn, which
  makes ``simulate_s`` the simulator's exclusive share).

Prints a table and writes ``benchmarks/results/generate.json``. Not a test: numbers depend on the
machine (the device, the core count and what else runs on it are recorded with them).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def child_paper(folder: Path) -> dict:
    start = time.perf_counter()
    from teleop_jax.commands.data import summarize
    from teleop_jax.data import preset
    from teleop_jax.data import dataset
    import jax

    imported = time.perf_counter()
    config = preset("paper")
    cold: dict = {}
    dataset.generate_dataset(config, folder / "paper.h5", timings=cold)
    summary = summarize(folder / "paper.h5")              # what the CLI prints: load, verify, prepare
    end_to_end = time.perf_counter() - start
    warm: dict = {}
    dataset.generate_dataset(config, folder / "paper_warm.h5", timings=warm)
    steps = 2 * config.n_trajectories * config.n_steps
    return {
        "case": "paper", "config": config.to_dict(), "devices": [str(d) for d in jax.local_devices()],
        "wall_s_end_to_end": round(end_to_end, 3),
        "import_s": round(imported - start, 3),
        "cold": {k: round(v, 3) for k, v in cold.items()},
        "warm": {k: round(v, 3) for k, v in warm.items()},
        "compile_s_estimate": round(cold["simulate_s"] - warm["simulate_s"], 3),
        "simulator_share_cold": round(cold["simulate_s"] / end_to_end, 3),
        "simulator_share_warm": round(warm["simulate_s"] / warm["total_s"], 3),
        "simulated_steps": steps, "warm_steps_per_s": round(steps / warm["simulate_s"]),
        "file_mib": round((folder / "paper.h5").stat().st_size / 2**20, 2),
        "test_windows": summary["windows"]["test"], "windows": summary["windows"],
        "snr_db": summary["snr_db"], "peak_rss_mib": round(_peak_rss_mib(), 1),
    }


def child_large(folder: Path, n_trajectories: int, duration: float, chunk: int, compression: str,
                prefetch: bool) -> dict:
    start = time.perf_counter()
    from teleop_jax.data import preset
    from teleop_jax.data import dataset
    import jax

    config = preset("paper").replace(n_trajectories=n_trajectories, duration=duration, record="learning",
                                     chunk_trajectories=chunk)
    timings: dict = {}
    target = folder / "large.h5"
    content_hash = dataset.generate_dataset(config, target, compression=compression, timings=timings, prefetch=prefetch)
    size = target.stat().st_size
    verify_start = time.perf_counter()
    dataset.read_header(target)
    steps = 2 * config.n_trajectories * config.n_steps
    return {
        "case": "large", "n_trajectories": n_trajectories, "duration_s": duration, "chunk_trajectories": chunk,
        "record": config.record, "compression": compression, "prefetch": prefetch, "devices": [str(d) for d in jax.local_devices()],
        "wall_s": round(time.perf_counter() - start, 3), "timings": {k: round(v, 3) for k, v in timings.items()},
        # with prefetch, simulate_s is the time the writer waited for the simulator, not its run time
        ("simulator_wait_share" if prefetch else "simulator_share"): round(timings["simulate_s"] / timings["total_s"], 3),
        "simulated_steps": steps, "steps_per_s_overall": round(steps / timings["total_s"]),
        "samples_stored": config.n_trajectories * config.n_records,
        "file_gib": round(size / 2**30, 3), "content_hash": content_hash,
        "header_check_s": round(time.perf_counter() - verify_start, 3),
        "peak_rss_mib": round(_peak_rss_mib(), 1), "peak_rss_under_4_gib": _peak_rss_mib() < 4096,
    }


def run_child(args: list[str]) -> dict:
    load_before = os.getloadavg()
    start = time.perf_counter()
    out = subprocess.run([sys.executable, __file__, "--child", *args], cwd=REPO, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"benchmark child {args} failed:\n{out.stderr[-3000:]}")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["process_wall_s"] = round(time.perf_counter() - start, 3)
    # other work on the machine slows compilation most: keep the load next to the numbers
    result["load_avg_1_5_15_before"] = [round(v, 2) for v in load_before]
    result["load_avg_1_5_15_after"] = [round(v, 2) for v in os.getloadavg()]
    result["date_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", choices=["paper", "large", "all"], default="all")
    p.add_argument("--large-trajectories", type=int, default=4096)
    p.add_argument("--large-duration", type=float, default=60.0)
    p.add_argument("--large-chunk", type=int, default=128)
    p.add_argument("--compression", default="lzf", choices=["gzip", "lzf", "none"], help="for the large case")
    p.add_argument("--no-prefetch", action="store_true", help="large case: simulate and write strictly in turn")
    p.add_argument("--folder", default=None, help="scratch folder (default: a temporary one, removed after)")
    p.add_argument("--out", default=str(HERE / "results" / "generate.json"))
    p.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args()

    if args.child:
        case, folder, *rest = args.child
        if case == "paper":
            result = child_paper(Path(folder))
        else:
            n, duration, chunk, compression = int(rest[0]), float(rest[1]), int(rest[2]), rest[3]
            result = child_large(Path(folder), n, duration, chunk, compression, rest[4] == "prefetch")
        print(json.dumps(result))
        return 0

    results = {"machine": {"platform": platform.platform(), "python": platform.python_version(),
                           "cpu_count": os.cpu_count()}}
    with tempfile.TemporaryDirectory(dir=args.folder) as folder:
        if args.case in ("paper", "all"):
            r = results["paper"] = run_child(["paper", folder])
            print(f"paper preset: {r['process_wall_s']:.2f} s process wall ({r['wall_s_end_to_end']:.2f} s end to end "
                  f"after interpreter start, import {r['import_s']:.2f} s); cold simulate {r['cold']['simulate_s']:.2f} s "
                  f"(compile ~{r['compile_s_estimate']:.2f} s), write {r['cold']['write_s']:.2f} s; warm simulate "
                  f"{r['warm']['simulate_s']:.2f} s of {r['warm']['total_s']:.2f} s "
                  f"(simulator share {r['simulator_share_warm']:.0%} warm, {r['simulator_share_cold']:.0%} cold); "
                  f"peak RSS {r['peak_rss_mib']:.0f} MiB; {r['test_windows']} test windows")
        if args.case in ("large", "all"):
            r = results["large"] = run_child(["large", folder, str(args.large_trajectories), str(args.large_duration),
                                              str(args.large_chunk), args.compression,
                                              "no-prefetch" if args.no_prefetch else "prefetch"])
            print(f"large ({'prefetch' if r['prefetch'] else 'no prefetch'}): "
                  f"{r['n_trajectories']} x {r['duration_s']:g} s streamed in {r['wall_s']:.1f} s "
                  f"({'waiting for the simulator' if r['prefetch'] else 'simulate'} {r['timings']['simulate_s']:.1f} s = "
                  f"{r.get('simulator_share', r.get('simulator_wait_share')):.0%}, "
                  f"{r['steps_per_s_overall'] / 1e6:.2f} M steps/s overall), file {r['file_gib']:.2f} GiB ({r['compression']}), "
                  f"peak RSS {r['peak_rss_mib']:.0f} MiB (under 4 GiB: {r['peak_rss_under_4_gib']})")
    out = Path(args.out)
    previous = json.loads(out.read_text()) if out.exists() else {}
    previous.update(results)
    from teleop_jax.io.atomic import write_text

    out.parent.mkdir(parents=True, exist_ok=True)
    write_text(out, json.dumps(previous, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
