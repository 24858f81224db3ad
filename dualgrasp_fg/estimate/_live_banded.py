"""The live window's information matrix factored by its structure: a banded pose block and a dense border.

The window's unknowns are ordered poses (6 each, in time order), diodes (3 each), drift knots (1 each)
(:class:`._live_window._Window`). The poses couple only through the constant-velocity prior on three consecutive
poses and the carried prior on the first two, so the pose-pose block of the information ``H`` is banded: pose
``k`` meets poses ``k - 2 .. k + 2``, a half-bandwidth of ``6 * 2 + 5 = 17`` (:data:`POSE_BAND`). The diodes and
knots meet every pose that sees them: a dense border of a few tens of unknowns, whatever the frame rate.

:class:`WindowFactor` splits ``H`` as

    H = [[A, B], [B^T, D]],   A: every pose but the last two (banded),   [B; D]: the last two poses, diodes, knots,

factors ``A = L L^T`` banded (LAPACK ``pbtrf`` through :func:`scipy.linalg.cholesky_banded`), forms
``Z = L^-1 B`` (one banded triangular solve, LAPACK ``tbtrs``) and the Schur complement ``S = D - Z^T Z`` (the
border's information with the earlier poses marginalised), and factors ``S`` densely. ``A^-1 B = L^-T Z`` is never
formed: each use applies ``L^-1`` or ``L^-T`` to what it needs (a vector for a step, the kept rows once per window
for the error propagation), half the banded work of solving for ``A^-1 B`` in every Gauss-Newton build. Every
operation of the window then costs ``O(n u^2 + n m u + n m^2)`` for ``n`` unknowns, border ``m`` and bandwidth ``u``:
linear in the window's length, where a dense Cholesky of ``H`` is cubic (eight times the work per window at twice
the frame rate). The algebra is exact: the same Gauss-Newton step, the same Schur complement onto the kept unknowns
(everything the next prior keeps lies in the border), the same rows of ``H^-1``, up to rounding. Where ``A`` or
``S`` is not numerically positive definite the caller falls back to the dense path
(:func:`._live_window._spd_solve`, with its least-squares fallback).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from scipy.linalg.lapack import dtbtrs

__all__ = ["POSE_BAND", "WindowFactor"]

#: the pose block's half-bandwidth (scalar rows): the constant-velocity prior couples poses two apart
POSE_BAND = 6 * 2 + 5


class WindowFactor:
    """The window information ``H`` (n, n) factored as a banded block of its first ``nb`` unknowns and a dense
    border (module docstring). Build with :meth:`of`, which returns None where the factorisation fails.

    Attributes
    ----------
    H : the matrix factored (kept to tell which matrix a cached factor belongs to).
    nb : unknowns in the banded block (``6 * (n_poses - 2)``, at least 0).
    Z : (nb, m) ``L^-1 B`` (``A = L L^T``); S : (m, m) the border's Schur complement ``D - Z^T Z``.
    """

    def __init__(self, H: np.ndarray, nb: int, cb: np.ndarray | None, Z: np.ndarray, S: np.ndarray, cs):
        self.H, self.nb, self._cb, self.Z, self.S, self._cs = H, nb, cb, Z, S, cs

    @staticmethod
    def of(H: np.ndarray, n_poses: int, band: int = POSE_BAND) -> "WindowFactor | None":
        """Factor ``H`` with the banded block on poses ``0 .. n_poses - 3``; None if ``A`` or ``S`` is not
        positive definite (the caller then takes the dense path)."""
        nb = 6 * max(n_poses - 2, 0)
        try:
            cb = None
            if nb:
                A = H[:nb, :nb]
                u = min(band, nb - 1)
                ab = np.zeros((u + 1, nb))            # LAPACK lower band storage: ab[k, j] = A[j + k, j]
                for k in range(u + 1):
                    ab[k, :nb - k] = np.diagonal(A, -k)
                cb = sla.cholesky_banded(ab, lower=True, check_finite=False)
                Z = _lower_solve(cb, H[:nb, nb:])
                S = H[nb:, nb:] - Z.T @ Z
            else:
                Z = np.zeros((0, H.shape[0]))
                S = H
            S = 0.5 * (S + S.T)
            cs = sla.cho_factor(S, check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            return None
        return WindowFactor(H, nb, cb, Z, S, cs)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``H^-1 b`` (``b`` (n,) or (n, k)): ``y = L^-1 b_1``, the border ``S^-1 (b_2 - Z^T y)``, then the banded
        block ``L^-T (y - Z x_2)``."""
        nb = self.nb
        if not nb:
            return sla.cho_solve(self._cs, b, check_finite=False)
        y = _tb_solve(self._cb, b[:nb], "N")
        x2 = sla.cho_solve(self._cs, b[nb:] - self.Z.T @ y, check_finite=False)
        return np.concatenate([_tb_solve(self._cb, y - self.Z @ x2, "T"), x2])

    def border_inverse(self, dofs: np.ndarray) -> np.ndarray:
        """``(H^-1)[dofs, dofs]`` for border unknowns ``dofs`` (the border's block of ``H^-1`` is ``S^-1``)."""
        r = np.asarray(dofs, np.int64) - self.nb
        E = np.zeros((self.S.shape[0], r.size))
        E[r, np.arange(r.size)] = 1.0
        return sla.cho_solve(self._cs, E, check_finite=False)[r]

    def inverse_rows(self, dofs: np.ndarray) -> np.ndarray:
        """``(H^-1)[dofs, :]`` (k, n) for border unknowns ``dofs``: ``[-(L^-T Z S_r)^T, S_r^T]`` with ``S_r`` the
        columns ``dofs`` of ``S^-1``."""
        r = np.asarray(dofs, np.int64) - self.nb
        E = np.zeros((self.S.shape[0], r.size))
        E[r, np.arange(r.size)] = 1.0
        Sr = sla.cho_solve(self._cs, E, check_finite=False)      # (m, k) columns r of S^-1 (symmetric)
        if not self.nb:
            return Sr.T
        return np.concatenate([-_tb_solve(self._cb, self.Z @ Sr, "T").T, Sr.T], axis=1)

    def marginal_information(self, g: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The information on the border unknowns ``keep`` with every other unknown marginalised (the Schur
        complement of :func:`._live_window._marginalise`): first the banded block (``S``,
        ``g_2 - Z^T L^-1 g_1``), then the border's own unknowns outside ``keep``."""
        from ._live_window import _marginalise

        nb = self.nb
        gs = g[nb:] - self.Z.T @ _tb_solve(self._cb, g[:nb], "N") if nb else g
        return _marginalise(self.S, gs, np.asarray(keep, np.int64) - nb)


def _lower_solve(cb: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``L^-1 B`` for the banded lower factor ``cb`` and a border ``B`` ``(nb, m)`` whose columns start at different
    rows: the columns of the unknowns that meet only the last poses (the carried ones) are zero above their first
    nonzero row ``r``, and so is their solution; they are solved on ``L[r:, r:]`` alone (the same arithmetic on the
    rows that are not zero, half the banded work of the whole border or less)."""
    nb = B.shape[0]
    nz = B != 0.0
    first = np.where(nz.any(axis=0), np.argmax(nz, axis=0), nb)
    tail = first >= nb // 2
    if not tail.any() or tail.all():
        return _tb_solve(cb, B, "N")
    Z = np.zeros(B.shape)
    head = ~tail
    Z[:, head] = _tb_solve(cb, B[:, head], "N")
    r = int(first[tail].min())
    if r < nb:
        Z[r:, tail] = _tb_solve(cb[:, r:], B[r:, tail], "N")
    return Z


def _tb_solve(cb: np.ndarray | None, b: np.ndarray, trans: str) -> np.ndarray:
    """``L^-1 b`` (``trans="N"``) or ``L^-T b`` (``"T"``) for the banded lower Cholesky factor ``cb`` (LAPACK
    ``tbtrs``; ``b`` (nb,) or (nb, k))."""
    x, info = dtbtrs(cb, b.reshape(b.shape[0], -1), uplo="L", trans=trans)
    if info != 0:
        raise np.linalg.LinAlgError(f"banded triangular solve failed (LAPACK info {info})")
    return x.reshape(b.shape)
