"""A plain NumPy implementation of the same loop: slow, obvious, independent of the JAX code.

Used as the float64 reference in the tests and as the batched-NumPy baseline of the simulator
benchmark. It keeps the full history of the line signals instead of a ring buffer and solves the
implicit step from hand-derived affine coefficients instead of automatic differentiation.
The three channel laws are written out again here, by hand, on the full histories.
"""

from __future__ import annotations

import numpy as np


class Affine:
    """c + a·v_m + s·v_s, elementwise over the batch: the implicit step's unknowns kept symbolic."""

    def __init__(self, c, a=0.0, s=0.0):
        self.c, self.a, self.s = np.asarray(c, float), np.asarray(a, float), np.asarray(s, float)

    def __add__(self, o):
        o = o if isinstance(o, Affine) else Affine(o)
        return Affine(self.c + o.c, self.a + o.a, self.s + o.s)

    __radd__ = __add__

    def __sub__(self, o):
        o = o if isinstance(o, Affine) else Affine(o)
        return Affine(self.c - o.c, self.a - o.a, self.s - o.s)

    def __mul__(self, k):  # k: scalar or per-lane array, never Affine
        return Affine(self.c * k, self.a * k, self.s * k)

    __rmul__ = __mul__

    def __truediv__(self, k):
        return self * (1.0 / k)

    def at(self, v_m, v_s):
        return self.c + self.a * v_m + self.s * v_s


def _delayed(history, k, delay, dt, current: Affine) -> Affine:
    """history[:, j] for j < k; the value at t_k − delay by linear interpolation."""
    batch = history.shape[0]
    lag = delay / dt
    whole = np.floor(lag).astype(int)
    frac = lag - whole
    lanes = np.arange(batch)
    sample = lambda j: np.where(j >= 0, history[lanes, np.clip(j, 0, None)], 0.0)
    older = sample(k - whole - 1)
    newer_past = sample(k - whole)
    now = (whole == 0)
    return current * (now * (1 - frac)) + Affine(np.where(now, 0.0, (1 - frac) * newer_past) + frac * older)


LAWS = ("modified-wave", "wave", "pure-delay")


def _channel(law, b, m1, n2, k, forward_hist, backward_hist, delay_forward, delay_backward, dt):
    """(N1, M2, forward value, backward value) of one law at step k, the lines as full histories."""
    if law == "modified-wave":
        n1 = m1 * b + _delayed(backward_hist, k, delay_backward, dt, n2)
        return n1, (_delayed(forward_hist, k, delay_forward, dt, n1) - n2) / b, n1, n2
    m1_delayed = _delayed(forward_hist, k, delay_forward, dt, m1)
    n2_delayed = _delayed(backward_hist, k, delay_backward, dt, n2)
    if law == "wave":
        return n2_delayed + (m1 - m1_delayed) * b, m1_delayed + (n2 - n2_delayed) / b, m1, n2
    if law == "pure-delay":
        return n2_delayed, m1_delayed, m1, n2
    raise ValueError(f"unknown law {law!r}; known: {LAWS}")


def simulate_numpy(p: dict, force, delay_forward, delay_backward, noise, dt: float, law: str = "modified-wave"):
    """force, delays (s), per step (B, N); noise (B, N, 2) on (M1, N2), in the loop; `law` one of
    LAWS. Returns a dict of (B, N)."""
    force = np.asarray(force, float)
    batch, n = force.shape
    x_m = v_m = x_s = v_s = np.zeros(batch)
    energy = np.zeros(batch)
    forward_hist = np.zeros((batch, n))
    backward_hist = np.zeros((batch, n))
    out = {k: np.zeros((batch, n)) for k in ("x_m", "v_m", "x_s", "v_s", "F_h", "F_e", "M1", "M2", "N1", "N2", "E")}
    for k in range(n):
        vm = Affine(0.0, 1.0, 0.0)
        vs = Affine(0.0, 0.0, 1.0)
        xm = vm * dt + x_m
        xs = vs * dt + x_s
        f_h = (vm * (-p["operator_damping"]) + xm * (-p["operator_stiffness"])) + force[:, k]
        f_e = vs * p["env_damping"] + xs * p["env_stiffness"]
        m1 = f_h * p["c3"] + vm * p["c1_p"] + xm * p["c1_i"] + noise[:, k, 0]
        n2 = f_e * p["c2"] + vs * p["c4_p"] + xs * p["c4_i"] + noise[:, k, 1]
        n1, m2, forward, backward = _channel(law, p["b"], m1, n2, k, forward_hist, backward_hist,
                                             delay_forward[:, k], delay_backward[:, k], dt)
        master = ((vm - v_m) * (p["master_mass"] / dt) + vm * p["master_damping"] - f_h * (1 + p["c6"])
                  + vm * p["cm_p"] + xm * p["cm_i"] + n1)
        slave = ((vs - v_s) * (p["slave_mass"] / dt) + vs * p["slave_damping"] - m2
                 + f_e * (1 + p["c5"]) + vs * p["cs_p"] + xs * p["cs_i"])
        det = master.a * slave.s - master.s * slave.a
        v_m = (-master.c * slave.s + master.s * slave.c) / det
        v_s = (-master.a * slave.c + slave.a * master.c) / det
        values = {name: sig.at(v_m, v_s) for name, sig in
                  dict(x_m=xm, x_s=xs, F_h=f_h, F_e=f_e, M1=m1, M2=m2, N1=n1, N2=n2).items()}
        forward_hist[:, k] = forward.at(v_m, v_s) if isinstance(forward, Affine) else forward
        backward_hist[:, k] = backward.at(v_m, v_s) if isinstance(backward, Affine) else backward
        x_m, x_s = values["x_m"], values["x_s"]
        energy = energy + dt * (values["M1"] * values["N1"] - values["M2"] * values["N2"])
        values.update(v_m=v_m, v_s=v_s, E=energy)
        for name, value in values.items():
            out[name][:, k] = value
    return out
