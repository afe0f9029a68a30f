"""Batched generation of ideal / disturbed rollout pairs (pure numerics, no disk).

Every trajectory i has its own key ``fold_in(PRNGKey(seed), i)``, split into the keys of its
operator force, its delay jitter (per direction) and its noise, so a trajectory's data depend on
(config, seed, i) only: not on the chunk it is simulated in, nor on how many devices share the work.
For each trajectory the ideal scenario (no noise, constant nominal delay) and the disturbed one
(held Gaussian delay jitter, band-limited noise on M1 and N2) run in one batched simulator call.

Operator-input kinds are assigned by a smooth weighted round robin over ``config.kinds``, so kinds
are interleaved along the trajectory index (and hence along the split timeline): every split
sees every kind in proportion.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from ..evaluate import Condition, Setup, ideal_and_disturbed
from ..signals import forces as force_lib
from ..sim import DelayLineChannel, Drive, SimConfig, params_from_dict, simulate
from ..sim import packets as packets_lib
from ..sim.channels import LAWS
from .config import DataConfig

SCENARIOS = ("ideal", "disturbed")
SNR_SIGNALS = ("M1", "N2", "N1", "M2", "x_m", "x_s")


def assign_kinds(config: DataConfig) -> np.ndarray:
    """Index into ``config.kinds`` for every trajectory (smooth weighted round robin, seed-free)."""
    weights = np.array([w for _, w in config.kinds], dtype=np.float64)
    weights = weights / weights.sum()
    current = np.zeros_like(weights)
    out = np.empty(config.n_trajectories, dtype=np.int8)
    for i in range(config.n_trajectories):
        current += weights
        j = int(np.argmax(current))
        current[j] -= 1.0
        out[i] = j
    return out


def sim_config(config: DataConfig) -> SimConfig:
    return SimConfig(n_steps=config.n_steps, dt=config.dt, max_delay=config.max_delay,
                     noise_mode=config.noise_mode, record=config.simulated_signals, decimate=config.decimate,
                     dtype="float32")


def force_generators(config: DataConfig) -> dict:
    """The generator (`signals.forces.generator`) of every operator-input kind of a dataset config."""
    a = config.amplitude
    band = dict(min_frequency=config.min_frequency, max_frequency=config.max_frequency)
    return {
        "step": force_lib.generator("random-step", amplitude=a),
        "sine": force_lib.generator("random-sine", amplitude=a, **band),
        "multisine": force_lib.generator("random-multisine", amplitude=a, n_tones=3, **band),
        "chirp": force_lib.generator("random-chirp", amplitude=a, **band),
        "spline": force_lib.generator("random-spline", amplitude=a, knot_spacing=config.knot_spacing),
        "mixture": force_lib.generator("random-mixture", amplitude=a),
    }


def force_of_kind(config: DataConfig, kind_names, key, kind):
    """F_h*(t) of one trajectory: every kind is drawn (cheap) and the assigned one is selected."""
    # a numpy (concrete) time vector: the spline generator sizes its knots from it
    t = (np.arange(config.n_steps, dtype=np.float64) * config.dt).astype(np.float32)
    makers = force_generators(config)
    options = jnp.stack([makers[name](key, t).astype(jnp.float32) for name in kind_names])
    return options[kind]


def disturbance(config: DataConfig) -> tuple[Condition, Setup]:
    """The dataset's disturbance as a condition and its timing, for `evaluate.build_drive`."""
    condition = Condition(delay=config.delay, jitter_variance=config.jitter_variance,
                          noise_power=config.noise_power, name="training disturbance")
    setup = Setup(duration=config.duration, dt=config.dt, jitter_sample_time=config.jitter_sample_time,
                  noise_sample_time=config.noise_sample_time, noise_mode=config.noise_mode,
                  independent_directions=config.independent_directions)
    return condition, setup


def _drives(config: DataConfig, keys, kinds):
    """(ideal, disturbed) Drives for a batch of trajectory keys; both share one force per trajectory."""
    kind_names = config.kind_names()
    parts = jax.vmap(lambda k: jax.random.split(k, 4))(keys)          # force, T_f, T_b, noise
    # lax.map, not vmap: each force is computed by the same per-trajectory program whatever the
    # batch, so its bits do not depend on the chunk (vectorised transcendentals and batched
    # reductions round differently for different batch sizes)
    force = jax.lax.map(lambda a: force_of_kind(config, kind_names, *a), (parts[:, 0], kinds))
    return ideal_and_disturbed(force, *disturbance(config), keys=parts[:, 1:])


