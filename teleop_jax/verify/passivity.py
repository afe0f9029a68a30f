"""Passivity, sample-wise and integral.

- `non_expansive_share`: the paper's "passivity ratio", the share of samples with ‖y‖ ≤ ‖u‖. This
  is sample-wise non-expansiveness, not passivity: it says nothing about energy over time.
- `integral_passivity`: from closed-loop rollouts, the minimum over t of the running channel energy
  E(t) = ∫₀ᵗ (M1·N1 − M2·N2) dτ per trajectory, and the share of trajectories for which it never
  goes below −tolerance. That is passivity of the channel over the simulated horizon.
"""

from __future__ import annotations

import jax.numpy as jnp


def non_expansive_share(inputs, outputs):
    """Share of rows with ‖outputs_i‖ ≤ ‖inputs_i‖ (rows flattened)."""
    n = inputs.shape[0]
    u = jnp.linalg.norm(inputs.reshape(n, -1), axis=1)
    y = jnp.linalg.norm(outputs.reshape(n, -1), axis=1)
    return jnp.mean(y <= u)


def integral_passivity(energy, status=None, tolerance: float = 0.0):
    """`energy` (B, T): the running channel energy of B rollouts; `status` (B,) from the simulator.

    Returns a dict: `min_energy` (B,) (NaN-free: only the steps before divergence count),
    `passive` (B,) bool (never below −tolerance and not diverged), `share_passive`.
    """
    energy = jnp.asarray(energy)
    finite = jnp.isfinite(energy)
    min_energy = jnp.min(jnp.where(finite, energy, jnp.inf), axis=1)
    passive = min_energy >= -tolerance
    if status is not None:
        passive = passive & (jnp.asarray(status) < 0)
    return {"min_energy": min_energy, "passive": passive, "share_passive": jnp.mean(passive)}
