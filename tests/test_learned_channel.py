"""The network-causal learned channel: causal in the loop, the streaming function is the trained
function, runs round-trip, and the CLI takes it (one tiny run per session, `causal_run`)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import registry
from teleop_jax.cli import main
from teleop_jax.io import run_folder
from teleop_jax.sim import received as feat
from teleop_jax.recipes import channel_of_run
from teleop_jax.signals import make_drive
from teleop_jax.sim import PassivityControlled, RECEIVED_SIGNALS, SIGNALS, SimConfig, paper_params, simulate
from test_channels import assert_network_causal


N, BATCH = 600, 2          # one shape for every closed loop here: the learned loop compiles twice (± controller)
RECORD = SIGNALS + RECEIVED_SIGNALS


def _drive(n=N, batch=BATCH, seed=0):
    t = jnp.arange(n) * 1e-3
    from teleop_jax.signals import forces

    force = jax.vmap(lambda k: forces.random_mixture(k, t, 100.0))(jax.random.split(jax.random.PRNGKey(seed), batch))
    return make_drive(jax.random.PRNGKey(seed + 1), force, 1e-3, delay=0.1, jitter_variance=0.001,
                      jitter_sample_time=0.3, noise_power=1.0)


def test_the_learned_channel_is_network_causal(causal_run):
    channel = channel_of_run(str(causal_run), 1e-3)
    assert channel.causal and channel.affine
    # a delay above the playout delay: what arrives is read as it arrives
    for ch in (channel, PassivityControlled(channel)):
        assert_network_causal(ch, delay=0.12, k0=300, n=N, batch=BATCH, dtype="float32", record=RECORD,
                              max_delay=0.3)


def test_the_loop_runs_the_function_the_training_scored(causal_run):
    """Closed loop with the learned channel, then offline: replaying the recorded port signals through
    the channel's lines gives what each side received in the loop, and the trained sides' sequence
    functions on those features give the N1 and M2 the loop applied."""
    channel = channel_of_run(str(causal_run), 1e-3)
    config = SimConfig(n_steps=N, max_delay=0.3, divergence_threshold=1e12, record=RECORD)
    r, status = simulate(paper_params(), _drive(), config, channel)
    assert (np.asarray(status) == -1).all()
    rec = {k: np.asarray(v) for k, v in r.items()}
    n2_rx, w_rx = feat.replay(rec["M1"], rec["N2"], rec["T_f"], rec["T_b"], b=float(paper_params().b),
                              nominal=channel.nominal, dt=1e-3, config=config)
    np.testing.assert_allclose(n2_rx, rec["rx_m"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(w_rx, rec["rx_s"], rtol=1e-5, atol=1e-4)
    f = feat.from_received(rec["M1"], rec["N2"], n2_rx, w_rx, rec["T_f"], rec["T_b"], b=float(paper_params().b),
                           nominal=channel.nominal, dt=1e-3)
    t0 = jnp.full((rec["M1"].shape[0],), channel.t_offset)
    r_m, r_s = channel.residuals(f["u_master"], rec["M1"], f["u_slave"], rec["N2"], t0, 1e-3)
    n1 = np.asarray(f["a_master"] + r_m)
    m2 = np.asarray(f["a_slave"] + r_s)
    np.testing.assert_allclose(n1, rec["N1"], rtol=1e-4, atol=1e-4 * np.abs(rec["N1"]).max())
    np.testing.assert_allclose(m2, rec["M2"], rtol=1e-4, atol=1e-4 * np.abs(rec["M2"]).max())
    assert np.abs(np.asarray(r_m)).max() > 1e-3          # the learned part does act: the check is not vacuous


def test_the_controller_keeps_the_learned_channel_passive(causal_run):
    config = SimConfig(n_steps=N, max_delay=0.3, divergence_threshold=1e12, record=RECORD)
    r, status = simulate(paper_params(), _drive(seed=3), config, PassivityControlled(channel_of_run(str(causal_run), 1e-3)))
    energy = np.asarray(r["E"], np.float64)
    assert (np.asarray(status) == -1).all()
    assert energy.min() >= -1e-6 * max(1.0, np.abs(energy).max())


def test_predict_reproduces_the_stored_metrics_of_a_causal_run(causal_run, causal_dataset, tmp_path, capsys):
    out = tmp_path / "scores.json"
    assert main(["predict", str(causal_run), "--data", str(causal_dataset), "--json", str(out)]) == 0
    assert "reproduced: every test metric" in capsys.readouterr().out
    scores = json.loads(out.read_text())
    stored = json.loads((causal_run / "metrics.json").read_text())["test"]
    assert scores["metrics"]["stack"] == stored["metrics"]["stack"]
    assert scores["error_breakdown"] == stored["error_breakdown"]


def test_a_tampered_causal_run_is_refused(causal_run, tmp_path, capsys):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(causal_run, broken)
    target = broken / "master.params.npz"
    target.write_bytes(target.read_bytes()[:-3] + b"xyz")
    assert main(["simulate", "--channel", "learned", "--run", str(broken), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "master.params.npz does not match its SHA-256" in err and len(err.strip().splitlines()) == 1


def test_simulate_runs_a_trained_channel_with_and_without_the_controller(causal_run, tmp_path):
    keys = None
    for extra in ([], ["--passivity-control"]):
        out = tmp_path / f"learned{len(extra)}.npz"
        assert main(["simulate", "--channel", "learned", "--run", str(causal_run), "--duration", "0.3",
                     "--force", "random-mixture:amplitude=100", "--out", str(out)] + extra) == 0
        with np.load(out) as z:
            assert keys is None or set(z.files) == keys
            keys = set(z.files)
            assert np.isfinite(z["x_s"]).all()
    with np.load(tmp_path / "learned0.npz") as z:
        builtin = tmp_path / "wave.npz"
        assert main(["simulate", "--duration", "0.3", "--out", str(builtin)]) == 0
        with np.load(builtin) as w:
            assert set(w.files) == set(z.files)


def test_registry_knows_the_learned_channel(causal_run):
    channel = registry.make("learned+pc", run=str(causal_run), dt=1e-3)
    assert isinstance(channel, PassivityControlled) and channel.causal
    with pytest.raises(ValueError, match="sample time"):
        registry.make("learned", run=str(causal_run), dt=2e-3)


def test_the_stack_is_never_worse_than_its_best_member_on_the_validation_slice():
    """A member built to overfit: perfect on the out-of-fold rows the combinations are fitted on,
    noise on the validation slice. Blending and XGBoost trust it; the choice on the held-out slice
    does not."""
    from teleop_jax.learned.config import preset
    from teleop_jax.learned.fit import choose_combination

    rng = np.random.default_rng(0)
    y_oof, y_val = rng.normal(size=2_000), rng.normal(size=500)
    honest = lambda y: y + 0.5 * rng.normal(size=y.size)
    cols_oof = np.stack([np.zeros_like(y_oof), honest(y_oof), y_oof], axis=1).astype(np.float32)   # last: overfit
    cols_val = np.stack([np.zeros_like(y_val), honest(y_val), rng.normal(size=y_val.size)], axis=1).astype(np.float32)
    names = ["local", "linear", "overfit"]
    kind, choice, blend, xgb, scores = choose_combination(cols_oof, y_oof, cols_val, y_val, names, preset("tiny"))
    best_member = min(scores[f"select:{n}"] for n in names)
    assert scores["blend"] > best_member and scores["xgboost"] > best_member       # they fell for it
    assert (kind, names[choice]) == ("select", "linear")
    assert scores[kind if kind != "select" else f"select:{names[choice]}"] == best_member


def test_members_with_their_residual_part_zeroed_are_the_linear_member(causal_run, causal_dataset):
    import dataclasses

    from teleop_jax.learned import run as causal
    from teleop_jax.learned.data import causal_data
    from teleop_jax.data.dataset import load_dataset

    channel, manifest = causal.load(causal_run, prune=False)
    ds = load_dataset(causal_dataset)
    data = causal_data(ds, ds.prepare(window=manifest["dataset"]["window"], stride=manifest["dataset"]["stride"]))
    side, params = channel.master, channel.params["master"]
    # without the filter bank's linear column (when the run has one), the members' base is the linear column
    params = {k: v for k, v in params.items() if k not in ("filter_poles", "hist_w", "hist_b")}
    zero_head = lambda tree: {k: (jax.tree.map(jnp.zeros_like, v) if k == max(
        (n for n in tree if n.startswith("Dense_")), key=lambda n: int(n.split("_")[1])) else v) for k, v in tree.items()}
    params = dict(params, nets={name: zero_head(p) for name, p in params["nets"].items()})
    side = dataclasses.replace(side, members=tuple(dataclasses.replace(m, prophet=None, forest=None) for m in side.members))
    sd = data.sides["master"]
    cols = np.asarray(side.sequence(params, sd.U[:2], sd.local[:2], jnp.zeros(2), data.dt, columns=True))
    assert cols.shape[-1] == 2 + 3                                       # every member kept
    for j in range(2, cols.shape[-1]):
        np.testing.assert_array_equal(cols[..., j], cols[..., 1])        # member j == the linear member
    assert np.abs(cols[..., 1]).max() > 0


def test_the_paper_metrics_take_sides_that_keep_different_members(causal_run, causal_dataset):
    """The loop's channel drops the members each side's combination ignores, so the two sides can
    have different numbers of columns (the demo once had 5 at the master and 4 at the slave): each
    side's combination must get its own columns."""
    import dataclasses

    from teleop_jax.data.dataset import load_dataset
    from teleop_jax.learned import run as causal
    from teleop_jax.learned.data import causal_data
    from teleop_jax.verify import causal as evidence

    channel, manifest = causal.load(causal_run, prune=False)
    ds = load_dataset(causal_dataset)
    data = causal_data(ds, ds.prepare(window=manifest["dataset"]["window"], stride=manifest["dataset"]["stride"]))

    def blend_all(name):                        # every column, equal weights: needs all 2 + 3 of them
        side = dataclasses.replace(getattr(channel, name), combination="blend")
        return side, dict(channel.params[name], blend=jnp.full((5,), 0.2, jnp.float32))

    def linear_only(name):                      # pruned to the local and linear columns
        side = dataclasses.replace(getattr(channel, name), combination="select", choice=1)
        return side.pruned(channel.params[name])

    for short, long in (("master", "slave"), ("slave", "master")):
        (s_side, s_params), (l_side, l_params) = linear_only(short), blend_all(long)
        assert len(s_side.members) == 0 and len(l_side.members) == 3
        odd = channel.replace(**{short: s_side, long: l_side}, params={short: s_params, long: l_params})
        out = evidence.paper_metrics(odd, data, jax.random.PRNGKey(0), 50)
        assert np.isfinite(out["lipschitz_estimate"]["avg"])
        assert f"{short}: local, linear;" in out["inputs"] or out["inputs"].endswith(f"{short}: local, linear")
        # the offline test predictions (what `finetune` rescores) keep the columns both sides have
        pred = causal.test_predictions(odd, data)
        assert {"stack", "local", "linear", "target"} <= set(pred)
        assert not set(pred) & {m.name for m in l_side.members}


