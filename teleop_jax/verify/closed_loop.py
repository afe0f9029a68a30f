"""The learned channel inside the simulator: closed-loop rollouts, integral passivity, tracking.

`learned_channel(ensemble, scalers, t0_nominal, ...)` wraps an `EnsembleJax` as a
`teleop_jax.sim.LearnedChannel`. At step k the simulator hands it the last `window` rows of
(M1, N2, T_f, T_b) at its ports (oldest first, the current step last). The wrapper builds the
learner's inputs exactly as the dataset does (`data.generate.learning_arrays`): (M1, N2,
T_d = T_f − T0) with T0 the dataset's nominal delay, standardises them with the run's input
scaler, evaluates the stack, and de-standardises (N1, M2) with the run's target scaler. Rows before
t = 0 (the simulator pads them with zeros) are the loop at rest: M1 = N2 = 0 and T_d taken as the
current one (a zero T_f there would read as T_d = −T0, a delay the learners never saw).

Prophet's clock: the channel's own state counts the steps, and the window ending at step k is at
``t = t0 + k · dt`` with ``t0 = stack.t_end + dt``: the rollout continues the learner's timeline
right after its last training / validation row, the convention of `predict_stack` without times.
(With the flat trend of the `tiny` / `small` presets Prophet does not depend on t at all.)

`evaluate(...)` rolls out a batch of held-out operator inputs (forces drawn with a seed the
dataset never used) under a grid of (nominal delay, jitter, noise power) conditions, for the
learned channel and the modified wave channel, each with and without the passivity controller
(`SimConfig.passivity_control`, Hannaford–Ryu), all four with identical drives (same forces,
delay profiles and noise), and summarises each condition.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from teleop_jax.sim import LearnedChannel, SimConfig, simulate
from teleop_jax.sim.loop import Drive, Held

from .passivity import integral_passivity

RECORD = ("x_m", "x_s", "F_h", "F_e", "M1", "M2", "N1", "N2", "T_f", "E")


def learned_channel(ensemble, scalers, t0_nominal: float, dt: float, t_offset: float | None = None) -> LearnedChannel:
    """The stack as a simulator channel (physical units in and out; see the module doc)."""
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
        t = t_offset + k.astype(jnp.float64 if jax.config.jax_enable_x64 else jnp.float32) * dt
        y = ensemble(z, t) * out_scale + out_mean
        y = y.astype(dtype)
        return y[0], y[1], k + 1

    return LearnedChannel(params=(), init_state=jnp.int32(0), apply=apply, window=w)


def held_out_forces(data_config, n: int, seed: int, n_steps: int):
    """(n, n_steps) operator forces of the dataset's kinds and amplitude, from `seed` (not the
    dataset's: they were never trained on). Kinds are assigned round robin."""
    from teleop_jax.data.generate import _force, trajectory_keys

    cfg = data_config.replace(seed=int(seed), duration=n_steps * data_config.dt)
    keys = trajectory_keys(cfg, np.arange(n))
    names = cfg.kind_names()
    kinds = jnp.asarray(np.arange(n) % len(names), jnp.int32)
    return jax.lax.map(lambda a: _force(cfg, names, *a), (keys, kinds))


