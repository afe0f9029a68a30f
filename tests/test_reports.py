"""What a person reads (issue 37): report numbers that say something, and words that say what they
are. Built from small hand-made inputs: nothing trains or compiles."""

import numpy as np


def test_min_energy_counts_e_of_zero():
    """E is recorded after each step; a passive rollout's minimum over the records is its first
    step's absorbed energy (the same for every input under one noise draw). With E(0) = 0 it is 0;
    a rollout that generated energy keeps its negative minimum."""
    from teleop_jax.evaluate import summarise
    from teleop_jax.sim.loop import Tally

    tally = Tally(steps=np.array([10, 10, 10]), position_sq=np.ones(3), force_sq=np.ones(3),
                  min_energy=np.array([1.05, 1.05, -0.5]), max_energy=np.array([3.0, 2.0, 1.0]),
                  final_energy=np.array([3.0, 2.0, 1.0]))
    s = summarise(tally, np.array([-1, -1, -1]))
    assert s["min_energy_J"] == -0.5 and s["median_min_energy_J"] == 0.0
    assert s["share_passive"] == 2 / 3                       # the verdict is as before


def _causal_result(kick_fraction: float) -> dict:
    entry = {"rmse": 0.5, "mae": 0.4, "r2": 0.7}
    metric = {u: {"N1": entry, "M2": entry} for u in ("standardised", "physical")}
    breakdown = {o: {c: {"fraction": f, "models": {"stack": {"r2": 0.7, "error_share": 0.1, "r2_as_other_steps": 0.8}}}
                     for c, f in (("late", 0.1), ("noise_kick", kick_fraction))} for o in ("N1", "M2")}
    return {"preset": "tiny", "train_s": 1.0,
            "dataset": {"path": "d.h5", "content_hash": "0" * 16, "window": 20, "stride": 5},
            "sides": {"master": {"combination": "select", "choice": "linear"},
                      "slave": {"combination": "select", "choice": "linear"}},
            "test": {"n_steps": 100, "inference_s": 0.25, "error_breakdown": breakdown,
                     "metrics": {n: metric for n in ("stack", "linear", "local", "analytic", "wave")}}}


def test_metrics_md_says_when_the_kicks_are_not_sampled_and_what_the_local_row_is():
    from teleop_jax.learned.run import markdown

    md = markdown(_causal_result(0.0))
    assert "noise_kick covers 0 % of the scored steps" in md and "at stride 5" in md and "optimistic" in md
    assert "is a diagnostic, not a channel" in md
    assert "noise_kick covers 0 %" not in markdown(_causal_result(0.03))


def test_table3_shows_the_causal_channels_inference_time():
    from teleop_jax.publish import table3

    md, tex = table3({"prophet_lstm": 1.0, "lstm_kmeans_rf": 2.0, "cnn_lstm": 3.0, "total": 9.0},
                     {"stack": 0.123456}, "causal")
    total = next(line for line in md.splitlines() if line.startswith("| Total"))
    assert "0.1235" in total and "streaming" in total


def test_design_report_defines_its_columns():
    from teleop_jax.commands.design import COLUMNS

    text = " ".join(COLUMNS)
    for key in ("objective", "loss", "position_nmse", "force_nmse", "impedance", "steady_state", "diverged",
                "passivity_margin", "decay_rate", "decay_margin", "steady_state_margin", "bound_margin"):
        assert f"**{key}**" in text, key
