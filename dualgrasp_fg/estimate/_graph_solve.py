"""The graph estimator's structured linear solve: the Gauss-Newton normal equations ``H delta = -g`` of
:mod:`._graph_core` solved by a two-level Schur complement, and the marginal covariances from its factors.

H = [[A, C], [C^T, H_RR]] with A the interior frames of all pieces (block diagonal over pieces, each piece
pentadiagonal in 6x6 blocks: the 3-frame motion prior) and R the separator frames and every global unknown.
Each piece is factored A_p = L_p L_p^T by a block Cholesky along its frames; all pieces of a batch at once
(numpy stacks over the pieces, one Python step per frame position), so there is no Python loop per piece or per
frame of the recording. With Y_p = L_p^-1 [C_p | g_p] the Schur complement is S = H_RR - sum_p Y_C^T Y_C and its
gradient g_R - sum_p Y_C^T Y_g (forward solves and one symmetric product: no backward solve with many right-hand
sides); S is sparse (SuperLU). The interior step follows from one forward and one backward solve per piece.

The layout of the unknowns is :mod:`._graph_core`'s; a (frame, grasp) pair couples its frame to at most
``Bcols.shape[1]`` global columns (its diodes and drift knots, ``_graph_core.NCOL``).
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import EstimationError
from ._graph_band import band_factor, band_marginals

if TYPE_CHECKING:
    from ._graph_core import Linear, Problem

__all__ = ["Plan", "PieceBatch", "PieceFactor", "Factorization", "make_plan", "solve_step",
           "reduced_marginal", "reduced_marginals", "interior_frame_covariances"]

#: threads for the independent batches of the structured solve and the sightings' terms (DUALGRASP_THREADS;
#: default: up to 2 of the machine's cores)
_THREADS = max(1, int(os.environ.get("DUALGRASP_THREADS", min(2, os.cpu_count() or 1))))
BATCH_FRAMES = 12000  # frames (pieces x longest piece) eliminated per batch: bounds the memory of Y

_POOL: ThreadPoolExecutor | None = None


def _pool() -> ThreadPoolExecutor:
    """The module's worker threads (created on first use)."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=_THREADS, thread_name_prefix="dualgrasp-graph")
    return _POOL


def _forget_pool_after_fork() -> None:
    # a forked child has none of the parent's threads: an inherited executor would queue work forever
    global _POOL
    _POOL = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool_after_fork)



@dataclasses.dataclass
class PieceBatch:
    """Index arrays of one batch of pieces (fixed for a problem)."""

    a: np.ndarray        # [P] first frame of each piece
    n: np.ndarray        # [P] its length
    fr: np.ndarray       # [P, m] frame of each position (clipped into range), m = longest piece
    valid: np.ndarray    # [P, m] position inside the piece
    nc: int              # dense columns of C: 12 left-separator dofs + the most globals of a piece
    idx: np.ndarray      # [P, nc] reduced dof of each dense column (-1: padding)
    idx_r: np.ndarray    # [P, 12] reduced dofs of the right separators (coupled to the last two frames only)
    sc_p: np.ndarray     # global couplings: piece, position, local column, (frame, grasp) pair, its column
    sc_j: np.ndarray
    sc_c: np.ndarray
    sc_f: np.ndarray
    sc_k: np.ndarray


@dataclasses.dataclass
class Plan:
    """The layout of the structured solve (separator frames, reduced dofs, piece batches)."""

    sep_frames: np.ndarray
    red_index: np.ndarray     # [N] first reduced dof of a separator frame, or -1
    nS: int
    n_red: int
    batches: list
    fg_sep: np.ndarray        # (frame, grasp) pairs at separator frames


