"""The channel protocol: network causality, energy and the passivity controller, for every channel
the registry offers (the learned channel's own run-based tests are in test_learned_channel.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import registry
from teleop_jax.evaluate import PASSIVE_RELATIVE, passive_tolerance
from teleop_jax.signals import forces, make_drive
from teleop_jax.sim import (DelayLineChannel, Drive, Held, PassivityControlled, SimConfig, WindowChannel,
                            paper_params, simulate)

DT = 1e-3
ANALYTIC = [name + pc for name in registry.BUILTIN for pc in ("", registry.PC_SUFFIX)]


def _mixture(n, batch=2, seed=0, amplitude=100.0):
    t = jnp.arange(n) * DT
    return jax.vmap(lambda k: forces.random_mixture(k, t, amplitude))(jax.random.split(jax.random.PRNGKey(seed), batch))


def _constant(force, delay, noise=None):
    batch, n = force.shape
    line = Held(jnp.full((batch, 1), delay), n)
    noise = Held(jnp.zeros((batch, 1, 2)), n) if noise is None else Held(noise, 1)
    return Drive(force, line, line, noise)


def _first_difference(a, b):
    """Index of the first step where any trajectory's values differ (bit for bit), or None."""
    differs = np.any(np.asarray(a) != np.asarray(b), axis=0)
    return int(np.argmax(differs)) if differs.any() else None


def assert_network_causal(channel, delay=0.05, k0=400, n=900, batch=1, dtype="float64", record=None, max_delay=0.2):
    """Change what one side puts in from step k0 on; the other side must not see it before k0 + T.

    Master side: the operator force from k0. The slave's M2 and x_s stay bit-identical before
    k0 + T_f and differ after. Slave side: noise on N2 from k0 (an input at the slave port). The
    master's N1 and x_m stay bit-identical before k0 + T_b and differ after. "Before k0 + T" is
    before step k0 + ⌊T/dt⌋: the lines are read as Simulink's variable transport delay reads them,
    by linear interpolation at t − T, whose newer point at a fractional delay is the sample sent
    ⌊T/dt⌋ steps ago (and T/dt itself is computed in the rollout's float type).
    """
    lag = int(np.floor(np.float32(delay) / np.float32(DT))) if dtype == "float32" else int(np.floor(delay / DT))
    config = SimConfig(n_steps=n, max_delay=max_delay, dtype=dtype, divergence_threshold=1e12,
                       **({"record": record} if record else {}))
    force = _mixture(n, batch=batch, amplitude=20.0)
    run = lambda drive: simulate(paper_params(), drive, config, channel)[0]
    quiet = jnp.zeros((batch, n, 2))                       # per-step tables: one compiled program for all three
    base = run(_constant(force, delay, quiet))
    pushed = run(_constant(force.at[:, k0:].add(5.0), delay, quiet))
    for name in ("M2", "x_s"):
        first = _first_difference(base[name], pushed[name])
        assert first is not None and first >= k0 + lag, (name, first, k0 + lag)
    kicked = run(_constant(force, delay, quiet.at[:, k0:, 1].set(0.5)))
    for name in ("N1", "x_m"):
        first = _first_difference(base[name], kicked[name])
        assert first is not None and first >= k0 + lag, (name, first, k0 + lag)


@pytest.mark.parametrize("name", ANALYTIC)
def test_every_registered_analytic_channel_is_network_causal(name):
    channel = registry.make(name)
    assert channel.causal
    assert_network_causal(channel)


def _now(params, history, state):
    """The modified wave law at zero delay from the window's current row: reads N2 now at the master."""
    m1, n2 = history[-1, 0], history[-1, 1]
    return params["b"] * m1 + n2, m1, state


def test_the_causality_check_catches_a_channel_that_reads_the_other_port_now():
    channel = WindowChannel({"b": 62.1208}, (), _now, window=1)
    assert not channel.causal
    with pytest.raises(AssertionError):
        assert_network_causal(channel)


# --------------------------------------------------------------------------- energy

@pytest.mark.parametrize("name", ["modified-wave", "wave"])
def test_wave_channels_are_passive_at_constant_delay(name):
    n = 6_000
    force = _mixture(n, batch=3, seed=1)
    line = Held(jnp.asarray([[0.0], [0.1], [0.5]]), n)
    drive = Drive(force, line, line, Held(jnp.zeros((3, 1, 2)), n))
    r, status = simulate(paper_params(), drive, SimConfig(n_steps=n, max_delay=0.6, dtype="float64",
                                                          record=("E",)), registry.make(name))
    energy = np.asarray(r["E"])
    assert (np.asarray(status) == -1).all() and energy.max() > 1.0
    assert energy.min() >= -1e-9 * energy.max()


def test_pure_delay_is_not_passive():
    n = 4_000
    r, _ = simulate(paper_params(), _disturbed(n), SimConfig(n_steps=n, max_delay=0.5, dtype="float64", record=("E",)),
                    registry.make("pure-delay"))
    assert float(np.nanmin(np.asarray(r["E"]))) < -1.0


# --------------------------------------------------------------------------- the passivity controller

def _active_master(b, m1, n2, read_forward, read_backward):
    """The modified wave law with a negative wave impedance at the master: P_m = −(b/2)·M1² + ...,
    so the channel pours energy into the master port."""
    n1 = -0.5 * b * m1 + read_backward(n2)
    return n1, (read_forward(n1) - n2) / b, n1, n2


def _active_slave(b, m1, n2, read_forward, read_backward):
    """Pure delay amplified twice towards the slave: the slave port gets energy nobody put in."""
    return read_backward(n2), 2.0 * read_forward(m1), m1, n2


