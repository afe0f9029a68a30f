"""The scenario layer: the conditions `verify` runs, its held-out operator forces and draws, and
the plants they use (contact, the operator's impedance, stiff contact on the designed gains).
Fine-tuning, the deployment's selection, the benchmarks and `verify` take them from here, so
"verify's rollouts" mean one thing. Evaluation itself (`Condition`, `Setup`, the one drive
builder, the one summary) is `teleop_jax.evaluate`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .data.generate import force_of_kind, trajectory_keys
from .errors import UserError
from .evaluate import Condition, Setup
from .sim.packets import GilbertElliott, PacketNetwork
from .sim.params import DESIGNED_GAINS

# A packet network (`sim.packets`, the spec's "Packets"): a packet every 10 ms each way, 10 % of them
# lost in bursts of 10 on average, the receiver holding the newest that arrived.
PACKET_LOSS = PacketNetwork(period=10, loss=GilbertElliott(rate=0.1, burst=10.0))
CONTACT_STIFFNESS = 0.19     # N/m: stable with the paper's gains (the slave goes unstable above ~0.2)
STIFF_CONTACT = dict(env_damping=0.5, env_stiffness=10.0)   # N·s/m, N/m: the stiffest contact of the design
OPERATOR = dict(operator_damping=2.0, operator_stiffness=10.0)   # N·s/m, N/m: a light grip
CONTACT_SUFFIX = ", contact"   # ends the names of `error_source_conditions` in contact
FORCE_SEED, DRAW_SEED = 10_000, 20_000   # verify's held-out forces and draws: offsets from the dataset's seed


def held_out_forces(data_config, n: int, seed: int, n_steps: int):
    """(n, n_steps) operator forces of the dataset's kinds and amplitude, from `seed` (not the
    dataset's: they were never trained on). Kinds are assigned round robin."""

    cfg = data_config.replace(seed=int(seed), duration=n_steps * data_config.dt)
    keys = trajectory_keys(cfg, np.arange(n))
    names = cfg.kind_names()
    kinds = jnp.asarray(np.arange(n) % len(names), jnp.int32)
    return jax.lax.map(lambda a: force_of_kind(cfg, names, *a), (keys, kinds))


def held_out_rollouts(data_config, n: int, duration: float, seed: int = 0) -> tuple[Setup, jnp.ndarray]:
    """Verify's held-out rollouts: the `Setup` (the dataset's step, disturbance timing and noise
    mode; draws from seed s0 + DRAW_SEED + `seed`) and n operator forces of `duration` seconds
    (from s0 + FORCE_SEED + `seed`), s0 the dataset's seed. Every tool that compares channels on
    "verify's rollouts" takes them from here."""
    s0 = int(data_config.seed) + int(seed)
    setup = Setup(duration=duration, dt=data_config.dt, jitter_sample_time=data_config.jitter_sample_time,
                  noise_sample_time=data_config.noise_sample_time, noise_mode=data_config.noise_mode,
                  seed=s0 + DRAW_SEED)
    return setup, held_out_forces(data_config, n, s0 + FORCE_SEED, setup.n_steps)


def default_conditions(data_config, quick: bool = False, networks=None) -> tuple[list[Condition], list[Condition]]:
    """(main, extra) conditions. `main` — the training disturbance — runs at the full size (1 024
    rollouts × 60 s for a causal run); `extra` at a reduced one: contact with K_e = 0.19 N/m under
    the training disturbance, the ideal network, twice the delay, ten times the noise, an operator
    impedance, contact with that operator impedance, and stiff contact (`STIFF_CONTACT`, 50 times
    stiffer) under the training disturbance with the loop's gains from `design`
    (`sim.params.DESIGNED_GAINS`), with which the paper's gains diverge, and the training
    disturbance on a lossy packet network (`PACKET_LOSS`; with `networks`, one condition on each of
    those instead). With `quick`, the training disturbance in free space and in contact. A dataset
    made on a packet network (`data.config.DataConfig.network`) has that network in its training
    disturbance (every condition built on it), so a run trained under loss is verified under it.

    Why contact twice: with a rigid-free operator F_h = F* whatever the channel, so force tracking
    in contact is F* − K_e·x_s and gets better only as the slave presses further, even by drifting
    away from the master (`benchmarks/contact_tradeoff.py`); with the operator's impedance F_h
    depends on what the master feels, as in free space under that impedance."""
    t0, jv, npow = data_config.delay, data_config.jitter_variance, data_config.noise_power
    own = getattr(data_config, "network", None)
    train = dict(delay=t0, jitter_variance=jv, noise_power=npow, **({} if own is None else {"network": own}))
    free = Condition(**train, name="training disturbance")
    contact = Condition(**train, env_stiffness=CONTACT_STIFFNESS, name="training disturbance, contact")
    if quick:
        return [free, contact], []
    extra = [contact, Condition(delay=t0, name="ideal network"),
             Condition(delay=2 * t0, jitter_variance=jv, noise_power=npow, name="twice the delay"),
             Condition(delay=t0, jitter_variance=jv, noise_power=10 * npow if npow > 0 else 1.0,
                       name="ten times the noise"),
             Condition(**train, **OPERATOR, name="operator impedance"),
             dataclasses.replace(contact, **OPERATOR, name="contact, operator impedance"),
             Condition(**train, **STIFF_CONTACT, gains=tuple(DESIGNED_GAINS.items()),
                       name="stiff contact, designed gains"),
             *loss_conditions(train, data_config.dt, networks)]
    return [free], extra


def loss_conditions(train: dict, dt: float, networks=None) -> list[Condition]:
    """The training disturbance `train` on each packet network of `networks` (default `PACKET_LOSS`)."""
    networks = (PACKET_LOSS,) if networks is None else tuple(networks)
    named = lambda n: ("packet loss, 10 % in bursts, 10 ms packets" if n == PACKET_LOSS
                       else f"packet loss: {n.describe(dt)}")
    return [Condition(**dict(train, network=n), name=named(n)) for n in networks]


def error_source_conditions(data_config, env_stiffness: float = 0.0) -> list[Condition]:
    """The training disturbance taken apart, to say where a channel's tracking error comes from: the
    ideal network, jitter alone, noise alone, the whole disturbance, and the whole disturbance with
    the noise on one port only (M1 at the master, N2 at the slave). Same draws in every condition
    (`build_drive`), so each difference is that part's effect alone. With `env_stiffness` K_e > 0
    every condition is in contact with that stiffness (names end in ", contact"): the ideal
    network's row is then the error a channel has in contact without any disturbance."""
    if not (math.isfinite(env_stiffness) and env_stiffness >= 0):
        raise UserError(f"env_stiffness must be a finite K_e >= 0 N/m, got {env_stiffness!r}")
    t0, jv, npow = data_config.delay, data_config.jitter_variance, data_config.noise_power
    npow = npow if npow > 0 else 1.0
    base = dict(delay=t0, env_stiffness=float(env_stiffness))
    suffix = CONTACT_SUFFIX if env_stiffness else ""
    named = lambda name, **kw: Condition(**base, **kw, name=name + suffix)
    return [named("ideal network"),
            named("jitter only", jitter_variance=jv),
            named("noise only", noise_power=npow),
            named("training disturbance", jitter_variance=jv, noise_power=npow),
            named("training disturbance, noise on M1 only", jitter_variance=jv, noise_power=npow,
                  noise_ports=(1.0, 0.0)),
            named("training disturbance, noise on N2 only", jitter_variance=jv, noise_power=npow,
                  noise_ports=(0.0, 1.0))]
