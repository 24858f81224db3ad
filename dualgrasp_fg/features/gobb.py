"""Grasp-oriented bounding boxes (paper, Section IV-C): the body axis and the box of each grasp.

For every grasp of a body that has an approach vector and a center, the GOBB bounds *all* contact points of
its body, with axes

- ``v1``: the body's first principal vector (common to the body, ``Body.axis``; :func:`body_axis`). The paper
  takes the first principal component of the body's grasp centers. That is one estimate of the part's axis;
  the grasp directions ``D`` (eq. 10: the row of the fingers, which in a prismatic grasp lies along the part)
  are a second, independent one, and with few grasps the better (PC1 of two centers is only the line through
  them). Beyond the paper, :attr:`~FeatureParams.axis_source` ``"combined"`` (default) takes the
  inverse-variance weighted mean of the two, each weighted by its own asymptotic angular variance computed
  from the data (:func:`_axis_and_se2`: the moment form of Anderson's formula for a principal eigenvector;
  the centers' estimate only from three grasps on, since two centers say nothing of their own scatter).
  ``"centers"`` gives the paper's reading, ``"directions"`` the directions alone. Its sign is fixed so that
  its largest component is positive;
- ``v2``: perpendicular to ``v1``, along the line from the body's axis — the line through the mean of the
  body's grasp centers along ``v1`` — to the approach origin ``a_i`` (``v2`` points towards ``a_i``);
- ``v3 = v1 x v2``.

A plate body (one the plate rule made; beyond the paper) has its GOBBs in the plate: ``v1`` made
perpendicular to the fitted normal (:func:`_in_plate`), and ``v2`` through the foot of ``a_i`` in the plate's
mid-plane, so that ``v3`` is the normal; the paper's rule would tilt ``v2`` out of the covers towards the back
of the hand above them.

The box is the tightest one in that frame (extents = max - min of the projections), so it contains every
contact point of its body by construction; beyond the paper it is widened to bound every contact point's
confidence ellipsoid ``{x : (x - f)^T C^-1 (x - f) <= k^2}`` with ``k =`` :attr:`~FeatureParams.margin_sigma`
(default ``sqrt(chi2_3(0.95)) = 2.80``, the 95 % region of a 3-D Gaussian) where the model has that point's
covariance ``C``, and then by :attr:`~FeatureParams.margin_m` on every face: the estimated points are only
estimates, and a box meant as a pre-grasp hypothesis should bound the *true* contact region. Each true point
lies inside its ellipsoid, hence inside the box, with probability >= 0.95 when ``C`` is right (a per-face
padding by the one point defining each face would let a small body's points escape far more often).
``margin_sigma=0`` gives the paper's box. A model without covariances (the ``svd`` estimator's) gets no
widening but ``margin_m``: such a model carries no statement of its own error, and none is invented here.

Degenerate cases: a body whose grasp centers coincide (RMS spread along their PC1 under
:attr:`~FeatureParams.axis_min_spread_m`), including a one-grasp body, or whose centers are not elongated
(second principal spread over :attr:`~FeatureParams.axis_max_roundness` times the first: a short part grasped
at one place, where PC1 is an accident of the scatter), has no usable PC1 of centers; its axis is then the
principal axis of its grasp directions (the dominant eigenvector of ``sum D D^T``, which for one grasp is its
direction). Collinear centers are the best case, not a degenerate one: PC1 is their line. When ``a_i`` lies
on the body's axis, ``v2`` is the part of the approach direction perpendicular to ``v1``, and if that
vanishes too, the coordinate axis least aligned with ``v1``, made perpendicular to it.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import FeatureError
from ..model import GOBB, Approach

__all__ = ["body_axis", "build_gobb"]


def _canonical_sign(v: np.ndarray) -> np.ndarray:
    """``v`` or ``-v``, whichever has its largest-magnitude component positive."""
    return v if v[int(np.argmax(np.abs(v)))] >= 0 else -v


def _axis_and_se2(X: np.ndarray, dof_lost: int) -> tuple[np.ndarray, float]:
    """First principal axis of the rows of ``X`` ``[k, 3]`` (second moments about the origin) and its squared
    angular standard error (rad²), the asymptotic formula for a principal eigenvector
    ``se² = sum_{j>1} mean_i[(x_i.e1)² (x_i.ej)²] / ((k - dof_lost) (l1 - lj)²)`` (Anderson 1963, in its
    moment form that needs no normality; Prentice 1984 for axial data). ``inf`` when it is undefined."""
    k = len(X)
    L, V = np.linalg.eigh(X.T @ X / k)
    e1 = V[:, -1]
    n_eff = k - dof_lost
    if n_eff <= 0:
        return e1, math.inf
    p1 = X @ e1
    se2 = 0.0
    for j in (0, 1):
        gap = L[-1] - L[j]
        if gap <= 1e-300:
            return e1, math.inf
        se2 += float(np.mean(p1**2 * (X @ V[:, j]) ** 2)) / (n_eff * gap**2)
    return e1, se2


def body_axis(
    centers: np.ndarray, directions: np.ndarray, min_spread: float = 0.005, max_roundness: float = 0.5,
    source: str = "combined",
) -> tuple[np.ndarray, bool]:
    """The body's first principal vector ``v1`` ``[3]`` (Section IV-C) and whether the centers gave it.

    ``source="centers"`` (the paper): the first principal component of the grasp centers ``[k, 3]``; when the
    centers give no axis — their RMS spread along PC1 is under ``min_spread`` metres (coincident centers, or
    one grasp), or they are not elongated (second principal spread over ``max_roundness`` times the first) —
    the dominant eigenvector of ``sum D D^T`` over the grasp directions ``[k, 3]`` instead.
    ``source="directions"``: always the latter. ``source="combined"`` (default; module docstring): the
    inverse-variance weighted mean of the two estimates of the same axis, each weighted by its own asymptotic
    angular variance (:func:`_axis_and_se2`); the centers' estimate only from three grasps on and only where
    ``source="centers"`` would use it. Sign: largest component positive. The flag is True when the
    centers' estimate took part.
    """
    if source not in ("combined", "centers", "directions"):
        raise FeatureError(f"body_axis: source must be 'combined', 'centers' or 'directions', got {source!r}")
    centers = np.atleast_2d(np.asarray(centers, float))
    directions = np.atleast_2d(np.asarray(directions, float))
    a_c = None
    if len(centers) >= 2 and source != "directions":
        X = centers - centers.mean(axis=0)
        _, s, vt = np.linalg.svd(X, full_matrices=False)
        second = s[1] if len(s) > 1 else 0.0
        if s[0] / math.sqrt(len(centers)) >= min_spread and second <= max_roundness * s[0]:
            a_c = vt[0]
    if source == "centers" and a_c is not None:
        return _canonical_sign(a_c), True
    a_d, se2_d = _axis_and_se2(directions, 1)
    if source == "combined" and a_c is not None and len(centers) >= 3:
        a_c, se2_c = _axis_and_se2(centers - centers.mean(axis=0), 2)
        if math.isfinite(se2_c):
            if not math.isfinite(se2_d):
                return _canonical_sign(a_c), True
            a_c = a_c if a_c @ a_d >= 0 else -a_c
            eps = 1e-12
            v = a_d / (se2_d + eps) + a_c / (se2_c + eps)
            return _canonical_sign(v / np.linalg.norm(v)), True
    return _canonical_sign(a_d), False


def _perp_unit(v: np.ndarray, axis: np.ndarray) -> np.ndarray | None:
    """The unit part of ``v`` perpendicular to the unit ``axis``; None when that part (nearly) vanishes."""
    u = v - (v @ axis) * axis
    n = np.linalg.norm(u)
    return None if n < 1e-7 else u / n


def _least_aligned_perp(axis: np.ndarray) -> np.ndarray:
    """The coordinate axis least aligned with the unit ``axis``, made perpendicular to it (never vanishes)."""
    e = np.eye(3)[int(np.argmin(np.abs(axis)))]
    u = e - (e @ axis) * axis
    return u / np.linalg.norm(u)


def _in_plate(axis: np.ndarray, normal: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """A plate body's axis: ``axis`` with its component along the plate's ``normal`` removed; when that leaves
    little (an axis along the normal), the centers' in-plane principal direction."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.asarray(axis, float)
    r = a - (a @ n) * n
    if np.linalg.norm(r) > 0.5:
        return r / np.linalg.norm(r)
    X = np.asarray(centers, float) - np.mean(centers, axis=0)
    X = X - np.outer(X @ n, n)
    _, _, vt = np.linalg.svd(X if len(X) > 1 else np.eye(3) - np.outer(n, n), full_matrices=False)
    u = _perp_unit(vt[0], n)
    return _canonical_sign(u if u is not None else _least_aligned_perp(n))


