"""Figures of rollouts: positions, forces, port signals, delay, channel energy."""

from __future__ import annotations

import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402


def _panel(ax, t, curves, ylabel):
    for label, values, style in curves:
        ax.plot(t, values, style, label=label, linewidth=1.0)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if curves:                   # a record without this panel's signals leaves it empty
        ax.legend(loc="best", fontsize=7, ncol=len(curves))


def mark_divergence(axes, t_div: float, label: str = "diverged") -> None:
    """A red dashed line at the first diverged time on every panel, labelled on the first."""
    for ax in axes:
        ax.axvline(t_div, color="tab:red", linestyle="--", linewidth=1.0)
    lo, hi = axes[0].get_xlim()
    right = t_div > lo + 0.6 * (hi - lo)                 # label on the side with room
    # at the panel's foot: the legend sits at its top right
    axes[0].text(t_div, 0.04, f" {label} at t = {t_div:.4g} s " if not right else f"{label} at t = {t_div:.4g} s ",
                 transform=axes[0].get_xaxis_transform(), color="tab:red", fontsize=8, va="bottom",
                 ha="right" if right else "left", bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1))


def plot_rollout(records: dict, index: int = 0, title: str = "", path=None, compare: dict | None = None,
                 compare_label: str = "ideal", status: int = -1, dt: float | None = None):
    """Five stacked panels for trajectory `index`; `compare` overlays a second rollout (dashed).
    `status` (the rollout's first diverged step, −1 when healthy) with `dt` marks a divergence."""
    t = np.asarray(records["t"])
    get = lambda rec, name: np.asarray(rec[name])[index] if np.ndim(rec[name]) > 1 else np.asarray(rec[name])  # noqa: E731
    fig, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    panels = [
        (("x_m", "master x_m"), ("x_s", "slave x_s"), "position [m]"),
        (("F_h", "operator F_h"), ("F_e", "environment F_e"), "force [N]"),
        (("M1", "M1"), ("M2", "M2"), "M port [N]"),
        (("N1", "N1"), ("N2", "N2"), "N port [N]"),
    ]
    for ax, (first, second, ylabel) in zip(axes, panels):
        curves = [(label, get(records, name), "-") for name, label in (first, second) if name in records]
        if compare is not None:
            curves += [(f"{label} ({compare_label})", get(compare, name), "--")
                       for name, label in (first, second) if name in compare]
        _panel(ax, t, curves, ylabel)
    ax = axes[4]
    handles = []
    if "E" in records:
        handles += ax.plot(t, get(records, "E"), label="channel energy E", color="tab:green", linewidth=1.0)
        if compare is not None and "E" in compare:
            handles += ax.plot(t, get(compare, "E"), "--", label=f"E ({compare_label})", color="tab:olive",
                               linewidth=1.0)
        ax.axhline(0.0, color="k", linewidth=0.5)
        ax.set_ylabel("channel energy E [J]")
    if "T_f" in records or "age_f" in records:
        twin = ax.twinx()
        if "T_f" in records:
            handles += twin.plot(t, 1e3 * get(records, "T_f"), color="tab:purple", linewidth=0.8,
                                 label="forward delay T_f (right axis)")
        if "age_f" in records:    # on a packet network: the age of the sample the slave holds
            handles += twin.plot(t, 1e3 * get(records, "age_f"), color="tab:orange", linewidth=0.6,
                                 label="age of the slave's sample age_f (right axis)")
        twin.set_ylabel("delay T_f" + (", age_f" if "age_f" in records else "") + " [ms]", color="tab:purple")
    if handles:                                  # one legend for both axes of the panel
        ax.legend(handles=handles, loc="upper left", fontsize=7, ncol=len(handles))
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    if status is not None and status >= 0:
        mark_divergence(axes, status * dt if dt else float(t[min(status, len(t) - 1)]))
        title = (title or f"trajectory {index}") + f" — DIVERGED at step {status}"
    fig.suptitle(textwrap.fill(title or f"trajectory {index}", 100), fontsize=10)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path, dpi=110)
        plt.close(fig)
    return fig
