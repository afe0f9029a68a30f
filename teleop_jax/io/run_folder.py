"""The one run-folder format: ``manifest.json`` naming every file with its SHA-256, beside the files.

Both recipes' training runs and the learned-channel artifacts (`io/manifest.py`) are such folders,
so one writer and one reader serve them all:

* `write(out, files, manifest, recipe=..., version=...)`: a training run from {name: bytes} and a
  manifest dict, which gains ``format`` (`RUN_FORMAT`), ``version``, ``recipe`` and ``files``
  (name → SHA-256); built under a hidden name and renamed at the end (`atomic.atomic_dir`), so a
  killed run leaves no folder that looks complete. `write_folder` is the same without the three
  labels (for a layout whose manifest carries its own, as the paper recipe's stack artifact does).
* `read(path, recipe=..., version=...)`: (manifest, {name: bytes}) after checking the labels and
  every file; `read_manifest` and `read_files` are its two halves.

Every problem is one line (`UserError`): "run folder X does not exist", "X is not a training run
(no manifest.json)", "X: file F named in the manifest is missing", "X: file F does not match its
SHA-256 in the manifest (altered or corrupt)".
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..errors import UserError
from .atomic import atomic_dir, write_bytes
from .files import read_bytes
from .jsonfile import dumps, read_json, to_jsonable

RUN_FORMAT = "teleop-jax.train-run"
MANIFEST = "manifest.json"


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def write_folder(out, files: dict, manifest: dict) -> Path:
    """`files` (name → bytes, names may hold folders) and `manifest` with ``files`` set to their
    SHA-256s, into `out` atomically; an existing `out` is replaced (the caller has checked it may be)."""
    out = Path(out)
    manifest = dict(manifest, files={name: sha256(data) for name, data in files.items()})
    with atomic_dir(out) as partial:
        for name, data in files.items():
            write_bytes(partial / name, data)
        write_bytes(partial / MANIFEST, dumps(to_jsonable(manifest)).encode())
    return out


def write(out, files: dict, manifest: dict, *, recipe: str, version: int) -> Path:
    """A training run of `recipe` in its layout `version` (`write_folder`)."""
    return write_folder(out, files, dict(manifest, format=RUN_FORMAT, version=version, recipe=recipe))


def read_manifest(path, what: str = "training run") -> dict:
    """The manifest of folder `path`, unchecked beyond being there and a JSON object."""
    root = Path(path)
    if not root.is_dir():
        raise UserError(f"run folder {root} does not exist" if what == "training run" else f"{root} does not exist")
    if not (root / MANIFEST).is_file():
        raise UserError(f"{root} is not a {what} (no {MANIFEST})")
    manifest = read_json(root / MANIFEST)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files", {}), dict):
        raise UserError(f"{root / MANIFEST} is not a manifest (a JSON object with a files table)")
    return manifest


def read_files(path, digests: dict) -> dict:
    """{name: bytes} of the files `digests` names (name → SHA-256), each checked against its digest."""
    root = Path(path)
    data = {}
    for name, digest in digests.items():
        if not (root / name).is_file():
            raise UserError(f"{root}: file {name} named in the manifest is missing")
        data[name] = read_bytes(root / name)
        if sha256(data[name]) != digest:
            raise UserError(f"{root}: file {name} does not match its SHA-256 in the manifest (altered or corrupt)")
    return data


def read(path, *, recipe: str, version: int) -> tuple[dict, dict]:
    """(manifest, {name: bytes}) of a training run of `recipe` written in layout `version`; the
    labels are checked before any file is read, then every file against its SHA-256."""
    root = Path(path)
    manifest = read_manifest(root)
    if manifest.get("format") != RUN_FORMAT or manifest.get("recipe") != recipe:
        raise UserError(f"{root} is not a {recipe}-recipe training run (its manifest says recipe "
                        f"{manifest.get('recipe')!r})")
    if manifest.get("version") != version:
        raise UserError(f"{root} was written as {recipe} run version {manifest.get('version')}; this teleop-jax "
                        f"reads version {version}")
    return manifest, read_files(root, manifest.get("files", {}))
