"""`teleop-jax demo` and `teleop-jax paper`: the pipeline stages on tiny settings, their files,
their numbers against the run's own JSON, and resume."""

import json
import math
import shutil

import pytest

from teleop_jax.cli import main
from teleop_jax.pipeline import QUICK_SWEEP

STAGES = "data,tune,train,sweep"


def _demo(out, sweep):
    # the same sizes as `paper --quick`, so that its pipeline finds these stages finished
    return main(["demo", "--out", str(out), "--stages", STAGES, "--learn-preset", "tiny", "--tune-trials", "1",
                 "--data-set", "n_trajectories=8", "--data-set", "duration=1.0", "--data-set", "window=20",
                 "--data-set", "stride=10",
                 "--sweep-config", str(sweep)])


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    sweep = root / "sweep-quick.toml"
    sweep.write_text(QUICK_SWEEP)
    assert _demo(root / "demo", sweep) == 0
    return root / "demo", sweep


def test_demo_writes_linked_reports(demo_dir):
    out, _ = demo_dir
    report = (out / "report.md").read_text()
    for link in ("data/report.md", "tune/best.json", "run/metrics.md", "sweep/sweep.md"):
        assert f"]({link})" in report and (out / link).is_file(), link
    assert (out / "data" / "small.h5").is_file()
    # the trained (network-causal) run used the tuned parameters, and its numbers are finite
    manifest = json.loads((out / "run" / "manifest.json").read_text())
    best = json.loads((out / "tune" / "best.json").read_text())
    assert manifest["recipe"] == "causal" and best["recipe"] == "causal"
    for name in ("cnn_units", "cnn_filters", "window"):
        assert manifest["config"][name] == best["params"]["causal"][name], name
    metrics = json.loads((out / "run" / "metrics.json").read_text())["test"]["metrics"]
    assert all(math.isfinite(metrics[m]["standardised"][o]["rmse"]) for m in ("stack", "wave") for o in ("N1", "M2"))
    rows = json.loads((out / "sweep" / "sweep.json").read_text())["rows"]
    assert {r["channel"] for r in rows} == {"wave", "modified-wave", "modified-wave+pc"}
    assert set(json.loads((out / "demo.json").read_text())["stages_s"]) == set(STAGES.split(","))
    assert not list(out.rglob("*.lock")) and not list(out.rglob(".*.tmp"))   # no debris of the study or writer
    assert "![small_splits](small_splits.png)" in (out / "data" / "report.md").read_text()


def test_demo_rerun_keeps_finished_stages(demo_dir, capsys):
    out, sweep = demo_dir
    stamp = (out / "run" / "metrics.json").stat().st_mtime_ns
    capsys.readouterr()
    assert _demo(out, sweep) == 0
    assert (out / "run" / "metrics.json").stat().st_mtime_ns == stamp
    printed = capsys.readouterr().out
    assert "teleop-jax train" not in printed and "train: finished earlier, kept" in printed


