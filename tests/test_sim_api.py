"""Differentiability, compilation reuse, the learned-channel interface and recording options."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import teleop_jax.sim as sim
from teleop_jax.errors import UserError
from teleop_jax.signals import band_limited_noise, forces, jitter_delay, make_drive
from teleop_jax import registry
from teleop_jax.sim import SimConfig, WindowChannel, paper_params, rollout, simulate
from teleop_jax.sim.loop import _rollout_jit

DT = 1e-3
N = 1_500


def sine_drive(delay=0.1, n=N, batch=1):
    t = jnp.arange(n) * DT
    force = jnp.stack([forces.sine(t, 10.0, 0.5 + 0.2 * i) for i in range(batch)])
    return make_drive(jax.random.PRNGKey(0), force, DT, delay=delay)


GRAD_NAMES = ["c1_p", "c1_i", "c2", "c3", "c4_p", "c4_i", "c5", "c6", "b",
              "operator_damping", "operator_stiffness", "env_damping", "env_stiffness"]


def tracking_loss(params, delay, config, name):
    drive = sine_drive(delay, n=config.n_steps)
    r, _ = rollout(params, drive, config, registry.make(name))
    return jnp.mean((r["x_m"] - r["x_s"]) ** 2) + 1e-3 * jnp.mean((r["F_h"] - r["F_e"]) ** 2)


@pytest.mark.parametrize("name", registry.BUILTIN)
def test_gradients_agree_with_finite_differences(name):
    config = SimConfig(n_steps=N if name == "modified-wave" else 600, dtype="float64",
                       record=("x_m", "x_s", "F_h", "F_e"), max_delay=0.5)
    params = paper_params().replace(env_stiffness=0.05, env_damping=0.05, operator_damping=0.1, operator_stiffness=0.1)
    loss = jax.jit(tracking_loss, static_argnames=("config", "name"))
    grad_params, grad_delay = jax.jit(jax.grad(tracking_loss, argnums=(0, 1)), static_argnames=("config", "name"))(
        params, 0.1037, config, name)
    for param in GRAD_NAMES:
        value = float(getattr(params, param))
        h = 1e-6 * max(abs(value), 1e-2)
        up = loss(params.replace(**{param: value + h}), 0.1037, config, name)
        down = loss(params.replace(**{param: value - h}), 0.1037, config, name)
        fd = float(up - down) / (2 * h)
        ad = float(getattr(grad_params, param))
        assert ad == pytest.approx(fd, rel=1e-4, abs=1e-9), param
    h = 1e-7  # inside one interpolation segment, so the loss is smooth in the delay
    fd = float(loss(params, 0.1037 + h, config, name) - loss(params, 0.1037 - h, config, name)) / (2 * h)
    assert float(grad_delay) != 0.0
    assert float(grad_delay) == pytest.approx(fd, rel=1e-4)


def test_no_recompilation_when_only_values_change():
    config = SimConfig(n_steps=300, record=("x_m", "E"), max_delay=0.5)
    simulate(paper_params(), sine_drive(0.1, 300, batch=2), config)
    before = _rollout_jit._cache_size()
    for i in range(3):
        params = paper_params().replace(c2=0.5 + 0.1 * i, b=60.0 + i, env_stiffness=0.01 * i)
        drive = sine_drive(0.05 + 0.1 * i, 300, batch=2)
        drive = drive.replace(force=drive.force * (i + 1))
        simulate(params, drive, config)
    assert _rollout_jit._cache_size() == before


def test_decimated_record_is_the_full_record_subsampled():
    drive = make_drive(jax.random.PRNGKey(2), sine_drive(0.1, 1_000, batch=2).force, DT,
                       jitter_variance=0.001, jitter_sample_time=0.2, noise_power=1.0)
    full, _ = simulate(paper_params(), drive, SimConfig(n_steps=1_000, max_delay=0.5))
    dec, _ = simulate(paper_params(), drive, SimConfig(n_steps=1_000, max_delay=0.5, decimate=10, record=("t", "x_s", "E")))
    assert set(dec) == {"t", "x_s", "E"} and dec["x_s"].shape == (2, 100)
    np.testing.assert_allclose(dec["x_s"], full["x_s"][:, ::10], rtol=1e-6)
    np.testing.assert_allclose(dec["t"], full["t"][::10], rtol=1e-6)
    assert full["T_f"].shape == (2, 1_000) and full["t"].shape == (1_000,)


def test_measurement_noise_leaves_the_loop_clean():
    clean = sine_drive(0.1, 1_000)
    noisy = make_drive(jax.random.PRNGKey(5), clean.force, DT, noise_power=1.0)
    config = SimConfig(n_steps=1_000, noise_mode="measurement", max_delay=0.5)
    r_clean, _ = simulate(paper_params(), clean, config)
    r_meas, _ = simulate(paper_params(), noisy, config)
    r_loop, _ = simulate(paper_params(), noisy, SimConfig(n_steps=1_000, max_delay=0.5))
    np.testing.assert_allclose(r_meas["x_s"], r_clean["x_s"], rtol=1e-6)
    assert float(jnp.abs(r_meas["M1"] - r_clean["M1"]).max()) > 0.5       # recorded M1 is noisy
    assert float(jnp.abs(r_loop["x_s"] - r_clean["x_s"]).max()) > 1e-3    # in-loop noise moves the slave


def _modified_wave_at_zero_delay(params, history, state):
    """A hand-written learned channel: the modified wave channel at T = 0, from the current row."""
    m1, n2 = history[-1, 0], history[-1, 1]
    n1 = params["b"] * m1 + n2
    return n1, (n1 - n2) / params["b"], state + 1


def _pure_delay_from_history(params, history, state):
    """N1 = N2 and M2 = M1 ten steps ago, read from the input history (oldest row first)."""
    return history[-11, 1], history[-11, 0], state


def _active(params, history, state):
    """A non-passive channel: it feeds M1 back with a negative wave impedance, P = −b·M1²/2."""
    m1, n2 = history[-1, 0], history[-1, 1]
    return -0.5 * params["b"] * m1 + n2, m1, state


def test_learned_channel_interface_reproduces_a_builtin_channel():
    drive = sine_drive(0.0, 800, batch=2)
    channel = WindowChannel(params={"b": jnp.float32(62.1208)}, init_state=jnp.int32(0),
                            apply=_modified_wave_at_zero_delay, window=4)
    learned, status = simulate(paper_params(), drive, SimConfig(n_steps=800, max_delay=0.5), channel)
    builtin, _ = simulate(paper_params(), drive, SimConfig(n_steps=800, max_delay=0.5))
    assert (np.asarray(status) == -1).all()
    for name in ("x_m", "x_s", "N1", "M2", "E"):
        np.testing.assert_allclose(learned[name], builtin[name], rtol=2e-4, atol=1e-5, err_msg=name)


def test_learned_channel_history_is_ordered_oldest_first():
    drive = sine_drive(10 * DT, 600)
    channel = WindowChannel(params=(), init_state=(), apply=_pure_delay_from_history, window=12)
    config = SimConfig(n_steps=600, max_delay=0.5, dtype="float64")
    learned, _ = simulate(paper_params(), drive, config, channel)
    builtin, _ = simulate(paper_params(), drive, config, registry.make("pure-delay"))
    for name in ("x_m", "x_s", "N1", "M2"):
        np.testing.assert_allclose(learned[name], builtin[name], rtol=1e-9, atol=1e-12, err_msg=name)


def test_energy_flags_a_non_passive_learned_channel():
    drive = sine_drive(0.0, 1_000)
    config = SimConfig(n_steps=1_000, max_delay=0.5, dtype="float64")
    r, status = simulate(paper_params(), drive, config, WindowChannel({"b": 62.1208}, (), _active, window=1))
    assert float(np.nanmin(np.asarray(r["E"]))) < 0.0
    assert int(status[0]) > 0  # negative damping: the master runs away, and it is reported


def test_a_delay_past_the_delay_line_is_refused():
    drive = make_drive(jax.random.PRNGKey(0), sine_drive(0.1, 1_000).force, DT, delay=0.1, jitter_variance=0.01,
                       jitter_sample_time=0.1)
    assert float(drive.delay_forward.values.max()) > 0.15                       # the draw does reach past it
    with pytest.raises(UserError, match="beyond the delay line"):
        simulate(paper_params(), drive, SimConfig(n_steps=1_000, max_delay=0.15))
    with pytest.raises(UserError, match="max_delay"):
        SimConfig(n_steps=10, max_delay=-1.0)


def test_the_recorded_delay_is_the_applied_one():
    """The pure-delay channel's M2 is M1 read at the recorded T_f: check it sample by sample."""
    n = 1_000
    drive = make_drive(jax.random.PRNGKey(4), sine_drive(0.1, n).force, DT, delay=0.1, jitter_variance=0.001,
                       jitter_sample_time=0.1)
    r, _ = simulate(paper_params(), drive, SimConfig(n_steps=n, max_delay=0.3, dtype="float64"),
                    registry.make("pure-delay"))
    m1, m2, t_f = (np.asarray(r[k][0]) for k in ("M1", "M2", "T_f"))
    k = np.arange(300, n)
    lag = t_f[k] / DT
    whole = np.floor(lag).astype(int)
    frac = lag - whole
    expected = (1 - frac) * m1[k - whole] + frac * m1[k - whole - 1]
    np.testing.assert_allclose(m2[k], expected, rtol=1e-9, atol=1e-12)


