"""Block stepping for the delay-line channels: `SimConfig.block` steps at a time, the same numbers.

**Why it is exact.** A `DelayLineChannel` couples master and slave only through its two lines. If
every delay a trajectory sees during a block of L steps is long enough that each read falls
before the block (``floor(T/dt) > j`` at step j of the block, i.e. T ≥ L·dt for a delay held over
the block), then every value the block reads is already in the lines when the block starts. The
block is then a linear recurrence with known inputs: the loop's state s = (x_m, v_m, x_s, v_s)
obeys ``s_j = A s_{j−1} + H r_j``, where A and H (4×4, 4×2) depend only on the parameters, and
r_j is the constant part of the two residuals of step j (operator force, noise, the values read
from the lines). The loop evaluates the very same equations (`loop._equations`, the channel's own
law) on whole (B, L) slabs:

1. the reads of both lines for the block: one window of L + 1 samples per trajectory and line
   when its delay is held over the block, else two samples per step;
2. r for every step of the block, the loop equations evaluated at zero state;
3. the states, sub-block by sub-block (`SUB` steps), as batched matmuls
   ``[s_prev, r_0 … r_{l−1}] @ W`` with W = [A^{j+1}; A^{j−i} H] built once per rollout;
4. every signal of the block from those states with the loop equations, the energy as a running
   sum, divergence as in the step loop (a trajectory whose state left the threshold before step
   j has its records NaN from j on, its state frozen and zeros sent down its lines);
5. the sends written to the lines as one slab, the records as one slab.

**Tiles.** The batch is cut into tiles of `TILE` trajectories that run one after the other
(`lax.map`), so that a tile's lines and (B, L) slabs stay in cache for its whole rollout.

**Where it does not apply.** Trajectories with a delay shorter than the block (a jitter draw near
zero, a constant zero delay) are gathered, stepped with the step loop itself (`loop.step`) for the
L steps of the block, and scattered back; when more than `FALLBACK_LANES` trajectories of a tile
need it in a block, the step loop runs the whole tile for that block. Steps after the last whole block run
on the step loop too. Channels other than a plain `DelayLineChannel` (the passivity controller,
the learned channel, `WindowChannel`) never come here (`supports`).

**Lines.** Batch-first, ``(B, 2R)``: sample j lives at column ``j mod R`` and again at
``j mod R + R``, so every window of up to R samples is contiguous. R is a multiple of L and at
least the step loop's buffer length, so reads clip where the step loop clips.

**Reverse mode.** The scan over blocks is split into chunks of about √(number of blocks) blocks,
each under `jax.checkpoint`: the backward pass stores one carry per chunk and recomputes the
chunk, so memory grows with √(horizon) rather than with the horizon, and nothing is stored per
step.

**vmap.** The per-block choice (fast path, a few gathered lanes, or the whole batch on the step
loop) is a `lax.switch`; under `jax.vmap` over drives it becomes a select that evaluates every
branch. Map over groups with `lax.map` instead (as `teleop_jax.design` does).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .channels import DelayLineChannel, Lines
from .rounding import add_compensated
from .step import LoopState, _equations, step

SUB = 10                # steps per matmul of the recurrence
FALLBACK_LANES = 16     # trajectories of a tile a block may send through the step loop before it steps the whole tile
TILE = 256              # trajectories per tile: a tile's lines and slabs stay in cache for its whole rollout


def supports(channel) -> bool:
    """True for the channels the block path evaluates: a plain `DelayLineChannel`."""
    return type(channel) is DelayLineChannel


def ring_length(config) -> int:
    """R: a multiple of the block holding the step loop's buffer length and one block more, so that
    writing a block's slab never overwrites a sample the step loop could still read."""
    L = config.block
    return L * math.ceil((config.buffer_length + L) / L)


class _Prev(NamedTuple):
    """The previous state as `loop._equations` reads it (no channel state: the reads are known)."""

    x_m: Any
    v_m: Any
    x_s: Any
    v_s: Any
    channel: Any = None


