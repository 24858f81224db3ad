"""The live estimator's window problem: the factor kernels of :mod:`.factors` assembled into one bounded
Gauss-Newton problem (:class:`_Window`), its Gaussian prior in information form (:class:`_Prior`), the drift
model of a window (:class:`_Drift`), and the dense linear algebra that solves and marginalises it.

:func:`sighting_terms`, :func:`drift_sighting_terms` and :func:`cv_terms` are the kernels' world-frame views for
users and tests; the window assembles the sighting kernel in the object's axes (the same normal equations,
:mod:`.factors`). :mod:`.live` documents the model and the sliding-window scheme.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as sla

from ..geometry import hat, pose_between, se3_exp, se3_log, se3_right_jacobian_inv
from ..layout import FINGERS
from . import factors as fx
from ._live_banded import WindowFactor

if TYPE_CHECKING:
    from .graph import GraphParams

__all__ = ["sighting_terms", "drift_sighting_terms", "cv_terms"]


# -- the factors: the kernels of .factors, and their world-frame views ------------------------------------------

def _sighting_blocks(T: np.ndarray, P: np.ndarray, si: np.ndarray, sj: np.ndarray, z: np.ndarray, sigma: float,
                     robust_k: float | None, gate: float | None, drift: fx.HandDrift | None, jacobians: bool,
                     P_jac: np.ndarray | None):
    """The sighting kernel (:func:`.factors.sighting`, object axes) on poses ``T[si]`` and diodes ``P[sj]``,
    with its Huber weights (:func:`.factors.huber`; gated sightings weight 0): ``(blocks, w, cost)``."""
    blk = fx.sighting(T[si], P[sj], z, sigma, drift=drift, p_lin=None if P_jac is None else P_jac[sj],
                      jacobians=jacobians)
    n = np.linalg.norm(blk.e, axis=1)
    w, rho = fx.huber(n, robust_k, None if gate is None else n > gate)
    return blk, w, float(rho.sum())


def drift_sighting_terms(T: np.ndarray, P: np.ndarray, si: np.ndarray, sj: np.ndarray, z: np.ndarray,
                         theta: np.ndarray, centroid: np.ndarray, axis: np.ndarray, sigma: float,
                         robust_k: float | None, gate: float | None = None, jacobians: bool = True,
                         P_jac: np.ndarray | None = None):
    """The sighting factors of a window with the hand's drift (the batch graph's model), whitened, in the world
    frame (the window itself assembles the same kernel in the object's axes: the same normal equations).

    A sighting ``z`` of diode ``p`` (object frame at the grasp's start) predicts
    ``T (c + Exp(theta u) (p - c))``: the hand turned by the drift angle ``theta`` about its pivot axis ``u``
    through ``c`` (:func:`.factors.sighting`; ``gtsam_graph.sighting_factor``).

    Parameters
    ----------
    T : (n_p, 4, 4) poses ``world_T_object``; P : (n_d, 3) diode positions (object frame, m).
    si, sj : (S,) int, the pose and the diode of each sighting; z : (S, 3) its world position (m).
    theta : (S,) drift angle of each sighting (rad; interpolated between its grasp's knots by the caller).
    centroid, axis : (S, 3) the pivot ``c`` (m, object frame) and unit axis ``u`` of each sighting's grasp.
    sigma : mocap noise (m); robust_k : Huber threshold on the whitened distance (None: least squares);
    gate : sightings farther than this many sigmas get weight 0 (None: none).
    P_jac : (n_d, 3), optional: the diode positions at which the lever arms of the pose and drift Jacobians are
    taken (the first-estimate Jacobians of the live window; default ``P``).

    Returns
    -------
    e : (S, 3) whitened residuals; w : (S,) IRLS weights (Huber, 0 when gated);
    Jx : (S, 3, 6) ``∂e/∂xi`` for ``T <- T Exp(xi)``, Pose3 tangent order (rotation, translation):
    ``[-R hat(q), R] / sigma`` with ``q = c + Exp(theta u)(p - c)``; Jp : (S, 3, 3) ``∂e/∂p = R Exp(theta u) / sigma``;
    Jt : (S, 3) ``∂e/∂theta = R Exp(theta u) (u x (p - c)) / sigma``; cost : 0.5 Σ whitened² with the Huber loss
    in place of the square (the value of gtsam's ``noiseModel.Robust`` factors).
    """
    drift = fx.HandDrift(rotation=fx.drift_rotation(theta, axis), centre=centroid, axis=axis)
    blk, w, cost = _sighting_blocks(T, P, si, sj, z, sigma, robust_k, gate, drift, jacobians, P_jac)
    if not jacobians:
        return np.einsum("sij,sj->si", T[si, :3, :3], blk.e), w, None, None, None, cost
    e, Jx, Jp, Jt = blk.world(T[si])
    return e, w, Jx, Jp, Jt, cost


def sighting_terms(T: np.ndarray, P: np.ndarray, si: np.ndarray, sj: np.ndarray, z: np.ndarray, sigma: float,
                   robust_k: float | None, gate: float | None = None, jacobians: bool = True,
                   P_jac: np.ndarray | None = None):
    """The sighting factors (eq. 4's correspondences) without drift, ``z = T p + N(0, sigma² I)``, whitened.

    The arguments and the returns ``(e, w, Jx, Jp, cost)`` are those of :func:`drift_sighting_terms` with
    ``theta = 0`` (``Jx = [-R hat(p), R] / sigma``, ``Jp = R / sigma``).
    """
    blk, w, cost = _sighting_blocks(T, P, si, sj, z, sigma, robust_k, gate, None, jacobians, P_jac)
    if not jacobians:
        return np.einsum("sij,sj->si", T[si, :3, :3], blk.e), w, None, None, cost
    e, Jx, Jp, _ = blk.world(T[si])
    return e, w, Jx, Jp, cost


def cv_terms(T: np.ndarray, t: np.ndarray, ks: np.ndarray, accel_psd, jacobians: bool = True):
    """The constant-velocity (WNOA) prior on the triples ``(k-1, k, k+1)``, ``k`` in ``ks``, whitened.

    ``r = Log(T_k^-1 T_{k+1}) / dt_b - Log(T_{k-1}^-1 T_k) / dt_a``, ``~ N(0, Qc (dt_a + dt_b) / 3)`` with
    ``Qc = diag(accel_psd)`` (rotation, translation; :func:`.factors.constant_velocity`, the batch graph's factor).
    Returns ``r (m, 6)`` and the Jacobians ``J0, J1, J2 (m, 6, 6)`` with respect to the three poses' right
    retractions, all whitened, and the cost ``0.5 Σ r²``.
    """
    ks = np.asarray(ks, dtype=np.int64)
    lo, hi = int(ks.min()) - 1, int(ks.max()) + 2
    cv = fx.constant_velocity(T[lo:hi], np.diff(t[lo:hi]), accel_psd, jacobians=jacobians)
    sel = ks - lo - 1
    r = cv.r[sel]
    Js = None if cv.J is None else (cv.J[0][sel], cv.J[1][sel], cv.J[2][sel])
    return r, Js, float(0.5 * np.sum(r * r))


def _pose_blocks(H4: np.ndarray, first: int, offset: int, m: int) -> np.ndarray:
    """``(m, 6, 6)`` writable view of the pose-pose blocks ``(i, i + offset)``, ``i = first .. first + m - 1``, of
    ``H4`` ``(n_p, 6, n_p, 6)`` (a view of the information matrix): one strided view where fancy indexing would
    gather and scatter copies (the same elements, each once)."""
    s0, s1, s2, s3 = H4.strides
    return np.lib.stride_tricks.as_strided(H4[first:, :, first + offset:, :], shape=(m, 6, 6),
                                           strides=(s0 + s2, s1, s3))


def _segments(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(order, rows, starts)`` of :func:`_sum_rows`: the stable sort of ``idx``, the row of each run of equal
    values and where the runs start (the same for every Gauss-Newton build of a window: kept by the window)."""
    order = np.argsort(idx, kind="stable")
    i = idx[order]
    starts = np.flatnonzero(np.concatenate([[True], i[1:] != i[:-1]])) if i.size else np.zeros(0, np.int64)
    return order, i[starts], starts


def _sum_rows(idx, V: np.ndarray, n: int) -> np.ndarray:
    """``out[i] = sum of V[s] over idx[s] == i``, ``(n, ...)`` (``np.add.at``, by sorted segments: the same
    sums in the same order); ``idx`` an index array or its :func:`_segments`."""
    out = np.zeros((n,) + V.shape[1:])
    order, rows, starts = _segments(idx) if isinstance(idx, np.ndarray) else idx
    if rows.size == order.size:             # every run one long (a pose and diode seen once): no sums
        out[rows] = V[order]
    elif rows.size:
        out[rows] = np.add.reduceat(V[order], starts, axis=0)
    return out


def _rigid_blocks(blk: fx.SightingBlocks, w: np.ndarray, si, sj, sij, n_p: int, n_d: int):
    """The rigid sightings' normal-equation blocks from per-pose moments of the lever arms ``l`` (no per-sighting
    6 x 6 products): with ``J_x = [-[l]x, I] / sigma`` and ``J_p = I / sigma``,
    ``J_x^T J_x = [[|l|^2 I - l l^T, [l]x], [-[l]x, I]] / sigma^2``, ``J_x^T e = [l x e, e] / sigma``,
    ``J_x^T J_p = [[l]x; I] / sigma^2``, ``J_p^T J_p = I / sigma^2``, each weighted by the IRLS weight ``w``.
    ``si``, ``sj``, ``sij``: each sighting's pose, diode and ``pose * n_d + diode`` (arrays or their
    :func:`_segments`). Returns ``hxx (n_p, 6, 6), gx (n_p, 6), hpp (n_d, 3, 3), gp (n_d, 3), hxp (n_p * n_d, 6, 3)``."""
    s2 = blk.sigma ** -2
    lev, e = blk.lever, blk.e
    wl = w[:, None] * lev
    we = w[:, None] * e
    mom = _sum_rows(si, np.concatenate([w[:, None], wl, (wl[:, :, None] * lev[:, None, :]).reshape(-1, 9),
                                        np.cross(wl, e), we], axis=1), n_p)
    m0, m1, m2 = mom[:, 0], mom[:, 1:4], mom[:, 4:13].reshape(n_p, 3, 3)
    hxx = np.zeros((n_p, 6, 6))
    hxx[:, :3, :3] = (np.trace(m2, axis1=1, axis2=2)[:, None, None] * np.eye(3) - m2) * s2
    hxx[:, :3, 3:] = hat(m1) * s2
    hxx[:, 3:, :3] = -hxx[:, :3, 3:]
    hxx[:, 3:, 3:] = (m0 * s2)[:, None, None] * np.eye(3)
    gx = mom[:, 13:19] / blk.sigma
    dm = _sum_rows(sj, np.concatenate([w[:, None], we], axis=1), n_d)
    hpp = (dm[:, 0] * s2)[:, None, None] * np.eye(3)
    hxp = np.concatenate([hat(wl), w[:, None, None] * np.eye(3)], axis=1) * s2
    return hxx, gx, hpp, dm[:, 1:] / blk.sigma, _sum_rows(sij, hxp, n_p * n_d)


@dataclasses.dataclass
class _Prior:
    """A Gaussian prior in information form on the carried poses (the first ``n_pose`` window poses), the
    diodes ``keys`` and the drift knots ``kkeys``: cost ``g·dx + 0.5 dx·H·dx`` with
    ``dx = (Log(T0^-1 T) per pose, p - p0 per diode, theta - theta0 per knot)``."""

    T0: np.ndarray          # (n_pose, 4, 4)
    keys: list              # diode keys, in dof order after the poses
    P0: np.ndarray          # (len(keys), 3)
    H: np.ndarray
    g: np.ndarray
    kkeys: list = dataclasses.field(default_factory=list)   # knot keys (grasp id, knot), after the diodes
    K0: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))


@dataclasses.dataclass
class _Drift:
    """The drift model of one window: each sighting's two knots (window knot index, -1 for a knot fixed at 0 —
    knot 0 of a grasp — or a grasp without drift), its interpolation weight ``alpha`` and its grasp's pivot
    ``c, u``; and the drift prior's pairs ``theta_b - a theta_a ~ N(0, var)`` (``ia = -1``: ``theta_a = 0``)."""

    ka: np.ndarray      # (S,)
    kb: np.ndarray      # (S,)
    alpha: np.ndarray   # (S,)
    c: np.ndarray       # (S, 3)
    u: np.ndarray       # (S, 3)
    ia: np.ndarray      # (m,)
    ib: np.ndarray      # (m,)
    a: np.ndarray       # (m,)
    var: np.ndarray     # (m,)

    @staticmethod
    def none(S: int) -> "_Drift":
        e = np.zeros(0, np.int64)
        return _Drift(np.full(S, -1, np.int64), np.full(S, -1, np.int64), np.zeros(S), np.zeros((S, 3)),
                      np.tile([0.0, 0.0, 1.0], (S, 1)), e, e, np.zeros(0), np.zeros(0))

    def theta(self, K: np.ndarray) -> np.ndarray:
        Kx = np.append(K, 0.0)  # index -1 -> 0
        return (1.0 - self.alpha) * Kx[self.ka] + self.alpha * Kx[self.kb]

    def hand(self, K: np.ndarray) -> fx.HandDrift | None:
        """The sightings' drift rotations at knots ``K``; None (a rigid hand: the same blocks, without the
        identity rotations) when no sighting has a free knot."""
        if not (np.any(self.ka >= 0) or np.any(self.kb >= 0)):
            return None
        return fx.HandDrift(rotation=fx.drift_rotation(self.theta(K), self.u), centre=self.c, axis=self.u)

    def prior_terms(self, K: np.ndarray):
        """The drift prior's whitened blocks (:func:`.factors.drift_prior`) and its cost ``0.5 Σ r²``."""
        Kx = np.append(K, 0.0)
        blk = fx.drift_prior(Kx[self.ia], Kx[self.ib], self.a, self.var)
        return blk, float(0.5 * np.sum(blk.r * blk.r)) if blk.r.size else 0.0


class _Window:
    """One window problem: poses ``T (n_p)`` at times ``t``, diodes ``P (n_d)``, drift knots ``K (n_k)``,
    sightings, the prior on the first ``n_carry`` poses and some diodes and knots, the constant-velocity triples
    whose last pose is new, the drift prior's new pairs, and poses ``fixed`` exactly (the gauge). Unknowns in
    the order poses (6 each), diodes (3 each), knots (1 each). Every factor's blocks come from
    :mod:`.factors` (sightings in the object's axes)."""

    def __init__(self, T, t, P, K, si, sj, z, drift: _Drift, prior: _Prior | None, prior_dofs, n_carry, fixed,
                 gp: GraphParams, P_fej: np.ndarray | None = None):
        self.T, self.t, self.P, self.K = T, t, P, K
        self.P_fej = P_fej  # (n_d, 3) with NaN rows: diodes without a first estimate yet
        self.si, self.sj, self.z = si, sj, z
        self.drift = drift
        self.prior, self.prior_dofs = prior, prior_dofs
        self.n_p, self.n_d, self.n_k = T.shape[0], P.shape[0], K.shape[0]
        self.ks = np.arange(max(1, n_carry - 1), self.n_p - 1)   # a range (the system's pose blocks rely on it)
        self.fixed_dofs = (6 * np.asarray(sorted(fixed), dtype=np.int64)[:, None] + np.arange(6)).ravel()
        self.gp = gp
        self.lin: tuple | None = None   # (T, P, K, gate) of the last system built
        self.lin_sightings: tuple | None = None   # its sightings' (blocks, IRLS weights), for the error propagation
        self.lin_priors: tuple | None = None      # its priors' Jacobians (prior_blocks), for the error propagation
        self._fac: WindowFactor | None = None   # the factor of the last information matrix factored
        self._segments: tuple | None = None

    #: solve with dense Cholesky factorisations of the whole window (the reference path) instead of the banded
    #: pose block and dense border (:mod:`._live_banded`); the two agree to rounding
    dense = False

    @property
    def segments(self) -> tuple:
        """The sightings' pose, diode and pose-diode :func:`_segments` (computed once per window)."""
        if self._segments is None:
            self._segments = (_segments(self.si), _segments(self.sj), _segments(self.si * self.n_d + self.sj))
        return self._segments

    @property
    def n(self) -> int:
        return 6 * self.n_p + 3 * self.n_d + self.n_k

    def _prior_dx(self, T, P, K):
        pr = self.prior
        npose = pr.T0.shape[0]
        dxp = se3_log(pose_between(pr.T0, T[:npose])) if npose else np.zeros((0, 6))
        nd = len(pr.keys)
        dxd = P[:nd] - pr.P0               # the prior's diodes and knots come first in the window's order
        dxk = K[:len(pr.kkeys)] - pr.K0
        return dxp, np.concatenate([dxp.ravel(), dxd.ravel(), dxk])

    def _sightings(self, T, P, K, gate, jacobians=True):
        Pj = None
        if jacobians and self.P_fej is not None:
            Pj = np.where(np.isfinite(self.P_fej), self.P_fej, P)
        return _sighting_blocks(T, P, self.si, self.sj, self.z, self.gp.noise.sigma, self.gp.noise.robust_k, gate,
                                self.drift.hand(K), jacobians, Pj)

    def cost(self, T, P, K, gate) -> float:
        c = self._sightings(T, P, K, gate, jacobians=False)[2] if self.si.size else 0.0
        if self.ks.size:
            c += cv_terms(T, self.t, self.ks, self.gp.motion.accel_psd, jacobians=False)[2]
        c += self.drift.prior_terms(K)[1]
        if self.prior is not None:
            _, dx = self._prior_dx(T, P, K)
            c += float(self.prior.g @ dx + 0.5 * dx @ (self.prior.H @ dx))   # as _add_prior, bit for bit
        return c

    def system(self, T, P, K, gate):
        """Gauss-Newton information ``H (n, n)`` and gradient ``g (n)`` at ``(T, P, K)``, and the cost; the point
        and gate are kept in ``lin`` (the last system built is the one :meth:`solve` returns)."""
        return self._system(T, P, K, gate, gate)[:3]

    def _system(self, T, P, K, gate, cost_gate):
        """:meth:`system` and also the cost under the outlier gate ``cost_gate`` (:meth:`cost` with it, the same
        sums: the line search's test of a step, whose point the next system is built at anyway)."""
        self.lin, self.lin_sightings, self.lin_priors = (T, P, K, gate), None, None
        cv_J = drift_blk = prior_J = None
        nx = 6 * self.n_p
        H = np.zeros((self.n, self.n))
        g = np.zeros(self.n)
        H4 = H[:nx, :nx].view()             # the pose-pose blocks, in place (setting the shape never copies)
        H4.shape = (self.n_p, 6, self.n_p, 6)
        gx = g[:nx].view()
        gx.shape = (self.n_p, 6)
        cost, other = 0.0, 0.0               # other: the same sums with the sightings under cost_gate
        if self.si.size:
            c, o = self._add_sightings(H, g, H4, gx, T, P, K, gate, cost_gate)
            cost, other = cost + c, other + o
        if self.ks.size:
            r, Js, c = cv_terms(T, self.t, self.ks, self.gp.motion.accel_psd)
            cost, other, cv_J = cost + c, other + c, Js
            lo = int(self.ks[0]) - 1                # the triples' first poses: consecutive (ks is a range)
            J3 = np.stack(Js)                       # (3, m, 6, 6)
            ia, ib = np.triu_indices(3)
            JJ = np.swapaxes(J3[ia], 2, 3) @ J3[ib]   # (6, m, 6, 6): J_a^T J_b for a <= b (J_b^T J_a: transposed)
            pair = {(a, b): k for k, (a, b) in enumerate(zip(ia.tolist(), ib.tolist()))}
            for a in range(3):
                gx[lo + a:lo + a + self.ks.size] += np.einsum("mri,mr->mi", Js[a], r)
                for b in range(3):
                    jj = JJ[pair[a, b]] if a <= b else JJ[pair[b, a]].transpose(0, 2, 1)
                    _pose_blocks(H4, lo + a, b - a, self.ks.size)[...] += jj
        if self.drift.ib.size:
            c, drift_blk = self._add_drift_prior(H, g, K)
            cost, other = cost + c, other + c
        if self.prior is not None:
            c, prior_J = self._add_prior(H, g, T, P, K)
            cost, other = cost + c, other + c
        self.lin_priors = (cv_J, drift_blk, prior_J)
        f = self.fixed_dofs
        if f.size:
            H[f, :] = 0.0
            H[:, f] = 0.0
            H[f, f] = 1.0
            g[f] = 0.0
        return H, g, cost, other

    def _add_sightings(self, H, g, H4, gx, T, P, K, gate, cost_gate) -> tuple[float, float]:
        """The sightings' information and gradient: pose-pose blocks into ``H4``/``gx``, the rest into ``H``/``g``;
        their cost, and their cost under the outlier gate ``cost_gate``."""
        n_p, n_d = self.n_p, self.n_d
        nx = 6 * n_p
        nk0 = nx + 3 * n_d                 # first knot dof
        blk, w, cost = self._sightings(T, P, K, gate)
        self.lin_sightings = (blk, w)
        other = cost
        if cost_gate is not gate:
            u = np.linalg.norm(blk.e, axis=1)
            other = float(fx.huber(u, self.gp.noise.robust_k, None if cost_gate is None else u > cost_gate)[1].sum())
        if blk.rotation is None:
            ssi, ssj, ssij = self.segments
            hxx, gxs, hpp, gpd, hxp = _rigid_blocks(blk, w, ssi, ssj, ssij, n_p, n_d)
            wJx = wJp = None
        else:
            e, Jx, Jp = blk.e, blk.pose_jacobian(), blk.point_jacobian()
            wJx = Jx * w[:, None, None]
            wJp = Jp * w[:, None, None]
            ssi, ssj, ssij = self.segments
            hxx = _sum_rows(ssi, np.swapaxes(wJx, 1, 2) @ Jx, n_p)
            gxs = _sum_rows(ssi, np.einsum("sai,sa->si", wJx, e), n_p)
            hpp = _sum_rows(ssj, np.swapaxes(wJp, 1, 2) @ Jp, n_d)
            gpd = _sum_rows(ssj, np.einsum("sai,sa->si", wJp, e), n_d)
            hxp = _sum_rows(ssij, np.swapaxes(wJx, 1, 2) @ Jp, n_p * n_d)
        _pose_blocks(H4, 0, 0, n_p)[...] += hxx
        gx += gxs
        B = hxp.reshape(n_p, n_d, 6, 3).transpose(0, 2, 1, 3).reshape(nx, 3 * n_d)
        H[:nx, nx:nk0] = B
        H[nx:nk0, :nx] = B.T
        if n_d:
            s0, s1 = H.strides                 # the diodes' 3 x 3 diagonal blocks, one strided view
            np.lib.stride_tricks.as_strided(H[nx:, nx:], shape=(n_d, 3, 3), strides=(3 * (s0 + s1), s0, s1))[...] = hpp
        g[nx:nk0] = gpd.ravel()
        if self.n_k and blk.jt is not None:
            self._add_knot_terms(H, g, blk.e, w, wJx, wJp, blk.jt)
        return cost, other

    def _add_knot_terms(self, H, g, e, w, wJx, wJp, Jt) -> None:
        """The drift knots' sighting terms, ``theta = (1 - alpha) theta_a + alpha theta_b``."""
        dr, n_p, n_d, n_k = self.drift, self.n_p, self.n_d, self.n_k
        nx = 6 * n_p
        nk0 = nx + 3 * n_d
        xt = np.einsum("sai,sa->si", wJx, Jt)           # (S, 6) J_x^T J_theta
        pt = np.einsum("sai,sa->si", wJp, Jt)           # (S, 3) J_p^T J_theta
        tt = w * np.sum(Jt * Jt, axis=1)                # (S,)
        te = w * np.sum(Jt * e, axis=1)                 # (S,)
        hxk = np.zeros((n_p, n_k + 1, 6))               # slot n_k: the knots fixed at 0 (index -1), dropped
        hpk = np.zeros((n_d, n_k + 1, 3))
        hkk = np.zeros((n_k + 1, n_k + 1))
        gk = np.zeros(n_k + 1)
        kk = (dr.ka, dr.kb)
        bb = (1.0 - dr.alpha, dr.alpha)
        for j in range(fx.KNOTS_PER_SIGHTING):
            np.add.at(hxk, (self.si, kk[j]), bb[j][:, None] * xt)
            np.add.at(hpk, (self.sj, kk[j]), bb[j][:, None] * pt)
            np.add.at(gk, kk[j], bb[j] * te)
            for m in range(fx.KNOTS_PER_SIGHTING):
                np.add.at(hkk, (kk[j], kk[m]), bb[j] * bb[m] * tt)
        Bxk = hxk[:, :n_k].transpose(0, 2, 1).reshape(nx, n_k)
        Bpk = hpk[:, :n_k].transpose(0, 2, 1).reshape(3 * n_d, n_k)
        H[:nx, nk0:] = Bxk
        H[nk0:, :nx] = Bxk.T
        H[nx:nk0, nk0:] = Bpk
        H[nk0:, nx:nk0] = Bpk.T
        H[nk0:, nk0:] = hkk[:n_k, :n_k]
        g[nk0:] = gk[:n_k]

    def _add_drift_prior(self, H, g, K):
        """The drift prior (OU AR(1) or random walk between knots), :func:`.factors.drift_prior`: its cost and
        whitened blocks."""
        dr, n_k = self.drift, self.n_k
        nk0 = 6 * self.n_p + 3 * self.n_d
        blk, c = dr.prior_terms(K)
        hk = np.zeros((n_k + 1, n_k + 1))
        gk = np.zeros(n_k + 1)
        np.add.at(gk, dr.ib, blk.jb * blk.r)
        np.add.at(gk, dr.ia, blk.ja * blk.r)
        np.add.at(hk, (dr.ib, dr.ib), blk.jb * blk.jb)
        np.add.at(hk, (dr.ia, dr.ia), blk.ja * blk.ja)
        np.add.at(hk, (dr.ia, dr.ib), blk.ja * blk.jb)
        np.add.at(hk, (dr.ib, dr.ia), blk.ja * blk.jb)
        H[nk0:, nk0:] += hk[:n_k, :n_k]
        g[nk0:] += gk[:n_k]
        return c, blk

    def _add_prior(self, H, g, T, P, K):
        """The carried Gaussian prior, its poses' deviations through ``Jr^-1`` of ``Log(T0^-1 T)``: its cost and
        its Jacobian (:meth:`prior_jacobian`)."""
        pr = self.prior
        assert pr is not None
        dx, J = self.prior_jacobian(T, P, K)
        idx = self.prior_dofs
        m = 6 * pr.T0.shape[0]                 # J is the identity but for its first m x m (the poses') block
        Jb = J[:m, :m]
        JHJ = pr.H.copy()
        JHJ[:, :m] = pr.H[:, :m] @ Jb
        JHJ[:m] = Jb.T @ JHJ[:m]
        Hdx = pr.H @ dx
        gp = pr.g + Hdx
        gp[:m] = Jb.T @ gp[:m]
        H[np.ix_(idx, idx)] += JHJ
        g[idx] += gp
        return float(pr.g @ dx + 0.5 * dx @ Hdx), J

    def prior_blocks(self):
        """``(cv, drift, prior)`` at the last linearisation ``lin``: the constant-velocity triples' whitened
        Jacobians ``(J0, J1, J2)`` (:func:`cv_terms`), the drift prior's blocks and the carried prior's Jacobian
        (:meth:`prior_jacobian`), each None where the window has no such factor; kept by the system built there,
        else recomputed."""
        if self.lin_priors is not None:
            return self.lin_priors
        T, P, K, _ = self.lin
        cv = cv_terms(T, self.t, self.ks, self.gp.motion.accel_psd)[1] if self.ks.size else None
        drift = self.drift.prior_terms(K)[0] if self.drift.ib.size else None
        prior = self.prior_jacobian(T, P, K)[1] if self.prior is not None else None
        return cv, drift, prior

    def prior_jacobian(self, T, P, K):
        """``(dx, J)``: the prior's deviation at ``(T, P, K)`` and its Jacobian with respect to the window's
        retractions of the prior's unknowns (``Jr^-1`` of ``Log(T0^-1 T)`` per pose, the identity otherwise)."""
        dxp, dx = self._prior_dx(T, P, K)
        J = np.eye(dx.size)
        if dxp.shape[0]:
            Jp = se3_right_jacobian_inv(dxp)
            for k in range(dxp.shape[0]):
                J[6 * k:6 * k + 6, 6 * k:6 * k + 6] = Jp[k]
        return dx, J

    def factor(self, H: np.ndarray) -> WindowFactor | None:
        """``H``'s banded-and-border factor (:mod:`._live_banded`), cached for the last ``H``; None on the dense
        path or where it fails."""
        if self.dense:
            return None
        if self._fac is None or self._fac.H is not H:
            self._fac = WindowFactor.of(H, self.n_p)
        return self._fac

    def _border(self, H: np.ndarray, dofs: np.ndarray) -> WindowFactor | None:
        fac = self.factor(H)
        return fac if fac is not None and (dofs.size == 0 or int(dofs.min()) >= fac.nb) else None

    def spd_solve(self, H: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``H^-1 b``."""
        fac = self.factor(H)
        return fac.solve(b) if fac is not None else _spd_solve(H, b)

    def marginalise(self, H: np.ndarray, g: np.ndarray, keep: np.ndarray):
        """The information on ``keep`` with every other unknown marginalised (:func:`_marginalise`)."""
        fac = self._border(H, keep)
        return fac.marginal_information(g, keep) if fac is not None else _marginalise(H, g, keep)

    def cov_blocks(self, H: np.ndarray, dofs: np.ndarray) -> np.ndarray:
        """Rows/columns ``dofs`` of ``H^-1`` (:func:`_cov_blocks`)."""
        fac = self._border(H, dofs)
        return fac.border_inverse(dofs) if fac is not None else _cov_blocks(H, dofs)

    def inverse_rows(self, H: np.ndarray, dofs: np.ndarray) -> np.ndarray:
        """Rows ``dofs`` of ``H^-1``, ``(len(dofs), n)``."""
        fac = self._border(H, dofs)
        if fac is not None:
            return fac.inverse_rows(dofs)
        E = np.zeros((H.shape[0], dofs.size))
        E[dofs, np.arange(dofs.size)] = 1.0
        return _spd_solve(H, E).T

    def _step(self, T, P, K, d, lam):
        nx, nk0 = 6 * self.n_p, 6 * self.n_p + 3 * self.n_d
        return (T @ se3_exp(lam * d[:nx].reshape(-1, 6)), P + lam * d[nx:nk0].reshape(-1, 3),
                K + lam * d[nk0:])

    def solve(self, iterations: int, step_tol: float):
        """Gauss-Newton with IRLS weights and step halving (none for a step below ``step_tol``, taken as it is);
        the outlier gate from the second iteration on. Returns ``(T, P, K, H, g, cost, iterations)`` with ``H, g``
        at the solution.

        Converged (after the gate is on) where the step is below ``step_tol`` or the quadratic model's decrease
        ``-(g d + d H d / 2)`` is below ``rel_tol`` of the cost: the full step is taken without a cost evaluation.
        Otherwise the full step is tested with the cost that the next iteration's system computes at its point
        anyway (:meth:`_system`, also under this iteration's gate), so an accepted step costs no separate cost
        evaluation; a rejected one is halved with :meth:`cost`.
        """
        T, P, K = self.T, self.P, self.K
        gate = None
        tol = self.gp.solver.rel_tol
        H, g, c0 = self.system(T, P, K, gate)
        it = 0
        for it in range(1, iterations + 1):
            d = self.spd_solve(H, -g)
            final = gate is not None or self.gp.noise.outlier_gate is None
            big = np.max(np.abs(d), initial=0.0)
            Hd = H @ d
            pred = -float(g @ d + 0.5 * d @ Hd)
            Tn, Pn, Kn = self._step(T, P, K, d, 1.0)
            if final and (big < step_tol or pred <= tol * max(c0, 1e-300)):
                # converged: a step below step_tol, or one whose model decrease is below rel_tol of the cost, moves
                # the cost by rounding and first-estimate noise only, so it is taken without the line search (which
                # would halve it six times on that noise): the information of this linearisation, its gradient
                # moved to the solution, the quadratic model's cost
                return Tn, Pn, Kn, H, g + Hd, c0 - pred, it
            lin, nxt = (self.lin, self.lin_sightings, self.lin_priors), self.gp.noise.outlier_gate
            Hn, gn, cn, c1 = self._system(Tn, Pn, Kn, nxt, gate)
            lam = 1.0
            shared = c1 <= c0 + 1e-12 * abs(c0)     # the full step is accepted: its system is the next one
            if not shared:
                for _ in range(5):
                    lam *= 0.5
                    Tn, Pn, Kn = self._step(T, P, K, d, lam)
                    c1 = self.cost(Tn, Pn, Kn, gate)
                    if c1 <= c0 + 1e-12 * abs(c0):
                        break
                else:
                    Tn, Pn, Kn, c1, lam = T, P, K, c0, 0.5 * lam
            T, P, K = Tn, Pn, Kn
            small = lam * big < step_tol
            flat = c0 - c1 <= tol * max(c0, 1e-300)
            if (small or flat) and final:
                # converged: the information of this last linearisation, its gradient moved to the solution
                self.lin, self.lin_sightings, self.lin_priors = lin
                return T, P, K, H, g + lam * Hd, c1, it
            gate = nxt
            H, g, c0 = (Hn, gn, cn) if shared else self.system(T, P, K, gate)
        return T, P, K, H, g, c0, it


@dataclasses.dataclass
class _WindowInput:
    """What one window solve starts from (:meth:`LiveReconstructor._window_input`)."""

    F: np.ndarray           # (B,) the recording frames of the window's new poses
    tt: np.ndarray          # (B,) their times (s)
    D: np.ndarray           # (B, 2, 9, 3) their diodes in the solve's (centred) world
    pl: np.ndarray          # (pairs,) the new pose of each (frame, grasp) pair
    pg: np.ndarray          # (pairs,) its grasp id
    hands: np.ndarray       # (pairs,) its hand
    pair: np.ndarray        # (S,) the pair of each sighting
    z: np.ndarray           # (S, 3) the sightings
    pr: _Prior | None       # the prior carried in
    n_carry: int            # carried poses (first in the window)
    n_p: int                # poses in the window
    base: int               # global index of window pose 0
    T: np.ndarray           # (n_p, 4, 4) initial poses
    tw: np.ndarray          # (n_p,) their times
    P: np.ndarray           # (n_d, 3) initial diodes, in the order of wkeys
    si: np.ndarray          # (S,) the window pose of each sighting
    sj: np.ndarray          # (S,) its window diode
    wkeys: list             # the window's diode keys (8 * grasp + diode)
    fixed: list             # window poses fixed exactly (the gauge)
    P_fej: np.ndarray | None  # first estimates of the diodes (NaN: none yet)
    pair_k: np.ndarray      # (pairs,) the knot interval of each pair
    pair_al: np.ndarray     # (pairs,) its interpolation weight


@dataclasses.dataclass
class _Grasp:
    id: int
    hand: int
    start: int
    end: int | None = None
    t_start: float = float("nan")
    t_end: float = float("nan")
    contact_counts: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(len(FINGERS), np.int64))
    frames: int = 0
    wrist_sum: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    wrist_n: int = 0
    knot_dt: float = float("nan")       # seconds between the grasp's drift knots
    pivot_c: np.ndarray | None = None   # drift pivot centre (object frame of the solve) and unit axis
    pivot_u: np.ndarray | None = None


def _spd_solve(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return sla.cho_solve(sla.cho_factor(H, check_finite=False), b, check_finite=False)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(H, b, rcond=None)[0]


def _marginalise(H: np.ndarray, g: np.ndarray, keep: np.ndarray):
    """Schur complement: the information ``(H_kk - H_km H_mm^-1 H_mk, g_k - H_km H_mm^-1 g_m)`` on ``keep``."""
    m = np.setdiff1d(np.arange(H.shape[0]), keep)
    Hkk = H[np.ix_(keep, keep)]
    if m.size == 0:
        return Hkk, g[keep]
    Hkm = H[np.ix_(keep, m)]
    try:
        fac = sla.cho_factor(H[np.ix_(m, m)], check_finite=False)
        X = sla.cho_solve(fac, np.column_stack([Hkm.T, g[m]]), check_finite=False)
    except np.linalg.LinAlgError:
        X = np.linalg.lstsq(H[np.ix_(m, m)], np.column_stack([Hkm.T, g[m]]), rcond=None)[0]
    Hk = Hkk - Hkm @ X[:, :-1]
    gk = g[keep] - Hkm @ X[:, -1]
    return 0.5 * (Hk + Hk.T), gk


def _cov_blocks(H: np.ndarray, dofs: np.ndarray) -> np.ndarray:
    """Rows/columns ``dofs`` of ``H^-1``."""
    E = np.zeros((H.shape[0], dofs.size))
    E[dofs, np.arange(dofs.size)] = 1.0
    return _spd_solve(H, E)[dofs]
