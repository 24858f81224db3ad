"""The simulator's SE(3)/SO(3) vocabulary: :mod:`dualgrasp_fg.geometry`'s maps, and a few sim-only helpers.

Rotations are 3x3 matrices; rotation vectors ``rv`` (axis times angle, radians) map to matrices by the
exponential map. Poses are 4x4 homogeneous matrices ``a_T_b`` (frame ``b`` expressed in frame ``a``).
``make_pose`` and ``inv_pose`` are the library's :func:`~dualgrasp_fg.geometry.make_pose` and
:func:`~dualgrasp_fg.geometry.inverse_pose`. ``exp_so3`` and ``log_so3`` are the simulator's own: a recording is
defined bit for bit by its seed, and these formulas made it. The library's
:func:`~dualgrasp_fg.geometry.so3_exp` switches to its Taylor series below 1e-5 rad (the closed form loses
digits to cancellation there) and :func:`~dualgrasp_fg.geometry.so3_log` takes the angle from ``atan2`` (exact
near 0 and pi); both differ from these in the last bits, which would change every recording.
"""

from __future__ import annotations

import numpy as np

from dualgrasp_fg.geometry import hat, make_pose
from dualgrasp_fg.geometry import inverse_pose as inv_pose

__all__ = ["exp_so3", "log_so3", "make_pose", "inv_pose", "apply", "min_jerk", "rot_x", "rot_z", "unit"]


def unit(v: np.ndarray) -> np.ndarray:
    """``v / |v|`` along the last axis."""
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rot_z(a: float) -> np.ndarray:
    """``[3, 3]`` rotation by ``a`` radians about the z axis."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    """``[3, 3]`` rotation by ``a`` radians about the x axis."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T @ p`` for points ``p [..., 3]``, broadcast over leading axes against poses ``T [..., 4, 4]``."""
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def min_jerk(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile ``10 s^3 - 15 s^4 + 6 s^5`` on ``[0, 1]`` (clipped outside)."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 + s * (-15.0 + 6.0 * s))


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors ``[..., 3]`` of rotation matrices ``[..., 3, 3]`` (angles below pi)."""
    R = np.asarray(R, float)
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.sin(th)
    k = np.where(th < 1e-8, 0.5 + th**2 / 12.0, th / (2.0 * np.where(s < 1e-12, 1.0, s)))
    return k[..., None] * w


def exp_so3(rv: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` from rotation vectors ``[..., 3]`` (Rodrigues, exact at 0).

    The skew matrix is :func:`~dualgrasp_fg.geometry.hat`'s; the coefficients are the simulator's (module
    docstring).
    """
    rv = np.asarray(rv, float)
    th = np.linalg.norm(rv, axis=-1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th)) / ths**2)
    K = hat(rv)
    return np.broadcast_to(np.eye(3), K.shape) + a[..., None, None] * K + b[..., None, None] * (K @ K)
