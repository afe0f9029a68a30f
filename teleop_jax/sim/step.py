"""One step of the discretised four-channel loop: its configuration, its inputs, its state and the step.

Discretisation: backward Euler on positions and velocities of both devices, x_k = x_{k-1} + dt·v_k,
with everything else (operator and environment forces, the channel inputs and outputs) evaluated
at step k. The channel feeds the master's own velocity back through b·M1 (b ≈ 62), a pole of a few
milliseconds, so the velocities are solved implicitly from the two residual equations of master
and slave (a 2×2 linear solve per trajectory).

The channel is a value (`channels.py`): for an affine channel (every delay-line law, the
network-causal learned channel) the residuals are built symbolically in one pass (`affine.py`)
and the solve is the exact implicit step; a non-affine channel is linearised at the previous
velocities (`jax.linearize`: one evaluation and two tangents), a linearly implicit
(Rosenbrock–Euler) step, and evaluated once more at the solution. The channel's `damping` hook
(the passivity controller) sees the step as affine expressions and returns the port damping that
the solve then includes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ..errors import UserError
from .adjoint import BACKWARD_BLOCK
from . import delay as delay_line
from .affine import Affine
from .affine import solve as solve_affine
from .affine import value as affine_value
from .channels import DelayLineChannel, Ports, StepSystem, modified_wave
from .params import Params
from .rounding import add_compensated
SIGNALS: tuple[str, ...] = (
    "t", "x_m", "v_m", "x_s", "v_s", "F_h", "F_e", "M1", "M2", "N1", "N2", "T_f", "T_b", "E",
)
# What the master and the slave received over the network at each step, for channels that say
# (the delay-line channels: the backward line read at T_b, the forward line read at T_f).
RECEIVED_SIGNALS: tuple[str, ...] = ("rx_m", "rx_s")
# The age [s] of what the slave (age_f) and the master (age_b) use at each step: the delay on an
# interpolated line, the age of the newest arrived packet on a packet network (`packets.py`).
AGE_SIGNALS: tuple[str, ...] = ("age_f", "age_b")
RECORDABLE: tuple[str, ...] = SIGNALS + RECEIVED_SIGNALS + AGE_SIGNALS
NOISE_MODES = ("in_loop", "measurement")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings: changing any of these compiles a new program; everything else is a value."""

    n_steps: int
    dt: float = 1e-3
    max_delay: float = 2.0
    noise_mode: str = "in_loop"
    record: tuple[str, ...] = SIGNALS
    decimate: int = 1
    divergence_threshold: float = 1e6
    dtype: str = "float32"
    time_major: bool = False  # records (n_records, B) instead of (B, n_records): skips a transpose
    # Steps per block for the delay-line channels (`block.py`: the same numbers, far fewer, larger
    # steps); 0 steps one at a time. Other channels always step one at a time.
    block: int = 0
    # Reverse mode of the step loop with the delay lines' adjoint updated in place (`adjoint.py`);
    # False lets JAX differentiate the scan itself (needed for forward mode, `jax.jvp`).
    line_adjoint: bool = True
    # Steps per block of the line adjoint's backward pass (`adjoint.py`): a block's steps run as one
    # compiled loop and its scatters into the lines' adjoint once at its end. 1: a scatter per step.
    backward_block: int = BACKWARD_BLOCK
    # Trajectories stepped together: a larger batch runs in groups of `chunk`, one group's whole
    # rollout after the other, inside the same program, so that a group's state and delay lines stay
    # in the CPU's caches (README, "Benchmarks"); the numbers agree to float rounding. For forward
    # rollouts: under `grad` the backward pass pays per group. 0: the whole batch at once.
    chunk: int = 0

    def __post_init__(self):
        if not (self.dt > 0):
            raise UserError(f"dt must be > 0 s, got {self.dt}")
        if self.n_steps < 1:
            raise UserError(f"n_steps must be >= 1, got {self.n_steps}")
        if not self.max_delay >= 0:
            raise UserError(f"max_delay must be >= 0 s, got {self.max_delay}")
        if self.noise_mode not in NOISE_MODES:
            raise UserError(f"unknown noise_mode {self.noise_mode!r}; choose from {', '.join(NOISE_MODES)}")
        unknown = [s for s in self.record if s not in RECORDABLE]
        if unknown:
            raise UserError(f"unknown signal(s) {unknown} to record; known: {', '.join(RECORDABLE)}")
        if self.decimate < 1 or self.n_steps % self.decimate:
            raise UserError(f"decimate must be >= 1 and divide n_steps={self.n_steps}, got {self.decimate}")
        if self.block < 0 or (self.block and self.block % self.decimate):
            raise UserError(f"block must be 0 or a multiple of decimate={self.decimate}, got {self.block}")
        if self.backward_block < 1:
            raise UserError(f"backward_block must be >= 1 step, got {self.backward_block}")
        if self.chunk < 0:
            raise UserError(f"chunk must be >= 0 trajectories (0: the whole batch at once), got {self.chunk}")
        if self.dtype not in ("float32", "float64"):
            raise UserError(f"dtype must be float32 or float64, got {self.dtype!r}")
        if self.dtype == "float64" and not jax.config.jax_enable_x64:
            raise UserError("dtype float64 needs x64: call jax.config.update('jax_enable_x64', True) first")

    @property
    def buffer_length(self) -> int:
        return delay_line.buffer_length(self.max_delay, self.dt)

    @property
    def n_records(self) -> int:
        return self.n_steps // self.decimate

    def times(self):
        return jnp.arange(self.n_records, dtype=self.dtype) * (self.dt * self.decimate)


