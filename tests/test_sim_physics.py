"""The model spec's sanity facts, invariants and reference agreement of the simulator."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import registry
from teleop_jax.reference import simulate_numpy
from teleop_jax.signals import forces, make_drive
from teleop_jax.sim import Drive, Held, SimConfig, paper_params, simulate
from teleop_jax.sim.rounding import add_compensated

DT = 1e-3


def constant_drive(force, delays):
    """Forces (B, N); one constant delay per trajectory, both directions, no noise."""
    force = jnp.asarray(force)
    batch, n = force.shape
    line = Held(jnp.asarray(delays, float).reshape(batch, 1), hold_steps=n)
    return Drive(force, line, line, Held(jnp.zeros((batch, 1, 2)), hold_steps=n))


def times(n, dt=DT):
    return jnp.arange(n) * dt


@pytest.fixture(scope="module")
def step_response():
    n = 20_000
    drive = constant_drive(forces.step(times(n), 1.0, 1.0)[None], [0.1])
    records, status = simulate(paper_params(), drive, SimConfig(n_steps=n, dtype="float64"))
    return jax.tree.map(np.asarray, records), np.asarray(status)


def test_unit_step_settles_where_the_spec_says(step_response):
    r, status = step_response
    assert status.tolist() == [-1]
    p = paper_params()
    expected = (1 + p.c6 - p.b * p.c3) / p.b
    assert r["x_m"][0, -1] == pytest.approx(expected, rel=2e-3)  # 0.01614 m
    assert r["x_s"][0, -1] == pytest.approx(expected, rel=3e-3)
    assert r["N1"][0, -1] == pytest.approx(0.988, abs=1e-3)
    assert r["M2"][0, -1] == pytest.approx(0.0162, abs=1e-4)
    assert r["M1"][0, -1] == pytest.approx(r["M2"][0, -1], rel=1e-6)
    assert r["N2"][0, -1] == pytest.approx(-0.0162, abs=1e-4)


def test_slave_follows_about_one_delay_behind(step_response):
    r, _ = step_response
    t = np.asarray(times(r["x_m"].shape[1]))
    half = 0.5 * r["x_m"][0, -1]
    lag = t[np.argmax(r["x_s"][0] > half)] - t[np.argmax(r["x_m"][0] > half)]
    assert 0.05 < lag < 0.3


def test_zero_delay_makes_m2_equal_m1():
    n = 5_000
    drive = constant_drive(forces.random_mixture(jax.random.PRNGKey(3), times(n), 50.0)[None], [0.0])
    r, status = simulate(paper_params(), drive, SimConfig(n_steps=n, dtype="float64"))
    assert status.tolist() == [-1]
    np.testing.assert_allclose(r["M2"], r["M1"], rtol=1e-9, atol=1e-12)


def test_channel_energy_never_negative_at_constant_delays_0_to_2_s():
    n = 8_000
    delays = [0.0, 0.0005, 0.1, 0.25, 0.5, 1.0, 1.5, 2.0]
    keys = jax.random.split(jax.random.PRNGKey(0), len(delays))
    force = jax.vmap(lambda k: forces.random_mixture(k, times(n), 100.0))(keys)
    r, status = simulate(paper_params(), constant_drive(force, delays), SimConfig(n_steps=n, max_delay=2.0, dtype="float64"))
    assert (np.asarray(status) == -1).all()
    energy = np.asarray(r["E"])
    assert energy.max() > 1.0  # the check is not vacuous: energy did flow
    assert energy.min(axis=1).min() >= -1e-9 * energy.max()


@pytest.mark.parametrize("delay, expected", [(0.1, 0.005), (1.0, 0.04)])
def test_modified_channel_reproduces_m1_one_delay_later(delay, expected):
    n = 30_000
    drive = constant_drive(forces.sine(times(n), 1.0, 0.2)[None], [delay])
    r, _ = simulate(paper_params(), drive, SimConfig(n_steps=n, dtype="float64", record=("M1", "M2")))
    lag = int(round(delay / DT))
    m1, m2 = np.asarray(r["M1"][0]), np.asarray(r["M2"][0])
    ratio = np.linalg.norm(m2[lag:] - m1[:-lag]) / np.linalg.norm(m2[lag:])
    assert expected * 0.6 < ratio < expected * 1.4


def test_contact_and_pure_delay_are_reported_as_diverged():
    n = 30_000
    force = forces.step(times(n), 1.0, 1.0)[None]
    drive = constant_drive(force, [0.1])
    config = SimConfig(n_steps=n, divergence_threshold=1e3, dtype="float64")
    _, status = simulate(paper_params().replace(env_stiffness=0.5), drive, config)
    assert 0 < int(status[0]) < n
    r, status = simulate(paper_params(), constant_drive(force, [0.0]),
                         SimConfig(n_steps=n, divergence_threshold=1e3, dtype="float64"), registry.make("pure-delay"))
    k = int(status[0])
    assert 0 < k < n
    x = np.asarray(r["x_m"][0])
    # step k is the first whose state crossed the threshold: its record shows it, later ones are NaN
    assert np.isfinite(x[:k + 1]).all() and np.isnan(x[k + 1:]).all()
    assert np.abs(x[k]) >= 1e3 and np.abs(x[:k]).max() < 1e3
    _, status = simulate(paper_params(), drive, config)  # the modified channel with the same threshold is fine
    assert status.tolist() == [-1]


def test_original_wave_form_drifts():
    n = 20_000
    r, status = simulate(paper_params(), constant_drive(forces.step(times(n), 1.0, 1.0)[None], [0.1]),
                         SimConfig(n_steps=n, dtype="float64", record=("x_m",)), registry.make("wave"))
    x = np.asarray(r["x_m"][0])
    assert x[-1] > 10 * 0.01614 and x[-1] > x[n // 2]


@pytest.mark.parametrize("name", registry.BUILTIN)
def test_first_order_convergence_as_dt_shrinks(name):
    def final_positions(dt):
        n = int(round(4.0 / dt))
        drive = constant_drive(forces.sine(times(n, dt), 1.0, 0.5)[None], [0.1])
        r, _ = simulate(paper_params(), drive, SimConfig(n_steps=n, dt=dt, dtype="float64", record=("x_s",)),
                        registry.make(name))
        return np.asarray(r["x_s"][0])[:: int(round(0.004 / dt))]

    reference = final_positions(0.125e-3)
    errors = [np.abs(final_positions(dt) - reference).max() for dt in (4e-3, 2e-3, 1e-3)]
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    assert all(1.7 < q < 2.6 for q in ratios), ratios


@pytest.mark.parametrize("name", registry.BUILTIN)
def test_jitted_batch_matches_plain_numpy_loop_in_float64(name):
    n = 1_500
    t = times(n)
    force = jnp.stack([forces.step(t, 100.0, 0.3), forces.sine(t, 80.0, 0.7),
                       forces.random_spline(jax.random.PRNGKey(1), t, 100.0, 0.4)])
    drive = make_drive(jax.random.PRNGKey(0), force, DT, jitter_variance=0.001, jitter_sample_time=0.3, noise_power=1.0)
    drive = drive.replace(delay_backward=Held(drive.delay_forward.values[::-1], drive.delay_forward.hold_steps))
    params = paper_params().replace(env_stiffness=0.05, env_damping=0.02, operator_damping=0.3, operator_stiffness=0.2)
    r, status = simulate(params, drive, SimConfig(n_steps=n, dtype="float64"), registry.make(name))
    per_step = lambda h: np.asarray(h.values)[:, np.minimum(np.arange(n) // h.hold_steps, h.values.shape[1] - 1)]
    ref = simulate_numpy(params.to_dict(), np.asarray(force), per_step(drive.delay_forward),
                         per_step(drive.delay_backward), per_step(drive.noise), DT, law=name)
    assert (np.asarray(status) == -1).all()
    for name, expected in ref.items():
        np.testing.assert_allclose(np.asarray(r[name]), expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max(), err_msg=name)


def test_float32_default_is_close_to_float64():
    n = 4_000
    drive = make_drive(jax.random.PRNGKey(0), forces.sine(times(n), 100.0, 0.3)[None], DT,
                       jitter_variance=0.001, noise_power=1.0)
    r32, _ = simulate(paper_params(), drive, SimConfig(n_steps=n, record=("x_s", "E")))
    r64, _ = simulate(paper_params(), drive, SimConfig(n_steps=n, dtype="float64", record=("x_s", "E")))
    assert r32["x_s"].dtype == jnp.float32 and r64["x_s"].dtype == jnp.float64
    np.testing.assert_allclose(r32["x_s"], r64["x_s"], rtol=0, atol=1e-4 * float(jnp.abs(r64["x_s"]).max()))


def test_the_compensated_running_sum_keeps_float32_at_the_float64_sum():
    """60 000 float32 terms, as the running energy of a 60 s rollout: the plain sum drifts by tens
    of its rounding units, the compensated one (`sim.rounding`) stays within a few, compiled by XLA."""
    terms = np.random.default_rng(0).normal(0.005, 0.1, (60_000, 4)).astype(np.float32)
    exact = np.cumsum(terms.astype(np.float64), axis=0)

    def running(compensated):
        def add(carry, term):
            total, error = carry
            total, error = add_compensated(total, error, term) if compensated else (total + term, error)
            return (total, error), total
        zeros = jnp.zeros(4, jnp.float32)
        return np.asarray(jax.jit(lambda x: jax.lax.scan(add, (zeros, zeros), x)[1])(terms), np.float64)

    unit = np.finfo(np.float32).eps * np.abs(exact).max()
    assert np.abs(running(False) - exact).max() > 20 * unit
    assert np.abs(running(True) - exact).max() < 2 * unit
