"""Reading a recording of any supported format, the reader chosen by the file's extension.

:func:`read_recording` is what the command line, the notebooks and users' scripts call. Readers come from
three places, later ones winning for the same extension:

1. the library's own: HDF5 (``.h5``, ``.hdf5``, :func:`dualgrasp_fg.io.load_recording`);
2. package entry points of the group ``dualgrasp_fg.readers`` (name: the extension without the dot, value:
   ``"module:function"``). This project declares its drivers there in ``pyproject.toml``
   (``c3d = "drivers.c3d:read"``, ...), and any installed package can add a format the same way;
3. :func:`register_reader`, for a format of one's own in a running program.

The library never imports ``drivers`` (drivers build Recordings; see DESIGN.md). The one place that names
them is :data:`PROJECT_READERS`: the same entries as ``pyproject.toml`` declares, consulted only for the
extensions no installed entry point provides (a source tree on ``PYTHONPATH``, or an install made before the
entry points existed). Like an entry point, a reader is imported only when a file of its extension is read.

A reader is ``fn(path: Path, layout: GloveLayout | None) -> Recording``; ``layout`` is None for the reader's
default (names of the README's default glove layout).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import DualgraspError, ReaderError
from .layout import GloveLayout, load_layout

if TYPE_CHECKING:
    from .recording import Recording

__all__ = ["ENTRY_POINT_GROUP", "PROJECT_READERS", "RATE_RANGE", "Reader", "check_times", "read_recording", "reader_extensions", "reader_for", "register_reader"]

#: a reader of one file format: ``fn(path, layout) -> Recording``
Reader = Callable[[Path, "GloveLayout | None"], "Recording"]

#: the entry-point group of readers; each entry's name is an extension without its dot
ENTRY_POINT_GROUP = "dualgrasp_fg.readers"

#: this project's drivers, as ``pyproject.toml`` declares them in :data:`ENTRY_POINT_GROUP` (extension
#: without the dot -> ``"module:function"``); used only where no installed entry point gives the extension
PROJECT_READERS: dict[str, str] = {
    "c3d": "drivers.c3d:read",
    "tsv": "drivers.tsv:read",
    "csv": "drivers.csv:read",
    "xdf": "drivers.xdf:read",
    "xdfz": "drivers.xdf:read",
}

#: readers given to :func:`register_reader` in this process (extension with its dot, lower case)
_REGISTERED: dict[str, Reader] = {}


def _ext(ext: str) -> str:
    """``".C3D"``, ``"c3d"`` -> ``".c3d"``."""
    e = str(ext).strip().lower()
    if not e.strip("."):
        raise ValueError(f"a reader's extension must be a non-empty string such as '.c3d', got {ext!r}")
    return e if e.startswith(".") else "." + e


#: [Hz] the frame rates a motion-capture recording can have; outside, the time column is in another unit
RATE_RANGE = (1.0, 10_000.0)
#: seconds per unit of the time units a file may hold by mistake, for the suggestion in the message
_TIME_UNITS = (("milliseconds", 1e-3), ("microseconds", 1e-6), ("nanoseconds", 1e-9), ("minutes", 60.0),
               ("hours", 3600.0))


def check_times(path: Path, t: np.ndarray, where: str) -> None:
    """The frame times must be finite seconds at a plausible rate (:data:`RATE_RANGE`).

    A median frame interval that gives a rate outside 1 Hz – 10 kHz is an error naming the time column and
    the unit the values look like (e.g. milliseconds: a 480 Hz recording in ms reads as 0.48 Hz).
    """
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ReaderError(f"{path}: {where}: frame {i} (data row {i + 1}) has time {t[i]}; every frame needs a "
                          "finite time in seconds")
    dt = np.diff(t)
    step = float(np.median(dt)) if dt.size else 0.0
    if not step > 0:
        return  # not increasing: Recording names the first frame that goes back
    rate = 1.0 / step
    lo, hi = RATE_RANGE
    if lo <= rate <= hi:
        return
    guess = next((name for name, s in _TIME_UNITS if lo <= rate / s <= hi), None)
    hint = (f"it looks like {guess}; convert it to seconds" if guess
            else "check its unit (seconds are expected)")
    raise ReaderError(f"{path}: {where}: the frame times give {rate:.4g} Hz (median step {step:.4g}), outside "
                      f"{lo:g} Hz - {hi:g} Hz; {hint}")


def read_hdf5(path: Path, layout: GloveLayout | None = None) -> Recording:
    """A native HDF5 recording; its ``meta["source"]`` becomes ``path`` (the stored one is kept as ``"origin"``).

    Messages then name the file the user gave, while the recording's own provenance stays readable.
    """
    from .io import load_recording

    rec = load_recording(path)
    check_times(Path(path), rec.t, "/t")
    meta = {**rec.meta, "source": str(path)}
    if rec.meta.get("source") and rec.meta.get("source") != str(path):
        meta["origin"] = rec.meta["source"]
    if layout is None:
        return dataclasses.replace(rec, meta=meta)
    markers, truth = _object_markers_by_name(rec, layout)
    return dataclasses.replace(rec, meta=meta, layout=layout, object_markers=markers, truth=truth)


def _object_markers_by_name(rec: Recording, layout: GloveLayout):
    """``(object_markers, truth)`` of ``rec`` for another ``layout``: its markers in the order ``layout`` names
    them, matched by their stored names (a marker the file lacks is NaN throughout; ``None`` when the layout names
    none), and the truth with its body-frame markers in that order (``None`` there unless the file has them all)."""
    if rec.layout.object_markers == layout.object_markers:
        return rec.object_markers, rec.truth
    src = rec.object_markers
    found = layout.find_object_markers(rec.layout.object_marker_names()) if src is not None else {}
    truth = rec.truth
    if truth is not None and truth.object_markers is not None:
        whole = len(found) == len(layout.object_markers) > 0
        order = [found[j] for j in range(len(layout.object_markers))] if whole else []
        truth = dataclasses.replace(truth, object_markers=truth.object_markers[order] if whole else None)
    if not layout.object_markers:
        return None, truth
    out = np.full((rec.n_frames, len(layout.object_markers), 3), np.nan)
    if src is not None:
        for j, i in found.items():
            out[:, j] = src[:, i]
    return out, truth


def _sources() -> dict[str, Reader | EntryPoint]:
    """Every known extension and its reader (a callable, or an entry point not loaded yet)."""
    found: dict[str, Reader | EntryPoint] = {".h5": read_hdf5, ".hdf5": read_hdf5}
    for name, ref in PROJECT_READERS.items():
        found[_ext(name)] = EntryPoint(name=name, value=ref, group=ENTRY_POINT_GROUP)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found[_ext(ep.name)] = ep
    found.update(_REGISTERED)
    return found


def reader_extensions() -> list[str]:
    """The extensions :func:`read_recording` knows (with their dots, sorted)."""
    return sorted(_sources())


def register_reader(ext: str, fn: Reader, *, replace: bool = False) -> None:
    """Let :func:`read_recording` read files ending in ``ext`` with ``fn(path, layout) -> Recording``.

    Parameters
    ----------
    ext : str
        The extension, with or without its dot, any case (``".trc"``).
    fn : callable
        The reader; ``layout`` is a :class:`~dualgrasp_fg.layout.GloveLayout` or None.
    replace : bool
        Whether ``fn`` may replace a reader that is already known for ``ext`` (the project's or an entry
        point's included); without it that is a ``ValueError``.
    """
    if not callable(fn):
        raise TypeError(f"register_reader({ext!r}, ...): the reader must be callable, got {type(fn).__name__}")
    e = _ext(ext)
    if not replace and e in _sources():
        raise ValueError(f"a reader for {e!r} is already known; pass replace=True to replace it")
    _REGISTERED[e] = fn


def _layout(layout: str | os.PathLike | GloveLayout | None) -> GloveLayout | None:
    if layout is None or isinstance(layout, GloveLayout):
        return layout
    if isinstance(layout, (str, os.PathLike)):
        return load_layout(Path(layout)) if str(layout) else None
    raise ReaderError(f"layout must be a path to a LAYOUT.toml or a GloveLayout, got {type(layout).__name__}")


def read_recording(path: str | os.PathLike, layout: str | os.PathLike | GloveLayout | None = None) -> Recording:
    """Read a recording of any supported format, choosing the reader by the file's extension.

    Parameters
    ----------
    path : str or path-like
        The file: HDF5 (``.h5``, ``.hdf5``), C3D, Qualisys TSV, CSV, XDF, or any extension an entry point or
        :func:`register_reader` added (:func:`reader_extensions` lists them).
    layout : str, path-like, GloveLayout or None
        The glove layout: a ``LAYOUT.toml`` path or a layout; None for the reader's default (for HDF5: the
        layout stored in the file).

    Returns
    -------
    Recording
        ``meta["source"]`` is ``path`` as given.

    Raises
    ------
    ReaderError
        An unknown extension (the message lists the supported ones), a missing file, or a file its reader
        cannot read.
    DualgraspError
        The reader of that extension cannot be imported in this installation.
    """
    path = Path(path)
    reader = reader_for(path)
    if not path.exists():
        raise ReaderError(f"{path}: no such file")
    return reader(path, _layout(layout))


def reader_for(path: str | os.PathLike) -> Reader:
    """The reader :func:`read_recording` uses for ``path``'s extension (loaded if it is an entry point).

    Raises
    ------
    ReaderError
        An unknown extension (the message lists the supported ones).
    DualgraspError
        The reader of that extension cannot be imported in this installation.
    """
    path = Path(path)
    sources = _sources()
    reader = sources.get(path.suffix.lower())
    if reader is None:
        raise ReaderError(f"{path}: unknown extension {path.suffix!r}; supported: {', '.join(sorted(sources))}")
    # an entry point, told by duck type: once dask is imported, entry_points() may hand out another
    # EntryPoint class (the importlib_metadata backport's), which isinstance would not recognise
    if not callable(reader):
        try:
            return reader.load()
        except (ImportError, AttributeError) as exc:
            raise DualgraspError(f"{path}: the {reader.name} reader ({reader.value}) is not available in this "
                                 f"installation ({exc})") from None
    return reader