@struct.dataclass
class Held:
    """A piecewise-constant signal: entry j of the table holds for steps [j·hold_steps, (j+1)·hold_steps),
    and the last entry to the end.

    Delay profiles are tables of seconds, shape (B, H); noise is a table of shape (B, H, 2) (on M1
    and N2). A per-step user array is a table with hold_steps 1. The profile generators in
    `teleop_jax.signals` make one trajectory's table (no batch axis); `jax.vmap` them over keys.
    """

    values: Any
    hold_steps: int = struct.field(pytree_node=False, default=1)


def hold_steps(sample_time: float, dt: float) -> int:
    """The steps a value drawn every `sample_time` seconds holds at step `dt` (jitter, noise)."""
    steps = int(round(sample_time / dt))
    if steps < 1:
        raise UserError(f"sample time {sample_time} s is shorter than dt = {dt} s")
    return steps


@struct.dataclass
class Drive:
    """What drives a batch of rollouts: the operator force at every step, the delays, the noise."""

    force: Any            # (B, n_steps) operator force F_h* in N
    delay_forward: Held   # (B, H) master → slave delay, seconds
    delay_backward: Held  # (B, H) slave → master delay, seconds
    noise: Held           # (B, H, 2) additive noise on (M1, N2)
    # None: interpolated delay lines. A `packets.Packets`: a packet network, precomputed (the age
    # of what each side holds at every step, `packets.PacketNetwork.apply`, `packets.Trace.apply`).
    packets: Any = None


@struct.dataclass
class LoopState:
    """The loop's state for a batch: scalars per trajectory are (B,); the channel's own state."""

    x_m: Any
    v_m: Any
    x_s: Any
    v_s: Any
    energy: Any
    energy_error: Any     # the running energy's rounding, carried by its compensated sum (`rounding.py`)
    channel: Any          # whatever the channel's `init` made: delay lines, carries, ring buffers
    diverged_at: Any      # int32, −1 while the rollout is fine
    healthy: Any          # bool: this state is finite and inside the divergence threshold


def default_channel() -> DelayLineChannel:
    """The paper's channel: the modified wave law of Chen et al. over two delay lines."""
    return DelayLineChannel(modified_wave)


def init_state(config: SimConfig, batch: int, channel) -> LoopState:
    """The loop at rest with the channel at rest, for `batch` trajectories."""
    zero = jnp.zeros((batch,), config.dtype)
    return LoopState(zero, zero, zero, zero, zero, zero, channel.init(batch, config),
                     jnp.full((batch,), -1, jnp.int32), jnp.ones((batch,), bool))


