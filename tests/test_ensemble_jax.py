"""The stacked learned channel as one JAX function agrees with scikit-learn, Prophet and XGBoost."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax.cli import main


_RUNS = {}


def tiny_run(dataset, tmp_path_factory):
    """One tiny training run per dataset and test session (test_verify_cli.py reuses it; whichever
    module runs first trains it). Tests must not write into it."""
    key = str(dataset)
    if key not in _RUNS:
        out = tmp_path_factory.mktemp("tiny_run") / "run"
        assert main(["train", "--recipe", "paper", "--data", str(dataset), "--out", str(out), "--preset", "tiny",
                     "--quiet"]) == 0
        _RUNS[key] = out
    return _RUNS[key]


@pytest.fixture(scope="module")
def tiny(learn_dataset, tmp_path_factory):
    from teleop_jax.ensemble import run as runlib
    from teleop_jax.ensemble.stacking import predict_stack
    from teleop_jax.verify.ensemble_jax import EnsembleJax

    out = tiny_run(learn_dataset, tmp_path_factory)
    stack, info, _, _ = runlib.read_run(out)
    ds, prep = runlib.load_data(learn_dataset, info["dataset"]["window"], info["dataset"]["stride"])
    test = runlib.split(ds, prep, "test", runlib.Scalers(**info["scalers"]))
    ref, feats = predict_stack(stack, test.X, test.t, return_base=True)
    ens = EnsembleJax(stack)
    return stack, test, ref, feats, ens


def test_every_member_and_the_stack_match_the_libraries(tiny):
    stack, test, ref, feats, ens = tiny
    mine, mine_feats = ens.predict(test.X, test.t, return_base=True)
    n = test.X.shape[0]
    chex.assert_shape(mine, (n, 2))
    chex.assert_shape(mine_feats, (n, 2 * len(stack.learner_names)))
    per_member = lambda f: {name: f[:, 2 * j:2 * j + 2] for j, name in enumerate(stack.learner_names)}  # noqa: E731
    chex.assert_trees_all_close(per_member(mine_feats), per_member(feats), rtol=1e-5, atol=2e-6)
    chex.assert_trees_all_close(mine, ref, rtol=1e-5, atol=2e-6)


def test_xgboost_trees_as_arrays_match_xgboost_on_its_own_features(tiny):
    stack, _, ref, feats, ens = tiny
    got = np.asarray(jax.vmap(ens.meta)(jnp.asarray(feats)))
    np.testing.assert_allclose(got, stack.meta.predict(feats), rtol=1e-6, atol=1e-6)
    # and away from the data: random points, where other leaves are reached
    pts = np.random.default_rng(0).normal(size=(200, feats.shape[1])).astype(np.float32) * 2
    np.testing.assert_allclose(np.asarray(jax.vmap(ens.meta)(jnp.asarray(pts))), stack.meta.predict(pts),
                               rtol=1e-6, atol=1e-6)


def test_forest_and_kmeans_match_scikit_learn_semantics_off_the_data(tiny):
    stack, test, _, _, ens = tiny
    model = stack.base_models["lstm_kmeans_rf"]
    rng = np.random.default_rng(1)
    n_feat = int(np.asarray(model.forest.feature).max()) + 1
    pts = rng.normal(size=(300, n_feat)).astype(np.float32)
    pts[:, -1] = rng.integers(0, model.kmeans.n_clusters, 300)              # the cluster label column
    np.testing.assert_allclose(np.asarray(jax.vmap(ens.forest)(jnp.asarray(pts))), model.forest.predict(pts),
                               rtol=1e-12, atol=1e-12)
    # points exactly on thresholds: the float64 `<=` of scikit-learn, reproduced in float32
    thr = np.asarray(model.forest.threshold)[np.asarray(model.forest.left) != -1]
    on = np.repeat(pts[:1], thr.size, 0)
    feat = np.asarray(model.forest.feature)[np.asarray(model.forest.left) != -1]
    on[np.arange(thr.size), feat] = thr.astype(np.float32)
    np.testing.assert_allclose(np.asarray(jax.vmap(ens.forest)(jnp.asarray(on))), model.forest.predict(on),
                               rtol=1e-12, atol=1e-12)


def test_prophet_linear_trend_seasonality_and_mixed_modes_match_prophet():
    """The tiny preset's Prophet is flat with multiplicative regressors; here a linear trend with
    changepoints, a Fourier seasonality (multiplicative) and additive regressors."""
    from teleop_jax.models.config import ProphetConfig
    from teleop_jax.models.learners import fit_prophet, _prophet_predict
    from teleop_jax.models.evaluators import ProphetEval

    rng = np.random.default_rng(0)
    n = 240
    t = 3.0 + 0.01 * np.arange(n)
    x = rng.normal(size=(n, 3)).astype(np.float32)
    y = 2.0 + 0.3 * t + 0.5 * np.sin(2 * np.pi * t / 0.5) + x[:, 0] - 0.5 * x[:, 2] + 0.05 * rng.normal(size=n)
    cfg = ProphetConfig(seasonality_mode="multiplicative", regressor_mode="additive", growth="linear",
                        seasonalities=(("half", 0.5, 2),), n_changepoints=4)
    pm, channels = fit_prophet(cfg, t, x, y)
    jp = ProphetEval(pm, channels)
    t_new = np.concatenate([t[::7], t[-1] + 0.013 * np.arange(1, 30)])       # in and beyond the history
    x_new = rng.normal(size=(t_new.size, 3)).astype(np.float32)
    ref = _prophet_predict(pm, channels, t_new, x_new)                          # float32 yhat
    got = np.asarray(jax.vmap(jp)(jnp.asarray(x_new), jnp.asarray(t_new)))
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)
    # its Jacobian w.r.t. the regressors is exact: y_scale·β/std for additive regressors
    grad = np.asarray(jp.gradient(t_new[0]))
    fd = (np.asarray(jp(jnp.asarray(x_new[0]) + jnp.eye(3)[0] * 1e-3, t_new[0])) -
          np.asarray(jp(jnp.asarray(x_new[0]), t_new[0]))) / 1e-3
    assert grad[0] == pytest.approx(fd, rel=1e-6)


def test_the_stack_is_jittable_and_differentiable_in_its_window(tiny):
    _, test, _, _, ens = tiny
    f = jax.jit(chex.assert_max_traces(lambda w, t: ens(w, t), n=1))     # new windows and times: one trace
    for i in range(3):
        got = f(jnp.asarray(test.X[i]), jnp.asarray(test.t[i]))
        np.testing.assert_allclose(np.asarray(got), ens.predict(test.X[i:i + 1], test.t[i:i + 1])[0], rtol=1e-6,
                                   atol=1e-6)
    chex.clear_trace_counter()
    x = jnp.asarray(test.X[0])
    # networks have a finite Jacobian; the tree parts contribute zero almost everywhere
    jac = jax.jacobian(lambda w: ens.members["cnn_lstm"](w, 0.0))(x)
    assert jac.shape == (2,) + x.shape and np.isfinite(np.asarray(jac)).all() and float(jnp.abs(jac).max()) > 0
