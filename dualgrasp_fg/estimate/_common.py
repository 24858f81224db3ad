"""What every estimator shares: input checks, the contact-offset uncertainty rule, contact points with their
covariance, a grasp's :class:`~dualgrasp_fg.model.GraspEstimate`, the drift pivots and the world shift.

Positions are metres; object-frame quantities are in the frame of the model (the world frame at the first held
frame); pose covariances are in GTSAM's tangent order (rotation, then translation), body frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..calibration import DEFAULT_OFFSET_STD, DEFAULT_OFFSETS, contact_model_covariance, contact_points
from ..errors import EstimationError
from ..layout import DIODE_ROLES, HANDS
from ..model import GraspEstimate, ObjectModel
from ..recording import Recording
from ..timeline import HandGrasp, Timeline

__all__ = [
    "CALIBRATED_OFFSET_STD",
    "OFFSET_STD_FLOOR",
    "source_of",
    "validate_inputs",
    "require_chain",
    "offset_std",
    "calibrated_offset_std",
    "contacts_with_covariance",
    "wrist_in_object",
    "grasp_estimate",
    "pivots",
    "shift_model",
]

#: Offset uncertainty [m] for calibrated offsets given without their session (``pipeline.reconstruct`` passes
#: the session's own per-finger standard errors instead): the calibration front end's error on simulated
#: sessions of 6 presses per finger, rounded up.
CALIBRATED_OFFSET_STD = 0.0003

#: Floor [m] of a calibrated finger's offset uncertainty: the press-to-press scatter of a dozen presses can be
#: small by chance, and it leaves out what is common to all presses (the plane's equation, the pad's
#: compression at the session's pressing force).
OFFSET_STD_FLOOR = 0.0001


def source_of(rec: Recording) -> str:
    """The recording's name for messages (``meta["source"]``, or ``"recording"``)."""
    return rec.meta.get("source", "") or "recording"


def validate_inputs(rec: Recording, timeline: Timeline, offsets, filled, *, estimator: str, needs: str):
    """Check an estimator's inputs; return the offsets ``[2, 5]`` (m, float) and ``filled`` ``[T, 2, 9]`` (bool or
    None).

    ``estimator`` names the function in messages (``"estimate_graph"``); ``needs`` says what the method needs a
    held period for. The timeline's own structure is checked by :class:`~dualgrasp_fg.timeline.Timeline`.

    Raises
    ------
    EstimationError
        Not a Recording or Timeline, a timeline without grasps or built for another recording, offsets that are
        not a finite ``[2, 5]`` array, ``filled`` of another shape.
    """
    if not isinstance(rec, Recording):
        raise EstimationError(f"{estimator}: expected a Recording, got {type(rec).__name__}")
    T = rec.n_frames
    src = source_of(rec)
    if not isinstance(timeline, Timeline):
        raise EstimationError(f"{src}: {estimator} needs a Timeline, got {type(timeline).__name__}")
    if not timeline.grasps:
        raise EstimationError(f"{src}: the timeline has no grasps; {needs} needs at least one held period")
    if np.shape(timeline.times) != (T,):
        raise EstimationError(
            f"{src}: the timeline was built for {np.shape(timeline.times)[0] if np.ndim(timeline.times) else '?'} "
            f"frames but the recording has {T}; build the timeline from this recording")
    try:
        off = np.asarray(offsets, dtype=np.float64)
    except (TypeError, ValueError):
        raise EstimationError(f"{src}: offsets must be a [2, 5] array of metres, got {offsets!r}") from None
    if off.shape != (2, 5) or not np.all(np.isfinite(off)):
        raise EstimationError(f"{src}: offsets must be a finite [2, 5] array of metres (hand x finger), "
                              f"got shape {list(off.shape)}")
    if filled is not None:
        filled = np.asarray(filled, dtype=bool)
        if filled.shape != (T, 2, len(DIODE_ROLES)):
            raise EstimationError(f"{src}: filled must be [T, 2, 9] = [{T}, 2, 9] bool, got {list(filled.shape)}")
    return off, filled


