"""The one way teleop-jax writes a file: beside the target, flushed to disk, then renamed over it.

A killed run never leaves a half-written file under the target's name, and a file that has its
name has its bytes on disk (`fsync` of the file, then of its folder after the rename). Files are
created with the usual permissions, ``0666`` less the process umask (``0644`` under umask 022).

* `atomic_path(target)`: a context manager yielding a temporary path to write (by any library:
  h5py, numpy, text); on a clean exit it becomes `target`, on an error it is removed.
* `write_text`, `write_bytes`, `copy_file`, `save_figure`, `save_npz` (with a progress bar for
  large arrays) on top of it;
  JSON goes through `teleop_jax.io.jsonfile.write_json`.
* `atomic_dir(target)`: the same for a folder (a run folder): built under a hidden sibling name and
  renamed at the end.
* `check_output(path, overwrite=...)`: the checks every command makes on an output path before
  doing any work (see "Outputs" in the README).

Every `OSError` met while writing becomes a one-line `UserError` naming the path.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np

from ..errors import UserError, os_error


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:          # some file systems do not let a folder be opened; nothing to sync then
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _make_parent(target: Path) -> None:
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise os_error("create the folder of", target, err) from None


@contextlib.contextmanager
def atomic_path(target, suffix: str = ""):
    """Yields a fresh temporary path in the target's folder; on success it replaces `target`.

    The temporary file exists (empty, mode 0666 & ~umask) when the block starts, so writers that
    open it again for writing keep those permissions."""
    target = Path(target)
    _make_parent(target)
    if target.is_dir():
        raise UserError(f"cannot write {target}: it is a folder")
    tmp = target.parent / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}{suffix}.tmp"
    try:
        os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    except OSError as err:
        raise os_error("write", target, err) from None
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, target)
        _fsync_dir(target.parent)
    except OSError as err:
        raise os_error("write", target, err) from None
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(target, text: str) -> None:
    with atomic_path(target) as tmp:
        tmp.write_text(text)


def write_bytes(target, data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def copy_file(source, target) -> None:
    """A copy of `source` at `target`, written like every other file (atomically, usual permissions)."""
    try:
        data = Path(source).read_bytes()
    except OSError as err:
        raise os_error("read", source, err) from None
    write_bytes(target, data)


def save_figure(fig, target, **savefig_kwargs) -> None:
    """A matplotlib figure to `target` (format from its suffix: .png, .pdf, .svg), atomically; or,
    `target` a binary file object (a run folder written whole from memory), into it as PNG."""
    if hasattr(target, "write"):
        fig.savefig(target, format="png", **savefig_kwargs)
        return
    fmt = Path(target).suffix.lstrip(".").lower() or "png"
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format=fmt, **savefig_kwargs)


PROGRESS_BYTES = 256 * 2**20       # save_npz shows a progress bar from this many bytes of arrays on
_BLOCK_BYTES = 16 * 2**20


def save_npz(target, arrays: dict, *, compress: bool = True, progress: bool | None = None) -> None:
    """`numpy.savez_compressed` (or `savez`), atomically, written array by array in blocks so that a
    large file shows a progress bar on stderr (`progress=None`: when the arrays hold more than
    `PROGRESS_BYTES` and stderr is a terminal). The file loads with `numpy.load`."""
    # np.ascontiguousarray would make a 0-d array 1-d; a 0-d array is contiguous already
    arrays = {name: (a if a.flags.c_contiguous else np.ascontiguousarray(a))
              for name, a in ((name, np.asarray(value)) for name, value in arrays.items())}
    total = sum(a.nbytes for a in arrays.values())
    show = (total > PROGRESS_BYTES and sys.stderr.isatty()) if progress is None else progress
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="B", unit_scale=True, desc=f"writing {Path(target).name}", file=sys.stderr,
                   dynamic_ncols=True, leave=False)
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    try:
        with atomic_path(target, suffix=".npz") as tmp:
            with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as zf:
                for name, value in arrays.items():
                    if value.dtype.hasobject:
                        raise TypeError(f"array {name!r} holds Python objects; only numeric arrays are saved")
                    with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                        np.lib.format.write_array_header_1_0(fh, np.lib.format.header_data_from_array_1_0(value))
                        flat = value.reshape(-1)
                        step = max(1, _BLOCK_BYTES // max(value.itemsize, 1))
                        for start in range(0, flat.size, step):
                            block = flat[start:start + step]
                            fh.write(block.tobytes())
                            if bar is not None:
                                bar.update(block.nbytes)
    finally:
        if bar is not None:
            bar.close()


@contextlib.contextmanager
def atomic_dir(target):
    """Yields a fresh hidden sibling folder to fill; on success every file in it is flushed to disk
    and the folder is renamed to `target` (replacing an existing `target` folder, which the caller
    must have allowed); on an error it is removed. A killed run leaves no folder under `target`."""
    target = Path(target)
    _make_parent(target)
    tmp = target.parent / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.partial"
    try:
        tmp.mkdir()
    except OSError as err:
        raise os_error("create", target, err) from None
    try:
        yield tmp
        for path in sorted(tmp.rglob("*")):
            if path.is_file():
                _fsync_file(path)
        for folder in sorted({p.parent for p in tmp.rglob("*")} | {tmp}, key=lambda p: -len(p.parts)):
            _fsync_dir(folder)
        old = None
        if target.exists():
            old = target.parent / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.old"
            os.replace(target, old)
        os.replace(tmp, target)
        _fsync_dir(target.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except OSError as err:
        raise os_error("write", target, err) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def check_output(path, *, overwrite: bool = False, folder: bool = False, what: str = "output",
                 suffixes: tuple[str, ...] | None = None) -> Path:
    """Checks an output path before any work starts, and returns it as a `Path`.

    * a file output (`folder=False`) must not be a folder; a folder output must not be a file;
    * with `suffixes`, a file output must end in one of them (e.g. `FIGURE_SUFFIXES` for a plot);
    * an existing output is refused unless `overwrite` (the `--overwrite` flag): for a folder,
      "existing" means "not empty";
    * the first existing folder up the path must be a folder we can create a file in (tried, so
      that /proc or a read-only mount fails here, not after the work; missing folders are created
      when the output is written).
    """
    path = Path(path)
    if suffixes and not folder and path.suffix.lower() not in suffixes:
        raise UserError(f"{what} {path}: expected a file name ending in {' / '.join(suffixes)}, "
                        f"got {path.suffix or 'no suffix'}")
    if path.exists():
        if folder and not path.is_dir():
            raise UserError(f"{what} {path} exists and is not a folder")
        if not folder and path.is_dir():
            raise UserError(f"{what} {path} is a folder; expected a file name")
        if not overwrite and (not folder or any(path.iterdir())):
            raise UserError(f"{what} {path} exists{' and is not empty' if folder else ''}; "
                            "pass --overwrite to replace it")
    parent = path if (folder and path.is_dir()) else path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise UserError(f"{what} {path}: {parent} is a file, not a folder")
    if parent.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{what} {path}: folder {parent} is not writable")
    if parent.is_dir():
        probe = parent / f".teleop-jax-probe.{os.getpid()}.{secrets.token_hex(4)}.tmp"
        try:
            os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
            probe.unlink()
        except OSError as err:
            raise UserError(f"{what} {path}: cannot create a file in {parent}: {err.strerror or err}") from None
    return path


def check_distinct(*outputs: tuple[str, object]) -> None:
    """Refuses two outputs (flag, path) that name the same file: the second would replace the first."""
    seen = {}
    for flag, path in outputs:
        if path is None:
            continue
        key = Path(path).resolve()
        if key in seen:
            raise UserError(f"{seen[key]} and {flag} both name {path}; give each output its own file")
        seen[key] = flag
