"""The graph estimator's machinery: the factor model, its linearisation and the structured Gauss-Newton solve.

Private to :mod:`dualgrasp_fg.estimate.graph` (which documents the model); the live estimator uses the public
functions there. Layout of the unknowns:

- ``T[i]`` ``[N, 4, 4]``: ``world_T_object`` at held frame ``i`` (``i = 0`` is the gauge, fixed to I);
  perturbed on the right, ``T ⊕ xi = T Exp(xi)``, ``xi = (omega, v)``.
- ``P[j]`` ``[n_shape, 3]``: diode ``(g, d)`` of grasp ``g`` in the object frame at the grasp's start.
- ``K[j]`` ``[n_knot]``: the drift of a grasp's hand at a knot: the angle ``theta`` of a rotation about the
  grasp's pivot axis ``u_g`` through its centre ``c_g`` (object frame). Knot 0 of every grasp is 0.

A sighting ``z`` of diode ``(g, d)`` at frame ``i`` predicts ``T_i (c_g + Exp(theta_a u_g) (p - c_g))`` with
``theta_a`` the drift linearly interpolated between the frame's two knots.

The normal equations are solved by a two-level Schur complement: the frames between *separator* pairs
(where the set of holding hands changes, and every ``max_piece`` frames) form pieces whose matrices are
pentadiagonal in 6x6 blocks (the 3-frame motion prior); all pieces are factored together by a block Cholesky
along their frames (numpy stacks over pieces; see "the structured linear solve" below); what is left (separator
frames and every global unknown) is a small sparse system (SuperLU).
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg.blas import dsyrk

from ..errors import EstimationError
from ..geometry import (
    hat,
    pose_between,
    se3_exp,
    se3_log,
    se3_right_jacobian_inv,
    se3_right_jacobian_inv_pm,
    so3_exp,
    so3_right_jacobian,
)

NCOL = 26  # local columns of a (frame, grasp) pair: 8 diodes x 3, 2 drift knots
KD = 17  # half bandwidth of the pentadiagonal-in-6x6-blocks interior matrices


# ----------------------------------------------------------------------------------------------------------------
# the problem: what is measured, which unknowns exist, how they are laid out
# ----------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Problem:
    """Everything about the factor graph that does not change during the solve."""

    f0: int                    # recording frame of local frame 0
    t: np.ndarray              # [N] seconds
    n_grasps: int
    grasp_hand: np.ndarray     # [G]
    grasp_range: np.ndarray    # [G, 2] local frame range [start, end)
    # sightings, sorted by fg
    s_fg: np.ndarray           # [S] index of the (frame, grasp) pair
    s_slot: np.ndarray         # [S] diode 0..7
    s_var: np.ndarray          # [S] shape variable index
    s_z: np.ndarray            # [S, 3] world position
    # (frame, grasp) pairs, sorted by frame then grasp
    fg_i: np.ndarray           # [F]
    fg_g: np.ndarray           # [F]
    fg_k: np.ndarray           # [F] knot interval
    fg_alpha: np.ndarray       # [F] in [0, 1]
    fg_start: np.ndarray       # [F + 1] sighting ranges (s sorted by fg)
    # shape variables
    var_g: np.ndarray          # [n_shape]
    var_d: np.ndarray          # [n_shape]
    shape_index: np.ndarray    # [G, 8] shape variable of (g, d) or -1
    centroid: np.ndarray       # [G, 3] drift rotation centre (object frame)
    axis: np.ndarray           # [G, 3] unit drift (pivot) axis (object frame)
    # knots
    knot_t: list               # per grasp: [K_g + 1] knot times
    knot_var: list             # per grasp: [K_g + 1] knot variable index or -1 (knot 0)
    n_knot: int
    # drift prior
    drift_sigma: float         # OU: stationary standard deviation [rad]; random walk: rad per sqrt(second)
    drift: bool
    # motion prior
    accel_psd: np.ndarray      # [6]
    sigma: float
    robust_k: float | None
    # linear-solve structure
    sep: np.ndarray            # [N] bool
    pieces: list               # [(a, b)] interior runs
    drift_tau: float | None = None  # OU time constant [s]; None: random walk

    @property
    def N(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_shape(self) -> int:
        return int(self.var_g.shape[0])

    @property
    def M(self) -> int:
        return 3 * self.n_shape + self.n_knot

    def knot_slots(self) -> np.ndarray:
        """``[F, 2]`` knot variables of each (frame, grasp) pair (-1: the fixed knot 0 or no drift)."""
        cached = getattr(self, "_knot_slots", None)
        if cached is not None:
            return cached
        F = self.fg_i.shape[0]
        kv = np.full((F, 2), -1, dtype=np.int64)
        self._knot_slots = kv
        if self.drift:
            for g in range(self.n_grasps):
                m = self.fg_g == g
                kvar = np.asarray(self.knot_var[g])
                kv[m, 0] = kvar[self.fg_k[m]]
                kv[m, 1] = kvar[self.fg_k[m] + 1]
        return kv

    def frame_runs(self) -> tuple[np.ndarray, np.ndarray]:
        """The frames that have (frame, grasp) pairs and the index of each one's first pair (pairs are sorted
        by frame)."""
        cached = getattr(self, "_frame_runs", None)
        if cached is None:
            cached = np.unique(self.fg_i, return_index=True)
            self._frame_runs = cached
        return cached

    def fg_columns(self) -> np.ndarray:
        """``[F, 26]`` global column of each local column of a (frame, grasp) pair (-1: none)."""
        F = self.fg_i.shape[0]
        cols = np.full((F, NCOL), -1, dtype=np.int64)
        sidx = self.shape_index[self.fg_g]  # [F, 8]
        base = np.where(sidx >= 0, 3 * sidx, -1)
        for d in range(8):
            for c in range(3):
                cols[:, 3 * d + c] = np.where(base[:, d] >= 0, base[:, d] + c, -1)
        kv = self.knot_slots()
        off = 3 * self.n_shape
        for j in range(2):
            cols[:, 24 + j] = np.where(kv[:, j] >= 0, off + kv[:, j], -1)
        return cols


@dataclasses.dataclass
class State:
    T: np.ndarray   # [N, 4, 4]
    P: np.ndarray   # [n_shape, 3]
    K: np.ndarray   # [n_knot]

    def copy(self) -> "State":
        return State(self.T.copy(), self.P.copy(), self.K.copy())


def drift_at(prob: Problem, K: np.ndarray) -> np.ndarray:
    """``[F]`` interpolated drift angle of every (frame, grasp) pair."""
    F = prob.fg_i.shape[0]
    if not prob.drift or prob.n_knot == 0:
        return np.zeros(F)
    Kx = np.concatenate([K, [0.0]])  # index -1 -> 0 (knot 0)
    kv = prob.knot_slots()
    a = prob.fg_alpha
    return (1 - a) * Kx[kv[:, 0]] + a * Kx[kv[:, 1]]


# ----------------------------------------------------------------------------------------------------------------
# residuals, cost, linearisation
# ----------------------------------------------------------------------------------------------------------------
def _to_object_frame(T: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points ``z`` ``[S, 3]`` in the frames of poses ``T`` ``[S, 4, 4]``: ``R^T (z - t)``, written out (an
    einsum over ``[S, 3, 3]`` is several times slower here)."""
    d = z - T[:, :3, 3]
    R = T[:, :3, :3]
    return R[:, 0, :] * d[:, 0:1] + R[:, 1, :] * d[:, 1:2] + R[:, 2, :] * d[:, 2:3]


