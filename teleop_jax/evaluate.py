"""One evaluation of channels on conditions: what `sweep`, `verify` and the demo all run.

A `Condition` is a nominal delay, a jitter variance, a noise power and a plant (environment and
operator impedance). `evaluate(channels, conditions, force, params, setup)` rolls every channel
out under every condition on the same operator inputs with the same random draws — one drive
builder (`build_drive`, common random numbers: conditions differ only by how far the draws are
scaled, channels not at all) — and summarises each (channel, condition) with one summary
(`summarise`). Nothing is recorded: the simulator tallies the statistics at every step
(`sim.simulate_tally`), so 1 024 rollouts of a minute cost no memory for their signals.
`records_of` re-simulates chosen rollouts with their signals, for figures.

The definitions, made here and nowhere else:

* **Tracking RMS** (position x_m − x_s [m], force F_h − F_e [N]): the root mean square over every
  step of every healthy rollout of the condition, pooled. It is the RMS of the error signal of
  the whole batch, so a long excursion weighs by its duration, not by the rollout it happens in.
  Diverged rollouts are not averaged in; their share is reported on its own.
  `*_rms_worst` is the largest per-rollout RMS.
* **Passive**: a rollout whose channel energy E(t) = ∫₀ᵗ (M1·N1 − M2·N2) dτ stays ≥ −τ at every
  step, with τ = 1e-6 · max(1 J, max_t |E(t)|), about eight float32 rounding units of the
  running integral: the simulator's E and the passivity controller's port energies are
  compensated sums (`sim.rounding`), whose rounding stays at a few units whatever the number of
  steps, so a dip below τ is generated energy, not rounding. A diverged rollout is not passive.
  `share_passive` counts over all rollouts.
* **min E** (`min_energy_J`, `median_min_energy_J`): the minimum over t of E(t), E(0) = 0
  included, so it is <= 0: 0 when the channel never gave back more energy than it had absorbed,
  else the most energy it generated (over the rollouts: the worst, the median). The simulator
  records E after each step; without E(0) the minimum of a passive rollout is its first step's
  absorbed energy, set by the first noise draw: the same number for every input and channel.
* **Delays**: a constant delay is used as given (0 s is an algebraic feedthrough); a jittered one
  is the paper's ``T = max(T0 + T_d, dt)``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .signals import held_drive, trajectory_draw_keys
from .sim import PARAM_NAMES, Drive, Params, SimConfig, Tally, simulate, simulate_tally

PLANT = ("env_damping", "env_stiffness", "operator_damping", "operator_stiffness")
PASSIVE_RELATIVE = 1e-6   # τ = PASSIVE_RELATIVE · max(1 J, max_t |E|)


@dataclasses.dataclass(frozen=True)
class Condition:
    """What differs between conditions: the network and the plant around the loop."""

    delay: float                      # nominal one-way delay T0 [s], both directions
    jitter_variance: float = 0.0      # [s²], the paper's held Gaussian jitter
    noise_power: float = 0.0          # band-limited noise power on M1 and N2
    env_damping: float = 0.0          # B_e [N·s/m]
    env_stiffness: float = 0.0        # K_e [N/m]
    operator_damping: float = 0.0     # B_h [N·s/m]
    operator_stiffness: float = 0.0   # K_h [N/m]
    name: str = ""                    # a label for reports ("training disturbance", ...)
    noise_ports: tuple = (1.0, 1.0)   # scale of the noise on (M1, N2): (1, 0) leaves N2 clean
    gains: tuple = ()                 # (name, value) pairs replacing loop gains (`Params` fields): a design's
    # A packet network (`sim.packets.PacketNetwork`: send period and loss model, on this condition's
    # delays); None: the interpolated delay lines.
    network: object = None

    def __post_init__(self):
        ports = tuple(float(x) for x in self.noise_ports)
        if len(ports) != 2 or not all(math.isfinite(x) and x >= 0 for x in ports):
            raise ValueError(f"noise_ports must be two finite scales >= 0 for (M1, N2), got {self.noise_ports!r}")
        object.__setattr__(self, "noise_ports", ports)
        gains = tuple((str(k), float(v)) for k, v in dict(self.gains).items())
        bad = [k for k, v in gains if k not in PARAM_NAMES or k in PLANT or not math.isfinite(v)]
        if bad:
            raise ValueError(f"gains must be finite values of loop parameters other than {PLANT}, got {bad}")
        object.__setattr__(self, "gains", gains)

    def ideal(self) -> "Condition":
        """This condition's ideal network: its nominal delay, no jitter, no noise, no packets, its plant."""
        return dataclasses.replace(self, jitter_variance=0.0, noise_power=0.0, network=None,
                                   name=f"{self.name}, ideal network" if self.name else "ideal network")

    def plant(self) -> dict:
        """What this condition replaces in the loop's parameters: the environment, the operator and
        any `gains`."""
        return {**{k: float(getattr(self, k)) for k in PLANT}, **dict(self.gains)}

    def describe(self) -> str:
        parts = [f"T0 {self.delay:g} s", f"jitter var {self.jitter_variance:g} s²", f"noise power {self.noise_power:g}"]
        if self.noise_ports != (1.0, 1.0):
            parts.append("noise on M1 × {:g}, on N2 × {:g}".format(*self.noise_ports))
        parts += [f"{k} {float(getattr(self, k)):g}" for k in PLANT if getattr(self, k)]
        if self.gains:
            parts.append("gains " + " ".join(f"{k}={v:.4g}" for k, v in self.gains))
        if self.network is not None:
            parts.append(self.network.describe())
        return (f"{self.name}: " if self.name else "") + ", ".join(parts)

    def as_dict(self) -> dict:
        out = dataclasses.asdict(dataclasses.replace(self, network=None))
        out["network"] = None if self.network is None else self.network.describe()
        return out


