"""A user's mistake, as a person meets it (issue 37): one line `teleop-jax CMD: error: ...`, exit 2,
refused before any work, no output lost. Every case here is refused before anything compiles."""

import signal

import numpy as np
import pytest

from teleop_jax.cli import main
from teleop_jax.errors import UserError


def _one_line(capsys, command: str) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"teleop-jax {command}: error: "), err
    return lines[0]


@pytest.mark.parametrize("argv, words", [
    (["simulate", "--duration", "1", "--out", "{tmp}/x.png", "--plot", "{tmp}/x.png"], "both name"),
    (["simulate", "--plot", "{tmp}/p.xyz"], "ending in .png / .pdf / .svg"),
    (["simulate", "--out", "{tmp}/r.png"], "ending in .npz"),
    (["simulate", "--out", "/proc/a.npz"], "cannot create a file in /proc"),
    (["simulate", "--channel", "wave", "--run", "{tmp}"], "--run goes with --channel learned"),
    (["simulate", "--seed", "99999999999999999999"], "--seed must be an integer from 0"),
    (["simulate", "--batch", "100000", "--duration", "20"], "GiB of memory"),
    (["simulate", "--delay", "fast"], "neither a number of seconds nor a .npy / .csv file"),
    (["simulate", "--force", "step:amplitude=1e30"], "too large for float32"),
    (["paper", "--run", "{tmp}", "--sweep", "/does/not/exist", "--out", "{tmp}/paper"], "no sweep.json"),
    (["finetune", "{tmp}", "--out", "{tmp}/ft", "--iterations", "0"], "--iterations must be >= 1"),
    (["train", "--data", "{tmp}/d.h5", "--out", "{tmp}/run", "--window", "0"], "--window must be an integer >= 1"),
    (["train", "--data", "{tmp}/d.h5", "--out", "{tmp}/run", "--stride", "-1"], "--stride must be an integer >= 1"),
    (["train", "--data", "{tmp}/d.h5", "--out", "{tmp}/run", "--folds", "1"], "--folds must be an integer >= 2"),
    (["verify", "{tmp}", "--set", "trust=[5, 2]"], "or the word off"),
    (["design", "--out", "{tmp}/file.md"], "exists and is not a folder"),
    (["design", "--out", "{tmp}/d", "--iterations", "0"], "--iterations must be >= 1"),
    (["demo", "--out", "{tmp}/demo", "--tune-trials", "0"], "--tune-trials must be >= 1"),
])
def test_a_mistake_is_one_line_before_any_work(tmp_path, capsys, argv, words):
    (tmp_path / "file.md").write_text("mine\n")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    line = _one_line(capsys, argv[0])
    assert words in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.md"]          # nothing written, nothing lost
    assert (tmp_path / "file.md").read_text() == "mine\n"


@pytest.mark.parametrize("argv", [["simulate", "--batch", "two"], ["simulate", "--bogus"], ["train", "--recipe", "x"]])
def test_argparse_errors_are_one_line(capsys, argv):
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code
    assert code == 2
    line = _one_line(capsys, argv[0])
    assert line.endswith(f"(see teleop-jax {argv[0]} --help)")


def test_sigterm_unwinds_like_ctrl_c(monkeypatch, capsys):
    """SIGTERM raises, so that `finally` blocks and atexit handlers (cmdstanpy's temporary folder of
    Prophet, an Optuna trial marked failed) run; the handler is restored afterwards."""
    import os

    from teleop_jax.commands import simulate

    cleaned = []

    def work(args):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            signal.pause()                                   # not reached: the handler raises
        finally:
            cleaned.append(True)

    original = simulate.add_parser

    def add_parser(sub):
        original(sub)
        sub.choices["simulate"].set_defaults(func=work)

    monkeypatch.setattr(simulate, "add_parser", add_parser)
    before = signal.getsignal(signal.SIGTERM)
    assert main(["simulate"]) == 143
    assert cleaned == [True] and signal.getsignal(signal.SIGTERM) == before
    assert capsys.readouterr().err == "teleop-jax simulate: terminated\n"


def test_a_csv_with_a_byte_order_mark_reads(tmp_path):
    from teleop_jax.io.inputs import load_array

    path = tmp_path / "force.csv"
    path.write_bytes("\ufeff1,2\n3,4\n".encode("utf-8"))
    np.testing.assert_array_equal(load_array(path, "force"), [[1, 2], [3, 4]])


def test_a_preset_without_its_params_table_says_so(tmp_path):
    from teleop_jax.sim import load_preset

    path = tmp_path / "p.toml"
    path.write_text("[other]\nb = 1.0\n")
    with pytest.raises(UserError, match=r"has no \[params\] table \(it has \[other\]\)"):
        load_preset(str(path))
    path.write_text("b = 2.0\n")                          # the top level still works
    assert float(load_preset(str(path)).b) == 2.0


def test_a_dataset_folder_is_not_a_dataset_file(tmp_path):
    from teleop_jax.pipeline import check_dataset_file

    with pytest.raises(UserError, match="is a folder, not a dataset file"):
        check_dataset_file(tmp_path, "pass --data")
    with pytest.raises(UserError, match="not found"):
        check_dataset_file(tmp_path / "none.h5", "pass --data")


def test_an_existing_figure_is_kept_and_an_output_checked_first(tmp_path, capsys):
    plot = tmp_path / "p.png"
    plot.write_bytes(b"old")
    assert main(["simulate", "--duration", "0.01", "--plot", str(plot)]) == 2
    assert "--overwrite" in _one_line(capsys, "simulate") and plot.read_bytes() == b"old"


def test_help_imports_no_jax():
    """`teleop-jax --help` registers only the commands' one-line help: no JAX, Optuna or Flax."""
    import subprocess
    import sys

    code = ("import sys\nfrom teleop_jax.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('jax', 'optuna', 'flax', 'matplotlib') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "simulate" in done.stdout and "roll out the four-channel loop" in done.stdout
    assert done.stdout.strip().splitlines()[-1] == "[]"


def test_an_interrupted_program_runs_its_exit_handlers_and_exits_130():
    """The program (main() with the process's arguments) ends an interrupt without the interpreter's
    teardown (it crashed under XLA's threads, exit 139), but after the atexit handlers."""
    import subprocess
    import sys

    code = """
import atexit, sys
from teleop_jax import cli
from teleop_jax.commands import simulate

def interrupted(args):
    raise KeyboardInterrupt

original = simulate.add_parser
simulate.add_parser = lambda sub: (original(sub), sub.choices["simulate"].set_defaults(func=interrupted))
atexit.register(lambda: print("exit handler ran", flush=True))
sys.argv = ["teleop-jax", "simulate"]
sys.exit(cli.main())
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 130 and done.stdout == "exit handler ran\n"
    assert done.stderr == "teleop-jax simulate: interrupted\n"


def test_design_says_it_is_compiling_before_the_silent_part(tmp_path, capsys):
    assert main(["design", "--out", str(tmp_path / "d"), "--config", str(tmp_path / "none.toml")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0].startswith("design: loading JAX and compiling") and lines[-1].startswith("teleop-jax design: error:")
