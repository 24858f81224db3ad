"""The ``dualgrasp`` command line: the one place that wires drivers to the library.

Each subcommand lives in its own module of this package (listed in :data:`COMMANDS`) and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (called with the parsed arguments, returning an exit status). Exit status:
0 success, 2 bad usage (argparse), 1 failure with one line on stderr naming the file/frame/channel and what
to do.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from .. import __version__
from ..errors import DualgraspError
from ._common import Terminated, install_handlers, raise_on_sigterm, restore_handlers

#: subcommands in the order ``--help`` lists them (each a module of this package)
COMMANDS = ("demo", "simulate", "reconstruct", "info", "noise", "evaluate", "export", "compare", "bench", "batch", "record", "replay", "live")


class OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line on stderr (``dualgrasp CMD: error: ... (see --help)``), exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="dualgrasp",
        description="Object models from human dual-hand exploration with motion-capture gloves "
        "(the paper's SVD method and a GTSAM factor-graph solve).",
    )
    parser.add_argument("--version", action="version", version=f"dualgrasp_fg {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of a failure")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; SIGTERM unwinds like Ctrl-C (``finally`` blocks close files), exit 143 / 130."""
    import signal

    previous = install_handlers(signal.default_int_handler, raise_on_sigterm)
    try:
        return _main(argv)
    except Terminated:  # before a command started (building the parser imports the subcommands)
        print("dualgrasp: stopped by SIGTERM", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("dualgrasp: interrupted", file=sys.stderr)
        return 130
    finally:
        restore_handlers(previous)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        check = getattr(args, "check", None)
        if check is not None:  # the command's options together and its outputs, before any work
            check(args)
        rc = args.func(args)
        return 0 if rc is None else int(rc)
    except DualgraspError as exc:
        if args.debug:
            raise
        print(f"dualgrasp {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except Terminated:
        print(f"dualgrasp {args.command}: stopped by SIGTERM", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"dualgrasp {args.command}: interrupted", file=sys.stderr)
        return 130
    except (OSError, MemoryError) as exc:
        if args.debug:
            raise
        print(f"dualgrasp {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: still one line, and how to see more
        if args.debug or os.environ.get("DUALGRASP_DEBUG"):
            raise
        print(
            f"dualgrasp {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(run with --debug for the traceback and report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
