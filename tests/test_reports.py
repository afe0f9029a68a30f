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


def _captured(monkeypatch, module):
    """The figure a plotting function saves (kept open), instead of a file."""
    figures = []
    monkeypatch.setattr(module, "save_figure", lambda fig, path, **kw: figures.append(fig))
    monkeypatch.setattr(module.plt, "close", lambda fig=None: None)
    return figures


def test_few_symlog_ticks_over_forty_decades():
    import matplotlib.pyplot as plt

    from teleop_jax.plotting.ticks import few_symlog_ticks

    fig, ax = plt.subplots()
    ax.plot([0, 1], [-1e30, 1e10])
    ax.set_yscale("symlog", linthresh=1e-3)
    few_symlog_ticks(ax, 1e-3)
    ticks = ax.get_yticks()
    assert 0.0 in ticks and len(ticks) <= 9
    assert min(abs(t) for t in ticks if t) >= 1e-1                 # none on top of the 0
    plt.close(fig)


def test_worst_rollout_rows_are_scaled_by_the_healthy_channels(monkeypatch):
    from teleop_jax.plotting import closed_loop

    figures = _captured(monkeypatch, closed_loop)
    t = np.linspace(0, 1, 101)
    healthy = dict(t=t, x_m=0.01 * np.sin(t), x_s=np.zeros_like(t), F_h=np.sin(t), F_e=0.5 * np.sin(t),
                   N1=np.cos(t), E=t)
    blown = dict(healthy, x_s=-np.exp(30 * t), E=-np.exp(30 * t))
    closed_loop.plot_rollout_per_channel({"records": {"learned": (blown, 90), "modified-wave": (healthy, -1)}},
                                         "x.png", title="stiff contact, gains " + " ".join(f"c{i}=1.234" for i in
                                                                                          range(40)))
    fig = figures[0]
    axes = np.asarray(fig.axes).reshape(3, 2)
    assert axes[0, 1].get_ylim()[1] < 0.1                          # not flattened by the diverged column
    assert "own y scale" in axes[0, 0].get_title()
    title = fig._suptitle.get_text()
    assert max(len(line) for line in title.splitlines()) <= 14 * 3.2 * 2


def test_tracking_bars_carry_their_numbers(monkeypatch):
    from teleop_jax.plotting import closed_loop

    figures = _captured(monkeypatch, closed_loop)
    rows = [dict(condition="free", channel=c, position_rms_m=v, force_rms_N=2 * v, share_diverged=d,
                 share_passive=1.0) for c, v, d in (("learned", 0.0123, 0.25), ("modified-wave", 0.0456, 0.0))]
    closed_loop.plot_tracking(rows, "x.png")
    texts = [t.get_text() for ax in figures[0].axes for t in ax.texts]
    assert "0.0123  (25 % diverged)" in texts and "0.0456" in texts and "0.0912" in texts


def test_finetune_figure_is_a_grid_with_whole_iterations(tmp_path):
    from PIL import Image

    from teleop_jax.plotting.finetune import plot_history

    terms = lambda f: {"loss": f, "position": 0.6 * f, "force": 0.3 * f, "passivity": 0.01 * f}  # noqa: E731
    history = [{"iteration": i, "held_out": terms(1 - 0.1 * i), "residual_gain": {"master": 1.0, "slave": 1.0},
                **({"train": terms(1 - 0.1 * i)} if i else {})} for i in range(3)]
    plot_history(history, 2, tmp_path / "f.png")
    width, height = Image.open(tmp_path / "f.png").size
    assert width / height < 2                                     # not a 2200 x 484 strip


def test_design_progress_says_diverged_not_nan():
    from teleop_jax.design.problem import objective_text

    assert objective_text(float("nan")).strip() == "diverged" and objective_text(0.52151).strip() == "0.52151"
