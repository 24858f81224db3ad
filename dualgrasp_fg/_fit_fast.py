"""The LS rigid fit's two LAPACK steps by cheaper means, with the same results to rounding
(:func:`dualgrasp_fg.geometry.rigid_fit_batch` with ``fast=True``).

:func:`~dualgrasp_fg.geometry.rigid_fit_batch` takes, per fit, one SVD of the ``3 x 3`` cross-covariance ``H = A^T B``
(Kabsch: the rotation) and two of the ``[n, 3]`` centred point sets (their singular values decide whether the
fit is degenerate). numpy runs each as one LAPACK call per fit, a few microseconds each: most of the time of the
graph estimator's initial guess and error model, which fit every held frame. Here:

- **the rotation** is the orthogonal polar factor of ``H^T`` (``H^T = R P``, ``P`` symmetric positive definite),
  which is Kabsch's ``V U^T`` where ``det H > 0``, by the scaled Newton iteration
  ``X <- (zeta X + X^-T / zeta) / 2`` (Higham 1986, with Frobenius-norm scaling), the
  ``3 x 3`` inverses by cofactors, vectorised over the fits. Where ``det H`` is not clearly positive (a reflection
  to correct, three points or a planar set: ``H`` of rank 2, or an ill-conditioned ``H``) or the iteration has not
  converged, the SVD. Both are backward-stable computations of the same rotation, so they agree to
  rounding (about ``eps`` times ``H``'s condition number).
- **the degeneracy tests** (coincident, collinear) are decided from bounds on the singular values that the trace
  and the principal minors of the Gram matrix ``A^T A`` give (:func:`degeneracy`), a few array operations per
  fit; where the bounds do not decide a test with a wide margin (a nearly collinear set, a spread near
  ``min_spread``), the SVD decides it. The status codes are therefore those of the SVD.
"""

from __future__ import annotations

import numpy as np

_EPS = np.finfo(np.float64).eps
#: ``det H / |H|_F^3`` below which the rotation is taken from the SVD (``H`` near rank 2, or a reflection); above
#: it ``H``'s condition number is below ``1 / DET_TOL``
DET_TOL = 1e-9
#: scaled Newton steps at most (a fit not converged by then takes the SVD)
MAX_STEPS = 25
#: each fit's iteration stops once its own change is below ``STEP_TOL`` (Frobenius norm), then takes this many
#: unscaled steps (the iteration converges quadratically: to rounding)
POLISH_STEPS = 2
STEP_TOL = 1e-9


