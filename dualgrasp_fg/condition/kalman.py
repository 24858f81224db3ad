"""The batched Kalman filter and RTS smoother of the gate and the fill (SI units, metres and seconds)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

_CONFIRM = 6  # sightings a (re)started filter must have used before its prediction is fused with the other side's


@dataclasses.dataclass(frozen=True)
class _Model:
    order: int  # 2: constant velocity (pos, vel); 3: constant acceleration (pos, vel, acc)
    r2: float  # measurement variance per axis
    q2: float  # process noise: Q_discrete_white_noise(order, dt, var=q2 * dt**qpow)
    qpow: int
    v02: float  # velocity prior variance at (re)initialisation
    a02: float  # acceleration prior variance (order 3)
    thr: float  # gate on d^2 (inf: no gate)
    reset_gap: float
    reset_after: float
    scale_window: float = 0.0  # half-width (s) of the gate's robust local innovation scale (0: none)


def _q(dt, sa2):
    """Entries (q00, q01, q11) of filterpy's Q_discrete_white_noise(2, dt, sa2)."""
    return sa2 * dt**4 / 4.0, sa2 * dt**3 / 2.0, sa2 * dt**2


def _q3(dt, var):
    """Entries (q00, q01, q02, q11, q12, q22) of filterpy's Q_discrete_white_noise(3, dt, var)."""
    return (var * dt**4 / 4.0, var * dt**3 / 2.0, var * dt**2 / 2.0, var * dt**2, var * dt, var * np.ones_like(dt))


# covariance entries, upper triangle row by row: order 2 (p00, p01, p11); order 3 (p00, p01, p02, p11, p12, p22)
_TRI = {2: ((0, 0), (0, 1), (1, 1)), 3: ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))}


def _predict(P, x, d, h, m: _Model, q):
    """In place: P <- F P F^T + Q, x <- F x, for F = [[1, d, d^2/2], [0, 1, d], [0, 0, 1]] (its top-left 2x2
    for order 2). Entry-major layout: ``P`` [entries, N], ``x`` [order, 3, N]; ``h = d^2 / 2``."""
    if m.order == 2:
        a, b, e = P
        a += d * (2 * b + d * e) + q[0]
        b += d * e + q[1]
        e += q[2]
        x[0] += d * x[1]
        return
    a, b, c, e, f, g = P
    r01 = b + d * e + h * f
    r02 = c + d * f + h * g
    r12 = f + d * g
    a += d * b + h * c + d * r01 + h * r02 + q[0]
    b[:] = r01 + d * r02 + q[1]
    c[:] = r02 + q[2]
    e += d * f + d * r12 + q[3]
    f[:] = r12 + q[4]
    g += q[5]
    x[0] += d * x[1] + h * x[2]
    x[1] += d * x[2]


def _forward(z: np.ndarray, dt: np.ndarray, m: _Model, store: bool, predictions: bool = False):
    """One Kalman filter pass over N tracks (gated when ``m.thr`` is finite).

    ``z`` [N, L, 3] (NaN: not seen), ``dt`` [N, L] (``dt[:, k]`` from step k-1 to k). The x, y and z axes
    share one covariance (``m.order`` x ``m.order``, kept as its upper-triangle entries). Returns ``flag``
    [N, L] (sighting flagged by the gate), ``informed`` [N, L] (the filter had information when the sighting
    came) and, with ``store``, the filtered states [N, L, 3, order], filtered and predicted covariance entries
    [N, L, entries] and ``linked`` [N, L] (step k was predicted from step k-1) for :func:`_rts`; with
    ``predictions``, instead, the predicted position [N, L, 3] and its variance per axis [N, L] at each step
    (from the sightings before it; NaN where the filter had no information) and whether the filter was still
    unconfirmed there (fewer than ``_CONFIRM`` sightings used since its start), for :func:`_combine`.
    """
    N, L, _ = z.shape
    seen_t = np.ascontiguousarray(~np.isnan(z[..., 0]).T)  # [L, N]
    zz = np.ascontiguousarray(np.where(np.isnan(z), 0.0, z).transpose(1, 2, 0))  # [L, 3, N]
    dtt = np.ascontiguousarray(dt.T)  # [L, N]
    var = m.q2 * dtt ** m.qpow
    q = np.ascontiguousarray(np.stack(_q(dtt, var) if m.order == 2 else _q3(dtt, var), axis=1))  # [L, ne, N]
    ht = dtt * dtt / 2
    bank = _Bank(N, m)
    trace = _Trace(L, N, m.order, store, predictions)
    for k in range(L):
        if k > 0:
            bank.predict(dtt[k], ht[k], q[k])
        trace.prior(k, bank)
        upd, restart, fl = bank.gate(zz[k], seen_t[k], trace.flag[k], trace.informed[k])
        new = seen_t[k] & (~bank.init | restart)
        if new.any():
            bank.restart(zz[k], new)
            if store:
                trace.linked[k, new] = False
        bank.account(upd, new, fl)
        trace.posterior(k, bank)
    return trace.result()


