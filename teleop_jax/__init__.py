"""teleop-jax: delayed bilateral teleoperation in JAX — simulate, learn the channel, verify."""

__version__ = "0.1.0"
