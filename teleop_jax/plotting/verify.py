"""The Jacobian figure of `teleop-jax verify` (the closed-loop figures are in `plotting/closed_loop.py`)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ..io.atomic import save_figure  # noqa: E402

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
