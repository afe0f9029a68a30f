"""Closed-loop fine-tuning of the network-causal learned channel through the differentiable simulator.

The offline recipe fits each side on open-loop data: the port signals the *dataset's* channel
produced. In the loop the learned channel changes those signals (distribution shift). Fine-tuning
starts from the offline fit and learns from the channel's own loop: gradients of a closed-loop
loss with respect to `channel.params`, by `jax.value_and_grad` through `sim.rollout` (the
channel is affine and causal, so the loop's implicit step is solved exactly and differentiably).

**The loss** of a batch of B rollouts of `horizon` seconds, each under a fresh draw of the
training disturbance (the dataset's nominal delay, held Gaussian jitter, band-limited in-loop
noise, its sample times), is measured against the **ideal response**: the same operator force
and plant under the constant nominal delay T0, without noise, with the modified wave channel
(the dataset's ideal scenario; simulated once per batch, no gradient):

    loss = w_x · rel(x_m, x_s)  +  w_F · rel(F_h, F_e)  +  w_E · mean(max(−E, 0)) / mean|E*|,
    rel(a, …) = the mean over those signals of Σ(a − a*)² / Σ a*²

(a signal whose ideal is identically zero over the batch is left out of the mean), summed over
every healthy step of every rollout (a diverged rollout's frozen tail is left out: its records
are NaN). The first two terms are relative tracking errors against the ideal; the third is the
passivity penalty, the time-mean of the negative part of the channel energy
E(t) = ∫(M1·N1 − M2·N2)dt, relative to the ideal's energy scale. A share `contact_share` of every
batch is in contact (K_e = 0.19 N/m, the contact that `verify` runs, stable with the paper's
gains), so the force term is not identically zero. What it can measure is limited by the plant:
without operator impedance F_h = F* whatever the channel (its error is 0), and F_e = K_e·x_s, so
the force term is half the slave's relative position error over the contact rollouts. A share
`operator_share` of every batch (the first rollouts; they may overlap the contact ones) has the
operator impedance of `verify`'s *operator impedance* condition (B_h = 2 N·s/m, K_h = 10 N/m), so
F_h = F* − B_h·v_m − K_h·x_m depends on the channel and the force term has a gradient in free space.

**Or the loop's own tracking** (`target="transparency"`, `finetune --target transparency`): the
position term is Σ(x_m − x_s)² / Σ x_m*² and the force term Σ(F_h − F_e)² / Σ F_h*², what `verify`
reports, rather than each signal's distance from the ideal response; each rollout's ratio, averaged
over the rollouts, so that the contact rollouts, whose errors are ten times the free ones', do not
drown them. The ideal response itself does not track perfectly (in contact it is 97 % of the wave
channel's error, `docs/verify.md`), so the two targets disagree: the default asks the channel to
reproduce the undisturbed loop, this one to beat it. In free space F_h − F_e = F* whatever the
channel, so there the force term is a constant with no gradient. With `target="wave"` each
rollout's tracking is taken relative to the modified wave channel's on the same rollout and
disturbance (`Batch.wave`, one more forward rollout per batch): the squared ratio in which issue
11 states its targets, on one scale for free space and contact.

**What moves.** The float leaves named in `FinetuneConfig.learn` (default: the linear member
`lin_w`, `lin_b`, the local gain `local_w`, the blend weights, every network parameter under
`nets`, and each side's `residual_gain`, the scalar on its whole residual, 1 as fitted); the
standardisation constants (`mean`, `scale`, `out_mean`, `out_scale`, `local_mean`,
`local_scale`) stay fixed, as do the trees, Prophet and the combination kind (static). The linear
member and the local gain do move by default: in the loop they set much of the channel's dynamics
(the local gain is a direct feedthrough of the own port sample, so it moves the implicit step's
pole); `learn` without them keeps them as fitted (`--freeze-linear`). The residual gain has its own
learning rate (`gain_learning_rate`): the networks' rate moves it by about 1e-2 in 30 Adam steps,
and a scan by hand on the fine-tuned Table 4 run found the loop tracking best with about half of
its residual (`docs/channels.md`). At gain 0 the side is the exact wave law, so the loop can drop what it does
not want of the learned part. With an ``xgboost`` combination the columns enter trees (piecewise
constant: zero gradient), so only the local gain and the residual gain move on that side;
`trainable_summary` says what does.

**Behind the observer.** With `observer_pass_time` the loop runs the channel behind the
held-noise observer (`sim.observer`, that pass time, on the dataset's noise clock; `deployed`):
the deployment of `verify --observer`, where the channel sees each port's clean estimate rather
than the noisy port it was fitted on. The gradient flows through the observer to the same leaves;
the observer's own settings stay fixed.

**Optimiser**: optax Adam after clipping the global gradient norm, on the learnable leaves only
(`optax.multi_transform`, the rest set to zero updates); the residual gains have an Adam of their
own at `gain_learning_rate`, unclipped (two scalars). A step whose loss or gradient is not
finite is skipped (``step_taken`` false in the history).

**Selection.** Before the first step and after every step the channel is scored on a fixed
held-out set (`eval_rollouts` × `eval_horizon`, forces and draws from their own seeds, the same
shares in contact and with operator impedance as in training), with the same loss; the iterate
kept is the best on that set, first by share of diverged rollouts, then by loss. If no step
improves on the offline fit, the offline fit is what comes out.

**Seeds** (`data_config.seed` s0 is the dataset's, which drew its forces from PRNGKey(s0)):
training batch i draws forces and disturbances from ``fold_in(PRNGKey(s0 + 40 000 + seed), i)``;
the held-out selection set from PRNGKey(s0 + 60 000) (forces) and PRNGKey(s0 + 70 000) (draws),
fixed whatever `seed`; the final comparison uses `verify`'s held-out forces and draws (s0 + 10 000,
s0 + 20 000).

**Checkpoints.** `run` writes the optimiser state, the current and best parameters, the iteration
and the history after every iteration to one `.npz` (atomic: `io.atomic`), with a fingerprint of
the source run and the configuration (everything but `iterations`); a rerun resumes from it, and a
checkpoint with another fingerprint is refused. `iterations` is the total wanted, so a rerun with
a larger number continues.

Pure numerics (`loss_terms`, `train_step`, `draw_batch`) take and return PyTrees; `run` is the
thin driver (progress through a callback, files only through the checkpoint path given).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..errors import UserError
from ..conditions import (CONTACT_STIFFNESS,    # 0.19 N/m: the contact verify runs
                          FORCE_SEED, OPERATOR,  # verify's operator impedance
                          default_conditions, held_out_rollouts)

LEARNABLE = ("lin_w", "lin_b", "local_w", "blend", "nets", "residual_gain")
GAIN = "residual_gain"                # its own learning rate (`FinetuneConfig.gain_learning_rate`)
FIXED = ("mean", "scale", "out_mean", "out_scale", "local_mean", "local_scale")
SIGNALS = ("x_m", "x_s", "F_h", "F_e", "E")
CHECKPOINT_FORMAT = "teleop-jax.finetune-checkpoint"
TRAIN_SEED, EVAL_FORCE_SEED, EVAL_DRAW_SEED = 40_000, 60_000, 70_000


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """Settings of a fine-tuning run (see the module doc); all but `iterations` key its checkpoint."""

    iterations: int = 40
    batch: int = 8                    # rollouts per step
    horizon: float = 3.0              # s per rollout
    learning_rate: float = 3e-4
    gain_learning_rate: float = 5e-2  # of `residual_gain`
    clip_norm: float = 1.0            # on the global gradient norm of the learnable leaves
    seed: int = 0
    contact_share: float = 0.5        # of every batch (and of the held-out set), in contact
    operator_share: float = 0.0       # of every batch (and of the held-out set), with operator impedance
    position_weight: float = 1.0
    force_weight: float = 1.0
    passivity_weight: float = 10.0
    target: str = "ideal"             # what the tracking terms measure (`TARGETS`)
    learn: tuple = LEARNABLE
    eval_rollouts: int = 16
    eval_horizon: float = 0.0         # s; 0: the training horizon
    observer_pass_time: float | None = None   # s: in the loop behind the held-noise observer; None: bare
    inside_controller: bool = False   # the loop runs the channel inside the two-port passivity controller

    def __post_init__(self):
        for name in ("iterations", "batch", "eval_rollouts"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= (0 if name == "iterations" else 1)):
                raise UserError(f"{name} must be an integer >= {0 if name == 'iterations' else 1}, got {value!r}")
        if not self.horizon > 0 or self.eval_horizon < 0:
            raise UserError(f"the horizon must be > 0 s, got {self.horizon}")
        if not (self.learning_rate > 0 and self.gain_learning_rate > 0 and self.clip_norm > 0):
            raise UserError("learning_rate, gain_learning_rate and clip_norm must be > 0")
        for name in ("contact_share", "operator_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise UserError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if min(self.position_weight, self.force_weight, self.passivity_weight) < 0:
            raise UserError("the loss weights must be >= 0")
        if self.target not in TARGETS:
            raise UserError(f"unknown loss target {self.target!r}; choose from {', '.join(TARGETS)}")
        if self.observer_pass_time is not None and not self.observer_pass_time >= 0:
            raise UserError(f"the observer's pass time must be >= 0 s, got {self.observer_pass_time}")
        unknown = [k for k in self.learn if k not in LEARNABLE]
        if unknown:
            raise UserError(f"cannot learn {unknown}: learnable leaves are {', '.join(LEARNABLE)} (the "
                            f"standardisation {', '.join(FIXED)} stays fixed)")

    @property
    def optimiser(self) -> tuple:
        return (float(self.learning_rate), float(self.clip_norm), tuple(self.learn), float(self.gain_learning_rate))

    @property
    def weights(self) -> "LossWeights":
        return LossWeights(float(self.position_weight), float(self.force_weight), float(self.passivity_weight),
                           self.target)

    @property
    def wave_reference(self) -> bool:
        """Whether the loss needs the wave channel's tracking on each batch (`Batch.wave`)."""
        return self.target == "wave"

    @property
    def eval_seconds(self) -> float:
        return self.eval_horizon or self.horizon

    def as_dict(self) -> dict:
        return dict(dataclasses.asdict(self), learn=list(self.learn))


