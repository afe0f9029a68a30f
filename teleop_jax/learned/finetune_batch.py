"""Fine-tuning's batches (`learned.finetune`): operator forces, the training disturbance's draws,
the plant per rollout (contact, the operator's impedance), the ideal response and the modified wave
channel's tracking under the same draws."""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..conditions import CONTACT_STIFFNESS, OPERATOR
from ..data.generate import disturbance, force_of_kind
from ..errors import UserError
from ..evaluate import LOSS_DRAWS, ideal_and_disturbed
from ..sim import DelayLineChannel, SimConfig, check_drive, modified_wave, simulate
from ..sim.packets import capped

SIGNALS = ("x_m", "x_s", "F_h", "F_e", "E")
TRAIN_SEED, EVAL_FORCE_SEED, EVAL_DRAW_SEED = 40_000, 60_000, 70_000


@struct.dataclass
class Batch:
    """Rollouts under the disturbance and their ideal response (no gradient flows into it)."""

    plant: Any            # sim.Params, env_stiffness (B,): free space or contact per rollout
    drive: Any            # sim.Drive under the disturbance
    ideal: dict           # x_m, x_s, F_h, F_e, E (B, N) of the ideal loop
    wave: dict | None = None   # the modified wave channel under the same disturbance, per rollout (B,):
                               # Σ(x_m − x_s)² as "position" and Σ(F_h − F_e)² as "force" (target "wave")


def sim_config(data_config, n_steps: int, dtype: str = "float32"):
    max_delay = data_config.delay + 6.5 * math.sqrt(data_config.jitter_variance) + 2 * data_config.dt
    # JAX's own transpose of the loop, not the line adjoint: at fine-tuning's few rollouts the lines
    # are small and the network's state is not, and one step of the paper-preset run took 0.51 s
    # against the line adjoint's 0.58 s (batch 8 × 3 s, the same gradient)
    return SimConfig(n_steps=n_steps, dt=data_config.dt, max_delay=max_delay, noise_mode=data_config.noise_mode,
                     record=SIGNALS, dtype=dtype, line_adjoint=False)


@functools.partial(jax.jit, static_argnames=("data_config", "n", "n_steps"))
def forces(data_config, key, n: int, n_steps: int):
    """(n, n_steps) operator forces of the dataset's kinds and amplitude (round robin), from `key`
    (compiled once per shape: a new batch every iteration costs no new trace)."""
    cfg = data_config.replace(duration=n_steps * data_config.dt)
    names = cfg.kind_names()
    kinds = jnp.asarray(np.arange(n) % len(names), jnp.int32)
    return jax.lax.map(lambda a: force_of_kind(cfg, names, *a), (jax.random.split(key, n), kinds))


def contact_mask(n: int, share: float) -> np.ndarray:
    """The last round(n · share) rollouts in contact."""
    return np.arange(n) >= n - int(round(n * share))


def operator_mask(n: int, share: float) -> np.ndarray:
    """The first round(n · share) rollouts with the operator impedance."""
    return np.arange(n) < int(round(n * share))


def draw_batch(data_config, plant, force, contact, key, config, drives=None, wave_reference=False,
               operator=None, network_key=None) -> Batch:
    """The batch of operator forces `force` (B, N) under the training disturbance drawn from `key`
    (`evaluate.build_drive`'s drives for the same key), or given as
    `drives` = (disturbed, ideal); the plant `plant` with K_e = 0.19 N/m where `contact` and
    verify's operator impedance where `operator` (B,) (default: nowhere); and the ideal records
    (constant T0, no noise, modified wave channel); with `wave_reference` also the modified wave
    channel's tracking under the disturbance (`Batch.wave`, one more rollout). With `network_key`,
    the disturbed drive is on `data_config`'s packet network (if it has one), its losses drawn from
    that key and its ages capped at the lines of `config` (`packets.capped`); the ideal records stay
    those of the interpolated nominal line, as in the datasets."""
    drive, ideal_drive = drives or training_drives(data_config, key, jnp.asarray(force, jnp.float32))
    if network_key is not None and data_config.network is not None:
        drive = data_config.network.apply(jax.random.fold_in(network_key, LOSS_DRAWS), drive, data_config.dt)
        drive = drive.replace(packets=capped(drive.packets, config.max_delay, data_config.dt))
    check_drive(drive, config)
    where = lambda mask, value, name: jnp.where(jnp.asarray(mask), jnp.asarray(value, config.dtype),
                                                jnp.asarray(getattr(plant, name), config.dtype))
    per_rollout = {"env_stiffness": where(contact, CONTACT_STIFFNESS, "env_stiffness")}
    if operator is not None:
        per_rollout.update({name: where(operator, value, name) for name, value in OPERATOR.items()})
    plant = plant.replace(**per_rollout)
    wave = DelayLineChannel(modified_wave)
    records, status = simulate(plant, ideal_drive, config, wave)
    if (np.asarray(status) >= 0).any():
        raise UserError("the ideal loop (modified wave channel, constant delay, no noise) diverged on a fine-tuning "
                        "batch; the plant is unstable in contact with these gains")
    batch = Batch(plant, drive, {k: records[k] for k in SIGNALS})
    if not wave_reference:
        return batch
    disturbed, _ = simulate(plant, drive, config, wave)
    ok = jnp.isfinite(disturbed["E"])
    return batch.replace(wave={"position": _gap(disturbed, "x_m", "x_s", ok),
                               "force": _gap(disturbed, "F_h", "F_e", ok)})


@functools.partial(jax.jit, static_argnames=("data_config",))
def training_drives(data_config, key, force):
    """(disturbed, ideal) drives of `force` from `key`: `evaluate.ideal_and_disturbed` of the
    dataset's disturbance (`data.generate.disturbance`)."""
    ideal, disturbed = ideal_and_disturbed(force, *disturbance(data_config), key=key)
    return disturbed, ideal


def training_batch(data_config, plant, cfg, iteration: int, config) -> Batch:
    """Batch `iteration`: new forces and new disturbance draws every iteration."""
    key = jax.random.fold_in(jax.random.PRNGKey(int(data_config.seed) + TRAIN_SEED + int(cfg.seed)), iteration)
    k_force, k_draw = jax.random.split(key)
    force = forces(data_config, k_force, cfg.batch, config.n_steps)
    return draw_batch(data_config, plant, force, contact_mask(cfg.batch, cfg.contact_share), k_draw, config,
                      wave_reference=cfg.wave_reference, operator=operator_mask(cfg.batch, cfg.operator_share),
                      network_key=key)


def heldout_batch(data_config, plant, cfg, config) -> Batch:
    """The fixed selection set (its own seeds, independent of `cfg.seed`)."""
    s0 = int(data_config.seed)
    force = forces(data_config, jax.random.PRNGKey(s0 + EVAL_FORCE_SEED), cfg.eval_rollouts, config.n_steps)
    return draw_batch(data_config, plant, force, contact_mask(cfg.eval_rollouts, cfg.contact_share),
                      jax.random.PRNGKey(s0 + EVAL_DRAW_SEED), config, wave_reference=cfg.wave_reference,
                      operator=operator_mask(cfg.eval_rollouts, cfg.operator_share),
                      network_key=jax.random.PRNGKey(s0 + EVAL_DRAW_SEED))


def _gap(records, a, b, ok):
    """Each rollout's Σ(a − b)² over its healthy steps `ok` (B,): the loop's own tracking error."""
    return jnp.sum(jnp.where(ok, records[a] - records[b], 0.0) ** 2, axis=-1)
