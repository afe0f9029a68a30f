"""Folders described by a manifest: ``manifest.json`` (format, version, kind, body, every file with
its SHA-256) plus the files it names.

`ManifestWriter` writes the files of a new (or empty) folder and then the manifest; `read_manifest`
checks a folder's format, version and kind and every file's digest before anything is loaded, and
returns a `ManifestReader` of its files. Any problem is a one-line `UserError` naming it. What the
files mean is the caller's business (`teleop_jax.ensemble.artifacts` stores fitted learners).
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np

from ..errors import UserError, os_error
from .atomic import write_bytes
from .jsonfile import read_json, write_json

MANIFEST = "manifest.json"


def sha256_file(path: Path) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as err:
        raise os_error("read", path, err) from None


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
    """Files into a new or empty folder, each recorded with its SHA-256; `finish` writes the manifest."""

    def __init__(self, root):
        self.root, self.files = new_dir(root), {}

    def bytes(self, rel: str, data: bytes) -> str:
        write_bytes(self.root / rel, data)
        self.files[rel] = hashlib.sha256(data).hexdigest()
        return rel

    def npz(self, rel: str, arrays: dict) -> str:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return self.bytes(rel, buf.getvalue())

    def finish(self, format: str, version: int, kind: str, body: dict, extra: dict | None = None) -> Path:
        manifest = {"format": format, "version": version, "kind": kind, **body, "extra": extra or {},
                    "files": self.files}
        write_json(self.root / MANIFEST, manifest)
        return self.root


class ManifestReader:
    """The files a checked manifest names (`read_manifest`)."""

    def __init__(self, root: Path, files: dict):
        self.root, self.files = root, files

    def bytes(self, rel: str) -> bytes:
        if rel not in self.files:
            raise UserError(f"{self.root}: manifest names no file {rel!r}")
        try:
            return (self.root / rel).read_bytes()
        except OSError as err:
            raise os_error("read", self.root / rel, err) from None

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
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise UserError(f"{root} is not a {what} folder (no {MANIFEST})")
    manifest = read_json(mpath)
    if not isinstance(manifest, dict) or manifest.get("format") != format:
        got = manifest.get("format") if isinstance(manifest, dict) else None
        raise UserError(f"{root} holds {got!r}, not a {format} {what}")
    if manifest.get("version") != version:
        raise UserError(f"{root} was written in {what} format version {manifest.get('version')}; this "
                        f"teleop-jax reads version {version}")
    if manifest.get("kind") != kind:
        raise UserError(f"{root} holds a {manifest.get('kind')!r} {what}, not a {kind!r}")
    files = manifest.get("files", {})
    for rel, digest in files.items():
        f = root / rel
        if not f.is_file():
            raise UserError(f"{root}: file {rel} named in the manifest is missing")
        if sha256_file(f) != digest:
            raise UserError(f"{root}: file {rel} does not match its SHA-256 in the manifest (altered or corrupt)")
    return manifest, ManifestReader(root, files)
