"""The `teleop-jax` command line: thin commands over the library.

Each command lives in `teleop_jax/commands/<name>.py` and exposes ``add_parser(subparsers)``, which
registers its flags and sets ``func`` (a function of the parsed arguments returning an exit code).

Exit codes: 0 success; 2 a user's mistake (`UserError`, or a bad flag: one line on stderr); 130
interrupted (Ctrl-C), 143 terminated (SIGTERM); 1 anything else, which is a bug: its traceback is
printed with a line asking for a report.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import signal
import sys
import traceback
import warnings

from . import __version__
from .errors import UserError

# Command modules, imported lazily so that `teleop-jax --help` stays fast.
COMMANDS = ["simulate", "demo", "generate", "data", "design", "sweep", "train", "deploy", "finetune", "predict", "tune", "verify",
            "paper"]

BUG_HINT = ("this is a bug in teleop-jax, not a mistake of yours: please report it with the command line and "
            "the traceback above")

SEED_LIMIT = 2**32          # every --seed seeds a 32-bit JAX key and numpy generator


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that `finally` blocks and `atexit` clean up (temporary
    folders, an Optuna trial marked failed) instead of the process dying where it stands."""


def _raise_terminated(signum, frame):
    raise Terminated()


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, like every other user error (not the usage block)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to every option whose help does not already say its default."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("default" in text.lower() or default is None or default is False or default is argparse.SUPPRESS
                or default == [] or action.option_strings == [] or isinstance(action, argparse._VersionAction)):
            return text
        return f"{text} (default: {default})"


def _use_formatter(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _use_formatter(child)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with `command`, only that command's flags are registered (the others get their
    one-line help): a command's flags name what JAX and friends provide (force kinds, parameter
    names), so registering all of them would import those for `teleop-jax --help` (seconds)."""
    parser = Parser(prog="teleop-jax", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"teleop-jax {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        module = importlib.import_module(f"teleop_jax.commands.{name}")
        if name == command:
            module.add_parser(sub)
        else:
            sub.add_parser(name, help=module.HELP)
    _use_formatter(parser)
    return parser


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def main(argv: list[str] | None = None) -> int:
    """The program (`argv` None: the process's arguments) or one command line in-process (tests)."""
    code = _run(sys.argv[1:] if argv is None else argv)
    if argv is None and code in (130, 128 + signal.SIGTERM):
        _exit_interrupted(code)
    return code


def _exit_interrupted(code: int) -> None:
    """Ends an interrupted process without the interpreter's teardown: XLA's native threads may
    still be at work, and finalising the interpreter under them crashed it (exit 139 after Ctrl-C
    or SIGTERM during `train`, 3 times in 8 measured). The exit handlers run first (cmdstanpy
    removes Prophet's working folder there)."""
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _run(argv: list[str]) -> int:
    command = next((a for a in argv if a in COMMANDS), None)
    prefix = f"teleop-jax {command}" if command else "teleop-jax"
    show_warning = warnings.showwarning
    try:
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:                      # not the main thread: leave SIGTERM as it is
        previous = None
    try:
        if "--x64" in argv:  # must happen before any JAX array exists
            import jax

            jax.config.update("jax_enable_x64", True)
        args, extra = build_parser(command).parse_known_args(argv)
        if extra:                       # named after the command (argparse would name only teleop-jax)
            print(f"{prefix}: error: unrecognized arguments: {' '.join(extra)} (see {prefix} --help)",
                  file=sys.stderr)
            return 2
        debug = bool(args.debug or os.environ.get("TELEOP_JAX_DEBUG"))
        if not debug:                   # a warning is one line too: what happened, not where in the code
            warnings.showwarning = lambda message, category, *_a, **_k: print(
                f"{prefix}: warning: {message}", file=sys.stderr)
        try:
            seed = getattr(args, "seed", None)
            if seed is not None and not 0 <= seed < SEED_LIMIT:
                raise UserError(f"--seed must be an integer from 0 to {SEED_LIMIT - 1}, got {seed}")
            return int(args.func(args) or 0)
        except UserError as err:
            if debug:
                raise
            print(f"{prefix}: error: {_first_line(err)}", file=sys.stderr)
            return 2
    except Terminated:
        print(f"{prefix}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
    except UserError:
        raise                           # --debug: the traceback of a user error, as asked
    except Exception:
        traceback.print_exc()
        print(f"{prefix}: {BUG_HINT}", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = show_warning
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
