"""The deployment (`teleop_jax/deploy.py`): never worse than the analytic part it replaces, guarded
on loops it was not trained for, reproducible from its config; and the leaderboard's paired intervals."""

import shutil
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teleop_jax import deploy
from teleop_jax.cli import main
from teleop_jax.io import run_folder
from teleop_jax.data.config import preset
from teleop_jax.errors import UserError
from teleop_jax.evaluate import Condition, Setup, evaluate
from teleop_jax.sim import paper_params
from teleop_jax.verify import leaderboard

ROOT = Path(__file__).resolve().parents[1]
TINY = deploy.DeploySettings(pass_time=0.1, selection=deploy.Selection(factors=(0.0, 1.0), rollouts=2, duration=0.5),
                             finetune=dict(deploy.DeploySettings().finetune, iterations=0))


def test_the_shipped_config_is_the_default():
    """configs/deploy.toml spells out `DeploySettings()`: `train` deploys with either."""
    assert deploy.read_settings(ROOT / "configs" / "deploy.toml") == deploy.DeploySettings()


@pytest.mark.parametrize("text, match", [("[nope]\n", "unknown table"), ("[selection]\nfactors = [-1.0]\n", "factors"),
                                         ("[finetune]\nwobble = 1\n", "finetune"),
                                         ("[deploy]\npass_time = -1.0\n", "pass_time"),
                                         ('[selection]\nrank = "best"\n', "rank must be one of worst, mean")])
def test_bad_deploy_configs_are_one_line_errors(tmp_path, text, match):
    path = tmp_path / "d.toml"
    path.write_text(text)
    with pytest.raises(UserError, match=match):
        deploy.read_settings(path)


def _overfit_channel(window=3):
    """A tiny learned channel whose residual is built to overfit: a linear member on the last
    `window` feature rows with large random weights (what a member fitted to noise looks like),
    which in the loop only adds error."""
    from teleop_jax.learned.channel import CausalChannel
    from teleop_jax.learned.model import Side

    sides, params = {}, {}
    for i, name in enumerate(("master", "slave")):
        f32 = lambda x: jnp.asarray(x, jnp.float32)     # noqa: E731
        params[name] = {"mean": f32(np.zeros(5)), "scale": f32([5.0, 50.0, 0.03, 0.03, 50.0]), "out_mean": f32(0.0),
                        "out_scale": f32(0.5),
                        "lin_w": f32(200.0 * jax.random.normal(jax.random.PRNGKey(i), (window * 5,))),
                        "lin_b": f32(0.0), "local_w": f32(0.1), "local_mean": f32(0.0), "local_scale": f32(1.0),
                        "residual_gain": f32(1.0), "nets": {}}
        sides[name] = Side(name, window, (), "select", 1)
    return CausalChannel(params, sides["master"], sides["slave"], 0.1, 0.0)


def test_a_member_built_to_overfit_leaves_the_deployment_equal_to_the_analytic_law():
    channel = _overfit_channel()
    chosen = deploy.select({"fitted": channel}, preset("small"), paper_params(), TINY)
    assert chosen["base"] == deploy.ANALYTIC and chosen["factors"] == {"master": 0.0, "slave": 0.0}
    rows = {(r["base"], r["factors"]["master"], r["factors"]["slave"]): r for r in chosen["rows"]}
    assert set(rows) == {("analytic", 0.0, 0.0), ("fitted", 0.0, 1.0), ("fitted", 1.0, 0.0), ("fitted", 1.0, 1.0)}
    assert deploy.linear_only(channel).master.members == () and deploy.linear_only(channel).master.choice == 1
    assert not any(r["admissible"] for k, r in rows.items() if k[0] == "fitted")
    assert rows[("fitted", 1.0, 1.0)]["score"] > 1.0          # it diverges or tracks worse
    # ranked by the worst condition (`Selection.rank`)
    assert all(r["score"] == max(c["position_ratio"] for c in r["conditions"]) for r in rows.values())
    # the deployment of that choice is the analytic law itself: same records as the zero-residual channel
    from teleop_jax.learned.channel import zero_residual_channel

    record = {"factors": chosen["factors"], "pass_time": 0.1, "noise_sample_time": 0.1,
              "envelope": deploy.Envelope.of(paper_params()).as_dict()}
    deployed = deploy.deployment(channel, record)
    from teleop_jax.sim.observer import in_the_loop

    analytic = in_the_loop(zero_residual_channel(channel.nominal), pass_time=0.1, sample_time=0.1)
    setup = Setup(duration=0.3, seed=3)
    cond = [Condition(delay=0.1, jitter_variance=0.001, noise_power=1.0)]
    force = 50.0 * jax.random.normal(jax.random.PRNGKey(0), (2, setup.n_steps))
    a, b = evaluate({"deployed": deployed, "analytic": analytic}, cond, force, paper_params(), setup)
    assert a["position_rms_m"] == b["position_rms_m"] and a["force_rms_N"] == b["force_rms_N"]


