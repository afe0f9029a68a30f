"""Channels by name: the one registry the CLI and the configs (simulate, sweep, verify) use.

A name maps to a constructor of a channel value (`teleop_jax.sim.channels` describes the
protocol). ``NAME+pc`` is any registered channel inside the two-port passivity controller
(`sim.passivity.PassivityControlled`). A researcher adds a channel with one class and one line:
``register("my-channel", MyChannel)``.

Constructors take keyword context and ignore what they do not need: the learned channel needs
``run`` (a training run folder) and ``dt``; ``observed-wave`` takes ``noise_sample_time``.
"""

from __future__ import annotations

from typing import Any, Callable

from .errors import UserError
from .sim.channels import LAWS, DelayLineChannel
from .sim.observer import observed_wave
from .sim.passivity import PC_SUFFIX, PassivityControlled


def _learned(run: str | None = None, dt: float | None = None, **_):
    if not run:
        raise UserError("channel 'learned' needs a trained run (--run RUN, or run = \"RUN\" in a config)")
    from .recipes import channel_of_run

    return channel_of_run(run, dt)


def _deployed(run: str | None = None, dt: float | None = None, **_):
    if not run:
        raise UserError("channel 'deployed' needs a trained run (--run RUN, or run = \"RUN\" in a config)")
    from .deploy import deployed_of_run

    return deployed_of_run(run, dt)


def _fir_wave(**_):
    from .sim.fir import FIRWaveChannel, identity_taps

    return FIRWaveChannel(identity_taps(32))


REGISTRY: dict[str, Callable[..., Any]] = {
    **{name: (lambda law: lambda **_: DelayLineChannel(law))(law) for name, law in LAWS.items()},
    # the modified wave law behind the held-noise observer, on the noise's clock (default 0.1 s)
    "observed-wave": lambda noise_sample_time=0.1, **_: observed_wave(sample_time=noise_sample_time),
    "learned": _learned,
    # the run's deployment (`teleop_jax.deploy`): its selected residual behind the observer inside the
    # controller; off the loops and lines it was trained for, the modified wave law or its analytic part
    "deployed": _deployed,
}
BUILTIN = tuple(LAWS)   # the analytic laws, needing no context


def register(name: str, constructor: Callable[..., Any]) -> None:
    if name.endswith(PC_SUFFIX):
        raise UserError(f"channel names may not end in {PC_SUFFIX!r}: that suffix adds the passivity controller")
    REGISTRY[name] = constructor


register("fir-wave", _fir_wave)   # the modified wave with a 32-tap shaping filter at the slave (teleop_jax.sim.fir)


def check_name(spec: str) -> str:
    """`spec` if it names a registered channel (optionally with the controller suffix)."""
    if spec.removesuffix(PC_SUFFIX) not in REGISTRY:
        raise UserError(f"unknown channel {spec!r}; choose from {', '.join(REGISTRY)} "
                        f"(append {PC_SUFFIX!r} for the passivity controller)")
    return spec


def needs_run(spec: str) -> bool:
    return spec.removesuffix(PC_SUFFIX) in ("learned", "deployed")


def make(spec: str, **context):
    """The channel value a name stands for, e.g. ``make("modified-wave+pc")`` or
    ``make("learned", run="runs/demo/run", dt=1e-3)``."""
    check_name(spec)
    channel = REGISTRY[spec.removesuffix(PC_SUFFIX)](**context)
    return PassivityControlled.around(channel) if spec.endswith(PC_SUFFIX) else channel