def test_the_error_breakdown_finds_where_a_model_errs():
    """A model that errs only on late steps puts all its error there, and would be exact if those
    steps erred like the others; the noise-kick steps are the first few after each redraw."""
    from types import SimpleNamespace

    from teleop_jax.learned import run as causal

    rng = np.random.default_rng(0)
    n, hold = 400, 100
    steps = np.arange(n)
    U = np.zeros((1, n, 5))
    U[0, ::4, feat.LATENESS] = 0.01                          # every fourth step late on both sides
    data = SimpleNamespace(test_steps=np.stack([np.zeros(n, int), steps], axis=1), noise_hold=hold,
                           sides={"master": SimpleNamespace(U=U), "slave": SimpleNamespace(U=U)})
    y = rng.normal(size=(n, 2))
    late = U[0, :, feat.LATENESS] > 0
    errs = np.where(late[:, None], 0.3, 0.0)
    pred = {"stack": y + errs, "linear": y + 0.1, "wave": y + errs + 0.1}
    out = causal.error_breakdown(pred, y, data)
    for name in ("N1", "M2"):
        entry = out[name]["late"]
        assert entry["fraction"] == pytest.approx(0.25)
        stack = entry["models"]["stack"]
        assert stack["error_share"] == pytest.approx(1.0) and stack["r2_as_other_steps"] == pytest.approx(1.0)
        assert stack["r2"] < 1.0
        assert entry["models"]["linear"]["error_share"] == pytest.approx(0.25)   # a uniform error: its share
        assert entry["models"]["linear"]["r2_as_other_steps"] == pytest.approx(entry["models"]["linear"]["r2"])
        assert out[name]["noise_kick"]["fraction"] == pytest.approx(causal.KICK_STEPS / hold)


