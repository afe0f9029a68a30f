"""The one atomic writer (modes, no debris, npz round trip), output checks, the one JSON sanitiser,
and how the CLI reports a user's mistake, a bug and Ctrl-C."""

import json
import math
import os
import stat

import numpy as np
import pytest

from teleop_jax.cli import BUG_HINT, main
from teleop_jax.errors import UserError
from teleop_jax.io import atomic
from teleop_jax.io.jsonfile import read_json, to_jsonable, write_json


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_files_get_the_usual_permissions_and_no_debris(tmp_path, umask_022):
    atomic.write_text(tmp_path / "a" / "r.md", "# hi\n")
    write_json(tmp_path / "a" / "r.json", {"x": 1})
    atomic.save_npz(tmp_path / "a" / "r.npz", {"x": np.arange(3)})
    with atomic.atomic_dir(tmp_path / "run") as tmp:
        atomic.write_bytes(tmp / "m.bin", b"123")
    for path in ("a/r.md", "a/r.json", "a/r.npz", "run/m.bin"):
        assert _mode(tmp_path / path) == 0o644, path
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["r.json", "r.md", "r.npz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "run"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    atomic.write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
    with pytest.raises(RuntimeError):
        with atomic.atomic_dir(tmp_path / "run") as tmp:
            (tmp / "half").write_text("x")
            raise RuntimeError("killed")
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_an_unwritable_target_is_a_user_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="cannot"):
        atomic.write_text(tmp_path / "file" / "below.txt", "y")
    with pytest.raises(UserError, match="is a folder"):
        atomic.write_text(tmp_path, "y")


def test_save_npz_round_trips_every_array_and_shows_progress(tmp_path, capsys):
    arrays = {"a": np.arange(10, dtype=np.float32).reshape(2, 5), "b": np.asarray(3.5), "c": np.zeros((0, 4)),
              "d": np.arange(12, dtype=np.int64).reshape(3, 4).T, "s": np.array([-1, 7], np.int32)}
    atomic.save_npz(tmp_path / "x.npz", arrays, progress=True)
    with np.load(tmp_path / "x.npz", allow_pickle=False) as z:
        assert set(z.files) == set(arrays)
        for name, value in arrays.items():
            assert z[name].dtype == value.dtype
            np.testing.assert_array_equal(z[name], value)
    assert "writing x.npz" in capsys.readouterr().err


def test_check_output_refuses_before_any_work(tmp_path):
    (tmp_path / "there.json").write_text("{}")
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="--overwrite"):
        atomic.check_output(tmp_path / "there.json")
    atomic.check_output(tmp_path / "there.json", overwrite=True)
    atomic.check_output(tmp_path / "new" / "deeper" / "s.json")        # missing folders are created later
    with pytest.raises(UserError, match="is a file"):
        atomic.check_output(tmp_path / "file" / "s.json")
    with pytest.raises(UserError, match="is a folder"):
        atomic.check_output(tmp_path)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(UserError, match="not empty"):
        atomic.check_output(tmp_path / "full", folder=True)
    (tmp_path / "empty").mkdir()
    atomic.check_output(tmp_path / "empty", folder=True)


def test_one_json_sanitiser(tmp_path):
    obj = {"a": np.float32(1.5), "b": [np.int64(2), (3, np.nan)], "c": np.array([1.0, np.inf]), 4: np.bool_(True)}
    assert to_jsonable(obj) == {"a": 1.5, "b": [2, [3, None]], "c": [1.0, None], "4": True}
    kept = to_jsonable(obj, allow_nan=True)
    assert math.isnan(kept["b"][1][1]) and kept["c"][1] == math.inf
    write_json(tmp_path / "s.json", obj)
    assert read_json(tmp_path / "s.json")["c"] == [1.0, None]
    json.loads((tmp_path / "s.json").read_text())                   # strict JSON: no NaN token


def test_unreadable_json_is_one_line(tmp_path):
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(UserError, match="not valid JSON"):
        read_json(tmp_path / "bad.json")


def _fake_command(monkeypatch, error):
    from teleop_jax.commands import simulate

    def boom(args):
        raise error

    original = simulate.add_parser

    def add_parser(sub):
        original(sub)
        sub.choices["simulate"].set_defaults(func=boom)

    monkeypatch.setattr(simulate, "add_parser", add_parser)


def test_a_bug_prints_a_traceback_and_asks_for_a_report(monkeypatch, capsys):
    _fake_command(monkeypatch, KeyError("dataset"))
    assert main(["simulate"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyError" in err and err.strip().splitlines()[-1].endswith(BUG_HINT)


def test_a_user_error_is_one_line(monkeypatch, capsys):
    _fake_command(monkeypatch, UserError("bad flag\nsecond line"))
    assert main(["simulate"]) == 2
    assert capsys.readouterr().err == "teleop-jax simulate: error: bad flag\n"


def test_ctrl_c_is_one_line_and_exit_130(monkeypatch, capsys):
    _fake_command(monkeypatch, KeyboardInterrupt())
    assert main(["simulate"]) == 130
    assert capsys.readouterr().err == "teleop-jax simulate: interrupted\n"
