""":func:`extract_features`: the whole of the paper's Section IV on one :class:`~dualgrasp_fg.model.ObjectModel`.

The phases: each grasp's own geometry (eqs. 10–11 and 13, :func:`_grasp_features`); the clustering into
bodies (eq. 12, the plate rule, the partial grasps and the hand model, :func:`_cluster`); each body's axis and
GOBBs with their extent uncertainty (Section IV-C, :func:`_body_features`); and the model's ``meta`` entries
that record what the rules beyond the paper did (:func:`_features_meta`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import FeatureError
from ..model import GOBB, Approach, Body, GraspEstimate, ObjectModel
from .approach import approach_vector
from .bodies import SlabMerge, cluster_grasps, merge_slab_bodies
from .gobb import _in_plate, body_axis, build_gobb
from .grasp import atom_rows, center_covariance, center_weights, direction_and_center, partial_direction
from .params import FeatureParams
from .partial import assign_partial_grasps, predict_from_hand
from .uncertainty import _BodyPoints, _extents_std

__all__ = ["extract_features"]


@dataclasses.dataclass(frozen=True, eq=False)
class _GraspFeatures:
    """The features of one grasp as the phases of :func:`extract_features` fill them (object frame, metres).

    Attributes
    ----------
    rows : tuple of int
        The atom's fingers with a finite contact point (FINGERS order, thumb first when present).
    contacts : (r, 3) float
        Those contact points.
    direction, center : (3,) float or None
        Eqs. 10–11; a thumbless grasp's direction is eq. 10's from its other fingers (partial grasps).
    center_cov : (3, 3) float or None
        The center's covariance (m²).
    approach : Approach or None
        Eq. 13.
    gobb : GOBB or None
        Section IV-C, for a grasp of a body with an approach vector.
    """

    rows: tuple[int, ...]
    contacts: np.ndarray
    direction: np.ndarray | None
    center: np.ndarray | None
    center_cov: np.ndarray | None
    approach: Approach | None
    gobb: GOBB | None = None

    @property
    def full(self) -> bool:
        """Fully observed: the grasp has both eq. 10's direction and eq. 11's center."""
        return self.direction is not None and self.center is not None


def extract_features(model: ObjectModel, params: FeatureParams | None = None) -> ObjectModel:
    """A copy of ``model`` with every grasp's ``direction``, ``center``, ``center_cov``, ``body``, ``approach``
    and ``gobb``, and the model's ``bodies``, computed from its contact points (Section IV; eqs. 10–13).

    The input is not changed (``dataclasses.replace``); features already in it are recomputed. See
    :mod:`dualgrasp_fg.features` and its modules for the exact reading of each step, the uncertainty
    propagation and the degenerate cases.

    Raises
    ------
    FeatureError
        ``model`` is not an ObjectModel, or a grasp's arrays have the wrong shape.
    """
    p = _checked(model, params)
    grasps = list(model.grasps)
    feats = [_grasp_features(g, p) for g in grasps]
    labels, slabs, assigned, feats = _cluster(grasps, feats, p)
    bodies, feats = _bodies(grasps, feats, labels, slabs, p)
    new = []
    for g, f, lab in zip(grasps, feats, labels):
        body = int(lab) if lab >= 0 else None
        new.append(dataclasses.replace(
            g, direction=f.direction, center=f.center, center_cov=f.center_cov, body=body,
            approach=f.approach, gobb=f.gobb if body is not None else None,
        ))
    meta = _features_meta(model, p, grasps, feats, labels, assigned, slabs)
    return dataclasses.replace(model, grasps=tuple(new), bodies=tuple(bodies), meta=meta)


def _checked(model: ObjectModel, params: FeatureParams | None) -> FeatureParams:
    """The parameters to use, after checking the model's and the parameters' types and the grasps' shapes."""
    if not isinstance(model, ObjectModel):
        raise FeatureError(f"extract_features: expected an ObjectModel, got {type(model).__name__}")
    p = params or FeatureParams()
    if not isinstance(p, FeatureParams):
        raise FeatureError(f"extract_features: params must be a FeatureParams, got {type(p).__name__}")
    for g in model.grasps:
        if np.shape(g.contacts) != (5, 3) or np.shape(g.diodes_object) != (9, 3):
            raise FeatureError(
                f"grasp {g.id}: contacts must be [5, 3] and diodes_object [9, 3], got "
                f"{list(np.shape(g.contacts))} and {list(np.shape(g.diodes_object))}"
            )
        if g.contact_cov is not None and np.shape(g.contact_cov) != (5, 3, 3):
            raise FeatureError(f"grasp {g.id}: contact_cov must be [5, 3, 3], got {list(np.shape(g.contact_cov))}")
        if g.diodes_cov is not None and np.shape(g.diodes_cov) != (9, 3, 3):
            raise FeatureError(f"grasp {g.id}: diodes_cov must be [9, 3, 3], got {list(np.shape(g.diodes_cov))}")
    return p


