"""Helpers shared by the file readers (``drivers.c3d``, ``drivers.tsv``, ``drivers.csv``, ``drivers.xdf``).

Every reader does the same four things at the border, and does them here:

1. map the file's marker labels (or, for files without labels, the marker index order) onto the layout's
   ``(hand, role)`` slots, and its analog/FSR channel names onto ``(hand, finger)`` — :func:`map_markers`,
   :func:`map_fsr`;
2. convert the file's length unit to metres — :func:`unit_scale` (``m``, ``cm``, ``mm``; anything else is a
   :class:`~dualgrasp_fg.errors.ReaderError`), or :func:`infer_unit` where a file says nothing;
3. rotate the file's vertical axis onto the library's +z — :func:`up_rotation` (``[axes] up`` in the layout);
4. build the validated :class:`~dualgrasp_fg.Recording`, NaN for every diode the file does not have, with
   provenance in ``meta`` (which markers were found and which are missing, units, reader) —
   :func:`build_recording`.

Anything unexpected that a third-party parser raises is turned into a ``ReaderError`` naming the file by
:func:`reader_guard`, so that bad input never ends in a traceback from inside ezc3d, c3d, csv or pyxdf.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dualgrasp_fg.errors import DualgraspError, ReaderError
from dualgrasp_fg.layout import DIODE_ROLES, FINGERS, HANDS, GloveLayout, default_layout, fsr_name, role_name
from dualgrasp_fg.readers import check_times
from dualgrasp_fg.recording import Recording

__all__ = [
    "UNITS",
    "MarkerMap",
    "check_path",
    "is_number",
    "reader_guard",
    "unit_scale",
    "infer_unit",
    "up_rotation",
    "map_markers",
    "map_fsr",
    "block_mean",
    "build_recording",
    "layout_or_default",
]

#: metres per unit, by the (lower-cased, stripped) unit strings files use
UNITS: Mapping[str, float] = {
    "m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0,
    "cm": 1e-2, "centimeter": 1e-2, "centimeters": 1e-2, "centimetre": 1e-2, "centimetres": 1e-2,
    "mm": 1e-3, "millimeter": 1e-3, "millimeters": 1e-3, "millimetre": 1e-3, "millimetres": 1e-3,
}


def is_number(s: str) -> bool:
    """Whether the text cell ``s`` parses as a float (a header cell that does is a data row)."""
    try:
        float(s)
        return True
    except ValueError:
        return False


def check_path(path: str | Path, kind: str) -> Path:
    """``path`` as a :class:`Path`, or a ``ReaderError`` if it is missing, a folder or empty."""
    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: no such file")
    if p.is_dir():
        raise ReaderError(f"{p}: is a folder, not a {kind} file")
    if p.stat().st_size == 0:
        raise ReaderError(f"{p}: the file is empty (0 bytes); it is not a {kind} file or it was not written out")
    return p


@contextlib.contextmanager
def reader_guard(path: Path, kind: str) -> Iterator[None]:
    """Turn any exception but our own into a one-line ``ReaderError`` naming the file and the format."""
    try:
        yield
    except DualgraspError:
        raise
    except MemoryError:
        raise ReaderError(f"{path}: out of memory while reading it as {kind}; the file is corrupt or too large") from None
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ReaderError(
            f"{path}: cannot be read as {kind} ({type(exc).__name__}{': ' + msg if msg else ''}); "
            "the file may be truncated, corrupt or of another format"
        ) from None


def unit_scale(unit: str | None, path: Path, where: str) -> float:
    """Metres per file unit for ``unit`` (``"mm"`` -> 0.001); a ``ReaderError`` naming ``where`` otherwise."""
    key = (unit or "").strip().strip("\x00").lower()
    if key in UNITS:
        return UNITS[key]
    raise ReaderError(
        f"{path}: length unit {unit!r} ({where}) is not one this reader knows; expected one of m, cm, mm "
        "(fix the file, or pass units='mm' / units='m' to the reader)"
    )


def infer_unit(points: np.ndarray, marker_map: "MarkerMap") -> str:
    """Guess ``"m"`` or ``"mm"`` for a file that does not say, from the size of the gloves.

    A glove's diodes lie within ~0.25 m of each other, so a median spread (largest distance of a hand's
    markers from their centroid) above 2 file units cannot be metres; with a single marker per hand the
    coordinates' magnitude decides (above 50 units: mm, no capture volume is 50 m across).

    Parameters
    ----------
    points : ndarray, shape [T, M, 3]
        Marker positions in file units, NaN where unseen.
    marker_map : MarkerMap
        Which file markers belong to which hand.
    """
    spreads = []
    for h in range(2):
        cols = [i for (hh, _), i in marker_map.index.items() if hh == h]
        if len(cols) < 2:
            continue
        q = points[:, cols]
        ok = np.isfinite(q[..., 0]).sum(axis=1) >= 2
        if not ok.any():
            continue
        q = q[ok][:: max(1, int(ok.sum()) // 2000)]
        c = np.nanmean(q, axis=1, keepdims=True)
        spreads.append(np.nanmax(np.linalg.norm(q - c, axis=-1), axis=1))
    if spreads:
        return "mm" if float(np.median(np.concatenate(spreads))) > 2.0 else "m"
    cols = list(marker_map.index.values())
    vals = points[:, cols]
    big = float(np.nanmax(np.abs(vals))) if np.isfinite(vals).any() else 0.0
    return "mm" if big > 50.0 else "m"


def up_rotation(up_axis: str) -> np.ndarray:
    """The rotation ``R`` (3x3, det +1) with ``p_library = R @ p_file`` for a file whose vertical is ``up_axis``.

    - ``"z"``: identity.
    - ``"y"`` (Y-up, as many vendors export): a +90 degree turn about x, ``(x, y, z) -> (x, -z, y)``.
    - ``"x"``: the cyclic permutation ``(x, y, z) -> (y, z, x)``.

    In each case the file's up axis becomes +z and the frame stays right-handed.
    """
    if up_axis == "z":
        return np.eye(3)
    if up_axis == "y":
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    if up_axis == "x":
        return np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    raise ReaderError(f"[axes] up = {up_axis!r} is not one of x, y, z")


@dataclass(frozen=True)
class MarkerMap:
    """Where each ``(hand, role)`` is in a file's marker list.

    Attributes
    ----------
    index : dict
        ``(hand, role) -> column`` in the file's marker list, for the diodes the file has.
    labels : dict
        ``(hand, role) -> the file's label`` (or ``"#<index>"`` when mapped by index order).
    by : {"labels", "index_order"}
        How the mapping was made.
    """

    index: Mapping[tuple[int, int], int]
    labels: Mapping[tuple[int, int], str]
    by: str


def _expected_names(layout: GloveLayout, n: int = 6) -> str:
    names = [name for h in range(2) for r in range(len(DIODE_ROLES)) for name in layout.markers[h][r]]
    more = f", ... ({len(names)} names)" if len(names) > n else ""
    return ", ".join(names[:n]) + more


def _show(labels: Sequence[str], n: int = 12) -> str:
    labels = [str(x) for x in labels]
    more = f", ... ({len(labels)} in all)" if len(labels) > n else ""
    return ", ".join(labels[:n]) + more


def map_markers(labels: Sequence[str] | None, n_markers: int, layout: GloveLayout, path: Path) -> MarkerMap:
    """Map the file's markers onto the layout's diodes.

    With labels, through :meth:`GloveLayout.find_markers`; if none matches and the layout gives
    ``[index_order]``, or if the file has no labels at all, through the layout's index order
    (``index_order[i]`` names the role of marker ``i``). Raises ``ReaderError`` when no diode is found, naming
    the labels the file has and the names the layout looks for.
    """
    labels = [str(x).strip() for x in labels] if labels else []
    if labels and len(labels) < n_markers:
        labels = labels + [""] * (n_markers - len(labels))
    if labels:
        found = layout.find_markers(labels[:n_markers])
        if found:
            return MarkerMap(index=found, labels={k: labels[i] for k, i in found.items()}, by="labels")
    if layout.index_order is not None:
        roles = {role_name(h, r): (h, r) for h in range(2) for r in range(len(DIODE_ROLES))}
        found = {}
        for i, name in enumerate(layout.index_order):
            if name and i < n_markers:
                found[roles[name]] = i
        if not found:
            raise ReaderError(
                f"{path}: the layout {layout.name!r} maps markers by index ([index_order]) but the file has only "
                f"{n_markers} markers; none of the indices it names exists"
            )
        return MarkerMap(index=found, labels={k: f"#{i}" for k, i in found.items()}, by="index_order")
    if not labels:
        raise ReaderError(
            f"{path}: the file has {n_markers} markers but no marker labels, so they cannot be matched to glove "
            "diodes; give a layout file whose [index_order] markers = [\"L_THUMB\", ...] names the role of each "
            "marker in file order (--layout LAYOUT.toml)"
        )
    raise ReaderError(
        f"{path}: none of the markers the layout {layout.name!r} names is in the file (the file has {_show(labels)}; the "
        f"layout looks for {_expected_names(layout)}); write a LAYOUT.toml that maps these labels onto the roles "
        "and pass it with --layout"
    )


def map_fsr(labels: Sequence[str] | None, layout: GloveLayout, path: Path,
            hands_present: Sequence[int]) -> dict[tuple[int, int], int] | None:
    """Map analog/FSR channel labels onto ``(hand, finger)``; ``None`` when the file has no FSR channel at all.

    A hand must have all five channels or none: a partial set is a ``ReaderError`` naming the missing ones.
    A hand with no channel while its glove's markers are in the file is an error too (its grasps could not be
    detected); a hand with neither markers nor channels is simply absent (:func:`build_recording` gives it
    zero force, i.e. no contact, and says so in ``meta``), and so is a hand whose five channels the layout maps
    to ``""`` (a glove without FSR).
    """
    if not labels:
        return None
    found = layout.find_fsr([str(x).strip() for x in labels])
    if not found:
        return None
    for h in range(2):
        have = [f for f in range(len(FINGERS)) if (h, f) in found]
        missing = [f for f in range(len(FINGERS)) if (h, f) not in found]
        if have and missing:
            names = ", ".join(
                f"{FINGERS[f]} ({'/'.join(layout.fsr[h][f]) or 'no name in the layout'})" for f in missing
            )
            raise ReaderError(
                f"{path}: the {HANDS[h]} glove's FSR channels are incomplete: {len(have)} of 5 found, missing {names}; "
                f"the channels in the file are {_show(labels)}; fix the channel names in the layout ([fsr.{HANDS[h]}])"
            )
        declared_none = all(not layout.fsr[h][f] for f in range(len(FINGERS)))
        if not have and h in hands_present and not declared_none:
            other = HANDS[1 - h]
            raise ReaderError(
                f"{path}: the {other} glove has FSR channels but the {HANDS[h]} glove, whose markers are in the file, "
                f"has none (looked for {', '.join(n for f in range(5) for n in layout.fsr[h][f][:1])}); the file's "
                f"analog channels are {_show(labels)}; map them in the layout ([fsr.{HANDS[h]}]), or map all five to "
                "\"\" there to say this glove has no FSR"
            )
    return found


def block_mean(samples: np.ndarray, n_frames: int, path: Path, what: str = "analog") -> np.ndarray:
    """Resample ``samples`` ``[C, n_frames * k]`` to ``[n_frames, C]`` by the mean of each frame's ``k`` samples.

    C3D stores ``k`` analog samples per point frame (the analog rate is ``k`` times the point rate); the
    samples of frame ``i`` are ``i*k .. i*k + k - 1``. Their mean is a box filter over the frame interval (it
    does not alias the way picking one sample would), and it returns the value exactly when the samples were
    written by sample-and-hold (every sample of the frame the same), which is what :func:`drivers.c3d.write` does.
    """
    samples = np.asarray(samples, dtype=np.float64)
    if samples.ndim != 2:
        raise ReaderError(f"{path}: {what} data has shape {list(samples.shape)}, expected [channels, samples]")
    C, S = samples.shape
    if n_frames <= 0 or S % n_frames != 0:
        raise ReaderError(
            f"{path}: {what} data has {S} samples per channel for {n_frames} frames, not a whole number per frame; "
            "the file is truncated or its analog rate is not a multiple of the marker rate"
        )
    k = S // n_frames
    return samples.reshape(C, n_frames, k).mean(axis=2).T


def _round_rate(rate: float) -> str:
    return f"{rate:.6g}" if math.isfinite(rate) else "nan"


def build_recording(
    path: Path,
    t: np.ndarray,
    points: np.ndarray,
    marker_map: MarkerMap,
    scale: float,
    layout: GloveLayout,
    *,
    fsr: np.ndarray | None = None,
    fsr_map: Mapping[tuple[int, int], int] | None = None,
    fsr_labels: Sequence[str] | None = None,
    meta: Mapping[str, str] | None = None,
    labels: Sequence[str] | None = None,
) -> Recording:
    """Assemble the validated :class:`Recording` from what a reader parsed.

    Parameters
    ----------
    path : Path
        The file (``meta["source"]``).
    t : ndarray, shape [T]
        Seconds.
    points : ndarray, shape [T, M, 3]
        Marker positions in the file's units and axes, NaN where unseen (a sample with any coordinate NaN is
        unseen in all three).
    marker_map : MarkerMap
        From :func:`map_markers`.
    scale : float
        Metres per file unit (:func:`unit_scale`).
    layout : GloveLayout
        The layout used; its ``up_axis`` is rotated onto +z (:func:`up_rotation`).
    fsr : ndarray, shape [T, C], optional
        The analog/FSR channels, already at the frame times.
    fsr_map : dict, optional
        ``(hand, finger) -> channel`` from :func:`map_fsr`; ``None`` gives a recording without FSR.
    fsr_labels : sequence of str, optional
        The channel labels (for ``meta``).
    meta : dict, optional
        Reader-specific provenance (``reader``, ``units``, ...), merged into the recording's ``meta``.
    labels : sequence of str, optional
        The file's marker labels (column order of ``points``): the markers among them that the layout's
        ``[object]`` section names become ``Recording.object_markers`` (scaled and rotated as the diodes, NaN
        for one the file lacks); the other unmapped markers stay ignored.
    """
    t = np.asarray(t, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    T = t.shape[0]
    if points.ndim != 3 or points.shape[0] != T or points.shape[2] != 3:
        raise ReaderError(f"{path}: marker data has shape {list(points.shape)}, expected [{T}, markers, 3]")
    if T < 2:
        raise ReaderError(f"{path}: the file holds {T} frame(s); a recording needs at least 2")
    time_name = str((meta or {}).get("time_from", "the frame times (from the file's frame rate)"))
    check_times(path, t, time_name)
    object_map = layout.find_object_markers([str(x).strip() for x in labels]) if labels and layout.object_markers else {}
    column_labels = _column_labels(marker_map, points.shape[1])
    for col in object_map.values():
        column_labels[col] = str(labels[col]) if labels else column_labels[col]
    check_infinite(path, points, column_labels, "marker", axes=True)
    if fsr is not None and fsr_map:
        channels = list(fsr_labels) if fsr_labels else [f"#{c}" for c in range(np.shape(fsr)[-1])]
        check_infinite(path, np.asarray(fsr, dtype=np.float64), channels, "FSR channel")
    diodes = _place_diodes(points, marker_map, scale, layout)
    out_meta = _marker_meta(path, t, diodes, marker_map, layout)
    object_markers = None
    if layout.object_markers:
        object_markers = _place_object_markers(points, object_map, scale, layout)
        out_meta.update(_object_marker_meta(object_markers, object_map, labels or [], layout))
    fsr_out = None
    if fsr is not None and fsr_map:
        fsr_out = _place_fsr(path, t, fsr, fsr_map, fsr_labels)
        out_meta.update(_fsr_meta(fsr_map, fsr_labels))
    else:
        out_meta["fsr_channels"] = ""
    out_meta.update({str(k): str(v) for k, v in (meta or {}).items()})
    return Recording(t=t, diodes=diodes, fsr=fsr_out, layout=layout, meta=out_meta, object_markers=object_markers)


def check_infinite(path: Path, values: np.ndarray, labels: Sequence[str], kind: str, axes: bool = False) -> None:
    """An infinite cell is an error naming the file, the frame and the column (NaN/empty stays "unseen").

    ``values`` is ``[T, C]`` (or ``[T, C, 3]`` with ``axes``: x, y, z of each of C markers).
    """
    where = np.argwhere(np.isinf(values))
    if where.size == 0:
        return
    i, c = int(where[0][0]), int(where[0][1])
    label = labels[c] if c < len(labels) else f"#{c}"
    column = f"{label}_{'xyz'[int(where[0][2])]}" if axes and where.shape[1] > 2 else label
    raise ReaderError(f"{path}: frame {i} (data row {i + 1}), {kind} {column}: the value is {values[tuple(where[0])]}; "
                      "an unseen sample must be empty or NaN, not infinite; fix or blank that cell")


def _column_labels(marker_map: MarkerMap, n_markers: int) -> list[str]:
    """The file's label of each marker column (``#k`` for a column the layout does not map)."""
    names = [f"#{k}" for k in range(n_markers)]
    for key, col in marker_map.index.items():
        if col < n_markers:
            names[col] = str(marker_map.labels.get(key, names[col]))
    return names