# --------------------------------------------------------------------------- parameters

def labels(params, learn=LEARNABLE):
    """The pytree of `params` with "train" on the learnable float leaves ("gain" on the residual
    gains), "fixed" elsewhere."""
    def side(p):
        out = {}
        for key, value in p.items():
            label = "fixed" if key not in learn else "gain" if key == GAIN else "train"
            out[key] = jax.tree.map(lambda a: label if jnp.issubdtype(jnp.result_type(a), jnp.floating)
                                    else "fixed", value)
        return out
    return {name: side(p) for name, p in params.items()}


def optimiser(settings: tuple, params):
    """Adam after global-norm clipping on the learnable leaves, Adam at its own rate on the
    residual gains, zero updates elsewhere; `settings` = (learning_rate, clip_norm, learn,
    gain_learning_rate) (`FinetuneConfig.optimiser`)."""
    import optax

    learning_rate, clip_norm, learn, gain_rate = settings
    inner = optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(learning_rate))
    return optax.multi_transform({"train": inner, "gain": optax.adam(gain_rate), "fixed": optax.set_to_zero()},
                                 labels(params, learn))


def trainable_summary(channel, learn=LEARNABLE) -> dict:
    """Per side: learnable parameter count, and the leaves that can get a gradient at all
    (an ``xgboost`` combination leaves only the local gain and the residual gain in reach)."""
    out = {}
    for name, p in channel.params.items():
        side = getattr(channel, name)
        lab = labels({name: p}, learn)[name]
        count = sum(int(np.size(a)) for a, l in zip(jax.tree.leaves(p), jax.tree.leaves(lab)) if l != "fixed")
        reach = [k for k in ("local_w", GAIN) if k in learn]
        if side.combination != "xgboost":
            used = {"local", "linear"} | {m.name for m in side.members}
            if side.combination == "select":
                column = (["local", "linear"] + [m.name for m in side.members])[side.choice]
                used = {column} | ({"linear"} if column != "local" else set())
            reach += [k for k in ("lin_w", "lin_b") if k in learn and "linear" in used]
            reach += [f"nets/{m}" for m in p.get("nets", {}) if "nets" in learn and m in used]
            if side.combination == "blend" and "blend" in learn:
                reach.append("blend")
        out[name] = {"combination": side.combination, "learnable": count, "in_reach_of_gradients": reach}
    return out


