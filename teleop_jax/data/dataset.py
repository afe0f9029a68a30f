"""Datasets on disk: loading a stored dataset (`load_dataset` → `StoredDataset`), its summary (what
`teleop-jax data info` prints: `summarize`, `format_summary`) and generating one into a file
(`generate_dataset`), on top of the file format of `teleop_jax.io.store`."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Iterable

import jax
import numpy as np

from ..errors import UserError
from ..io import store
from ..io.atomic import check_output
from .config import DataConfig, config_from_dict
from .generate import SNRAccumulator, assign_kinds, generate_chunks, learning_arrays
from .windows import make_splits, prepare


@dataclasses.dataclass
class StoredDataset:
    """A loaded dataset: its config, arrays (numpy, in memory) and metadata."""

    path: Path
    config: DataConfig
    arrays: dict
    kind_names: list
    meta: dict

    @property
    def kinds(self) -> np.ndarray:
        return self.arrays["kind"]

    @property
    def healthy(self) -> np.ndarray:
        return (self.arrays["status/ideal"] < 0) & (self.arrays["status/disturbed"] < 0)

    def learning_arrays(self):
        return learning_arrays(self.config, self.arrays)

    def prepare(self, **overrides):
        """Splits, scalers and outlier rule (defaults from the stored config; `overrides` such as
        window=, stride=, test_fraction=, validation_fraction=, n_folds=, drop_outliers=,
        outlier_quantile=, outlier_margin=)."""
        c = self.config
        options = dict(window=c.window, stride=c.stride, test_fraction=c.test_fraction,
                       validation_fraction=c.validation_fraction, n_folds=c.n_folds, drop_outliers=c.drop_outliers,
                       outlier_quantile=c.outlier_quantile, outlier_margin=c.outlier_margin)
        unknown = sorted(set(overrides) - set(options))
        if unknown:
            raise UserError(f"unknown preprocessing option(s) {unknown}; known: {', '.join(options)}")
        options.update(overrides)
        if options["window"] > c.n_records:
            raise UserError(f"window {options['window']} is longer than a trajectory ({c.n_records} samples)")
        inputs, targets, names_in, names_out = self.learning_arrays()
        return prepare(inputs, targets, self.healthy, input_names=names_in, target_names=names_out, **options)


def load_dataset(path, *, verify: bool = True, signals: Iterable[str] | None = None) -> StoredDataset:
    """Open and validate a dataset: format, version, completeness, config, schema (every array's
    shape and dtype) and, with `verify`, the content hash over all arrays. `signals` (names such as
    ``disturbed/M1``, ``force``) limits what is kept in memory; kind and status are always kept."""
    config, arrays, kind_names, meta = store.read_dataset(path, config_from_dict, verify=verify, signals=signals)
    return StoredDataset(Path(path), config, arrays, kind_names, meta)


def read_header(path) -> tuple[DataConfig, dict, list]:
    """(config, meta, kind_names) after the schema checks, without reading the arrays."""
    return store.read_header(path, config_from_dict)


# -------------------------------------------------------------------------------------------- summary

PREPARE_LIMIT = 50_000_000  # samples: above this, info skips the outlier pass (it needs the arrays in memory)


def summarize(path, verify: bool = True) -> dict:
    """Everything `data info` prints, as a dict."""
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
    except UserError as err:
        out["windows_before_outlier_rule"] = f"unavailable: {err}"
    if c.n_trajectories * c.n_records <= PREPARE_LIMIT and healthy.any():
        full = load_dataset(path, verify=False, signals=("disturbed/M1", "disturbed/N2", "disturbed/T_f",
                                                         "disturbed/T_b", "ideal/N1", "ideal/M2"))
        prepared = full.prepare()
        out["windows"] = prepared.splits.counts()
        out["outlier_windows_dropped"] = prepared.outlier_windows
        out["input_names"], out["target_names"] = prepared.input_names, prepared.target_names
    if "N2_rx" in c.signals:
        out["received"] = _received(path, c)
    if c.network is not None:
        out["network"] = _network(path, c)
    return out


def _network(path, c) -> dict:
    """The disturbed scenario's packet network: as set, and as realised (the loss draws of every
    trajectory, per direction: the share of packets lost and the mean burst length in packets), and
    the mean and largest age of what each side held."""
    from ..sim.packets import loss_statistics
    from .generate import loss_draws

    lost = loss_draws(c)
    realised = {}
    for name, flags in zip(("forward", "backward"), lost):
        rate, burst = loss_statistics(flags)
        realised[name] = {"packets": int(flags.size), "loss_rate": rate, "mean_burst": burst}
    ds = load_dataset(path, verify=False, signals=("disturbed/age_f", "disturbed/age_b"))
    ages = {d: ds.arrays[f"disturbed/age_{d}"] for d in ("f", "b")}
    return {"packet_period": c.packet_period, "loss": c.loss, "burst": c.burst,
            "model": c.network.describe(c.dt), "realised": realised,
            "mean_age_ms": {f"age_{d}": float(1e3 * a.mean()) for d, a in ages.items()},
            "max_age_ms": {f"age_{d}": float(1e3 * a.max()) for d, a in ages.items()}}


def _received(path, c) -> dict:
    """What each side of the causal channel received, in the disturbed scenario: the arrays, and how
    often (and how late) the sample a constant-delay channel would use had not yet arrived."""
    # what the lines were read at: the delays, or on a packet network the ages held
    read = ("age_f", "age_b") if c.network is not None else ("T_f", "T_b")
    ds = load_dataset(path, verify=False, signals=tuple(f"disturbed/{n}" for n in read))
    late = {d: np.maximum(ds.arrays[f"disturbed/{n}"] - c.delay, 0.0) for d, n in zip(("f", "b"), read)}
    return {"arrays": {"N2_rx": "N2 as the master receives it, read at max(T_b, T0)",
                       "w_rx": "the master's wave output b·M1 + N2_rx as the slave receives it, read at max(T_f, T0)"},
            "late_share": {f"{n}": float(np.mean(late[d] > 0)) for d, n in zip(late, read)},
            "mean_lateness_ms": {f"{n}": float(1e3 * late[d][late[d] > 0].mean()) if (late[d] > 0).any() else 0.0
                                 for d, n in zip(late, read)}}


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
    if "received" in s:
        r = s["received"]
        lines.append("received     " + "; ".join(f"{k}: {v}" for k, v in r["arrays"].items()))
        lines.append("  late       " + ", ".join(f"{d} later than T0 at {100 * r['late_share'][d]:.1f} % of steps "
                                                 f"(by {r['mean_lateness_ms'][d]:.1f} ms on average)"
                                                 for d in r["late_share"]))
    if "network" in s:
        n = s["network"]
        lines.append(f"network      {n['model']} (disturbed scenario; the ideal one on the interpolated line)")
        lines.append("  realised   " + "; ".join(
            f"{d} {100 * r['loss_rate']:.2f} % of {r['packets']} packets lost, mean burst {r['mean_burst']:.2f}"
            for d, r in n["realised"].items()))
        lines.append("  age held   " + ", ".join(f"{k} mean {n['mean_age_ms'][k]:.1f} ms, max {n['max_age_ms'][k]:.0f} ms"
                                                 for k in n["mean_age_ms"]))
    return "\n".join(lines)


def generate_dataset(config: DataConfig, path, *, n_devices: int | None = None, compression: str = "gzip",
                     overwrite: bool = False, progress: Callable | None = None, timings: dict | None = None,
                     prefetch: bool = True) -> str | None:
    """Generate the dataset of `config` and stream it into `path` chunk by chunk; returns the
    content hash. `progress(n_trajectories, n_simulated_steps)` is called after every chunk;
    `timings` (a dict) receives simulate_s (waiting for the simulator), write_s and total_s. With
    `prefetch` the next chunk is simulated while this one is written (two chunks in memory).

    Under ``jax.distributed`` (several processes) every process must call this; they share the
    simulation, process 0 alone writes the file and returns the hash, the others return None."""
    path = Path(path)
    writer = jax.process_index() == 0
    if writer:                                           # before any work starts
        check_output(path, overwrite=overwrite, what="dataset")
    if compression not in store.COMPRESSIONS:
        raise UserError(f"compression must be one of {', '.join(store.COMPRESSIONS)}, got {compression!r}")
    timings = {} if timings is None else timings
    start = time.perf_counter()
    snr = SNRAccumulator(config.signals)
    chunks = generate_chunks(config, n_devices=n_devices, progress=progress, timings=timings, prefetch=prefetch)
    if not writer:
        for _ in chunks:
            pass
        timings["total_s"] = time.perf_counter() - start
        return None
    content_hash = store.write_dataset(path, config, chunks, kinds=assign_kinds(config), snr=snr.result,
                                       compression=compression, overwrite=overwrite,
                                       on_chunk=lambda first, arrays: snr.update(arrays))
    timings["total_s"] = time.perf_counter() - start
    timings["write_s"] = timings["total_s"] - timings.get("simulate_s", 0.0)
    return content_hash
