"""A grasp timeline from a file (GRASPS.csv): for recordings without FSR channels, or to override them.

The file is CSV with a header row naming at least the columns ``hand,start_s,end_s,fingers`` (any order; other
columns are ignored; blank lines and lines starting with ``#`` are skipped)::

    hand,start_s,end_s,fingers
    left,1.00,4.00,thumb+index+middle+ring
    right,3.50,7.00,thumb;index;middle;ring;little

- ``hand``: ``left`` or ``right``;
- ``start_s``, ``end_s``: seconds on the recording's own clock (``Recording.t``); the grasp holds from the
  frame nearest ``start_s`` up to (not including) the frame nearest ``end_s``;
- ``fingers``: the fingers in contact, separated by ``+`` or ``;``.

Rows may come in any order. :func:`timeline_from_grasps` turns them into the same :class:`~dualgrasp_fg.timeline.
Timeline` the FSR path builds: grasps ordered by start, their two-hand states (:func:`~dualgrasp_fg.timeline.
overlaps_of`), and the chain rules of :func:`~dualgrasp_fg.timeline.build_timeline` (too-short grasps dropped,
breaks an error or, with ``on_break="longest"``, the longest unbroken part kept). :func:`write_grasps` writes a
timeline back as such a file, so that a simulated recording's true timeline survives the round trip exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from .errors import TimelineError
from .layout import FINGERS, HANDS
from .timeline import (
    HandGrasp,
    Timeline,
    TimelineParams,
    _Context,
    _longest_chain,
    _split_short,
    _t_at,
    overlaps_of,
)

__all__ = ["COLUMNS", "GraspRow", "read_grasps", "parse_grasps", "timeline_from_grasps", "write_grasps"]

#: the columns a grasps file must have
COLUMNS = ("hand", "start_s", "end_s", "fingers")


@dataclasses.dataclass(frozen=True)
class GraspRow:
    """One row of a grasps file: ``hand`` (0 left, 1 right), ``start_s`` < ``end_s`` seconds on the recording's
    clock, ``fingers`` in :data:`~dualgrasp_fg.layout.FINGERS` order, and ``where`` (file and row, for messages)."""

    hand: int
    start_s: float
    end_s: float
    fingers: tuple[str, ...]
    where: str


def _number(text, column: str, where: str) -> float:
    try:
        v = float(str(text).strip())
    except ValueError:
        raise TimelineError(f"{where}: {column} {str(text)!r} is not a number (seconds on the recording's "
                            "clock)") from None
    if not math.isfinite(v):
        raise TimelineError(f"{where}: {column} {text!r} is not a finite number of seconds")
    return v


def _fingers(text, where: str) -> tuple[str, ...]:
    names = [n.strip().lower() for n in re.split(r"[+;]", str(text))]
    names = [n for n in names if n]
    if not names:
        raise TimelineError(f"{where}: no fingers given; list the fingers in contact separated by '+' or ';' "
                            f"(of {', '.join(FINGERS)})")
    bad = [n for n in names if n not in FINGERS]
    if bad:
        raise TimelineError(f"{where}: unknown finger {bad[0]!r}; expected names of {', '.join(FINGERS)} "
                            "separated by '+' or ';'")
    return tuple(f for f in FINGERS if f in names)


def _row(values: Mapping, where: str) -> GraspRow:
    """One validated row from a mapping of the :data:`COLUMNS` to their texts (or numbers)."""
    missing = [c for c in COLUMNS if values.get(c) is None or str(values.get(c)).strip() == ""]
    if missing:
        raise TimelineError(f"{where}: no value in column {missing[0]!r}; every row needs {','.join(COLUMNS)}")
    hand = str(values["hand"]).strip().lower()
    if hand not in HANDS:
        raise TimelineError(f"{where}: unknown hand {values['hand']!r}; expected 'left' or 'right'")
    start, end = _number(values["start_s"], "start_s", where), _number(values["end_s"], "end_s", where)
    if not end > start:
        raise TimelineError(f"{where}: end_s={end:g} s is not after start_s={start:g} s; a grasp needs end_s > "
                            "start_s")
    return GraspRow(HANDS.index(hand), start, end, _fingers(values["fingers"], where), where)


def _check_hand_overlaps(rows: Sequence[GraspRow]) -> None:
    """Raise when two grasps of one hand overlap in time (a hand holds the object once at a time)."""
    for h in range(2):
        mine = sorted((r for r in rows if r.hand == h), key=lambda r: r.start_s)
        for a, b in zip(mine, mine[1:]):
            if b.start_s < a.end_s:
                raise TimelineError(f"{b.where}: this {HANDS[h]} grasp ({b.start_s:g}-{b.end_s:g} s) overlaps the "
                                    f"{HANDS[h]} grasp of {a.where.rsplit(': ', 1)[-1]} ({a.start_s:g}-"
                                    f"{a.end_s:g} s); one hand holds once at a time: merge or shorten them")


def parse_grasps(rows: Iterable[Mapping], source: str = "grasps") -> tuple[GraspRow, ...]:
    """Validate grasp rows given as mappings with the :data:`COLUMNS` (texts or numbers); ``source`` names them."""
    out = tuple(_row(r, f"{source}: row {k}") for k, r in enumerate(rows, start=1))
    _check_hand_overlaps(out)
    return out


def read_grasps(path: str | Path) -> tuple[GraspRow, ...]:
    """Read and validate a grasps file (module docstring); rows are numbered from 1 after the header.

    Raises
    ------
    TimelineError
        One line naming the file and the row: a missing file or column, an unknown hand or finger, a value
        that is not a number, ``end_s <= start_s``, two grasps of one hand that overlap.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise TimelineError(f"{path}: no such grasps file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TimelineError(f"{path}: cannot be read as a grasps file ({exc})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    reader = csv.DictReader(lines)
    header = [h.strip().lower() for h in (reader.fieldnames or [])]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise TimelineError(f"{path}: the header row has no column {missing[0]!r}; it must name "
                            f"{','.join(COLUMNS)} (found {','.join(header) or 'nothing'})")
    reader.fieldnames = header
    rows = parse_grasps(reader, str(path))
    if not rows:
        raise TimelineError(f"{path}: no grasp rows after the header row; add one row per grasp")
    return rows


def _boundaries(times: np.ndarray) -> np.ndarray:
    """``[T + 1]``: the time of every frame and of the frame after the last (a frame boundary per index)."""
    return np.r_[times, _t_at(times, times.size)]


def _frame_of(b: np.ndarray, x: float) -> int:
    """Index of the boundary of ``b`` nearest ``x`` seconds."""
    k = int(np.clip(np.searchsorted(b, x), 1, b.size - 1))
    return k - 1 if abs(x - b[k - 1]) <= abs(b[k] - x) else k


def _to_grasp(row: GraspRow, b: np.ndarray, src: str) -> HandGrasp:
    """The row as a :class:`HandGrasp` of the recording's frames (times must lie inside the recording)."""
    half = 0.5 * (b[-1] - b[-2]) if b.size > 1 else 0.0
    for name, v in (("start_s", row.start_s), ("end_s", row.end_s)):
        if not (b[0] - half <= v <= b[-1] + half):
            raise TimelineError(f"{row.where}: {name}={v:g} s is outside {src}, which runs from {b[0]:.3f} to "
                                f"{b[-1]:.3f} s; times are seconds on the recording's own clock")
    start, end = _frame_of(b, row.start_s), _frame_of(b, row.end_s)
    if end <= start:
        raise TimelineError(f"{row.where}: the grasp ({row.start_s:g}-{row.end_s:g} s) is shorter than one frame "
                            f"of {src}")
    return HandGrasp(-1, row.hand, start, end, row.fingers)


def timeline_from_grasps(rec, rows_or_path, params: TimelineParams | None = None) -> Timeline:
    """The grasp timeline of ``rec`` from a grasps file or its rows.

    Parameters
    ----------
    rec : Recording
        Gives the clock (``t`` ``[T]``, seconds) the file's times refer to.
    rows_or_path : str, Path, or sequence of GraspRow or of mappings with the :data:`COLUMNS`
    params : TimelineParams, optional
        ``min_grasp_s``, ``min_overlap_s`` and ``on_break`` apply as in
        :func:`~dualgrasp_fg.timeline.build_timeline` (``min_fingers`` and ``bridge_s`` do not: the file says
        which fingers touch and where a grasp ends).

    Returns
    -------
    Timeline
        ``contacts`` ``[T, 2, 5]`` are the rows' fingers over their grasps.
    """
    p = params if params is not None else TimelineParams()
    rows = _rows_of(rows_or_path)
    times = np.asarray(rec.t, float)
    src = f"recording {rec.meta.get('source', '')}".rstrip() if hasattr(rec, "meta") else "the recording"
    if not rows:
        raise TimelineError("the grasps given have no rows: a timeline needs at least one grasp")
    b = _boundaries(times)
    cands = sorted((_to_grasp(r, b, src) for r in rows), key=lambda g: (g.start, g.hand))
    contacts = np.zeros((times.size, 2, len(FINGERS)), bool)
    for g in cands:
        contacts[g.start:g.end, g.hand] |= g.finger_mask
    label = str(rows_or_path) if isinstance(rows_or_path, (str, Path)) else "grasps"
    ctx = _Context(f"{label} ({src})", times, float(1.0 / np.median(np.diff(times))), p)
    problems: list[str] = []
    dropped: list[HandGrasp] = []
    short, usable = _split_short(ctx, cands, problems, dropped)
    best = _longest_chain(ctx, usable, short, problems, dropped)
    grasps = tuple(dataclasses.replace(g, index=i) for i, g in enumerate(best))
    if len(grasps) == 1:
        problems.append("only one grasp: there is no two-hand state to link grasps")
    held = np.zeros(times.size, bool)
    held[grasps[0].start : max(g.end for g in grasps)] = True
    dropped_t = tuple(sorted((dataclasses.replace(g, index=-1) for g in dropped), key=lambda g: (g.start, g.hand)))
    return Timeline(grasps, overlaps_of(grasps), contacts, held, times.copy(), tuple(problems), dropped_t)


def _rows_of(rows_or_path) -> tuple[GraspRow, ...]:
    if isinstance(rows_or_path, (str, Path)):
        return read_grasps(rows_or_path)
    rows = list(rows_or_path)
    if rows and all(isinstance(r, GraspRow) for r in rows):
        _check_hand_overlaps(rows)
        return tuple(rows)
    return parse_grasps(rows)


def write_grasps(timeline: Timeline, path: str | Path) -> Path:
    """Write ``timeline.grasps`` as a grasps file (module docstring) that :func:`read_grasps` reads back.

    Times are those of the grasps' start frame and (exclusive) end frame, written with all their digits so
    that :func:`timeline_from_grasps` on the same recording gives the same frames.
    """
    path = Path(path)
    times = np.asarray(timeline.times, float)
    lines = [",".join(COLUMNS)]
    for g in timeline.grasps:
        lines.append(f"{g.hand_name},{_t_at(times, g.start)!r},{_t_at(times, g.end)!r},{'+'.join(g.fingers)}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
