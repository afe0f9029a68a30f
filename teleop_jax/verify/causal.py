"""Offline evidence about a network-causal run (the closed loop is `closed_loop.py`, shared).

* `equivalence`: the channel run inside the simulator against the trained sides' sequence
  functions on what the loop recorded (replayed through the lines): the loop applies the function
  the training scored, to float rounding.
* `paper_metrics`: the paper's Algorithm 6 (sampled Lipschitz estimate, a lower bound; the
  "passivity ratio", sample-wise non-expansiveness, not passivity) on the map from both sides'
  test columns to the combined residuals — the meta-learner's place in the paper's recipe.
* `jacobians`: σ_max of the Jacobian of each side's streaming residual at step k with respect to
  its last `horizon` feature rows and its own port sample (started from rest `horizon` steps
  before), by power iteration at test steps: a lower bound on the Lipschitz constant of the
  streaming operator over that horizon. Trees contribute zero (piecewise constant).
* `latency`: one channel step for one trajectory (the 1 kHz budget), jitted, wall-clock.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..evaluate import build_drive, sim_config_of
from ..sim import AGE_SIGNALS, RECEIVED_SIGNALS, SIGNALS, simulate
from ..sim import received as feat
from ..sim.realtime import Stepper
from . import report as paper_report
from .closed_loop import markdown as closed_loop_markdown
from .lipschitz import jacobian_spectral_norms


def equivalence(channel, force, params, setup, condition) -> dict:
    """Closed loop vs the offline sequence functions on the recorded signals (a few rollouts)."""
    drive = build_drive(force, [condition], setup)
    config = sim_config_of(setup, [condition], drive, record=SIGNALS + RECEIVED_SIGNALS + AGE_SIGNALS)
    r, status = simulate(params.replace(**condition.plant()), drive, config, channel)
    rec = {k: np.asarray(v) for k, v in r.items()}
    ok = np.asarray(status) < 0
    b = float(params.b)
    # the lines as each side read them: at the delays, or on a packet network at the ages held
    # (on an interpolated line age_f, age_b are T_f, T_b)
    n2_rx, w_rx = feat.replay(rec["M1"], rec["N2"], rec["age_f"], rec["age_b"], b=b, nominal=channel.nominal,
                              dt=setup.dt, config=config)
    f = feat.from_received(rec["M1"], rec["N2"], n2_rx, w_rx, rec["age_f"], rec["age_b"], b=b,
                           nominal=channel.nominal, dt=setup.dt)
    t0 = jnp.full((rec["M1"].shape[0],), channel.t_offset)
    r_m, r_s = channel.residuals(f["u_master"], rec["M1"], f["u_slave"], rec["N2"], t0, setup.dt)
    out = {}
    for name, offline, loop in (("N1", f["a_master"] + r_m, rec["N1"]), ("M2", f["a_slave"] + r_s, rec["M2"])):
        gap = np.abs(np.asarray(offline) - loop)[ok]
        out[name] = {"max_abs_diff": float(gap.max()) if gap.size else None,
                     "max_abs_value": float(np.abs(loop[ok]).max()) if gap.size else None}
    out["rollouts"] = int(ok.sum())
    return out


def _columns(channel, data, traj):
    cols = {}
    for name in feat.SIDES:
        side, params, sd = getattr(channel, name), channel.params[name], data.sides[name]
        cols[name] = side.sequence(params, jnp.asarray(sd.U[traj]), jnp.asarray(sd.local[traj]),
                                   jnp.asarray(data.t0[traj]), data.dt, columns=True)
    return cols


def paper_metrics(channel, data, key, n_pairs: int) -> dict:
    traj = np.unique(data.test_steps[:, 0])
    where = {t: i for i, t in enumerate(traj)}
    rows = np.array([where[t] for t in data.test_steps[:, 0]])
    cols = _columns(channel, data, traj)
    feats = np.concatenate([np.asarray(cols[n])[rows, data.test_steps[:, 1]] for n in feat.SIDES], axis=1)
    # the sides may keep different members (the loop's channel drops those its combination ignores)
    width = np.asarray(cols["master"]).shape[-1]

    def combined(x):
        x = jnp.asarray(x, jnp.float32)
        return jnp.stack([channel.master.combine(channel.params["master"], x[:, :width]),
                          channel.slave.combine(channel.params["slave"], x[:, width:])], axis=1)

    out = paper_report.paper_metrics(combined, feats, key, n_pairs)
    out["inputs"] = "both sides' test columns (standardised): " + "; ".join(
        f"{name}: " + ", ".join(["local", "linear"] + [m.name for m in getattr(channel, name).members])
        for name in feat.SIDES)
    return out


def jacobians(channel, data, key, n_points: int, horizon: int = 64, n_iter: int = 40) -> dict:
    rng = np.random.default_rng(0)
    steps = data.test_steps[data.test_steps[:, 1] >= horizon]
    pick = steps[np.sort(rng.choice(len(steps), min(n_points, len(steps)), replace=False))]
    out = {}
    for name in feat.SIDES:
        side, params, sd = getattr(channel, name), channel.params[name], data.sides[name]
        idx = pick[:, 1][:, None] - horizon + 1 + np.arange(horizon)[None]
        U = jnp.asarray(sd.U[pick[:, 0][:, None], idx])                        # (P, horizon, 5)
        L = jnp.asarray(sd.local[pick[:, 0][:, None], idx])                    # (P, horizon)
        x = jnp.concatenate([U, L[..., None]], axis=-1)

        def last_residual(z, _side=side, _params=params):
            r = _side.sequence(_params, z[None, :, :-1], z[None, :, -1], jnp.zeros((1,)), data.dt)
            return r[0, -1] / _params["out_scale"]                            # standardised

        norms = np.asarray(jacobian_spectral_norms(last_residual, x, jax.random.fold_in(key, len(out)), n_iter))
        out[name] = {"kind": f"σ_max of ∂r(k)/∂[u, own port](k−{horizon - 1}..k), standardised residual per raw "
                             "input unit; a lower bound on the Lipschitz constant of the streaming operator",
                     "sigma_max": paper_report.distribution(norms)}
    return out


def latency(channel, params, config, n_calls: int = 500) -> dict:
    """One loop step (the channel's outputs, the implicit solve, the update) for one trajectory, as a
    controller calls it (`sim.realtime.Stepper`), on the cores this process may use."""
    stepper = Stepper(dataclasses.replace(config, record=("N1", "M2")), params, channel)
    one = jnp.ones((1,), config.dtype)
    inputs = (10.0 * one, 0.1 * one, 0.1 * one, jnp.zeros((1, 2), config.dtype))
    state = stepper.init()
    state, y = stepper(state, 5, *inputs)
    jax.block_until_ready(y)
    times = np.empty(n_calls)
    for i in range(n_calls):
        t = time.perf_counter()
        state, y = stepper(state, 6 + i, *inputs)
        jax.block_until_ready(y)
        times[i] = time.perf_counter() - t
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"p50_us": 1e6 * float(np.percentile(times, 50)), "p99_us": 1e6 * float(np.percentile(times, 99)),
            "n_calls": int(n_calls), "cores": cores,
            "note": f"one loop step with the learned channel, batch 1, jitted (sim.realtime.Stepper), dispatch "
                    f"included, host CPU, {cores} core(s); a process started on one core is faster "
                    "(sim.realtime.use_one_core, benchmarks/verify.py)"}


def markdown(r: dict) -> list[str]:
    f = paper_report._f
    lines = ["## Offline evidence (network-causal run)", ""]
    eq = r["equivalence"]
    lines += [f"**The loop runs the trained function.** {eq['rollouts']} held-out closed-loop rollouts replayed "
              "offline through the lines and the trained sides' sequence functions: max |offline − loop| "
              + ", ".join(f"{k} {f(v['max_abs_diff'], '.3g')} (of values up to {f(v['max_abs_value'], '.3g')})"
                          for k, v in eq.items() if isinstance(v, dict)) + ".", ""]
    p = r["paper_metrics"]
    L = p["lipschitz_estimate"]
    lines += ["**The paper's metrics** (Algorithm 6) on the combination of both sides' test columns "
              f"({p['inputs']}): Avg. Lipschitz (sampled, a **lower bound**) {f(L['avg'])} (N1 {f(L['N1'])}, "
              f"M2 {f(L['M2'])}); passivity ratio {100 * p['passivity_ratio']['value']:.1f} % — sample-wise "
              "non-expansiveness, **not** passivity (the closed-loop energy below is).", ""]
    lines += ["| side | Jacobian σ_max: p50 | p95 | max | what |", "|---|---|---|---|---|"]
    for side, v in r["jacobians"].items():
        d = v["sigma_max"]
        lines.append(f"| {side} | {f(d['p50'])} | {f(d['p95'])} | {f(d['max'])} | {v['kind']} |")
    lat = r["latency"]
    lines += ["", f"**Latency** of one loop step with the learned channel, one trajectory: p50 {lat['p50_us']:.0f} µs, "
                  f"p99 {lat['p99_us']:.0f} µs over {lat['n_calls']} calls ({lat['note']}; the 1 kHz budget is "
                  "1000 µs, the target 200 µs)."]
    return lines


def _trust_line(trust) -> str:
    if trust is None:           # a verify.json written before the setting
        return ""
    if not trust:
        return "The learned residual is trusted at every lateness."
    return (f"The learned residual is trusted up to {trust[0]:g} standard deviations of the training lateness above "
            f"its mean, fading to none at {trust[1]:g}.")


def report_markdown(result: dict, figure_names: dict | None = None) -> str:
    """verify.md of a network-causal run's verification result (`figure_names` as `report.markdown`)."""
    r = result
    lines = [f"# Verification of run `{r['run']}` (network-causal recipe)", "",
             f"Dataset `{r['dataset']}`; {'quick' if r['quick'] else 'full'} mode, seed {r['seed']}, "
             f"{r['seconds']:.1f} s. {_trust_line(r.get('trust'))}", ""]
    lines += markdown(r) + [""] + closed_loop_markdown(r["closed_loop"], figure_names=figure_names or {}) + [""]
    return "\n".join(lines)
