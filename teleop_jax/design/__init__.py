"""Controller design through the differentiable simulator (pure library; the CLI is `teleop-jax design`)."""

from .config import (
           CONTROLLER_PARAMS,
           DESIGNABLE,
           LOCAL_PARAMS,
           DesignConfig,
           config_from_dict,
           config_to_dict,
           load_config,
)
from .problem import DesignProblem, Space, build_conditions, impedance_mismatch, transmitted_impedance

__all__ = ["CONTROLLER_PARAMS", "DESIGNABLE", "LOCAL_PARAMS", "DesignConfig", "config_from_dict", "config_to_dict",
           "load_config", "DesignProblem", "Space", "build_conditions", "impedance_mismatch", "transmitted_impedance"]
