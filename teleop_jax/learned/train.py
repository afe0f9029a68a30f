"""Sequence-mode training of streaming networks: whole trajectories, burn-in, truncated BPTT, vmapped members.

The data are per-step sequences: standardised features ``U`` (B, N, F) of B trajectories and,
per member m, targets ``Y[m]`` (B, N) and weights ``W[m]`` (B, N) (1 on the member's training
steps, 0 elsewhere: the folds of the stacking are members). A network sees at step k the window
of the last R feature rows (rows before k = 0 are the loop at rest, `rest`), exactly as the
channel's ring buffer holds them.

Training: each trajectory is cut into chunks of `chunk` steps; a chunk starting at step s is
preceded by `burn_in` steps that only warm the carry up (no loss, no gradient: truncated
backpropagation through time over the chunk); steps before k = 0 leave the carry at its initial
state, so a chunk at the start of a trajectory sees exactly the streaming state. Each epoch a
member visits every chunk in its own random order, `batch_size` chunks per Adam step; a batch
with no weight for the member is no step. Every sample of the member's bands is used, once per
epoch, without recomputing overlapping windows.

Validation and prediction are streaming: a scan over whole trajectories from k = 0, the exact
function the channel runs. Early stopping per member on the validation MSE, best parameters kept;
the members train as one `vmap`ped program (one compile for the folds and the refit).

Shared with the paper recipe's trainer (`models/train.py`): the optimiser, the equal-shape
minibatches (`batch_slots`), the step skipped on a batch of padding (`guarded_step`), the
early-stopping rule, the member keys and the result (`TrainResult`). What differs is the data
(whole trajectories in chunks with burn-in, not windows) and the epoch loop: here on the host
around one compiled epoch (the streaming validation is a separate program), there one
`while_loop` inside the compiled program.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..models.train import TrainResult, batch_slots, early_stopping, guarded_step, member_keys, optimiser
from ..sim.channels import freeze


@dataclasses.dataclass(frozen=True)
class SequenceConfig:
    """Optimiser and sequence settings (hashable: it keys the compiled programs)."""

    learning_rate: float = 3e-3
    batch_size: int = 32          # chunks per Adam step
    chunk: int = 256              # steps of a chunk (the backpropagation horizon)
    burn_in: int = 128            # steps before a chunk that warm the carry up
    max_epochs: int = 8
    patience: int = 3
    min_delta: float = 0.0
    seed: int = 0

    def __post_init__(self):
        for name in ("batch_size", "chunk", "max_epochs", "patience"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value > 0):
                raise ValueError(f"SequenceConfig.{name} must be a positive integer, got {value!r}")
        if not (isinstance(self.burn_in, int) and self.burn_in >= 0):
            raise ValueError(f"SequenceConfig.burn_in must be an integer >= 0, got {self.burn_in!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")


def pad_rest(U, rest, rows: int):
    """U (B, N, F) with `rows` rest rows in front (the loop before t = 0)."""
    front = jnp.broadcast_to(jnp.asarray(rest, U.dtype), (U.shape[0], rows, U.shape[2]))
    return jnp.concatenate([front, U], axis=1)


def stream(net, params, U, rest, window: int):
    """The network's outputs (B, N) over whole trajectories, step by step from the rest state."""
    batch = U.shape[0]
    ring0 = jnp.broadcast_to(jnp.asarray(rest, jnp.float32), (batch, window, U.shape[2]))

    def one(carry, u):
        ring, c = carry
        ring = jnp.concatenate([ring[:, 1:], u[:, None]], axis=1)
        c, y = net.apply({"params": params}, c, ring)
        return (ring, c), y

    _, ys = jax.lax.scan(one, (ring0, net.init_carry(batch)), jnp.swapaxes(U, 0, 1).astype(jnp.float32))
    return ys.T


