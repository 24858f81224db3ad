"""Partially observed grasps and the hand model (beyond the paper): the second pass of the clustering.

**Partial grasps** (:attr:`~FeatureParams.assign_partial`; :func:`assign_partial_grasps`). A grasp whose
thumb nail, or all but one of its finger nails, stayed hidden reaches the features with too few contact
points for eqs. 10–11 and would be unclustered whatever its part. Eq. 10 still gives such a grasp's
direction when the thumb is missing (:func:`~dualgrasp_fg.features.grasp.partial_direction`; exact, reported
in ``GraspEstimate.direction``). Its center (eq. 11) stays unknown (``center`` None, hence no approach vector
and no GOBB of its own), and the mean of its fingers' contact points stands for it. Each partial grasp gets
the body of the nearest fully observed grasp that passes both of eq. 12's tests against it (rule a); failing
that — or with no direction at all (one thumb–finger pair, a single contact) — the body that has a contact
point within :attr:`~FeatureParams.assign_proximity_m` of one of its own (rule b, touching the same place).
Partial grasps are leaves: they never link groups of fully observed grasps, nor make a body among
themselves, so they cannot merge parts that eq. 12 keeps apart; a fully observed grasp that eq. 12 left alone
makes a body with the partial grasps that match it. Their contact points join their body's (so the GOBBs
bound them); the body axis uses the fully observed grasps.

**The hand model** (:attr:`~FeatureParams.hand_model`, with ``assign_partial``; :func:`hand_models`,
:func:`predict_from_hand`). A grasp with no direction — no contact point at all, or one thumb–finger pair — is
matched (rule a) by the direction and center its back-of-hand diodes predict. In a precision grasp the hand
holds the part in front of the palm with the finger row along the knuckles, so in the frame of BACK1–3
(:func:`hand_frame`) the grasp direction and center change little from grasp to grasp; the relation is
learned per hand from the same model's fully observed grasps and used only where those grasps show it
(RMS scatter within :attr:`~FeatureParams.hand_model_max_deg` and :attr:`~FeatureParams.hand_model_max_m`, from
at least :attr:`~FeatureParams.hand_model_min_grasps`); on a hand where it scatters more, the check turns the
model off. A grasp placed this way has its body only: no direction, center, approach vector or GOBB of its
own (a grasp with one thumb–finger pair keeps its eq. 11 center and so gets an approach vector and a GOBB).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from ..layout import BACK1, BACK2, BACK3
from ..model import GraspEstimate
from .bodies import _renumber
from .params import FeatureParams

__all__ = ["hand_frame", "hand_models", "predict_from_hand", "assign_partial_grasps"]

#: A hand's learned relation: ``{"direction": (D_local [3], rms_angle_deg, n), "center": (c_local [3], rms_m, n)}``
HandModel = dict[str, tuple[np.ndarray, float, int]]


def hand_frame(diodes_object: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The back-of-hand frame of a grasp from rows BACK1, BACK2, BACK3 of ``diodes_object`` ``[9, 3]``.

    Returns ``(origin [3], R [3, 3])``: origin the three diodes' mean, rows of ``R`` the frame's axes in the
    object frame — x from BACK1 to BACK2, z normal to the three, y = z x x — so ``R @ (p - origin)`` is ``p``
    in the hand frame. None when a row is not finite or the three are (nearly) collinear.
    """
    b = np.asarray(diodes_object, float)[[BACK1, BACK2, BACK3]]
    if not np.all(np.isfinite(b)):
        return None
    x = b[1] - b[0]
    n = np.cross(x, b[2] - b[0])
    nx, nn = np.linalg.norm(x), np.linalg.norm(n)
    if nx < 1e-6 or nn < 1e-6 * nx:
        return None
    x, n = x / nx, n / nn
    return b.mean(axis=0), np.stack([x, np.cross(n, x), n])


def _learn_hand(Ds: list[np.ndarray], Cs: list[np.ndarray], p: FeatureParams) -> HandModel:
    """One hand's model from its grasps' directions and centers in its back frame (:func:`hand_models`)."""
    model: HandModel = {}
    if len(Ds) >= p.hand_model_min_grasps:
        Dm = np.stack(Ds)
        _, V = np.linalg.eigh(Dm.T @ Dm)
        D = V[:, -1]
        rms_deg = float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(np.abs(Dm @ D), 0.0, 1.0))) ** 2)))
        if rms_deg <= p.hand_model_max_deg:
            model["direction"] = (D, rms_deg, len(Dm))
    if len(Cs) >= p.hand_model_min_grasps:
        Cm = np.stack(Cs)
        c = Cm.mean(axis=0)
        rms_m = float(np.sqrt(np.mean(np.sum((Cm - c) ** 2, axis=1))))
        if rms_m <= p.hand_model_max_m:
            model["center"] = (c, rms_m, len(Cm))
    return model


