"""How a Gauss-Newton step moves the grasps' diode sets: with their grasp's object frame, not added to it.

A diode set ``p_{g,d}`` lives in the object frame, and a sighting sees ``T_i p`` only. Turning the poses of one
grasp's frames by ``Exp(xi)`` and its diode set by ``Exp(xi)^-1`` leaves every one of its sightings as it was:
that is the direction in which a chain of grasps drifts, tied only by the handovers and the motion prior, and so
the direction in which the initial guess of a long recording is furthest off (the chained fits drift over
hundreds of handovers) and Gauss-Newton's steps are longest. The step's linear part for the diode set along it is
``-(omega x p + v)``; adding it (``p + dp``) is exact only to first order, and its second-order error,
``|xi|^2 |p| / 2`` (a third of a 0.5 mm sigma for 0.04 rad at 0.2 m), is what every sighting then sees: over the
millions of sightings of a long recording a step along the drift then raises the cost where the model predicts a
decrease, and the line search cuts every step (docs/results.md, "Speed and memory").

:func:`ride_points` applies ``dp`` in the frame the grasp's poses moved to: ``Exp(xi_g)^-1 (p + dp + xi_g^ p)``,
with ``xi_g`` the grasp's mean pose step over the frames in which it shows three of its diodes
(:func:`grasp_mean_steps`) and ``xi^ p = omega x p + v``. To first order it is
``p + dp`` — the same step — and both leave the state as it is for a zero step, so the fixed point is the same;
along a grasp's drift direction it is exact for a rigid grasp (with drift knots, whose wobble axis and centre stay
fixed in the object frame, to first order only). The object markers' point sets (one set for every held frame: no
drift direction of their own) are added to.
"""

from __future__ import annotations

import numpy as np

from ..geometry import se3_exp

__all__ = ["ride_points", "grasp_mean_steps"]

#: False: add the step to the diode sets (``p + dp``), for comparisons
RIDE = True

#: sightings of a grasp's diodes in a frame (at least) for the frame to count in the grasp's mean step (three
#: points fix a rotation)
MIN_SEEN = 3


def grasp_mean_steps(prob, dxi: np.ndarray) -> np.ndarray:
    """``[G, 6]`` each grasp's pose step, the mean over the frames in which its hand shows at least
    :data:`MIN_SEEN` of its diodes, weighted by how many it shows (the plain mean over the grasp's frames where
    it has none such); zero for the object markers' point sets (the problem's last ``n_marker_sets`` "grasps").

    Frames in which the hand shows fewer diodes do not tie the diode set to the object's rotation (in a stretch
    the motion prior alone carries, a step turns them far along their flat direction while the grasp's other
    frames stay), and a diode set moved by their mean would be moved where its sightings are not. Each frame
    counts by its sightings because they are what ties the set to it. The count is the problem's, gated
    sightings included."""
    rng = np.asarray(prob.grasp_range, dtype=np.int64)
    G = rng.shape[0]
    c = np.concatenate([np.zeros((1, 6)), np.cumsum(dxi, axis=0)])
    n = np.maximum(rng[:, 1] - rng[:, 0], 1)[:, None]
    out = (c[rng[:, 1]] - c[rng[:, 0]]) / n
    seen = np.diff(np.asarray(prob.fg_start))
    w = np.where(seen >= MIN_SEEN, seen, 0).astype(np.float64)
    wsum = np.bincount(prob.fg_g, weights=w, minlength=G)
    X = dxi[prob.fg_i] * w[:, None]
    sums = np.stack([np.bincount(prob.fg_g, weights=X[:, j], minlength=G) for j in range(6)], axis=1)
    ok = wsum > 0
    out[ok] = sums[ok] / wsum[ok, None]
    out[prob.n_hand_grasps:] = 0.0
    return out


def ride_points(prob, P: np.ndarray, dP: np.ndarray, dxi: np.ndarray) -> np.ndarray:
    """The diode sets ``[n_shape, 3]`` after a step ``dP`` ``[n_shape, 3]`` taken with the pose step ``dxi``
    ``[N, 6]`` (both already scaled): ``Exp(xi_g)^-1 (P + dP + omega_g x P + v_g)`` for each diode's grasp ``g``
    (module docstring); ``P + dP`` with :data:`RIDE` False."""
    if not RIDE or P.shape[0] == 0:
        return P + dP
    xi = grasp_mean_steps(prob, dxi)[prob.var_g]
    Q = P + dP + np.cross(xi[:, :3], P) + xi[:, 3:]
    E = se3_exp(xi)
    R, t = E[:, :3, :3], E[:, :3, 3]
    return np.einsum("nji,nj->ni", R, Q - t)
