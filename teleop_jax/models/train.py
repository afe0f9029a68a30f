"""Optax training of stacked network members (the K fold models, plus the refit) as one program.

A *member* is one network trained on its own rows: the rows of a shared window array `X` that its
boolean mask selects, with its own targets (members may regress different targets: the
Prophet-LSTM's per-output residual LSTMs are members too). One member's whole training — init,
epochs of shuffled minibatches, validation MSE after each epoch, early stopping with the best
parameters kept — is a pure function `member(key, X, Y_m, mask_m, X_val, Y_val_m)`; the program is
`jax.jit(jax.vmap(member))` over the member axis, so the K folds share one compile and one XLA
program, their parameters stacked on a leading axis.

Equal-shape minibatches across members. Each epoch a member orders its training rows randomly,
ahead of its other rows, and walks `n_batches = ceil(max_m n_train_m / batch)` batches of
`batch` positions; positions past its own `n_train_m` weigh 0 (the loss is the weighted mean, so
a short last batch is a smaller batch, as in Keras) and a batch with no weight at all is not an
optimiser step (parameters and Adam state kept). So a member's result does not depend on which
other members it is stacked with: vmapped folds equal folds trained one by one with the same keys
(`tests/test_models_train.py`).

Early stopping per member inside the vmapped program: each member carries its best validation
MSE, the parameters at that epoch, and its epochs without improvement; once that reaches
`patience` the member is inactive and every update of its state is masked out (a `where` on the
`active` flag), while the `while_loop` runs until no member is active or `max_epochs` is reached.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import networks
from .config import TrainConfig

F32 = jnp.float32


@dataclasses.dataclass
class TrainResult:
    """Stacked results, member axis first. `history[m, e]` is member m's validation MSE after epoch
    e (NaN after it stopped); `best_epoch` counts from 0; `epochs` is how many epochs it ran."""

    params: dict
    best_val: np.ndarray
    best_epoch: np.ndarray
    epochs: np.ndarray
    history: np.ndarray

    def member(self, m: int):
        return jax.tree.map(lambda a: np.asarray(a[m]), self.params)


def member_keys(seed: int, n_members: int, offset: int = 0):
    base = jax.random.PRNGKey(seed)
    return jnp.stack([jax.random.fold_in(base, offset + m) for m in range(n_members)])


_EPOCH_HOOK = None   # set by `epoch_progress`: hook(epoch, active, val_mse) per member per epoch


def _tick(epoch, active, value):
    hook = _EPOCH_HOOK
    if hook is not None:
        hook(int(epoch), bool(active), float(value))


@contextlib.contextmanager
def epoch_progress(hook):
    """Call ``hook(epoch, active, val_mse)`` on the host, once per member and epoch (members in
    order, epoch counted from 0), while training programs run: progress bars, Optuna's
    intermediate values. The compiled programs always carry this (cheap) host callback; without a
    hook it does nothing. The hook must not raise (it runs inside the XLA program)."""
    global _EPOCH_HOOK
    previous, _EPOCH_HOOK = _EPOCH_HOOK, hook
    try:
        yield
    finally:
        _EPOCH_HOOK = previous


def _select(flag, new, old):
    return jax.tree.map(lambda a, b: jnp.where(flag, a, b), new, old)


# The pieces both recipes' member trainers share (this one and `learned/train.py`, the streaming
# networks' sequence-mode trainer): the optimiser, equal-shape minibatches, the guarded step, the
# early-stopping rule, the member keys and the result.

def optimiser(learning_rate: float):
    """Adam, as Keras's default optimiser."""
    return optax.adam(learning_rate)


def batch_slots(order, n_valid, n_batches: int, batch: int):
    """Equal-shape minibatches over a member's rows in `order` (its own rows first): `n_batches *
    batch` positions, `order` padded with row 0, and each position's weight (1 for the first
    `n_valid`, 0 for the rest), so a short last batch is a smaller batch and members of different
    sizes share one program."""
    total = n_batches * batch
    n = order.shape[0]
    if total > n:
        order = jnp.concatenate([order, jnp.zeros((total - n,), order.dtype)])
    return order, (jnp.arange(total, dtype=jnp.int32) < n_valid).astype(F32)