def test_a_run_deployed_on_other_gains_falls_back_with_a_message():
    channel = _overfit_channel()
    record = {"factors": {"master": 1.0, "slave": 1.0}, "pass_time": None, "noise_sample_time": 0.1,
              "envelope": deploy.Envelope.of(paper_params()).as_dict()}
    deployed = deploy.deployment(channel, record)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert deployed.for_loop(paper_params()) is deployed.trained        # its own loop: no message
    for other, what in ((paper_params().replace(c1_p=2.0), "c1_p"), (paper_params().replace(env_stiffness=10.0),
                                                                    "env_stiffness")):
        with pytest.warns(deploy.FallbackWarning, match=what):
            assert deployed.for_loop(other) is deployed.fallback
    # evaluate runs the fallback there and says so in the row; the trained loop's row has no such note
    setup = Setup(duration=0.2, seed=1)
    force = 20.0 * jax.random.normal(jax.random.PRNGKey(1), (2, setup.n_steps))
    noisy = dict(delay=0.1, jitter_variance=0.001, noise_power=1.0)
    gains = Condition(**noisy, gains=(("c1_p", 2.0),), name="other gains")
    with pytest.warns(deploy.FallbackWarning):
        own, moved = evaluate({"d": deployed}, [Condition(**noisy, name="own"), gains], force, paper_params(), setup)
    assert "fallback" not in own and "c1_p" in moved["fallback"]
    from teleop_jax.sim import DelayLineChannel, modified_wave

    law, = evaluate({"f": DelayLineChannel(modified_wave)}, [gains], force, paper_params(), setup)   # the reference itself
    assert (law["position_rms_m"], law["force_rms_N"]) == (moved["position_rms_m"], moved["force_rms_N"])
    # fine-tuning in contact and under the operator's impedance widens what it was trained for
    from teleop_jax.learned.finetune import FinetuneConfig

    cfg = FinetuneConfig(iterations=1, contact_share=0.5, operator_share=0.5)
    wide = deploy.Envelope.of(paper_params(), cfg)
    assert wide.reason(paper_params().replace(env_stiffness=0.19, operator_damping=2.0, operator_stiffness=10.0)) is None


def test_a_deployment_falls_back_on_lines_it_was_not_trained_for():
    """On a line without the noise its observer models the deployment runs the modified wave law;
    at another nominal delay, or on packets where it was trained on lines, its analytic part behind
    the observer. Each says so; `evaluate` runs each line in its own batches, so every row gets its
    own channel, and a batch that mixes two lines is refused."""
    from teleop_jax.data.config import DataConfig
    from teleop_jax.evaluate import build_drive
    from teleop_jax.learned.channel import zero_residual_channel
    from teleop_jax.sim.observer import in_the_loop
    from teleop_jax.sim.packets import PacketNetwork

    envelope = deploy.Envelope.of(paper_params(), None, DataConfig(delay=0.1, jitter_variance=0.001, noise_power=1.0))
    assert (envelope.delay, envelope.packets, envelope.noisy_line) == (0.1, False, True)
    record = {"factors": {"master": 0.05, "slave": 0.05}, "pass_time": 0.1, "noise_sample_time": 0.1,
              "envelope": envelope.as_dict()}       # a small residual: no rollout diverges
    deployed = deploy.deployment(_overfit_channel(), record)
    setup = Setup(duration=0.3, seed=4)
    force = 20.0 * jax.random.normal(jax.random.PRNGKey(2), (2, setup.n_steps))
    line = dict(jitter_variance=0.001, noise_power=1.0)
    own = Condition(delay=0.1, **line, name="own")
    clean = Condition(delay=0.1, jitter_variance=0.001, name="clean")
    later = Condition(delay=0.2, **line, name="twice the delay")
    packets = Condition(delay=0.1, **line, network=PacketNetwork(period=10), name="packets")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert deployed.for_loop(paper_params(), build_drive(force, [own], setup)) is deployed.trained
    for cond, channel, what in ((clean, deployed.fallback, "no noise on the line"),
                                (later, deployed.analytic, r"nominal delay 0\.\d+ s \(trained 0\.1 s"),
                                (packets, deployed.analytic, "a packet network")):
        with pytest.warns(deploy.FallbackWarning, match=what):
            assert deployed.for_loop(paper_params(), build_drive(force, [cond], setup)) is channel
    with pytest.raises(UserError, match="mixes 2 rollout"):
        deployed.for_loop(paper_params(), build_drive(force, [own, clean], setup))
    # the nominal delay is the batch's: one rollout whose few held jitter draws sit high does not move it
    nine = build_drive(20.0 * jax.random.normal(jax.random.PRNGKey(3), (9, setup.n_steps)), [own], setup)
    high = nine.delay_forward.replace(values=nine.delay_forward.values.at[0].add(0.2))
    assert envelope.line_reason(nine.replace(delay_forward=high)) is None
    with pytest.warns(deploy.FallbackWarning):
        rows = evaluate({"d": deployed}, [own, clean, later], force, paper_params(), setup)
    assert "fallback" not in rows[0]
    assert [r["fallback_to"] for r in rows[1:]] == [deploy.LAW, deploy.ANALYTIC_PART]
    # each row is its channel's: the trained one on its own line, the law on the clean one, the
    # analytic part behind the observer (not the bare analytic part) at the other delay
    analytic = in_the_loop(zero_residual_channel(0.1), pass_time=0.1, sample_time=0.1)
    rms = lambda c, cond: evaluate({"c": c}, [cond], force, paper_params(), setup)[0]["position_rms_m"]  # noqa: E731
    for row, channel, cond in zip(rows, (deployed.trained, deployed.fallback, analytic), (own, clean, later)):
        assert np.isfinite(row["position_rms_m"]) and row["position_rms_m"] == rms(channel, cond)
    assert rows[0]["position_rms_m"] != rms(deployed.fallback, own) and rows[2]["position_rms_m"] != rms(
        deployed.trained, later)
    # a deployment trained on a clean line keeps its channel there; records before the line checks
    # had a noisy line and check neither the delay nor the kind of line
    clean_trained = deploy.Envelope.of(paper_params(), None, DataConfig(delay=0.1, noise_power=0.0))
    assert clean_trained.clean_line_reason(build_drive(force, [clean], setup)) is None
    old = {k: v for k, v in envelope.as_dict().items() if k in ("gains", "plant_max")}
    assert deploy.Envelope.from_dict(old).noisy_line and deploy.Envelope.from_dict(old).line_reason(
        build_drive(force, [later], setup)) is None


