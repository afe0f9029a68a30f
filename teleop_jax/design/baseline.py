"""Gradient-free baseline: Optuna (CMA-ES or TPE) on the same loss and unit box, for a trial count,
a wall-time budget (the gradient run's, for an equal-wall-time comparison), or both.

Each trial is one forward evaluation of the whole batch of conditions (as many rollouts as one
gradient iteration, at about a third of its cost). The first trial is the start design, as for the
gradient method. Only a feasible trial can be the answer.
"""

from __future__ import annotations

import itertools
import time
from typing import Callable

import numpy as np

from ..errors import UserError
from .optimise import best_record
from .problem import DesignProblem
from .summary import objective_text


def run_baseline(problem: DesignProblem, trials: int | None, sampler: str = "cmaes", seed: int = 0,
                 progress: Callable[[str], None] | None = None, wall_budget: float | None = None) -> dict:
    """Up to `trials` trials (None: no cap); with `wall_budget` (seconds of evaluation), none starts
    after the evaluations have used it (an equal-wall-time comparison, measured rather than estimated)."""
    if trials is None and wall_budget is None:
        raise UserError("run_baseline: give a trial count, a wall budget, or both")
    try:
        import optuna
    except ImportError:  # pragma: no cover - optuna is a declared dependency of the learn extra
        raise UserError("the gradient-free baseline needs optuna (pip install 'teleop-jax[learn]')") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    progress = progress or (lambda line: None)
    space = problem.space
    start = np.clip(problem.start(), 0.0, 1.0)
    keys = [f"u{i}_{name}" for i, name in enumerate(space.names)]
    if sampler == "cmaes":
        try:
            import cmaes  # noqa: F401
        except ImportError:
            raise UserError("sampler 'cmaes' needs the cmaes package (pip install cmaes), or use sampler = 'tpe'") from None
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)   # sigma0 is deprecated in newer optuna, still honoured
            chosen = optuna.samplers.CmaEsSampler(x0=dict(zip(keys, start.tolist())), sigma0=0.2, seed=seed)
    elif sampler == "tpe":
        chosen = optuna.samplers.TPESampler(seed=seed)
    else:
        raise UserError(f"unknown sampler {sampler!r}; choose cmaes or tpe")
    study = optuna.create_study(direction="minimize", sampler=chosen)
    study.enqueue_trial(dict(zip(keys, start.tolist())))
    history, best = [], None
    wall, rollouts = 0.0, 0
    for i in itertools.count():
        if (trials is not None and i >= trials) or (wall_budget is not None and wall >= wall_budget):
            break
        trial = study.ask({k: optuna.distributions.FloatDistribution(0.0, 1.0) for k in keys})
        u = np.array([trial.params[k] for k in keys])
        t0 = time.perf_counter()
        loss, summary = problem.value(u)
        wall += time.perf_counter() - t0
        rollouts += problem.n_conditions
        study.tell(trial, loss if np.isfinite(loss) else 1e30)
        if summary["feasible"] and (best is None or summary["objective"] < best["objective"]):
            best = best_record(u, i + 1, rollouts, wall, summary)
        history.append(dict(kind=sampler, iteration=i + 1, loss=loss, objective=summary["objective"],
                            feasible=summary["feasible"], diverged=summary["diverged"],
                            passivity_margin=summary["passivity_margin"], decay_margin=summary["decay_margin"],
                            rollouts=rollouts, wall_time=wall, params=summary["params"]))
        of = "" if trials is None else f"/{trials}"
        progress(f"{sampler} trial {i + 1:4d}{of}  loss {loss:11.5g}  J {objective_text(summary['objective'])}  "
                 f"{'feasible' if summary['feasible'] else 'infeasible'}  rollouts {rollouts}  {wall:.1f}s")
    return dict(sampler=sampler, trials=len(history), history=history, best=best, rollouts=rollouts, wall_time=wall)