@dataclasses.dataclass(frozen=True)
class Setup:
    """What every condition and channel share: horizon, step, disturbance timing, draws, dtype."""

    duration: float
    dt: float = 1e-3
    jitter_sample_time: float = 2.0
    noise_sample_time: float = 0.1
    noise_mode: str = "in_loop"
    seed: int = 0                     # of the delay and noise draws
    dtype: str = "float32"            # of the drive and the simulation
    independent_directions: bool = False   # one jitter profile per direction (else both share one)

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def max_delay(self, conditions: Sequence[Condition]) -> float:
        """A delay-line capacity for the conditions: nominal delay + 6.5 σ of jitter (a draw beyond
        it has probability 1e-10; `check_drive` refuses one), with a step to spare."""
        return max(c.delay + 6.5 * math.sqrt(c.jitter_variance) for c in conditions) + 2 * self.dt

    def sim_config(self, conditions: Sequence[Condition], **kw) -> SimConfig:
        return SimConfig(n_steps=self.n_steps, dt=self.dt, max_delay=self.max_delay(conditions),
                         noise_mode=self.noise_mode, dtype=self.dtype, divergence_threshold=1e6, **kw)


LOSS_DRAWS = 13     # the packet loss draws' key: `fold_in` of the drive's


def build_drive(force, conditions: Sequence[Condition], setup: Setup, *, key=None, keys=None,
                delay_profile=None) -> Drive:
    """The one drive builder: operator forces (B, N) under each condition, conditions × inputs on
    the batch axis (condition-major), every condition with the same draws (common random numbers),
    scaled by its own variance and power, on its packet network if it has one. Generation, design,
    fine-tuning, `verify`, sweeps and `teleop-jax simulate` all build their drives here.

    It lives here, not in `teleop_jax.conditions`, because `Condition` and `Setup` (the
    description of a disturbance) are defined here and this floor is below every caller: the
    datasets (`data.generate`) included, which `conditions` itself imports.

    The draws come from `key` (default ``PRNGKey(setup.seed)``; `signals.trajectory_draw_keys`),
    or from per-trajectory keys `keys` (B, 3) (forward delay, backward delay, noise), with which a
    trajectory's draws depend on its own key only, not on its batch (a dataset's). The packet loss
    draws are from ``fold_in(key, LOSS_DRAWS)``. The conditions must all have a network or all none
    (`evaluate` groups them so). A `delay_profile` (B, N) of per-step delays (a user's file) takes
    the place of every condition's nominal delay, its jitter held on top. The tables are
    `setup.dtype`."""
    key = jax.random.PRNGKey(setup.seed) if key is None else key
    force = jnp.asarray(force)
    keys = trajectory_draw_keys(key, force.shape[0]) if keys is None else keys

    def drive_of(c: Condition) -> Drive:
        delay = c.delay if delay_profile is None else jnp.asarray(delay_profile)
        drive = held_drive(keys, force, setup.dt, delay=delay, jitter_variance=c.jitter_variance,
                           jitter_sample_time=setup.jitter_sample_time, noise_power=c.noise_power,
                           noise_sample_time=setup.noise_sample_time,
                           independent_directions=setup.independent_directions, full_tables=True)
        if c.noise_ports != (1.0, 1.0):
            drive = drive.replace(noise=drive.noise.replace(values=drive.noise.values
                                                            * jnp.asarray(c.noise_ports)[None, None]))
        if c.network is not None:
            drive = c.network.apply(jax.random.fold_in(key, LOSS_DRAWS), drive, setup.dt)
        return drive

    if len({c.network is None for c in conditions}) > 1:
        raise ValueError("build_drive: give conditions that all have a packet network, or none")

    drives = [drive_of(c) for c in conditions]
    cast = lambda a: jnp.asarray(a, setup.dtype)       # one dtype (no weak types) for every condition
    return jax.tree.map(lambda *a: cast(jnp.concatenate(a)), *drives)


