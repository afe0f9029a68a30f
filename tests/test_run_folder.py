"""The one run-folder reader / writer (`io/run_folder.py`) both recipes' runs go through: a round
trip, and each way a folder can be broken, refused in its one line."""

import json

import pytest

from teleop_jax.errors import UserError
from teleop_jax.io import run_folder

FILES = {"a.bin": b"\x00\x01", "sub/b.json": b"{}", "metrics.md": "# R²\n".encode()}


def _run(tmp_path):
    return run_folder.write(tmp_path / "run", FILES, {"config": {"window": 20}}, recipe="causal", version=2)


def _refused(path, needle, **kw):
    with pytest.raises(UserError) as err:
        run_folder.read(path, **{"recipe": "causal", "version": 2, **kw})
    message = str(err.value)
    assert needle in message and "\n" not in message, message


def test_a_run_round_trips_with_its_labels_and_digests(tmp_path):
    root = _run(tmp_path)
    manifest, data = run_folder.read(root, recipe="causal", version=2)
    assert data == FILES
    assert manifest["format"] == run_folder.RUN_FORMAT and manifest["recipe"] == "causal" and manifest["version"] == 2
    assert manifest["config"] == {"window": 20}
    assert manifest["files"] == {n: run_folder.sha256(d) for n, d in FILES.items()}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]          # no hidden partial folder left


def test_a_broken_run_is_one_line(tmp_path):
    root = _run(tmp_path)
    _refused(tmp_path / "nope", f"run folder {tmp_path / 'nope'} does not exist")
    (tmp_path / "empty").mkdir()
    _refused(tmp_path / "empty", "is not a training run (no manifest.json)")
    _refused(root, "was written as causal run version 2", version=3)
    _refused(root, "is not a paper-recipe training run", recipe="paper")
    (root / "sub" / "b.json").write_bytes(b"[]")
    _refused(root, "file sub/b.json does not match its SHA-256 in the manifest (altered or corrupt)")
    (root / "a.bin").unlink()
    _refused(root, "file a.bin named in the manifest is missing")


def test_a_derived_folder_keeps_its_manifest_and_recomputes_the_digests(tmp_path):
    root = _run(tmp_path)
    manifest = run_folder.read_manifest(root)
    data = dict(run_folder.read_files(root, manifest["files"]), **{"a.bin": b"new"})
    run_folder.write_folder(root, data, dict(manifest, note="derived"))
    again, files = run_folder.read(root, recipe="causal", version=2)
    assert files["a.bin"] == b"new" and again["note"] == "derived"
    assert json.loads((root / "manifest.json").read_text())["files"]["a.bin"] == run_folder.sha256(b"new")
