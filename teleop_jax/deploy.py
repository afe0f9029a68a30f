"""The deployed channel: what `train` hands a user, never worse than the law it replaces.

A network-causal run is the modified wave law through playout buffers (its *analytic part*) plus a
learned residual per side. `deploy` turns a run into the channel that goes into the loop:

1. **Fine-tune** the run in closed loop where it will be deployed (`learned.finetune`: behind the
   held-noise observer, inside the two-port passivity controller), with the settings that won in
   the project's experiments (`configs/deploy.toml`; the defaults below are the same values).
2. **Select** on held-out closed-loop rollouts (their own seed: not the ones `verify` reports
   on) how much of each side's residual to keep: a factor per side on the fitted residual, on the
   linear member alone and on the fine-tuned residual, with the analytic part (both factors 0)
   always a candidate. A candidate
   is *admissible* only if, in every selection condition, it diverges no more often and tracks
   position no worse than the analytic part does on the same rollouts, beyond the paired standard
   error (and force no worse where the operator's impedance makes force depend on the channel,
   beyond its standard error or `Selection.force_tolerance`, 0.1 %, whichever is larger). Of the
   admissible ones the lowest worst-condition position RMS relative to the analytic part wins
   (`Selection.rank`), so where the residual does not help the deployment *is* its analytic part.
3. **Guard** the loops and lines it was trained for (`Envelope`): the dataset's gains, an
   environment and operator no stiffer or more damped than the training and the fine-tuning saw;
   a line with noise where the training line had noise, the training's nominal delay, the same
   kind of line. On another loop, or a clean line, the deployment runs the law it replaces, the
   modified wave channel, as the reference runs it (the observer's settings and the playout
   buffers are as much the training loop's as the residual); at another nominal delay or on
   another kind of line, its analytic part behind the observer inside the controller; each with a
   warning that says so
   (`Deployed.for_loop`, which `sim.simulate` and `evaluate` call).

The record goes into the run's manifest (``deployment``), the fine-tuned parameters into
``deployed.{side}.params.npz`` / ``.nets.msgpack`` (the run's fitted files stay as they were, so
its offline metrics still reproduce), the selection into ``deploy.json`` / ``deploy.md``.
`deployed_of_run(run)` rebuilds the deployment; the registry knows it as ``deployed``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np

from .conditions import CONTACT_STIFFNESS, OPERATOR, default_conditions, held_out_rollouts
from .ensemble import run as runlib
from .errors import UserError
from .evaluate import PLANT, evaluate
from .io import run_folder
from .io.inputs import check_dataset_file
from .io.jsonfile import dumps, to_jsonable
from .io.toml import read_toml
from .learned import finetune as ft
from .learned import run as causal
from .learned.channel import zero_residual_channel
from .learned.data import causal_data
from .learned.finetune import FinetuneConfig
from .learned.load import causal_channel
from .learned.run import test_predictions
from .models.metrics import per_output
from .sim import DelayLineChannel, PARAM_NAMES, modified_wave, params_from_dict
from .sim.observer import in_the_loop
from .verify.leaderboard import paired_ratio

# a candidate's figure over the selection conditions' position ratios (`Selection.rank`)
RANKS = {"worst": lambda ratios: float(np.max(ratios)), "mean": lambda ratios: float(np.mean(ratios))}
SELECTION_SEED = 2      # offset of the selection's held-out rollouts (verify reports on 0, its own choices on 1)
ANALYTIC = "analytic"


class FallbackWarning(UserWarning):
    """A deployed channel ran the modified wave law on a loop it was not trained for."""


# --------------------------------------------------------------------------- settings

@dataclasses.dataclass(frozen=True)
class Selection:
    factors: tuple = (0.0, 0.5, 1.0)      # per side, on the residual gain; 0 (the analytic part) always tried
    rollouts: int = 32
    duration: float = 20.0                # s
    conditions: tuple = ("training disturbance", "training disturbance, contact", "operator impedance")
    # Force under the operator's impedance may be worse by its paired SE or by this share, whichever
    # is larger: its SE is often ~1e-5 there, and a slave residual that halves the contact error then
    # failed on a force 0.002 % above the analytic part's (paper preset under bursty loss).
    force_tolerance: float = 0.001
    # How the admissible candidates are ranked: by their worst condition's position ratio to the
    # analytic part ("worst"), or the mean over conditions ("mean"). The deployment is to beat its
    # analytic part in each condition, not on average: on a paper run "mean" chose the fine-tuned
    # residual x (0.5, 1) (contact 0.60 of the analytic part, free space 1.007), "worst" chose
    # x (0.5, 0.5) (0.77 and 0.96); on verify's rollouts they track free space at 0.501 and 0.476
    # of the modified wave channel's error, contact at 0.582 and 0.751.
    rank: str = "worst"

    def replace(self, table: dict) -> "Selection":
        """These settings with the keys of a TOML table or a record (its lists as tuples)."""
        return dataclasses.replace(self, **{k: tuple(v) if isinstance(v, list) else v for k, v in table.items()})


@dataclasses.dataclass(frozen=True)
class DeploySettings:
    """The recipe after `train`: fine-tuning inside the controller behind the observer, then the selection."""

    pass_time: float | None = 0.1         # s: behind the held-noise observer at this pass time; None: no observer
    finetune: dict = dataclasses.field(default_factory=lambda: dict(
        iterations=30, batch=8, horizon=6.0, eval_rollouts=16, target="wave", contact_share=0.25,
        operator_share=0.25, force_weight=3.0))
    selection: Selection = Selection()

    def finetune_config(self):
        """The `learned.finetune.FinetuneConfig` of these settings (in the loop where it is deployed)."""
        try:
            return FinetuneConfig(**self.finetune, observer_pass_time=self.pass_time, inside_controller=True)
        except TypeError as err:
            raise UserError(f"[finetune]: {err}") from None

    def as_dict(self) -> dict:
        return {"pass_time": self.pass_time, "finetune": dict(self.finetune),
                "selection": dataclasses.asdict(self.selection)}


def read_settings(path=None) -> DeploySettings:
    """The settings of a TOML file (tables ``[deploy]``, ``[finetune]``, ``[selection]``); without
    `path` the defaults. Unknown keys are an error naming them."""
    if path is None:
        return DeploySettings()

    table = read_toml(path, "deploy config")
    unknown = sorted(set(table) - {"deploy", "finetune", "selection"})
    if unknown:
        raise UserError(f"{path}: unknown table(s) {unknown}; known: deploy, finetune, selection")
    base = DeploySettings()
    deploy = dict(table.get("deploy", {}))
    bad = sorted(set(deploy) - {"pass_time"})
    if bad:
        raise UserError(f"{path}: unknown key(s) {bad} in [deploy]; known: pass_time")
    pass_time = deploy.get("pass_time", base.pass_time)
    if pass_time is not None and pass_time in ("none", "off"):
        pass_time = None
    try:
        selection = base.selection.replace(table.get("selection", {}))
    except TypeError as err:
        raise UserError(f"{path}: [selection]: {err}") from None
    settings = DeploySettings(pass_time=None if pass_time is None else float(pass_time),
                              finetune=dict(base.finetune, **table.get("finetune", {})), selection=selection)
    check_settings(settings)
    return settings


def settings_from_dict(d: dict) -> DeploySettings:
    """The settings of `DeploySettings.as_dict` (a run's deployment record) back."""
    # records before `Selection.rank` ranked by the mean
    return DeploySettings(pass_time=d["pass_time"], finetune=dict(d["finetune"]),
                          selection=Selection().replace({"rank": "mean", **d["selection"]}))


def check_settings(s: DeploySettings) -> None:
    if s.pass_time is not None and not (math.isfinite(s.pass_time) and s.pass_time >= 0):
        raise UserError(f"[deploy] pass_time must be a number of seconds >= 0, got {s.pass_time!r}")
    sel = s.selection
    if not sel.factors or any(not (math.isfinite(float(f)) and f >= 0) for f in sel.factors):
        raise UserError(f"[selection] factors must be finite numbers >= 0, got {list(sel.factors)}")
    if sel.rollouts < 1 or not sel.duration > 0:
        raise UserError("[selection] rollouts must be >= 1 and duration > 0 s")
    if not sel.conditions:
        raise UserError("[selection] conditions must name at least one of verify's conditions")
    if sel.rank not in RANKS:
        raise UserError(f"[selection] rank must be one of {', '.join(RANKS)}, got {sel.rank!r}")
    if int(s.finetune.get("iterations", 0)) < 0:
        raise UserError("[finetune] iterations must be >= 0 (0: no fine-tuning)")
    s.finetune_config()


# --------------------------------------------------------------------------- the guard

def _per_rollout(flags, what: str):
    """True / False when every rollout of a batch is / is not `what`; a batch that mixes them is an
    error: one channel runs per batch (`evaluate` runs each kind of line in its own batches)."""
    flags = np.asarray(flags, bool)
    if flags.all() or not flags.any():
        return bool(flags.all())
    raise UserError(f"a deployed channel runs one channel per batch, and this one mixes {int(flags.sum())} "
                    f"rollout(s) {what} and {int((~flags).sum())} not: run them apart")


@dataclasses.dataclass(frozen=True)
class Envelope:
    """The loops and lines a deployment was trained for. The loop: exactly these gains, each plant
    field between 0 and its largest trained value. The line: noise on it if the training line had
    noise; the training's nominal delay, within one standard deviation of its jitter (at least a
    tenth of it); the same kind of line (packets or interpolated)."""

    gains: tuple                  # (name, value) of every loop parameter that is not the plant
    plant_max: tuple              # (name, largest trained value) of `evaluate.PLANT`
    # Trained on a noisy line. On a clean one the observer takes the ports' own jumps (an operator
    # force step at a noise instant) for noise and keeps them (`sim.observer`): on the ideal network
    # (paper run, 128 x 20 s) the deployment tracked at 1.29x the modified wave channel's position
    # error, the wave law behind the same observer at 1.18x, the bare fit at 1.02x.
    noisy_line: bool = True
    delay: float | None = None    # s, the training's nominal delay (None: not checked, records before it)
    jitter_std: float = 0.0       # s, the training's jitter standard deviation
    packets: bool | None = None   # trained on a packet network (None: not checked)

    @classmethod
    def of(cls, params, finetune=None, data_config=None) -> "Envelope":
        """The dataset's loop `params` (`sim.Params`), widened by what fine-tuning's batches held;
        the line of `data_config` (its noise, nominal delay, jitter and network), if given."""
        plant = {k: float(getattr(params, k)) for k in PLANT}
        if finetune is not None and finetune.iterations > 0:
            if finetune.contact_share > 0:
                plant["env_stiffness"] = max(plant["env_stiffness"], CONTACT_STIFFNESS)
            if finetune.operator_share > 0:
                for k, v in OPERATOR.items():
                    plant[k] = max(plant[k], float(v))
        gains = tuple((k, float(getattr(params, k))) for k in PARAM_NAMES if k not in PLANT)
        if data_config is None:
            return cls(gains, tuple(plant.items()))
        return cls(gains, tuple(plant.items()), noisy_line=data_config.noise_power > 0,
                   delay=float(data_config.delay), jitter_std=math.sqrt(float(data_config.jitter_variance)),
                   packets=getattr(data_config, "network", None) is not None)

    def reason(self, params) -> str | None:
        """Why the loop of `params` is outside this envelope, or None inside it."""
        try:
            values = {k: float(getattr(params, k)) for k in dict(self.gains) | dict(self.plant_max)}
        except TypeError:       # traced: a gradient through the loop's parameters
            raise UserError("a deployed channel checks the loop it runs on: give it concrete loop parameters "
                            "(differentiate the bare channel instead)") from None
        changed = [k for k, v in self.gains if not math.isclose(values[k], v, rel_tol=1e-6, abs_tol=1e-12)]
        if changed:
            return "gains " + ", ".join(f"{k} = {values[k]:.4g} (trained {dict(self.gains)[k]:.4g})" for k in changed)
        beyond = [k for k, top in self.plant_max if not 0 <= values[k] <= top * (1 + 1e-9) + 1e-12]
        if beyond:
            return ", ".join(f"{k} = {values[k]:.4g} (trained 0 to {dict(self.plant_max)[k]:.4g})" for k in beyond)
        return None

    def clean_line_reason(self, drive) -> str | None:
        """Why the line of `drive` (`sim.Drive`) has none of the noise the training line had, or None."""
        values = np.asarray(drive.noise.values)
        if not self.noisy_line or _per_rollout(np.any(values.reshape(values.shape[0], -1) != 0, axis=1),
                                               "with noise on the line"):
            return None
        return "no noise on the line (trained on a noisy one: its observer would take the ports' own jumps for noise)"

    def line_reason(self, drive) -> str | None:
        """Why the line of `drive` has another nominal delay or is another kind of line than the
        training's, or None. The nominal delay is the median of the batch's delay tables, each way,
        pooled over its rollouts: held jitter gives one rollout only a few independent draws (ten in
        20 s at the paper's 2 s), too few to tell its own nominal delay by a jitter deviation."""
        if self.packets is not None and (drive.packets is not None) != self.packets:
            return ("a packet network (trained on interpolated lines)" if not self.packets
                    else "interpolated lines (trained on a packet network)")
        if self.delay is None:
            return None
        nominal = [float(np.median(np.asarray(h.values))) for h in (drive.delay_forward, drive.delay_backward)]
        off = [d for d in nominal if abs(d - self.delay) > self.delay_tolerance]
        return (f"nominal delay {off[0]:.4g} s (trained {self.delay:.4g} s ± {self.delay_tolerance:.2g} s)"
                if off else None)

    @property
    def delay_tolerance(self) -> float:
        """s: how far a batch's nominal delay may be from the training's (one jitter standard
        deviation, at least a tenth of the delay)."""
        return max(self.jitter_std, 0.1 * self.delay)

    def as_dict(self) -> dict:
        return {"gains": dict(self.gains), "plant_max": dict(self.plant_max), "noisy_line": self.noisy_line,
                "delay": self.delay, "jitter_std": self.jitter_std, "packets": self.packets}

    @classmethod
    def from_dict(cls, d: dict) -> "Envelope":
        # records before the line checks leave their keys out: every dataset preset's line has noise,
        # and their delay and kind of line go unchecked
        return cls(tuple((k, float(v)) for k, v in d["gains"].items()),
                   tuple((k, float(v)) for k, v in d["plant_max"].items()), bool(d.get("noisy_line", True)),
                   d.get("delay"), float(d.get("jitter_std", 0.0)), d.get("packets"))


LAW = "the modified wave law"           # what runs instead (`Deployed.fallback_of`), as rows name it
ANALYTIC_PART = "its analytic part"
PLACED = {LAW: "itself, as the reference channel runs it",
          ANALYTIC_PART: "(no learned residual) behind the observer, inside the passivity controller"}


@dataclasses.dataclass(frozen=True, eq=False)
class Deployed:
    """A deployment: the channel for the loops and lines of `envelope`. On a loop it was not
    trained for (other gains, a stiffer plant) or a line without the noise its observer models it
    runs the law it replaces, the modified wave channel, as the reference runs it: there the
    observer and the playout buffers are as untested as the residual. On a line with another nominal delay,
    or another kind of line, it runs its analytic part behind the observer (`analytic`): the
    residual extrapolates there (paper run, 128 x 20 s: at twice the delay the deployment tracked
    at 0.532 of the modified wave channel's error, its analytic part at 0.504; on 10 ms packets with
    bursty loss 0.701 and 0.516).
    Not itself a channel: `for_loop(params, drive)` says which channel runs there."""

    trained: Any
    fallback: Any
    envelope: Envelope
    record: dict = dataclasses.field(default_factory=dict)    # the manifest's deployment record
    analytic: Any = None          # the channel on lines it was not trained for (None: `fallback`)

    @property
    def group(self):
        return getattr(self.trained, "group", 0)

    def fallback_of(self, params, drive=None) -> tuple[Any, str, str] | None:
        """(the channel that runs instead, what it is, why) on the loop of `params` driven by
        `drive` (when given), where this deployment was not trained for it; None where it was."""
        reason = self.envelope.reason(params) or (None if drive is None else self.envelope.clean_line_reason(drive))
        if reason:
            return self.fallback, LAW, reason
        reason = None if drive is None else self.envelope.line_reason(drive)
        if reason:
            return (self.fallback, LAW, reason) if self.analytic is None else (self.analytic, ANALYTIC_PART, reason)
        return None

    def for_loop(self, params, drive=None):
        chosen = self.fallback_of(params, drive)
        if chosen is None:
            return self.trained
        channel, runs, reason = chosen
        warnings.warn(f"the deployed channel was not trained for this loop ({reason}): it runs {runs} {PLACED[runs]}",
                      FallbackWarning, stacklevel=3)
        return channel


def deployment(channel, record: dict) -> Deployed:
    """The `Deployed` of a causal channel by a deployment record: its residuals scaled by the
    record's factors (master, slave), placed as the record says."""
    f = record["factors"]
    scaled = channel.scaled_residuals(f["master"], f["slave"])
    # Off its loop the observer's settings and the playout buffers are as untested as the residual:
    # there it is the law it replaces, bare as the reference runs it. On the designed gains in stiff
    # contact (128 x 20 s, paper data) the analytic part behind the observer tracked at 1.78x the
    # modified wave channel's position error and without it at 1.02x; the law inside the controller
    # at 1.00x, but at 1.025x its force error. The law is passive by construction (in every rollout
    # of every verify condition, bare).
    fallback = DelayLineChannel(modified_wave)
    place = lambda c: in_the_loop(c, pass_time=record["pass_time"], sample_time=float(record["noise_sample_time"]))  # noqa: E731
    return Deployed(place(scaled), fallback, Envelope.from_dict(record["envelope"]), record,
                    analytic=place(zero_residual_channel(channel.nominal)))


# --------------------------------------------------------------------------- the selection

def _conditions(data_config, names):
    main, extra = default_conditions(data_config)
    known = {c.name: c for c in main + extra}
    missing = [n for n in names if n not in known]
    if missing:
        raise UserError(f"[selection] conditions {missing} are not verify's; known: {', '.join(known)}")
    return [known[n] for n in names]


def validation_parts(bases: dict, cdata) -> dict:
    """Per base (label → `CausalChannel`): (analytic, residual, target), each (n, 2) for (N1, M2)
    at every usable step of the dataset's validation slice (never the test part), the streaming
    functions scanned over its trajectories. A residual factor f gives analytic + f·residual
    (the residual is linear in its gain), so every candidate's offline score is free."""
    steps = np.argwhere(cdata.bands["validation"] & cdata.usable)
    view = dataclasses.replace(cdata, test_steps=steps)
    out = {}
    for label, base in bases.items():
        p = test_predictions(base, view, columns=False)
        out[label] = (p["analytic"], p["stack"] - p["analytic"], p["target"])
    return out


def select(bases: dict, data_config, params, settings: DeploySettings, *, offline: dict | None = None,
           progress=None) -> dict:
    """Choose the deployment among the analytic part and, for every causal channel of `bases`
    (label → `CausalChannel`), each pair of residual factors (module doc, step 2). With `offline`
    (`validation_parts` of the same bases) a candidate must also score no worse than the analytic
    part on the validation slice, output by output. Returns ``{"base", "factors", "rows",
    "conditions", "rollouts", "duration_s", "seed"}``; `rows` has one entry per candidate with its
    per-condition figures and ratios to the analytic part."""
    sel = settings.selection
    conditions = _conditions(data_config, sel.conditions)
    setup, force = held_out_rollouts(data_config, sel.rollouts, sel.duration, seed=SELECTION_SEED)
    factors = sorted({float(f) for f in sel.factors} | {0.0})
    nominal = next(iter(bases.values())).nominal
    candidates = {(ANALYTIC, 0.0, 0.0): zero_residual_channel(nominal)}
    for label, base in bases.items():
        for fm, fs in itertools.product(factors, factors):
            if (fm, fs) != (0.0, 0.0):
                candidates[(label, fm, fs)] = base.scaled_residuals(fm, fs)
    name = lambda key: f"{key[0]} × ({key[1]:g}, {key[2]:g})"      # noqa: E731
    channels = {name(k): in_the_loop(c, pass_time=settings.pass_time, sample_time=data_config.noise_sample_time)
                for k, c in candidates.items()}
    rows = evaluate(channels, conditions, force, params, setup, progress=progress)
    n = len(conditions)
    by = {label: rows[i * n:(i + 1) * n] for i, label in enumerate(channels)}
    ref = by[name((ANALYTIC, 0.0, 0.0))]
    operator = lambda c: all(c[k] == v for k, v in OPERATOR.items())      # noqa: E731
    def r2(pred, target) -> list[float]:
        """(N1, M2) R² of `models.metrics`; NaN (so never admissible) where a prediction is not finite."""
        if not np.isfinite(pred).all():
            return [math.nan, math.nan]
        return [v["r2"] for v in per_output(target, pred).values()]

    floors = {label: r2(analytic, target) for label, (analytic, _, target) in (offline or {}).items()}
    table = []
    for key in candidates:
        ratios, ok = [], True
        for c, r, a in zip(conditions, by[name(key)], ref):
            # paired on the same rollouts; "no worse" allows the ratio's own standard error, since
            # verify then reports on other rollouts
            pos, force_ = (paired_ratio(r, a, k) for k in ("_position_sq", "_force_sq"))
            worse = lambda x, floor=0.0: not x["ratio"] <= 1.0 + max(x["se"], floor)   # noqa: E731  (NaN: worse)
            ok &= r["share_diverged"] <= a["share_diverged"] and not worse(pos)
            ok &= not (operator(c.as_dict()) and worse(force_, sel.force_tolerance))
            ratios.append({"condition": c.name, "position_rms_m": r["position_rms_m"],
                           "force_rms_N": r["force_rms_N"], "share_diverged": r["share_diverged"],
                           "share_passive": r["share_passive"],
                           "position_ratio": pos["ratio"] if math.isfinite(pos["ratio"]) else math.inf,
                           "position_se": pos["se"], "force_ratio": force_["ratio"], "force_se": force_["se"]})
        row = {"base": key[0], "factors": {"master": key[1], "slave": key[2]},
               "score": float(RANKS[sel.rank]([x["position_ratio"] for x in ratios])), "conditions": ratios}
        if offline:
            label = key[0] if key[0] != ANALYTIC else next(iter(offline))
            analytic, residual, target = offline[label]
            scores = r2(analytic + residual * np.array([key[1], key[2]]), target)
            row["validation_r2"] = dict(zip(("N1", "M2"), scores))
            ok &= all(m >= f for m, f in zip(scores, floors[label]))
        table.append(dict(row, admissible=bool(ok)))
    best = min((r for r in table if r["admissible"]), key=lambda r: r["score"])
    return {"base": best["base"], "factors": best["factors"], "rows": table, "conditions": list(sel.conditions),
            "rollouts": sel.rollouts, "duration_s": sel.duration, "seed": SELECTION_SEED,
            "force_tolerance": sel.force_tolerance, "rank": sel.rank}


# --------------------------------------------------------------------------- the stage

DEPLOYED_PREFIX = "deployed."     # the fine-tuned parameters' files: deployed.{side}.params.npz, ...
LINEAR = "linear"                 # the base that keeps the linear member alone of the fit


def linear_only(channel):
    """`channel` with each side's combination replaced by its linear member alone (column 1 of
    `model.Side.columns`; the members are pruned away): the cheapest residual the fit has."""
    sides, params = {}, {}
    for name in ("master", "slave"):
        side = dataclasses.replace(getattr(channel, name), combination="select", choice=1, meta=None)
        sides[name], params[name] = side.pruned(channel.params[name])
    return channel.replace(params=params, master=sides["master"], slave=sides["slave"])


def deploy(run_dir, *, settings: DeploySettings | None = None, data=None, quiet: bool = False) -> dict:
    """Fine-tune, select and record the deployment of the network-causal run `run_dir` in place
    (module doc). Returns the record written into the manifest."""
    settings = settings or DeploySettings()
    check_settings(settings)
    run_dir = Path(run_dir)
    manifest = run_folder.read_manifest(run_dir)
    if not causal.is_causal(manifest):
        raise UserError(f"{run_dir} is a paper-recipe run: only a network-causal run has an analytic part to "
                        "deploy on (train --recipe causal)")
    start = time.perf_counter()

    def say(message):
        if not quiet:
            print(f"[deploy {time.perf_counter() - start:7.1f} s] {message}", file=sys.stderr, flush=True)

    channel, manifest = causal.load(run_dir)
    info = manifest["dataset"]
    data = Path(data or info["path"])
    check_dataset_file(data, "deploying draws the run's training disturbance from it: pass --data")
    ds, prep = runlib.load_data(data, info["window"], info["stride"])
    if ds.meta["content_hash"] != info["content_hash"]:
        raise UserError(f"{data} is not the dataset {run_dir} was trained on (content hash differs)")
    dcfg = ds.config
    plant = params_from_dict(dict(dcfg.params))
    ft_cfg = settings.finetune_config()
    bases = {"fitted": channel, LINEAR: linear_only(channel)}
    tuned_record = None
    if ft_cfg.iterations > 0:
        say(f"fine-tuning inside the controller{'' if settings.pass_time is None else ' behind the observer'}: "
            f"{ft_cfg.iterations} iterations of {ft_cfg.batch} rollouts × {ft_cfg.horizon:g} s")
        result = ft.run(channel, dcfg, plant, ft_cfg, progress=say)
        bases["fine-tuned"] = channel.replace(params=jax.tree.map(lambda a: a.astype("float32"), result["params"]))
        tuned_record = {k: result[k] for k in ("before", "after", "best_iteration", "seconds", "modified_wave")}
    sel = settings.selection
    say(f"selection: {1 + len(bases) * (len(set(sel.factors) | {0.0}) ** 2 - 1)} candidates × "
        f"{len(sel.conditions)} conditions × {sel.rollouts} rollouts × {sel.duration:g} s")
    cdata = causal_data(ds, prep, manifest["config"]["n_folds"])
    chosen = select(bases, dcfg, plant, settings, offline=validation_parts(bases, cdata), progress=say)
    base = bases.get(chosen["base"], channel)
    factors = chosen["factors"] if chosen["base"] != ANALYTIC else {"master": 0.0, "slave": 0.0}
    envelope = Envelope.of(plant, ft_cfg, dcfg)
    say("offline test metrics of the deployment")
    offline = causal.score(base.scaled_residuals(factors["master"], factors["slave"]), cdata, prep.target_scaler)
    record = {"base": chosen["base"], "factors": factors, "pass_time": settings.pass_time, "controller": True,
              "noise_sample_time": float(dcfg.noise_sample_time),
              "envelope": envelope.as_dict(), "settings": settings.as_dict(), "finetune": tuned_record,
              "selection": {k: v for k, v in chosen.items() if k != "rows"},
              "offline": {k: {out: offline["metrics"][k]["standardised"][out]["r2"] for out in ("N1", "M2")}
                          for k in ("stack", "analytic", "wave") if k in offline["metrics"]},
              "seconds": time.perf_counter() - start}
    files = {}
    if chosen["base"] == "fine-tuned":
        for side in ("master", "slave"):
            files.update(causal.params_files(DEPLOYED_PREFIX + side, base.params[side]))
    stale = [n for n in manifest["files"] if n.startswith(DEPLOYED_PREFIX) and n not in files]   # an earlier deploy's
    report = dict(record, rows=chosen["rows"])
    files["deploy.json"] = dumps(to_jsonable(report)).encode()
    files["deploy.md"] = markdown(report).encode()
    causal.save_derived(run_dir, run_dir, files, {"deployment": record}, drop=stale)
    say(f"deployed: {describe(record)}")
    return record


def describe(record: dict) -> str:
    f = record["factors"]
    where = "inside the passivity controller" + ("" if record["pass_time"] is None else
                                                 f", behind the observer at {record['pass_time']:g} s")
    if record["base"] == ANALYTIC:
        return f"the analytic part alone (no learned residual helped on the held-out rollouts), {where}"
    return f"the {record['base']} residual × {f['master']:g} (master), × {f['slave']:g} (slave), {where}"


def markdown(report: dict) -> str:
    sel = report["selection"]
    rank = {"worst": "worst-condition", "mean": "mean"}[sel.get("rank", "mean")]   # records before it: the mean
    lines = ["# Deployment", "", f"Deployed: {describe(report)}.", "",
             f"Chosen on {sel['rollouts']} held-out rollouts × {sel['duration_s']:g} s (seed offset {sel['seed']}, "
             "not verify's) per condition. A candidate is admissible when, in every condition, it diverges no more "
             "often and tracks position no worse than the analytic part beyond the paired standard error (and force "
             f"too under operator impedance, beyond its standard error or {100 * sel.get('force_tolerance', 0.0):g} %), and scores no worse offline on the validation slice, output by output; "
             f"the admissible one with the lowest {rank} position ratio wins. Cells: position RMS relative to the "
             "analytic part's on the same rollouts ± its paired standard error (force RMS relative likewise).", "",
             f"| candidate | admissible | {rank} position ratio | " + " | ".join(sel["conditions"])
             + " | validation R² N1 / M2 |", "|---|---|---|" + "---|" * len(sel["conditions"]) + "---|"]
    for r in report["rows"]:
        cells = [f"{c['position_ratio']:.3f} ± {c['position_se']:.3f} (force {c['force_ratio']:.3f})"
                 for c in r["conditions"]]
        v = r.get("validation_r2")
        cells.append(f"{100 * v['N1']:.2f} / {100 * v['M2']:.2f} %" if v else "–")
        chosen = r["base"] == report["base"] and r["factors"] == report["factors"]
        lines.append(f"| {r['base']} × ({r['factors']['master']:g}, {r['factors']['slave']:g})"
                     f"{' **chosen**' if chosen else ''} | {'yes' if r['admissible'] else 'no'} | {r['score']:.3f} | "
                     + " | ".join(cells) + " |")
    off = report["offline"]
    lines += ["", "Offline test R² (standardised): " + "; ".join(
        f"{k} N1 {100 * v['N1']:.2f} %, M2 {100 * v['M2']:.2f} %" for k, v in off.items()), "",
        "Trained for: gains " + ", ".join(f"{k} = {v:.4g}" for k, v in report["envelope"]["gains"].items())
        + "; plant up to " + ", ".join(f"{k} {v:g}" for k, v in report["envelope"]["plant_max"].items())
        + "; " + line_of(report["envelope"])
        + ". On another loop, or a line without noise where it was trained with noise, the deployment runs the "
        "modified wave law itself; on another nominal delay or kind of line, its analytic part behind the "
        "observer inside the controller.", ""]
    return "\n".join(lines)


def line_of(envelope: dict) -> str:
    """The line of an envelope record, in words."""
    env = Envelope.from_dict(envelope)
    parts = ["a line with noise" if env.noisy_line else "a line with or without noise"]
    if env.delay is not None:
        parts.append(f"nominal delay {env.delay:g} s ± {env.delay_tolerance:.2g} s")
    if env.packets is not None:
        parts.append("a packet network" if env.packets else "interpolated lines")
    return ", ".join(parts)


def deployed_base(run, dt: float | None = None):
    """(the causal channel whose residuals the deployment of run folder `run` scales, its record):
    the run's fit, or its fine-tuned parameters (`deploy`)."""
    manifest = run_folder.read_manifest(run)
    record = manifest.get("deployment")
    if not record:
        raise UserError(f"{run} has no deployment: run `teleop-jax deploy {run}` (train makes one by default)")
    channel = causal_channel(str(run), dt)          # checks every file of the manifest against its SHA-256
    if record["base"] == LINEAR:
        channel = linear_only(channel)
    if record["base"] == "fine-tuned":
        files = run_folder.read_files(run, {n: d for n, d in manifest["files"].items() if n.startswith(DEPLOYED_PREFIX)})
        channel = channel.replace(params={side: causal.read_params_files(DEPLOYED_PREFIX + side, files)
                                          for side in ("master", "slave")})
    return channel, record


def deployed_of_run(run, dt: float | None = None) -> Deployed:
    """The deployment recorded in a causal run folder (`deploy`)."""
    return deployment(*deployed_base(run, dt))
