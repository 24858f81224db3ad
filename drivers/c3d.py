"""C3D files: read (ezc3d, with the pure-Python ``c3d`` package as a fallback) and write (ezc3d).

Reading (:func:`read`)
----------------------
- Markers are ``POINT`` data, matched to the glove diodes by their ``POINT:LABELS`` through the layout
  (:meth:`GloveLayout.find_markers`). A file without labels — PhaseSpace writes C3D files whose parameter
  section is empty: no labels, no units — is mapped by marker index through the layout's ``[index_order]``.
- ``POINT:UNITS`` (``m``, ``cm`` or ``mm``) is honoured; another unit is a ``ReaderError``; a file without
  units gets them from the ``units=`` argument or, failing that, inferred from the size of the gloves
  (``meta["units_from"]`` says which).
- Markers the layout's ``[object]`` section names are read into ``Recording.object_markers`` (same units and
  axes as the diodes); markers the layout names nowhere are ignored.
- A negative residual means "not seen": that sample is NaN in x, y and z.
- Timestamps are ``t = (first_frame - 1 + i) / POINT:RATE`` with ``first_frame`` the header's 1-based first
  frame, so a trimmed file keeps its time.
- FSR channels are ``ANALOG`` channels named by the layout's ``[fsr]`` names, sampled at ``k`` times the
  marker rate; they are resampled to the marker rate by the **mean of the k analog samples of each frame**
  (:func:`drivers._common.block_mean`).
- Y-up (or X-up) files are rotated to Z-up when the layout says ``[axes] up = "y"``.
- ezc3d is tried first; where it raises or reads no frames, the ``c3d`` package reads the file from its
  header. A file neither can read, or a file shorter than its header announces, is a ``ReaderError``.

Writing (:func:`write`)
-----------------------
C3D stores every coordinate and analog sample as a 32-bit float, which keeps about 7 significant digits:
a coordinate of 1 m comes back within 6e-8 m (half a float32 step; ``2**-24`` relative), not 1e-9 m. To keep
the full float64 data, :func:`write` (with ``exact=True``, the default) adds for every stored value its float32
rounding residual as an extra analog channel at the marker rate — ``DGLO_<marker>_X/Y/Z``, ``DGLO_<fsr channel>``
— and the timestamps as ``DG_T_HI``/``DG_T_LO``. :func:`read` adds them back (``hi + lo`` carries 48 bits of
mantissa, ~4e-15 relative); other tools see ordinary analog channels they can ignore, and the markers
themselves are standard float32 C3D points in metres. ``exact=False`` writes the plain file.
"""

from __future__ import annotations

import errno
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dualgrasp_fg._output import atomic_write
from dualgrasp_fg.errors import ReaderError
from dualgrasp_fg.layout import DIODE_ROLES, FINGERS, GloveLayout, fsr_name, role_name
from dualgrasp_fg.recording import Recording

from ._common import (
    block_mean,
    build_recording,
    check_path,
    infer_unit,
    layout_or_default,
    map_fsr,
    map_markers,
    reader_guard,
    unit_scale,
)

__all__ = ["read", "write", "LO_PREFIX", "T_HI", "T_LO"]

#: analog-channel prefix of the float32 rounding residuals written by :func:`write`
LO_PREFIX = "DGLO_"
T_HI, T_LO = "DG_T_HI", "DG_T_LO"
_FORMAT = "dualgrasp-c3d"


@dataclass
class _Raw:
    """What either back end parsed, before mapping (file units and axes)."""

    labels: list[str] | None
    points: np.ndarray  # [T, M, 3], NaN where residual < 0
    rate: float
    first_frame0: int  # 0-based first frame
    units: str | None
    analog: np.ndarray | None  # [C, T * k]
    analog_labels: list[str] | None
    announced_frames: int | None
    reader: str


def _param(params: dict, group: str, name: str):
    try:
        return params[group][name]["value"]
    except (KeyError, TypeError):
        return None


def _labels(params: dict, group: str, n: int) -> list[str] | None:
    """``LABELS`` plus ``LABELS2``, ``LABELS3``... (files with more than 255 points split them)."""
    out: list[str] = []
    for key in ["LABELS"] + [f"LABELS{i}" for i in range(2, 10)]:
        v = _param(params, group, key)
        if v is None:
            break
        out.extend(str(x).strip() for x in v)
    if not out:
        return None
    return out[:n] if n else out


