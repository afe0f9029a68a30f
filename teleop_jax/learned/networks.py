"""Streaming Flax (linen) networks of the network-causal channel: one control step at a time.

Every network maps ``(carry, window) -> (carry, y)`` for a batch: `window` is (B, R, F), the last R
standardised feature rows of its side (newest last, `sim/received.py`), `carry` its own recurrent state
(and ring of past conv outputs), `y` (B,) one output (the side's residual). The *same* function
runs the channel in the loop, step by step, and trains in sequence mode over whole trajectories
(`train.py`): the streaming function is the trained function.

* `LSTMNet`: LSTM(units) on the newest row → dropout → Dense(1). (The residual LSTM of the
  Prophet-LSTM and the LSTM of LSTM-KMeans-RF.)
* `CNNLSTMNet`: Conv1D(filters, kernel, 'valid', ReLU) on the newest `kernel` rows → max over the
  last `pool` conv outputs (a sliding max-pool: the paper's pool of stride `pool` would make the
  LSTM run at a fraction of the control rate) → LSTM(units) → dropout → Dense(dense, ReLU) → Dense(1).

The LSTM cell is the paper recipe's (`models/networks.LSTMCell`: one definition of the gate maths
and the initialisers for both recipes).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from ..models.networks import LSTMCell


class LSTMNet(nn.Module):
    units: int = 24
    dropout: float = 0.0
    activation: str = "tanh"

    def init_carry(self, batch: int, dtype=jnp.float32):
        zero = jnp.zeros((batch, self.units), dtype)
        return (zero, zero)

    @nn.compact
    def __call__(self, carry, window, *, train: bool = False):
        h, c = LSTMCell(self.units, self.activation)(carry, window[:, -1, :])
        out = nn.Dropout(self.dropout, deterministic=not train)(h)
        return (h, c), nn.Dense(1)(out)[:, 0]


class CNNLSTMNet(nn.Module):
    filters: int = 16
    kernel_size: int = 5
    pool_size: int = 2
    units: int = 24
    dropout: float = 0.0
    dense_units: int = 16

    def init_carry(self, batch: int, dtype=jnp.float32):
        zero = jnp.zeros((batch, self.units), dtype)
        return (jnp.zeros((batch, self.pool_size - 1, self.filters), dtype), zero, zero)

    @nn.compact
    def __call__(self, carry, window, *, train: bool = False):
        pooled_past, h, c = carry
        recent_rows = window[:, -self.kernel_size:, :]
        kernel = self.param("conv_kernel", nn.initializers.lecun_normal(), (self.kernel_size, recent_rows.shape[-1],
                                                                             self.filters), jnp.float32)
        bias = self.param("conv_bias", nn.initializers.zeros, (self.filters,), jnp.float32)
        # a 'valid' Conv1D over exactly `kernel` rows is one output: a contraction (XLA's convolution
        # of such tiny shapes is far slower on a CPU than this dot)
        conv = jax.nn.relu(jnp.einsum("bkf,kfo->bo", recent_rows, kernel) + bias[None])
        recent = jnp.concatenate([pooled_past, conv[:, None]], axis=1)        # the last `pool` conv outputs
        h, c = LSTMCell(self.units)((h, c), jnp.max(recent, axis=1))
        out = nn.Dropout(self.dropout, deterministic=not train)(h)
        out = jax.nn.relu(nn.Dense(self.dense_units)(out))
        return (recent[:, 1:], h, c), nn.Dense(1)(out)[:, 0]