def test_delay_and_noise_profiles():
    key = jax.random.PRNGKey(0)
    delay = jitter_delay(key, 0.1, 0.001, 2.0, DT, 10_000)
    assert delay.hold_steps == 2_000 and delay.values.shape == (5,)
    assert float(delay.values.min()) >= DT
    many = jax.vmap(lambda k: jitter_delay(k, 0.1, 0.001, 2.0, DT, 10_000))(jax.random.split(key, 400))
    assert float(jnp.std(many.values)) == pytest.approx(np.sqrt(0.001), rel=0.1)
    noise = jax.vmap(lambda k: band_limited_noise(k, 1.0, 0.1, DT, 10_000))(jax.random.split(key, 20))
    assert noise.hold_steps == 100 and noise.values.shape == (20, 100, 2)
    assert float(jnp.std(noise.values)) == pytest.approx(np.sqrt(10.0), rel=0.1)
    with pytest.raises(ValueError, match="shorter than dt"):
        band_limited_noise(key, 1.0, 1e-4, DT, 100)


def test_force_generators_are_finite_and_bounded():
    t = jnp.arange(5_000) * DT
    key = jax.random.PRNGKey(1)
    for kind, fn in forces.RANDOM_KINDS.items():
        f = fn(key, t, 10.0)
        assert f.shape == t.shape and bool(jnp.isfinite(f).all()), kind
        assert float(jnp.abs(f).max()) <= 10.0 * 1.3, kind
    knots = jnp.array([0.0, 1.0, -1.0, 2.0])
    spline = forces.spline_through(jnp.array([0.0, 1.0, 2.0, 3.0]), jnp.arange(4.0), knots)
    np.testing.assert_allclose(spline, knots, atol=1e-5)  # passes through its knots
    with pytest.raises(ValueError, match="unknown force kind"):
        forces.parse_force_spec("square:amplitude=1")
    with pytest.raises(ValueError, match="unknown argument"):
        forces.parse_force_spec("step:height=1")


