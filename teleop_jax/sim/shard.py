"""Spread a batch of rollouts over all local devices (CPU cores exposed as devices, or GPUs).

Each device runs `rollout` on its own slice of the batch (`jax.shard_map`): the trajectories are
independent, so no communication is needed. On a CPU, expose the cores as devices with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` set before JAX starts.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from .loop import check_drive, default_channel, rollout


@functools.lru_cache(maxsize=None)
def _sharded_program(config, devices: tuple):
    mesh = Mesh(np.array(devices), ("batch",))
    batch = PartitionSpec("batch")

    def local(params, drive, channel):
        local_config = dataclasses.replace(config, record=tuple(name for name in config.record if name != "t"))
        return rollout(params, drive, local_config, channel)

    records_spec = PartitionSpec(None, "batch") if config.time_major else batch
    program = jax.shard_map(local, mesh=mesh, in_specs=(PartitionSpec(), batch, PartitionSpec()),
                            out_specs=(records_spec, batch), check_vma=False)
    return jax.jit(program)


def simulate_sharded(params, drive, config, channel=None, devices=None):
    """Like `simulate`, with the batch split evenly over `devices` (default: all local devices).

    A batch that does not divide evenly is padded with copies of its last trajectory, which are
    dropped from the result.
    """
    check_drive(drive, config)
    channel = default_channel() if channel is None else channel
    devices = tuple(devices or jax.local_devices())
    batch = drive.force.shape[0]
    pad = (-batch) % len(devices)
    if pad:
        drive = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), drive)
    records, status = _sharded_program(config, devices)(params, drive, channel)
    if pad:
        records = {name: value[:, :batch] if config.time_major else value[:batch] for name, value in records.items()}
        status = status[:batch]
    if "t" in config.record:
        records["t"] = config.times()
    return records, status