def _read_ezc3d(path: Path) -> _Raw:
    import ezc3d

    c = ezc3d.c3d(str(path), extract_forceplat_data=False)
    params = c["parameters"]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # [4, M, T]
    M, T = pts.shape[1], pts.shape[2]
    points = np.transpose(pts[:3], (2, 1, 0)).copy()  # [T, M, 3]
    res = c["data"].get("meta_points", {}).get("residuals") if hasattr(c["data"], "get") else None
    if res is not None and np.size(res):
        res = np.asarray(res, dtype=np.float64).reshape(M, T).T
        points[res < 0] = np.nan
    header = c["header"]["points"]
    rate = float(header["frame_rate"]) if header["frame_rate"] else float(np.ravel(_param(params, "POINT", "RATE") or [0])[0])
    units = _param(params, "POINT", "UNITS")
    units = str(units[0]).strip() if units is not None and len(units) and str(units[0]).strip() else None
    an = np.asarray(c["data"]["analogs"], dtype=np.float64)
    analog = an[0] if an.ndim == 3 and an.shape[1] > 0 and an.shape[2] > 0 else None
    n_an = analog.shape[0] if analog is not None else 0
    announced = _announced_frames(path)  # ezc3d rewrites its header copy to the frames it could read
    import importlib.metadata as md

    try:
        version = md.version("ezc3d")
    except md.PackageNotFoundError:
        version = "?"
    return _Raw(
        labels=_labels(params, "POINT", M), points=points, rate=rate, first_frame0=int(header["first_frame"]),
        units=units, analog=analog, analog_labels=_labels(params, "ANALOG", n_an) if n_an else None,
        announced_frames=announced, reader=f"ezc3d {version}",
    )


def _announced_frames(path: Path) -> int | None:
    """``last - first + 1`` from the file's own 512-byte header (words 4 and 5), or ``None`` if unreadable."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
            if len(head) < 512 or head[1] != 0x50 or head[0] < 2:
                return None
            fh.seek((head[0] - 1) * 512)
            ph = fh.read(4)
        order = ">" if len(ph) == 4 and ph[3] == 86 else "<"  # 84 Intel, 85 DEC, 86 MIPS (big-endian)
        first, last = struct.unpack(order + "HH", head[6:10])
        return int(last) - int(first) + 1 if last >= first else None
    except OSError:
        return None


def _data_bytes(path: Path) -> tuple[int, int] | None:
    """``(bytes in the data section, bytes per frame)`` from the header's point/analog counts, scale (float or
    integer words) and data-start block; ``None`` if the header cannot tell."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(512)
            if len(head) < 512 or head[1] != 0x50 or head[0] < 2:
                return None
            fh.seek((head[0] - 1) * 512)
            ph = fh.read(4)
        order = ">" if len(ph) == 4 and ph[3] == 86 else "<"
        n_points, n_analog = struct.unpack(order + "HH", head[2:6])
        if ph[3] == 85:  # DEC floats: not decoded here
            return None
        (scale,) = struct.unpack(order + "f", head[12:16])
        (data_start,) = struct.unpack(order + "H", head[16:18])
        word = 4 if scale < 0 else 2
        frame_bytes = (4 * n_points + n_analog) * word
        if frame_bytes <= 0 or data_start < 2:
            return None
        return max(0, size - (data_start - 1) * 512), frame_bytes
    except (OSError, struct.error):
        return None


def _read_c3d_package(path: Path) -> _Raw:
    import c3d

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open(path, "rb") as fh:
            r = c3d.Reader(fh)
            try:
                labels = [str(x).strip() for x in r.point_labels]
            except Exception:
                labels = None
            try:
                analog_labels = [str(x).strip() for x in r.analog_labels]
            except Exception:
                analog_labels = None
            unit_param = r.get("POINT:UNITS")
            units = unit_param.string_value.strip() if unit_param is not None else None
            rate = float(r.point_rate)
            first = int(r.first_frame)
            announced = int(r.last_frame) - first + 1
            pts, ans = [], []
            for _, p, a in r.read_frames(copy=True):
                q = np.asarray(p[:, :3], dtype=np.float64).copy()
                q[np.asarray(p[:, 3]) < 0] = np.nan
                pts.append(q)
                ans.append(np.asarray(a, dtype=np.float64))
    T = len(pts)
    points = np.stack(pts) if T else np.zeros((0, 0, 3))
    analog = None
    if T and ans[0].size:
        a = np.stack(ans)  # [T, C, k]
        analog = np.transpose(a, (1, 0, 2)).reshape(a.shape[1], -1)
        if analog_labels is None:
            analog_labels = [f"ANALOG{i + 1}" for i in range(analog.shape[0])]
    import importlib.metadata as md

    try:
        version = md.version("c3d")
    except md.PackageNotFoundError:
        version = "?"
    return _Raw(
        labels=labels or None, points=points, rate=rate, first_frame0=first - 1, units=units or None, analog=analog,
        analog_labels=analog_labels, announced_frames=announced, reader=f"c3d {version}",
    )


