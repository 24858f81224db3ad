"""One grasp's geometry (paper, eqs. 10–11): grasp direction, grasp center and the center's covariance.

For a grasp whose atom contains the thumb, the middle points ``m_j = (f'_thumb + f'_j) / 2`` between the
thumb's and every other contacting finger's *contact* point (after calibration) give the center
``c = mean(m_j)`` (eq. 11) and the direction ``D``, the first principal component of the ``m_j`` (eq. 10).
``D`` needs two middle points; with one (the others unseen) the grasp has a center but no direction. ``D`` is
a unit vector whose sign points from the thumb–index side towards the little-finger side
(``D · (m_last - m_first) >= 0``, fingers in :data:`~dualgrasp_fg.layout.FINGERS` order); eq. 12 ignores it.

The center is linear in the contact points, ``c = f'_thumb / 2 + sum_j f'_j / (2 (r - 1))``, so the
linearised propagation ``Cov(c) = sum_kl w_k w_l C_kl`` is exact. The model gives one 3x3 covariance per
contact point and no cross-covariances; :attr:`~FeatureParams.contact_correlation` (``rho``) models them as
``C_kl = rho S_k S_l`` (``S`` the symmetric square root of ``C``): ``rho = 0`` takes the contacts of a grasp
as independent, ``rho = 1`` as sharing one error (a pose error common to the hand), the upper bound.

A grasp *without* its thumb's contact point still has eq. 10's direction (:func:`partial_direction`): the
middle points differ only by the other fingers' differences.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..layout import FINGERS
from ..model import GraspEstimate
from .params import _EPS

__all__ = ["center_weights", "direction_and_center", "center_covariance", "partial_direction"]


def _finite_rows(contacts: np.ndarray, fingers: Sequence[str]) -> list[int]:
    """Rows of ``contacts`` ``[5, 3]`` (FINGERS order) of the fingers in ``fingers`` with a finite contact."""
    return [k for k, f in enumerate(FINGERS) if f in fingers and np.all(np.isfinite(contacts[k]))]


def _signed_pc1(X: np.ndarray, points: np.ndarray) -> np.ndarray | None:
    """The first principal direction ``[3]`` (unit) of the centred rows ``X`` ``[k, 3]``, signed to point from
    the first of ``points`` ``[k, 3]`` towards the last (thumb–index side to little finger); None when the
    points coincide."""
    _, s, vt = np.linalg.svd(X, full_matrices=False)
    if s[0] < _EPS:
        return None
    D = vt[0] if vt[0] @ (points[-1] - points[0]) >= 0 else -vt[0]
    return D / np.linalg.norm(D)


def atom_rows(grasp: GraspEstimate) -> list[int]:
    """Rows of ``grasp.contacts`` (FINGERS order) of the fingers in the atom that have a finite contact."""
    return _finite_rows(np.asarray(grasp.contacts, float), grasp.fingers)


def center_weights(rows: Sequence[int]) -> np.ndarray | None:
    """Weights ``w`` ``[len(rows)]`` with ``c = sum_k w_k f'_k`` (eq. 11 written on the contact points).

    ``rows`` are finger rows (FINGERS order) with a contact point, thumb (row 0) first. ``w_thumb = 1/2`` and
    ``w_j = 1 / (2 (r - 1))`` for the ``r - 1`` other fingers. None without the thumb or without another finger.
    """
    rows = list(rows)
    if not rows or rows[0] != 0 or len(rows) < 2:
        return None
    n = len(rows) - 1
    w = np.full(len(rows), 1.0 / (2 * n))
    w[0] = 0.5
    return w


def direction_and_center(contacts: np.ndarray, fingers: Sequence[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Grasp direction ``D`` ``[3]`` (unit) and center ``c`` ``[3]`` of one grasp (eqs. 10–11).

    Parameters
    ----------
    contacts : (5, 3) array
        Contact points f' in FINGERS order (metres, any frame), NaN where unknown.
    fingers : sequence of str
        The fingers in contact (the atom).

    Returns
    -------
    (D, c)
        ``c`` is None when the thumb or every other finger lacks a contact point; ``D`` is None when fewer
        than two middle points exist or they coincide. ``D``'s sign: from the thumb–index side to the
        little-finger side.
    """
    contacts = np.asarray(contacts, float)
    rows = _finite_rows(contacts, fingers)
    if not rows or rows[0] != 0 or len(rows) < 2:
        return None, None
    mids = (contacts[0] + contacts[rows[1:]]) / 2.0  # eq. 10
    c = mids.mean(axis=0)  # eq. 11
    if len(mids) < 2:
        return None, c
    return _signed_pc1(mids - c, mids), c


def partial_direction(contacts: np.ndarray, fingers: Sequence[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Eq. 10's direction ``D`` ``[3]`` and a location ``[3]`` of a grasp *without* a thumb contact point.

    The middle points of eq. 10 differ only by the other fingers' differences, ``m_j - m_k = (f'_j - f'_k) / 2``,
    whatever the thumb's position: their first principal component — ``D`` — is that of the other fingers'
    contact points, so ``D`` is exact without the thumb (same sign rule as :func:`direction_and_center`). The
    center (eq. 11), ``c = f'_thumb / 2 + mean_j f'_j / 2``, is not: the location returned is ``mean_j f'_j``,
    which lies half the thumb–fingers span (half the part's width in a precision grasp) from ``c``.

    Returns
    -------
    (D, location)
        ``(None, None)`` when the thumb has a contact point (use :func:`direction_and_center`) or no other
        finger has one; ``D`` is None with fewer than two other fingers or when they coincide.
    """
    contacts = np.asarray(contacts, float)
    rows = _finite_rows(contacts, fingers)
    if not rows or rows[0] == 0:
        return None, None
    P = contacts[rows]
    loc = P.mean(axis=0)
    if len(P) < 2:
        return None, loc
    return _signed_pc1(P - loc, P), loc


def _sqrtm_psd(C: np.ndarray) -> np.ndarray:
    """Symmetric square root ``[3, 3]`` of a positive semi-definite matrix (negative eigenvalues clipped)."""
    w, V = np.linalg.eigh((C + C.T) / 2)
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def center_covariance(grasp: GraspEstimate, contact_correlation: float = 0.0) -> np.ndarray | None:
    """``[3, 3]`` covariance of the grasp center (m²), linearised (exact: eq. 11 is linear in the contacts).

    ``Cov(c) = sum_kl w_k w_l C_kl`` with ``C_kk = contact_cov[k]`` and ``C_kl = rho S_k S_l`` (module
    docstring). None when the model has no covariance for one of the contacts used.
    """
    if grasp.contact_cov is None:
        return None
    rows = atom_rows(grasp)
    w = center_weights(rows)
    if w is None:
        return None
    C = np.asarray(grasp.contact_cov, float)[rows]
    if not np.all(np.isfinite(C)):
        return None
    indep = np.einsum("k,kij->ij", w**2, C)
    if contact_correlation == 0.0:
        return indep
    # sum_{k != l} w_k w_l rho S_k S_l = rho ((sum w S)(sum w S)^T - sum w^2 C)
    S = np.einsum("k,kij->ij", w, np.stack([_sqrtm_psd(Ck) for Ck in C]))
    return (1 - contact_correlation) * indep + contact_correlation * (S @ S.T)
