"""The sharded rollout over two CPU devices equals the single-device rollout."""

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    import jax, jax.numpy as jnp, numpy as np
    from teleop_jax.signals import forces, make_drive
    from teleop_jax.sim import SimConfig, paper_params, simulate, simulate_sharded
    assert len(jax.devices()) == 2
    t = jnp.arange(300) * 1e-3
    force = jax.vmap(lambda k: forces.random_mixture(k, t, 50.0))(jax.random.split(jax.random.PRNGKey(0), 5))
    drive = make_drive(jax.random.PRNGKey(1), force, 1e-3, jitter_variance=1e-3, jitter_sample_time=0.1, noise_power=1.0)
    for time_major in (False, True):
        config = SimConfig(n_steps=300, max_delay=0.5, record=("t", "x_m", "N1", "E"), time_major=time_major)
        one, s1 = simulate(paper_params(), drive, config)
        two, s2 = simulate_sharded(paper_params(), drive, config)
        for name in one:
            np.testing.assert_allclose(np.asarray(two[name]), np.asarray(one[name]), rtol=1e-5, atol=1e-5)
        assert np.array_equal(np.asarray(s1), np.asarray(s2))
    print("sharded ok")
""")


def test_two_device_sharding_matches_one_device():
    result = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "sharded ok" in result.stdout
