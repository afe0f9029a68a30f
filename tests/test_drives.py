"""The one drive builder (`evaluate.build_drive`): generation, design, fine-tuning and `teleop-jax
simulate` each had a builder of their own; their drives are now its drives, with the very draws the
former builders made (the formula they each wrote is spelled out once here, to pin them)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import scenario
from teleop_jax.conditions import PACKET_LOSS
from teleop_jax.data import config_from_dict, generate
from teleop_jax.design import build_conditions
from teleop_jax.design.config import config_from_dict as design_config
from teleop_jax.evaluate import LOSS_DRAWS, Condition, Setup, build_drive, ideal_and_disturbed
from teleop_jax.learned import finetune_batch
from teleop_jax.signals import make_drive
from teleop_jax.sim.packets import per_step

DT = 1e-3


def former_jitter(key, delay, variance, sample_time, n_steps):
    """The paper's held jitter as each former builder wrote it: max(T0 + σ·N(0, 1), dt)."""
    hold = int(round(sample_time / DT))
    return np.maximum(delay + math.sqrt(variance) * np.asarray(jax.random.normal(key, (math.ceil(n_steps / hold),))),
                      np.float32(DT))


def former_noise(key, power, sample_time, n_steps):
    hold = int(round(sample_time / DT))
    return math.sqrt(power / sample_time) * np.asarray(jax.random.normal(key, (math.ceil(n_steps / hold), 2)))


def same(a, b):
    np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))


def test_fine_tuning_draws_build_drives_with_its_key():
    data = config_from_dict(dict(duration=1.0, jitter_sample_time=0.25, noise_sample_time=0.05, seed=3,
                                 independent_directions=True))
    force = finetune_batch.forces(data, jax.random.PRNGKey(5), 3, 400)
    key = jax.random.PRNGKey(9)
    disturbed, ideal = finetune_batch.training_drives(data, key, force)
    condition, setup = generate.disturbance(data)
    for a, b in zip((ideal, disturbed), ideal_and_disturbed(force, condition, setup, key=key)):
        jax.tree.map(same, a, b)
    # ... which are `make_drive`'s for that key (what fine-tuning used to call)
    former = make_drive(key, force, DT, delay=data.delay, jitter_variance=data.jitter_variance, jitter_sample_time=0.25,
                        noise_power=data.noise_power, noise_sample_time=0.05, independent_directions=True,
                        full_tables=True)
    jax.tree.map(same, disturbed, former)
    assert not np.array_equal(disturbed.delay_forward.values, disturbed.delay_backward.values)
    same(ideal.delay_forward.values, np.full_like(disturbed.delay_forward.values, data.delay))
    same(ideal.noise.values, 0 * disturbed.noise.values)


@pytest.mark.parametrize("independent", [False, True])
def test_generation_keeps_its_per_trajectory_draws(independent):
    cfg = config_from_dict(dict(n_trajectories=3, duration=0.5, jitter_sample_time=0.1, noise_sample_time=0.05,
                                seed=3, independent_directions=independent))
    keys = generate.trajectory_keys(cfg, np.arange(3))
    kinds = jnp.asarray(generate.assign_kinds(cfg).astype(np.int32))
    ideal, disturbed = generate._drives(cfg, keys, kinds)
    for i, key in enumerate(keys):
        _, k_forward, k_backward, k_noise = jax.random.split(key, 4)
        forward = former_jitter(k_forward, cfg.delay, cfg.jitter_variance, 0.1, cfg.n_steps)
        same(disturbed.delay_forward.values[i], forward)
        same(disturbed.delay_backward.values[i],
             former_jitter(k_backward, cfg.delay, cfg.jitter_variance, 0.1, cfg.n_steps) if independent else forward)
        same(disturbed.noise.values[i], former_noise(k_noise, cfg.noise_power, 0.05, cfg.n_steps))
        same(ideal.delay_forward.values[i], np.full_like(forward, cfg.delay))
    same(ideal.force, disturbed.force)
    assert not np.any(np.asarray(ideal.noise.values))


def test_design_keeps_its_per_condition_draws():
    config = design_config({"problem": {"duration": 1.0, "jitter_variances": [0.0, 0.001], "noise_powers": [0.0, 1.0],
                                        "jitter_sample_time": 0.2, "noise_sample_time": 0.05,
                                        "conditions_per_environment": 4}})
    p = config.problem
    conditions, info = build_conditions(config)
    K = p.conditions_per_environment
    for index, cell in enumerate(info):
        g, k = divmod(index, K)
        _, k_delay, _, k_noise = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(p.seed), index), 4)
        delay = former_jitter(k_delay, cell["delay"], cell["jitter_variance"], 0.2, p.n_steps)
        same(conditions.delay_forward[g, k], delay)
        same(conditions.delay_backward[g, k], delay)
        same(conditions.noise[g, k], former_noise(k_noise, cell["noise_power"], 0.05, p.n_steps))


@pytest.mark.parametrize("network", [None, PACKET_LOSS])
def test_simulate_keeps_its_draws(network):
    """`teleop-jax simulate --seed S`: `make_drive` with PRNGKey(S + 1), the loss draws from its fold_in."""
    s = scenario.build_scenario(force="random-mixture:amplitude=10", duration=0.4, batch=2, delay=0.1,
                                jitter=(0.001, 0.1), noise=(1.0, 0.05), network=network)
    drive = scenario.build_drive(s, 4)
    key = jax.random.PRNGKey(5)
    former = make_drive(key, s.force, DT, delay=0.1, jitter_variance=0.001, jitter_sample_time=0.1, noise_power=1.0,
                        noise_sample_time=0.05)
    for name in ("delay_forward", "delay_backward", "noise"):
        same(per_step(getattr(drive, name), 400), per_step(getattr(former, name), 400))
    if network is not None:
        packets = network.packets(jax.random.fold_in(key, LOSS_DRAWS), former, DT)
        same(drive.packets.age_forward, packets.age_forward)
        same(drive.packets.age_backward, packets.age_backward)


def test_a_delay_profile_takes_the_jitter_of_the_constant_delay():
    force = jnp.zeros((2, 300))
    setup = Setup(duration=0.3, jitter_sample_time=0.1)
    condition = Condition(delay=0.0, jitter_variance=1e-4)
    constant = build_drive(force, [Condition(delay=0.1, jitter_variance=1e-4)], setup)
    profile = build_drive(force, [condition], setup, delay_profile=jnp.full((2, 300), 0.1))
    np.testing.assert_allclose(profile.delay_forward.values, per_step(constant.delay_forward, 300), rtol=1e-6)
