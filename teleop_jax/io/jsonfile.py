"""JSON files (manifests, metrics, reports, parameter files, checkpoints): one reader with one-line
errors, one writer (atomic), and the one sanitiser that makes numbers JSON-safe."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import UserError, os_error
from .atomic import write_text


def to_jsonable(obj, *, allow_nan: bool = False):
    """`obj` with numpy scalars and arrays as Python numbers and lists, tuples as lists, keys as
    strings. Non-finite floats become None (JSON has no NaN), unless `allow_nan` keeps them (then
    `json` writes NaN / Infinity, which Python's reader takes back: for checkpoints that must
    round-trip exactly)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, allow_nan=allow_nan) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, allow_nan=allow_nan) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist(), allow_nan=allow_nan)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if allow_nan or math.isfinite(value) else None
    return obj


def dumps(obj, *, allow_nan: bool = False, indent: int | None = 2, sort_keys: bool = True) -> str:
    """`json.dumps` of `to_jsonable(obj)`."""
    return json.dumps(to_jsonable(obj, allow_nan=allow_nan), indent=indent, sort_keys=sort_keys,
                      allow_nan=allow_nan)


def write_json(path, obj, *, allow_nan: bool = False, indent: int | None = 2, sort_keys: bool = True) -> None:
    """`obj`, made JSON-safe by `to_jsonable`, written atomically to `path`."""
    write_text(path, dumps(obj, allow_nan=allow_nan, indent=indent, sort_keys=sort_keys))


def read_json(path, what: str = ""):
    """The parsed content of `path`; a missing, unreadable or malformed file is a `UserError` naming it
    (as ``what path``, or the path alone)."""
    path = Path(path)
    label = f"{what} {path}" if what else str(path)
    if not path.is_file():
        raise UserError(f"{label} does not exist")
    try:
        return json.loads(path.read_text())
    except OSError as err:
        raise os_error("read", label, err) from None
    except json.JSONDecodeError as err:
        raise UserError(f"{label} is not valid JSON: {err}") from None
    except UnicodeDecodeError:
        raise UserError(f"{label} is not a text file") from None