class _Bank:
    """N Kalman filters side by side, in place (entry-major: ``P`` [entries, N], ``x`` [order, 3, N]), with
    the bookkeeping of the gate's restarts (time since the last used sighting, length of the current run of
    flagged sightings, sightings used since the start)."""

    def __init__(self, N: int, m: _Model) -> None:
        self.m = m
        n = m.order
        tri = _TRI[n]
        self.I = np.array([i for i, _ in tri])
        self.J = np.array([j for _, j in tri])
        self.x = np.zeros((n, 3, N))
        self.P = np.zeros((len(tri), N))
        self.P0 = np.zeros(len(tri))
        self.P0[tri.index((0, 0))] = m.r2
        self.P0[tri.index((1, 1))] = m.v02
        if n == 3:
            self.P0[tri.index((2, 2))] = m.a02
        self.init = np.zeros(N, bool)
        self.since = np.zeros(N)  # time since the last used sighting
        self.rej = np.zeros(N)  # duration of the current run of flagged sightings
        self.inrej = np.zeros(N, bool)
        self.nused = np.zeros(N, np.int64)  # sightings used since the filter (re)started
        self.gated = math.isfinite(m.thr)
        self.no = np.zeros(N, bool)

    def predict(self, d: np.ndarray, h: np.ndarray, q: np.ndarray) -> None:
        """One time step ``d`` [N]; a filter that has not used a sighting for ``reset_gap`` starts afresh."""
        _predict(self.P, self.x, d, h, self.m, q)
        self.since += d
        self.rej += d
        self.init &= self.since <= self.m.reset_gap

    def gate(self, zk: np.ndarray, sk: np.ndarray, flag_k: np.ndarray, informed_k: np.ndarray):
        """Gate the sightings ``zk`` [3, N] (seen: ``sk``) and update the filters with the accepted ones.

        Fills ``flag_k`` and ``informed_k`` [N] in place; returns the updated, restarting and flagged filters.
        """
        m = self.m
        inf_k = self.init & sk
        S = self.P[0] + m.r2
        y = zk - self.x[0]  # [3, N]
        if self.gated:
            d2 = np.einsum("ij,ij->j", y, y) / S
            fl = inf_k & (d2 > m.thr)
            # re-acquisition: a filter that flagged everything for reset_after restarts here, and so does one
            # that flags the first sighting after its start (it started on an outlier)
            restart = fl & ((self.inrej & (self.rej >= m.reset_after)) | (self.nused == 1))
            fl ^= restart
            flag_k[:] = fl
            upd = inf_k & ~fl & ~restart
            informed_k[:] = inf_k & ~restart
        else:
            restart = self.no
            fl = self.no
            upd = inf_k
            informed_k[:] = inf_k
        if upd.any():
            w = np.where(upd, 1.0 / S, 0.0)
            p0 = self.P[: m.order] * w  # K = P[0, i] / S (entries (0, i) come first)
            self.x += p0[:, None, :] * y[None]
            self.P -= self.P[self.I] * p0[self.J]  # P_ij -= P_0i P_0j / S  (P[I] is P[0, i] via entry (0, i))
        return upd, restart, fl

    def restart(self, zk: np.ndarray, new: np.ndarray) -> None:
        """(Re)start the filters ``new`` [N] at their sightings ``zk`` [3, N], with the prior covariance."""
        self.x[:, :, new] = 0.0
        self.x[0, :, new] = zk[:, new].T
        self.P[:, new] = self.P0[:, None]
        self.init |= new

    def account(self, upd: np.ndarray, new: np.ndarray, fl: np.ndarray) -> None:
        """The restart bookkeeping after a step: which filters used a sighting, and the runs of flagged ones."""
        used = upd | new
        self.since[used] = 0.0
        self.nused[upd] += 1
        self.nused[new] = 1
        if self.gated:
            self.rej[fl & ~self.inrej] = 0.0  # a run of flagged sightings starts
            self.inrej = (self.inrej | fl) & ~used


