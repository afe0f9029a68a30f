"""Lipschitz estimates and passivity checks against explicit references."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax.errors import UserError
from teleop_jax.signals import forces, make_drive
from teleop_jax.sim import SimConfig, WindowChannel, paper_params, simulate
from teleop_jax.verify import (integral_passivity, jacobian_spectral_norm, jacobian_spectral_norms,
                               modulus_of_continuity_lower_bound, non_expansive_share,
                               product_of_norms_upper_bound, sampled_lipschitz_lower_bound)


def small_network(key):
    k1, k2, k3 = jax.random.split(key, 3)
    w1 = jax.random.normal(k1, (16, 6)) / 3
    w2 = jax.random.normal(k2, (8, 16)) / 4
    w3 = jax.random.normal(k3, (2, 8)) / 3
    return [w1, w2, w3], lambda x: w3 @ jnp.tanh(w2 @ jnp.tanh(w1 @ x))


def test_power_iteration_matches_svd_of_the_explicit_jacobian():
    weights, f = small_network(jax.random.PRNGKey(0))
    points = jax.random.normal(jax.random.PRNGKey(1), (20, 6))
    norms = jacobian_spectral_norms(f, points, jax.random.PRNGKey(2), n_iter=100)
    exact = np.stack([np.linalg.svd(np.asarray(jax.jacobian(f)(x), np.float64), compute_uv=False)[0] for x in points])
    np.testing.assert_allclose(norms, exact, rtol=1e-6)
    upper = product_of_norms_upper_bound(weights)
    lower, _ = sampled_lipschitz_lower_bound(jax.vmap(f), points, jax.random.PRNGKey(3), n_pairs=2_000)
    assert float(norms.max()) <= float(upper) and float(lower) <= float(upper)


def test_sampled_lipschitz_of_a_linear_map_is_its_norm_from_below():
    a = jnp.array([[3.0, 0.0], [0.0, 1.0]])
    points = jax.random.normal(jax.random.PRNGKey(0), (500, 2))
    overall, per_output = sampled_lipschitz_lower_bound(lambda x: x @ a.T, points, jax.random.PRNGKey(1), 5_000)
    assert 2.9 < float(overall) <= 3.0 + 1e-9
    assert float(per_output[0]) <= 3.0 + 1e-9 and float(per_output[1]) <= 1.0 + 1e-9
    assert float(jacobian_spectral_norm(lambda x: a @ x, points[0], jax.random.PRNGKey(2))) == pytest.approx(3.0)


def test_modulus_of_continuity_of_a_step_function():
    step = lambda x: jnp.where(x[:, :1] > 0, 1.0, 0.0)  # piecewise constant: zero Jacobian a.e.
    points = jnp.linspace(-1, 1, 101)[:, None]
    omega = modulus_of_continuity_lower_bound(step, points, [1e-3, 0.5], jax.random.PRNGKey(0), n_directions=4)
    assert float(omega[0]) == 1.0 and float(omega[1]) == 1.0  # a jump of 1 within any radius
    smooth = modulus_of_continuity_lower_bound(lambda x: 2 * x, points, [0.1], jax.random.PRNGKey(0))
    assert float(smooth[0]) == pytest.approx(0.2, rel=1e-5)


def test_non_expansive_share_is_a_ratio_of_rows():
    u = jnp.ones((4, 3))
    y = jnp.array([[0.5] * 3, [1.0] * 3, [2.0] * 3, [0.0] * 3])
    assert float(non_expansive_share(u, y)) == 0.75


def _gain(params, history, state):
    """The modified channel at T = 0 with the wave-impedance term scaled by (1 − g):
    P = M1·N1 − M2·N2 = (1 − g)·b·M1², passive for g ≤ 1 and active for g > 1."""
    m1, n2 = history[-1, 0], history[-1, 1]
    return (1 - params["g"]) * params["b"] * m1 + n2, m1, state


def test_integral_passivity_says_passive_for_modified_wave_and_not_for_gain_above_one():
    n = 4_000
    t = jnp.arange(n) * 1e-3
    force = jax.vmap(lambda k: forces.random_mixture(k, t, 50.0))(jax.random.split(jax.random.PRNGKey(0), 4))
    drive = make_drive(jax.random.PRNGKey(1), force, 1e-3, delay=0.2)
    records, status = simulate(paper_params(), drive, SimConfig(n_steps=n, max_delay=0.5, dtype="float64"))
    report = integral_passivity(records["E"], status, tolerance=1e-9)
    assert float(report["share_passive"]) == 1.0
    drive0 = make_drive(jax.random.PRNGKey(1), force, 1e-3, delay=0.0)
    config = SimConfig(n_steps=n, max_delay=0.5, dtype="float64")
    run = lambda g: simulate(paper_params(), drive0, config, WindowChannel({"b": 62.1208, "g": g}, (), _gain, 1))
    passive = integral_passivity(run(0.5)[0]["E"], tolerance=1e-9)
    active_records, active_status = run(1.5)
    active = integral_passivity(active_records["E"], active_status, tolerance=1e-9)
    assert float(passive["share_passive"]) == 1.0
    assert float(active["share_passive"]) < 1.0 and float(active["min_energy"].min()) < 0


def test_error_sources_put_the_wave_channels_error_on_the_noise_at_m1():
    """The training disturbance taken apart on the same draws: a noise scale per port changes only
    that port's column, and for the modified wave channel the noise on M1 is the whole error."""
    from teleop_jax import registry
    from teleop_jax.data.config import preset
    from teleop_jax.evaluate import Condition, Setup, build_drive, evaluate
    from teleop_jax.verify.closed_loop import error_source_conditions

    with pytest.raises(ValueError, match="noise_ports"):
        Condition(delay=0.1, noise_ports=(1.0, -1.0))
    cfg = preset("paper")
    setup = Setup(duration=1.0, dt=cfg.dt, jitter_sample_time=cfg.jitter_sample_time,
                  noise_sample_time=cfg.noise_sample_time, seed=3)
    conditions = {c.name: c for c in error_source_conditions(cfg)}
    force = 100.0 * jnp.sin(jnp.arange(4)[:, None] + jnp.arange(setup.n_steps)[None] * cfg.dt * 3.0)
    whole, m1_only = (build_drive(force, [conditions[name]], setup).noise.values
                      for name in ("training disturbance", "training disturbance, noise on M1 only"))
    assert np.array_equal(np.asarray(whole[..., 0]), np.asarray(m1_only[..., 0]))
    assert np.all(np.asarray(m1_only[..., 1]) == 0) and np.any(np.asarray(whole[..., 1]) != 0)

    rows = evaluate({"wave": registry.make("modified-wave")}, list(conditions.values()), force, paper_params(), setup)
    rms = {c: r["position_rms_m"] for c, r in zip(conditions, rows)}
    assert rms["training disturbance"] > 2 * rms["jitter only"]
    assert rms["training disturbance, noise on M1 only"] == pytest.approx(rms["training disturbance"], rel=0.05)
    assert rms["training disturbance, noise on N2 only"] == pytest.approx(rms["jitter only"], rel=0.05)

    # in contact: the same draws, every condition's plant with K_e (the error a channel has there
    # without any disturbance is the ideal network's row)
    contact = error_source_conditions(cfg, 0.19)
    assert [c.name for c in contact] == [name + ", contact" for name in conditions]
    free = list(conditions.values())
    assert all(c.env_stiffness == 0.19 and dataclasses.replace(c, env_stiffness=0.0, name=f.name) == f
               for c, f in zip(contact, free))
    with pytest.raises(UserError, match="env_stiffness"):
        error_source_conditions(cfg, -1.0)


