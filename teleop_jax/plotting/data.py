"""Dataset figures: the split bands over the full signals, and ideal-versus-disturbed overlays."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

_MAX_POINTS = 20000


def _thin(n: int) -> np.ndarray:
    return np.arange(0, n, max(1, n // _MAX_POINTS))


def plot_splits(inputs: np.ndarray, targets: np.ndarray, bands: dict, sample_time: float, path=None,
                input_names=("M1", "N2", "T_d"), target_names=("N1", "M2"), title: str = ""):
    """The paper's dataset-split figure: every input and target over the whole timeline (all
    trajectories end to end) with the test part (light blue), the folds (pastel bands) and the
    validation slice (hatched red). `inputs` (B, N, C_in), `targets` (B, N, C_out)."""
    series = [(f"{name} (input, disturbed)", inputs[..., j].reshape(-1)) for j, name in enumerate(input_names)]
    series += [(f"{name} (target, ideal)", targets[..., j].reshape(-1)) for j, name in enumerate(target_names)]
    n_total = series[0][1].shape[0]
    keep = _thin(n_total)
    t = keep * sample_time
    fig, axes = plt.subplots(len(series), 1, figsize=(11, 1.9 * len(series) + 0.8), sharex=True)
    axes = np.atleast_1d(axes)
    pastel = plt.cm.Pastel1(np.linspace(0, 1, 9))
    folds = sorted(name for name in bands if name.startswith("fold"))
    for ax, (label, values) in zip(axes, series):
        for k, name in enumerate(folds):
            a, b = bands[name]
            ax.axvspan(a * sample_time, b * sample_time, color=pastel[k % 9], alpha=0.6, lw=0)
        a, b = bands["validation"]
        ax.axvspan(a * sample_time, b * sample_time, facecolor="none", edgecolor="tab:red", hatch="///", lw=0)
        a, b = bands["test"]
        ax.axvspan(a * sample_time, b * sample_time, color="lightblue", alpha=0.7, lw=0)
        ax.plot(t, values[keep], color="k", linewidth=0.5)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.2)
    axes[-1].set_xlabel("time along the concatenated trajectories [s]")
    handles = [Patch(color=pastel[k % 9], label=f"fold {k + 1}") for k in range(len(folds))]
    handles += [Patch(facecolor="none", edgecolor="tab:red", hatch="///", label="validation (10 %)"),
                Patch(color="lightblue", label="test (15 %)")]
    if title:
        fig.suptitle(title, y=0.995, fontsize=10)
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.975), ncol=len(handles), fontsize=8,
               frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def plot_overlay(arrays: dict, sample_time: float, index: int = 0, path=None, title: str = ""):
    """Ideal (dashed) versus disturbed (solid) port signals and delay of trajectory `index`."""
    names = [n for n in ("M1", "N2", "N1", "M2", "x_m", "x_s", "T_f") if f"ideal/{n}" in arrays]
    n = arrays[f"ideal/{names[0]}"].shape[1]
    t = np.arange(n) * sample_time
    fig, axes = plt.subplots(len(names), 1, figsize=(10, 1.7 * len(names) + 0.6), sharex=True)
    for ax, name in zip(np.atleast_1d(axes), names):
        ax.plot(t, arrays[f"disturbed/{name}"][index], linewidth=0.8, label="disturbed")
        ax.plot(t, arrays[f"ideal/{name}"][index], "--", linewidth=1.0, label="ideal")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(loc="upper right", fontsize=8, ncol=2)
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig
