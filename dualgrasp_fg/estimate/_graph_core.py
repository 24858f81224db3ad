"""The graph estimator's machinery: the problem layout, the cost and the Gauss-Newton linearisation.

Private to :mod:`dualgrasp_fg.estimate.graph` (which documents the model); the live estimator uses the public
functions there. Layout of the unknowns:

- ``T[i]`` ``[N, 4, 4]``: ``world_T_object`` at held frame ``i`` (``i = 0`` is the gauge, fixed to I);
  perturbed on the right, ``T ⊕ xi = T Exp(xi)``, ``xi = (omega, v)``.
- ``P[j]`` ``[n_shape, 3]``: diode ``(g, d)`` of grasp ``g`` in the object frame at the grasp's start.
- ``K[j]`` ``[n_knot]``: the drift of a grasp's hand at a knot: the angle ``theta`` of a rotation about the
  grasp's pivot axis ``u_g`` through its centre ``c_g`` (object frame). Knot 0 of every grasp is 0.

A sighting ``z`` of diode ``(g, d)`` at frame ``i`` predicts ``T_i (c_g + Exp(theta_a u_g) (p - c_g))`` with
``theta_a`` the drift linearly interpolated between the frame's two knots.

Every factor's residual and Jacobian blocks come from :mod:`.factors` (one kernel per factor type); this module
assembles them into the normal equations' blocks. The normal equations are solved (:mod:`._graph_solve`) by a
two-level Schur complement: the frames between *separator* pairs
(where the set of holding hands changes, and every ``max_piece`` frames) form pieces whose matrices are
pentadiagonal in 6x6 blocks (the 3-frame motion prior); all pieces are factored together by a block Cholesky
along their frames (numpy stacks over pieces); what is left (separator frames and every global unknown) is a
small sparse system (SuperLU).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from ..geometry import hat, se3_exp
from ..layout import RIGID_ROLES
from . import factors as fx
from ._graph_retract import ride_points
from ._graph_solve import (  # noqa: F401  (the solve's public names, used as core.* by graph.py and the tests)
    _THREADS,
    BATCH_FRAMES,
    Factorization,
    PieceBatch,
    PieceFactor,
    Plan,
    _pool,
    interior_frame_covariances,
    make_plan,
    reduced_marginal,
    reduced_marginals,
    solve_step,
)

#: rigid diodes of a hand (all but the wrist): the diode slots of a (frame, grasp) pair
N_SLOTS = len(RIGID_ROLES)
#: local columns of a (frame, grasp) pair: its diodes' coordinates, then its two drift knots
NCOL = N_SLOTS * fx.POINT_DIM + fx.KNOTS_PER_SIGHTING * fx.KNOT_DIM
#: half bandwidth of the interior frames' matrices: the motion prior couples 3 consecutive poses
KD = fx.CV_POSES * fx.POSE_DIM - 1
#: sightings formed at a time where the whole set is not needed at once (:func:`sighting_errors`)
RESIDUAL_CHUNK = 200_000
#: (frame, grasp) pairs per part of the rigid linearisation (:func:`_sighting_terms_rigid`): bounds the
#: per-sighting temporaries of each part
PAIR_CHUNK = 40_000
#: motion-prior factors linearised at a time (:func:`_motion_terms`)
MOTION_CHUNK = 50_000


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
    # object markers: the last n_marker_sets point sets ("grasps" G - n_marker_sets .. G - 1) are the markers
    # fixed on the object, up to N_SLOTS each, over every held frame, no drift; grasp_hand 2 + set index
    n_marker_sets: int = 0
    marker_sigma: float | None = None  # their sighting noise [m]; None: sigma
    # each sighting's weight for the time-correlated errors (``_graph_errors.series_weights``); None: all 1
    s_weight: np.ndarray | None = None
    # the diodes' measured error figures (white, slow, tau, notes) the weights came from, for the error model
    diode_error: tuple | None = None

    @property
    def N(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_hand_grasps(self) -> int:
        """The timeline's grasps (the point sets before the object markers')."""
        return int(self.n_grasps - self.n_marker_sets)

    def is_marker(self) -> np.ndarray:
        """``[S]`` bool: the sightings of object markers (cached)."""
        cached = getattr(self, "_is_marker", None)
        if cached is None:
            cached = self.fg_g[self.s_fg] >= self.n_hand_grasps
            self._is_marker = cached
        return cached

    def sighting_sigma(self):
        """Each sighting's noise [m]: ``sigma`` (a float) when the markers share it or there are none, else an
        ``[S]`` array (the markers' ``marker_sigma``)."""
        if not self.n_marker_sets or self.marker_sigma is None or self.marker_sigma == self.sigma:
            return self.sigma
        return np.where(self.is_marker(), self.marker_sigma, self.sigma)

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
        """``[F, NCOL]`` global column of each local column of a (frame, grasp) pair (-1: none)."""
        F = self.fg_i.shape[0]
        cols = np.full((F, NCOL), -1, dtype=np.int64)
        sidx = self.shape_index[self.fg_g]  # [F, 8]
        base = np.where(sidx >= 0, 3 * sidx, -1)
        for d in range(N_SLOTS):
            for c in range(3):
                cols[:, 3 * d + c] = np.where(base[:, d] >= 0, base[:, d] + c, -1)
        kv = self.knot_slots()
        off = 3 * self.n_shape
        for j in range(fx.KNOTS_PER_SIGHTING):
            cols[:, 3 * N_SLOTS + j] = np.where(kv[:, j] >= 0, off + kv[:, j], -1)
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
# residuals and cost, from the factor kernels
# ----------------------------------------------------------------------------------------------------------------
def _hand_drift(prob: Problem, st: State) -> fx.HandDrift | None:
    """The drift rotation of every sighting (one ``Exp`` per (frame, grasp) pair), or None for rigid grasps."""
    if not prob.drift or prob.n_knot == 0:
        return None
    fgs = prob.s_fg
    Ra = fx.drift_rotation(drift_at(prob, st.K), prob.axis[prob.fg_g])       # [F, 3, 3]
    g = prob.fg_g[fgs]
    return fx.HandDrift(rotation=Ra[fgs], centre=prob.centroid[g], axis=prob.axis[g])


def sighting_residuals(prob: Problem, st: State, jacobians: bool = False):
    """Object-frame residuals ``e`` ``[S, 3]`` (m, not whitened) of every sighting and the kernel's blocks
    (:func:`.factors.sighting` with ``sigma = 1``: the batch folds ``1 / sigma^2`` into its IRLS weights)."""
    blocks = fx.sighting(st.T[prob.fg_i[prob.s_fg]], st.P[prob.s_var], prob.s_z, 1.0,
                         drift=_hand_drift(prob, st), jacobians=jacobians)
    return blocks.e, blocks


def sighting_errors(prob: Problem, st: State) -> np.ndarray:
    """The residuals ``e`` ``[S, 3]`` of :func:`sighting_residuals` alone, formed :data:`RESIDUAL_CHUNK` sightings
    at a time: the kernel's temporaries (each sighting's pose gathered, 128 bytes, and its intermediates) then stay
    small whatever the recording's length. The same numbers (each residual is its own sighting's)."""
    S = prob.s_fg.shape[0]
    if S <= RESIDUAL_CHUNK:
        return sighting_residuals(prob, st)[0]
    out = np.empty((S, 3))
    Ra = None
    if prob.drift and prob.n_knot:
        Ra = fx.drift_rotation(drift_at(prob, st.K), prob.axis[prob.fg_g])       # [F, 3, 3]
    for lo in range(0, S, RESIDUAL_CHUNK):
        sl = slice(lo, min(S, lo + RESIDUAL_CHUNK))
        fgs = prob.s_fg[sl]
        drift = None
        if Ra is not None:
            g = prob.fg_g[fgs]
            drift = fx.HandDrift(rotation=Ra[fgs], centre=prob.centroid[g], axis=prob.axis[g])
        out[sl] = fx.sighting(st.T[prob.fg_i[fgs]], st.P[prob.s_var[sl]], prob.s_z[sl], 1.0, drift=drift,
                              jacobians=False).e
    return out


def motion_residuals(prob: Problem, T: np.ndarray, jacobians: bool = False) -> fx.ConstantVelocityBlocks:
    """The constant-velocity prior of the whole chain of held frames (:func:`.factors.constant_velocity`),
    whitened: ``r`` ``[N-2, 6]`` and, with ``jacobians``, its three ``[N-2, 6, 6]`` blocks."""
    return fx.constant_velocity(T, np.diff(prob.t), prob.accel_psd, jacobians=jacobians)


def total_cost(prob: Problem, st: State, rejected) -> tuple[float, dict]:
    c_s = _irls(prob, sighting_errors(prob, st), rejected)[1]
    r = motion_residuals(prob, st.T).r
    c_m = float(0.5 * np.sum(r * r)) if r.size else 0.0
    c_d = drift_cost(prob, st.K)
    return c_s + c_m + c_d, {"sightings": c_s, "motion": c_m, "drift": c_d}


def drift_pairs(prob: Problem):
    """Consecutive knot pairs ``(var_a or -1, var_b, a, var_w)`` of every grasp: ``theta_b = a theta_a + w``.

    ``a``, ``var_w`` from :func:`.factors.drift_prior_coefficients`: Ornstein-Uhlenbeck when ``prob.drift_tau``
    is set (``prob.drift_sigma`` the stationary standard deviation, rad), else the random walk
    (``drift_sigma`` in rad/sqrt(s)). Knot 0 (``var_a = -1``) is 0. The object markers' sets have no drift.
    """
    out: list[tuple[int, int, float, float]] = []
    if not prob.drift:
        return out
    tau = getattr(prob, "drift_tau", None)
    for g in range(prob.n_grasps - getattr(prob, "n_marker_sets", 0)):   # (a duck-typed problem may have none)
        kv, kt = prob.knot_var[g], prob.knot_t[g]
        for k in range(len(kv) - 1):
            a, var = fx.drift_prior_coefficients(kt[k + 1] - kt[k], prob.drift_sigma, tau)
            out.append((kv[k], kv[k + 1], a, var))
    return out


def _drift_prior_blocks(prob: Problem, K: np.ndarray):
    """The drift prior of every knot pair (:func:`.factors.drift_prior`) and the pairs' knots and ``a``."""
    dp = drift_pairs(prob)
    va = np.array([x[0] for x in dp], dtype=np.int64)
    vb = np.array([x[1] for x in dp], dtype=np.int64)
    ac = np.array([x[2] for x in dp])
    var = np.array([x[3] for x in dp])
    th_a = np.where(va >= 0, K[np.maximum(va, 0)] if K.size else 0.0, 0.0)
    return fx.drift_prior(th_a, K[vb] if K.size else np.zeros(0), ac, var), va, vb


def drift_cost(prob: Problem, K: np.ndarray) -> float:
    if not prob.drift or not drift_pairs(prob):
        return 0.0
    blk, _, _ = _drift_prior_blocks(prob, K)
    return 0.5 * float(np.sum(blk.r * blk.r))


# ----------------------------------------------------------------------------------------------------------------
# the linearisation: the kernels' blocks assembled into the normal equations
# ----------------------------------------------------------------------------------------------------------------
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
    ``[N, 6]``, off-diagonal blocks ``O1`` ``[N-1, 6, 6]`` (``H[i, i+1]``), ``O2`` ``[N-2, 6, 6]``, and cost.

    The factors are taken :data:`MOTION_CHUNK` at a time (each factor's blocks are its own; the kernel's
    Jacobians and their products for the whole chain would be several ``[N, 6, 6]`` arrays at once)."""
    N = prob.N
    D = np.zeros((N, 6, 6))
    gf = np.zeros((N, 6))
    O1 = np.zeros((max(N - 1, 0), 6, 6))
    O2 = np.zeros((max(N - 2, 0), 6, 6))
    cost = 0.0
    if N < fx.CV_POSES:
        return D, gf, O1, O2, cost
    dt = np.diff(prob.t)
    n_all = N - 2
    for lo in range(0, n_all, MOTION_CHUNK):
        hi = min(n_all, lo + MOTION_CHUNK)      # factors lo..hi-1 on poses lo..hi+1
        cv = fx.constant_velocity(T[lo:hi + 2], dt[lo:hi + 1], prob.accel_psd, jacobians=True)
        r, Js = cv.r, cv.J
        assert Js is not None
        cost += 0.5 * float(np.sum(r * r))
        n = r.shape[0]
        for r_ in range(3):
            gf[lo + r_:lo + r_ + n] += np.einsum("nji,nj->ni", Js[r_], r)
            JrT = np.swapaxes(Js[r_], 1, 2)
            for c_ in range(r_, 3):
                blkm = JrT @ Js[c_]
                if c_ == r_:
                    D[lo + r_:lo + r_ + n] += blkm
                elif c_ - r_ == 1:
                    O1[lo + r_:lo + r_ + n] += blkm
                else:
                    O2[lo + r_:lo + r_ + n] += blkm
        del cv, r, Js
    return D, gf, O1, O2, cost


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
    """Frame blocks ``[F, 6, 6]`` and gradients ``[F, 6]`` of each pair's sightings, ``sum ws J^T J`` and
    ``sum ws J^T e`` for the kernel's pose Jacobian ``J = [-[q]x, I]`` (lever arms ``q``, residuals ``e``,
    weights ``ws``: IRLS weight over ``sigma^2``) in closed form; and ``ws q``."""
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


class _Entries:
    """The global-global entries of ``H`` as COO lists."""

    def __init__(self, nvar: int, wsum_var: np.ndarray) -> None:
        # the diodes' diagonal blocks: sum w / sigma^2 I per shape variable (J_p = R_a, R_a^T R_a = I)
        idx = 3 * np.arange(nvar)
        self.rows: list[np.ndarray] = [np.repeat(idx, 3) + np.tile(np.arange(3), nvar)]
        self.cols: list[np.ndarray] = [self.rows[0].copy()]
        self.vals: list[np.ndarray] = [np.repeat(wsum_var, 3)]

    def add(self, r: np.ndarray, c: np.ndarray, v: np.ndarray, symmetric: bool = False) -> None:
        self.rows.append(r)
        self.cols.append(c)
        self.vals.append(v)
        if symmetric:
            self.rows.append(c)
            self.cols.append(r)
            self.vals.append(v)

    def matrix(self, M: int) -> sp.csr_matrix:
        return sp.csr_matrix((np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
                             shape=(M, M))


def _irls(prob: Problem, e: np.ndarray, rejected, sl: slice | np.ndarray = slice(None)):
    """Per-sighting weights ``w / sigma^2`` and the robust cost of object-frame residuals ``e`` (m) of the
    sightings ``sl`` (each with its own noise, :meth:`Problem.sighting_sigma`; with each sighting's
    ``Problem.s_weight``, :func:`.factors.weighted_huber`)."""
    sig = prob.sighting_sigma()
    sig = sig if np.ndim(sig) == 0 else sig[sl]
    u = np.linalg.norm(e, axis=1) / sig
    w, rho = fx.weighted_huber(u, prob.robust_k, None if prob.s_weight is None else prob.s_weight[sl], rejected)
    return w / sig**2, float(rho.sum())


def _sighting_terms_general(prob: Problem, st: State, rejected):
    """The sightings' (and drift knots') normal-equation terms, any model: ``D, gf, B, gy, entries, cost``
    (frame blocks, frame gradient, frame-global coupling, global gradient, the global-global entries)."""
    M, F = prob.M, prob.fg_i.shape[0]
    e, blk = sighting_residuals(prob, st, jacobians=True)
    ws, cost = _irls(prob, e, rejected)
    fgs = prob.s_fg
    fgsum = _pair_summer(prob.fg_start[:-1], prob.fg_start[1:])
    q = blk.lever
    Ras = blk.point_jacobian()                                  # J_p = R_a (sigma = 1)
    Dfg, gfg, _ = _pair_blocks(ws, q, e, fgsum)
    D, gf = _frame_sums(prob, Dfg, gfg)
    # frame-global coupling J_xi^T J_p = [[q]x R_a; R_a], weighted, in each sighting's (pair, diode) slot
    B = np.zeros((F, 6, NCOL))
    Bv = B[:, :, :3 * N_SLOTS].reshape(F, 6, N_SLOTS, 3)        # a view of B's diode columns
    Bv[fgs, 3:, prob.s_slot, :] = Ras * ws[:, None, None]
    Bv[fgs, :3, prob.s_slot, :] = (hat(q) @ Ras) * ws[:, None, None]
    Rte = np.einsum("sji,sj->si", Ras, e)                       # J_p^T e
    gy = np.zeros(M)
    nvar = prob.n_shape
    for c in range(3):
        gy[3 * np.arange(nvar) + c] = np.bincount(prob.s_var, weights=ws * Rte[:, c], minlength=nvar)
    ent = _Entries(nvar, np.bincount(prob.s_var, weights=ws, minlength=nvar))
    if prob.drift and prob.n_knot and blk.jt is not None:
        _knot_terms(prob, blk, e, ws, fgsum, B, gy, ent)
        cost += _drift_prior_terms(prob, st.K, gy, ent)
    return D, gf, B, gy, ent, cost


def _knot_terms(prob: Problem, blk: fx.SightingBlocks, e, ws, fgsum, B, gy, ent: _Entries) -> None:
    """The drift knots' sighting terms: ``J_theta`` chained with the knots' interpolation weights
    ``(1 - alpha, alpha)`` into B's knot columns, the knot gradient, knot-knot and shape-knot entries."""
    fgs = prob.s_fg
    q, jt = blk.lever, blk.jt
    assert jt is not None
    Cth = np.concatenate([fgsum(ws[:, None] * np.cross(q, jt)), fgsum(ws[:, None] * jt)], axis=1)  # [F, 6]
    al = prob.fg_alpha
    beta = np.stack([1 - al, al], axis=1)                     # [F, 2]
    for j in range(fx.KNOTS_PER_SIGHTING):
        B[:, :, 3 * N_SLOTS + j] = beta[:, j, None] * Cth
    kv = prob.knot_slots()
    tt = fgsum(ws * np.sum(jt * jt, axis=1))                  # [F] J_theta^T J_theta
    gt = fgsum(ws * np.sum(jt * e, axis=1))                   # [F]
    off = 3 * prob.n_shape
    nk = prob.n_knot
    # knot gradient and knot-knot blocks, aggregated per pair of knots
    for j in range(2):
        ok = kv[:, j] >= 0
        gy[off:] += np.bincount(kv[ok, j], weights=beta[ok, j] * gt[ok], minlength=nk)
        for m_ in range(2):
            ok2 = ok & (kv[:, m_] >= 0)
            key = kv[ok2, j] * nk + kv[ok2, m_]
            agg = np.bincount(key, weights=beta[ok2, j] * beta[ok2, m_] * tt[ok2], minlength=nk * nk)
            nz = np.flatnonzero(agg)
            ent.add(off + nz // nk, off + nz % nk, agg[nz])
    # shape-knot blocks: J_p^T J_theta = R_a^T R_a (u x p') = u x p' per sighting, summed per (variable, knot)
    ux = np.einsum("sji,sj->si", blk.point_jacobian(), jt)
    skv = kv[fgs]
    sb = beta[fgs]
    nvar = prob.n_shape
    for j in range(2):
        ok = skv[:, j] >= 0
        key = prob.s_var[ok] * nk + skv[ok, j]
        for c in range(3):
            agg = np.bincount(key, weights=ws[ok] * sb[ok, j] * ux[ok, c], minlength=nvar * nk)
            nz = np.flatnonzero(agg)
            ent.add(3 * (nz // nk) + c, off + nz % nk, agg[nz], symmetric=True)


def _drift_prior_terms(prob: Problem, K: np.ndarray, gy: np.ndarray, ent: _Entries) -> float:
    """The drift prior's terms (:func:`.factors.drift_prior`) added to the knots' gradient and entries;
    returns its cost."""
    if not drift_pairs(prob):
        return 0.0
    blk, va, vb = _drift_prior_blocks(prob, K)
    off = 3 * prob.n_shape
    np.add.at(gy, off + vb, blk.jb * blk.r)
    ent.add(off + vb, off + vb, blk.jb * blk.jb)
    h = np.flatnonzero(va >= 0)
    np.add.at(gy, off + va[h], blk.ja[h] * blk.r[h])
    ent.add(off + va[h], off + va[h], blk.ja[h] ** 2)
    ent.add(off + va[h], off + vb[h], blk.ja[h] * blk.jb[h], symmetric=True)
    return 0.5 * float(np.sum(blk.r * blk.r))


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
    blk = fx.sighting(st.T[prob.fg_i[prob.s_fg[sl]]], st.P[svar], prob.s_z[sl], 1.0)
    e, q = blk.e, blk.lever
    ws, cost = _irls(prob, e, None if rejected is None else rejected[sl], sl)
    fgsum = _pair_summer(prob.fg_start[f_lo:f_hi] - s_lo, prob.fg_start[f_lo + 1:f_hi + 1] - s_lo)
    Dfg, gfg, wq = _pair_blocks(ws, q, e, fgsum)
    # B: J_xi^T J_p = [[q]x; I] (J_p = I), weighted; each (pair, diode) slot has at most one sighting, so gather
    # w and w q per slot and write B's entries plainly
    Bv = B[f_lo:f_hi, :, :3 * N_SLOTS].reshape(Fp, 6, N_SLOTS, 3)   # a view of these pairs' diode columns
    slot = fgs * N_SLOTS + prob.s_slot[sl]
    Wd = np.zeros(Fp * N_SLOTS)
    Wd[slot] = ws
    Qd = np.zeros((Fp * N_SLOTS, 3))
    Qd[slot] = wq
    W8 = Wd.reshape(Fp, N_SLOTS)
    Q8 = Qd.reshape(Fp, N_SLOTS, 3)
    Bv[:, 0, :, 1], Bv[:, 0, :, 2] = -Q8[..., 2], Q8[..., 1]
    Bv[:, 1, :, 0], Bv[:, 1, :, 2] = Q8[..., 2], -Q8[..., 0]
    Bv[:, 2, :, 0], Bv[:, 2, :, 1] = -Q8[..., 1], Q8[..., 0]
    Bv[:, 3, :, 0] = Bv[:, 4, :, 1] = Bv[:, 5, :, 2] = W8
    wsum_var = np.bincount(svar, weights=ws, minlength=nvar)
    gv = np.stack([np.bincount(svar, weights=ws * e[:, c], minlength=nvar) for c in range(3)], axis=1)
    return Dfg, gfg, cost, wsum_var, gv


def _sighting_terms_rigid(prob: Problem, st: State, rejected):
    """:func:`_sighting_terms_general` for rigid grasps (no drift knots), the pairs in two threads."""
    M, F = prob.M, prob.fg_i.shape[0]
    B = np.zeros((F, 6, NCOL))
    # parts of at most PAIR_CHUNK pairs (their temporaries are the linearisation's largest arrays), two at a
    # time where there are threads
    n_parts = max(1 if _THREADS < 2 or F < 4000 else 2, -(-F // PAIR_CHUNK))
    cuts = [F * k // n_parts for k in range(n_parts + 1)]
    ranges = list(zip(cuts[:-1], cuts[1:]))
    if len(ranges) > 1:
        parts = list(_pool().map(lambda r: _rigid_part(prob, st, rejected, r[0], r[1], B), ranges))
    else:
        parts = [_rigid_part(prob, st, rejected, *ranges[0], B)]
    Dfg = np.concatenate([x[0] for x in parts]) if len(parts) > 1 else parts[0][0]
    gfg = np.concatenate([x[1] for x in parts]) if len(parts) > 1 else parts[0][1]
    cost = float(sum(x[2] for x in parts))
    wsum_var = np.sum([x[3] for x in parts], axis=0)
    gv = np.sum([x[4] for x in parts], axis=0)
    D, gf = _frame_sums(prob, Dfg, gfg)
    gy = np.zeros(M)
    gy[:3 * prob.n_shape] = gv.ravel()
    return D, gf, B, gy, _Entries(prob.n_shape, wsum_var), cost


def linearize(prob: Problem, st: State, rejected, cols: np.ndarray) -> Linear:
    N, M = prob.N, prob.M
    # the motion prior's terms do not depend on the sightings: a second thread computes them meanwhile
    motion = _pool().submit(_motion_terms, prob, st.T) if _THREADS > 1 and N > 1000 else None
    if prob.drift and prob.n_knot:
        D, gf, B, gy, ent, cost = _sighting_terms_general(prob, st, rejected)
    else:
        D, gf, B, gy, ent, cost = _sighting_terms_rigid(prob, st, rejected)
    Dm, gm, O1, O2, cost_m = motion.result() if motion is not None else _motion_terms(prob, st.T)
    D += Dm
    gf += gm
    cost += cost_m
    # gauge: frame 0 fixed
    D[0] = np.eye(6)
    gf[0] = 0.0
    if N > 1:
        O1[0] = 0.0
    if N > 2:
        O2[0] = 0.0
    B[prob.fg_i == 0] = 0.0
    return Linear(D=D, O1=O1, O2=O2, gf=gf, B=B, Bcols=cols, Hyy=ent.matrix(M), gy=gy, cost=cost)


def apply_step(prob: Problem, st: State, dxi: np.ndarray, dy: np.ndarray, scale: float = 1.0) -> State:
    """The state moved by ``scale`` times the step: poses ``T Exp(scale dxi)`` (frame 0 kept), the diode sets with
    their grasp's frames (:func:`._graph_retract.ride_points`), the drift knots added."""
    T = st.T @ se3_exp(scale * dxi)
    T[0] = st.T[0]
    P = ride_points(prob, st.P, scale * dy[:3 * prob.n_shape].reshape(-1, 3), scale * dxi)
    K = st.K + scale * dy[3 * prob.n_shape:]
    return State(T, P, K)