def test_beyond_the_trained_lateness_the_channel_is_the_wave_law():
    """`CausalConfig.trust`: at a constant delay well past the training lateness (z > trust[1]) the
    learned residual is gone and the closed loop is the modified wave channel's, to float rounding;
    the same channel trusted everywhere is not. Inside the range the weight is 1, and it falls
    linearly between the two bounds."""
    from teleop_jax.errors import UserError
    from teleop_jax.learned.config import CausalConfig
    from test_finetune import tiny_channel

    bare = tiny_channel()                                    # lateness scale 0.03 s, mean 0
    trusted = bare.with_trust((3, 4))
    assert trusted.with_trust(None) is trusted                 # None keeps the range it has
    late = jnp.asarray([0.0, 0.06, 0.09, 0.105, 0.12, 0.5])
    rows = jnp.zeros((late.size, 5)).at[:, feat.LATENESS].set(late)
    np.testing.assert_allclose(trusted.master.trust_weight(trusted.params["master"], rows),
                               [1, 1, 1, 0.5, 0, 0], atol=1e-6)
    for bad in ((4.0, 3.0), (1.0,), "ab"):
        with pytest.raises(UserError, match="trust"):
            CausalConfig(trust=bad)

    n = 400
    force = 50.0 * jnp.sin(2 * jnp.pi * 0.8 * jnp.arange(n) * 1e-3)[None].repeat(2, axis=0)
    drive = make_drive(jax.random.PRNGKey(0), force, 1e-3, delay=0.3, jitter_variance=0.0,
                       jitter_sample_time=0.3, noise_power=1.0)        # lateness 0.2 s: z = 6.7
    config = SimConfig(n_steps=n, max_delay=0.5, record=("x_m", "x_s", "N1", "M2"))
    wave, _ = simulate(paper_params(), drive, config, registry.make("modified-wave"))
    for channel, same in ((trusted, True), (bare, False)):
        out, _ = simulate(paper_params(), drive, config, channel)
        gap = max(float(jnp.max(jnp.abs(out[s] - wave[s])) / float(jnp.max(jnp.abs(wave[s])))) for s in config.record)
        assert (gap < 1e-5) == same, gap


