"""One step of the discretised four-channel loop and the batched, jit-compiled rollout.

Discretisation: backward Euler on positions and velocities of both devices, x_k = x_{k-1} + dt·v_k,
with everything else (operator and environment forces, the channel inputs and outputs) evaluated
at step k. The channel feeds the master's own velocity back through b·M1 (b ≈ 62), a pole of a few
milliseconds, so the velocities are solved implicitly from the two residual equations of master
and slave (a 2×2 linear solve per trajectory). For the built-in channels the residuals are affine
in the velocities and are built symbolically (`affine.py`), so the solve is the exact implicit
step; for a learned channel they are linearised at the previous velocities by `jax.jvp`, a
linearly implicit (Rosenbrock–Euler) step.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from . import delay as delay_line
from .affine import Affine
from .affine import solve as solve_affine
from .affine import value as affine_value
from .channels import BUILTIN_CHANNELS, CHANNEL_NAMES, LearnedChannel
from .params import Params

SIGNALS: tuple[str, ...] = (
    "t", "x_m", "v_m", "x_s", "v_s", "F_h", "F_e", "M1", "M2", "N1", "N2", "T_f", "T_b", "E",
)
NOISE_MODES = ("in_loop", "measurement")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings: changing any of these compiles a new program; everything else is a value."""

    n_steps: int
    dt: float = 1e-3
    max_delay: float = 2.0
    channel: str = "modified-wave"
    noise_mode: str = "in_loop"
    record: tuple[str, ...] = SIGNALS
    decimate: int = 1
    divergence_threshold: float = 1e6
    dtype: str = "float32"
    time_major: bool = False  # records (n_records, B) instead of (B, n_records): skips a transpose
    passivity_control: bool = False  # time-domain passivity observer / controller on the channel
    max_pc_damping: float = 1e4      # cap on the controller's damping [N·s/m]
    pc_iterations: int = 3           # secant passes on the controller's damping (each re-solves the step)

    def __post_init__(self):
        if not (self.dt > 0):
            raise ValueError(f"dt must be > 0 s, got {self.dt}")
        if self.n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {self.n_steps}")
        if self.max_delay < 0:
            raise ValueError(f"max_delay must be >= 0 s, got {self.max_delay}")
        if self.channel not in CHANNEL_NAMES:
            raise ValueError(f"unknown channel {self.channel!r}; choose from {', '.join(CHANNEL_NAMES)}")
        if self.noise_mode not in NOISE_MODES:
            raise ValueError(f"unknown noise_mode {self.noise_mode!r}; choose from {', '.join(NOISE_MODES)}")
        unknown = [s for s in self.record if s not in SIGNALS]
        if unknown:
            raise ValueError(f"unknown signal(s) {unknown} to record; known: {', '.join(SIGNALS)}")
        if self.decimate < 1 or self.n_steps % self.decimate:
            raise ValueError(f"decimate must be >= 1 and divide n_steps={self.n_steps}, got {self.decimate}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype!r}")
        if self.dtype == "float64" and not jax.config.jax_enable_x64:
            raise ValueError("dtype float64 needs x64: call jax.config.update('jax_enable_x64', True) first")
        if self.pc_iterations < 0 or not self.max_pc_damping > 0:
            raise ValueError(f"pc_iterations must be >= 0 and max_pc_damping > 0, got {self.pc_iterations}, "
                             f"{self.max_pc_damping}")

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


@struct.dataclass
class Drive:
    """What drives a batch of rollouts: the operator force at every step, the delays, the noise."""

    force: Any            # (B, n_steps) operator force F_h* in N
    delay_forward: Held   # (B, H) master → slave delay, seconds
    delay_backward: Held  # (B, H) slave → master delay, seconds
    noise: Held           # (B, H, 2) additive noise on (M1, N2)


