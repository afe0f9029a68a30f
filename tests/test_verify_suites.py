"""The top-level reference files as data: `verify/default.toml` is verify's default conditions and
`paper/paper.toml` the paper command's settings. Nothing reads them at run time yet, so these tests
keep them from drifting from the code they describe."""

import argparse
import dataclasses
import tomllib
from pathlib import Path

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

    suite = tomllib.loads((ROOT / "verify" / "default.toml").read_text())
    main, extra = default_conditions(preset(suite["data_config"]))
    for key, conditions in (("main", main), ("extra", extra)):
        written = [_condition(t).as_dict() for t in suite[key]]
        assert written == [c.as_dict() for c in conditions], key


def test_verify_default_toml_sizes_are_verifys():
    from teleop_jax.data.config import preset
    from teleop_jax.recipes.suite import sizes_of

    sizes = tomllib.loads((ROOT / "verify" / "default.toml").read_text())["sizes"]
    got = sizes_of((None, None, None, None), preset("paper"), quick=False, causal=True)
    assert got == {"main": (sizes["main_rollouts"], sizes["main_duration_s"]),
                   "extra": (sizes["extra_rollouts"], sizes["extra_duration_s"])}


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
