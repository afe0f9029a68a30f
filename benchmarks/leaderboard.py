"""The deployed channel against the analytic channels: a run's full `verify` leaderboard, timed.

    python benchmarks/leaderboard.py --run RUN [--data PATH.h5] [--out DIR]   # runs verify (full sizes)
    python benchmarks/leaderboard.py --verify DIR/verify.json [--note TEXT]   # one already run

`--run` runs the verify stage in this process at its default sizes (a network-causal run: the
training disturbance at 1 024 rollouts × 60 s, every other condition at 128 × 20 s; the bare fit
beside a deployment at 128 × 20 s everywhere) into `--out` (default: a temporary folder). `--verify`
reads a verify report already written, with the wall time verify itself recorded.

Per condition it keeps, from verify's one leaderboard (`teleop_jax/verify/leaderboard.py`: every
channel on the same held-out rollouts, forces and draws; position and force tracking RMS relative to
the modified wave channel with paired 95 % bootstrap intervals): the deployment's row, the best
analytic channel's (of the modified wave law and `observed-wave`, each ± controller, the lowest
position ratio, and the lowest force ratio), and whether the deployment ran a fallback there; and the verify's wall time
against the 15-minute target. Writes benchmarks/results/leaderboard.json and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's teleop_jax

from common import write_results  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "leaderboard.json"
ANALYTIC = ("modified-wave", "observed-wave")   # channel-name prefixes of the analytic channels
TARGET_S = 15 * 60                               # full verify's time target (issue 34)


def is_analytic(channel: str) -> bool:
    return channel.startswith(ANALYTIC)


def summary(report: dict) -> dict:
    """The result file's content from a verify report (`verify.json`)."""
    board = report["closed_loop"]["leaderboard"]
    conditions = list(dict.fromkeys(e["condition"] for e in board))
    keep = ("rollouts", "position", "force", "share_passive", "share_diverged", "position_rms_m", "force_rms_N")
    rows = []
    for name in conditions:
        here = [e for e in board if e["condition"] == name]
        deployed = next((e for e in here if e["channel"] == "deployed"), None)
        analytic = [e for e in here if is_analytic(e["channel"])]
        best = min(analytic, key=lambda e: e["position"]["ratio"])
        best_force = min(analytic, key=lambda e: e["force"]["ratio"])
        rows.append({"condition": name, "deployed": None if deployed is None else {k: deployed[k] for k in keep},
                     "fallback": None if deployed is None else deployed.get("fallback_to"),
                     "best_analytic": dict({k: best[k] for k in keep}, channel=best["channel"]),
                     "best_analytic_force": {"channel": best_force["channel"], "force": best_force["force"]},
                     "bare_fit": next(({k: e[k] for k in keep} for e in here if e["channel"] == "learned"), None)})
    return {"run": report.get("run"), "deployment": report["closed_loop"].get("notes", {}).get("deployed"),
            "sizes": report["closed_loop"].get("sizes"), "verify_s": report.get("seconds"),
            "verify_target_s": TARGET_S, "rows": rows}


def machine() -> dict:
    return {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}


def table(result: dict) -> list[str]:
    """The result as printable lines."""
    f = lambda x: f"{x['ratio']:.3f} [{x['low']:.3f}, {x['high']:.3f}]"      # noqa: E731
    lines = [f"{'condition':46s} {'deployed position':24s} {'force':24s} {'passive':>7s}  best analytic"]
    for r in result["rows"]:
        d, b = r["deployed"], r["best_analytic"]
        if d is None:
            continue
        note = f" (fallback: {r['fallback']})" if r["fallback"] else ""
        lines.append(f"{r['condition'][:46]:46s} {f(d['position']):24s} {f(d['force']):24s} "
                     f"{100 * d['share_passive']:6.1f}%  {b['channel']} {b['position']['ratio']:.3f}{note}")
    if result.get("verify_s") is not None:
        lines.append(f"full verify: {result['verify_s']:.0f} s (target {result['verify_target_s']} s)")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = ap.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", help="a deployed run folder: run its full verify here")
    source.add_argument("--verify", help="a verify.json already written")
    ap.add_argument("--data", help="the run's dataset (default: as recorded)")
    ap.add_argument("--out", help="where verify writes (with --run; default: a temporary folder)")
    ap.add_argument("--results", default=str(OUT), help="the result file")
    ap.add_argument("--note", help="how the run was made, kept in the result file")
    args = ap.parse_args(argv)
    result_machine = machine()
    if args.run:
        from teleop_jax.stages.verify import verify

        out = Path(args.out or tempfile.mkdtemp(prefix="leaderboard-"))
        start, load = time.perf_counter(), os.getloadavg()[0]
        verify(args.run, data=args.data, out=out, overwrite=True)
        print(f"verify took {time.perf_counter() - start:.0f} s", file=sys.stderr)
        result_machine |= {"load_average_1min_at_start": load, "load_average_1min_at_end": os.getloadavg()[0]}
        path = out / "verify.json"
    else:
        path = Path(args.verify)
    result = summary(json.loads(path.read_text()))
    result["machine"] = result_machine
    result["source"] = str(path)
    if args.note:
        result["note"] = args.note
    print("\n".join(table(result)))
    write_results(args.results, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