@dataclasses.dataclass(frozen=True)
class _KnownReads:
    """The channel's law with its line reads replaced by values known before the block."""

    law: Any
    forward: Any
    backward: Any

    def outputs(self, params, state, ports):
        n1, m2, sent_forward, sent_backward = self.law(params.b, ports.m1, ports.n2, lambda current: self.forward,
                                                       lambda current: self.backward)
        return n1, m2, dict(rx_s=self.forward, rx_m=self.backward, forward=sent_forward, backward=sent_backward)


def _recurrence(config, params, law):
    """(A, H): the loop's step as ``s_j = A s_{j−1} + H r_j`` when the line reads are inputs, from the
    Jacobian of the two residuals (exact: they are affine) with respect to the previous state and the
    two velocities."""
    dtype = config.dtype
    zero = jnp.zeros((), dtype)

    def residuals(z):
        prev = _Prev(z[0], z[1], z[2], z[3])
        inputs = (0, zero, zero, zero, jnp.zeros((2,), dtype))
        (master, slave), _, _ = _equations(config, params, _KnownReads(law, zero, zero), prev, inputs, (z[4], z[5]))
        return jnp.stack([master, slave])

    jac = jax.jacfwd(residuals)(jnp.zeros((6,), dtype))
    jp, jv = jac[:, :4], jac[:, 4:]
    det = jv[0, 0] * jv[1, 1] - jv[0, 1] * jv[1, 0]
    g = -jnp.stack([jnp.stack([jv[1, 1], -jv[0, 1]]), jnp.stack([-jv[1, 0], jv[0, 0]])]) / det   # −Jv⁻¹
    k = g @ jp                                                   # velocities = K s_prev + G r
    dt = config.dt
    p = jnp.diag(jnp.asarray([1.0, 0.0, 1.0, 0.0], dtype))
    q = jnp.asarray([[dt, 0.0], [1.0, 0.0], [0.0, dt], [0.0, 1.0]], dtype)
    return p + q @ k, q @ g


def _sub_block_matrix(a, h, length: int):
    """W with ``[s_prev, r_0, …, r_{l−1}] @ W = [s_0, …, s_{l−1}]`` (rows 4 + 2l, columns 4l)."""
    powers = [jnp.eye(4, dtype=a.dtype)]
    for _ in range(length):
        powers.append(a @ powers[-1])
    zero = jnp.zeros((2, 4), a.dtype)
    top = jnp.concatenate([powers[j + 1].T for j in range(length)], axis=1)                       # (4, 4l)
    rows = [jnp.concatenate([(powers[j - i] @ h).T if j >= i else zero for j in range(length)], axis=1)
            for i in range(length)]                                                                # l × (2, 4l)
    return jnp.concatenate([top] + rows, axis=0)


# ----------------------------------------------------------------------------- inputs of a block

