"""Rigid-body geometry: the LS rigid fit of eq. 4, rotation and pose means, SE(3) helpers. Pure maths, no I/O.

Conventions
-----------
- A pose is a ``[4, 4]`` homogeneous matrix named by its frames: ``dst_T_src`` maps points given in ``src``
  coordinates to ``dst`` coordinates, ``p_dst = dst_T_src @ p_src``. Batches are ``[..., 4, 4]``.
- Tangent vectors of SE(3) follow GTSAM's Pose3: ``xi = [omega (3), v (3)]``, rotation first, then
  translation (:func:`se3_log`, :func:`se3_exp` equal ``gtsam.Pose3.Logmap``/``Expmap``). Poses are perturbed
  on the right, ``T ⊕ xi = T Exp(xi)`` (section "batched SO(3) / SE(3) maps" below).
- Points are ``[N, 3]`` (or ``[..., N, 3]``) in metres; a NaN row is a point that was not seen.

The LS rigid fit (eq. 4)
------------------------
The paper computes the transformation between two diode sets with known correspondence "using singular
value decomposition as described in [19]" (Gander, *Least squares fit of point clouds*, 1998). That is the
method also known as Kabsch's or Umeyama's without scale: with centroids ``a_bar``, ``b_bar`` and the
cross-covariance ``H = sum_i w_i (a_i - a_bar)(b_i - b_bar)^T = U S V^T``,

.. math::

    R = V \\operatorname{diag}(1, 1, \\det(V U^T)) U^T, \\qquad t = \\bar b - R \\bar a,

minimises ``sum_i w_i |R a_i + t - b_i|^2`` over proper rotations. The ``det`` factor is the *reflection
case*: when the best orthogonal matrix is a reflection (noisy or mirrored data, or a planar set whose
third singular value is zero) it flips the axis of the smallest singular value, which gives the best proper
rotation (Umeyama 1991, Lemma; Gander's "reflection" remark).

A fit needs at least three *common* points (seen in both sets, NaN rows are not common) that are not
coincident and not collinear; otherwise the rotation about the line is undetermined and
:class:`~dualgrasp_fg.errors.EstimationError` is raised (by :func:`rigid_fit`; :func:`rigid_fit_batch`
returns a status code per fit instead).
"""

from __future__ import annotations

import numpy as np

from .errors import EstimationError

__all__ = [
    "FIT_OK",
    "FIT_TOO_FEW",
    "FIT_COINCIDENT",
    "FIT_COLLINEAR",
    "FIT_STATUS",
    "COLLINEAR_TOL",
    "rigid_fit",
    "rigid_fit_batch",
    "fit_residuals",
    "project_to_rotation",
    "rotation_mean",
    "pose_mean",
    "make_pose",
    "inverse_pose",
    "transform_points",
    "pose_log",
    "pose_exp",
    "hat",
    "so3_exp",
    "so3_log",
    "so3_right_jacobian",
    "se3_exp",
    "se3_log",
    "se3_ad",
    "se3_right_jacobian_inv",
    "se3_right_jacobian_inv_pm",
    "pose_between",
    "interp_poses",
    "rotation_angle",
    "rotation_distance",
    "pose_distance",
    "is_rotation",
]

#: status codes of :func:`rigid_fit_batch`
FIT_OK, FIT_TOO_FEW, FIT_COINCIDENT, FIT_COLLINEAR = 0, 1, 2, 3
FIT_STATUS = {
    FIT_OK: "ok",
    FIT_TOO_FEW: "fewer than 3 common points",
    FIT_COINCIDENT: "the common points coincide",
    FIT_COLLINEAR: "the common points are collinear",
}
#: a point set is called collinear when its second singular value (of the centred, weighted points) is below
#: this fraction of its first: the rotation about the line is then fixed by rounding errors alone.
COLLINEAR_TOL = 1e-9
_EPS = np.finfo(np.float64).eps


def _as_points(a, name: str) -> np.ndarray:
    try:
        p = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise EstimationError(f"rigid fit: {name} cannot be read as an array of floats ({exc})") from None
    return p