class _Trace:
    """What :func:`_forward` records at every step: the gate's flags and, with ``store``, the states for the
    smoother, or, with ``predictions``, the predictions for :func:`_combine` (time-major while running)."""

    def __init__(self, L: int, N: int, n: int, store: bool, predictions: bool) -> None:
        ne = len(_TRI[n])
        self.store, self.predictions = store, predictions
        self.flag = np.zeros((L, N), bool)
        self.informed = np.zeros((L, N), bool)
        if store:
            self.xs = np.full((L, n, 3, N), np.nan)
            self.Pf = np.full((L, ne, N), np.nan)
            self.Pp = np.full((L, ne, N), np.nan)
            self.linked = np.zeros((L, N), bool)
        if predictions:
            self.xp = np.full((L, 3, N), np.nan)
            self.vp = np.full((L, N), np.nan)
            self.young = np.zeros((L, N), bool)

    def prior(self, k: int, bank: _Bank) -> None:
        """Record step ``k``'s prediction, before its sightings."""
        init = bank.init
        if self.store:
            self.linked[k] = init
            self.Pp[k] = bank.P
        if self.predictions:
            self.xp[k][:, init] = bank.x[0][:, init]
            self.vp[k][init] = bank.P[0][init]
            self.young[k] = init & (bank.nused < _CONFIRM)

    def posterior(self, k: int, bank: _Bank) -> None:
        """Record step ``k``'s filtered state (``store`` only)."""
        if self.store:
            init = bank.init
            self.xs[k][:, :, init] = bank.x[:, :, init]
            self.Pf[k][:, init] = bank.P[:, init]

    def result(self):
        """``(flag, informed, extra)`` track-major, as :func:`_forward` returns them."""
        if self.store:
            return self.flag.T, self.informed.T, (self.xs.transpose(3, 0, 2, 1), self.Pf.transpose(2, 0, 1),
                                                  self.Pp.transpose(2, 0, 1), self.linked.T)
        if self.predictions:
            return self.flag.T, self.informed.T, (self.xp.transpose(2, 0, 1), self.vp.T, self.young.T)
        return self.flag.T, self.informed.T, None


def _full(Pe: np.ndarray, n: int) -> np.ndarray:
    """Covariance entries [..., len(tri)] -> symmetric matrices [..., n, n]."""
    M = np.empty(Pe.shape[:-1] + (n, n))
    for e, (i, j) in enumerate(_TRI[n]):
        M[..., i, j] = M[..., j, i] = Pe[..., e]
    return M


def _rts(dt, xs, Pf, Pp, linked):
    """Rauch-Tung-Striebel backward pass; returns smoothed positions [N, L, 3] and their variance [N, L].

    ``C_k = P_k F^T (P^-_{k+1})^-1``, ``x^s_k = x_k + C_k (x^s_{k+1} - F x_k)``,
    ``P^s_k = P_k + C_k (P^s_{k+1} - P^-_{k+1}) C_k^T``; no smoothing across a filter restart (``linked``).
    """
    N, L = dt.shape
    n = xs.shape[-1]
    xsm = xs.copy()
    Ps = _full(Pf, n)
    for k in range(L - 2, -1, -1):
        ok = linked[:, k + 1] & np.isfinite(Pf[:, k, 0])
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        d = dt[idx, k + 1]
        F = np.zeros((idx.size, n, n))
        for i in range(n):
            F[:, i, i] = 1.0
        F[:, 0, 1] = d
        if n == 3:
            F[:, 1, 2] = d
            F[:, 0, 2] = d * d / 2
        Pk = Ps[idx, k]  # still the filtered covariance at k
        Ppk = _full(Pp[idx, k + 1], n)
        C = np.linalg.solve(Ppk, F @ Pk).transpose(0, 2, 1)  # P F^T Pp^-1 (Pp, P symmetric)
        xf = xs[idx, k]  # [i, 3, n]
        r = xsm[idx, k + 1] - xf @ F.transpose(0, 2, 1)
        xsm[idx, k] = xf + r @ C.transpose(0, 2, 1)
        Ps[idx, k] = Pk + C @ (Ps[idx, k + 1] - Ppk) @ C.transpose(0, 2, 1)
    return xsm[..., 0], Ps[..., 0, 0]