def make_plan(prob: Problem, cols: np.ndarray) -> Plan:
    """Index arrays of the structured solve for ``prob`` (computed once per problem)."""
    N, M = prob.N, prob.M
    sep = prob.sep
    sep_frames = np.flatnonzero(sep)
    red_index = np.full(N, -1, dtype=np.int64)
    red_index[sep_frames] = 6 * np.arange(sep_frames.size)
    nS = 6 * sep_frames.size
    six = np.arange(6)
    pieces = np.asarray(prob.pieces, dtype=np.int64).reshape(-1, 2)
    n_all = pieces[:, 1] - pieces[:, 0]
    piece_of = np.full(N, -1, dtype=np.int64)
    for p, (a, b) in enumerate(pieces):
        piece_of[a:b] = p
    # the globals each piece couples to: unique (piece, global column) pairs of its (frame, grasp) pairs
    fgp = piece_of[prob.fg_i]
    inside = fgp >= 0
    fsel = np.flatnonzero(inside)
    cf = cols[fsel]
    pf = np.repeat(fgp[fsel], cols.shape[1])
    cflat = cf.ravel()
    ok = cflat >= 0
    key = pf[ok] * (M + 1) + cflat[ok]
    ukey = np.unique(key)
    up, uc = ukey // (M + 1), ukey % (M + 1)
    first = np.searchsorted(up, np.arange(len(pieces) + 1))
    n_glob = np.diff(first)
    rank = np.arange(ukey.size) - first[up]            # local index of each unique global in its piece
    # local column of every (fg, j) entry
    loc_all = np.full(cflat.size, -1, dtype=np.int64)
    loc_all[ok] = 12 + rank[np.searchsorted(ukey, key)]
    loc_all2 = loc_all.reshape(-1, cols.shape[1])
    # batches: pieces sorted by size so that padding stays small
    order = np.lexsort((n_all, n_glob))
    batches = []
    lo = 0
    while lo < order.size:
        hi = lo
        m = 0
        while hi < order.size:
            m2 = max(m, int(n_all[order[hi]]))
            if (hi - lo + 1) * m2 > BATCH_FRAMES and hi > lo:
                break
            m = m2
            hi += 1
        ps = order[lo:hi]
        lo = hi
        P = ps.size
        a = pieces[ps, 0]
        n = n_all[ps]
        pos = np.arange(m)
        valid = pos[None, :] < n[:, None]
        fr = np.minimum(a[:, None] + pos[None, :], N - 1)
        ng = int(n_glob[ps].max(initial=0))
        nc = 12 + ng
        idx = np.full((P, nc), -1, dtype=np.int64)
        left = np.stack([a - 2, a - 1], axis=1)
        right = np.stack([pieces[ps, 1], pieces[ps, 1] + 1], axis=1)
        idx[:, :12] = (red_index[left][:, :, None] + six).reshape(P, 12)
        idx_r = (red_index[right][:, :, None] + six).reshape(P, 12)
        for q, p in enumerate(ps):
            g = uc[first[p]:first[p + 1]]
            idx[q, 12:12 + g.size] = nS + g
        # global coupling entries of the batch's (frame, grasp) pairs
        bpos = np.full(len(pieces), -1, dtype=np.int64)
        bpos[ps] = np.arange(P)
        rows = np.flatnonzero(bpos[fgp[fsel]] >= 0)
        f_ids = fsel[rows]
        lc = loc_all2[rows]
        ii, kk = np.nonzero(lc >= 0)
        f = f_ids[ii]
        batches.append(PieceBatch(
            a=a, n=n, fr=fr, valid=valid, nc=nc, idx=idx, idx_r=idx_r,
            sc_p=bpos[fgp[f]], sc_j=prob.fg_i[f] - a[bpos[fgp[f]]], sc_c=lc[ii, kk], sc_f=f, sc_k=kk))
    fg_sep = np.flatnonzero(sep[prob.fg_i])
    return Plan(sep_frames=sep_frames, red_index=red_index, nS=nS, n_red=nS + M, batches=batches, fg_sep=fg_sep)


def _plan(prob: Problem, cols: np.ndarray) -> Plan:
    plan = getattr(prob, "_plan", None)
    if plan is None:
        plan = make_plan(prob, cols)
        prob._plan = plan  # type: ignore[attr-defined]  # cached on the problem, computed once
    return plan


def _T(x):
    return np.swapaxes(x, -1, -2)


@dataclasses.dataclass
class PieceFactor:
    """Block Cholesky factor of one batch: ``L[j,j]^-1``, ``L[j,j-1]``, ``L[j,j-2]``, each ``[P, m, 6, 6]``."""

    Li: np.ndarray
    L1: np.ndarray
    L2: np.ndarray