def test_evaluate_steps_a_delay_line_channel_in_groups_and_gets_the_whole_batchs_summary(monkeypatch):
    from teleop_jax import registry
    from teleop_jax.evaluate import Condition, Setup, evaluate
    from teleop_jax.sim.channels import DelayLineChannel

    setup = Setup(duration=0.2, jitter_sample_time=0.05)
    conditions = [Condition(delay=0.05, jitter_variance=1e-4, noise_power=1.0), Condition(delay=0.1)]
    force = 50.0 * jnp.sin(jnp.arange(80)[:, None] * 0.1 + jnp.arange(setup.n_steps)[None] * 6e-3)
    channel = registry.make("modified-wave")
    assert channel.group == 128 and registry.make("wave+pc").group == 128      # 160 rollouts: two groups
    grouped = evaluate({"wave": channel}, conditions, force, paper_params(), setup)
    monkeypatch.setattr(DelayLineChannel, "group", 0)
    whole = evaluate({"wave": channel}, conditions, force, paper_params(), setup)
    for a, b in zip(grouped, whole):
        for key in ("position_rms_m", "force_rms_N", "min_energy_J"):
            assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-9), key


def test_the_tracking_figure_marks_diverged_and_not_passive_rollouts(tmp_path, monkeypatch):
    """On both panels, a log axis included (where x = 0 is off the axis)."""
    from teleop_jax.plotting import closed_loop as figures

    texts = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path, dpi: texts.extend(
        t.get_text() for ax in fig.axes for t in ax.texts))
    row = dict(position_rms_m=0.5, force_rms_N=40.0, share_diverged=0.0, share_passive=1.0)
    rows = [dict(row, condition="a", channel="wave"),
            dict(row, condition="a", channel="learned+pc", share_passive=0.89, position_rms_m=50.0),
            dict(row, condition="b", channel="learned+pc", share_diverged=0.05)]
    figures.plot_tracking(rows, tmp_path / "tracking.png", title="a title " * 40)
    # each bar carries its number, and the notes where rollouts diverged or were not passive
    notes = sorted(t.split("  ", 1)[1] for t in texts if "  " in t)
    assert notes == sorted(["(89 % passive)"] * 2 + ["(5 % diverged)"] * 2)
    assert sorted(t.split("  ")[0] for t in texts if t) == sorted(["0.5", "50", "0.5", "40", "40", "40"])