def _place_diodes(points: np.ndarray, marker_map: MarkerMap, scale: float, layout: GloveLayout) -> np.ndarray:
    """``[T, 2, 9, 3]`` metres, +z up: each mapped marker scaled and rotated; a sample with a NaN is unseen."""
    R = up_rotation(layout.up_axis)
    diodes = np.full((points.shape[0], 2, len(DIODE_ROLES), 3), np.nan)
    for (h, r), i in marker_map.index.items():
        p = points[:, i, :] * scale
        if layout.up_axis != "z":
            p = p @ R.T
        p[~np.isfinite(p).all(axis=1)] = np.nan
        diodes[:, h, r, :] = p
    return diodes


def _place_object_markers(points: np.ndarray, object_map: Mapping[int, int], scale: float,
                          layout: GloveLayout) -> np.ndarray:
    """``[T, M, 3]`` metres, +z up: the object markers the layout names, NaN for one the file lacks."""
    R = up_rotation(layout.up_axis)
    out = np.full((points.shape[0], len(layout.object_markers), 3), np.nan)
    for j, i in object_map.items():
        p = points[:, i, :] * scale
        if layout.up_axis != "z":
            p = p @ R.T
        p[~np.isfinite(p).all(axis=1)] = np.nan
        out[:, j] = p
    return out


