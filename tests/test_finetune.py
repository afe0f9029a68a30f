"""Closed-loop fine-tuning (`learned/finetune.py`, `teleop-jax finetune`): a step lowers the loss,
the closed-loop gradients are the finite differences of the loss in float64, and the command
writes a loadable run, resumes from a checkpoint and refuses what it cannot tune."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax.cli import main
from teleop_jax.io import run_folder
from teleop_jax.data.config import preset
from teleop_jax.errors import UserError
from teleop_jax.learned import finetune as ft
from teleop_jax.learned.channel import CausalChannel
from teleop_jax.learned.model import Member, Side
from teleop_jax.learned.networks import CNNLSTMNet
from teleop_jax.sim import paper_params

WINDOW = 3


def tiny_channel(dtype=jnp.float32, seed=0):
    """Both sides: the linear member plus a 2-unit CNN-LSTM, `select`ing the CNN-LSTM column (so
    the linear weights, the local gain and every network weight reach the output)."""
    net = CNNLSTMNet(filters=2, kernel_size=2, pool_size=2, units=2, dense_units=2)
    sides, params = {}, {}
    for i, name in enumerate(("master", "slave")):
        k_net, k_lin = jax.random.split(jax.random.PRNGKey(seed + i))
        nets = net.init(k_net, net.init_carry(1), jnp.zeros((1, WINDOW, 5)))["params"]
        params[name] = ft.cast({"mean": jnp.zeros(5), "scale": jnp.array([5.0, 50.0, 0.03, 0.03, 50.0]),
                                "out_mean": jnp.float32(0.0), "out_scale": jnp.float32(0.5 if i == 0 else 0.01),
                                "lin_w": 0.1 * jax.random.normal(k_lin, (WINDOW * 5,)), "lin_b": jnp.float32(0.05),
                                "local_w": jnp.float32(0.1), "local_mean": jnp.float32(0.0),
                                "local_scale": jnp.float32(1.0), "residual_gain": jnp.float32(1.0),
                                "nets": {"cnn_lstm": nets}}, dtype)
        sides[name] = Side(name, WINDOW, (Member("cnn_lstm", net),), "select", 2)
    return CausalChannel(params, sides["master"], sides["slave"], 0.1, 0.0)


def tiny_batch(dtype="float32", n=2, seconds=0.3, contact_share=0.5, operator_share=0.5):
    data_config = preset("small")
    config = ft.sim_config(data_config, int(round(seconds / data_config.dt)), dtype)
    force = ft.forces(data_config, jax.random.PRNGKey(5), n, config.n_steps)
    batch = ft.draw_batch(data_config, paper_params().astype(dtype), force, ft.contact_mask(n, contact_share),
                          jax.random.PRNGKey(6), config, operator=ft.operator_mask(n, operator_share))
    return batch, config


@pytest.fixture(scope="module")
def tiny64():
    """The tiny channel and a batch in float64, rollout 0 with the operator impedance and rollout 1
    in contact: the tests below use them (and share the compiled forward loss, `jit_score`), so the
    gradient check runs through both."""
    return (tiny_channel(jnp.float64), *tiny_batch("float64"))


def test_the_batch_puts_the_operator_impedance_and_the_contact_where_asked(tiny64):
    """Rollout 0 has verify's operator impedance (F_h = F* − B_h·v_m − K_h·x_m ≠ F*, so the force
    term depends on the channel in free space), rollout 1 contact and a rigid-free operator (F_h = F*)."""
    _, batch, _ = tiny64
    plant, force, f_h = batch.plant, np.asarray(batch.drive.force), np.asarray(batch.ideal["F_h"])
    assert np.asarray(plant.operator_damping).tolist() == [2.0, 0.0]
    assert np.asarray(plant.operator_stiffness).tolist() == [10.0, 0.0]
    assert np.asarray(plant.env_stiffness).tolist() == [0.0, 0.19]
    assert np.abs(f_h[0] - force[0]).max() > 1e-3 * np.abs(force[0]).max()
    np.testing.assert_allclose(f_h[1], force[1], rtol=1e-12, atol=1e-12)


def test_a_fine_tuning_step_lowers_the_loss_on_a_tiny_closed_loop(tiny64):
    channel, batch, config = tiny64
    cfg = ft.FinetuneConfig(learning_rate=1e-2)
    weights = cfg.weights
    before = ft.jit_score(channel.params, channel, batch, config, weights)
    assert float(before["loss"]) > 0 and float(before["position"]) > 0 and float(before["force"]) > 0
    opt_state = ft.optimiser(cfg.optimiser, channel.params).init(channel.params)
    params, _, terms, finite, _ = ft.jit_step(channel.params, opt_state, channel, batch, config, weights,
                                              cfg.optimiser)
    assert bool(finite)
    np.testing.assert_allclose(float(terms["loss"]), float(before["loss"]), rtol=1e-10)
    after = ft.jit_score(params, channel, batch, config, weights)
    assert float(after["loss"]) < float(before["loss"]) * (1 - 1e-4)
    moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), params, channel.params)
    assert moved["master"]["local_w"] and moved["master"]["lin_w"] and moved["slave"]["nets"]["cnn_lstm"]["Dense_1"][
        "kernel"]
    for side in ("master", "slave"):                          # Adam's first step: its own learning rate
        np.testing.assert_allclose(abs(float(params[side]["residual_gain"]) - 1.0), cfg.gain_learning_rate, rtol=1e-3)
    for name in ft.FIXED:                                     # the standardisation stays as fitted
        assert not moved["master"][name] and not moved["slave"][name]


def test_a_step_behind_the_observer_lowers_the_loss_there(tiny64):
    channel, batch, config = tiny64
    from teleop_jax.sim.observer import HeldNoiseObserver

    cfg = ft.FinetuneConfig(learning_rate=1e-2, observer_pass_time=0.02)
    deployed = ft.deployed(channel, preset("small"), cfg)
    assert deployed.inner is channel and float(deployed.pass_time) == 0.02 and float(deployed.charge) == 50.0
    assert ft.deployed(channel, preset("small"), ft.FinetuneConfig()) is channel
    # without the energy reserve, which 0.3 s never charges (the deployed one passes all noise here)
    in_loop = HeldNoiseObserver(channel, pass_time=0.02)
    weights = cfg.weights
    bare = ft.jit_score(channel.params, channel, batch, config, weights)
    before = ft.jit_score(channel.params, in_loop, batch, config, weights)
    assert float(before["loss"]) != float(bare["loss"])            # the observer is in the loop
    opt_state = ft.optimiser(cfg.optimiser, channel.params).init(channel.params)
    params = ft.jit_step(channel.params, opt_state, in_loop, batch, config, weights, cfg.optimiser).params
    after = ft.jit_score(params, in_loop, batch, config, weights)
    assert float(after["loss"]) < float(before["loss"]) * (1 - 1e-4)
    assert ft.with_params(in_loop, params).inner.params is params


def test_a_step_inside_the_controller_lowers_the_loss_there(tiny64):
    """`--inside-controller`: the loop runs the channel inside the two-port controller (around the
    observer where there is one), and a step lowers the loss of that deployment."""
    from teleop_jax.sim import PassivityControlled

    channel, batch, config = tiny64
    cfg = ft.FinetuneConfig(learning_rate=1e-2, inside_controller=True)
    in_loop = ft.deployed(channel, preset("small"), cfg)
    assert isinstance(in_loop, PassivityControlled) and in_loop.inner is channel
    observed = ft.deployed(channel, preset("small"), ft.FinetuneConfig(inside_controller=True, observer_pass_time=0.02))
    assert observed.inner.inner is channel
    weights = cfg.weights
    before = ft.jit_score(channel.params, in_loop, batch, config, weights)
    opt_state = ft.optimiser(cfg.optimiser, channel.params).init(channel.params)
    params = ft.jit_step(channel.params, opt_state, in_loop, batch, config, weights, cfg.optimiser).params
    after = ft.jit_score(params, in_loop, batch, config, weights)
    assert float(after["loss"]) < float(before["loss"]) * (1 - 1e-4)
    assert float(after["passivity"]) <= 1e-9            # the controller keeps E >= 0 whatever the step did
    assert ft.with_params(in_loop, params).inner.params is params


def test_closed_loop_gradients_match_finite_differences_in_float64(tiny64):
    channel, batch, config = tiny64
    cfg = ft.FinetuneConfig(learning_rate=1e-2)             # the step test's settings: its compiled step
    weights = cfg.weights
    opt_state = ft.optimiser(cfg.optimiser, channel.params).init(channel.params)
    step = ft.jit_step(channel.params, opt_state, channel, batch, config, weights, cfg.optimiser)
    value, grads = step.terms["loss"], step.grads           # of the loss at channel.params
    assert float(value) > 0
    picks = [("master", "lin_b"), ("master", "local_w"), ("slave", "local_w"), ("slave", "residual_gain"),
             ("master", "nets", "cnn_lstm", "Dense_1", "kernel")]
    forward = lambda p: ft.jit_score(p, channel, batch, config, weights)["loss"]

    def get(tree, path):
        for p in path:
            tree = tree[p]
        return tree

    def shifted(path, h):
        """The parameters with the first element of the leaf at `path` moved by h."""
        params = jax.tree.map(lambda a: a, channel.params)      # new dicts, same leaves
        parent = get(params, path[:-1])
        leaf = jnp.asarray(parent[path[-1]])
        parent[path[-1]] = leaf.reshape(-1).at[0].add(h).reshape(leaf.shape)
        return params

    for path in picks:
        analytic = float(jnp.asarray(get(grads, path)).reshape(-1)[0])
        h = 1e-6
        numeric = (float(forward(shifted(path, h))) - float(forward(shifted(path, -h)))) / (2 * h)
        assert abs(analytic) > 1e-8, path                       # the leaf does reach the loss
        np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-9 * abs(float(value)), err_msg=str(path))


def test_a_residual_gain_of_zero_is_the_exact_wave_law(tiny64):
    """At residual gain 0 the learned channel is its analytic part alone: the loop is that of the
    channel with no learning (`zero_residual_channel`), so fine-tuning can drop the learned part."""
    from teleop_jax.learned.channel import zero_residual_channel

    channel, batch, config = tiny64
    weights = ft.FinetuneConfig().weights
    zeroed = channel.scaled_residuals(0.0, 0.0).params
    analytic = zero_residual_channel(channel.nominal)
    analytic = analytic.replace(params=ft.cast(analytic.params, jnp.float64))
    at_zero = ft.jit_score(zeroed, channel, batch, config, weights)
    expected = ft.jit_score(analytic.params, analytic, batch, config, weights)
    learned = ft.jit_score(channel.params, channel, batch, config, weights)
    for key in ("loss", "position", "force", "passivity"):
        np.testing.assert_allclose(float(at_zero[key]), float(expected[key]), rtol=1e-12, atol=1e-300, err_msg=key)
    assert abs(float(learned["loss"]) - float(expected["loss"])) > 1e-6 * float(expected["loss"])   # gain 1 differs


def test_scaled_residuals_scale_each_sides_residual_gain():
    """`CausalChannel.scaled_residuals(master, slave)` multiplies each side's residual gain by its factor."""
    channel = tiny_channel()
    assert float(channel.scaled_residuals(0.5, 2.0).params["slave"]["residual_gain"]) == 2.0


