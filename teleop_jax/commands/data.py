"""`teleop-jax data info PATH`: validate a stored dataset and print its summary."""

from __future__ import annotations

import json

import numpy as np


PREPARE_LIMIT = 50_000_000  # samples: above this, info skips the outlier pass (it needs the arrays in memory)


def add_parser(sub) -> None:
    p = sub.add_parser("data", help="inspect stored datasets", description="Inspect stored datasets.")
    inner = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)
    info = inner.add_parser("info", help="validate a dataset (schema and content hash) and print its summary")
    info.add_argument("path", help="dataset file written by `teleop-jax generate`")
    info.add_argument("--no-verify", action="store_true", help="skip the content-hash check (schema only)")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(func=run_info)


def summarize(path, verify: bool = True) -> dict:
    """Everything `data info` prints, as a dict."""
    from ..data.windows import make_splits
    from ..data.dataset import load_dataset

    ds = load_dataset(path, verify=verify, signals=())
    c, healthy = ds.config, ds.healthy
    kinds = ds.kinds
    out = {
        "path": str(ds.path), "format": f"{ds.meta['format']} v{ds.meta['format_version']}",
        "package_version": ds.meta["package_version"], "content_hash": ds.meta["content_hash"],
        "hash_verified": ds.meta["verified"], "file_bytes": ds.meta["file_bytes"],
        "compression": ds.meta["compression"], "seed": c.seed,
        "trajectories": c.n_trajectories, "samples_per_trajectory": c.n_records,
        "sample_time_s": c.sample_time, "duration_s": c.duration, "record": c.record,
        "signals": list(c.signals),
        "kinds": {name: int((kinds == j).sum()) for j, name in enumerate(ds.kind_names)},
        "amplitude_N": c.amplitude, "nominal_delay_s": c.delay,
        "jitter": {"variance_s2": c.jitter_variance, "sample_time_s": c.jitter_sample_time,
                   "independent_directions": c.independent_directions},
        "noise": {"power": c.noise_power, "sample_time_s": c.noise_sample_time, "sigma": c.noise_sigma,
                  "mode": c.noise_mode},
        "params_overrides": dict(c.params), "channel": c.channel,
        "healthy_trajectories": int(healthy.sum()),
        "diverged": {"ideal": int((ds.arrays["status/ideal"] >= 0).sum()),
                     "disturbed": int((ds.arrays["status/disturbed"] >= 0).sum())},
        "snr_db": ds.meta["snr_db"],
        "preprocessing": {"window": c.window, "stride": c.stride, "test_fraction": c.test_fraction,
                          "validation_fraction": c.validation_fraction, "n_folds": c.n_folds,
                          "drop_outliers": c.drop_outliers, "outlier_quantile": c.outlier_quantile,
                          "outlier_margin": c.outlier_margin},
    }
    keep = np.broadcast_to(healthy[:, None], (c.n_trajectories, c.n_records - c.window + 1))
    try:
        splits = make_splits(c.n_trajectories, c.n_records, c.window, c.stride, c.test_fraction,
                             c.validation_fraction, c.n_folds, keep)
        out["windows_before_outlier_rule"] = splits.counts()
    except ValueError as err:
        out["windows_before_outlier_rule"] = f"unavailable: {err}"
    if c.n_trajectories * c.n_records <= PREPARE_LIMIT and healthy.any():
        full = load_dataset(path, verify=False, signals=("disturbed/M1", "disturbed/N2", "disturbed/T_f",
                                                         "disturbed/T_b", "ideal/N1", "ideal/M2"))
        prepared = full.prepare()
        out["windows"] = prepared.splits.counts()
        out["outlier_windows_dropped"] = prepared.outlier_windows
        out["input_names"], out["target_names"] = prepared.input_names, prepared.target_names
    return out


def _fmt_windows(counts) -> str:
    if isinstance(counts, str):
        return counts
    order = ["training", "fit", "validation", "test"] + sorted(k for k in counts if k.startswith("fold"))
    return ", ".join(f"{k} {counts[k]}" for k in order if k in counts)


def format_summary(s: dict) -> str:
    snr = "  ".join(f"{k} {v:+.1f} dB" if v is not None else f"{k} n/a" for k, v in s["snr_db"].items())
    lines = [
        f"dataset      {s['path']}  ({s['file_bytes'] / 2**20:.1f} MiB, {s['compression']})",
        f"format       {s['format']}, written by teleop-jax {s['package_version']}",
        f"content hash {s['content_hash']}  ({'verified' if s['hash_verified'] else 'NOT verified'})",
        f"trajectories {s['trajectories']} x {s['samples_per_trajectory']} samples "
        f"({s['duration_s']:g} s at {s['sample_time_s'] * 1e3:g} ms), record={s['record']}, seed {s['seed']}",
        "kinds        " + ", ".join(f"{k} {v}" for k, v in s["kinds"].items()) + f"; amplitude {s['amplitude_N']:g} N",
        f"delay        T0 {s['nominal_delay_s']:g} s, jitter var {s['jitter']['variance_s2']:g} s^2 held "
        f"{s['jitter']['sample_time_s']:g} s" + (" (per direction)" if s["jitter"]["independent_directions"] else ""),
        f"noise        power {s['noise']['power']:g}, sample time {s['noise']['sample_time_s']:g} s "
        f"(sigma {s['noise']['sigma']:.3g}), {s['noise']['mode']}",
        f"channel      {s['channel']}, params overrides {s['params_overrides'] or 'none'}",
        f"health       {s['healthy_trajectories']}/{s['trajectories']} healthy "
        f"(diverged: ideal {s['diverged']['ideal']}, disturbed {s['diverged']['disturbed']})",
        f"SNR          {snr}   [10 log10(sum ideal^2 / sum (disturbed - ideal)^2)]",
        f"windows      {s['preprocessing']['window']} samples, stride {s['preprocessing']['stride']}",
    ]
    if "windows" in s:
        lines.append("  kept       " + _fmt_windows(s["windows"]))
        lines.append("  outliers   " + _fmt_windows(s["outlier_windows_dropped"])
                     + f"  (fences {s['preprocessing']['outlier_quantile']:g}/{1 - s['preprocessing']['outlier_quantile']:g}"
                     f" quantiles + {s['preprocessing']['outlier_margin']:g} x range, fit on the fit part)")
    else:
        lines.append("  before outlier rule  " + _fmt_windows(s["windows_before_outlier_rule"]))
    return "\n".join(lines)


def run_info(args) -> int:
    summary = summarize(args.path, verify=not args.no_verify)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0
