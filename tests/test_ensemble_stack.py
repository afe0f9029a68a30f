"""Stacking: contiguous folds, no leakage into out-of-fold predictions, the stacked predictor."""

import dataclasses

import numpy as np
import pytest

from teleop_jax.ensemble import StackConfig, contiguous_folds, fit_stack, meta_features, predict_stack
from teleop_jax.errors import UserError
from teleop_jax.models import learners
from teleop_jax.models.presets import learner_configs
from teleop_jax.models.toy import toy_split


# ----------------------------------------------------------------------------- folds

@pytest.mark.parametrize("n,k,gap", [(10, 2, 0), (11, 3, 0), (100, 5, 0), (100, 5, 15)])
def test_contiguous_time_ordered_folds(n, k, gap):
    fold_of, masks = contiguous_folds(n, k, gap)
    assert masks.shape == (k, n)
    assert (np.diff(fold_of) >= 0).all() and set(fold_of) == set(range(k))   # contiguous, in time order
    sizes = np.bincount(fold_of)
    assert sizes.max() - sizes.min() <= 1
    rows = np.arange(n)
    for j in range(k):
        held = np.flatnonzero(fold_of == j)
        assert not masks[j, held].any()                                       # never its held-out rows
        near = (rows >= held[0] - gap) & (rows <= held[-1] + gap)
        assert not masks[j, near].any() and masks[j, ~near].all()             # and nothing within gap


def test_folds_reject_impossible_requests():
    with pytest.raises(UserError, match="folds"):
        contiguous_folds(3, 5)
    with pytest.raises(UserError, match="leave no training row"):
        contiguous_folds(10, 2, gap=6)


# ----------------------------------------------------------------------------- leakage, with a spy learner

@dataclasses.dataclass
class _Seen:
    rows: frozenset
    window: int


def _spy_fit_members(X, y, masks, X_val, y_val, config=None, t=None, t_val=None):
    ids = X[:, 0, 2].astype(int)                      # the row id is planted in the input
    return [_Seen(frozenset(ids[m].tolist()), X.shape[1]) for m in masks]


def _spy_predict(model, X, t=None):
    ids = X[:, 0, 2].astype(int)
    return np.stack([np.isin(ids, list(model.rows)).astype(np.float32), ids.astype(np.float32)], axis=1)


SPY = {"spy": learners.Learner("spy", _spy_fit_members, _spy_predict, object)}


@pytest.mark.parametrize("gap", [0, 7])
def test_no_fold_sees_its_held_out_rows(gap):
    n = 60
    rng = np.random.default_rng(0)
    X = rng.standard_normal((n, 8, 3)).astype(np.float32)
    X[:, 0, 2] = np.arange(n)
    y = rng.standard_normal((n, 2)).astype(np.float32)
    model = fit_stack(X, y, X[:5], y[:5], config=StackConfig(n_folds=3, gap=gap, meta=learner_configs("tiny")["meta"]),
                      learners=("spy",), registry=SPY, keep_fold_models=True)
    seen_by_own_fold = model.oof[:, 0]
    assert (seen_by_own_fold == 0).all()                               # no OOF row came from a model that saw it
    np.testing.assert_array_equal(model.oof[:, 1], np.arange(n))       # each OOF prediction sits on its own row
    for k, fold_model in enumerate(model.fold_models["spy"]):
        held = np.flatnonzero(model.fold_of == k)
        assert fold_model.rows.isdisjoint(range(held[0] - gap, held[-1] + gap + 1))
    assert model.base_models["spy"].rows == frozenset(range(n))        # the refit saw every training row
    assert (meta_features(model, X, registry=SPY)[:, 0] == 1).all()


# ----------------------------------------------------------------------------- the real stack, tiny