def test_config_validation():
    with pytest.raises(ValueError, match="dt must be"):
        SimConfig(n_steps=10, dt=0.0)
    with pytest.raises(UserError, match="unknown channel"):
        registry.make("telepathy")
    with pytest.raises(ValueError, match="divide n_steps"):
        SimConfig(n_steps=10, decimate=3)
    with pytest.raises(ValueError, match="unknown signal"):
        SimConfig(n_steps=10, record=("x_m", "speed"))
    with pytest.raises(ValueError, match="unknown parameter"):
        sim.params_from_dict({"gain": 1.0})
    with pytest.raises(ValueError, match="finite"):
        sim.params_from_dict({"b": float("nan")})


def test_public_api():
    for name in sim.__all__:
        assert hasattr(sim, name), name
    assert set(sim.SIGNALS) == {"t", "x_m", "v_m", "x_s", "v_s", "F_h", "F_e", "M1", "M2", "N1", "N2", "T_f", "T_b", "E"}
    assert sim.load_preset("paper") == paper_params()
    held = sim.Held(jnp.zeros(3), 2)                      # hold_steps is static: not a leaf
    assert len(jax.tree.leaves(held)) == 1 and jax.tree.map(lambda a: a + 1, held).hold_steps == 2


def test_time_major_records_and_sharding_agree_with_the_default():
    drive = make_drive(jax.random.PRNGKey(3), sine_drive(0.1, 400, batch=3).force, DT, jitter_variance=0.001,
                       jitter_sample_time=0.1, noise_power=1.0)
    config = SimConfig(n_steps=400, max_delay=0.5, record=("t", "x_s", "E"))
    base, status = simulate(paper_params(), drive, config)
    tm, _ = simulate(paper_params(), drive, dataclasses.replace(config, time_major=True))
    np.testing.assert_array_equal(tm["x_s"], base["x_s"].T)
    sharded, sharded_status = sim.simulate_sharded(paper_params(), drive, config)  # batch 3 on 1 device, padded elsewhere
    np.testing.assert_allclose(sharded["x_s"], base["x_s"], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(sharded_status, status)
    np.testing.assert_allclose(sharded["t"], base["t"])


def test_a_batch_run_in_chunks_gives_the_whole_batch_numbers_and_gradients():
    # 5 trajectories in groups of 2 (the last group redoes one); the third is pushed past the
    # divergence threshold.
    force = sine_drive(0.1, 400, batch=5).force.at[2].multiply(1e9)
    drive = make_drive(jax.random.PRNGKey(3), force, DT, jitter_variance=0.001, jitter_sample_time=0.1, noise_power=1.0)
    config = SimConfig(n_steps=400, max_delay=0.5, record=("t", "x_s", "N1", "E"))
    base, status = simulate(paper_params(), drive, config)
    assert list(np.asarray(status) >= 0) == [False, False, True, False, False]
    for time_major in (False, True):
        layout = dataclasses.replace(config, time_major=time_major)
        got, got_status = simulate(paper_params(), drive, dataclasses.replace(layout, chunk=2))
        for name in ("x_s", "N1", "E"):
            want = base[name].T if time_major else base[name]
            assert got[name].shape == want.shape
            np.testing.assert_allclose(got[name], want, rtol=1e-5, atol=1e-6)
            assert np.array_equal(np.isnan(got[name]), np.isnan(want))
        np.testing.assert_array_equal(got["t"], base["t"])
        np.testing.assert_array_equal(got_status, status)
    tally, tally_status = sim.simulate_tally(paper_params(), drive, config)
    got, got_status = sim.simulate_tally(paper_params(), drive, dataclasses.replace(config, chunk=2))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(tally)):
        np.testing.assert_allclose(a, b, rtol=1e-5)
    np.testing.assert_array_equal(got_status, tally_status)

    def loss(params, config):
        r, _ = rollout(params, drive.replace(force=force.at[2].set(force[0])), config)
        return jnp.mean(r["x_s"] ** 2) + 1e-3 * jnp.mean(r["E"])

    grad = jax.jit(jax.value_and_grad(loss), static_argnames="config")
    (value, g), (chunked_value, chunked_g) = grad(paper_params(), config), grad(paper_params(), dataclasses.replace(config, chunk=2))
    np.testing.assert_allclose(chunked_value, value, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(chunked_g), jax.tree.leaves(g)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7 * float(jnp.max(jnp.abs(jnp.stack(jax.tree.leaves(g))))))
    with pytest.raises(UserError, match="chunk must be"):
        SimConfig(n_steps=10, chunk=-1)