def _parse(path: Path) -> _Raw:
    errors = []
    try:
        raw = _read_ezc3d(path)
        if raw.points.shape[0] > 0 and raw.points.shape[1] > 0:
            return raw
        errors.append(f"ezc3d read {raw.points.shape[0]} frames of {raw.points.shape[1]} markers")
    except Exception as exc:
        errors.append(f"ezc3d: {type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}")
    try:
        raw = _read_c3d_package(path)
        raw.reader += f" (fallback: {errors[0]})"
        if raw.points.shape[0] > 0 and raw.points.shape[1] > 0:
            return raw
        errors.append(f"c3d read {raw.points.shape[0]} frames of {raw.points.shape[1]} markers")
    except Exception as exc:
        errors.append(f"c3d: {type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}")
    raise ReaderError(
        f"{path}: cannot be read as C3D ({'; '.join(errors)}); the file is truncated, corrupt or not a C3D file"
    )


def read(path: str | Path, layout: GloveLayout | None = None, *, units: str | None = None) -> Recording:
    """Read a C3D file into a :class:`Recording` (see the module docstring for every rule).

    Parameters
    ----------
    path : str or Path
        The ``.c3d`` file.
    layout : GloveLayout, optional
        Marker/FSR names, ``[axes] up`` and ``[index_order]``; the default layout when omitted.
    units : {"m", "cm", "mm"}, optional
        Overrides ``POINT:UNITS`` (for files whose unit is missing or wrong).

    Returns
    -------
    Recording
        ``diodes [T, 2, 9, 3]`` in metres, Z-up, NaN where unseen or absent; ``fsr [T, 2, 5]`` at the marker
        rate or ``None``; ``meta`` with ``source``, ``reader``, ``units``, ``markers_found``, ``markers_missing``.

    Raises
    ------
    ReaderError
        Unreadable, truncated or corrupt file; no layout marker in it; unknown unit; incomplete FSR set.
    """
    path = check_path(path, "C3D")
    layout = layout_or_default(layout)
    with reader_guard(path, "C3D"):
        raw = _parse(path)
        return _to_recording(path, raw, layout, units)


