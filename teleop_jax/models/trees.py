"""The fitted K-Means and random forest of LSTM-KMeans-RF as plain arrays, and the one tree walk.

`KMeansArrays` and `ForestArrays` hold what prediction needs — the cluster centres; each tree's
children, split feature, threshold and leaf values — and reproduce scikit-learn's `predict` exactly
(nearest centre as Lloyd's labelling computes it; the forest's mean over trees in tree order, in
float64). They are what the artifacts store (`teleop_jax.ensemble.artifacts`: arrays, no pickle)
and what the JAX rebuild of the stack reads (`teleop_jax.verify.ensemble_jax`).

`walk_forest` is the tree walk, written once for NumPy and JAX (``xp`` is `numpy` or
`jax.numpy`): every tree at once, a fixed number of steps (the deepest tree's depth, unrolled: in
JAX one fused body rather than a loop per level), each step one gather of (feature, threshold,
children) per row and tree. scikit-learn tests ``x <= threshold``
with float32 inputs against float64 thresholds; the walk uses the thresholds rounded *down* to
float32 (`float32_round_down`), which gives the same decision for every float32 x and needs no
float64 (so it also works in JAX without x64).
"""

from __future__ import annotations

import numpy as np


def tree_depth(left, right, roots) -> int:
    """Depth (edges on the longest root-to-leaf path) of the deepest tree in flat node arrays
    (`left[node] == -1` marks a leaf)."""
    left, right = np.asarray(left), np.asarray(right)
    depth = 0
    for root in np.asarray(roots):
        frontier, d = [int(root)], 0
        while frontier:
            nxt = []
            for node in frontier:
                if left[node] != -1:
                    nxt += [int(left[node]), int(right[node])]
            if nxt:
                d += 1
            frontier = nxt
        depth = max(depth, d)
    return depth


def float32_round_down(threshold64) -> np.ndarray:
    """Largest float32 ≤ threshold: for float32 x, x <= t32 exactly when x <= threshold64."""
    t = np.asarray(threshold64, np.float64)
    t32 = t.astype(np.float32)
    over = t32.astype(np.float64) > t
    t32[over] = np.nextafter(t32[over], np.float32(-np.inf))
    return t32


def walk_forest(xp, left, right, feature, threshold32, roots, X, depth: int):
    """Leaf node reached in every tree, (n, n_trees), for float32 rows X (n, n_features).

    `left` / `right` are the children (-1 at leaves), `feature` the split feature (≥ 0 everywhere:
    leaves' entries are never used), `threshold32` the float32 thresholds of `float32_round_down`,
    `roots` the first node of each tree; `xp` is numpy or jax.numpy."""
    node = xp.broadcast_to(roots[None, :], (X.shape[0], roots.shape[0]))
    rows = xp.arange(X.shape[0])[:, None]
    for _ in range(max(int(depth), 1)):
        inner = left[node] != -1
        go_left = X[rows, feature[node]] <= threshold32[node]
        node = xp.where(inner, xp.where(go_left, left[node], right[node]), node)
    return node


class KMeansArrays:
    """Nearest-centre labels from the centres alone (the prediction of a fitted `KMeans`)."""

    def __init__(self, cluster_centers):
        self.cluster_centers_ = np.asarray(cluster_centers)
        self.n_clusters = self.cluster_centers_.shape[0]

    @classmethod
    def from_sklearn(cls, km):
        return km if isinstance(km, cls) else cls(km.cluster_centers_)

    def centre_norms(self) -> np.ndarray:
        """||c||² per centre: the labelling is argmin ||c||² − 2 x·c (||x||² does not change it)."""
        c = self.cluster_centers_
        return np.einsum("ij,ij->i", c, c)

    def predict(self, X):
        c = self.cluster_centers_
        X = np.asarray(X, c.dtype)
        d = self.centre_norms()[None, :] - 2.0 * (X @ c.T)
        return np.argmin(d, axis=1).astype(np.int32)

    def arrays(self):
        return {"cluster_centers": self.cluster_centers_}


class ForestArrays:
    """A fitted regression forest as flat node arrays; `predict` = mean over trees of leaf values."""

    ROWS_PER_BLOCK = 4096          # rows walked at once (bounds the (rows, trees) node arrays)

    def __init__(self, left, right, feature, threshold, value, roots):
        self.left, self.right = np.asarray(left, np.int64), np.asarray(right, np.int64)
        self.feature, self.threshold = np.asarray(feature, np.int64), np.asarray(threshold, np.float64)
        self.value = np.asarray(value, np.float64)             # (nodes, n_outputs)
        self.roots = np.asarray(roots, np.int64)               # first node of each tree
        self.n_estimators = len(self.roots)
        self.depth = tree_depth(self.left, self.right, self.roots)
        self.split_feature = np.maximum(self.feature, 0)       # leaves hold -2: never read, kept in range
        self.threshold32 = float32_round_down(self.threshold)

    @classmethod
    def from_sklearn(cls, forest):
        if isinstance(forest, cls):
            return forest
        parts, offset, roots = {k: [] for k in ("left", "right", "feature", "threshold", "value")}, 0, []
        for est in forest.estimators_:
            t = est.tree_
            roots.append(offset)
            leaf = t.children_left == -1
            parts["left"].append(np.where(leaf, -1, t.children_left + offset))
            parts["right"].append(np.where(leaf, -1, t.children_right + offset))
            parts["feature"].append(t.feature)
            parts["threshold"].append(t.threshold)
            parts["value"].append(t.value[:, :, 0])
            offset += t.node_count
        return cls(*(np.concatenate(parts[k]) for k in ("left", "right", "feature", "threshold", "value")), roots)

    def leaves(self, X) -> np.ndarray:
        """(n, n_trees) leaf reached in each tree by each float32 row of X."""
        return walk_forest(np, self.left, self.right, self.split_feature, self.threshold32, self.roots,
                           np.asarray(X, np.float32), self.depth)

    def predict(self, X):
        X = np.asarray(X, np.float32)                          # scikit-learn's trees split float32 inputs
        total = np.zeros((X.shape[0], self.value.shape[1]), np.float64)
        for start in range(0, X.shape[0], self.ROWS_PER_BLOCK):
            rows = slice(start, start + self.ROWS_PER_BLOCK)
            node = self.leaves(X[rows])
            for j in range(self.n_estimators):                 # summed in tree order, as scikit-learn does
                total[rows] += self.value[node[:, j]]
        total /= self.n_estimators
        return total[:, 0] if total.shape[1] == 1 else total

    def arrays(self):
        return {"left": self.left, "right": self.right, "feature": self.feature, "threshold": self.threshold,
                "value": self.value, "roots": self.roots}
