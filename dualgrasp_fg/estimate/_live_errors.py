"""The live estimator's final-pose covariance under the errors as they are (``NoiseParams.covariance="correlated"``).

The live window weighs every sighting as an independent measurement of ``sigma`` (the batch solve's
``NoiseParams.weights="white"``; live has no series weights, which need a series' end); the
inverse of its prior's information is that white model's covariance, over-confident wherever the errors are
correlated in time (:mod:`._graph_sandwich`). For a linear-Gaussian problem with exact marginalisation the live
final estimate is the batch's, a linear function of every sighting, and its true covariance is the batch's
sandwich. Here it is built as the stream goes, a Schmidt (consider) propagation beside the window's information:
the true covariance ``C`` of the carried unknowns' error (the prior's: the last two poses, the open grasps' diodes
and knots), and its cross-covariances with the error processes that reach into the next window (each diode
track's slowly varying part ``b_d``, one per hand and rigid diode; each open grasp's wobble ``w_g``), go through
each window's solve and marginalisation. Linearised at the window's solution, the kept unknowns' error is

    e_k = A e_p + sum_s Y_s eps_s + sum_s y_s w_g(s)(t_s) + (the motion and drift priors' terms),

    M = (H^-1)[kept, :],   A = M_prior J^T H_p,   Y_s = w_s M J_s^T R_s^T / sigma,   y_s = w_s M J_s^T j_s / sigma,

with ``H`` the window's information (the solve's IRLS weights ``w_s``, whitened sighting Jacobians ``J_s``), ``H_p``
the carried prior's (``J`` its retraction Jacobian), ``e_p`` the prior's error, ``eps_s`` a sighting's world error
(``R_s`` its pose's rotation) and ``j_s = u_g x (p_s - c_g)`` the diode's displacement per radian of its grasp's
wobble about the pivot axis (the batch sandwich's). The priors' terms keep their model covariance
``M (H - H_p - H_sightings) M^T``. So ``C' = A C A^T + cross terms + the window's own terms``, where a diode track's
slow part is first-order Gauss-Markov (``E[b(t) b(t')] = exp(-|t - t'| / tau)``): its correlation with ``e_p`` reaches
the window's sightings through ``X_d = Cov[e_p, b_d(t_prev)]`` times ``exp(-(t_s - t_prev) / tau)``, and within the
window it is the Toeplitz sum along each track (the forward filter ``F_k = phi F_{k-1} + Y_k``). A grasp's wobble
starts at 0 at its first frame (the batch's Ornstein-Uhlenbeck model); with drift knots in the graph the wobble is
left out, as the batch does.

The covariance is linear in the errors' variances (white^2, slow^2, wobble^2) for fixed correlation times: each part
is propagated per unit variance, the slow part and the wobble for a grid of correlation times (:data:`TAU_GRID`,
:data:`WOBBLE_TAU_GRID`; a told :class:`~._graph_params.ErrorModel` propagates its own times alone). At
:meth:`ErrorPropagation.final_covariance` the error model is measured from the frames received, by the batch's own
function (:func:`~._graph_errors.estimate_error_model`: the gloves' back-of-hand triads; the hands' wobble from the
handovers at the live diode estimates), and the parts are summed, each grid part interpolated in ``log tau``
between neighbours with each variance following the local power law. At a white error of ``sigma`` and no Huber
down-weighting the sum is the white model's covariance exactly (tested).
"""

from __future__ import annotations

import dataclasses
import time
from types import SimpleNamespace
from typing import Any

import numpy as np

from ..layout import RIGID_ROLES
from ._common import pivots
from ._graph_errors import estimate_error_model
from ._graph_params import ErrorModel, GraphParams
from ._live_window import _sum_rows

__all__ = ["TAU_GRID", "WOBBLE_TAU_GRID", "ErrorPropagation"]


def _frame_ranges(frames: np.ndarray, grasp: np.ndarray, n: int) -> np.ndarray:
    """``[n, 2]``: each grasp's span ``[first, last + 1)`` of the given (frame, grasp) pairs (``[0, 0]``: none) —
    the batch problem's ``grasp_range``, which the error model uses to pair only grasps that overlap."""
    out = np.zeros((n, 2), np.int64)
    if frames.size:
        first = np.full(n, np.iinfo(np.int64).max)
        np.minimum.at(first, grasp, frames)
        np.maximum.at(out[:, 1], grasp, frames + 1)
        out[:, 0] = np.where(out[:, 1] > 0, first, 0)
    return out

