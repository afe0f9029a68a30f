"""`teleop-jax simulate` and `teleop-jax demo` end to end on tiny inputs, and every bad input."""

import subprocess
import sys
import warnings

import numpy as np
import pytest

from teleop_jax.cli import main
from teleop_jax.sim import SIGNALS

SHORT = ["--duration", "0.5", "--max-delay", "0.5"]


def run_cli(args, capsys):
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_simulate_writes_exactly_the_named_arrays(tmp_path, capsys):
    out = tmp_path / "roll.npz"
    plot = tmp_path / "roll.png"
    code, stdout, _ = run_cli(["simulate", *SHORT, "--force", "random-mixture:amplitude=50", "--batch", "3",
                               "--delay-jitter", "0.001,0.1", "--noise", "1,0.1,in_loop", "--seed", "4",
                               "--out", str(out), "--plot", str(plot)], capsys)
    assert code == 0 and "ok" in stdout
    data = np.load(out)
    assert set(data.files) == set(SIGNALS) | {"status"}
    assert data["x_m"].shape == (3, 500) and data["t"].shape == (500,) and data["status"].tolist() == [-1, -1, -1]
    assert data["x_m"].dtype == np.float32
    assert np.isfinite(data["E"]).all() and plot.stat().st_size > 10_000


def test_simulate_from_files_and_x64(tmp_path, capsys):
    force = np.where(np.arange(400) > 100, 1.0, 0.0)
    np.savetxt(tmp_path / "force.csv", force[None], delimiter=",")
    delay = np.linspace(0.05, 0.15, 400)
    np.save(tmp_path / "delay.npy", np.stack([delay, delay[::-1]]))
    out = tmp_path / "r.npz"
    code, _, err = run_cli(["simulate", "--force", str(tmp_path / "force.csv"), "--batch", "2", "--delay",
                            str(tmp_path / "delay.npy"), "--record", "t,x_s,T_f", "--decimate", "4", "--x64",
                            "--out", str(out)], capsys)
    assert code == 0, err
    data = np.load(out)
    assert set(data.files) == {"t", "x_s", "T_f", "status"} and data["x_s"].shape == (2, 100)
    assert data["x_s"].dtype == np.float64
    np.testing.assert_allclose(data["T_f"][1], delay[::-1][::4])


@pytest.mark.parametrize("args, message", [
    (["--channel", "telepathy"], "unknown channel"),
    (["--dt", "0"], "--dt must be > 0"),
    (["--dt=-1e-3"], "--dt must be > 0"),
    (["--dt", "5"], "far too coarse"),
    (["--max-delay=-1"], "--max-delay must be a delay-line capacity > 0 s, got -1"),
    (["--decimate", "7"], "--decimate 7 must divide the number of steps 200"),
    (["--delay", "3.0"], "beyond the delay buffer"),
    (["--delay=-0.1"], "--delay must be"),
    (["--noise=-1"], "--noise"),
    (["--noise", "1,0.1,sideways"], "unknown noise_mode"),
    (["--force", "square:amplitude=1"], "unknown force kind"),
    (["--set", "b=nan"], "must be finite"),
    (["--set", "gain=2"], "unknown parameter"),
    (["--preset", "nowhere.toml"], "unknown preset"),
    (["--record", "x_m,speed"], "unknown signal"),
    (["--set", "env_stiffness=0.5", "--duration", "20"], "diverged"),
])
def test_bad_input_is_one_line_and_nonzero(args, message, capsys):
    base = ["simulate", "--duration", "0.2", "--max-delay", "2"] if "--max-delay=-1" not in args else \
        ["simulate", "--duration", "0.2"]
    code, _, err = run_cli(base + args, capsys)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_bad_files(tmp_path, capsys):
    np.save(tmp_path / "cube.npy", np.zeros((2, 2, 2)))
    nan = np.ones(200)
    nan[17] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    np.save(tmp_path / "short.npy", np.full(50, 0.1))
    (tmp_path / "junk.npy").write_bytes(b"not numpy at all")
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "ragged.csv").write_text("1,2,3\n4,5\n")
    (tmp_path / "words.csv").write_text("1,2,x\n")
    np.savez(tmp_path / "arrays.npz", force=np.zeros(200))
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    cases = [
        (["--force", str(tmp_path / "cube.npy")], "expected (N,) or (B, N)"),
        (["--force", str(tmp_path / "nan.npy")], "NaN or inf"),
        (["--force", str(tmp_path / "junk.npy")], "is not a valid .npy file"),
        (["--force", str(tmp_path / "objects.npy")], "holds Python objects"),
        (["--force", str(tmp_path / "empty.csv")], "is empty"),
        (["--force", str(tmp_path / "ragged.csv")], "line 2 has 2 values, the first row has 3"),
        (["--force", str(tmp_path / "words.csv")], "'x' is not a number"),
        (["--force", str(tmp_path / "arrays.npz")], ".npz archives are not read"),
        (["--force", str(tmp_path / "missing.npy")], "does not exist"),
        (["--delay", str(tmp_path / "nan.npy")], "NaN or inf"),
        (["--delay", str(tmp_path / "short.npy")], "has 50 steps"),
    ]
    for args, message in cases:
        with warnings.catch_warnings():
            warnings.simplefilter("error")          # numpy's own warnings must not reach the user
            code, _, err = run_cli(["simulate", "--duration", "0.2", *args], capsys)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (args, err)
        assert "numpy" not in err.lower() or "numpy.save" in err, err


def test_demo_writes_a_run_folder(tmp_path, capsys):
    code, stdout, err = run_cli(["demo", "--out", str(tmp_path / "run"), "--duration", "1", "--stages", "responses"],
                                capsys)
    assert code == 0, err
    assert "[responses/report.md](responses/report.md)" in (tmp_path / "run" / "report.md").read_text()
    report = (tmp_path / "run" / "responses" / "report.md").read_text()
    for label in ("step", "sine", "chirp", "spline"):
        assert (tmp_path / "run" / "responses" / f"{label}.png").stat().st_size > 10_000
        assert f"![{label}]({label}.png)" in report


def test_simulate_does_not_replace_an_existing_output(tmp_path, capsys):
    out = tmp_path / "r.npz"
    out.write_bytes(b"mine")
    code, _, err = run_cli(["simulate", "--duration", "0.05", "--out", str(out)], capsys)
    assert code == 2 and "--overwrite" in err and out.read_bytes() == b"mine"
    code, _, err = run_cli(["simulate", "--duration", "0.05", "--out", str(out), "--overwrite"], capsys)
    assert code == 0, err
    assert np.load(out)["x_m"].shape == (50,)


def test_coarse_dt_warns_and_the_summary_has_units(capsys):
    code, out, err = run_cli(["simulate", "--duration", "1", "--dt", "0.02"], capsys)
    assert code == 0 and "warning: --dt 0.02 s is coarse" in err
    assert "final mean x_m = " in out and " m," in out and out.strip().endswith(" J")


def test_console_script_runs():
    result = subprocess.run([sys.executable, "-m", "teleop_jax", "simulate", "--duration", "0.05", "--channel", "wave"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "ok" in result.stdout
