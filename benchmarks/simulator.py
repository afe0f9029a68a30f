"""Simulator throughput: trajectory-steps per second of the batched rollout.

Scenario (the paper's disturbed case): modified wave channel, Gaussian delay jitter held 2 s,
in-loop band-limited noise, every signal recorded, dt = 1 ms. Measured at batch 1, 256 and 4096,
compile time apart, in one process: the step loop (batch-first, time-major, sharded over two
devices with either layout, and E only on one or two devices), the block path (`SimConfig.block`;
all signals batch-first and time-major, and E only), the compiled per-trajectory loop of
`benchmarks/compiled.py` (Numba, parallel over the batch; its column is skipped with a note when
numba is not installed) and the batched NumPy loop of `teleop_jax.reference`. The compiled loop and the block path are checked against the step loop
(largest difference printed). Also: FLOPs per trajectory-step (XLA's count and our own), bytes,
this machine's copy bandwidth and matmul rate as ceilings, and peak memory of a 4096 × 60 s
rollout with decimated recording. Every result carries the load average when it was taken: the
machine is shared, so runs with a load above ~1.5 are slower than the machine is.

    python benchmarks/simulator.py                 # full run, writes benchmarks/results/simulator.json
    python benchmarks/simulator.py --quick         # small sizes, for a smoke check

The run measures with teleop_jax's loop hoisting (`teleop_jax/__init__.py`: XLA:CPU compiles each
while loop into one function) and then, as its baseline, runs the step loop again in a child process
with XLA's default per-kernel loops (`--loops per-kernel --step-only`; the option is per process).
"""

from __future__ import annotations

import os
import sys

TWO_DEVICES = "--xla_force_host_platform_device_count=2"
os.environ.setdefault("XLA_FLAGS", TWO_DEVICES)
PER_KERNEL_LOOPS = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024"   # XLA's default
# `--loops per-kernel` (parsed again below) has to be in XLA_FLAGS before teleop_jax and JAX start.
if "--loops" in sys.argv[:-1] and sys.argv[sys.argv.index("--loops") + 1] == "per-kernel":
    os.environ["XLA_FLAGS"] += " " + PER_KERNEL_LOOPS

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax, not an installed one

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import compiled  # noqa: E402
from common import timed, write_results  # noqa: E402
from teleop_jax.reference import simulate_numpy  # noqa: E402
from teleop_jax.signals import forces, make_drive  # noqa: E402
from teleop_jax.sim import SIGNALS, SimConfig, paper_params, rollout, simulate, simulate_sharded  # noqa: E402
from teleop_jax.sim.loop import default_channel, init_state, step  # noqa: E402

DT = 1e-3


def drive_for(batch, n_steps, seed=0):
    t = jnp.arange(n_steps) * DT
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    # Forces are drawn 256 trajectories at a time: the mixture's intermediates for the whole batch
    # of a long rollout would dominate the peak memory of the benchmark.
    chunk = jax.vmap(lambda k: forces.random_mixture(k, t, 100.0))
    force = jnp.concatenate([chunk(keys[i:i + 256]) for i in range(0, batch, 256)])
    return make_drive(jax.random.PRNGKey(seed + 1), force, DT, jitter_variance=0.001, jitter_sample_time=2.0,
                      noise_power=1.0, noise_sample_time=0.1)


def step_flops(batch, config):
    """XLA's own count of FLOPs of one batched step (outside any loop), per trajectory."""
    params = paper_params().astype(config.dtype)
    channel = default_channel()
    state = init_state(config, batch, channel)
    args = (state, jnp.int32(5), jnp.ones(batch), jnp.full(batch, 0.1), jnp.full(batch, 0.1), jnp.zeros((batch, 2)))
    compiled = jax.jit(lambda s, k, f, tf, tb, n: step(config, params, channel, s, k, f, tf, tb, n)).lower(*args).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan"))) / batch