def test_the_slave_travel_the_force_target_needs_reaches_it_exactly():
    """Scaling a contact's slave travel to `slave_travel_needed` (F_e = K_e·x_s, the alignment
    unchanged by a scale) gives force tracking RMS equal to the target; a target below what any
    travel at that alignment reaches is inf."""
    from teleop_jax.verify.closed_loop import contact_row, slave_travel_needed

    rng = np.random.default_rng(0)
    stiffness, t = 0.19, np.linspace(0.0, 20.0, 4001)
    F_h = 50.0 * np.sin(t)[None] + rng.normal(0.0, 5.0, (3, t.size))
    x_s = -(20.0 * np.sin(t - 0.8)[None] + rng.normal(0.0, 1.0, (3, t.size)))   # lagging: alignment < 1
    x_m = 0.5 * x_s
    records = dict(x_m=x_m, x_s=x_s, F_h=F_h, F_e=stiffness * x_s, E=np.zeros_like(x_s))
    status = np.array([-1, -1, 7])                            # the third rollout diverged: left out
    row = contact_row(records, status)
    assert row["share_diverged"] == pytest.approx(1 / 3)
    assert row["position_rms_m"] == pytest.approx(0.5 * row["x_s_rms_m"])
    assert -1.0 < row["alignment"] < 0.0                     # x_s pushes against F_h here
    records = dict(records, x_s=-x_s, x_m=-x_m, F_e=-stiffness * x_s)
    row = contact_row(records, status)
    assert 0.0 < row["alignment"] < 1.0
    target = 0.99 * row["force_rms_N"]
    needed = slave_travel_needed(row, target, stiffness)
    force_at = lambda travel: contact_row(dict(records, x_s=records["x_s"] * travel / row["x_s_rms_m"],
                                               F_e=records["F_e"] * travel / row["x_s_rms_m"]), status)["force_rms_N"]
    assert force_at(needed) == pytest.approx(target, rel=1e-9)
    assert force_at(0.99 * needed) > target                  # the least such travel, not the far root
    assert slave_travel_needed(row, 0.5 * row["F_h_rms_N"], stiffness) == np.inf   # beyond c|F_h|'s reach


def test_the_contact_tradeoff_figure_shades_the_target_regions(tmp_path, monkeypatch):
    from teleop_jax.plotting import closed_loop as figures

    labels = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path, dpi: labels.extend(
        t.get_text() for legend in fig.legends for t in legend.get_texts()))
    row = dict(position_rms_m=3.3, force_rms_N=50.1, x_m_rms_m=0.9, x_s_rms_m=3.7)
    rows = [dict(row, channel="wave"),
            dict(row, channel="learned", position_rms_m=1.5, force_rms_N=50.3, x_s_rms_m=1.9)]
    target = dict(position_rms_m=1.65, force_rms_N=50.1, x_s_rms_m=3.6, x_m_rms_m=1.95, alignment=0.53)
    figures.plot_contact_tradeoff(rows, target, tmp_path / "tradeoff.png", title="contact")
    assert labels[:2] == ["wave", "learned"] and "both targets possible only here" in labels
    labels.clear()
    figures.plot_contact_tradeoff(rows, dict(target, x_s_rms_m=np.inf, x_m_rms_m=np.inf), tmp_path / "t.png")
    assert "both targets possible only here" not in labels and "force target" in labels


