"""Plain file reads, removals, folders and a lock file, with one-line errors: what code outside
`io` calls instead of touching a path itself (writes go through `atomic`)."""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path

import numpy as np

from ..errors import UserError, os_error


def _label(path: Path, what: str) -> str:
    return f"{what} {path}" if what else str(path)


def read_bytes(path, what: str = "") -> bytes:
    """The bytes of `path`; a missing or unreadable file is a `UserError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{_label(path, what)} does not exist")
    try:
        return path.read_bytes()
    except OSError as err:
        raise os_error("read", _label(path, what), err) from None


def read_text(path, what: str = "") -> str:
    """The text (UTF-8) of `path`; a missing, unreadable or binary file is a `UserError` naming it."""
    try:
        return read_bytes(path, what).decode("utf-8")
    except UnicodeDecodeError:
        raise UserError(f"{_label(Path(path), what)} is not a text file") from None


def read_npz(path, what: str = "") -> dict:
    """Every array of the `.npz` file `path`, loaded (no pickles); one that is not an array file is
    a `UserError`."""
    try:
        with np.load(io.BytesIO(read_bytes(path, what)), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError) as err:
        raise UserError(f"{_label(Path(path), what)} is not a valid array file: {err}") from None


def remove(path) -> None:
    """Remove the file `path` if it is there."""
    try:
        Path(path).unlink(missing_ok=True)
    except OSError as err:
        raise os_error("remove", path, err) from None


def make_dirs(path) -> Path:
    """The folder `path`, created with its parents if missing."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise os_error("create", path, err) from None
    return path


@contextlib.contextmanager
def file_lock(lock):
    """An exclusive lock (`flock`) on the file `lock`, created if missing, held for the block. The
    holder removes the file before it lets go (a waiter that then holds the lock of a removed file
    sees so and takes the new one), so a clean exit leaves no lock file behind."""
    import fcntl          # POSIX only: imported where a lock is taken

    lock = Path(lock)
    make_dirs(lock.parent)
    while True:
        fh = open(lock, "a")
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            same = os.fstat(fh.fileno()).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        fh.close()                                   # held a removed file: take the current one
    try:
        yield
    finally:
        try:
            lock.unlink()
        except FileNotFoundError:
            pass
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()