@struct.dataclass
class LoopState:
    """The loop's state for a batch: scalars per trajectory are (B,), delay lines (B, L)."""

    x_m: Any
    v_m: Any
    x_s: Any
    v_s: Any
    energy: Any
    forward_line: Any
    backward_line: Any
    history: Any          # learned channel input history (B, window − 1, 4), or () for built-in channels
    channel_state: Any    # learned channel's own state, or ()
    diverged_at: Any      # int32, −1 while the rollout is fine
    healthy: Any          # bool: this state is finite and inside the divergence threshold


def init_state(config: SimConfig, batch: int, channel: LearnedChannel | None = None) -> LoopState:
    """The loop at rest with empty delay lines, for `batch` trajectories (batched layout)."""
    zero = jnp.zeros((batch,), config.dtype)
    line = jnp.zeros((config.buffer_length, batch), config.dtype)
    if config.channel == "learned":
        history = jnp.zeros((batch, channel.window - 1, 4), config.dtype)
        channel_state = jax.tree.map(lambda a: jnp.broadcast_to(a, (batch, *jnp.shape(a))), channel.init_state)
    else:
        history, channel_state = (), ()
    return LoopState(zero, zero, zero, zero, zero, line, line, history, channel_state,
                     jnp.full((batch,), -1, jnp.int32), jnp.ones((batch,), bool))


def _channel_outputs(config, params, channel, state, step, m1, n2, t_f, t_b):
    """(N1, M2, forward value, backward value, new channel state) for the current inputs."""
    if config.channel == "learned":
        current = jnp.stack([m1, n2, t_f, t_b], axis=-1)[:, None]
        window = jnp.concatenate([state.history, current], axis=1)
        apply = jax.vmap(channel.apply, in_axes=(None, 0, 0))
        n1, m2, new_channel_state = apply(channel.params, window, state.channel_state)
        return n1, m2, m1, n2, new_channel_state
    read_forward = lambda current: delay_line.read(state.forward_line, step, t_f, config.dt, current)
    read_backward = lambda current: delay_line.read(state.backward_line, step, t_b, config.dt, current)
    n1, m2, forward, backward = BUILTIN_CHANNELS[config.channel](params.b, m1, n2, read_forward, read_backward)
    return n1, m2, forward, backward, state.channel_state


def _loop_equations(config, params: Params, channel, state: LoopState, step, f_star, t_f, t_b, noise, velocities,
                    damping=0.0):
    """All signals at step k for trial velocities (v_m, v_s), and the two dynamics residuals.

    `damping` (per trajectory) is the passivity controller's series damping on the master port.
    """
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
    n1, m2, forward, backward, channel_state = _channel_outputs(
        config, params, channel, state, step, m1_port, n2_port, t_f, t_b)
    n1 = n1 + damping * m1_port
    master = (p.master_mass * (v_m - state.v_m) / dt + p.master_damping * v_m
              - (1.0 + p.c6) * f_h + p.cm_p * v_m + p.cm_i * x_m + n1)
    slave = (p.slave_mass * (v_s - state.v_s) / dt + p.slave_damping * v_s
             - m2 + (1.0 + p.c5) * f_e + p.cs_p * v_s + p.cs_i * x_s)
    signals = dict(x_m=x_m, v_m=v_m, x_s=x_s, v_s=v_s, F_h=f_h, F_e=f_e,
                   M1=m1_noisy, N2=n2_noisy, M1_port=m1_port, N2_port=n2_port, N1=n1, M2=m2,
                   forward=forward, backward=backward, channel_state=channel_state)
    return (master, slave), signals


def _healthy(config: SimConfig, state: LoopState):
    """Per trajectory: every state variable finite and inside the divergence threshold (NaN fails
    the comparison too); the energy only finite, since dissipated energy may grow large."""
    within = [jnp.abs(x) < config.divergence_threshold for x in (state.x_m, state.v_m, state.x_s, state.v_s)]
    return functools.reduce(jnp.logical_and, within) & jnp.isfinite(state.energy)


