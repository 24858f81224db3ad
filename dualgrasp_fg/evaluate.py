"""Metrics of an :class:`~dualgrasp_fg.model.ObjectModel` against a simulated ground truth.

:func:`evaluate` returns one flat dict with every metric key of the outside contract (``CONTRACT.md``,
"Metrics"); a metric that does not apply (no covariance, no timeline given, ...) is ``None``.

Frames
------
The simulator's truth is in the object's *body* frame: ``world_T_body(t)`` and contact points ``p_body``.
Every model is in the *object frame*: the world frame at the model's first held frame ``t0``
(``model.frames[0]``). The truth is re-expressed in that convention before anything is compared::

    truth_world_T_objframe(t) = world_T_body(t) @ inv(world_T_body(t0))       # identity at t0
    p_objframe              = world_T_body(t0) @ p_body                      # a body point, object frame

so that ``truth_world_T_objframe(t) @ p_objframe = world_T_body(t) @ p_body`` (the same world point).

Errors
------
- Position errors are taken *at the object itself*: the distance between the estimated and the true world
  position of the centroid ``c`` of all true contact points, ``|| world_T_object_est(t) c_obj -
  truth_world_T_objframe(t) c_obj ||``, so that they do not depend on where the world origin lies (a
  rotation error about a far-away origin would otherwise count as a large translation error).
- Rotation errors are the angle of ``R_est^T R_true`` in degrees.
- NEES of the final pose: ``e = Log(T_est^-1 T_true)`` in GTSAM's Pose3 tangent order (rotation,
  translation), in the body frame of the estimate, ``e^T P^-1 e`` with the model's final covariance ``P``
  (the model's convention ``T_true = T_est Exp(xi)``, ``xi ~ N(0, P)``). For an honest covariance it is
  chi-square with 6 degrees of freedom (mean 6).
- Contact errors: every estimated grasp is matched to the true grasp of the same hand whose frame range
  overlaps it most (one-to-one); the RMSE runs over every (grasp, finger) that both have a finite contact
  point for.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from .errors import EvaluationError
from .layout import FINGERS
from .model import ObjectModel
from .recording import GroundTruth, Recording

__all__ = [
    "METRIC_KEYS",
    "evaluate",
    "truth_in_object_frame",
    "match_grasps",
    "matched_contacts",
    "rotation_angle_deg",
    "metrics_table",
    "nees_interval",
    "checked_frames",
    "true_contact_centroid",
    "model_seconds",
]

#: Every metric key of CONTRACT.md, in the order tables print them.
METRIC_KEYS: tuple[str, ...] = (
    "final_position_error_m",
    "final_rotation_error_deg",
    "trajectory_rmse_position_m",
    "trajectory_rmse_rotation_deg",
    "contact_rmse_m",
    "final_pose_nees",
    "contact_f1",
    "grasp_boundary_error_s",
    "calibration_offset_error_m",
    "clustering_ari",
    "gobb_containment",
    "seconds",
)


# -- small SE(3) helpers (4x4 homogeneous matrices) ---------------------------------------------------------
def _inv(T: np.ndarray) -> np.ndarray:
    """Inverse of one or many rigid transforms ``[..., 4, 4]`` (:func:`dualgrasp_fg.geometry.inverse_pose`)."""
    from .geometry import inverse_pose

    return inverse_pose(T)


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T @ p`` for transforms ``[..., 4, 4]`` and points ``[..., 3]`` (broadcast)."""
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def rotation_angle_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Angle of ``R_est^T R_true`` in degrees, ``[...]`` for rotations ``[..., 3, 3]``
    (:func:`dualgrasp_fg.geometry.rotation_distance`: atan2 form, accurate near 0 and near 180 degrees)."""
    from .geometry import rotation_distance

    return np.degrees(rotation_distance(R_est, R_true))


def truth_in_object_frame(truth: GroundTruth, t0: int) -> np.ndarray:
    """``[T, 4, 4]``: the true ``world_T_objframe(t) = world_T_body(t) @ inv(world_T_body(t0))``.

    ``t0`` is the frame whose world frame is the object frame (the model's first held frame).
    """
    W = np.asarray(truth.world_T_object, dtype=float)
    return W @ _inv(W[t0])


def _true_contacts_body(truth: GroundTruth) -> np.ndarray:
    """``[N, 3]``: every finite true contact point of every true grasp, in the body frame (metres)."""
    parts = [g.contacts_object[np.array(g.fingers, bool)] for g in truth.grasps]
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    return pts[np.all(np.isfinite(pts), axis=1)]


def true_contact_centroid(truth: GroundTruth) -> np.ndarray:
    """``[3]``: the centroid of every true contact point, in the body frame — where :func:`evaluate` takes the
    position errors (mapped into the object frame by ``world_T_body(t0)``)."""
    c = _true_contacts_body(truth)
    if len(c) == 0:
        raise EvaluationError("the ground truth has no contact points to place the object's centroid")
    return c.mean(axis=0)


def _grasp_frames(g, t: np.ndarray) -> tuple[int, int]:
    """Frame range of an estimated grasp; from its times when a model file did not keep the frames."""
    if g.start >= 0 and g.end > g.start:
        return int(g.start), int(g.end)
    s = int(np.searchsorted(t, g.t_start - 1e-9))
    e = int(np.searchsorted(t, g.t_end + 1e-9, side="right"))
    return s, max(e, s + 1)


def match_grasps(model: ObjectModel, recording: Recording) -> dict[int, int]:
    """Estimated grasp id -> index of the true grasp it is matched to (same hand, largest frame overlap).

    One-to-one, greedy by overlap: the pairs with the largest overlap are taken first. Estimated grasps
    that overlap no true grasp of their hand are left out.
    """
    truth = recording.truth
    if truth is None:
        raise EvaluationError(f"recording {recording.meta.get('source', '')}: has no ground truth to match grasps to")
    cands = []
    for g in model.grasps:
        s, e = _grasp_frames(g, recording.t)
        for j, tg in enumerate(truth.grasps):
            if tg.hand != g.hand:
                continue
            ov = min(e, tg.end) - max(s, tg.start)
            if ov > 0:
                cands.append((ov, g.id, j))
    cands.sort(key=lambda c: (-c[0], c[1], c[2]))
    out: dict[int, int] = {}
    used: set[int] = set()
    for _ov, gid, j in cands:
        if gid in out or j in used:
            continue
        out[gid] = j
        used.add(j)
    return out


def nees_interval(n_trials: int, dof: int = 6, level: float = 0.95) -> tuple[float, float]:
    """Two-sided ``level`` interval of the *mean* NEES of ``n_trials`` independent honest trials.

    The sum of ``n`` NEES values of a consistent estimator is chi-square with ``n * dof`` degrees of freedom;
    the interval is ``chi2.ppf([(1-level)/2, (1+level)/2], n dof) / n``.
    """
    from scipy.stats import chi2

    if n_trials < 1:
        raise EvaluationError("nees_interval: needs at least one trial")
    a = (1.0 - level) / 2.0
    k = n_trials * dof
    return float(chi2.ppf(a, k) / n_trials), float(chi2.ppf(1.0 - a, k) / n_trials)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _pose_nees(T_est: np.ndarray, T_true: np.ndarray, P: np.ndarray) -> float | None:
    import gtsam

    e = gtsam.Pose3.Logmap(gtsam.Pose3(T_est).between(gtsam.Pose3(T_true)))
    try:
        return float(e @ np.linalg.solve(P, e))
    except np.linalg.LinAlgError:
        return None


def matched_contacts(model: ObjectModel, truth: GroundTruth, matches: Mapping[int, int],
                     objframe_T_body: np.ndarray):
    """``(grasp, true grasp index, finger index, estimated [3], true [3])`` of every contact ``contact_rmse_m`` is
    taken over: the model's grasps matched to a true grasp (``matches``, :func:`match_grasps`), the fingers both
    have in contact, both points finite; the true point mapped into the model's object frame by
    ``objframe_T_body`` (``world_T_object`` at the model's first held frame)."""
    for g in model.grasps:
        j = matches.get(g.id)
        if j is None:
            continue
        tg = truth.grasps[j]
        true_obj = _apply(objframe_T_body, tg.contacts_object)
        for k, f in enumerate(FINGERS):
            if f not in g.fingers or not tg.fingers[k]:
                continue
            a, b = g.contacts[k], true_obj[k]
            if np.all(np.isfinite(a)) and np.all(np.isfinite(b)):
                yield g, j, k, a, b


def _contact_rmse(model: ObjectModel, truth: GroundTruth, matches: Mapping[int, int], objframe_T_body: np.ndarray):
    d2 = [float(np.sum((a - b) ** 2)) for *_, a, b in matched_contacts(model, truth, matches, objframe_T_body)]
    return float(np.sqrt(np.mean(d2))) if d2 else None


def _optional(module: str, name: str):
    """A metric helper of another layer (timeline, calibration, features), imported on first use.

    Imported lazily only to keep ``import dualgrasp_fg.evaluate`` light; a missing module or name is a bug and
    raises, so that a metric can never turn into ``None`` silently.
    """
    import importlib

    return getattr(importlib.import_module(f"{__package__}.{module}"), name)


def _features_metrics(model: ObjectModel, truth: GroundTruth, matches: Mapping[int, int],
                      objframe_T_body: np.ndarray) -> tuple[float | None, float | None]:
    """``clustering_ari`` and ``gobb_containment`` with the helpers of :mod:`dualgrasp_fg.features`.

    - ARI: the model's body labels (``features.body_labels``: an unclustered grasp is a singleton) against the
      true part of each matched true grasp, over the matched grasps (None when fewer than two).
    - Containment: ``features.gobb_containment`` with, for each matched grasp, the true contact points of its
      true grasp re-expressed in the model's object frame.

    Both are None for a model without bodies (no feature extraction).
    """
    if not model.bodies:
        return None, None
    ari_fn = _optional("features", "adjusted_rand_index")
    labels_fn = _optional("features", "body_labels")
    cont_fn = _optional("features", "gobb_containment")
    ari = cont = None
    ids = [g.id for g in model.grasps if g.id in matches]
    if ari_fn is not None and labels_fn is not None and len(ids) >= 2:
        labels = dict(zip([g.id for g in model.grasps], labels_fn(model)))
        ari = _num(ari_fn([labels[i] for i in ids], [truth.grasps[matches[i]].part for i in ids]))
    if cont_fn is not None:
        points = {}
        for gid in ids:
            tg = truth.grasps[matches[gid]]
            p = _apply(objframe_T_body, np.asarray(tg.contacts_object, float))
            points[gid] = p[np.array(tg.fingers, bool)]
        cont = _num(cont_fn(model, points))
    return ari, cont


def evaluate(
    model: ObjectModel,
    truth_recording: Recording,
    *,
    timeline=None,
    calibration_offsets: np.ndarray | None = None,
    contacts: np.ndarray | None = None,
) -> dict[str, Any]:
    """Every CONTRACT metric of ``model`` against the ground truth of ``truth_recording``.

    Parameters
    ----------
    model : ObjectModel
        An estimate whose ``frames`` index into ``truth_recording``.
    truth_recording : Recording
        The recording the model was made from, with its ``truth`` (a simulated recording).
    timeline : Timeline, optional
        The timeline the model was built from; gives ``grasp_boundary_error_s`` (and ``contact_f1`` from
        its ``contacts`` when ``contacts`` is not given).
    calibration_offsets : (2, 5) array, optional
        The diode-to-contact offsets (metres) the model used; gives ``calibration_offset_error_m``.
    contacts : (T, 2, 5) bool array, optional
        Detected per-finger contacts; gives ``contact_f1``.

    Returns
    -------
    dict
        The keys of :data:`METRIC_KEYS` (floats, or None where a metric does not apply) and ``method``.
        Units: metres, degrees, seconds.
    """
    src = truth_recording.meta.get("source", "") or "the truth recording"
    truth = _checked_truth(model, truth_recording, src)
    frames = np.asarray(model.frames, dtype=np.int64)
    objframe_T_body = np.asarray(truth.world_T_object, dtype=float)[int(frames[0])]  # body points -> object frame
    matches = match_grasps(model, truth_recording)
    out: dict[str, Any] = {k: None for k in METRIC_KEYS}
    out.update(_pose_metrics(model, truth, frames, src))
    out["contact_rmse_m"] = _contact_rmse(model, truth, matches, objframe_T_body)
    out.update(_frontend_metrics(model, truth_recording, truth, timeline, calibration_offsets, contacts))
    out["clustering_ari"], out["gobb_containment"] = _features_metrics(model, truth, matches, objframe_T_body)
    out["seconds"] = model_seconds(model)
    out["method"] = model.method
    return out


def model_seconds(model: ObjectModel) -> float | None:
    """The reconstruction's wall time: the whole pipeline's where the model records it, else the solver's."""
    secs = model.meta.get("pipeline_seconds") if isinstance(model.meta, Mapping) else None
    if secs is None:
        secs = model.solver.seconds
    return _num(secs)


def _checked_truth(model: ObjectModel, rec: Recording, src: str) -> GroundTruth:
    """``rec``'s ground truth, after checking that the model's held frames are frames of ``rec`` (same times)."""
    truth = rec.truth
    if truth is None:
        raise EvaluationError(f"{src}: has no ground truth (only simulated recordings can be evaluated); "
                              "use `dualgrasp compare` for the solver statistics of a real recording, or "
                              "`dualgrasp evaluate --truth-markers` if the object carries markers")
    checked_frames(model, rec, src)
    return truth


def checked_frames(model: ObjectModel, rec: Recording, src: str) -> np.ndarray:
    """The model's held frames ``[K]`` (int), after checking that they are frames of ``rec`` at the same times;
    an :class:`EvaluationError` naming ``src`` and the first frame that differs otherwise."""
    T = rec.n_frames
    frames = np.asarray(model.frames, dtype=np.int64)
    if frames.size == 0:
        raise EvaluationError(f"{src}: the {model.method} model has no held frames to compare")
    if frames.min() < 0 or frames.max() >= T:
        raise EvaluationError(
            f"{src}: the {model.method} model refers to frames {int(frames.min())}..{int(frames.max())} but the "
            f"recording has {T} frames; evaluate the model against the recording it was made from"
        )
    if not np.allclose(rec.t[frames], model.t, atol=1e-6, rtol=0):
        i = int(np.flatnonzero(~np.isclose(rec.t[frames], model.t, atol=1e-6, rtol=0))[0])
        raise EvaluationError(
            f"{src}: model frame {int(frames[i])} is at t={model.t[i]:.6f} s but the recording has "
            f"t={rec.t[frames[i]]:.6f} s there; evaluate the model against the recording it was made from"
        )
    return frames


def _pose_metrics(model: ObjectModel, truth: GroundTruth, frames: np.ndarray, src: str) -> dict[str, Any]:
    """The pose errors (final and trajectory RMSE, at the true contacts' centroid) and the final pose's NEES."""
    t0 = int(frames[0])
    W_body = np.asarray(truth.world_T_object, dtype=float)
    objframe_T_body = W_body[t0]  # maps body-frame points into the object frame (world at t0)
    W_true = W_body[frames] @ _inv(W_body[t0])
    W_est = np.asarray(model.world_T_object, dtype=float)
    c_body = _true_contacts_body(truth)
    if len(c_body) == 0:
        raise EvaluationError(f"{src}: the ground truth has no contact points to place the object's centroid")
    c_obj = _apply(objframe_T_body, c_body.mean(axis=0))
    pos_err = np.linalg.norm(_apply(W_est, c_obj) - _apply(W_true, c_obj), axis=-1)
    rot_err = rotation_angle_deg(W_est[:, :3, :3], W_true[:, :3, :3])
    P = model.final_covariance
    return dict(
        final_position_error_m=float(pos_err[-1]),
        final_rotation_error_deg=float(rot_err[-1]),
        trajectory_rmse_position_m=_rms(pos_err),
        trajectory_rmse_rotation_deg=_rms(rot_err),
        final_pose_nees=_pose_nees(W_est[-1], W_true[-1], P) if P is not None else None,
    )


def _frontend_metrics(model: ObjectModel, rec: Recording, truth: GroundTruth, timeline, calibration_offsets,
                      contacts) -> dict[str, float | None]:
    """``contact_f1``, ``grasp_boundary_error_s`` and ``calibration_offset_error_m`` (None where not given).

    A model read from MODEL.json has no timeline: its grasps' frame ranges are the timeline it used, the
    offsets it used are in its meta, and the contacts are those the front end detects on this recording with
    its default parameters (what the pipeline uses unless told otherwise).
    """
    out: dict[str, float | None] = {}
    given = timeline is not None
    if timeline is None:
        timeline = _timeline_of_model(model, rec)
    if calibration_offsets is None and isinstance(model.meta, Mapping) and model.meta.get("calibrated"):
        off = model.meta.get("offsets_m")
        calibration_offsets = None if off is None else np.asarray(off, dtype=float)
    if contacts is None and given:
        contacts = getattr(timeline, "contacts", None)
    if contacts is None and rec.fsr is not None:
        contacts = _optional("timeline", "detect_contacts")(rec)
    if contacts is not None:
        out["contact_f1"] = _num(_optional("timeline", "contact_f1")(np.asarray(contacts, bool), truth))
    if timeline is not None:
        out["grasp_boundary_error_s"] = _num(_optional("timeline", "grasp_boundary_error_s")(timeline, rec))
    if calibration_offsets is not None:
        oe = _optional("calibration", "offset_error_m")
        out["calibration_offset_error_m"] = _num(oe(np.asarray(calibration_offsets, float), truth))
    return out


def _timeline_of_model(model: ObjectModel, rec: Recording):
    """The grasp timeline a model was built on, from its grasps' frame ranges (None when it lacks them)."""
    from .timeline import HandGrasp, Timeline

    grasps = []
    for g in model.grasps:
        if g.start < 0 or g.end <= g.start:
            return None
        grasps.append(HandGrasp(g.id, g.hand, int(g.start), int(g.end), tuple(g.fingers)))
    if not grasps:
        return None
    held = np.zeros(rec.n_frames, bool)
    held[np.asarray(model.frames, dtype=np.int64)] = True
    # a model keeps no per-finger contacts: all False here, never used for contact_f1 (_frontend_metrics)
    no_contacts = np.zeros((rec.n_frames, 2, len(FINGERS)), bool)
    return Timeline(tuple(grasps), (), no_contacts, held, rec.t)


def _num(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# -- printing ---------------------------------------------------------------------------------------------
_UNITS = {  # key -> (label, scale, format)
    "final_position_error_m": ("final position error [mm]", 1e3, "{:.3f}"),
    "final_rotation_error_deg": ("final rotation error [deg]", 1.0, "{:.3f}"),
    "trajectory_rmse_position_m": ("trajectory RMSE position [mm]", 1e3, "{:.3f}"),
    "trajectory_rmse_rotation_deg": ("trajectory RMSE rotation [deg]", 1.0, "{:.3f}"),
    "contact_rmse_m": ("contact RMSE [mm]", 1e3, "{:.3f}"),
    "final_pose_nees": ("final pose NEES (6 dof, mean 6)", 1.0, "{:.2f}"),
    "contact_f1": ("contact F1", 1.0, "{:.4f}"),
    "grasp_boundary_error_s": ("grasp boundary error [ms]", 1e3, "{:.1f}"),
    "calibration_offset_error_m": ("calibration offset error [mm]", 1e3, "{:.3f}"),
    "clustering_ari": ("clustering ARI", 1.0, "{:.3f}"),
    "gobb_containment": ("GOBB containment", 1.0, "{:.3f}"),
    "seconds": ("wall time [s]", 1.0, "{:.2f}"),
}


def format_metric(key: str, value) -> str:
    """One metric value in the unit the tables use (mm, deg, ms), ``-`` where it does not apply."""
    if value is None:
        return "-"
    if key in _UNITS:
        _, scale, fmt = _UNITS[key]
        return fmt.format(float(value) * scale)
    return str(value)


def metrics_table(results: Mapping[str, Mapping[str, Any]], keys: Sequence[str] = METRIC_KEYS) -> str:
    """A plain-text table: one row per metric, one column per method (``results[method] = metrics``)."""
    names = list(results)
    rows = [["metric", *names]]
    for k in keys:
        rows.append([_UNITS.get(k, (k,))[0], *(format_metric(k, results[n].get(k)) for n in names)])
    return text_table(rows)


def text_table(rows: Iterable[Sequence[str]]) -> str:
    rows = [list(map(str, r)) for r in rows]
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for n, r in enumerate(rows):
        lines.append("  ".join(c.ljust(w[0]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r)).rstrip())
        if n == 0:
            lines.append("  ".join("-" * x for x in w))
    return "\n".join(lines)