def _piece_blocks(lin: Linear, bt: PieceBatch):
    """Diagonal and sub-diagonal blocks ``A[j,j]``, ``A[j+1,j]``, ``A[j+2,j]`` of a batch's pieces."""
    P, m = bt.fr.shape
    fr = bt.fr
    N = lin.D.shape[0]
    Ad = np.where(bt.valid[..., None, None], lin.D[fr], np.eye(6))
    v1 = (np.arange(m)[None, :] + 1) < bt.n[:, None]
    v2 = (np.arange(m)[None, :] + 2) < bt.n[:, None]
    A1 = np.where(v1[..., None, None], _T(lin.O1[np.minimum(fr, N - 2)]), 0.0) if N > 1 else np.zeros((P, m, 6, 6))
    A2 = np.where(v2[..., None, None], _T(lin.O2[np.minimum(fr, N - 3)]), 0.0) if N > 2 else np.zeros((P, m, 6, 6))
    return Ad, A1, A2


def _factor_batch(prob: Problem, lin: Linear, bt: PieceBatch) -> PieceFactor:
    Ad, A1, A2 = _piece_blocks(lin, bt)
    P, m = bt.fr.shape
    Li = np.empty((P, m, 6, 6))
    L1 = np.zeros((P, m + 2, 6, 6))
    L2 = np.zeros((P, m + 2, 6, 6))
    for j in range(m):
        Mj = Ad[:, j] - L1[:, j] @ _T(L1[:, j]) - L2[:, j] @ _T(L2[:, j])
        try:
            L0 = np.linalg.cholesky(Mj)
        except np.linalg.LinAlgError:
            bad = np.flatnonzero(np.linalg.eigvalsh(0.5 * (Mj + _T(Mj)))[:, 0] <= 0)
            q = int(bad[0]) if bad.size else 0
            a, b = int(bt.a[q]), int(bt.a[q] + bt.n[q])
            raise EstimationError(
                f"the object poses of held frames {prob.f0 + a}..{prob.f0 + b - 1} "
                f"(t = {prob.t[a]:.3f}..{prob.t[b - 1]:.3f} s) are not determined by the graph (singular normal "
                "equations); check the timeline and the motion-prior parameters") from None
        Lij = np.linalg.inv(L0)
        Li[:, j] = Lij
        LiT = _T(Lij)
        L1[:, j + 1] = (A1[:, j] - L2[:, j + 1] @ _T(L1[:, j])) @ LiT
        L2[:, j + 2] = A2[:, j] @ LiT
    return PieceFactor(Li=Li, L1=L1[:, :m], L2=L2[:, :m])


def _forward(fac: PieceFactor, R: np.ndarray) -> np.ndarray:
    """``Y = L^-1 R`` for ``R`` ``[P, m, 6, k]``."""
    Y = np.empty_like(R)
    m = R.shape[1]
    for j in range(m):
        r = R[:, j]
        if j >= 1:
            r = r - fac.L1[:, j] @ Y[:, j - 1]
        if j >= 2:
            r = r - fac.L2[:, j] @ Y[:, j - 2]
        Y[:, j] = fac.Li[:, j] @ r
    return Y


def _backward(fac: PieceFactor, Y: np.ndarray) -> np.ndarray:
    """``X = L^-T Y`` for ``Y`` ``[P, m, 6, k]``."""
    X = np.empty_like(Y)
    m = Y.shape[1]
    for j in range(m - 1, -1, -1):
        r = Y[:, j]
        if j + 1 < m:
            r = r - _T(fac.L1[:, j + 1]) @ X[:, j + 1]
        if j + 2 < m:
            r = r - _T(fac.L2[:, j + 2]) @ X[:, j + 2]
        X[:, j] = _T(fac.Li[:, j]) @ r
    return X


