"""Reading JSON files (manifests, metrics, parameter files) with one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import UserError


def read_json(path, what: str = ""):
    """The parsed content of `path`; a missing or malformed file is a `UserError` naming it
    (as ``what path``, or the path alone)."""
    path = Path(path)
    label = f"{what} {path}" if what else str(path)
    if not path.is_file():
        raise UserError(f"{label} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise UserError(f"{label} is not valid JSON: {err}") from None
    except UnicodeDecodeError:
        raise UserError(f"{label} is not a text file") from None