@pytest.mark.parametrize("combination", ["select", "blend"])
def test_tuned_parameters_go_back_into_the_runs_layout(combination):
    """The loop runs a side without the members its combination ignores (`Side.pruned`); what the
    command writes is the full layout again, or the run would not load (`Side.unpruned`)."""
    net = CNNLSTMNet(filters=2, kernel_size=2, pool_size=2, units=2, dense_units=2)
    side = Side("master", WINDOW, (Member("cnn_lstm", net), Member("lstm_kmeans_rf", net)), combination, 2)
    nets = {"cnn_lstm": {"w": jnp.ones(2)}, "lstm_kmeans_rf": {"w": jnp.full(2, 2.0)}}
    params = {"lin_w": jnp.zeros(3), "local_w": jnp.float32(0.1), "nets": nets,
              "blend": jnp.array([0.5, 0.2, 0.3, 0.0])}
    small, pruned = side.pruned(params)
    assert [m.name for m in small.members] == ["cnn_lstm"] and set(pruned["nets"]) == {"cnn_lstm"}
    moved = jax.tree.map(lambda a: a + 1.0, pruned)
    full = side.unpruned(params, moved)
    assert set(full["nets"]) == set(nets) and full["nets"]["lstm_kmeans_rf"] is nets["lstm_kmeans_rf"]
    np.testing.assert_array_equal(full["nets"]["cnn_lstm"]["w"], 2.0)
    np.testing.assert_array_equal(full["lin_w"], 1.0)
    np.testing.assert_allclose(full["blend"], [1.5, 1.2, 1.3, 0.0] if combination == "blend" else [1.5, 1.2, 1.3, 1.0])
    again = side.pruned(full)[1]                                 # pruning what is written gives what moved
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), again, moved))


