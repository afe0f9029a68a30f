"""The held-noise observer (`sim.observer`): what it removes, what it leaves, and that it keeps a
channel causal and, inside the passivity controller, passive."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import registry
from teleop_jax.errors import UserError
from teleop_jax.signals import make_drive
from teleop_jax.sim import DelayLineChannel, PassivityControlled, SimConfig, modified_wave, paper_params, simulate
from teleop_jax.sim.observer import HeldNoiseObserver, behind_observer, observed_wave
from teleop_jax.verify.closed_loop import OBSERVED, compared_channels

from test_channels import assert_network_causal

DT = 1e-3
N = 3_000


def _smooth_forces(batch=2):
    """Sines that start from rest (F(0) = 0): nothing jumps at the noise's sample instants."""
    t = jnp.arange(N) * DT
    return jnp.stack([40.0 * jnp.sin(2 * jnp.pi * f * t) for f in (0.3, 0.7)][:batch])


def _run(channel, noise_power, delay=0.1, jitter=0.0, record=("x_m", "x_s", "N1", "M2", "E")):
    drive = make_drive(jax.random.PRNGKey(7), _smooth_forces(), DT, delay=delay, jitter_variance=jitter,
                       jitter_sample_time=0.5, noise_power=noise_power, full_tables=True)
    config = SimConfig(n_steps=N, max_delay=0.5, dtype="float64", record=record)
    records, status = simulate(paper_params(), drive, config, channel)
    assert (np.asarray(status) == -1).all()
    return {k: np.asarray(v) for k, v in records.items()}


REJECTING = HeldNoiseObserver(DelayLineChannel(modified_wave))     # τ = 0: passes no noise


@pytest.fixture(scope="module")
def runs():
    observed = REJECTING
    wave = registry.make("modified-wave")
    return {"clean wave": _run(wave, 0.0), "noisy wave": _run(wave, 1.0), "noisy observed": _run(observed, 1.0),
            "clean observed": _run(observed, 0.0)}


def test_the_observer_takes_the_held_noise_out_of_the_loop(runs):
    """Under the paper's noise on both ports, the rejecting channel moves the devices as the plain
    law does without noise; under the same noise the plain law's master is far off (it moves to
    cancel b·n, so the noise shows in x_m more than in x_s)."""
    clean = runs["clean wave"]
    scale = np.abs(clean["x_m"]).max()
    assert np.abs(runs["noisy wave"]["x_m"] - clean["x_m"]).max() > 0.1 * scale
    for name in ("x_m", "x_s"):
        error = np.abs(runs["noisy observed"][name] - clean[name]).max()
        assert error < 1e-3 * scale, (name, error, scale)


def test_without_noise_the_observer_changes_only_by_its_extrapolation(runs):
    """At each sample instant the clean port is extrapolated; on a smooth signal that is off by
    the curvature, a few 1e-5 of the motion here."""
    scale = np.abs(runs["clean wave"]["x_m"]).max()
    for name in ("x_m", "x_s"):
        error = np.abs(runs["clean observed"][name] - runs["clean wave"][name]).max()
        assert 0 < error < 1e-3 * scale, (name, error, scale)


def test_passing_all_the_noise_is_the_inner_channel():
    inner = DelayLineChannel(modified_wave)
    a = _run(HeldNoiseObserver(inner, pass_time=float("inf")), 1.0, jitter=0.001)
    b = _run(inner, 1.0, jitter=0.001)
    for name in ("x_m", "x_s", "N1", "M2", "E"):
        np.testing.assert_allclose(a[name], b[name], rtol=1e-9, atol=1e-9, err_msg=name)


def test_a_port_passes_all_its_noise_until_its_energy_reserve_is_charged():
    """With an unreachable charge the observer is the inner channel; with a small one the master
    behaves as the inner channel up to the first noise sample instant after its own net input
    energy ∫M1·N1 has reached the charge, and then no longer."""
    inner = DelayLineChannel(modified_wave)
    plain = _run(inner, 1.0, record=("N1", "M1"))
    never = _run(HeldNoiseObserver(inner, charge=float("inf")), 1.0, record=("N1", "M1"))
    np.testing.assert_allclose(never["N1"], plain["N1"], rtol=1e-9, atol=1e-9)
    charge = 5.0
    reserve = np.cumsum(plain["M1"] * plain["N1"], axis=1) * DT         # after step k: the state at k + 1
    hold = 100
    switch = [hold * int(np.ceil((np.argmax(r >= charge) + 1) / hold)) for r in reserve]
    assert all(0 < k < N for k in switch), switch
    charged = _run(HeldNoiseObserver(inner, charge=charge), 1.0, record=("N1", "M1"))
    for b, k in enumerate(switch):
        np.testing.assert_allclose(charged["N1"][b, :k], plain["N1"][b, :k], rtol=1e-9, atol=1e-9)
        assert np.abs(charged["N1"][b, k:] - plain["N1"][b, k:]).max() > 1.0


