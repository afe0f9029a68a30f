"""The `teleop-jax` command line: thin commands over the library.

Each command lives in `teleop_jax/commands/<name>.py` and exposes ``add_parser(subparsers)``, which
registers its flags and sets ``func`` (a function of the parsed arguments returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# Command modules, imported lazily so that `teleop-jax --help` stays fast.
COMMANDS = ["simulate", "demo", "generate", "data", "design", "sweep", "train", "finetune", "predict", "tune", "verify",
            "paper"]


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="teleop-jax", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"teleop-jax {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"teleop_jax.commands.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--x64" in argv:  # must happen before any JAX array exists
        import jax

        jax.config.update("jax_enable_x64", True)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, OSError, KeyError) as err:
        if args.debug or os.environ.get("TELEOP_JAX_DEBUG"):
            raise
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"teleop-jax {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
