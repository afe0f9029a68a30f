"""The packet-loss figure: tracking and the share of passive rollouts against the loss rate."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402
from .closed_loop import COLOURS  # noqa: E402

METRICS = (("position_rms_m", "position RMS x_m − x_s [m]", True),
           ("force_rms_N", "force RMS F_h − F_e [N]", True),
           ("share_passive", "passive rollouts [%]", False))
FREE_SPACE_NOTE = "free space: F_e = 0, so F_h − F_e is the operator's force,\nthe same for every channel"


def plot_packet_loss(rows: list[dict], path, title: str = "", free_space: bool = False) -> None:
    """One column per packet period, one row per metric; x the loss rate [%]. Each channel has a
    colour, solid bare and dashed inside the passivity controller; Bernoulli losses are joined by
    lines, Gilbert–Elliott (bursty) losses are open markers. Diverged conditions (no healthy
    rollout) leave a gap in the tracking rows. `rows`: dicts with ``channel``, ``base`` (the channel
    without the controller), ``controlled``, ``period_ms``, ``loss`` ('bernoulli' or
    'gilbert-elliott'), ``rate``, ``burst`` and the metrics. Channels drawn later are drawn thinner,
    so that one with the same numbers as an earlier one leaves it visible. `free_space` notes on the
    force row that it is the operator's force."""
    periods = sorted({r["period_ms"] for r in rows})
    bases = list(dict.fromkeys(r["base"] for r in rows))
    fig, axes = plt.subplots(len(METRICS), len(periods), figsize=(5.2 * len(periods) + 2.8, 9.0), sharex=True,
                             sharey="row", squeeze=False)
    for j, period in enumerate(periods):
        for i, (key, label, log) in enumerate(METRICS):
            ax = axes[i, j]
            for c, base in enumerate(bases):
                for controlled in (False, True):
                    mine = [r for r in rows if r["period_ms"] == period and r["base"] == base
                            and r["controlled"] == controlled]
                    value = lambda r: 100 * r[key] if key == "share_passive" else r[key]
                    style = dict(color=COLOURS[c % len(COLOURS)], linestyle="--" if controlled else "-",
                                 linewidth=max(3.2 - 0.5 * c, 0.8))
                    line = sorted((r for r in mine if r["loss"] == "bernoulli"), key=lambda r: r["rate"])
                    ax.plot([100 * r["rate"] for r in line], [value(r) for r in line], marker="o", markersize=4,
                            label=f"{base}{' + controller' if controlled else ''}" if (i, j) == (0, 0) else None,
                            **style)
                    bursty = [r for r in mine if r["loss"] == "gilbert-elliott"]
                    ax.plot([100 * r["rate"] for r in bursty], [value(r) for r in bursty], linestyle="none",
                            marker="s", markersize=7, markerfacecolor="none", markeredgecolor=style["color"])
            if log:
                ax.set_yscale("log")
            else:
                ax.set_ylim(-5, 105)
            if key == "force_rms_N" and free_space:
                ax.text(0.03, 0.06, FREE_SPACE_NOTE, transform=ax.transAxes, fontsize=8, color="0.3")
            ax.grid(True, alpha=0.3)
            if j == 0:
                ax.set_ylabel(label)
            if i == 0:
                ax.set_title(f"packets every {period:g} ms")
            if i == len(METRICS) - 1:
                ax.set_xlabel("packet loss rate per direction [%]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    handles.append(plt.Line2D([], [], linestyle="none", marker="s", markerfacecolor="none", markeredgecolor="black"))
    labels.append("bursty loss (Gilbert–Elliott)")
    fig.legend(handles, labels, loc="center right", fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 2.8 / (5.2 * len(periods) + 2.8), 0.97 if title else 1))
    save_figure(fig, path, dpi=120)
    plt.close(fig)
