"""`teleop-jax sweep` on a tiny grid: files, numbers consistent with the JSON, resume, bad configs."""

import json

import pytest

from teleop_jax.cli import main

TINY = """
[sweep]
channels = ["modified-wave", "wave+pc"]
delays = [0.0, 0.1]
jitter_variances = [0.001]
noise_powers = [0.0, 1.0]
n_inputs = 2
force = "random-mixture:amplitude=50"
duration = 0.4
dt = 0.001
jitter_sample_time = 0.1
"""


def test_sweep_writes_consistent_results_and_resumes(tmp_path, capsys):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "sweep"
    assert main(["sweep", str(config), "--out", str(out)]) == 0
    result = json.loads((out / "sweep.json").read_text())
    rows = result["rows"]
    assert len(rows) == 2 * 2 * 1 * 2
    modified = [r for r in rows if r["channel"] == "modified-wave" and r["jitter_variance"] == 0.001]
    assert all(r["share_diverged"] == 0.0 for r in rows)
    assert all(r["position_rms_m"] > 0 for r in modified)
    table = (out / "sweep.md").read_text()
    for r in rows:
        assert f"| {r['channel']} | 0 | {r['delay']:g} |" in table and f"{r['position_rms_m']:.4g}" in table
    assert (out / "sweep.png").stat().st_size > 10_000
    capsys.readouterr()

    # A killed run: one group finished, the other's file is corrupt. The rerun keeps the first.
    (out / "groups" / "wave+pc__Ke0.json").write_text("{ half a fi")
    (out / "sweep.json").unlink()
    assert main(["sweep", str(config), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "modified-wave, K_e=0: done earlier, kept" in printed and "wave+pc, K_e=0: 8 rollouts" in printed
    assert json.loads((out / "sweep.json").read_text())["rows"] == rows

    # Another config into the same folder: refused before any work, the earlier results kept.
    before = (out / "sweep.json").read_bytes()
    config.write_text(TINY.replace("n_inputs = 2", "n_inputs = 3"))
    assert main(["sweep", str(config), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "another config" in err and "--fresh" in err and len(err.strip().splitlines()) == 1
    assert (out / "sweep.json").read_bytes() == before
    # --fresh replaces them; a rerun of the new config then resumes it (a group of the old config
    # that the new one does not run stays aside and stops nothing)
    config.write_text(TINY.replace('channels = ["modified-wave", "wave+pc"]', 'channels = ["modified-wave"]'))
    assert main(["sweep", str(config), "--out", str(out), "--fresh"]) == 0
    assert main(["sweep", str(config), "--out", str(out)]) == 0
    assert "done earlier, kept" in capsys.readouterr().out


@pytest.mark.parametrize("line, message", [
    ('channels = ["telepathy"]', "unknown channel"),
    ("noise_powers = [-1.0]", "noise_powers must be"),
    ("colour = 3", "unknown key"),
    ("loss = [0.1]", "packet_period 0 (the interpolated lines) takes loss 0 and burst 0 only"),
    ("packet_period = [10]\nloss = [1.5]", "sweep: loss rate must be in [0, 1), got 1.5"),
    ("packet_period = [-2]", "sweep: packet_period must be a whole number of steps >= 0"),
])
def test_bad_sweep_config_is_rejected_before_work(tmp_path, capsys, line, message):
    config = tmp_path / "bad.toml"
    config.write_text("[sweep]\n" + line + "\n")
    assert main(["sweep", str(config), "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_sweep_over_packet_networks_has_a_row_per_network(tmp_path):
    """The network axes: period 0 gives the interpolated lines once (its losses skipped), every
    period >= 1 every loss rate × burst length (loss 0 once, without bursts); each row says its network, the table and the figure
    too. A lossless packet line of period 1 at a whole-step delay scores as the interpolated line."""
    config = tmp_path / "net.toml"
    config.write_text(TINY.replace('channels = ["modified-wave", "wave+pc"]', 'channels = ["modified-wave"]')
                      .replace("noise_powers = [0.0, 1.0]", "noise_powers = [0.0]")
                      .replace("jitter_variances = [0.001]", "jitter_variances = [0.0]")
                      .replace("delays = [0.0, 0.1]", "delays = [0.1]")
                      + "packet_period = [0, 1, 10]\nloss = [0.0, 0.3]\nburst = [0.0, 5.0]\n")
    out = tmp_path / "sweep"
    assert main(["sweep", str(config), "--out", str(out)]) == 0
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    grid = [(r["packet_period"], r["loss"], r["burst"]) for r in rows]
    assert grid == [(0, 0.0, 0.0)] + [(p, loss, burst) for p in (1, 10) for loss, burst in ((0.0, 0.0), (0.3, 0.0),
                                                                                           (0.3, 5.0))]
    lines, lossless = rows[0], rows[1]
    assert lossless["position_rms_m"] == pytest.approx(lines["position_rms_m"], rel=1e-5)
    lossy = [r for r in rows if r["loss"] > 0]
    assert all(r["position_rms_m"] != pytest.approx(lines["position_rms_m"], rel=1e-4) for r in lossy)
    table = (out / "sweep.md").read_text()
    assert "| lines |" in table and "| 10/0.3/5 |" in table
    assert (out / "sweep.png").stat().st_size > 10_000
