"""The figure of `teleop-jax finetune`: loss and held-out score per iteration (matplotlib Agg)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402

STYLES = {"loss": ("k", "-", 2.0, "loss (weighted sum)"), "position": ("tab:blue", "--", 1.2, "position term"),
          "force": ("tab:orange", "-.", 1.2, "force term"), "passivity": ("tab:red", ":", 1.5, "passivity term")}


def _curves(ax, iterations, terms: list[dict], names=tuple(STYLES), log: bool = True) -> None:
    for name in names:
        color, style, width, label = STYLES[name]
        values = np.array([t[name] for t in terms], float)
        if log:   # a term that is exactly 0 (a passive batch) leaves a gap
            values = np.where(values > 0, values, np.nan)
        ax.plot(iterations, values, style, color=color, lw=width, marker="o", ms=3, label=label)


def plot_history(history: list[dict], best_iteration: int, path, title: str = "", weights=None,
                 reference: dict | None = None, scale: str = "vs the ideal response") -> None:
    """Left: the loss of every training batch and its (unweighted) terms; middle: the same on the
    fixed held-out set, with the offline fit's level and the iterate kept; right: the held-out
    tracking terms on a linear scale beside the modified wave channel's (`reference`); last, where
    the history has them, each side's residual gain. `scale` says what the terms are relative to
    (`learned.finetune.TARGET_SCALE`). `path` is a file name or a binary file object
    (PNG)."""
    gains = [h["residual_gain"] for h in history if "residual_gain" in h]
    # a 2 x 2 grid (not a strip of four): each panel large enough for its text at page width
    fig, grid = plt.subplots(2, 2, figsize=(12, 8.4))
    axes = grid.ravel()
    if not gains:
        axes[3].axis("off")
    train = [h for h in history if "train" in h]
    if train:
        _curves(axes[0], [h["iteration"] for h in train], [h["train"] for h in train])
        axes[0].legend(fontsize=8, loc="best")
    axes[0].set_title("training batches (new forces and draws every iteration)", fontsize=10)
    iterations = [h["iteration"] for h in history]
    held = [h["held_out"] for h in history]
    _curves(axes[1], iterations, held)
    axes[1].axhline(held[0]["loss"], color="tab:gray", ls=(0, (1, 3)), lw=1.5, label="offline fit's loss (iteration 0)")
    kept = [h for h in history if h["iteration"] == best_iteration]
    if kept:
        axes[1].plot([best_iteration], [kept[0]["held_out"]["loss"]], "*", color="tab:green", ms=15,
                     label=f"kept: iteration {best_iteration}")
    axes[1].set_title("fixed held-out set (the iterate kept is the best here)", fontsize=10)
    axes[1].legend(fontsize=8, loc="best")
    for ax in axes[:2]:
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel(scale + "\n(dimensionless)")
    _curves(axes[2], iterations, held, ("position", "force"), log=False)
    if reference:
        for name in ("position", "force"):
            axes[2].axhline(reference[name], color=STYLES[name][0], ls=(0, (5, 3)), lw=1, alpha=0.7,
                            label=f"modified wave channel: {name}")
    axes[2].set_ylim(bottom=0)
    axes[2].set_title("held-out tracking terms (linear scale)", fontsize=10)
    axes[2].legend(fontsize=8, loc="best")
    axes[2].grid(alpha=0.3)
    if gains:
        steps = [h["iteration"] for h in history if "residual_gain" in h]
        for side, (color, style) in zip(gains[0], (("tab:purple", "-"), ("tab:brown", "--"))):
            axes[3].plot(steps, [g[side] for g in gains], style, color=color, marker="o", ms=3, label=side)
        axes[3].axvline(best_iteration, color="tab:green", ls=(0, (1, 3)), lw=1.5,
                        label=f"kept: iteration {best_iteration}")
        axes[3].set_ylim(0, max(1.05, max(max(g.values()) for g in gains) * 1.05))
        axes[3].set_ylabel("residual gain (1 as fitted, 0 the wave law)")
        axes[3].set_title("residual gain per side", fontsize=10)
        axes[3].legend(fontsize=8, loc="best")
        axes[3].grid(alpha=0.3)
    for ax in axes[:4 if gains else 3]:
        ax.set_xlabel("iteration")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))       # iterations are whole numbers
    note = "" if weights is None else (f"loss = {weights[0]:g}·position + {weights[1]:g}·force + "
                                       f"{weights[2]:g}·passivity")
    if title or note:
        fig.suptitle("\n".join(x for x in (title, note) if x), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)     # `path` may be a file object: finetune writes its run folder whole
    plt.close(fig)