def _implicit_solve(config, params, channel, state, inputs, damping):
    """All signals at step k, the velocities solved from the implicit step (see the module doc)."""
    equations = lambda v: _loop_equations(config, params, channel, state, *inputs, v, damping)
    if config.channel == "learned":
        # A learned channel is nonlinear: linearise the residuals at the previous velocities
        # (a Rosenbrock–Euler step), solve, and evaluate everything at the new velocities.
        residuals = lambda v: equations(v)[0]
        v0 = (state.v_m, state.v_s)
        one, zero = jnp.ones_like(state.v_m), jnp.zeros_like(state.v_m)
        (master, slave), (d_master_m, d_slave_m) = jax.jvp(residuals, (v0,), ((one, zero),))
        _, (d_master_s, d_slave_s) = jax.jvp(residuals, (v0,), ((zero, one),))
        dv_m, dv_s = solve_affine(Affine(master, d_master_m, d_master_s), Affine(slave, d_slave_m, d_slave_s))
        return equations((state.v_m + dv_m, state.v_s + dv_s))[1]
    # Built-in channels are affine in the unknown velocities: one symbolic pass, one exact solve.
    (master, slave), symbolic = equations((Affine(0.0, 1.0, 0.0), Affine(0.0, 0.0, 1.0)))
    v_m, v_s = solve_affine(master, slave)
    return {name: affine_value(expr, v_m, v_s) for name, expr in symbolic.items()}


def step(config: SimConfig, params: Params, channel, state: LoopState, k, f_star, t_f, t_b, noise):
    """Advance a batch of trajectories one step to t_k = k·dt.

    Every per-trajectory quantity is a (B,) array (`noise` is (B, 2)); all of the loop is
    elementwise except the delay-line reads. Returns the new state and the signals at t_k.
    """
    inputs = (k, f_star, t_f, t_b, noise)
    sig = _implicit_solve(config, params, channel, state, inputs, damping=0.0)
    if config.passivity_control:
        # Time-domain passivity observer / controller (Hannaford & Ryu 2002; Ryu, Kwon & Hannaford
        # 2004): if this step would leave the observed channel energy negative, add just enough
        # series damping alpha·M1 to N1 at the master port to dissipate the deficit, and re-solve.
        # The damping moves the port signals it was computed from, so further passes solve
        # E_k(alpha) = 0 by the secant method from (0, E_k(0)) and that first alpha.
        energy_after = lambda sig: state.energy + config.dt * (sig["M1_port"] * sig["N1"] - sig["M2"] * sig["N2_port"])
        trial = energy_after(sig)
        deficit = trial < 0
        alpha = jnp.where(deficit, -trial / (config.dt * sig["M1_port"] ** 2 + 1e-12), 0.0)
        alpha = jnp.clip(alpha, 0.0, config.max_pc_damping)
        previous = (jnp.zeros_like(alpha), trial)
        for _ in range(config.pc_iterations):
            sig = _implicit_solve(config, params, channel, state, inputs, damping=alpha)
            e = energy_after(sig)
            a0, e0 = previous
            slope = e - e0
            secant = jnp.where(slope != 0, e * (alpha - a0) / jnp.where(slope != 0, slope, 1.0), 0.0)
            previous = (alpha, e)
            alpha = jnp.clip(jnp.where(deficit & (e < 0), alpha - secant, alpha), 0.0, config.max_pc_damping)
        sig = _implicit_solve(config, params, channel, state, inputs, damping=alpha)

    power = sig["M1_port"] * sig["N1"] - sig["M2"] * sig["N2_port"]
    energy = state.energy + config.dt * power
    # Divergence is judged on the state this step starts from (its verdict is in memory), not on
    # the values just computed: checking those would have XLA recompute the whole step inside every
    # consumer of the verdict. So a state that crossed the threshold at step k is caught at k + 1.
    ok = (state.diverged_at < 0) & state.healthy
    diverged_at = jnp.where((state.diverged_at < 0) & ~ok, k - 1, state.diverged_at).astype(jnp.int32)

    # After divergence the state is frozen (so nothing overflows into NaN gradients) and records are NaN.
    keep = lambda new, old: jnp.where(ok, new, old)
    if config.channel == "learned":
        current = jnp.stack([sig["M1_port"], sig["N2_port"], t_f, t_b], axis=-1)[:, None]
        history = jnp.concatenate([state.history, current], axis=1)[:, 1:]
        channel_state = jax.tree.map(lambda new, old: jnp.where(ok.reshape(ok.shape + (1,) * (new.ndim - 1)), new, old),
                                     sig["channel_state"], state.channel_state)
        forward_line, backward_line = state.forward_line, state.backward_line
    else:
        history, channel_state = state.history, state.channel_state
        forward_line = delay_line.write(state.forward_line, k, keep(sig["forward"], 0.0))
        backward_line = delay_line.write(state.backward_line, k, keep(sig["backward"], 0.0))
    new_state = LoopState(
        x_m=keep(sig["x_m"], state.x_m), v_m=keep(sig["v_m"], state.v_m),
        x_s=keep(sig["x_s"], state.x_s), v_s=keep(sig["v_s"], state.v_s),
        energy=keep(energy, state.energy), forward_line=forward_line, backward_line=backward_line,
        history=history, channel_state=channel_state, diverged_at=diverged_at, healthy=state.healthy)
    new_state = new_state.replace(healthy=_healthy(config, new_state))
    nan = jnp.asarray(jnp.nan, state.v_m.dtype)
    values = dict(sig, T_f=t_f, T_b=t_b, E=energy)
    record = {name: jnp.where(ok, values[name], nan) for name in config.record if name != "t"}
    return new_state, record


