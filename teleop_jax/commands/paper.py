"""`teleop-jax paper`: every table and figure of the paper, regenerated from our own runs.

Without `--run`, it first runs the pipeline (`demo`'s data, tune, train, verify and sweep stages)
into `OUT/pipeline`; with `--run RUN` it uses a trained run (its dataset from the run's manifest
or `--data`, its `verify.json` if present, the sweep of `--sweep` if given). Writes into `--out`:

* `table2.md/.tex` (test metrics), `table3.md/.tex` (training and inference times),
  `stability.md/.tex` (the paper's stability table), each of our numbers beside the paper's;
* `fig_splits`, `fig_base_predictions`, `fig_meta_predictions`, `fig_baseline` (the modified wave
  channel's response against the targets), `fig_sweep`, as PNG and PDF, plus the closed-loop
  figures of the verification; `README.md` linking all of it.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import UserError
from ..io.atomic import check_output
from ..pipeline import paper, paper_pipeline


# the command's line in `teleop-jax --help`
HELP = "regenerate the paper's tables and figures from our own runs"


def add_parser(sub) -> None:
    p = sub.add_parser("paper", help=HELP,
                       description=__doc__.splitlines()[0])
    p.add_argument("--out", default="paper/out", help="output folder")
    p.add_argument("--run", default=None, metavar="RUN", help="a trained run folder (default: run the pipeline)")
    p.add_argument("--data", default=None, metavar="PATH.h5", help="the run's dataset (default: the run's own)")
    p.add_argument("--sweep", default=None, metavar="DIR", help="a sweep folder (with --run)")
    p.add_argument("--quick", action="store_true", help="tiny pipeline (about a minute), for tests")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the pipeline's dataset, tuning, training and verification (without --run)")
    p.add_argument("--overwrite", action="store_true", help="replace the tables and figures of an earlier run in --out")
    p.set_defaults(func=run)


def run(args) -> int:
    out = Path(args.out)
    if args.run is None:
        if args.data or args.sweep:
            raise UserError("--data and --sweep go with --run")
        check_output(out / "paper.json", overwrite=args.overwrite, what="paper output")
        run_dir, data, sweep_dir = paper_pipeline(out, quick=args.quick, seed=args.seed)
    else:
        run_dir, data, sweep_dir = Path(args.run), args.data, args.sweep
    body = paper(run_dir, out, data=data, sweep_dir=sweep_dir, overwrite=args.overwrite)
    print(f"[paper] wrote {out / 'README.md'} in {body['wall_s']:.1f} s")
    return 0