def chunk_starts(n_steps: int, chunk: int) -> np.ndarray:
    return np.arange(0, n_steps, chunk, dtype=np.int64)


@functools.lru_cache(maxsize=None)
def _programs(net, cfg: SequenceConfig, window: int, n_batches: int):
    tx = optimiser(cfg.learning_rate)
    T = cfg.burn_in + cfg.chunk
    offsets = jnp.arange(T) - cfg.burn_in                      # step of each position relative to the chunk start

    def gather(U_pad, starts, traj):
        """Windows (b, T, R, F) for chunks (traj, start), and which positions are at k >= 0."""
        steps = starts[:, None] + offsets[None]                              # (b, T)
        pad = window - 1 + cfg.burn_in
        rows = steps[:, :, None] + pad - (window - 1) + jnp.arange(window)[None, None]   # (b, T, R)
        return U_pad[traj[:, None, None], rows], steps

    def loss_fn(params, windows, steps, y, w, key):
        b = windows.shape[0]
        started = steps >= 0

        def one(c, xs):
            win, ok, j = xs
            new, out = net.apply({"params": params}, c, win, train=True, rngs={"dropout": jax.random.fold_in(key, j)})
            c = freeze(ok, new, c)
            return c, out

        xs = (jnp.swapaxes(windows, 0, 1), started.T, jnp.arange(T))
        burn = jax.tree.map(lambda a: a[:cfg.burn_in], xs)
        main = jax.tree.map(lambda a: a[cfg.burn_in:], xs)
        carry, _ = jax.lax.scan(one, net.init_carry(b), burn)
        _, out = jax.lax.scan(one, jax.lax.stop_gradient(carry), main)        # (chunk, b)
        err = (out.T - y) ** 2
        return jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)

    def epoch(params, opt, key, U_pad, traj_of, start_of, Y, W):
        """One member's epoch: every chunk once, in this member's random order."""
        n = traj_of.shape[0]
        order, live = batch_slots(jax.random.permutation(key, n), n, n_batches, cfg.batch_size)

        def step(carry, i):
            p, o = carry
            idx = jax.lax.dynamic_slice_in_dim(order, i * cfg.batch_size, cfg.batch_size)
            alive = jax.lax.dynamic_slice_in_dim(live, i * cfg.batch_size, cfg.batch_size)
            traj, start = traj_of[idx], start_of[idx]
            windows, steps = gather(U_pad, start, traj)
            main = steps[:, cfg.burn_in:]
            inside = (main < Y.shape[1]) & (main >= 0)
            safe = jnp.clip(main, 0, Y.shape[1] - 1)
            y = Y[traj[:, None], safe]
            w = jnp.where(inside, W[traj[:, None], safe], 0.0) * alive[:, None]
            return guarded_step(tx, loss_fn, p, o, w, windows, steps, y, w, jax.random.fold_in(key, i)), None

        (params, opt), _ = jax.lax.scan(step, (params, opt), jnp.arange(n_batches))
        return params, opt

    def val_mse(params, U_val, Y_val, W_val, rest):
        pred = stream(net, params, U_val, rest, window)
        return jnp.sum((pred - Y_val) ** 2 * W_val) / jnp.maximum(jnp.sum(W_val), 1.0)

    def init(key, window_example):
        carry = net.init_carry(1)
        params = net.init({"params": key}, carry, window_example)["params"]
        return params, tx.init(params)

    member_axes = (0, 0, 0, None, None, None, 0, 0)
    return (jax.jit(jax.vmap(init, in_axes=(0, None))),
            jax.jit(jax.vmap(epoch, in_axes=member_axes)),
            jax.jit(jax.vmap(val_mse, in_axes=(0, None, 0, 0, None))),
            jax.jit(jax.vmap(lambda p, U, rest: stream(net, p, U, rest, window), in_axes=(0, None, None))))


_keep = jax.jit(freeze)            # `new` for the members where the flag (M,) holds, else `old`