def _grasp_features(g: GraspEstimate, p: FeatureParams) -> _GraspFeatures:
    """One grasp's own features: eqs. 10–11 (direction, center and its covariance) and eq. 13 (approach)."""
    rows = atom_rows(g)
    D, c = direction_and_center(g.contacts, g.fingers)
    return _GraspFeatures(
        rows=tuple(rows), contacts=np.asarray(g.contacts, float)[rows], direction=D, center=c,
        center_cov=center_covariance(g, p.contact_correlation) if c is not None else None,
        approach=approach_vector(g, c),
    )


def _cluster(
    grasps: Sequence[GraspEstimate], feats: list[_GraspFeatures], p: FeatureParams,
) -> tuple[np.ndarray, list[SlabMerge], dict[int, str], list[_GraspFeatures]]:
    """Eq. 12, then the plate rule and the second pass (partial grasps, hand model) where turned on.

    Returns the labels ``[G]`` (-1 unclustered), the plate rule's merges, the second pass's rule per grasp it
    placed, and the features with the thumbless grasps' eq. 10 directions filled in (second pass only).
    """
    centers = [f.center for f in feats]
    atom_contacts = [f.contacts for f in feats]
    labels = cluster_grasps([f.direction for f in feats], centers, p)
    slabs: list[SlabMerge] = []
    if p.merge_slabs:
        labels, slabs = merge_slab_bodies(labels, [f.direction for f in feats], centers, atom_contacts, p)
    assigned: dict[int, str] = {}
    if p.assign_partial:
        # thumbless grasps get eq. 10's direction from their other fingers (exact), then the partial grasps are
        # given the bodies of the fully observed grasps they match
        feats = [f if f.center is not None else
                 dataclasses.replace(f, direction=partial_direction(g.contacts, g.fingers)[0])
                 for g, f in zip(grasps, feats)]
        dirs = [f.direction for f in feats]
        predicted = predict_from_hand(grasps, dirs, centers, p) if p.hand_model else {}
        labels, assigned = assign_partial_grasps(labels, dirs, centers, atom_contacts, p, predicted)
    return labels, slabs, assigned, feats


def _bodies(
    grasps: Sequence[GraspEstimate], feats: list[_GraspFeatures], labels: np.ndarray, slabs: list[SlabMerge],
    p: FeatureParams,
) -> tuple[list[Body], list[_GraspFeatures]]:
    """Every body (in label order) and the features with the GOBBs filled in; one Generator for the draws of
    all bodies, in that order."""
    rng = np.random.default_rng(p.seed)
    # the plate normal of every body the plate rule made: its GOBBs lie in the plate
    plate_normal = {int(labels[sl["groups"][0][0]]): np.asarray(sl["normal"], float) for sl in slabs}
    bodies = []
    gobbs: dict[int, GOBB] = {}
    for b in range(int(labels.max()) + 1 if len(labels) else 0):
        members = [i for i in range(len(grasps)) if labels[i] == b]
        body, boxes = _body_features(b, members, grasps, feats, plate_normal.get(b), p, rng)
        bodies.append(body)
        gobbs.update(boxes)
    return bodies, [dataclasses.replace(f, gobb=gobbs.get(i)) for i, f in enumerate(feats)]