def _coupling(lin: Linear, bt: PieceBatch, with_g: bool = True):
    """The pieces' rows of H in the reduced columns, in two parts.

    ``Rd`` ``[P, m, 6, nc (+1)]``: the left separators (frames ``a-2, a-1``), the globals and (``with_g``) the
    gradient; ``Rr`` ``[P, 2, 6, 12]``: the right separators (``b, b+1``), which couple to the piece's last two
    frames only (positions ``n-2, n-1``; the first is zero when ``n = 1``).
    """
    P, m = bt.fr.shape
    nc = bt.nc
    R = np.zeros((P, m, 6, nc + int(with_g)))
    a = bt.a
    b = a + bt.n
    q = np.arange(P)
    R[q, 0, :, 0:6] = _T(lin.O2[a - 2])
    R[q, 0, :, 6:12] = _T(lin.O1[a - 1])
    two = bt.n >= 2
    R[q[two], 1, :, 6:12] = _T(lin.O2[a[two] - 1])
    Rr = np.zeros((P, 2, 6, 12))
    Rr[:, 1, :, 0:6] = lin.O1[b - 1]
    Rr[:, 1, :, 6:12] = lin.O2[b - 1]
    Rr[two, 0, :, 0:6] = lin.O2[b[two] - 2]
    if bt.sc_f.size:
        R[bt.sc_p, bt.sc_j, :, bt.sc_c] = lin.B[bt.sc_f, :, bt.sc_k]
    if with_g:
        R[..., nc] = np.where(bt.valid[..., None], lin.gf[bt.fr], 0.0)
    return R, Rr


def _forward_right(fac: PieceFactor, bt: PieceBatch, Rr: np.ndarray) -> np.ndarray:
    """``L^-1`` applied to the right-separator columns: nonzero at positions ``n-2, n-1`` only, ``[P, 2, 6, 12]``."""
    P = bt.fr.shape[0]
    q = np.arange(P)
    j1 = bt.n - 1
    j0 = np.maximum(bt.n - 2, 0)
    Yr = np.zeros_like(Rr)
    two = bt.n >= 2
    Yr[two, 0] = fac.Li[q[two], j0[two]] @ Rr[two, 0]
    Yr[:, 1] = fac.Li[q, j1] @ (Rr[:, 1] - np.where(two[:, None, None], fac.L1[q, j1], 0.0) @ Yr[:, 0])
    return Yr


def _full_coupling(lin: Linear, bt: PieceBatch):
    """``C`` ``[P, m, 6, nc + 12]`` (dense columns, then the right separators) and its reduced dofs."""
    Rd, Rr = _coupling(lin, bt, with_g=False)
    P, m = bt.fr.shape
    C = np.concatenate([Rd, np.zeros((P, m, 6, 12))], axis=3)
    q = np.arange(P)
    two = bt.n >= 2
    C[q, bt.n - 1, :, bt.nc:] = Rr[:, 1]
    C[q[two], bt.n[two] - 2, :, bt.nc:] = Rr[two, 0]
    return C, np.concatenate([bt.idx, bt.idx_r], axis=1)


@dataclasses.dataclass
class Factorization:
    """What the covariance computations need from the last linear solve."""

    red_index: np.ndarray      # [N] first reduced dof of a separator frame, or -1
    lu: Any                    # SuperLU of the reduced system
    n_red: int
    plan: Plan
    factors: list              # per batch: PieceFactor
    S: Any = None              # the reduced system (CSC) ``lu`` factors, for the band marginals
    band: Any = None           # its :class:`._graph_band.BandFactor` (computed on first use; False: none)


