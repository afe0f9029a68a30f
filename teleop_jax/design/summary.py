"""A design point in words and numbers: the summary `DesignProblem.evaluate` returns, and J for a
progress line."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .config import DesignConfig


def summarise(metrics: dict, impedance: float, loss: float, space, u, config: DesignConfig,
              steady_mismatch=None, steady_penalty: float = 0.0) -> dict:
    """Scalars for the history and report. `objective` is J (transparency only), NaN if any rollout diverged."""
    u = np.asarray(u, np.float64)
    values = np.asarray(space.to_values(jnp.asarray(u, jnp.float32)), np.float64)
    diverged = metrics["diverged"]
    n = diverged.size
    healthy = ~diverged
    contact_groups = np.array([(be > 0) or (ke > 0) for be, ke in config.problem.environments])
    contact = np.broadcast_to(contact_groups[:, None], diverged.shape)
    pos = float(np.mean(metrics["position"][healthy])) if healthy.any() else float("nan")
    frc = float(np.mean(metrics["force"][healthy & contact])) if (healthy & contact).any() else 0.0
    transparency = float(np.sum(metrics["transparency"]) / n)
    in_box = bool(np.all((u >= -1e-9) & (u <= 1 + 1e-9)))
    pass_margin = float(np.min(np.where(healthy, metrics["passivity_margin"], np.inf))) if healthy.any() else float("nan")
    decay = np.where(healthy & np.isfinite(metrics["decay_margin"]), metrics["decay_margin"], np.inf)
    decay_margin = float(np.min(decay)) if np.isfinite(decay).any() else float("inf")
    bound_margin = float(min(space.bound_margins(values).values()))
    n_div = int(diverged.sum())
    # `impedance` arrives as all the parameter-only objective terms: split off the steady-state one.
    mismatch = np.zeros(len(config.problem.environments)) if steady_mismatch is None else np.asarray(steady_mismatch)
    free = np.asarray([ke == 0 for _, ke in config.problem.environments])      # free space (`problem._free`)
    steady = float(config.objective.steady_state * np.sum(np.where(free, np.log1p(mismatch**2), 0.0)) / max(free.sum(), 1))
    impedance = impedance - steady
    steady_margin = float(config.constraints.steady_state_tolerance - np.max(mismatch[free])) if free.any() else float("inf")
    feasible = bool(n_div == 0 and pass_margin >= 0 and decay_margin >= 0 and in_box and steady_margin >= 0)
    reasons = []
    if n_div:
        reasons.append(f"{n_div}/{n} rollouts diverged")
    if n_div < n and not pass_margin >= 0:
        reasons.append(f"passivity violated (min E + tol = {pass_margin:.3g} J)")
    if decay_margin < 0:
        reasons.append(f"decay rate below the minimum by {-decay_margin:.3g} 1/s")
    if not in_box:
        reasons.append("parameters outside their bounds")
    if steady_margin < 0:
        reasons.append(f"steady-state position mismatch {np.max(mismatch[free]):.3g} (free space) above the tolerance "
                       f"{config.constraints.steady_state_tolerance:g}")
    return dict(
        loss=loss,
        objective=(transparency + impedance + steady) if n_div == 0 else float("nan"),
        transparency=transparency, impedance=impedance, steady_state=steady, position_nmse=pos, force_nmse=frc,
        steady_state_mismatch=[float(m) for m in mismatch], steady_state_margin=steady_margin,
        penalty=float(np.sum(metrics["penalty"]) / n) + steady_penalty,
        feasible=feasible, infeasible_reasons=reasons, diverged=n_div, rollouts=n,
        passivity_margin=pass_margin, decay_margin=decay_margin, bound_margin=bound_margin,
        decay_rate=float(np.min(np.where(healthy, metrics["decay_rate"], np.inf))) if healthy.any() else float("nan"),
        params={name: float(v) for name, v in zip(space.names, values)},
    )


def objective_text(objective: float) -> str:
    """J for a progress line: NaN (a diverged rollout, see `summarise`) said in words."""
    return f"{objective:9.5g}" if math.isfinite(objective) else "diverged "