def deployed(channel, data_config, cfg: FinetuneConfig):
    """What the loop runs: `channel`; with `cfg.observer_pass_time` it behind the held-noise
    observer on the dataset's noise clock (`sim.observer.behind_observer`); with
    `cfg.inside_controller` that inside the two-port passivity controller
    (`PassivityControlled.around`, the `+pc` channel verify reports), so that what is tuned is
    what is deployed rather than what the controller then corrects."""
    from ..sim import PassivityControlled
    from ..sim.observer import behind_observer

    if cfg.observer_pass_time is not None:
        channel = behind_observer(channel, pass_time=float(cfg.observer_pass_time),
                                  sample_time=data_config.noise_sample_time)
    return PassivityControlled.around(channel) if cfg.inside_controller else channel


def with_params(channel, params):
    """`channel` with the learned channel's parameters `params`, also through wrappers (the observer)."""
    from ..sim.channels import Wrapper

    if isinstance(channel, Wrapper):
        return channel.replace(inner=with_params(channel.inner, params))
    return channel.replace(params=params)


def cast(params, dtype):
    """Float leaves of `params` in `dtype` (float64 for gradient checks)."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.result_type(a), jnp.floating)
                        else a, params)


# --------------------------------------------------------------------------- batches

@struct.dataclass
class Batch:
    """Rollouts under the disturbance and their ideal response (no gradient flows into it)."""

    plant: Any            # sim.Params, env_stiffness (B,): free space or contact per rollout
    drive: Any            # sim.Drive under the disturbance
    ideal: dict           # x_m, x_s, F_h, F_e, E (B, N) of the ideal loop
    wave: dict | None = None   # the modified wave channel under the same disturbance, per rollout (B,):
                               # Σ(x_m − x_s)² as "position" and Σ(F_h − F_e)² as "force" (target "wave")


def sim_config(data_config, n_steps: int, dtype: str = "float32"):
    from ..sim import SimConfig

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
    from ..data.generate import force_of_kind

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
               operator=None) -> Batch:
    """The batch of operator forces `force` (B, N) under the training disturbance drawn from `key`
    (the draws of `evaluate.build_drive` for the same key, to float rounding), or given as
    `drives` = (disturbed, ideal); the plant `plant` with K_e = 0.19 N/m where `contact` and
    verify's operator impedance where `operator` (B,) (default: nowhere); and the ideal records
    (constant T0, no noise, modified wave channel); with `wave_reference` also the modified wave
    channel's tracking under the disturbance (`Batch.wave`, one more rollout)."""
    from ..sim import DelayLineChannel, modified_wave
    from ..sim import check_drive, simulate

    drive, ideal_drive = drives or _drives(data_config, key, jnp.asarray(force, jnp.float32))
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
def _drives(data_config, key, force):
    """(disturbed, ideal) drives of `force` from `key`: `evaluate.build_drive`'s draws, float32."""
    from ..signals import make_drive

    c = data_config
    f32 = lambda tree: jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), tree)
    drive = make_drive(key, force, c.dt, delay=c.delay, jitter_variance=c.jitter_variance,
                       jitter_sample_time=c.jitter_sample_time, noise_power=c.noise_power,
                       noise_sample_time=c.noise_sample_time, independent_directions=c.independent_directions,
                       full_tables=True)
    ideal = make_drive(key, force, c.dt, delay=c.delay, jitter_sample_time=c.jitter_sample_time,
                       noise_sample_time=c.noise_sample_time, full_tables=True)
    return f32(drive), f32(ideal)