def bytes_per_step(n_recorded: int, itemsize: int = 4, transpose: bool = True) -> int:
    """Bytes that must move per trajectory-step (XLA's 'bytes accessed' counts whole delay buffers
    for an in-place row update, so it is no guide): the force read, the two delay-line writes and
    four interpolated reads, the recorded signals written, and the one transpose of the record to
    batch-first (read + write)."""
    return itemsize * (1 + 2 + 4 + n_recorded + (2 * n_recorded if transpose else 0))


def matmul_flops():
    """FLOP/s of a large float32 matmul on this machine: a practical compute peak."""
    a = jnp.ones((2048, 2048), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    _, best = timed(lambda: mm(a))
    return 2 * 2048**3 / best


def copy_bandwidth():
    """Bytes per second of a large array copy (read + write), NumPy, one core: the memory ceiling."""
    src = np.ones(64 * 2**20 // 8)
    dst = np.empty_like(src)
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - start)
    return 2 * src.nbytes / best


def peak_rss_gib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def block_flops(config, batch=256):
    """XLA's count of FLOPs of one block of the block path, per trajectory-step (it counts every branch
    of the per-block choice, the step-loop fallbacks included, so it is an upper bound of the fast path)."""
    one = dataclasses.replace(config, n_steps=config.block)
    drive = drive_for(batch, config.block)
    compiled_ = jax.jit(lambda d: rollout(paper_params(), d, one)).lower(drive).compile()
    cost = compiled_.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan"))) / (batch * config.block)


def own_block_flops(block: int, sub: int) -> dict:
    """Our count of the block path's fast path per trajectory-step (multiply and add count one each)."""
    count = dict(line_reads=2 * 3,                        # interpolation of two windows
                 residual_constants=20,                   # the loop equations at zero state
                 recurrence=2 * (4 + 2 * sub) * 4,        # [s, r_0..r_{l-1}] @ W per sub-block of l steps
                 signals=45,                              # the loop equations at the solved states
                 power=3, energy=2 * block,               # running sum as a triangular matmul
                 divergence=10 + 2 * block)               # thresholds, then a strict-prefix matmul
    count["total"] = sum(count.values())
    return count


def load():
    return os.getloadavg()[0]


def rate(fn, steps, repeats=3):
    first, best = timed(fn, repeats)
    return dict(compile_and_first_run_s=first, run_s=best, steps_per_s=steps / best, load=load())


def max_relative_difference(a: dict, b: dict, names) -> dict:
    out = {}
    for name in names:
        x, y = np.asarray(a[name], np.float64), np.asarray(b[name], np.float64)
        scale = np.nanmax(np.abs(y)) or 1.0
        out[name] = float(np.nanmax(np.abs(x - y)) / scale)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke check)")
    parser.add_argument("--block", type=int, default=50, help="SimConfig.block for the block path")
    parser.add_argument("--chunk", type=int, default=128, help="SimConfig.chunk for the chunked step loop")
    parser.add_argument("--loops", choices=("hoisted", "per-kernel"), default="hoisted",
                        help="XLA:CPU loops compiled into one function each (teleop_jax's setting) or XLA's default")
    parser.add_argument("--step-only", action="store_true",
                        help="only the step loop's columns (no baseline child, compiled loop, NumPy or limits)")
    parser.add_argument("--out", default="benchmarks/results/simulator.json")
    args = parser.parse_args()

    n_steps = 200 if args.quick else 2_000
    batches = [1, 64] if args.quick else [1, 256, 4096]
    numpy_steps = 100 if args.quick else 300
    params = paper_params()
    config = SimConfig(n_steps=n_steps, dt=DT, max_delay=0.5, record=SIGNALS)
    blocks = dataclasses.replace(config, block=args.block)
    results = {
        "machine": dict(platform=platform.platform(), processor=platform.processor() or platform.machine(),
                        cpu_count=os.cpu_count(), jax=jax.__version__, devices=[str(d) for d in jax.devices()],
                        gpu="none (CPU only)", load_at_start=os.getloadavg()),
        "scenario": "modified-wave, delay 0.1 s + N(0, 0.001 s^2) held 2 s, in-loop noise P=1 Ts=0.1 s, "
                    f"all {len(SIGNALS)} signals recorded, float32, dt=1 ms, {n_steps} steps",
        "block": args.block,
        "jax": {}, "jax_time_major": {}, "jax_sharded_2_devices": {}, "jax_sharded_2_devices_time_major": {},
        "jax_block": {}, "jax_block_time_major": {}, "jax_block_E_only": {}, "jax_E_only": {},
        "jax_sharded_2_devices_E_only": {}, "compiled_numba": {}, "numpy": {},
        "loops": args.loops, "xla_flags": os.environ.get("XLA_FLAGS", ""), "chunk": args.chunk,
        "jax_chunked_time_major": {}, "jax_sharded_2_devices_chunked_time_major": {},
        "jax_chunked_E_only": {}, "jax_sharded_2_devices_chunked_E_only": {},
    }
    if not compiled.available():
        print("numba is not installed (pip install 'teleop-jax[bench]'): the compiled-loop column is skipped", flush=True)
    e_only, e_only_blocks = (dataclasses.replace(c, record=("E",)) for c in (config, blocks))
    chunked = dataclasses.replace(config, time_major=True, chunk=args.chunk)
    chunked_e_only = dataclasses.replace(chunked, record=("E",))
    for batch in batches:
        drive = drive_for(batch, n_steps)
        steps = batch * n_steps
        row = lambda kind: results[kind][batch]
        results["jax"][batch] = rate(lambda: simulate(params, drive, config), steps)
        results["jax_time_major"][batch] = rate(lambda: simulate(params, drive, dataclasses.replace(config, time_major=True)), steps)
        sharded = batch % len(jax.devices()) == 0 and len(jax.devices()) > 1
        if sharded:
            results["jax_sharded_2_devices"][batch] = rate(lambda: simulate_sharded(params, drive, config), steps)
            results["jax_sharded_2_devices_time_major"][batch] = rate(
                lambda: simulate_sharded(params, drive, dataclasses.replace(config, time_major=True)), steps)
            results["jax_sharded_2_devices_E_only"][batch] = rate(lambda: simulate_sharded(params, drive, e_only), steps)
        results["jax_E_only"][batch] = rate(lambda: simulate(params, drive, e_only), steps)
        in_chunks = batch > args.chunk
        if in_chunks:
            results["jax_chunked_time_major"][batch] = rate(lambda: simulate(params, drive, chunked), steps)
            results["jax_chunked_E_only"][batch] = rate(lambda: simulate(params, drive, chunked_e_only), steps)
            if sharded:
                results["jax_sharded_2_devices_chunked_time_major"][batch] = rate(
                    lambda: simulate_sharded(params, drive, chunked), steps)
                results["jax_sharded_2_devices_chunked_E_only"][batch] = rate(
                    lambda: simulate_sharded(params, drive, chunked_e_only), steps)
        line = (f"batch {batch:>5}: step loop {row('jax')['steps_per_s']:.3g}, time-major {row('jax_time_major')['steps_per_s']:.3g}"
                + (f", sharded {row('jax_sharded_2_devices')['steps_per_s']:.3g}, sharded time-major "
                   f"{row('jax_sharded_2_devices_time_major')['steps_per_s']:.3g}" if sharded else "")
                + (f"; chunk {args.chunk} time-major {row('jax_chunked_time_major')['steps_per_s']:.3g}" if in_chunks else "")
                + (f", sharded {row('jax_sharded_2_devices_chunked_time_major')['steps_per_s']:.3g}"
                   if in_chunks and sharded else "")
                + f"; E only: step {row('jax_E_only')['steps_per_s']:.3g}"
                + (f", sharded {row('jax_sharded_2_devices_E_only')['steps_per_s']:.3g}" if sharded else "")
                + (f", chunk {args.chunk} {row('jax_chunked_E_only')['steps_per_s']:.3g}" if in_chunks else "")
                + (f", chunk {args.chunk} sharded {row('jax_sharded_2_devices_chunked_E_only')['steps_per_s']:.3g}"
                   if in_chunks and sharded else ""))
        if args.step_only:
            print(line + f"  trajectory-steps/s (load {load():.2f}, {args.loops} loops)", flush=True)
            continue
        results["jax_block"][batch] = rate(lambda: simulate(params, drive, blocks), steps)
        results["jax_block_time_major"][batch] = rate(
            lambda: simulate(params, drive, dataclasses.replace(blocks, time_major=True)), steps)
        results["jax_block_E_only"][batch] = rate(lambda: simulate(params, drive, e_only_blocks), steps)
        line += (f"; block {row('jax_block')['steps_per_s']:.3g}, block time-major {row('jax_block_time_major')['steps_per_s']:.3g}"
                 f", block E only {row('jax_block_E_only')['steps_per_s']:.3g}")
        if compiled.available():
            inputs = compiled.prepare(params, drive, DT, config.buffer_length)
            results["compiled_numba"][batch] = rate(lambda: compiled.simulate_compiled(inputs)[0]["E"], steps)
            line += f"; compiled (numba) {row('compiled_numba')['steps_per_s']:.3g}"
            for kind in ("jax", "jax_time_major", "jax_block", "jax_block_time_major", "jax_sharded_2_devices",
                         "jax_sharded_2_devices_time_major", "jax_chunked_time_major",
                         "jax_sharded_2_devices_chunked_time_major"):
                if batch in results[kind]:
                    results[kind][batch]["ratio_to_compiled"] = (results[kind][batch]["steps_per_s"]
                                                                 / row("compiled_numba")["steps_per_s"])
        print(line + f"  trajectory-steps/s (load {load():.2f})", flush=True)
        if batch == batches[1]:   # the checks, side by side
            reference, status = simulate(params, drive, config)
            got, got_status = simulate(params, drive, blocks)
            results["check_block_vs_step"] = dict(max_relative_difference=max_relative_difference(got, reference, SIGNALS[1:]),
                                                  same_status=bool((np.asarray(got_status) == np.asarray(status)).all()))
            print(f"check  block vs step loop (float32): largest relative difference "
                  f"{max(results['check_block_vs_step']['max_relative_difference'].values()):.2e}, same status "
                  f"{results['check_block_vs_step']['same_status']}", flush=True)
            if compiled.available():
                got, got_status = compiled.simulate_compiled(compiled.prepare(params, drive, DT, config.buffer_length))
                results["check_compiled_vs_step"] = dict(
                    max_relative_difference=max_relative_difference(got, reference, compiled.SIGNALS),
                    same_status=bool((got_status == np.asarray(status)).all()))
                print(f"check  compiled loop (float64 arithmetic, float32 records) vs step loop: largest relative "
                      f"difference {max(results['check_compiled_vs_step']['max_relative_difference'].values()):.2e}, "
                      f"same status {results['check_compiled_vs_step']['same_status']}", flush=True)

    if args.step_only:
        results["machine"]["load_at_end"] = os.getloadavg()
        write_results(args.out, results)
        return
    for batch in batches:
        drive = drive_for(batch, numpy_steps)
        per_step = lambda h: np.asarray(h.values)[:, np.minimum(np.arange(numpy_steps) // h.hold_steps, h.values.shape[1] - 1)]
        inputs = (params.to_dict(), np.asarray(drive.force), per_step(drive.delay_forward),
                  per_step(drive.delay_backward), per_step(drive.noise), DT)
        start = time.perf_counter()
        simulate_numpy(*inputs)
        elapsed = time.perf_counter() - start
        results["numpy"][batch] = dict(run_s=elapsed, steps=numpy_steps, steps_per_s=batch * numpy_steps / elapsed, load=load())
        for kind in ("jax", "jax_block"):
            results[kind][batch]["speedup_vs_numpy"] = results[kind][batch]["steps_per_s"] / results["numpy"][batch]["steps_per_s"]
        print(f"numpy  batch {batch:>5}: {results['numpy'][batch]['steps_per_s']:.3g} trajectory-steps/s", flush=True)

    top = max(batches)
    flops = step_flops(top, config)
    flops_block = block_flops(blocks)
    from teleop_jax.sim.block import SUB
    own = own_block_flops(args.block, max(d for d in range(1, min(SUB, args.block) + 1) if args.block % d == 0))
    bytes_ = bytes_per_step(len(SIGNALS) - 1)
    # Block path, batch-first: force read, two windows read, the doubled line writes, the records (no transpose).
    bytes_block = 4 * (1 + 2 * (args.block + 1) / args.block + 4 + (len(SIGNALS) - 1))
    bandwidth = copy_bandwidth()
    peak = matmul_flops()
    memory_ceiling, compute_ceiling = bandwidth / bytes_, peak / flops
    achieved = max(results[kind].get(top, {}).get("steps_per_s", 0)
                   for kind in ("jax", "jax_time_major", "jax_sharded_2_devices", "jax_sharded_2_devices_time_major",
                                "jax_block", "jax_block_time_major", "jax_chunked_time_major",
                                "jax_sharded_2_devices_chunked_time_major"))
    results["limits"] = dict(
        flops_per_trajectory_step=flops, bytes_per_trajectory_step=bytes_,
        bytes_per_trajectory_step_time_major=bytes_per_step(len(SIGNALS) - 1, transpose=False),
        block_flops_per_trajectory_step_xla=flops_block, block_flops_per_trajectory_step_own=own,
        block_bytes_per_trajectory_step=bytes_block,
        copy_bandwidth_bytes_per_s=bandwidth, matmul_flops_per_s=peak,
        memory_ceiling_steps_per_s=memory_ceiling, compute_ceiling_steps_per_s=compute_ceiling,
        block_memory_ceiling_steps_per_s=bandwidth / bytes_block,
        achieved_steps_per_s=achieved, achieved_fraction_of_ceiling=achieved / min(memory_ceiling, compute_ceiling),
    )
    print(f"limit  step loop: {flops:.0f} FLOPs (XLA count), {bytes_} bytes per trajectory-step; block path: "
          f"{flops_block:.0f} FLOPs (XLA, every branch), {own['total']} FLOPs (own count of the fast path), "
          f"{bytes_block:.0f} bytes; copy bandwidth {bandwidth / 1e9:.1f} GB/s, matmul {peak / 1e9:.0f} GFLOP/s; "
          f"best achieved {achieved:.3g}", flush=True)

    long_steps = 6_000 if args.quick else 60_000
    long_batch = 256 if args.quick else 4096
    long_config = SimConfig(n_steps=long_steps, dt=DT, max_delay=0.5, decimate=10, record=("t", "x_m", "x_s", "E"))
    drive = drive_for(long_batch, long_steps)
    start = time.perf_counter()
    records, status = simulate(params, drive, long_config)
    jax.block_until_ready(records)
    elapsed = time.perf_counter() - start
    results["long_rollout"] = dict(batch=long_batch, seconds_simulated=long_steps * DT, decimate=10,
                                   signals=list(long_config.record), wall_s=elapsed,
                                   steps_per_s=long_batch * long_steps / elapsed,
                                   healthy=int((np.asarray(status) < 0).sum()), peak_rss_gib=peak_rss_gib(), load=load())
    print(f"long   {long_batch} x {long_steps * DT:g} s, decimated 10, 4 signals: {elapsed:.1f} s, "
          f"peak RSS {peak_rss_gib():.2f} GiB", flush=True)
    if args.loops == "hoisted":
        results["per_kernel_loops"] = per_kernel_baseline(args)
    results["machine"]["load_at_end"] = os.getloadavg()
    write_results(args.out, results)


def per_kernel_baseline(args) -> dict:
    """The step loop's columns again with XLA's default per-kernel loops, in a child process (the
    loop option is fixed when JAX starts)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "per_kernel.json"
        command = [sys.executable, __file__, "--loops", "per-kernel", "--step-only", "--chunk", str(args.chunk),
                   "--out", str(out)] + (["--quick"] if args.quick else [])
        print("baseline: the step loop with XLA's per-kernel loops (child process)", flush=True)
        subprocess.run(command, check=True, env=dict(os.environ, XLA_FLAGS=TWO_DEVICES))
        return json.loads(out.read_text())


if __name__ == "__main__":
    main()