def ideal_and_disturbed(force, condition: Condition, setup: Setup, *, key=None, keys=None) -> tuple[Drive, Drive]:
    """`build_drive` of `condition` and of its ideal network (`Condition.ideal`: the same force,
    nominal delay, no noise, tables of the same shapes): what a dataset and fine-tuning learn from."""
    ideal = build_drive(force, [condition.ideal()], setup, key=key, keys=keys)
    return ideal, build_drive(force, [condition], setup, key=key, keys=keys)


def passive_tolerance(max_abs_energy):
    return PASSIVE_RELATIVE * np.maximum(1.0, max_abs_energy)


def summarise(tally, status) -> dict:
    """The summary of one (channel, condition): see the module doc for the definitions.
    Per-rollout arrays (keys starting with '_') are kept for choosing rollouts to show."""
    status = np.asarray(status)
    t = jax.tree.map(lambda a: np.asarray(a, np.float64), tally)
    ok = status < 0
    steps = np.maximum(t.steps, 1)
    per_rollout_pos = np.sqrt(t.position_sq / steps)
    per_rollout_force = np.sqrt(t.force_sq / steps)
    pooled = lambda total: float(np.sqrt(total[ok].sum() / t.steps[ok].sum())) if ok.any() else float("nan")
    worst = lambda per: float(per[ok].max()) if ok.any() else float("nan")
    min_energy = t.min_energy
    tolerance = passive_tolerance(np.maximum(np.abs(t.max_energy), np.abs(t.min_energy)))
    passive = ok & (min_energy >= -tolerance)
    from_zero = np.minimum(min_energy, 0.0)                 # E(0) = 0 counts (module doc: "min E")
    return {"n": int(status.size),
            "position_rms_m": pooled(t.position_sq), "position_rms_worst_m": worst(per_rollout_pos),
            "force_rms_N": pooled(t.force_sq), "force_rms_worst_N": worst(per_rollout_force),
            "min_energy_J": float(np.min(from_zero)), "median_min_energy_J": float(np.median(from_zero)),
            "share_passive": float(np.mean(passive)), "share_diverged": float(np.mean(~ok)),
            "_min_energy": min_energy, "_status": status, "_position_rms": per_rollout_pos,
            "_position_sq": t.position_sq, "_force_sq": t.force_sq, "_steps": t.steps}


def tally_of(records):
    """`sim.Tally` of recorded rollouts (B, N) of x_m, x_s, F_h, F_e and E: the statistics
    `sim.tally_rollout` accumulates, over the healthy steps (records are NaN after divergence), for
    `summarise`."""
    r = {k: np.asarray(v, np.float64) for k, v in records.items()}
    ok = np.isfinite(r["E"])
    total = lambda x: np.where(ok, x, 0.0).sum(axis=1)
    energy = np.where(ok, r["E"], np.nan)
    last = np.where(ok.any(axis=1), ok.shape[1] - 1 - np.argmax(ok[:, ::-1], axis=1), 0)
    final = np.where(ok.any(axis=1), r["E"][np.arange(ok.shape[0]), last], 0.0)
    with np.errstate(all="ignore"):
        return Tally(ok.sum(axis=1), total((r["x_m"] - r["x_s"]) ** 2), total((r["F_h"] - r["F_e"]) ** 2),
                     np.where(ok.any(axis=1), np.nanmin(energy, axis=1), np.inf),
                     np.where(ok.any(axis=1), np.nanmax(energy, axis=1), -np.inf), final)


def public(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if not k.startswith("_")}


def worst_rollout(summary: dict) -> int:
    """The rollout to show for a (channel, condition): the first diverged one, else the one whose
    energy went lowest."""
    status, min_energy = summary["_status"], summary["_min_energy"]
    return int(np.argmin(np.where(status >= 0, -np.inf, min_energy)))


