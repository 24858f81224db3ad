"""The Recording: one demonstration as the gloves saw it, validated and immutable.

Shapes (``T`` frames, hand 0 = left, 1 = right, roles and fingers in :mod:`dualgrasp_fg.layout` order):

- ``t`` — ``[T]`` seconds, strictly increasing.
- ``diodes`` — ``[T, 2, 9, 3]`` metres in the world frame, NaN (all three coordinates) where a diode is not seen.
- ``fsr`` — ``[T, 2, 5]`` FSR readings (arbitrary units, finite), or ``None`` for a recording without FSR.
- ``layout`` — the :class:`~dualgrasp_fg.layout.GloveLayout` the data was read with.
- ``calibration`` — an optional :class:`CalibrationSession` (table touches, Section III-B.3).
- ``truth`` — an optional :class:`GroundTruth` (simulated recordings).
- ``object_markers`` — ``[T, M, 3]`` metres, markers fixed on the object (named by ``layout.object_markers``),
  NaN where unseen; ``None`` (the default) when the object carries none.
- ``meta`` — provenance: where the data came from (``source``, ``generator``, ...), all strings.

Arrays are copied on construction and made read-only; ``dataclasses.replace`` gives a modified copy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from .errors import RecordingError
from .layout import DIODE_ROLES, FINGERS, GloveLayout, default_layout

__all__ = ["Recording", "GroundTruth", "TrueGrasp", "CalibrationSession", "frozen_array"]

N_DIODES = len(DIODE_ROLES)
N_FINGERS = len(FINGERS)


def frozen_array(a, dtype=np.float64, name: str = "array") -> np.ndarray:
    """A read-only copy of ``a`` as ``dtype``."""
    try:
        out = np.array(a, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"{name}: cannot be read as an array of {np.dtype(dtype).name} ({exc})") from None
    out.setflags(write=False)
    return out


def _shape(a: np.ndarray, expected: tuple, name: str, where: str) -> None:
    if a.ndim != len(expected) or any(e is not None and s != e for s, e in zip(a.shape, expected)):
        want = "[" + ", ".join("T" if e is None else str(e) for e in expected) + "]"
        raise RecordingError(f"{where}: {name} must have shape {want}, got {list(a.shape)}")


def _check_times(t: np.ndarray, where: str) -> None:
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise RecordingError(f"{where}: timestamp of frame {i} is {t[i]}; timestamps must be finite seconds")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0]) + 1
        raise RecordingError(
            f"{where}: timestamps must be strictly increasing, but frame {i} has t={t[i]:.6f} s after "
            f"t={t[i - 1]:.6f} s at frame {i - 1}; sort the frames or drop duplicates"
        )


def _check_positions(p: np.ndarray, name: str, where: str) -> None:
    """NaN must be all-or-nothing per diode sample, no inf, and metres rather than millimetres."""
    nan = np.isnan(p)
    partial = nan.any(axis=-1) & ~nan.all(axis=-1)
    if partial.any():
        idx = np.argwhere(partial)[0]
        raise RecordingError(
            f"{where}: {name} at frame {idx[0]}, hand {idx[1]}, diode {DIODE_ROLES[idx[2]]} has some but not all "
            "coordinates NaN; an unseen diode must be NaN in x, y and z"
        )
    if np.isinf(p).any():
        idx = np.argwhere(np.isinf(p))[0]
        raise RecordingError(
            f"{where}: {name} at frame {idx[0]}, hand {idx[1]}, diode {DIODE_ROLES[idx[2]]} is infinite; "
            "use NaN for an unseen diode"
        )
    seen = ~nan[..., 0]
    if not seen.any():
        return
    # Millimetres passed as metres: the spread of one hand's diodes (a glove is ~0.2 m across, so 5 m cannot be metres) or
    # coordinates larger than any capture volume.
    spreads = []
    for h in range(p.shape[1]):
        q = p[:, h]
        ok = ~np.isnan(q[..., 0])
        rows = np.flatnonzero(ok.sum(axis=1) >= 2)
        if rows.size:
            rows = rows[:: max(1, rows.size // 2000)]
            sub = q[rows]
            c = np.nanmean(sub, axis=1, keepdims=True)
            spreads.append(np.nanmax(np.linalg.norm(sub - c, axis=-1), axis=1))
    spread = float(np.median(np.concatenate(spreads))) if spreads else 0.0
    big = float(np.nanmax(np.abs(p)))
    if spread > 5.0 or big > 100.0:
        raise RecordingError(
            f"{where}: {name} look like millimetres, not metres (median spread of a hand's diodes "
            f"{spread:.3g}, largest coordinate {big:.3g}); divide by 1000 or tell the reader the unit is mm"
        )


@dataclasses.dataclass(frozen=True)
class CalibrationSession:
    """A table-touch calibration session (Section III-B.3): fingertips pressed on a plane of known equation.

    ``plane`` is ``[a, b, c, d]`` with ``a x + b y + c z + d = 0`` in the same world frame as ``diodes``;
    it is stored normalised (unit normal ``(a, b, c)``) and may be ``None`` when given separately.
    """

    t: np.ndarray
    diodes: np.ndarray
    fsr: np.ndarray | None
    plane: np.ndarray | None = None

    def __post_init__(self) -> None:
        where = "calibration session"
        object.__setattr__(self, "t", frozen_array(self.t, name=f"{where} t"))
        object.__setattr__(self, "diodes", frozen_array(self.diodes, name=f"{where} diodes"))
        T = self.t.shape[0] if self.t.ndim == 1 else -1
        _shape(self.t, (None,), "t", where)
        _shape(self.diodes, (T, 2, N_DIODES, 3), "diodes", where)
        _check_times(self.t, where)
        _check_positions(self.diodes, "diodes", where)
        if self.fsr is not None:
            object.__setattr__(self, "fsr", frozen_array(self.fsr, name=f"{where} fsr"))
            _shape(self.fsr, (T, 2, N_FINGERS), "fsr", where)
            if not np.all(np.isfinite(self.fsr)):
                idx = np.argwhere(~np.isfinite(self.fsr))[0]
                raise RecordingError(f"{where}: FSR {FINGERS[idx[2]]} of hand {idx[1]} at frame {idx[0]} is not finite")
        if self.plane is not None:
            object.__setattr__(self, "plane", normalise_plane(self.plane, where))


def normalise_plane(plane, where: str = "plane") -> np.ndarray:
    """``[a, b, c, d]`` scaled so that ``(a, b, c)`` is a unit normal; errors for a zero normal."""
    p = np.asarray(plane, dtype=np.float64).reshape(-1)
    if p.shape != (4,) or not np.all(np.isfinite(p)):
        raise RecordingError(f"{where}: a plane is four finite numbers a,b,c,d (a x + b y + c z + d = 0), got {plane!r}")
    n = float(np.linalg.norm(p[:3]))
    if n < 1e-12:
        raise RecordingError(f"{where}: plane normal (a, b, c) is zero in {plane!r}")
    out = p / n
    out.setflags(write=False)
    return out


@dataclasses.dataclass(frozen=True)
class TrueGrasp:
    """One true grasp of the simulated demonstration.

    ``start``/``end`` are frame indices (``end`` exclusive) of the period in which the hand holds the
    object (thumb and at least three fingers touching). ``fingers`` says which fingers touch;
    ``contacts_object`` ``[5, 3]`` are the true contact points in the object body frame (NaN for fingers
    that do not touch); ``diodes_object`` ``[9, 3]`` are the true diode positions in the object body frame
    at the start of the grasp (the hand drifts slowly afterwards; ``GroundTruth.world_T_hand`` has every
    frame). ``part`` is the object part the grasp is on.
    """

    hand: int
    start: int
    end: int
    fingers: tuple[bool, ...]
    part: str
    contacts_object: np.ndarray
    diodes_object: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "contacts_object", frozen_array(self.contacts_object, name="contacts_object"))
        object.__setattr__(self, "diodes_object", frozen_array(self.diodes_object, name="diodes_object"))
        object.__setattr__(self, "fingers", tuple(bool(f) for f in self.fingers))
        _shape(self.contacts_object, (N_FINGERS, 3), "contacts_object", "true grasp")
        _shape(self.diodes_object, (N_DIODES, 3), "diodes_object", "true grasp")
        if self.hand not in (0, 1) or not (0 <= self.start < self.end):
            raise RecordingError(f"true grasp: hand {self.hand}, frames {self.start}..{self.end} are not valid")


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """What a simulator knows and a real recording does not.

    - ``world_T_object`` ``[T, 4, 4]``: the object body frame in the world, every frame.
    - ``world_T_hand`` ``[T, 2, 4, 4]``: each hand's frame in the world, every frame.
    - ``hand_diodes`` ``[T, 2, 9, 3]``: each diode in its hand frame, every frame (the wrist moves).
    - ``contact`` ``[T, 2, 5]`` bool: true contact state of each finger.
    - ``grasps``: the true grasps, in time order.
    - ``diode_offsets`` ``[2, 5]`` metres: nail-diode-to-contact distance of each finger.
    - ``contact_normals``: not stored; contacts lie on the surface of ``object_name``.
    - ``object_name``, ``part_names``: the simulated object and its parts.
    - ``calibration_offsets``: same as ``diode_offsets`` (what a table-touch calibration should recover).
    - ``object_markers`` ``[M, 3]``: where the object's markers sit in its body frame, or ``None``.
    """

    world_T_object: np.ndarray
    world_T_hand: np.ndarray
    hand_diodes: np.ndarray
    contact: np.ndarray
    grasps: tuple[TrueGrasp, ...]
    diode_offsets: np.ndarray
    object_name: str
    part_names: tuple[str, ...]
    object_markers: np.ndarray | None = None

    def __post_init__(self) -> None:
        where = "ground truth"
        if self.object_markers is not None:
            object.__setattr__(self, "object_markers", frozen_array(self.object_markers, name=f"{where} object_markers"))
            _shape(self.object_markers, (None, 3), "object_markers", where)
        for name in ("world_T_object", "world_T_hand", "hand_diodes", "diode_offsets"):
            object.__setattr__(self, name, frozen_array(getattr(self, name), name=f"{where} {name}"))
        object.__setattr__(self, "contact", frozen_array(self.contact, dtype=bool, name=f"{where} contact"))
        object.__setattr__(self, "grasps", tuple(self.grasps))
        object.__setattr__(self, "part_names", tuple(self.part_names))
        T = self.world_T_object.shape[0]
        _shape(self.world_T_object, (T, 4, 4), "world_T_object", where)
        _shape(self.world_T_hand, (T, 2, 4, 4), "world_T_hand", where)
        _shape(self.hand_diodes, (T, 2, N_DIODES, 3), "hand_diodes", where)
        _shape(self.contact, (T, 2, N_FINGERS), "contact", where)
        _shape(self.diode_offsets, (2, N_FINGERS), "diode_offsets", where)
        for g in self.grasps:
            if g.end > T:
                raise RecordingError(f"{where}: a true grasp ends at frame {g.end}, after the last frame {T - 1}")
            if g.part not in self.part_names:
                raise RecordingError(f"{where}: a true grasp is on part {g.part!r}, not one of {self.part_names}")


@dataclasses.dataclass(frozen=True)
class Recording:
    """One demonstration: diode tracks and FSR readings of both gloves (see the module docstring)."""

    t: np.ndarray
    diodes: np.ndarray
    fsr: np.ndarray | None
    layout: GloveLayout = dataclasses.field(default_factory=default_layout)
    calibration: CalibrationSession | None = None
    truth: GroundTruth | None = None
    meta: Mapping[str, str] = dataclasses.field(default_factory=dict)
    object_markers: np.ndarray | None = None

    def __post_init__(self) -> None:
        where = f"recording {self.meta.get('source', '')}".rstrip()
        object.__setattr__(self, "t", frozen_array(self.t, name=f"{where}: t"))
        object.__setattr__(self, "diodes", frozen_array(self.diodes, name=f"{where}: diodes"))
        _shape(self.t, (None,), "t", where)
        T = self.t.shape[0]
        if T < 2:
            raise RecordingError(f"{where}: needs at least 2 frames, got {T}")
        if self.diodes.ndim == 4 and self.diodes.shape[2] != N_DIODES:
            raise RecordingError(
                f"{where}: diodes has {self.diodes.shape[2]} diodes per hand but the layout "
                f"{self.layout.name!r} has {N_DIODES} roles {DIODE_ROLES}"
            )
        _shape(self.diodes, (T, 2, N_DIODES, 3), "diodes", where)
        _check_times(self.t, where)
        _check_positions(self.diodes, "diode positions", where)
        if self.fsr is not None:
            object.__setattr__(self, "fsr", frozen_array(self.fsr, name=f"{where}: fsr"))
            if self.fsr.ndim == 3 and self.fsr.shape[:2] == (T, 2) and self.fsr.shape[2] != N_FINGERS:
                raise RecordingError(
                    f"{where}: fsr has {self.fsr.shape[2]} channels per hand but the layout has {N_FINGERS} fingers {FINGERS}"
                )
            _shape(self.fsr, (T, 2, N_FINGERS), "fsr", where)
            bad = ~np.isfinite(self.fsr)
            if bad.any():
                i, h, f = np.argwhere(bad)[0]
                raise RecordingError(
                    f"{where}: FSR channel {self.layout.fsr[h][f][0] if self.layout.fsr[h][f] else FINGERS[f]} "
                    f"(hand {h}, {FINGERS[f]}) at frame {i} (t={self.t[i]:.4f} s) is {self.fsr[i, h, f]}; "
                    "FSR readings must be finite (fill or drop the frame)"
                )
        if not isinstance(self.layout, GloveLayout):
            raise RecordingError(f"{where}: layout must be a GloveLayout, got {type(self.layout).__name__}")
        if self.object_markers is not None:
            self._check_object_markers(T, where)
        if self.truth is not None and self.truth.world_T_object.shape[0] != T:
            raise RecordingError(
                f"{where}: ground truth has {self.truth.world_T_object.shape[0]} frames, the recording {T}"
            )
        object.__setattr__(self, "meta", MappingProxyType({str(k): str(v) for k, v in dict(self.meta).items()}))

    def _check_object_markers(self, T: int, where: str) -> None:
        m = frozen_array(self.object_markers, name=f"{where}: object_markers")
        object.__setattr__(self, "object_markers", m)
        _shape(m, (T, None, 3), "object_markers", where)
        names = self.layout.object_marker_names()
        if m.shape[1] != len(names):
            raise RecordingError(
                f"{where}: object_markers has {m.shape[1]} markers but the layout {self.layout.name!r} names "
                f"{len(names)} ({', '.join(names) or 'none'}); name each object marker in the layout's [object] section"
            )
        nan = np.isnan(m)
        partial = nan.any(axis=-1) & ~nan.all(axis=-1)
        if partial.any() or np.isinf(m).any():
            i, j = np.argwhere(partial | np.isinf(m).any(axis=-1))[0]
            raise RecordingError(
                f"{where}: object marker {names[j]} at frame {i} is {m[i, j].tolist()}; an unseen marker must be "
                "NaN in x, y and z, a seen one finite"
            )

    # -- derived ----------------------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.t.shape[0])

    @property
    def rate(self) -> float:
        """Nominal sample rate in Hz (1 / median frame interval)."""
        return float(1.0 / np.median(np.diff(self.t)))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def visible(self) -> np.ndarray:
        """``[T, 2, 9]`` bool: diode seen in that frame."""
        return ~np.isnan(self.diodes[..., 0])

    def with_diodes(self, diodes: np.ndarray, **meta: str) -> "Recording":
        """A copy with other diode tracks (e.g. conditioned ones) and extra provenance."""
        return dataclasses.replace(self, diodes=diodes, meta={**self.meta, **meta})

    def __eq__(self, other: object) -> bool:  # arrays compare with NaN == NaN
        if not isinstance(other, Recording):
            return NotImplemented
        return recordings_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


def _eq(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.dtype == b.dtype and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
        return type(a) is type(b) and all(_eq(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_eq(x, y) for x, y in zip(a, b))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return dict(a) == dict(b)
    return a == b


def recordings_equal(a: Recording, b: Recording) -> bool:
    """Field-by-field equality, NaNs equal, bit for bit."""
    return all(_eq(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(Recording))