class _Coo:
    """COO entries of the reduced system, added in dense blocks."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []

    def add(self, r0: np.ndarray, c0: np.ndarray, V: np.ndarray) -> None:
        """Dense blocks ``V`` ``[n, a, b]`` at rows ``r0 [n, a]`` and columns ``c0 [n, b]``."""
        n, a_, b_ = V.shape
        self.rows.append(np.broadcast_to(r0[:, :, None], (n, a_, b_)).ravel())
        self.cols.append(np.broadcast_to(c0[:, None, :], (n, a_, b_)).ravel())
        self.vals.append(V.ravel())

    def matrix(self, n: int) -> sp.csc_matrix:
        return sp.csc_matrix((np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
                             shape=(n, n))


def solve_step(prob: Problem, lin: Linear, keep: bool = False):
    """Gauss-Newton step ``(dxi [N, 6], dy [M])`` solving ``H delta = -g``; and the factorisation.

    ``keep`` is accepted for compatibility: the piece factors are always kept (``[N, 3, 6, 6]``, small).
    """
    plan = _plan(prob, lin.Bcols)
    coo, g_red = _reduced_direct(prob, lin, plan)
    # the batches are independent: two threads (numpy and BLAS release the GIL in the heavy parts)
    if len(plan.batches) > 1 and _THREADS > 1:
        results = list(_pool().map(lambda bt: _eliminate(prob, lin, bt), plan.batches))
    else:
        results = [_eliminate(prob, lin, bt) for bt in plan.batches]
    factors = []
    for bt, (fac, SS, Xrd, Xrr) in zip(plan.batches, results):
        factors.append(fac)
        _add_schur(coo, g_red, bt, SS, Xrd, Xrr)
    del results
    S = coo.matrix(plan.n_red)
    d_red, lu = _solve_reduced(S, g_red)
    dxi = np.zeros((prob.N, 6))
    dxi[plan.sep_frames] = d_red[:plan.nS].reshape(-1, 6)
    dy = d_red[plan.nS:]
    # interior frames: A dx_I = -(g_I + H_IR d_R)
    v = lin.gf + _offpiece_product(prob, lin, dxi, dy)

    def interior(k: int) -> None:   # each batch writes its own frames
        bt, fac = plan.batches[k], factors[k]
        rhs = np.where(bt.valid[..., None], v[bt.fr], 0.0)[..., None]
        x = _backward(fac, _forward(fac, rhs))[..., 0]
        dxi[bt.fr[bt.valid]] = -x[bt.valid]

    if len(plan.batches) > 1 and _THREADS > 1:
        list(_pool().map(interior, range(len(plan.batches))))
    else:
        for k in range(len(plan.batches)):
            interior(k)
    return dxi, dy, Factorization(plan.red_index, lu, plan.n_red, plan, factors, S)


def _reduced_direct(prob: Problem, lin: Linear, plan: Plan) -> tuple[_Coo, np.ndarray]:
    """The reduced system's own entries (separator frames and globals, before the pieces' Schur complements)
    and its gradient."""
    N = prob.N
    sep_frames, red_index, nS = plan.sep_frames, plan.red_index, plan.nS
    six = np.arange(6)
    coo = _Coo()
    g_red = np.zeros(plan.n_red)
    g_red[:nS] = lin.gf[sep_frames].ravel()
    g_red[nS:] = lin.gy
    rs = red_index[sep_frames][:, None] + six
    coo.add(rs, rs, lin.D[sep_frames])
    for o, Ob in ((1, lin.O1), (2, lin.O2)):
        s = sep_frames[sep_frames + o < N]
        s = s[prob.sep[s + o]]
        if s.size:
            r_ = red_index[s][:, None] + six
            c_ = red_index[s + o][:, None] + six
            coo.add(r_, c_, Ob[s])
            coo.add(c_, r_, _T(Ob[s]))
    fs = plan.fg_sep
    if fs.size:
        bc = lin.Bcols[fs]
        okc = bc >= 0
        r_ = red_index[prob.fg_i[fs]][:, None] + six          # [n, 6]
        c_ = np.where(okc, nS + bc, 0)                         # [n, NCOL]
        V = np.where(okc[:, None, :], lin.B[fs], 0.0)
        coo.add(r_, c_, V)
        coo.add(c_, r_, _T(V))
    Hyy = lin.Hyy.tocoo()
    coo.rows.append(Hyy.row + nS)
    coo.cols.append(Hyy.col + nS)
    coo.vals.append(Hyy.data)
    return coo, g_red


#: frame positions whose forward-solve blocks are summed into the Gram matrix by one product (:func:`_forward_gram`)
GRAM_BLOCK = 48


def _forward_gram(fac: PieceFactor, R: np.ndarray, n: np.ndarray):
    """``Y = L^-1 R`` for ``R`` ``[P, m, 6, k]`` reduced on the fly: ``(Y^T Y [P, k, k], Y at positions n-2, n-1
    [P, 2, 6, k])``, without keeping ``Y`` (what the Schur complement needs of it).

    The Gram matrix is summed :data:`GRAM_BLOCK` frame positions at a time (``[P, k, 6 B] @ [P, 6 B, k]``, a
    small buffer of ``Y``): products that BLAS runs on the calling thread (the estimator keeps BLAS on one,
    :mod:`._blas`), where one large ``Y^T Y`` per piece (``dsyrk``) with BLAS's own threads competes with the
    solve's worker threads for the cores, and one product per position is four times slower in numpy's calls.
    Padding positions of shorter pieces have ``Y = 0`` and add nothing.
    """
    P, m, _, k = R.shape
    G = np.zeros((P, k, k))
    at = np.zeros((P, 2, 6, k))
    # the pieces whose positions n-2, n-1 each frame position is, found once (not by a test per position)
    hits: dict[int, list] = {}
    for slot, jj in ((0, np.maximum(n - 2, 0)), (1, n - 1)):
        for j in np.unique(jj):
            hits.setdefault(int(j), []).append((slot, np.flatnonzero(jj == j)))
    buf = np.empty((P, min(GRAM_BLOCK, max(m, 1)), 6, k))
    y1 = y2 = None   # Y[:, j-1], Y[:, j-2]
    for j in range(m):
        r = R[:, j]
        if j >= 1:
            r = r - fac.L1[:, j] @ y1
        if j >= 2:
            r = r - fac.L2[:, j] @ y2
        b = j % buf.shape[1]
        y = buf[:, b]
        np.matmul(fac.Li[:, j], r, out=y)
        if b == buf.shape[1] - 1 or j == m - 1:
            yb = buf[:, :b + 1].reshape(P, -1, k)
            G += _T(yb) @ yb
        for slot, hit in hits.get(j, ()):
            at[hit, slot] = y[hit]
        y2, y1 = y1, y.copy() if b == buf.shape[1] - 1 else y
    return G, at


def _eliminate(prob: Problem, lin: Linear, bt: PieceBatch):
    """Factor one batch of pieces and its Schur-complement contributions (independent of the others):
    the factor, ``Y^T Y`` ``[P, nc + 1, nc + 1]`` of the dense columns and gradient, and the right separators'
    products ``[P, 12, nc + 1]``, ``[P, 12, 12]``."""
    fac = _factor_batch(prob, lin, bt)
    Rd, Rr = _coupling(lin, bt)
    SS, Yd_at = _forward_gram(fac, Rd, bt.n)
    del Rd
    Yright = _forward_right(fac, bt, Rr)
    Xrd = np.einsum("pjki,pjkl->pil", Yright, Yd_at)        # [P, 12, nc + 1]
    Xrr = np.einsum("pjki,pjkl->pil", Yright, Yright)       # [P, 12, 12]
    return fac, SS, Xrd, Xrr


def _add_schur(coo: _Coo, g_red: np.ndarray, bt: PieceBatch, SS, Xrd, Xrr) -> None:
    """Subtract one batch's Schur-complement contributions from the reduced system and its gradient."""
    nc = bt.nc
    okc = bt.idx >= 0
    ci = np.where(okc, bt.idx, 0)
    V = np.where(okc[:, :, None] & okc[:, None, :], -SS[:, :nc, :nc], 0.0)
    coo.add(ci, ci, V)
    Vrd = np.where(okc[:, None, :], -Xrd[:, :, :nc], 0.0)
    coo.add(bt.idx_r, ci, Vrd)
    coo.add(ci, bt.idx_r, _T(Vrd))
    coo.add(bt.idx_r, bt.idx_r, -Xrr)
    np.add.at(g_red, ci[okc], -SS[:, :nc, nc][okc])
    np.add.at(g_red, bt.idx_r.ravel(), -Xrd[:, :, nc].ravel())