def _make_drives(config: DataConfig, keys, kinds):
    """Ideal and disturbed drives stacked into one batch (ideal rows first)."""
    ideal, disturbed = _drives(config, keys, kinds)
    if config.network is not None:
        ideal, disturbed = on_network(config, keys, ideal, disturbed)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ideal, disturbed)


LOSS_DRAWS = 13     # a trajectory's packet-loss draws: `fold_in` of its key (its other draws unchanged)


def on_network(config: DataConfig, keys, ideal: Drive, disturbed: Drive):
    """(ideal, disturbed) with the disturbed drive on the config's packet network, each trajectory's
    losses drawn from its own key (so they do not depend on its chunk), and the ideal one on its
    interpolated nominal line, given as ages ``T/dt`` (fractional steps: the loop reads the line at
    ``age·dt``, the interpolated read) so that both halves of the batch have packets. A side
    holding a sample older than the delay line keeps (``max_delay``) reads the oldest it keeps: the
    ages are capped there, so the recorded ``age_f``, ``age_b`` are the ones the loop applied."""
    network, n, dt = config.network, config.n_steps, config.dt
    one = lambda key, drive: network.packets(jax.random.fold_in(key, LOSS_DRAWS),
                                             jax.tree.map(lambda a: a[None], drive), dt)
    packets = jax.vmap(one)(keys, disturbed)
    packets = packets_lib.capped(jax.tree.map(lambda age: age[:, 0], packets), config.max_delay, dt)
    interpolated = lambda held: jnp.asarray(packets_lib.per_step(held, n) / dt, jnp.float32)
    return (ideal.replace(packets=packets_lib.Packets(interpolated(ideal.delay_forward), interpolated(ideal.delay_backward))),
            disturbed.replace(packets=packets))


def loss_draws(config: DataConfig, indices=None) -> np.ndarray:
    """(2, B, P) bool: the loss draws of the disturbed scenario's forward and backward packets of
    trajectories `indices` (default all), exactly those `on_network` drew (`data info` reports
    their realised rate and burst length). A config without a packet network has none: (2, B, 0)."""
    indices = np.arange(config.n_trajectories) if indices is None else np.asarray(indices)
    network = config.network
    if network is None:
        return np.zeros((2, indices.size, 0), bool)
    n_packets = len(range(0, config.n_steps, network.period))
    with jax.enable_x64(False):
        keys = trajectory_keys(config, indices)
        lost = jax.vmap(lambda key: network.lost(jax.random.fold_in(key, LOSS_DRAWS), 1, n_packets)[:, 0])(keys)
    return np.asarray(lost).swapaxes(0, 1)


def _simulate(config: DataConfig, params, drive):
    sim = sim_config(config)
    records, status = simulate(params, drive, sim, DelayLineChannel(LAWS[config.channel]))
    if config.decimate == 1:
        from ..sim.received import replay

        # what each side's lines were read at: the delays, or on a packet network the ages held
        t_f, t_b = (records["age_f"], records["age_b"]) if "age_f" in records else (records["T_f"], records["T_b"])
        records["N2_rx"], records["w_rx"] = replay(records["M1"], records["N2"], t_f, t_b,
                                                   b=params.b, nominal=config.delay, dt=config.dt, config=sim)
    return records, status


# Fields that do not enter the compiled generation program (the seed only changes the keys passed
# in; the batch size is an input shape; preprocessing happens later): configs differing only in
# these share one compiled program.
_NOT_COMPILED = ("seed", "n_trajectories", "chunk_trajectories", "window", "stride", "test_fraction", "n_folds",
                 "validation_fraction", "drop_outliers", "outlier_quantile", "outlier_margin")
_CACHE: dict = {}


def _compiled(config: DataConfig, n_devices: int):
    key = (tuple((k, v) for k, v in vars(config).items() if k not in _NOT_COMPILED), n_devices)
    if key not in _CACHE:
        if len(_CACHE) >= 16:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = _build(config, n_devices)
    return _CACHE[key]


