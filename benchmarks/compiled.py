"""The compiled-loop reference of the simulator benchmark: the same equations as `teleop_jax.sim`
(modified wave channel, jittered delays read by linear interpolation, in-loop noise, backward-Euler
implicit step solved exactly, divergence frozen and reported as the simulator does), written as a
plain loop per trajectory and compiled with Numba, parallel over the batch (`prange`).

Numba is a benchmark-only extra (``pip install 'teleop-jax[bench]'``); `available()` says whether
it is installed. The delay lines are the recorded N1 / N2 histories themselves (full recording),
so no ring buffer is needed.
"""

from __future__ import annotations

import math

import numpy as np

SIGNALS = ("x_m", "v_m", "x_s", "v_s", "F_h", "F_e", "M1", "M2", "N1", "N2", "T_f", "T_b", "E")
PARAMS = ("master_mass", "master_damping", "slave_mass", "slave_damping", "cm_p", "cm_i", "cs_p", "cs_i",
          "c1_p", "c1_i", "c2", "c3", "c4_p", "c4_i", "c5", "c6", "b", "operator_damping", "operator_stiffness",
          "env_damping", "env_stiffness")

_kernel = None


def available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _compile():
    import numba as nb

    @nb.njit(parallel=True, error_model="numpy")
    def kernel(p, force, dfw, dbw, hold_d, noise, hold_n, dt, max_lag, threshold, out, status):
        mm, dm, ms, ds, cmp_, cmi, csp, csi = p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]
        c1p, c1i, c2, c3, c4p, c4i, c5, c6, b = p[8], p[9], p[10], p[11], p[12], p[13], p[14], p[15], p[16]
        bh, kh, be, ke = p[17], p[18], p[19], p[20]
        batch, n = force.shape
        hd, hn = dfw.shape[1], noise.shape[1]
        # Coefficients of the unknown velocities (the affine parts that do not change per step).
        fh_a = -bh - kh * dt
        fe_a = be + ke * dt
        m1_a = c3 * fh_a + c1p + c1i * dt
        n2_a = c2 * fe_a + c4p + c4i * dt
        a11 = mm / dt + dm - (1.0 + c6) * fh_a + cmp_ + cmi * dt + b * m1_a
        a22_0 = ms / dt + ds + (1.0 + c5) * fe_a + csp + csi * dt
        for i in nb.prange(batch):
            xm = 0.0
            vm = 0.0
            xs = 0.0
            vs = 0.0
            energy = 0.0
            n1_line = out[8, i]
            n2_line = out[9, i]
            status[i] = -1
            for k in range(n):
                if not (abs(xm) < threshold and abs(vm) < threshold and abs(xs) < threshold
                        and abs(vs) < threshold and math.isfinite(energy)):
                    status[i] = k - 1
                    for j in range(k, n):
                        for s in range(13):
                            out[s, i, j] = np.nan
                    break
                tf = dfw[i, min(k // hold_d, hd - 1)]
                tb = dbw[i, min(k // hold_d, hd - 1)]
                row = min(k // hold_n, hn - 1)
                fh_c = force[i, k] - kh * xm
                fe_c = ke * xs
                m1_c = c3 * fh_c + c1i * xm + noise[i, row, 0]
                n2_c = c2 * fe_c + c4i * xs + noise[i, row, 1]
                # N2 read at T_b (backward line), N1 read at T_f (forward line): linear interpolation;
                # below one step the newer point is this step's own value.
                lag = min(max(tb / dt, 0.0), max_lag)
                w = int(math.floor(lag))
                fr = lag - w
                older = n2_line[k - w - 1] if k - w - 1 >= 0 else 0.0
                if w == 0:
                    cb = 1.0 - fr
                    pb = fr * older
                else:
                    cb = 0.0
                    pb = (1.0 - fr) * (n2_line[k - w] if k - w >= 0 else 0.0) + fr * older
                lag = min(max(tf / dt, 0.0), max_lag)
                w = int(math.floor(lag))
                ff = lag - w
                older = n1_line[k - w - 1] if k - w - 1 >= 0 else 0.0
                if w == 0:
                    cf = 1.0 - ff
                    pf = ff * older
                else:
                    cf = 0.0
                    pf = (1.0 - ff) * (n1_line[k - w] if k - w >= 0 else 0.0) + ff * older
                # N1 = b M1 + N2(t − T_b);  M2 = (N1(t − T_f) − N2) / b
                n1_c = b * m1_c + cb * n2_c + pb
                n1_a = b * m1_a
                n1_s = cb * n2_a
                m2_c = (cf * n1_c + pf - n2_c) / b
                m2_a = cf * n1_a / b
                m2_s = (cf * n1_s - n2_a) / b
                b1 = -mm / dt * vm - (1.0 + c6) * fh_c + cmi * xm + n1_c
                a12 = n1_s
                a21 = -m2_a
                a22 = a22_0 - m2_s
                b2 = -ms / dt * vs - m2_c + (1.0 + c5) * fe_c + csi * xs
                det = a11 * a22 - a12 * a21
                vm = (a12 * b2 - a22 * b1) / det
                vs = (a21 * b1 - a11 * b2) / det
                xm = xm + dt * vm
                xs = xs + dt * vs
                m1 = m1_c + m1_a * vm
                n2 = n2_c + n2_a * vs
                n1 = n1_c + n1_a * vm + n1_s * vs
                m2 = m2_c + m2_a * vm + m2_s * vs
                energy = energy + dt * (m1 * n1 - m2 * n2)
                out[0, i, k] = xm
                out[1, i, k] = vm
                out[2, i, k] = xs
                out[3, i, k] = vs
                out[4, i, k] = fh_c + fh_a * vm
                out[5, i, k] = fe_c + fe_a * vs
                out[6, i, k] = m1
                out[7, i, k] = m2
                out[8, i, k] = n1
                out[9, i, k] = n2
                out[10, i, k] = tf
                out[11, i, k] = tb
                out[12, i, k] = energy

    return kernel


def prepare(params, drive, dt: float, buffer_length: int, threshold: float = 1e6):
    """The kernel's inputs for a modified-wave rollout of `drive` (a `teleop_jax.sim.Drive`, in-loop
    noise, one hold time for both delay directions) with `params` (a `Params`)."""
    as64 = lambda a: np.ascontiguousarray(np.asarray(a, np.float64))
    p = np.array([float(getattr(params, name)) for name in PARAMS])
    return (p, as64(drive.force), as64(drive.delay_forward.values), as64(drive.delay_backward.values),
            drive.delay_forward.hold_steps, as64(drive.noise.values), drive.noise.hold_steps, float(dt),
            float(buffer_length - 1), float(threshold))


def simulate_compiled(inputs, dtype=np.float32):
    """Every signal of `SIGNALS` as (B, N) arrays and the status (B,), from `prepare`'s inputs."""
    global _kernel
    if _kernel is None:
        _kernel = _compile()
    batch, n = inputs[1].shape
    out = np.empty((len(SIGNALS), batch, n), dtype)
    status = np.empty(batch, np.int32)
    _kernel(*inputs, out, status)
    return dict(zip(SIGNALS, out)), status