@jax.jit
def _epoch_keys(keys, epoch):
    return jax.vmap(lambda k: jax.random.fold_in(k, epoch))(keys)


SequenceResult = TrainResult     # one result type for both recipes' members (`models/train.py`)


def train_members(net, cfg: SequenceConfig, U, Y, W, val_rows, W_val, rest, window: int, *,
                  keys=None, progress=None) -> TrainResult:
    """Train M members of `net` (see the module doc).

    U (B, N, F) standardised features; Y, W (M, B, N) targets and training weights per member;
    `val_rows` the trajectories holding validation steps and W_val (M, len(val_rows), N) their
    validation weights; `rest` (F,) the standardised features of the loop at rest.
    `progress(epoch, val_mse (M,))` after each epoch."""
    U = jnp.asarray(U, jnp.float32)
    Y, W = jnp.asarray(Y, jnp.float32), jnp.asarray(W, jnp.float32)
    M, B, N = Y.shape
    starts = chunk_starts(N, cfg.chunk)
    traj_of = np.repeat(np.arange(B), starts.size)
    start_of = np.tile(starts, B)
    any_weight = np.asarray(W).reshape(M, B, -1)
    useful = np.array([any_weight[:, t, s:s + cfg.chunk].sum() > 0 for t, s in zip(traj_of, start_of)])
    traj_of, start_of = jnp.asarray(traj_of[useful]), jnp.asarray(start_of[useful])
    n_batches = max(1, -(-int(useful.sum()) // cfg.batch_size))
    init, epoch, val_mse, _ = _programs(net, cfg, window, n_batches)
    if keys is None:
        keys = member_keys(cfg.seed, M)
    init_keys = jax.vmap(lambda k: jax.random.fold_in(k, 10_001))(keys)
    params, opt = init(init_keys, jnp.zeros((1, window, U.shape[2]), jnp.float32))
    U_pad = pad_rest(U, rest, window - 1 + cfg.burn_in)
    U_val, Y_val = U[np.asarray(val_rows)], Y[:, np.asarray(val_rows)]
    W_val = jnp.asarray(W_val, jnp.float32)
    rest = jnp.asarray(rest, jnp.float32)

    best = params
    best_val = np.full(M, np.inf)
    best_epoch = np.full(M, -1)
    wait = np.zeros(M, int)
    active = np.ones(M, bool)
    history = np.full((M, cfg.max_epochs), np.nan)
    epochs = np.zeros(M, int)
    for e in range(cfg.max_epochs):
        new_params, new_opt = epoch(params, opt, _epoch_keys(keys, e), U_pad, traj_of, start_of, Y, W)
        params, opt = _keep(jnp.asarray(active), (new_params, new_opt), (params, opt))
        vl = np.asarray(val_mse(params, U_val, Y_val, W_val, rest), np.float64)
        history[active, e] = vl[active]
        epochs[active] += 1
        improved, best_val, best_epoch, wait = early_stopping(np, active, vl, best_val, best_epoch, wait, e,
                                                              cfg.min_delta)
        best = _keep(jnp.asarray(improved), params, best)
        if progress is not None:
            progress(e, vl)
        active &= wait < cfg.patience
        if not active.any():
            break
    return TrainResult(jax.tree.map(np.asarray, best), best_val, best_epoch, epochs, history)


def predict_members(net, cfg: SequenceConfig, params, U, rest, window: int, chunk_rows: int = 64) -> np.ndarray:
    """(M, B, N) streaming outputs of stacked member parameters over whole trajectories."""
    _, _, _, predict = _programs(net, cfg, window, 1)
    U = jnp.asarray(U, jnp.float32)
    rest = jnp.asarray(rest, jnp.float32)
    outs = [np.asarray(predict(params, U[i:i + chunk_rows], rest)) for i in range(0, U.shape[0], chunk_rows)]
    return np.concatenate(outs, axis=1)