def require_chain(rec: Recording, timeline: Timeline, *, states: bool = False) -> None:
    """Raise an EstimationError unless consecutive grasps overlap (the object frame is carried across every
    handover). With ``states``, also require one two-hand state per handover and consecutive grasps by different
    hands (the SVD baseline's chain of eqs. 6-7 runs through them). The timeline's own structure (grasps inside
    the recording, in time order; states inside their grasps) is :class:`~dualgrasp_fg.timeline.Timeline`'s."""
    src, t, gs = source_of(rec), timeline.times, timeline.grasps
    for i in range(len(gs) - 1):
        a, b = gs[i], gs[i + 1]
        if b.start >= a.end:
            raise EstimationError(
                f"{src}: chain break: grasp {i} ({a.hand_name} hand) ends at t={t[a.end - 1]:.3f} s before grasp "
                f"{i + 1} ({b.hand_name} hand) starts at t={t[b.start]:.3f} s; no two-hand state joins them, so "
                "the object frame cannot be carried across (fix the timeline or split the recording)")
    if not states:
        return
    if len(timeline.overlaps) != len(gs) - 1:
        raise EstimationError(f"{src}: the timeline has {len(gs)} grasps but {len(timeline.overlaps)} two-hand "
                              "states; consecutive grasps must overlap (the chain of eqs. 6-7 would break)")
    for i in range(len(gs) - 1):
        if gs[i].hand == gs[i + 1].hand:
            raise EstimationError(f"{src}: grasps {i} and {i + 1} are both by the {HANDS[gs[i].hand]} hand; a "
                                  "two-hand state needs both hands")


def offset_std(offsets, given=None) -> np.ndarray:
    """The contact-offset uncertainty ``[2, 5]`` (m, hand x finger) that applies to ``offsets`` ``[2, 5]`` (m).

    ``given`` (one value or ``[2, 5]``, e.g. ``GraphParams.contacts.offset_std``) wins; otherwise
    :data:`~dualgrasp_fg.calibration.DEFAULT_OFFSET_STD` when the offsets are the defaults (no calibration), and
    :data:`CALIBRATED_OFFSET_STD` when they are not (calibrated offsets given without their session).
    """
    if given is None:
        given = DEFAULT_OFFSET_STD if np.allclose(offsets, DEFAULT_OFFSETS) else CALIBRATED_OFFSET_STD
    return np.broadcast_to(np.asarray(given, float), (2, 5))


def calibrated_offset_std(calib) -> tuple:
    """Per-finger offset uncertainty ``[2][5]`` (m) from a :class:`~dualgrasp_fg.calibration.GloveCalibration`.

    A finger with two or more touches: the standard error of its offset (``std / sqrt(touches)``), at least
    :data:`OFFSET_STD_FLOOR`; with one touch: :data:`CALIBRATED_OFFSET_STD`; a finger that fell back to the
    default offset: :data:`~dualgrasp_fg.calibration.DEFAULT_OFFSET_STD`. Nested tuples, JSON-ready.
    """
    se = np.asarray(calib.stderr, float)
    n = np.asarray(calib.n_touches)
    out = np.where(n == 0, DEFAULT_OFFSET_STD,
                   np.where(np.isfinite(se) & (n >= 2), np.maximum(np.nan_to_num(se), OFFSET_STD_FLOOR),
                            CALIBRATED_OFFSET_STD))
    return tuple(tuple(float(x) for x in row) for row in out)