def _to_recording(path: Path, raw: _Raw, layout: GloveLayout, units: str | None) -> Recording:
    T, M = raw.points.shape[0], raw.points.shape[1]
    if T == 65535:
        held = _data_bytes(path)
        # more than a 512-byte block of padding after 65535 frames: the file holds frames nobody will read
        if held is not None and held[0] - T * held[1] >= 512:
            raise ReaderError(
                f"{path}: the file holds more than 65535 frames (about {held[0] // held[1]}) but C3D's 16-bit frame "
                "count stops at 65535 and the readers read only those; export the recording in parts, or as CSV/HDF5"
            )
    if raw.announced_frames is not None and 0 < raw.announced_frames < 65535 and T < raw.announced_frames:
        raise ReaderError(
            f"{path}: the file is truncated: its header announces {raw.announced_frames} frames but it holds only {T} "
            "complete frames; re-export or re-copy it"
        )
    if not (np.isfinite(raw.rate) and raw.rate > 0):
        raise ReaderError(f"{path}: the marker rate (POINT:RATE / header) is {raw.rate}; the file is corrupt")
    analog_labels = list(raw.analog_labels or [])
    analog = raw.analog
    if analog is not None and len(analog_labels) < analog.shape[0]:
        analog_labels += [f"ANALOG{i + 1}" for i in range(len(analog_labels), analog.shape[0])]
    frames = block_mean(analog, T, path) if analog is not None else None  # [T, C]
    col = {name: i for i, name in enumerate(analog_labels)}
    points = raw.points
    t = (raw.first_frame0 + np.arange(T, dtype=np.float64)) / raw.rate
    precision = "float32"
    if frames is not None and T_HI in col and T_LO in col:
        t = frames[:, col[T_HI]] + frames[:, col[T_LO]]
        precision = "float32 + dualgrasp residual channels"
    labels = raw.labels
    if frames is not None and labels and any(n.startswith(LO_PREFIX) for n in analog_labels):
        points = points.copy()
        for i, lab in enumerate(labels[:M]):
            for k, ax in enumerate("XYZ"):
                j = col.get(f"{LO_PREFIX}{lab}_{ax}")
                if j is not None:
                    points[:, i, k] += frames[:, j]
        precision = "float32 + dualgrasp residual channels"
    fsr_cols = [i for i, n in enumerate(analog_labels) if not (n.startswith(LO_PREFIX) or n in (T_HI, T_LO))]
    fsr_labels = [analog_labels[i] for i in fsr_cols]
    mm = map_markers(labels, M, layout, path)
    if units is not None:
        scale, unit, unit_from = unit_scale(units, path, "the units argument"), units, "argument"
    elif raw.units is not None:
        scale, unit, unit_from = unit_scale(raw.units, path, "POINT:UNITS"), raw.units, "POINT:UNITS"
    else:
        unit = infer_unit(points, mm)
        scale, unit_from = unit_scale(unit, path, "inferred"), "inferred from the glove size (the file has no POINT:UNITS)"
    fsr_map = map_fsr(fsr_labels, layout, path, sorted({h for h, _ in mm.index}))
    fsr = None
    if fsr_map is not None and frames is not None:
        fsr = frames[:, fsr_cols]
        for c in list(fsr_map.values()):
            lo = col.get(f"{LO_PREFIX}{fsr_labels[c]}")
            if lo is not None:
                fsr[:, c] = fsr[:, c] + frames[:, lo]
    k = analog.shape[1] // T if analog is not None and T else 0
    meta = {
        "format": "c3d",
        "reader": f"drivers.c3d via {raw.reader}",
        "units": unit,
        "units_from": unit_from,
        "precision": precision,
        "first_frame": str(raw.first_frame0 + 1),
        "analog_per_frame": str(k),
        "fsr_resampling": f"mean of the {k} analog samples of each frame" if fsr_map else "",
    }
    return build_recording(path, t, points, mm, scale, layout, fsr=fsr, fsr_map=fsr_map, fsr_labels=fsr_labels, meta=meta,
                           labels=labels)


