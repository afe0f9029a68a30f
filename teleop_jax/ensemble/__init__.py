"""Stacked ensemble of the learned channel (Algorithms 4 and 5)."""

from .stacking import (StackConfig, StackedModel, contiguous_folds, fit_stack, meta_features, predict_stack,
                       score_stack, timeline_times)

__all__ = ["StackConfig", "StackedModel", "contiguous_folds", "fit_stack", "meta_features", "predict_stack",
           "score_stack", "timeline_times"]
