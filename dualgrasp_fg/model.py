"""The ObjectModel: what every estimator returns and every feature, plot and metric reads.

All positions are in the *object frame*, defined as the world frame at the first held frame (so
``world_T_object[0]`` is the identity up to estimation error of the gauge, which is fixed there). Pose
covariances are 6x6 in GTSAM's Pose3 tangent order (rotation, then translation), in the pose's own (body)
frame: ``world_T_object = world_T_object_hat * Expmap(xi)``, ``xi ~ N(0, covariance)``.

Serialised as MODEL.json (format ``dualgrasp-model`` version 1, README and CONTRACT).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DualgraspError
from .layout import FINGERS, HANDS

__all__ = ["ObjectModel", "GraspEstimate", "Body", "Approach", "GOBB", "SolverReport", "load_model", "save_model"]

MODEL_FORMAT = "dualgrasp-model"
MODEL_VERSION = 1
OBJECT_FRAME = "world frame at the first held frame"


def _ro(a, dtype=np.float64):
    if a is None:
        return None
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclasses.dataclass(frozen=True)
class Approach:
    """Approach vector (eq. 13): ``origin`` ``[3]`` and unit ``direction`` ``[3]`` in the object frame."""

    origin: np.ndarray
    direction: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "origin", _ro(self.origin))
        object.__setattr__(self, "direction", _ro(self.direction))


@dataclasses.dataclass(frozen=True)
class GOBB:
    """Grasp-oriented bounding box (Section IV-C): ``center`` ``[3]``, ``axes`` ``[3, 3]`` (rows are the unit
    axes v1, v2, v3), full side lengths ``extents`` ``[3]`` along them, and optionally their standard
    deviations ``extents_std`` ``[3]`` propagated from the model's covariances."""

    center: np.ndarray
    axes: np.ndarray
    extents: np.ndarray
    extents_std: np.ndarray | None = None

    def __post_init__(self):
        for k in ("center", "axes", "extents", "extents_std"):
            object.__setattr__(self, k, _ro(getattr(self, k)))

    def contains(self, p: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """``[N]`` bool: points ``p`` ``[N, 3]`` inside the box (``tol`` metres of slack)."""
        local = (np.atleast_2d(p) - self.center) @ self.axes.T
        return np.all(np.abs(local) <= self.extents / 2 + tol, axis=1)


@dataclasses.dataclass(frozen=True)
class GraspEstimate:
    """One hand grasp (a G^One state) as an estimator reconstructed it.

    - ``id``: index in ``ObjectModel.grasps``; ``hand``: 0 left, 1 right; ``start``/``end``: frame range of the
      recording (``end`` exclusive); ``t_start``/``t_end``: seconds.
    - ``fingers``: the fingers in contact (the atom, eq. 5).
    - ``diodes_object`` ``[9, 3]``: the hand configuration in the object frame (NaN where never seen); the
      wrist row is the wrist diode's mean over the grasp (it is not rigid, A2). ``diodes_cov`` ``[9, 3, 3]``.
    - ``contacts`` ``[5, 3]``: estimated fingertip contact points f' (after calibration), NaN for fingers not in
      contact or never seen; ``contact_cov`` ``[5, 3, 3]`` (NaN where unknown) or None.
    - Features (filled by :mod:`dualgrasp_fg.features`): ``direction``, ``center`` (eqs. 10–11),
      ``center_cov``, ``body``, ``approach`` (eq. 13), ``gobb`` (Section IV-C).
    """

    id: int
    hand: int
    start: int
    end: int
    t_start: float
    t_end: float
    fingers: tuple[str, ...]
    diodes_object: np.ndarray
    contacts: np.ndarray
    diodes_cov: np.ndarray | None = None
    contact_cov: np.ndarray | None = None
    direction: np.ndarray | None = None
    center: np.ndarray | None = None
    center_cov: np.ndarray | None = None
    body: int | None = None
    approach: Approach | None = None
    gobb: GOBB | None = None

    def __post_init__(self):
        for k in ("diodes_object", "contacts", "diodes_cov", "contact_cov", "direction", "center", "center_cov"):
            object.__setattr__(self, k, _ro(getattr(self, k)))
        object.__setattr__(self, "fingers", tuple(self.fingers))
        bad = [f for f in self.fingers if f not in FINGERS]
        if bad:
            raise DualgraspError(f"grasp {self.id}: unknown finger names {bad}; expected {FINGERS}")

    @property
    def hand_name(self) -> str:
        return HANDS[self.hand]

    def contact_points(self) -> np.ndarray:
        """``[r, 3]`` the finite contact points of the fingers in contact, in FINGERS order."""
        rows = [FINGERS.index(f) for f in FINGERS if f in self.fingers]
        pts = self.contacts[rows]
        return pts[np.all(np.isfinite(pts), axis=1)]


@dataclasses.dataclass(frozen=True)
class Body:
    """A graspable region (Section IV-A): the grasps clustered together, and the body's first principal
    vector (the common GOBB axis v1) where it has one."""

    id: int
    grasps: tuple[int, ...]
    axis: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "grasps", tuple(int(g) for g in self.grasps))
        object.__setattr__(self, "axis", _ro(self.axis))