def _second_axis(axis: np.ndarray, axis_point: np.ndarray, approach: Approach) -> np.ndarray:
    """``v2`` ``[3]``: from the body's axis line (through ``axis_point`` along the unit ``axis``) towards the
    approach origin; the fall-backs of the module docstring where that is undefined."""
    u = _perp_unit(np.asarray(approach.origin) - axis_point, axis)
    if u is None:
        u = _perp_unit(-np.asarray(approach.direction), axis)
    return u if u is not None else _least_aligned_perp(axis)


def build_gobb(
    points: np.ndarray, axis: np.ndarray, axis_point: np.ndarray, approach: Approach,
    covariances: np.ndarray | None = None, margin_sigma: float = 0.0, margin_m: float = 0.0,
) -> GOBB:
    """The GOBB of one grasp (Section IV-C) bounding ``points`` ``[M, 3]`` (all contact points of its body).

    ``axis`` is the body's ``v1``, ``axis_point`` a point of the body's axis line (the mean of its grasp
    centers); ``v2`` points from that line to ``approach.origin`` (module docstring). With ``covariances``
    ``[M, 3, 3]`` (NaN rows: unknown), the box bounds every point's ``margin_sigma``-sigma ellipsoid (face
    ``+-R_j`` at ``max (+-p.R_j + margin_sigma sqrt(R_j C R_j))``); every face is then pushed out by
    ``margin_m`` metres.
    """
    points = np.atleast_2d(np.asarray(points, float))
    if points.shape[0] == 0 or not np.all(np.isfinite(points)):
        raise FeatureError("build_gobb: needs at least one finite contact point to bound")
    v1 = np.asarray(axis, float) / np.linalg.norm(axis)
    v2 = _second_axis(v1, np.asarray(axis_point, float), approach)
    v3 = np.cross(v1, v2)
    R = np.stack([v1, v2, v3])
    local = points @ R.T
    half = np.zeros_like(local)  # [M, 3]: margin_sigma standard deviations of each point along each axis
    if covariances is not None and margin_sigma > 0:
        var = np.einsum("ki,mij,kj->mk", R, np.asarray(covariances, float), R)
        half = margin_sigma * np.sqrt(np.clip(np.where(np.isfinite(var), var, 0.0), 0.0, None))
    # the box bounds every point's ellipsoid {x: (x - p)^T C^-1 (x - p) <= margin_sigma^2} (its support
    # function along +-R_k is p.R_k +- margin_sigma sqrt(R_k C R_k)), plus margin_m on every face
    lo = (local - half).min(axis=0) - margin_m
    hi = (local + half).max(axis=0) + margin_m
    return GOBB(center=((lo + hi) / 2) @ R, axes=R, extents=hi - lo)
