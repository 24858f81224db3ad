"""The graph estimator's speed-ups give the numbers of the computations they replace: the initial guess's spike
test (each neighbour pair's ``Log`` taken once) and the error model's ``tr(pinv(M))`` in closed form."""

import numpy as np

from dualgrasp_fg import geometry as geo
from dualgrasp_fg.estimate import _graph_errors as ge
from dualgrasp_fg.estimate import _graph_problem as gp


def _spikes_reference(T, have, t, window=12, rate_rot=1.5, rate_trans=0.5, tol_rot=0.03, tol_trans=0.005):
    """The spike test as it was: ``Log(T_i^-1 T_j)`` of every frame and each of its 2 ``window`` neighbours."""
    idx = np.flatnonzero(have)
    out = np.zeros(have.shape, dtype=bool)
    pos = np.arange(idx.size)
    xis = np.empty((2 * window, idx.size, 6))
    dt = np.zeros(idx.size)
    for n, k in enumerate([k for k in range(-window, window + 1) if k]):
        p2 = pos + k
        p2 = np.where(p2 < 0, p2 + 2 * window + 1, p2)
        p2 = np.where(p2 >= idx.size, p2 - 2 * window - 1, p2)
        nb = idx[p2]
        xis[n] = gp._log_between(T[idx], T[nb])
        dt = np.maximum(dt, np.abs(t[nb] - t[idx]))
    med = np.median(xis, axis=0)
    bad = (np.linalg.norm(med[:, :3], axis=1) > tol_rot + rate_rot * dt) | \
          (np.linalg.norm(med[:, 3:], axis=1) > tol_trans + rate_trans * dt)
    out[idx[bad]] = True
    return out


def test_spikes_equal_the_per_neighbour_computation():
    """A smooth motion with flipped (near pi, and exactly pi) and shifted fits, and gaps; also at the track's
    ends, where the neighbours are taken from the other side."""
    rng = np.random.default_rng(5)
    N = 3000
    t = np.arange(N) / 480.0
    w = np.cumsum(0.01 * rng.standard_normal((N, 3)), axis=0)
    T = geo.make_pose(geo.so3_exp(w), np.cumsum(1e-4 * rng.standard_normal((N, 3)), axis=0))
    have = rng.random(N) > 0.1
    flip = rng.choice(N, 60, replace=False)
    for a, f in enumerate(flip[:40]):
        T[f, :3, :3] = T[f, :3, :3] @ geo.so3_exp(np.array([np.pi - (1e-3 if a % 2 else 0.0), 0.0, 0.0]))
    T[flip[40:], :3, 3] += 0.02
    T[:5, :3, 3] += 0.05                                     # a spike at the start
    T[-3:, :3, :3] = T[-3:, :3, :3] @ geo.so3_exp(np.array([0.0, 0.5, 0.0]))
    ref = _spikes_reference(T, have, t)
    got = gp._spikes(T, have, t)
    assert ref.sum() >= 40
    np.testing.assert_array_equal(got, ref)


def test_trace_inverse_equals_pinv():
    rng = np.random.default_rng(2)
    q = 0.03 * rng.standard_normal((4000, 8, 3))
    q[:50, :, 1:] = 0.0                                      # collinear: singular M
    q[50:100, 1:] = 0.0                                      # one point: M = 0
    q[100:150, :, 2] = 1e-9 * rng.standard_normal((50, 8))   # nearly planar: still well conditioned
    q -= q.mean(axis=1, keepdims=True)
    Q = np.einsum("nki,nkj->nij", q, q)
    M = np.trace(Q, axis1=1, axis2=2)[:, None, None] * np.eye(3) - Q
    with np.errstate(all="ignore"):
        ref = np.trace(np.linalg.pinv(M, hermitian=True), axis1=1, axis2=2)
    got = ge._trace_inverse(M)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(got[fin], ref[fin], rtol=1e-12, atol=0)


