"""Reverse mode of the step loop with the delay lines' adjoint updated in place (`line_scan`).

**Why.** A step reads each delay line at two slots and writes one, but JAX's own transpose of a
scan that carries an (L, B) ring buffer turns every read into a scatter into a fresh (L, B) zero
array, added to the carried cotangent, and XLA copies the carried buffer: every backward step
touches the whole line. Measured (`benchmarks/gradient.py --max-delay`, batch 256 × 5 s):
value_and_grad 0.56 / 1.05 / 1.95 s at 256 / 512 / 2 048 slots, for a forward pass that does not
depend on the line's length; with the line adjoint 0.22 / 0.27 / 0.27 s.

**How.** `line_scan` is a `jax.custom_vjp` around the scan of steps:

* Forward: the same scan. Each step also keeps its starting carry without the lines (positions,
  velocities, energy, controller and network state: the "small" carry) and the value each line
  stored. The stored values, after the lines' starting content, are each line's full history.
* Backward: a scan over the steps in reverse that carries, per line, an adjoint ring (L, B):
  slot j mod L holds the cotangent of sample j from the reads after step j. It runs in blocks of
  `backward_block` steps, because XLA:CPU compiles a loop into one function (several times faster
  per step, `teleop_jax/__init__.py`) only if it holds no scatter, and the ring's updates are
  scatters (each lane reads its own slot). A block starts its local ring (n, B) as the rows of its
  own samples' slots: the cotangents the steps after it left there. Then, at each of its steps k
  in reverse,
  1. the cotangent of the sample stored at k is taken from the local ring;
  2. the step is traced once with its lines' reads gathered from the history (`_Probe`, which
     notes the sample indices), and once with those samples handed in as plain inputs (`_Serve`)
     and differentiated with `jax.vjp`: no (L, B) array is differentiated;
  3. the reads' cotangents of the block's own samples are added into the local ring (a masked
     sum over its n rows); those of earlier samples are kept for later.

  At the block's end its samples' slots are emptied (what was taken, subtracted, so that XLA
  updates the ring in place: an overwrite made it copy the ring) and the kept cotangents are
  scatter-added into their slots, all in one place outside the block's compiled loop.

  Per-step inputs (force, delays, noise) get their cotangents as the backward scan's outputs, and
  the drive tables theirs in one pass at the end.

The forward numbers are the step loop's; the gradient equals JAX's own to float rounding
(`tests/test_sim_adjoint.py`). Lines are the `channels.Lines` in the carry, read and written only
through `delay.read` / `delay.write`. Forward-mode differentiation (`jax.jvp`) does not pass a
custom VJP: set `SimConfig.line_adjoint` False for it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .channels import Lines
from ..errors import UserError
from .delay import LineView, lanes
from .delay import samples as delay_samples
from .delay import write as delay_write


# Steps per block of the backward pass (module doc): long enough that the scatters at a block's end
# cost little per step, short enough that the local ring's masked adds (block × reads per step) do;
# the fastest of 4, 8, 16 and 32 (README, "Reverse mode").
BACKWARD_BLOCK = 16


def _onto_rows(n, rows, values):
    """An (n, B) array holding `values` at `rows` of their lanes ((B,) or (B, K) each; rows outside
    [0, n) dropped): a scatter-add written as a masked sum."""
    hit = jnp.arange(n).reshape((n,) + (1,) * rows.ndim) == rows[None]
    added = jnp.where(hit, values[None], jnp.zeros_like(values[None]))
    return added.sum(axis=2) if rows.ndim == 2 else added


def _is_lines(x) -> bool:
    return isinstance(x, Lines)


def _split(carry):
    """(small leaves, ring buffers, rebuild): `rebuild(small, rings)` puts them back in place."""
    leaves, treedef = jax.tree.flatten(carry, is_leaf=_is_lines)
    is_line = [_is_lines(leaf) for leaf in leaves]
    small = [leaf for leaf, line in zip(leaves, is_line) if not line]
    rings = [ring for leaf, line in zip(leaves, is_line) if line for ring in (leaf.forward, leaf.backward)]

    def rebuild(small, rings):
        small, rings = iter(small), iter(rings)
        return jax.tree.unflatten(treedef, [Lines(next(rings), next(rings)) if line else next(small) for line in is_line])

    return small, rings, rebuild


def has_lines(carry) -> bool:
    return bool(_split(carry)[1])


def _inexact(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


class _Partition:
    """A pytree's leaves split into floating-point ones (differentiated) and the rest (kept)."""

    def __init__(self, tree):
        self.leaves, self.treedef = jax.tree.flatten(tree)
        self.float_at = [i for i, leaf in enumerate(self.leaves) if _inexact(leaf)]

    def floats(self):
        return [self.leaves[i] for i in self.float_at]

    def tree(self, floats):
        leaves = list(self.leaves)
        for i, value in zip(self.float_at, floats):
            leaves[i] = value
        return jax.tree.unflatten(self.treedef, leaves)

    def cotangent(self, floats):
        """The tree's cotangent: `floats` at the floating-point leaves, None (zero) elsewhere."""
        leaves = [None] * len(self.leaves)
        for i, value in zip(self.float_at, floats):
            leaves[i] = value
        return jax.tree.unflatten(self.treedef, leaves)