def test_demo_rejects_unknown_stages(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--stages", "data,nope"]) == 2
    assert "nope" in capsys.readouterr().err


def _pct(cell):
    return float(cell.rstrip("%")) / 100


def test_paper_tables_match_the_run(demo_dir, tmp_path):
    out, _ = demo_dir
    paper = tmp_path / "paper"
    assert main(["paper", "--run", str(out / "run"), "--sweep", str(out / "sweep"), "--out", str(paper)]) == 0
    for name in ("table2", "table3", "stability"):
        assert (paper / f"{name}.md").is_file() and r"\begin{tabular}" in (paper / f"{name}.tex").read_text()
    for fig in ("fig_splits", "fig_base_predictions", "fig_meta_predictions", "fig_baseline", "fig_sweep"):
        for ext in ("png", "pdf"):
            assert (paper / f"{fig}.{ext}").stat().st_size > 5_000, (fig, ext)
    # every "ours" number of Table 2 is the run's own standardised metric, x 100
    metrics = json.loads((out / "run" / "metrics.json").read_text())["test"]["metrics"]
    rows = [r.strip("|").split("|") for r in (paper / "table2.md").read_text().splitlines()[2:]]
    ours = {r[0].strip(): [c.strip() for c in r[2:]] for r in rows if r[1].strip() == "ours"}
    z = metrics["stack"]["standardised"]
    assert _pct(ours["Stack (network-causal)"][0]) == pytest.approx(z["N1"]["rmse"], abs=1e-5)
    assert _pct(ours["Stack (network-causal)"][5]) == pytest.approx(z["M2"]["r2"], abs=1e-5)
    assert len(ours) == 7 and all(math.isfinite(_pct(c)) for cells in ours.values() for c in cells)
    assert "paper (its recipe, not causal)" in (paper / "table2.md").read_text()
    readme = (paper / "README.md").read_text()
    assert "lower bound" in readme and "![fig_sweep](fig_sweep.png)" in readme


def test_paper_quick_resumes_a_finished_pipeline(demo_dir, tmp_path):
    out, _ = demo_dir
    paper = tmp_path / "quick"
    shutil.copytree(out, paper / "pipeline")
    assert main(["paper", "--quick", "--out", str(paper)]) == 0      # adds the verify stage, keeps the rest
    body = json.loads((paper / "paper.json").read_text())
    assert body["run"] == str(paper / "pipeline" / "run") and (paper / "table2.md").is_file()
    # the stability table carries the run's own verify.json numbers
    verify = json.loads((paper / "pipeline" / "run" / "verify.json").read_text())["paper_metrics"]
    assert body["stability"]["lipschitz_mean"] == verify["lipschitz_estimate"]["avg"]
    row = next(r for r in (paper / "stability.md").read_text().splitlines() if r.startswith("| Avg. Lipschitz"))
    assert float(row.split("|")[2]) == pytest.approx(verify["lipschitz_estimate"]["avg"], rel=1e-3)
    assert "](fig_verify" in (paper / "README.md").read_text()


def test_paper_rejects_a_missing_run_and_leaves_no_folder(tmp_path, capsys):
    assert main(["paper", "--run", str(tmp_path / "nope"), "--out", str(tmp_path / "p")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_paper_does_not_replace_an_earlier_output(demo_dir, tmp_path, capsys):
    out, _ = demo_dir
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "paper.json").write_text("{}")
    assert main(["paper", "--run", str(out / "run"), "--out", str(tmp_path / "p")]) == 2
    assert "--overwrite" in capsys.readouterr().err and (tmp_path / "p" / "paper.json").read_text() == "{}"


def test_demo_fallback_sweep_is_the_shipped_small_sweep(tmp_path):
    from pathlib import Path

    from teleop_jax.pipeline import SMALL_SWEEP
    from teleop_jax.sweep import load_sweep_config

    (tmp_path / "s.toml").write_text(SMALL_SWEEP)
    shipped = Path(__file__).resolve().parents[1] / "sweeps" / "small.toml"
    assert load_sweep_config(tmp_path / "s.toml") == load_sweep_config(shipped)


def test_sweep_puts_the_learned_channel_beside_the_built_in_ones(demo_dir, tmp_path):
    out, _ = demo_dir
    config = tmp_path / "learned.toml"
    config.write_text(f"""[sweep]
channels = ["modified-wave", "learned", "learned+pc"]
delays = [0.1]
jitter_variances = [0.001]
noise_powers = [1.0]
n_inputs = 2
duration = 0.5
run = "{out / 'run'}"
""")
    assert main(["sweep", str(config), "--out", str(tmp_path / "sweep")]) == 0
    rows = {r["channel"]: r for r in json.loads((tmp_path / "sweep" / "sweep.json").read_text())["rows"]}
    assert set(rows) == {"modified-wave", "learned", "learned+pc"}
    assert rows["modified-wave"]["share_passive"] == 1.0
    for name in ("learned", "learned+pc"):
        assert math.isfinite(rows[name]["position_rms_m"]) or rows[name]["share_diverged"] > 0
    # the controller never leaves the learned channel worse off in energy
    assert rows["learned+pc"]["min_energy_J"] >= rows["learned"]["min_energy_J"] - 1e-9


def test_sweep_learned_channel_needs_a_run(tmp_path, capsys):
    config = tmp_path / "bad.toml"
    config.write_text('[sweep]\nchannels = ["learned"]\n')
    assert main(["sweep", str(config), "--out", str(tmp_path / "s")]) == 2
    assert "needs run" in capsys.readouterr().err
