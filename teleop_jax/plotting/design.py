"""Figures for `teleop-jax design`: objective history and before / after responses (matplotlib Agg)."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402


def plot_history(histories: dict[str, list[dict]], path: str | Path) -> None:
    """Objective (feasible points) and loss against rollouts and wall time, one line per method."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, rows in histories.items():
        if not rows:
            continue
        roll = np.array([r["rollouts"] for r in rows], float)
        wall = np.array([r["wall_time"] for r in rows], float)
        loss = np.array([r["loss"] for r in rows], float)
        best = np.minimum.accumulate(np.where([r["feasible"] for r in rows],
                                              [r["objective"] for r in rows], np.inf))
        for ax, x in zip(axes, (roll, wall)):
            line, = ax.plot(x, loss, alpha=0.35, lw=1)
            ax.plot(x, np.where(np.isfinite(best), best, np.nan), color=line.get_color(), lw=2,
                    label=f"{name}: best feasible J")
    for ax, label in zip(axes, ("rollouts", "wall time (s)")):
        ax.set_xlabel(label)
        ax.set_yscale("log")
        ax.set_ylabel("loss (thin) / best feasible objective (thick)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_responses(responses: dict, path: str | Path) -> None:
    """x_m (solid) and x_s (dashed) for each scenario and design."""
    scenarios = list(responses)
    cols = 2
    rows = math.ceil(len(scenarios) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(11, 3.2 * rows), squeeze=False)
    for ax, scenario in zip(axes.flat, scenarios):
        # Scale the axes to the healthy responses: a diverging one would flatten the others.
        healthy = [max(np.nanmax(np.abs(r["x_m"])), np.nanmax(np.abs(r["x_s"])))
                   for r in responses[scenario].values() if r["status"] < 0]
        limit = 1.5 * max(healthy) if healthy and max(healthy) > 0 else None
        for name, rec in responses[scenario].items():
            line, = ax.plot(rec["t"], rec["x_m"], lw=1.2, label=f"{name} x_m")
            ax.plot(rec["t"], rec["x_s"], lw=1.2, ls="--", color=line.get_color(),
                    label=f"{name} x_s" + ("" if rec["status"] < 0 else " (diverged)"))
        if limit is not None:
            ax.set_ylim(-limit, limit)
        ax.set_title(scenario, fontsize=10)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("position (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(scenarios):]:
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