def _held_block(held, k0, length: int):
    """The (B, L[, …]) values of a `Held` table at steps k0 … k0 + L − 1 (k0 a multiple of L)."""
    values, hold = held.values, held.hold_steps
    last = values.shape[1] - 1
    if hold % length == 0:
        column = jax.lax.dynamic_index_in_dim(values, jnp.minimum(k0 // hold, last), axis=1, keepdims=True)
        return jnp.broadcast_to(column, (values.shape[0], length) + values.shape[2:])
    index = jnp.minimum((k0 + jnp.arange(length)) // hold, last)
    return jnp.take(values, index, axis=1)


def _read(ring, k0, delay, config, length: int, constant: bool):
    """The reads of one line at steps k0 … k0 + L − 1 (B, L), as `delay.read` computes them when the
    samples are in the line, and per trajectory whether some read needs a sample of this block."""
    R = ring.shape[1] // 2
    lag = jnp.clip(delay / config.dt, 0.0, config.buffer_length - 1.0)
    whole = jnp.floor(lag)
    frac = lag - whole
    whole = whole.astype(jnp.int32)
    j = jnp.arange(length, dtype=jnp.int32)[None, :]
    inside = jnp.any(whole <= j, axis=1)
    if constant:   # one window of L + 1 samples: [k0 − w − 1, k0 − w + L)
        start = jnp.mod(k0 - whole[:, 0] - 1, R)
        window = jax.vmap(lambda row, s: jax.lax.dynamic_slice_in_dim(row, s, length + 1))(ring, start)
        # Materialised: fused into its consumers the gather runs element by element (several times slower).
        window = jax.lax.optimization_barrier(window)
        newer, older = window[:, 1:], window[:, :-1]
    else:
        newer = jnp.take_along_axis(ring, jnp.mod(k0 + j - whole, R), axis=1)
        older = jnp.take_along_axis(ring, jnp.mod(k0 + j - whole - 1, R), axis=1)
    return (1.0 - frac) * newer + frac * older, inside


class _Carry(NamedTuple):
    state: Any          # (B, 4): x_m, v_m, x_s, v_s
    energy: Any         # (B,)
    energy_error: Any   # (B,) the running energy's rounding (`rounding.py`)
    forward: Any        # (B, 2R) line of the values sent master → slave
    backward: Any       # (B, 2R)
    diverged_at: Any    # (B,) int32
    healthy: Any        # (B,) bool


def _healthy_of(config, x_m, v_m, x_s, v_s, energy):
    thr = config.divergence_threshold
    return ((jnp.abs(x_m) < thr) & (jnp.abs(v_m) < thr) & (jnp.abs(x_s) < thr) & (jnp.abs(v_s) < thr)
            & jnp.isfinite(energy))


def _to_step_lines(ring, lanes, k0, config):
    """The step loop's time-major line (buffer_length, S) of the given trajectories before step k0."""
    R = ring.shape[1] // 2
    n = config.buffer_length
    rows = jnp.arange(n, dtype=jnp.int32)
    sample = k0 - n + jnp.mod(rows - (k0 - n), n)
    return jnp.take(ring, lanes, axis=0, mode="clip")[:, jnp.mod(sample, R)].T


def _held_steps(held, k0, n: int):
    """The (B, n[, …]) values of a `Held` table at steps k0 … k0 + n − 1 (any k0)."""
    values = held.values
    index = jnp.minimum((k0 + jnp.arange(n)) // held.hold_steps, values.shape[1] - 1)
    return jnp.take(values, index, axis=1)


def _step_lanes(config, params, channel, carry: _Carry, lanes, k0, inputs, names):
    """The step loop itself (`loop.step`) for the trajectories `lanes` (an index B is padding), from
    step k0 for as many steps as `inputs` (batch-first force, delays, noise) have columns.

    Returns the per-lane records (S, n) of `names`, the final state and the n samples each line got."""
    take = lambda a: jnp.take(a, lanes, axis=0, mode="clip")
    force, t_f, t_b, noise = (take(a) for a in inputs)
    n = force.shape[1]
    s = take(carry.state)
    state = LoopState(s[:, 0], s[:, 1], s[:, 2], s[:, 3], take(carry.energy), take(carry.energy_error),
                      Lines(_to_step_lines(carry.forward, lanes, k0, config),
                            _to_step_lines(carry.backward, lanes, k0, config)),
                      take(carry.diverged_at), take(carry.healthy))
    step_config = dataclasses.replace(config, decimate=1, block=0, record=tuple(names))

    def advance(state, j):
        return step(step_config, params, channel, state, k0 + j, force[:, j], t_f[:, j], t_b[:, j], noise[:, j])

    final, records = jax.lax.scan(advance, state, jnp.arange(n, dtype=jnp.int32))
    rows = (k0 + jnp.arange(n, dtype=jnp.int32)) & (config.buffer_length - 1)
    sent = (final.channel.forward[rows].T, final.channel.backward[rows].T)
    carry = _Carry(jnp.stack([final.x_m, final.v_m, final.x_s, final.v_s], axis=1), final.energy, final.energy_error,
                   None, None, final.diverged_at, final.healthy)
    return {name: value.T for name, value in records.items()}, carry, sent


def _chunk_size(n_blocks: int) -> int:
    """Blocks per checkpointed chunk: the divisor of n_blocks closest to its square root."""
    divisors = [d for d in range(1, n_blocks + 1) if n_blocks % d == 0]
    return min(divisors, key=lambda d: (abs(d - math.sqrt(n_blocks)), d))


def block_rollout(params, drive, config, channel):
    """`loop.rollout` for a `DelayLineChannel` with ``config.block > 0`` (see the module doc)."""
    params = params.astype(config.dtype)
    drive = jax.tree.map(lambda a: jnp.asarray(a, config.dtype), drive)
    batch = drive.force.shape[0]
    if batch <= TILE:
        return _tile_rollout(params, drive, config, channel)
    # Tiles of TILE trajectories, one after the other (`lax.map`); the last one padded with copies
    # of the last trajectory, dropped from the result.
    tiles = -(-batch // TILE)
    pad = tiles * TILE - batch
    split = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]).reshape((tiles, TILE) + a.shape[1:])
    records, status = jax.lax.map(lambda d: _tile_rollout(params, d, dataclasses.replace(config, record=tuple(
        n for n in config.record if n != "t")), channel), jax.tree.map(split, drive))
    if config.time_major:   # (tiles, n, TILE)
        records = {k: v.transpose(1, 0, 2).reshape(v.shape[1], -1)[:, :batch] for k, v in records.items()}
    else:
        records = {k: v.reshape((-1,) + v.shape[2:])[:batch] for k, v in records.items()}
    if "t" in config.record:
        records["t"] = config.times()
    return records, status.reshape(-1)[:batch]


def _tile_rollout(params, drive, config, channel):
    L, r, dtype, dt = config.block, config.decimate, config.dtype, config.dt
    batch = drive.force.shape[0]
    n_blocks = config.n_steps // L
    R = ring_length(config)
    names = tuple(name for name in config.record if name != "t")
    nan = jnp.asarray(jnp.nan, dtype)
    sub = max(d for d in range(1, min(SUB, L) + 1) if L % d == 0)
    a, h = _recurrence(config, params, channel.law)
    weights = _sub_block_matrix(a, h, sub)
    inclusive = jnp.triu(jnp.ones((L, L), dtype))          # x @ inclusive: running sum over the block
    exclusive = jnp.triu(jnp.ones((L, L), dtype), 1)       # x @ exclusive: sum over the steps before
    constant = [held.hold_steps % L == 0 for held in (drive.delay_forward, drive.delay_backward)]
    lanes_cap = min(batch, FALLBACK_LANES)
    zero = jnp.zeros((), dtype)

    def fast(carry: _Carry, kb):
        k0 = kb * L
        force = jax.lax.dynamic_slice_in_dim(drive.force, k0, L, axis=1)
        t_f = _held_block(drive.delay_forward, k0, L)
        t_b = _held_block(drive.delay_backward, k0, L)
        noise = _held_block(drive.noise, k0, L)
        r_f, inside_f = _read(carry.forward, k0, t_f, config, L, constant[0])
        r_b, inside_b = _read(carry.backward, k0, t_b, config, L, constant[1])
        ok0 = (carry.diverged_at < 0) & carry.healthy
        view = _KnownReads(channel.law, r_f, r_b)
        inputs = (k0, force, t_f, t_b, noise)
        # The constant part of both residuals at every step: the equations at zero state.
        (r_m, r_s), _, _ = _equations(config, params, view, _Prev(zero, zero, zero, zero), inputs, (zero, zero))
        rhs = jnp.stack([jnp.broadcast_to(r_m, force.shape), jnp.broadcast_to(r_s, force.shape)], axis=-1)
        start = jnp.where(ok0[:, None], carry.state, 0.0)
        s, alive, pieces = start, ok0, []
        for q in range(L // sub):
            u = jnp.concatenate([s, rhs[:, q * sub:(q + 1) * sub].reshape(batch, 2 * sub)], axis=1)
            out = (u @ weights).reshape(batch, sub, 4)
            pieces.append(out)
            # A trajectory that left the threshold is masked from there on: restart it from rest so
            # that nothing overflows in the rest of the block.
            alive = alive & jnp.all(jnp.abs(out) < config.divergence_threshold, axis=(1, 2))
            s = jnp.where(alive[:, None], out[:, -1], 0.0)
        states = jnp.concatenate(pieces, axis=1)                                     # (B, L, 4)
        before = jnp.concatenate([start[:, None], states[:, :-1]], axis=1)
        prev = _Prev(before[..., 0], before[..., 1], before[..., 2], before[..., 3])
        (_, _), sig, memo = _equations(config, params, view, prev, inputs, (states[..., 1], states[..., 3]))
        power = sig["M1_port"] * sig["N1"] - sig["M2"] * sig["N2_port"]
        gained = (dt * power) @ inclusive                    # energy since the block's start, per step
        energy = carry.energy[:, None] + gained
        healthy = _healthy_of(config, sig["x_m"], sig["v_m"], sig["x_s"], sig["v_s"], energy)
        ok = ok0[:, None] & (((~healthy).astype(dtype) @ exclusive) == 0)
        n_ok = jnp.sum(ok, axis=1)
        last = jnp.maximum(n_ok - 1, 0)[:, None]
        pick = lambda x: jnp.take_along_axis(x, last, axis=1)[:, 0]
        moved = n_ok > 0
        state = jnp.where(moved[:, None], jnp.stack([pick(sig[k]) for k in ("x_m", "v_m", "x_s", "v_s")], axis=1),
                          carry.state)
        p = jnp.mod(k0, R)

        def write(ring, values):
            values = jnp.where(ok, jnp.broadcast_to(values, force.shape), 0.0)
            ring = jax.lax.dynamic_update_slice_in_dim(ring, values, p, axis=1)
            return jax.lax.dynamic_update_slice_in_dim(ring, values, p + R, axis=1)

        total, error = add_compensated(carry.energy, carry.energy_error, pick(gained))
        new = _Carry(state, jnp.where(moved, total, carry.energy), jnp.where(moved, error, carry.energy_error),
                     write(carry.forward, memo["forward"]), write(carry.backward, memo["backward"]),
                     jnp.where((carry.diverged_at < 0) & (n_ok < L), k0 + n_ok - 1, carry.diverged_at).astype(jnp.int32),
                     jnp.where(moved, pick(healthy), carry.healthy))
        values = dict(sig, T_f=t_f, T_b=t_b, E=energy, rx_m=r_b, rx_s=r_f)
        slabs = {name: jnp.where(ok, values[name], nan)[:, ::r] for name in names}

        # Trajectories whose reads reach into this block: the step loop, gathered, then scattered back.
        # The lines as this block left them still hold every sample the step loop reads
        # (`ring_length`); the state is the one the block started from.
        short = (inside_f | inside_b) & ok0
        start = carry._replace(forward=new.forward, backward=new.backward)

        def stepped(_):
            lanes = jnp.nonzero(short, size=lanes_cap, fill_value=batch)[0].astype(jnp.int32)
            return (lanes,) + _step_lanes(config, params, channel, start, lanes, k0, (force, t_f, t_b, noise), names)

        def nothing(_):
            z = lambda *shape: jnp.zeros((lanes_cap,) + shape, dtype)
            got = _Carry(z(4), z(), z(), None, None, jnp.zeros((lanes_cap,), jnp.int32), jnp.zeros((lanes_cap,), bool))
            return jnp.full((lanes_cap,), batch, jnp.int32), {name: z(L) for name in names}, got, (z(L), z(L))

        lanes, rec, got, sent = jax.lax.cond(jnp.any(short), stepped, nothing, None)
        put = lambda a, v: a.at[lanes].set(v, mode="drop")

        columns = p + jnp.arange(L, dtype=jnp.int32)[None, :]

        def lines(ring, samples):
            ring = ring.at[lanes[:, None], columns].set(samples, mode="drop")
            return ring.at[lanes[:, None], columns + R].set(samples, mode="drop")

        new = _Carry(put(new.state, got.state), put(new.energy, got.energy), put(new.energy_error, got.energy_error),
                     lines(new.forward, sent[0]), lines(new.backward, sent[1]),
                     put(new.diverged_at, got.diverged_at), put(new.healthy, got.healthy))
        slabs = {name: put(slab, rec[name][:, ::r]) for name, slab in slabs.items()}
        if config.time_major:
            slabs = {name: slab.T for name, slab in slabs.items()}
        return new, slabs

    def whole(carry: _Carry, kb):
        """The block on the step loop for every trajectory (when too many need it)."""
        k0 = kb * L
        inputs = (jax.lax.dynamic_slice_in_dim(drive.force, k0, L, axis=1), _held_block(drive.delay_forward, k0, L),
                  _held_block(drive.delay_backward, k0, L), _held_block(drive.noise, k0, L))
        rec, got, sent = _step_lanes(config, params, channel, carry, jnp.arange(batch, dtype=jnp.int32), k0, inputs, names)
        p = jnp.mod(k0, R)

        def write(ring, samples):
            ring = jax.lax.dynamic_update_slice_in_dim(ring, samples, p, axis=1)
            return jax.lax.dynamic_update_slice_in_dim(ring, samples, p + R, axis=1)

        slabs = {name: v[:, ::r] for name, v in rec.items()}
        if config.time_major:
            slabs = {name: slab.T for name, slab in slabs.items()}
        return got._replace(forward=write(carry.forward, sent[0]), backward=write(carry.backward, sent[1])), slabs

    def block(carry: _Carry, kb):
        if lanes_cap >= batch:
            return fast(carry, kb)
        k0 = kb * L
        j = jnp.arange(L, dtype=jnp.int32)[None, :]
        needs = lambda held: jnp.any(jnp.floor(jnp.clip(_held_block(held, k0, L) / dt, 0.0, config.buffer_length - 1.0))
                                     <= j, axis=1)
        short = (needs(drive.delay_forward) | needs(drive.delay_backward)) & (carry.diverged_at < 0) & carry.healthy
        return jax.lax.cond(jnp.sum(short) > lanes_cap, whole, fast, carry, kb)

    ring = jnp.zeros((batch, 2 * R), dtype)
    carry = _Carry(jnp.zeros((batch, 4), dtype), jnp.zeros((batch,), dtype), jnp.zeros((batch,), dtype), ring, ring,
                   jnp.full((batch,), -1, jnp.int32), jnp.ones((batch,), bool))
    parts = []
    if n_blocks:
        # Chunks of blocks under `jax.checkpoint`; each chunk's record slabs go into the records in
        # place (outside the checkpoint, so that the backward pass never stores the records).
        size = _chunk_size(n_blocks)
        per_chunk = size * (L // r)
        inner = jax.checkpoint(lambda carry, kbs: jax.lax.scan(block, carry, kbs), prevent_cse=False)
        shape = (n_blocks * (L // r), batch) if config.time_major else (batch, n_blocks * (L // r))
        records = {name: jnp.zeros(shape, dtype) for name in names}

        def chunk(outer, kbs):
            carry, records = outer
            carry, ys = inner(carry, kbs)
            at = kbs[0] // size * per_chunk
            if config.time_major:      # (size, L/r, B)
                records = {name: jax.lax.dynamic_update_slice_in_dim(records[name], y.reshape(per_chunk, batch), at, 0)
                           for name, y in ys.items()}
            else:                      # (size, B, L/r)
                records = {name: jax.lax.dynamic_update_slice_in_dim(
                    records[name], y.transpose(1, 0, 2).reshape(batch, per_chunk), at, 1) for name, y in ys.items()}
            return (carry, records), None

        (carry, records), _ = jax.lax.scan(chunk, (carry, records),
                                           jnp.arange(n_blocks, dtype=jnp.int32).reshape(-1, size))
        parts.append(records)
    k0 = n_blocks * L
    if k0 < config.n_steps:        # the steps after the last whole block: the step loop
        n = config.n_steps - k0
        inputs = (drive.force[:, k0:], _held_steps(drive.delay_forward, k0, n),
                  _held_steps(drive.delay_backward, k0, n), _held_steps(drive.noise, k0, n))
        rec, got, _ = _step_lanes(config, params, channel, carry, jnp.arange(batch), k0, inputs, names)
        carry = got._replace(forward=carry.forward, backward=carry.backward)
        parts.append({name: (v[:, ::r].T if config.time_major else v[:, ::r]) for name, v in rec.items()})
    axis = 0 if config.time_major else 1
    records = {name: jnp.concatenate([part[name] for part in parts], axis=axis) if len(parts) > 1 else parts[0][name]
               for name in names}
    last_bad = (carry.diverged_at < 0) & ~carry.healthy
    status = jnp.where(last_bad, config.n_steps - 1, carry.diverged_at).astype(jnp.int32)
    if "t" in config.record:
        records["t"] = config.times()
    return records, status