def _build(config: DataConfig, n_devices: int):
    """The two compiled stages (drives, then the simulator) for a config and a device count.

    They are compiled apart on purpose: fused into one program, XLA vectorises the force
    generators differently for different batch sizes, and a trajectory's bits would then depend
    on its chunk. Apart, every stage is elementwise over the batch and batch-size invariant.
    With several devices each stage runs under `shard_map`, the batch split over a 1-D mesh.
    """
    drives = functools.partial(_make_drives, config)
    sim = functools.partial(_simulate, config)
    if n_devices == 1:
        return jax.jit(drives), jax.jit(sim)
    from jax.sharding import Mesh, PartitionSpec as P
    mesh = Mesh(np.array(jax.local_devices()[:n_devices]), ("batch",))
    # the drive is built per device from its own keys; ideal rows first *within* each device
    sharded_drives = jax.shard_map(drives, mesh=mesh, in_specs=(P("batch"), P("batch")), out_specs=P("batch"), check_vma=False)
    sharded_sim = jax.shard_map(sim, mesh=mesh, in_specs=(P(), P("batch")), out_specs=P("batch"), check_vma=False)
    return jax.jit(sharded_drives), jax.jit(sharded_sim)


def trajectory_keys(config: DataConfig, indices) -> jax.Array:
    root = jax.random.PRNGKey(config.seed)
    return jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.asarray(indices, jnp.uint32))


def simulate_trajectories(config: DataConfig, indices, n_devices: int | None = None,
                          pad_to: int | None = None) -> dict[str, np.ndarray]:
    """Records of trajectories `indices` (a contiguous range or any index array) as numpy arrays:
    ``ideal/<signal>``, ``disturbed/<signal>`` (b, n_records) float32, ``force`` (b, n_records),
    ``status/ideal``, ``status/disturbed`` (b,) int32 (−1 healthy, else the first diverged step).

    The batch is padded to a multiple of the device count (and to `pad_to`, so that a short last
    chunk reuses the compiled program); padding rows are simulated and dropped. A trajectory's
    values do not depend on its batch, its position in it, or the number of devices."""
    return _dispatch(config, indices, n_devices, pad_to)()