def sighting_residuals(prob: Problem, st: State):
    """Object-frame residuals ``e`` ``[S, 3]`` and the per-sighting quantities the linearisation reuses.

    Without drift knots ``pp``, ``Ras`` and ``Ra`` are None (every ``R_a`` is the identity).
    """
    th = drift_at(prob, st.K)
    fgs = prob.s_fg
    Ti = st.T[prob.fg_i[fgs]]
    if not prob.drift or prob.n_knot == 0:
        # rigid grasps: R_a = I, q = p (the common case; no per-sighting rotations to build or apply)
        q = st.P[prob.s_var]
        pp = Ras = Ra = None
    else:
        u_fg = prob.axis[prob.fg_g]
        Ra = so3_exp(th[:, None] * u_fg)             # [F, 3, 3]
        c = prob.centroid[prob.fg_g[fgs]]           # [S, 3]
        pp = st.P[prob.s_var] - c                   # p'
        Ras = Ra[fgs]
        q = c + np.einsum("sij,sj->si", Ras, pp)
    e = q - _to_object_frame(Ti, prob.s_z)
    return e, q, pp, Ras, th, Ra


def robust_weights(u: np.ndarray, k: float | None, rejected: np.ndarray | None):
    """Huber weights and losses of whitened distances ``u`` (gtsam ``mEstimator.Huber``); rejected: 0, 0."""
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


def motion_residuals(prob: Problem, T: np.ndarray):
    """Constant-velocity prior residuals ``e`` ``[N-2, 6]``, information scale ``[N-2]``, and the increments."""
    N = T.shape[0]
    if N < 3:
        return np.zeros((0, 6)), np.zeros(0), None, None, None, None
    phi = se3_log(pose_between(T[:-1], T[1:]))  # [N-1, 6]
    dt = np.diff(prob.t)
    pa, pb = phi[:-1], phi[1:]
    da, db = dt[:-1], dt[1:]
    e = pb / db[:, None] - pa / da[:, None]
    lam = 3.0 / (da + db)  # information scale: Sigma = Qc (da + db) / 3
    return e, lam, pa, pb, da, db


