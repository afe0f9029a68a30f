"""Figures of the closed-loop evaluation: one rollout under every channel, and tracking per channel."""

from __future__ import annotations

import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402
from .ticks import few_symlog_ticks  # noqa: E402

STYLES = ("-", "--", "-.", ":")
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
           "tab:cyan", "tab:gray")


def plot_rollout_per_channel(worst: dict, path, title: str = "") -> None:
    """One column per channel (small multiples): position error, force error (or, when that is the
    same for every channel, as in free space, the channel's output N1) and the channel energy of
    the same rollout (same inputs, same draws). Each row shares the y-range of the channels that
    stayed healthy, so one diverged rollout does not flatten the others; a diverged column keeps
    its own range (said in its title) and gets a red line at the step it diverged. The energy
    axis is symmetric-log around 0 so that a dip below zero shows next to hundreds of joules."""
    records = worst["records"]
    labels = list(records)
    # In free space F_e = 0 and F_h = F_h*: the force error is the operator's force, the same for
    # every channel. A row that says nothing is replaced by the channel's own output N1.
    force_errors = [np.asarray(records[k][0]["F_h"] - records[k][0]["F_e"], np.float64) for k in labels]
    same_force = all(np.allclose(f, force_errors[0], rtol=1e-6, atol=1e-9, equal_nan=True) for f in force_errors)
    middle = (("channel output at the master N1 [N]", lambda r: r["N1"]) if same_force and "N1" in records[labels[0]][0]
              else ("force error F_h − F_e [N]", lambda r: r["F_h"] - r["F_e"]))
    rows = (lambda r: r["x_m"] - r["x_s"], middle[1], lambda r: r["E"])
    width = 3.2 * len(labels)
    fig, axes = plt.subplots(3, len(labels), figsize=(width, 7.5), sharex=True, squeeze=False)
    healthy = [j for j, k in enumerate(labels) if records[k][1] < 0]
    for i, signal in enumerate(rows):
        for j, label in enumerate(labels):
            rec, status = records[label]
            axes[i, j].plot(np.asarray(rec["t"]), np.asarray(signal(rec), np.float64),
                            color=COLOURS[j % len(COLOURS)], linewidth=0.8)
        values = np.concatenate([np.asarray(signal(records[labels[j]][0]), np.float64).ravel() for j in healthy]
                                or [np.zeros(1)])
        values = values[np.isfinite(values)]
        if healthy and values.size:
            low, high = float(values.min()), float(values.max())
            pad = 0.05 * (high - low) or max(abs(high), 1e-9) * 0.05
            if i == 2:                      # the symlog energy: 0 in range, margins by factors, not offsets
                low, high, pad = min(low, 0.0) * 2, max(high, 0.0) * 2 + 1e-3, 0.0
            for j in healthy:
                axes[i, j].set_ylim(low - pad, high + pad)
    for j, label in enumerate(labels):
        rec, status = records[label]
        t = np.asarray(rec["t"])
        energy = np.asarray(rec["E"], np.float64)
        axes[2, j].axhline(0.0, color="k", linewidth=0.6)
        below = np.isfinite(energy) & (energy < 0)
        if below.any():
            axes[2, j].plot(t[below], energy[below], ".", color="red", markersize=2, label="E < 0")
            axes[2, j].legend(fontsize=7, loc="lower left")
        axes[2, j].set_yscale("symlog", linthresh=1e-3)
        few_symlog_ticks(axes[2, j], 1e-3)
        finite = np.isfinite(energy)
        note = f"min E {min(0.0, np.min(energy[finite])):.3g} J" if finite.any() else "no finite sample"
        if status >= 0:
            for ax in axes[:, j]:
                ax.axvline(t[min(status, t.size - 1)], color="red", linewidth=1.0)
            note += f", diverged at t = {t[min(status, t.size - 1)]:.2f} s (own y scale)"
        axes[0, j].set_title(textwrap.fill(f"{label}\n{note}", 40, replace_whitespace=False), fontsize=8)
        axes[2, j].set_xlabel("time [s]")
    for ax, ylabel in zip(axes[:, 0], ("position error x_m − x_s [m]", middle[0], "channel energy E [J] (symlog)")):
        ax.set_ylabel(ylabel, fontsize=8)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    if same_force:
        title = (title + "\n" if title else "") + ("F_h − F_e is the operator's force for every channel here (free "
                                                    "space): the middle row shows each channel's output N1 instead")
    # about 14 characters per inch at 9 pt: wrapped to the figure's width, never off its edges
    fig.suptitle("\n".join(textwrap.fill(line, int(14 * width)) for line in title.split("\n")), fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_tracking(rows: list[dict], path, title: str = "") -> None:
    """Position and force tracking RMS per condition, one bar group per condition and one bar per
    channel, each with its number at its end, beside it the share of diverged rollouts (they are
    not averaged in) or the share passive where it is below 100 %."""
    conditions = list(dict.fromkeys(r["condition"] for r in rows))
    channels = list(dict.fromkeys(r["channel"] for r in rows))
    by = {(r["condition"], r["channel"]): r for r in rows}
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.55 * len(conditions) * len(channels) / 2 + 2.5), squeeze=False)
    height = 0.8 / len(channels)
    for ax, key, xlabel in ((axes[0, 0], "position_rms_m", "position tracking RMS [m]"),
                            (axes[0, 1], "force_rms_N", "force tracking RMS [N]")):
        for j, channel in enumerate(channels):
            ys = np.arange(len(conditions)) + j * height
            values = [by[(c, channel)][key] if (c, channel) in by else np.nan for c in conditions]
            bars = ax.barh(ys, values, height=height, color=COLOURS[j % len(COLOURS)], label=channel,
                           hatch="//" if channel.endswith("+pc") else None, edgecolor="white")
            # the number at the bar's end, not only a length to compare; diverged rollouts (not
            # averaged in) and a share passive below 100 % beside it
            labels, diverged = [], []
            for v, c in zip(values, conditions):
                r = by.get((c, channel))
                text = f"{v:.3g}" if v is not None and np.isfinite(v) else "–"
                if r and r["share_diverged"] > 0:
                    text += f"  ({100 * r['share_diverged']:.0f} % diverged)"
                elif r and r.get("share_passive", 1.0) < 1.0:
                    text += f"  ({100 * r['share_passive']:.0f} % passive)"
                labels.append(text)
                diverged.append(bool(r and r["share_diverged"] > 0))
            for text, red in zip(ax.bar_label(bars, labels=labels, fontsize=6, padding=2), diverged):
                if red:
                    text.set_color("red")
        ax.set_yticks(np.arange(len(conditions)) + 0.4 - height / 2, conditions, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel(xlabel)
        # bars start at 0 on a linear axis; a log axis (for values spanning decades) starts well
        # below the smallest bar, so that bar lengths compare
        values = np.asarray([r[key] for r in rows if r.get(key) is not None], np.float64)
        values = values[np.isfinite(values) & (values > 0)]
        if values.size and values.max() / values.min() > 20:
            ax.set_xscale("log")
            ax.set_xlim(values.min() / 3, values.max() * 8)            # room for the labels
        elif values.size:
            ax.set_xlim(0, values.max() * 1.45)
        ax.grid(alpha=0.3, axis="x")
    axes[0, 1].set_yticklabels([])
    fig.suptitle(textwrap.fill(title, 150), fontsize=9)
    _legend_below(fig, axes[0, 0], 5)      # inside a panel it covers the bars of the last condition
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_pass_time_curve(curve: dict, path) -> None:
    """The held-noise observer's trade-off (`benchmarks/noise_rejection.py`): position-tracking RMS
    and the share of passive rollouts against the pass time τ, with and without the energy
    reserve, bare and inside the controller, beside the modified wave channel and half its
    tracking error (issue 11's target)."""
    taus = curve["taus"]
    labels = ["∞" if t["tau_s"] == "inf" else f"{t['tau_s']:g}" for t in taus]
    x = np.arange(len(taus))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.6))
    lines = (("bare", "--o", COLOURS[0], "energy reserve, bare"), ("pc", "-s", COLOURS[1], "energy reserve + controller"),
             ("bare_no_reserve", ":o", COLOURS[4], "no reserve, bare"),
             ("pc_no_reserve", "-.s", COLOURS[5], "no reserve + controller"))
    for key, style, colour, label in lines:
        ax.plot(x, [t[key]["position_rms_m"] for t in taus], style, color=colour, label=label, ms=5)
        if not key.startswith("pc"):    # inside the controller passivity holds by construction, to rounding
            bx.plot(x, [100 * t[key]["share_passive"] for t in taus], style, color=colour, label=label, ms=5)
    wave, wave_pc = curve["wave"]["position_rms_m"], curve["wave_pc"]["position_rms_m"]
    ax.axhline(wave, color=COLOURS[2], lw=1.2, label=f"modified wave, ± controller ({wave:.3f} / {wave_pc:.3f} m)")
    ax.axhline(0.5 * wave, color=COLOURS[3], lw=1.0, ls="-.", label="half the modified wave's (target)")
    ax.set_yscale("log")
    ax.set_ylabel("position tracking RMS, x_m − x_s [m]")
    bx.set_ylabel("passive rollouts, bare [%] (with the controller: all)")
    bx.set_ylim(-3, 103)
    for a in (ax, bx):
        a.set_xticks(x, labels)
        a.set_xlabel("pass time τ [s] (0: no noise passed on; ∞: the modified wave law)")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(f"Held-noise observer around the modified wave law: {curve['condition']}, "
                 f"{curve['rollouts']} held-out rollouts × {curve['duration_s']:g} s", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_drift(rows: list[dict], path, title: str = "") -> None:
    """Position tracking over the horizon, one line per channel: the RMS of x_m − x_s in each
    window, and the mean over rollouts of each window's |mean offset| (a channel that drifts has
    a rising offset; one that only jitters has a flat one)."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), squeeze=False)
    for j, r in enumerate(rows):
        style = dict(color=COLOURS[j % len(COLOURS)], linestyle=STYLES[j % len(STYLES)], marker="o", markersize=3,
                     label=r["channel"])
        t = np.asarray(r["window_centre_s"])
        axes[0, 0].plot(t, r["position_rms_m"], **style)
        axes[0, 1].plot(t, r["mean_abs_offset_m"], **style)
    for ax, ylabel in ((axes[0, 0], "position RMS in the window [m]"),
                       (axes[0, 1], "mean |offset of x_m − x_s| [m]")):
        ax.set_xlabel("time [s] (window centre)")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle(textwrap.fill(title, 150), fontsize=9)
    long_labels = max(len(r["channel"]) for r in rows) > 40
    _legend_below(fig, axes[0, 0], 2 if long_labels else 4)      # clear of every line
    save_figure(fig, path, dpi=110)
    plt.close(fig)


MARKERS = ("o", "s", "^", "v", "D", "P", "X", "<", ">", "*", "h", "p")


def plot_contact_tradeoff(rows: list[dict], target: dict, path, title: str = "") -> None:
    """Contact tracking, one marker per channel in three planes: position against force tracking
    RMS, with the target box (both at or below `target`'s) shaded; the slave's travel (RMS of x_s)
    against force tracking, with the travel the force target needs (`target["x_s_rms_m"]`); and
    the master's travel against the slave's, with the region where both targets can hold shaded:
    slave travel at least that, and master travel at least the slave's less the position target
    (where it is shorter, |x_m − x_s| ≥ |x_s| − |x_m| misses the position target)."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), squeeze=False)
    force, slave = "force tracking RMS, F_h − F_e [N]", "slave travel, RMS of x_s [m]"
    planes = (("position_rms_m", "force_rms_N", "position tracking RMS, x_m − x_s [m]", force),
              ("x_s_rms_m", "force_rms_N", slave, force),
              ("x_s_rms_m", "x_m_rms_m", slave, "master travel, RMS of x_m [m]"))
    colours = COLOURS + ("black", "gold", "navy", "lime")
    for ax, (x, y, xlabel, ylabel) in zip(axes[0], planes):
        for j, r in enumerate(rows):
            ax.plot(r[x], r[y], linestyle="none", marker=MARKERS[j % len(MARKERS)], markersize=7,
                    color=colours[j % len(colours)], markeredgecolor="black", markeredgewidth=0.4, label=r["channel"])
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    box = dict(color="tab:green", alpha=0.15)
    force_span = max(r["force_rms_N"] for r in rows) - target["force_rms_N"]
    for ax in axes[0, :2]:                           # room below the force target, so the box shows
        ax.set_ylim(bottom=min(ax.get_ylim()[0], target["force_rms_N"] - 0.3 * force_span))
    ax = axes[0, 0]
    (lo_x, _), (lo_y, _) = ax.get_xlim(), ax.get_ylim()
    ax.fill_between([lo_x, target["position_rms_m"]], lo_y, target["force_rms_N"], **box,
                    label="targets: position ≤ 50 %, force ≤ 100 % of the wave channel's")
    ax.set_xlim(left=lo_x)
    ax = axes[0, 1]
    ax.axhline(target["force_rms_N"], color="tab:green", linewidth=1, label="force target")
    if np.isfinite(target["x_s_rms_m"]):
        ax.axvline(target["x_s_rms_m"], color="tab:green", linewidth=1, linestyle="--",
                   label=f"slave travel the force target needs at alignment {target['alignment']:.2f}")
        ax.set_xlim(right=max(ax.get_xlim()[1], 1.05 * target["x_s_rms_m"]))
    ax = axes[0, 2]
    hi = max(ax.get_xlim()[1], ax.get_ylim()[1], 1.15 * target["x_s_rms_m"] if np.isfinite(target["x_s_rms_m"]) else 0)
    lo = 0.0                                         # travel is an RMS
    ax.plot([lo, hi], [lo, hi], color="black", linewidth=0.8, linestyle=":", label="x_m = x_s")
    if np.isfinite(target["x_s_rms_m"]):
        xs = np.array([target["x_s_rms_m"], hi])
        ax.fill_between(xs, np.maximum(xs - target["position_rms_m"], lo), hi, **box,
                        label="both targets possible only here")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    fig.suptitle(textwrap.fill(title, 160), fontsize=9)
    _legend_below(fig, axes[0], 4)     # the markers, the target box and lines
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def _legend_below(fig, axes, columns: int) -> None:
    """The legend of `axes` (one panel, or several: each label once) below every panel of `fig`, in
    up to `columns` columns, and the panels laid out above it with room for each of its rows (about
    0.21 in per row at font size 8)."""
    entries: dict = {}
    for ax in np.atleast_1d(axes):
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    handles, labels = list(entries.values()), list(entries)
    columns = max(1, min(len(labels), columns))
    fig.legend(handles, labels, loc="lower center", ncol=columns, fontsize=8)
    rows = -(-len(labels) // columns)
    fig.tight_layout(rect=(0, min(0.5, (0.08 + 0.21 * rows) / fig.get_figheight()), 1, 1))