def _solve_reduced(S: sp.csc_matrix, g_red: np.ndarray):
    """``(-S^-1 g, SuperLU of S)``; raises when the reduced normal equations are singular."""
    try:
        lu = spla.splu(S, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
    except RuntimeError:
        raise EstimationError(
            "the factor graph is not fully constrained (the reduced normal equations are singular): a grasp's "
            "diode set or a handover is not determined by the sightings; check the timeline and the visibility "
            "of the diodes"
        ) from None
    d_red = -lu.solve(g_red)
    if not np.all(np.isfinite(d_red)):
        raise EstimationError("the factor graph is not fully constrained (the reduced normal equations are singular)")
    return d_red, lu


def _offpiece_product(prob: Problem, lin: Linear, dxi: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """``[N, 6]`` rows of ``H_xx dxi + H_xy dy`` without the diagonal blocks (``dxi`` zero on the interior)."""
    N = dxi.shape[0]
    out = np.zeros((N, 6))
    if N > 1:
        out[:-1] += np.einsum("nij,nj->ni", lin.O1, dxi[1:])
        out[1:] += np.einsum("nji,nj->ni", lin.O1, dxi[:-1])
    if N > 2:
        out[:-2] += np.einsum("nij,nj->ni", lin.O2, dxi[2:])
        out[2:] += np.einsum("nji,nj->ni", lin.O2, dxi[:-2])
    dyx = np.concatenate([dy, [0.0]])
    c = np.where(lin.Bcols >= 0, lin.Bcols, dy.size)
    val = np.einsum("fij,fj->fi", lin.B, dyx[c])
    for k in range(6):
        out[:, k] += np.bincount(prob.fg_i, weights=val[:, k], minlength=N)
    return out


# ----------------------------------------------------------------------------------------------------------------
# covariances
# ----------------------------------------------------------------------------------------------------------------
def reduced_marginal(fact: Factorization, dofs: np.ndarray) -> np.ndarray:
    """Joint marginal covariance of reduced dofs ``dofs`` (separator frames / globals): ``(S^-1)[dofs, dofs]``."""
    E = np.zeros((fact.n_red, dofs.size))
    E[dofs, np.arange(dofs.size)] = 1.0
    X = fact.lu.solve(E)
    Sig = X[dofs]
    return 0.5 * (Sig + Sig.T)


def reduced_marginals(fact: Factorization, groups: list, chunk: int = 1024) -> list:
    """Joint marginal covariances ``(S^-1)[g, g]`` of several groups of reduced dofs.

    From the band factor of ``S`` (:mod:`._graph_band`, linear in the system's size) where it has one; the groups
    it cannot give, or every group without one, from SuperLU solves with the groups' unit columns, ``chunk`` at a
    time.
    """
    out: list[Any] = [None] * len(groups)
    if fact.S is not None and fact.band is None:
        fact.band = band_factor(fact.S) or False
    if fact.band:
        out = band_marginals(fact.band, groups)
    rest = [k for k in range(len(groups)) if out[k] is None]
    for k, Sig in zip(rest, _lu_marginals(fact, [groups[k] for k in rest], chunk)):
        out[k] = Sig
    return out


def _lu_marginals(fact: Factorization, groups: list, chunk: int) -> list:
    """:func:`reduced_marginals` by SuperLU solves (each costs the whole factor)."""
    out: list[Any] = [None] * len(groups)
    i = 0
    while i < len(groups):
        j, n = i, 0
        while j < len(groups) and (n == 0 or n + len(groups[j]) <= chunk):
            n += len(groups[j])
            j += 1
        dofs = np.concatenate([np.asarray(g, dtype=np.int64) for g in groups[i:j]]) if n else np.zeros(0, np.int64)
        if dofs.size:
            E = np.zeros((fact.n_red, dofs.size))
            E[dofs, np.arange(dofs.size)] = 1.0
            X = fact.lu.solve(E)
        o = 0
        for k in range(i, j):
            m = len(groups[k])
            Sig = X[groups[k]][:, o:o + m] if m else np.zeros((0, 0))
            out[k] = 0.5 * (Sig + Sig.T)
            o += m
        i = j
    return out


def interior_frame_covariances(prob: Problem, fact: Factorization, nS: int, lin: Linear) -> np.ndarray:
    """``[N, 6, 6]`` marginal covariance of every frame.

    Separator frames from the reduced system; interior frames ``Sigma_jj = (A^-1)_jj + X_j Sigma_RR X_j^T``
    with ``X = A^-1 C``, where the diagonal blocks of ``A^-1`` come from a backward recursion on the piece
    factors (:func:`_takahashi_diag`, ``Sigma = L^-T L^-1``: O(n) per piece rather than O(n^2)).
    """
    N = prob.N
    out = np.full((N, 6, 6), np.nan)
    sep_frames = fact.plan.sep_frames
    six = np.arange(6)
    batch = 100
    for lo in range(0, sep_frames.size, batch):
        fr = sep_frames[lo:lo + batch]
        dofs = (fact.red_index[fr][:, None] + six[None, :]).ravel()
        E = np.zeros((fact.n_red, dofs.size))
        E[dofs, np.arange(dofs.size)] = 1.0
        X = fact.lu.solve(E)
        for j, f in enumerate(fr):
            blk = X[fact.red_index[f] + six][:, 6 * j:6 * j + 6]
            out[f] = 0.5 * (blk + blk.T)
    for bt, fac in zip(fact.plan.batches, fact.factors):
        P, m = bt.fr.shape
        C, idx = _full_coupling(lin, bt)
        Xc = _backward(fac, _forward(fac, C))      # [P, m, 6, nc + 12]
        okc = idx >= 0
        corr = np.zeros((P, m, 6, 6))
        sigs = reduced_marginals(fact, [idx[q, okc[q]] for q in range(P)])
        for q in range(P):
            sel = np.flatnonzero(okc[q])
            Sig = sigs[q]
            Xq = Xc[q][:, :, sel]
            corr[q] = Xq @ Sig @ _T(Xq)
        blk = _takahashi_diag(fac) + corr
        v = bt.valid
        out[bt.fr[v]] = 0.5 * (blk[v] + _T(blk[v]))
    out[0] = 0.0
    return out


def _takahashi_diag(fac: PieceFactor) -> np.ndarray:
    """Diagonal blocks ``[P, m, 6, 6]`` of ``A^-1 = L^-T L^-1``.

    The band of bandwidth 2 is taken as a block-tridiagonal one of frame pairs (12 x 12 blocks ``D_k`` on the
    diagonal and ``E_k`` below it, the same factor regrouped), whose diagonal blocks of the inverse follow the
    smoother's recursion ``Sigma_k = D_k^-T D_k^-1 + G_k^T Sigma_k+1 G_k``, ``G_k = E_k D_k^-1``: a sum of positive
    semi-definite terms, so a rounding error is carried by ``G`` products that the inverse itself bounds. The
    band-only Takahashi recursion in 6 x 6 blocks (``Sigma[j, j+1]``, ``Sigma[j, j+2]`` from the two below) is exact
    too, but where the motion prior dominates the diagonal (high frame rates, frames with few sightings) it
    multiplies a rounding error by about 1.8 per frame, and a piece of a few hundred frames came out at 1e70.
    """
    Li, L1, L2 = fac.Li, fac.L1, fac.L2
    P, m = Li.shape[:2]
    if m % 2:                       # a decoupled identity frame makes the pairs whole
        pad = np.zeros((P, 1, 6, 6))
        Li = np.concatenate([Li, pad + np.eye(6)], axis=1)
        L1 = np.concatenate([L1, pad], axis=1)
        L2 = np.concatenate([L2, pad], axis=1)
    K = Li.shape[1] // 2
    Z = np.zeros((P, 6, 6))
    out = np.zeros((P, 2 * K, 6, 6))
    S = np.zeros((P, 12, 12))       # Sigma of the pair after this one
    for k in range(K - 1, -1, -1):
        a, b = 2 * k, 2 * k + 1
        Di = np.zeros((P, 12, 12))  # D_k^-1 = [[La^-1, 0], [-Lb^-1 L[b,a] La^-1, Lb^-1]]
        Di[:, :6, :6] = Li[:, a]
        Di[:, 6:, 6:] = Li[:, b]
        Di[:, 6:, :6] = -Li[:, b] @ L1[:, b] @ Li[:, a]
        Sk = _T(Di) @ Di
        if k + 1 < K:               # E_k = [[L[a+2, a], L[a+2, b]], [0, L[b+2, b]]]
            E = np.concatenate([np.concatenate([L2[:, a + 2], L1[:, a + 2]], axis=2),
                                np.concatenate([Z, L2[:, b + 2]], axis=2)], axis=1)
            G = E @ Di
            Sk = Sk + _T(G) @ S @ G
        S = 0.5 * (Sk + _T(Sk))
        out[:, a] = S[:, :6, :6]
        out[:, b] = S[:, 6:, 6:]
    return out[:, :m]