def _equations(config, params: Params, channel, state: LoopState, inputs, velocities):
    """Every signal at step k for trial velocities (v_m, v_s), and the two dynamics residuals
    (undamped: the passivity controller's damping is added by the caller)."""
    k, f_star, t_f, t_b, noise = inputs
    p = params
    dt = config.dt
    v_m, v_s = velocities
    x_m = state.x_m + dt * v_m
    x_s = state.x_s + dt * v_s
    f_h = f_star - p.operator_damping * v_m - p.operator_stiffness * x_m
    f_e = p.env_damping * v_s + p.env_stiffness * x_s
    m1_clean = p.c3 * f_h + p.c1_p * v_m + p.c1_i * x_m
    n2_clean = p.c2 * f_e + p.c4_p * v_s + p.c4_i * x_s
    m1_noisy, n2_noisy = m1_clean + noise[..., 0], n2_clean + noise[..., 1]
    if config.noise_mode == "in_loop":
        m1_port, n2_port = m1_noisy, n2_noisy
    else:
        m1_port, n2_port = m1_clean, n2_clean
    n1, m2, memo = channel.outputs(params, state.channel, Ports(k, m1_port, n2_port, t_f, t_b, dt))
    master = (p.master_mass * (v_m - state.v_m) / dt + p.master_damping * v_m
              - (1.0 + p.c6) * f_h + p.cm_p * v_m + p.cm_i * x_m + n1)
    slave = (p.slave_mass * (v_s - state.v_s) / dt + p.slave_damping * v_s
             - m2 + (1.0 + p.c5) * f_e + p.cs_p * v_s + p.cs_i * x_s)
    signals = dict(x_m=x_m, v_m=v_m, x_s=x_s, v_s=v_s, F_h=f_h, F_e=f_e,
                   M1=m1_noisy, N2=n2_noisy, M1_port=m1_port, N2_port=n2_port, N1=n1, M2=m2)
    return (master, slave), signals, memo


def _linearised(config, params, channel, state, inputs):
    """A non-affine channel's step as affine expressions in (v_m, v_s), linearised at the previous
    velocities (one evaluation and two tangents), and its memo at that point."""
    def port_view(v):
        (master, slave), sig, memo = _equations(config, params, channel, state, inputs, v)
        return (master, slave, sig["M1_port"], sig["N1"], sig["M2"], sig["N2_port"]), memo

    v0 = (state.v_m, state.v_s)
    one, zero = jnp.ones_like(state.v_m), jnp.zeros_like(state.v_m)
    primal, tangent, memo = jax.linearize(port_view, v0, has_aux=True)
    d_m, d_s = tangent((one, zero)), tangent((zero, one))
    return [Affine(f - a * v0[0] - s * v0[1], a, s) for f, a, s in zip(primal, d_m, d_s)], memo


def _solve_step(config, params, channel, state: LoopState, inputs):
    """All signals at step k and the channel's memo, the velocities solved from the implicit step
    with the channel's damping (see the module doc)."""
    if channel.affine:
        symbols = (Affine(0.0, 1.0, 0.0), Affine(0.0, 0.0, 1.0))
        (master, slave), sig, memo = _equations(config, params, channel, state, inputs, symbols)
        m1, n1, m2, n2 = sig["M1_port"], sig["N1"], sig["M2"], sig["N2_port"]
    else:
        (master, slave, m1, n1, m2, n2), memo = _linearised(config, params, channel, state, inputs)
    act = channel.damping(state.channel, memo, StepSystem(master, slave, m1, n1, m2, n2, state.energy, config.dt))
    damp = lambda n1, m1, m2: (_scaled(_plus(n1, act.alpha, m1), act.master_scale), _scaled(m2, act.slave_scale))
    # The master's residual holds +N1 and the slave's −M2 (`_equations`): add what the action changes.
    damped = _plus(n1, act.alpha, m1)
    master = _plus(_plus(master, act.alpha, m1), -act.master_scale, damped)
    v_m, v_s = solve_affine(master, _plus(slave, act.slave_scale, m2))
    if channel.affine:
        n1, m2 = damp(n1, m1, m2)
        at = lambda x: affine_value(x, v_m, v_s)
        return {name: at(x) for name, x in dict(sig, N1=n1, M2=m2).items()}, jax.tree.map(at, memo)
    (_, _), sig, memo = _equations(config, params, channel, state, inputs, (v_m, v_s))
    n1, m2 = damp(sig["N1"], sig["M1_port"], sig["M2"])
    return dict(sig, N1=n1, M2=m2), memo


