"""The graph estimator's factor model: one vectorised kernel per factor type.

Each kernel evaluates many factors of one type at once and returns their whitened residuals and their Jacobian
blocks with respect to the factor's variables. The batch solve (:mod:`._graph_core`), the live window
(:mod:`.live`) and the gtsam oracle (:mod:`.gtsam_graph`) only assemble these blocks into their own linear
systems, so a factor type is written once (``docs/adding-a-factor.md``).

Conventions (GTSAM's):

- a pose ``world_T_object`` is perturbed on the right, ``T ⊕ xi = T Exp(xi)``, with the tangent
  ``xi = (omega, v)``: rotation first, then translation (:func:`dualgrasp_fg.geometry.se3_exp`);
- points (the diodes in the object frame) and drift angles are perturbed additively;
- residuals are whitened: divided by their noise's standard deviation (or multiplied by the square root of the
  information), so that a factor's cost is ``0.5 |e|^2`` (or the robust loss of ``|e|``);
- the sighting residual is written in the **object's axes**: ``e = R̄^T (T q - z) / sigma`` with ``R̄`` the
  rotation of ``T`` at the linearisation point, held fixed while the variables move. With isotropic noise this
  is the world-frame residual ``(T q - z) / sigma`` turned by a fixed rotation: the same norm, the same
  ``J^T J`` and ``J^T e``, hence the same Gauss-Newton steps, and its pose Jacobian ``[-[q]x, I] / sigma`` is a
  function of the lever arm ``q`` alone (the batch solve sums it in closed form, without ``[S, 3, 6]`` arrays).
  :meth:`SightingBlocks.world` gives the world-frame residual and Jacobians (gtsam's ``transformFrom``).

The factor types:

========================  ===================================  =============================================
factor                    variables                            kernel
========================  ===================================  =============================================
sighting (rigid)          pose ``T``, diode ``p``              :func:`sighting` without ``drift``
object-marker sighting    pose ``T``, marker ``m``             :func:`object_marker` (the rigid sighting)
drift sighting            ``T``, ``p``, two drift knots        :func:`sighting` with a :class:`HandDrift`
constant velocity prior   three consecutive poses              :func:`constant_velocity`
drift prior               two consecutive drift knots          :func:`drift_prior`
robust (Huber) weighting  (the whitened distance of a factor)  :func:`huber`, :func:`weighted_huber` with series weights
========================  ===================================  =============================================

The object-marker sighting is a marker fixed on the object, at an unknown place ``m`` in the object frame, seen
in every frame: ``z = T m + N(0, sigma_m^2 I)``. That is the rigid sighting's equation with the marker in the
diode's place, so :func:`object_marker` is :func:`sighting` without drift (one residual and Jacobian in the
code); it is a factor type of its own in the graph's model: its own noise (``NoiseParams.object_marker_sigma``),
no hand (no drift, no wobble), and one point set for the whole recording rather than one per grasp.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry import hat, pose_between, se3_log, se3_right_jacobian_inv_pm, so3_exp

__all__ = [
    "POSE_DIM",
    "POINT_DIM",
    "KNOT_DIM",
    "SIGHTING_DIM",
    "CV_POSES",
    "KNOTS_PER_SIGHTING",
    "HandDrift",
    "drift_rotation",
    "SightingBlocks",
    "sighting",
    "object_marker",
    "huber",
    "weighted_huber",
    "ConstantVelocityBlocks",
    "constant_velocity",
    "DriftPriorBlocks",
    "drift_prior",
    "drift_prior_coefficients",
    "to_object_frame",
]

#: tangent dimension of a pose (Pose3: rotation 3, translation 3)
POSE_DIM = 6
#: dimension of a diode position (Point3, object frame)
POINT_DIM = 3
#: dimension of a drift knot (one angle, rad)
KNOT_DIM = 1
#: rows of a sighting residual
SIGHTING_DIM = 3
#: poses a constant-velocity factor ties together (``k - 1, k, k + 1``)
CV_POSES = 3
#: drift knots a drift sighting depends on (the two that bracket its time)
KNOTS_PER_SIGHTING = 2


# -- the sighting (diode correspondence), rigid or with the hand's drift ----------------------------------------
@dataclasses.dataclass(frozen=True)
class HandDrift:
    """The hand's drift inside a grasp at each sighting: a rotation by ``theta`` about the grasp's pivot axis.

    Attributes
    ----------
    rotation : (S, 3, 3) array
        ``Exp(theta u)`` (see :func:`drift_rotation`); the drift angle ``theta`` (rad) is interpolated between
        the two knots that bracket the sighting by the caller: ``theta = (1 - alpha) theta_a + alpha theta_b``.
    centre : (S, 3) array
        The pivot ``c`` (m, object frame).
    axis : (S, 3) array
        The unit pivot axis ``u`` (object frame).
    """

    rotation: np.ndarray
    centre: np.ndarray
    axis: np.ndarray


def drift_rotation(theta: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` ``Exp(theta u)`` for angles ``theta`` ``[...]`` (rad) about unit axes ``u`` ``[..., 3]``."""
    return so3_exp(np.asarray(theta, dtype=np.float64)[..., None] * axis)


