"""Helpers shared by the subcommands: option validators, output checks, signals, progress bars, --quiet.

Recordings are read with :func:`dualgrasp_fg.read_recording` (the reader registry of :mod:`dualgrasp_fg.readers`).

Every option value is checked before any work starts, by one mechanism for every command: the ``type=``
validators below for single values (a bad value is a usage error, exit 2, one line naming the option and
its range), and a command's ``check`` hook (``p.set_defaults(check=lambda a: ...)``, called by
:func:`dualgrasp_fg.cli.main` before ``func``) for what relates several options (``parser.error``, exit 2)
and for the outputs, checked by :func:`outputs` (extension: exit 2; folder, existing file unless
``--force``, an input named as output: exit 1). Long-running streaming commands take SIGINT/SIGTERM through
:class:`StopOnSignal`; every other command gets them as :class:`KeyboardInterrupt` / :class:`Terminated`.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

#: the extensions of the outputs the commands write
H5_EXTS = (".h5", ".hdf5")
JSON_EXTS = (".json",)
FIGURE_EXTS = (".png", ".pdf", ".svg")  # as dualgrasp_fg.plot.FIGURE_EXTS (not imported: matplotlib is slow)


def add_quiet(p) -> None:
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bars or chatter")


def add_force(p, what: str = "the outputs") -> None:
    p.add_argument("--force", action="store_true",
                   help=f"replace {what} if they exist (an input of the command is never overwritten)")


def progress(it: Iterable[T], total: int | None = None, desc: str = "", quiet: bool = False) -> Iterable[T]:
    """A tqdm progress bar on a terminal; the bare iterable when quiet or not a terminal."""
    if quiet or not sys.stderr.isatty():
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, leave=False)


# -- option validators (argparse ``type=``: a bad value is a usage error naming the option) --------------
def _number(kind: Callable[[str], float], test: Callable[[float], bool], rng: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number; expected {rng}") from None
        if not math.isfinite(v) or not test(v):
            raise argparse.ArgumentTypeError(f"{text!r} is out of range; expected {rng}")
        return v

    return parse


#: a finite number > 0
positive_float = _number(float, lambda v: v > 0, "a finite number > 0")
#: a finite number >= 0
non_negative_float = _number(float, lambda v: v >= 0, "a finite number >= 0")
#: any finite number
finite = _number(float, lambda v: True, "a finite number")
#: an integer >= 1
positive_int = _number(int, lambda v: v >= 1, "an integer >= 1")
#: an integer >= 0
non_negative_int = _number(int, lambda v: v >= 0, "an integer >= 0")


def choice_of(names: Iterable[str], what: str) -> Callable[[str], str]:
    """A validator accepting one of ``names`` (for names known only at run time, e.g. the simulator's objects)."""
    allowed = tuple(names)

    def parse(text: str) -> str:
        if text not in allowed:
            raise argparse.ArgumentTypeError(f"unknown {what} {text!r}; choose from {', '.join(allowed)}")
        return text

    return parse


def outputs(parser: argparse.ArgumentParser, args, specs: Iterable[tuple[str, Iterable[str] | None]],
            inputs: Iterable[str | None]) -> None:
    """Check every output option of ``args`` before work starts.

    ``specs`` are ``(attribute, extensions)`` pairs (``None``: any extension); unset outputs are skipped. A
    wrong extension is bad usage (``parser.error``, exit 2); a missing or read-only folder, an existing file
    without ``--force`` or an input named as output is an :class:`~dualgrasp_fg._output.OutputError` (exit 1).
    """
    from .._output import check_output

    ins = [i for i in inputs if i]
    seen: dict[Path, str] = {}
    for attr, exts in specs:
        value = getattr(args, attr, None)
        if not value:
            continue
        option = "--" + attr.replace("_", "-")
        if Path(value).resolve() in seen:
            parser.error(f"{option} {value}: is the same file as {seen[Path(value).resolve()]}; choose another name")
        seen[Path(value).resolve()] = option
        if exts is not None and Path(value).suffix.lower() not in exts:
            parser.error(f"{option} {value}: the file name must end in {' or '.join(exts)}, "
                         f"got {Path(value).suffix or 'none'!r}")
        check_output(value, exts=exts, force=getattr(args, "force", False), inputs=ins, option=option)


# -- signals ----------------------------------------------------------------------------------------------
class Terminated(KeyboardInterrupt):
    """SIGTERM, delivered like Ctrl-C so that ``finally`` blocks close files; the command exits 143."""


def raise_on_sigterm(signum, frame) -> None:
    raise Terminated()


def install_handlers(on_int, on_term) -> dict:
    """Set the SIGINT and SIGTERM handlers; returns the previous ones (``{}`` off the main thread)."""
    try:
        return {signal.SIGINT: signal.signal(signal.SIGINT, on_int),
                signal.SIGTERM: signal.signal(signal.SIGTERM, on_term)}
    except ValueError:  # not the main thread: an embedding program keeps its own handlers
        return {}


def restore_handlers(previous: dict) -> None:
    for signum, handler in previous.items():
        signal.signal(signum, handler)


class StopOnSignal:
    """SIGINT/SIGTERM for a streaming command: before :meth:`streaming`, a signal stops at once (raising
    :class:`KeyboardInterrupt` / :class:`Terminated`); afterwards it sets :attr:`event`, which the
    receiving loop checks, so the data so far are written and closed properly. :attr:`signum` records it."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._armed = False
        install_handlers(self._on, self._on)

    def streaming(self) -> None:
        self._armed = True

    def _on(self, signum, frame) -> None:
        self.signum = signum
        if not self._armed or self.event.is_set():  # still waiting for streams, or a second signal
            raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
        self.event.set()

    def exit_status(self, command: str, path: str | Path | None = None) -> int:
        """0, or 130/143 (with one line) when a signal ended the command."""
        if self.signum is None:
            return 0
        name = "SIGTERM" if self.signum == signal.SIGTERM else "SIGINT"
        kept = f"; {path} is complete up to the signal" if path else ""
        print(f"dualgrasp {command}: stopped by {name}{kept}", file=sys.stderr)
        return 128 + int(self.signum)
