"""Marginal covariances of groups of the reduced system's unknowns in time linear in its size.

The reduced system ``S`` of the structured solve (:mod:`._graph_solve`: separator frames and every global
unknown) is sparse and local in time: a separator couples to the frames and diode sets of the pieces next to it,
a grasp's diode set to the separators within the grasp. Solving ``S X = E`` for the columns of every diode set
(one SuperLU solve per column, each costing the whole factor) grows with the square of the recording's length,
since both the number of columns and the cost of each grow with it.

Reordered by reverse Cuthill-McKee (or an order the caller gives, e.g. by time), ``S`` is a band matrix of half
bandwidth ``b`` (about a hundred for the default pieces, whatever the length): cut into blocks of at least ``b``
rows it is block tridiagonal, ``S = L L^T`` with
``L`` block bidiagonal (diagonal ``L_k``, sub-diagonal ``M_k``), and the diagonal and first sub-diagonal blocks of
``S^-1`` follow from the backward recursion (block Takahashi; ``U Sigma = L^-1`` with ``U = L^T``)

    Sigma_{k+1,k} = -Sigma_{k+1,k+1} M_k L_k^-1,
    Sigma_kk      = L_k^-T L_k^-1 - L_k^-T M_k^T Sigma_{k+1,k},

in ``O(n b^2)``. A group whose unknowns are coupled with each other lies within two consecutive blocks; a group
that does not is left to the caller (``None``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
from scipy.linalg import solve_triangular
from scipy.sparse.csgraph import reverse_cuthill_mckee

__all__ = ["BandFactor", "band_factor", "band_marginals", "band_diagonal"]


@dataclasses.dataclass
class BandFactor:
    """The block bidiagonal Cholesky factor of ``S`` in the order ``perm``, cut into blocks at ``starts``."""

    perm: np.ndarray      # [n] new position -> original dof
    pos: np.ndarray       # [n] original dof -> new position
    bs: int               # the half bandwidth (no block but the last is smaller)
    starts: np.ndarray    # [K + 1] first position of each block, then n
    Linv: list            # per block: L_k^-1
    M: list               # per block but the last: M_k = S_{k+1,k} L_k^-T

    def block_of(self, q: np.ndarray) -> np.ndarray:
        """The block of each position ``q``."""
        return np.searchsorted(self.starts, q, side="right") - 1


def band_factor(S: sp.spmatrix, max_block: int = 2000, perm: np.ndarray | None = None,
                cuts=None) -> BandFactor | None:
    """The factor of the symmetric positive definite ``S``, or None where it is no narrow band (half bandwidth
    above ``max_block``) or not numerically positive definite (the caller then solves with its own factor).

    ``perm``: the order (new position -> dof; default reverse Cuthill-McKee). ``cuts(b)``: the blocks' first
    positions given the half bandwidth ``b`` (starting at 0; each block but the last at least ``b`` long); by
    default every ``b`` positions."""
    A = sp.csr_matrix(S, copy=True)
    A.eliminate_zeros()   # explicit zeros (padding of the assembly) would widen the band
    n = A.shape[0]
    if n == 0:
        return None
    if perm is None:
        perm = reverse_cuthill_mckee(A, symmetric_mode=True)
    perm = np.asarray(perm, dtype=np.int64)
    pos = np.empty(n, dtype=np.int64)
    pos[perm] = np.arange(n)
    Ap = A[perm][:, perm].tocsr()
    c = Ap.tocoo()
    bs = max(1, int(np.abs(c.row - c.col).max(initial=0)))
    if bs > max_block:
        return None
    starts = np.arange(0, n, bs) if cuts is None else np.asarray(cuts(bs), dtype=np.int64)
    starts = np.append(starts, n)
    if starts[0] != 0 or np.any(np.diff(starts) <= 0) or np.any(np.diff(starts)[:-1] < bs):
        raise ValueError("band_factor: blocks must start at 0, be ordered and (but the last) span the band")
    Linv: list[np.ndarray] = []
    M: list[np.ndarray] = []
    prev = None
    for k in range(len(starts) - 1):
        lo, hi = starts[k], starts[k + 1]
        Akk = Ap[lo:hi, lo:hi].toarray()
        if prev is not None:
            Akk -= prev @ prev.T
        try:
            Lk = np.linalg.cholesky(Akk)
        except np.linalg.LinAlgError:
            return None
        Li = solve_triangular(Lk, np.eye(hi - lo), lower=True)
        Linv.append(Li)
        if k + 2 < len(starts):
            prev = Ap[hi:starts[k + 2], lo:hi].toarray() @ Li.T       # M_k = S_{k+1,k} L_k^-T
            M.append(prev)
    return BandFactor(perm=perm, pos=pos, bs=bs, starts=starts, Linv=Linv, M=M)


def band_diagonal(bf: BandFactor) -> tuple[list, list]:
    """``(Sigma_kk, A_k)``: every diagonal block of ``S^-1`` and the maps ``A_k = -M_k L_k^-1`` ``[n_{k+1}, n_k]``
    that carry a column of ``S^-1`` down the band (``Sigma_{i,k} = Sigma_{i,k+1} A_k`` for ``i > k``; the rows
    above a block: ``Sigma_{i,k} = A_i^T Sigma_{i+1,k}`` for ``i < k``)."""
    K = len(bf.Linv)
    A = [-bf.M[k] @ bf.Linv[k] for k in range(K - 1)]
    Sig: list = [None] * K
    for k in range(K - 1, -1, -1):
        Li = bf.Linv[k]
        Sig[k] = Li.T @ Li if k == K - 1 else Li.T @ Li + A[k].T @ Sig[k + 1] @ A[k]
        Sig[k] = 0.5 * (Sig[k] + Sig[k].T)
    return Sig, A


def band_marginals(bf: BandFactor, groups: list) -> list:
    """``(S^-1)[g, g]`` for each group of original dofs (None for a group spread over more than two blocks)."""
    K = len(bf.Linv)
    out: list = [None] * len(groups)
    todo: dict[int, list[tuple[int, np.ndarray]]] = {}
    for i, g in enumerate(groups):
        g = np.asarray(g, dtype=np.int64)
        if g.size == 0:
            out[i] = np.zeros((0, 0))
            continue
        q = bf.pos[g]
        k0, k1 = bf.block_of(np.array([q.min(), q.max()]))
        if k1 - k0 <= 1:
            todo.setdefault(int(k0), []).append((i, q))
    Sig, A = band_diagonal(bf)
    for k, items in todo.items():
        S_next = Sig[k + 1] if k < K - 1 else None
        S_off = S_next @ A[k] if S_next is not None else None      # Sigma_{k+1,k}
        for i, q in items:
            out[i] = _gather(q - bf.starts[k], Sig[k].shape[0], Sig[k], S_off, S_next)
    return out


def _gather(q: np.ndarray, nk: int, S_kk: np.ndarray, S_off, S_next) -> np.ndarray:
    """The entries at local positions ``q`` (block ``k`` below ``nk``, block ``k + 1`` from it) of the two blocks'
    joint covariance ``[[S_kk, S_off^T], [S_off, S_next]]``."""
    if S_off is None or q.max() < nk:
        Sig = S_kk[np.ix_(q, q)]
    else:
        J = np.block([[S_kk, S_off.T], [S_off, S_next]])
        Sig = J[np.ix_(q, q)]
    return 0.5 * (Sig + Sig.T)
