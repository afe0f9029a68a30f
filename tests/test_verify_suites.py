"""The settings files as data. `teleop_jax/verify/default.toml` is what `verify` reads its defaults
from (the command's settings, the closed-loop sizes); its conditions are a reference the code
builds itself (`default_conditions`). `paper/paper.toml` is the paper command's settings, a
reference. These tests keep the references from drifting from the code they describe."""

import argparse
import dataclasses
import tomllib
from pathlib import Path

from teleop_jax.recipes.suite import DEFAULTS

ROOT = Path(__file__).resolve().parents[1]


def _condition(table: dict):
    from teleop_jax.evaluate import Condition
    from teleop_jax.sim.params import DESIGNED_GAINS

    table = dict(table)
    presets = {"designed": DESIGNED_GAINS}
    if "gains_preset" in table:
        table["gains"] = tuple(presets[table.pop("gains_preset")].items())
    if "network" in table:
        from teleop_jax.sim.packets import Bernoulli, GilbertElliott, PacketNetwork

        n = dict(table.pop("network"))
        models = {"bernoulli": lambda: Bernoulli(n["rate"]), "gilbert-elliott": lambda: GilbertElliott(n["rate"], n["burst"])}
        table["network"] = PacketNetwork(period=n["period"], loss=models[n["loss"]]())
    fields = {f.name for f in dataclasses.fields(Condition)}
    assert set(table) <= fields, sorted(set(table) - fields)
    return Condition(**table)


def test_verify_default_toml_is_default_conditions_field_for_field():
    from teleop_jax.data.config import preset
    from teleop_jax.verify.closed_loop import default_conditions

    suite = DEFAULTS
    main, extra = default_conditions(preset(suite["data_config"]))
    for key, conditions in (("main", main), ("extra", extra)):
        written = [_condition(t).as_dict() for t in suite[key]]
        assert written == [c.as_dict() for c in conditions], key


def test_verify_default_toml_sizes_are_verifys():
    from teleop_jax.data.config import preset
    from teleop_jax.recipes.suite import sizes_of

    sizes = DEFAULTS["sizes"]
    cfg = preset("paper")
    unset = (None, None, None, None)
    assert sizes_of(unset, cfg, quick=False, causal=True) == {
        "main": (sizes["main_rollouts"], sizes["main_duration_s"]),
        "extra": (sizes["extra_rollouts"], sizes["extra_duration_s"])}
    assert sizes_of(unset, cfg, quick=False, causal=False)["main"] == (sizes["paper_rollouts"], cfg.duration)
    assert sizes_of(unset, cfg, quick=True, causal=True)["extra"] == (sizes["quick_rollouts"], sizes["quick_duration_s"])
    assert sizes_of((7, 2.0, 3, 1.0), cfg, quick=False, causal=True) == {"main": (7, 2.0), "extra": (3, 1.0)}


def test_verify_command_defaults_are_default_toml():
    """The command's settings default to the file's table [verify] (missing keys unset), and
    `--set` goes on top of it."""
    from teleop_jax.cli import build_parser
    from teleop_jax.commands import settings as settings_lib
    from teleop_jax.commands.verify import SETTINGS

    table = DEFAULTS["verify"]
    assert set(table) <= set(SETTINGS)
    assert {k: s[0] for k, s in SETTINGS.items()} == {k: table.get(k) for k in SETTINGS}
    args = build_parser("verify").parse_args(["verify", "RUN", "--set", "observer=true"])
    resolved = settings_lib.resolve(args, "verify", SETTINGS)
    assert resolved["observer"] is True and resolved["packet_period"] == table["packet_period"]


def test_verify_default_toml_is_package_data():
    """Found from an installed package too: shipped inside `teleop_jax/verify`, listed in pyproject's package data."""
    from teleop_jax import verify

    assert (Path(verify.__file__).parent / "default.toml").is_file()
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "default.toml" in package_data["teleop_jax.verify"]


def test_paper_toml_is_the_paper_commands_settings():
    from teleop_jax import pipeline
    from teleop_jax.commands import paper

    settings = tomllib.loads((ROOT / "paper" / "paper.toml").read_text())
    parser = argparse.ArgumentParser()
    paper.add_parser(parser.add_subparsers())
    defaults = vars(parser.parse_args(["paper"]))
    assert {k: defaults[k] for k in settings["command"]} == settings["command"]
    quick = settings["pipeline"]["quick"]
    assert quick["sweep"] == tomllib.loads(pipeline.QUICK_SWEEP)["sweep"]
    assert {k: float(v) for k, v in quick["data"].items()} == {k: float(v) for k, v in pipeline.QUICK_DATA.items()}
    data = dict(settings["pipeline"]["data"])
    assert data.pop("preset") == "small" and data == pipeline.DEMO_DATA
    assert (ROOT / settings["pipeline"]["sweep"]).is_file()


def test_paper_toml_pipeline_is_what_paper_pipeline_runs(tmp_path, monkeypatch):
    from teleop_jax import pipeline
    from teleop_jax.stages import demo as demo_stage

    settings = tomllib.loads((ROOT / "paper" / "paper.toml").read_text())["pipeline"]
    calls = []
    monkeypatch.setattr(demo_stage, "demo", lambda root, **kw: calls.append(kw))
    for quick in (False, True):
        pipeline.paper_pipeline(tmp_path / str(quick), quick=quick, seed=0, quiet=True)
    full, quick = calls
    assert list(full["stages"]) == settings["stages"] and list(quick["stages"]) == settings["stages"]
    assert (full["tune_trials"], full["learn_preset"]) == (settings["tune_trials"], settings["learn_preset"])
    assert (quick["tune_trials"], quick["learn_preset"]) == (settings["quick"]["tune_trials"],
                                                            settings["quick"]["learn_preset"])
    assert full["sweep_config"] is None          # the demo's default: sweeps/small.toml