def test_only_the_contact_with_the_operators_impedance_lets_the_channel_move_f_h():
    """verify's two contact conditions: with the rigid-free operator F_h is the commanded force
    whatever the channel; with the operator's impedance it depends on the channel."""
    from teleop_jax import registry
    from teleop_jax.data.config import preset
    from teleop_jax.evaluate import records_of
    from teleop_jax.verify.closed_loop import CONTACT_STIFFNESS, OPERATOR, default_conditions, held_out_rollouts

    cfg = preset("paper")
    _, extra = default_conditions(cfg)
    rigid, held = (next(c for c in extra if c.name == name)
                   for name in ("training disturbance, contact", "contact, operator impedance"))
    assert held.env_stiffness == rigid.env_stiffness == CONTACT_STIFFNESS
    assert dataclasses.replace(held, name=rigid.name, **{k: 0.0 for k in OPERATOR}) == rigid
    assert {k: getattr(held, k) for k in OPERATOR} == OPERATOR
    setup, force = held_out_rollouts(cfg, 2, 0.5)
    channels = {name: registry.make(name) for name in ("modified-wave", "wave")}
    f_h = {c.name: {name: records[0]["F_h"] for name, records in
                    records_of(channels, c, force, paper_params(), setup, [0, 1], record=("F_h",)).items()}
           for c in (rigid, held)}
    assert np.array_equal(f_h[rigid.name]["wave"], f_h[rigid.name]["modified-wave"])
    assert np.array_equal(f_h[rigid.name]["wave"], np.asarray(force, np.float32))
    assert np.max(np.abs(f_h[held.name]["wave"] - f_h[held.name]["modified-wave"])) > 1e-3


def test_the_stiff_contact_runs_on_the_designed_gains_where_the_papers_diverge():
    """verify's stiff contact replaces the loop's gains by the design's: the modified wave channel
    stays healthy there, and the same condition with the paper's gains diverges. A gain that is not
    a loop parameter, or one that is the plant's own, is refused."""
    from pathlib import Path

    from teleop_jax import registry
    from teleop_jax.data.config import load_config, preset
    from teleop_jax.evaluate import Condition, evaluate
    from teleop_jax.sim.params import DESIGNED_GAINS
    from teleop_jax.verify.closed_loop import STIFF_CONTACT, default_conditions, held_out_rollouts

    cfg = preset("paper")
    stiff = next(c for c in default_conditions(cfg)[1] if c.gains)
    rigid_free = {"operator_damping": 0.0, "operator_stiffness": 0.0}
    assert dict(stiff.gains) == DESIGNED_GAINS and stiff.plant() == {**STIFF_CONTACT, **DESIGNED_GAINS, **rigid_free}
    paper = dataclasses.replace(stiff, gains=(), name="paper gains")
    setup, force = held_out_rollouts(cfg, 2, 2.0)
    rows = {r["name"]: r for r in evaluate({"modified-wave": registry.make("modified-wave")}, [stiff, paper], force,
                                           paper_params(), setup)}
    assert rows[stiff.name]["share_diverged"] == 0.0 and np.isfinite(rows[stiff.name]["position_rms_m"])
    assert rows["paper gains"]["share_diverged"] == 1.0
    for gains in ({"no_such_gain": 1.0}, {"env_stiffness": 1.0}, {"b": float("nan")}):
        with pytest.raises(ValueError, match="gains"):
            Condition(delay=0.1, gains=tuple(gains.items()))
    # the dataset config for training a channel on that loop is that very loop
    designed = load_config(Path(__file__).parents[1] / "configs" / "data-designed-contact.toml")
    assert dict(designed.params) == {**DESIGNED_GAINS, **STIFF_CONTACT}
    assert (designed.delay, designed.jitter_variance, designed.noise_power) == (cfg.delay, cfg.jitter_variance,
                                                                                 cfg.noise_power)