def rollout(params: Params, drive: Drive, config: SimConfig, channel: LearnedChannel | None = None):
    """A batch of trajectories, un-jitted (jit, vmap over parameters or grad on top of it).

    `drive` has a leading batch axis B on every leaf. Returns ``(records, status)``:
    `records[name]` of shape (B, n_records), or (n_records, B) with `config.time_major` (`t` is
    (n_records,)), and `status` (B,) int32, −1 for a healthy rollout and the first diverged step
    otherwise.
    """
    if (config.channel == "learned") != (channel is not None):
        raise ValueError("pass a LearnedChannel exactly when config.channel == 'learned'")
    dtype = config.dtype
    params = params.astype(dtype)
    drive = jax.tree.map(lambda a: jnp.asarray(a, dtype), drive)
    batch = drive.force.shape[0]
    force = drive.force.T                                   # (N, B): one row per step
    tables = [(h.values.swapaxes(0, 1), h.hold_steps) for h in (drive.delay_forward, drive.delay_backward, drive.noise)]
    state = init_state(config, batch, channel)

    def advance(state, k):
        held = [values[jnp.minimum(k // hold, values.shape[0] - 1)] for values, hold in tables]
        return step(config, params, channel, state, k, force[k], *held)

    r = config.decimate

    def block(state, first):
        state, record = advance(state, first)
        if r > 1:
            state = jax.lax.fori_loop(1, r, lambda j, s: advance(s, first + j)[0], state)
        return state, record

    firsts = jnp.arange(config.n_records, dtype=jnp.int32) * r
    final, records = jax.lax.scan(block, state, firsts)
    # The last step's state has no next step to judge it.
    last_bad = (final.diverged_at < 0) & ~final.healthy
    status = jnp.where(last_bad, config.n_steps - 1, final.diverged_at).astype(jnp.int32)
    if not config.time_major:
        records = {name: value.T for name, value in records.items()}
    if "t" in config.record:
        records["t"] = config.times()
    return records, status


_rollout_jit = jax.jit(rollout, static_argnames=("config",))


def simulate(params: Params, drive: Drive, config: SimConfig, channel: LearnedChannel | None = None):
    """The public jit boundary over `rollout`: only `config` is static, so new parameter, force,
    delay, noise or learned-channel parameter values reuse the compiled program."""
    if (config.channel == "learned") != (channel is not None):
        raise ValueError("pass a LearnedChannel exactly when config.channel == 'learned'")
    return _rollout_jit(params, drive, config, channel)


def describe_status(status) -> list[str]:
    """Human-readable status per trajectory: 'ok' or 'diverged at step k'."""
    return ["ok" if int(k) < 0 else f"diverged at step {int(k)}" for k in jnp.atleast_1d(status)]