def trace_and_minors(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(t, c)`` ``[...]`` of symmetric ``M`` ``[..., 3, 3]``: its trace and the sum of its principal 2 x 2 minors
    (the sums of its eigenvalues and of their pairwise products), from which the bounds on eigenvalues used
    here and by the graph's checks follow."""
    m00, m11, m22 = M[..., 0, 0], M[..., 1, 1], M[..., 2, 2]
    m01, m02, m12 = M[..., 0, 1], M[..., 0, 2], M[..., 1, 2]
    t = m00 + m11 + m22
    c = (m00 * m11 - m01 * m01) + (m00 * m22 - m02 * m02) + (m11 * m22 - m12 * m12)
    return t, c


def _swap(x: np.ndarray) -> np.ndarray:
    return np.swapaxes(x, -1, -2)


def _inv_transpose(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(X^-T, det X)`` of ``[m, 3, 3]`` matrices by cofactors (rows of ``X^-T``: cross products of ``X``'s)."""
    r0, r1, r2 = X[:, 0], X[:, 1], X[:, 2]
    C = np.stack([np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)], axis=1)
    det = np.einsum("mi,mi->m", r0, C[:, 0])
    return C / det[:, None, None], det


def _polar(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthogonal polar factors of ``X`` ``[m, 3, 3]`` (``det X > 0``) by the scaled Newton iteration, and
    whether each converged. Each matrix is iterated until its own step is below :data:`STEP_TOL` and then
    polished by :data:`POLISH_STEPS` unscaled steps, whatever the others need: a fit's result does not depend on
    the batch it is computed in (a subset refitted gives the same numbers)."""
    X = X.copy()
    active = np.arange(X.shape[0])
    done = np.zeros(X.shape[0], dtype=bool)
    for _ in range(MAX_STEPS):
        Xa = X[active]
        Xit, _ = _inv_transpose(Xa)
        zeta = np.sqrt(np.linalg.norm(Xit, axis=(1, 2)) / np.linalg.norm(Xa, axis=(1, 2)))[:, None, None]
        Xn = 0.5 * (zeta * Xa + Xit / zeta)
        step = np.linalg.norm(Xn - Xa, axis=(1, 2))
        X[active] = Xn
        conv = step <= STEP_TOL
        done[active[conv]] = True
        active = active[~conv]
        if not active.size:
            break
    for _ in range(POLISH_STEPS):
        X = 0.5 * (X + _inv_transpose(X)[0])
    return X, done & np.all(np.isfinite(X), axis=(1, 2))


def polar_rotation(A: np.ndarray, B: np.ndarray, ok: np.ndarray, kabsch) -> np.ndarray:
    """``[..., 3, 3]`` Kabsch's rotation minimising ``|R A_i - B_i|^2`` for centred, weighted points ``A``, ``B``
    ``[..., N, 3]`` where ``ok`` (elsewhere the identity: the fit is not used), by the polar iteration where
    ``det H`` is clearly positive and by ``kabsch(A, B)`` (the SVD) at the other fits."""
    H = _swap(A) @ B
    lead = H.shape[:-2]
    Hf = H.reshape(-1, 3, 3)
    okf = np.broadcast_to(ok, lead).ravel()
    R = np.zeros_like(Hf)
    R[:] = np.eye(3)
    fro = np.linalg.norm(Hf, axis=(1, 2))
    det = np.linalg.det(Hf) if Hf.shape[0] else np.zeros(0)
    use = okf & (det > DET_TOL * fro**3) & np.isfinite(fro)
    rows = np.flatnonzero(use)
    if rows.size:
        Rp, conv = _polar(_swap(Hf[rows]))
        R[rows[conv]] = Rp[conv]
        use[rows[~conv]] = False
    rest = np.flatnonzero(okf & ~use)
    if rest.size:
        Af = A.reshape((-1,) + A.shape[-2:])
        Bf = B.reshape((-1,) + B.shape[-2:])
        R[rest] = kabsch(Af[rest], Bf[rest])
    return R.reshape(lead + (3, 3))


def degeneracy(A: np.ndarray, ca: np.ndarray, wsum: np.ndarray, collinear_tol: float, min_spread: float,
               flags) -> tuple[np.ndarray, np.ndarray]:
    """``(coincident, collinear)`` ``[...]`` bool of the centred, weighted points ``A`` ``[..., N, 3]`` (centroids
    ``ca``, weight sums ``wsum``), as ``flags(s, ca, wsum)`` decides them from the singular values ``s`` (the
    SVD's), without an SVD where the decision is certain.

    From the Gram matrix ``G = A^T A`` (eigenvalues ``s_0^2 >= s_1^2 >= s_2^2``): its trace ``t`` and the sum of
    its principal 2 x 2 minors ``c`` bound ``t / 3 <= s_0^2 <= t`` and ``c / (3 t) <= s_1^2 <= 3 c / t``. A set is
    certainly not coincident where ``s_0`` is 1,000 times above that threshold, certainly not collinear where
    ``s_1 / s_0 >= sqrt(c / 3) / t`` is above ``max(2 collinear_tol, 1e-4)``, and its ``min_spread`` test is
    certain where the threshold lies outside ``s_1``'s bounds; the rounding of ``t`` and ``c`` (of order
    ``eps t^2``) is far inside those margins. The other sets (nearly collinear ones, for instance) are decided by
    ``flags`` on their SVD."""
    t, c = trace_and_minors(_swap(A) @ A)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.sqrt(wsum) * (np.linalg.norm(ca, axis=-1) + 1e-300)
        sure = t / 3 > (1e6 * _EPS * scale) ** 2
        sure &= c >= 3 * t * t * max(4 * collinear_tol**2, 1e-8)
        coincident = np.zeros(sure.shape, dtype=bool)
        collinear = np.zeros(sure.shape, dtype=bool)
        if min_spread > 0:
            thr = (min_spread * np.sqrt(wsum)) ** 2
            lo, hi = c / (3 * t), 3 * c / t
            below = hi < thr * (1 - 1e-6)
            sure &= below | (lo > thr * (1 + 1e-6))
            collinear = sure & below
    sure &= np.isfinite(t) & np.isfinite(c)
    unsure = ~sure
    if unsure.any():
        s = np.linalg.svd(A[unsure], compute_uv=False)
        coincident[unsure], collinear[unsure] = flags(s, ca[unsure], wsum[unsure])
    return coincident, collinear