def _dispatch(config: DataConfig, indices, n_devices: int | None, pad_to):
    """Start the simulation of `indices` (JAX dispatches asynchronously) and return a function
    that waits for it and returns the numpy records: the caller can write one chunk while the
    next one is simulated."""
    # Generation always runs with 32-bit JAX defaults: the force generators draw in the default
    # float type, so with x64 on the same seed would give other numbers (and other bytes).
    with jax.enable_x64(False):
        indices = np.asarray(indices, dtype=np.int64)
        n_devices = n_devices or len(jax.local_devices())
        b = indices.shape[0]
        if b == 0:
            raise ValueError("no trajectory to simulate")
        padded = -(-max(b, pad_to or 0) // n_devices) * n_devices
        # padding rows reuse the first index: computed and dropped, they never reach the output
        index = np.concatenate([indices, np.full(padded - b, indices[0], np.int64)])
        kinds = assign_kinds(config)[index].astype(np.int32)
        params = params_from_dict(dict(config.params))
        make_drives, sim = _compiled(config, n_devices)
        drive = make_drives(trajectory_keys(config, index), jnp.asarray(kinds))
        records, status = sim(params, drive)

    def collect() -> dict[str, np.ndarray]:
        # rows are [ideal | disturbed] within each device's block of `per` trajectories
        per = padded // n_devices
        order = np.arange(2 * padded).reshape(n_devices, 2, per)
        ideal_rows, disturbed_rows = order[:, 0].reshape(-1)[:b], order[:, 1].reshape(-1)[:b]
        out = {}
        for name in config.signals:
            value = np.asarray(records[name])
            out[f"ideal/{name}"], out[f"disturbed/{name}"] = value[ideal_rows], value[disturbed_rows]
        out["force"] = np.asarray(drive.force)[ideal_rows, ::config.decimate]
        flags = np.asarray(status)
        out["status/ideal"], out["status/disturbed"] = flags[ideal_rows], flags[disturbed_rows]
        return out

    return collect


class SNRAccumulator:
    """Per-signal power of the ideal signal and of (disturbed − ideal), summed over healthy trajectories.

    SNR_dB = 10 log10(sum ideal² / sum (disturbed − ideal)²): how far the disturbed scenario strays
    from the ideal one, for the learning inputs (M1, N2) what a learned channel must undo, and for
    the outputs what the disturbance does to the loop with the wave channel.
    """

    def __init__(self, signals):
        self.signals = [s for s in SNR_SIGNALS if s in signals]
        self.signal = {s: 0.0 for s in self.signals}
        self.error = {s: 0.0 for s in self.signals}
        self.count = 0

    def update(self, chunk: dict) -> None:
        ok = (chunk["status/ideal"] < 0) & (chunk["status/disturbed"] < 0)
        if not ok.any():
            return
        self.count += int(ok.sum())
        for s in self.signals:
            ideal, disturbed = chunk[f"ideal/{s}"][ok], chunk[f"disturbed/{s}"][ok]
            error = disturbed - ideal
            # per-trajectory sums in float32 (cheap, no float64 copy), summed over trajectories in float64
            self.signal[s] += float(np.einsum("ij,ij->i", ideal, ideal).astype(np.float64).sum())
            self.error[s] += float(np.einsum("ij,ij->i", error, error).astype(np.float64).sum())

    def result(self) -> dict[str, float]:
        out = {}
        for s in self.signals:
            if self.count == 0 or self.signal[s] == 0:
                out[s] = float("nan")
            elif self.error[s] == 0:
                out[s] = float("inf")
            else:
                out[s] = 10.0 * math.log10(self.signal[s] / self.error[s])
        return out


def generate_chunks(config: DataConfig, n_devices: int | None = None, progress=None,
                    timings: dict | None = None, prefetch: bool = True) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """Yields ``(first_index, records)`` for consecutive chunks of ``config.chunk_trajectories``.

    `progress(n_done_trajectories, n_steps_done)` is called after each chunk. `timings`, when given,
    accumulates ``simulate_s`` (the time spent waiting for the simulator, including the first
    compile, and with several processes the gather) and ``first_chunk_s``. With `prefetch` (one
    process), chunk k + 1 is dispatched before chunk k is handed out, so the caller's writing
    overlaps the next simulation (JAX runs it asynchronously); two chunks are then in memory.

    Several processes (after ``jax.distributed.initialize``): every process must iterate in
    lockstep; each simulates its contiguous share of every chunk on its local devices and the
    shares are gathered (``process_allgather``), so every process yields the whole chunk. A
    trajectory's values do not depend on the process that computed it.
    """
    size = config.chunk_trajectories
    full = min(size, config.n_trajectories)
    n_proc, me = jax.process_count(), jax.process_index()
    per = -(-full // n_proc)
    firsts = list(range(0, config.n_trajectories, size))
    span = lambda first: np.arange(first, min(first + size, config.n_trajectories))
    pending = None
    for position, first in enumerate(firsts):
        indices = span(first)
        start = time.perf_counter()
        if n_proc == 1:
            # one chunk ahead: the next chunk is dispatched before this one is handed out for writing
            current = pending or _dispatch(config, indices, n_devices, full)
            pending = (_dispatch(config, span(firsts[position + 1]), n_devices, full)
                       if prefetch and position + 1 < len(firsts) else None)
            chunk = current()
        else:
            from jax.experimental import multihost_utils
            mine = indices[me * per:(me + 1) * per]
            local = simulate_trajectories(config, mine if mine.size else indices[:1], n_devices, pad_to=per)
            local = {k: np.concatenate([v, np.repeat(v[:1], per - v.shape[0], axis=0)]) if v.shape[0] < per else v
                     for k, v in local.items()}
            gathered = multihost_utils.process_allgather(local)
            chunk = {k: np.asarray(v).reshape((-1,) + v.shape[2:])[:indices.size] for k, v in gathered.items()}
        if timings is not None:
            elapsed = time.perf_counter() - start
            timings["simulate_s"] = timings.get("simulate_s", 0.0) + elapsed
            if first == 0:
                timings["first_chunk_s"] = elapsed
        yield first, chunk
        if progress is not None:
            progress(len(indices), 2 * len(indices) * config.n_steps)


def learning_arrays(config: DataConfig, arrays: dict) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Inputs (B, N, C_in) and targets (B, N, 2) of the learning problem.

    Inputs: disturbed M1, disturbed N2 and the delay deviation T_d = T_f − T0 (forward; plus the
    backward T_d when the directions are independent). Targets: ideal N1 and ideal M2 at the same
    sample. The absolute delay is T0 + T_d (clipped below at dt by the simulator).
    """
    names_in = ["M1", "N2", "T_d"]
    columns = [arrays["disturbed/M1"], arrays["disturbed/N2"], arrays["disturbed/T_f"] - np.float32(config.delay)]
    if config.independent_directions:
        names_in.append("T_d_backward")
        columns.append(arrays["disturbed/T_b"] - np.float32(config.delay))
    inputs = np.stack(columns, axis=-1).astype(np.float32)
    targets = np.stack([arrays["ideal/N1"], arrays["ideal/M2"]], axis=-1).astype(np.float32)
    return inputs, targets, names_in, ["N1", "M2"]
