"""Flax (linen) networks of the learned channel: windows (batch, window, channels) → (batch, n_out).

Linen's functional `init` / `apply` keep the parameters a plain pytree, which is what lets the K
fold models train as one program: the trainer stacks K parameter trees on a leading fold axis and
`jax.vmap`s one member's training over it (see `train.py`).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from .config import CNNLSTMConfig, LSTMConfig

ACTIVATIONS = {"tanh": jnp.tanh, "relu": jax.nn.relu, "sigmoid": jax.nn.sigmoid, "gelu": jax.nn.gelu,
        "linear": lambda x: x}


def lstm_weights(module: nn.Module, n_in: int, units: int):
    """The LSTM's parameters in `module`'s own scope (so saved trees keep their paths): Glorot-uniform
    input kernel, orthogonal recurrent kernel, forget-gate bias 1 (Keras's initialisers)."""
    w_in = module.param("kernel", nn.initializers.glorot_uniform(), (n_in, 4 * units), jnp.float32)
    w_rec = module.param("recurrent_kernel", _orthogonal_blocks, (units, 4 * units), jnp.float32)
    bias = module.param("bias", _forget_bias_one, (4 * units,), jnp.float32)
    return w_in, w_rec, bias


def lstm_gates(z, c, activation: str = "tanh"):
    """The one definition of the LSTM's gate maths (Keras-style): pre-activations z (…, 4u) of the
    gates i, f, g, o and the cell state c (…, u) → (h, c). Sigmoid gates, `activation` on the cell
    input and output."""
    act = ACTIVATIONS[activation]
    i, f, g, o = jnp.split(z, 4, axis=-1)
    c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * act(g)
    return jax.nn.sigmoid(o) * act(c), c


class LSTMCell(nn.Module):
    """One step of the LSTM: (h, c), x (B, F) → (h, c). The streaming networks' cell
    (`learned/networks.py`)."""

    units: int
    activation: str = "tanh"

    @nn.compact
    def __call__(self, carry, x):
        w_in, w_rec, bias = lstm_weights(self, x.shape[-1], self.units)
        h, c = carry
        return lstm_gates(x @ w_in + h @ w_rec + bias[None], c, self.activation)


class LSTM(nn.Module):
    """An LSTM layer over (batch, time, features) → hidden state at the last step (batch, units).

    The cell of `LSTMCell` (`lstm_weights`, `lstm_gates`), but the input projection of all time
    steps is one matmul; only the recurrence runs in a `lax.scan` (this compiles about twice as
    fast as `nn.RNN(nn.OptimizedLSTMCell)` and runs faster on CPU).
    """

    units: int
    activation: str = "tanh"

    @nn.compact
    def __call__(self, x):
        u = self.units
        w_in, w_rec, bias = lstm_weights(self, x.shape[-1], u)
        z_in = jnp.einsum("btf,fg->tbg", x, w_in) + bias[None, None]   # (time, batch, 4u)

        def cell(carry, z_t):
            h, c = carry
            return lstm_gates(z_t + h @ w_rec, c, self.activation), None

        zeros = jnp.zeros((x.shape[0], u), z_in.dtype)
        (h, _), _ = jax.lax.scan(cell, (zeros, zeros), z_in)
        return h


def _orthogonal(key, u: int, dtype):
    """A Haar-random orthogonal (u, u) matrix: the Q of a Gaussian matrix's QR with R's diagonal
    positive (Flax's `orthogonal()` up to rounding), by Gram–Schmidt with one re-orthogonalisation.

    Not `jnp.linalg.qr`: under `vmap` (the K folds, the members) that is one batched LAPACK call,
    which jaxlib parallelises on XLA:CPU's intra-op pool from inside a pool thread and waits for;
    two such calls running at once on a 2-thread pool wait for each other forever (seen here in
    gdb: both pool threads in `ParallelBatchMap` → `BlockingCounter::Wait`)."""
    a = jax.random.normal(key, (u, u), dtype)
    def column(j, q):
        v = a[:, j]
        for _ in range(2):                        # the columns of q from j on are still zero
            v = v - q @ (q.T @ v)
        return q.at[:, j].set(v / jnp.linalg.norm(v))

    return jax.lax.fori_loop(0, u, column, jnp.zeros((u, u), dtype))


def _orthogonal_blocks(key, shape, dtype):
    u = shape[0]
    keys = jax.random.split(key, 4)
    return jnp.concatenate([_orthogonal(k, u, dtype) for k in keys], axis=-1)


def _forget_bias_one(key, shape, dtype):
    u = shape[0] // 4
    return jnp.zeros(shape, dtype).at[u:2 * u].set(1.0)


class LSTMRegressor(nn.Module):
    """LSTM(units, activation) over the window → hidden state at the last step → dropout → Dense(n_out)."""

    units: int = 64
    dropout: float = 0.3
    activation: str = "tanh"
    n_out: int = 2

    @nn.compact
    def __call__(self, x, *, train: bool = False):
        h = LSTM(self.units, self.activation)(x)
        h = nn.Dropout(self.dropout, deterministic=not train)(h)
        return nn.Dense(self.n_out)(h)


class CNNLSTM(nn.Module):
    """Conv1D(filters, kernel, 'valid', ReLU) → max-pool → LSTM(units) → dropout → Dense(dense, ReLU)
    → Dense(n_out)."""

    filters: int = 64
    kernel_size: int = 5
    pool_size: int = 2
    units: int = 100
    dropout: float = 0.3
    dense_units: int = 50
    n_out: int = 2

    @nn.compact
    def __call__(self, x, *, train: bool = False):
        h = nn.Conv(self.filters, (self.kernel_size,), padding="VALID")(x)
        h = jax.nn.relu(h)
        h = nn.max_pool(h, (self.pool_size,), strides=(self.pool_size,))
        h = LSTM(self.units)(h)
        h = nn.Dropout(self.dropout, deterministic=not train)(h)
        h = jax.nn.relu(nn.Dense(self.dense_units)(h))
        return nn.Dense(self.n_out)(h)


def build(net_config, n_out: int) -> nn.Module:
    """The linen module for a network config."""
    if isinstance(net_config, LSTMConfig):
        return LSTMRegressor(net_config.units, net_config.dropout, net_config.activation, n_out)
    if isinstance(net_config, CNNLSTMConfig):
        c = net_config
        return CNNLSTM(c.filters, c.kernel_size, c.pool_size, c.units, c.dropout, c.dense_units, n_out)
    raise TypeError(f"no network for config {type(net_config).__name__}")


def dense_layers(params) -> list[str]:
    """Names of the Dense layers in a parameter tree, in layer order (``Dense_0``, ``Dense_1``, …, by
    number: ``Dense_10`` after ``Dense_9``). The last one is the output layer."""
    return sorted((k for k in params if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))


def n_outputs(params) -> int:
    """Output width of a network's parameters: the bias of its last Dense layer."""
    return int(np.shape(params[dense_layers(params)[-1]]["bias"])[-1])


def min_window(net_config) -> int:
    return net_config.min_window() if isinstance(net_config, CNNLSTMConfig) else 1
