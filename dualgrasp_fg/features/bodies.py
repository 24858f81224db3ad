"""Bodies: the grasps clustered into graspable parts (paper, eq. 12, Section IV-A), and the plate rule.

**Eq. 12** is read as a two-step *single-linkage* nearest-neighbour clustering (:func:`cluster_grasps`).
Step 1 links two grasps when the angle between their directions, ``arccos |D_a · D_b|``, is at most
:attr:`~FeatureParams.angle_threshold_deg` (20°), and takes the connected components. Beyond the paper, grasps
whose centers lie within :attr:`~FeatureParams.colocation_m` of each other are linked in step 1 too, whatever
their directions: on a sphere a grasp's direction is arbitrary, and without this an orange falls apart into
unclustered grasps (0 restores the paper's step 1). Step 2 splits each step-1 component into the connected
components of the graph that links two of its grasps when their centers are at most
:attr:`~FeatureParams.distance_threshold_m` (80 mm) apart. A component with at least
:attr:`~FeatureParams.min_body_size` grasps is a body; the rest, and the grasps without a direction, are
*unclustered* (the triangles of the paper's Fig. 8). Bodies are numbered 0, 1, ... in the order of their
first grasp.

**Plates** (beyond the paper, :attr:`~FeatureParams.merge_slabs`; :func:`merge_slab_bodies`). A plate pinched
across its thickness from outside its edges — a book, thumb on one cover and fingers on the other — gives each
grasp the direction of the edge it holds (eq. 10: the finger row), so the grasps of two perpendicular edges
fail step 1 and those of opposite edges fail step 2: eq. 12 makes a body per edge. What the grasps of one
plate share is how they squeeze it: a grasp's *squeeze axis* (:func:`squeeze_axis`) is the perpendicular
from its thumb to the line of its finger row. Two *groups* (eq. 12 bodies, or fully observed grasps eq. 12
left alone) are joined when (1) every grasp's squeeze axis lies within ``angle_threshold_deg`` of the normal
of the two parallel planes fitted to their contact points (:func:`slab_fit`); (2) every grasp's thumb, and
the mean of its fingers, lie within :attr:`~FeatureParams.slab_tolerance_m` of their plane; (3) a contact
point of one lies within ``distance_threshold_m`` of a contact point of the other. Single linkage under (3),
the pair with the nearest contact points first, each joined group tested anew as a whole, so every body the
rule makes passes (1) and (2) as a whole.

Why these: (1) and (2) are what a plate is to a pinching hand, while the grasps of a cylinder held from all
round squeeze along axes spread around its own axis (and a sphere's anyway), so (1) fails there. (2) is per
grasp because the contact points of a grasp share most of their error (the object's and the hand's pose over
the grasp). (3) takes contact points, not centers: on a plate a grasp's center lies well in from the edge
while its finger row spans the edge, so grasps of adjacent edges touch the cover near the corner while their
centers may be far apart; two plates on the same two planes with a gap between them (a telephone receiver's
earpiece and mouthpiece) stay two bodies. Contact geometry alone cannot tell a plate from a cylinder always
held from the same side next to a box of about its thickness; ``merge_slabs=False`` is the way out. Figures
and limits: ``docs/features-notes.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TypedDict

import numpy as np
from scipy.sparse.csgraph import connected_components

from ..errors import FeatureError
from .params import FeatureParams

__all__ = ["cluster_grasps", "squeeze_axis", "slab_fit", "merge_slab_bodies", "SlabFit", "SlabMerge"]


class SlabFit(TypedDict):
    """What :func:`slab_fit` returns (a plain dict at run time)."""

    normal: np.ndarray
    offsets: tuple[float, float]
    thickness: float
    max_residual: float
    max_angle_deg: float


class SlabMerge(TypedDict):
    """One body the plate rule made (:func:`merge_slab_bodies`; a plain dict at run time)."""

    groups: list[list[int]]
    normal: np.ndarray
    thickness_m: float
    max_residual_m: float
    max_angle_deg: float


_Group = tuple[int, ...]


def _renumber(labels: np.ndarray) -> np.ndarray:
    """``labels`` ``[G]`` with the bodies renumbered 0, 1, ... in the order of their first grasp (-1 kept)."""
    order = sorted(np.unique(labels[labels >= 0]), key=lambda b: int(np.flatnonzero(labels == b)[0]))
    remap = {int(b): n for n, b in enumerate(order)}
    return np.array([remap[int(lab)] if lab >= 0 else -1 for lab in labels], dtype=int)


# -- eq. 12 ----------------------------------------------------------------------------------------------


def cluster_grasps(
    directions: Sequence[np.ndarray | None],
    centers: Sequence[np.ndarray | None],
    params: FeatureParams | None = None,
) -> np.ndarray:
    """Two-step single-linkage clustering of grasps into bodies (eq. 12; module docstring).

    Parameters
    ----------
    directions, centers : sequences of (3,) arrays or None, one per grasp
        Grasp directions (any sign) and centers (metres). A grasp with either None is unclustered.

    Returns
    -------
    labels : (G,) int array
        Body number of each grasp (0, 1, ... in the order of each body's first grasp), ``-1`` unclustered.
    """
    p = params or FeatureParams()
    G = len(directions)
    if len(centers) != G:
        raise FeatureError(f"cluster_grasps: {G} directions but {len(centers)} centers; give one of each per grasp")
    ok: list[int] = []
    unit_dirs, points = [], []
    for i, (d, c) in enumerate(zip(directions, centers)):
        if d is not None and c is not None and np.all(np.isfinite(d)) and np.all(np.isfinite(c)):
            ok.append(i)
            unit_dirs.append(np.asarray(d, float) / np.linalg.norm(d))
            points.append(np.asarray(c, float))
    labels = np.full(G, -1, dtype=int)
    if not ok:
        return labels
    D, C = np.stack(unit_dirs), np.stack(points)
    cos_min = math.cos(math.radians(p.angle_threshold_deg))
    # step 1: |cos| of eq. 12 (a small tolerance so that exactly 20° links, whatever the rounding) ...
    A1 = np.abs(D @ D.T) >= cos_min - 1e-12
    # ... or co-located centers (beyond the paper, FeatureParams.colocation_m)
    if p.colocation_m > 0:
        A1 |= np.linalg.norm(C[:, None, :] - C[None, :, :], axis=-1) <= p.colocation_m
    _, step1 = connected_components(A1, directed=False)
    groups: list[list[int]] = []
    for g in np.unique(step1):
        members = np.flatnonzero(step1 == g)
        # step 2: distance between the grasp centers, within the step-1 group only
        dist = np.linalg.norm(C[members, None, :] - C[None, members, :], axis=-1)
        _, step2 = connected_components(dist <= p.distance_threshold_m + 1e-12, directed=False)
        for h in np.unique(step2):
            sub = members[step2 == h]
            if len(sub) >= p.min_body_size:
                groups.append(sorted(ok[i] for i in sub))
    groups.sort(key=lambda m: m[0])
    for b, m in enumerate(groups):
        labels[m] = b
    return labels


# -- the plate rule (beyond the paper) -------------------------------------------------------------------


def squeeze_axis(contacts: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """The squeeze axis ``n_i`` ``[3]`` (unit) of a fully observed grasp: from the thumb to its finger row.

    ``contacts`` ``[r, 3]`` are the grasp's contact points, thumb first (rows of the atom, FINGERS order);
    ``direction`` is its eq. 10 direction ``D`` (the finger row). ``n_i`` is ``mean_j f'_j - f'_thumb`` with
    its component along ``D`` removed: the thumb presses between the index and the middle finger, not
    opposite the fingers' mean, so the raw thumb-to-mean line leans along the row, and on a plate the part of
    that line along the row is only that offset. None when the thumb lies on the line of the finger row, or a
    point is not finite.
    """
    P = np.asarray(contacts, float)
    if P.ndim != 2 or len(P) < 2 or not np.all(np.isfinite(P)) or not np.all(np.isfinite(direction)):
        return None
    D = np.asarray(direction, float) / np.linalg.norm(direction)
    v = P[1:].mean(axis=0) - P[0]
    v = v - (v @ D) * D
    n = float(np.linalg.norm(v))
    return None if n < 1e-6 else v / n


def slab_fit(contacts: Sequence[np.ndarray], axes: Sequence[np.ndarray], min_spread: float = 0.005) -> SlabFit:
    """Two parallel planes through the contact points of pinch grasps (module docstring, the plate rule).

    Parameters
    ----------
    contacts : sequence of (r_i, 3) arrays
        Per grasp, its contact points, thumb first (metres).
    axes : sequence of (3,) arrays
        Per grasp, its squeeze axis (:func:`squeeze_axis`), thumb -> fingers.
    min_spread : float
        Below this RMS spread (metres) of the points about a line in their planes, the points do not fix the
        planes' tilt about that line; the normal then comes from the squeeze axes.

    Returns
    -------
    dict
        ``normal`` ``[3]`` (unit; from the thumb side of the first grasp towards its fingers), ``offsets``
        ``(d_lo, d_hi)`` of the two planes ``normal . x = d``, ``thickness`` ``d_hi - d_lo`` (m),
        ``max_residual`` (m) the largest, over the grasps, distance of a grasp's thumb from the thumb's plane
        and of its fingers' mean from the fingers' plane (along ``normal``), ``max_angle_deg`` the largest angle
        between a grasp's squeeze axis and ``normal``.

    The planes are the total least-squares fit: a grasp's thumb lies on one plane and its fingers on the
    other, the thumb on the ``d_lo`` plane when its squeeze axis points along the axes' principal direction
    ``n0`` (dominant eigenvector of ``sum n_i n_i^T``); ``normal`` minimises the sum of squared distances of
    the points from their plane — the eigenvector of the smallest eigenvalue of the points' scatter about
    their plane's mean, pooled over the two planes — unless the points lie on a line within ``min_spread``
    (then ``n0`` made perpendicular to that line). The residual is taken per grasp — its thumb, and its
    fingers' mean — because a grasp's contact points share most of their error (the object's and the hand's
    pose over the grasp shift them together) while the points' own scatter would make the largest of many
    point residuals grow with their number.
    """
    N = np.stack([np.asarray(a, float) for a in axes])
    _, V = np.linalg.eigh(N.T @ N)
    n0 = V[:, -1] if V[:, -1] @ N[0] >= 0 else -V[:, -1]
    lo_parts: list[np.ndarray] = []
    hi_parts: list[np.ndarray] = []
    for P, a in zip(contacts, N):
        P = np.asarray(P, float)
        thumb, fingers = P[:1], P[1:]
        (lo_parts, hi_parts)[0 if a @ n0 >= 0 else 1].append(thumb)
        (hi_parts, lo_parts)[0 if a @ n0 >= 0 else 1].append(fingers)
    lo, hi = np.concatenate(lo_parts), np.concatenate(hi_parts)
    X = np.concatenate([lo - lo.mean(axis=0), hi - hi.mean(axis=0)])
    L, U = np.linalg.eigh(X.T @ X)
    if math.sqrt(max(L[1], 0.0) / len(X)) >= min_spread:
        n = U[:, 0]
    else:  # the points lie on a line: its tilt about that line is the squeeze axes'
        n = n0 - (n0 @ U[:, 2]) * U[:, 2]
    n = n / np.linalg.norm(n)
    n = n if n @ n0 >= 0 else -n
    d_lo, d_hi = float(lo.mean(axis=0) @ n), float(hi.mean(axis=0) @ n)
    # per grasp: its thumb's distance from the thumb's plane, and its fingers' mean distance from theirs
    res = []
    for P, a in zip(contacts, N):
        P = np.asarray(P, float)
        d_thumb, d_fingers = (d_lo, d_hi) if a @ n0 >= 0 else (d_hi, d_lo)
        res.extend([P[0] @ n - d_thumb, float(np.mean(P[1:] @ n)) - d_fingers])
    ang = np.degrees(np.arccos(np.clip(np.abs(N @ n), 0.0, 1.0)))
    return {"normal": n, "offsets": (d_lo, d_hi), "thickness": d_hi - d_lo,
            "max_residual": float(np.max(np.abs(res))), "max_angle_deg": float(np.max(ang))}


def merge_slab_bodies(
    labels: np.ndarray,
    directions: Sequence[np.ndarray | None],
    centers: Sequence[np.ndarray | None],
    contacts: Sequence[np.ndarray],
    params: FeatureParams | None = None,
) -> tuple[np.ndarray, list[SlabMerge]]:
    """Join the bodies (and lone fully observed grasps) that pinch one plate (beyond the paper; module
    docstring, the plate rule).

    Parameters
    ----------
    labels : (G,) int array
        Eq. 12's labels (:func:`cluster_grasps`), ``-1`` unclustered.
    directions, centers : sequences of (3,) arrays or None
        Per grasp; the grasps with both (fully observed) take part.
    contacts : sequence of (r, 3) arrays
        Per grasp, its finite contact points in the atom, thumb first (metres).

    Returns
    -------
    (labels, merges)
        New labels (bodies renumbered in the order of their first grasp) and, for every body the rule made,
        a dict: ``groups`` (the grasp indices of each eq. 12 body or lone grasp it joined), ``normal``,
        ``thickness_m``, ``max_residual_m``, ``max_angle_deg`` (:func:`slab_fit` of the whole body).

    A *group* is an eq. 12 body or a fully observed grasp eq. 12 left alone. Two groups are joined when

    1. every grasp of the two squeezes along one axis: its squeeze axis (:func:`squeeze_axis`) lies within
       ``angle_threshold_deg`` of the normal of the planes fitted to both groups' contact points;
    2. every grasp of the two lies on the two planes within ``slab_tolerance_m``: its thumb on one, its
       fingers (their mean) on the other (:func:`slab_fit`);
    3. they touch the plate near each other: a contact point of one within ``distance_threshold_m`` of a
       contact point of the other.

    Agglomerative, single linkage under 3: the pair of groups with the nearest contact points among those
    that pass 1–3 is joined first, and the joined group is tested anew, as a whole, against the others, until
    no pair passes; so every body the rule makes passes 1 and 2 as a whole. A joined group of lone grasps is
    a body when it has ``min_body_size`` grasps.
    """
    p = params or FeatureParams()
    labels = np.asarray(labels, dtype=int).copy()
    axes: dict[int, np.ndarray] = {}
    for i, (d, c) in enumerate(zip(directions, centers)):
        if d is not None and c is not None:
            a = squeeze_axis(contacts[i], d)
            if a is not None:
                axes[i] = a
    full = list(axes)
    groups = [sorted(i for i in full if labels[i] == b) for b in np.unique(labels[labels >= 0])]
    groups = [m for m in groups if m] + [[i] for i in full if labels[i] < 0]
    if len(groups) < 2:
        return labels, []
    groups, parts, fits = _agglomerate(groups, contacts, axes, p)
    return _slab_labels(labels, groups, parts, fits, p)


def _agglomerate(
    groups: list[list[int]], contacts: Sequence[np.ndarray], axes: dict[int, np.ndarray], p: FeatureParams,
) -> tuple[list[list[int]], dict[_Group, list[list[int]]], dict[_Group, SlabFit]]:
    """Join the nearest pair of groups that passes the plate tests until none does (single linkage).

    Returns the final groups, the original groups each is made of, and the :func:`slab_fit` of every joined
    group as a whole (the fit that joined its last two parts).
    """
    parts: dict[_Group, list[list[int]]] = {tuple(m): [m] for m in groups}
    fits: dict[_Group, SlabFit] = {}
    tested: dict[frozenset[int], SlabFit | None] = {}

    def fit(a: list[int], b: list[int]) -> SlabFit | None:
        key = frozenset(a) | frozenset(b)
        if key not in tested:
            m = sorted(key)
            s = slab_fit([contacts[i] for i in m], [axes[i] for i in m])
            ok = s["max_angle_deg"] <= p.angle_threshold_deg + 1e-9 and s["max_residual"] <= p.slab_tolerance_m + 1e-12
            tested[key] = s if ok else None
        return tested[key]

    gaps = _contact_gaps(groups, contacts)
    while True:
        best = _nearest_passing_pair(groups, gaps, fit, p)
        if best is None:
            break
        x, y, s = best
        a, b = groups[x], groups[y]
        m = sorted(a + b)
        parts[tuple(m)] = parts.pop(tuple(a)) + parts.pop(tuple(b))
        fits[tuple(m)] = s
        # under single linkage a joined group's gap to another is the smaller of its two parts' gaps
        for c in groups:
            if c is not a and c is not b:
                gaps[frozenset((tuple(m), tuple(c)))] = min(gaps[frozenset((tuple(a), tuple(c)))],
                                                            gaps[frozenset((tuple(b), tuple(c)))])
        groups = [g for k, g in enumerate(groups) if k not in (x, y)] + [m]
    return groups, parts, fits


def _contact_gaps(groups: list[list[int]], contacts: Sequence[np.ndarray]) -> dict[frozenset[_Group], float]:
    """The distance (metres) between the nearest contact points of every pair of groups."""
    pts = {tuple(m): np.concatenate([np.asarray(contacts[i], float).reshape(-1, 3) for i in m]) for m in groups}
    gaps: dict[frozenset[_Group], float] = {}
    for x in range(len(groups)):
        for y in range(x + 1, len(groups)):
            a, b = tuple(groups[x]), tuple(groups[y])
            gaps[frozenset((a, b))] = float(np.min(np.linalg.norm(pts[a][:, None, :] - pts[b][None, :, :], axis=-1)))
    return gaps


def _nearest_passing_pair(
    groups: list[list[int]], gaps: dict[frozenset[_Group], float],
    fit: Callable[[list[int], list[int]], SlabFit | None], p: FeatureParams,
) -> tuple[int, int, SlabFit] | None:
    """Indices ``(x, y)`` of the pair of groups with the nearest contact points that passes tests 1–3, and
    their joint fit; None when no pair passes."""
    best: tuple[float, int, int, SlabFit] | None = None
    for x in range(len(groups)):
        for y in range(x + 1, len(groups)):
            a, b = groups[x], groups[y]
            gap = gaps[frozenset((tuple(a), tuple(b)))]
            if gap > p.distance_threshold_m + 1e-12 or (best is not None and gap >= best[0]):
                continue
            s = fit(a, b)
            if s is not None:
                best = (gap, x, y, s)
    return None if best is None else best[1:]


def _slab_labels(
    labels: np.ndarray, groups: list[list[int]], parts: dict[_Group, list[list[int]]],
    fits: dict[_Group, SlabFit], p: FeatureParams,
) -> tuple[np.ndarray, list[SlabMerge]]:
    """The labels after the joins (renumbered), and one :class:`SlabMerge` per body the rule made."""
    G = len(labels)
    merges: list[SlabMerge] = []
    for m in groups:
        if len(parts[tuple(m)]) < 2:
            continue
        if len(m) < p.min_body_size:  # lone grasps joined, still too few for a body
            continue
        # a fresh label (renumbered below) for its grasps and for every other grasp of the bodies it joined (a
        # grasp whose thumb lies on its finger row has no squeeze axis, takes no part, and stays with its body)
        joined = np.isin(labels, [labels[g[0]] for g in parts[tuple(m)] if labels[g[0]] >= 0])
        joined[m] = True
        labels[joined] = G + len(merges)
        s = fits[tuple(m)]
        merges.append({"groups": sorted(parts[tuple(m)]), "normal": s["normal"], "thickness_m": s["thickness"],
                       "max_residual_m": s["max_residual"], "max_angle_deg": s["max_angle_deg"]})
    return _renumber(labels), merges
