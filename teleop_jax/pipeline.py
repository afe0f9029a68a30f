"""The pipeline's stages by name, for the commands and for scripts: one module per stage lives in
`teleop_jax/stages/` (see its docstring); what the two learning recipes do differently is a value
in `teleop_jax/recipes/`.

Stages: `responses`, `generate_data`, `tune`, `train`, `verify`, `sweep`, `paper`, and `demo`.
"""

from __future__ import annotations

from .io.inputs import check_dataset_file
from .stages import STAGES
from .stages.data import generate_data
from .stages.demo import DEMO_DATA, QUICK_DATA, QUICK_SWEEP, SMALL_SWEEP, demo, paper_pipeline
from .stages.paper import paper
from .stages.responses import responses
from .stages.sweep import sweep
from .stages.train import train
from .stages.tune import tune
from .stages.verify import verify
from .recipes.suite import QUICK_DURATION_S, QUICK_ROLLOUTS, passive_shares_line

__all__ = ["check_dataset_file", "STAGES", "generate_data", "demo", "paper_pipeline", "paper", "responses", "sweep", "train", "tune",
           "verify", "passive_shares_line", "QUICK_DURATION_S", "QUICK_ROLLOUTS", "DEMO_DATA", "QUICK_DATA",
           "QUICK_SWEEP", "SMALL_SWEEP"]