def test_spread_test_equals_the_eigenvalue_one():
    """:func:`_graph_checks._spread_at_least` against ``_spread2(...) >= min_spread``: rows, planes, spreads at
    the threshold to 1e-9, fewer than three points."""
    from dualgrasp_fg.estimate import _graph_checks as gc

    rng = np.random.default_rng(9)
    B, k, ms = 6000, 8, 5e-3
    X = 0.04 * rng.standard_normal((B, k, 3))
    X[:, :, 1] *= rng.choice([0.0, 1e-3, 0.1, 0.2, 1.0], size=(B, 1))       # rows of every spread
    X[:, :, 2] *= rng.choice([0.0, 0.1, 1.0], size=(B, 1))
    vis = rng.random((B, k)) > 0.3
    # spreads straddling the threshold by 1e-9: a centred row with an orthogonal offset of known RMS
    row = np.c_[np.linspace(-0.03, 0.03, 6), np.zeros(6), np.zeros(6)]
    off = np.array([1.0, -1.0, 0.0, 0.0, -1.0, 1.0])        # centred, orthogonal to the row: spread h * 2 / sqrt(6)
    for i, f in enumerate((1 - 1e-9, 1 + 1e-9)):
        X[i, :6] = row + np.c_[np.zeros(6), f * ms * np.sqrt(6) / 2 * off, np.zeros(6)]
        X[i, 6:] = 0.0
        vis[i] = np.arange(k) < 6
    Xa = np.where(vis[..., None], X, 0.0)
    n, s, S = vis.sum(axis=1), Xa.sum(axis=1), np.einsum("nki,nkj->nij", Xa, Xa)
    ref = gc._spread2(n, s, S) >= ms
    got = gc._spread_at_least(n, s, S, ms)
    np.testing.assert_array_equal(got, ref)
    assert ref[:2].tolist() == [False, True] and 0.2 < ref.mean() < 0.8


def _centred_lag_sums_reference(n, phi, n_lags):
    """The lag sums as they were: the partial sums of ``m`` by a cumulative sum over the segment's samples."""
    L = np.arange(n_lags + 1)
    Lc = np.minimum(L, n)
    t = np.arange(n)
    out = []
    for C, m in ((np.where(L == 0, 1.0, 0.0), np.full(n, 1.0 / n)),
                 (phi ** L, ((2.0 - phi ** (t + 1) - phi ** (n - t)) / (1.0 - phi) - 1.0) / n)):
        cm = np.r_[0.0, np.cumsum(m)]
        s = (n - Lc) * C - cm[n - Lc] - (cm[n] - cm[Lc]) + (n - Lc) * m.mean()
        out.append(np.where(L < n, s, 0.0))
    return out


def test_segment_designs_equal_the_cumulative_sums():
    """:func:`noise.model.segment_designs` (every length at once, partial sums in closed form) against the
    per-length cumulative sums, on handover-like and calibration-like lengths; and the per-length function."""
    from dualgrasp_fg.noise import model as nm

    rng = np.random.default_rng(4)
    for lengths, dt in ((tuple(sorted(rng.integers(100, 3000, 45).tolist())), 1 / 480),
                        (tuple(sorted(rng.integers(2, 400, 120).tolist())), 1 / 120)):
        n_lags = int(max(1, np.median(lengths) // 2))
        grid, designs = nm.segment_designs.__wrapped__(lengths, dt, n_lags)
        n_all = np.asarray(lengths)
        den = np.array([sum((n - L) * (1 - 1 / n) for n in n_all if n > L) for L in range(n_lags + 1)])
        for tau, G in zip(grid, designs):
            ref = np.zeros((n_lags + 1, 2))
            for n in np.unique(n_all):
                w, b = _centred_lag_sums_reference(int(n), np.exp(-dt / tau), n_lags)
                ref += np.sum(n_all == n) * np.stack([w, b], axis=1)
            np.testing.assert_allclose(G, ref / den[:, None], rtol=1e-12, atol=1e-14)
    for n, phi, n_lags in ((1, 0.3, 4), (10, 0.5, 12), (3000, 0.9995, 700)):
        for got, want in zip(nm._centred_lag_sums(n, phi, n_lags), _centred_lag_sums_reference(n, phi, n_lags)):
            np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-11 * np.abs(want).max())
