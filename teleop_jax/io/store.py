"""The dataset store: one self-describing, chunked, compressed HDF5 file per dataset.

Layout (format ``teleop-jax-dataset`` version 1)::

    /                     attrs: format, format_version, package_version, config (canonical JSON),
                                 seed, content_hash, complete, snr_db (JSON), compression, kind_names,
                                 n_trajectories, n_samples, sample_time
    /ideal/<signal>       (B, N) float32   ideal rollout (no noise, constant nominal delay)
    /disturbed/<signal>   (B, N) float32   disturbed rollout (held delay jitter, noise on M1, N2)
    /force                (B, N) float32   operator command F_h* (shared by both scenarios)
    /kind                 (B,)   int8      index into kind_names
    /status/ideal         (B,)   int32     -1 healthy, else the first diverged step
    /status/disturbed     (B,)   int32

Every array is chunked one trajectory per chunk (at most 65 536 samples long), shuffled and
compressed (gzip by default), and written chunk by chunk as generation proceeds, so memory stays
bounded by one generation chunk. The file is written under a temporary name in the target folder
and renamed over the target only once it is complete, so a killed run never leaves a file under
the target name. The content hash (SHA-256) covers every array's name, dtype, shape and bytes and
the canonical config; it does not depend on how the file was chunked, compressed or written.
No timestamps are stored: the same config and seed give the same file, byte for byte.

This module is the file format only (the bottom `io` layer): it takes the dataset config as an
object with `to_json()`, `n_trajectories`, `n_records`, `signals`, ... and, when reading, a function
that builds one from the stored dict. `teleop_jax.data.dataset` loads datasets (`load_dataset`,
`StoredDataset`) and drives their generation (`generate_dataset`) on top of it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from .. import __version__
from ..errors import UserError
from .atomic import atomic_path
from .jsonfile import to_jsonable

FORMAT = "teleop-jax-dataset"
FORMAT_VERSION = 2   # 2: the received signals N2_rx, w_rx per scenario (decimate 1)
COMPRESSIONS = ("gzip", "lzf", "none")
_HASH_BLOCK_ROWS = 64


def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover - depends on the environment
        raise UserError("the dataset store needs h5py: pip install 'teleop-jax[learn]' (or pip install h5py)") from None
    return h5py


def array_layout(config) -> dict[str, tuple[tuple[int, ...], str]]:
    """Name -> (shape, dtype) of every array a dataset of `config` holds."""
    b, n = config.n_trajectories, config.n_records
    layout = {}
    for scenario in ("ideal", "disturbed"):
        for name in config.signals:
            layout[f"{scenario}/{name}"] = ((b, n), "float32")
    layout["force"] = ((b, n), "float32")
    layout["kind"] = ((b,), "int8")
    layout["status/ideal"] = ((b,), "int32")
    layout["status/disturbed"] = ((b,), "int32")
    return layout


def _combine_hashes(config_json: str, digests: dict[str, str], layout) -> str:
    top = hashlib.sha256()
    top.update(f"{FORMAT}:{FORMAT_VERSION}\n".encode())
    top.update(config_json.encode())
    for name in sorted(digests):
        shape, dtype = layout[name]
        top.update(f"\n{name}:{dtype}:{'x'.join(map(str, shape))}:{digests[name]}".encode())
    return top.hexdigest()


@dataclasses.dataclass
class _Writer:
    file: object
    layout: dict
    hashers: dict
    rows_written: dict


def _create(h5, path: Path, config, compression: str):
    f = h5.File(path, "w", libver="earliest", track_order=False)
    layout = array_layout(config)
    kwargs = {} if compression == "none" else {"compression": compression, "shuffle": True}
    if compression == "gzip":
        kwargs["compression_opts"] = 4
    for name, (shape, dtype) in layout.items():
        chunks = (1, min(shape[1], 65536)) if len(shape) == 2 else (shape[0],)
        f.create_dataset(name, shape=shape, dtype=dtype, chunks=chunks, track_times=False,
                         fillvalue=np.zeros((), dtype), **kwargs)
    return _Writer(f, layout, {name: hashlib.sha256() for name in layout}, {name: 0 for name in layout})


def write_dataset(path, config, chunks: Iterable[tuple[int, dict]], *, kinds: np.ndarray, snr: Callable[[], dict],
                  compression: str = "gzip", overwrite: bool = False, on_chunk: Callable | None = None) -> str:
    """Write a dataset from ``(first_trajectory, arrays)`` chunks in trajectory order, atomically.

    `kinds` (B,) int8 is written up front; `snr()` is called after the last chunk (the caller's
    accumulator) and stored. Returns the content hash. Chunks must cover every trajectory once,
    in order: anything else is an error and leaves no file behind.
    """
    h5 = _h5py()
    path = Path(path)
    if compression not in COMPRESSIONS:
        raise UserError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    if path.exists() and not overwrite:
        raise UserError(f"{path} exists; pass overwrite (--overwrite) to replace it")
    if path.is_dir():
        raise UserError(f"{path} is a directory")
    with atomic_path(path, suffix=".h5") as tmp:
        w = _create(h5, tmp, config, compression)
        try:
            _write_rows(w, "kind", 0, np.asarray(kinds, np.int8))
            expected_first = 0
            for first, arrays in chunks:
                if first != expected_first:
                    raise ValueError(f"chunk starts at trajectory {first}, expected {expected_first}")
                rows = None
                for name in w.layout:
                    if name == "kind":
                        continue
                    if name not in arrays:
                        raise ValueError(f"chunk at {first} lacks array {name!r}")
                    _write_rows(w, name, first, arrays[name])
                    rows = arrays[name].shape[0]
                expected_first += rows
                if on_chunk is not None:
                    on_chunk(first, arrays)
            incomplete = [n for n, (shape, _) in w.layout.items() if w.rows_written[n] != shape[0]]
            if incomplete:
                raise ValueError(f"chunks did not cover all {config.n_trajectories} trajectories "
                                 f"(arrays {incomplete[:3]} incomplete)")
            digests = {name: h.hexdigest() for name, h in w.hashers.items()}
            content_hash = _combine_hashes(config.to_json(), digests, w.layout)
            attrs = w.file.attrs
            attrs["format"] = FORMAT
            attrs["format_version"] = FORMAT_VERSION
            attrs["package_version"] = __version__
            attrs["config"] = config.to_json()
            attrs["seed"] = config.seed
            attrs["n_trajectories"] = config.n_trajectories
            attrs["n_samples"] = config.n_records
            attrs["sample_time"] = config.sample_time
            attrs["kind_names"] = json.dumps(list(config.kind_names()))
            attrs["compression"] = compression
            attrs["snr_db"] = json.dumps(_snr_json(snr()), sort_keys=True)
            attrs["content_hash"] = content_hash
            attrs["complete"] = True
        finally:
            w.file.close()
    return content_hash


def _snr_json(snr: dict) -> dict:
    """SNR values rounded to 1e-6 dB (a stable attribute), non-finite ones as None."""
    return to_jsonable({k: v if v is None else round(float(v), 6) for k, v in snr.items()})


def _write_rows(w: _Writer, name: str, first: int, values: np.ndarray) -> None:
    shape, dtype = w.layout[name]
    values = np.ascontiguousarray(values, dtype=dtype)
    if values.shape[1:] != shape[1:] or first + values.shape[0] > shape[0]:
        raise ValueError(f"array {name!r}: rows {first}..{first + values.shape[0]} of shape {values.shape} "
                         f"do not fit the stored shape {shape}")
    if first != w.rows_written[name]:
        raise ValueError(f"array {name!r}: rows must be written in order (at {w.rows_written[name]}, got {first})")
    w.file[name][first:first + values.shape[0]] = values
    w.hashers[name].update(values.tobytes())
    w.rows_written[name] += values.shape[0]


# ---- reading ------------------------------------------------------------------------------------
def _bad(path, why: str):
    raise UserError(f"{path}: not a valid teleop-jax dataset: {why}")


def _open(path):
    h5 = _h5py()
    path = Path(path)
    if not path.exists():
        raise UserError(f"dataset {path} does not exist")
    if path.is_dir():
        raise UserError(f"dataset {path} is a directory, expected an HDF5 file")
    try:
        return h5.File(path, "r")
    except OSError as err:
        _bad(path, f"the file cannot be opened as HDF5 (truncated or corrupt?): {str(err).splitlines()[0]}")


def _read_header(path, f, parse_config: Callable[[dict], object]):
    attrs = f.attrs
    if attrs.get("format") != FORMAT:
        _bad(path, f"format attribute is {attrs.get('format')!r}, expected {FORMAT!r}")
    version = int(attrs.get("format_version", -1))
    if version != FORMAT_VERSION:
        _bad(path, f"format version {version} is not supported (this package reads {FORMAT_VERSION})")
    if not bool(attrs.get("complete", False)) or "content_hash" not in attrs:
        _bad(path, "the file is incomplete (its writer did not finish)")
    try:
        config = parse_config(json.loads(attrs["config"]))
    except (ValueError, KeyError, TypeError) as err:
        _bad(path, f"its stored config is invalid: {err}")
    layout = array_layout(config)
    for name, (shape, dtype) in layout.items():
        if name not in f:
            _bad(path, f"array {name!r} is missing")
        d = f[name]
        if tuple(d.shape) != shape or str(d.dtype) != dtype:
            _bad(path, f"array {name!r} has shape {tuple(d.shape)} {d.dtype}, expected {shape} {dtype}")
    meta = {
        "format": FORMAT, "format_version": version, "package_version": str(attrs.get("package_version", "?")),
        "content_hash": str(attrs["content_hash"]), "seed": int(attrs.get("seed", config.seed)),
        "compression": str(attrs.get("compression", "?")),
        "snr_db": json.loads(attrs.get("snr_db", "{}")),
    }
    kind_names = json.loads(attrs.get("kind_names", "[]"))
    return config, layout, meta, kind_names


def _verify(path, f, config, layout, expected: str, keep: set | None):
    arrays, digests = {}, {}
    for name, (shape, _) in layout.items():
        h = hashlib.sha256()
        d = f[name]
        parts = []
        try:
            for start in range(0, shape[0], _HASH_BLOCK_ROWS):
                block = np.ascontiguousarray(d[start:start + _HASH_BLOCK_ROWS])
                h.update(block.tobytes())
                if keep is None or name in keep:
                    parts.append(block)
        except OSError as err:
            _bad(path, f"array {name!r} cannot be read (corrupt data?): {str(err).splitlines()[0]}")
        digests[name] = h.hexdigest()
        if parts:
            arrays[name] = np.concatenate(parts) if len(parts) > 1 else parts[0]
    actual = _combine_hashes(config.to_json(), digests, layout)
    if actual != expected:
        _bad(path, f"content hash mismatch (stored {expected[:12]}…, computed {actual[:12]}…): "
                   "the data were modified or corrupted")
    return arrays


def read_dataset(path, parse_config: Callable[[dict], object], *, verify: bool = True,
                 signals: Iterable[str] | None = None) -> tuple[object, dict, list, dict]:
    """Open and validate a dataset file: format, version, completeness, config (`parse_config` of the
    stored config dict, e.g. `teleop_jax.data.config_from_dict`), schema (every array's shape and
    dtype) and, with `verify`, the content hash over all arrays. `signals` (names such as
    ``disturbed/M1``, ``force``) limits what is kept in memory; kind and status are always kept.
    Returns (config, arrays, kind_names, meta); `teleop_jax.data.load_dataset` wraps it."""
    path = Path(path)
    f = _open(path)
    try:
        config, layout, meta, kind_names = _read_header(path, f, parse_config)
        keep = None
        if signals is not None:
            keep = set(signals) | {"kind", "status/ideal", "status/disturbed"}
            unknown = sorted(keep - set(layout))
            if unknown:
                raise UserError(f"{path}: no array(s) {unknown}; stored: {', '.join(layout)}")
        if verify:
            arrays = _verify(path, f, config, layout, meta["content_hash"], keep)
        else:
            arrays = {}
            for name in layout:
                if keep is None or name in keep:
                    try:
                        arrays[name] = f[name][...]
                    except OSError as err:
                        _bad(path, f"array {name!r} cannot be read (corrupt data?): {str(err).splitlines()[0]}")
        meta["verified"] = bool(verify)
        meta["file_bytes"] = path.stat().st_size
    finally:
        f.close()
    return config, arrays, kind_names, meta


def read_header(path, parse_config: Callable[[dict], object]) -> tuple[object, dict, list]:
    """(config, meta, kind_names) after the schema checks, without reading the arrays."""
    f = _open(path)
    try:
        config, _, meta, kind_names = _read_header(Path(path), f, parse_config)
    finally:
        f.close()
    return config, meta, kind_names


