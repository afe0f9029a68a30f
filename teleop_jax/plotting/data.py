"""Dataset figures: the split bands over the full signals, and ideal-versus-disturbed overlays."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402
from .rollout import mark_divergence  # noqa: E402

_MAX_POINTS = 20000
UNITS = {"M1": "N", "N2": "N", "N1": "N", "M2": "N", "T_d": "s", "T_d_backward": "s", "x_m": "m", "x_s": "m",
         "v_m": "m/s", "v_s": "m/s", "F_h": "N", "F_e": "N", "T_f": "s", "T_b": "s", "E": "J"}
# The bands: folds in pastel colours, validation hatched red, the test part grey and cross-hatched,
# so that no fold shares the test part's colour.
_FOLD_COLOURS = ("#fbb4ae", "#ccebc5", "#decbe4", "#fed9a6", "#ffffcc", "#e5d8bd", "#fddaec", "#b3e2cd")
_TEST = dict(facecolor="0.82", edgecolor="0.45", hatch="xx", lw=0, alpha=0.8)


def _unit(name: str) -> str:
    unit = UNITS.get(name)
    return f" [{unit}]" if unit else ""


def _thin(n: int) -> np.ndarray:
    return np.arange(0, n, max(1, n // _MAX_POINTS))


def plot_splits(inputs: np.ndarray, targets: np.ndarray, bands: dict, sample_time: float, path=None,
                input_names=("M1", "N2", "T_d"), target_names=("N1", "M2"), title: str = ""):
    """The paper's dataset-split figure: every input and target over the whole timeline (all
    trajectories end to end) with the folds (pastel bands), the validation slice (hatched red) and
    the test part (grey, cross-hatched). `inputs` (B, N, C_in), `targets` (B, N, C_out)."""
    series = [(f"{name}{_unit(name)}\n(input, disturbed)", inputs[..., j].reshape(-1))
              for j, name in enumerate(input_names)]
    series += [(f"{name}{_unit(name)}\n(target, ideal)", targets[..., j].reshape(-1))
               for j, name in enumerate(target_names)]
    n_total = series[0][1].shape[0]
    keep = _thin(n_total)
    t = keep * sample_time
    fig, axes = plt.subplots(len(series), 1, figsize=(11, 1.9 * len(series) + 0.8), sharex=True)
    axes = np.atleast_1d(axes)
    folds = sorted(name for name in bands if name.startswith("fold"))
    for ax, (label, values) in zip(axes, series):
        for k, name in enumerate(folds):
            a, b = bands[name]
            ax.axvspan(a * sample_time, b * sample_time, color=_FOLD_COLOURS[k % len(_FOLD_COLOURS)], alpha=0.8, lw=0)
        a, b = bands["validation"]
        ax.axvspan(a * sample_time, b * sample_time, facecolor="none", edgecolor="tab:red", hatch="///", lw=0)
        a, b = bands["test"]
        ax.axvspan(a * sample_time, b * sample_time, **_TEST)
        ax.plot(t, values[keep], color="k", linewidth=0.5)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.2)
    axes[-1].set_xlabel("time along the concatenated trajectories [s]")
    handles = [Patch(color=_FOLD_COLOURS[k % len(_FOLD_COLOURS)], label=f"fold {k + 1}") for k in range(len(folds))]
    handles += [Patch(facecolor="none", edgecolor="tab:red", hatch="///", label="validation"),
                Patch(**{**_TEST, "lw": 0.5}, label="test")]
    if title:
        fig.suptitle(title, y=0.995, fontsize=10)
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.975), ncol=len(handles), fontsize=8,
               frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    if path is not None:
        save_figure(fig, path, dpi=110)
        plt.close(fig)
    return fig


def plot_overlay(arrays: dict, sample_time: float, index: int = 0, path=None, title: str = "", status: int = -1,
                 dt: float | None = None):
    """Ideal (dashed) versus disturbed (solid) port signals and delay of trajectory `index`; `status`
    (the disturbed rollout's first diverged simulator step, −1 when healthy; `dt` the step, default
    the sample time) marks a divergence."""
    names = [n for n in ("M1", "N2", "N1", "M2", "x_m", "x_s", "T_f") if f"ideal/{n}" in arrays]
    n = arrays[f"ideal/{names[0]}"].shape[1]
    t = np.arange(n) * sample_time
    fig, axes = plt.subplots(len(names), 1, figsize=(10, 1.7 * len(names) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names):
        ax.plot(t, arrays[f"disturbed/{name}"][index], linewidth=0.8, label="disturbed")
        ax.plot(t, arrays[f"ideal/{name}"][index], "--", linewidth=1.0, label="ideal")
        ax.set_ylabel(f"{name}{_unit(name)}")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=2)
    axes[-1].set_xlabel("time [s]")
    if status is not None and status >= 0:
        mark_divergence(axes, status * (dt or sample_time), "disturbed rollout diverged")
        title = (title + " — " if title else "") + "DIVERGED"
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path, dpi=110)
        plt.close(fig)
    return fig