def training_batch(data_config, plant, cfg: FinetuneConfig, iteration: int, config) -> Batch:
    """Batch `iteration`: new forces and new disturbance draws every iteration."""
    key = jax.random.fold_in(jax.random.PRNGKey(int(data_config.seed) + TRAIN_SEED + int(cfg.seed)), iteration)
    k_force, k_draw = jax.random.split(key)
    force = forces(data_config, k_force, cfg.batch, config.n_steps)
    return draw_batch(data_config, plant, force, contact_mask(cfg.batch, cfg.contact_share), k_draw, config,
                      wave_reference=cfg.wave_reference, operator=operator_mask(cfg.batch, cfg.operator_share))


def heldout_batch(data_config, plant, cfg: FinetuneConfig, config) -> Batch:
    """The fixed selection set (its own seeds, independent of `cfg.seed`)."""
    s0 = int(data_config.seed)
    force = forces(data_config, jax.random.PRNGKey(s0 + EVAL_FORCE_SEED), cfg.eval_rollouts, config.n_steps)
    return draw_batch(data_config, plant, force, contact_mask(cfg.eval_rollouts, cfg.contact_share),
                      jax.random.PRNGKey(s0 + EVAL_DRAW_SEED), config, wave_reference=cfg.wave_reference,
                      operator=operator_mask(cfg.eval_rollouts, cfg.operator_share))


# --------------------------------------------------------------------------- the loss

class LossWeights(NamedTuple):
    """The loss's weights and what its tracking terms measure (a static argument of the compiled step)."""

    position: float = 1.0
    force: float = 1.0
    passivity: float = 1.0
    target: str = "ideal"


def _gap(records, a, b, ok):
    """Each rollout's Σ(a − b)² over its healthy steps `ok` (B,): the loop's own tracking error."""
    return jnp.sum(jnp.where(ok, records[a] - records[b], 0.0) ** 2, axis=-1)


def _against_ideal(records, ideal, wave, ok):
    """(position, force): each signal's error against the ideal response, Σ(x − x*)² / Σ x*² pooled
    over the batch and averaged over the signals whose ideal is not identically zero (the module doc)."""
    tiny = jnp.finfo(records["E"].dtype).tiny

    def relative(names):
        power = [jnp.sum(ideal[n] ** 2) for n in names]
        errors = [jnp.sum(jnp.where(ok, records[n] - ideal[n], 0.0) ** 2) / jnp.maximum(p, tiny)
                  for n, p in zip(names, power)]
        count = sum((p > tiny).astype(errors[0].dtype) for p in power)
        return sum(errors) / jnp.maximum(count, 1.0)

    return relative(("x_m", "x_s")), relative(("F_h", "F_e"))


def _transparency(records, ideal, wave, ok):
    """(position, force): the loop's own tracking, x_m − x_s and F_h − F_e (what `verify` reports),
    each rollout's relative to its ideal master's signal (x_m*, F_h*) and then averaged over the
    rollouts, so that contact rollouts, whose errors are ten times the free ones', do not drown those."""
    tiny = jnp.finfo(records["E"].dtype).tiny

    def per_rollout(a, b, reference):
        power = jnp.sum(ideal[reference] ** 2, axis=-1)
        error = _gap(records, a, b, ok) / jnp.maximum(power, tiny)
        live = power > tiny
        return jnp.sum(jnp.where(live, error, 0.0)) / jnp.maximum(jnp.sum(live), 1)

    return per_rollout("x_m", "x_s", "x_m"), per_rollout("F_h", "F_e", "F_h")


def _versus_wave(records, ideal, wave, ok):
    """(position, force): each rollout's Σ(x_m − x_s)² (Σ(F_h − F_e)²) relative to the modified wave
    channel's on the same rollout under the same disturbance, averaged over the rollouts: the squared
    ratio that issue 11's targets are stated in, the same scale for free space and contact."""
    tiny = jnp.finfo(records["E"].dtype).tiny

    def per_rollout(a, b, name):
        return jnp.mean(_gap(records, a, b, ok) / jnp.maximum(wave[name], tiny))

    return per_rollout("x_m", "x_s", "position"), per_rollout("F_h", "F_e", "force")


# What the tracking terms of the loss measure (`FinetuneConfig.target`, `finetune --target`), how
# finetune.md says it, and what finetune.png's loss axis is relative to.
TARGETS = {"ideal": _against_ideal, "transparency": _transparency, "wave": _versus_wave}
TARGET_SCALE = {"ideal": "vs the ideal response", "transparency": "own tracking vs the ideal master's",
                "wave": "own tracking vs the wave channel's"}
TARGET_TEXT = {
    "ideal": "The loss is measured against the ideal response (the same force and plant at the constant nominal "
             "delay, no noise, modified wave channel): *position* and *force* are relative squared tracking errors "
             "(x_m, x_s; F_h, F_e).",
    "transparency": "The loss measures the loop's own tracking (`--target transparency`): *position* is each "
                    "rollout's Σ(x_m − x_s)² relative to its ideal Σx_m*², *force* the same for F_h − F_e against "
                    "F_h*, each averaged over the rollouts (the ideal response: the same force and plant at the "
                    "constant nominal delay, no noise, modified wave channel).",
    "wave": "The loss measures the loop's own tracking against the modified wave channel's (`--target wave`): "
            "*position* is each rollout's Σ(x_m − x_s)² relative to the wave channel's on the same rollout and "
            "disturbance, *force* the same for F_h − F_e, each averaged over the rollouts.",
}