def contacts_with_covariance(nails: np.ndarray, finger_mask: np.ndarray, offsets_hand: np.ndarray,
                             nail_cov: np.ndarray, use: np.ndarray, *, offset_std_hand, direction_std,
                             directions: np.ndarray | None = None, direction_moment: np.ndarray | None = None,
                             direction_gradient: np.ndarray | None = None):
    """Contact points ``[5, 3]`` (m) and their covariances ``[5, 3, 3]`` (m², NaN where unknown).

    The nails' covariance is propagated to first order through
    :func:`~dualgrasp_fg.calibration.contact_points` by a central-difference Jacobian, and the contact rule's own
    error (:func:`~dualgrasp_fg.calibration.contact_model_covariance`: the offset along the pad direction, the
    direction across it) is added. With given ``directions`` (from the object's surface) the direction is not a
    function of this grasp's nails: each contact moves with its nail, and the direction's own error is that of
    the fit (``direction_std`` per finger).

    Parameters
    ----------
    nails : (5, 3) float
        The grasp's nail diodes (thumb..little), any frame, NaN where unknown.
    finger_mask : (5,) bool
        The fingers in contact.
    offsets_hand : (5,) float
        Nail-to-contact offsets of the hand [m].
    nail_cov : (3k, 3k) float
        Joint covariance of the ``k`` nails selected by ``use``, in nail order (the batch graph's marginal of the
        diode set; a block diagonal when the nails are taken independent, as the live estimator does).
    use : (5,) bool
        The nails whose uncertainty counts (those with a covariance).
    offset_std_hand : float or (5,) float
        Offset uncertainty [m] per finger (:func:`offset_std`).
    direction_std : float or (5,) float
        Angular uncertainty [rad] of the pad direction.
    directions : (5, 3) float, optional
        Unit pad directions; default: the paper's rule
        (:func:`~dualgrasp_fg.calibration.offset_directions`).
    direction_moment : (5, 3, 3) float, optional
        The direction error's second moment where it replaces ``direction_std``'s first-order model (finite
        rows; :func:`~dualgrasp_fg.calibration.rule_direction_moments`, e.g. a rule that cannot tell the
        direction or its error measured on the recording).
    direction_gradient : (5, 5, 3, 3) float, optional
        With given ``directions``: how each turns with the grasp's nails, ``[j, i] = d u_j / d f_i``
        (:attr:`~dualgrasp_fg.contact_surface.SurfaceDirections.gradient`). Contact ``j`` then moves with nail
        ``i`` by ``δ_ij I + d_j du_j/df_i``, not one to one: on a ball of radius ``r`` that many grasps fix, a
        nail off along the surface carries its contact ``r / (r + d)`` as far.
    """
    contacts = contact_points(nails, finger_mask, offsets_hand, directions)
    ccov = np.full((5, 3, 3), np.nan)
    idx = np.flatnonzero(use)
    if idx.size == 0 or np.size(nail_cov) == 0:
        return contacts, ccov
    h = 1e-6
    J = np.zeros((15, 3 * idx.size))
    for j in range(3 * idx.size):
        n_idx, c = idx[j // 3], j % 3
        a = nails.copy()
        b = nails.copy()
        a[n_idx, c] += h
        b[n_idx, c] -= h
        ca = contact_points(a, finger_mask, offsets_hand, directions)
        cb = contact_points(b, finger_mask, offsets_hand, directions)
        J[:, j] = np.nan_to_num((ca - cb).ravel() / (2 * h))
        if directions is not None and direction_gradient is not None:
            for k in np.flatnonzero(np.all(np.isfinite(contacts), axis=1)):
                g = np.asarray(direction_gradient[k, n_idx], float)[:, c] * float(offsets_hand[k])
                if np.all(np.isfinite(g)):
                    J[3 * k:3 * k + 3, j] += g
    C = J @ nail_cov @ J.T
    rule = contact_model_covariance(nails, finger_mask & use, offsets_hand, offset_std=offset_std_hand,
                                    direction_std=direction_std, directions=directions,
                                    direction_moment=direction_moment)
    for f in np.flatnonzero(np.all(np.isfinite(contacts), axis=1) & use & np.isfinite(rule[:, 0, 0])):
        blk = C[3 * f:3 * f + 3, 3 * f:3 * f + 3]
        ccov[f] = 0.5 * (blk + blk.T) + rule[f]
    return contacts, ccov


def wrist_in_object(object_T_world: np.ndarray, wrist_world: np.ndarray) -> np.ndarray:
    """Mean ``[3]`` (m, object frame) of the wrist diode's sightings ``[n, 3]`` (world) brought into the object
    frame by ``object_T_world`` ``[n, 4, 4]``; NaN without sightings. The wrist is not rigid with the hand (A2):
    its mean serves the approach vector (eq. 13) only."""
    if len(wrist_world) == 0:
        return np.full(3, np.nan)
    wo = np.einsum("nij,nj->ni", object_T_world[:, :3, :3], wrist_world) + object_T_world[:, :3, 3]
    return wo.mean(axis=0)


def grasp_estimate(rec: Recording, gi: int, g: HandGrasp, diodes_object: np.ndarray, offsets_hand: np.ndarray, *,
                   contacts: np.ndarray | None = None, diodes_cov: np.ndarray | None = None,
                   contact_cov: np.ndarray | None = None) -> GraspEstimate:
    """Model grasp ``gi`` of timeline grasp ``g`` from its diode set ``[9, 3]`` (m, object frame).

    The contact points (Section III-B.3) are ``calibration.contact_points`` of the nails unless given (e.g. with
    their covariance from :func:`contacts_with_covariance`).
    """
    if contacts is None:
        contacts = contact_points(diodes_object[:5], g.finger_mask, offsets_hand)
    return GraspEstimate(
        id=gi, hand=g.hand, start=g.start, end=g.end, t_start=float(rec.t[g.start]), t_end=float(rec.t[g.end - 1]),
        fingers=g.fingers, diodes_object=diodes_object, contacts=contacts, diodes_cov=diodes_cov,
        contact_cov=contact_cov)


def pivots(timeline: Timeline, shapes: Sequence[np.ndarray] | None):
    """Drift pivot centres ``[G, 3]`` (m) and unit axes ``[G, 3]`` from the grasps' diode sets (object frame).

    Axis: thumb nail -> mean of the other contacting nails (the squeeze direction); centre: the middle of the
    two (the grasp centre, eq. 11). Without the thumb or another finger: the nails' centroid and their first
    principal direction.
    """
    G = len(timeline.grasps)
    C = np.zeros((G, 3))
    U = np.tile([0.0, 0.0, 1.0], (G, 1))
    if shapes is None:
        return C, U
    for gi, g in enumerate(timeline.grasps):
        sh = np.asarray(shapes[gi], dtype=np.float64)
        fm = np.asarray(g.finger_mask, dtype=bool) & np.isfinite(sh[:5, 0])
        others = [j for j in range(1, 5) if fm[j]]
        if fm[0] and others:
            f = sh[others].mean(axis=0)
            C[gi] = 0.5 * (sh[0] + f)
            d = f - sh[0]
            if np.linalg.norm(d) > 1e-6:
                U[gi] = d / np.linalg.norm(d)
                continue
        ok = np.isfinite(sh[:, 0])
        if ok.sum() >= 2:
            X = sh[ok] - sh[ok].mean(axis=0)
            C[gi] = sh[ok].mean(axis=0)
            U[gi] = np.linalg.svd(X, full_matrices=False)[2][0]
        elif ok.any():
            C[gi] = sh[ok].mean(axis=0)
    return C, U


def shift_model(model: ObjectModel, w: np.ndarray) -> ObjectModel:
    """The model of the same solution in a world moved by ``+w`` [m] (object frame = world at the first held
    frame).

    ``world_T_object = Tr(w) · T · Tr(-w)``; object-frame points move by ``+w``; a body-frame pose covariance
    (rotation, translation) becomes ``A Σ Aᵀ`` with ``A = Ad(Tr(w)) = [[I, 0], [w^, I]]``; point covariances
    are unchanged.
    """
    w = np.asarray(w, dtype=float).reshape(3)
    Tw, Tmw = np.eye(4), np.eye(4)
    Tw[:3, 3], Tmw[:3, 3] = w, -w
    poses = Tw @ np.asarray(model.world_T_object) @ Tmw
    cov = model.covariance
    if cov is not None:
        A = np.eye(6)
        A[3:, :3] = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        cov = A @ np.asarray(cov) @ A.T
    meta = model.meta
    em = (meta or {}).get("error_model")
    if cov is not None and em and em.get("white_final_covariance") is not None:
        # the white-noise final covariance the correlated one replaced moves with it
        white = A @ np.asarray(em["white_final_covariance"], dtype=float) @ A.T
        meta = {**meta, "error_model": {**em, "white_final_covariance": white.tolist()}}
    contacts = (meta or {}).get("contacts")
    if contacts and contacts.get("shapes"):
        # the fitted surface is in the object frame too
        meta = {**meta, "contacts": {**contacts, "shapes": [_shifted_shape(sh, w) for sh in contacts["shapes"]]}}
    grasps = tuple(dataclasses.replace(g, diodes_object=np.asarray(g.diodes_object) + w,
                                       contacts=np.asarray(g.contacts) + w) for g in model.grasps)
    return dataclasses.replace(model, world_T_object=poses, covariance=cov, grasps=grasps, meta=meta)


def _shifted_shape(sh: dict, w: np.ndarray) -> dict:
    """A fitted shape of ``meta["contacts"]["shapes"]`` with its points moved by ``+w``."""
    out = dict(sh)
    if sh.get("kind") == "plane":
        out["offset"] = float(sh["offset"] + np.asarray(sh["normal"], float) @ w)
    elif sh.get("kind") == "sphere":
        out["center"] = (np.asarray(sh["center"], float) + w).tolist()
    elif sh.get("kind") == "cylinder":
        a = np.asarray(sh["axis"], float)
        o = np.asarray(sh["point"], float) + w
        out["point"] = (o - (o @ a) * a).tolist()
    return out