def test_the_default_config_reproduces_the_selection_recorded_in_the_run(causal_run, tmp_path):
    """`teleop-jax deploy` records its selection and settings in the run; the settings read back
    choose the same deployment, and the registry's `deployed` channel runs it."""
    run = tmp_path / "run"
    shutil.copytree(causal_run, run)
    config = tmp_path / "tiny.toml"
    config.write_text("[deploy]\npass_time = 0.1\n[finetune]\niterations = 1\nbatch = 2\nhorizon = 0.3\n"
                      "eval_rollouts = 2\n[selection]\nfactors = [0.0, 1.0]\nrollouts = 2\nduration = 0.5\n")
    assert main(["deploy", str(run), "--config", str(config), "--quiet"]) == 0
    from teleop_jax.learned import run as causal

    manifest = run_folder.read_manifest(run)
    record = manifest["deployment"]
    assert (run / "deploy.md").is_file() and deploy.settings_from_dict(record["settings"]) == deploy.read_settings(config)
    assert record["base"] in ("analytic", "fitted", "fine-tuned")
    causal.load(run)                                  # every file, the deployed parameters too, matches its SHA
    # the same settings on the same run choose the same deployment again
    from teleop_jax.data import load_dataset
    from teleop_jax.recipes import channel_of_run
    from teleop_jax.sim import params_from_dict

    data_config = load_dataset(manifest["dataset"]["path"], verify=False, signals=()).config
    bases = {"fitted": channel_of_run(str(run))}
    if record["base"] == "fine-tuned":
        bases["fine-tuned"] = deploy.deployed_base(run)[0]
    from teleop_jax.ensemble import run as runlib
    from teleop_jax.learned.data import causal_data

    ds, prep = runlib.load_data(manifest["dataset"]["path"], manifest["dataset"]["window"], manifest["dataset"]["stride"])
    offline = deploy.validation_parts(bases, causal_data(ds, prep, manifest["config"]["n_folds"]))
    again = deploy.select(bases, data_config, params_from_dict(dict(data_config.params)),
                          deploy.settings_from_dict(record["settings"]), offline=offline)
    rows = again["rows"]
    assert all(r["validation_r2"]["N1"] >= rows[0]["validation_r2"]["N1"] for r in rows if r["admissible"])
    assert (again["base"], again["factors"]) == (record["base"], record["factors"])
    from teleop_jax import registry

    deployed = registry.make("deployed", run=str(run))
    assert deployed.record == record and deployed.for_loop(params_from_dict(dict(data_config.params))) is deployed.trained


