"""`--config FILE` and `--set KEY=VALUE`: a command's experiment settings as one table of a TOML file.

A command with many settings keeps a handful of everyday flags and reads the rest from the table
``[NAME]`` of ``--config FILE`` (a named config in ``configs/``, say), each ``--set KEY=VALUE``
then replacing one key. A value is read as TOML (``--set target='"wave"'``, ``--set trust=[3, 4]``)
and else taken as a bare word (``--set target=wave``). Unknown keys are a one-line error naming the
known ones. `resolve` puts the values on the parsed arguments, so the command reads ``args.KEY``;
`to_toml` writes the resolved table beside the command's output, so that a run says how it was made.
"""

from __future__ import annotations

import tomllib

from ..errors import UserError
from ..io.toml import read_toml


def add_arguments(p, name: str, settings: dict) -> None:
    """--config and --set for the settings {key: (default, help[, type])} of table ``[name]`` (the
    type, for a setting unset by default: int or float; else the default's)."""
    keys = "; ".join(f"{k} ({'unset' if s[0] is None else repr(s[0])}): {s[1]}" for k, s in settings.items())
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help=f"settings from the table [{name}] of a TOML file (configs/ holds named ones)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                   help=f"one setting (repeatable, after --config's): {keys}")


def _value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def resolve(args, name: str, settings: dict) -> dict:
    """The settings of `args` (defaults, then --config's table, then every --set), also set as
    attributes of `args`; returns them all, resolved."""
    values = {k: s[0] for k, s in settings.items()}
    kinds = {k: s[2] if len(s) > 2 else type(s[0]) for k, s in settings.items()}
    chosen = {}
    if getattr(args, "config", None):
        table = read_toml(args.config, f"--config of {name}")
        if set(table) != {name}:
            raise UserError(f"--config {args.config}: expected one table [{name}], found "
                            f"{', '.join(f'[{t}]' for t in table) or 'none'}")
        chosen.update(table[name])
    for item in getattr(args, "settings", []):
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set takes KEY=VALUE, got {item!r}")
        chosen[key.strip()] = _value(text.strip())
    unknown = sorted(set(chosen) - set(values))
    if unknown:
        raise UserError(f"unknown {name} setting(s) {unknown}; known: {', '.join(values)}")
    for key, value in chosen.items():
        kind = kinds[key]
        if kind is bool and not isinstance(value, bool):
            raise UserError(f"{name} setting {key} is true or false, got {value!r}")
        if kind in (int, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise UserError(f"{name} setting {key} is a number, got {value!r}")
            if kind is int and not float(value).is_integer():
                raise UserError(f"{name} setting {key} is a whole number, got {value!r}")
            value = kind(value)
        values[key] = value
    for key, value in values.items():
        setattr(args, key, value)
    return values


def toml_value(v) -> str:
    """`v` as a TOML value (what `--set KEY=VALUE` reads back)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def to_toml(name: str, values: dict) -> str:
    """The table ``[name]`` of `values` (None left out: TOML has no null)."""
    lines = [f"[{name}]"] + [f"{k} = {toml_value(v)}" for k, v in values.items() if v is not None]
    return "\n".join(lines) + "\n"