def _body_features(
    b: int, members: list[int], grasps: Sequence[GraspEstimate], feats: Sequence[_GraspFeatures],
    normal: np.ndarray | None, p: FeatureParams, rng: np.random.Generator,
) -> tuple[Body, dict[int, GOBB]]:
    """Body ``b`` (its axis from its fully observed grasps) and the GOBB of each of its grasps with an
    approach vector (grasp index -> GOBB), with ``extents_std`` where every contact has a covariance."""
    # the partial grasps add their contact points to the boxes only
    full = [(i, f.direction, f.center) for i in members
            if (f := feats[i]).direction is not None and f.center is not None]
    if not full:  # cannot happen (the second pass anchors every body at a fully observed grasp); a guard
        raise FeatureError(f"body {b} (grasps {[grasps[i].id for i in members]}) has no fully observed grasp")
    C = np.stack([c for _, _, c in full])
    Dm = np.stack([d for _, d, _ in full])
    axis, _ = body_axis(C, Dm, p.axis_min_spread_m, p.axis_max_roundness, p.axis_source)
    if normal is not None:
        axis = _in_plate(axis, normal, C)
    body = Body(id=b, grasps=tuple(grasps[i].id for i in members), axis=axis)
    boxed = [(i, a) for i in members if (a := feats[i].approach) is not None]
    if not boxed:
        return body, {}
    pts = _body_points(members, {i for i, _, _ in full}, grasps, feats)
    axis_point = C.mean(axis=0)
    boxes = {}
    for i, ap in boxed:
        if normal is not None:  # v2 through the approach origin's foot in the plate's mid-plane: v3 is the normal
            ap = dataclasses.replace(ap, origin=ap.origin - ((ap.origin - axis_point) @ normal) * normal)
        boxes[i] = build_gobb(pts.points, axis, axis_point, ap, pts.covs, p.margin_sigma, p.margin_m)
    if p.n_samples == 0 or not np.all(np.isfinite(pts.covs)):
        return body, boxes
    std = _extents_std(pts, len(members), [a for _, a in boxed], [grasps[i] for i, _ in boxed], axis, axis_point,
                       normal, p, rng)
    return body, {i: dataclasses.replace(boxes[i], extents_std=std[n]) for n, (i, _) in enumerate(boxed)}


def _body_points(members: list[int], full: set[int], grasps: Sequence[GraspEstimate],
                 feats: Sequence[_GraspFeatures]) -> _BodyPoints:
    """The body's contact points and their covariances, and ``W``: the fully observed grasps' centers as
    weighted sums of them (eq. 11)."""
    pts: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    owner: list[int] = []
    W_rows: list[tuple[int, np.ndarray]] = []
    for r, i in enumerate(members):
        rows = list(feats[i].rows)
        start = len(pts)
        pts.extend(feats[i].contacts)
        cc = grasps[i].contact_cov
        covs.extend(np.asarray(cc, float)[rows] if cc is not None else [np.full((3, 3), np.nan)] * len(rows))
        owner.extend([r] * len(rows))
        w = center_weights(rows)
        if i in full and w is not None:
            W_rows.append((start, w))
    W = np.zeros((len(W_rows), len(pts)))
    for k, (start, w) in enumerate(W_rows):
        W[k, start : start + len(w)] = w
    return _BodyPoints(points=np.asarray(pts), covs=np.asarray(covs), owner=np.asarray(owner, dtype=np.int64), W=W,
                       starts=tuple(s for s, _ in W_rows), sizes=tuple(len(w) for _, w in W_rows))


def _features_meta(
    model: ObjectModel, p: FeatureParams, grasps: Sequence[GraspEstimate], feats: Sequence[_GraspFeatures],
    labels: np.ndarray, assigned: dict[int, str], slabs: list[SlabMerge],
) -> dict[str, Any]:
    """``model.meta`` with the features' entries: the parameters, what the second pass and the plate rule did,
    and the GOBBs' margin (which says when a model without covariances got none)."""
    has_cov = any(g.contact_cov is not None and np.isfinite(np.asarray(g.contact_cov, float)[list(f.rows)]).all()
                  and len(f.rows) > 0 for g, f in zip(grasps, feats))
    margin = (f"{p.margin_sigma:.3g}-sigma contact ellipsoids" if has_cov and p.margin_sigma > 0
              else "none: the model has no contact covariances" if p.margin_sigma > 0 else "none: margin_sigma = 0")
    if p.margin_m > 0:
        margin += f", plus {p.margin_m:.4g} m on every face"
    return {**dict(model.meta), "features": dataclasses.asdict(p),
            "features_assigned": [int(grasps[i].id) for i, rule in assigned.items() if rule != "anchor"],
            "features_assignment": [[int(grasps[i].id), rule] for i, rule in assigned.items()],
            "features_slabs": [{"body": int(labels[s["groups"][0][0]]),
                                "groups": [[int(grasps[i].id) for i in m] for m in s["groups"]],
                                "normal": [float(x) for x in s["normal"]], "thickness_m": float(s["thickness_m"]),
                                "max_residual_m": float(s["max_residual_m"]),
                                "max_angle_deg": float(s["max_angle_deg"])} for s in slabs],
            "features_gobb_margin": margin}
