"""Reading TOML configuration files with one-line errors."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from ..errors import UserError, os_error


def read_toml(path, what: str = "config file") -> dict:
    """The parsed table of `path`; a missing or malformed file is a `UserError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} {path} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except OSError as err:
        raise os_error("read", f"{what} {path}", err) from None
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{what} {path} is not valid TOML: {err}") from None
    except UnicodeDecodeError:
        raise UserError(f"{what} {path} is not a text file") from None


def read_package_toml(package: str, *parts: str) -> dict:
    """The parsed file at `parts` inside `package` (package data: found from an installed package
    as from the source tree). Only `package` is imported to find it, not the folders on the way."""
    return tomllib.loads(resources.files(package).joinpath(*parts).read_text(encoding="utf-8"))