def _acts(factor) -> bool:
    """False for a literal zero: channels without a controller do no extra work at all."""
    return not (isinstance(factor, float) and factor == 0.0)


def _plus(x, factor, y):
    return x + factor * y if _acts(factor) else x


def _scaled(x, gamma):
    return (1.0 - gamma) * x if _acts(gamma) else x


def _healthy(config: SimConfig, state: LoopState):
    """Per trajectory: every state variable finite and inside the divergence threshold (NaN fails
    the comparison too); the energy only finite, since dissipated energy may grow large."""
    within = [jnp.abs(x) < config.divergence_threshold for x in (state.x_m, state.v_m, state.x_s, state.v_s)]
    return functools.reduce(jnp.logical_and, within) & jnp.isfinite(state.energy)


def step(config: SimConfig, params: Params, channel, state: LoopState, k, f_star, t_f, t_b, noise, age_f=None,
         age_b=None):
    """Advance a batch of trajectories one step to t_k = k·dt.

    Every per-trajectory quantity is a (B,) array (`noise` is (B, 2)). `t_f`, `t_b` are the network
    delays [s]; on a packet network `age_f`, `age_b` (whole steps) are the ages of what each side
    holds, and the channel reads its lines at those ages instead (`packets.py`). Returns the new
    state and the recorded signals at t_k.
    """
    t_f_read = t_f if age_f is None else age_f * config.dt
    t_b_read = t_b if age_b is None else age_b * config.dt
    inputs = (k, f_star, t_f_read, t_b_read, noise)
    sig, memo = _solve_step(config, params, channel, state, inputs)
    power = sig["M1_port"] * sig["N1"] - sig["M2"] * sig["N2_port"]
    energy, energy_error = add_compensated(state.energy, state.energy_error, config.dt * power)
    # Divergence is judged on the state this step starts from (its verdict is in memory), not on
    # the values just computed: checking those would have XLA recompute the whole step inside every
    # consumer of the verdict. So a state that crossed the threshold at step k is caught at k + 1.
    ok = (state.diverged_at < 0) & state.healthy
    diverged_at = jnp.where((state.diverged_at < 0) & ~ok, k - 1, state.diverged_at).astype(jnp.int32)

    # After divergence the state is frozen (so nothing overflows into NaN gradients) and records are NaN.
    keep = lambda new, old: jnp.where(ok, new, old)
    solved = Ports(k, sig["M1_port"], sig["N2_port"], t_f_read, t_b_read, config.dt, sig["N1"], sig["M2"])
    new_state = LoopState(
        x_m=keep(sig["x_m"], state.x_m), v_m=keep(sig["v_m"], state.v_m),
        x_s=keep(sig["x_s"], state.x_s), v_s=keep(sig["v_s"], state.v_s),
        energy=keep(energy, state.energy), energy_error=keep(energy_error, state.energy_error),
        channel=channel.update(params, state.channel, memo, solved, ok),
        diverged_at=diverged_at, healthy=state.healthy)
    new_state = new_state.replace(healthy=_healthy(config, new_state))
    nan = jnp.asarray(jnp.nan, state.v_m.dtype)
    values = dict(sig, T_f=t_f, T_b=t_b, E=energy, age_f=t_f_read, age_b=t_b_read)
    for name in RECEIVED_SIGNALS:
        if name in config.record:
            if name not in memo:
                raise UserError(f"signal {name!r} cannot be recorded: channel {type(channel).__name__} does not "
                                "report what its sides received")
            values[name] = memo[name]
    record = {name: jnp.where(ok, values[name], nan) for name in config.record if name != "t"}
    return new_state, record