def rigid_fit_batch(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    collinear_tol: float = COLLINEAR_TOL,
    min_spread: float = 0.0,
    fast: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Many LS rigid fits at once (eq. 4): ``dst_T_src`` for each batch entry.

    Parameters
    ----------
    src, dst : (..., N, 3) arrays
        Corresponding points (metres); broadcast against each other (e.g. one ``src`` ``[N, 3]`` against a
        stack of ``dst`` ``[B, N, 3]``). A row that is NaN in either set is not common and is left out.
    weights : (..., N) array, optional
        Non-negative weight of each correspondence (default 1); a zero weight leaves the point out.
    collinear_tol : float
        Relative threshold of the collinearity test (:data:`COLLINEAR_TOL`).
    min_spread : float
        Metres: common points whose RMS spread along their second principal axis (their distance from the line
        that fits them best) is below this are also called collinear. With noisy points (noise ``sigma``) the
        rotation about that line is only known to about ``sigma / spread`` radians; 0 (default) disables it.
    fast : bool
        The same fits and status codes to rounding by cheaper means than one SVD per fit (the rotation by a polar
        iteration, the degeneracy tests from ``3 x 3`` eigenvalues, each with the SVD where it could differ:
        :mod:`dualgrasp_fg._fit_fast`); the graph estimator's many per-frame fits take it. Default False: Gander's
        SVD method, one SVD per fit (the SVD baseline's).

    Returns
    -------
    dst_T_src : (..., 4, 4) array
        The fits; the identity where the fit failed.
    status : (...) int array
        :data:`FIT_OK` or the reason of the failure (:data:`FIT_STATUS`).
    """
    src, dst, w = _fit_inputs(src, dst, weights)
    common = np.all(np.isfinite(src), axis=-1) & np.all(np.isfinite(dst), axis=-1) & (w > 0)
    w = np.where(common, w, 0.0)
    a = np.where(common[..., None], src, 0.0)
    b = np.where(common[..., None], dst, 0.0)
    wsum = w.sum(axis=-1)
    safe = np.where(wsum > 0, wsum, 1.0)
    ca = np.einsum("...n,...nk->...k", w, a) / safe[..., None]
    cb = np.einsum("...n,...nk->...k", w, b) / safe[..., None]
    sw = np.sqrt(w)[..., None]
    A = (a - ca[..., None, :]) * sw
    B = (b - cb[..., None, :]) * sw
    n_common = common.sum(axis=-1)
    if fast and A.shape[-2] >= 3:
        from ._fit_fast import polar_rotation

        status = _fit_status(A, B, ca, cb, safe, n_common, collinear_tol, min_spread, fast=True)
        R = polar_rotation(A, B, status == FIT_OK, _kabsch_rotation)
    else:
        R = _kabsch_rotation(A, B)
        status = _fit_status(A, B, ca, cb, safe, n_common, collinear_tol, min_spread)
    t = cb - np.einsum("...ij,...j->...i", R, ca)
    T = make_pose(R, t)
    bad = status != FIT_OK
    if np.any(bad):
        T[bad] = np.eye(4)
    return T, status


def _fit_inputs(src, dst, weights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``src``, ``dst`` ``[..., N, 3]`` broadcast against each other and the weights ``[..., N]`` (default 1),
    checked; raises :class:`~dualgrasp_fg.errors.EstimationError` with what was expected and what came."""
    src = _as_points(src, "src")
    dst = _as_points(dst, "dst")
    if src.shape[-1:] != (3,) or dst.shape[-1:] != (3,) or src.ndim < 2 or dst.ndim < 2:
        raise EstimationError(
            f"rigid fit: points must be [..., N, 3] arrays, got src {list(src.shape)} and dst {list(dst.shape)}"
        )
    try:
        src, dst = np.broadcast_arrays(src, dst)
    except ValueError:
        raise EstimationError(
            f"rigid fit: src {list(src.shape)} and dst {list(dst.shape)} do not correspond point for point"
        ) from None
    if weights is None:
        return src, dst, np.ones(src.shape[:-1])
    w = _as_points(weights, "weights")
    try:
        w = np.broadcast_to(w, src.shape[:-1]).astype(np.float64, copy=True)
    except ValueError:
        raise EstimationError(
            f"rigid fit: weights {list(np.shape(weights))} do not match the {src.shape[-2]} points"
        ) from None
    if np.any(~np.isfinite(w)) or np.any(w < 0):
        raise EstimationError("rigid fit: weights must be finite and non-negative")
    return src, dst, w


def _kabsch_rotation(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` the proper rotation ``R`` minimising ``|R A_i - B_i|^2`` for centred, weighted points
    ``A``, ``B`` ``[..., N, 3]``: ``V diag(1, 1, det(V U^T)) U^T`` with ``A^T B = U S V^T`` (eq. 4)."""
    H = np.einsum("...ni,...nj->...ij", A, B)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)


def _fit_status(A, B, ca, cb, wsum, n, collinear_tol: float, min_spread: float, fast: bool = False) -> np.ndarray:
    """``[...]`` status codes of fits from the singular values of the centred, weighted point sets ``A``, ``B``
    ``[..., N, 3]`` (centroids ``ca``, ``cb``, weight sums ``wsum`` > 0, ``n`` common points each); ``fast``:
    without their SVDs where the tests are certain (:func:`dualgrasp_fg._fit_fast.degeneracy`, the same codes)."""
    def flags(s, c, ws):
        return _degenerate(s, c, ws, collinear_tol, min_spread)

    if fast and A.shape[-2] >= 3:
        from ._fit_fast import degeneracy

        ca_, la_ = degeneracy(A, ca, wsum, collinear_tol, min_spread, flags)
        cb_, lb_ = degeneracy(B, cb, wsum, collinear_tol, min_spread, flags)
        coincident, collinear = ca_ | cb_, la_ | lb_
    else:
        sa = np.linalg.svd(A, compute_uv=False) if A.shape[-2] >= 1 else np.zeros(A.shape[:-2] + (1,))
        sb = np.linalg.svd(B, compute_uv=False) if B.shape[-2] >= 1 else np.zeros(B.shape[:-2] + (1,))
        (ca_, la_), (cb_, lb_) = flags(sa, ca, wsum), flags(sb, cb, wsum)
        coincident, collinear = ca_ | cb_, la_ | lb_
    status = np.full(A.shape[:-2], FIT_OK, dtype=np.int64)
    status = np.where(collinear, FIT_COLLINEAR, status)
    status = np.where(coincident, FIT_COINCIDENT, status)
    return np.where(n < 3, FIT_TOO_FEW, status)


def _degenerate(s, c, wsum, collinear_tol: float, min_spread: float) -> tuple[np.ndarray, np.ndarray]:
    """``(coincident, collinear)`` of point sets from their singular values ``s`` ``[..., k]`` (descending),
    centroids ``c`` and weight sums ``wsum`` (the tests of :func:`_fit_status`)."""
    # the scale of the coordinates (for the "coincident" test): rounding errors are ~eps * |x|
    scale = np.sqrt(wsum) * (np.linalg.norm(c, axis=-1) + 1e-300)
    coincident = s[..., 0] <= 1e3 * _EPS * scale
    s2 = s[..., 1] if s.shape[-1] > 1 else np.zeros(s.shape[:-1])
    collinear = s2 <= collinear_tol * s[..., 0]
    if min_spread > 0:
        collinear |= s2 < min_spread * np.sqrt(wsum)
    return coincident, collinear


def rigid_fit(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    collinear_tol: float = COLLINEAR_TOL,
    min_spread: float = 0.0,
    what: str = "",
) -> np.ndarray:
    """The LS rigid transformation ``dst_T_src`` with ``dst ≈ dst_T_src · src`` (eq. 4, Gander's SVD method).

    Parameters
    ----------
    src, dst : (N, 3) arrays
        Corresponding points in metres; rows that are NaN in either set are not common and are left out.
    weights : (N,) array, optional
        Non-negative weights (default 1).
    collinear_tol : float
        Relative threshold of the collinearity test (:data:`COLLINEAR_TOL`).
    min_spread : float
        Metres: an absolute collinearity threshold for noisy points (see :func:`rigid_fit_batch`); 0 disables it.
    what : str
        Names the fit in error messages (e.g. ``"grasp 3, frame 1200"``).

    Returns
    -------
    dst_T_src : (4, 4) array
        A proper rigid transformation (rotation with determinant +1; reflections are never returned).

    Raises
    ------
    EstimationError
        Fewer than three common points, or the common points are coincident or collinear.
    """
    src = _as_points(src, "src")
    dst = _as_points(dst, "dst")
    if src.ndim != 2 or dst.ndim != 2 or src.shape != dst.shape or src.shape[1] != 3:
        raise EstimationError(
            f"rigid fit{' ' + what if what else ''}: src and dst must both be [N, 3] with the same N, "
            f"got {list(src.shape)} and {list(dst.shape)}"
        )
    T, status = rigid_fit_batch(src, dst, weights, collinear_tol=collinear_tol, min_spread=min_spread)
    s = int(status)
    if s != FIT_OK:
        common = int(np.sum(np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1)))
        where = f" ({what})" if what else ""
        raise EstimationError(
            f"rigid fit{where}: {FIT_STATUS[s]} ({common} of {len(src)} points seen in both sets); the LS fit of "
            "eq. 4 needs at least three common points that are neither coincident nor collinear"
        )
    return T


def fit_residuals(dst_T_src: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``[..., N]`` distances ``|dst_T_src · src_i - dst_i|`` in metres (NaN where a point is not common)."""
    return np.linalg.norm(transform_points(dst_T_src, src) - np.asarray(dst, float), axis=-1)


# -- rotations and poses ----------------------------------------------------------------------------------


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``M`` ``[..., 3, 3]`` in the Frobenius norm (SVD projection onto SO(3)).

    ``U diag(1, 1, det(U V^T)) V^T`` for ``M = U S V^T`` (Higham 1989; what ``gtsam.Rot3.ClosestTo`` does).
    """
    M = np.asarray(M, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(M.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


def rotation_mean(
    rotations: np.ndarray,
    weights: np.ndarray | None = None,
    method: str = "chordal",
    *,
    max_iterations: int = 50,
    tol: float = 1e-12,
) -> np.ndarray:
    """A proper mean of rotations ``[N, 3, 3]`` (weights ``[N]``, default equal).

    ``method="chordal"`` (default) is the chordal L2 mean: the rotation minimising
    ``sum_i w_i ||R - R_i||_F^2``, in closed form the SVD projection onto SO(3) of the weighted arithmetic mean
    of the matrices (Hartley et al., *Rotation averaging*, IJCV 2013, Thm. 4.1). It is the paper's
    ``1/m sum T`` (eq. 9) made a rotation in the least-squares sense of the same Frobenius norm that eq. 4's
    SVD fit minimises; it is closed form, deterministic, equivariant (``mean(Q R_i P) = Q mean(R_i) P``) and,
    for rotations a few degrees apart as in averaging one hand's configurations, agrees with the geodesic mean
    to third order in the spread.

    ``method="karcher"`` is the geodesic L2 (Karcher) mean, found by Gauss–Newton iterations
    ``R <- R exp(sum w_i log(R^T R_i) / sum w_i)`` started from the chordal mean.

    Raises
    ------
    EstimationError
        No rotations, or rotations so spread that the mean matrix has rank < 2 (no unique mean).
    """
    Rs = np.asarray(rotations, dtype=np.float64)
    if Rs.ndim != 3 or Rs.shape[1:] != (3, 3) or Rs.shape[0] == 0:
        raise EstimationError(f"rotation mean: expected [N, 3, 3] rotations with N >= 1, got {list(Rs.shape)}")
    w = np.ones(len(Rs)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (len(Rs),) or np.any(~np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise EstimationError(f"rotation mean: weights must be {len(Rs)} finite non-negative numbers, not all zero")
    if method not in ("chordal", "karcher"):
        raise EstimationError(f"rotation mean: unknown method {method!r}; use 'chordal' or 'karcher'")
    M = np.einsum("n,nij->ij", w, Rs) / w.sum()
    s = np.linalg.svd(M, compute_uv=False)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise EstimationError(
            "rotation mean: the rotations are spread so widely (e.g. half-turns apart) that they have no unique "
            "mean; check the transformations being averaged"
        )
    R = project_to_rotation(M)
    if method == "karcher":
        for _ in range(max_iterations):
            v = np.einsum("n,nk->k", w, so3_log(np.swapaxes(R, -1, -2)[None] @ Rs)) / w.sum()
            R = R @ so3_exp(v)
            if np.linalg.norm(v) < tol:
                break
    return R


def pose_mean(
    poses: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    about: np.ndarray | None = None,
    method: str = "chordal",
) -> np.ndarray:
    """The mean of rigid transformations ``[N, 4, 4]``: :func:`rotation_mean` of the rotations and the weighted
    mean of the translations, the transformations being written about the point ``about`` ``[3]``.

    A transformation ``T = (R, t)`` moves a point ``c`` to ``R c + t``; written about ``c`` it is
    ``(R, R c + t - c)``. The arithmetic mean of translations depends on that point (a rotation about a far
    away origin is a large translation), so the paper's ``1/m sum T`` (eq. 9) is only well defined with it. With
    ``about`` the centroid of the points being moved (the hand), the mean does not depend on where the world
    origin lies. ``about=None`` means the origin of the coordinates.

    With ``method="chordal"`` this is the minimiser of ``sum_i w_i (||R - R_i||_F^2 + ||t' - t'_i||^2)``.
    """
    Ts = np.asarray(poses, dtype=np.float64)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4) or Ts.shape[0] == 0:
        raise EstimationError(f"pose mean: expected [N, 4, 4] poses with N >= 1, got {list(Ts.shape)}")
    w = np.ones(len(Ts)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    R = rotation_mean(Ts[:, :3, :3], w, method)
    c = np.zeros(3) if about is None else np.asarray(about, dtype=np.float64).reshape(3)
    moved_c = np.einsum("nij,j->ni", Ts[:, :3, :3], c) + Ts[:, :3, 3]  # where each T moves c
    mc = np.einsum("n,nk->k", w, moved_c) / w.sum()
    return make_pose(R, mc - R @ c)


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``[..., 4, 4]`` from rotations ``[..., 3, 3]`` and translations ``[..., 3]``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inverse_pose(T: np.ndarray) -> np.ndarray:
    """``src_T_dst`` from ``dst_T_src`` ``[..., 4, 4]`` (exact: transpose of the rotation)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T · p``: poses ``[..., 4, 4]`` applied to points ``[..., N, 3]`` (or ``[..., 3]`` with ``T`` ``[4, 4]``).

    NaN points stay NaN.
    """
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    if T.ndim == 2:
        return p @ T[:3, :3].T + T[:3, 3]
    return np.einsum("...ij,...nj->...ni", T[..., :3, :3], p) + T[..., None, :3, 3]


# -- batched SO(3) / SE(3) maps (GTSAM's conventions) ----------------------------------------------------------
#
# Every function works on stacks ``[..., 3]`` / ``[..., 6]`` / ``[..., 3, 3]`` / ``[..., 4, 4]`` at once, so that
# tens of thousands of poses are retracted or differenced without a Python loop per pose. The conventions are
# GTSAM's Pose3 (the tests compare each function with ``gtsam.Pose3`` / ``gtsam.Rot3``):
#
# - tangent ``xi = [omega, v]`` (rotation first, then translation);
# - ``se3_exp(xi) = [[Exp(omega), V(omega) v], [0, 1]]`` (``gtsam.Pose3.Expmap``; on this build also ``retract``);
# - right perturbations: ``T ⊕ xi = T @ se3_exp(xi)``, so covariances live in the pose's own (body) frame;
# - ``se3_ad(xi) = [[hat(omega), 0], [hat(v), hat(omega)]]`` (GTSAM's ``adjointMap``).

_SMALL = 1e-5


def hat(w: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` skew matrix with ``hat(w) @ p == cross(w, p)``."""
    w = np.asarray(w, dtype=np.float64)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def _coeffs(theta2: np.ndarray):
    """``A = sin t / t``, ``B = (1 - cos t) / t^2``, ``C = (t - sin t) / t^3`` with Taylor series near 0."""
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    ts = np.where(small, 1.0, theta)
    A = np.where(small, 1 - theta2 / 6 + theta2**2 / 120, np.sin(ts) / ts)
    B = np.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - np.cos(ts)) / ts**2)
    C = np.where(small, 1.0 / 6 - theta2 / 120 + theta2**2 / 5040, (ts - np.sin(ts)) / ts**3)
    return A, B, C


def so3_exp(w: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` rotation ``Exp(w)`` (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    th2 = np.sum(w * w, axis=-1)
    A, B, _ = _coeffs(th2)
    W = hat(w)
    return np.eye(3) + A[..., None, None] * W + B[..., None, None] * (W @ W)


def _sin_cos(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sin(theta) n, cos(theta))`` of rotations ``R`` ``[..., 3, 3]`` (angle ``theta``, unit axis ``n``): the
    axial vector of the antisymmetric part and ``(trace R - 1) / 2``."""
    s = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return s, 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)


def so3_log(R: np.ndarray) -> np.ndarray:
    """``[..., 3]`` rotation vector of ``R`` ``[..., 3, 3]``, angle in ``[0, pi]``; accurate near 0 and near pi."""
    R = np.asarray(R, dtype=np.float64)
    s, c = _sin_cos(R)
    sn = np.linalg.norm(s, axis=-1)
    theta = np.arctan2(sn, np.clip(c, -1.0, 1.0))
    small = sn < 1e-12
    factor = np.where(small, 1.0, theta / np.where(small, 1.0, sn))
    out = s * factor[..., None]
    # near pi the antisymmetric part vanishes: take the axis from the symmetric part
    near_pi = (c < -0.99) & (theta > 3.0)
    if np.any(near_pi):
        Rp = R[near_pi]
        th = theta[near_pi]
        S = 0.5 * (Rp + np.swapaxes(Rp, -1, -2)) - np.eye(3) * c[near_pi][:, None, None]
        # S = (1 - c) n n^T: largest diagonal gives a stable column
        k = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
        col = S[np.arange(len(k)), :, k]
        n = col / np.linalg.norm(col, axis=-1, keepdims=True)
        # sign from the antisymmetric part (sin theta * n)
        sp = s[near_pi]
        sign = np.where(np.sum(n * sp, axis=-1) < 0, -1.0, 1.0)
        out[near_pi] = n * (sign * th)[:, None]
    return out


def so3_right_jacobian(w: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` right Jacobian of SO(3): ``Exp(w + d) ≈ Exp(w) Exp(Jr(w) d)``."""
    w = np.asarray(w, dtype=np.float64)
    th2 = np.sum(w * w, axis=-1)
    _, B, C = _coeffs(th2)
    W = hat(w)
    return np.eye(3) - B[..., None, None] * W + C[..., None, None] * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """``[..., 4, 4]`` ``gtsam.Pose3.Expmap(xi)`` for ``xi`` ``[..., 6]`` = (rotation, translation)."""
    xi = np.asarray(xi, dtype=np.float64)
    w, v = xi[..., :3], xi[..., 3:]
    th2 = np.sum(w * w, axis=-1)
    A, B, C = _coeffs(th2)
    W = hat(w)
    W2 = W @ W
    R = np.eye(3) + A[..., None, None] * W + B[..., None, None] * W2
    V = np.eye(3) + B[..., None, None] * W + C[..., None, None] * W2
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = np.einsum("...ij,...j->...i", V, v)
    T[..., 3, 3] = 1.0
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """``[..., 6]`` ``gtsam.Pose3.Logmap(T)`` for ``T`` ``[..., 4, 4]``."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    th2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(th2)
    # V^-1 = I - W/2 + D W^2, D = (1 - A / (2 B)) / theta^2 = (1 - (theta/2) cot(theta/2)) / theta^2: written with
    # the half-angle cotangent (1 - cos theta in B loses digits near 0) and by its series below 1e-3 rad, where
    # the difference still cancels (the series' next term, theta^4 / 30240, is below 1e-16 there)
    small = theta < 1e-3
    ts = np.where(small, 1.0, theta)
    half = 0.5 * ts
    D = np.where(small, 1.0 / 12 + th2 / 720 + th2**2 / 30240, (1 - half / np.tan(half)) / ts**2)
    W = hat(w)
    Vinv = np.eye(3) - 0.5 * W + D[..., None, None] * (W @ W)
    v = np.einsum("...ij,...j->...i", Vinv, T[..., :3, 3])
    return np.concatenate([w, v], axis=-1)


def se3_ad(xi: np.ndarray) -> np.ndarray:
    """``[..., 6, 6]`` adjoint map ``ad(xi) = [[hat(w), 0], [hat(v), hat(w)]]`` (``gtsam.Pose3.adjointMap``)."""
    xi = np.asarray(xi, dtype=np.float64)
    out = np.zeros(xi.shape[:-1] + (6, 6))
    Wh = hat(xi[..., :3])
    out[..., :3, :3] = Wh
    out[..., 3:, 3:] = Wh
    out[..., 3:, :3] = hat(xi[..., 3:])
    return out


def se3_right_jacobian_inv(xi: np.ndarray) -> np.ndarray:
    """``[..., 6, 6]`` inverse right Jacobian of SE(3): ``Log(Exp(xi) Exp(d)) ≈ xi + Jr^-1(xi) d``.

    Series ``I + ad/2 + ad^2/12 - ad^4/720 + ad^6/30240`` (Bernoulli numbers); the next term is
    ``O(|xi|^8) / 1.2e6``: below 1e-12 for the per-frame increments ``|xi| < 0.1`` it is used on (consecutive
    frames of a recording). The tests compare it with ``gtsam.Pose3.LogmapDerivative``.
    """
    ad = se3_ad(xi)
    ad2 = ad @ ad
    ad4 = ad2 @ ad2
    return np.eye(6) + 0.5 * ad + ad2 / 12.0 - ad4 / 720.0 + (ad4 @ ad2) / 30240.0


def se3_right_jacobian_inv_pm(xi: np.ndarray):
    """``(Jr^-1(xi), Jr^-1(-xi))`` from one series (``ad(-xi) = -ad(xi)``; as :func:`se3_right_jacobian_inv`)."""
    ad = se3_ad(xi)
    ad2 = ad @ ad
    ad4 = ad2 @ ad2
    even = np.eye(6) + ad2 / 12.0 - ad4 / 720.0 + (ad4 @ ad2) / 30240.0
    return even + 0.5 * ad, even - 0.5 * ad


def pose_between(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    """``inv(Ta) @ Tb`` for stacks of rigid transforms."""
    Ta = np.asarray(Ta, dtype=np.float64)
    Tb = np.asarray(Tb, dtype=np.float64)
    Rt = np.swapaxes(Ta[..., :3, :3], -1, -2)
    out = np.zeros(np.broadcast_shapes(Ta.shape, Tb.shape))
    out[..., :3, :3] = Rt @ Tb[..., :3, :3]
    out[..., :3, 3] = np.einsum("...ij,...j->...i", Rt, Tb[..., :3, 3] - Ta[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def interp_poses(Ta: np.ndarray, Tb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Geodesic interpolation ``Ta Exp(alpha Log(Ta^-1 Tb))``; ``alpha`` ``[...]`` in ``[0, 1]``."""
    xi = se3_log(pose_between(Ta, Tb))
    return np.asarray(Ta) @ se3_exp(np.asarray(alpha)[..., None] * xi)


#: ``[..., 6]`` Pose3 logarithm (:func:`se3_log`) and ``[..., 4, 4]`` exponential (:func:`se3_exp`) under the
#: names the rest of the library used first; tangent order (rotation, translation), as ``gtsam.Pose3``.
pose_log = se3_log
pose_exp = se3_exp


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians, in ``[0, pi]``, of ``R`` ``[..., 3, 3]``.

    ``atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2)``: accurate near 0 and near pi, unlike ``arccos``.
    """
    s, c = _sin_cos(np.asarray(R, dtype=np.float64))
    return np.arctan2(np.linalg.norm(s, axis=-1), c)


def rotation_distance(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic distance (radians) between rotations ``[..., 3, 3]``: the angle of ``Ra^T Rb``."""
    Ra = np.asarray(Ra, dtype=np.float64)
    Rb = np.asarray(Rb, dtype=np.float64)
    return rotation_angle(np.swapaxes(Ra, -1, -2) @ Rb)


def pose_distance(Ta: np.ndarray, Tb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(translation distance in m, rotation angle in rad)`` between poses ``[..., 4, 4]``."""
    Ta = np.asarray(Ta, dtype=np.float64)
    Tb = np.asarray(Tb, dtype=np.float64)
    return (np.linalg.norm(Ta[..., :3, 3] - Tb[..., :3, 3], axis=-1),
            rotation_distance(Ta[..., :3, :3], Tb[..., :3, :3]))


def is_rotation(R: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether ``R`` ``[..., 3, 3]`` is a proper rotation: ``R^T R = I`` and ``det R = +1`` within ``tol``."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        return False
    orth = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() <= tol
    return bool(orth and np.all(np.abs(np.linalg.det(R) - 1.0) <= tol))
