"""The leaderboard at a glance: channel × condition, tracking relative to the modified wave channel."""

from __future__ import annotations

import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import TwoSlopeNorm  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402

SPAN = 4.0     # the colour scale runs from 1/SPAN (better) to SPAN times (worse) the reference's error


def plot_leaderboard(table: list[dict], path, reference: str = "modified-wave", title: str = "") -> None:
    """Two heat maps (position, force): one row per channel, one column per condition, the colour the
    ratio to `reference` on a log scale (blue better, red worse), each cell with the ratio, its 95 %
    interval and the share of rollouts passive."""
    conditions = list(dict.fromkeys(e["condition"] for e in table))
    channels = list(dict.fromkeys(e["channel"] for e in table))
    by = {(e["channel"], e["condition"]): e for e in table}
    # force tracking the same for every channel (a rigid operator in free space or soft contact:
    # F_h = F* whatever the channel) needs no panel of its own
    ratio_of = lambda x: np.nan if x["ratio"] is None else x["ratio"]     # noqa: E731  (None: NaN read back from JSON)
    forces = np.array([ratio_of(e["force"]) for e in table], np.float64)
    panels = [("position", "position tracking RMS")]
    if not np.allclose(forces[np.isfinite(forces)], 1.0, rtol=0, atol=5e-3):
        panels.append(("force", "force tracking RMS"))
    elif not title:
        title = "force tracking RMS is the same for every channel here (within 0.5 %)"
    else:
        title += "; force tracking RMS is the same for every channel here (within 0.5 %)"
    width = max(8.0, 1.55 * len(conditions) + 2.5)
    fig, axes = plt.subplots(len(panels), 1, figsize=(width, len(panels) * (0.55 * len(channels) + 1.2) + 0.8),
                             squeeze=False)
    norm = TwoSlopeNorm(vmin=-np.log2(SPAN), vcenter=0.0, vmax=np.log2(SPAN))
    for ax, (key, what) in zip(axes[:, 0], panels):
        ratio = np.array([[ratio_of(by[(ch, c)][key]) if (ch, c) in by else np.nan for c in conditions]
                          for ch in channels], np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            image = ax.imshow(np.log2(ratio), cmap="RdBu_r", norm=norm, aspect="auto")
        for i, ch in enumerate(channels):
            for j, c in enumerate(conditions):
                e = by.get((ch, c))
                if e is None:
                    continue
                x = e[key]
                text = "–" if not np.isfinite(ratio_of(x)) else f"{x['ratio']:.2f}\n[{x['low']:.2f}, {x['high']:.2f}]"
                extra = f"\n{100 * e['share_passive']:.0f} % passive" if key == "position" else ""
                ref = by.get((reference, c))
                if key == "position" and ref is not None and e["rollouts"] != ref["rollouts"]:
                    extra += f"\n({e['rollouts']} rollouts)"     # a channel run at another size (verify's bare fit)
                if e["share_diverged"] > 0:
                    extra += f"\n{100 * e['share_diverged']:.0f} % diverged"
                if e.get("fallback"):
                    extra += f"\nfallback:\n{e.get('fallback_to', 'the modified wave law')}"
                strong = np.isfinite(ratio_of(x)) and abs(np.log2(max(x["ratio"], 1e-9))) > 0.6 * np.log2(SPAN)
                ax.text(j, i, text + extra, ha="center", va="center", fontsize=6.5,
                        color="white" if strong else "black")
        ax.set_xticks(range(len(conditions)), [textwrap.fill(c, 16) for c in conditions], fontsize=7)
        ax.set_yticks(range(len(channels)), channels, fontsize=8)
        ax.set_title(f"{what} relative to {reference} (paired, 95 % interval)", fontsize=9)
        bar = fig.colorbar(image, ax=ax, fraction=0.025, pad=0.01)
        ticks = np.log2([1 / SPAN, 0.5, 1.0, 2.0, SPAN])
        bar.set_ticks(ticks, labels=[f"{2 ** t:g}×" for t in ticks])
        bar.ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(textwrap.fill(title, 120), fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97) if title else None)
    save_figure(fig, path, dpi=110)
    plt.close(fig)
