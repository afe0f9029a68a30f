"""docs/results.md is rendered from the benchmarks' result files: a row per figure, naming its
script; a missing file is "not run". No JAX: the renderer reads JSON only."""

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _page():
    spec = importlib.util.spec_from_file_location("results_page", ROOT / "benchmarks" / "results_page.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["results_page"] = module           # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_a_row_from_a_fixture_and_not_run_for_a_missing_file(tmp_path):
    page = _page()
    results = tmp_path / "results"
    results.mkdir()
    (results / "paper_recipe_cost.json").write_text(json.dumps({
        "learners": [{"learner": "cnn_lstm", "per_member_window_ms": 1.0321, "recipe_epoch_min": 12.87}],
        "epoch_min": 39.19, "fewest_epochs_h": 3.919, "max_epochs_h": 32.66}))
    (results / "gradient.json").write_text("{\"runs\": {\"0\": {}}}")           # the wrong shape
    out = tmp_path / "docs" / "results.md"
    assert page.main(["--results", str(results), "--out", str(out)]) == 0
    text = out.read_text()
    assert "| cnn_lstm | 1.03 ms per member-window, 12.9 min per recipe epoch | `paper_recipe_cost.py` |" in text
    assert "`python benchmarks/paper_recipe_cost.py` | `benchmarks/results/paper_recipe_cost.json` | ok |" in text
    assert "| Simulator throughput | not run | `simulator.py` |" in text
    assert "`benchmarks/results/packet_loss.json` | not run |" in text
    assert "not what this page reads: KeyError" in text


def test_every_benchmark_script_has_a_section_and_the_page_is_current():
    page = _page()
    scripts = {p.name for p in (ROOT / "benchmarks").glob("*.py")} - {"common.py", "compiled.py", "results_page.py"}
    assert scripts <= {b.script for b in page.BENCHMARKS}, sorted(scripts - {b.script for b in page.BENCHMARKS})
    kept = {p.name for p in (ROOT / "benchmarks" / "results").glob("*.json")}
    assert kept <= {b.file for b in page.BENCHMARKS}, sorted(kept - {b.file for b in page.BENCHMARKS})
    assert (ROOT / "docs" / "results.md").read_text() == page.render(ROOT / "benchmarks" / "results"), \
        "docs/results.md is stale: run python benchmarks/results_page.py"


def test_the_leaderboard_benchmark_keeps_the_deployment_beside_the_best_analytic_channel(tmp_path):
    """benchmarks/leaderboard.py reads verify's leaderboard: per condition the deployment's row,
    the analytic channel with the lowest position ratio, the fallback; the page renders it."""
    spec = importlib.util.spec_from_file_location("leaderboard_bench", ROOT / "benchmarks" / "leaderboard.py")
    bench = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec.loader.exec_module(bench)
    ratio = lambda r: {"ratio": r, "low": r - 0.01, "high": r + 0.01, "se": 0.005, "rollouts": 4}   # noqa: E731
    entry = lambda cond, ch, pos, **kw: dict(condition=cond, channel=ch, rollouts=4, position=ratio(pos),  # noqa: E731
                                             force=ratio(1.0), share_passive=1.0, share_diverged=0.0,
                                             position_rms_m=pos, force_rms_N=1.0, **kw)
    board = [entry("free", "modified-wave", 1.0), entry("free", "observed-wave@0.1s+pc", 0.49),
             entry("free", "observed-wave@0.1s", 0.51), entry("free", "deployed", 0.47), entry("free", "learned", 1.1),
             entry("clean", "modified-wave", 1.0), entry("clean", "observed-wave@0.1s+pc", 1.18),
             entry("clean", "deployed", 1.0, fallback="no noise", fallback_to="the modified wave law")]
    result = bench.summary({"run": "r", "seconds": 800.0, "closed_loop": {"leaderboard": board, "sizes": {}}})
    free, clean = result["rows"]
    assert free["best_analytic"]["channel"] == "observed-wave@0.1s+pc" and free["deployed"]["position"]["ratio"] == 0.47
    assert free["bare_fit"]["position"]["ratio"] == 1.1 and free["fallback"] is None
    assert clean["best_analytic"]["channel"] == "modified-wave" and clean["fallback"] == "the modified wave law"
    rows = _page()._leaderboard(result)
    assert rows[0][0] == "free (4 rollouts)" and "deployed position ×0.470 [0.460, 0.480]" in rows[0][1]
    assert "best analytic position: observed-wave@0.1s+pc ×0.490" in rows[0][1]
    assert "fallback: the modified wave law" in rows[1][1] and rows[-1] == ("full verify, wall time",
                                                                               "13.3 min (target 15 min)")