def hand_models(
    grasps: Sequence[GraspEstimate], directions: Sequence[np.ndarray | None], centers: Sequence[np.ndarray | None],
    params: FeatureParams | None = None,
) -> dict[int, HandModel]:
    """Per hand, the grasp direction and the grasp center in the back-of-hand frame (:func:`hand_frame`),
    learned from the hand's grasps in the model (module docstring, the hand model).

    Returns
    -------
    dict hand -> {"direction": (D_local [3], rms_angle_deg, n), "center": (c_local [3], rms_m, n)}
        Learned from the hand's fully observed grasps (eqs. 10–11; a thumbless grasp's direction is exact but,
        from fewer fingers, less certain) with BACK1–3 seen: ``"direction"`` the principal axis of their
        ``sum D D^T`` in the hand frame, ``"center"`` the mean of their centers there. Each only with at least
        ``hand_model_min_grasps`` grasps whose RMS scatter about it is within ``hand_model_max_deg`` /
        ``hand_model_max_m``.
    """
    p = params or FeatureParams()
    out: dict[int, HandModel] = {}
    for hand in sorted({g.hand for g in grasps}):
        Ds, Cs = [], []
        for g, d, c in zip(grasps, directions, centers):
            if g.hand != hand or d is None or c is None:
                continue
            f = hand_frame(g.diodes_object)
            if f is None:
                continue
            Ds.append(f[1] @ np.asarray(d, float))
            Cs.append(f[1] @ (np.asarray(c, float) - f[0]))
        model = _learn_hand(Ds, Cs, p)
        if model:
            out[hand] = model
    return out


