"""The design's closed-form terms, functions of the loop's parameters alone: the impedance the
operator feels at constant delay against the environment's, and the steady-state positions."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..sim import Params
from .config import DesignConfig


def transmitted_impedance(params: Params, env_damping, env_stiffness, delay, omega):
    """Z_t(jω) = F_h / V_h seen by the operator, from the loop equations at constant delay T.

    With V_h = 1, D = e^{−jωT}, G = C2·Z_e + C4:
      (1 + C6 − b·C3)·F_h − D·G·V_e = Z_m + C_m + b·C1
      −D·C3·F_h + (Z_s + C_s + (1 + C5)·Z_e + (1 − D²)·G/b)·V_e = D·C1
    """
    p = params
    s = 1j * omega
    pi = lambda prop, integ: prop + integ / s
    z_e = pi(env_damping, env_stiffness)
    z_m = p.master_mass * s + p.master_damping
    z_s = p.slave_mass * s + p.slave_damping
    c_m, c_s = pi(p.cm_p, p.cm_i), pi(p.cs_p, p.cs_i)
    c1, c4 = pi(p.c1_p, p.c1_i), pi(p.c4_p, p.c4_i)
    d = jnp.exp(-s * delay)
    g = p.c2 * z_e + c4
    a11 = 1.0 + p.c6 - p.b * p.c3
    a12 = -d * g
    a21 = -d * p.c3
    a22 = z_s + c_s + (1.0 + p.c5) * z_e + (1.0 - d * d) * g / p.b
    r1 = z_m + c_m + p.b * c1
    r2 = d * c1
    z_t = (r1 * a22 - a12 * r2) / (a11 * a22 - a12 * a21)
    return z_t, z_e, z_m


def impedance_mismatch(params: Params, config: DesignConfig):
    o, p = config.objective, config.problem
    freqs = jnp.geomspace(o.frequency_min, o.frequency_max, o.n_frequencies)
    omega = 2 * jnp.pi * freqs
    values = []
    for be, ke in p.environments:
        for delay in p.delays:
            z_t, z_e, z_m = transmitted_impedance(params, be, ke, delay, omega)
            rel = jnp.abs(z_t - z_e) / (jnp.abs(z_t) + jnp.abs(z_e) + jnp.abs(z_m))
            values.append(jnp.mean(rel**2))
    return jnp.mean(jnp.stack(values))


# ----------------------------------------------------------------------------- the problem


def steady_state_positions(params: Params, law, env_damping, env_stiffness):
    """(x_m, x_s) at steady state under a unit constant operator force: the loop equations with every
    velocity zero and constant delays (each line read returns the value sent), solved exactly (they
    are affine in the two positions)."""
    p = params.replace(env_damping=env_damping, env_stiffness=env_stiffness)

    def residuals(x):
        x_m, x_s = x[0], x[1]
        f_h = 1.0 - p.operator_stiffness * x_m
        f_e = p.env_stiffness * x_s
        m1 = p.c3 * f_h + p.c1_i * x_m
        n2 = p.c2 * f_e + p.c4_i * x_s
        n1, m2, _, _ = law(p.b, m1, n2, lambda current: current, lambda current: current)
        return jnp.stack([-(1.0 + p.c6) * f_h + p.cm_i * x_m + n1, -m2 + (1.0 + p.c5) * f_e + p.cs_i * x_s])

    zero = jnp.zeros((2,), jnp.result_type(p.b, jnp.float32))
    (a, b), (c, d) = jax.jacfwd(residuals)(zero)
    r = -residuals(zero)
    # Cramer's rule, not jnp.linalg.solve: a batched LAPACK call under vmap can deadlock XLA:CPU's
    # intra-op pool (see models/networks._orthogonal)
    det = a * d - b * c
    return jnp.stack([d * r[0] - b * r[1], a * r[1] - c * r[0]]) / det
