"""Tests of `teleop_jax.design` and `teleop-jax design` on a tiny problem (few compiles, short horizons)."""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax.design import DesignProblem, config_from_dict, transmitted_impedance
from teleop_jax.design.baseline import run_baseline
from teleop_jax.design.optimise import GradientDesign
from teleop_jax.design.report import evaluate_params
from teleop_jax.errors import UserError
from teleop_jax.sim import load_preset, paper_params

# Free space and a soft contact (K_e = 1 N/m, where the paper's gains are unstable), 2 conditions each.
TINY = {
    "problem": {"duration": 4.0, "quiet_fraction": 0.5, "environments": [[0.0, 0.0], [0.0, 1.0]],
                "conditions_per_environment": 2, "jitter_variances": [0.0], "forces": ["step", "sine"]},
    # A loose steady-state tolerance: the default 1 % is a thin slab in the gains, which finite
    # differences of the tiny problem's size would step across.
    "constraints": {"min_decay_rate": 0.05, "steady_state_tolerance": 0.2},
    "optimiser": {"iterations": 12, "checkpoint_every": 2},
}


@pytest.fixture(scope="module")
def config():
    return config_from_dict(TINY)


@pytest.fixture(scope="module")
def problem(config):
    return DesignProblem(config)


@pytest.fixture(scope="module")
def designed(problem):
    return GradientDesign(problem).run()


@pytest.fixture
def main(monkeypatch):
    """The real CLI entry point, with only the design command registered (so that another
    command's import problems cannot fail these tests)."""
    from teleop_jax import cli

    monkeypatch.setattr(cli, "COMMANDS", ["design"])
    return cli.main


def write_config(path, table):
    lines = []
    for section, values in table.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_gradient_matches_finite_differences(problem):
    # A stable interior design (the paper's gains with C5 inside its box), along two directions.
    u = np.clip(problem.start(), 0.05, 0.95)
    u[problem.space.names.index("c5")] = 0.6
    loss, grad, summary = problem.value_and_grad(u)
    assert summary["diverged"] == 0 and np.all(np.isfinite(grad))
    rng = np.random.default_rng(0)
    for _ in range(2):
        d = rng.normal(size=u.shape)
        d /= np.linalg.norm(d)
        eps = 2e-3
        fd = (problem.value(u + eps * d)[0] - problem.value(u - eps * d)[0]) / (2 * eps)
        assert fd == pytest.approx(float(grad @ d), rel=0.05, abs=1e-3 * (1 + abs(fd)))


def test_infeasible_start_is_reported(problem):
    summary = evaluate_params(problem, paper_params())
    assert not summary["feasible"]
    assert summary["infeasible_reasons"]
    # The paper's C5 = -5.8165 lies outside the default box as well.
    assert summary["bound_margin"] < 0
    assert any("bounds" in r for r in summary["infeasible_reasons"])


def test_optimiser_lowers_the_objective_and_keeps_the_constraints(problem, designed):
    history = designed["history"]
    assert history[0]["loss"] > history[-1]["loss"]
    best = designed["best"]
    assert best is not None, "no feasible design found on the tiny problem"
    assert best["loss"] < history[0]["loss"]
    # Re-evaluate the answer: it is feasible, inside its bounds, with non-negative margins.
    loss, summary = problem.value(best["u"])
    assert summary["feasible"] and summary["diverged"] == 0
    assert summary["passivity_margin"] >= 0 and summary["decay_margin"] >= 0 and summary["bound_margin"] >= 0
    assert summary["objective"] == pytest.approx(best["objective"], rel=1e-6)
    # The best feasible objective only improves from the first feasible iterate on.
    feasible = [r["objective"] for r in history if r["feasible"]]
    assert min(feasible) == pytest.approx(best["objective"])
    # Each iteration's line search (forward evaluations) accepts the trial with the lowest loss, which
    # is below the loss where the iteration started, and the next iteration's gradient is taken there.
    method = problem.config.optimiser.method
    for it in range(1, designed["iteration"]):
        start, *trials = [r for r in history if r["iteration"] == it]
        assert start["kind"] == method and trials and all(r["kind"] == "line search" for r in trials)
        chosen = [r for r in trials if r["accepted"]]
        assert len(chosen) == 1 and chosen[0]["loss"] < start["loss"]
        assert chosen[0]["loss"] == min(r["loss"] if np.isfinite(r["loss"]) else np.inf for r in trials)
        following = next(r for r in history if r["iteration"] == it + 1)
        assert following["loss"] == pytest.approx(chosen[0]["loss"], rel=1e-5)
    assert max(r["step_scale"] for r in history) <= problem.config.optimiser.max_step_scale


