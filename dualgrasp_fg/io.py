"""The native file format: one HDF5 file per recording, versioned and self-describing.

Layout of a file (format ``dualgrasp-recording``, version :data:`FORMAT_VERSION`)::

    /                      attrs: format, version, units="m", time_units="s", fsr_units, rate_hz,
                                  layout (JSON), meta (JSON), library_version
    /t                     [T]          float64, seconds, strictly increasing
    /diodes                [T, 2, 9, 3] float64, metres, NaN = not seen (chunked along T)
    /fsr                   [T, 2, 5]    float64 (absent when the recording has no FSR)
    /object_markers        [T, M, 3]    float64, metres, NaN = not seen; the markers the layout's [object]
                                        section names, in its order (absent when the object carries none)
    /calibration/          t, diodes, fsr (optional), plane (optional)      — table-touch session
    /truth/                world_T_object [T,4,4], world_T_hand [T,2,4,4], hand_diodes [T,2,9,3],
                           contact [T,2,5] bool, diode_offsets [2,5], object_markers [M,3] (optional: the
                           object markers in the body frame); attrs object_name, part_names (JSON)
    /truth/grasps/         hand [G], start [G], end [G], fingers [G,5] bool, part [G] (index into part_names),
                           contacts_object [G,5,3], diodes_object [G,9,3]

Every array is chunked along time, so :class:`RecordingFile` can hand out a long recording chunk by chunk
(:meth:`RecordingFile.iter_chunks`) without reading it whole, and :class:`RecordingWriter` can append while a
stream is being recorded, flushing so that a killed recorder leaves a readable file.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from ._output import atomic_write
from .errors import DualgraspError, FileFormatError, RecordingError
from .layout import GloveLayout, default_layout
from .recording import CalibrationSession, GroundTruth, Recording, TrueGrasp

__all__ = ["FORMAT", "FORMAT_VERSION", "save_recording", "recording_fingerprint", "load_recording", "RecordingFile", "RecordingWriter"]

FORMAT = "dualgrasp-recording"
FORMAT_VERSION = 1
CHUNK_FRAMES = 4096


def _chunks(shape: tuple) -> tuple:
    return (min(CHUNK_FRAMES, max(1, shape[0])),) + tuple(shape[1:])


def _put(group: h5py.Group, name: str, data: np.ndarray, time_axis: bool = True) -> None:
    data = np.asarray(data)
    if time_axis and data.ndim >= 1 and data.shape[0] > 0:
        group.create_dataset(name, data=data, chunks=_chunks(data.shape), compression="lzf", shuffle=True)
    else:
        group.create_dataset(name, data=data)


def save_recording(rec: Recording, path: str | Path) -> Path:
    """Write ``rec`` to ``path`` (HDF5); every field round-trips bit for bit, NaNs included.

    Written by :func:`dualgrasp_fg._output.atomic_write`: a killed process or a full disk leaves the previous
    file (if any) untouched, and a write error is one :class:`~dualgrasp_fg._output.OutputError` naming
    ``path``.
    """
    path = Path(path)
    with atomic_write(path, "the recording") as tmp:
        with h5py.File(tmp, "w") as f:
            _write_body(f, rec)
    return path


def recording_fingerprint(rec: Recording) -> str:
    """A content fingerprint of a recording: SHA-256 over its frame times and diode positions (hex, 16 chars).

    The same data give the same fingerprint whatever the file is called or where it lies, so a model made from
    a recording (``meta["recording_fingerprint"]``) can be matched to its truth file (``dualgrasp evaluate``).
    """
    import hashlib

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(rec.t, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(rec.diodes, dtype="<f8").tobytes())
    return h.hexdigest()[:16]


def _write_body(f: h5py.File, rec: Recording) -> None:
    _write_header(f, rec.layout, rec.meta, rec.rate)
    _put(f, "t", rec.t)
    _put(f, "diodes", rec.diodes)
    if rec.fsr is not None:
        _put(f, "fsr", rec.fsr)
    if rec.object_markers is not None:
        _put(f, "object_markers", rec.object_markers)
    if rec.calibration is not None:
        c = f.create_group("calibration")
        _put(c, "t", rec.calibration.t)
        _put(c, "diodes", rec.calibration.diodes)
        if rec.calibration.fsr is not None:
            _put(c, "fsr", rec.calibration.fsr)
        if rec.calibration.plane is not None:
            _put(c, "plane", rec.calibration.plane, time_axis=False)
    if rec.truth is not None:
        _write_truth(f.create_group("truth"), rec.truth)


def _write_header(f: h5py.File, layout: GloveLayout, meta, rate: float) -> None:
    f.attrs["format"] = FORMAT
    f.attrs["version"] = FORMAT_VERSION
    f.attrs["units"] = "m"
    f.attrs["time_units"] = "s"
    f.attrs["fsr_units"] = "arbitrary (as recorded)"
    f.attrs["rate_hz"] = float(rate)
    f.attrs["layout"] = layout.to_json()
    f.attrs["meta"] = json.dumps(dict(meta))
    f.attrs["library_version"] = __version__


def _write_truth(g: h5py.Group, truth: GroundTruth) -> None:
    g.attrs["object_name"] = truth.object_name
    g.attrs["part_names"] = json.dumps(list(truth.part_names))
    _put(g, "world_T_object", truth.world_T_object)
    _put(g, "world_T_hand", truth.world_T_hand)
    _put(g, "hand_diodes", truth.hand_diodes)
    _put(g, "contact", truth.contact)
    _put(g, "diode_offsets", truth.diode_offsets, time_axis=False)
    if truth.object_markers is not None:
        _put(g, "object_markers", truth.object_markers, time_axis=False)
    gg = g.create_group("grasps")
    G = len(truth.grasps)
    gg.create_dataset("hand", data=np.array([x.hand for x in truth.grasps], dtype=np.int64).reshape(G))
    gg.create_dataset("start", data=np.array([x.start for x in truth.grasps], dtype=np.int64).reshape(G))
    gg.create_dataset("end", data=np.array([x.end for x in truth.grasps], dtype=np.int64).reshape(G))
    gg.create_dataset("fingers", data=np.array([x.fingers for x in truth.grasps], dtype=bool).reshape(G, 5))
    gg.create_dataset(
        "part", data=np.array([truth.part_names.index(x.part) for x in truth.grasps], dtype=np.int64).reshape(G)
    )
    gg.create_dataset("contacts_object", data=np.array([x.contacts_object for x in truth.grasps]).reshape(G, 5, 3))
    gg.create_dataset("diodes_object", data=np.array([x.diodes_object for x in truth.grasps]).reshape(G, 9, 3))


def _open_for_reading(path: Path) -> h5py.File:
    """Open read-only; a file a :class:`RecordingWriter` left open (a killed recorder: its SWMR superblock
    still says "open for write") is opened in SWMR-read mode, which HDF5 allows and which sees every
    flushed frame."""
    try:
        return h5py.File(path, "r", swmr=False)
    except OSError as exc:
        if "already open for write" not in str(exc):
            raise
        return h5py.File(path, "r", swmr=True)


class RecordingFile:
    """An open native recording, read lazily.

    >>> with RecordingFile("demo.h5") as f:            # doctest: +SKIP
    ...     for start, t, diodes, fsr in f.iter_chunks(4800):
    ...         ...
    ...     rec = f.read()
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise FileFormatError(f"{self.path}: no such file")
        try:
            self._f = _open_for_reading(self.path)
        except OSError as exc:
            raise FileFormatError(
                f"{self.path}: not a readable HDF5 file ({exc}); it may be truncated or of another format"
            ) from None
        try:
            self._check_header()
        except Exception:
            self._f.close()
            raise

    # -- context manager --------------------------------------------------------------------------------
    def __enter__(self) -> "RecordingFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    # -- header -----------------------------------------------------------------------------------------
    def _check_header(self) -> None:
        a = self._f.attrs
        fmt = a.get("format")
        if fmt != FORMAT:
            raise FileFormatError(f"{self.path}: not a dualgrasp recording (format attribute {fmt!r}, expected {FORMAT!r})")
        version = int(a.get("version", -1))
        if version > FORMAT_VERSION:
            raise FileFormatError(
                f"{self.path}: written by a newer dualgrasp_fg (file format version {version}, this library "
                f"reads up to {FORMAT_VERSION}); upgrade dualgrasp_fg"
            )
        if version < 1:
            raise FileFormatError(f"{self.path}: file format version {version} is not valid")
        if a.get("units") != "m":
            raise FileFormatError(f"{self.path}: positions stored in {a.get('units')!r}; this format stores metres")
        for name in ("t", "diodes"):
            if name not in self._f:
                raise FileFormatError(f"{self.path}: dataset /{name} is missing; the file is incomplete")
        self.n_frames = int(self._f["t"].shape[0])
        for name in ("diodes", "fsr", "object_markers"):
            # /t is extended last by RecordingWriter: a longer /diodes is a recorder stopped mid-append.
            if name in self._f and self._f[name].shape[0] < self.n_frames:
                raise FileFormatError(
                    f"{self.path}: /{name} has {self._f[name].shape[0]} frames but /t has {self.n_frames}; "
                    "the file is truncated or inconsistent"
                )
        try:
            self.layout = GloveLayout.from_dict(json.loads(a["layout"])) if "layout" in a else default_layout()
            self.meta = json.loads(a["meta"]) if "meta" in a else {}
        except (ValueError, DualgraspError) as exc:
            raise FileFormatError(f"{self.path}: header attributes are corrupt ({exc})") from None
        self.rate = float(a.get("rate_hz", np.nan))
        self.has_fsr = "fsr" in self._f
        self.has_object_markers = "object_markers" in self._f
        self.has_truth = "truth" in self._f
        self.has_calibration = "calibration" in self._f

    # -- data -------------------------------------------------------------------------------------------
    def _read(self, name: str, sl=slice(None)) -> np.ndarray:
        try:
            return self._f[name][sl]
        except KeyError:
            raise FileFormatError(f"{self.path}: dataset /{name} is missing; the file is incomplete") from None
        except OSError as exc:
            raise FileFormatError(f"{self.path}: dataset /{name} cannot be read ({exc}); the file is corrupt") from None

    def iter_chunks(self, frames: int = CHUNK_FRAMES) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray | None]]:
        """Yield ``(first_frame, t, diodes, fsr)`` for consecutive blocks of ``frames`` frames."""
        for s in range(0, self.n_frames, frames):
            sl = slice(s, min(s + frames, self.n_frames))
            yield s, self._read("t", sl), self._read("diodes", sl), self._read("fsr", sl) if self.has_fsr else None

    def read(self) -> Recording:
        """The whole Recording (validated)."""
        frames = slice(0, self.n_frames)
        t = self._read("t", frames)
        diodes = self._read("diodes", frames)
        fsr = self._read("fsr", frames) if self.has_fsr else None
        calibration = None
        if self.has_calibration:
            c = "calibration/"
            calibration = CalibrationSession(
                t=self._read(c + "t"),
                diodes=self._read(c + "diodes"),
                fsr=self._read(c + "fsr") if "fsr" in self._f["calibration"] else None,
                plane=self._read(c + "plane") if "plane" in self._f["calibration"] else None,
            )
        truth = self._read_truth() if self.has_truth else None
        meta = dict(self.meta)
        markers = self._read("object_markers", frames) if self.has_object_markers else None
        try:
            return Recording(t=t, diodes=diodes, fsr=fsr, layout=self.layout, calibration=calibration, truth=truth,
                             meta=meta, object_markers=markers)
        except RecordingError as exc:  # name the file, not only the source stored inside it
            raise RecordingError(f"{self.path}: {exc}") from None

    def _read_truth(self) -> GroundTruth:
        g = "truth/"
        try:
            part_names = tuple(json.loads(self._f["truth"].attrs["part_names"]))
            object_name = str(self._f["truth"].attrs["object_name"])
        except (KeyError, ValueError):
            raise FileFormatError(f"{self.path}: /truth lacks its object_name/part_names attributes") from None
        gg = g + "grasps/"
        hand, start, end = self._read(gg + "hand"), self._read(gg + "start"), self._read(gg + "end")
        fingers, part = self._read(gg + "fingers"), self._read(gg + "part")
        contacts, diodes_object = self._read(gg + "contacts_object"), self._read(gg + "diodes_object")
        grasps = tuple(
            TrueGrasp(
                hand=int(hand[i]), start=int(start[i]), end=int(end[i]), fingers=tuple(bool(x) for x in fingers[i]),
                part=part_names[int(part[i])], contacts_object=contacts[i], diodes_object=diodes_object[i],
            )
            for i in range(hand.shape[0])
        )
        return GroundTruth(
            world_T_object=self._read(g + "world_T_object"),
            world_T_hand=self._read(g + "world_T_hand"),
            hand_diodes=self._read(g + "hand_diodes"),
            contact=self._read(g + "contact"),
            grasps=grasps,
            diode_offsets=self._read(g + "diode_offsets"),
            object_name=object_name,
            part_names=part_names,
            object_markers=self._read(g + "object_markers") if "object_markers" in self._f["truth"] else None,
        )


