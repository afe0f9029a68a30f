"""The two learning recipes as values: what `train`, `tune`, `verify` and `paper` do differently.

A `Recipe` holds the functions of one recipe (train a run folder; verify it; its test-split
predictions for the paper's figures; the Optuna objective of one of its learners; its training
and inference times for Table 3) and its labels. `named(name)` is the one lookup from a word (the
CLI's ``--recipe``), `of_run(run)` from a run folder's manifest; nothing else asks which recipe
it is. ``causal`` (`recipes/causal.py`): the network-causal channel, an exact wave law plus learned
residuals, deployable. ``paper`` (`recipes/paper.py`): the paper's offline stack on both ports'
current windows, not network-causal.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from ..errors import UserError


@dataclasses.dataclass(frozen=True)
class Recipe:
    name: str
    train: Callable            # (data, out, *, preset, params, learners, folds, gap, window, stride, seed,
                               #  overwrite, quiet, deploy) -> result dict
    verify: Callable           # (run_dir, *, data, out, quick, sizes, seed, observer, quiet, trust,
                               #  networks) -> result dict
    predictions: Callable      # (run_dir, data_path) -> test targets, stack, members, wave (N), ...
    objective: Callable        # (learner, preset, ds, prep, progress=None) -> Optuna objective
    best_params: Callable      # (learner, trial params, preset) -> the `train --params` tables
    first_trial: Callable      # (learner, preset) -> a new study's first trial parameters (the preset's own), or None
    times: Callable            # (stored metrics) -> (training times by learner and total, inference times)
    summary: Callable          # (train's result) -> one line: the test R² of the run and its baselines
    verify_markdown: Callable  # (verify's result, figure_names) -> verify.md
    channel: Callable          # (run, dt) -> the run's channel, a value the simulator takes (cached)
    study_prefix: str          # Optuna study names: f"{study_prefix}{learner}"
    learner_labels: dict       # member / learner name -> label in figures
    description: str           # how reports name what the run is
    stack_title: str           # the title of the paper's meta-prediction figure
    residual: bool             # an analytic part plus residuals: trust, residual gains, a deployment
    network_causal: bool       # each side knows only what has arrived (the paper's recipe reads both ports)


def named(name: str) -> Recipe:
    """The recipe called `name` (``causal`` or ``paper``)."""
    from . import causal, paper

    recipes = {r.name: r for r in (causal.RECIPE, paper.RECIPE)}
    if name not in recipes:
        raise UserError(f"unknown recipe {name!r}; choose {' or '.join(recipes)}")
    return recipes[name]


def channel_of_run(run, dt: float | None = None):
    """The channel a training run folder holds, whichever recipe trained it."""
    return of_run(run).channel(str(run), dt)


def of_run(run) -> Recipe:
    """The recipe that wrote the run folder `run`: its manifest's ``recipe`` (`io.run_folder`).
    Paper-recipe runs written before the field existed name none; `read_run` checks them."""
    from ..io.run_folder import read_manifest

    return named(read_manifest(run).get("recipe", "paper"))