def total_cost(prob: Problem, st: State, rejected) -> tuple[float, dict]:
    e, *_ = sighting_residuals(prob, st)
    u = np.linalg.norm(e, axis=1) / prob.sigma
    _, rho = robust_weights(u, prob.robust_k, rejected)
    c_s = float(rho.sum())
    em, lam, *_ = motion_residuals(prob, st.T)
    c_m = float(0.5 * np.sum(lam[:, None] * em * em / prob.accel_psd)) if em.size else 0.0
    c_d = drift_cost(prob, st.K)
    return c_s + c_m + c_d, {"sightings": c_s, "motion": c_m, "drift": c_d}


def drift_pairs(prob: Problem):
    """Consecutive knot pairs ``(var_a or -1, var_b, a, var_w)`` of every grasp: ``theta_b = a theta_a + w``.

    Ornstein-Uhlenbeck (``prob.drift_tau`` set): the exact discretisation ``a = exp(-dt / tau)``,
    ``var_w = s^2 (1 - a^2)`` with ``s = prob.drift_sigma`` the stationary standard deviation [rad];
    random walk (``drift_tau`` None): ``a = 1``, ``var_w = drift_sigma^2 dt`` (``drift_sigma`` in rad/sqrt(s)).
    Knot 0 (``var_a = -1``) is 0.
    """
    out = []
    if not prob.drift:
        return out
    tau = getattr(prob, "drift_tau", None)
    for g in range(prob.n_grasps):
        kv, kt = prob.knot_var[g], prob.knot_t[g]
        for k in range(len(kv) - 1):
            dt = kt[k + 1] - kt[k]
            if tau is None:
                out.append((kv[k], kv[k + 1], 1.0, prob.drift_sigma**2 * dt))
            else:
                a = float(np.exp(-dt / tau))
                out.append((kv[k], kv[k + 1], a, prob.drift_sigma**2 * (1.0 - a * a)))
    return out


def drift_cost(prob: Problem, K: np.ndarray) -> float:
    c = 0.0
    for va, vb, a, var in drift_pairs(prob):
        r = K[vb] - (a * K[va] if va >= 0 else 0.0)
        c += 0.5 * float(r * r / var)
    return c


@dataclasses.dataclass
class Linear:
    """The Gauss-Newton normal equations ``H delta = -g`` in blocks."""

    D: np.ndarray    # [N, 6, 6] frame diagonal blocks
    O1: np.ndarray   # [N-1, 6, 6] H[i, i+1]
    O2: np.ndarray   # [N-2, 6, 6] H[i, i+2]
    gf: np.ndarray   # [N, 6]
    B: np.ndarray    # [F, 6, NCOL] frame-global coupling of each (frame, grasp) pair
    Bcols: np.ndarray  # [F, NCOL]
    Hyy: sp.csr_matrix  # [M, M]
    gy: np.ndarray   # [M]
    cost: float


def _motion_terms(prob: Problem, T: np.ndarray):
    """The constant-velocity prior's normal-equation terms: frame blocks ``D`` ``[N, 6, 6]``, gradient
    ``[N, 6]``, off-diagonal blocks ``O1`` ``[N-1, 6, 6]`` (``H[i, i+1]``), ``O2`` ``[N-2, 6, 6]``, and cost."""
    N = prob.N
    D = np.zeros((N, 6, 6))
    gf = np.zeros((N, 6))
    O1 = np.zeros((max(N - 1, 0), 6, 6))
    O2 = np.zeros((max(N - 2, 0), 6, 6))
    cost = 0.0
    em, lam, pa, pb, da, db = motion_residuals(prob, T)
    if em.shape[0]:
        Lam = lam[:, None] / prob.accel_psd[None, :]          # [N-2, 6] diagonal information
        cost = 0.5 * float(np.sum(Lam * em * em))
        # Jr^-1(+-phi) of every increment once: pa = phi[:-1], pb = phi[1:]
        Jpos, Jneg = se3_right_jacobian_inv_pm(np.concatenate([pa, pb[-1:]], axis=0))
        Jm = Jneg[:-1] / da[:, None, None]
        Jp = Jpos[1:] / db[:, None, None]
        J0 = -Jneg[1:] / db[:, None, None] - Jpos[:-1] / da[:, None, None]
        Js = (Jm, J0, Jp)
        n = em.shape[0]
        for r_ in range(3):
            gf[r_:r_ + n] += np.einsum("nji,nj->ni", Js[r_], Lam * em)
            LJr = Lam[:, :, None] * Js[r_]
            for c_ in range(r_, 3):
                blkm = np.swapaxes(LJr, 1, 2) @ Js[c_]
                if c_ == r_:
                    D[r_:r_ + n] += blkm
                elif c_ - r_ == 1:
                    O1[r_:r_ + n] += blkm
                else:
                    O2[r_:r_ + n] += blkm
    return D, gf, O1, O2, cost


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


