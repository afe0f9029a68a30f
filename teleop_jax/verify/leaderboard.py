"""One leaderboard: every channel under every condition relative to the modified wave channel.

Every channel of an evaluation runs on the same operator forces and the same delay and noise
draws (`evaluate.build_drive`), so the comparison is paired: the figure of a channel against the
reference is the ratio of their pooled tracking RMS over the rollouts healthy in both, and its 95 %
interval comes from a paired bootstrap over rollouts (the same rollouts resampled for both). A
ratio below 1 tracks better than the modified wave channel. Diverged rollouts and the share passive
are reported beside it (`evaluate.summarise`'s definitions).
"""

from __future__ import annotations

import numpy as np

REFERENCE = "modified-wave"
BOOTSTRAP = 2000         # resamples of the paired bootstrap
LEVEL = 0.95


def _pooled_ratio(num_sq, num_steps, den_sq, den_steps, index=None):
    """sqrt(Σ num_sq / Σ num_steps) / sqrt(Σ den_sq / Σ den_steps) over `index` (axis -1; all if None)."""
    take = (lambda a: a) if index is None else (lambda a: a[..., index])
    with np.errstate(divide="ignore", invalid="ignore"):
        a = take(num_sq).sum(-1) / np.maximum(take(num_steps).sum(-1), 1)
        b = take(den_sq).sum(-1) / np.maximum(take(den_steps).sum(-1), 1)
        return np.sqrt(a / b)


def paired_ratio(mine: dict, reference: dict, key: str, *, resamples: int = BOOTSTRAP, seed: int = 0) -> dict:
    """{"ratio", "low", "high", "se", "rollouts"}: the ratio of `key`'s pooled RMS (``_position_sq``
    or ``_force_sq`` of two `evaluate` rows on the same rollouts) over the rollouts healthy in both,
    its paired bootstrap interval at `LEVEL` and standard error. NaN where no rollout is healthy in
    both or the reference's error is 0."""
    ok = (np.asarray(mine["_status"]) < 0) & (np.asarray(reference["_status"]) < 0)
    idx = np.flatnonzero(ok)
    nan = {"ratio": float("nan"), "low": float("nan"), "high": float("nan"), "se": float("nan"),
           "rollouts": int(idx.size)}
    if idx.size == 0:
        return nan
    a = [np.asarray(x, np.float64)[idx] for x in (mine[key], mine["_steps"], reference[key], reference["_steps"])]
    if not a[2].sum() > 0:
        return nan
    ratio = float(_pooled_ratio(*a))
    draws = np.random.default_rng(seed).integers(0, idx.size, size=(resamples, idx.size))
    boot = _pooled_ratio(*a, index=draws)
    low, high = np.nanquantile(boot, [(1 - LEVEL) / 2, (1 + LEVEL) / 2])
    return {"ratio": ratio, "low": float(low), "high": float(high), "se": float(np.nanstd(boot)),
            "rollouts": int(idx.size)}


def entries(rows: list[dict], condition_names: list[str], reference: str = REFERENCE) -> list[dict]:
    """One entry per (condition, channel) of `evaluate`'s rows (with their per-rollout '_' arrays,
    channel-major over `condition_names`), relative to `reference` under the same condition."""
    n = len(condition_names)
    by = {(r["channel"], condition_names[j % n]): r for j, r in enumerate(rows)}
    out = []
    for name in condition_names:
        ref = by.get((reference, name))
        if ref is None:
            continue
        for (channel, cond), r in by.items():
            if cond != name:
                continue
            entry = {"condition": name, "channel": channel, "rollouts": int(r["n"]),
                     "position_rms_m": r["position_rms_m"], "force_rms_N": r["force_rms_N"],
                     "share_passive": r["share_passive"], "share_diverged": r["share_diverged"],
                     "position": paired_ratio(r, ref, "_position_sq"), "force": paired_ratio(r, ref, "_force_sq")}
            if r.get("fallback"):
                entry["fallback"], entry["fallback_to"] = r["fallback"], r.get("fallback_to", "the modified wave law")
            out.append(entry)
    return out


def _number(v) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.4g}"


def _interval(x: dict) -> str:
    if x["ratio"] is None or not np.isfinite(x["ratio"]):      # None: a NaN read back from verify.json
        return "–"
    return f"{x['ratio']:.3f} [{x['low']:.3f}, {x['high']:.3f}]"


def markdown(table: list[dict], reference: str = REFERENCE) -> list[str]:
    """The leaderboard as a Markdown section."""
    lines = ["## Leaderboard", "",
             f"Position and force tracking RMS relative to the **{reference}** channel on the same rollouts "
             f"(forces and draws), with paired {LEVEL:.0%} bootstrap intervals over rollouts ({BOOTSTRAP} resamples; "
             "rollouts healthy in both); below 1 is better. `+pc`: inside the two-port passivity controller. "
             "*deployed*: the run's deployment (`teleop-jax deploy`).", "",
             "| condition | channel | position ratio [95 %] | force ratio [95 %] | passive | diverged | position RMS [m] |",
             "|---|---|---|---|---|---|---|"]
    for e in table:
        note = f" (not trained for this loop: {e.get('fallback_to', 'the modified wave law')})" if e.get("fallback") else ""
        lines.append(f"| {e['condition']} | {e['channel']}{note} | {_interval(e['position'])} | "
                     f"{_interval(e['force'])} | {100 * e['share_passive']:.1f} % | {100 * e['share_diverged']:.1f} % | "
                     f"{_number(e['position_rms_m'])} |")
    return lines + [""]