@dataclasses.dataclass(frozen=True)
class SightingBlocks:
    """Whitened residuals and Jacobian blocks of ``S`` sightings (:func:`sighting`), in the object's axes.

    Attributes
    ----------
    e : (S, 3) array
        ``R̄^T (T q - z) / sigma = (q - T^-1 z) / sigma``, dimensionless.
    q : (S, 3) array
        The predicted diode in the object frame, ``q = c + Exp(theta u) (p - c)`` (``q = p`` when rigid), m.
    lever : (S, 3) array
        The lever arm of the pose Jacobian, m: ``q`` at the Jacobians' point (``p_lin``; default ``q``).
    rotation : (S, 3, 3) array or None
        The drift rotation ``Exp(theta u)``; None for rigid sightings (the identity).
    jt : (S, 3) array or None
        ``∂e/∂theta = Exp(theta u) (u x (p - c)) / sigma`` (per rad), None for rigid sightings.
    sigma : float
        The mocap noise (m) the blocks are whitened by.
    """

    e: np.ndarray
    q: np.ndarray
    lever: np.ndarray
    rotation: np.ndarray | None
    jt: np.ndarray | None
    sigma: float

    def pose_jacobian(self) -> np.ndarray:
        """``(S, 3, 6)`` ``∂e/∂xi = [-[lever]x, I] / sigma`` for ``T <- T Exp(xi)``, (rotation, translation)."""
        S = self.e.shape[0]
        J = np.zeros((S, SIGHTING_DIM, POSE_DIM))
        J[:, :, :3] = -hat(self.lever)
        J[:, :, 3:] = np.eye(3)
        return J / self.sigma

    def point_jacobian(self) -> np.ndarray:
        """``(S, 3, 3)`` ``∂e/∂p = Exp(theta u) / sigma`` (``I / sigma`` when rigid)."""
        if self.rotation is None:
            return np.broadcast_to(np.eye(3) / self.sigma, (self.e.shape[0], 3, 3)).copy()
        return _whiten(self.rotation, self.sigma)

    def world(self, T: np.ndarray):
        """The same blocks in the world's axes (``T`` ``(S, 4, 4)`` the poses at the linearisation point):
        ``(r, J_pose, J_point, J_theta)`` with ``r = (T q - z) / sigma`` ``(S, 3)`` and its exact Jacobians
        ``R [-[q]x, I] / sigma`` ``(S, 3, 6)``, ``R Exp(theta u) / sigma`` ``(S, 3, 3)`` and
        ``R Exp(theta u) (u x (p - c)) / sigma`` ``(S, 3)`` (None when rigid) — gtsam's ``Pose3.transformFrom``."""
        R = T[:, :3, :3]
        r = np.einsum("sij,sj->si", R, self.e)
        Jt = None if self.jt is None else np.einsum("sij,sj->si", R, self.jt)
        return r, R @ self.pose_jacobian(), R @ self.point_jacobian(), Jt