def _object_marker_meta(markers: np.ndarray, object_map: Mapping[int, int], labels: Sequence[str],
                        layout: GloveLayout) -> dict[str, str]:
    """Which of the layout's object markers the file has (``name=label``), lacks, or has but never sees."""
    names = layout.object_marker_names()
    seen = np.isfinite(markers[..., 0]).any(axis=0)
    return {
        "object_markers_found": ",".join(f"{names[j]}={labels[i]}" for j, i in sorted(object_map.items())),
        "object_markers_missing": ",".join(n for j, n in enumerate(names) if j not in object_map),
        "object_markers_never_seen": ",".join(n for j, n in enumerate(names) if j in object_map and not seen[j]),
    }


def _marker_meta(path: Path, t: np.ndarray, diodes: np.ndarray, marker_map: MarkerMap,
                 layout: GloveLayout) -> dict[str, str]:
    """The recording's provenance: file, rate, layout, and which diodes were found, missing or never seen."""
    T = t.shape[0]
    seen = np.isfinite(diodes[..., 0])
    found = [(h, r) for h in range(2) for r in range(len(DIODE_ROLES)) if (h, r) in marker_map.index]
    missing = [role_name(h, r) for h in range(2) for r in range(len(DIODE_ROLES)) if (h, r) not in marker_map.index]
    never = [role_name(h, r) for (h, r) in found if not seen[:, h, r].any()]
    hands_present = [h for h in range(2) if seen[:, h].any()]
    return {
        "source": str(path),
        "rate_hz": _round_rate(float(1.0 / np.median(np.diff(t)))) if T > 1 else "nan",
        "up_axis": layout.up_axis,
        "layout": layout.name,
        "markers_by": marker_map.by,
        "markers_found": ",".join(f"{role_name(h, r)}={marker_map.labels[(h, r)]}" for h, r in found),
        "markers_missing": ",".join(missing),
        "markers_never_seen": ",".join(never),
        "hands": ",".join(HANDS[h] for h in hands_present),
    }


