"""The dualgrasp CSV form: one row per frame, per marker x, y, z, FSR columns by channel name.

The format is specified in ``docs/formats.md``; in short::

    # dualgrasp-csv 1
    # units: m
    t,L_THUMB_x,L_THUMB_y,L_THUMB_z,...,R_WRIST_z,L_FSR_THUMB,...,R_FSR_LITTLE
    0.0,0.3012,0.1123,1.0456,...,,,,0.0,...

- Lines starting with ``#`` before the column row are comments; ``# key: value`` comments carry settings:
  ``units`` (``m`` by default, or ``cm``, ``mm``) and ``rate_hz`` (the frame times when there is no time
  column). Unknown keys are kept in ``meta`` as ``csv_<key>``.
- The column row names a time column ``t`` (also accepted: ``time``, ``time_s``), for each marker three
  columns ``<name>_x``, ``<name>_y``, ``<name>_z`` (the suffix in either case), and FSR channels by name. The
  separator is a comma (a semicolon or a tab is recognised from the column row).
- An empty cell (or ``nan``) is an unseen coordinate; a marker with any coordinate unseen is unseen in that
  frame. FSR cells must be numbers.
- Marker and channel names are mapped onto glove roles through the layout, as for every reader.
  Markers the layout's ``[object]`` section names become ``Recording.object_markers``.

:func:`write` produces this form from a Recording, with the default names, in metres, every float written
with Python's shortest round-trip representation, so that :func:`read` gives the same float64 values back.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np

from dualgrasp_fg._output import atomic_write
from dualgrasp_fg.errors import ReaderError
from dualgrasp_fg.layout import DIODE_ROLES, FINGERS, GloveLayout, fsr_name, role_name
from dualgrasp_fg.recording import Recording

from ._common import (
    UNITS,
    build_recording,
    check_path,
    is_number,
    layout_or_default,
    map_fsr,
    map_markers,
    reader_guard,
    unit_scale,
)

__all__ = ["read", "write", "FORMAT_LINE"]

FORMAT_LINE = "# dualgrasp-csv 1"
_TIME_NAMES = ("t", "time", "time_s")
_AXIS = re.compile(r"^(.*)[_.]([xyzXYZ])$")


def read(path: str | Path, layout: GloveLayout | None = None, *, units: str | None = None) -> Recording:
    """Read a dualgrasp CSV file (module docstring, ``docs/formats.md``) into a :class:`Recording`.

    Parameters
    ----------
    path : str or Path
    layout : GloveLayout, optional
        Maps the ``<name>`` of the marker columns and the FSR column names onto roles.
    units : {"m", "cm", "mm"}, optional
        Overrides the file's ``# units:`` line.

    Raises
    ------
    ReaderError
        No column row, a marker without all of x/y/z, no time column and no ``rate_hz``, a row with the wrong
        number of cells or a cell that is not a number (with its line), an unknown unit, no layout marker,
        an incomplete FSR set, an FSR cell that is empty.
    """
    path = check_path(path, "CSV")
    layout = layout_or_default(layout)
    with reader_guard(path, "CSV"):
        return _read(path, layout, units)


def _read(path: Path, layout: GloveLayout, units: str | None) -> Recording:
    lines, settings, head_row = _lines_and_settings(path)
    head = lines[head_row]
    sep = "," if "," in head else (";" if ";" in head else ("\t" if "\t" in head else ","))
    columns = [c.strip().strip('"') for c in head.split(sep)]
    if any(is_number(c) for c in columns if c):
        raise ReaderError(
            f"{path}: line {head_row + 1} should be the column row (t, <marker>_x, <marker>_y, <marker>_z, FSR names) "
            f"but holds numbers ({head[:40]!r}); add the column row (docs/formats.md)"
        )
    time_col, markers, other = _classify_columns(path, columns)
    names = list(markers)
    a = _numbers(path, lines, head_row, sep, len(columns))
    t, time_from = _frame_times(path, a, columns, time_col, settings)
    points = np.stack([a[:, [markers[n]["x"], markers[n]["y"], markers[n]["z"]]] for n in names], axis=1)
    partial = np.isnan(points).any(axis=-1) & ~np.isnan(points).all(axis=-1)
    mm = map_markers(names, len(names), layout, path)
    if units is not None:
        unit, unit_from = units, "argument"
    elif "units" in settings:
        unit, unit_from = settings["units"], "'# units:' line"
    else:
        unit, unit_from = "m", "default (no '# units:' line)"
    scale = unit_scale(unit, path, "the units argument" if units else "'# units:' line")
    other_labels = [columns[k] for k in other]
    fsr_map = map_fsr(other_labels, layout, path, sorted({h for h, _ in mm.index}))
    fsr = a[:, other] if fsr_map else None
    meta = {
        "format": "dualgrasp-csv",
        "reader": "drivers.csv",
        "units": unit,
        "units_from": unit_from,
        "time_from": time_from,
        "partial_samples": str(int(partial.sum())),
        "csv_version": "1" if any(ln.strip() == FORMAT_LINE for ln in lines[:head_row]) else "unstated",
    }
    for k, v in settings.items():
        if k not in ("units", "rate_hz", "dualgrasp-csv"):
            meta[f"csv_{k}"] = v
    return build_recording(path, t, points, mm, scale, layout, fsr=fsr, fsr_map=fsr_map, fsr_labels=other_labels, meta=meta,
                           labels=names)


def _lines_and_settings(path: Path) -> tuple[list[str], dict[str, str], int]:
    """The file's lines, its ``# key: value`` settings, and the index of the column row (after the comments)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ReaderError(f"{path}: is not UTF-8 text; it is not a CSV file (or was saved in another encoding)") from None
    if "\x00" in text:
        raise ReaderError(f"{path}: holds binary data (NUL bytes); it is not a CSV text file")
    lines = text.splitlines()
    settings: dict[str, str] = {}
    i = 0
    while i < len(lines) and (lines[i].startswith("#") or not lines[i].strip()):
        m = re.match(r"#\s*([A-Za-z_][\w ]*?)\s*[:=]\s*(.*?)\s*$", lines[i])
        if m:
            settings[m.group(1).strip().lower().replace(" ", "_")] = m.group(2)
        i += 1
    if i >= len(lines):
        raise ReaderError(f"{path}: no column row (t, <marker>_x, ...) after the comment lines; the file is empty or truncated")
    return lines, settings, i


