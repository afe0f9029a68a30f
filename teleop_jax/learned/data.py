"""A stored dataset as per-step sequences for the network-causal recipe.

Per side and step: the five features of what that side knew (`features.from_received`, from the
stored port signals and received signals), the exact analytic output, the ideal target (the ideal
scenario's N1 or M2) and the dataset channel's own disturbed output (the wave-channel baseline).

Splits are the dataset's timeline bands (`data.windows.band_bounds`: K contiguous folds, the
validation slice, the test part), as masks over (trajectory, step). A step is usable when its
trajectory is healthy in both scenarios and neither its inputs nor its targets fall outside the
dataset's outlier fences (fit on the fit part, `data.windows`). Test metrics are taken at the
steps the paper recipe scores (the last sample of each of its test windows), so both recipes are
scored on the same samples.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import UserError
from ..data.windows import band_bounds
from ..sim.received import SIDES, from_received

OUTPUTS = {"master": "N1", "slave": "M2"}


@dataclasses.dataclass
class SideData:
    U: np.ndarray           # (B, N, 5) raw features
    local: np.ndarray       # (B, N) this side's own port sample at each step (M1 / N2, as the channel carried it)
    analytic: np.ndarray    # (B, N) the analytic output, physical
    target: np.ndarray      # (B, N) the ideal output, physical
    wave: np.ndarray        # (B, N) the dataset channel's output under the disturbance


@dataclasses.dataclass
class CausalData:
    sides: dict             # "master" / "slave" -> SideData
    bands: dict             # band name -> (B, N) bool
    usable: np.ndarray      # (B, N) bool
    test_steps: np.ndarray  # (n, 2) (trajectory, step) scored on the test part
    t0: np.ndarray          # (B,) Prophet's clock at each trajectory's first step (s)
    dt: float
    nominal: float          # T0 of the playout buffers (the dataset's nominal delay)
    b: float                # the wave impedance of the dataset's plant
    n_folds: int
    noise_hold: int = 0     # steps between redraws of the in-loop noise (0: no noise)

    @property
    def shape(self):
        return self.usable.shape


def read_delays(ds):
    """(B, N) each: what each side's lines were read at in the disturbed scenario, the delays the
    features see. On interpolated lines the network delays T_f, T_b; on a packet network the ages
    of the newest packet each side holds (``age_f``, ``age_b``, from the time stamps), which is all
    a side knows there and what the channel is handed in the loop (`sim.channels.Ports`)."""
    a = ds.arrays
    if ds.config.network is not None:
        return a["disturbed/age_f"], a["disturbed/age_b"]
    return a["disturbed/T_f"], a["disturbed/T_b"]


def causal_data(ds, prep, n_folds: int | None = None) -> CausalData:
    """The causal recipe's view of a stored dataset `ds` with its preprocessing `prep` (the
    dataset's own number of folds unless `n_folds`)."""
    from ..sim import params_from_dict

    c = ds.config
    if c.decimate != 1 or "N2_rx" not in c.signals:
        raise UserError(f"{ds.path}: the causal recipe needs every step recorded (decimate 1) and the received "
                        "signals N2_rx, w_rx (datasets of teleop-jax >= 0.2); regenerate it")
    a = ds.arrays
    b = float(params_from_dict(dict(c.params)).b)
    t_f, t_b = read_delays(ds)
    feats = from_received(a["disturbed/M1"], a["disturbed/N2"], a["disturbed/N2_rx"], a["disturbed/w_rx"],
                          t_f, t_b, b=b, nominal=float(c.delay), dt=float(c.dt))
    local = {"master": a["disturbed/M1"], "slave": a["disturbed/N2"]}
    sides = {side: SideData(np.asarray(feats[f"u_{side}"]), np.asarray(local[side], np.float32),
                            np.asarray(feats[f"a_{side}"]),
                            np.asarray(a[f"ideal/{OUTPUTS[side]}"], np.float32),
                            np.asarray(a[f"disturbed/{OUTPUTS[side]}"], np.float32)) for side in SIDES}
    B, N = c.n_trajectories, c.n_records
    flat = np.arange(B * N).reshape(B, N)
    n_folds = int(n_folds or c.n_folds)
    bands = {name: (flat >= lo) & (flat < hi)
             for name, (lo, hi) in band_bounds(B * N, c.test_fraction, c.validation_fraction, n_folds).items()}
    inputs, targets, _, _ = ds.learning_arrays()
    rule = prep.outlier_rule
    outlier = rule.outliers(np.concatenate([inputs, targets], axis=-1))
    usable = ds.healthy[:, None] & ~outlier
    w = prep.splits.window
    test = prep.splits.windows["test"]
    test_steps = np.stack([test[:, 0], test[:, 1] + w - 1], axis=1)
    return CausalData(sides, bands, usable, test_steps, (np.arange(B) * N * c.dt).astype(np.float64),
                      float(c.dt), float(c.delay), b, n_folds,
                      round(c.noise_sample_time / c.dt) if c.noise_power > 0 else 0)


def fold_masks(data: CausalData, gap: int) -> np.ndarray:
    """(K + 1, B, N) training steps of each member: the fit part minus fold k and `gap` steps
    either side of it along the timeline (member k), and the whole fit part (the refit, last)."""
    B, N = data.shape
    fit = data.bands["fit"] & data.usable
    flat = np.arange(B * N).reshape(B, N)
    masks = []
    for k in range(data.n_folds):
        fold = data.bands[f"fold{k}"]
        lo, hi = flat[fold].min(), flat[fold].max() + 1
        masks.append(fit & ((flat < lo - gap) | (flat >= hi + gap)))
    masks.append(fit)
    return np.stack(masks)
