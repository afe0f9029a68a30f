"""Loading user arrays (forces, delay profiles) from .npy / .csv with shape and value checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UserError


def load_array(path, what: str) -> np.ndarray:
    """A float array from .npy or .csv (comma or whitespace separated); (N,) or (B, N)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{what} file {path} does not exist")
    try:
        if path.suffix == ".npy":
            values = np.load(path, allow_pickle=False)
        elif path.suffix in (".csv", ".txt"):
            text = path.read_text()
            values = np.loadtxt(path, delimiter="," if "," in text else None, ndmin=1)
        else:
            raise UserError(f"{what} file {path}: expected .npy or .csv")
    except UserError:
        raise
    except Exception as err:  # corrupt file: numpy's own message, on one line
        raise UserError(f"{what} file {path} could not be read: {err}") from None
    values = np.asarray(values, dtype=np.float64)
    if values.ndim not in (1, 2) or values.size == 0:
        raise UserError(f"{what} file {path} has shape {values.shape}; expected (N,) or (B, N)")
    if not np.all(np.isfinite(values)):
        bad = np.argwhere(~np.isfinite(values))[0].tolist()
        raise UserError(f"{what} file {path} contains NaN or inf (first at index {bad})")
    return values
