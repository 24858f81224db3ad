"""Approach vectors (paper, eq. 13, Section IV-B).

``a_i = ((l_h1 + l_h2) / 2 + l_w) / 2`` from the hand configuration's BACK1, BACK2 and WRIST rows of
``diodes_object``, directed towards the grasp center ``c_i`` (unit vector). The wrist is not rigid with the
hand (assumption A2): the wrist row of ``diodes_object`` is, by the ObjectModel's convention, the *mean of the
wrist diode over the grasp in the object frame*, and that is the ``l_w`` used here. A grasp whose BACK1, BACK2
or WRIST row is NaN (never seen) or that has no center gets no approach vector ("as long as proper diodes have
been seen").
"""

from __future__ import annotations

import numpy as np

from ..layout import BACK1, BACK2, WRIST
from ..model import Approach, GraspEstimate
from .params import _EPS

__all__ = ["approach_vector"]


def approach_vector(grasp: GraspEstimate, center: np.ndarray | None) -> Approach | None:
    """Approach vector of one grasp (eq. 13): origin ``((l_h1 + l_h2)/2 + l_w)/2``, unit direction to ``center``.

    ``l_h1, l_h2, l_w`` are rows BACK1, BACK2, WRIST of ``grasp.diodes_object``; the wrist row is the mean of
    the wrist diode over the grasp in the object frame (ObjectModel convention). None when one of the three
    rows is not finite, when ``center`` is None, or when the origin coincides with the center.
    """
    if center is None:
        return None
    d = np.asarray(grasp.diodes_object, float)
    rows = d[[BACK1, BACK2, WRIST]]
    if not np.all(np.isfinite(rows)):
        return None
    origin = ((rows[0] + rows[1]) / 2.0 + rows[2]) / 2.0
    v = np.asarray(center, float) - origin
    n = float(np.linalg.norm(v))
    if n < _EPS:
        return None
    return Approach(origin=origin, direction=v / n)


def _origin_covariance(grasp: GraspEstimate) -> np.ndarray | None:
    """Covariance ``[3, 3]`` (m²) of the approach origin from ``diodes_cov`` (BACK1, BACK2, WRIST taken as
    independent: ``(C_h1 + C_h2) / 16 + C_w / 4``, the weights of eq. 13 squared)."""
    if grasp.diodes_cov is None:
        return None
    C = np.asarray(grasp.diodes_cov, float)[[BACK1, BACK2, WRIST]]
    if not np.all(np.isfinite(C)):
        return None
    return (C[0] + C[1]) / 16.0 + C[2] / 4.0