def guarded_step(tx, loss_fn, params, opt, weight, *args):
    """One optimiser step on ``loss_fn(params, *args)``, taken only if the batch's `weight` is not
    all zero: a batch of padding is no step (parameters and optimiser state kept)."""
    grads = jax.grad(loss_fn)(params, *args)
    updates, opt_new = tx.update(grads, opt, params)
    params_new = optax.apply_updates(params, updates)
    take = jnp.sum(weight) > 0
    return _select(take, params_new, params), _select(take, opt_new, opt)


def early_stopping(xp, active, value, best_val, best_epoch, wait, epoch, min_delta: float):
    """One epoch of the early-stopping rule, per member: an active member improves when its
    validation `value` beats its best by more than `min_delta`; `wait` counts its epochs without
    improvement. `xp` is `jnp` inside a compiled program, `np` in a host loop. Returns (improved,
    best_val, best_epoch, wait); a member stops once `wait` reaches the patience."""
    improved = active & (value < best_val - min_delta)
    return (improved, xp.where(improved, value, best_val), xp.where(improved, epoch, best_epoch),
            xp.where(active, xp.where(improved, 0, wait + 1), wait))


@functools.lru_cache(maxsize=None)
def _program(net_config, tc: TrainConfig, n_out: int, n_batches: int):
    net = networks.build(net_config, n_out)
    tx = optimiser(tc.learning_rate)
    bs, eb = tc.batch_size, tc.eval_batch

    def loss_fn(params, xb, yb, wb, key):
        pred = net.apply({"params": params}, xb, train=True, rngs={"dropout": key})
        se = jnp.mean((pred - yb) ** 2, axis=-1)
        return jnp.sum(se * wb) / jnp.maximum(jnp.sum(wb), 1.0)

    def val_mse(params, xv, yv, vw):
        _, w, c = xv.shape
        chunks = (xv.reshape(-1, eb, w, c), yv.reshape(-1, eb, yv.shape[-1]), vw.reshape(-1, eb))

        def one(args):
            xb, yb, wb = args
            pred = net.apply({"params": params}, xb)
            return jnp.sum(jnp.mean((pred - yb) ** 2, axis=-1) * wb)

        return jnp.sum(jax.lax.map(one, chunks)) / jnp.sum(vw)

    def member(key, x, y, mask, xv, yv, vw):
        n = x.shape[0]
        k_init, k_run = jax.random.split(key)
        params = net.init({"params": k_init}, x[:1], train=False)["params"]
        opt = tx.init(params)
        n_train = jnp.sum(mask.astype(jnp.int32))
        state = dict(params=params, opt=opt, best=params, best_val=jnp.array(jnp.inf, F32),
                     best_epoch=jnp.array(-1, jnp.int32), wait=jnp.array(0, jnp.int32),
                     epoch=jnp.array(0, jnp.int32), key=k_run,
                     history=jnp.full((tc.max_epochs,), jnp.nan, F32))

        def active_of(s):
            return (s["epoch"] < tc.max_epochs) & (s["wait"] < tc.patience)

        def epoch(s):
            active = active_of(s)
            key, k_perm, k_drop = jax.random.split(s["key"], 3)
            u = jax.random.uniform(k_perm, (n,), F32)
            order, valid = batch_slots(jnp.argsort(jnp.where(mask, u, 2.0)).astype(jnp.int32), n_train,
                                       n_batches, bs)

            def step(carry, b):
                p, o = carry
                idx = jax.lax.dynamic_slice_in_dim(order, b * bs, bs)
                wb = jax.lax.dynamic_slice_in_dim(valid, b * bs, bs)
                return guarded_step(tx, loss_fn, p, o, wb, x[idx], y[idx], wb, jax.random.fold_in(k_drop, b)), None

            (p, o), _ = jax.lax.scan(step, (s["params"], s["opt"]), jnp.arange(n_batches, dtype=jnp.int32))
            vl = val_mse(p, xv, yv, vw)
            jax.debug.callback(_tick, s["epoch"], active, vl)
            improved, best_val, best_epoch, wait = early_stopping(
                jnp, active, vl, s["best_val"], s["best_epoch"], s["wait"], s["epoch"], tc.min_delta)
            slot = jnp.minimum(s["epoch"], tc.max_epochs - 1)
            return dict(
                params=_select(active, p, s["params"]), opt=_select(active, o, s["opt"]),
                best=_select(improved, p, s["best"]), best_val=best_val, best_epoch=best_epoch, wait=wait,
                epoch=jnp.where(active, s["epoch"] + 1, s["epoch"]),
                key=key,
                history=s["history"].at[slot].set(jnp.where(active, vl, s["history"][slot])),
            )

        s = jax.lax.while_loop(active_of, epoch, state)
        return s["best"], s["best_val"], s["best_epoch"], s["epoch"], s["history"]

    return jax.jit(jax.vmap(member, in_axes=(0, None, 0, 0, None, 0, None)))


