"""`teleop-jax train` and `teleop-jax predict` end to end on a small generated dataset (tiny preset)."""

import json
import shutil

import numpy as np
import pytest

from teleop_jax.cli import main

OUTPUTS = ("N1", "M2")
MODELS = ("stack", "prophet_lstm", "lstm_kmeans_rf", "cnn_lstm", "ridge_baseline", "wave_baseline")


@pytest.fixture(scope="module")
def run_dir(learn_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main(["train", "--recipe", "paper", "--data", str(learn_dataset), "--out", str(out), "--preset", "tiny",
                 "--quiet"]) == 0
    return out


def test_train_writes_models_metrics_and_report(run_dir):
    for name in ("manifest.json", "meta.ubj", "oof.npz", "baselines.npz", "metrics.json", "metrics.md"):
        assert (run_dir / name).is_file(), name
    result = json.loads((run_dir / "metrics.json").read_text())
    metrics = result["test"]["metrics"]
    for model in MODELS:
        for units in ("physical", "standardised"):
            for out in OUTPUTS:
                assert set(metrics[model][units][out]) == {"rmse", "mae", "mse", "r2"}
        for out in OUTPUTS:   # R² is the same in both units; MSE = RMSE²
            assert metrics[model]["physical"][out]["r2"] == pytest.approx(metrics[model]["standardised"][out]["r2"],
                                                                        abs=1e-6)
            v = metrics[model]["standardised"][out]
            assert v["mse"] == pytest.approx(v["rmse"] ** 2)
    for name in ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm"):
        assert result["train_s"][name] > 0 and result["test"]["inference_s"][name] > 0
        assert metrics[name]["standardised"]["N1"]["r2"] > 0          # better than predicting the mean
    assert result["train_s"]["meta"] > 0 and result["test"]["inference_per_window_s"] > 0
    md = (run_dir / "metrics.md").read_text()
    assert "| model | output | RMSE | MAE | MSE | R² |" in md and "wave_baseline" in md and "Times" in md
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["extra"]["run"]["dataset"]["window"] == 20
    assert manifest["extra"]["run"]["stack"]["n_folds"] == 5


def test_wave_baseline_is_the_disturbed_rollout(run_dir, learn_dataset):
    """The baseline scores the dataset's disturbed N1 / M2 at each test window's last sample."""
    from teleop_jax.data.dataset import load_dataset
    from teleop_jax.models.metrics import per_output

    ds = load_dataset(learn_dataset)
    prep = ds.prepare()
    win = prep.splits.windows["test"]
    traj, end = win[:, 0], win[:, 1] + prep.splits.window - 1
    ideal = np.stack([ds.arrays["ideal/N1"][traj, end], ds.arrays["ideal/M2"][traj, end]], axis=1)
    disturbed = np.stack([ds.arrays["disturbed/N1"][traj, end], ds.arrays["disturbed/M2"][traj, end]], axis=1)
    expected = per_output(ideal, disturbed)
    got = json.loads((run_dir / "metrics.json").read_text())["test"]["metrics"]["wave_baseline"]["physical"]
    for out in OUTPUTS:
        assert got[out]["rmse"] == pytest.approx(expected[out]["rmse"], rel=1e-9)
        assert got[out]["r2"] == pytest.approx(expected[out]["r2"], rel=1e-9)


def test_predict_reproduces_the_test_metrics_exactly(run_dir, learn_dataset, tmp_path):
    out = tmp_path / "scores.json"
    assert main(["predict", str(run_dir), "--data", str(learn_dataset), "--json", str(out), "--quiet"]) == 0
    scores = json.loads(out.read_text())
    stored = json.loads((run_dir / "metrics.json").read_text())["test"]["metrics"]
    assert scores["same_dataset"] and scores["reproduced"]
    assert scores["test"]["metrics"] == stored                      # exactly, every float


def test_predict_checks_its_json_path_before_scoring(run_dir, learn_dataset, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    _one_line_error(capsys, ["predict", str(run_dir), "--data", str(learn_dataset), "--json",
                             str(tmp_path / "file" / "s.json")], "is a file")
    (tmp_path / "s.json").write_text("{}")
    _one_line_error(capsys, ["predict", str(run_dir), "--data", str(learn_dataset), "--json", str(tmp_path / "s.json")],
                    "--overwrite")
    assert (tmp_path / "s.json").read_text() == "{}"


def _copy(run_dir, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(run_dir, dst)
    return dst


def _one_line_error(capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("teleop-jax "), err
    for needle in needles:
        assert needle in err[0], err[0]


def test_predict_rejects_a_run_with_a_missing_file(run_dir, learn_dataset, tmp_path, capsys):
    bad = _copy(run_dir, tmp_path)
    (bad / "cnn_lstm" / "cnn_lstm.msgpack").unlink()
    _one_line_error(capsys, ["predict", str(bad), "--data", str(learn_dataset)], "missing")
    bad2 = _copy(run_dir, tmp_path / "b")
    (bad2 / "baselines.npz").unlink()
    _one_line_error(capsys, ["predict", str(bad2), "--data", str(learn_dataset)], "baselines.npz", "missing")


@pytest.mark.parametrize("where", ["run", "artifact"])
def test_predict_rejects_a_run_of_another_version(run_dir, learn_dataset, tmp_path, capsys, where):
    bad = _copy(run_dir, tmp_path)
    manifest = json.loads((bad / "manifest.json").read_text())
    if where == "run":
        manifest["extra"]["run"]["version"] = 99
    else:
        manifest["version"] = 99
    (bad / "manifest.json").write_text(json.dumps(manifest))
    _one_line_error(capsys, ["predict", str(bad), "--data", str(learn_dataset)], "version")


def test_a_paper_run_written_before_the_shared_run_folder_still_loads(run_dir, learn_dataset, tmp_path, capsys):
    """Such a run named no recipe and listed only the stack's files; its baselines were checked by
    the run record's digest, as they still are."""
    from teleop_jax.ensemble import run as runlib
    from teleop_jax.recipes import of_run

    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["recipe"] == "paper" and {"baselines.npz", "metrics.json", "metrics.md"} <= set(manifest["files"])
    old = _copy(run_dir, tmp_path)
    del manifest["recipe"]
    for name in ("baselines.npz", "metrics.json", "metrics.md"):
        del manifest["files"][name]
    (old / "manifest.json").write_text(json.dumps(manifest))
    assert of_run(old).name == "paper"
    _, _, ridge, _ = runlib.read_run(old)
    assert ridge[0].ndim == 2
    (old / "baselines.npz").write_bytes((old / "baselines.npz").read_bytes()[:-2] + b"xx")
    _one_line_error(capsys, ["predict", str(old), "--data", str(learn_dataset)], "baselines.npz",
                    "does not match its SHA-256")


def test_predict_rejects_a_folder_that_is_no_run(learn_dataset, tmp_path, capsys):
    _one_line_error(capsys, ["predict", str(tmp_path), "--data", str(learn_dataset)], "not a training run")
    _one_line_error(capsys, ["predict", str(tmp_path / "nope"), "--data", str(learn_dataset)], "does not exist")


def test_train_rejects_bad_requests(run_dir, learn_dataset, tmp_path, capsys):
    _one_line_error(capsys, ["train", "--recipe", "paper", "--data", str(learn_dataset), "--out", str(run_dir),
                             "--quiet"], "not empty",
                    "--overwrite")
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"cnn_lstm": {"net": {"unitz": 3}}}))
    _one_line_error(capsys, ["train", "--recipe", "paper", "--data", str(learn_dataset), "--out", str(tmp_path / "r"),
                             "--params",
                             str(params), "--quiet"], "unknown parameter", "cnn_lstm.net.unitz")
    _one_line_error(capsys, ["train", "--recipe", "paper", "--data", str(tmp_path / "none.h5"), "--out",
                             str(tmp_path / "r2"), "--quiet"],
                    "does not exist")


def test_params_files_override_the_preset(tmp_path):
    from teleop_jax.models import presets

    for name, text in (("p.json", json.dumps({"params": {"cnn_lstm": {"net": {"units": 4}, "train": {"learning_rate": 1}}}})),
                       ("p.toml", "[cnn_lstm.net]\nunits = 4\n[cnn_lstm.train]\nlearning_rate = 1\n")):
        (tmp_path / name).write_text(text)
        configs = presets.with_overrides(presets.learner_configs("tiny"), presets.read_params(tmp_path / name))
        assert configs["cnn_lstm"].net.units == 4 and configs["cnn_lstm"].train.learning_rate == 1.0
        assert configs["cnn_lstm"].net.filters == presets.learner_configs("tiny")["cnn_lstm"].net.filters