def write(rec: Recording, path: str | Path, *, exact: bool = True, analog_per_frame: int = 1) -> Path:
    """Write ``rec`` as C3D (ezc3d): markers in metres, Z-up, FSR as analog channels.

    Markers are named by the default layout (``L_THUMB`` ... ``R_WRIST``), then the object markers by their
    canonical names in ``rec.layout`` (read them back with a layout that names them), FSR channels
    ``L_FSR_THUMB`` ...; unseen samples get residual -1. The marker rate is ``rec.rate``; ``first_frame`` is ``t[0] * rate + 1`` when
    that is a whole number.

    Parameters
    ----------
    rec : Recording
    path : str or Path
    exact : bool
        Add the float32 rounding residuals (``DGLO_*``) and timestamps (``DG_T_HI``/``DG_T_LO``) as analog
        channels so that :func:`read` returns the float64 data (module docstring). Without them positions
        round to float32 (within ``2**-24 * |x|``, 6e-8 m at 1 m) and the times are the C3D grid
        ``(first_frame - 1 + i) / rate``: irregular time stamps (e.g. an LSL recording) are lost.
    analog_per_frame : int
        Analog samples per marker frame (the analog rate is this times the marker rate); each frame's value is
        repeated (sample-and-hold), so reading it back by the block mean gives the same value.
    """
    import ezc3d

    path = Path(path)
    if not isinstance(rec, Recording):
        raise ReaderError(f"{path}: write() needs a Recording, got {type(rec).__name__}")
    k = int(analog_per_frame)
    if k < 1:
        raise ReaderError(f"{path}: analog_per_frame must be a positive whole number, got {analog_per_frame!r}")
    T = rec.n_frames
    if T > 65535:
        raise ReaderError(
            f"{path}: {T} frames do not fit a C3D file as ezc3d writes it (its 16-bit frame count stops at 65535; "
            f"{65535 / rec.rate:.0f} s at {rec.rate:.0f} Hz); write CSV or HDF5 instead, or split the recording"
        )
    rate = float(np.float32(rec.rate))
    labels = [role_name(h, r) for h in range(2) for r in range(len(DIODE_ROLES))]
    xyz = rec.diodes.reshape(T, 2 * len(DIODE_ROLES), 3)  # [T, 18, 3] metres
    if rec.object_markers is not None:
        labels += list(rec.layout.object_marker_names())
        xyz = np.concatenate([xyz, rec.object_markers], axis=1)  # [T, 18 + M, 3]
    hi = xyz.astype(np.float32).astype(np.float64)
    pts = np.ones((4, len(labels), T))
    pts[:3] = np.transpose(hi, (2, 1, 0))  # NaN stays NaN: ezc3d writes it as residual -1
    analog_names, analog_rows = _analog_channels(rec, labels, xyz, hi, exact)
    first0 = 0
    ff = float(rec.t[0]) * rate
    if abs(ff - round(ff)) < 1e-6 and 0 <= round(ff) < 65000:
        first0 = int(round(ff))
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["m"]
    c["data"]["points"] = pts
    if analog_rows:
        n = len(analog_rows)
        c["parameters"]["ANALOG"]["RATE"]["value"] = [rate * k]
        c["parameters"]["ANALOG"]["LABELS"]["value"] = tuple(analog_names)
        c["parameters"]["ANALOG"]["SCALE"]["value"] = [1.0] * n
        c["parameters"]["ANALOG"]["OFFSET"]["value"] = [0] * n
        c["parameters"]["ANALOG"]["UNITS"]["value"] = tuple(_analog_unit(nm) for nm in analog_names)
        a = np.repeat(np.stack(analog_rows), k, axis=1)  # sample-and-hold: k samples per frame
        c["data"]["analogs"] = a[None, :, :]
    c["header"]["points"]["first_frame"] = first0
    c.add_parameter("DUALGRASP", "FORMAT", _FORMAT)
    c.add_parameter("DUALGRASP", "SOURCE", str(rec.meta.get("source", ""))[:200] or "-")
    with atomic_write(path, "the C3D file") as tmp:  # the temporary name ends in .c3d, as ezc3d wants
        try:
            c.write(str(tmp))
        except Exception as exc:  # ezc3d raises RuntimeError for what is an I/O failure here
            raise OSError(errno.EIO, f"{type(exc).__name__}: {exc}") from None
    return path


def _analog_channels(rec: Recording, labels: list[str], xyz: np.ndarray, hi: np.ndarray,
                     exact: bool) -> tuple[list[str], list[np.ndarray]]:
    """The analog channels' names and ``[T]`` rows: the FSR (float32), and with ``exact`` the FSR's and the
    markers' float32 rounding residuals and the float64 time stamps split in two float32 halves."""
    T = rec.n_frames
    names: list[str] = []
    rows: list[np.ndarray] = []
    if rec.fsr is not None:
        f = rec.fsr.reshape(T, 2 * len(FINGERS))
        fnames = [fsr_name(h, i) for h in range(2) for i in range(len(FINGERS))]
        fhi = f.astype(np.float32).astype(np.float64)
        names += fnames
        rows += [fhi[:, j] for j in range(f.shape[1])]
        if exact:
            names += [LO_PREFIX + n for n in fnames]
            rows += [f[:, j] - fhi[:, j] for j in range(f.shape[1])]
    if exact:
        lo = np.where(np.isnan(xyz), 0.0, xyz - hi)
        for i, lab in enumerate(labels):
            for a, ax in enumerate("XYZ"):
                names.append(f"{LO_PREFIX}{lab}_{ax}")
                rows.append(lo[:, i, a])
        thi = rec.t.astype(np.float32).astype(np.float64)
        names += [T_HI, T_LO]
        rows += [thi, rec.t - thi]
    return names, rows


def _analog_unit(name: str) -> str:
    if name in (T_HI, T_LO):
        return "s"
    if name.startswith(LO_PREFIX + "L_FSR") or name.startswith(LO_PREFIX + "R_FSR") or not name.startswith(LO_PREFIX):
        return "a.u."
    return "m"
