"""Dataset generation (batched ideal / disturbed rollouts), windowing, scaling, outliers, splits.

`generate`, `windows` and `config` are pure numerics; `dataset` loads and writes dataset files
through the file format of `teleop_jax.io.store`. See docs/data.md.
"""

from .dataset import StoredDataset, generate_dataset, load_dataset, read_header
from .config import FORCE_KINDS, PRESETS, DataConfig, config_from_dict, load_config, preset
from .generate import (SNRAccumulator, assign_kinds, generate_chunks, learning_arrays, simulate_trajectories,
                       trajectory_keys)
from .windows import (OutlierRule, Prepared, Scaler, Splits, band_bounds, fit_outlier_rule, fit_scaler, gather,
                      make_splits, prepare)

__all__ = ["StoredDataset", "generate_dataset", "load_dataset", "read_header",
           "FORCE_KINDS", "PRESETS", "DataConfig", "config_from_dict", "load_config", "preset",
           "SNRAccumulator", "assign_kinds", "generate_chunks", "learning_arrays", "simulate_trajectories",
           "trajectory_keys", "OutlierRule", "Prepared", "Scaler", "Splits", "band_bounds", "fit_outlier_rule",
           "fit_scaler", "gather", "make_splits", "prepare"]
