"""The step loop's line adjoint (`sim.adjoint`): JAX's own gradient, in place, and finite gradients
through the passivity controller."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import registry
from teleop_jax.sim.fir import FIRWaveChannel
from teleop_jax.sim import Drive, Held, SimConfig, paper_params, rollout, tally_rollout

N, B = 240, 4
RECORD = ("x_m", "x_s", "F_h", "F_e", "E", "rx_s")


def edge_drive(max_delay):
    """Delays that hit every case of a read: zero (this step's own value), below one step, whole
    steps, and past the line's last slot (the clip, where a read shares its slot with the sample
    being written)."""
    key = jax.random.PRNGKey(3)
    k1, k2, k3 = jax.random.split(key, 3)
    t = jnp.arange(N) * 1e-3
    force = 20.0 * jnp.sin(2 * jnp.pi * (1.0 + jnp.arange(B))[:, None] * t[None, :]) + jax.random.normal(k1, (B, N))
    choices = jnp.asarray([0.0, 4e-4, 3e-3, 0.0127, max_delay, 2 * max_delay])
    forward = choices[jax.random.randint(k2, (B, N // 20), 0, len(choices))]
    backward = choices[jax.random.randint(k3, (B, N // 20), 0, len(choices))]
    noise = 0.1 * jax.random.normal(key, (B, N // 40, 2))
    return Drive(force, Held(forward, 20), Held(backward, 20), Held(noise, 40))


def loss(params, drive, config, channel, tally):
    if tally:
        t, _ = tally_rollout(params, drive, config, channel)
        return jnp.mean(t.position_sq) + 1e-3 * jnp.mean(t.force_sq) + jnp.mean(t.min_energy)
    r, _ = rollout(params, drive, config, channel)
    return (jnp.mean((r["x_m"] - r["x_s"]) ** 2) + 1e-3 * jnp.mean((r["F_h"] - r["F_e"]) ** 2)
            + 1e-2 * jnp.mean(r["E"]) + jnp.mean(r["rx_s"]))


# The backward pass runs in blocks of SimConfig.backward_block steps (the default 16: 15 whole
# blocks of N); two cases end on a shorter block (240 = 34 × 7 + 2; 64 is clipped to the lines' 32
# slots, 7 × 32 + 16). The passivity controller has no case here: its step compiles about three
# times as slowly as a bare law's (40 s of the suite against JAX's own transpose), and its gradient
# through the line adjoint is checked against finite differences
# (`test_the_passivity_controllers_gradient_is_finite_and_right`).
CASES = [("modified-wave", 1, False, 7), ("wave", 3, False, 16), ("pure-delay", 1, True, 64), ("fir", 4, False, 16),
         ("learned", 2, False, 16)]


def make_channel(name):
    if name == "fir":
        return FIRWaveChannel(jnp.asarray([0.6, 0.3, -0.1, 0.2], jnp.float64))
    if name == "learned":      # the network-causal learned channel: its features' lines, a CNN-LSTM's state
        from test_finetune import tiny_channel
        return tiny_channel(jnp.float64)
    return registry.make(name)


@pytest.mark.parametrize("name,decimate,tally,backward_block", CASES)
def test_the_line_adjoint_gives_jaxs_own_gradient(name, decimate, tally, backward_block):
    """Every leaf: the plant's parameters, the force, both delay tables, the noise, the FIR taps, the
    learned channel's weights (in float64, so that the two summation orders agree closely)."""
    channel = make_channel(name)
    config = SimConfig(n_steps=N, max_delay=0.03, decimate=decimate, record=RECORD, dtype="float64",
                       backward_block=backward_block)
    assert config.buffer_length == 32               # lags of 30 (max_delay) and 60 steps clip at 31
    params = paper_params().replace(env_stiffness=0.2, env_damping=0.1, operator_damping=0.3)
    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 3)), static_argnums=(2, 4))
    drive = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), edge_drive(0.03))
    value, ours = grad(params, drive, config, channel, tally)
    value_jax, theirs = grad(params, drive, dataclasses.replace(config, line_adjoint=False), channel, tally)
    assert float(value) == pytest.approx(float(value_jax), rel=1e-12)
    leaves, reference = jax.tree.leaves(ours), jax.tree.leaves(theirs)
    assert len(leaves) == len(reference) >= 17
    for ours_leaf, theirs_leaf in zip(leaves, reference):
        scale = float(jnp.max(jnp.abs(theirs_leaf)))
        assert np.isfinite(scale)
        np.testing.assert_allclose(ours_leaf, theirs_leaf, rtol=0, atol=1e-9 * scale + 1e-300)
    assert float(jnp.max(jnp.abs(ours[1].delay_forward.values))) > 0    # the delays' slopes are there


