"""Simulator throughput: trajectory-steps per second of the batched rollout.

Scenario (the paper's disturbed case): modified wave channel, Gaussian delay jitter held 2 s,
in-loop band-limited noise, every signal recorded, dt = 1 ms. Measured at batch 1, 256 and 4096,
compile time apart, against the batched NumPy loop of `teleop_jax.reference` in the same process.
Also: the cost of one step counted by XLA (FLOPs, bytes), this machine's measured copy bandwidth,
what that implies as a ceiling, the two-device (two-core) sharded rollout, and peak memory of a
4096 × 60 s rollout with decimated recording.

    python benchmarks/simulator.py                 # full run, writes benchmarks/results/simulator.json
    python benchmarks/simulator.py --quick         # small sizes, for a smoke check
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from common import timed, write_results  # noqa: E402
from teleop_jax.reference import simulate_numpy  # noqa: E402
from teleop_jax.signals import forces, make_drive  # noqa: E402
from teleop_jax.sim import SIGNALS, SimConfig, paper_params, simulate, simulate_sharded  # noqa: E402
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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke check)")
    parser.add_argument("--out", default="benchmarks/results/simulator.json")
    args = parser.parse_args()

    n_steps = 200 if args.quick else 2_000
    batches = [1, 64] if args.quick else [1, 256, 4096]
    numpy_batches = [1, 64] if args.quick else [1, 256, 4096]
    numpy_steps = 100 if args.quick else 300
    params = paper_params()
    config = SimConfig(n_steps=n_steps, dt=DT, max_delay=0.5, record=SIGNALS)
    results = {
        "machine": dict(platform=platform.platform(), processor=platform.processor() or platform.machine(),
                        cpu_count=os.cpu_count(), jax=jax.__version__, devices=[str(d) for d in jax.devices()]),
        "scenario": "modified-wave, delay 0.1 s + N(0, 0.001 s^2) held 2 s, in-loop noise P=1 Ts=0.1 s, "
                    f"all {len(SIGNALS)} signals recorded, float32, dt=1 ms, {n_steps} steps",
        "jax": {}, "jax_time_major": {}, "jax_sharded_2_devices": {}, "numpy": {},
    }
    for batch in batches:
        drive = drive_for(batch, n_steps)
        first, best = timed(lambda: simulate(params, drive, config))
        results["jax"][batch] = dict(compile_and_first_run_s=first, run_s=best, steps_per_s=batch * n_steps / best)
        tm_config = dataclasses.replace(config, time_major=True)
        first, best = timed(lambda: simulate(params, drive, tm_config))
        results["jax_time_major"][batch] = dict(compile_and_first_run_s=first, run_s=best, steps_per_s=batch * n_steps / best)
        if batch % len(jax.devices()) == 0 and len(jax.devices()) > 1:
            first, best = timed(lambda: simulate_sharded(params, drive, config))
            results["jax_sharded_2_devices"][batch] = dict(compile_and_first_run_s=first, run_s=best,
                                                           steps_per_s=batch * n_steps / best)
        print(f"jax    batch {batch:>5}: {results['jax'][batch]['steps_per_s']:.3g} trajectory-steps/s "
              f"(compile+first {results['jax'][batch]['compile_and_first_run_s']:.2f} s)"
              + f", time-major records {results['jax_time_major'][batch]['steps_per_s']:.3g}/s"
              + (f", sharded over {len(jax.devices())} devices {results['jax_sharded_2_devices'][batch]['steps_per_s']:.3g}/s"
                 if batch in results["jax_sharded_2_devices"] else ""), flush=True)

    for batch in numpy_batches:
        drive = drive_for(batch, numpy_steps)
        per_step = lambda h: np.asarray(h.values)[:, np.minimum(np.arange(numpy_steps) // h.hold_steps, h.values.shape[1] - 1)]
        inputs = (params.to_dict(), np.asarray(drive.force), per_step(drive.delay_forward),
                  per_step(drive.delay_backward), per_step(drive.noise), DT)
        start = time.perf_counter()
        simulate_numpy(*inputs)
        elapsed = time.perf_counter() - start
        results["numpy"][batch] = dict(run_s=elapsed, steps=numpy_steps, steps_per_s=batch * numpy_steps / elapsed)
        speedup = results["jax"][batch]["steps_per_s"] / results["numpy"][batch]["steps_per_s"]
        results["jax"][batch]["speedup_vs_numpy"] = speedup
        print(f"numpy  batch {batch:>5}: {results['numpy'][batch]['steps_per_s']:.3g} trajectory-steps/s "
              f"-> jax is {speedup:.1f}x", flush=True)

    top = max(batches)
    flops = step_flops(top, config)
    bytes_ = bytes_per_step(len(SIGNALS) - 1)
    bandwidth = copy_bandwidth()
    peak = matmul_flops()
    memory_ceiling, compute_ceiling = bandwidth / bytes_, peak / flops
    achieved = max(results[kind].get(top, {}).get("steps_per_s", 0)
                   for kind in ("jax", "jax_time_major", "jax_sharded_2_devices"))
    results["limits"] = dict(
        flops_per_trajectory_step=flops, bytes_per_trajectory_step=bytes_,
        bytes_per_trajectory_step_time_major=bytes_per_step(len(SIGNALS) - 1, transpose=False),
        copy_bandwidth_bytes_per_s=bandwidth, matmul_flops_per_s=peak,
        memory_ceiling_steps_per_s=memory_ceiling, compute_ceiling_steps_per_s=compute_ceiling,
        achieved_steps_per_s=achieved, achieved_fraction_of_ceiling=achieved / min(memory_ceiling, compute_ceiling),
    )
    print(f"limit  per trajectory-step {flops:.0f} FLOPs (XLA count) and {bytes_} bytes; copy bandwidth "
          f"{bandwidth / 1e9:.1f} GB/s -> {memory_ceiling:.3g} steps/s; matmul {peak / 1e9:.0f} GFLOP/s -> "
          f"{compute_ceiling:.3g} steps/s; best achieved {achieved:.3g} = "
          f"{achieved / min(memory_ceiling, compute_ceiling):.0%} of the lower ceiling", flush=True)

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
                                   healthy=int((np.asarray(status) < 0).sum()), peak_rss_gib=peak_rss_gib())
    print(f"long   {long_batch} x {long_steps * DT:g} s, decimated 10, 4 signals: {elapsed:.1f} s, "
          f"peak RSS {peak_rss_gib():.2f} GiB", flush=True)

    write_results(args.out, results)


if __name__ == "__main__":
    main()