def test_a_run_keeps_its_trust_range_and_older_runs_load_as_trusted_everywhere(causal_run):
    from teleop_jax.learned import run as causal

    manifest = run_folder.read_manifest(causal_run)
    assert tuple(manifest["config"]["trust"]) == (3.0, 4.0) == channel_of_run(str(causal_run)).trust
    older = {k: v for k, v in manifest["config"].items() if k != "trust"}
    assert causal.config_from_dict(older).trust == ()


def test_runs_written_before_the_residual_gain_load_with_gain_one(causal_run, tmp_path):
    import io
    import shutil

    from teleop_jax.learned import run as causal

    older = tmp_path / "older"
    shutil.copytree(causal_run, older)
    manifest = json.loads((older / "manifest.json").read_text())
    for side in ("master", "slave"):
        name = f"{side}.params.npz"
        with np.load(older / name) as z:
            arrays = {k: z[k] for k in z.files if k != "residual_gain"}
        assert len(arrays) == len(z.files) - 1                      # this session's run has one
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        (older / name).write_bytes(buffer.getvalue())
        manifest["files"][name] = run_folder.sha256(buffer.getvalue())
    (older / "manifest.json").write_text(json.dumps(manifest))
    channel, _ = causal.load(older)
    assert all(float(p["residual_gain"]) == 1.0 for p in channel.params.values())


def test_a_run_trusted_everywhere_scores_its_columns_with_the_sums_older_runs_stored(causal_run, causal_dataset):
    """Runs from before the trust range load as trusted everywhere, and `predict` must reproduce
    their stored metrics bit for bit: every column's prediction is the sum in the old order."""
    from teleop_jax.data.dataset import load_dataset
    from teleop_jax.learned import run as causal
    from teleop_jax.learned.data import causal_data

    channel, manifest = causal.load(causal_run)
    channel = channel.with_trust(())
    ds = load_dataset(causal_dataset)
    data = causal_data(ds, ds.prepare(window=manifest["dataset"]["window"], stride=manifest["dataset"]["stride"]))
    got = causal.test_predictions(channel, data)
    trajectories, rows = np.unique(data.test_steps[:, 0], return_inverse=True)
    steps = data.test_steps[:, 1]
    side, params, sd = channel.master, channel.params["master"], data.sides["master"]
    cols = np.asarray(side.sequence(params, jnp.asarray(sd.U[trajectories]), jnp.asarray(sd.local[trajectories]),
                                    jnp.asarray(data.t0[trajectories]), data.dt, columns=True))[rows, steps]
    local_term = np.asarray(side.local_term(params, sd.local[trajectories][rows, steps]))
    old = (sd.analytic[trajectories][rows, steps] + (local_term + cols[:, 1]) * float(params["out_scale"])
           + float(params["out_mean"]))
    np.testing.assert_array_equal(got["linear"][:, 0], old)


