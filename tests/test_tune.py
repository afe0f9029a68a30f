"""`teleop-jax tune`: a resumable, shareable Optuna study (SQLite here; PostgreSQL when a server is given)."""

import json
import os
import subprocess
import sys
import uuid

import pytest

from teleop_jax.cli import main

optuna = pytest.importorskip("optuna")

TINY = ["--learner", "cnn_lstm", "--preset", "tiny", "--quiet", "--recipe", "paper"]   # the storage machinery


def _trials(url, study, state=None):
    s = optuna.load_study(study_name=study, storage=url)
    trials = s.get_trials(deepcopy=False)
    return [t for t in trials if state is None or t.state == state]


def _resume(url, data, tmp_path):
    """Run 2 trials, leave one RUNNING as a killed worker would, rerun with --trials 4."""
    study = f"resume-{uuid.uuid4().hex[:8]}"
    best = tmp_path / "best.json"
    base = ["tune", "--data", str(data), *TINY, "--storage", url, "--study", study, "--out", str(best)]
    assert main(base + ["--trials", "2", "--seed", "0"]) == 0
    first = {t.number: (t.params, t.value) for t in _trials(url, study, optuna.trial.TrialState.COMPLETE)}
    assert len(first) == 2
    optuna.load_study(study_name=study, storage=url).ask()           # a trial whose worker was killed
    assert main(base + ["--trials", "4", "--seed", "1"]) == 2           # best.json exists: not replaced silently
    assert main(base + ["--trials", "4", "--seed", "1", "--overwrite"]) == 0
    complete = _trials(url, study, optuna.trial.TrialState.COMPLETE)
    assert len(complete) == 4
    for t in complete:                                                # the finished trials are kept as they were
        if t.number in first:
            assert (t.params, t.value) == first[t.number]
    assert set(first) <= {t.number for t in complete}
    for t in complete:
        assert len(t.intermediate_values) >= 1                        # validation MSE per epoch
    body = json.loads(best.read_text())
    assert body["value"] == min(t.value for t in complete)
    return best


def test_study_resumes_without_losing_trials_and_feeds_train(learn_dataset, tmp_path):
    from teleop_jax.models import presets

    best = _resume(f"sqlite:///{tmp_path / 'optuna.db'}", learn_dataset, tmp_path)
    assert not (tmp_path / "optuna.db.lock").exists()                # the creation lock is removed on exit
    configs = presets.with_overrides(presets.learner_configs("tiny"), presets.read_params(best))
    params = json.loads(best.read_text())["params"]["cnn_lstm"]
    assert configs["cnn_lstm"].net.units == params["net"]["units"]
    assert configs["cnn_lstm"].train.learning_rate == params["train"]["learning_rate"]


def test_two_workers_share_one_sqlite_study(learn_dataset, tmp_path):
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    cmd = [sys.executable, "-m", "teleop_jax", "tune", "--data", str(learn_dataset), *TINY, "--storage", url,
           "--study", "shared", "--trials", "4", "--out", str(tmp_path / "best.json")]
    procs = [subprocess.Popen(cmd + ["--seed", str(i)], stderr=subprocess.PIPE, text=True) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    trials = _trials(url, "shared")
    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) >= 4                                        # each stops once the study holds 4
    assert len({t.number for t in trials}) == len(trials)
    workers = {t.user_attrs["worker"] for t in trials}
    assert len(workers) == 2, workers                                # both processes ran trials of it


def test_bad_storage_is_a_one_line_error(learn_dataset, tmp_path, capsys):
    rc = main(["tune", "--data", str(learn_dataset), *TINY, "--trials", "1", "--storage", "nosuchdb://x/y"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "storage" in err[0]


@pytest.mark.postgres
def test_study_resumes_on_postgres(learn_dataset, tmp_path):
    url = os.environ.get("TELEOP_JAX_POSTGRES_URL")
    if not url:
        pytest.skip("TELEOP_JAX_POSTGRES_URL is not set (start a server with scripts/postgres.sh and export the "
                    "URL it prints)")
    pytest.importorskip("psycopg", reason="PostgreSQL storage needs the psycopg driver (psycopg[binary])")
    _resume(url, learn_dataset, tmp_path)


def test_a_causal_study_feeds_a_causal_train(causal_dataset, tmp_path):
    """`tune --recipe causal` (the default) scores a causal member on both sides; its best parameters
    are a `causal` table that `train` (the causal recipe) takes."""
    best = tmp_path / "best.json"
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    assert main(["tune", "--data", str(causal_dataset), "--learner", "cnn_lstm", "--preset", "tiny", "--trials", "1",
                 "--storage", url, "--out", str(best), "--seed", "0", "--quiet"]) == 0
    body = json.loads(best.read_text())
    trial = _trials(url, "teleop-jax-causal-cnn_lstm", optuna.trial.TrialState.COMPLETE)[0]
    assert body["recipe"] == "causal" and set(body["params"]) == {"causal"}
    assert body["value"] == pytest.approx(trial.value) and trial.value > 0
    assert "standardised units" in body["value_meaning"]                 # what the number is
    assert len(trial.intermediate_values) >= 1                        # per-epoch validation MSE reached the pruner
    from teleop_jax.learned.config import preset
    from teleop_jax.models import presets

    cfg = presets.apply_overrides(preset("tiny"), presets.read_params(best)["causal"], "causal")
    assert cfg.cnn_units == body["params"]["causal"]["cnn_units"] and cfg.window == body["params"]["causal"]["window"]
    assert main(["train", "--data", str(causal_dataset), "--out", str(tmp_path / "paper"), "--recipe", "paper",
                 "--params", str(best), "--preset", "tiny", "--quiet"]) == 2   # a causal table is not the paper's


def test_a_terminated_trial_is_marked_failed_not_left_running(tmp_path):
    """SIGTERM raises `cli.Terminated` (a KeyboardInterrupt) in the objective: Optuna marks the trial
    FAIL before the command unwinds, so it does not stay RUNNING in the study. (A SIGKILLed one is
    failed by the heartbeat: `--heartbeat`, after 4 intervals.)"""
    from teleop_jax.cli import Terminated
    from teleop_jax.ensemble import tuning

    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = tuning.load_or_create(tuning.open_storage(url, 0), "killed", 0)

    def objective(trial):
        raise Terminated()

    with pytest.raises(Terminated):
        study.optimize(objective, n_trials=1)
    assert [t.state for t in _trials(url, "killed")] == [optuna.trial.TrialState.FAIL]


@pytest.mark.parametrize("learner", ["cnn_lstm", "lstm_kmeans_rf", "prophet_lstm"])
def test_a_new_causal_study_starts_from_the_presets_own_settings(learner):
    """`tune`'s first trial of a new causal study is the preset untuned: the trial parameters of
    `preset_trial`, fed to `suggest`, give back the preset's configuration; a preset outside the
    search space (tiny's window of 8) has none."""
    import dataclasses

    from teleop_jax.learned import config, tune
    from teleop_jax.models.presets import apply_overrides

    base = config.preset("small")
    params = tune.preset_trial(learner, base)
    again = apply_overrides(base, tune.suggest(optuna.trial.FixedTrial(params), learner), "causal")
    assert dataclasses.asdict(again) == dataclasses.asdict(base)
    assert tune.preset_trial(learner, config.preset("tiny")) is None
    assert tune.preset_trial(learner, dataclasses.replace(base, window=48)) is None
