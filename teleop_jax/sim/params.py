"""Plant and controller parameters of the four-channel loop, as a differentiable PyTree.

Every field is a scalar array leaf, so `jax.grad` with respect to any gain, impedance or the wave
impedance works, and changing a value never retraces a jitted rollout. Transfer functions are
written as PI pairs acting on velocity: ``C = p + i/s`` means ``C·V = p·v + i·x``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources
from pathlib import Path

import jax.numpy as jnp
from flax import struct

from ..errors import UserError


@struct.dataclass
class Params:
    """Four-channel loop parameters (SI units: kg, N·s/m, N/m)."""

    # Device impedances Z = mass·s + damping (master, slave).
    master_mass: float = 0.25
    master_damping: float = 0.8
    slave_mass: float = 0.25
    slave_damping: float = 0.8
    # Local position controllers C_m = cm_p + cm_i/s, C_s = cs_p + cs_i/s.
    cm_p: float = 0.0449
    cm_i: float = 1.0
    cs_p: float = 0.0449
    cs_i: float = 1.0
    # Four-channel gains: C1, C4 are PI on velocity; C2, C3, C5, C6 are static force gains.
    c1_p: float = 1.0
    c1_i: float = 1.0
    c2: float = 0.5
    c3: float = 2.1790e-5
    c4_p: float = -1.0
    c4_i: float = -1.0
    c5: float = -5.8165
    c6: float = 0.0038
    # Wave impedance of the channel.
    b: float = 62.1208
    # Operator Z_h = B_h + K_h/s and environment Z_e = B_e + K_e/s (free space, rigid-free operator by default).
    operator_damping: float = 0.0
    operator_stiffness: float = 0.0
    env_damping: float = 0.0
    env_stiffness: float = 0.0

    def astype(self, dtype) -> "Params":
        return Params(**{f.name: jnp.asarray(getattr(self, f.name), dtype) for f in dataclasses.fields(self)})

    def to_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Params))


def paper_params() -> Params:
    """The Experimental Setup values of the paper (Chen et al. 2018 structure, Mitiche et al. 2023 gains)."""
    return Params()


def _shipped_preset(name: str) -> dict[str, float]:
    """The `[params]` table of `presets/NAME.toml`, shipped inside the package. Parsed with `tomllib`
    as `load_preset` does: the simulator imports nothing of `teleop_jax.io` (tests/test_layers.py)."""
    text = resources.files(__package__).joinpath("presets", f"{name}.toml").read_text(encoding="utf-8")
    return {key: float(value) for key, value in tomllib.loads(text)["params"].items()}


# Gains of `teleop-jax design` for contact (presets/designed.toml says where they come from). Stable
# in the contacts they were designed for, where the paper's (1 + C5) < 0 makes the slave diverge
# above K_e ≈ 0.2 N/m.
DESIGNED_GAINS = _shipped_preset("designed")


def designed_params() -> Params:
    """The paper's plant and local controllers with `DESIGNED_GAINS`."""
    return Params(**DESIGNED_GAINS)


PRESETS = {"paper": paper_params, "designed": designed_params}


def params_from_dict(values: dict, base: Params | None = None) -> Params:
    """Overrides on top of `base` (default: the paper preset); unknown names and non-finite values are
    `UserError`s."""
    base = base or paper_params()
    unknown = sorted(set(values) - set(PARAM_NAMES))
    if unknown:
        raise UserError(f"unknown parameter(s) {unknown}; known: {', '.join(PARAM_NAMES)}")
    merged = base.to_dict()
    for name, value in values.items():
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise UserError(f"parameter {name!r} must be a number, got {value!r}") from None
        if not math.isfinite(value):
            raise UserError(f"parameter {name!r} must be finite, got {value}")
        merged[name] = value
    for name in ("master_mass", "slave_mass"):
        if merged[name] <= 0:
            raise UserError(f"parameter {name!r} must be positive, got {merged[name]}")
    if merged["b"] <= 0:
        raise UserError(f"wave impedance b must be positive, got {merged['b']}")
    return Params(**merged)


def load_preset(name_or_path: str) -> Params:
    """A named preset (`paper`) or a TOML file whose `[params]` table (or top level) overrides the paper values.

    The file is parsed with the standard library's `tomllib` here (the simulator does not depend on
    `teleop_jax.io`); a missing, unreadable or malformed file is a one-line `UserError`."""
    if name_or_path in PRESETS:
        return PRESETS[name_or_path]()
    path = Path(name_or_path)
    if not path.is_file():
        raise UserError(f"unknown preset {name_or_path!r}: not one of {sorted(PRESETS)} and no such file")
    try:
        table = tomllib.loads(path.read_text())
    except OSError as err:
        raise UserError(f"cannot read preset file {path}: {err.strerror or err}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise UserError(f"preset file {path} is not valid TOML: {err}") from None
    tables = [k for k, v in table.items() if isinstance(v, dict)]
    if "params" not in table and tables:
        raise UserError(f"preset file {path} has no [params] table (it has [{'], ['.join(tables)}]): put the "
                        "parameters under [params], or at the top level")
    params = table.get("params", table)
    if not isinstance(params, dict):
        raise UserError(f"preset file {path}: [params] must be a table of name = value")
    return params_from_dict(params)


def params_to_toml(params: Params) -> str:
    lines = ["# teleop-jax parameter preset", "[params]"]
    lines += [f"{name} = {value!r}" for name, value in params.to_dict().items()]
    return "\n".join(lines) + "\n"