ACTIVE = {"master": DelayLineChannel(_active_master), "slave": DelayLineChannel(_active_slave)}


def _disturbed(n, batch=4, seed=3):
    return make_drive(jax.random.PRNGKey(seed), _mixture(n, batch, seed), DT, delay=0.1, jitter_variance=0.001,
                      jitter_sample_time=0.5, noise_power=1.0)


@pytest.mark.parametrize("shares", [(0.0, 0.0), (1.0, 1.0), (0.3, 0.8)])
@pytest.mark.parametrize("port", sorted(ACTIVE))
def test_the_controller_keeps_a_channel_that_generates_energy_passive(port, shares):
    n = 3_000
    drive = _disturbed(n)
    config = SimConfig(n_steps=n, max_delay=0.5, dtype="float64", divergence_threshold=1e12,
                       record=("E", "M1", "N1", "M2", "N2"))
    raw, _ = simulate(paper_params(), drive, config, ACTIVE[port])
    controller = PassivityControlled(ACTIVE[port], master_share=shares[0], slave_share=shares[1])
    controlled, status = simulate(paper_params(), drive, config, controller)
    assert float(np.nanmin(np.asarray(raw["E"]))) < -1.0                 # the channel really is active
    energy = np.asarray(controlled["E"])
    assert np.isfinite(energy).all()
    step_scale = DT * float(np.max(np.abs(np.asarray(controlled["M1"] * controlled["N1"]))))
    assert energy.min() >= -1e-9 * max(step_scale, 1.0)


def test_the_controller_keeps_a_long_float32_rollout_passive_to_evaluates_tolerance():
    """20 s in float32 around a channel that pours energy into the master port: the float sums of
    the port energies once drifted by millijoules (min E −4 mJ here, 20 times `evaluate`'s
    tolerance), and the controller let out what rounding had added. Compensated sums and a
    rounding margin on the budgets (`sim.rounding`, `sim.passivity._budget`) keep it passive as
    `verify` judges it."""
    n = 20_000
    config = SimConfig(n_steps=n, max_delay=0.5, record=("E",), divergence_threshold=1e12)
    r, status = simulate(paper_params(), _disturbed(n, batch=8), config, PassivityControlled(ACTIVE["master"]))
    assert (np.asarray(status) == -1).all()
    energy = np.asarray(r["E"], np.float64)
    assert energy.min() >= -passive_tolerance(np.abs(energy).max())


@pytest.mark.parametrize("dtype, tolerance", [("float64", 1e-9), ("float32", PASSIVE_RELATIVE)])
@pytest.mark.parametrize("name", registry.BUILTIN)
def test_every_analytic_channel_with_the_controller_stays_passive_under_the_paper_disturbance(name, dtype, tolerance):
    n = 4_000
    config = SimConfig(n_steps=n, max_delay=0.5, dtype=dtype, record=("E",), divergence_threshold=1e12)
    r, _ = simulate(paper_params(), _disturbed(n, batch=8), config, registry.make(name + registry.PC_SUFFIX))
    energy = np.asarray(r["E"], np.float64)
    assert energy.min() >= -tolerance * max(1.0, energy.max())


def test_the_controller_leaves_the_modified_wave_channel_alone_at_constant_delay():
    n = 3_000
    drive = _constant(_mixture(n, batch=2), 0.1)
    config = SimConfig(n_steps=n, max_delay=0.5, dtype="float64")
    plain, _ = simulate(paper_params(), drive, config, registry.make("modified-wave"))
    controlled, _ = simulate(paper_params(), drive, config, registry.make("modified-wave+pc"))
    for name in ("x_m", "x_s", "N1", "M2", "E"):       # (the two programs may round their last bits apart)
        np.testing.assert_allclose(np.asarray(controlled[name]), np.asarray(plain[name]), rtol=1e-12, atol=1e-12,
                                   err_msg=name)


def _active_now(params, history, state):
    """Negative wave impedance at zero delay, from the window's current row."""
    m1, n2 = history[-1, 0], history[-1, 1]
    return -0.5 * params["b"] * m1 + n2, m1, state


def test_a_passive_channel_can_still_leave_an_unstable_loop():
    """The controller's E ≥ 0 is at the channel's ports, which the four-channel controllers make
    different from the devices' power ports: passivity of the channel is evidence, not proof."""
    n = 2_000
    force = jnp.sin(2 * jnp.pi * 0.5 * jnp.arange(n) * DT)[None] * 10.0
    channel = WindowChannel({"b": 62.1208}, (), _active_now, window=1)
    config = SimConfig(n_steps=n, max_delay=0.5, dtype="float64", divergence_threshold=1e12)
    _, status = simulate(paper_params(), _constant(force, 0.0), config, channel)
    assert int(status[0]) >= 0                                  # without the controller it blows up
    r, status = simulate(paper_params(), _constant(force, 0.0), config, PassivityControlled(channel))
    assert int(status[0]) == -1 and float(np.min(np.asarray(r["E"]))) >= -1e-9
    x = np.abs(np.asarray(r["x_m"][0]))
    assert x[-500:].max() > 10 * x[:500].max()


def test_registry_names_and_errors():
    assert set(registry.BUILTIN) <= set(registry.REGISTRY)
    assert isinstance(registry.make("wave+pc"), PassivityControlled)
    with pytest.raises(ValueError, match="unknown channel"):
        registry.make("telepathy")
    with pytest.raises(ValueError, match="needs a trained run"):
        registry.make("learned")
