"""A network-causal run's channel.

A causal run (`learned/`) is a `CausalChannel`: two sides fed by the delay lines, each knowing
only its own port and what has arrived. Any run's channel, of either recipe:
`teleop_jax.recipes.channel_of_run`.
"""

from __future__ import annotations

import functools

from ..errors import UserError
from . import run as causal

NOT_CAUSAL = "not network-causal: reads the remote port's current sample"


def check_sample_time(run, sample_time: float, dt: float | None) -> None:
    if dt is not None and abs(sample_time - dt) > 1e-12:
        raise UserError(f"the learned channel of {run} was trained at a sample time of {sample_time} s; "
                        f"run it at dt = {sample_time}")


@functools.lru_cache(maxsize=4)
def causal_channel(run: str, dt: float | None = None):
    """The `CausalChannel` of a network-causal run folder (cached: loading and rebuilding is slow)."""
    channel, manifest = causal.load(run)
    check_sample_time(run, float(manifest["dataset"]["sample_time"]), dt)
    return channel
