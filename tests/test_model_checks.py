"""Checks that tie the formulas to the simulator: the design's transmitted impedance against a
simulated sine response, the jit boundary's promise of no retracing, and the scenario builder's
shapes."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax.design.problem import transmitted_impedance
from teleop_jax.signals import make_drive
from teleop_jax.sim import SimConfig, paper_params, rollout, simulate

FREQUENCIES = np.array([0.2, 0.5, 2.0])        # Hz
DELAYS = (0.05, 0.2)                           # s


def _phasor(t, y, omega):
    """Complex amplitude X of y ≈ c + Re(X e^{jωt}) (least squares on cos, sin, 1)."""
    basis = np.stack([np.cos(omega * t), np.sin(omega * t), np.ones_like(t)], axis=1)
    (a, b, _), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return a - 1j * b


def _simulated_impedance(dt, delay, duration=30.0, settle=20.0):
    """F_h / V_m at each frequency from the steady state of a float64 rollout driven by sines."""
    n = int(round(duration / dt))
    t = np.arange(n) * dt
    omega = 2 * np.pi * FREQUENCIES
    drive = make_drive(jax.random.PRNGKey(0), jnp.asarray(np.sin(omega[:, None] * t[None])), dt, delay=delay)
    config = SimConfig(n_steps=n, dt=dt, max_delay=0.5, dtype="float64", record=("t", "v_m", "F_h"))
    records, status = simulate(paper_params(), drive, config)
    assert (np.asarray(status) < 0).all()
    tt = np.asarray(records["t"])
    keep = tt >= settle                          # the transient has died out (checked: 10 s windows agree)
    return np.array([_phasor(tt[keep], np.asarray(records["F_h"])[i][keep], omega[i])
                     / _phasor(tt[keep], np.asarray(records["v_m"])[i][keep], omega[i]) for i in range(len(omega))])


def test_transmitted_impedance_is_what_the_simulated_loop_transmits():
    """design.problem.transmitted_impedance, the Lawrence impedance Z_t = F_h / V_h of the loop
    equations at constant delay, against a rollout of the discretised loop driven by sines (free
    space, the paper's gains, no operator impedance so F_h = F_h*): first-order agreement in dt."""
    for delay in DELAYS:
        formula = np.array([complex(transmitted_impedance(paper_params(), 0.0, 0.0, delay, 2 * np.pi * f)[0])
                            for f in FREQUENCIES])
        coarse = np.abs(_simulated_impedance(1e-3, delay) / formula - 1)
        fine = np.abs(_simulated_impedance(5e-4, delay) / formula - 1)
        assert (coarse < 1.5e-3).all(), (delay, coarse)
        np.testing.assert_allclose(coarse / fine, 2.0, rtol=0.15)          # the error halves with dt
    # the delay matters to the formula by much more than that tolerance
    z = [complex(transmitted_impedance(paper_params(), 0.0, 0.0, d, 2 * np.pi * 0.5)[0]) for d in DELAYS]
    assert abs(z[0] / z[1] - 1) > 1e-2


def test_new_values_do_not_retrace_the_rollout():
    """simulate's promise: only SimConfig is static, so new parameters, forces, delays and noise of the
    same shapes reuse the compiled program (counted with chex at a jit boundary like simulate's)."""
    config = SimConfig(n_steps=200, max_delay=0.5, record=("x_m", "E"))
    step = jax.jit(chex.assert_max_traces(lambda p, d: rollout(p, d, config), n=1))
    t = jnp.arange(200) * 1e-3
    for i, (delay, jitter, noise) in enumerate(((0.1, 1e-3, 1.0), (0.2, 2e-3, 0.5), (0.05, 1e-4, 3.0))):
        force = jnp.stack([jnp.sin((i + 1) * t), jnp.cos(t)])
        drive = make_drive(jax.random.PRNGKey(i), force, 1e-3, delay=delay, jitter_variance=jitter,
                           jitter_sample_time=0.05, noise_power=noise)
        params = paper_params().replace(b=50.0 + 10 * i, c5=-5.0 - i)
        records, status = step(params, drive)
        chex.assert_shape(records["x_m"], (2, 200))
        chex.assert_shape(status, (2,))
    chex.clear_trace_counter()


def test_simulate_and_rollout_agree():
    drive = make_drive(jax.random.PRNGKey(1), jnp.ones((3, 100)), 1e-3, delay=0.05)
    config = SimConfig(n_steps=100, max_delay=0.2, dtype="float64", record=("x_m", "x_s", "E"))
    chex.assert_trees_all_close(simulate(paper_params(), drive, config), rollout(paper_params(), drive, config),
                                rtol=1e-12, atol=1e-12)


def test_scenarios_have_the_shapes_they_promise():
    from teleop_jax.errors import UserError
    from teleop_jax.scenario import build_scenario, run_scenario

    s = build_scenario(force="random-sine:amplitude=10", duration=0.3, batch=3, delay=np.full(300, 0.05),
                       jitter=(1e-4, 0.1), noise=(1.0, 0.1), record=("t", "x_m", "T_f"), decimate=3, x64=True)
    chex.assert_shape([s.force, s.delay], (3, 300))
    records, status = run_scenario(s, 0)
    chex.assert_shape(records["x_m"], (3, 100))
    chex.assert_shape(records["t"], (100,))
    chex.assert_shape(status, (3,))
    with pytest.raises(UserError, match="must divide the number of steps 300"):
        build_scenario(force="step", duration=0.3, decimate=7)
    with pytest.raises(UserError, match="far too coarse"):
        build_scenario(force="step", dt=5.0, duration=100.0)
    assert build_scenario(force="step", dt=0.02, duration=1.0).warnings