def terms_of(records, status, ideal, weights: LossWeights, wave=None) -> dict:
    """The loss and its terms from a rollout's records against the ideal ones, or the wave channel's
    tracking per rollout (`Batch.wave`, for the target "wave"; see the module doc)."""
    ok = jnp.isfinite(records["E"])
    tiny = jnp.finfo(records["E"].dtype).tiny
    position, force = TARGETS[weights.target](records, ideal, wave, ok)
    negative = jnp.where(ok, jnp.maximum(-records["E"], 0.0), 0.0)
    passivity = jnp.mean(negative) / jnp.maximum(jnp.mean(jnp.abs(ideal["E"])), tiny)
    loss = weights.position * position + weights.force * force + weights.passivity * passivity
    return {"loss": loss, "position": position, "force": force, "passivity": passivity,
            "diverged": jnp.mean((status >= 0).astype(records["E"].dtype))}


def loss_terms(params, channel, batch: Batch, config, weights) -> dict:
    """The closed-loop loss of `channel` with parameters `params` on `batch` (differentiable in `params`)."""
    from ..sim import rollout

    records, status = rollout(batch.plant, batch.drive, config, with_params(channel, params))
    return terms_of(records, status, batch.ideal, weights, batch.wave)


def _loss(params, channel, batch, config, weights):
    terms = loss_terms(params, channel, batch, config, weights)
    return terms["loss"], terms


class Step(NamedTuple):
    params: Any           # after the step
    opt_state: Any
    terms: dict           # the loss and its terms before the step, the gradient norm
    finite: Any           # bool: the loss and the gradient were finite (else nothing moved)
    grads: Any            # of the loss before the step, with respect to every leaf of `params`


def train_step(params, opt_state, channel, batch: Batch, config, weights, tx) -> Step:
    """One optimiser step; a non-finite loss or gradient leaves the parameters and the optimiser
    state as they were."""
    import optax

    (_, terms), grads = jax.value_and_grad(_loss, has_aux=True)(params, channel, batch, config, weights)
    finite = jnp.isfinite(terms["loss"]) & jnp.all(jnp.asarray([jnp.all(jnp.isfinite(g))
                                                                for g in jax.tree.leaves(grads)]))
    grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grads)
    updates, new_state = tx.update(grads, opt_state, params)
    new_params = optax.apply_updates(params, updates)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
    terms = dict(terms, grad_norm=optax.tree.norm(grads))
    return Step(keep(new_params, params), keep(new_state, opt_state), terms, finite, grads)


@functools.partial(jax.jit, static_argnames=("config", "weights", "settings"))
def jit_step(params, opt_state, channel, batch: Batch, config, weights, settings):
    """`train_step` compiled (module level: runs with the same static settings share the program)."""
    return train_step(params, opt_state, channel, batch, config, weights, optimiser(settings, params))


@functools.partial(jax.jit, static_argnames=("config", "weights"))
def jit_score(params, channel, batch: Batch, config, weights):
    return loss_terms(params, channel, batch, config, weights)


# --------------------------------------------------------------------------- the driver

def fingerprint(source_manifest: bytes, cfg: FinetuneConfig) -> str:
    """What a checkpoint must match: the source run (its manifest, hence every file's SHA-256) and
    the configuration without `iterations`."""
    settings = {k: v for k, v in cfg.as_dict().items() if k != "iterations"}
    return hashlib.sha256(source_manifest + json.dumps(settings, sort_keys=True).encode()).hexdigest()


def _save_checkpoint(path, state: dict, meta: dict) -> None:
    from ..io.atomic import save_npz

    arrays = {}
    for group in ("params", "opt_state", "best_params"):
        for i, leaf in enumerate(jax.tree.leaves(state[group])):
            arrays[f"{group}/{i}"] = np.asarray(leaf)
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    save_npz(path, arrays)


def read_checkpoint(path) -> tuple[dict, Any]:
    """(meta, a function of the templates {group: pytree} → the stored pytrees)."""
    try:
        z = np.load(path, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
    except (OSError, ValueError, KeyError) as err:
        raise UserError(f"checkpoint {path} cannot be read ({err}); pass --fresh to start over") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path} is not a fine-tuning checkpoint; pass --fresh to start over")

    def restore(templates: dict) -> dict:
        out = {}
        for group, template in templates.items():
            leaves, tree = jax.tree.flatten(template)
            stored = [z[f"{group}/{i}"] for i in range(len(leaves))]
            if len(stored) != len(leaves) or any(np.shape(a) != np.shape(b) for a, b in zip(stored, leaves)):
                raise UserError(f"checkpoint {path} does not fit this run's parameters; pass --fresh")
            out[group] = jax.tree.unflatten(tree, [jnp.asarray(a, jnp.result_type(b)) for a, b in zip(stored, leaves)])
        return out
    return meta, restore


def check_checkpoint(path, fingerprint_: str, cfg: FinetuneConfig):
    """`read_checkpoint` of a checkpoint that must have been written for `fingerprint_`; one that
    was not is a `UserError` naming the settings that differ."""
    meta, restore = read_checkpoint(path)
    if meta.get("fingerprint") != fingerprint_:
        raise UserError(f"checkpoint {path} was written for another source run or configuration "
                        f"({_describe(meta.get('config', {}), cfg)}); pass --fresh to start over")
    return meta, restore


