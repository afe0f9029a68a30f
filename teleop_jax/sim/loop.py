"""The batched, jit-compiled rollout of the loop (`step.py` holds one step): whole trajectories by
`lax.scan`, in chunks of the batch, tallied without records, the public jit boundaries, the
drive's checks.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..errors import UserError
from . import block as block_path
from .adjoint import line_scan
from .params import Params
from .step import (AGE_SIGNALS, NOISE_MODES, RECEIVED_SIGNALS, RECORDABLE, SIGNALS, Drive, Held,  # noqa: F401
                   LoopState, SimConfig, default_channel, hold_steps, init_state, step)


def _line_adjoint(config: SimConfig, channel) -> bool:
    """Whether reverse mode takes the line adjoint (`adjoint.py`): for affine channels only, whose
    step evaluates the channel once; a non-affine one is evaluated inside `jax.linearize` and again
    at the solution, a read order the adjoint's views are not tested on."""
    return config.line_adjoint and channel.affine


def _step_inputs(drive: Drive):
    """The drive as tables, and ``per_step(tables, k) -> (f_star, t_f, t_b, noise[, age_f, age_b])``
    at step k (the ages on a packet network)."""
    holds = [h.hold_steps for h in (drive.delay_forward, drive.delay_backward, drive.noise)]
    tables = (drive.force.T, [h.values.swapaxes(0, 1) for h in (drive.delay_forward, drive.delay_backward, drive.noise)])
    if drive.packets is not None:
        tables += ((drive.packets.age_forward.T, drive.packets.age_backward.T),)

    def per_step(tables, k):
        force, held = tables[:2]                            # force (N, B): one row per step
        ages = tuple(a[k] for a in tables[2]) if len(tables) > 2 else ()
        return (force[k], *[values[jnp.minimum(k // hold, values.shape[0] - 1)] for values, hold in zip(held, holds)],
                *ages)

    return tables, per_step


def rollout(params: Params, drive: Drive, config: SimConfig, channel=None):
    """A batch of trajectories, un-jitted (jit, vmap over parameters or grad on top of it).

    `drive` has a leading batch axis B on every leaf; `channel` is any channel value (default: the
    modified wave channel). Returns ``(records, status)``: `records[name]` of shape
    (B, n_records), or (n_records, B) with `config.time_major` (`t` is (n_records,)), and `status`
    (B,) int32, −1 for a healthy rollout and the first diverged step otherwise.
    """
    channel = default_channel() if channel is None else channel
    batch = drive.force.shape[0]
    if config.chunk and batch > config.chunk:
        inner = dataclasses.replace(config, chunk=0, record=tuple(s for s in config.record if s != "t"))
        records, status = _by_chunks(lambda d: rollout(params, d, inner, channel), drive, config.chunk,
                                     (int(config.time_major), 0))
        if "t" in config.record:
            records["t"] = config.times()
        return records, status
    if config.block and block_path.supports(channel) and drive.packets is None:
        return block_path.block_rollout(params, drive, config, channel)
    dtype = config.dtype
    params = params.astype(dtype)
    drive = jax.tree.map(lambda a: jnp.asarray(a, dtype), drive)
    state = init_state(config, batch, channel)
    tables, per_step = _step_inputs(drive)

    def one_step(ops, state, k, x):
        return step(config, *ops, state, k, *x)

    final, records = line_scan(one_step, per_step, (params, channel), tables, state, config.n_steps, config.decimate,
                               adjoint=_line_adjoint(config, channel), backward_block=config.backward_block)
    # The last step's state has no next step to judge it.
    last_bad = (final.diverged_at < 0) & ~final.healthy
    status = jnp.where(last_bad, config.n_steps - 1, final.diverged_at).astype(jnp.int32)
    if not config.time_major:
        records = {name: value.T for name, value in records.items()}
    if "t" in config.record:
        records["t"] = config.times()
    return records, status


_rollout_jit = jax.jit(rollout, static_argnames=("config",))


def _by_chunks(run, drive: Drive, chunk: int, axes):
    """``run(drive)`` on groups of `chunk` trajectories, one group after the other, each group's
    outputs written into the whole batch's as it finishes; `axes` gives each output's batch axis
    (a prefix of the outputs' structure). The last group starts early enough to end with the batch,
    so it redoes a few trajectories rather than padding the batch."""
    batch = drive.force.shape[0]

    def take(start):
        return jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, chunk, 0), drive)

    def whole(axis, part):
        return jnp.zeros(part.shape[:axis] + (batch,) + part.shape[axis + 1:], part.dtype)

    def group(g, outputs):
        start = jnp.minimum(g * chunk, batch - chunk)
        put = lambda axis, whole, part: jax.lax.dynamic_update_slice_in_dim(whole, part, start, axis)
        return jax.tree.map(put, axes, outputs, run(take(start)))

    parts = jax.eval_shape(run, take(0))
    axes = jax.tree.map(lambda axis, part: jax.tree.map(lambda _: axis, part), axes, parts)   # one per output
    return jax.lax.fori_loop(0, -(-batch // chunk), group, jax.tree.map(whole, axes, parts))


@struct.dataclass
class Tally:
    """Per-trajectory statistics accumulated at every step of a rollout, over the steps before it
    diverged (nothing is recorded, so a long, wide batch costs no memory for its signals)."""

    steps: Any              # healthy steps counted
    position_sq: Any        # Σ (x_m − x_s)²       [m²]
    force_sq: Any           # Σ (F_h − F_e)²       [N²]
    min_energy: Any         # min over steps of the channel energy E [J]
    max_energy: Any         # max over steps of E [J]
    final_energy: Any       # E at the last healthy step [J]


def tally_rollout(params: Params, drive: Drive, config: SimConfig, channel=None):
    """Like `rollout`, but returns ``(Tally, status)`` instead of records (`record` and
    `decimate` are ignored)."""
    channel = default_channel() if channel is None else channel
    batch = drive.force.shape[0]
    if config.chunk and batch > config.chunk:
        inner = dataclasses.replace(config, chunk=0)
        return _by_chunks(lambda d: tally_rollout(params, d, inner, channel), drive, config.chunk, 0)
    config = dataclasses.replace(config, record=("x_m", "x_s", "F_h", "F_e", "E"), decimate=1, time_major=True)
    params = params.astype(config.dtype)
    drive = jax.tree.map(lambda a: jnp.asarray(a, config.dtype), drive)
    zero = jnp.zeros((batch,), config.dtype)
    inf = jnp.full((batch,), jnp.inf, config.dtype)
    start = (init_state(config, batch, channel), Tally(jnp.zeros((batch,), jnp.int32), zero, zero, inf, -inf, zero))
    tables, per_step = _step_inputs(drive)

    def advance(ops, carry, k, x):
        state, t = carry
        state, r = step(config, *ops, state, k, *x)
        ok = jnp.isfinite(r["E"])                  # records are NaN once a trajectory has diverged
        add = lambda total, v: total + jnp.where(ok, v, 0.0)
        t = Tally(t.steps + ok, add(t.position_sq, (r["x_m"] - r["x_s"]) ** 2), add(t.force_sq, (r["F_h"] - r["F_e"]) ** 2),
                  jnp.where(ok, jnp.minimum(t.min_energy, r["E"]), t.min_energy),
                  jnp.where(ok, jnp.maximum(t.max_energy, r["E"]), t.max_energy),
                  jnp.where(ok, r["E"], t.final_energy))
        return (state, t), None

    (final, t), _ = line_scan(advance, per_step, (params, channel), tables, start, config.n_steps,
                              adjoint=_line_adjoint(config, channel), backward_block=config.backward_block)
    last_bad = (final.diverged_at < 0) & ~final.healthy
    status = jnp.where(last_bad, config.n_steps - 1, final.diverged_at).astype(jnp.int32)
    return t, status


_tally_jit = jax.jit(tally_rollout, static_argnames=("config",))


def check_drive(drive: Drive, config: SimConfig) -> None:
    """Refuse a drive the loop would silently distort: delays or packet ages outside [0, max_delay]
    (a read past the delay line would be cut short, and the recorded delay would not be the applied
    one), or non-finite values. Skipped for traced drives (inside a user's jit)."""
    if any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(drive)):
        return
    if drive.packets is not None:
        for name, age in (("forward", drive.packets.age_forward), ("backward", drive.packets.age_backward)):
            age = np.asarray(age)
            if age.shape != tuple(drive.force.shape):
                raise UserError(f"the {name} packet ages have shape {age.shape}, the force {tuple(drive.force.shape)}")
            if age.size and (not np.isfinite(age).all() or age.min() < 0 or (age != np.round(age)).any()):
                raise UserError(f"the {name} packet ages must be whole steps >= 0")
            oldest = float(age.max()) * config.dt if age.size else 0.0
            if oldest > config.max_delay * (1 + 1e-6):
                k = np.unravel_index(int(np.argmax(age)), age.shape)[1]
                raise UserError(f"the {name} line holds a sample {oldest:.6g} s old at t = {k * config.dt:.6g} s "
                                f"(packet loss), beyond the delay line's capacity max_delay = {config.max_delay:.6g} s: "
                                "raise max_delay")
    for name, held in (("forward", drive.delay_forward), ("backward", drive.delay_backward)):
        values = np.asarray(held.values)
        if values.size and not np.isfinite(values).all():
            raise UserError(f"the {name} delay profile holds non-finite values")
        if values.size and values.min() < 0:
            raise UserError(f"the {name} delay goes down to {values.min():.6g} s; delays must be >= 0")
        if values.size and values.max() > config.max_delay * (1 + 1e-6):
            raise UserError(f"the {name} delay reaches {values.max():.6g} s, beyond the delay line's capacity "
                            f"max_delay = {config.max_delay:.6g} s: raise max_delay")
    for name, a in (("operator force", drive.force), ("noise", drive.noise.values)):
        if not bool(jnp.isfinite(jnp.asarray(a)).all()):
            raise UserError(f"the {name} holds non-finite values")


def for_loop(channel, params: Params, drive: Drive | None = None):
    """The channel that runs on the loop of `params` driven by `drive`: `channel` itself, or what a
    value with a ``for_loop(params, drive)`` method (a deployment guarding the loops and lines it
    was trained for) says."""
    if channel is None:
        return default_channel()
    hook = getattr(channel, "for_loop", None)
    return channel if hook is None else hook(params, drive)


def simulate(params: Params, drive: Drive, config: SimConfig, channel=None):
    """The public jit boundary over `rollout`: only `config` and the channel's static settings fix
    the program, so new parameter, force, delay, noise or channel-parameter values reuse it. The
    drive is checked first (`check_drive`)."""
    check_drive(drive, config)
    return _rollout_jit(params, drive, config, for_loop(channel, params, drive))


def simulate_tally(params: Params, drive: Drive, config: SimConfig, channel=None):
    """The jit boundary over `tally_rollout` (the drive is checked first)."""
    check_drive(drive, config)
    return _tally_jit(params, drive, config, for_loop(channel, params, drive))


def describe_status(status) -> list[str]:
    """Human-readable status per trajectory: 'ok' or 'diverged at step k'."""
    return ["ok" if int(k) < 0 else f"diverged at step {int(k)}" for k in jnp.atleast_1d(status)]
