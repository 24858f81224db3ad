"""The GOBBs' extent uncertainty (``GOBB.extents_std``), by Monte Carlo.

:attr:`~FeatureParams.n_samples` draws from a Generator seeded by :attr:`~FeatureParams.seed`: every contact
point of the body is drawn from its covariance (with the correlation :attr:`~FeatureParams.contact_correlation`
inside a grasp, independent between grasps), the approach origin from the covariances of BACK1, BACK2 and WRIST
where the model has them, and the whole box — body axis, ``v2``, extents — is rebuilt for each draw; the
standard deviation of the extents over the draws is reported. Sampling rather than linearising because the
extents are maxima and minima over points (not differentiable where the extreme point changes). The body
membership is kept fixed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ..model import Approach, GraspEstimate
from .approach import _origin_covariance
from .gobb import body_axis
from .grasp import _sqrtm_psd
from .params import FeatureParams


@dataclasses.dataclass(frozen=True, eq=False)
class _BodyPoints:
    """All contact points of one body, as the GOBBs and their sampling use them.

    Attributes
    ----------
    points : (M, 3) float
        Every member grasp's finite atom contact points (metres, object frame), grasp after grasp.
    covs : (M, 3, 3) float
        Their covariances (m²), NaN where the model has none.
    owner : (M,) int
        The position, among the body's member grasps, of the grasp each point belongs to.
    W : (k, M) float
        The body's ``k`` fully observed grasps' centers as weighted sums of the points (eq. 11).
    starts, sizes : tuple of int, length k
        Where each fully observed grasp's points start in ``points``, and how many it has (thumb first).
    """

    points: np.ndarray
    covs: np.ndarray
    owner: np.ndarray
    W: np.ndarray
    starts: tuple[int, ...]
    sizes: tuple[int, ...]


def _batched_extents(
    pts: np.ndarray, W: np.ndarray, origins: np.ndarray, dirs: np.ndarray, v1: np.ndarray,
) -> np.ndarray:
    """Extents ``[S, n_gobb, 3]`` of every GOBB of a body for ``S`` draws of its points ``pts`` ``[S, M, 3]``.

    ``W`` ``[k, M]`` maps points to grasp centers; ``origins`` ``[S, n_gobb, 3]`` approach origins;
    ``dirs`` ``[n_gobb, 3]`` nominal approach directions (for the degenerate v2 fall-back); ``v1`` ``[S, 3]``
    the body axis of each draw.

    Every box of a draw shares that draw's body axis, and its other two axes lie in the plane square to it: the
    extent along ``v1`` is one figure per draw, and those along ``v2``, ``v3`` are the widths of the points'
    projection on that plane, which its convex hull's vertices give (:func:`_plane_widths`). So a draw costs the
    points once and the boxes only the hull, not every box times every point.
    """
    centers = np.einsum("km,smi->ski", W, pts)
    mean = centers.mean(axis=1)  # [S, 3]
    rel = origins - mean[:, None, :]  # [S, n, 3]
    u = rel - np.einsum("sni,si->sn", rel, v1)[..., None] * v1[:, None, :]
    nu = np.linalg.norm(u, axis=-1, keepdims=True)
    fallback = -dirs[None] - np.einsum("ni,si->sn", -dirs, v1)[..., None] * v1[:, None, :]
    u = np.where(nu >= 1e-7, u / np.maximum(nu, 1e-300),
                 fallback / np.maximum(np.linalg.norm(fallback, axis=-1, keepdims=True), 1e-300))
    v3 = np.cross(v1[:, None, :], u)
    along = np.einsum("smi,si->sm", pts, v1)
    out = np.empty(u.shape)
    out[..., 0] = (along.max(axis=1) - along.min(axis=1))[:, None]
    for s_ in range(pts.shape[0]):
        out[s_, :, 1:] = _plane_widths(pts[s_], v1[s_], np.stack([u[s_], v3[s_]], axis=1))
    return out


def _plane_widths(points: np.ndarray, normal: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """``[n, a]``: ``max - min`` of ``points`` ``[M, 3]`` projected on each of ``axes`` ``[n, a, 3]``, all of
    which lie in the plane square to the unit ``normal`` (a draw's body axis): taken over the vertices of the
    points' convex hull in that plane (the same maxima and minima), or over all points where the hull is
    degenerate (fewer than three points, or all on a line)."""
    ext = points
    if len(points) >= 3:
        e1 = np.cross(normal, np.eye(3)[int(np.argmin(np.abs(normal)))])
        e1 /= np.linalg.norm(e1)
        try:
            ext = points[ConvexHull(points @ np.stack([e1, np.cross(normal, e1)], axis=1)).vertices]
        except QhullError:
            pass
    proj = ext @ axes.reshape(-1, 3).T  # [h, n a]
    return (proj.max(axis=0) - proj.min(axis=0)).reshape(axes.shape[:2])


def _axis_draws(draws: np.ndarray, W: np.ndarray, sizes: Sequence[int], starts: Sequence[int],
                nominal_axis: np.ndarray, p: FeatureParams) -> np.ndarray:
    """The body axis ``[S, 3]`` rebuilt (:func:`body_axis`) from each draw ``[S, M, 3]`` of the body's contact
    points: every grasp's center and direction (eqs. 10-11) recomputed, signs aligned with ``nominal_axis``."""
    S = draws.shape[0]
    centers = np.einsum("km,smi->ski", W, draws)  # [S, k, 3]
    dirs = np.empty_like(centers)
    for r, (start, n) in enumerate(zip(starts, sizes)):
        thumb, others = draws[:, start], draws[:, start + 1 : start + n]
        mids = (thumb[:, None, :] + others) / 2.0
        X = mids - mids.mean(axis=1, keepdims=True)
        _, V = np.linalg.eigh(np.einsum("smi,smj->sij", X, X))
        dirs[:, r] = V[:, :, -1]
    out = np.empty((S, 3))
    for s_ in range(S):
        a, _ = body_axis(centers[s_], dirs[s_], p.axis_min_spread_m, p.axis_max_roundness, p.axis_source)
        out[s_] = a if a @ nominal_axis >= 0 else -a
    return out


def _contact_draws(body: _BodyPoints, n_members: int, p: FeatureParams, rng: np.random.Generator) -> np.ndarray:
    """``[S, M, 3]`` draws of the body's contact points: a part of each point's own and a part common to its
    grasp (correlation ``contact_correlation``)."""
    S = int(p.n_samples)
    roots = np.stack([_sqrtm_psd(Ck) for Ck in body.covs])  # [M, 3, 3]
    rho = p.contact_correlation
    z_ind = rng.standard_normal((S, len(body.points), 3))
    z_com = rng.standard_normal((S, n_members, 3))
    z = math.sqrt(1 - rho) * z_ind + math.sqrt(rho) * z_com[:, body.owner, :]
    return body.points[None] + np.einsum("mij,smj->smi", roots, z)


def _origin_draws(approaches: Sequence[Approach], grasps: Sequence[GraspEstimate], S: int,
                  rng: np.random.Generator) -> np.ndarray:
    """``[S, n, 3]`` draws of the approach origins of the body's boxed grasps (fixed where no covariance)."""
    origins = np.stack([a.origin for a in approaches])
    draws = np.broadcast_to(origins, (S,) + origins.shape).copy()
    for n, g in enumerate(grasps):
        oc = _origin_covariance(g)
        if oc is not None:
            draws[:, n] += rng.standard_normal((S, 3)) @ _sqrtm_psd(oc)
    return draws


def _extents_std(
    body: _BodyPoints, n_members: int, approaches: Sequence[Approach], grasps: Sequence[GraspEstimate],
    axis: np.ndarray, axis_point: np.ndarray, normal: np.ndarray | None, p: FeatureParams,
    rng: np.random.Generator,
) -> np.ndarray:
    """``[n, 3]`` standard deviation (metres) of the extents of the body's ``n`` GOBBs (module docstring).

    ``approaches`` and ``grasps`` are the boxed grasps' (one GOBB each); ``axis`` and ``axis_point`` the
    nominal body axis and a point of its line; ``normal`` a plate body's normal (its GOBBs stay in the plate,
    the normal held at its fit), else None.
    """
    S = int(p.n_samples)
    draws = _contact_draws(body, n_members, p, rng)
    origin_draws = _origin_draws(approaches, grasps, S, rng)
    adirs = np.stack([a.direction for a in approaches])
    v1_draws = _axis_draws(draws, body.W, body.sizes, body.starts, axis, p)
    if normal is not None:
        v1_draws = v1_draws - (v1_draws @ normal)[:, None] * normal
        v1_draws /= np.maximum(np.linalg.norm(v1_draws, axis=1, keepdims=True), 1e-12)
        v1_draws[np.linalg.norm(v1_draws, axis=1) < 0.5] = axis
        origin_draws -= ((origin_draws - axis_point) @ normal)[..., None] * normal
    ext = _batched_extents(draws, body.W, origin_draws, adirs, v1_draws)
    return ext.std(axis=0, ddof=1) if S > 1 else np.zeros((len(approaches), 3))