def _better(a: dict, b: dict | None) -> bool:
    return b is None or (a["diverged"], a["loss"]) < (b["diverged"], b["loss"])


def _floats(terms) -> dict:
    return {k: float(v) for k, v in terms.items()}


def run(channel, data_config, plant, cfg: FinetuneConfig, *, checkpoint=None, fingerprint_: str = "",
        fresh: bool = False, progress: Callable[[str], None] | None = None) -> dict:
    """Fine-tune `channel` (a `CausalChannel`) under the disturbance of `data_config` (the
    training dataset's config) on the plant `plant` (`sim.Params`), in the loop bare, behind the
    observer, inside the controller, or both (`deployed`). Returns ``{"params": best, "history":
    [...], "before": held-out terms of the offline fit, "after": of the best iterate,
    "best_iteration", "resumed_from", "seconds", "modified_wave": its held-out terms}``; with
    `checkpoint` (a path) it resumes from and writes a checkpoint (see the module doc)."""
    say = progress or (lambda message: None)
    start = time.perf_counter()
    steps = int(round(cfg.horizon / data_config.dt))
    config = sim_config(data_config, steps)
    eval_config = sim_config(data_config, int(round(cfg.eval_seconds / data_config.dt)))
    weights = cfg.weights
    tx = optimiser(cfg.optimiser, channel.params)
    in_loop = deployed(channel, data_config, cfg)
    step = lambda p, s, b: jit_step(p, s, in_loop, b, config, weights, cfg.optimiser)
    score = lambda p, b: jit_score(p, in_loop, b, eval_config, weights)

    params = channel.params
    opt_state = tx.init(params)
    history, best_params, best, best_iteration, done, resumed = [], params, None, 0, 0, None
    path = Path(checkpoint) if checkpoint else None
    if path is not None and path.exists() and not fresh:
        meta, restore = check_checkpoint(path, fingerprint_, cfg)
        stored = restore({"params": params, "opt_state": opt_state, "best_params": params})
        params, opt_state, best_params = stored["params"], stored["opt_state"], stored["best_params"]
        history, best, best_iteration, done = meta["history"], meta["best"], meta["best_iteration"], meta["iteration"]
        resumed = done
        say(f"resumed from {path} after iteration {done} (best held-out {best['loss']:.4g} at iteration "
            f"{best_iteration})")

    held_out = heldout_batch(data_config, plant, cfg, eval_config)
    from ..sim import DelayLineChannel, modified_wave

    reference = _floats(terms_of(*simulate_records(DelayLineChannel(modified_wave), held_out, eval_config),
                                 held_out.ideal, weights, held_out.wave))
    say(f"held-out set: {cfg.eval_rollouts} rollouts × {cfg.eval_seconds:g} s; the modified wave channel scores "
        f"{_line(reference)}")
    if resumed is None:
        t0 = time.perf_counter()
        before = _floats(score(params, held_out))
        best = before
        history.append({"iteration": 0, "held_out": before, "residual_gain": gains_of(params),
                        "seconds": time.perf_counter() - t0})
        say(f"iteration 0 (offline fit): held-out {_line(before)} ({time.perf_counter() - t0:.1f} s, with compile)")
        _checkpoint(path, params, opt_state, best_params, 0, history, best, 0, fingerprint_, cfg)
    for i in range(done, cfg.iterations):
        t0 = time.perf_counter()
        batch = training_batch(data_config, plant, cfg, i, config)
        params, opt_state, terms, finite, _ = step(params, opt_state, batch)
        evaluated = _floats(score(params, held_out))
        terms = _floats(terms)
        seconds = time.perf_counter() - t0
        if _better(evaluated, best):
            best, best_params, best_iteration = evaluated, params, i + 1
        gains = gains_of(params)
        history.append({"iteration": i + 1, "train": terms, "step_taken": bool(finite), "held_out": evaluated,
                        "residual_gain": gains, "seconds": seconds})
        say(f"iteration {i + 1}/{cfg.iterations}: loss {_line(terms)}{'' if finite else ' (not finite: skipped)'}; "
            f"held-out {evaluated['loss']:.4g} (best {best['loss']:.4g} at {best_iteration}); residual gain "
            + ", ".join(f"{side} {g:.3f}" for side, g in gains.items()) + f"; {seconds:.1f} s")
        _checkpoint(path, params, opt_state, best_params, i + 1, history, best, best_iteration, fingerprint_, cfg)
    return {"params": best_params, "history": history, "before": history[0]["held_out"], "after": best,
            "best_iteration": best_iteration, "resumed_from": resumed, "seconds": time.perf_counter() - start,
            "iterations": cfg.iterations, "modified_wave": reference}


def gains_of(params) -> dict:
    """Each side's residual gain (1 as fitted)."""
    return {side: float(p[GAIN]) for side, p in params.items()}


def _line(t: dict) -> str:
    return (f"{t['loss']:.4g} (position {t['position']:.3g}, force {t['force']:.3g}, passivity "
            f"{t['passivity']:.3g}, diverged {100 * t['diverged']:.0f} %)")


def _describe(stored: dict, cfg: FinetuneConfig) -> str:
    mine = {k: v for k, v in cfg.as_dict().items() if k != "iterations"}
    diff = [f"{k} {stored.get(k)!r} there, {v!r} here" for k, v in mine.items() if stored.get(k) != v]
    return "; ".join(diff) if diff else "the source run differs"


