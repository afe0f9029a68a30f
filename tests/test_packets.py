"""Packet lines (`teleop_jax.sim.packets`): hold and reordering, loss statistics, traces, the
consistency with the interpolated line, gradients, and the CLI's packet flags.

Small shapes and few programs: each rollout below compiles once per (channel, packets or not)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import registry
from teleop_jax.cli import main
from teleop_jax.errors import UserError
from teleop_jax.evaluate import passive_tolerance
from teleop_jax.signals import make_drive
from teleop_jax.sim import SimConfig, paper_params, rollout, simulate
from teleop_jax.sim.packets import (Bernoulli, GilbertElliott, PacketNetwork, Packets, Trace, ages, loss_statistics,
                                    newest_arrived)

DT = 1e-3


def test_hold_and_reordering_on_a_hand_made_sequence():
    # packets sent at steps 0, 2, 4, 6, 8 with delays of 3, 1, 5, 0, 1 steps; the one of step 6 lost
    send = jnp.asarray([0, 2, 4, 6, 8])
    delay = jnp.asarray([3, 1, 5, 0, 1]) * DT
    delivered = jnp.asarray([True, True, True, False, True])
    newest = newest_arrived(send, delay, delivered, 12, DT)
    # 0 and 2 both arrive at step 3: 2 wins; 4 arrives at 9 with 8, which wins (4 is discarded);
    # 6 is lost, so 2 is held from 3 to 8
    assert newest.tolist() == [-1, -1, -1, 2, 2, 2, 2, 2, 2, 8, 8, 8]
    assert ages(newest).tolist() == [1, 2, 3, 1, 2, 3, 4, 5, 6, 1, 2, 3]
    # an older packet arriving after a newer one changes nothing: 0 (delay 5) after 2 (delay 1)
    late = newest_arrived(jnp.asarray([0, 2]), jnp.asarray([5, 1]) * DT, jnp.ones(2, bool), 8, DT)
    assert late.tolist() == [-1, -1, -1, 2, 2, 2, 2, 2]


def _drive(batch=2, n_steps=300, delay=0.02, seed=0, amplitude=5.0):
    t = np.arange(n_steps) * DT
    force = amplitude * np.stack([np.sin(2 * np.pi * (1.5 + i) * t) + (t > 0.05) for i in range(batch)])
    return make_drive(jax.random.PRNGKey(seed), jnp.asarray(force, jnp.float32), DT, delay=delay)


def test_each_side_uses_the_newest_arrived_sample_and_holds_it():
    """What the slave receives (rx_s) is the N1 the master sent at step k − age, held between arrivals."""
    drive = _drive()
    config = SimConfig(n_steps=300, max_delay=0.5, record=("N1", "N2", "rx_s", "rx_m", "age_f", "age_b", "T_f"))
    on_net = PacketNetwork(7, GilbertElliott(0.3, 4.0)).apply(jax.random.PRNGKey(3), drive, DT)
    r, status = simulate(paper_params(), on_net, config)
    r = {k: np.asarray(v) for k, v in r.items()}
    assert (np.asarray(status) < 0).all()
    age_f = np.asarray(on_net.packets.age_forward)
    np.testing.assert_allclose(r["age_f"], age_f * DT, rtol=1e-6)
    np.testing.assert_allclose(r["T_f"], 0.02, rtol=1e-6)                      # the network's delay is kept
    for b in range(2):
        for side, sent, age in (("rx_s", "N1", age_f), ("rx_m", "N2", np.asarray(on_net.packets.age_backward))):
            source = np.arange(300) - age[b]
            expected = np.where(source >= 0, r[sent][b, np.maximum(source, 0)], 0.0)
            np.testing.assert_array_equal(r[side][b], expected)
    # held: between arrivals the received value is constant, and the packets every 7 steps show
    steady = np.diff(age_f[0]) == 1
    assert steady.mean() > 0.8 and (np.diff(r["rx_s"][0])[steady] == 0).all()


@pytest.mark.parametrize("name", ["modified-wave+pc", "fir-wave", "observed-wave"])
def test_period_one_without_loss_is_the_interpolated_line(name):
    """Packets every step, none lost, a whole-step delay: the interpolated line's numbers; and every
    channel inside the controller stays passive under bursty loss on the same program."""
    channel = registry.make(name, dt=DT)
    config = SimConfig(n_steps=300, max_delay=0.5)
    drive = _drive(delay=0.03)
    lines, status_l = simulate(paper_params(), drive, config, channel)
    on_net = PacketNetwork(1, Bernoulli(0.0)).apply(jax.random.PRNGKey(0), drive, DT)
    packets, status_p = simulate(paper_params(), on_net, config, channel)
    assert (np.asarray(status_l) < 0).all() and (np.asarray(status_p) < 0).all()
    for key in ("x_m", "x_s", "N1", "M2", "E"):
        scale = float(np.max(np.abs(lines[key]))) + 1e-12
        np.testing.assert_allclose(packets[key], lines[key], atol=1e-5 * scale, rtol=0, err_msg=key)
    if name.endswith(registry.PC_SUFFIX):
        lossy = PacketNetwork(10, GilbertElliott(0.3, 10.0)).apply(jax.random.PRNGKey(5), _drive(delay=0.03, seed=1), DT)
        r, status = simulate(paper_params(), lossy, config, channel)
        energy = np.asarray(r["E"], np.float64)
        assert (np.asarray(status) < 0).all()
        assert (energy.min(axis=1) >= -passive_tolerance(np.abs(energy).max(axis=1))).all()


def test_gradients_through_a_packet_line_match_finite_differences():
    """Differentiable in the gains and the signals (here a loop gain and the operator force's scale),
    through the line adjoint, on a lossy packet line."""
    drive = PacketNetwork(5, Bernoulli(0.2)).apply(jax.random.PRNGKey(1), _drive(batch=1, n_steps=200), DT)
    drive = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), drive)
    config = SimConfig(n_steps=200, max_delay=0.5, record=("x_s",), dtype="float64")

    def loss(c2, scale):
        r, _ = rollout(paper_params().replace(c2=c2), drive.replace(force=drive.force * scale), config)
        return jnp.sum(r["x_s"] ** 2)

    value, grad = jax.jit(loss), jax.jit(jax.grad(loss, argnums=(0, 1)))
    at, eps = (jnp.float64(0.5), jnp.float64(1.0)), 1e-5
    for i, g in enumerate(grad(*at)):
        up = tuple(a + eps * (j == i) for j, a in enumerate(at))
        down = tuple(a - eps * (j == i) for j, a in enumerate(at))
        fd = (value(*up) - value(*down)) / (2 * eps)
        assert np.isfinite(float(g)) and float(g) == pytest.approx(float(fd), rel=1e-4)


def test_loss_statistics_over_a_million_packets():
    key = jax.random.PRNGKey(2026)
    for model in (Bernoulli(0.1), Bernoulli(0.3), GilbertElliott(0.1, 10.0), GilbertElliott(0.3, 3.0)):
        rate, burst = loss_statistics(model.draw(key, 10 ** 6))
        assert abs(rate - model.rate) <= 0.01, (model, rate)
        assert abs(burst - model.mean_burst) <= 0.1 * model.mean_burst, (model, burst)


def test_loss_models_refuse_bad_settings():
    for make, message in ((lambda: Bernoulli(1.0), "loss rate must be in [0, 1)"),
                          (lambda: GilbertElliott(0.1, 0.5), "mean burst length must be >= 1"),
                          (lambda: GilbertElliott(0.8, 2.0), "needs mean bursts of at least 4"),
                          (lambda: PacketNetwork(0), "whole number of steps >= 1"),
                          (lambda: PacketNetwork(2.5), "whole number of steps >= 1"),
                          (lambda: Trace.from_rows([[0.0, np.nan, 0.0]]), "row 1 holds NaN or inf")):
        with pytest.raises(UserError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
            make()


def test_a_sample_older_than_the_line_is_refused():
    drive = _drive(batch=1, n_steps=300)
    age = jnp.broadcast_to(jnp.arange(300), (1, 300))           # nothing ever arrives
    with pytest.raises(UserError, match="raise max_delay"):
        simulate(paper_params(), drive.replace(packets=Packets(age, age)), SimConfig(n_steps=300, max_delay=0.1))


def _expected_ages(rows, n_steps):
    """The age at every step, the slow and obvious way: the newest delivered packet arrived by k."""
    out = []
    for k in range(n_steps):
        arrived = [round(t / DT) for t, d, lost in rows if not lost and round(t / DT) + np.ceil(d / DT - 1e-3) <= k]
        out.append(k - max(arrived, default=-1))
    return np.asarray(out)


def test_a_trace_round_trips_through_simulate(tmp_path, capsys):
    rng = np.random.default_rng(0)
    send = np.arange(0, 0.3, 0.004)
    rows = np.stack([send, 0.01 + 0.03 * rng.random(send.size), rng.random(send.size) < 0.25], axis=1)
    path = tmp_path / "trace.csv"
    np.savetxt(path, rows, delimiter=",", header="send time [s], delay [s], lost", fmt="%.6f")
    rows = np.loadtxt(path, delimiter=",")                                       # as written
    out = tmp_path / "r.npz"
    code = main(["simulate", "--duration", "0.3", "--network", str(path), "--channel", "wave", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    data = np.load(out)
    expected = _expected_ages(rows, 300)
    np.testing.assert_allclose(data["age_f"], expected * DT, rtol=1e-5)
    np.testing.assert_allclose(data["age_b"], expected * DT, rtol=1e-5)
    newest_sent = np.searchsorted(np.rint(send / DT), np.arange(300), side="right") - 1
    np.testing.assert_allclose(data["T_f"], rows[newest_sent, 1], rtol=1e-5)


@pytest.mark.parametrize("text, message", [
    ("0,0.01,0\n0.002,0.01,0\n0.001,0.01,1\n", "send times must increase, but row 3 (t = 0.001 s)"),
    ("0,0.01,0\n0.002,-0.01,0\n", "row 2 has a negative delay"),
    ("0,0.01,0\n0.002,nan,0\n", "contains NaN or inf"),
    ("0,0.01\n0.002,0.01\n", "expected 3 columns (send time [s], delay [s], lost (0/1)), got 2"),
    ("0,0.01,0\n0.002,0.01,2\n", "row 2: lost must be 0 or 1"),
    ("0,0.01,0\n0.0002,0.01,0\n", "rows 1 and 2 are sent in the same step"),
])
def test_bad_traces_are_one_line_errors(tmp_path, capsys, text, message):
    path = tmp_path / "trace.csv"
    path.write_text(text)
    code = main(["simulate", "--duration", "0.05", "--network", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


@pytest.mark.parametrize("args, message", [
    (["--loss", "1.5"], "--loss: loss rate must be in [0, 1)"),
    (["--loss", "0.1,x"], "--loss: not a number"),
    (["--loss", "0.5,0.2"], "--loss: mean burst length must be >= 1"),
    (["--packet-period", "0"], "--packet-period must be a whole number of steps >= 1"),
    (["--network", "t.csv", "--delay", "0.2"], "--network gives the delays, send times and losses: drop --delay"),
    (["--network", "t.csv", "--loss", "0.1"], "drop --loss"),
    (["--loss", "0.9,20", "--max-delay", "0.05"], "raise max_delay"),
])
def test_bad_packet_flags_are_one_line_errors(args, message, capsys):
    code = main(["simulate", "--duration", "0.2", "--delay", "0.01", *args] if "--network" not in args
                else ["simulate", "--duration", "0.2", *args])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("name", ["modified-wave", "fir-wave", "observed-wave+pc"])
def test_a_side_sees_a_change_only_once_a_packet_sent_after_it_has_arrived(name):
    """Network causality on a lossy packet line: push the operator force from k0 on; the slave's M2
    and x_s stay bit-identical until the first step that holds a packet sent at k0 or later."""
    k0, n = 200, 500
    channel = registry.make(name, dt=DT)
    config = SimConfig(n_steps=n, max_delay=0.5, dtype="float64", record=("M2", "x_s"))
    drive = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), _drive(batch=1, n_steps=n, delay=0.02))
    drive = PacketNetwork(4, GilbertElliott(0.3, 5.0)).apply(jax.random.PRNGKey(7), drive, DT)
    base, _ = simulate(paper_params(), drive, config, channel)
    pushed, _ = simulate(paper_params(), drive.replace(force=drive.force.at[:, k0:].add(5.0)), config, channel)
    held_since = np.arange(n) - np.asarray(drive.packets.age_forward[0])
    first_arrival = int(np.argmax(held_since >= k0))
    assert first_arrival >= k0 + 20                                     # the delay at least
    for key in ("M2", "x_s"):
        differs = np.flatnonzero(np.asarray(base[key][0]) != np.asarray(pushed[key][0]))
        assert differs.size and differs[0] >= first_arrival, (key, differs[:1], first_arrival)


def test_evaluate_takes_packet_conditions_beside_interpolated_ones():
    """`evaluate` groups packet conditions apart, draws their losses once for every channel, and a
    network of packets every step without loss at a whole-step delay scores as the interpolated line."""
    from teleop_jax.evaluate import Condition, Setup, evaluate

    setup = Setup(duration=0.3)
    force = jnp.asarray(_drive(batch=3, n_steps=300).force)
    conditions = [Condition(delay=0.03, noise_power=0.5, name="lines"),
                  Condition(delay=0.03, noise_power=0.5, network=PacketNetwork(1), name="packets"),
                  Condition(delay=0.03, noise_power=0.5, network=PacketNetwork(10, GilbertElliott(0.3, 5.0)),
                            name="lossy")]
    rows = evaluate({"wave": registry.make("modified-wave")}, conditions, force, paper_params(), setup)
    lines, packets, lossy = rows
    assert packets["network"] == "packets every 1 step, 0% loss" and lines["network"] is None
    for key in ("position_rms_m", "min_energy_J"):
        assert packets[key] == pytest.approx(lines[key], rel=1e-5, abs=1e-9)
    assert lossy["position_rms_m"] != pytest.approx(lines["position_rms_m"], rel=1e-6)
