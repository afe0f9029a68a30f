"""The dataset configuration: one frozen, validated record of everything that fixes a dataset.

A `DataConfig` is checked completely when it is built (`validate`), so a bad value (a negative
noise power, a window longer than a trajectory, an unknown force kind) is an error before any
simulation starts. It round-trips through a plain dict (stored in the dataset file as canonical
JSON) and can be read from TOML: top-level keys or any tables except ``[params]`` are merged into
the flat field set, ``[params]`` overrides the plant parameters (see `teleop_jax.sim.params`),
``[forces.kinds]`` (or ``kinds = {...}``) sets the mix of operator inputs.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from ..errors import UserError
from ..io.toml import read_toml
from ..sim.channels import LAWS
from ..sim.params import params_from_dict

FORCE_KINDS = ("step", "sine", "multisine", "chirp", "spline", "mixture")
RECORD_MODES = {
    # every simulator signal except t (time is rebuilt from dt) for both scenarios
    "full": ("x_m", "v_m", "x_s", "v_s", "F_h", "F_e", "M1", "M2", "N1", "N2", "T_f", "T_b", "E"),
    # only what learning needs: inputs M1, N2, T_f (disturbed) and targets N1, M2 (ideal)
    "learning": ("M1", "M2", "N1", "N2", "T_f", "T_b"),
}
# What each side of the network-causal learned channel receives at every step, read off its lines
# by the channel's own playout logic on the recorded port signals (`sim.received.replay`):
# N2 at the master, the master's wave output w at the slave. Stored when every step is recorded.
RECEIVED = ("N2_rx", "w_rx")
# On a packet network: the age [s] of what the slave (age_f) and the master (age_b) hold at every
# step (`sim.loop.AGE_SIGNALS`; on the ideal scenario's interpolated line, its delay).
AGES = ("age_f", "age_b")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Everything that determines a generated dataset (and the default preprocessing of it)."""

    # scale and time
    n_trajectories: int = 16
    duration: float = 4.0            # s per trajectory
    dt: float = 1e-3                 # s, simulator step
    decimate: int = 1                # keep every k-th step (dataset sample time = dt * decimate)
    # channel and delays
    channel: str = "modified-wave"
    delay: float = 0.1               # s, nominal one-way delay T0 (both scenarios)
    max_delay: float = 1.0           # s, delay-line capacity
    jitter_variance: float = 0.001   # s^2, disturbed scenario: T = max(T0 + T_d, dt), T_d ~ N(0, var)
    jitter_sample_time: float = 2.0  # s, T_d is redrawn every this many seconds and held
    independent_directions: bool = False  # one jitter profile per direction (else shared)
    # packet network of the disturbed scenario (`sim.packets`, the spec's "Packets"): 0 keeps the
    # interpolated delay lines; K >= 1 sends a packet every K steps each way, each side holding the
    # newest that has arrived. `loss`: the share of packets lost per direction; `burst`: their mean
    # burst length in packets (Gilbert-Elliott when > 0, Bernoulli when 0). The ideal scenario stays
    # the interpolated nominal line.
    packet_period: int = 0
    loss: float = 0.0
    burst: float = 0.0
    # noise on M1 and N2 (disturbed scenario only)
    noise_power: float = 1.0         # Simulink band-limited white noise power P: sigma = sqrt(P / Ts)
    noise_sample_time: float = 0.1   # s
    noise_mode: str = "in_loop"      # or "measurement"
    # operator inputs F_h*
    amplitude: float = 100.0         # N, peak force of every generator
    kinds: tuple[tuple[str, float], ...] = (("step", 1.0), ("sine", 1.0), ("spline", 1.0), ("mixture", 1.0))
    min_frequency: float = 0.05      # Hz, sine / multisine / chirp band
    max_frequency: float = 1.0       # Hz
    knot_spacing: float = 2.0        # s, spline knots
    # plant: overrides of the paper parameters (name -> value), stored sorted
    params: tuple[tuple[str, float], ...] = ()
    # what is stored
    record: str = "full"             # "full" rollouts or "learning" signals only
    seed: int = 0
    chunk_trajectories: int = 64     # trajectories simulated and written per chunk (bounds memory)
    # preprocessing defaults (applied at load time; stored so that a dataset carries its recipe)
    window: int = 100                # samples per window
    stride: int = 1                  # samples between window starts
    test_fraction: float = 0.15
    n_folds: int = 5
    validation_fraction: float = 0.10  # of the training part, its last contiguous slice
    drop_outliers: bool = True       # drop windows with a sample outside the fences (fit on training data)
    outlier_quantile: float = 0.001  # fences: [q - m (Q - q), Q + m (Q - q)], q, Q the quantile and 1 - quantile
    outlier_margin: float = 0.5      # m: how far beyond the central range a sample must lie

    def __post_init__(self):
        validate(self)

    # ---- derived quantities -------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def n_records(self) -> int:
        return self.n_steps // self.decimate

    @property
    def sample_time(self) -> float:
        return self.dt * self.decimate

    @property
    def signals(self) -> tuple[str, ...]:
        """Every stored per-scenario signal: the simulator's, plus `RECEIVED` at decimate 1."""
        return self.simulated_signals + (RECEIVED if self.decimate == 1 else ())

    @property
    def simulated_signals(self) -> tuple[str, ...]:
        """The simulator's recorded signals: `RECORD_MODES`, and on a packet network `AGES`."""
        return RECORD_MODES[self.record] + (AGES if self.packet_period else ())

    @property
    def noise_sigma(self) -> float:
        return math.sqrt(self.noise_power / self.noise_sample_time) if self.noise_power > 0 else 0.0

    def kind_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.kinds)

    @property
    def network(self):
        """The disturbed scenario's packet network (`sim.packets.PacketNetwork`), None without one."""
        return network_of(self.packet_period, self.loss, self.burst)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        if not self.packet_period:           # no network: the dict (and content hash) of older datasets
            for name in NETWORK_FIELDS:
                del out[name]
        out["kinds"] = [[name, weight] for name, weight in self.kinds]  # ordered: kind indices refer to it
        out["params"] = {name: value for name, value in self.params}
        return out

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, fixed separators): part of the dataset's content hash."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def replace(self, **changes) -> "DataConfig":
        return config_from_dict({**self.to_dict(), **changes})


