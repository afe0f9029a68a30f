"""Base learners on plain arrays: fit / predict, bad inputs rejected clearly, metrics."""

import numpy as np
import pytest

from teleop_jax.errors import UserError
from teleop_jax.models import learners, metrics
from teleop_jax.models.config import CNNLSTMConfig, CNNLSTMLearnerConfig, LSTMConfig, LSTMKMRFConfig, TrainConfig
from teleop_jax.models.presets import learner_configs
from teleop_jax.models.toy import toy_split

TINY = learner_configs("tiny")          # the one tiny preset (also `train --preset tiny`)

# the same tiny configs and shapes as test_models_train / test_ensemble_stack: compiles are shared


@pytest.fixture(scope="module")
def data():
    return toy_split()


@pytest.fixture(scope="module")
def kmrf(data):
    (x, y), (xv, yv), _ = data
    return learners.lstm_kmeans_rf_fit(x, y, xv, yv, TINY["lstm_kmeans_rf"])


def test_lstm_kmeans_rf_fit_beats_the_mean(data, kmrf):
    (x, y), _, (xt, yt) = data
    pred = learners.lstm_kmeans_rf_predict(kmrf, xt)
    assert pred.shape == yt.shape and pred.dtype == np.float32
    mse = np.mean((pred - yt) ** 2, axis=0)
    mean_mse = np.mean((y.mean(axis=0) - yt) ** 2, axis=0)
    assert (mse < mean_mse).all(), (mse, mean_mse)
    cfg = TINY["lstm_kmeans_rf"]
    assert kmrf.forest.n_estimators == cfg.n_estimators and kmrf.kmeans.n_clusters == cfg.n_clusters
    assert 1 <= kmrf.lstm.epochs <= cfg.train.max_epochs


def test_registry_fit_is_fit_members_with_one_member(data, kmrf):
    (x, y), (xv, yv), (xt, _) = data
    again = learners.LEARNERS["lstm_kmeans_rf"].fit(x, y, xv, yv, TINY["lstm_kmeans_rf"])
    np.testing.assert_array_equal(learners.lstm_kmeans_rf_predict(again, xt), learners.lstm_kmeans_rf_predict(kmrf, xt))


def test_table4_defaults():
    from teleop_jax.models.config import MetaConfig, ProphetLSTMConfig

    p = ProphetLSTMConfig()
    assert (p.prophet.seasonality_mode, p.lstm.units, p.lstm.dropout, p.lstm.activation) == ("multiplicative", 64, 0.3, "tanh")
    k = LSTMKMRFConfig()
    assert (k.lstm.units, k.lstm.dropout, k.n_clusters, k.n_estimators, k.max_depth) == (64, 0.3, 5, 150, 20)
    c = CNNLSTMLearnerConfig()
    assert (c.net.filters, c.net.kernel_size, c.net.units, c.net.dropout) == (64, 5, 100, 0.3)
    m = MetaConfig()
    assert (m.n_estimators, m.learning_rate, m.max_depth, m.subsample) == (200, 0.05, 5, 0.8)


@pytest.mark.parametrize("learner", sorted(learners.LEARNERS))
def test_bad_training_inputs_rejected(data, learner):
    (x, y), (xv, yv), _ = data
    fit = learners.LEARNERS[learner].fit
    with pytest.raises(UserError, match="shape"):
        fit(x[:, :, 0], y, xv, yv)
    with pytest.raises(UserError, match="3 channels"):
        fit(x[:, :, :2], y, xv, yv)
    with pytest.raises(UserError, match="2 outputs"):
        fit(x, y[:, :1], xv, yv)
    with pytest.raises(UserError, match="rows"):
        fit(x, y[:-1], xv, yv)
    bad = x.copy()
    bad[5, 3, 1] = np.nan
    with pytest.raises(UserError, match=r"non-finite.*\[5, 3, 1\]"):
        fit(bad, y, xv, yv)
    bad_y = yv.copy()
    bad_y[0, 0] = np.inf
    with pytest.raises(UserError, match="y_val holds 1 non-finite"):
        fit(x, y, xv, bad_y)
    with pytest.raises(UserError, match="X_val has windows of 8 steps but X has windows of 16"):
        fit(x, y, xv[:, :8], yv)


def test_bad_member_masks_rejected(data):
    (x, y), (xv, yv), _ = data
    masks = np.ones((2, x.shape[0]), bool)
    masks[1] = False
    with pytest.raises(UserError, match=r"member\(s\) \[1\] have no training row"):
        learners.cnn_lstm_fit_members(x, y, masks, xv, yv, TINY["cnn_lstm"])
    with pytest.raises(UserError, match="boolean"):
        learners.cnn_lstm_fit_members(x, y, masks.astype(int), xv, yv, TINY["cnn_lstm"])


def test_cnn_window_too_short_rejected(data):
    (x, y), (xv, yv), _ = data
    cfg = CNNLSTMLearnerConfig(net=CNNLSTMConfig(kernel_size=5, pool_size=2), train=TrainConfig(max_epochs=1))
    with pytest.raises(UserError, match="at least 6"):
        learners.cnn_lstm_fit(x[:, -4:], y, xv[:, -4:], yv, cfg)


