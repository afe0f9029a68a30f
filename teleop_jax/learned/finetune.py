"""Closed-loop fine-tuning of the network-causal learned channel through the differentiable simulator.

The offline recipe fits each side on the port signals the *dataset's* channel produced; in the loop
the learned channel changes those signals. Fine-tuning starts from the offline fit and follows the
gradient of a closed-loop loss with respect to `channel.params`, by `jax.value_and_grad` through
`sim.rollout` (the channel is affine and causal, so the loop's implicit step stays exact).

**The loss** of a batch of rollouts of `horizon` seconds, each under a fresh draw of the training
disturbance (`finetune_batch.py`), is

    loss = w_x · position  +  w_F · force  +  w_E · mean(max(−E, 0)) / mean|E*|,

summed over the healthy steps of every rollout. What the tracking terms measure is the target
(`TARGETS`): ``ideal``, each signal's relative distance Σ(a − a*)²/Σa*² from the ideal response
(the same force and plant at the constant nominal delay, without noise, with the modified wave
channel); ``transparency``, the loop's own tracking x_m − x_s and F_h − F_e relative to the ideal
master's signal, per rollout; ``wave``, that tracking relative to the modified wave channel's on the
same rollout and draws. A share `contact_share` of every batch is in contact (K_e = 0.19 N/m) and a
share `operator_share` has verify's operator impedance, where F_h depends on the channel.

**What moves**: the float leaves named in `FinetuneConfig.learn` (the linear member, the local
gain, the blend weights, the networks, each side's `residual_gain`, the scalar on its whole
residual, 1 as fitted and the exact wave law at 0); the standardisation, the trees, Prophet and
the combination kind stay as fitted (`trainable_summary` says what the gradients reach).

**Where**: bare, behind the held-noise observer (`observer_pass_time`) and inside the two-port
passivity controller (`inside_controller`), as the channel is deployed (`deployed`).

**Optimiser**: optax Adam after clipping the global gradient norm, on the learnable leaves only,
the residual gains with an Adam of their own at `gain_learning_rate`; a step whose loss or gradient
is not finite is skipped.

**Selection**: before the first step and after every step the channel is scored on a fixed
held-out set (its own seeds); the iterate kept is the best there, by share diverged, then loss, so
if no step helps the offline fit comes out unchanged.

**Seeds** (s0 the dataset's): training batch i from ``fold_in(PRNGKey(s0 + 40 000 + seed), i)``,
the held-out set from s0 + 60 000 (forces) and s0 + 70 000 (draws); the final comparison
(`finetune_report.py`) on verify's held-out rollouts.

**Checkpoints** (`finetune_checkpoint.py`): after every iteration, resumed by a rerun of the same
configuration; `iterations` is the total wanted.

Pure numerics (`loss_terms`, `train_step`, `draw_batch`) take and return PyTrees; `run` is the
thin driver (progress through a callback, files only through the checkpoint path given).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..errors import UserError
# the batches and the checkpoint live beside this module; their names are this module's too (ft.draw_batch, ...)
from .finetune_batch import (EVAL_DRAW_SEED, SIGNALS, TRAIN_SEED, Batch, _gap, contact_mask, draw_batch, forces,  # noqa: F401
                             heldout_batch, operator_mask, sim_config, training_batch)  # noqa: F401
from .finetune_checkpoint import _checkpoint, check_checkpoint, fingerprint, read_checkpoint  # noqa: F401
from ..sim import DelayLineChannel, modified_wave, rollout, simulate
from ..sim.channels import Wrapper
from ..sim.observer import in_the_loop

LEARNABLE = ("lin_w", "lin_b", "hist_w", "hist_b", "local_w", "blend", "nets", "residual_gain")
GAIN = "residual_gain"                # its own learning rate (`FinetuneConfig.gain_learning_rate`)
FIXED = ("mean", "scale", "out_mean", "out_scale", "local_mean", "local_scale")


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
    # the packet network of the training disturbance (`data.config.network_of`, the dataset config's
    # keys): None keeps the dataset's own (none for a dataset without one), 0 the interpolated lines
    packet_period: int | None = None
    loss: float = 0.0
    burst: float = 0.0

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
        if self.packet_period is None and (self.loss or self.burst):
            raise UserError("loss and burst need packet_period (>= 1; 0: the interpolated lines)")
        if self.packet_period is not None:
            from ..data.config import network_of

            network_of(self.packet_period, self.loss, self.burst)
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
        """The settings; without the network's when they are unset (a checkpoint made before them resumes)."""
        out = dict(dataclasses.asdict(self), learn=list(self.learn))
        if self.packet_period is None:
            for name in NETWORK_SETTINGS:
                del out[name]
        return out

    def data_config(self, data_config):
        """The dataset config `data_config` with this run's packet network (unset: its own)."""
        if self.packet_period is None:
            return data_config
        return data_config.replace(packet_period=self.packet_period, loss=self.loss, burst=self.burst)


NETWORK_SETTINGS = ("packet_period", "loss", "burst")


def with_lines_for(config, data_config):
    """`config` with lines long enough for the ages of `data_config`'s packet network: its
    ``max_delay`` (the dataset's line capacity), beyond which `draw_batch` caps them."""
    if data_config.network is None:
        return config
    return dataclasses.replace(config, max_delay=max(config.max_delay, float(data_config.max_delay)))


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
                used = {(["local", "linear"] + [m.name for m in side.members])[side.choice]}
            # the members build on the window-only ridge (lin_w); the linear column is the filter
            # bank's ridge (hist_w) when the side has one, else that same ridge
            base = bool(used - {"local", "linear"}) or ("linear" in used and "hist_w" not in p)
            reach += [k for k in ("lin_w", "lin_b") if k in learn and base]
            reach += [k for k in ("hist_w", "hist_b") if k in learn and k in p and "linear" in used]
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
    return in_the_loop(channel, pass_time=cfg.observer_pass_time, sample_time=data_config.noise_sample_time,
                       controller=cfg.inside_controller)


def with_params(channel, params):
    """`channel` with the learned channel's parameters `params`, also through wrappers (the observer)."""
    if isinstance(channel, Wrapper):
        return channel.replace(inner=with_params(channel.inner, params))
    return channel.replace(params=params)


def cast(params, dtype):
    """Float leaves of `params` in `dtype` (float64 for gradient checks)."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.result_type(a), jnp.floating)
                        else a, params)


# --------------------------------------------------------------------------- the loss

class LossWeights(NamedTuple):
    """The loss's weights and what its tracking terms measure (a static argument of the compiled step)."""

    position: float = 1.0
    force: float = 1.0
    passivity: float = 1.0
    target: str = "ideal"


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
    data_config = cfg.data_config(data_config)
    steps = int(round(cfg.horizon / data_config.dt))
    config = with_lines_for(sim_config(data_config, steps), data_config)
    eval_config = with_lines_for(sim_config(data_config, int(round(cfg.eval_seconds / data_config.dt))), data_config)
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


def simulate_records(channel, batch: Batch, config):
    return simulate(batch.plant, batch.drive, config, channel)


