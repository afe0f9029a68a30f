"""Reverse mode against the forward rollout: time and compile time of `jax.value_and_grad` of a
tracking loss through a 20 s rollout: the step loop with its line adjoint (`sim.adjoint`), the
step loop as JAX transposes it (`line_adjoint=False`, the reference) and the block path, side by side.

Scenario: the simulator benchmark's disturbed case (modified wave, jittered delay, in-loop noise),
batch 256 × 20 s at dt = 1 ms, the design's seven signals recorded every 10th step, float32.

    python benchmarks/gradient.py                  # writes benchmarks/results/gradient.json
    python benchmarks/gradient.py --batch 64 --seconds 5 --out /tmp/gradient.json   # smaller
    python benchmarks/gradient.py --seconds 5 --blocks 0 --max-delay 0.25 0.5 2.0 \
        --out /tmp/gradient-buffer.json   # reverse-mode cost against the delay lines' length
    python benchmarks/gradient.py --seconds 5 --blocks 0 --backward-blocks 1 4 16 64 \
        --out /tmp/gradient-backward-blocks.json        # the line adjoint's backward blocks (SimConfig.backward_block)
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from common import write_results  # noqa: E402
from simulator import drive_for  # noqa: E402
from teleop_jax.sim import SimConfig, paper_params, rollout  # noqa: E402

RECORD = ("x_m", "x_s", "v_m", "v_s", "F_h", "F_e", "E")


def loss(params, drive, config):
    r, _ = rollout(params, drive, config)
    return jnp.mean((r["x_m"] - r["x_s"]) ** 2) + 1e-3 * jnp.mean((r["F_h"] - r["F_e"]) ** 2) + 1e-3 * jnp.mean(r["E"])


def measure(params, drive, config) -> dict:
    """Best of 3 after the first call, forward, value_and_grad and the reverse pass's forward half
    (`jax.vjp` up to its residuals) alternately, and the compile times."""
    forward = jax.jit(loss, static_argnames="config")
    both = jax.jit(jax.value_and_grad(loss), static_argnames="config")
    residuals = jax.jit(lambda p, d, config: jax.vjp(lambda q: loss(q, d, config), p)[1], static_argnames="config")
    t = time.perf_counter(); jax.block_until_ready(forward(params, drive, config)); forward_first = time.perf_counter() - t
    t = time.perf_counter(); jax.block_until_ready(both(params, drive, config)); grad_first = time.perf_counter() - t
    jax.block_until_ready(residuals(params, drive, config))
    best_f = best_g = best_r = float("inf")
    for _ in range(3):
        t = time.perf_counter(); jax.block_until_ready(forward(params, drive, config)); best_f = min(best_f, time.perf_counter() - t)
        t = time.perf_counter(); jax.block_until_ready(both(params, drive, config)); best_g = min(best_g, time.perf_counter() - t)
        t = time.perf_counter(); jax.block_until_ready(residuals(params, drive, config)); best_r = min(best_r, time.perf_counter() - t)
    return dict(forward_s=best_f, value_and_grad_s=best_g, ratio=best_g / best_f,
                residual_forward_s=best_r, backward_s=best_g - best_r,
                forward_compile_and_first_s=forward_first, gradient_compile_and_first_s=grad_first,
                gradient_compile_s=grad_first - best_g, peak_rss_gib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
                load=os.getloadavg()[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--blocks", type=int, nargs="+", default=[0, 50], help="SimConfig.block values (0: step loop)")
    ap.add_argument("--max-delay", type=float, nargs="+", default=[0.5],
                    help="SimConfig.max_delay values [s]: the delay lines' length (2^k slots, `sim.delay`)")
    ap.add_argument("--backward-blocks", type=int, nargs="+", default=[SimConfig.backward_block],
                    help="SimConfig.backward_block values for the line adjoint (steps per block of its backward pass)")
    ap.add_argument("--out", default="benchmarks/results/gradient.json")
    args = ap.parse_args()
    n = int(round(args.seconds / 1e-3))
    drive = drive_for(args.batch, n)
    params = paper_params()
    results = dict(machine=dict(platform=platform.platform(), cpus=os.cpu_count(), jax=jax.__version__, gpu="none"),
                   batch=args.batch, seconds=args.seconds, record=list(RECORD), decimate=10, runs={})
    for max_delay in args.max_delay:
        for block in args.blocks:
            # (line adjoint, its backward block): the step loop's variants, or the block path alone
            variants = ([(True, b) for b in args.backward_blocks] + [(False, None)]) if block == 0 else [(True, None)]
            for line_adjoint, backward_block in variants:
                config = SimConfig(n_steps=n, max_delay=max_delay, block=block, decimate=10, record=RECORD,
                                   line_adjoint=line_adjoint, backward_block=backward_block or SimConfig.backward_block)
                row = measure(params, drive, config)
                key = str(block) if len(args.max_delay) == 1 else f"block {block}, max_delay {max_delay:g} s"
                key += "" if line_adjoint or block else " (JAX's transpose)"
                key += f", backward blocks of {backward_block}" if backward_block and len(args.backward_blocks) > 1 else ""
                results["runs"][key] = dict(row, block=block, max_delay=max_delay, line_adjoint=line_adjoint,
                                            backward_block=config.backward_block if line_adjoint and not block else None,
                                            buffer_length=config.buffer_length)
                print(f"{key} ({config.buffer_length} slots): forward "
                      f"{row['forward_s']:.2f} s, value_and_grad {row['value_and_grad_s']:.2f} s ({row['ratio']:.1f}x: "
                      f"forward with residuals {row['residual_forward_s'] / row['forward_s']:.1f}x, "
                      f"backward {row['backward_s'] / row['forward_s']:.1f}x), "
                      f"gradient compile ~{row['gradient_compile_s']:.0f} s, peak RSS {row['peak_rss_gib']:.2f} GiB "
                      f"(load {row['load']:.2f})", flush=True)
    write_results(args.out, results)


if __name__ == "__main__":
    main()