def test_the_filter_bank_and_the_gradient_boosted_member_stream_what_the_fit_computed(causal_dataset):
    """The linear member on [window, filter states] and the `gbt` member: the side's streaming
    function gives the columns the fit computed (the trees split on the very values the loop
    computes), and the side keeps O(1) state per step for the long history."""
    import dataclasses

    from teleop_jax.data.dataset import load_dataset
    from teleop_jax.learned import config as causal_config
    from teleop_jax.learned.data import causal_data
    from teleop_jax.learned.fit import check, fit_side

    ds = load_dataset(causal_dataset)
    data = causal_data(ds, ds.prepare(window=20, stride=10))
    cfg = dataclasses.replace(causal_config.preset("tiny"), members=("gbt",), filter_taus=(0.002, 0.02, 0.2))
    fitted = fit_side("master", data.sides["master"], data, cfg)
    assert fitted.report["columns"] == ["local", "linear", "gbt"]
    assert fitted.params["hist_w"].shape == ((cfg.window + 3) * feat.N_FEATURES,)
    assert fitted.params["lin_w"].shape == (cfg.window * feat.N_FEATURES,)             # the members' base
    carry = fitted.side.init_carry(2, fitted.params)
    assert carry["filters"].shape == (2, 3, feat.N_FEATURES) and carry["ring"].shape[1] == cfg.window
    rows = np.arange(min(3, data.shape[0]))
    for r in (rows, rows[:1]):                          # at two batch sizes: the trees see the same bits
        assert check(fitted, data.sides["master"], data, r) < 1e-4
    cols = fitted.columns
    assert np.abs(cols[..., 2] - cols[..., 1]).max() > 1e-3      # the trees do act


def test_a_config_with_the_new_members_round_trips_and_older_runs_read_without_them():
    import dataclasses

    from teleop_jax.learned import config as causal_config
    from teleop_jax.learned.run import config_from_dict
    from teleop_jax.models.presets import config_dict

    cfg = dataclasses.replace(causal_config.preset("small"), members=("cnn_lstm", "gbt"),
                              filter_taus=causal_config.FILTER_TAUS)
    assert config_from_dict(json.loads(json.dumps(config_dict(cfg)))) == cfg
    old = config_dict(causal_config.CausalConfig())
    del old["filter_taus"], old["gbt"], old["gbt_rows"]
    back = config_from_dict(old)
    assert back.filter_taus == () and back.gbt == causal_config.CausalConfig().gbt
    with pytest.raises(Exception, match="filter_taus"):
        causal_config.CausalConfig(filter_taus=(0.01, -1.0))


def test_the_r2_intervals_contain_the_estimate_and_narrow_with_more_data():
    from teleop_jax.models.metrics import block_bootstrap_r2, per_output

    rng = np.random.default_rng(0)

    def series(n):
        y = np.cumsum(rng.normal(size=(n, 2)), axis=0)
        e = np.convolve(rng.normal(size=n + 19), np.ones(20) / 20, mode="valid")[:, None] * np.array([[2.0, 4.0]])
        return y, y + e

    widths = []
    for n in (400, 4000):
        y, p = series(n)
        ci = block_bootstrap_r2(y, {"model": p, "exact": y}, block=40)
        r2 = per_output(y, p)
        for out in ("N1", "M2"):
            lo, hi = ci["model"][out]
            assert lo < r2[out]["r2"] < hi
            assert ci["exact"][out] == [1.0, 1.0]
        widths.append(np.mean([ci["model"][o][1] - ci["model"][o][0] for o in ("N1", "M2")]))
        assert ci == block_bootstrap_r2(y, {"model": p, "exact": y}, block=40)      # a fixed seed
    assert widths[1] < 0.6 * widths[0]