def _pair_summer(starts: np.ndarray, ends: np.ndarray):
    """A function summing per-sighting arrays ``[S, ...]`` per (frame, grasp) pair ``-> [F, ...]``; pair ``f``'s
    sightings are ``starts[f]:ends[f]`` (sorted by pair; empty pairs give 0)."""
    F = starts.shape[0]
    nonempty = ends > starts

    def fgsum(x):
        out = np.zeros((F,) + x.shape[1:])
        if x.shape[0]:
            out[nonempty] = np.add.reduceat(x, starts[nonempty], axis=0)
        return out

    return fgsum


def _pair_blocks(ws: np.ndarray, q: np.ndarray, e: np.ndarray, fgsum):
    """Frame blocks ``[F, 6, 6]`` and gradients ``[F, 6]`` of each pair's sightings (``J_xi = [-[q]x, I]``,
    weights ``ws``, object-frame residuals ``e``), and ``ws q``."""
    wq = ws[:, None] * q
    Sw = fgsum(ws)
    Swq = fgsum(wq)
    Swqq = fgsum(wq[:, :, None] * q[:, None, :])
    Swqxe = fgsum(ws[:, None] * np.cross(q, e))
    Swe = fgsum(ws[:, None] * e)
    Dfg = np.zeros((Sw.shape[0], 6, 6))
    tr = np.trace(Swqq, axis1=1, axis2=2)
    Dfg[:, :3, :3] = tr[:, None, None] * np.eye(3) - Swqq
    Hq = hat(Swq)
    Dfg[:, :3, 3:] = Hq
    Dfg[:, 3:, :3] = -Hq
    Dfg[:, 3:, 3:] = Sw[:, None, None] * np.eye(3)
    return Dfg, np.concatenate([Swqxe, Swe], axis=1), wq


def _frame_sums(prob: Problem, Dfg: np.ndarray, gfg: np.ndarray):
    """The pairs' blocks summed per frame: ``D`` ``[N, 6, 6]``, ``gf`` ``[N, 6]``."""
    N = prob.N
    D = np.zeros((N, 6, 6))
    gf = np.zeros((N, 6))
    fr_u, fr_start = prob.frame_runs()
    if fr_u.size:
        D[fr_u] = np.add.reduceat(Dfg, fr_start, axis=0)
        gf[fr_u] = np.add.reduceat(gfg, fr_start, axis=0)
    return D, gf


