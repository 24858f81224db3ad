"""Helpers shared by the subcommands: progress bars and the quiet flag.

Recordings are read with :func:`dualgrasp_fg.read_recording` (the reader registry of :mod:`dualgrasp_fg.readers`).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import TypeVar

T = TypeVar("T")


def add_quiet(p) -> None:
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bars or chatter")


def progress(it: Iterable[T], total: int | None = None, desc: str = "", quiet: bool = False) -> Iterable[T]:
    """A tqdm progress bar on a terminal; the bare iterable when quiet or not a terminal."""
    if quiet or not sys.stderr.isatty():
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, leave=False)
