"""`verify`'s defaults, read from `default.toml` beside this module (package data): the one source
of the command's setting defaults and of the closed-loop sizes they leave unset."""

from __future__ import annotations

import functools

from ..io.toml import read_package_toml

FILE = "default.toml"


@functools.lru_cache(maxsize=None)
def defaults() -> dict:
    """The parsed `default.toml` (tables verify, sizes, main, extra)."""
    return read_package_toml(__package__, FILE)


def settings() -> dict:
    """The defaults of the command's settings, table [verify] (a setting missing there is unset)."""
    return dict(defaults()["verify"])


def sizes() -> dict:
    """The closed-loop sizes of unset settings, table [sizes]: numbers of rollouts as int, seconds as float."""
    return {k: float(v) if k.endswith("_s") else int(v) for k, v in defaults()["sizes"].items()}