TINY = learner_configs("tiny")          # the one tiny preset (also `train --preset tiny`)
CONFIGS = {name: TINY[name] for name in ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm")}


@pytest.fixture(scope="module")
def stack():
    (x, y), (xv, yv), (xt, yt) = toy_split()
    model = fit_stack(x, y, xv, yv, CONFIGS, StackConfig(n_folds=2, meta=learner_configs("tiny")["meta"]))
    pred, feats = predict_stack(model, xt, return_base=True)
    return dict(model=model, pred=pred, feats=feats, y=y, yt=yt, xt=xt)


def _mse(p, y):
    return np.mean((p - y) ** 2, axis=0)


def test_each_base_learner_beats_the_mean(stack):
    mean_mse = _mse(stack["y"].mean(axis=0), stack["yt"])
    for j, name in enumerate(stack["model"].learner_names):
        mse = _mse(stack["feats"][:, 2 * j:2 * j + 2], stack["yt"])
        assert (mse < mean_mse).all(), (name, mse, mean_mse)


def test_stacked_predictor_beats_the_mean(stack):
    assert stack["pred"].shape == stack["yt"].shape
    assert (_mse(stack["pred"], stack["yt"]) < _mse(stack["y"].mean(axis=0), stack["yt"])).all()


def test_meta_features_are_the_refit_learners_predictions(stack):
    model, xt = stack["model"], stack["xt"]
    assert model.oof.shape == (stack["y"].shape[0], 6) and np.isfinite(model.oof).all()
    assert model.feature_names()[0] == "prophet_lstm:N1"
    t = model.t_end + np.arange(1, xt.shape[0] + 1, dtype=np.float64)
    for j, name in enumerate(model.learner_names):
        direct = learners.LEARNERS[name].predict(model.base_models[name], xt, t=t)
        np.testing.assert_allclose(stack["feats"][:, 2 * j:2 * j + 2], direct, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(model.meta.predict(stack["feats"]), stack["pred"], rtol=1e-6)
    assert {"prophet_lstm.fit", "cnn_lstm.fit", "meta.fit"} <= set(model.timings)


def test_predictions_stay_on_their_rows(stack):
    # Prophet sorts its rows by time: shuffled rows and repeated times must still map row to row
    model, xt = stack["model"], stack["xt"]
    n = xt.shape[0]
    t = model.t_end + np.arange(1, n + 1, dtype=np.float64)
    perm = np.random.default_rng(3).permutation(n)
    np.testing.assert_allclose(predict_stack(model, xt[perm], t=t[perm]), stack["pred"][perm], rtol=1e-6, atol=1e-6)
    doubled = predict_stack(model, np.concatenate([xt, xt]), t=np.concatenate([t, t]))
    np.testing.assert_allclose(doubled[n:], stack["pred"], rtol=1e-6, atol=1e-6)


def test_prophet_lstm_residual_lstm_improves_on_prophet(stack):
    model, xt, yt = stack["model"], stack["xt"], stack["yt"]
    plstm = model.base_models["prophet_lstm"]
    assert len(plstm.prophets) == 2 and len(plstm.lstms) == 2
    assert plstm.prophets[0].seasonality_mode == "multiplicative"
    prophet_only = learners.prophet_only_predict(plstm, xt)
    assert _mse(learners.prophet_lstm_predict(plstm, xt), yt).sum() < _mse(prophet_only, yt).sum()


def test_score_stack_tables(stack):
    from teleop_jax.ensemble import score_stack

    mean, scale = np.array([1.0, -2.0]), np.array([3.0, 0.5])
    scores = score_stack(stack["model"], stack["xt"], stack["yt"], mean=mean, scale=scale)
    metrics = scores["metrics"]
    assert set(metrics) == {"stack", "prophet_lstm", "lstm_kmeans_rf", "cnn_lstm"}
    z_mse = np.mean((stack["pred"] - stack["yt"]) ** 2, axis=0)
    assert metrics["stack"]["standardised"]["N1"]["mse"] == pytest.approx(z_mse[0], rel=1e-5)
    assert metrics["stack"]["physical"]["M2"]["rmse"] == pytest.approx(np.sqrt(z_mse[1]) * 0.5, rel=1e-5)
    base_mse = np.mean((stack["feats"][:, 2:4] - stack["yt"]) ** 2, axis=0)      # lstm_kmeans_rf, 2nd learner
    assert metrics["lstm_kmeans_rf"]["standardised"]["M2"]["mse"] == pytest.approx(base_mse[1], rel=1e-5)
    assert scores["n_rows"] == stack["xt"].shape[0] and scores["inference_per_window_s"] > 0
    assert scores["inference_s"]["stack"] == pytest.approx(sum(v for k, v in scores["inference_s"].items()
                                                               if k != "stack"))


def test_stack_rejects_bad_input(stack):
    (x, y), (xv, yv), _ = toy_split()
    with pytest.raises(UserError, match="unknown learner"):
        fit_stack(x, y, xv, yv, learners=("nope",))
    with pytest.raises(UserError, match="fit on windows of 16"):
        predict_stack(stack["model"], stack["xt"][:, :12])
    bad = x.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(UserError, match="non-finite"):
        fit_stack(bad, y, xv, yv)


# ----------------------------------------------------------------------------- artifacts

def test_stack_save_load_round_trip_bit_for_bit(stack, tmp_path):
    from teleop_jax.ensemble.artifacts import load_stack, save_stack

    run = save_stack(stack["model"], tmp_path / "run", extra={"note": "tiny"})
    suffixes = {p.suffix for p in run.rglob("*") if p.is_file()}
    assert suffixes <= {".json", ".msgpack", ".npz", ".ubj"}          # nothing pickled
    loaded = load_stack(run)
    pred, feats = predict_stack(loaded, stack["xt"], return_base=True)
    np.testing.assert_array_equal(feats, stack["feats"])
    np.testing.assert_array_equal(pred, stack["pred"])
    np.testing.assert_array_equal(loaded.oof, stack["model"].oof)


def test_timeline_times_of_pipeline_windows():
    from teleop_jax.ensemble import timeline_times

    w = np.array([[0, 0], [0, 5], [2, 1]])
    np.testing.assert_allclose(timeline_times(w, n_samples=100, window=10, dt=0.01), [0.09, 0.14, 2.10])
    with pytest.raises(UserError, match="pairs"):
        timeline_times(np.zeros(3), 100, 10, 0.01)
