"""Artifact folders (fitted learners, stacks) in the run-folder format (`io/run_folder.py`), their
manifest labelled with format, version and kind instead of a recipe.

`ManifestWriter` collects the files (name → bytes) of an artifact and `manifest` gives its manifest
(format, version, kind, body); `run_folder.write_folder` writes both (into a `new_dir`). `read_manifest` checks
a folder's format, version and kind and every file's digest before anything is loaded, and returns
a `ManifestReader` of its files. Any problem is a one-line `UserError` naming it. What the files
mean is the caller's business (`teleop_jax.ensemble.artifacts` stores fitted learners).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..errors import UserError, os_error
from . import run_folder


def new_dir(path) -> Path:
    """`path` as a new or empty folder (created)."""
    root = Path(path)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise UserError(f"{root} exists and is not empty; artifacts go to a new or empty folder")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise os_error("create", root, err) from None
    return root


class ManifestWriter:
    """The files of an artifact (name → bytes), in memory until `run_folder.write_folder` writes them."""

    def __init__(self):
        self.data = {}

    def bytes(self, rel: str, data: bytes) -> str:
        self.data[rel] = data
        return rel

    def npz(self, rel: str, arrays: dict) -> str:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return self.bytes(rel, buf.getvalue())

    @staticmethod
    def manifest(format: str, version: int, kind: str, body: dict, extra: dict | None = None) -> dict:
        """The manifest without its ``files`` table (`run_folder.write_folder` adds it)."""
        return {"format": format, "version": version, "kind": kind, **body, "extra": extra or {}}


class ManifestReader:
    """The files a checked manifest names, already read and checked (`read_manifest`)."""

    def __init__(self, root: Path, data: dict):
        self.root, self.data = root, data

    def bytes(self, rel: str) -> bytes:
        if rel not in self.data:
            raise UserError(f"{self.root}: manifest names no file {rel!r}")
        return self.data[rel]

    def npz(self, rel: str) -> dict:
        try:
            with np.load(io.BytesIO(self.bytes(rel)), allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except ValueError as err:        # not an npz, or one holding objects
            raise UserError(f"{self.root / rel} is not a valid array file: {err}") from None


def read_manifest(path, format: str, version: int, kind: str, what: str = "artifact"):
    """(manifest dict, ManifestReader) of a folder, after checking format, version, kind and every
    file's SHA-256."""
    root = Path(path)
    manifest = run_folder.read_manifest(root, what=f"{what} folder")
    if manifest.get("format") != format:
        raise UserError(f"{root} holds {manifest.get('format')!r}, not a {format} {what}")
    if manifest.get("version") != version:
        raise UserError(f"{root} was written in {what} format version {manifest.get('version')}; this "
                        f"teleop-jax reads version {version}")
    if manifest.get("kind") != kind:
        raise UserError(f"{root} holds a {manifest.get('kind')!r} {what}, not a {kind!r}")
    return manifest, ManifestReader(root, run_folder.read_files(root, manifest.get("files", {})))
