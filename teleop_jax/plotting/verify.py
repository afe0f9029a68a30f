"""Figures of `teleop-jax verify`: the Jacobian spectral norms, and the worst closed-loop rollout of
the learned channel beside the other channels on the same drive."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402
from .rollout import mark_divergence  # noqa: E402

# channel → (colour, line style, width, alpha): the PC variant wide and light under the plain one,
# so that two identical curves are both seen (the wave channel is passive: its PC never acts).
_STYLES = {
    "learned": ("tab:red", "-", 1.1, 1.0),
    "learned+pc": ("tab:orange", "-", 3.2, 0.55),
    "modified-wave": ("tab:blue", "-", 1.1, 1.0),
    "modified-wave+pc": ("tab:cyan", "-", 3.2, 0.55),
}
_ORDER = ("learned+pc", "modified-wave+pc", "learned", "modified-wave")     # wide ones first (underneath)


def plot_jacobians(jac: dict, path, title: str = "Jacobian spectral norms") -> None:
    """σ_max of each network's Jacobian over the sampled windows: bar p5–p95, dot median, cross max."""
    rows = [(k, v["sigma_max"]) for k, v in jac.items()]
    fig, ax = plt.subplots(figsize=(9.5, 0.6 * len(rows) + 2.1))
    for i, (_, d) in enumerate(rows):
        ax.plot([d["p5"], d["p95"]], [i, i], "-", color="tab:blue", linewidth=4, alpha=0.5,
                label="p5 – p95" if i == 0 else None)
        ax.plot([d["p50"]], [i], "o", color="tab:blue", label="median" if i == 0 else None)
        ax.plot([d["max"]], [i], "x", color="tab:red", label="max" if i == 0 else None)
    ax.set_yticks(range(len(rows)), [k for k, _ in rows], fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("σ_max of the Jacobian ∂(standardised output) / ∂(standardised window)\n"
                  "[dimensionless: both sides are z-scores]", fontsize=9)
    ax.set_title(f"{title}\n(local gains at test windows: each is a lower bound on that part's Lipschitz constant)",
                 fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def _same(a, b) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-6, atol=1e-9, equal_nan=True))


def plot_worst(worst: dict, path, dt: float | None = None) -> None:
    """Position error, the master-side channel output N1 and the channel energy of the worst learned
    rollout, with and without the passivity controller, next to the modified wave channel under the
    same drive. The energy axis is symmetric-log, so a dip of a few mJ below zero shows beside
    hundreds of J; curves identical to another are said so in the legend; a divergence is marked."""
    t = np.asarray(worst["t"])
    records = worst["records"]
    labels = [lab for lab in _ORDER if lab in records] + [lab for lab in records if lab not in _ORDER]
    fig, axes = plt.subplots(3, 1, figsize=(9.5, 8.5), sharex=True)
    panels = (("position error x_m − x_s [m]", lambda r: r["x_m"] - r["x_s"]),
              ("channel output at the master N1 [N]", lambda r: r["N1"]),
              ("channel energy E = ∫(M1·N1 − M2·N2)dt [J]", lambda r: r["E"]))
    twins = {}
    for ax, (ylabel, get) in zip(axes, panels):
        seen = {}
        for lab in labels:
            y = np.asarray(get(records[lab]), np.float64)
            colour, ls, width, alpha = _STYLES.get(lab, ("tab:gray", "-", 1.0, 1.0))
            twin = next((other for other, v in seen.items() if _same(v, y)), None)
            twins.setdefault(lab, set()).add(twin)
            ax.plot(t, y, linestyle=ls, color=colour, linewidth=width, alpha=alpha, label=lab)
            seen[lab] = y
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
    # one legend for the three panels; a channel whose curves equal another's in every panel says so
    handles, names = axes[0].get_legend_handles_labels()
    names = [f"{n} (identical to {next(iter(twins[n]))})" if len(twins[n]) == 1 and None not in twins[n] else n
             for n in names]
    fig.legend(handles, names, loc="upper center", ncol=4, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 0.965))
    energy = np.concatenate([np.asarray(r["E"], np.float64) for r in records.values()])
    energy = energy[np.isfinite(energy)]
    dip = float(-energy.min()) if energy.size and energy.min() < 0 else 0.0
    # linear near 0 up to the dip's decade: a few mJ below zero shows beside hundreds of J above
    linthresh = 10.0 ** np.floor(np.log10(dip)) if dip > 0 else 1e-3
    axes[2].set_yscale("symlog", linthresh=linthresh, linscale=0.6)
    axes[2].axhline(0.0, color="k", linewidth=0.6)
    if dip > 0:
        axes[2].axhspan(-10 * dip, 0.0, color="tab:red", alpha=0.07, lw=0)
        axes[2].text(0.99, 0.04, f"E < 0 (not passive): lowest {-dip:.3g} J", transform=axes[2].transAxes,
                     ha="right", va="bottom", fontsize=7, color="tab:red")
    if worst["status"] >= 0:
        step = int(worst["status"])
        t_div = step * dt if dt else (t[min(step, len(t) - 1)] if len(t) else 0.0)
        mark_divergence(axes, t_div, "learned diverged")
    axes[2].set_xlabel("time [s]")
    c = worst["condition"]
    fig.suptitle(f"Worst learned rollout #{worst['index']} (lowest min E, no PC): T0 {c['delay']:g} s, jitter var "
                 f"{c['jitter_variance']:g} s², noise power {c['noise_power']:g}; min E {worst['min_energy']:.3g} J"
                 + (f", diverged at step {worst['status']}" if worst["status"] >= 0 else ""), fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    save_figure(fig, path, dpi=110)
    plt.close(fig)
