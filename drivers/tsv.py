"""Qualisys Track Manager (QTM) TSV exports of 3D marker data.

The file (``docs/formats.md``): header lines ``KEY<TAB>value...`` (``NO_OF_FRAMES``, ``FREQUENCY``,
``NO_OF_MARKERS``, ``MARKER_NAMES`` ..., optionally ``FILE_VERSION``, ``TIME_STAMP``, ``EVENT``), then, in exports
with the "Frame/Time" option, a column row ``Frame  Time  <name> X  <name> Y  <name> Z ...`` (QTM writes a
trailing tab after it), then one row per frame. Older exports and exports without that option have no column
row: the rows hold only ``X Y Z`` per marker, in ``MARKER_NAMES`` order.

- Markers the layout's ``[object]`` section names become ``Recording.object_markers``; others the layout
  does not name are ignored.
- Units: QTM writes millimetres; ``units=`` overrides.
- Unseen samples: an empty cell, ``nan``/``NaN``/``-nan`` (what QTM writes depends on its version and the
  export options), or a marker whose X, Y and Z are all exactly ``0.000`` (older exports' "no data") —
  all of them become NaN; ``meta["zero_as_unseen"]`` counts the zero triplets.
- Time: the ``Time`` column where there is one; otherwise ``(frame - 1) / FREQUENCY`` from the ``Frame``
  column or the row number.
- The 3D file carries no analog data (QTM exports it to a separate ``_a.tsv``): ``fsr`` is ``None``.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np

from dualgrasp_fg.errors import ReaderError
from dualgrasp_fg.layout import GloveLayout
from dualgrasp_fg.recording import Recording

from ._common import build_recording, check_path, is_number, layout_or_default, map_markers, reader_guard, unit_scale

__all__ = ["read"]

_EMPTY = re.compile(r"(?<=\t)(?=\t|$)|^(?=\t)")
_NAN_WORDS = re.compile(r"(?i)(?<![\w.])-?nan(?![\w.])")


def read(path: str | Path, layout: GloveLayout | None = None, *, units: str | None = None) -> Recording:
    """Read a Qualisys QTM TSV export of 3D data into a :class:`Recording`.

    Parameters
    ----------
    path : str or Path
        The ``.tsv`` file.
    layout : GloveLayout, optional
        Maps ``MARKER_NAMES`` onto glove diodes (or ``[index_order]`` for a file without names).
    units : {"mm", "cm", "m"}, optional
        The file's length unit (QTM: ``mm``, the default).

    Returns
    -------
    Recording
        Metres, Z-up (after the layout's ``[axes] up``), NaN where unseen or absent, ``fsr=None``.

    Raises
    ------
    ReaderError
        Missing header keys, rows with the wrong number of cells, non-numeric cells (with the line number),
        a file shorter than ``NO_OF_FRAMES``, no layout marker found.
    """
    path = check_path(path, "Qualisys TSV")
    layout = layout_or_default(layout)
    with reader_guard(path, "Qualisys TSV"):
        return _read(path, layout, units)


def _read(path: Path, layout: GloveLayout, units: str | None) -> Recording:
    lines, header, i = _header(path)
    names = [n.strip() for n in header.get("MARKER_NAMES", [])]
    freq, n_frames_hdr = _header_numbers(path, header)
    columns = None
    if i < len(lines) and lines[i].startswith("Frame"):
        columns = [c.strip() for c in lines[i].rstrip("\t").split("\t")]
        i += 1
    data_lines = [ln for ln in lines[i:] if ln.strip()]
    if not data_lines:
        raise ReaderError(f"{path}: no data rows after the header (line {i + 1}); the export is empty or truncated")
    names, time_col, frame_col, starts, n_cols = _marker_columns(path, columns, names)
    a = _numbers(path, data_lines, i + 1, n_cols, f"{'Frame, Time and ' if columns else ''}X, Y, Z of {len(names)} markers")
    T = a.shape[0]
    if n_frames_hdr is not None and T < n_frames_hdr:
        raise ReaderError(
            f"{path}: the file is truncated: NO_OF_FRAMES is {n_frames_hdr} but it holds {T} data rows; re-export it"
        )
    points = np.stack([a[:, k:k + 3] for k in starts], axis=1)  # [T, M, 3]
    zero = np.all(points == 0.0, axis=-1)
    points[zero] = np.nan
    points[~np.isfinite(points).all(axis=-1)] = np.nan
    t, time_from = _frame_times(path, a, time_col, frame_col, freq)
    mm = map_markers(names, len(names), layout, path)
    unit = units or "mm"
    scale = unit_scale(unit, path, "the units argument" if units else "QTM TSV (always mm)")
    meta = {
        "format": "qualisys-tsv",
        "reader": "drivers.tsv",
        "units": unit,
        "units_from": "argument" if units else "QTM TSV exports are in mm",
        "time_from": time_from,
        "zero_as_unseen": str(int(zero.sum())),
        "frequency_hz": "" if freq is None else f"{freq:g}",
    }
    return build_recording(path, t, points, mm, scale, layout, meta=meta, labels=names)


def _header(path: Path) -> tuple[list[str], dict[str, list[str]], int]:
    """The file's lines, its ``KEY<TAB>value...`` header, and the index of the first line after it."""
    try:
        text = path.read_text(encoding="utf-8-sig", errors="strict")
    except UnicodeDecodeError:
        text = path.read_text(encoding="latin-1")
    if "\x00" in text:
        raise ReaderError(f"{path}: holds binary data (NUL bytes); it is not a QTM TSV text export")
    lines = text.splitlines()
    header: dict[str, list[str]] = {}
    i = 0
    while i < len(lines):
        cells = lines[i].rstrip("\t").split("\t")
        key = cells[0].strip()
        if not key or is_number(key) or key in ("Frame", "Time"):
            break
        if re.fullmatch(r"[A-Z][A-Z0-9_]*", key) is None:
            raise ReaderError(
                f"{path}: line {i + 1} ({lines[i][:40]!r}) is neither a QTM header line (KEY<TAB>value) nor a data row; "
                "this is not a QTM TSV export"
            )
        header.setdefault(key, cells[1:])
        i += 1
    if "MARKER_NAMES" not in header and i < len(lines) and not lines[i].startswith("Frame"):
        raise ReaderError(
            f"{path}: no MARKER_NAMES header line; export the TSV from QTM with 'Include TSV header' checked"
        )
    return lines, header, i


def _header_numbers(path: Path, header: dict[str, list[str]]) -> tuple[float | None, int | None]:
    """``(FREQUENCY in Hz or None, NO_OF_FRAMES or None)``; an export of other than 3D data is an error."""
    freq = None
    if "FREQUENCY" in header and header["FREQUENCY"]:
        try:
            freq = float(header["FREQUENCY"][0])
        except ValueError:
            freq = None  # "EXT": external timebase; the Time column must give the time
    n_frames_hdr = None
    if header.get("NO_OF_FRAMES"):
        try:
            n_frames_hdr = int(header["NO_OF_FRAMES"][0])
        except ValueError:
            raise ReaderError(f"{path}: NO_OF_FRAMES is {header['NO_OF_FRAMES'][0]!r}, not a whole number") from None
    if "DATA_INCLUDED" in header and header["DATA_INCLUDED"] and header["DATA_INCLUDED"][0].strip().upper() != "3D":
        raise ReaderError(
            f"{path}: DATA_INCLUDED is {header['DATA_INCLUDED'][0]!r}; this reader reads 3D marker exports only"
        )
    return freq, n_frames_hdr


def _marker_columns(path: Path, columns: list[str] | None,
                    names: list[str]) -> tuple[list[str], int | None, int | None, list[int], int]:
    """``(marker names, Time column, Frame column, first (X) column of each marker, columns per row)``.

    Without a column row the rows are X, Y, Z of the MARKER_NAMES in order.
    """
    if columns is not None:
        time_col = columns.index("Time") if "Time" in columns else None
        frame_col = columns.index("Frame") if "Frame" in columns else None
        xcols = [k for k, c in enumerate(columns) if c.endswith(" X")]
        if not names:
            names = [columns[k][:-2] for k in xcols]
        starts = []
        for n in names:
            k = columns.index(f"{n} X") if f"{n} X" in columns else None
            if k is None or k + 2 >= len(columns) or columns[k + 1] != f"{n} Y" or columns[k + 2] != f"{n} Z":
                raise ReaderError(
                    f"{path}: marker {n!r} of MARKER_NAMES has no '{n} X', '{n} Y', '{n} Z' columns in the column row"
                )
            starts.append(k)
        n_cols = len(columns)
    else:
        time_col = frame_col = None
        starts = [3 * k for k in range(len(names))]
        n_cols = 3 * len(names)
    if not names:
        raise ReaderError(f"{path}: the export names no markers (MARKER_NAMES is empty)")
    return names, time_col, frame_col, starts, n_cols


def _numbers(path: Path, data_lines: list[str], first_line: int, n_cols: int, expected: str) -> np.ndarray:
    """The data rows as ``[T, n_cols]`` float64: empty cells and the spellings of NaN are NaN."""
    body = "\n".join(_EMPTY.sub("nan", ln.rstrip("\r")) for ln in data_lines)
    body = _NAN_WORDS.sub("nan", body)
    widths = {len(ln.rstrip("\r").split("\t")) for ln in data_lines}
    if len(widths) > 1 or (widths and max(widths) not in (n_cols, n_cols + 1)):
        for j, ln in enumerate(data_lines):
            w = len(ln.rstrip("\r").split("\t"))
            if w not in (n_cols, n_cols + 1):
                raise ReaderError(
                    f"{path}: data row at line {first_line + j} has {w} cells, expected {n_cols} "
                    f"({expected}); the file is truncated or corrupt"
                )
    try:
        return np.loadtxt(io.StringIO(body), delimiter="\t", dtype=np.float64, ndmin=2, usecols=range(n_cols))
    except ValueError as exc:
        m = re.search(r"row (\d+)", str(exc))
        where = f" at line {first_line + int(m.group(1))}" if m else ""  # loadtxt counts rows from 0
        raise ReaderError(f"{path}: a data cell is not a number{where} ({exc}); the file is corrupt") from None


def _frame_times(path: Path, a: np.ndarray, time_col: int | None, frame_col: int | None,
                 freq: float | None) -> tuple[np.ndarray, str]:
    """``(t [T] seconds, where they came from)``: the Time column, else (Frame - 1) or the row over FREQUENCY."""
    if time_col is not None:
        return a[:, time_col], "Time column"
    if freq is not None and freq > 0:
        frame = a[:, frame_col] if frame_col is not None else np.arange(1, a.shape[0] + 1, dtype=np.float64)
        return (frame - 1.0) / freq, "Frame / FREQUENCY" if frame_col is not None else "row number / FREQUENCY"
    raise ReaderError(f"{path}: neither a Time column nor a numeric FREQUENCY header; the frame times are unknown")