class _Record(LineView):
    """The ring buffer itself, noting what the step stores (the forward pass's residual)."""

    def __init__(self, buffer):
        self.buffer, self.shape, self.stored = buffer, buffer.shape, None

    def samples(self, step, whole):
        return delay_samples(self.buffer, step, whole)

    def store(self, step, value):
        self.buffer, self.stored = delay_write(self.buffer, step, value), value
        return self


class _Probe(LineView):
    """Serves reads from a line's history (row j + L holds sample j; rows below L are the line's
    starting content) and notes which samples each read took."""

    def __init__(self, history, length):
        self.history, self.shape, self.taken = history, (length, history.shape[1]), []

    def samples(self, step, whole):
        j = step - whole
        lane = lanes(self.shape[1], whole.ndim)
        pair = self.history[j + self.shape[0], lane], self.history[j - 1 + self.shape[0], lane]
        self.taken.append((j, pair))
        return pair

    def store(self, step, value):
        return self


class _Serve(LineView):
    """Serves reads the samples given (in the order the step reads them) and keeps what is stored."""

    def __init__(self, served, shape):
        self.served, self.shape, self.stored = list(served), shape, None

    def samples(self, step, whole):
        return self.served.pop(0)

    def store(self, step, value):
        self.stored = value
        return self