def _sighting_terms_general(prob: Problem, st: State, rejected):
    """The sightings' (and drift knots') normal-equation terms, any model: ``D, gf, B, gy, rows, colz, vals,
    cost`` (frame blocks, frame gradient, frame-global coupling, global gradient, the global-global entries as
    COO lists)."""
    N, M, F = prob.N, prob.M, prob.fg_i.shape[0]
    sig2 = prob.sigma**2
    e, q, pp, Ras, a, Ra = sighting_residuals(prob, st)
    u = np.linalg.norm(e, axis=1) / prob.sigma
    w, rho = robust_weights(u, prob.robust_k, rejected)
    ws = w / sig2
    cost = float(rho.sum())
    fgs = prob.s_fg
    fgsum = _pair_summer(prob.fg_start[:-1], prob.fg_start[1:])

    # --- frame blocks from the sightings (eq: J_xi = [-[q]x, I]) ---------------------------------------------
    Dfg, gfg, wq = _pair_blocks(ws, q, e, fgsum)
    D, gf = _frame_sums(prob, Dfg, gfg)

    # --- frame-global coupling ---------------------------------------------------------------------------------
    B = np.zeros((F, 6, NCOL))
    Bv = B[:, :, :24].reshape(F, 6, 8, 3)                       # a view of B's diode columns
    # [q]x R_a and R_a, weighted, written into each sighting's (pair, diode) slot in one scatter
    Bv[fgs, 3:, prob.s_slot, :] = Ras * ws[:, None, None]
    Bv[fgs, :3, prob.s_slot, :] = (hat(q) @ Ras) * ws[:, None, None]
    Rte = np.einsum("sji,sj->si", Ras, e)          # R_a^T e
    gy = np.zeros(M)
    nvar = prob.n_shape
    wsum_var = np.bincount(prob.s_var, weights=ws, minlength=nvar)
    for c in range(3):
        gy[3 * np.arange(nvar) + c] = np.bincount(prob.s_var, weights=ws * Rte[:, c], minlength=nvar)
    idx = 3 * np.arange(nvar)
    rows = [np.repeat(idx, 3) + np.tile(np.arange(3), nvar)]
    colz = [rows[0].copy()]
    vals = [np.repeat(wsum_var, 3)]

    if prob.drift and prob.n_knot:
        # J_theta = R_a (u x p'): the drift angle moves the diode about the pivot axis
        ux = np.cross(prob.axis[prob.fg_g[fgs]], pp)              # u x p'   [S, 3]
        jt = np.einsum("sij,sj->si", Ras, ux)                     # [S, 3]
        Cth = np.concatenate([fgsum(ws[:, None] * np.cross(q, jt)), fgsum(ws[:, None] * jt)], axis=1)  # [F, 6]
        al = prob.fg_alpha
        B[:, :, 24] = (1 - al)[:, None] * Cth
        B[:, :, 25] = al[:, None] * Cth
        kv = prob.knot_slots()
        beta = np.stack([1 - al, al], axis=1)                     # [F, 2]
        tt = fgsum(ws * np.sum(jt * jt, axis=1))                  # [F] J_theta^T J_theta
        gt = fgsum(ws * np.sum(jt * e, axis=1))                   # [F]
        off = 3 * nvar
        nk = prob.n_knot
        # knot gradient and knot-knot blocks, aggregated per pair of knots
        for j in range(2):
            ok = kv[:, j] >= 0
            gy[off:] += np.bincount(kv[ok, j], weights=beta[ok, j] * gt[ok], minlength=nk)
            for l in range(2):
                ok2 = ok & (kv[:, l] >= 0)
                key = kv[ok2, j] * nk + kv[ok2, l]
                agg = np.bincount(key, weights=beta[ok2, j] * beta[ok2, l] * tt[ok2], minlength=nk * nk)
                nz = np.flatnonzero(agg)
                rows.append(off + nz // nk)
                colz.append(off + nz % nk)
                vals.append(agg[nz])
        # shape-knot blocks: J_p^T J_theta = u x p' per sighting, summed per (variable, knot)
        skv = kv[fgs]
        sb = beta[fgs]
        for j in range(2):
            ok = skv[:, j] >= 0
            key = prob.s_var[ok] * nk + skv[ok, j]
            for c in range(3):
                agg = np.bincount(key, weights=ws[ok] * sb[ok, j] * ux[ok, c], minlength=nvar * nk)
                nz = np.flatnonzero(agg)
                r_ = 3 * (nz // nk) + c
                c_ = off + nz % nk
                rows += [r_, c_]
                colz += [c_, r_]
                vals += [agg[nz], agg[nz]]
        # drift prior: theta_b - a theta_a ~ N(0, var_w) (AR(1) between knots, or a random walk)
        dp = drift_pairs(prob)
        if dp:
            va = np.array([x[0] for x in dp], dtype=np.int64)
            vb = np.array([x[1] for x in dp], dtype=np.int64)
            ac = np.array([x[2] for x in dp])
            L = 1.0 / np.array([x[3] for x in dp])
            has = va >= 0
            r = st.K[vb] - np.where(has, ac * st.K[np.maximum(va, 0)], 0.0)
            cost += 0.5 * float(np.sum(L * r * r))
            np.add.at(gy, off + vb, L * r)
            rows.append(off + vb)
            colz.append(off + vb)
            vals.append(L)
            h = np.flatnonzero(has)
            np.add.at(gy, off + va[h], -ac[h] * L[h] * r[h])
            rows += [off + va[h], off + va[h], off + vb[h]]
            colz += [off + va[h], off + vb[h], off + va[h]]
            vals += [ac[h] ** 2 * L[h], -ac[h] * L[h], -ac[h] * L[h]]

    return D, gf, B, gy, rows, colz, vals, cost


def _rigid_part(prob: Problem, st: State, rejected, f_lo: int, f_hi: int, B: np.ndarray):
    """Rigid grasps: the terms of the pairs ``f_lo:f_hi`` and their sightings; writes those pairs' rows of
    ``B``. Returns the pairs' frame blocks ``[n, 6, 6]`` and gradients ``[n, 6]``, the cost, and per shape
    variable the weight sum ``[n_shape]`` and gradient ``[n_shape, 3]``."""
    s_lo, s_hi = int(prob.fg_start[f_lo]), int(prob.fg_start[f_hi])
    Fp = f_hi - f_lo
    nvar = prob.n_shape
    sl = slice(s_lo, s_hi)
    fgs = prob.s_fg[sl] - f_lo
    svar = prob.s_var[sl]
    Ti = st.T[prob.fg_i[prob.s_fg[sl]]]
    q = st.P[svar]
    e = q - _to_object_frame(Ti, prob.s_z[sl])
    u = np.linalg.norm(e, axis=1) / prob.sigma
    w, rho = robust_weights(u, prob.robust_k, None if rejected is None else rejected[sl])
    ws = w / prob.sigma**2
    cost = float(rho.sum())
    fgsum = _pair_summer(prob.fg_start[f_lo:f_hi] - s_lo, prob.fg_start[f_lo + 1:f_hi + 1] - s_lo)
    Dfg, gfg, wq = _pair_blocks(ws, q, e, fgsum)
    # B: the block of a sighting is w [[q]x; I]; each (pair, diode) slot has at most one sighting, so gather
    # w and w q per slot and write B's entries plainly
    Bv = B[f_lo:f_hi, :, :24].reshape(Fp, 6, 8, 3)              # a view of these pairs' diode columns
    slot = fgs * 8 + prob.s_slot[sl]
    Wd = np.zeros(Fp * 8)
    Wd[slot] = ws
    Qd = np.zeros((Fp * 8, 3))
    Qd[slot] = wq
    Wd = Wd.reshape(Fp, 8)
    Qd = Qd.reshape(Fp, 8, 3)
    Bv[:, 0, :, 1], Bv[:, 0, :, 2] = -Qd[..., 2], Qd[..., 1]
    Bv[:, 1, :, 0], Bv[:, 1, :, 2] = Qd[..., 2], -Qd[..., 0]
    Bv[:, 2, :, 0], Bv[:, 2, :, 1] = -Qd[..., 1], Qd[..., 0]
    Bv[:, 3, :, 0] = Bv[:, 4, :, 1] = Bv[:, 5, :, 2] = Wd
    wsum_var = np.bincount(svar, weights=ws, minlength=nvar)
    gv = np.stack([np.bincount(svar, weights=ws * e[:, c], minlength=nvar) for c in range(3)], axis=1)
    return Dfg, gfg, cost, wsum_var, gv


def _sighting_terms_rigid(prob: Problem, st: State, rejected):
    """:func:`_sighting_terms_general` for rigid grasps (no drift knots), the pairs in two threads."""
    N, M, F = prob.N, prob.M, prob.fg_i.shape[0]
    B = np.zeros((F, 6, NCOL))
    cuts = [0, F] if _THREADS < 2 or F < 4000 else [0, F // 2, F]
    ranges = list(zip(cuts[:-1], cuts[1:]))
    futures = [_pool().submit(_rigid_part, prob, st, rejected, lo, hi, B) for lo, hi in ranges[1:]]
    parts = [_rigid_part(prob, st, rejected, *ranges[0], B)] + [f.result() for f in futures]
    Dfg = np.concatenate([x[0] for x in parts]) if len(parts) > 1 else parts[0][0]
    gfg = np.concatenate([x[1] for x in parts]) if len(parts) > 1 else parts[0][1]
    cost = float(sum(x[2] for x in parts))
    wsum_var = sum(x[3] for x in parts)
    gv = sum(x[4] for x in parts)
    D, gf = _frame_sums(prob, Dfg, gfg)
    nvar = prob.n_shape
    gy = np.zeros(M)
    gy[:3 * nvar] = gv.ravel()
    idx = 3 * np.arange(nvar)
    rows = [np.repeat(idx, 3) + np.tile(np.arange(3), nvar)]
    colz = [rows[0].copy()]
    vals = [np.repeat(wsum_var, 3)]
    return D, gf, B, gy, rows, colz, vals, cost


def linearize(prob: Problem, st: State, rejected, cols: np.ndarray) -> Linear:
    N, M, F = prob.N, prob.M, prob.fg_i.shape[0]
    # the motion prior's terms do not depend on the sightings: a second thread computes them meanwhile
    motion = _pool().submit(_motion_terms, prob, st.T) if _THREADS > 1 and N > 1000 else None
    if prob.drift and prob.n_knot:
        D, gf, B, gy, rows, colz, vals, cost = _sighting_terms_general(prob, st, rejected)
    else:
        D, gf, B, gy, rows, colz, vals, cost = _sighting_terms_rigid(prob, st, rejected)

    # --- motion prior (constant velocity, 3-frame factors), computed beside the sightings' terms ------------
    Dm, gm, O1, O2, cost_m = motion.result() if motion is not None else _motion_terms(prob, st.T)
    D += Dm
    gf += gm
    cost += cost_m

    # --- gauge: frame 0 fixed ---------------------------------------------------------------------------------
    D[0] = np.eye(6)
    gf[0] = 0.0
    if N > 1:
        O1[0] = 0.0
    if N > 2:
        O2[0] = 0.0
    B[prob.fg_i == 0] = 0.0

    if rows:
        Hyy = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(colz))), shape=(M, M))
    else:
        Hyy = sp.csr_matrix((M, M))
    return Linear(D=D, O1=O1, O2=O2, gf=gf, B=B, Bcols=cols, Hyy=Hyy, gy=gy, cost=cost)