def test_the_backward_pass_updates_the_adjoint_rings_in_place():
    """No (L, B) array is copied inside the compiled gradient's loops: the cost of a backward step
    does not grow with the delay lines' length (JAX's own transpose copies the lines at every step)."""
    config = SimConfig(n_steps=N, max_delay=0.06, record=RECORD)
    shape = f"f32[{config.buffer_length},{B}]"
    drive, params = edge_drive(0.03), paper_params()

    def copies(config):
        text = jax.jit(jax.grad(loss), static_argnums=(2, 3, 4)).lower(params, drive, config, registry.make("wave"),
                                                                         False).compile().as_text()
        count, in_entry = 0, False
        for line in text.splitlines():
            if not line.startswith(" "):
                in_entry = line.startswith("ENTRY")     # a new computation: the entry, or a loop body, a fusion
            count += not in_entry and shape in line and " copy(" in line   # the entry's start-up copies are once
        return count

    assert copies(config) == 0
    assert copies(dataclasses.replace(config, line_adjoint=False)) > 0     # the check can fail


def test_the_backward_steps_compile_into_one_function():
    """XLA:CPU compiles a loop into one function (`teleop_jax/__init__.py`) only if it holds no
    scatter: the backward pass keeps its scatters at the blocks' ends, so the loop over a block's
    steps is one function like the forward loop; with a block of one step it cannot be."""
    drive, params = edge_drive(0.03), paper_params()

    def one_function_loops(config):
        text = jax.jit(jax.grad(loss), static_argnums=(2, 3, 4)).lower(params, drive, config, registry.make("wave"),
                                                                         False).compile().as_text()
        return text.count('xla_cpu_small_call="true"')

    config = SimConfig(n_steps=N, max_delay=0.03, record=RECORD)
    # more than with blocks of one step: the block's steps (the count also holds the forward loop and
    # what the tests' XLA flags leave as loops elsewhere)
    assert one_function_loops(config) > one_function_loops(dataclasses.replace(config, backward_block=1))


def test_the_passivity_controllers_gradient_is_finite_and_right():
    """The controller's closed-form roots once gave NaN gradients (an infinite slope on a branch the
    clip discards); in float64 (the tests run with x64 on) the gradient now matches finite differences."""
    config = SimConfig(n_steps=N, max_delay=0.03, record=RECORD, dtype="float64")
    params = paper_params().replace(env_stiffness=0.2, env_damping=0.1, operator_damping=0.3)
    drive = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), edge_drive(0.03))
    f = jax.jit(loss, static_argnums=(2, 3, 4))
    channel = registry.make("modified-wave+pc")
    g = jax.jit(jax.grad(loss), static_argnums=(2, 3, 4))(params, drive, config, channel, False)
    assert all(np.isfinite(float(x)) for x in jax.tree.leaves(g))
    for name in ("c1_p", "c4_p", "b"):
        value = float(getattr(params, name))
        h = 1e-7 * abs(value)
        fd = (f(params.replace(**{name: value + h}), drive, config, channel, False)
              - f(params.replace(**{name: value - h}), drive, config, channel, False)) / (2 * h)
        assert float(getattr(g, name)) == pytest.approx(float(fd), rel=1e-4, abs=1e-9), name