@dataclasses.dataclass(frozen=True)
class SolverReport:
    """How the estimate went: ``iterations``, ``final_error`` (the solver's cost, 0.5 * sum of squared whitened
    residuals for the graph), ``seconds`` of wall time, ``converged``, and anything else in ``extra``.

    ``extra`` is the estimator's own record, typed where the estimator declares it
    (:class:`~dualgrasp_fg.estimate.graph.GraphExtra`, :class:`~dualgrasp_fg.estimate.svd.SVDExtra`); MODEL.json
    writes its keys beside the fields above under ``solver`` and reads every other key back into ``extra`` as a
    plain dict, so models written before load unchanged."""

    iterations: int = 0
    final_error: float = float("nan")
    seconds: float = float("nan")
    converged: bool = True
    initial_error: float = float("nan")
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class ObjectModel:
    """The reconstructed object (module docstring for frames and tangent order).

    - ``method``: ``"svd"``, ``"graph"`` or ``"live"``.
    - ``frames`` ``[N]`` int: the held frames (indices into the recording); ``t`` ``[N]`` their times.
    - ``world_T_object`` ``[N, 4, 4]``; ``covariance`` ``[N, 6, 6]`` (NaN where not computed) or None.
    - ``grasps``: one :class:`GraspEstimate` per G^One state, in time order.
    - ``bodies``: filled by feature extraction; ``unclustered`` grasps are those whose ``body`` is None.
    - ``solver``: a :class:`SolverReport`; ``meta``: provenance (recording source, parameters).
    """

    method: str
    frames: np.ndarray
    t: np.ndarray
    world_T_object: np.ndarray
    covariance: np.ndarray | None
    grasps: tuple[GraspEstimate, ...]
    solver: SolverReport = dataclasses.field(default_factory=SolverReport)
    bodies: tuple[Body, ...] = ()
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "frames", _ro(self.frames, np.int64))
        for k in ("t", "world_T_object", "covariance"):
            object.__setattr__(self, k, _ro(getattr(self, k)))
        object.__setattr__(self, "grasps", tuple(self.grasps))
        object.__setattr__(self, "bodies", tuple(self.bodies))
        N = self.frames.shape[0]
        if self.t.shape != (N,) or self.world_T_object.shape != (N, 4, 4):
            raise DualgraspError(
                f"ObjectModel: frames {self.frames.shape}, t {self.t.shape} and world_T_object "
                f"{self.world_T_object.shape} disagree; expected [N], [N], [N, 4, 4]"
            )
        if self.covariance is not None and self.covariance.shape != (N, 6, 6):
            raise DualgraspError(f"ObjectModel: covariance must be [N, 6, 6], got {self.covariance.shape}")

    @property
    def final_world_T_object(self) -> np.ndarray:
        return self.world_T_object[-1]

    @property
    def final_covariance(self) -> np.ndarray | None:
        if self.covariance is None:
            return None
        c = self.covariance[-1]
        return None if np.isnan(c).any() else c

    def pose_at(self, frame: int) -> np.ndarray:
        """``world_T_object`` at recording frame ``frame`` (must be a held frame)."""
        i = int(np.searchsorted(self.frames, frame))
        if i >= len(self.frames) or self.frames[i] != frame:
            raise DualgraspError(f"frame {frame} is not a held frame of this model")
        return self.world_T_object[i]

    def contact_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """All contact points ``[M, 3]`` in the object frame and the grasp id of each ``[M]``."""
        pts, ids = [], []
        for g in self.grasps:
            p = g.contact_points()
            pts.append(p)
            ids.extend([g.id] * len(p))
        return (np.concatenate(pts) if pts else np.zeros((0, 3))), np.array(ids, dtype=int)

    # -- MODEL.json -------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        def mat(a):
            return None if a is None or np.isnan(np.asarray(a)).any() else np.asarray(a).tolist()

        def vec(a):
            return None if a is None else [None if not np.isfinite(x) else float(x) for x in np.asarray(a).ravel()]

        grasps = []
        for g in self.grasps:
            contacts = []
            for f in g.fingers:
                k = FINGERS.index(f)
                if not np.all(np.isfinite(g.contacts[k])):
                    continue
                contacts.append({
                    "finger": f,
                    "xyz": g.contacts[k].tolist(),
                    "covariance": None if g.contact_cov is None else mat(g.contact_cov[k]),
                })
            grasps.append({
                "id": g.id, "hand": g.hand_name, "t_start": g.t_start, "t_end": g.t_end,
                "frame_start": g.start, "frame_end": g.end,
                "contacts": contacts,
                "diodes_object": [vec(r) for r in g.diodes_object],
                "direction": vec(g.direction), "center": vec(g.center),
                "center_covariance": None if g.center_cov is None else mat(g.center_cov),
                "body": g.body,
                "approach": None if g.approach is None else {"origin": vec(g.approach.origin), "direction": vec(g.approach.direction)},
                "gobb": None if g.gobb is None else {
                    "center": vec(g.gobb.center), "axes": [vec(a) for a in g.gobb.axes], "extents": vec(g.gobb.extents),
                    "extents_std": vec(g.gobb.extents_std),
                },
            })
        cov = self.covariance
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "method": self.method,
            "units": "m",
            "object_frame": OBJECT_FRAME,
            "covariance_convention": "Pose3 tangent (rotation, translation), body frame",
            "frames": {
                "t": self.t.tolist(),
                "index": self.frames.tolist(),
                "world_T_object": self.world_T_object.tolist(),
                "covariance": [None] * len(self.t) if cov is None else [mat(c) for c in cov],
            },
            "final": {
                "t": float(self.t[-1]) if len(self.t) else None,
                "world_T_object": self.world_T_object[-1].tolist() if len(self.t) else None,
                "covariance": mat(self.final_covariance),
            },
            "grasps": grasps,
            "bodies": [{"id": b.id, "grasps": list(b.grasps), "axis": vec(b.axis)} for b in self.bodies],
            "solver": {
                "iterations": int(self.solver.iterations), "final_error": _num(self.solver.final_error),
                "seconds": _num(self.solver.seconds), "converged": bool(self.solver.converged),
                "initial_error": _num(self.solver.initial_error), **jsonable(dict(self.solver.extra)),
            },
            "meta": jsonable(dict(self.meta)),
        }

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "MODEL.json") -> "ObjectModel":
        if d.get("format") != MODEL_FORMAT:
            raise DualgraspError(f"{source}: not a dualgrasp model (format {d.get('format')!r}, expected {MODEL_FORMAT!r})")
        if int(d.get("version", -1)) > MODEL_VERSION:
            raise DualgraspError(f"{source}: model version {d.get('version')} is newer than this library reads ({MODEL_VERSION}); upgrade dualgrasp_fg")
        try:
            fr = d["frames"]
            N = len(fr["t"])
            cov_list = fr.get("covariance") or [None] * N
            cov = None
            if any(c is not None for c in cov_list):
                cov = np.array([np.full((6, 6), np.nan) if c is None else np.array(c, float) for c in cov_list])

            def arr(v, shape):
                if v is None:
                    return None
                return np.array([np.nan if x is None else x for x in np.ravel(np.array(v, dtype=object))], float).reshape(shape)

            grasps = []
            for g in d["grasps"]:
                contacts = np.full((5, 3), np.nan)
                ccov = np.full((5, 3, 3), np.nan)
                fingers = []
                any_cov = False
                for c in g["contacts"]:
                    k = FINGERS.index(c["finger"])
                    fingers.append(c["finger"])
                    contacts[k] = c["xyz"]
                    if c.get("covariance") is not None:
                        ccov[k] = c["covariance"]
                        any_cov = True
                fingers = [f for f in FINGERS if f in fingers] or list(g.get("fingers", []))
                dob = g.get("diodes_object")
                gobb = g.get("gobb")
                ap = g.get("approach")
                grasps.append(GraspEstimate(
                    id=int(g["id"]), hand=HANDS.index(g["hand"]), start=int(g.get("frame_start", -1)),
                    end=int(g.get("frame_end", -1)), t_start=float(g["t_start"]), t_end=float(g["t_end"]),
                    fingers=tuple(fingers),
                    diodes_object=np.full((9, 3), np.nan) if dob is None else arr(dob, (9, 3)),
                    contacts=contacts, contact_cov=ccov if any_cov else None,
                    direction=arr(g.get("direction"), (3,)), center=arr(g.get("center"), (3,)),
                    center_cov=arr(g.get("center_covariance"), (3, 3)), body=g.get("body"),
                    approach=None if ap is None else Approach(arr(ap["origin"], (3,)), arr(ap["direction"], (3,))),
                    gobb=None if gobb is None else GOBB(arr(gobb["center"], (3,)), arr(gobb["axes"], (3, 3)),
                                                        arr(gobb["extents"], (3,)), arr(gobb.get("extents_std"), (3,))),
                ))
            s = dict(d.get("solver", {}))
            solver = SolverReport(
                iterations=int(s.pop("iterations", 0)), final_error=_unnum(s.pop("final_error", None)),
                seconds=_unnum(s.pop("seconds", None)), converged=bool(s.pop("converged", True)),
                initial_error=_unnum(s.pop("initial_error", None)), extra=s,
            )
            t = np.array(fr["t"], float)
            return cls(
                method=d["method"], frames=np.array(fr.get("index", range(N)), dtype=np.int64), t=t,
                world_T_object=np.array(fr["world_T_object"], float).reshape(N, 4, 4), covariance=cov,
                grasps=tuple(grasps), solver=solver,
                bodies=tuple(Body(int(b["id"]), tuple(b["grasps"]), arr(b.get("axis"), (3,))) for b in d.get("bodies", [])),
                meta=d.get("meta", {}),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DualgraspError(f"{source}: malformed model ({type(exc).__name__}: {exc})") from None


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _unnum(x):
    return float("nan") if x is None else float(x)


def jsonable(v):
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return None if not np.isfinite(v) else float(v)
    return v




def save_model(model: ObjectModel, path: str | Path) -> Path:
    """Write ``model`` as MODEL.json (format ``dualgrasp-model``, version 1) at ``path``.

    The JSON is made in memory first, then written by :func:`dualgrasp_fg._output.write_text` (a temporary
    file, fsynced, renamed over ``path``): a killed process or a full disk leaves the previous model intact.
    """
    from ._output import write_text

    text = json.dumps(model.to_dict(), indent=1)
    return write_text(path, text, "the model")


def load_model(path: str | Path) -> ObjectModel:
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise DualgraspError(f"{path}: no such model file") from None
    except ValueError as exc:
        raise DualgraspError(f"{path}: not valid JSON ({exc})") from None
    return ObjectModel.from_dict(d, source=str(path))