N_RIGID = len(RIGID_ROLES)
N_TRACKS = 2 * N_RIGID

#: seconds: the correlation times of the diodes' slow part propagated when the error model is measured (a factor 2
#: apart; a measured time outside is taken at the nearest end, with a note)
TAU_GRID = 0.025 * 2.0 ** np.arange(8)
#: seconds: the same for the hands' wobble
WOBBLE_TAU_GRID = 0.0625 * 2.0 ** np.arange(6)


@dataclasses.dataclass
class _Terms:
    """One window's linearised error map (module docstring), in the kept unknowns' order."""

    A: np.ndarray           # (n_k, n_c) the carried prior's error -> the kept error
    model: np.ndarray       # (n_k, n_k) the motion and drift priors' model covariance
    Y: np.ndarray           # (S, 3, n_k) a sighting's world error (m) -> the kept error (transposed)
    yw: np.ndarray          # (S, n_k) its grasp's wobble (rad) -> the kept error
    frame: np.ndarray       # (S,) the window's new frame of each sighting
    track: np.ndarray       # (S,) its diode track (hand * 8 + rigid diode)
    gid: np.ndarray         # (S,) its grasp
    t: np.ndarray           # (B,) the window's new frames' times (s)


def _toeplitz(Y: np.ndarray, t: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """``[grid, n_k, n_k]``: ``sum_kl exp(-|t_k - t_l| / tau) Y_k Y_l^T`` over the frames ``k`` (times ``t`` ``[B]``)
    of ``Y`` ``[B, L, n_k]`` (frames first; summed over ``L``), for each ``tau`` of ``taus`` ``[grid, 1]``.

    The correlation matrix is ``U U^T`` with ``U`` the first-order Gauss-Markov recursion's own factor,
    ``U_kl = exp(-(t_k - t_l) / tau) c_l`` (``l <= k``; ``c_0 = 1``, ``c_l = sqrt(1 - exp(-2 (t_l - t_{l-1}) / tau))``),
    so the sum is ``W^T W`` with ``W_j = c_j S_j``, ``S_j = Y_j + exp(-(t_{j+1} - t_j) / tau) S_{j+1}`` (a backward
    pass along the frames, then one product per ``tau``). The frames-first layout keeps every step of the pass
    and each ``tau``'s ``[B L, n_k]`` block contiguous, so neither needs a transposed copy."""
    B, L, nk = Y.shape
    G = taus.shape[0]
    if L <= SMALL_L:
        return _toeplitz_small(Y, t, taus)
    dt = (np.diff(t)[None] / taus).T                                                    # (B - 1, grid)
    a, c = np.exp(-dt)[:, :, None], np.sqrt(-np.expm1(-2.0 * dt)).T[:, :, None]     # (B - 1, grid, 1), (grid, B - 1, 1)
    Yf = Y.reshape(B, L * nk)
    W = np.empty((G, B, L * nk))
    W[:, B - 1] = Yf[B - 1]
    for j in range(B - 2, -1, -1):
        np.multiply(a[j], W[:, j + 1], out=W[:, j])
        W[:, j] += Yf[j]
    W[:, 1:] *= c
    out = np.empty((G, nk, nk))
    for g in range(G):
        Wg = W[g].reshape(B * L, nk)
        np.matmul(Wg.T, Wg, out=out[g])
    return out


#: rows per frame up to which :func:`_toeplitz` runs its pass frame-major (the wobble's one row per grasp)
SMALL_L = 4


def _toeplitz_small(Y: np.ndarray, t: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """:func:`_toeplitz` for a few rows per frame: the pass over ``[B, L, grid, n_k]``, each frame's step one
    contiguous block (a grid-major pass would touch ``grid`` scattered pieces of a few hundred bytes per step), and
    each ``tau``'s product on a strided view (rows ``grid * n_k`` apart), the same sums in the same order."""
    B, L, nk = Y.shape
    G = taus.shape[0]
    dt = np.diff(t)[:, None] / taus[:, 0][None]                                        # (B - 1, grid)
    a, c = np.exp(-dt)[:, None, :, None], np.sqrt(-np.expm1(-2.0 * dt))[:, None, :, None]
    S = np.empty((B, L, G, nk))
    S[B - 1] = Y[B - 1][:, None, :]
    for j in range(B - 2, -1, -1):
        np.multiply(a[j], S[j + 1], out=S[j])
        S[j] += Y[j][:, None, :]
    S[1:] *= c
    out = np.empty((G, nk, nk))
    for g in range(G):
        Wg = S[:, :, g, :].reshape(B * L, nk)
        np.matmul(Wg.T, Wg, out=out[g])
    return out


def _sighting_maps(win, M: np.ndarray) -> tuple[np.ndarray, np.ndarray, Any]:
    """``(RMJ [S, 3, n_k], w [S], blocks)``: ``R_s J_s M^T`` of every sighting (``R_s`` its pose's rotation) at the
    window's last linearisation (the information ``H`` was built there, which kept the blocks) and the solve's IRLS
    weights.

    Rigid sightings (``J = [-[l]x, I] / sigma`` on the pose, ``I / sigma`` on the diode, lever ``l``) go through each
    pose's rows of ``M`` rotated once, ``omega_k = R_k M_rot(k)^T``, ``tau_k = R_k M_trans(k)^T``:
    ``R J M^T = (-[R l]x omega_k + tau_k + R M_diode^T) / sigma`` (``R (r x l) = (R r) x (R l)``), so no per-sighting
    ``[n_k, 6]`` copy of ``M`` is made."""
    T, P, K, gate = win.lin
    blk, w = win.lin_sightings if win.lin_sightings is not None else win._sightings(T, P, K, gate)[:2]
    nk, nx, nk0 = M.shape[0], 6 * win.n_p, 6 * win.n_p + 3 * win.n_d
    R = T[:, :3, :3]
    Rs = R[win.si]
    MdT = M[:, nx:nk0].reshape(nk, win.n_d, 3).transpose(1, 2, 0)                 # (n_d, 3, n_k)
    if blk.rotation is None:
        Mx = M[:, :nx].reshape(nk, win.n_p, 6)
        om = (R @ Mx[:, :, :3].transpose(1, 2, 0))[win.si]                          # (S, 3, n_k)
        out = (R @ Mx[:, :, 3:].transpose(1, 2, 0))[win.si]
        out += Rs @ MdT[win.sj]
        q = np.einsum("sab,sb->sa", Rs, blk.lever)[:, :, None]                     # the lever in the world's axes
        out[:, 0] += q[:, 2] * om[:, 1] - q[:, 1] * om[:, 2]                        # -[q]x omega
        out[:, 1] += q[:, 0] * om[:, 2] - q[:, 2] * om[:, 0]
        out[:, 2] += q[:, 1] * om[:, 0] - q[:, 0] * om[:, 1]
        out /= blk.sigma
    else:
        Mx = M[:, :nx].reshape(nk, win.n_p, 6).transpose(1, 0, 2)[win.si]           # (S, n_k, 6)
        out = Rs @ (blk.pose_jacobian() @ Mx.transpose(0, 2, 1) + blk.point_jacobian() @ MdT[win.sj])
    if win.n_k and blk.jt is not None:
        Mk = np.concatenate([M[:, nk0:], np.zeros((nk, 1))], axis=1)     # column -1: a knot fixed at 0
        dr = win.drift
        mk = (1.0 - dr.alpha) * Mk[:, dr.ka] + dr.alpha * Mk[:, dr.kb]    # (n_k, S)
        out += np.einsum("sab,sb->sa", Rs, blk.jt)[:, :, None] * mk.T[:, None, :]
    return out, w, blk


def _prior_model(win, M: np.ndarray) -> np.ndarray:
    """``M H_prior M^T``, ``[n_k, n_k]``: the motion prior's and the drift prior's information ``H_prior`` (what the
    window's information holds beyond its sightings and its carried prior) between the kept rows ``M`` of ``H^-1``,
    from their whitened Jacobians at the last linearisation, ``sum_m (M J_m^T)(M J_m^T)^T`` over the factors ``m``."""
    nk, nx, nk0 = M.shape[0], 6 * win.n_p, 6 * win.n_p + 3 * win.n_d
    Js, dblk, _ = win.prior_blocks()
    parts = [np.zeros((nk, 0))]
    if Js is not None:
        Mx = M[:, :nx].reshape(nk, win.n_p, 6).transpose(1, 0, 2)     # (n_p, n_k, 6)
        lo, m = int(win.ks[0]) - 1, win.ks.size          # the triples' first poses: consecutive (ks is a range)
        M3 = np.concatenate([Mx[lo + a:lo + a + m] for a in range(3)], axis=2)          # (m, n_k, 18)
        J3 = np.concatenate([np.swapaxes(J, 1, 2) for J in Js], axis=1)               # (m, 18, 6)
        parts.append((M3 @ J3).transpose(1, 0, 2).reshape(nk, -1))                  # M J_m^T, triple by triple
    if dblk is not None and dblk.r.size:
        Mk = np.concatenate([M[:, nk0:], np.zeros((nk, 1))], axis=1)     # column -1: a knot fixed at 0
        parts.append(Mk[:, win.drift.ia] * dblk.ja + Mk[:, win.drift.ib] * dblk.jb)
    Z = np.concatenate(parts, axis=1)
    return Z @ Z.T


def window_terms(win, H: np.ndarray, keep: np.ndarray, n_carry: int, tracks: np.ndarray, gids: np.ndarray,
                 wobble_dir, sigma: float) -> _Terms:
    """The window's error map (:class:`_Terms`): ``M``, the kept rows of ``H^-1`` (the gauge's rows and columns
    0: it has no error), through the sightings' and the prior's Jacobians at the window's last linearisation.
    ``tracks``, ``gids`` ``[S]``: each sighting's diode track and grasp; ``wobble_dir(blocks)``: ``j_s`` ``[S, 3]``
    (object frame, m per rad) or None (no wobble).

    The priors' model covariance ``M (H - H_p - H_sightings) M^T`` is taken as what it is, ``M H_prior M^T``
    (:func:`_prior_model`: the motion and drift priors' own factors, far fewer than the sightings)."""
    M = win.inverse_rows(H, keep)
    f = win.fixed_dofs
    M[:, f] = 0.0
    M[np.isin(keep, f)] = 0.0
    RMJ, w, blk = _sighting_maps(win, M)
    Y = (w / sigma)[:, None, None] * RMJ                                    # (S, 3, n_k): Y_s^T
    j = wobble_dir(blk)
    if j is None:
        yw = np.zeros((RMJ.shape[0], RMJ.shape[2]))
    else:                                   # M J^T j = (R M J^T)^T (R j)
        Rj = np.einsum("sab,sb->sa", win.lin[0][win.si, :3, :3], j)
        yw = (w / sigma)[:, None] * np.einsum("sak,sa->sk", RMJ, Rj)
    model = _prior_model(win, M)
    A = np.zeros((keep.size, 0))
    if win.prior is not None:
        J = win.prior_blocks()[2]
        A = M[:, win.prior_dofs] @ (J.T @ win.prior.H)
    return _Terms(A=A, model=model, Y=Y, yw=yw, frame=win.si - n_carry, track=tracks, gid=gids, t=win.t[n_carry:])


def _interpolate(grid: np.ndarray, blocks: list[np.ndarray], tau: float, what: str, notes: list[str]) -> np.ndarray:
    """The part at correlation time ``tau`` from its values on ``grid``: linear in ``log tau`` between the two
    neighbours, each variance (the diagonal, by a congruence that keeps the matrix positive semi-definite) following
    the power law through them. Outside the grid: the nearest end, with a note."""
    if len(grid) == 1:
        return blocks[0]
    if not grid[0] <= tau <= grid[-1]:
        end = float(np.clip(tau, grid[0], grid[-1]))
        notes.append(f"{what} {tau:.3g} s is outside the correlation times live propagates ({grid[0]:g}-{grid[-1]:g} "
                     f"s): its covariance is taken at {end:g} s")
        tau = end
    lg = np.log(grid)
    i = int(np.clip(np.searchsorted(lg, np.log(tau)) - 1, 0, len(grid) - 2))
    lam = (np.log(tau) - lg[i]) / (lg[i + 1] - lg[i])
    a, b = blocks[i], blocks[i + 1]
    out = (1.0 - lam) * a + lam * b
    da, db, do = np.diag(a), np.diag(b), np.diag(out)
    ok = (da > 0) & (db > 0) & (do > 0)
    s = np.ones(len(do))
    s[ok] = np.sqrt(da[ok] ** (1.0 - lam) * db[ok] ** lam / do[ok])
    return out * np.outer(s, s)


def _sym(C: np.ndarray) -> np.ndarray:
    return 0.5 * (C + np.swapaxes(C, -1, -2))


class ErrorPropagation:
    """The true covariance of the live estimate under correlated errors, propagated window by window (module
    docstring). :meth:`window` after each window's marginalisation; :meth:`final_covariance` at the end.

    Parameters
    ----------
    gp : GraphParams
        The live model's parameters: ``noise.errors`` (told, or None: measured at the end), ``noise.sigma``,
        ``drift.enabled`` (then the wobble is the graph's own and not added).
    """

    def __init__(self, gp: GraphParams):
        self.gp, self.told = gp, gp.noise.errors
        told, none = self.told, np.zeros(0)
        self.taus = TAU_GRID if told is None else (np.array([told.tau]) if told.slow > 0 else none)
        self.wtaus = none if gp.drift.enabled else (
            WOBBLE_TAU_GRID if told is None else (np.array([told.wobble_tau]) if told.wobble > 0 else none))
        z = np.zeros((0, 0))
        self.C_mot, self.C_white = z, z
        self.C_slow = np.zeros((self.taus.size, 0, 0))
        self.X = np.zeros((self.taus.size, 0, 3 * N_TRACKS))   # Cov[carried error, b_d(t_prev)] per grid time
        self.C_wob = np.zeros((self.wtaus.size, 0, 0))
        self.V: dict[int, np.ndarray] = {}                      # grasp -> Cov[carried error, w_g(t_prev)] per grid time
        self.t0: dict[int, float] = {}
        self.t_prev = float("nan")
        self.handovers: list[tuple[np.ndarray, np.ndarray]] = []   # (frames, grasps) held by both hands
        self.seconds = 0.0

    # -- one window ----------------------------------------------------------------------------------------
    def window(self, live, wi, win, H: np.ndarray, keep: np.ndarray) -> None:
        """Propagate through one window's solve (``win``, its information ``H`` at the solution) and its
        marginalisation onto ``keep`` (the next prior's dofs, in their order)."""
        t0 = time.perf_counter()
        two = np.bincount(wi.pl)[wi.pl] == 2
        if two.any():
            self.handovers.append((wi.F[wi.pl[two]], wi.pg[two]))
        keys = np.asarray(wi.wkeys, np.int64)[win.sj]
        gids, slots = keys // N_RIGID, keys % N_RIGID
        hands = np.array([g.hand for g in live._grasps], np.int64)
        for g in np.unique(gids).tolist():
            self.t0.setdefault(g, live._grasps[g].t_start)
        tm = window_terms(win, H, keep, wi.n_carry, hands[gids] * N_RIGID + slots, gids,
                          self._wobble_dir(live, win, wi.wkeys, gids), self.gp.noise.sigma)
        t_prev = self.t_prev if np.isfinite(self.t_prev) else float(tm.t[0])
        A = tm.A
        Ym = tm.Y.reshape(-1, A.shape[0])                  # (3 S, n_k), a view
        YY = Ym.T @ Ym
        self.C_mot = _sym(A @ self.C_mot @ A.T + tm.model)
        self.C_white = _sym(A @ self.C_white @ A.T + YY)
        if self.taus.size:
            self._slow(tm, t_prev)
        if self.wtaus.size:
            self._wobble(tm, t_prev)
        ended = [g for g in self.t0 if live._grasps[g].end is not None]
        for g in ended:
            del self.t0[g]
            self.V.pop(g, None)
        self.t_prev = float(tm.t[-1])
        self.seconds += time.perf_counter() - t0

    def _slow(self, tm: _Terms, t_prev: float) -> None:
        """The diodes' slow parts, all grid times at once: each track's Toeplitz sum in the window and its
        correlation with the carried error (``X`` ``[grid, n_c, 3 * tracks]``, track-major)."""
        A, nk, t_end, taus = tm.A, tm.A.shape[0], tm.t[-1], self.taus[:, None]
        utr, ti = np.unique(tm.track, return_inverse=True)
        Y4 = np.zeros((tm.t.size, utr.size, 3, nk))
        Y4[tm.frame, ti] = tm.Y
        Yt = Y4.reshape(tm.t.size, -1, nk)                            # (B, 3 * tracks seen, n_k)
        cols = (3 * utr[:, None] + np.arange(3)).ravel()
        a = np.exp(-(tm.t - t_prev) / taus)                            # b(t_k) = a_k b(t_prev) + innovation
        cross = A @ (self.X[:, :, cols] @ np.tensordot(a, Yt, axes=([1], [0])))
        self.C_slow = _sym(A @ self.C_slow @ A.T + cross + cross.transpose(0, 2, 1) + _toeplitz(Yt, tm.t, taus))
        X = (A @ self.X) * np.exp(-(t_end - t_prev) / taus)[:, :, None]
        X[:, :, cols] += np.tensordot(np.exp(-(t_end - tm.t) / taus), Yt, axes=([1], [0])).transpose(0, 2, 1)
        self.X = X

    def _wobble(self, tm: _Terms, t_prev: float) -> None:
        """The hands' wobble, all grid times at once: each grasp's Ornstein-Uhlenbeck rotation from 0 at its first
        frame (``V[g]`` ``[grid, n_c]``: its covariance with the carried error). The grasps are independent, so the
        window's stationary part is one Toeplitz sum over them all (a grasp per row of :func:`_toeplitz`'s ``L``);
        each grasp's start from 0 and its correlation with the carried error are added per grasp."""
        A, nk, t_end, taus = tm.A, tm.A.shape[0], tm.t[-1], self.wtaus[:, None]
        B = tm.t.size
        ug, gi = np.unique(tm.gid, return_inverse=True)
        y = _sum_rows(tm.frame * ug.size + gi, tm.yw, B * ug.size).reshape(B, ug.size, nk)   # per frame and grasp
        C = A @ self.C_wob @ A.T + _toeplitz(y, tm.t, taus)
        V = {g: (v @ A.T) * np.exp(-(t_end - t_prev) / taus) for g, v in self.V.items()}
        for j, g in enumerate(ug.tolist()):
            t0 = self.t0[g]
            tr = max(t_prev, t0)
            start = np.exp(-(tm.t - tr) / taus) @ y[:, j]                   # (grid, n_k)
            C += (-np.expm1(-2.0 * (tr - t0) / taus) - 1.0)[:, :, None] * start[:, :, None] * start[:, None, :]
            if g in self.V:
                cr = (self.V[g] @ A.T)[:, :, None] * start[:, None, :]
                C += cr + cr.transpose(0, 2, 1)
            var = -np.expm1(-2.0 * np.maximum(tm.t - t0, 0.0) / taus)
            V[g] = V.get(g, np.zeros((taus.size, nk))) + (np.exp(-(t_end - tm.t) / taus) * var) @ y[:, j]
        self.C_wob, self.V = _sym(C), V

    def _wobble_dir(self, live, win, wkeys, gids: np.ndarray):
        """``blocks -> j_s`` ``[S, 3]``: the diode's displacement per radian of its grasp's wobble about the pivot
        axis (``_common.pivots`` of the grasp's current diode estimates and contacts), or None without wobble."""
        if not self.wtaus.size:
            return lambda blk: None
        P = win.lin[1]
        keys = np.asarray(wkeys, np.int64)
        C, U = np.zeros((gids.size, 3)), np.zeros((gids.size, 3))
        for g in np.unique(gids).tolist():
            sh = np.full((N_RIGID, 3), np.nan)
            mine = keys // N_RIGID == g
            sh[keys[mine] % N_RIGID] = P[mine]
            gr = live._grasps[g]
            mask = gr.contact_counts * 2 > max(gr.frames, 1)
            c, u = pivots(SimpleNamespace(grasps=[SimpleNamespace(finger_mask=mask)]), [sh])  # type: ignore[arg-type]
            C[gids == g], U[gids == g] = c[0], u[0]
        return lambda blk: np.cross(U, blk.q - C)

    # -- the end ---------------------------------------------------------------------------------------------
    def final_covariance(self, live) -> tuple[np.ndarray, dict]:
        """``(cov [6, 6], record)``: the final pose's covariance under the told or measured error model, and what
        the model's ``meta["error_model"]`` records of it (the batch's keys, and ``propagation_seconds``)."""
        t0 = time.perf_counter()
        notes: list[str] = []
        if self.told is not None:
            em, source = self.told, "told"
        else:
            (em, notes), source = self.measure(live), "measured"
        n_pose = live._prior.T0.shape[0]
        sl = slice(6 * (n_pose - 1), 6 * n_pose)
        cov = self.C_mot[sl, sl] + em.white ** 2 * self.C_white[sl, sl]
        if em.slow > 0 and self.taus.size:
            cov = cov + em.slow ** 2 * _interpolate(self.taus, [C[sl, sl] for C in self.C_slow], em.tau,
                                                    "the diodes' correlation time", notes)
        wob = bool(em.wobble > 0 and self.wtaus.size)
        if wob:
            cov = cov + em.wobble ** 2 * _interpolate(self.wtaus, [C[sl, sl] for C in self.C_wob], em.wobble_tau,
                                                      "the wobble's time constant", notes)
        record = {"source": source, "white_m": em.white, "slow_m": em.slow, "tau_s": em.tau,
                  "wobble_rad": em.wobble, "wobble_tau_s": em.wobble_tau, "wobble_in_covariance": wob,
                  "notes": list(notes), "propagation_seconds": self.seconds,
                  "finish_seconds": time.perf_counter() - t0}
        return _sym(cov), record

    def measure(self, live) -> tuple[ErrorModel, list[str]]:
        """The error model of the frames received, by the batch's :func:`~._graph_errors.estimate_error_model`:
        the diodes' error from the back-of-hand triads (else the grasps' rigid diodes), the wobble from the
        handovers' relative rotations between the two hands' fits at the live diode estimates."""
        D = np.array(live._d, dtype=float).reshape(-1, 2, 9, 3)
        t = np.asarray(live._t, dtype=float)
        rec = SimpleNamespace(t=t, diodes=D, visible=np.isfinite(D[..., 0]))
        timeline = SimpleNamespace(grasps=[g for g in live._grasps if g.end is not None and g.frames])
        hands = np.array([g.hand for g in live._grasps], np.int64)
        fr = np.concatenate([h[0] for h in self.handovers]) if self.handovers else np.zeros(0, np.int64)
        gid = np.concatenate([h[1] for h in self.handovers]) if self.handovers else np.zeros(0, np.int64)
        Z = D[fr, hands[gid] if gid.size else gid, :N_RIGID]
        pair, slot = np.nonzero(np.isfinite(Z[..., 0]))
        keys = gid[pair] * N_RIGID + slot
        ok = np.array([k in live._dval for k in keys.tolist()], bool)
        pair, slot, keys = pair[ok], slot[ok], keys[ok]
        uk, var = np.unique(keys, return_inverse=True)
        G = len(live._grasps)
        prob = SimpleNamespace(n_hand_grasps=G, grasp_hand=hands, grasp_range=_frame_ranges(fr, gid, G), fg_i=fr,
                               fg_g=gid, s_fg=pair,
                               s_slot=slot, s_var=var, s_z=Z[pair, slot], t=t,
                               grasp_t0=np.array([g.t_start for g in live._grasps], float))
        st = SimpleNamespace(P=np.array([live._dval[k] for k in uk.tolist()], float).reshape(-1, 3))
        return estimate_error_model(rec, timeline, prob, st, None, None, self.gp.noise.sigma)
