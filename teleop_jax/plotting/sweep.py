"""The sweep figure: small multiples, one column per channel, one row per measure.

It reads only the summary rows' keys ``channel, env_stiffness, delay, jitter_variance,
noise_power`` (and, where given, the packet network's ``packet_period, loss, burst``), ``position_rms_m, force_rms_N, min_energy_J, share_passive, share_diverged`` (the rows of
`sweep.json`; a non-finite number may be None), so any evaluation that writes such rows can use it.
Within a panel the nominal delay is on the x axis and each combination of the other conditions
(stiffness, jitter variance, noise power, whichever vary) is one line: colour and marker for the
first that varies, line style for the second, marker fill for the third; earlier lines are drawn
wider, so that lines that coincide both show. A condition where some rollouts diverged
is circled in red; one where all diverged (no tracking error to plot) gets a red cross on the axis.
"""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402
from .ticks import few_symlog_ticks  # noqa: E402

MEASURES = (  # key, axis label, scale
    ("position_rms_m", "position tracking RMS\nx_m − x_s [m]", "log"),
    ("min_energy_J", "lowest channel energy\nmin E [J]", "symlog"),
    ("share_passive", "passive rollouts [%]", "linear"),
)
_DIMS = (("env_stiffness", "K_e", "N/m"), ("jitter_variance", "jitter var", "s²"), ("noise_power", "noise power", ""),
         ("packet_period", "packets every", "steps"), ("loss", "loss", ""), ("burst", "burst", "packets"))
_NETWORK = ("packet_period", "loss", "burst")     # absent from rows of sweeps without a packet network
_COLOURS = plt.get_cmap("tab10").colors
_STYLES = ("-", "--", ":", "-.")
_MARKERS = ("o", "s", "^", "D", "v", "P")


def _num(value) -> float:
    return float("nan") if value is None else float(value)


def _label(dim_values: dict) -> str:
    parts = []
    for key, name, unit in _DIMS:
        if key in dim_values:
            v = dim_values[key]
            parts.append(f"{name} {v:g}{' ' + unit if unit else ''}")
    return ", ".join(parts) or "all conditions"


def plot_sweep(rows: list[dict], paths, title: str = ""):
    """The figure of sweep `rows`, saved to every path in `paths` (PNG, PDF, ...); returns it."""
    channels = list(dict.fromkeys(r["channel"] for r in rows))
    rows = [{**{key: 0 for key in _NETWORK}, **r} for r in rows]     # rows without a network: the lines
    varying = [key for key, _, _ in _DIMS if len({r[key] for r in rows}) > 1]
    combos = list(dict.fromkeys(tuple(r[k] for k in varying) for r in rows))
    values = {k: sorted({r[k] for r in rows}) for k in varying}

    def style(combo):
        # colour and marker by the first varying condition, line style by the second, marker fill by
        # the third; earlier series wider with larger markers, so that coinciding series stay visible
        pos = [values[k].index(v) for k, v in zip(varying, combo)] + [0, 0, 0]
        order = combos.index(combo)
        colour = _COLOURS[pos[0] % len(_COLOURS)]
        return dict(color=colour, linestyle=_STYLES[pos[1] % len(_STYLES)], marker=_MARKERS[pos[0] % len(_MARKERS)],
                    markersize=max(3.0, 7.0 - 1.2 * order), linewidth=max(1.0, 2.6 - 0.5 * order),
                    markerfacecolor=colour if pos[2] % 2 == 0 else "white")

    n_cols = max(1, len(channels))
    fig, axes = plt.subplots(len(MEASURES), n_cols, figsize=(2.9 * n_cols + 1.2, 2.3 * len(MEASURES) + 1.4),
                             sharex=True, sharey="row", squeeze=False)
    signed_energies = [_num(r["min_energy_J"]) for r in rows if math.isfinite(_num(r["min_energy_J"]))]
    energies = [abs(e) for e in signed_energies]
    linthresh = max(1e-3, min([e for e in energies if e > 0], default=1.0))
    any_diverged = False
    for j, channel in enumerate(channels):
        mine = [r for r in rows if r["channel"] == channel]
        axes[0, j].set_title(channel, fontsize=10)
        for combo in combos:
            sel = sorted((r for r in mine if tuple(r[k] for k in varying) == combo), key=lambda r: r["delay"])
            if not sel:
                continue
            delay = np.array([r["delay"] for r in sel])
            diverged = np.array([r["share_diverged"] > 0 for r in sel])
            any_diverged |= bool(diverged.any())
            for i, (key, _, _) in enumerate(MEASURES):
                ax = axes[i, j]
                y = np.array([_num(r[key]) for r in sel]) * (100.0 if key == "share_passive" else 1.0)
                ax.plot(delay, y, **style(combo))
                if diverged.any():
                    ok = diverged & np.isfinite(y)
                    ax.plot(delay[ok], y[ok], "o", markersize=10, markerfacecolor="none", markeredgecolor="tab:red",
                            markeredgewidth=1.2)
                    lost = diverged & ~np.isfinite(y)
                    if lost.any():
                        ax.plot(delay[lost], np.zeros(int(lost.sum())), "x", color="tab:red", markersize=8,
                                transform=ax.get_xaxis_transform(), clip_on=False)
    for i, (key, label, scale) in enumerate(MEASURES):
        for j in range(n_cols):
            ax = axes[i, j]
            if scale == "symlog":
                ax.set_yscale("symlog", linthresh=linthresh)
                ax.axhline(0.0, color="k", linewidth=0.6)
                if all(e <= 0 for e in signed_energies):      # min E counts E(0) = 0: no positive half
                    ax.set_ylim(top=linthresh)
                few_symlog_ticks(ax, linthresh)
            elif scale == "log":
                finite = [v for r in rows if (v := _num(r[key])) > 0 and math.isfinite(v)]
                if finite:
                    ax.set_yscale("log")
            else:
                ax.set_ylim(-5, 105)
            ax.grid(alpha=0.3, which="both" if scale == "log" else "major")
            ax.tick_params(labelsize=8)
        axes[i, 0].set_ylabel(label, fontsize=9)
    for j in range(n_cols):
        axes[-1, j].set_xlabel("nominal delay T0 [s]", fontsize=9)
    handles = [Line2D([], [], label=_label(dict(zip(varying, combo))), **style(combo)) for combo in combos]
    if any_diverged:
        handles.append(Line2D([], [], linestyle="none", marker="o", markersize=9, markerfacecolor="none",
                              markeredgecolor="tab:red", label="some rollouts diverged (× on the axis: all)"))
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=8, frameon=False)
    fig.suptitle(f"Sweep: {title}" if title else "Sweep", fontsize=10)
    fig.tight_layout(rect=(0, 0.04 + 0.025 * math.ceil(len(handles) / 4), 1, 0.97))
    for path in paths:
        save_figure(fig, path, dpi=110)
    plt.close(fig)
    return fig