# the structured linear solve
# ----------------------------------------------------------------------------------------------------------------
# H = [[A, C], [C^T, H_RR]] with A the interior frames of all pieces (block diagonal over pieces, each piece
# pentadiagonal in 6x6 blocks) and R the separator frames and every global unknown. Each piece is factored
# A_p = L_p L_p^T by a block Cholesky along its frames; all pieces of a batch at once (numpy stacks over the
# pieces, one Python step per frame position), so there is no Python loop per piece or per frame of the
# recording. With Y_p = L_p^-1 [C_p | g_p] the Schur complement is S = H_RR - sum_p Y_C^T Y_C and its gradient
# g_R - sum_p Y_C^T Y_g (forward solves and one symmetric product: no backward solve with many right-hand
# sides); S is sparse (SuperLU). The interior step follows from one forward and one backward solve per piece.
#: threads for the independent batches of the structured solve (DUALGRASP_THREADS; default: up to 2 of the
#: machine's cores)
_THREADS = max(1, int(os.environ.get("DUALGRASP_THREADS", min(2, os.cpu_count() or 1))))
BATCH_FRAMES = 12000  # frames (pieces x longest piece) eliminated per batch: bounds the memory of Y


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
    pf = np.repeat(fgp[fsel], NCOL)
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
    loc_all = loc_all.reshape(-1, NCOL)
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
        lc = loc_all[rows]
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
        prob._plan = plan
    return plan


