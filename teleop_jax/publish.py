"""The paper's tables and figures from our own runs, each of our numbers beside the paper's.

Pure assembly: dictionaries of numbers in, Markdown / LaTeX text and matplotlib figures out. The
stage `teleop_jax.pipeline.paper` (`teleop-jax paper`) gathers the inputs (a trained run, its dataset, its
verification, a sweep) and writes the files.

The paper's numbers are quoted from `beyond-wave-variables.tex` (Tables 2 and 3 and the table
"Stability and Passivity Analysis of the Meta-Model"). Its percentages read as 100 × the metric
on z-scored targets, which is how ours are printed.
"""

from __future__ import annotations

import math

import numpy as np

from .io.atomic import save_figure as save

OUTPUTS = ("N1", "M2")
LEARNER_LABELS = {"prophet_lstm": "LSTM+Prophet", "lstm_kmeans_rf": "LSTM+K-means+RF", "cnn_lstm": "LSTM+CNN",
                  "stack": "Meta Model (XGBoost)"}
BASELINE_LABELS = {"wave_baseline": "wave channel (no learning)", "ridge_baseline": "ridge on the windows"}
# A network-causal run's models (metrics.json of `train --recipe causal`).
CAUSAL_LABELS = {"stack": "Stack (network-causal)", "prophet_lstm": "LSTM+Prophet (causal)",
                 "lstm_kmeans_rf": "LSTM+K-means+RF (causal)", "cnn_lstm": "LSTM+CNN (causal)",
                 "linear": "linear member (ridge, causal inputs)",
                 "analytic": "modified wave via playout buffers (no learning)", "wave": "wave channel (no learning)"}

# Table 2 of the paper, in % (RMSE, MAE, R² per output N1, M2).
PAPER_TABLE2 = {
    "prophet_lstm": {"rmse": (1.372, 15.798), "mae": (0.922, 8.870), "r2": (99.984, 97.929)},
    "lstm_kmeans_rf": {"rmse": (1.725, 11.537), "mae": (0.973, 5.068), "r2": (99.975, 98.896)},
    "cnn_lstm": {"rmse": (9.041, 13.198), "mae": (7.833, 5.969), "r2": (99.309, 98.554)},
    "stack": {"rmse": (1.994, 10.635), "mae": (1.320, 4.988), "r2": (99.966, 99.062)},
}
# Table 3 of the paper: (training s, inference s); total training 2611.899 s.
PAPER_TABLE3 = {"prophet_lstm": (1172.989, 11.362), "lstm_kmeans_rf": (1332.018, 3.004), "cnn_lstm": (102.206, 1.934),
                "meta": (4.684, 0.006)}
PAPER_TOTAL_TRAINING_S = 2611.899
# The paper's stability table.
PAPER_STABILITY = {"lipschitz_mean": 0.4467, "lipschitz_N1": 0.860, "lipschitz_M2": 0.033, "passivity_ratio": 1.0,
                   "n_test": 29948}


def _pct(value) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{100 * value:.3f}%"


def _num(value, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}g}"


