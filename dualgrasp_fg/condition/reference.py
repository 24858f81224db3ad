"""The filterpy reference (``backend="filterpy"``): one track at a time, filterpy's ``KalmanFilter`` with the
full covariance over x, y and z and its ``rts_smoother``; slow, for tests of the batched implementation."""

from __future__ import annotations

import numpy as np

from .gate import _combine, _decide, _settle
from .kalman import _CONFIRM, _Model


def _filterpy_filter(m: _Model):
    """filterpy's 3n-state ``KalmanFilter`` for model ``m`` (state order ``x, vx[, ax], y, vy[, ay], z, vz[,
    az]``: filterpy's ``order_by_dim=True`` blocks), its prior covariance diagonal, and ``FQ(dt) -> (F, Q)``."""
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    n = m.order
    kf = KalmanFilter(dim_x=3 * n, dim_z=3)
    kf.H = np.zeros((3, 3 * n))
    for a in range(3):
        kf.H[a, a * n] = 1.0
    kf.R = np.eye(3) * m.r2
    prior = [m.r2, m.v02, m.a02][:n] * 3

    def FQ(d):
        F1 = np.array([[1.0, d, d * d / 2], [0.0, 1.0, d], [0.0, 0.0, 1.0]])[:n, :n]
        Q = Q_discrete_white_noise(dim=n, dt=d, var=m.q2 * d**m.qpow, block_size=3, order_by_dim=True)
        return np.kron(np.eye(3), F1), Q

    return kf, prior, FQ


def _filterpy_pass(z: np.ndarray, t: np.ndarray, m: _Model, store: bool):
    """The same filter as :func:`~dualgrasp_fg.condition.kalman._forward` (+ ``_rts``) for one track ``z``
    ``[T, 3]``, with filterpy's 3n-state ``KalmanFilter`` (full covariance over x, y, z) and
    ``KalmanFilter.rts_smoother``. Returns ``(flag, informed, (xp, vp, young))``, or with ``store``
    ``(flag, informed, pos, var)`` smoothed."""
    T = z.shape[0]
    n = m.order
    kf, prior, FQ = _filterpy_filter(m)
    flag = np.zeros(T, bool)
    informed = np.zeros(T, bool)
    xp = np.full((T, 3), np.nan)  # predicted position and its variance per axis (before each update)
    vp = np.full(T, np.nan)
    young = np.zeros(T, bool)
    init = False
    since = rej = 0.0
    nused = 0
    inrej = False
    segs: list[list] = []  # filtered (k, x, P, F, Q) of each stretch between restarts
    cur: list | None = None
    for k in range(T):
        if k > 0:
            d = t[k] - t[k - 1]
            F, Q = FQ(d)
            if init:
                kf.F, kf.Q = F, Q
                kf.predict()
            since += d
            rej += d
        else:
            F, Q = FQ(0.0)
        if init and since > m.reset_gap:
            init = False
        seen = not np.isnan(z[k, 0])
        restart = False
        if init:
            xp[k] = kf.x[[0, n, 2 * n], 0]
            vp[k] = kf.P[0, 0]
            young[k] = nused < _CONFIRM
        if init and seen:
            y = z[k] - kf.H @ kf.x[:, 0]
            S = kf.H @ kf.P @ kf.H.T + kf.R
            d2 = float(y @ np.linalg.solve(S, y))
            fl = d2 > m.thr
            if fl and ((inrej and rej >= m.reset_after) or nused == 1):
                restart, fl = True, False
            flag[k] = fl
            informed[k] = not restart
            if not fl and not restart:
                kf.update(z[k])
            used = not fl
        else:
            used = seen
        if used and init and not restart:
            nused += 1
        if seen and (not init or restart):
            nused = 1
            kf.x = np.zeros((3 * n, 1))
            kf.x[[0, n, 2 * n], 0] = z[k]
            kf.P = np.diag(prior)
            init = True
            if store:
                cur = []
                segs.append(cur)
        if used:
            since = 0.0
        if flag[k] and not inrej:
            rej = 0.0
        inrej = (inrej or flag[k]) and not used
        if store and init and cur is not None:
            cur.append((k, kf.x[:, 0].copy(), kf.P.copy(), F, Q))
        elif store:
            cur = None
    if not store:
        return flag, informed, (xp, vp, young)
    return (flag, informed) + _filterpy_smooth(kf, segs, T, n)


def _filterpy_smooth(kf, segs: list[list], T: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed positions ``[T, 3]`` and their variance per axis ``[T]`` from filterpy's ``rts_smoother`` over
    each stretch between restarts (NaN outside them)."""
    pos = np.full((T, 3), np.nan)
    var = np.full(T, np.nan)
    for seg in segs:
        ks = [s[0] for s in seg]
        xsm, Psm, _, _ = kf.rts_smoother(np.array([s[1] for s in seg]), np.array([s[2] for s in seg]),
                                         [s[3] for s in seg], [s[4] for s in seg])
        pos[ks] = xsm[:, [0, n, 2 * n]]
        var[ks] = Psm[:, 0, 0]
    return pos, var


def _run_filterpy(Z, t, m, gated, fill_mask):
    """The filterpy reference of :func:`~dualgrasp_fg.condition.gate._run_batched` (same arguments and results,
    one track at a time and no chunks)."""
    n, T, _ = Z.shape
    rejected = np.zeros((n, T), bool)
    pos = np.full((n, T, 3), np.nan)
    var = np.full((n, T), np.nan)
    tr = -t[::-1]
    contested = np.zeros((n, T), bool)
    for i in range(n):
        ff, fi, fp = _filterpy_pass(Z[i], t, gated, store=False)
        bf, bi, bp = _filterpy_pass(Z[i][::-1], tr, gated, store=False)
        d2, S, fl = _combine(Z[i][None], ff[None], fi[None], tuple(a[None] for a in fp), bf[None, ::-1],
                             bi[None, ::-1], tuple(a[None, ::-1] for a in bp), gated.r2)
        rejected[i], contested[i] = (a[0] for a in _decide(d2, S, fl, t, gated.r2, gated.thr, gated.scale_window))
    rejected, contested, clean = _settle(rejected, contested, Z)
    if fill_mask is not None:
        want = fill_mask(~np.isnan(clean[..., 0]), contested)
        for i in np.flatnonzero(want.any(axis=1)):
            _, _, pos[i], var[i] = _filterpy_pass(clean[i], t, m, store=True)
    return rejected, contested, pos, var