def _checkpoint(path, params, opt_state, best_params, iteration, history, best, best_iteration, fp, cfg) -> None:
    if path is None:
        return
    meta = {"format": CHECKPOINT_FORMAT, "fingerprint": fp, "config": cfg.as_dict(), "iteration": iteration,
            "history": history, "best": best, "best_iteration": best_iteration}
    _save_checkpoint(path, {"params": params, "opt_state": opt_state, "best_params": best_params}, meta)


# --------------------------------------------------------------------------- the comparison

def compare(channels: dict, data_config, plant, rollouts: int, duration: float, *, progress=None) -> dict:
    """Every channel (label → channel) on the same held-out rollouts: those of
    ``verify --rollouts ROLLOUTS --duration DURATION`` (its held-out forces, and its draws through
    `evaluate.build_drive`: the same in every condition), under the training disturbance in free
    space, in contact and with verify's operator impedance (where force tracking depends on the
    channel), summarised by `evaluate.summarise` (tracking RMS, share passive, ...), with each
    channel's loss terms against the ideal response on those very rollouts, and the ideal response
    itself (the modified wave channel on the ideal network) for reference. One simulation per
    channel (the three conditions in one batch, recorded)."""
    from ..evaluate import Condition, build_drive, public, summarise, tally_of

    say = progress or (lambda message: None)
    c = data_config
    setup, force = held_out_rollouts(c, rollouts, duration)
    config = sim_config(c, setup.n_steps)
    free, contact = default_conditions(c, quick=True)[0]              # the training disturbance
    conditions = [free, contact, dataclasses.replace(free, **OPERATOR, name="training disturbance, operator impedance")]
    names = tuple(x.name for x in conditions)
    ideal = [Condition(delay=c.delay)] * len(conditions)
    drives = (build_drive(force, conditions, setup), build_drive(force, ideal, setup))
    part_of = np.repeat(np.arange(len(conditions)), rollouts)          # condition-major, as build_drive
    batch = draw_batch(c, plant.replace(**free.plant()), jnp.tile(force, (len(conditions), 1)), part_of == 1, None,
                       config, drives, operator=part_of == 2)         # verify's plants, per condition
    rows = []

    def add(label, records, status, versus, names=names):
        for k, name in enumerate(names):
            pick = lambda a: np.asarray(a)[part_of == k]
            r = {key: pick(v) for key, v in records.items()}
            row = dict(name=name, channel=label, **public(summarise(tally_of(r), pick(status))))
            if versus:
                terms = terms_of(r, jnp.asarray(pick(status)), {key: pick(v) for key, v in batch.ideal.items()},
                                 LossWeights())
                row["versus_ideal"] = {key: float(terms[key]) for key in ("position", "force", "passivity")}
            rows.append(row)

    for label, channel in channels.items():
        start = time.perf_counter()
        records, status = simulate_records(channel, batch, config)
        jax.block_until_ready(status)
        say(f"{label}: {len(part_of)} held-out rollouts × {duration:g} s (free space, contact, operator impedance), "
            f"{time.perf_counter() - start:.1f} s")
        add(label, records, status, True)
    ideal_rows = len(rows)
    add("modified-wave", batch.ideal, np.full(len(part_of), -1, np.int32), False,
        tuple(n.replace("training disturbance", "ideal network (constant T0, no noise)") for n in names))
    return {"rollouts": rollouts, "duration_s": duration, "force_seed": int(c.seed) + FORCE_SEED,
            "draw_seed": setup.seed, "rows": rows[:ideal_rows], "ideal_network": rows[ideal_rows:]}


def simulate_records(channel, batch: Batch, config):
    from ..sim import simulate

    return simulate(batch.plant, batch.drive, config, channel)


def _f(value, spec: str = ".4g") -> str:
    return "–" if value is None or (isinstance(value, float) and not math.isfinite(value)) else format(value, spec)