def test_checkpoint_resume_matches_an_uninterrupted_run(problem, designed, tmp_path):
    path = tmp_path / "checkpoint.json"
    first = GradientDesign(problem, checkpoint=path)
    first.load_or_init()
    first.run(stop_after=5)
    assert path.exists() and not list(tmp_path.glob(".*tmp*"))
    assert json.loads(path.read_text())["iteration"] == 5
    second = GradientDesign(problem, checkpoint=path)
    assert second.load_or_init() is True
    state = second.run()
    assert state["iteration"] == problem.config.optimiser.iterations
    ours = [r["loss"] for r in state["history"]]
    reference = [r["loss"] for r in designed["history"]]
    np.testing.assert_allclose(ours, reference, rtol=1e-6)
    # A checkpoint of another configuration is refused, not silently reused.
    other = DesignProblem(dataclasses.replace(problem.config, objective=dataclasses.replace(
        problem.config.objective, impedance=0.25)))
    with pytest.raises(UserError, match="different design configuration"):
        GradientDesign(other, checkpoint=path).load_or_init()


def test_baseline_counts_rollouts(problem):
    result = run_baseline(problem, trials=3, sampler="tpe", seed=0)
    assert len(result["history"]) == 3
    assert result["rollouts"] == 3 * problem.n_conditions
    # The first trial is the (projected) start design, as for the gradient method.
    first = result["history"][0]["params"]
    assert first["c5"] == pytest.approx(-2.0)
    # With a wall-time budget, no trial starts once the evaluations have used it.
    timed = run_baseline(problem, trials=3, sampler="tpe", seed=0, wall_budget=1e-9)
    assert timed["trials"] == len(timed["history"]) == 1
    # Without a trial cap the budget alone decides; with neither, nothing would stop it.
    uncapped = run_baseline(problem, trials=None, sampler="tpe", seed=0, wall_budget=1e-9)
    assert uncapped["trials"] == 1
    with pytest.raises(UserError, match="trial count, a wall budget"):
        run_baseline(problem, trials=None)


