"""Helpers for evaluation: :mod:`dualgrasp_fg.evaluate` computes the CONTRACT's feature metrics with them.

:func:`adjusted_rand_index` and :func:`body_labels` give ``clustering_ari``, :func:`gobb_containment` gives
``gobb_containment``; :func:`approach_spread_deg` tells a part held one way from a part held any way.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence

import numpy as np

from ..errors import FeatureError
from ..model import ObjectModel
from .params import _EPS

__all__ = ["adjusted_rand_index", "body_labels", "gobb_containment", "approach_spread_deg"]


def adjusted_rand_index(a: Sequence[Hashable], b: Sequence[Hashable]) -> float:
    """Adjusted Rand index (Hubert & Arabie, 1985) of two labelings of the same items.

    ``ARI = (sum_ij C(n_ij, 2) - E) / ((sum_i C(a_i, 2) + sum_j C(b_j, 2)) / 2 - E)`` with
    ``E = sum_i C(a_i, 2) sum_j C(b_j, 2) / C(n, 2)`` over the contingency table ``n_ij``. Labels are any
    hashable values. 1.0 for identical partitions (also when both are one cluster, or both all singletons,
    where the formula is 0/0), about 0 for chance, negative below chance.
    """
    a, b = list(a), list(b)
    if len(a) != len(b):
        raise FeatureError(f"adjusted_rand_index: {len(a)} labels against {len(b)}; label the same items")
    n = len(a)
    if n < 2:
        return 1.0
    ia = {v: i for i, v in enumerate(dict.fromkeys(a))}
    ib = {v: i for i, v in enumerate(dict.fromkeys(b))}
    table = np.zeros((len(ia), len(ib)))
    np.add.at(table, ([ia[v] for v in a], [ib[v] for v in b]), 1.0)

    def c2(x: np.ndarray) -> np.ndarray:
        return x * (x - 1) / 2.0

    index = c2(table).sum()
    sa, sb = c2(table.sum(axis=1)).sum(), c2(table.sum(axis=0)).sum()
    expected = sa * sb / (n * (n - 1) / 2.0)
    top = (sa + sb) / 2.0
    if top == expected:
        return 1.0
    return float((index - expected) / (top - expected))


def body_labels(model: ObjectModel) -> list[Hashable]:
    """One label per grasp for :func:`adjusted_rand_index`: the body id, or a label of its own
    (``("unclustered", grasp id)``) for an unclustered grasp — an unclustered grasp is its own singleton."""
    return [g.body if g.body is not None else ("unclustered", g.id) for g in model.grasps]


def gobb_containment(
    model: ObjectModel, points: Mapping[int, np.ndarray] | None = None, tol: float = 0.0
) -> float | None:
    """Mean over the bodies of the fraction of the body's points inside its grasps' GOBBs.

    For each body, every GOBB of the body is tested against the points of *all* the body's grasps and the
    fractions are averaged over the body's GOBBs; the result is the mean over the bodies (the CONTRACT's
    ``gobb_containment``).

    Parameters
    ----------
    model : ObjectModel
        With features (:func:`extract_features`).
    points : mapping grasp id -> (N, 3) array, optional
        The points of each grasp, in the model's object frame (metres; rows with NaN ignored), e.g. the true
        contact points of the true grasp matched to it. Default: the model's own contact points, for which
        the result is 1.0 by construction.
    tol : float
        Slack in metres added to every half-extent.

    Returns
    -------
    float or None
        None when no body has both a GOBB and points to test.
    """
    if points is None:
        points = {g.id: g.contact_points() for g in model.grasps}
    by_id = {g.id: g for g in model.grasps}
    fractions = []
    for body in model.bodies:
        parts = [np.atleast_2d(np.asarray(points[i], float)).reshape(-1, 3) for i in body.grasps if i in points]
        P = np.concatenate(parts) if parts else np.zeros((0, 3))
        P = P[np.all(np.isfinite(P), axis=1)]
        boxes = [box for i in body.grasps if i in by_id and (box := by_id[i].gobb) is not None]
        if len(P) == 0 or not boxes:
            continue
        fractions.append(float(np.mean([box.contains(P, tol=max(tol, 1e-9)).mean() for box in boxes])))
    return float(np.mean(fractions)) if fractions else None


def approach_spread_deg(model: ObjectModel) -> dict[int, float]:
    """Body id -> spread of its approach vectors: the RMS angle (degrees) between each grasp's approach
    direction and the body's mean approach direction (the normalised sum). Small: one way to grasp the part
    (the paper's drill handle); large: no strict approach (the drill core). Bodies with fewer than two
    approach vectors are left out."""
    out = {}
    by_id = {g.id: g for g in model.grasps}
    for body in model.bodies:
        dirs = [ap.direction for i in body.grasps if i in by_id and (ap := by_id[i].approach) is not None]
        if len(dirs) < 2:
            continue
        A = np.stack(dirs)
        m = A.sum(axis=0)
        nm = np.linalg.norm(m)
        if nm < _EPS:
            out[body.id] = 90.0
            continue
        ang = np.degrees(np.arccos(np.clip(A @ (m / nm), -1.0, 1.0)))
        out[body.id] = float(np.sqrt(np.mean(ang**2)))
    return out