def _place_fsr(path: Path, t: np.ndarray, fsr: np.ndarray, fsr_map: Mapping[tuple[int, int], int],
               fsr_labels: Sequence[str] | None) -> np.ndarray:
    """``[T, 2, 5]``: each mapped channel in its finger's place, zero where a finger has none; a non-finite
    reading is a ``ReaderError`` naming the channel and the first frame."""
    T = t.shape[0]
    fsr = np.asarray(fsr, dtype=np.float64)
    if fsr.ndim != 2 or fsr.shape[0] != T:
        raise ReaderError(f"{path}: FSR data has shape {list(fsr.shape)}, expected [{T}, channels]")
    fsr_out = np.zeros((T, 2, len(FINGERS)))
    for (h, f), c in fsr_map.items():
        col = fsr[:, c]
        bad = ~np.isfinite(col)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            name = fsr_labels[c] if fsr_labels is not None else fsr_name(h, f)
            raise ReaderError(
                f"{path}: FSR channel {name!r} ({HANDS[h]} {FINGERS[f]}) is {col[i]} at frame {i} (t={t[i]:.4f} s) "
                f"and in {int(bad.sum())} frame(s) in all; FSR readings must be finite"
            )
        fsr_out[:, h, f] = col
    return fsr_out


def _fsr_meta(fsr_map: Mapping[tuple[int, int], int], fsr_labels: Sequence[str] | None) -> dict[str, str]:
    """Which file channel feeds which finger, and the hands without a glove."""
    out = {"fsr_channels": ",".join(
        f"{fsr_name(h, f)}={fsr_labels[c] if fsr_labels is not None else c}" for (h, f), c in sorted(fsr_map.items())
    )}
    absent = [HANDS[h] for h in range(2) if not any((h, f) in fsr_map for f in range(len(FINGERS)))]
    if absent:
        out["fsr_absent_hands"] = ",".join(absent) + " (no glove in the file: zero force, no contact)"
    return out


def layout_or_default(layout: GloveLayout | None) -> GloveLayout:
    """``layout`` or the default one; a ``ReaderError`` if it is not a GloveLayout."""
    if layout is None:
        return default_layout()
    if not isinstance(layout, GloveLayout):
        raise ReaderError(
            f"layout must be a GloveLayout (dualgrasp_fg.load_layout('LAYOUT.toml')), not {type(layout).__name__}"
        )
    return layout
