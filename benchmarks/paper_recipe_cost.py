"""What one training epoch of the paper recipe's Table 4 networks costs, and so its `paper`-preset run.

    python benchmarks/paper_recipe_cost.py [--rows 4096] [--fit-windows 149631] [--folds 5]

Times one epoch of each network of `--preset paper` (`models.presets.learner_configs`: the
64-unit LSTM of Prophet-LSTM and LSTM-KMeans-RF, the CNN-LSTM) on `--rows` random windows of
100 × 3 for 6 members at once, as `train_members` trains them (the second call at that size, so
without the compile), and scales it to the recipe's epoch: `--folds` folds and the refit over a
dataset of `--fit-windows` training windows (the paper dataset's at stride 1) hold `--folds` ×
`--fit-windows` member-windows, and Prophet-LSTM trains one residual LSTM per output. Writes
benchmarks/results/paper_recipe_cost.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

import numpy as np  # noqa: E402

from common import write_results  # noqa: E402
from teleop_jax.models.config import N_INPUTS, N_OUTPUTS  # noqa: E402
from teleop_jax.models.presets import learner_configs  # noqa: E402
from teleop_jax.models.train import train_members  # noqa: E402

WINDOW, MEMBERS = 100, 6


def epoch_seconds(net, train_config, x, y) -> float:
    masks = np.ones((MEMBERS, x.shape[0]), bool)
    once = lambda: train_members(net, train_config, x, y, masks, x[:1024], y[:1024])
    once()                                                   # the compile, and a first epoch
    start = time.perf_counter()
    once()
    return time.perf_counter() - start


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=4096, help="windows per member in the timed epoch")
    parser.add_argument("--fit-windows", type=int, default=149_631, help="training windows of the dataset")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--out", default="benchmarks/results/paper_recipe_cost.json")
    args = parser.parse_args()
    if args.rows < 1024 or args.fit_windows < 1 or args.folds < 2:
        parser.error("--rows must be >= 1024 (the validation slice), --fit-windows >= 1, --folds >= 2")

    configs = learner_configs("paper")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(args.rows, WINDOW, N_INPUTS)).astype(np.float32)
    member_windows = args.folds * args.fit_windows          # (folds − 1)/folds of them per fold, all in the refit
    # (learner, its network config, its training config, networks per member, outputs per network)
    nets = (("prophet_lstm", configs["prophet_lstm"].lstm, configs["prophet_lstm"].train, N_OUTPUTS, 1),
            ("lstm_kmeans_rf", configs["lstm_kmeans_rf"].lstm, configs["lstm_kmeans_rf"].train, 1, N_OUTPUTS),
            ("cnn_lstm", configs["cnn_lstm"].net, configs["cnn_lstm"].train, 1, N_OUTPUTS))
    rows = []
    for name, net, train, per_member, outputs in nets:
        seconds = epoch_seconds(net, dataclasses.replace(train, max_epochs=1), x,
                                rng.normal(size=(args.rows, outputs)).astype(np.float32))
        per_window = seconds / (MEMBERS * args.rows)
        epoch = per_window * member_windows * per_member
        rows.append(dict(learner=name, timed_s=seconds, per_member_window_ms=1e3 * per_window,
                         recipe_epoch_min=epoch / 60, max_epochs=train.max_epochs, patience=train.patience))
        print(f"{name:15s} {1e3 * per_window:.2f} ms per member-window; the recipe's epoch "
              f"({per_member} × {member_windows} member-windows) {epoch / 60:.1f} min", flush=True)
    total = sum(r["recipe_epoch_min"] for r in rows)
    fewest = min(r["patience"] for r in rows) + 1
    most = max(r["max_epochs"] for r in rows)
    print(f"all three: {total:.0f} min per epoch; {fewest} epochs (the fewest early stopping allows) "
          f"{fewest * total / 60:.1f} h, {most} epochs {most * total / 60:.1f} h, Prophet and the forests not counted")
    write_results(args.out, {"rows": args.rows, "members": MEMBERS, "fit_windows": args.fit_windows,
                             "folds": args.folds, "load": os.getloadavg(), "learners": rows,
                             "epoch_min": total, "fewest_epochs_h": fewest * total / 60,
                             "max_epochs_h": most * total / 60})


if __name__ == "__main__":
    main()
