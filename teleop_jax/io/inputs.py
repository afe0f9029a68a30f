"""Loading user arrays (forces, delay profiles) from .npy / .csv with shape and value checks.

Every problem is a one-line `UserError` in our words (numpy's own messages and warnings do not
reach the user): a missing, empty, ragged, non-numeric or corrupt file, a wrong shape, NaN or inf.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UserError, os_error

SUFFIXES = (".npy", ".csv", ".txt")


def _read_npy(path: Path, label: str) -> np.ndarray:
    try:
        with open(path, "rb") as fh:
            magic = fh.read(6)
            if not magic:
                raise UserError(f"{label} is empty")
            if magic != b"\x93NUMPY":
                raise UserError(f"{label} is not a valid .npy file (not written by numpy.save)")
            fh.seek(0)
            values = np.load(fh, allow_pickle=False)
    except OSError as err:
        raise os_error("read", label, err) from None
    except ValueError as err:
        if "pickle" in str(err).lower():
            raise UserError(f"{label} holds Python objects, not numbers; save a float array with numpy.save") from None
        raise UserError(f"{label} is not a valid .npy file (truncated, or not written by numpy.save)") from None
    except EOFError:
        raise UserError(f"{label} is empty") from None
    if not isinstance(values, np.ndarray):
        raise UserError(f"{label} is not a .npy array file")
    if not np.issubdtype(values.dtype, np.number) or np.issubdtype(values.dtype, np.complexfloating):
        raise UserError(f"{label} holds {values.dtype} values; expected real numbers")
    return values


def _read_csv(path: Path, label: str) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8-sig")      # a spreadsheet's byte-order mark is not a number
    except OSError as err:
        raise os_error("read", label, err) from None
    except UnicodeDecodeError:
        raise UserError(f"{label} is not a text file") from None
    rows = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    numbered = [(i + 1, line) for i, line in enumerate(rows) if line]
    if not numbered:
        raise UserError(f"{label} is empty (no numbers in it)")
    delimiter = "," if "," in text else None
    values, width = [], None
    for number, line in numbered:
        cells = [c.strip() for c in line.split(delimiter)]
        if width is None:
            width = len(cells)
        elif len(cells) != width:
            raise UserError(f"{label}: line {number} has {len(cells)} values, the first row has {width} "
                            "(every row of a (B, N) table needs the same N)")
        try:
            values.append([float(c) for c in cells])
        except ValueError:
            bad = next(c for c in cells if not _is_float(c))
            raise UserError(f"{label}: line {number}: {bad!r} is not a number") from None
    out = np.asarray(values, np.float64)
    return out[0] if out.shape[0] == 1 else (out[:, 0] if out.shape[1] == 1 else out)


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def load_array(path, what: str) -> np.ndarray:
    """A float64 array from .npy or .csv (comma or whitespace separated; one row: shape (N,); one
    column: shape (N,); else (B, N), one trajectory per row)."""
    path = Path(path)
    label = f"{what} file {path}"
    if not path.exists():
        raise UserError(f"{label} does not exist")
    if path.is_dir():
        raise UserError(f"{label} is a folder")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        raise UserError(f"{label}: .npz archives are not read; save one array with numpy.save (.npy) or as .csv")
    if suffix not in SUFFIXES:
        raise UserError(f"{label}: expected a .npy or .csv file, got {path.suffix or 'no suffix'}")
    values = _read_npy(path, label) if suffix == ".npy" else _read_csv(path, label)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim not in (1, 2) or values.size == 0:
        raise UserError(f"{label} has shape {values.shape}; expected (N,) or (B, N)")
    if not np.all(np.isfinite(values)):
        bad = np.argwhere(~np.isfinite(values))[0].tolist()
        raise UserError(f"{label} contains NaN or inf (first at index {bad})")
    return values


def check_dataset_file(path, hint: str) -> None:
    """A dataset path that names a file (`hint`: what to do instead, e.g. "pass --data")."""
    if Path(path).is_dir():
        raise UserError(f"dataset {path} is a folder, not a dataset file (PATH.h5 of `teleop-jax generate`); {hint}")
    if not Path(path).is_file():
        raise UserError(f"dataset {path} not found ({hint})")