NETWORK_FIELDS = ("packet_period", "loss", "burst")
FIELD_NAMES = tuple(f.name for f in dataclasses.fields(DataConfig))
_FIELD_TYPES = {f.name: f.type for f in dataclasses.fields(DataConfig)}


def _fail(message: str):
    raise UserError(f"invalid dataset config: {message}")


def network_of(packet_period: int, loss: float, burst: float, what: str = "packet_period"):
    """The packet network of the settings ``packet_period``, ``loss``, ``burst`` (one spelling for
    every config that takes a network: dataset, sweep, verify, finetune), None for period 0 (the
    interpolated lines). Bad values are one-line `UserError`s."""
    from ..sim.packets import Bernoulli, GilbertElliott, PacketNetwork

    if isinstance(packet_period, bool) or not isinstance(packet_period, int) or packet_period < 0:
        raise UserError(f"{what} must be a whole number of steps >= 0 (0: no packet network), got {packet_period!r}")
    for name, value in (("loss", loss), ("burst", burst)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise UserError(f"{name} must be a finite number, got {value!r}")
    if packet_period == 0:
        if loss or burst:
            raise UserError(f"loss {loss:g} and burst {burst:g} need a packet network: set {what} >= 1 "
                            "(1: a packet every step)")
        return None
    if burst and burst < 1.0:
        raise UserError(f"burst must be 0 (Bernoulli losses) or a mean burst length >= 1 packet, got {burst:g}")
    model = GilbertElliott(float(loss), float(burst)) if burst else Bernoulli(float(loss))
    return PacketNetwork(int(packet_period), model)


def validate(c: DataConfig) -> None:
    """All checks that can be made without simulating; raises UserError with the first problem."""
    def positive(name, allow_zero=False):
        value = getattr(c, name)
        ok = value >= 0 if allow_zero else value > 0
        if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
            _fail(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")

    for name in ("duration", "dt", "delay", "max_delay", "jitter_sample_time", "noise_sample_time",
                 "amplitude", "min_frequency", "max_frequency", "knot_spacing"):
        positive(name)
    for name in ("jitter_variance", "noise_power", "outlier_margin"):
        positive(name, allow_zero=True)
    for name in ("n_trajectories", "decimate", "chunk_trajectories", "window", "stride", "n_folds"):
        value = getattr(c, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            _fail(f"{name} must be a positive integer, got {value!r}")
    if not isinstance(c.seed, int) or isinstance(c.seed, bool) or not 0 <= c.seed < 2**32:
        _fail(f"seed must be an integer in [0, 2^32), got {c.seed!r}")
    if c.n_steps < 1 or abs(c.n_steps * c.dt - c.duration) > 1e-9 * max(1.0, c.duration):
        _fail(f"duration {c.duration} s must be a whole number of steps dt = {c.dt} s")
    if c.n_steps % c.decimate:
        _fail(f"decimate {c.decimate} must divide the number of steps {c.n_steps}")
    if c.min_frequency >= c.max_frequency:
        _fail(f"min_frequency {c.min_frequency} must be below max_frequency {c.max_frequency}")
    if c.channel not in LAWS:
        _fail(f"channel must be one of {list(LAWS)} (an analytic law generates the data), got {c.channel!r}")
    if c.noise_mode not in ("in_loop", "measurement"):
        _fail(f"noise_mode must be 'in_loop' or 'measurement', got {c.noise_mode!r}")
    if c.record not in RECORD_MODES:
        _fail(f"record must be one of {sorted(RECORD_MODES)}, got {c.record!r}")
    for name in ("jitter_sample_time", "noise_sample_time"):
        if getattr(c, name) < c.dt:
            _fail(f"{name} {getattr(c, name)} s is shorter than dt = {c.dt} s")
    # the delay line must hold the nominal delay plus a generous jitter margin (6 sigma)
    worst = c.delay + 6.0 * math.sqrt(c.jitter_variance)
    if worst > c.max_delay:
        _fail(f"max_delay {c.max_delay} s is too short for delay {c.delay} s + 6 sigma jitter "
              f"({worst:.3f} s); raise max_delay")
    if not c.kinds:
        _fail("kinds must name at least one operator-input kind")
    for name, weight in c.kinds:
        if name not in FORCE_KINDS:
            _fail(f"unknown force kind {name!r}; choose from {', '.join(FORCE_KINDS)}")
        if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight >= 0):
            _fail(f"weight of force kind {name!r} must be >= 0, got {weight!r}")
    if sum(w for _, w in c.kinds) <= 0:
        _fail("at least one force kind needs a positive weight")
    if len(set(c.kind_names())) != len(c.kinds):
        _fail("force kinds are listed twice")
    try:
        network_of(c.packet_period, c.loss, c.burst)
    except UserError as err:
        _fail(str(err))
    try:
        params_from_dict(dict(c.params))
    except ValueError as err:
        _fail(str(err))
    # preprocessing: every split must be able to hold at least one window
    if c.window > c.n_records:
        _fail(f"window {c.window} samples is longer than a trajectory ({c.n_records} samples)")
    if not 0 < c.outlier_quantile < 0.5:
        _fail(f"outlier_quantile must be in (0, 0.5), got {c.outlier_quantile}")
    if not 0 < c.test_fraction < 1:
        _fail(f"test_fraction must be in (0, 1), got {c.test_fraction}")
    if not 0 <= c.validation_fraction < 1:
        _fail(f"validation_fraction must be in [0, 1), got {c.validation_fraction}")
    total = c.n_trajectories * c.n_records
    test = total * c.test_fraction
    fit = total * (1 - c.test_fraction) * (1 - c.validation_fraction)
    if test < c.window or fit / c.n_folds < c.window:
        _fail(f"{c.n_trajectories} trajectories x {c.n_records} samples are too few for windows of "
              f"{c.window} in a {c.test_fraction:.0%} test part and {c.n_folds} folds")


def _coerce(name: str, value):
    kind = _FIELD_TYPES[name]
    if name == "kinds":
        if isinstance(value, dict):
            items = value.items()
        elif isinstance(value, (list, tuple)):
            items = [(v, 1.0) if isinstance(v, str) else tuple(v) for v in value]
        else:
            _fail(f"kinds must be a table of kind = weight, got {value!r}")
        return tuple((str(k), float(w)) for k, w in items)
    if name == "params":
        if not isinstance(value, (dict, list, tuple)):
            _fail(f"params must be a table of name = value, got {value!r}")
        items = value.items() if isinstance(value, dict) else value
        return tuple(sorted((str(k), float(v)) for k, v in items))
    if kind == "int":
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, str):
            try:
                value = int(value)
            except ValueError:
                _fail(f"{name} must be an integer, got {value!r}")
        if not isinstance(value, int) or isinstance(value, bool):
            _fail(f"{name} must be an integer, got {value!r}")
        return value
    if kind == "float":
        try:
            value = float(value)
        except (TypeError, ValueError):
            _fail(f"{name} must be a number, got {value!r}")
        return value
    if kind == "bool":
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
        if not isinstance(value, bool):
            _fail(f"{name} must be true or false, got {value!r}")
        return value
    if not isinstance(value, str):
        _fail(f"{name} must be a string, got {value!r}")
    return value


def config_from_dict(values: dict, base: DataConfig | None = None) -> DataConfig:
    """Overrides on top of `base` (default: the field defaults); unknown names are errors."""
    unknown = sorted(set(values) - set(FIELD_NAMES))
    if unknown:
        _fail(f"unknown setting(s) {unknown}; known: {', '.join(FIELD_NAMES)}")
    merged = dataclasses.asdict(base) if base is not None else {}
    merged.update({name: _coerce(name, value) for name, value in values.items()})
    if base is not None:
        merged["kinds"], merged["params"] = tuple(map(tuple, merged["kinds"])), tuple(map(tuple, merged["params"]))
    return DataConfig(**merged)


def parse_overrides(items) -> dict:
    """``NAME=VALUE`` strings (the CLI's ``--set``) as config overrides for `config_from_dict`:
    ``params.NAME=VALUE`` overrides a plant parameter, ``kinds=step:1,sine:2`` the mix of
    operator inputs, any other NAME a field of `DataConfig` (see `FIELD_NAMES`)."""
    out = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq or not name.strip():
            raise UserError(f"--set expects NAME=VALUE, got {item!r}")
        name, value = name.strip(), value.strip()
        if name.startswith("params."):
            out.setdefault("params", {})[name[len("params."):]] = value
        elif name == "kinds":  # kinds=step:1,sine:2
            kinds = {}
            for part in filter(None, value.split(",")):
                kind, _, weight = part.partition(":")
                kinds[kind.strip()] = weight or 1.0
            out["kinds"] = kinds
        else:
            out[name] = value
    return out


# ---- presets ------------------------------------------------------------------------------
# `small`: seconds to generate, for tests and the demo. `paper`: the paper's scale. The paper's test
# set holds 29 948 windows of 100 samples; with stride 1 that is ~200 000 samples in all at dt = 1 ms.
# 40 trajectories x 5 s = 200 000 samples; the last 15 % (6 trajectories) give 6 x 4 901 = 29 406 test
# windows. Amplitude 100 N: with the paper's gains 1 N moves the devices 0.016 m, so M1 from a
# 100 N input is of the order of the noise sigma 3.16 (see docs/data.md for the measured SNR).
PRESETS: dict[str, dict[str, Any]] = {
    "small": dict(n_trajectories=8, duration=2.0, jitter_sample_time=0.5, window=50, stride=5,
                  chunk_trajectories=8, seed=0),
    "paper": dict(n_trajectories=40, duration=5.0, window=100, stride=1, chunk_trajectories=40, seed=0),
}


def preset(name: str) -> DataConfig:
    if name not in PRESETS:
        raise UserError(f"unknown dataset preset {name!r}; choose from {', '.join(sorted(PRESETS))}")
    return config_from_dict(PRESETS[name])


def _flatten_toml(table: dict) -> dict:
    flat: dict[str, Any] = {}
    for key, value in table.items():
        if key == "params" or key == "kinds":
            flat[key] = value
        elif isinstance(value, dict):
            for inner, inner_value in _flatten_toml(value).items():
                if inner in flat:
                    _fail(f"setting {inner!r} is given twice")
                flat[inner] = inner_value
        else:
            if key in flat:
                _fail(f"setting {key!r} is given twice")
            flat[key] = value
    return flat


def load_config(path, overrides: dict | None = None) -> DataConfig:
    """A TOML dataset config. ``preset = "small"`` (or "paper") picks the base; every other key
    (top level or inside any table, e.g. ``[simulation]``, ``[disturbance]``, ``[forces]``,
    ``[preprocessing]``) overrides one field; ``[params]`` overrides plant parameters."""
    flat = _flatten_toml(read_toml(path))
    base_name = flat.pop("preset", None)
    values = dict(PRESETS[base_name]) if base_name is not None and base_name in PRESETS else {}
    if base_name is not None and base_name not in PRESETS:
        raise UserError(f"config file {path}: unknown preset {base_name!r}; choose from {sorted(PRESETS)}")
    values.update(flat)
    values.update(overrides or {})
    return config_from_dict(values)