def _T(x):
    return np.swapaxes(x, -1, -2)


@dataclasses.dataclass
class PieceFactor:
    """Block Cholesky factor of one batch: ``L[j,j]^-1``, ``L[j,j-1]``, ``L[j,j-2]``, each ``[P, m, 6, 6]``."""

    Li: np.ndarray
    L1: np.ndarray
    L2: np.ndarray


def _piece_blocks(lin: "Linear", bt: PieceBatch):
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


def _factor_batch(prob: Problem, lin: "Linear", bt: PieceBatch) -> PieceFactor:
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


def _coupling(lin: "Linear", bt: PieceBatch, with_g: bool = True):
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


def _full_coupling(lin: "Linear", bt: PieceBatch):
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
    lu: object                 # SuperLU of the reduced system
    n_red: int
    plan: Plan
    factors: list              # per batch: PieceFactor


def solve_step(prob: Problem, lin: "Linear", keep: bool = False):
    """Gauss-Newton step ``(dxi [N, 6], dy [M])`` solving ``H delta = -g``; and the factorisation.

    ``keep`` is accepted for compatibility: the piece factors are always kept (``[N, 3, 6, 6]``, small).
    """
    N, M = prob.N, prob.M
    plan = _plan(prob, lin.Bcols)
    sep_frames, red_index, nS, n_red = plan.sep_frames, plan.red_index, plan.nS, plan.n_red
    six = np.arange(6)
    rows, colz, vals = [], [], []
    g_red = np.zeros(n_red)
    g_red[:nS] = lin.gf[sep_frames].ravel()
    g_red[nS:] = lin.gy

    def add_blocks(r0, c0, V):
        """Dense blocks ``V`` ``[n, a, b]`` at rows ``r0 [n, a]`` and columns ``c0 [n, b]``."""
        n, a_, b_ = V.shape
        rows.append(np.broadcast_to(r0[:, :, None], (n, a_, b_)).ravel())
        colz.append(np.broadcast_to(c0[:, None, :], (n, a_, b_)).ravel())
        vals.append(V.ravel())

    rs = red_index[sep_frames][:, None] + six
    add_blocks(rs, rs, lin.D[sep_frames])
    for o, O in ((1, lin.O1), (2, lin.O2)):
        s = sep_frames[sep_frames + o < N]
        s = s[prob.sep[s + o]]
        if s.size:
            r_ = red_index[s][:, None] + six
            c_ = red_index[s + o][:, None] + six
            add_blocks(r_, c_, O[s])
            add_blocks(c_, r_, _T(O[s]))
    fs = plan.fg_sep
    if fs.size:
        bc = lin.Bcols[fs]
        okc = bc >= 0
        r_ = red_index[prob.fg_i[fs]][:, None] + six          # [n, 6]
        c_ = np.where(okc, nS + bc, 0)                         # [n, 26]
        V = np.where(okc[:, None, :], lin.B[fs], 0.0)
        add_blocks(r_, c_, V)
        add_blocks(c_, r_, _T(V))
    Hyy = lin.Hyy.tocoo()
    rows.append(Hyy.row + nS)
    colz.append(Hyy.col + nS)
    vals.append(Hyy.data)

    def eliminate(bt):
        """Factor one batch of pieces and its Schur-complement contributions (independent of the others)."""
        fac = _factor_batch(prob, lin, bt)
        Rd, Rr = _coupling(lin, bt)
        Y = _forward(fac, Rd)
        Yright = _forward_right(fac, bt, Rr)
        P, m = bt.fr.shape
        nc = bt.nc
        Yf = Y.reshape(P, 6 * m, nc + 1)
        SS = np.empty((P, nc + 1, nc + 1))
        for q in range(P):
            U = dsyrk(1.0, Yf[q].T)                             # Y^T Y (upper triangle), no copy of Y
            SS[q] = U + np.triu(U, 1).T
        q = np.arange(P)
        pos = np.stack([np.maximum(bt.n - 2, 0), bt.n - 1], axis=1)   # [P, 2]
        Yd_at = Y[q[:, None], pos]                              # [P, 2, 6, nc + 1]
        Xrd = np.einsum("pjki,pjkl->pil", Yright, Yd_at)        # [P, 12, nc + 1]
        Xrr = np.einsum("pjki,pjkl->pil", Yright, Yright)       # [P, 12, 12]
        return fac, SS, Xrd, Xrr

    # the batches are independent: two threads (numpy and BLAS release the GIL in the heavy parts)
    if len(plan.batches) > 1 and _THREADS > 1:
        results = list(_pool().map(eliminate, plan.batches))
    else:
        results = [eliminate(bt) for bt in plan.batches]
    factors = []
    for bt, (fac, SS, Xrd, Xrr) in zip(plan.batches, results):
        factors.append(fac)
        nc = bt.nc
        okc = bt.idx >= 0
        ci = np.where(okc, bt.idx, 0)
        V = np.where(okc[:, :, None] & okc[:, None, :], -SS[:, :nc, :nc], 0.0)
        add_blocks(ci, ci, V)
        Vrd = np.where(okc[:, None, :], -Xrd[:, :, :nc], 0.0)
        add_blocks(bt.idx_r, ci, Vrd)
        add_blocks(ci, bt.idx_r, _T(Vrd))
        add_blocks(bt.idx_r, bt.idx_r, -Xrr)
        np.add.at(g_red, ci[okc], -SS[:, :nc, nc][okc])
        np.add.at(g_red, bt.idx_r.ravel(), -Xrd[:, :, nc].ravel())
    del results

    S = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(colz))), shape=(n_red, n_red))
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
    dxi = np.zeros((N, 6))
    dxi[sep_frames] = d_red[:nS].reshape(-1, 6)
    dy = d_red[nS:]
    # interior frames: A dx_I = -(g_I + H_IR d_R)
    v = lin.gf + _offpiece_product(prob, lin, dxi, dy)
    for bt, fac in zip(plan.batches, factors):
        rhs = np.where(bt.valid[..., None], v[bt.fr], 0.0)[..., None]
        x = _backward(fac, _forward(fac, rhs))[..., 0]
        dxi[bt.fr[bt.valid]] = -x[bt.valid]
    fact = Factorization(red_index, lu, n_red, plan, factors)
    return dxi, dy, fact


