"""Datasets and the learned channel on a packet network: the dataset config's network settings and
their errors, `generate --packet-period --loss`, what `data info` reports of the realised losses,
and the network-causal channel trained on such a dataset (its streaming features are the offline
ones, it stays causal on a lossy packet line). One tiny dataset and one tiny run per session."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax.cli import main
from teleop_jax.io import run_folder
from teleop_jax.data.config import config_from_dict, preset
from teleop_jax.errors import UserError
from teleop_jax.sim import AGE_SIGNALS, RECEIVED_SIGNALS, SIGNALS, SimConfig, paper_params, simulate
from teleop_jax.sim import received as feat
from teleop_jax.sim.packets import Bernoulli, GilbertElliott, PacketNetwork, ages, loss_statistics, newest_arrived

DT = 1e-3
N, BATCH = 600, 2
RECORD = SIGNALS + RECEIVED_SIGNALS + AGE_SIGNALS
NETWORK = ["--packet-period", "10", "--loss", "0.1,10"]


@pytest.fixture(scope="module")
def packet_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("packets") / "loss.h5"
    assert main(["generate", "--preset", "small", "--set", "window=20", "--set", "stride=10", *NETWORK,
                 "--out", str(path), "--no-progress"]) == 0
    return path


@pytest.fixture(scope="module")
def packet_run(packet_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("packet_run") / "run"
    assert main(["train", "--data", str(packet_dataset), "--out", str(out), "--preset", "tiny", "--quiet",
                 "--deploy", "off"]) == 0
    return out


# --------------------------------------------------------------------------- config

@pytest.mark.parametrize("values, message", [
    ({"packet_period": -1}, "packet_period must be a whole number of steps >= 0"),
    ({"loss": 0.1}, "need a packet network: set packet_period >= 1"),
    ({"packet_period": 10, "loss": 1.0}, "loss rate must be in [0, 1), got 1.0"),
    ({"packet_period": 10, "loss": 0.1, "burst": 0.5}, "burst must be 0 (Bernoulli losses) or a mean burst length >= 1"),
    ({"packet_period": 1, "loss": 0.9, "burst": 2.0}, "a mean loss rate of 0.9 needs mean bursts of at least 9"),
    ({"packet_period": 2.5}, "packet_period must be an integer"),
    ({"loss": "lots"}, "loss must be a number"),
])
def test_bad_network_settings_are_one_line_errors(values, message):
    with pytest.raises(UserError) as err:
        config_from_dict({**preset("small").to_dict(), **values})
    text = str(err.value)
    assert text.startswith("invalid dataset config: ") and message in text and "\n" not in text, text


def test_the_network_settings_make_the_loss_model_and_leave_older_configs_alone():
    small = preset("small")
    assert small.network is None and "packet_period" not in small.to_dict()      # older datasets' hash
    assert small.signals == config_from_dict(small.to_dict()).signals and "age_f" not in small.signals
    bernoulli = small.replace(packet_period=4, loss=0.2)
    assert bernoulli.network == PacketNetwork(4, Bernoulli(0.2))
    assert bernoulli.to_dict()["packet_period"] == 4 and "age_f" in bernoulli.signals
    assert small.replace(packet_period=10, loss=0.1, burst=10).network == PacketNetwork(10, GilbertElliott(0.1, 10.0))
    assert config_from_dict(json.loads(bernoulli.to_json())) == bernoulli


def test_generate_takes_the_packet_flags_of_simulate(tmp_path, capsys):
    from teleop_jax.commands.generate import build_configs
    from teleop_jax.cli import build_parser

    args = build_parser("generate").parse_args(["generate", "--out", str(tmp_path / "x.h5"), "--loss", "0.3"])
    (config,) = build_configs(args)
    assert (config.packet_period, config.loss, config.burst) == (1, 0.3, 0.0)       # --loss implies period 1
    args = build_parser("generate").parse_args(["generate", "--out", str(tmp_path / "x.h5"), *NETWORK])
    assert build_configs(args)[0].network == PacketNetwork(10, GilbertElliott(0.1, 10.0))
    for bad, message in ((["--loss", "0.1,0.5"], "--loss: mean burst length must be >= 1 packet"),
                         (["--packet-period", "0"], "--packet-period must be a whole number of steps >= 1")):
        assert main(["generate", "--out", str(tmp_path / "y.h5"), *bad]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err


# --------------------------------------------------------------------------- the dataset

def test_the_dataset_holds_the_ages_its_loss_draws_give(packet_dataset):
    """By hand: the ages stored are those of the newest arrived packet under the loss draws `data
    info` counts (packets every 10 steps, each with the delay of its send step); the ideal
    scenario stays on the interpolated nominal line (its age is T0)."""
    from teleop_jax.data.dataset import load_dataset
    from teleop_jax.data.generate import loss_draws

    ds = load_dataset(packet_dataset)
    c, a = ds.config, ds.arrays
    lost = loss_draws(c)
    send = np.arange(0, c.n_steps, 10)
    assert lost.shape == (2, c.n_trajectories, send.size)
    for d, direction in enumerate(("f", "b")):
        for i in range(c.n_trajectories):
            delay = a[f"disturbed/T_{direction}"][i].astype(np.float64)[send]
            expected = ages(newest_arrived(jnp.asarray(send), jnp.asarray(delay), jnp.asarray(~lost[d, i]),
                                           c.n_steps, c.dt))
            np.testing.assert_allclose(a[f"disturbed/age_{direction}"][i], np.asarray(expected) * c.dt, rtol=1e-6)
        np.testing.assert_allclose(a[f"ideal/age_{direction}"], c.delay, rtol=1e-6)
    assert lost.any() and not lost.all()


def test_data_info_reports_the_realised_losses(packet_dataset, capsys):
    from teleop_jax.data.dataset import summarize
    from teleop_jax.data.generate import loss_draws

    s = summarize(packet_dataset)
    lost = loss_draws(s_config := config_from_dict({**preset("small").to_dict(), "window": 20, "stride": 10,
                                                    "packet_period": 10, "loss": 0.1, "burst": 10.0}))
    assert s_config.network is not None
    for d, name in enumerate(("forward", "backward")):
        got = s["network"]["realised"][name]
        flags = lost[d]
        # the hand count: lost packets over all packets; runs of lost packets within each trajectory
        runs = sum(int(np.sum(np.diff(np.concatenate([[0], row.astype(int)])) == 1)) for row in flags)
        assert got["packets"] == flags.size
        assert got["loss_rate"] == pytest.approx(flags.sum() / flags.size)
        assert got["mean_burst"] == pytest.approx(flags.sum() / runs)
        assert (got["loss_rate"], got["mean_burst"]) == pytest.approx(loss_statistics(flags))
    assert main(["data", "info", str(packet_dataset), "--no-verify"]) == 0
    out = capsys.readouterr().out
    assert "Gilbert–Elliott 10% loss, mean burst 10" in out and "% of 1600 packets lost, mean burst" in out


# --------------------------------------------------------------------------- the learned channel

def _packet_drive(seed=0, network=PacketNetwork(10, GilbertElliott(0.1, 10.0))):
    from teleop_jax.signals import forces, make_drive

    t = jnp.arange(N) * DT
    force = jax.vmap(lambda k: forces.random_mixture(k, t, 100.0))(jax.random.split(jax.random.PRNGKey(seed), BATCH))
    drive = make_drive(jax.random.PRNGKey(seed + 1), force, DT, delay=0.1, jitter_variance=0.001,
                       jitter_sample_time=0.3, noise_power=1.0)
    return network.apply(jax.random.PRNGKey(seed + 2), drive, DT)


def test_the_features_of_a_packet_dataset_see_the_ages(packet_dataset):
    """The delay columns of a packet dataset's feature rows are the ages held (not the network
    delays, which a side on a packet line does not know)."""
    from teleop_jax.data.dataset import load_dataset
    from teleop_jax.learned.data import causal_data

    ds = load_dataset(packet_dataset)
    data = causal_data(ds, ds.prepare())
    for side, age in (("master", "age_b"), ("slave", "age_f")):
        U = data.sides[side].U
        np.testing.assert_allclose(U[..., 3], ds.arrays[f"disturbed/{age}"] - ds.config.delay, atol=1e-6)
        np.testing.assert_allclose(U[..., feat.LATENESS], np.maximum(ds.arrays[f"disturbed/{age}"] - ds.config.delay, 0),
                                   atol=1e-6)
    assert (data.sides["master"].U[..., 3] > 0.2).any()          # a burst: older than any jitter would make it


def test_the_streaming_channel_computes_the_offline_features_on_a_packet_line(packet_run):
    """In the loop on a lossy packet line, the learned channel reads its lines at the ages it holds;
    replaying the recorded ports through the lines at the recorded ages gives what each side
    received, and the trained sequence functions on the offline features give the loop's N1, M2."""
    from teleop_jax.recipes import channel_of_run

    channel = channel_of_run(str(packet_run), DT)
    drive = _packet_drive()
    config = SimConfig(n_steps=N, max_delay=1.0, divergence_threshold=1e12, record=RECORD)
    r, status = simulate(paper_params(), drive, config, channel)
    assert (np.asarray(status) == -1).all()
    rec = {k: np.asarray(v) for k, v in r.items()}
    np.testing.assert_allclose(rec["age_f"], np.asarray(drive.packets.age_forward) * DT, rtol=1e-6)
    b = float(paper_params().b)
    n2_rx, w_rx = feat.replay(rec["M1"], rec["N2"], rec["age_f"], rec["age_b"], b=b, nominal=channel.nominal,
                              dt=DT, config=config)
    np.testing.assert_allclose(n2_rx, rec["rx_m"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(w_rx, rec["rx_s"], rtol=1e-5, atol=1e-4)
    f = feat.from_received(rec["M1"], rec["N2"], n2_rx, w_rx, rec["age_f"], rec["age_b"], b=b,
                           nominal=channel.nominal, dt=DT)
    t0 = jnp.full((BATCH,), channel.t_offset)
    r_m, r_s = channel.residuals(f["u_master"], rec["M1"], f["u_slave"], rec["N2"], t0, DT)
    np.testing.assert_allclose(np.asarray(f["a_master"] + r_m), rec["N1"], rtol=1e-4, atol=1e-4 * np.abs(rec["N1"]).max())
    np.testing.assert_allclose(np.asarray(f["a_slave"] + r_s), rec["M2"], rtol=1e-4, atol=1e-4 * np.abs(rec["M2"]).max())
    assert np.abs(np.asarray(r_m)).max() > 1e-3                   # the learned part acts
    # the feature rows themselves, through the linear member alone (continuous in them: a member with
    # trees or clusters can turn a rounding difference into a jump, see the report of verify)
    import dataclasses

    linear = channel.replace(**{side: dataclasses.replace(getattr(channel, side), combination="select", choice=1)
                                for side in feat.SIDES})
    r, _ = simulate(paper_params(), drive, config, linear)
    rec = {k: np.asarray(v) for k, v in r.items()}
    f = feat.from_received(rec["M1"], rec["N2"], rec["rx_m"], rec["rx_s"], rec["age_f"], rec["age_b"], b=b,
                           nominal=channel.nominal, dt=DT)
    r_m, r_s = linear.residuals(f["u_master"], rec["M1"], f["u_slave"], rec["N2"], t0, DT)
    np.testing.assert_allclose(np.asarray(f["a_master"] + r_m), rec["N1"], rtol=1e-5, atol=1e-5 * np.abs(rec["N1"]).max())
    np.testing.assert_allclose(np.asarray(f["a_slave"] + r_s), rec["M2"], rtol=1e-5, atol=1e-5 * np.abs(rec["M2"]).max())


def _first_difference(a, b):
    differs = np.any(np.asarray(a) != np.asarray(b), axis=0)
    return int(np.argmax(differs)) if differs.any() else None


def _first_holding(age_steps, k0):
    """Per trajectory, the first step whose held packet was sent at k0 or later; the earliest of them."""
    held_since = np.arange(age_steps.shape[1])[None] - np.asarray(age_steps)
    return int(min(np.argmax(row >= k0) for row in held_since))


@pytest.mark.parametrize("controlled", [False, True])
def test_the_learned_channel_is_network_causal_on_a_lossy_packet_line(packet_run, controlled):
    """Push the operator force from k0: the slave's M2 and x_s stay bit-identical until a packet
    sent at k0 or later is held at the slave; kick the slave's N2 from k0: the master's N1 and x_m
    likewise until such a packet is held at the master. Then they differ (not vacuous)."""
    from teleop_jax.recipes import channel_of_run
    from teleop_jax.sim import PassivityControlled

    k0 = 300
    channel = channel_of_run(str(packet_run), DT)
    channel = PassivityControlled(channel) if controlled else channel
    drive = _packet_drive(seed=4)
    drive = drive.replace(noise=drive.noise.replace(values=jnp.zeros_like(drive.noise.values)))
    config = SimConfig(n_steps=N, max_delay=1.0, divergence_threshold=1e12, dtype="float32")
    run = lambda d: simulate(paper_params(), d, config, channel)[0]
    base = run(drive)
    pushed = run(drive.replace(force=drive.force.at[:, k0:].add(5.0)))
    forward = _first_holding(drive.packets.age_forward, k0)
    assert forward >= k0 + 30                                # a delay of 30 ms at least
    for name in ("M2", "x_s"):
        first = _first_difference(base[name], pushed[name])
        assert first is not None and first >= forward, (name, first, forward)
    hold = drive.noise.hold_steps
    kick = drive.noise.values.at[:, -(-k0 // hold):, 1].set(0.5)
    kicked = run(drive.replace(noise=drive.noise.replace(values=kick)))
    backward = _first_holding(drive.packets.age_backward, -(-k0 // hold) * hold)
    for name in ("N1", "x_m"):
        first = _first_difference(base[name], kicked[name])
        assert first is not None and first >= backward, (name, first, backward)


# --------------------------------------------------------------------------- verify's loss levels

def test_verify_takes_the_loss_levels_and_a_packet_dataset_its_network():
    from teleop_jax.commands.verify import networks_of
    from teleop_jax.conditions import PACKET_LOSS, default_conditions

    small = preset("small")
    _, extra = default_conditions(small)
    lossy = [c for c in extra if c.network is not None]
    assert [c.network for c in lossy] == [PACKET_LOSS] == networks_of(10, [0.1], 10.0, "verify")   # the defaults
    assert lossy[0].name == "packet loss, 10 % in bursts, 10 ms packets"
    levels = networks_of(1, [0.0, 0.3], 0.0, "verify")
    _, extra = default_conditions(small, networks=levels)
    assert [c.network for c in extra if c.network is not None] == [PacketNetwork(1, Bernoulli(0.0)),
                                                                    PacketNetwork(1, Bernoulli(0.3))]
    assert [c for c in extra if c.network is not None][1].name == "packet loss: packets every 1 ms, 30% loss"
    # a run trained under loss is verified under its training network
    (free,), extra = default_conditions(small.replace(packet_period=10, loss=0.1, burst=10.0), networks=[])
    assert free.network == PACKET_LOSS and free.name == "training disturbance"
    assert {c.name: c.network for c in extra}["ideal network"] is None


@pytest.mark.parametrize("setting, message", [
    ("loss=[1.5]", "verify settings packet_period, loss, burst: loss rate must be in [0, 1), got 1.5"),
    ("packet_period=0", "verify settings packet_period, loss, burst: loss 0.1 and burst 10 need a packet network"),
    ("loss=[\"x\"]", "verify setting loss is a list of loss rates"),
])
def test_bad_verify_loss_settings_are_one_line_errors(tmp_path, capsys, setting, message):
    assert main(["verify", str(tmp_path / "no-run"), "--set", setting]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


# --------------------------------------------------------------------------- fine-tuning under loss

def test_finetune_settings_take_the_network_and_leave_older_checkpoints_alone():
    from teleop_jax.learned import finetune as ft

    plain = ft.FinetuneConfig()
    assert "packet_period" not in plain.as_dict() and plain.data_config(preset("small")) == preset("small")
    lossy = ft.FinetuneConfig(packet_period=10, loss=0.1, burst=10.0)
    assert lossy.as_dict()["loss"] == 0.1
    assert lossy.data_config(preset("small")).network == PacketNetwork(10, GilbertElliott(0.1, 10.0))
    assert ft.FinetuneConfig(packet_period=0).data_config(preset("small").replace(packet_period=4)).network is None
    for bad, message in ((dict(loss=0.1), "loss and burst need packet_period"),
                         (dict(packet_period=10, loss=2.0), "loss rate must be in [0, 1)")):
        with pytest.raises(UserError, match=message.replace("[", r"\[").replace(")", r"\)")):
            ft.FinetuneConfig(**bad)


def test_finetuning_runs_on_a_lossy_packet_network(packet_run):
    """The training and held-out batches carry the network's ages (losses drawn: some ages beyond
    any delay), and a fine-tuning iteration on them is finite."""
    from teleop_jax.data.dataset import load_dataset
    from teleop_jax.learned import finetune as ft
    from teleop_jax.recipes import channel_of_run
    from teleop_jax.sim import params_from_dict

    manifest = run_folder.read_manifest(packet_run)
    dataset = load_dataset(manifest["dataset"]["path"], verify=False, signals=()).config
    cfg = ft.FinetuneConfig(iterations=1, batch=2, horizon=0.4, eval_rollouts=2, packet_period=5, loss=0.3, burst=4.0)
    data_config = cfg.data_config(dataset)
    config = ft.with_lines_for(ft.sim_config(data_config, 400), data_config)
    plant = params_from_dict(dict(data_config.params))
    batch = ft.training_batch(data_config, plant, cfg, 0, config)
    from teleop_jax.sim.packets import per_step

    age = np.asarray(batch.drive.packets.age_forward)
    delay = np.asarray(per_step(batch.drive.delay_forward, 400)) / DT
    held = np.arange(400) >= delay.max() + 5                   # after the first arrival
    # beyond the delay plus a period only where packets were lost (a lossless line of period 5 stays within)
    assert age.shape == (2, 400) and (age - delay)[:, held].max() > 5 + 1
    result = ft.run(channel_of_run(str(packet_run)), dataset, plant, cfg)
    assert len(result["history"]) == 2 and np.isfinite(result["history"][1]["held_out"]["loss"])
