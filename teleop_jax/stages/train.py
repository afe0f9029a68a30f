"""Stage `train`: fit the learned channel of a recipe into a run folder."""

from __future__ import annotations

from .. import recipes
from ..errors import UserError


def train(data, out, *, recipe: str = "causal", preset: str = "small", params=None, learners=None, folds: int = 5,
          gap: int | None = None, window: int | None = None, stride: int | None = None, seed: int = 0,
          overwrite: bool = False, quiet: bool = False, deploy: str | None = None) -> dict:
    """Fit the learned channel on `data` and write the run folder `out` atomically (models, manifest,
    metrics.json, metrics.md). `recipe`: ``causal`` (`teleop_jax.learned`: each side knows only what
    has arrived) or ``paper`` (the paper's stacked regression on both ports' current windows).
    `params`: a parameter file (JSON / TOML, e.g. tune's). `deploy` (causal recipe): then deploy the
    run (`teleop_jax.deploy`) with the settings of that file, ``"default"`` for
    ``configs/deploy.toml``'s; None or ``"off"``: the fit alone."""
    # named after the flags here, before the dataset is read (deeper down they surface as "no window")
    for flag, value, low in (("--folds", folds, 2), ("--window", window, 1), ("--stride", stride, 1),
                             ("--gap", gap, 0)):
        if value is not None and value < low:
            why = " (contiguous folds: one is held out while the others fit)" if flag == "--folds" else ""
            raise UserError(f"{flag} must be an integer >= {low}, got {value}{why}")
    return recipes.named(recipe).train(data, out, preset=preset, params=params, learners=learners, folds=folds,
                                       gap=gap, window=window, stride=stride, seed=seed, overwrite=overwrite,
                                       quiet=quiet, deploy=deploy)