def _offpiece_product(prob: Problem, lin: "Linear", dxi: np.ndarray, dy: np.ndarray) -> np.ndarray:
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


def apply_step(prob: Problem, st: State, dxi: np.ndarray, dy: np.ndarray, scale: float = 1.0) -> State:
    T = st.T @ se3_exp(scale * dxi)
    T[0] = st.T[0]
    P = st.P + scale * dy[:3 * prob.n_shape].reshape(-1, 3)
    K = st.K + scale * dy[3 * prob.n_shape:]
    return State(T, P, K)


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
    """Joint marginal covariances ``(S^-1)[g, g]`` of several groups of reduced dofs, in few solves."""
    out = [None] * len(groups)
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


def interior_frame_covariances(prob: Problem, fact: Factorization, nS: int, lin: "Linear") -> np.ndarray:
    """``[N, 6, 6]`` marginal covariance of every frame.

    Separator frames from the reduced system; interior frames ``Sigma_jj = (A^-1)_jj + X_j Sigma_RR X_j^T``
    with ``X = A^-1 C``, where the diagonal blocks of ``A^-1`` come from the block Takahashi recursion on the
    piece factors (``Sigma = L^-T L^-1``: O(n) per piece rather than O(n^2)).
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
    """Diagonal blocks ``[P, m, 6, 6]`` of ``A^-1 = L^-T L^-1`` (block Takahashi recursion, bandwidth 2)."""
    Li, L1, L2 = fac.Li, fac.L1, fac.L2
    P, m = Li.shape[:2]
    out = np.zeros((P, m, 6, 6))
    Z = np.zeros((P, 6, 6))
    S11 = S22 = S12 = Z        # Sigma[j+1, j+1], Sigma[j+2, j+2], Sigma[j+1, j+2]
    for j in range(m - 1, -1, -1):
        l1 = L1[:, j + 1] if j + 1 < m else Z      # L[j+1, j]
        l2 = L2[:, j + 2] if j + 2 < m else Z      # L[j+2, j]
        LiT = _T(Li[:, j])
        s02 = -LiT @ (_T(l1) @ S12 + _T(l2) @ S22)            # Sigma[j, j+2]
        s01 = -LiT @ (_T(l1) @ S11 + _T(l2) @ _T(S12))        # Sigma[j, j+1]
        s00 = LiT @ (Li[:, j] - _T(l1) @ _T(s01) - _T(l2) @ _T(s02))
        out[:, j] = s00
        S22, S11, S12 = S11, s00, s01
    return out