def _pad_rows(a, multiple, axis=0):
    n = a.shape[axis]
    extra = (-n) % multiple
    if not extra:
        return a
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, extra)
    return np.pad(a, pad)


def train_members(net_config, tc: TrainConfig, x, y, masks, x_val, y_val, keys=None) -> TrainResult:
    """Train M members in one vmapped program.

    x (n, w, c) and x_val (n_val, w, c) are shared; y (M, n, d) or (n, d) (then shared),
    masks (M, n) bool (each member's training rows), y_val (M, n_val, d) or (n_val, d).
    keys (M, 2) PRNG keys; default: member m gets fold_in(PRNGKey(tc.seed), m).
    """
    x = np.asarray(x, np.float32)
    x_val = np.asarray(x_val, np.float32)
    masks = np.asarray(masks, bool)
    n_members = masks.shape[0]
    y = np.asarray(y, np.float32)
    y_val = np.asarray(y_val, np.float32)
    if y.ndim == 2:
        y = np.broadcast_to(y, (n_members,) + y.shape)
    if y_val.ndim == 2:
        y_val = np.broadcast_to(y_val, (n_members,) + y_val.shape)
    n_out = y.shape[-1]
    n_batches = max(1, math.ceil(int(masks.sum(axis=1).max()) / tc.batch_size))
    vw = _pad_rows(np.ones(x_val.shape[0], np.float32), tc.eval_batch)
    xv = _pad_rows(x_val, tc.eval_batch)
    yv = _pad_rows(y_val, tc.eval_batch, axis=1)
    if keys is None:
        keys = member_keys(tc.seed, n_members)
    program = _program(net_config, tc, n_out, n_batches)
    best, best_val, best_epoch, epochs, history = program(jnp.asarray(keys), x, y, masks, xv, yv, vw)
    return TrainResult(jax.tree.map(np.asarray, best), np.asarray(best_val), np.asarray(best_epoch),
                       np.asarray(epochs), np.asarray(history))


@functools.lru_cache(maxsize=None)
def _apply(net_config, n_out: int, stacked: bool):
    net = networks.build(net_config, n_out)

    def one(params, x):
        return net.apply({"params": params}, x)

    return jax.jit(jax.vmap(one, in_axes=(0, None)) if stacked else one)


def predict(net_config, params, x, *, eval_batch: int = 1024, stacked: bool = False) -> np.ndarray:
    """Network outputs on windows x (n, w, c): (n, d), or (M, n, d) for stacked member params.
    Rows go through in chunks of `eval_batch` (the last one padded), so one compile serves any n."""
    x = np.asarray(x, np.float32)
    n = x.shape[0]
    n_out = networks.n_outputs(params)
    fn = _apply(net_config, n_out, stacked)
    chunk = min(eval_batch, _bucket(n))
    xp = _pad_rows(x, chunk)
    out = [np.asarray(fn(params, xp[i:i + chunk])) for i in range(0, xp.shape[0], chunk)]
    return np.concatenate(out, axis=-2)[..., :n, :]


def _bucket(n: int) -> int:
    """Chunk sizes from a few powers of two, so small predictions neither pad to eval_batch nor
    compile once per size."""
    return 1 << max(4, (n - 1).bit_length())