def test_cli_writes_a_preset_that_reproduces_the_objective(tmp_path, problem, designed, main):
    cfg = write_config(tmp_path / "design.toml", TINY)
    out = tmp_path / "out"
    assert main(["design", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["feasible"] and report["design"]["feasible"]
    assert not report["start"]["feasible"]
    for name in ("params.toml", "report.md", "history.json", "history.png", "responses.png", "checkpoint.json"):
        assert (out / name).exists(), name
    loaded = load_preset(str(out / "params.toml"))
    again = evaluate_params(problem, loaded)
    assert again["feasible"]
    assert again["objective"] == pytest.approx(report["design"]["objective"], rel=1e-5)
    assert again["objective"] == pytest.approx(report["gradient"]["best"]["objective"], rel=1e-5)
    # A rerun resumes from the finished checkpoint: no new iterations, the same answer.
    assert main(["design", "--config", str(cfg), "--out", str(out), "--quiet", "--no-plots"]) == 0
    rerun = json.loads((out / "report.json").read_text())
    assert rerun["gradient"]["iterations"] == report["gradient"]["iterations"]
    assert rerun["gradient"]["best"]["objective"] == pytest.approx(report["gradient"]["best"]["objective"])
    # More iterations continue the finished run.
    more = report["gradient"]["iterations"] + 1
    assert main(["design", "--config", str(cfg), "--out", str(out), "--quiet", "--no-plots",
                 "--iterations", str(more)]) == 0
    assert json.loads((out / "report.json").read_text())["gradient"]["iterations"] == more


def test_cli_reports_no_feasible_design(tmp_path, capsys, main):
    cfg = write_config(tmp_path / "design.toml", TINY)
    out = tmp_path / "out"
    # One iteration: only the (infeasible, projected) start is scored -> nothing feasible to return.
    assert main(["design", "--config", str(cfg), "--out", str(out), "--quiet", "--no-plots",
                 "--iterations", "1"]) == 1
    assert not (out / "params.toml").exists()
    assert "no feasible design" in capsys.readouterr().err
    assert "No feasible design" in (out / "report.md").read_text()


def test_config_errors_are_user_errors(tmp_path, main):
    with pytest.raises(UserError, match="unknown key"):
        config_from_dict({"problem": {"durtion": 1.0}})
    with pytest.raises(UserError, match="not designable"):
        config_from_dict({"bounds": {"master_mass": [0.1, 1.0]}})
    with pytest.raises(UserError, match="low < high"):
        config_from_dict({"bounds": {"c2": [1.0, -1.0]}})
    with pytest.raises(UserError, match="max_delay"):
        config_from_dict({"problem": {"delays": [1.0], "max_delay": 0.5}})
    assert main(["design", "--config", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2


def test_transmitted_impedance_limits():
    p = paper_params()
    omega = jnp.asarray([1e-3, 1.0, 10.0])
    # Zero delay, free space: the slave side does not load the master at all when C3 = C4 = C2 = 0
    # and C1 = 0, so Z_t is just the master's own impedance plus its local controller.
    q = p.replace(c1_p=0.0, c1_i=0.0, c2=0.0, c3=0.0, c4_p=0.0, c4_i=0.0, c6=0.0)
    z_t, _, z_m = transmitted_impedance(q, 0.0, 0.0, 0.0, omega)
    expected = z_m + q.cm_p + q.cm_i / (1j * omega)
    np.testing.assert_allclose(np.asarray(z_t), np.asarray(expected), rtol=1e-5)
    # Paper gains, free space, low frequency: the stiffness the operator feels is
    # (cm_i + b·c1_i) / (1 + c6 − b·c3), the inverse of the 1 N step's 0.016 m.
    z_t, _, _ = transmitted_impedance(p, 0.0, 0.0, 0.1, jnp.asarray([1e-3]))
    stiffness = float(jnp.real(z_t[0] * 1j * 1e-3))
    assert stiffness == pytest.approx(1.0 / 0.01614, rel=0.05)


def test_steady_state_positions_match_the_paper_step_response():
    from teleop_jax.design.problem import steady_state_positions
    from teleop_jax.sim.channels import modified_wave, original_wave

    p = paper_params()
    x_m, x_s = np.asarray(steady_state_positions(p, modified_wave, 0.0, 0.0))
    expected = (1 + p.c6 - p.b * p.c3) / p.b                 # the spec's 0.01614 m per N (test_sim_physics)
    assert x_m == pytest.approx(expected, rel=2e-3) and x_s == pytest.approx(expected, rel=3e-3)
    # Gains that halve C1's integral part: the slave settles at about half the master's position.
    x_m, x_s = np.asarray(steady_state_positions(p.replace(c1_i=0.5), modified_wave, 0.0, 0.0))
    assert x_s / x_m == pytest.approx(0.5, rel=0.05)
    # The original wave law at steady state: N1 = N2, M2 = M1 (no b·M1 feedback): finite as well.
    assert np.all(np.isfinite(np.asarray(steady_state_positions(p, original_wave, 0.0, 1.0))))


def test_fir_channel_with_the_identity_filter_is_the_modified_wave_and_causal():
    import jax

    from teleop_jax import registry
    from teleop_jax.sim.fir import FIRWaveChannel, identity_taps
    from teleop_jax.signals import forces, make_drive
    from teleop_jax.sim import SimConfig, simulate
    from test_channels import assert_network_causal

    t = jnp.arange(600) * 1e-3
    drive = make_drive(jax.random.PRNGKey(0), jnp.stack([forces.sine(t, 10.0, 0.7)] * 2), 1e-3, delay=0.05,
                       jitter_variance=0.0005, jitter_sample_time=0.1, noise_power=0.5)
    config = SimConfig(n_steps=600, max_delay=0.3, dtype="float64", record=("x_m", "x_s", "E"))
    fir, _ = simulate(paper_params(), drive, config, FIRWaveChannel(identity_taps(8, jnp.float64)))
    plain, _ = simulate(paper_params(), drive, config, registry.make("modified-wave"))
    for name in plain:
        np.testing.assert_allclose(np.asarray(fir[name]), np.asarray(plain[name]), rtol=1e-12, atol=1e-14)
    taps = identity_taps(8, jnp.float64).at[:3].set(jnp.asarray([0.5, 0.3, 0.2]))
    assert_network_causal(FIRWaveChannel(taps))
    assert registry.make("fir-wave").taps.shape == (32,)


def test_a_fir_design_problem_has_a_finite_gradient_for_every_tap(config):
    table = {**TINY, "design": {"fir_taps": 4}}
    problem = DesignProblem(config_from_dict(table))
    assert problem.space.dim == 9 + 4 and problem.space.names[-1] == "fir_3"
    u = np.clip(problem.start(), 0.05, 0.95)
    u[problem.space.names.index("c5")] = 0.6
    loss, grad, summary = problem.value_and_grad(u)
    assert np.isfinite(loss) and np.all(np.isfinite(grad)) and np.any(grad[9:] != 0)
    assert set(summary["params"]) >= {"fir_0", "fir_3"}


def test_exact_tracking_solves_c1_i_for_zero_steady_state_mismatch():
    import jax

    from teleop_jax.design.problem import _impedance_loss, design_params, steady_state_mismatch

    cfg = config_from_dict({**TINY, "design": {"tracking": "exact"}})
    assert "c1_i" not in cfg.params
    base = paper_params().replace(c5=0.5)
    space_dim = len(cfg.params)
    u = jnp.full((space_dim,), 0.4, jnp.float32)
    params = design_params(base, u, cfg)
    mismatch = np.asarray(steady_state_mismatch(params, cfg))
    assert mismatch[0] < 1e-5                                # free space: exact to float32 rounding
    value_grad = jax.grad(lambda v: _impedance_loss(v, base, cfg)[0])(u)
    assert np.all(np.isfinite(np.asarray(value_grad)))