def _md(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _tex(header, rows, caption: str) -> str:
    subs = {"%": r"\%", "_": r"\_", "²": r"$^2$", "–": "--", "‖": r"$\|$", "≤": r"$\le$", "−": "-", "′": "'"}

    def esc(text):
        text = str(text)
        for a, b in subs.items():
            text = text.replace(a, b)
        return text

    lines = [r"\begin{table}[h]", r"\centering", rf"\caption{{{esc(caption)}}}",
             r"\begin{tabular}{l" + "r" * (len(header) - 1) + "}", r"\toprule",
             " & ".join(esc(h) for h in header) + r" \\", r"\midrule"]
    lines += [" & ".join(esc(c) for c in row) + r" \\" for row in rows]
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def table2(metrics: dict, causal: bool = False) -> tuple[str, str]:
    """Table 2 (test RMSE, MAE, R² per output on z-scored targets, in %), ours beside the paper's.
    `metrics` is `metrics.json["test"]["metrics"]` of a run, network-causal or not (`causal`; the
    paper's numbers are of its own, not network-causal, recipe). Returns (Markdown, LaTeX)."""
    header = ["method", "source", "RMSE N1", "RMSE M2", "MAE N1", "MAE M2", "R² N1", "R² M2"]
    rows = []
    labels = CAUSAL_LABELS if causal else {**LEARNER_LABELS, **BASELINE_LABELS}
    for name, label in labels.items():
        if name in metrics:
            z = metrics[name]["standardised"]
            rows.append([label, "ours"] + [_pct(z[o][m]) for m in ("rmse", "mae", "r2") for o in OUTPUTS])
        if name in PAPER_TABLE2:
            p = PAPER_TABLE2[name]
            rows.append([label, "paper (its recipe, not causal)" if causal else "paper"]
                        + [f"{p[m][i]:.3f}%" for m in ("rmse", "mae", "r2") for i in range(2)])
    caption = ("Performance comparison on the test set (z-scored targets, x 100)"
               + ("; ours network-causal, every test sample" if causal else ""))
    return _md(header, rows), _tex(header, rows, caption)


def table3(train_s: dict, inference_s: dict, causal: bool = False) -> tuple[str, str]:
    """Table 3 (training and test-inference seconds), ours beside the paper's. For a causal run
    the per-member seconds are both sides' together and the combination is under "meta"."""
    header = ["method", "train ours [s]", "train paper [s]", "inference ours [s]", "inference paper [s]"]
    rows = []
    for name in ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm", "meta"):
        label = (CAUSAL_LABELS if causal else LEARNER_LABELS).get(
            name, "combination (chosen on validation)" if causal else "Meta Model (XGBoost)")
        paper = PAPER_TABLE3[name]
        rows.append([label, _num(train_s.get(name), 5), f"{paper[0]:.3f}", _num(inference_s.get(name), 4),
                     f"{paper[1]:.3f}"])
    ours_total = train_s["total"] if causal else \
        sum(train_s.get(n, 0.0) for n in ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm", "meta"))   # causal: the whole train
    # a causal run times its inference as one streaming channel (its members run inside it): that total
    stack = inference_s.get("stack")
    rows.append(["Total" + (" (inference: the whole channel, streaming over the test trajectories)"
                            if stack is not None else " training time"),
                 _num(ours_total, 5), f"{PAPER_TOTAL_TRAINING_S:.3f}", "" if stack is None else _num(stack, 4), ""])
    return _md(header, rows), _tex(header, rows, "Training and inference durations")


def stability_table(paper_metrics: dict) -> tuple[str, str]:
    """The paper's stability table with our values: `paper_metrics` holds lipschitz_mean,
    lipschitz_N1, lipschitz_M2 (sampled, so lower bounds), passivity_ratio and n_test."""
    header = ["metric", "ours", "paper", "what it is"]
    g = paper_metrics.get
    rows = [
        ["Avg. Lipschitz (L)", _num(g("lipschitz_mean")), _num(PAPER_STABILITY["lipschitz_mean"]),
         "max over sampled pairs of ‖f(x) − f(x′)‖ / ‖x − x′‖: a lower bound on L"],
        ["L for Output 1", _num(g("lipschitz_N1")), _num(PAPER_STABILITY["lipschitz_N1"]), "lower bound, N1"],
        ["L for Output 2", _num(g("lipschitz_M2")), _num(PAPER_STABILITY["lipschitz_M2"]), "lower bound, M2"],
        ["Passivity ratio", _pct(g("passivity_ratio")), _pct(PAPER_STABILITY["passivity_ratio"]),
         "share of test samples with ‖y‖ ≤ ‖u‖: sample-wise non-expansiveness, not passivity"],
        ["test samples", _num(g("n_test"), 6), str(PAPER_STABILITY["n_test"]), ""],
    ]
    return _md(header, rows), _tex(header, rows, "Stability and passivity analysis of the meta-model")


# --------------------------------------------------------------------------- figures

def save_figure(fig, stem) -> list[str]:
    """`fig` as `stem`.png and `stem`.pdf (through the atomic writer); the two paths."""
    import matplotlib.pyplot as plt


    paths = [f"{stem}.png", f"{stem}.pdf"]
    save(fig, paths[0], dpi=110)
    save(fig, paths[1])
    plt.close(fig)
    return paths


def _axes(n_rows: int, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(n_rows, 1, figsize=(11, 2.4 * n_rows + 0.6), sharex=True, squeeze=False)
    fig.suptitle(title, fontsize=10)
    return fig, axes[:, 0]


def plot_predictions(t, target, predictions: dict, stem, title: str, target_label: str = "target (ideal)"):
    """Per output, the target and every prediction against time (the test windows' last samples).
    `target` (n, 2); `predictions` maps a label to (n, 2). Writes `stem`.png and .pdf."""
    order = np.argsort(t, kind="stable")
    t, target = np.asarray(t)[order], np.asarray(target)[order]
    fig, axes = _axes(len(OUTPUTS), title)
    for j, (ax, name) in enumerate(zip(axes, OUTPUTS)):
        ax.plot(t, target[:, j], color="k", lw=1.4, label=target_label)
        for label, pred in predictions.items():
            ax.plot(t, np.asarray(pred)[order][:, j], lw=0.8, alpha=0.85, label=label)
        ax.set_ylabel(f"{name} [N]")
        ax.grid(alpha=0.2)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time along the concatenated trajectories [s] (test part)")
    fig.tight_layout()
    return save_figure(fig, stem)
