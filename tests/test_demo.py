"""`teleop-jax demo`: the pipeline stages on tiny settings, their files, numbers and resume."""

import json
import math

from teleop_jax.cli import main

TINY_SWEEP = """[sweep]
channels = ["modified-wave", "modified-wave+pc"]
delays = [0.1]
jitter_variances = [0.001]
noise_powers = [1.0]
env_stiffness = [0.0]
n_inputs = 2
force = "random-mixture:amplitude=100"
duration = 1.0
dt = 0.001
"""

STAGES = "data,tune,train,sweep"


def _demo(out, sweep):
    return main(["demo", "--out", str(out), "--stages", STAGES, "--learn-preset", "tiny", "--tune-trials", "1",
                 "--data-set", "duration=1.0", "--data-set", "window=20", "--data-set", "stride=10",
                 "--sweep-config", str(sweep)])


def test_demo_pipeline_writes_linked_reports_and_resumes(tmp_path, capsys):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(TINY_SWEEP)
    out = tmp_path / "demo"
    assert _demo(out, sweep) == 0
    report = (out / "report.md").read_text()
    for link in ("tune/best.json", "run/metrics.md", "sweep/sweep.md"):
        assert f"]({link})" in report and (out / link).is_file(), link
    assert (out / "data" / "small.h5").is_file()
    # the trained run used the tuned parameters, and its numbers are finite
    manifest = json.loads((out / "run" / "manifest.json").read_text())
    best = json.loads((out / "tune" / "best.json").read_text())
    assert manifest["extra"]["run"]["overrides"]["cnn_lstm"] == best["params"]["cnn_lstm"]
    metrics = json.loads((out / "run" / "metrics.json").read_text())["test"]["metrics"]
    assert all(math.isfinite(metrics[m]["standardised"][o]["rmse"]) for m in ("stack", "wave_baseline") for o in ("N1", "M2"))
    rows = json.loads((out / "sweep" / "sweep.json").read_text())["rows"]
    assert {r["channel"] for r in rows} == {"modified-wave", "modified-wave+pc"}
    stages = json.loads((out / "demo.json").read_text())["stages_s"]
    assert set(stages) == set(STAGES.split(","))

    # a rerun keeps the finished stages: the run folder is not rewritten
    stamp = (out / "run" / "metrics.json").stat().st_mtime_ns
    capsys.readouterr()
    assert _demo(out, sweep) == 0
    assert (out / "run" / "metrics.json").stat().st_mtime_ns == stamp
    assert "teleop-jax train" not in capsys.readouterr().out


def test_demo_rejects_unknown_stages(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--stages", "data,nope"]) == 2
    assert "nope" in capsys.readouterr().err