def to_object_frame(T: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points ``z`` ``[S, 3]`` in the frames of poses ``T`` ``[S, 4, 4]``: ``R^T (z - t)``, written out (an
    einsum over ``[S, 3, 3]`` is several times slower on the hundreds of thousands of sightings of a recording)."""
    d = z - T[:, :3, 3]
    R = T[:, :3, :3]
    return R[:, 0, :] * d[:, 0:1] + R[:, 1, :] * d[:, 1:2] + R[:, 2, :] * d[:, 2:3]


def sighting(T: np.ndarray, p: np.ndarray, z: np.ndarray, sigma: float, *, drift: HandDrift | None = None,
             p_lin: np.ndarray | None = None, jacobians: bool = True) -> SightingBlocks:
    """The sighting factor (eq. 4's diode correspondence): ``z = T q + N(0, sigma^2 I)``.

    .. math::

        q = c + \\operatorname{Exp}(\\theta u)(p - c), \\qquad e = (q - T^{-1} z) / \\sigma

    with ``q = p`` for a rigid hand (no ``drift``).

    Parameters
    ----------
    T : (S, 4, 4) array
        ``world_T_object`` of each sighting's frame.
    p : (S, 3) array
        The sighted diode in the object frame at the grasp's start (m).
    z : (S, 3) array
        The sighting, world frame (m).
    sigma : float
        Mocap noise (m, isotropic). ``sigma = 1`` gives the residual in metres, unwhitened (the gtsam oracle,
        whose noise model whitens).
    drift : HandDrift, optional
        The hand's drift rotation at each sighting; None: a rigid hand.
    p_lin : (S, 3) array, optional
        The diode positions at which the lever arms of the pose and drift Jacobians are taken (first-estimate
        Jacobians of the live window); default ``p``.
    jacobians : bool
        False: only ``e`` and ``q`` are meaningful (``lever`` is ``q``, ``jt`` None).

    Returns
    -------
    SightingBlocks
        ``e`` and the Jacobian blocks: pose ``[-[q]x, I] / sigma`` (``q`` taken at ``p_lin``), point
        ``Exp(theta u) / sigma``, drift angle ``Exp(theta u) (u x (p - c)) / sigma`` (chain it with the knots'
        interpolation weights ``1 - alpha``, ``alpha``).
    """
    if drift is None:
        q = p
        lever = q if p_lin is None else p_lin
        jt = None
        Ra = None
    else:
        c, Ra = drift.centre, drift.rotation
        q = c + np.einsum("sij,sj->si", Ra, p - c)
        jt = None
        lever = q
        if jacobians:
            pj = p if p_lin is None else p_lin
            if p_lin is not None:
                lever = c + np.einsum("sij,sj->si", Ra, pj - c)
            jt = _whiten(np.einsum("sij,sj->si", Ra, np.cross(drift.axis, pj - c)), sigma)
    e = _whiten(q - to_object_frame(T, z), sigma)
    return SightingBlocks(e=e, q=q, lever=lever, rotation=Ra, jt=jt, sigma=float(sigma))


def object_marker(T: np.ndarray, m: np.ndarray, z: np.ndarray, sigma: float, *,
                  jacobians: bool = True) -> SightingBlocks:
    """The object-marker sighting: a marker fixed on the object at ``m`` (object frame), seen at ``z``.

    .. math::

        z = T m + N(0, \\sigma^2 I), \\qquad e = (m - T^{-1} z) / \\sigma, \\qquad
        \\partial e / \\partial \\xi = [-[m]_\\times, I] / \\sigma, \\quad \\partial e / \\partial m = I / \\sigma

    the rigid :func:`sighting` with the marker in the diode's place (no hand, so no drift): the same residual,
    in the object's axes, and the same Jacobian blocks (:meth:`SightingBlocks.pose_jacobian`,
    :meth:`SightingBlocks.point_jacobian`, :meth:`SightingBlocks.world` for gtsam's ``transformFrom``).

    Parameters
    ----------
    T : (S, 4, 4) array
        ``world_T_object`` of each sighting's frame (tangent (rotation, translation), right perturbation).
    m : (S, 3) array
        The marker in the object frame (m), an unknown of the graph.
    z : (S, 3) array
        The sighting, world frame (m).
    sigma : float
        The markers' noise (m, isotropic; ``NoiseParams.object_marker_sigma``); 1 gives metres, unwhitened.
    jacobians : bool
        False: only ``e`` and ``q`` (= ``m``) are meaningful.
    """
    return sighting(T, m, z, sigma, jacobians=jacobians)


def _whiten(x: np.ndarray, sigma: float) -> np.ndarray:
    """``x / sigma``; ``x`` itself for ``sigma = 1`` (the batch solve's hundreds of thousands of sightings)."""
    return x if sigma == 1.0 else x / sigma


# -- robust weighting ----------------------------------------------------------------------------------------------
def huber(u: np.ndarray, k: float | None, rejected: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """IRLS weights and losses of whitened distances ``u`` ``[S]`` (gtsam ``mEstimator.Huber``).

    .. math::

        \\rho(u) = u^2 / 2 \\ (u \\le k), \\quad k u - k^2 / 2 \\ (u > k); \\qquad w(u) = \\rho'(u) / u

    so a factor's robust cost is ``rho(|e|)`` and its Gauss-Newton information ``w J^T J`` (gtsam's
    ``noiseModel.Robust``). ``k`` None: least squares (``w = 1``). ``rejected`` ``[S]`` bool: weight and loss 0
    (an outlier gate).

    Returns
    -------
    w, rho : (S,) arrays
    """
    if k is None:
        w = np.ones_like(u)
        rho = 0.5 * u * u
    else:
        big = u > k
        w = np.where(big, k / np.where(big, u, 1.0), 1.0)
        rho = np.where(big, k * u - 0.5 * k * k, 0.5 * u * u)
    if rejected is not None:
        w = np.where(rejected, 0.0, w)
        rho = np.where(rejected, 0.0, rho)
    return w, rho


def weighted_huber(u: np.ndarray, k: float | None, weight: np.ndarray | None,
                   rejected: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    r""":func:`huber` of sightings that carry a series weight ``weight`` ``[S]`` (``Problem.s_weight``), the weight
    counting in full only where a sighting fits the errors' model.

    A series weight is what generalised least squares gives a sample of a time-correlated series (the ends of a
    series and a sample after a gap stand for many frames: tens of times an inner sample's weight). That holds for
    sightings that follow the model; a sighting beyond the Huber threshold does not (a reflection, a hand that has
    let go, fingers still closing at a grasp's edge), and its bounded influence times a large weight would pull
    tens of times as hard as the Huber loss allows. So a weight above 1 fades towards 1 as the Huber weight does
    (``m = min(1, s)``; a weight of 1 or less is kept as it is, ``s`` times Huber):

    .. math::

        w_{eff}(u) = w_H(u)\,(m + (s - m)\,w_H(u)), \qquad
        \rho_{eff}(u) = s\,u^2/2 \ (u \le k), \quad s k^2/2 + m k (u - k) + (s - m) k^2 \ln(u / k) \ (u > k)

    (``s`` the series weight, ``w_H = min(1, k / u)``, ``rho_eff' = u w_eff``): ``s`` times Huber inside the
    threshold, the plain Huber influence ``k`` far outside it (``s k`` where ``s <= 1``). ``weight`` None:
    :func:`huber`.
    """
    w, rho = huber(u, k, rejected)
    if weight is None:
        return w, rho
    s = np.asarray(weight, dtype=np.float64)
    if k is None:
        return w * s, rho * s
    m = np.minimum(s, 1.0)
    big = u > k
    ub = np.where(big, u, k)
    w_eff = w * (m + (s - m) * w)
    rho_eff = np.where(big, 0.5 * s * k * k + m * k * (ub - k) + (s - m) * k * k * np.log(ub / k), s * rho)
    if rejected is not None:
        rho_eff = np.where(rejected, 0.0, rho_eff)
    return w_eff, rho_eff


# -- the constant-velocity (white-noise-on-acceleration) prior --------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ConstantVelocityBlocks:
    """Residuals and Jacobians of the constant-velocity prior on a chain of poses (:func:`constant_velocity`).

    Attributes
    ----------
    r : (n, 6) array
        Residual of the triple ``(k - 1, k, k + 1)``, ``k = 1..n`` of the chain; whitened unless the kernel was
        called with ``accel_psd=None`` (then rad/s and m/s).
    J : tuple of three (n, 6, 6) arrays or None
        ``∂r/∂xi`` of the triple's first, middle and last pose (right perturbations).
    """

    r: np.ndarray
    J: tuple[np.ndarray, np.ndarray, np.ndarray] | None


def constant_velocity(T: np.ndarray, dt: np.ndarray, accel_psd=None, *,
                      jacobians: bool = True) -> ConstantVelocityBlocks:
    """The constant-velocity (WNOA) prior on every three consecutive poses of a chain ``T`` ``(n + 2, 4, 4)``.

    .. math::

        r_k = \\operatorname{Log}(T_k^{-1} T_{k+1}) / \\Delta t_b - \\operatorname{Log}(T_{k-1}^{-1} T_k) / \\Delta t_a
        \\sim N(0, Q_c (\\Delta t_a + \\Delta t_b) / 3)

    with ``Q_c = diag(accel_psd)`` (rotation (rad²/s³), translation (m²/s³), GTSAM's tangent order). With
    ``phi = Log(T_a^-1 T_b)`` and ``Jr^-1`` the inverse right Jacobian of SE(3), ``∂phi/∂xi_a = -Jr^-1(-phi)``,
    ``∂phi/∂xi_b = Jr^-1(phi)`` (``d Log(Exp(phi) Exp(d)) = Jr^-1(phi) d``), so

    ``J_{k-1} = Jr^-1(-phi_a) / dt_a``, ``J_k = -Jr^-1(-phi_b) / dt_b - Jr^-1(phi_a) / dt_a``,
    ``J_{k+1} = Jr^-1(phi_b) / dt_b``.

    Parameters
    ----------
    T : (n + 2, 4, 4) array
        Consecutive poses ``world_T_object``.
    dt : (n + 1,) array
        Seconds between them.
    accel_psd : (2,) or (6,) array, optional
        ``Q_c`` per rotation and translation axis (two numbers: one per group of three). None: the residual is
        not whitened (the gtsam oracle, whose noise model whitens).
    jacobians : bool
        False: residuals only.
    """
    n = T.shape[0] - 2
    if n < 1:
        return ConstantVelocityBlocks(np.zeros((0, 6)), (np.zeros((0, 6, 6)),) * 3 if jacobians else None)
    phi = se3_log(pose_between(T[:-1], T[1:]))          # [n + 1, 6]
    pa, pb = phi[:-1], phi[1:]
    da, db = dt[:-1, None], dt[1:, None]
    r = pb / db - pa / da
    if accel_psd is None:
        s = np.ones((n, 6))
    else:
        q = np.asarray(accel_psd, dtype=np.float64)
        q = np.repeat(q, 3) if q.size == 2 else q.reshape(6)
        s = 1.0 / np.sqrt(q[None, :] * (da + db) / 3.0)  # square root of the information, [n, 6]
    r = r * s
    if not jacobians:
        return ConstantVelocityBlocks(r, None)
    Jpos, Jneg = se3_right_jacobian_inv_pm(phi)          # Jr^-1(+phi), Jr^-1(-phi) of every increment once
    sw = s[:, :, None]
    J0 = Jneg[:-1] / da[:, :, None] * sw
    J1 = (-Jneg[1:] / db[:, :, None] - Jpos[:-1] / da[:, :, None]) * sw
    J2 = Jpos[1:] / db[:, :, None] * sw
    return ConstantVelocityBlocks(r, (J0, J1, J2))


# -- the drift prior ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class DriftPriorBlocks:
    """Whitened residuals ``r`` ``(m,)`` of the drift prior and their derivatives ``ja`` (by ``theta_a``) and
    ``jb`` (by ``theta_b``), ``(m,)`` each (:func:`drift_prior`)."""

    r: np.ndarray
    ja: np.ndarray
    jb: np.ndarray


def drift_prior(theta_a: np.ndarray, theta_b: np.ndarray, a: np.ndarray, var: np.ndarray) -> DriftPriorBlocks:
    """The drift prior between consecutive knots of a grasp: ``theta_b = a theta_a + w``, ``w ~ N(0, var)``.

    .. math::

        r = (\\theta_b - a \\theta_a) / \\sqrt{var}, \\qquad \\partial r / \\partial \\theta_a = -a / \\sqrt{var},
        \\quad \\partial r / \\partial \\theta_b = 1 / \\sqrt{var}

    ``theta_a`` is 0 for knot 0 of a grasp (fixed). ``a``, ``var`` from :func:`drift_prior_coefficients`;
    ``var = 1`` gives the residual unwhitened (rad).
    """
    s = 1.0 / np.sqrt(np.asarray(var, dtype=np.float64))
    a = np.asarray(a, dtype=np.float64)
    r = (np.asarray(theta_b, dtype=np.float64) - a * theta_a) * s
    return DriftPriorBlocks(r=r, ja=np.broadcast_to(-a * s, r.shape).copy(), jb=np.broadcast_to(s, r.shape).copy())


def drift_prior_coefficients(dt: float, sigma: float, tau: float | None) -> tuple[float, float]:
    """``(a, var)`` of the drift prior between knots ``dt`` seconds apart.

    Ornstein-Uhlenbeck (``tau`` the time constant, s): the exact discretisation ``a = exp(-dt / tau)``,
    ``var = sigma^2 (1 - a^2)`` with ``sigma`` the stationary standard deviation (rad). Random walk (``tau``
    None): ``a = 1``, ``var = sigma^2 dt`` with ``sigma`` in rad per square-root second.
    """
    if tau is None:
        return 1.0, float(sigma**2 * dt)
    a = float(np.exp(-dt / tau))
    return a, float(sigma**2 * (1.0 - a * a))
