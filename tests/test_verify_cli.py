"""`teleop-jax verify` end to end on a tiny run, and the closed-loop passivity checks it rests on."""

import json
import math
import shutil
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax.cli import main
from teleop_jax.signals import forces, make_drive
from teleop_jax.evaluate import summarise
from teleop_jax.recipes.paper import paper_window_channel
from teleop_jax.sim import PassivityControlled, SimConfig, paper_params, simulate_tally

B_WAVE = 62.1208


@pytest.fixture(scope="module")
def run_dir(learn_dataset, tmp_path_factory):
    from test_ensemble_jax import tiny_run     # one tiny run per session, shared with that module

    return tiny_run(learn_dataset, tmp_path_factory)


def _numbers(obj, path=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{path}[{i}]")
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield path, obj


def test_verify_quick_writes_the_report_with_finite_numbers(run_dir, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["verify", str(run_dir), "--quick", "--set", "rollouts=2", "--set", "duration=0.3", "--out", str(out),
                 "--set", "observer_pass_time=0.02", "--quiet"]) == 0
    assert "observer_pass_time = 0.02" in (out / "verify.toml").read_text()         # how it was made
    assert capsys.readouterr().err == ""
    result = json.loads((out / "verify.json").read_text())
    for name in ("verify.md", "verify_worst_rollout_0.png", "verify_tracking.png", "verify_jacobians.png"):
        assert (out / name).stat().st_size > 0, name
    paper = result["paper_metrics"]
    assert set(paper) == {"lipschitz_estimate", "passivity_ratio"}
    # the passivity ratio is the share of test samples whose output is no longer than its input
    # (meta-features u, the library's meta-learner y = f(u)): recomputed here from the run itself
    from teleop_jax.ensemble import run as runlib
    from teleop_jax.ensemble.stacking import predict_stack

    stack, info, _, _ = runlib.read_run(run_dir)
    ds, prep = runlib.load_data(result["dataset"], info["dataset"]["window"], info["dataset"]["stride"])
    test = runlib.split(ds, prep, "test", runlib.Scalers(**info["scalers"]))
    y, u = predict_stack(stack, test.X, test.t, return_base=True)
    share = np.mean(np.linalg.norm(y.astype(np.float64), axis=1) <= np.linalg.norm(u.astype(np.float64), axis=1))
    assert paper["passivity_ratio"]["n_samples"] == u.shape[0]
    assert paper["passivity_ratio"]["value"] == pytest.approx(share, abs=1.0 / u.shape[0])
    L = paper["lipschitz_estimate"]
    assert L["avg"] == pytest.approx((L["N1"] + L["M2"]) / 2) and L["overall_norm"] >= max(L["N1"], L["M2"]) - 1e-9
    for part, v in result["equivalence"].items():
        assert v["max_abs_diff"] <= 1e-5 * max(1.0, v["max_abs_value"]), part
    for name, v in result["jacobians"].items():
        assert v["sigma_max"]["max"] >= v["sigma_max"]["p50"] > 0, name
    rows = result["closed_loop"]["rows"]
    assert len(rows) == 2 * 8                                         # --observer adds four channels
    assert {r["channel"] for r in rows} == {name + pc for name in ("learned", "modified-wave", "observed-learned",
                                                                   "observed-wave") for pc in ("", "+pc")}
    for r in rows:
        if r["channel"].endswith("+pc"):
            assert r["share_passive"] == 1.0, r                      # the controller's guarantee
    assert "not network-causal" in result["closed_loop"]["notes"]["learned"]
    note = result["closed_loop"]["notes"]["observed-learned"]
    assert "held-noise observer" in note and "high-passed at 0.02 s" in note and "at the same pass time" in note
    # every number that must exist is finite (None marks 'not computed' / no finite value)
    required = [p for p, v in _numbers({k: result[k] for k in ("paper_metrics", "equivalence", "modulus", "latency")})]
    assert required and all(math.isfinite(v) for _, v in _numbers(result) if v is not None)
    md = (out / "verify.md").read_text()
    assert "Passivity ratio" in md and "lower bound" in md and "Avg. Lipschitz" in md


def test_missing_or_incomplete_run_folder_is_one_line_exit_2(run_dir, tmp_path, capsys):
    assert main(["verify", str(tmp_path / "nope"), "--quick"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("teleop-jax verify: error:") and "does not exist" in err and len(err.splitlines()) == 1
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    (broken / "metrics.json").unlink()
    assert main(["verify", str(broken), "--quick"]) == 2
    err = capsys.readouterr().err.strip()
    assert "metrics.json named in the manifest is missing" in err and len(err.splitlines()) == 1


def test_a_bad_or_misplaced_trust_range_is_one_line_exit_2(run_dir, tmp_path, capsys):
    for args, message in ((["--set", "trust=[4, 3]"], "0 <= FULL < NONE"), (["--set", "trust=3"], "two numbers"),
                          (["--set", "trust=[3, 4]"], "network-causal runs only"),
                          (["--set", "observer_pass_time=-1"], "pass time is a number"),
                          (["--set", "observer_pass_time=soon"], "pass time is a number"),
                          (["--set", "nope=1"], "unknown verify setting(s) ['nope']"),
                          (["--set", "rollouts=many"], "rollouts is a number"),
                          (["--set", "observer=1"], "observer is true or false")):
        assert main(["verify", str(run_dir), "--quick", "--out", str(tmp_path / "r"), *args]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "r").exists()


# --------------------------------------------------------------------------- integral passivity in the loop

def _drive(n, delay, batch=3):
    t = jnp.arange(n) * 1e-3
    force = jax.vmap(lambda k: forces.random_mixture(k, t, 50.0))(jax.random.split(jax.random.PRNGKey(0), batch))
    return make_drive(jax.random.PRNGKey(1), force, 1e-3, delay=delay)


class _GainEnsemble:
    """A stand-in for `EnsembleJax` in standardised units: at T = 0 the modified wave channel with
    its impedance term scaled by (1 − g): P = M1·N1 − M2·N2 = (1 − g)·b·M1², active for g > 1."""

    window, t_end = 3, 0.0

    def __init__(self, g, scalers):
        self.g, self.s = g, scalers

    def __call__(self, z, t):
        x = z[-1] * jnp.asarray(self.s.in_scale) + jnp.asarray(self.s.in_mean)
        m1, n2 = x[0], x[1]
        y = jnp.stack([(1 - self.g) * B_WAVE * m1 + n2, m1])
        return (y - jnp.asarray(self.s.out_mean)) / jnp.asarray(self.s.out_scale)


SCALERS = SimpleNamespace(in_mean=np.array([0.1, -0.2, 0.0], np.float32), in_scale=np.array([2.0, 3.0, 0.03], np.float32),
                          out_mean=np.array([0.5, 0.01], np.float32), out_scale=np.array([7.0, 0.2], np.float32))


def _summary(channel, drive, n):
    config = SimConfig(n_steps=n, max_delay=0.5, dtype="float64")
    return summarise(*simulate_tally(paper_params(), drive, config, channel))


def test_integral_passivity_passive_for_modified_wave_active_for_a_gain_channel():
    n = 3_000
    assert _summary(None, _drive(n, 0.1), n)["share_passive"] == 1.0           # modified wave, no noise
    summaries = {g: _summary(paper_window_channel(_GainEnsemble(g, SCALERS), SCALERS, 0.0, 1e-3), _drive(n, 0.0), n)
                 for g in (0.5, 1.5)}
    assert summaries[0.5]["share_passive"] == 1.0
    assert summaries[1.5]["share_passive"] < 1.0 and summaries[1.5]["min_energy_J"] < 0


def test_the_passivity_controller_makes_the_active_channel_passive():
    """Without the controller the gain channel runs away (energy −1e11 J); with it no rollout
    diverges and the channel energy never goes below zero (to 1e-9 J)."""
    n = 3_000
    ch = paper_window_channel(_GainEnsemble(1.5, SCALERS), SCALERS, 0.0, 1e-3)
    off = _summary(ch, _drive(n, 0.0), n)
    on = _summary(PassivityControlled(ch), _drive(n, 0.0), n)
    assert off["share_passive"] < 1.0 and off["share_diverged"] == 1.0 and off["min_energy_J"] < -1e6
    assert on["share_diverged"] == 0.0 and on["min_energy_J"] > -1e-9 and on["share_passive"] == 1.0


def test_the_channel_wrapper_replays_the_stack_on_recorded_windows(run_dir, learn_dataset):
    """Open loop: the dataset's disturbed (M1, N2, T_f) history, as the simulator would hand it to the
    channel, gives the stack's own (de-standardised) prediction of the same test window."""
    from teleop_jax.ensemble import run as runlib
    from teleop_jax.ensemble.stacking import predict_stack
    from teleop_jax.verify.ensemble_jax import EnsembleJax

    stack, info, _, _ = runlib.read_run(run_dir)
    ds, prep = runlib.load_data(learn_dataset, info["dataset"]["window"], info["dataset"]["stride"])
    scalers = runlib.Scalers(**info["scalers"])
    test = runlib.split(ds, prep, "test", scalers)
    wins = prep.splits.windows["test"][:8]
    w = prep.splits.window
    ens = EnsembleJax(stack)
    ch = paper_window_channel(ens, scalers, float(ds.config.delay), float(ds.config.dt))
    apply = jax.jit(ch.apply)
    expected = predict_stack(stack, test.X[:len(wins)], test.t[:len(wins)]) * scalers.out_scale + scalers.out_mean
    a = ds.arrays
    for i, (traj, start) in enumerate(wins):
        sl = slice(start, start + w)
        hist = np.stack([a["disturbed/M1"][traj, sl], a["disturbed/N2"][traj, sl], a["disturbed/T_f"][traj, sl],
                         a["disturbed/T_b"][traj, sl]], axis=1).astype(np.float32)
        n1, m2, k = apply((), jnp.asarray(hist), jnp.int32(start + w - 1))
        np.testing.assert_allclose([float(n1), float(m2)], expected[i], rtol=1e-4,
                                   atol=1e-4 * np.abs(expected[i]).max())
        assert int(k) == start + w


def test_paper_lipschitz_estimate_equals_brute_force_on_a_tiny_set():
    from teleop_jax.verify import report

    pts = np.random.default_rng(0).normal(size=(6, 4)).astype(np.float32)
    w = np.random.default_rng(1).normal(size=(4, 2))
    f = lambda x: np.tanh(np.asarray(x, np.float64) @ w)                     # a stand-in meta-learner
    got = report.paper_metrics(f, pts, jax.random.PRNGKey(0), n_pairs=4_000)   # every pair is drawn
    y = f(pts)
    ratios = [(np.abs(y[i] - y[j]) / np.linalg.norm(pts[i] - pts[j]), np.linalg.norm(y[i] - y[j]) /
               np.linalg.norm(pts[i] - pts[j])) for i in range(6) for j in range(6) if i != j]
    per_output = np.max([r[0] for r in ratios], axis=0)
    L = got["lipschitz_estimate"]
    assert L["N1"] == pytest.approx(per_output[0], rel=1e-5) and L["M2"] == pytest.approx(per_output[1], rel=1e-5)
    assert L["avg"] == pytest.approx(per_output.mean(), rel=1e-5)
    assert L["overall_norm"] == pytest.approx(max(r[1] for r in ratios), rel=1e-5)
    share = np.mean(np.linalg.norm(y, axis=1) <= np.linalg.norm(pts, axis=1))
    assert got["passivity_ratio"]["value"] == pytest.approx(share)


def test_network_norms_and_conv_bound_agree_with_explicit_matrices(run_dir):
    """Power iteration on a trained CNN-LSTM equals the SVD of its explicit Jacobian; the conv factor
    equals the norm of the convolution's explicit matrix."""
    from teleop_jax.ensemble import run as runlib
    from teleop_jax.verify import report
    from teleop_jax.verify.ensemble_jax import EnsembleJax

    stack, _, _, _ = runlib.read_run(run_dir)
    ens = EnsembleJax(stack)
    net = ens.networks["cnn_lstm"]
    x = jax.random.normal(jax.random.PRNGKey(0), (3, ens.window, 3), jnp.float32)
    norms = np.asarray(report._network_norms(net, x, jax.random.PRNGKey(1), 200))
    exact = [np.linalg.svd(np.asarray(jax.jacobian(net)(xi), np.float64).reshape(2, -1), compute_uv=False)[0]
             for xi in x]
    np.testing.assert_allclose(norms, exact, rtol=1e-4)
    k = np.asarray(net.params["Conv_0"]["kernel"], np.float64)               # (width, in, out)
    width, c_in, c_out = k.shape
    n_out = ens.window - width + 1
    mat = np.zeros((n_out * c_out, ens.window * c_in))
    for t in range(n_out):
        for j in range(width):
            mat[t * c_out:(t + 1) * c_out, (t + j) * c_in:(t + j + 1) * c_in] = k[j].T
    conv = report._conv_norm(net.params["Conv_0"]["kernel"], ens.window, jax.random.PRNGKey(2))
    assert conv == pytest.approx(np.linalg.norm(mat, 2), rel=1e-4)