def test_the_leaderboards_intervals_come_from_paired_rollouts():
    """A channel whose error is half the reference's on every rollout has the ratio 0.5 with an
    interval of width 0 (paired: each resample takes the same rollouts of both), though the rollouts'
    errors spread over a decade; a rollout diverged in either is left out of both."""
    rng = np.random.default_rng(0)
    steps = np.full(64, 100.0)
    ref_sq = rng.uniform(0.1, 10.0, 64) * steps
    status = -np.ones(64, int)
    ref = {"_position_sq": ref_sq, "_force_sq": ref_sq, "_steps": steps, "_status": status}
    half = dict(ref, _position_sq=0.25 * ref_sq, _status=status.copy())
    half["_status"][3] = 10                               # diverged: out of both sums
    x = leaderboard.paired_ratio(half, ref, "_position_sq")
    assert x["rollouts"] == 63 and x["ratio"] == pytest.approx(0.5, rel=1e-12)
    assert x["high"] - x["low"] < 1e-12
    # unpaired (an independent channel of the same spread) the interval is wide
    other = dict(ref, _position_sq=0.25 * rng.permutation(ref_sq) * rng.uniform(0.5, 2.0, 64))
    y = leaderboard.paired_ratio(other, ref, "_position_sq")
    assert y["high"] - y["low"] > 0.1
    # from evaluate's rows: one entry per (condition, channel) against the modified wave channel
    rows = [dict(ref, channel=c, n=64, position_rms_m=1.0, force_rms_N=1.0, share_passive=1.0, share_diverged=0.0)
            for c in ("modified-wave", "x")]
    table = leaderboard.entries(rows, ["free"])
    assert [e["channel"] for e in table] == ["modified-wave", "x"] and table[1]["position"]["ratio"] == 1.0
    assert "| free | x | 1.000 [1.000, 1.000]" in "\n".join(leaderboard.markdown(table))


@pytest.mark.filterwarnings("ignore::teleop_jax.deploy.FallbackWarning")
def test_verify_runs_the_bare_fit_at_the_extra_size_beside_a_deployment(tmp_path):
    """With a deployment, what runs at the main size is the deployment; the bare fit takes the
    extra size in the main conditions too, its leaderboard ratio paired on its own rollouts."""
    from teleop_jax.recipes import suite

    channel = _overfit_channel().scaled_residuals(0.05, 0.05)
    record = {"base": "fitted", "factors": {"master": 1.0, "slave": 1.0}, "pass_time": 0.1, "noise_sample_time": 0.1,
              "envelope": deploy.Envelope.of(paper_params()).as_dict()}
    cfg = preset("small")
    loop = suite.run_closed_loop(cfg, channel, {"main": (3, 0.2), "extra": (2, 0.2)}, False, 0, lambda m: None, tmp_path,
                                 deployed=deploy.deployment(channel, record), networks=())
    main = "training disturbance"
    sizes = {(r["channel"], r["condition"]): r["n"] for r in loop["rows"]}
    assert sizes[("learned", main)] == 2 and sizes[("deployed", main)] == 3 and sizes[("modified-wave", main)] == 3
    assert ("modified-wave", main) in sizes and sum(1 for k in sizes if k == ("modified-wave", main)) == 1
    board = {(e["channel"], e["condition"]): e for e in loop["leaderboard"]}
    assert board[("learned", main)]["rollouts"] == 2 and np.isfinite(board[("learned", main)]["position"]["ratio"])
    assert "learned" in loop["notes"] and "2 × 0.2 s" in loop["notes"]["learned"]
    assert all((tmp_path / name).is_file() for name in loop["plots"])


def test_a_diverged_channels_leaderboard_reads_back_from_json(tmp_path):
    """verify.json stores a NaN ratio (a channel diverged in every rollout) as null; `paper` renders
    the leaderboard again from it, table and figure, with "–" in that cell."""
    import json

    from teleop_jax.io.jsonfile import dumps, to_jsonable
    from teleop_jax.plotting.leaderboard import plot_leaderboard

    nan = {"ratio": float("nan"), "low": float("nan"), "high": float("nan"), "se": float("nan"), "rollouts": 0}
    one = {"ratio": 1.0, "low": 1.0, "high": 1.0, "se": 0.0, "rollouts": 4}
    row = lambda ch, x, rms: {"condition": "stiff", "channel": ch, "rollouts": 4, "position": x, "force": x,  # noqa: E731
                              "share_passive": 0.0, "share_diverged": 1.0, "position_rms_m": rms, "force_rms_N": rms}
    board = json.loads(dumps(to_jsonable([row("modified-wave", one, 1.0), row("learned", nan, float("nan"))])))
    assert board[1]["position"]["ratio"] is None
    lines = leaderboard.markdown(board)
    assert "| stiff | learned | – | – | 0.0 % | 100.0 % | – |" in lines
    plot_leaderboard(board, tmp_path / "board.png")
    assert (tmp_path / "board.png").stat().st_size > 0