def sim_config_of(setup: Setup, conditions: Sequence[Condition], drive: Drive, **kw) -> SimConfig:
    """`setup.sim_config` with lines long enough for the oldest sample a packet network leaves a side
    holding in `drive`, rounded up to a whole buffer (so that few distinct programs are compiled)."""
    config = setup.sim_config(conditions, **kw)
    if drive.packets is None:
        return config
    oldest = max(float(jnp.max(drive.packets.age_forward)), float(jnp.max(drive.packets.age_backward))) * setup.dt
    if oldest <= config.max_delay:
        return config
    from .sim.delay import buffer_length

    return dataclasses.replace(config, max_delay=(buffer_length(oldest, setup.dt) - 2) * setup.dt)


def _groups(conditions: Sequence[Condition], n_inputs: int, n_steps: int, max_samples: int):
    """Indices of conditions that share a plant and a line (interpolated or packets, with noise or
    without, the nominal delay: a deployment picks its channel by the line, `deploy.Deployed`), in
    chunks of at most `max_samples` steps in all. Every condition has its own draws whatever its
    chunk (`build_drive`), so the grouping changes no rollout."""
    by_plant: dict = {}
    for i, c in enumerate(conditions):
        noisy = c.noise_power > 0 and any(p > 0 for p in c.noise_ports)
        by_plant.setdefault((tuple(c.plant().items()), c.network is None, noisy, c.delay), []).append(i)
    per_chunk = max(1, max_samples // max(1, n_inputs * n_steps))
    for indices in by_plant.values():
        for start in range(0, len(indices), per_chunk):
            yield indices[start:start + per_chunk]


def evaluate(channels: Mapping[str, object], conditions: Sequence[Condition], force, params: Params, setup: Setup,
             *, progress: Callable[[str], None] | None = None, max_samples: int = 1 << 27) -> list[dict]:
    """Every channel under every condition on the operator inputs `force` (B, n_steps).

    Returns one row per (channel, condition), condition-major within each channel: the condition's
    fields, ``channel``, the summary and ``seconds``; per-rollout arrays under '_' keys."""
    force = jnp.asarray(force, jnp.float32)
    if force.ndim != 2 or force.shape[1] != setup.n_steps:
        raise ValueError(f"force must be (inputs, {setup.n_steps}) for {setup.duration:g} s at dt {setup.dt:g}, "
                         f"got {tuple(force.shape)}")
    say = progress or (lambda message: None)
    n_inputs = force.shape[0]
    rows: dict[tuple, dict] = {}
    for label, channel in channels.items():
        for indices in _groups(conditions, n_inputs, setup.n_steps, max_samples):
            chunk = [conditions[i] for i in indices]
            say(f"{label}: {len(chunk)} condition(s) × {n_inputs} rollouts of {setup.duration:g} s "
                f"({chunk[0].describe() if len(chunk) == 1 else 'plant ' + str(chunk[0].plant())})")
            start = time.perf_counter()
            drive = build_drive(force, chunk, setup)
            config = sim_config_of(setup, conditions, drive, chunk=getattr(channel, "group", 0))
            tally, status = simulate_tally(params.replace(**chunk[0].plant()), drive, config, channel)
            jax.block_until_ready(status)
            seconds = time.perf_counter() - start
            fallback = getattr(channel, "fallback_of", lambda *_: None)(params.replace(**chunk[0].plant()), drive)
            note = {} if fallback is None else {"fallback": fallback[2], "fallback_to": fallback[1]}
            for j, i in enumerate(indices):
                part = slice(j * n_inputs, (j + 1) * n_inputs)
                summary = summarise(jax.tree.map(lambda a: a[part], tally), status[part])
                rows[(label, i)] = dict(conditions[i].as_dict(), channel=label, **summary,
                                        seconds=seconds / len(indices), **note)
    return [rows[(label, i)] for label in channels for i in range(len(conditions))]


def records_of(channels: Mapping[str, object], condition: Condition, force, params: Params, setup: Setup,
               indices: Sequence[int],
               record=("t", "x_m", "x_s", "F_h", "F_e", "M1", "M2", "N1", "N2", "T_f", "E")) -> dict:
    """The signals of rollouts `indices` of `evaluate`'s batch for one condition, for each channel:
    {label: (records as numpy, status)}, on the very drives `evaluate` used (a rollout's draws
    depend on its place in the batch, so the whole batch's drive is built and the rows taken)."""
    drive = build_drive(jnp.asarray(force, jnp.float32), [condition], setup)
    config = sim_config_of(setup, [condition], drive, record=record)
    rows = jnp.asarray(np.asarray(indices, np.int64))
    drive = jax.tree.map(lambda a: a[rows], drive)
    params = params.replace(**condition.plant())
    out = {}
    for label, channel in channels.items():
        r, status = simulate(params, drive, config, channel)
        out[label] = ({k: np.asarray(v) for k, v in r.items()}, np.asarray(status))
    return out
