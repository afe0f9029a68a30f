"""Vmapped fold training: equal to training the folds one by one, early stopping per fold."""

import jax
import numpy as np
import pytest

from teleop_jax.ensemble import contiguous_folds
from teleop_jax.models import train
from teleop_jax.models.presets import learner_configs
from teleop_jax.models.toy import toy_split

# the LSTM-KMeans-RF learner's tiny LSTM: the ensemble tests compile the same programs
CFG = learner_configs("tiny")["lstm_kmeans_rf"]
NET, TC = CFG.lstm, CFG.train


@pytest.fixture(scope="module")
def runs():
    (x, y), (xv, yv), _ = toy_split()
    _, folds = contiguous_folds(x.shape[0], 2)
    masks = np.concatenate([folds, np.ones((1, x.shape[0]), bool)])
    y_m = np.broadcast_to(y, (3,) + y.shape).copy()
    yv_m = np.broadcast_to(yv, (3,) + yv.shape).copy()
    yv_m[2] = -3.0 * yv                 # member 2 validates against the opposite signal: it stops early
    keys = train.member_keys(TC.seed, 3)
    stacked = train.train_members(NET, TC, x, y_m, masks, xv, yv_m, keys=keys)
    one_by_one = [train.train_members(NET, TC, x, y_m[m:m + 1], masks[m:m + 1], xv, yv_m[m:m + 1], keys=keys[m:m + 1])
                  for m in range(3)]
    return dict(x=x, xv=xv, masks=masks, stacked=stacked, one_by_one=one_by_one)


def test_vmapped_folds_equal_sequential_folds(runs):
    stacked, xv = runs["stacked"], runs["xv"]
    for m, single in enumerate(runs["one_by_one"]):
        assert stacked.epochs[m] == single.epochs[0]
        assert stacked.best_epoch[m] == single.best_epoch[0]
        np.testing.assert_allclose(stacked.history[m], single.history[0], rtol=1e-5, atol=1e-6)
        for a, b in zip(jax.tree.leaves(stacked.member(m)), jax.tree.leaves(single.member(0))):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(train.predict(NET, stacked.member(m), xv), train.predict(NET, single.member(0), xv),
                                   rtol=1e-4, atol=1e-5)


def test_members_differ_and_stacked_predict_matches(runs):
    stacked, xv = runs["stacked"], runs["xv"]
    p = train.predict(NET, stacked.params, xv, stacked=True)
    assert p.shape == (3,) + (xv.shape[0], 2)
    np.testing.assert_allclose(p[1], train.predict(NET, stacked.member(1), xv), rtol=1e-5, atol=1e-6)
    assert not np.allclose(p[0], p[1])  # different training rows, different keys


def test_early_stopping_per_member(runs):
    s = runs["stacked"]
    for m in range(3):
        ran = s.epochs[m]
        assert 1 <= ran <= TC.max_epochs
        assert np.isfinite(s.history[m, :ran]).all() and np.isnan(s.history[m, ran:]).all()
        assert s.best_epoch[m] == int(np.nanargmin(s.history[m]))
        assert s.best_val[m] == pytest.approx(float(np.nanmin(s.history[m])))
        if ran < TC.max_epochs:
            assert ran - 1 - s.best_epoch[m] == TC.patience
    assert s.epochs[2] < TC.max_epochs      # stopped early while the others may go on
    # the kept parameters are those of the best epoch, not the last: validation MSE reproduces best_val
    pred = train.predict(NET, s.member(2), runs["xv"])
    (_, _), (_, yv), _ = toy_split()
    assert np.mean((pred - (-3.0 * yv)) ** 2) == pytest.approx(float(s.best_val[2]), rel=1e-4)


def test_member_initialisation_makes_no_lapack_call():
    """The vmapped initialisation of every network holds no LAPACK custom call: jaxlib runs a batched
    one on XLA:CPU's intra-op pool from inside a pool thread, and two at once hang a 2-core machine
    (models/networks._orthogonal). The orthogonal init it uses instead is Flax's, to rounding."""
    import flax.linen as nn
    import jax.numpy as jnp

    from teleop_jax.learned.networks import CNNLSTMNet, LSTMNet
    from teleop_jax.models.networks import _orthogonal, build

    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    window = jnp.zeros((1, 8, 2), jnp.float32)
    inits = [lambda k, net=build(NET, 1): net.init(k, window)]
    for net in (LSTMNet(units=4), CNNLSTMNet(filters=2, kernel_size=3, units=4, dense_units=2)):
        inits.append(lambda k, net=net: net.init(k, net.init_carry(1), window))
    for init in inits:
        hlo = jax.jit(jax.vmap(init)).lower(keys).as_text()
        assert "lapack" not in hlo.lower()
    q = np.asarray(_orthogonal(keys[0], 16, jnp.float32))
    np.testing.assert_allclose(q.T @ q, np.eye(16), atol=1e-5)
    np.testing.assert_allclose(q, nn.initializers.orthogonal()(keys[0], (16, 16), jnp.float32), atol=1e-5)
