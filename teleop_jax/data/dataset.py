"""Datasets on disk: loading a stored dataset (`load_dataset` → `StoredDataset`) and generating one
into a file (`generate_dataset`), on top of the file format of `teleop_jax.io.store`."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..errors import UserError
from ..io import store
from .config import DataConfig, config_from_dict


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
        from .generate import learning_arrays

        return learning_arrays(self.config, self.arrays)

    def prepare(self, **overrides):
        """Splits, scalers and outlier rule (defaults from the stored config; `overrides` such as
        window=, stride=, test_fraction=, validation_fraction=, n_folds=, drop_outliers=,
        outlier_quantile=, outlier_margin=)."""
        from .windows import prepare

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


def generate_dataset(config: DataConfig, path, *, n_devices: int | None = None, compression: str = "gzip",
                     overwrite: bool = False, progress: Callable | None = None, timings: dict | None = None,
                     prefetch: bool = True) -> str | None:
    """Generate the dataset of `config` and stream it into `path` chunk by chunk; returns the
    content hash. `progress(n_trajectories, n_simulated_steps)` is called after every chunk;
    `timings` (a dict) receives simulate_s (waiting for the simulator), write_s and total_s. With
    `prefetch` the next chunk is simulated while this one is written (two chunks in memory).

    Under ``jax.distributed`` (several processes) every process must call this; they share the
    simulation, process 0 alone writes the file and returns the hash, the others return None."""
    import jax

    from ..io.atomic import check_output
    from .generate import SNRAccumulator, assign_kinds, generate_chunks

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
