"""XDF files as LabRecorder writes them from Lab Streaming Layer streams (read with pyxdf).

A demonstration is two streams (the convention of :mod:`drivers.lsl`, ``docs/formats.md``):

- a **mocap** stream: channel labels ``<marker>_x``, ``<marker>_y``, ``<marker>_z`` in the stream's
  ``desc/channels/channel/label`` (the separator may also be ``.``, ``:`` or a space; or the channel's
  ``type`` is ``PositionX/Y/Z`` and its ``marker`` names the marker), a ``unit`` per channel (``meters`` /
  ``m``, ``millimeters`` / ``mm``, ``cm``; none means metres, as ``drivers.lsl`` publishes), NaN for an unseen
  diode. A stream without channel labels is read in the default order ``L_THUMB_x ... R_WRIST_z`` if it has
  54 channels, or through the layout's ``[index_order]`` (three channels per marker).
- an **FSR** stream whose channel labels are the layout's FSR names (``L_FSR_THUMB`` ...). The FSR channels
  may also sit in the mocap stream itself.

Which stream is which is decided by the labels: the mocap stream is the one with the most layout markers
(ties: type ``Mocap``/``MoCap``); the FSR stream the one with the most layout FSR channels.

Time. ``t`` are the mocap samples' time stamps in LSL's clock after pyxdf's clock synchronisation and
dejitter (its defaults), so they stay comparable with the other streams of the file. The FSR samples are
resampled to those times by **linear interpolation** between the two FSR samples around each mocap time
(held at the first/last value outside the FSR stream's span), except that an FSR sample within
``fsr_snap`` seconds (default 0.1 ms) of a mocap time is taken as it is — a replay that stamps both streams
alike round-trips exactly.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dualgrasp_fg.errors import ReaderError
from dualgrasp_fg.layout import DIODE_ROLES, GloveLayout
from dualgrasp_fg.recording import Recording

from ._common import (
    MarkerMap,
    build_recording,
    check_path,
    layout_or_default,
    map_fsr,
    map_markers,
    reader_guard,
    unit_scale,
)

__all__ = ["read", "stream_channels"]

_AXES = ("x", "y", "z")
_N_DEFAULT = 2 * len(DIODE_ROLES) * 3


def _first(d, key, default=""):
    try:
        v = d[key]
        return v[0] if isinstance(v, list) else v
    except (KeyError, TypeError, IndexError):
        return default


def stream_channels(stream: dict) -> list[dict[str, str]]:
    """The ``desc/channels/channel`` entries of a pyxdf stream as dicts (``label``, ``unit``, ``type``,
    ``marker``; missing keys are ``""``); an empty list for a stream without channel descriptions."""
    info = stream.get("info", {})
    desc = _first(info, "desc", None)
    chans = _first(desc, "channels", None) if isinstance(desc, dict) else None
    entries = chans.get("channel", []) if isinstance(chans, dict) else []
    out = []
    for e in entries if isinstance(entries, list) else []:
        if not isinstance(e, dict):
            e = {}
        out.append({k: str(_first(e, k, "") or "").strip() for k in ("label", "unit", "type", "marker")})
    return out


def _split_axis(ch: dict[str, str]) -> tuple[str, str] | None:
    lab = ch["label"]
    if len(lab) > 2 and lab[-2] in "_.: " and lab[-1].lower() in _AXES:
        return lab[:-2], lab[-1].lower()
    t = ch["type"].lower()
    if t.startswith("position") and t[-1:] in _AXES:
        return (ch["marker"] or lab), t[-1]
    return None


def _mocap_columns(stream: dict) -> tuple[list[str], dict[str, dict[str, int]], list[dict[str, str]]]:
    chans = stream_channels(stream)
    names: list[str] = []
    per: dict[str, dict[str, int]] = {}
    for i, ch in enumerate(chans):
        s = _split_axis(ch)
        if s is None:
            continue
        base, ax = s
        if base not in per:
            per[base] = {}
            names.append(base)
        per[base][ax] = i
    return names, per, chans


def _name(stream: dict) -> str:
    return f"{_first(stream.get('info', {}), 'name', '?')!r} (type {_first(stream.get('info', {}), 'type', '?')!r})"


def read(path: str | Path, layout: GloveLayout | None = None, *, units: str | None = None,
         fsr_snap: float = 1e-4) -> Recording:
    """Read an XDF file (LabRecorder) with a mocap stream and, optionally, an FSR stream.

    Parameters
    ----------
    path : str or Path
        The ``.xdf`` / ``.xdfz`` file.
    layout : GloveLayout, optional
        Maps channel labels onto glove roles.
    units : {"m", "cm", "mm"}, optional
        Overrides the channels' ``unit`` fields.
    fsr_snap : float
        Seconds: an FSR sample this close to a mocap time stamp is taken as it is (else interpolated).

    Returns
    -------
    Recording
        ``t`` in LSL seconds (mocap time stamps), diodes in metres, ``fsr`` at the mocap times or ``None``.

    Raises
    ------
    ReaderError
        Not an XDF file or corrupt; no stream with the layout's markers; a marker without x, y and z; an
        unknown unit; an empty mocap stream; an incomplete FSR set.
    """
    path = check_path(path, "XDF")
    layout = layout_or_default(layout)
    with reader_guard(path, "XDF"):
        with open(path, "rb") as fh:
            magic = fh.read(4)
        if magic != b"XDF:" and not path.suffix.lower().endswith("z"):
            raise ReaderError(f"{path}: does not start with 'XDF:' (it starts with {magic!r}); it is not an XDF file")
        import pyxdf

        log = logging.getLogger("pyxdf.pyxdf")
        old = log.level
        log.setLevel(logging.CRITICAL)
        try:
            streams, _header = pyxdf.load_xdf(str(path))
        finally:
            log.setLevel(old)
        return _to_recording(path, streams, layout, units, fsr_snap)


def _to_recording(path: Path, streams: list, layout: GloveLayout, units: str | None, fsr_snap: float) -> Recording:
    if not streams:
        raise ReaderError(f"{path}: the XDF file holds no streams")
    mocap, names, per, chans, found, mm = _mocap_stream(path, streams, layout)
    for n in names:
        if set(per[n]) != set(_AXES):
            if found is None or any(names[i] == n for i in found.values()):
                raise ReaderError(
                    f"{path}: stream {_name(mocap)}: marker {n!r} has only coordinate(s) {sorted(per[n])}, not x, y and z"
                )
    if found is not None:
        mm = map_markers(names, len(names), layout, path)
    t, points, unit_seen = _mocap_samples(path, mocap, names, per, chans, mm)
    T = t.shape[0]
    unit, unit_from = _mocap_unit(path, mocap, units, unit_seen)
    scale = unit_scale(unit, path, "the units argument" if units is not None else f"stream {_name(mocap)} channel unit")
    sel = np.arange(T)
    if np.any(np.diff(t) <= 0):  # out-of-order or repeated stamps: sort, keep the first of equal stamps
        sel = np.argsort(t, kind="stable")
        sel = sel[np.concatenate([[True], np.diff(t[sel]) > 0])]
        t, points = t[sel], points[sel]
    fsr, fsr_map, fsr_labels, fsr_from = _fsr_at_frames(path, streams, layout, mm, mocap, sel, t, fsr_snap)
    meta = {
        "format": "xdf",
        "reader": "drivers.xdf via pyxdf (clock sync + dejitter)",
        "units": unit,
        "units_from": unit_from,
        "mocap_stream": _name(mocap),
        "t0_lsl": f"{t[0]:.6f}",
        "dropped_samples": str(T - t.shape[0]),
        "fsr_resampling": fsr_from,
        "streams": str(len(streams)),
    }
    return build_recording(path, t, points, mm, scale, layout, fsr=fsr, fsr_map=fsr_map, fsr_labels=fsr_labels, meta=meta)


def _mocap_stream(path: Path, streams: list, layout: GloveLayout):
    """``(stream, marker names, name -> {axis: channel}, channels, found, MarkerMap or None)`` of the mocap
    stream: the one with the most of the layout's markers among its labels (a Mocap type breaks ties), else an
    unlabelled Mocap stream (``found`` None; its MarkerMap by the layout's ``[index_order]`` or the default
    order)."""
    best = None
    for s in streams:
        names, per, chans = _mocap_columns(s)
        found = layout.find_markers(names) if names else {}
        typ = str(_first(s.get("info", {}), "type", "")).lower()
        score = (len(found), typ == "mocap")
        if found and (best is None or score > best[0]):
            best = (score, s, names, per, chans, found)
    if best is not None:
        return (*best[1:], None)
    unlabelled = _unlabelled_mocap(path, streams, layout)
    if unlabelled is not None:
        return unlabelled
    listing = "; ".join(
        f"{_name(s)}: {', '.join(c['label'] for c in stream_channels(s)[:6]) or 'no labels'}" for s in streams
    )
    raise ReaderError(
        f"{path}: no stream carries the markers the layout {layout.name!r} names as <name>_x/_y/_z channels (streams: "
        f"{listing}); write a LAYOUT.toml that maps the channel names and pass it with --layout"
    )


def _unlabelled_mocap(path: Path, streams: list, layout: GloveLayout):
    """The first Mocap stream without channel labels, as :func:`_mocap_stream` returns it; None if there is none.

    Its markers are three channels each, in the layout's ``[index_order]`` or, with 54 channels, the default order.
    """
    for s in streams:
        typ = str(_first(s.get("info", {}), "type", "")).lower()
        n = int(float(_first(s.get("info", {}), "channel_count", "0") or 0))
        labelled = any(c["label"] for c in stream_channels(s))
        if typ == "mocap" and not labelled and n % 3 == 0 and n > 0:
            if layout.index_order is not None:
                mm = map_markers(None, n // 3, layout, path)
            elif n == _N_DEFAULT:
                order = {(h, r): h * len(DIODE_ROLES) + r for h in range(2) for r in range(len(DIODE_ROLES))}
                mm = MarkerMap(index=order, labels={k: f"#{i}" for k, i in order.items()}, by="default order")
            else:
                raise ReaderError(
                    f"{path}: mocap stream {_name(s)} has {n} unlabelled channels; give a layout with "
                    "[index_order] naming the role of each marker (three channels per marker)"
                )
            per = {f"#{k}": {a: 3 * k + j for j, a in enumerate(_AXES)} for k in range(n // 3)}
            return s, list(per), per, [{"unit": ""}] * n, None, mm
    return None


def _mocap_samples(path: Path, mocap, names: list[str], per, chans, mm: MarkerMap):
    """``(t [T] LSL seconds, points [T, M, 3] in the stream's unit, the units of the channels used)``."""
    ts = np.asarray(mocap.get("time_series", []), dtype=np.float64)
    t = np.asarray(mocap.get("time_stamps", []), dtype=np.float64)
    if ts.ndim != 2 or ts.shape[0] == 0 or t.shape[0] != ts.shape[0]:
        raise ReaderError(f"{path}: mocap stream {_name(mocap)} holds no samples; the recording is empty or cut short")
    used = {names[i] for i in mm.index.values()}
    points = np.full((ts.shape[0], len(names), 3), np.nan)
    unit_seen = set()
    for k, n in enumerate(names):
        if n not in used:
            continue
        cols = [per[n][a] for a in _AXES]
        points[:, k, :] = ts[:, cols]
        for c in cols:
            unit_seen.add(chans[c].get("unit", "") if c < len(chans) else "")
    return t, points, unit_seen


def _mocap_unit(path: Path, mocap, units: str | None, unit_seen: set[str]) -> tuple[str, str]:
    """``(unit, where it came from)``: the argument, else the channels' one unit, else metres."""
    if units is not None:
        return units, "argument"
    nonempty = sorted(u for u in unit_seen if u)
    if len(nonempty) > 1:
        scales = {unit_scale(u, path, "channel unit") for u in nonempty}
        if len(scales) > 1:
            raise ReaderError(
                f"{path}: stream {_name(mocap)}: the marker channels mix units {nonempty}; one unit per stream please"
            )
    unit = nonempty[0] if nonempty else "m"
    return unit, "channel unit" if nonempty else "default (no channel unit: metres, as drivers.lsl publishes)"


def _fsr_at_frames(path: Path, streams: list, layout: GloveLayout, mm: MarkerMap, mocap, sel: np.ndarray,
                   t: np.ndarray, fsr_snap: float):
    """``(fsr [T, C] or None, fsr_map, labels, how it was resampled)``: the stream with the most of the layout's
    FSR channels, at the mocap frames ``t`` (its own rows ``sel`` if it is the mocap stream)."""
    fsr = fsr_map = fsr_labels = None
    fsr_from = ""
    hands = sorted({h for h, _ in mm.index})
    best_f = None
    for s in streams:
        labels = [c["label"] for c in stream_channels(s)]
        fm = layout.find_fsr(labels) if any(labels) else {}
        if fm and (best_f is None or len(fm) > len(best_f[1])):
            best_f = (s, fm, labels)
    if best_f is not None:
        s, _, labels = best_f
        fsr_map = map_fsr(labels, layout, path, hands)
        fts = np.asarray(s.get("time_series", []), dtype=np.float64)
        ftt = np.asarray(s.get("time_stamps", []), dtype=np.float64)
        if fts.ndim != 2 or fts.shape[0] == 0:
            raise ReaderError(f"{path}: FSR stream {_name(s)} holds no samples; re-record, or drop the stream")
        if s is mocap:
            fsr = fts[sel]
            fsr_from = "the mocap stream's own channels"
        else:
            fsr = _resample(ftt, fts, t, fsr_snap)
            fsr_from = f"stream {_name(s)}: linear interpolation at the mocap time stamps (snap {fsr_snap:g} s)"
            outside = int(np.sum((t < ftt.min() - fsr_snap) | (t > ftt.max() + fsr_snap)))
            if outside:
                fsr_from += f"; {outside} mocap frame(s) outside the FSR stream's span hold its first/last value"
        fsr_labels = labels
    return fsr, fsr_map, fsr_labels, fsr_from


def _resample(ft: np.ndarray, fv: np.ndarray, t: np.ndarray, snap: float) -> np.ndarray:
    """FSR samples ``fv [N, C]`` at times ``ft [N]`` resampled to ``t [T]`` (module docstring)."""
    order = np.argsort(ft, kind="stable")
    ft, fv = ft[order], fv[order]
    out = np.empty((t.shape[0], fv.shape[1]))
    for c in range(fv.shape[1]):
        out[:, c] = np.interp(t, ft, fv[:, c])
    if snap > 0 and ft.size:
        j = np.clip(np.searchsorted(ft, t), 0, ft.size - 1)
        jm = np.clip(j - 1, 0, ft.size - 1)
        near = np.where(np.abs(ft[jm] - t) < np.abs(ft[j] - t), jm, j)
        hit = np.abs(ft[near] - t) <= snap
        out[hit] = fv[near[hit]]
    return out
