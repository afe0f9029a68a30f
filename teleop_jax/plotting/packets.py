"""The packet-loss figure: tracking and the share of passive rollouts against the loss rate."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib import ticker  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402
from .closed_loop import COLOURS  # noqa: E402

RATIO = "position_ratio_to_reference"       # a row's paired ratio entry (`verify.leaderboard.paired_ratio`)
RATIO_SCALE = (0.3, 4.0)                    # the ratio panel's y range: the channels that compete
RATIO_TICKS = (0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 4.0)
FORCE_FLAT = 0.005                          # force RMS within 0.5 % across every row: no force panel
FREE_SPACE_NOTE = "free space: F_e = 0, so F_h − F_e is the operator's force,\nthe same for every channel"


def _metrics(rows: list[dict], reference: str | None) -> list[tuple]:
    """(value of a row, y label, log scale) per panel row: the position RMS relative to the
    reference's (or in metres without one), the force RMS unless every row has the same, and
    the share passive."""
    if reference:
        position = (lambda r: r[RATIO]["ratio"] if RATIO in r else 1.0,
                    f"position RMS relative to\n{reference} (paired)", True)
    else:
        position = (lambda r: r["position_rms_m"], "position RMS x_m − x_s [m]", True)
    forces = [r["force_rms_N"] for r in rows if r["force_rms_N"] == r["force_rms_N"]]
    flat = bool(forces) and max(forces) <= (1 + FORCE_FLAT) * min(forces)
    force = (lambda r: r["force_rms_N"], "force RMS F_h − F_e [N]", True)
    passive = (lambda r: 100 * r["share_passive"], "passive rollouts [%]", False)
    return [position, passive] if flat else [position, force, passive]


def plot_packet_loss(rows: list[dict], path, title: str = "", free_space: bool = False,
                     reference: str | None = None) -> None:
    """One column per packet period, one row per metric; x the loss rate [%]. Each channel has a
    colour, solid bare and dashed inside the passivity controller; Bernoulli losses are joined by
    lines, Gilbert–Elliott (bursty) losses are open markers. Diverged conditions (no healthy
    rollout) leave a gap in the tracking rows. `rows`: dicts with ``channel``, ``base`` (the channel
    without the controller), ``controlled``, ``period_ms``, ``loss`` ('bernoulli' or
    'gilbert-elliott'), ``rate``, ``burst`` and the metrics. With `reference` (a channel label) the
    position row is each row's paired ratio to it (``position_ratio_to_reference``) with its 95 %
    interval as a band, and a line at 1. The force row is left out, and the title says so, when
    every force RMS is within 0.5 % of every other (in free space it is the operator's force).
    Channels drawn later are drawn thinner, so that one with the same numbers as an earlier one
    leaves it visible."""
    periods = sorted({r["period_ms"] for r in rows})
    bases = list(dict.fromkeys(r["base"] for r in rows))
    metrics = _metrics(rows, reference)
    fig, axes = plt.subplots(len(metrics), len(periods), figsize=(5.2 * len(periods) + 3.2, 3.0 * len(metrics) + 0.6),
                             sharex=True, sharey="row", squeeze=False)
    for j, period in enumerate(periods):
        for i, (value, label, log) in enumerate(metrics):
            ax = axes[i, j]
            for c, base in enumerate(bases):
                for controlled in (False, True):
                    mine = [r for r in rows if r["period_ms"] == period and r["base"] == base
                            and r["controlled"] == controlled]
                    if not mine:
                        continue
                    style = dict(color=COLOURS[c % len(COLOURS)], linestyle="--" if controlled else "-",
                                 linewidth=max(3.2 - 0.3 * c, 0.8))
                    line = sorted((r for r in mine if r["loss"] == "bernoulli"), key=lambda r: r["rate"])
                    x = [100 * r["rate"] for r in line]
                    ax.plot(x, [value(r) for r in line], marker="o", markersize=4,
                            label=f"{base}{' + controller' if controlled else ''}" if (i, j) == (0, 0) else None,
                            **style)
                    if i == 0 and reference and all(RATIO in r for r in line):
                        ax.fill_between(x, [r[RATIO]["low"] for r in line], [r[RATIO]["high"] for r in line],
                                        color=style["color"], alpha=0.12, linewidth=0)
                    bursty = [r for r in mine if r["loss"] == "gilbert-elliott"]
                    ax.plot([100 * r["rate"] for r in bursty], [value(r) for r in bursty], linestyle="none",
                            marker="s", markersize=7, markerfacecolor="none", markeredgecolor=style["color"])
            if log:
                ax.set_yscale("log")
            else:
                ax.set_ylim(-5, 105)
            if i == 0 and reference:
                ax.axhline(1.0, color="0.2", linewidth=0.8, linestyle=":")
                ax.set_ylim(*RATIO_SCALE)
                ax.set_yticks(RATIO_TICKS)
                ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
                ax.yaxis.set_minor_formatter(ticker.NullFormatter())
                above = _above_scale(rows, period, value)
                if above:
                    ax.text(0.03, 0.95, "above the scale: " + above, transform=ax.transAxes, fontsize=8,
                            color="0.3", va="top")
            if label.startswith("force") and free_space:
                ax.text(0.03, 0.06, FREE_SPACE_NOTE, transform=ax.transAxes, fontsize=8, color="0.3")
            ax.grid(True, alpha=0.3, which="both")
            if j == 0:
                ax.set_ylabel(label)
            if i == 0:
                ax.set_title(f"packets every {period:g} ms")
            if i == len(metrics) - 1:
                ax.set_xlabel("packet loss rate per direction [%]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    handles.append(plt.Line2D([], [], linestyle="none", marker="s", markerfacecolor="none", markeredgecolor="black"))
    labels.append("bursty loss (Gilbert–Elliott)")
    fig.legend(handles, labels, loc="center right", fontsize=8, frameon=False)
    if len(metrics) == 2:
        title += ("\n" if title else "") + "force RMS the same for every channel within 0.5 % (not drawn)"
    if title:
        fig.suptitle(title, fontsize=10)       # tight_layout makes room for it
    fig.tight_layout(rect=(0, 0, 1 - 3.2 / (5.2 * len(periods) + 3.2), 1))
    save_figure(fig, path, dpi=120)
    plt.close(fig)


def _above_scale(rows: list[dict], period, value) -> str:
    """'label (×lo–hi), …' of the channels whose every ratio at `period` is above the ratio panel."""
    out = []
    for channel in dict.fromkeys(r["channel"] for r in rows):
        values = [value(r) for r in rows if r["channel"] == channel and r["period_ms"] == period]
        if values and min(values) > RATIO_SCALE[1]:
            out.append(f"{channel} (×{min(values):.3g}–{max(values):.3g})")
    return ", ".join(out)