def condition_drive(key, force, dt, *, delay, jitter_variance, jitter_sample_time, noise_power, noise_sample_time):
    """The drive of one condition, as `signals.make_drive` draws it (one delay profile for both
    directions), but with tables of the same shape and hold for every condition (a constant delay
    or zero noise is a full table too), so that all conditions reuse one compiled rollout."""
    from teleop_jax.signals import profiles

    force = jnp.asarray(force)
    batch, n_steps = force.shape
    delay_keys, _, noise_keys = (jax.random.split(k, batch) for k in jax.random.split(key, 3))
    j_hold = max(1, int(round(jitter_sample_time / dt)))
    n_hold = max(1, int(round(noise_sample_time / dt)))
    n_j, n_n = -(-n_steps // j_hold), -(-n_steps // n_hold)
    if jitter_variance > 0:
        delays = jax.vmap(lambda k: profiles.jitter_delay(k, delay, jitter_variance, jitter_sample_time, dt,
                                                          n_steps).values)(delay_keys)
    else:
        delays = jnp.full((batch, n_j), max(delay, dt))
    if noise_power > 0:
        noise = jax.vmap(lambda k: profiles.band_limited_noise(k, noise_power, noise_sample_time, dt,
                                                               n_steps).values)(noise_keys)
    else:
        noise = jnp.zeros((batch, n_n, 2))
    f32 = lambda a: jnp.asarray(a, jnp.float32)      # one dtype (no weak types) for every condition
    held = Held(f32(delays), j_hold)
    return Drive(f32(force), held, held, Held(f32(noise), n_hold))


def _rms(a, b, ok):
    """Per-rollout RMS of a − b over the finite samples; NaN for rollouts that diverged."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    fin = np.isfinite(d)
    with np.errstate(invalid="ignore"):
        r = np.sqrt(np.where(fin, d * d, 0).sum(1) / np.maximum(fin.sum(1), 1))
    return np.where(ok, r, np.nan)


def _nanmean(x):
    x = np.asarray(x, np.float64)
    return float(np.mean(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def _nanmax(x):
    x = np.asarray(x, np.float64)
    return float(np.max(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def summarise(records, status, tolerance: float = 1e-9) -> dict:
    """Per-condition numbers of one channel's batch of rollouts."""
    status = np.asarray(status)
    ip = integral_passivity(records["E"], status, tolerance)
    ok = status < 0
    min_e = np.asarray(ip["min_energy"], np.float64)
    pos = _rms(records["x_m"], records["x_s"], ok)
    force = _rms(records["F_h"], records["F_e"], ok)
    loose = integral_passivity(records["E"], status, 1e-3)
    return {"n": int(status.size), "share_passive": float(ip["share_passive"]),
            "share_passive_within_1mJ": float(loose["share_passive"]),
            "min_energy": {"min": float(np.min(min_e)), "median": float(np.median(min_e))},
            "share_diverged": float(np.mean(~ok)),
            "position_rms": {"mean": _nanmean(pos), "max": _nanmax(pos)},
            "force_rms": {"mean": _nanmean(force), "max": _nanmax(force)},
            "_min_energy": min_e, "_status": status}


def default_grid(data_config, quick: bool):
    """(nominal delay, jitter variance, noise power) conditions around the training conditions."""
    t0, jv, npow = data_config.delay, data_config.jitter_variance, data_config.noise_power
    if quick:
        return [dict(delay=t0, jitter_variance=0.0, noise_power=0.0),
                dict(delay=t0, jitter_variance=jv, noise_power=npow)]
    return [dict(delay=t0, jitter_variance=0.0, noise_power=0.0),
            dict(delay=t0, jitter_variance=jv, noise_power=npow),
            dict(delay=2 * t0, jitter_variance=jv, noise_power=npow),
            dict(delay=t0, jitter_variance=jv, noise_power=10 * npow if npow > 0 else 1.0)]


def evaluate(ensemble, scalers, data_config, params, *, n_rollouts: int, duration: float, seed: int,
             grid=None, quick: bool = False, progress=None) -> dict:
    """Closed-loop rollouts per condition for {learned, modified-wave} × {no PC, PC}.

    Returns {"conditions": [...], "worst": {...} (records of the worst learned rollout), "seconds"}.
    """
    say = progress or (lambda m: None)
    dt = float(data_config.dt)
    if abs(data_config.sample_time - dt) > 1e-15:
        raise ValueError(f"the dataset was decimated (sample time {data_config.sample_time} s, dt {dt} s); the "
                         "learned channel sees one row per simulator step, so closed-loop checks need decimate = 1")
    n_steps = int(round(duration / dt))
    grid = grid or default_grid(data_config, quick)
    max_delay = max(float(data_config.max_delay), max(g["delay"] for g in grid) + 6 * np.sqrt(
        max(g["jitter_variance"] for g in grid)) + 0.05)
    force_seed = int(data_config.seed) + 10_000 + int(seed)
    force = held_out_forces(data_config, n_rollouts, force_seed, n_steps)
    channel = learned_channel(ensemble, scalers, float(data_config.delay), dt)
    out, worst = [], None
    start = time.perf_counter()
    for ci, cond in enumerate(grid):
        key = jax.random.fold_in(jax.random.PRNGKey(force_seed), ci)
        drive = condition_drive(key, force, dt, jitter_sample_time=data_config.jitter_sample_time,
                                noise_sample_time=data_config.noise_sample_time, **cond)
        row = {"condition": dict(cond), "channels": {}}
        recs = {}
        for name in ("learned", "modified-wave"):
            for pc in (False, True):
                label = f"{name}{'+pc' if pc else ''}"
                say(f"closed loop {label}: condition {ci + 1}/{len(grid)} {cond}")
                cfg = SimConfig(n_steps=n_steps, dt=dt, max_delay=max_delay, channel=name,
                                noise_mode=data_config.noise_mode, record=RECORD, passivity_control=pc)
                t1 = time.perf_counter()
                r, s = simulate(params, drive, cfg, channel if name == "learned" else None)
                r = {k: np.asarray(v) for k, v in r.items()}
                s = np.asarray(s)
                summary = summarise(r, s)
                summary["seconds"] = time.perf_counter() - t1
                recs[label] = (r, s, summary)
                row["channels"][label] = {k: v for k, v in summary.items() if not k.startswith("_")}
        for name in ("learned", "modified-wave"):
            a, b = row["channels"][name], row["channels"][f"{name}+pc"]
            row.setdefault("pc_effect", {})[name] = {
                "share_passive_gain": b["share_passive"] - a["share_passive"],
                "share_passive_within_1mJ_gain": b["share_passive_within_1mJ"] - a["share_passive_within_1mJ"],
                "position_rms_cost": b["position_rms"]["mean"] - a["position_rms"]["mean"],
                "force_rms_cost": b["force_rms"]["mean"] - a["force_rms"]["mean"],
                "min_energy_gain": b["min_energy"]["min"] - a["min_energy"]["min"],
                "share_diverged_change": b["share_diverged"] - a["share_diverged"]}
        # worst learned rollout (no PC): diverged first, then the lowest minimum energy
        _, s, summ = recs["learned"]
        score = np.where(s >= 0, -np.inf, summ["_min_energy"])
        i = int(np.argmin(score))
        cand = {"condition": dict(cond), "index": i, "min_energy": float(summ["_min_energy"][i]),
                "status": int(s[i]), "records": {lab: {k: v[i] for k, v in recs[lab][0].items()} for lab in recs},
                "t": np.arange(n_steps) * dt}
        if worst is None or (cand["status"] >= 0 and worst["status"] < 0) or (
                (cand["status"] >= 0) == (worst["status"] >= 0) and cand["min_energy"] < worst["min_energy"]):
            worst = cand
        out.append(row)
    free_space = all(float(getattr(params, n)) == 0 for n in ("env_stiffness", "env_damping", "operator_damping",
                                                               "operator_stiffness"))
    return {"conditions": out, "worst": worst, "free_space": free_space, "seconds": time.perf_counter() - start,
            "n_rollouts": int(n_rollouts), "duration_s": float(duration), "force_seed": force_seed,
            "t_offset": ensemble.t_end + dt}