def _classify_columns(path: Path, columns: list[str]) -> tuple[int | None, dict[str, dict[str, int]], list[int]]:
    """``(time column or None, marker name -> {axis: column}, the other columns)``; every marker needs x, y, z."""
    time_col = next((k for k, c in enumerate(columns) if c.lower() in _TIME_NAMES), None)
    markers: dict[str, dict[str, int]] = {}
    other: list[int] = []
    for k, c in enumerate(columns):
        if k == time_col:
            continue
        m = _AXIS.match(c)
        if m:
            markers.setdefault(m.group(1), {})[m.group(2).lower()] = k
        else:
            other.append(k)
    for n in markers:
        if set(markers[n]) != {"x", "y", "z"}:
            have = ", ".join(f"{n}_{a}" for a in sorted(markers[n]))
            raise ReaderError(f"{path}: marker {n!r} has column(s) {have} but not all of {n}_x, {n}_y, {n}_z")
    if not markers:
        raise ReaderError(
            f"{path}: the column row names no marker columns (<name>_x, <name>_y, <name>_z); it has "
            f"{', '.join(columns[:10])}{' ...' if len(columns) > 10 else ''}"
        )
    return time_col, markers, other


def _numbers(path: Path, lines: list[str], head_row: int, sep: str, n_cols: int) -> np.ndarray:
    """The data rows after the column row as ``[T, n_cols]`` float64 (an empty cell is NaN)."""
    body_lines = [ln for ln in lines[head_row + 1:] if ln.strip() and not ln.startswith("#")]
    if not body_lines:
        raise ReaderError(f"{path}: no data rows after the column row (line {head_row + 1})")
    for j, ln in enumerate(body_lines):
        w = ln.count(sep) + 1
        if w != n_cols:
            raise ReaderError(
                f"{path}: data row {j + 1} ({_line_of(lines, ln, head_row + 1)}) has {w} cells, the column row "
                f"{n_cols}; the file is truncated or corrupt"
            )
    empty = re.compile(rf"(?<={re.escape(sep)})(?={re.escape(sep)}|$)|^(?={re.escape(sep)})")
    body = "\n".join(empty.sub("nan", ln.strip().replace('"', "")) for ln in body_lines)
    try:
        return np.loadtxt(io.StringIO(body), delimiter=sep, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        m = re.search(r"row (\d+)", str(exc))
        row = int(m.group(1)) if m else -1  # loadtxt counts rows from 0
        where = (f" in data row {row + 1} ({_line_of(lines, body_lines[row], head_row + 1)})"
                 if 0 <= row < len(body_lines) else "")
        raise ReaderError(f"{path}: a cell is not a number{where} ({exc})") from None


def _frame_times(path: Path, a: np.ndarray, columns: list[str], time_col: int | None,
                 settings: dict[str, str]) -> tuple[np.ndarray, str]:
    """``(t [T] seconds, where they came from)``: the time column, else the row number over ``# rate_hz``."""
    if time_col is not None:
        return a[:, time_col], f"column {columns[time_col]!r}"
    if "rate_hz" in settings:
        try:
            rate = float(settings["rate_hz"])
        except ValueError:
            raise ReaderError(f"{path}: '# rate_hz: {settings['rate_hz']}' is not a number") from None
        if not rate > 0:
            raise ReaderError(f"{path}: '# rate_hz: {settings['rate_hz']}' must be positive")
        return np.arange(a.shape[0], dtype=np.float64) / rate, "row number / rate_hz"
    raise ReaderError(
        f"{path}: no time column ({', '.join(_TIME_NAMES)}) and no '# rate_hz: <Hz>' line; the frame times are unknown"
    )


def _line_of(lines: list[str], line: str, start: int) -> str:
    for k in range(start, len(lines)):
        if lines[k] is line or lines[k] == line:
            return f"line {k + 1}"
    return "line ?"


def _cell(v: float) -> str:
    return "" if v != v else repr(v)


def write(rec: Recording, path: str | Path, *, units: str = "m") -> Path:
    """Write ``rec`` in the dualgrasp CSV form (default names, one row per frame).

    The object markers, if any, follow the diodes as ``<name>_x, <name>_y, <name>_z`` columns named by their
    canonical names in ``rec.layout`` (read them back with a layout that names them).

    Parameters
    ----------
    rec : Recording
    path : str or Path
    units : {"m", "cm", "mm"}
        Length unit of the file (``# units:`` line). In metres the round trip is exact (shortest round-trip
        decimal of every float64); in mm each value is multiplied by 1000 and comes back within one ulp.

    Returns
    -------
    Path
    """
    path = Path(path)
    if not isinstance(rec, Recording):
        raise ReaderError(f"{path}: write() needs a Recording, got {type(rec).__name__}")
    key = units.strip().lower()
    if key not in UNITS:
        raise ReaderError(f"{path}: cannot write in unit {units!r}; use m, cm or mm")
    factor = 1.0 / UNITS[key]
    T = rec.n_frames
    cols = ["t"] + [f"{role_name(h, r)}_{a}" for h in range(2) for r in range(len(DIODE_ROLES)) for a in "xyz"]
    parts = [rec.t[:, None], (rec.diodes * factor if factor != 1.0 else rec.diodes).reshape(T, -1)]
    if rec.object_markers is not None:
        cols += [f"{n}_{a}" for n in rec.layout.object_marker_names() for a in "xyz"]
        parts.append((rec.object_markers * factor if factor != 1.0 else rec.object_markers).reshape(T, -1))
    if rec.fsr is not None:
        cols += [fsr_name(h, f) for h in range(2) for f in range(len(FINGERS))]
        parts.append(rec.fsr.reshape(T, -1))
    table = np.concatenate(parts, axis=1)
    header = [FORMAT_LINE, f"# units: {key}", f"# rate_hz: {rec.rate:.12g}"]
    src = str(rec.meta.get("source", "")).replace("\n", " ")
    if src:
        header.append(f"# source: {src}")
    with atomic_write(path, "the CSV file") as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("\n".join(header) + "\n" + ",".join(cols) + "\n")
        for row in table.tolist():
            fh.write(",".join(map(_cell, row)) + "\n")
    return path