def test_the_command_writes_a_loadable_run_resumes_and_refuses(causal_run, tmp_path, capsys):
    from teleop_jax.commands.finetune import checkpoint_path
    from teleop_jax.data import load_dataset
    from teleop_jax.learned import run as causal
    from teleop_jax.recipes import channel_of_run
    from teleop_jax.sim import params_from_dict

    out = tmp_path / "tuned"
    # behind the observer: the deployment verify --observer runs (the bare loop is the unit tests')
    config = tmp_path / "tiny.toml"          # a named config, as configs/finetune-*.toml are
    config.write_text("[finetune]\nbatch = 2\nhorizon = 0.2\neval_rollouts = 2\neval_horizon = 0.3\n"
                      "observer_pass_time = 0.02\n")
    flags = ["--config", str(config), "--set", "learning_rate=0.003"]
    manifest = run_folder.read_manifest(causal_run)
    data_config = load_dataset(manifest["dataset"]["path"], verify=False, signals=()).config
    cfg = ft.FinetuneConfig(iterations=1, batch=2, horizon=0.2, eval_rollouts=2, eval_horizon=0.3,
                            learning_rate=0.003, observer_pass_time=0.02)
    # a run killed after its first iteration: the checkpoint the command would have left
    first = ft.run(channel_of_run(str(causal_run)), data_config, params_from_dict(dict(data_config.params)), cfg,
                   checkpoint=checkpoint_path(out), fingerprint_=ft.fingerprint((causal_run / "manifest.json")
                                                                                .read_bytes(), cfg))
    assert checkpoint_path(out).is_file() and len(first["history"]) == 2

    # another configuration is refused, in one line
    other = [*flags[:-1], "learning_rate=0.01", "--quiet"]
    assert main(["finetune", str(causal_run), "--out", str(out), "--iterations", "2", *other]) == 2
    err = capsys.readouterr().err
    assert "another source run or configuration" in err and "learning_rate" in err
    assert len(err.strip().splitlines()) == 1

    assert main(["finetune", str(causal_run), "--out", str(out), "--iterations", "2", *flags,
                 "--set", "report_rollouts=1", "--set", "report_duration=0.2", "--set", "no_controller=true"]) == 0
    captured = capsys.readouterr()
    assert "resumed from" in captured.err and "after iteration 1" in captured.err
    assert "iteration 2/2" in captured.err and "iteration 1/2" not in captured.err
    assert not checkpoint_path(out).exists()

    channel, tuned = causal.load(out)                          # every file's SHA-256 checked
    record = tuned["finetune"]
    assert [h["iteration"] for h in record["history"]] == [0, 1, 2]
    assert record["history"][1] == json.loads(json.dumps(first["history"][1]))
    assert record["source"] == str(causal_run) and record["config"]["learning_rate"] == 0.003
    for name in ("finetune.md", "finetune.json", "finetune.png"):
        assert (out / name).is_file() and name in tuned["files"]
    assert "Fine-tuned in closed loop" in (out / "metrics.md").read_text()
    report = json.loads((out / "finetune.json").read_text())
    labels = {r["channel"] for r in report["comparison"]["rows"]}
    assert labels == {"offline", "fine-tuned", "modified-wave", "observed-wave"}
    assert record["config"]["observer_pass_time"] == 0.02 and "observer_pass_time=0.02" in record["command"]
    assert "learning_rate = 0.003" in (out / "finetune.toml").read_text()      # the resolved settings, in the run
    assert "Behind the held-noise observer, pass time 0.02 s" in (out / "finetune.md").read_text()
    kept = record["history"][record["best_iteration"]]["residual_gain"]       # moved from 1 unless iteration 0 kept
    assert set(kept) == {"master", "slave"} and (record["best_iteration"] == 0 or kept["master"] != 1.0)
    assert f"master {kept['master']:.3f}" in (out / "finetune.md").read_text()
    np.testing.assert_allclose(float(channel.params["master"]["residual_gain"]), kept["master"], rtol=1e-6)  # saved
    assert "--set eval_horizon=0.3" in record["command"]
    stored = json.loads((out / "metrics.json").read_text())
    assert stored["finetune"]["best_iteration"] == record["best_iteration"]
    kept = record["best_iteration"]
    assert record["held_out_after"] == record["history"][kept]["held_out"]
    # the run is a run: the registry builds its channel, at the training sample time
    from teleop_jax import registry

    assert registry.make("learned+pc", run=str(out), dt=1e-3).causal


