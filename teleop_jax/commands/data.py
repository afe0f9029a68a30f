"""`teleop-jax data info PATH`: validate a stored dataset and print its summary."""

from __future__ import annotations

from ..io.jsonfile import dumps


# the command's line in `teleop-jax --help`
HELP = "inspect stored datasets"


def add_parser(sub) -> None:
    p = sub.add_parser("data", help=HELP, description="Inspect stored datasets.")
    inner = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)
    info = inner.add_parser("info", help="validate a dataset (schema and content hash) and print its summary")
    info.add_argument("path", help="dataset file written by `teleop-jax generate`")
    info.add_argument("--no-verify", action="store_true", help="skip the content-hash check (schema only)")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(func=run_info)


def run_info(args) -> int:
    from ..data.dataset import format_summary, summarize

    summary = summarize(args.path, verify=not args.no_verify)
    print(dumps(summary, sort_keys=False) if args.json else format_summary(summary))
    return 0