def load_recording(path: str | Path) -> Recording:
    """Read a native HDF5 recording whole."""
    with RecordingFile(path) as f:
        return f.read()


class RecordingWriter:
    """Append frames to a native recording as they arrive (used by ``dualgrasp record``).

    Each :meth:`append` extends the datasets; :meth:`flush` (called by ``append`` at least every
    ``flush_seconds`` of data) writes HDF5's metadata so that a process killed afterwards leaves a file
    that reads back with every frame up to the last flush. Frame count is the length of ``/t``, which is
    extended last. A ``layout`` whose ``[object]`` section names markers gets an ``/object_markers`` dataset
    too, fed by :meth:`append`'s ``object_markers`` (NaN, unseen, where a call gives none).
    """

    def __init__(self, path: str | Path, layout: GloveLayout | None = None, meta: dict | None = None,
                 rate: float = float("nan"), with_fsr: bool = True, flush_seconds: float = 0.5,
                 overwrite: bool = False):
        self.path = Path(path)
        self.layout = layout or default_layout()
        if self.path.exists() and not overwrite:
            raise FileFormatError(f"{self.path}: already exists; choose another name or pass overwrite=True (--force)")
        try:
            self._f = h5py.File(self.path, "w", libver="latest")
        except OSError as exc:
            raise FileFormatError(f"{self.path}: cannot create ({exc})") from None
        _write_header(self._f, self.layout, meta or {}, rate)
        self._ds = {
            "diodes": self._f.create_dataset("diodes", shape=(0, 2, 9, 3), maxshape=(None, 2, 9, 3), dtype="f8", chunks=(256, 2, 9, 3)),
        }
        m = len(self.layout.object_markers)
        if m:
            self._ds["object_markers"] = self._f.create_dataset(
                "object_markers", shape=(0, m, 3), maxshape=(None, m, 3), dtype="f8", chunks=(256, m, 3))
        if with_fsr:
            self._ds["fsr"] = self._f.create_dataset("fsr", shape=(0, 2, 5), maxshape=(None, 2, 5), dtype="f8", chunks=(256, 2, 5))
        self._ds["t"] = self._f.create_dataset("t", shape=(0,), maxshape=(None,), dtype="f8", chunks=(1024,))
        self._f.swmr_mode = True
        self._n = 0
        self._last_flush_t: float | None = None
        self.flush_seconds = flush_seconds

    def append(self, t: np.ndarray, diodes: np.ndarray, fsr: np.ndarray | None = None,
               object_markers: np.ndarray | None = None) -> None:
        """Add frames ``t`` ``[k]`` (s), ``diodes`` ``[k, 2, 9, 3]`` (m), ``fsr`` ``[k, 2, 5]``,
        ``object_markers`` ``[k, M, 3]`` (m; only with a layout naming ``M`` object markers); a write error (a
        full disk) is one :class:`FileFormatError` naming the file, which keeps every frame flushed before."""
        if object_markers is not None and "object_markers" not in self._ds:
            raise FileFormatError(f"{self.path}: object markers given but the layout {self.layout.name!r} names none; "
                                  "name them in the layout's [object] section")
        try:
            self._append(t, diodes, fsr, object_markers)
        except OSError as exc:
            raise FileFormatError(f"{self.path}: cannot write more frames ({exc}); the {self._n} frames up to the "
                                  "last flush are kept; free some disk space and record again") from None

    def _append(self, t: np.ndarray, diodes: np.ndarray, fsr: np.ndarray | None,
                object_markers: np.ndarray | None) -> None:
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        k = t.shape[0]
        if k == 0:
            return
        n = self._n
        self._ds["diodes"].resize(n + k, axis=0)
        self._ds["diodes"][n:] = np.asarray(diodes, dtype=np.float64).reshape(k, 2, 9, 3)
        if "fsr" in self._ds:
            self._ds["fsr"].resize(n + k, axis=0)
            self._ds["fsr"][n:] = np.asarray(fsr, dtype=np.float64).reshape(k, 2, 5)
        if "object_markers" in self._ds:
            om = self._ds["object_markers"]
            om.resize(n + k, axis=0)
            om[n:] = (np.full((k,) + om.shape[1:], np.nan) if object_markers is None
                      else np.asarray(object_markers, dtype=np.float64).reshape((k,) + om.shape[1:]))
        self._ds["t"].resize(n + k, axis=0)
        self._ds["t"][n:] = t
        self._n = n + k
        if self._last_flush_t is None:
            self._last_flush_t = float(t[0])
        if float(t[-1]) - self._last_flush_t >= self.flush_seconds:
            self.flush()
            self._last_flush_t = float(t[-1])

    def flush(self) -> None:
        for d in self._ds.values():
            d.flush()
        self._f.flush()

    @property
    def n_frames(self) -> int:
        return self._n

    def close(self) -> None:
        if self._f.id.valid:
            self.flush()
            self._f.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