def test_the_command_refuses_a_paper_recipe_run(tmp_path, capsys):
    paper = tmp_path / "paper-run"
    paper.mkdir()
    (paper / "manifest.json").write_text(json.dumps({"format": "teleop-jax.stack", "kind": "stack"}))
    assert main(["finetune", str(paper), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "paper-recipe run" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("bad", [dict(batch=0), dict(horizon=0.0), dict(learn=("mean",)), dict(contact_share=2.0),
                                 dict(operator_share=-0.5), dict(observer_pass_time=-0.1)])
def test_bad_settings_are_one_line_errors(bad):
    with pytest.raises(ValueError):
        ft.FinetuneConfig(**bad)


def test_the_transparency_targets_score_the_loops_own_tracking():
    """`target="transparency"` measures x_m − x_s and F_h − F_e, each relative to the ideal master's
    signal, `target="wave"` relative to the wave channel's own tracking; the default measures each
    signal against the ideal. A loop that tracks perfectly but is
    not the ideal response scores 0 on the one and not on the other."""
    t = jnp.linspace(0.0, 1.0, 50)[None]
    ideal = {"x_m": 2.0 * t, "x_s": 1.5 * t, "F_h": jnp.ones_like(t), "F_e": 0.5 * t, "E": jnp.ones_like(t)}
    tracking = {"x_m": 3.0 * t, "x_s": 3.0 * t, "F_h": 2.0 * t, "F_e": 2.0 * t, "E": jnp.ones_like(t)}
    status = jnp.array([-1])
    own = ft.terms_of(tracking, status, ideal, ft.LossWeights(target="transparency"))
    assert float(own["position"]) == 0.0 and float(own["force"]) == 0.0
    versus = ft.terms_of(tracking, status, ideal, ft.LossWeights())
    assert float(versus["position"]) > 0.1 and float(versus["force"]) > 0.1
    lagging = dict(tracking, x_s=2.0 * t)                              # x_m − x_s = t, against x_m* = 2t
    assert float(ft.terms_of(lagging, status, ideal, ft.LossWeights(target="transparency"))["position"]) == \
        pytest.approx(0.25)
    # two rollouts weigh the same, however large their signals: (0.25 + 0.0025) / 2, not pooled
    two = lambda r: jnp.concatenate([r, 10.0 * r])
    ideal2, lagging2 = ({k: two(v) for k, v in d.items()} for d in (ideal, lagging))
    lagging2["x_s"] = lagging2["x_m"] - jnp.concatenate([t, t])          # x_m − x_s = t in both
    position = ft.terms_of(lagging2, jnp.array([-1, -1]), ideal2, ft.LossWeights(target="transparency"))["position"]
    assert float(position) == pytest.approx((0.25 + 0.0025) / 2)
    # target "wave": each rollout's tracking against the wave channel's on it (here its gap is 2t and 20t)
    wave = {"position": jnp.array([jnp.sum((2.0 * t) ** 2), jnp.sum((20.0 * t) ** 2)]), "force": jnp.ones(2)}
    versus_wave = ft.terms_of(lagging2, jnp.array([-1, -1]), ideal2, ft.LossWeights(target="wave"), wave)
    assert float(versus_wave["position"]) == pytest.approx((0.25 + 0.0025) / 2)
    with pytest.raises(UserError, match="unknown loss target"):
        ft.FinetuneConfig(target="nope")
