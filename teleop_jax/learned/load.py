"""A trained run's channel, whichever recipe trained it.

* ``causal`` runs (the default recipe, `learned/`): a `CausalChannel`, two sides fed by the delay
  lines, each knowing only its own port and what has arrived.
* ``paper`` runs (the paper's offline recipe, `ensemble/`): the stack maps a window of both ports'
  current samples to (N1, M2). As a channel it is a `WindowChannel` — **not network-causal**: it
  reads the remote port's current sample.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

from ..dtypes import wide_float
from ..errors import UserError
from ..sim import WindowChannel

NOT_CAUSAL = "not network-causal: reads the remote port's current sample"


def paper_window_channel(ensemble, scalers, t0_nominal: float, dt: float, t_offset: float | None = None) -> WindowChannel:
    """The paper-recipe stack (`verify.ensemble_jax.EnsembleJax`) as a channel, physical units in
    and out. At step k the window holds the last `window` rows of (M1, N2, T_f, T_b) at the ports,
    current step last. The learner's inputs are built as the dataset builds them
    (`data.generate.learning_arrays`): (M1, N2, T_d = T_f − T0), standardised with the run's
    scaler; the outputs are de-standardised. Rows before t = 0 are the loop at rest (M1 = N2 = 0,
    T_d the current one). Prophet's clock continues the learner's timeline: the window ending at
    step k is at ``t_offset + k·dt``, ``t_offset = t_end + dt`` by default."""
    w = ensemble.window
    in_mean = jnp.asarray(scalers.in_mean, jnp.float32)
    in_scale = jnp.asarray(scalers.in_scale, jnp.float32)
    out_mean = jnp.asarray(scalers.out_mean, jnp.float32)
    out_scale = jnp.asarray(scalers.out_scale, jnp.float32)
    t_offset = ensemble.t_end + dt if t_offset is None else float(t_offset)
    rows = jnp.arange(w, dtype=jnp.int32)

    def apply(params, history, k):
        dtype = history.dtype
        valid = (k - (w - 1) + rows) >= 0                          # (w,) rows at t >= 0
        t_f = history[:, 2]
        t_d = jnp.where(valid, t_f, t_f[-1]) - t0_nominal
        m1 = jnp.where(valid, history[:, 0], 0.0)
        n2 = jnp.where(valid, history[:, 1], 0.0)
        x = jnp.stack([m1, n2, t_d], axis=-1).astype(jnp.float32)
        z = (x - in_mean[None, :]) / in_scale[None, :]
        t = t_offset + k.astype(wide_float()) * dt
        y = ensemble(z, t) * out_scale + out_mean
        y = y.astype(dtype)
        return y[0], y[1], k + 1

    return WindowChannel(params=(), init_state=jnp.int32(0), apply=apply, window=w)


def recipe_of(run) -> str:
    from . import run as causal

    return causal.RECIPE if causal.is_causal(causal.read_manifest(run)) else "paper"


@functools.lru_cache(maxsize=4)
def channel_of_run(run: str, dt: float | None = None):
    """The channel a training run folder holds (cached: loading and rebuilding is slow)."""
    from ..ensemble import run as runlib
    from ..data.dataset import load_dataset
    from ..verify.ensemble_jax import EnsembleJax
    from . import run as causal

    if recipe_of(run) == causal.RECIPE:
        channel, manifest = causal.load(run)
        sample_time = float(manifest["dataset"]["sample_time"])
        if dt is not None and abs(sample_time - dt) > 1e-12:
            raise UserError(f"the learned channel of {run} was trained at a sample time of {sample_time} s; "
                            f"run it at dt = {sample_time}")
        return channel
    stack, info, _, _ = runlib.read_run(run)
    sample_time = float(info["dataset"]["sample_time"])
    if dt is not None and abs(sample_time - dt) > 1e-12:
        raise UserError(f"the learned channel of {run} was trained at a sample time of {sample_time} s; "
                        f"run it at dt = {sample_time}")
    try:
        nominal_delay = float(load_dataset(info["dataset"]["path"], verify=False, signals=()).config.delay)
    except UserError as err:
        raise UserError(f"the learned channel needs its training dataset for the nominal delay: {err}") from None
    return paper_window_channel(EnsembleJax(stack), runlib.Scalers(**info["scalers"]), nominal_delay, sample_time)