def test_the_step_loop_compiles_into_one_function():
    # teleop_jax sets XLA:CPU's loop-hoisting option when it is imported (teleop_jax/__init__.py):
    # the compiled step loop is then one call marked for the one-function emitter, not a loop of kernels.
    import os

    import teleop_jax

    assert f"{teleop_jax.LOOP_HOISTING_OPTION}={teleop_jax.LOOP_HOISTING_BYTES}" in os.environ["XLA_FLAGS"]
    config = SimConfig(n_steps=50, max_delay=0.5, record=("x_m",))
    text = _rollout_jit.lower(paper_params(), sine_drive(0.1, 50), config, sim.default_channel()).compile().as_text()
    assert 'xla_cpu_small_call="true"' in text


def test_the_real_time_stepper_is_the_rollout_step_by_step():
    """`Stepper` (flat donated buffers, one call per control period) gives the rollout's numbers,
    here with the two-port controller and a jittered, noisy drive, and its state unpacks to the
    rollout's final state."""
    n = 300
    drive = make_drive(jax.random.PRNGKey(3), sine_drive(0.1, n, batch=2).force, DT, delay=0.1,
                       jitter_variance=0.001, noise_power=1.0)
    config = SimConfig(n_steps=n, dt=DT, max_delay=0.5, record=("x_m", "x_s", "E"), dtype="float64")
    channel = registry.make("modified-wave+pc")
    params = paper_params()
    records, _ = simulate(params, drive, config, channel)
    stepper = sim.Stepper(config, params, channel, batch=2)
    assert stepper.signals == ("x_m", "x_s", "E")
    state, rows = stepper.init(), []
    held = lambda h, k: jnp.asarray(h.values)[:, min(k // h.hold_steps, h.values.shape[1] - 1)]
    for k in range(n):
        state, y = stepper(state, k, jnp.asarray(drive.force)[:, k], held(drive.delay_forward, k),
                           held(drive.delay_backward, k), held(drive.noise, k))
        rows.append(np.asarray(y))
    stepped = np.stack(rows, axis=-1)                                # (signals, B, n)
    for i, name in enumerate(stepper.signals):
        np.testing.assert_allclose(stepped[i], np.asarray(records[name]), rtol=1e-12, atol=1e-12, err_msg=name)
    final = stepper.unpack(state)
    np.testing.assert_allclose(np.asarray(final.energy), np.asarray(records["E"])[:, -1], rtol=1e-12)


def test_the_implicit_solve_keeps_uncoupled_ports_apart_to_the_last_bit():
    """With no coupling within the step (every delayed channel), each port's velocity is its own
    −c / a exactly, whatever the other port's numbers: Cramer's rule let the master's coefficient
    into the slave's velocity at rounding level, which broke the bit-exact causality check."""
    from teleop_jax.sim.affine import Affine, solve

    rng = np.random.default_rng(1)
    zero = np.zeros(256)
    slave = Affine(rng.normal(size=256), zero, rng.uniform(1.0, 5.0, 256))
    velocities = [solve(Affine(rng.normal(size=256), rng.uniform(10.0, 1e3, 256), zero), slave) for _ in range(3)]
    for v_m, v_s in velocities:
        assert np.array_equal(v_s, -slave.c / slave.s)
    # a coupled system is still solved: both residuals vanish
    master = Affine(rng.normal(size=256), rng.uniform(10.0, 1e3, 256), rng.normal(size=256))
    coupled = Affine(slave.c, rng.normal(size=256), slave.s)
    v_m, v_s = solve(master, coupled)
    assert np.abs(master.at(v_m, v_s)).max() < 1e-9 and np.abs(coupled.at(v_m, v_s)).max() < 1e-9