def line_scan(one_step, per_step, ops, tables, init, n_steps: int, decimate: int = 1, adjoint: bool = True,
              backward_block: int = BACKWARD_BLOCK):
    """``lax.scan`` of ``one_step(ops, carry, k, per_step(tables, k)) -> (carry, y)`` over
    k = 0 … n_steps − 1, keeping y of every `decimate`-th step; returns ``(final carry, ys)``.

    `ops` (parameters, the channel) and `tables` (the drive) are differentiated; `one_step` and
    `per_step` must take every traced value through them (they may close over static settings
    only), and `per_step` returns floating-point inputs. With `adjoint` (and lines in the carry)
    the carry's `Lines` get the in-place adjoint of the module doc; else JAX differentiates the
    scan itself.
    """
    r = decimate
    n_records = n_steps // r

    def scan(ops, tables, init, keep):
        def advance(carry, k):
            return one_step(ops, carry, k, per_step(tables, k))

        def noted(carry, k):
            """A step that also returns its residual: the small carry it starts from, what each line stored."""
            small, rings, rebuild = _split(carry)
            views = [_Record(ring) for ring in rings]
            after, y = advance(rebuild(small, views), k)
            after_small, after_views, rebuild = _split(after)
            return rebuild(after_small, [v.buffer for v in after_views]), y, (small, [v.stored for v in after_views])

        def block(carry, first):
            if not keep:
                new, y = advance(carry, first)
                if r > 1:
                    new = jax.lax.fori_loop(1, r, lambda j, c: advance(c, first + j)[0], new)
                return new, y
            new, y, res = noted(carry, first)
            res = jax.tree.map(lambda a: a[None], res)
            if r > 1:
                def unrecorded(carry, k):
                    after, _, res = noted(carry, k)
                    return after, res
                new, more = jax.lax.scan(unrecorded, new, first + jnp.arange(1, r, dtype=jnp.int32))
                res = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), res, more)
            return new, (y, res)

        return jax.lax.scan(block, init, jnp.arange(n_records, dtype=jnp.int32) * r)

    if not (adjoint and has_lines(init)):
        return scan(ops, tables, init, keep=False)

    @jax.custom_vjp
    def run(ops, tables, init):
        return scan(ops, tables, init, keep=False)

    def run_forward(ops, tables, init):
        final, (ys, (smalls, sent)) = scan(ops, tables, init, keep=True)
        flat = lambda a: a.reshape((n_steps,) + a.shape[2:])
        return (final, ys), (ops, tables, init, [flat(a) for a in smalls], [flat(a) for a in sent])

    def run_backward(res, cotangents):
        ops, tables, init, smalls, sent = res
        g_final, g_ys = cotangents
        small0, rings0, rebuild = _split(init)
        histories = [jnp.concatenate([ring, s]) for ring, s in zip(rings0, sent)]
        lengths = [ring.shape[0] for ring in rings0]
        batch = rings0[0].shape[1]
        g_small_final, g_accs, _ = _split(g_final)
        small_part, ops_part = _Partition(small0), _Partition(ops)
        g_small = [g_small_final[i] for i in small_part.float_at]
        g_ops = [jnp.zeros_like(x) for x in ops_part.floats()]

        def back_block(carry, xs):
            """Steps ks[0] … ks[-1] in reverse; the block's length is static (`xs`' leading axis)."""
            g_small, g_accs, g_ops = carry
            ks, block_smalls = xs
            n, k0 = ks.shape[0], ks[0]

            def back(carry, xs):
                g_small, local, g_ops = carry
                k, small = xs
                x = per_step(tables, k)
                step_small = _Partition(small)
                # 1. the cotangent of what each line stored at k: its row of the block's local ring
                g_sent = [loc[k - k0] for loc in local]
                # 2. the step's reads, then the step on those samples, differentiated
                probes = [_Probe(h, length) for h, length in zip(histories, lengths)]
                one_step(ops, rebuild(small, probes), k, x)
                taken = [[j for j, _ in p.taken] for p in probes]
                served = [[pair for _, pair in p.taken] for p in probes]

                def step_on(op_floats, small_floats, x, served):
                    views = [_Serve(s, (length, batch)) for s, length in zip(served, lengths)]
                    after, y = one_step(ops_part.tree(op_floats), rebuild(step_small.tree(small_floats), views), k, x)
                    after_small, after_views, _ = _split(after)
                    if any(v.stored is None for v in after_views):
                        raise UserError("a channel must write each of its delay lines once per step (sim.adjoint)")
                    return [after_small[i] for i in step_small.float_at], [v.stored for v in after_views], y

                _, pullback = jax.vjp(step_on, ops_part.floats(), step_small.floats(), x, served)
                g_y = jax.tree.map(lambda g: jnp.where(k % r == 0, g[k // r], jnp.zeros_like(g[0])), g_ys)
                g_op, g_small, g_x, g_served = pullback((g_small, g_sent, g_y))
                # 3. reads of this block's samples into the local ring; reads of earlier ones wait for
                #    the block's end (a scatter here would keep the loop off XLA:CPU's one-function path)
                local, deferred = list(local), []
                for i, (reads, g_reads) in enumerate(zip(taken, g_served)):
                    later = []
                    for j, (g_newer, g_older) in zip(reads, g_reads):
                        for sample, g in ((j, g_newer), (j - 1, g_older)):
                            local[i] = local[i] + _onto_rows(n, sample - k0, g)
                            later.append((sample, jnp.where(sample < k0, g, jnp.zeros_like(g))))
                    deferred.append(later)
                g_ops = [a + b for a, b in zip(g_ops, g_op)]
                return (g_small, local, g_ops), (g_x, deferred)

            # the block's local ring starts as the rows of its samples' slots: the cotangents that the
            # steps after the block left there (the inner loop then touches no (L, B) array)
            left = [acc[ks & (length - 1)] for acc, length in zip(g_accs, lengths)]
            (g_small, _, g_ops), (g_xs, deferred) = jax.lax.scan(back, (g_small, left, g_ops), (ks, block_smalls),
                                                                 reverse=True)
            # after the block: its samples' slots emptied (what was taken, subtracted: an overwrite
            # makes XLA copy the ring), then the reads of earlier samples added (a slot is shared
            # with the sample L steps earlier)
            g_accs = list(g_accs)
            for i, (later, rows, length) in enumerate(zip(deferred, left, lengths)):
                mask = length - 1
                acc = g_accs[i].at[ks & mask].add(-rows)
                for sample, g in later:
                    acc = acc.at[sample & mask, lanes(batch, sample.ndim - 1)].add(g)
                g_accs[i] = acc
            return (g_small, g_accs, g_ops), g_xs

        ks = jnp.arange(n_steps, dtype=jnp.int32)
        # blocks of `backward_block` steps (at most a line's length, so that a block's slots are
        # distinct), the steps past the last whole block first, as a block of their own
        size = max(1, min(backward_block, *lengths))
        whole = n_steps - n_steps % size
        carry, parts = (g_small, g_accs, g_ops), []
        if whole < n_steps:
            carry, tail = back_block(carry, (ks[whole:], jax.tree.map(lambda a: a[whole:], smalls)))
            parts.append(tail)
        if whole:
            blocked = jax.tree.map(lambda a: a[:whole].reshape((whole // size, size) + a.shape[1:]), (ks, smalls))
            carry, body = jax.lax.scan(back_block, carry, blocked, reverse=True)
            parts.insert(0, jax.tree.map(lambda a: a.reshape((whole,) + a.shape[2:]), body))
        (g_small, g_accs, g_ops) = carry
        g_xs = jax.tree.map(lambda *a: jnp.concatenate(a), *parts)
        # the drive tables: every step's input cotangent, in one pass
        _, pull_tables = jax.vjp(lambda t: jax.vmap(per_step, in_axes=(None, 0))(t, ks), tables)
        (g_tables,) = pull_tables(g_xs)
        return ops_part.cotangent(g_ops), g_tables, rebuild(small_part.cotangent(g_small), g_accs)

    run.defvjp(run_forward, run_backward)
    return run(ops, tables, init)