def test_rejecting_the_noise_gives_up_the_passivity_the_wave_law_had(runs):
    """What the module doc warns: the energy is counted on the noisy ports, and a channel that
    passes no noise no longer draws the noise's energy. Inside the controller E ≥ 0 holds again."""
    assert runs["noisy wave"]["E"].min() >= -1e-9
    assert runs["noisy observed"]["E"].min() < -1e-3
    for channel in (PassivityControlled.around(REJECTING), registry.make("observed-wave+pc")):
        controlled = _run(channel, 1.0, jitter=0.001)
        assert controlled["E"].min() >= -1e-9 * max(1.0, controlled["E"].max())


def test_the_registered_observed_channel_asks_the_controller_for_per_port_budgets():
    controlled = registry.make("observed-wave+pc")
    assert (controlled.master_share, controlled.slave_share) == (1.0, 1.0)
    assert registry.make("modified-wave+pc").master_share == 0.0


@pytest.mark.parametrize("pc", ["", registry.PC_SUFFIX])
def test_the_observed_channel_is_network_causal(pc):
    # k0 off the noise's sample instants (every 100 steps): a jump there is what the observer removes
    assert_network_causal(registry.make("observed-wave" + pc), k0=450)


def test_a_scenario_gives_the_observer_its_noise_clock():
    from teleop_jax.scenario import build_scenario

    scenario = build_scenario(force="step", duration=0.2, channel="observed-wave", noise=(1.0, 0.05))
    assert scenario.channel.sample_time == 0.05 and scenario.channel.hold_steps(1e-3) == 50
    assert build_scenario(force="step", duration=0.2, channel="observed-wave").channel.sample_time == 0.1


def test_the_pass_time_is_chosen_on_other_rollouts_by_position_tracking():
    from teleop_jax.data.config import preset
    from teleop_jax.verify.closed_loop import select_pass_time

    cfg = preset("paper")
    inner = DelayLineChannel(modified_wave)
    chosen = select_pass_time(inner, cfg, paper_params(), taus=(1.0, 0.02, 0.02), rollouts=2, duration=2.0, seed=1)
    rows = chosen["rows"]
    assert [r["pass_time"] for r in rows] == [0.02, 1.0] and chosen["seed"] == 1
    best = min(rows, key=lambda r: r["position_rms_worst_m"])          # the tail decides, not the pooled RMS
    assert chosen["pass_time"] == best["pass_time"]
    assert rows[0]["position_rms_worst_m"] != rows[1]["position_rms_worst_m"]
    assert all(r["share_passive"] == 1.0 for r in rows)            # inside the controller
    from teleop_jax.verify.closed_loop import markdown

    md = "\n".join(markdown({"rows": [], "pc_effect": [], "force_seed": 0, "pass_time_selection": chosen}))
    assert f"| {chosen['pass_time']:g} (chosen) |" in md and "seed 1" in md
    with pytest.raises(UserError, match="pass times must be"):
        select_pass_time(inner, cfg, paper_params(), taus=(-1.0,))


def test_verify_places_its_channels_as_the_deployment_does():
    """`compared_channels` through `in_the_loop`: the compositions verify used to assemble by hand."""
    inner = DelayLineChannel(modified_wave)
    placed = compared_channels(inner, observer_sample_time=0.05, observer_pass_time=0.02)
    observed = behind_observer(inner, pass_time=0.02, sample_time=0.05)
    wave = observed_wave(pass_time=0.02, sample_time=0.05)
    by_hand = {"learned": inner, "learned+pc": PassivityControlled.around(inner), "modified-wave": inner,
               "modified-wave+pc": PassivityControlled.around(inner), OBSERVED: observed,
               OBSERVED + "+pc": PassivityControlled.around(observed), "observed-wave": wave,
               "observed-wave+pc": PassivityControlled.around(wave)}
    assert list(placed) == list(by_hand)
    for name, channel in by_hand.items():
        assert jax.tree.structure(placed[name]) == jax.tree.structure(channel), name
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(placed[name]), jax.tree.leaves(channel)))