def predict_from_hand(
    grasps: Sequence[GraspEstimate], directions: Sequence[np.ndarray | None], centers: Sequence[np.ndarray | None],
    params: FeatureParams | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Grasp index -> (direction [3], center [3]) predicted from the hand model (:func:`hand_models`) for every
    grasp without a direction whose BACK1–3 were seen and whose hand has a model; the center is the grasp's
    own eq. 11 center where it has one (one thumb–finger pair), the predicted one otherwise."""
    models = hand_models(grasps, directions, centers, params)
    out = {}
    for i, g in enumerate(grasps):
        model = models.get(g.hand, {})
        own = centers[i]
        if directions[i] is not None or "direction" not in model or (own is None and "center" not in model):
            continue
        f = hand_frame(g.diodes_object)
        if f is None:
            continue
        c = np.asarray(own, float) if own is not None else f[0] + f[1].T @ model["center"][0]
        out[i] = (f[1].T @ model["direction"][0], c)
    return out


def assign_partial_grasps(
    labels: np.ndarray,
    directions: Sequence[np.ndarray | None],
    centers: Sequence[np.ndarray | None],
    contacts: Sequence[np.ndarray],
    params: FeatureParams | None = None,
    predicted: Mapping[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[np.ndarray, dict[int, str]]:
    """The second pass of the clustering (beyond the paper; module docstring).

    Parameters
    ----------
    labels : (G,) int array
        Eq. 12's labels (:func:`~dualgrasp_fg.features.bodies.cluster_grasps`), ``-1`` unclustered.
    directions, centers : sequences of (3,) arrays or None
        Per grasp. A grasp with both is *fully observed*; a grasp with a direction and no center is a
        thumbless one, whose direction comes from :func:`~dualgrasp_fg.features.grasp.partial_direction`.
    contacts : sequence of (r, 3) arrays
        Per grasp, its finite contact points in the atom (metres).
    predicted : mapping grasp index -> (D [3], location [3]), optional
        For grasps without a direction: the direction and center that the hand model predicts
        (:func:`predict_from_hand`); they then go through rule a with these.

    Returns
    -------
    (labels, assigned)
        New labels (bodies renumbered in the order of their first grasp) and, for every grasp the pass gave a
        body, by which rule: ``"direction"`` (a, its own eq. 10 direction), ``"hand"`` (a, the hand model's
        prediction), ``"anchor"`` (a fully observed grasp that eq. 12 left alone, now the anchor of a body)
        or ``"proximity"`` (b).

    Rules, for each grasp that eq. 12 left unclustered and is not fully observed:

    a. With a direction (no thumb, >= 2 other fingers): the fully observed grasps that pass both tests of
       eq. 12 against it — angle ``arccos |D_i . D_j| <=`` ``angle_threshold_deg``, and the distance from its
       location (:func:`~dualgrasp_fg.features.grasp.partial_direction`) to their center ``<=``
       ``distance_threshold_m`` — are candidates; the nearest is its anchor. It joins the anchor's body; an
       anchor that eq. 12 left unclustered forms a body with the partial grasps it anchors when they are at
       least ``min_body_size`` together.
    b. Otherwise (one thumb–finger pair, a single contact point, or no candidate in a): it joins the body
       one of whose contact points is nearest to one of its own, if within ``assign_proximity_m``.

    Partial grasps are leaves: they never link two groups of fully observed grasps, nor form a body among
    themselves, so they cannot merge parts that eq. 12 keeps apart. Grasps without any contact point stay
    unclustered here (the hand model may place them).
    """
    p = params or FeatureParams()
    labels = np.asarray(labels, dtype=int).copy()
    full: list[int] = []
    Df_rows, Cf_rows = [], []
    for j, (d, c) in enumerate(zip(directions, centers)):
        if d is not None and c is not None:
            full.append(j)
            Df_rows.append(np.asarray(d, float))
            Cf_rows.append(np.asarray(c, float))
    predicted = dict(predicted or {})
    fullset = set(full)
    partial = [i for i in range(len(labels))
               if labels[i] < 0 and i not in fullset and (len(contacts[i]) > 0 or i in predicted)]
    if not partial or not full:
        return labels, {}
    anchored, rest = _anchor_partials(partial, full, np.stack(Df_rows), np.stack(Cf_rows), directions, contacts,
                                      predicted, p)
    assigned = _join_anchors(labels, anchored, directions, rest, p)
    if p.assign_proximity_m > 0:
        _join_by_proximity(labels, rest, contacts, assigned, p)
    return _renumber(labels), dict(sorted(assigned.items()))


def _anchor_partials(
    partial: list[int], full: list[int], Df: np.ndarray, Cf: np.ndarray, directions: Sequence[np.ndarray | None],
    contacts: Sequence[np.ndarray], predicted: Mapping[int, tuple[np.ndarray, np.ndarray]], p: FeatureParams,
) -> tuple[dict[int, list[int]], list[int]]:
    """Rule a: anchor (fully observed grasp index) -> the partial grasps it anchors, and the partial grasps
    left for rule b. ``Df``, ``Cf`` ``[F, 3]`` are the directions and centers of the grasps ``full``."""
    cos_min = math.cos(math.radians(p.angle_threshold_deg))
    anchored: dict[int, list[int]] = {}
    rest = []
    for i in partial:
        d_i = directions[i]
        probe = None
        if d_i is not None:
            probe = (d_i, np.asarray(contacts[i], float).mean(axis=0))
        elif i in predicted:
            probe = predicted[i]
        if probe is not None:
            d = np.linalg.norm(Cf - np.asarray(probe[1], float), axis=1)
            ok = (np.abs(Df @ np.asarray(probe[0], float)) >= cos_min - 1e-12) & (d <= p.distance_threshold_m + 1e-12)
            if ok.any():
                anchored.setdefault(full[int(np.flatnonzero(ok)[np.argmin(d[ok])])], []).append(i)
                continue
        rest.append(i)
    return anchored, rest


def _join_anchors(labels: np.ndarray, anchored: dict[int, list[int]], directions: Sequence[np.ndarray | None],
                  rest: list[int], p: FeatureParams) -> dict[int, str]:
    """In place: give the anchored partial grasps their anchor's body (a new one for a lone anchor with enough
    leaves); the leaves of a lone anchor with too few go to ``rest``. Returns grasp index -> rule."""
    assigned: dict[int, str] = {}
    next_label = int(labels.max()) + 1
    for j, leaves in anchored.items():
        if labels[j] < 0:
            if 1 + len(leaves) < p.min_body_size:
                rest.extend(leaves)
                continue
            labels[j] = next_label
            next_label += 1
            assigned[j] = "anchor"
        labels[leaves] = labels[j]
        assigned.update({i: "direction" if directions[i] is not None else "hand" for i in leaves})
    return assigned


def _join_by_proximity(labels: np.ndarray, rest: list[int], contacts: Sequence[np.ndarray],
                       assigned: dict[int, str], p: FeatureParams) -> None:
    """Rule b, in place: each grasp of ``rest`` joins the body with the nearest contact point to one of its
    own, if within ``assign_proximity_m`` (the bodies as they were before this step: leaves do not chain)."""
    body_pts = {b: np.concatenate([np.asarray(contacts[int(k)], float).reshape(-1, 3)
                               for k in np.flatnonzero(labels == b)])
                for b in np.unique(labels[labels >= 0])}
    for i in rest:
        P = np.asarray(contacts[i], float).reshape(-1, 3)
        if len(P) == 0:
            continue
        best = None
        for b, Q in body_pts.items():
            if len(Q) == 0:
                continue
            dmin = float(np.min(np.linalg.norm(P[:, None, :] - Q[None, :, :], axis=-1)))
            if dmin <= p.assign_proximity_m + 1e-12 and (best is None or dmin < best[0]):
                best = (dmin, b)
        if best is not None:
            labels[i] = best[1]
            assigned[i] = "proximity"