def test_predict_rejects_wrong_windows(kmrf, data):
    _, _, (xt, _) = data
    with pytest.raises(UserError, match="fit on windows of 16"):
        learners.lstm_kmeans_rf_predict(kmrf, xt[:, :10])
    bad = xt.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(UserError, match="non-finite"):
        learners.lstm_kmeans_rf_predict(kmrf, bad)


def test_config_validation():
    with pytest.raises(ValueError, match="dropout"):
        LSTMConfig(dropout=1.0)
    with pytest.raises(ValueError, match="activation"):
        LSTMConfig(activation="swishy")
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)


def test_metrics_values():
    y = np.array([[0.0, 1.0], [1.0, 3.0], [2.0, 5.0], [3.0, 7.0]])
    p = y + np.array([[0.5, 0.0], [-0.5, 0.0], [0.5, 1.0], [-0.5, -1.0]])
    m = metrics.per_output(y, p)
    assert m["N1"] == pytest.approx({"rmse": 0.5, "mae": 0.5, "mse": 0.25, "r2": 1 - 1.0 / 5.0})
    assert m["M2"] == pytest.approx({"rmse": np.sqrt(0.5), "mae": 0.5, "mse": 0.5, "r2": 1 - 2.0 / 20.0})
    assert metrics.per_output(y, y)["M2"]["r2"] == 1.0


def test_metrics_physical_and_standardised():
    rng = np.random.default_rng(1)
    mean, scale = np.array([10.0, -2.0]), np.array([4.0, 0.5])
    z = rng.standard_normal((50, 2))
    zp = z + 0.1 * rng.standard_normal((50, 2))
    phys, phys_p = z * scale + mean, zp * scale + mean
    a = metrics.evaluate(phys, phys_p, mean=mean, scale=scale)
    b = metrics.evaluate(z, zp, mean=mean, scale=scale, standardised_input=True)
    for unit in ("physical", "standardised"):
        for name in ("N1", "M2"):
            assert a[unit][name] == pytest.approx(b[unit][name])
    for i, name in enumerate(("N1", "M2")):
        assert a["physical"][name]["rmse"] == pytest.approx(a["standardised"][name]["rmse"] * scale[i])
        assert a["physical"][name]["mse"] == pytest.approx(a["standardised"][name]["mse"] * scale[i] ** 2)
        assert a["physical"][name]["r2"] == pytest.approx(a["standardised"][name]["r2"])
    with pytest.raises(UserError, match="non-finite"):
        metrics.per_output(z, np.full_like(z, np.nan))
    with pytest.raises(UserError, match="must both be"):
        metrics.per_output(z, z[:, :1])


def test_learner_artifact_round_trip_and_bad_folders(kmrf, data, tmp_path):
    import json

    from teleop_jax.ensemble.artifacts import load_learner, load_stack, save_learner
    from teleop_jax.models.trees import ForestArrays, KMeansArrays

    _, _, (xt, _) = data
    x_rf = np.random.default_rng(0).standard_normal((200, kmrf.forest.n_features_in_)).astype(np.float32)
    np.testing.assert_array_equal(ForestArrays.from_sklearn(kmrf.forest).predict(x_rf), kmrf.forest.predict(x_rf))
    np.testing.assert_array_equal(KMeansArrays.from_sklearn(kmrf.kmeans).predict(x_rf[:, :5]),
                                  kmrf.kmeans.predict(x_rf[:, :5]))
    run = save_learner(kmrf, "lstm_kmeans_rf", tmp_path / "kmrf")
    name, loaded = load_learner(run)
    assert name == "lstm_kmeans_rf"
    np.testing.assert_array_equal(learners.lstm_kmeans_rf_predict(loaded, xt), learners.lstm_kmeans_rf_predict(kmrf, xt))

    with pytest.raises(UserError, match="not empty"):
        save_learner(kmrf, "lstm_kmeans_rf", run)
    with pytest.raises(UserError, match="cannot save"):
        save_learner(kmrf, "cnn_lstm", tmp_path / "wrong")
    with pytest.raises(UserError, match="not a 'stack'"):
        load_stack(run)
    with pytest.raises(UserError, match="no manifest.json"):
        load_learner(tmp_path)
    manifest = json.loads((run / "manifest.json").read_text())
    (run / "manifest.json").write_text(json.dumps({**manifest, "version": 99}))
    with pytest.raises(UserError, match="version 99"):
        load_learner(run)
    (run / "manifest.json").write_text(json.dumps(manifest))
    (run / "lstm_kmeans_rf" / "forest.npz").write_bytes(b"tampered")
    with pytest.raises(UserError, match="forest.npz does not match its SHA-256"):
        load_learner(run)
    other = save_learner(kmrf, "lstm_kmeans_rf", tmp_path / "kmrf2")
    (other / "lstm_kmeans_rf" / "kmeans.npz").unlink()
    with pytest.raises(UserError, match="kmeans.npz named in the manifest is missing"):
        load_learner(other)
