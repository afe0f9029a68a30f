"""Before / after comparison of designs: objective, constraint margins, and response rollouts."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import registry
from ..evaluate import Condition, Setup, build_drive
from ..signals import forces as force_lib
from ..sim import Params, SimConfig, simulate
from .problem import DesignProblem


def evaluate_params(problem: DesignProblem, params: Params) -> dict:
    """Score any full parameter set (e.g. a loaded preset) on the problem: its designed entries are
    read off `params`, the plant comes from the problem's preset."""
    u = problem.space.to_unit(problem.space.values_of(params))
    loss, summary = problem.value(u)
    return summary


def responses(problem: DesignProblem, designs: dict[str, Params], duration: float | None = None) -> dict:
    """Step and sine responses (free space and the stiffest contact of the problem) of each design.

    Returns {scenario: {design: {t, x_m, x_s, F_h, F_e, status}}} with numpy arrays.
    """
    p = problem.config.problem
    duration = duration or max(p.duration, 4.0)
    n = int(round(duration / p.dt))
    t = jnp.arange(n) * p.dt
    contact = max(p.environments, key=lambda e: (e[1], e[0]))
    envs = {"free space": (0.0, 0.0)}
    if contact[0] > 0 or contact[1] > 0:
        envs[f"contact B_e={contact[0]:g}, K_e={contact[1]:g}"] = contact
    inputs = {"step": force_lib.step(t, p.force_amplitude, 0.5),
              "sine": force_lib.sine(t, p.force_amplitude, 0.5)}
    config = SimConfig(n_steps=n, dt=p.dt, max_delay=p.max_delay,
                       record=("t", "x_m", "x_s", "F_h", "F_e"), dtype=p.dtype)
    ideal = [Condition(delay=p.delays[0])]        # the first nominal delay, no jitter, no noise
    setup = Setup(duration=n * p.dt, dt=p.dt, dtype=p.dtype)
    channel = registry.make(p.channel)
    out = {}
    for env_name, (be, ke) in envs.items():
        for input_name, force in inputs.items():
            scenario = f"{input_name}, {env_name}"
            out[scenario] = {}
            drive = build_drive(force[None], ideal, setup)
            for name, params in designs.items():
                rec, status = simulate(params.replace(env_damping=be, env_stiffness=ke), drive, config, channel)
                out[scenario][name] = {k: np.asarray(v if k == "t" else v[0]) for k, v in rec.items()}
                out[scenario][name]["status"] = int(status[0])
    return out