def markdown(report: dict) -> str:
    """finetune.md: what was tuned, the held-out selection before / after, the closed-loop
    comparison on the same held-out rollouts, the offline test metrics before / after."""
    f = _f
    cfg, result, cmp_ = report["config"], report["result"], report["comparison"]
    before, after = result["before"], result["after"]
    resumed = result.get("resumed_from")
    moved = "; ".join(f"{side} ({s['combination']}): {', '.join(s['in_reach_of_gradients']) or 'nothing'}"
                      for side, s in report["trainable"].items())
    lines = [f"# Closed-loop fine-tuning of `{report['source']}`", "", f"`{report['command']}`", "",
             f"{result['iterations']} iterations of {cfg['batch']} rollouts × {cfg['horizon']:g} s under the training "
             f"disturbance ({report['disturbance']}), {100 * cfg['contact_share']:.0f} % in contact "
             f"(K_e = {CONTACT_STIFFNESS} N/m)"
             + (f", {100 * cfg['operator_share']:.0f} % with the operator impedance (B_h = "
                f"{OPERATOR['operator_damping']:g} N·s/m, K_h = {OPERATOR['operator_stiffness']:g} N/m)"
                if cfg.get("operator_share") else "")
             + f"; Adam, learning rate {cfg['learning_rate']:g} (residual gains {cfg['gain_learning_rate']:g}), "
             f"gradient norm clipped at {cfg['clip_norm']:g}; loss = "
             f"{cfg['position_weight']:g}·position + {cfg['force_weight']:g}·force + "
             f"{cfg['passivity_weight']:g}·passivity; {result['seconds']:.0f} s"
             + (f" (resumed after iteration {resumed})" if resumed is not None else "") + ".", "",
             TARGET_TEXT[cfg.get("target", "ideal")] + " *Passivity* is the time-mean of the negative channel "
             "energy relative to the ideal's energy scale (`teleop_jax/learned/finetune.py`).", "",
             f"What moved: {moved}. The standardisation constants, trees, Prophet and the combination stay as fitted.",
             ""]
    kept = result["history"][result["best_iteration"]].get("residual_gain")
    if kept:
        lines += ["Residual gain of the kept iterate (1 as fitted, 0 is the exact wave law): "
                  + ", ".join(f"{side} {g:.3f}" for side, g in kept.items()) + ".", ""]
    if cfg.get("observer_pass_time") is not None:
        lines += [f"Behind the held-noise observer, pass time {cfg['observer_pass_time']:g} s (`sim.observer`): the "
                  "training batches, the selection set and the comparison's *offline* and *fine-tuned* rows all run "
                  "the channel behind it; *observed-wave* is the modified wave law behind it at its registered "
                  "settings.", ""]
    if cfg.get("inside_controller"):
        lines += ["Inside the two-port passivity controller (`--inside-controller`): the training batches and the "
                  "selection set run the channel inside it, so the comparison's *fine-tuned+pc* row is the "
                  "deployment that was tuned.", ""]
    lines += [f"## Held-out selection set ({cfg['eval_rollouts']} rollouts × {report['eval_seconds']:g} s, own seeds)",
              "", "| | loss | position | force | passivity | diverged |", "|---|---|---|---|---|---|"]
    rows = [("offline fit (iteration 0)", before), (f"kept: iteration {result['best_iteration']}", after)]
    if result.get("modified_wave"):
        rows.append(("modified wave channel (reference)", result["modified_wave"]))
    for label, t in rows:
        lines.append(f"| {label} | {f(t['loss'])} | {f(t['position'])} | {f(t['force'])} | {f(t['passivity'])} | "
                     f"{100 * t['diverged']:.0f} % |")
    if result["best_iteration"] > 0:
        verdict = f"Fine-tuning lowered the held-out loss by {100 * (1 - after['loss'] / before['loss']):.1f} %."
    else:
        verdict = "No iterate beat the offline fit on the held-out set: the run keeps the offline parameters."
    lines += ["", verdict, "", "![loss and held-out score per iteration](finetune.png)", "",
              f"## Closed loop on the same held-out rollouts ({cmp_['rollouts']} × {cmp_['duration_s']:g} s per "
              f"condition; verify's forces, seed {cmp_['force_seed']}, and draws, seed {cmp_['draw_seed']})", "",
              "Tracking RMS pooled over every healthy step (position x_m − x_s, force F_h − F_e; *passive*: min E, "
              "the lowest E(t) with E(0) = 0 included, never below float rounding; `teleop_jax/evaluate.py`). "
              "*vs ideal*: the loss's terms on these rollouts. "
              "`+pc`: inside the two-port passivity controller.", "",
              "| condition | channel | passive | min E [J] | diverged | position RMS [m] | force RMS [N] | "
              "vs ideal: position | vs ideal: force |", "|---|---|---|---|---|---|---|---|---|"]
    for r in cmp_["rows"] + cmp_["ideal_network"]:
        v = r.get("versus_ideal", {})
        lines.append(f"| {r['name']} | {r['channel']} | {100 * r['share_passive']:.1f} % | "
                     f"{f(r['min_energy_J'], '.3g')} | {100 * r['share_diverged']:.1f} % | {f(r['position_rms_m'])} | "
                     f"{f(r['force_rms_N'])} | {f(v.get('position'))} | {f(v.get('force'))} |")
    by = {(r["name"], r["channel"]): r for r in cmp_["rows"]}
    lines.append("")
    for name in dict.fromkeys(r["name"] for r in cmp_["rows"]):
        o, t, w = (by.get((name, c)) for c in ("offline", "fine-tuned", "modified-wave"))
        if o and t and w:
            lines.append(f"* {name}: position RMS {f(o['position_rms_m'])} → {f(t['position_rms_m'])} m (modified "
                         f"wave {f(w['position_rms_m'])} m); force RMS {f(o['force_rms_N'])} → "
                         f"{f(t['force_rms_N'])} N (modified wave {f(w['force_rms_N'])} N); vs ideal "
                         f"{f(o['versus_ideal']['position'])} → {f(t['versus_ideal']['position'])} (modified wave "
                         f"{f(w['versus_ideal']['position'])}); "
                         f"passive {100 * o['share_passive']:.1f} → {100 * t['share_passive']:.1f} % without the "
                         "controller.")
    r2 = lambda m, o: m["stack"]["standardised"][o]["r2"]
    rmse = lambda m, o: m["stack"]["standardised"][o]["rmse"]
    lines += ["", "## Offline test metrics (the stack, standardised; open-loop data of the dataset's channel)", "",
              "| | R² N1 | R² M2 | RMSE N1 | RMSE M2 |", "|---|---|---|---|---|"]
    for label, m in (("offline fit", report["offline_metrics"]["before"]),
                     ("fine-tuned", report["offline_metrics"]["after"])):
        lines.append(f"| {label} | {r2(m, 'N1'):.5f} | {r2(m, 'M2'):.5f} | {rmse(m, 'N1'):.4g} | {rmse(m, 'M2'):.4g} |")
    return "\n".join(lines) + "\n"
