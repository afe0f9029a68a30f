"""Block stepping (`SimConfig.block`) gives the step loop's numbers, its gradients and its statuses."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import registry
from teleop_jax.signals import forces, make_drive
from teleop_jax.sim import RECEIVED_SIGNALS, SIGNALS, Held, SimConfig, paper_params, rollout, simulate
from teleop_jax.sim import block as block_path
from teleop_jax.sim.loop import _rollout_jit

DT = 1e-3
BLOCK = 20


def jittered(n, batch=6, hold=0.15, seed=0):
    """Jittered delays with some shorter than a block: 4 ms, 0 (a feedthrough), 30.5 ms."""
    t = jnp.arange(n) * DT
    force = jax.vmap(lambda k: forces.random_mixture(k, t, 100.0))(jax.random.split(jax.random.PRNGKey(seed), batch))
    drive = make_drive(jax.random.PRNGKey(seed + 1), force, DT, jitter_variance=0.003, jitter_sample_time=hold,
                       noise_power=1.0)
    values = drive.delay_forward.values.at[0].set(0.004).at[1, 1].set(0.0).at[2].set(0.0305)
    hold_steps = drive.delay_forward.hold_steps
    return drive.replace(delay_forward=Held(values, hold_steps), delay_backward=Held(values[::-1], hold_steps))


def assert_same(got, ref, status_got, status_ref, rtol=1e-10):
    np.testing.assert_array_equal(np.asarray(status_got), np.asarray(status_ref))
    for name, expected in ref.items():
        expected, value = np.asarray(expected), np.asarray(got[name])
        np.testing.assert_array_equal(np.isnan(value), np.isnan(expected), err_msg=name)
        scale = np.nanmax(np.abs(expected)) if np.isfinite(expected).any() else 1.0
        np.testing.assert_allclose(value, expected, rtol=rtol, atol=rtol * scale, err_msg=name)


@pytest.mark.parametrize("name", registry.BUILTIN)
def test_blocks_match_the_step_loop_on_every_law(name):
    # 603 steps: 30 blocks of 20 and a 3-step tail on the step loop; jitter held 150 steps (not a
    # multiple of the block: delays change inside blocks).
    n = 603
    drive = jittered(n)
    params = paper_params().replace(env_stiffness=0.05, env_damping=0.02, operator_damping=0.3, operator_stiffness=0.2)
    config = SimConfig(n_steps=n, max_delay=0.3, dtype="float64", record=SIGNALS + RECEIVED_SIGNALS)
    ref, status_ref = simulate(params, drive, config, registry.make(name))
    got, status = simulate(params, drive, dataclasses.replace(config, block=BLOCK), registry.make(name))
    assert_same(got, ref, status, status_ref)
    if name == "modified-wave":   # divergence: reported at the same step, records NaN and lines zero after it
        stiff = params.replace(env_stiffness=200.0)
        ref, status_ref = simulate(stiff, drive, config, registry.make(name))
        got, status = simulate(stiff, drive, dataclasses.replace(config, block=BLOCK), registry.make(name))
        assert (np.asarray(status_ref) >= 0).all()        # the check is not vacuous: every rollout diverges
        assert_same(got, ref, status, status_ref)


def test_a_block_with_many_short_delays_runs_the_whole_batch_on_the_step_loop(monkeypatch):
    monkeypatch.setattr(block_path, "TILE", 8)            # 20 trajectories: tiles of 8, the last one padded
    monkeypatch.setattr(block_path, "FALLBACK_LANES", 3)
    n = 200
    drive = jittered(n, batch=20, hold=0.05)
    drive = drive.replace(delay_forward=Held(drive.delay_forward.values.at[:10, 1].set(0.0), 50))
    config = SimConfig(n_steps=n, max_delay=0.3, dtype="float64", record=("x_m", "v_s", "E", "M2"), decimate=2,
                       time_major=True)
    ref, status_ref = rollout(paper_params(), drive, config)
    got, status = jax.jit(rollout, static_argnames="config")(paper_params(), drive, dataclasses.replace(config, block=BLOCK))
    assert_same(got, ref, status, status_ref)


def test_other_channels_ignore_the_block_setting():
    from teleop_jax.sim import WindowChannel

    drive = jittered(100, batch=2)
    config = SimConfig(n_steps=100, max_delay=0.3, record=("x_m", "E"))
    window = WindowChannel({"b": 62.1208}, (), lambda p, h, s: (p["b"] * h[-1, 0] + h[-1, 1], h[-1, 0], s), window=1)
    for channel in (registry.make("modified-wave+pc"), window):
        assert not block_path.supports(channel)
        trace = lambda c: str(jax.make_jaxpr(lambda p, d: rollout(p, d, c, channel))(paper_params(), drive))
        assert trace(dataclasses.replace(config, block=BLOCK)) == trace(config)
    assert block_path.supports(registry.make("modified-wave"))


def _loss(params, drive, config):
    r, _ = rollout(params, drive, config)
    return jnp.mean((r["x_m"] - r["x_s"]) ** 2) + 1e-3 * jnp.mean((r["F_h"] - r["F_e"]) ** 2) + 1e-3 * jnp.mean(r["E"])


def test_gradients_through_blocks_agree_with_finite_differences():
    n = 240
    drive = jittered(n, batch=3)
    config = SimConfig(n_steps=n, max_delay=0.3, dtype="float64", record=("x_m", "x_s", "F_h", "F_e", "E"), block=BLOCK)
    params = paper_params().replace(env_stiffness=0.05, env_damping=0.05)
    loss = jax.jit(_loss, static_argnames="config")
    grad = jax.jit(jax.grad(_loss), static_argnames="config")
    g = grad(params, drive, config)
    for name in ("c1_p", "c2", "c4_i", "c5", "b", "env_stiffness"):
        value = float(getattr(params, name))
        h = 1e-4 * max(abs(value), 1e-2)
        fd = float(loss(params.replace(**{name: value + h}), drive, config)
                   - loss(params.replace(**{name: value - h}), drive, config)) / (2 * h)
        assert float(getattr(g, name)) == pytest.approx(fd, rel=1e-4, abs=1e-10), name


def test_float32_blocks_and_no_recompilation_when_only_values_change():
    drive = jittered(240, batch=3, hold=0.2)       # held 200 steps: one window per line and block
    config = SimConfig(n_steps=240, max_delay=0.3, record=("x_m", "E", "N1"), decimate=4, block=BLOCK)
    got, status = simulate(paper_params(), drive, config)
    ref, status_ref = simulate(paper_params(), drive, dataclasses.replace(config, block=0))
    assert got["x_m"].shape == (3, 60) and got["x_m"].dtype == jnp.float32
    assert_same(got, ref, status, status_ref, rtol=1e-4)
    before = _rollout_jit._cache_size()
    for i in range(3):
        drive = jittered(240, batch=3, hold=0.2, seed=10 + i)
        simulate(paper_params().replace(c2=0.5 + 0.1 * i, b=60.0 + i), drive.replace(force=drive.force * (i + 1)), config)
    assert _rollout_jit._cache_size() == before


def test_block_must_be_a_multiple_of_decimate():
    from teleop_jax.errors import UserError

    with pytest.raises(UserError, match="multiple of decimate"):
        SimConfig(n_steps=100, decimate=4, block=10)
