"""The factor kernels (``dualgrasp_fg.estimate.factors``): every Jacobian block against central differences on
the manifold (poses through ``gtsam.Pose3.retract``, GTSAM's own test habit) and against gtsam's built-in factors
where one computes the same thing, at ordinary poses, near the identity and near a half turn."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from dualgrasp_fg.estimate import factors as fx
from dualgrasp_fg.geometry import inverse_pose


def _rotation(kind: str, rng) -> np.ndarray:
    """A rotation vector: ordinary (about 1 rad), near the identity, or near pi."""
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    angle = {"ordinary": 1.0 + 0.5 * rng.random(), "identity": 1e-7 * rng.random(), "pi": np.pi - 1e-6}[kind]
    return angle * u


def _pose(kind: str, rng) -> np.ndarray:
    return gtsam.Pose3(gtsam.Rot3.Expmap(_rotation(kind, rng)), rng.normal(size=3)).matrix()


def _retract(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    return gtsam.Pose3(T).retract(d).matrix()


def _num_pose(fun, T: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central differences of ``fun(T)`` through ``Pose3.retract`` (rotation, translation)."""
    cols = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        cols.append((fun(_retract(T, d)) - fun(_retract(T, -d))) / (2 * h))
    return np.stack(cols, axis=-1)


def _num_vec(fun, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    x = np.atleast_1d(np.asarray(x, dtype=np.float64))
    cols = []
    for k in range(x.size):
        d = np.zeros(x.size)
        d[k] = h
        cols.append((fun(x + d) - fun(x - d)) / (2 * h))
    return np.stack(cols, axis=-1)


KINDS = ["ordinary", "identity", "pi"]


@pytest.mark.parametrize("kind", KINDS)
def test_rigid_sighting_is_transformFrom(kind):
    rng = np.random.default_rng(KINDS.index(kind))
    for _ in range(4):
        T = _pose(kind, rng)
        p = rng.normal(scale=0.1, size=3)
        _check_rigid(T, p, gtsam.Pose3(T).transformFrom(p) + rng.normal(scale=0.003, size=3), 0.002)


def _check_rigid(T, p, z, sigma):
    blk = fx.sighting(T[None], p[None], z[None], sigma)
    r, Jx, Jp, Jt = blk.world(T[None])
    assert Jt is None
    H1 = np.zeros((3, 6), order="F")
    H2 = np.zeros((3, 3), order="F")
    w = gtsam.Pose3(T).transformFrom(p, H1, H2)
    np.testing.assert_allclose(r[0] * sigma, w - z, atol=1e-12)
    np.testing.assert_allclose(Jx[0] * sigma, H1, atol=1e-12)
    np.testing.assert_allclose(Jp[0] * sigma, H2, atol=1e-12)
    # the object-axes residual: the world residual turned by the pose's (fixed) rotation, the same norm
    R = T[:3, :3]
    np.testing.assert_allclose(R @ blk.e[0], r[0], atol=1e-9)
    np.testing.assert_allclose(blk.e[0] * sigma, p - (inverse_pose(T) @ np.r_[z, 1.0])[:3], atol=1e-12)
    np.testing.assert_allclose(R @ blk.pose_jacobian()[0], Jx[0], atol=1e-9)
    # and against central differences on the manifold
    num = _num_pose(lambda TT: fx.sighting(TT[None], p[None], z[None], sigma).world(TT[None])[0][0], T)
    np.testing.assert_allclose(Jx[0], num, atol=1e-5 * np.abs(num).max())
    nump = _num_vec(lambda pp: fx.sighting(T[None], pp[None], z[None], sigma).world(T[None])[0][0], p)
    np.testing.assert_allclose(Jp[0], nump, atol=1e-5 * np.abs(nump).max())


@pytest.mark.parametrize("kind", KINDS)
def test_drift_sighting_jacobians_on_the_manifold(kind):
    rng = np.random.default_rng(10 + KINDS.index(kind))
    for _ in range(4):
        T = _pose(kind, rng)
        p = rng.normal(scale=0.05, size=3)
        c = rng.normal(scale=0.03, size=3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        th = float(_rotation(kind, rng)[0]) if kind != "pi" else np.pi - 1e-6
        _check_drift(T, p, c, u, th, rng.normal(size=3), 0.0005)


def _check_drift(T, p, c, u, th, z, sigma):
    def world(TT, pp, tt):
        drift = fx.HandDrift(rotation=fx.drift_rotation(np.atleast_1d(tt), u[None]), centre=c[None],
                             axis=u[None])
        return fx.sighting(TT[None], pp[None], z[None], sigma, drift=drift).world(TT[None])

    r, Jx, Jp, Jt = world(T, p, th)
    numx = _num_pose(lambda TT: world(TT, p, th)[0][0], T)
    nump = _num_vec(lambda pp: world(T, pp, th)[0][0], p)
    numt = _num_vec(lambda tt: world(T, p, tt[0])[0][0], np.array([th]))[:, 0]
    np.testing.assert_allclose(Jx[0], numx, atol=1e-5 * np.abs(numx).max())
    np.testing.assert_allclose(Jp[0], nump, atol=1e-5 * np.abs(nump).max())
    np.testing.assert_allclose(Jt[0], numt, atol=1e-5 * np.abs(numt).max())
    # theta = 0 is the rigid sighting
    r0 = world(T, p, 0.0)[0]
    np.testing.assert_allclose(r0, fx.sighting(T[None], p[None], z[None], sigma).world(T[None])[0], atol=1e-9)


def test_first_estimate_jacobians_take_the_lever_arm_at_p_lin():
    rng = np.random.default_rng(20)
    T = _pose("ordinary", rng)
    p = rng.normal(scale=0.05, size=(1, 3))
    p_lin = p + 0.01
    z = rng.normal(size=(1, 3))
    blk = fx.sighting(T[None], p, z, 1.0, p_lin=p_lin)
    ref = fx.sighting(T[None], p_lin, z, 1.0)
    np.testing.assert_allclose(blk.pose_jacobian(), ref.pose_jacobian(), atol=1e-15)
    np.testing.assert_allclose(blk.e, fx.sighting(T[None], p, z, 1.0).e, atol=1e-15)


@pytest.mark.parametrize("kind", KINDS)
def test_constant_velocity_jacobians_and_between_factor(kind):
    rng = np.random.default_rng(30 + KINDS.index(kind))
    dt = np.array([0.01, 0.012])
    psd = (400.0, 20.0)
    for _ in range(4):
        T0 = _pose(kind, rng)
        T1 = T0 @ gtsam.Pose3.Expmap(0.05 * rng.normal(size=6)).matrix()
        T2 = T1 @ gtsam.Pose3.Expmap(0.05 * rng.normal(size=6)).matrix()
        _check_cv(np.stack([T0, T1, T2]), dt, psd)


def _check_cv(T, dt, psd):
    cv = fx.constant_velocity(T, dt, psd)
    for a in range(3):
        def fun(TT, a=a, T=T):
            Ts = T.copy()
            Ts[a] = TT
            return fx.constant_velocity(Ts, dt, psd, jacobians=False).r[0]
        num = _num_pose(fun, T[a])
        np.testing.assert_allclose(cv.J[a][0], num, atol=1e-5 * np.abs(num).max())
    # unwhitened, the velocity terms are gtsam's BetweenFactorPose3 (identity measurement) over dt
    raw = fx.constant_velocity(T, dt, None)
    v = gtsam.Values()
    for k in range(3):
        v.insert(k, gtsam.Pose3(T[k]))
    unit = gtsam.noiseModel.Unit.Create(6)
    b01 = gtsam.BetweenFactorPose3(0, 1, gtsam.Pose3(), unit)
    b12 = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(), unit)
    np.testing.assert_allclose(raw.r[0], b12.unwhitenedError(v) / dt[1] - b01.unwhitenedError(v) / dt[0],
                               atol=1e-9)
    A12, _ = b12.linearize(v).jacobian()            # columns T1, T2
    np.testing.assert_allclose(raw.J[2][0], A12[:, 6:] / dt[1], atol=1e-8)
    A01, _ = b01.linearize(v).jacobian()            # columns T0, T1
    np.testing.assert_allclose(raw.J[0][0], -A01[:, :6] / dt[0], atol=1e-8)
    # whitened by sqrt(3 / (Qc (dt_a + dt_b)))
    s = 1.0 / np.sqrt(np.repeat(psd, 3) * dt.sum() / 3.0)
    np.testing.assert_allclose(cv.r[0], raw.r[0] * s, rtol=1e-12)


def test_constant_velocity_chain_is_the_triples():
    rng = np.random.default_rng(40)
    T = np.stack([_pose("ordinary", rng)])
    for _ in range(5):
        T = np.concatenate([T, (T[-1] @ gtsam.Pose3.Expmap(0.03 * rng.normal(size=6)).matrix())[None]])
    dt = rng.uniform(0.002, 0.003, size=5)
    chain = fx.constant_velocity(T, dt, (400.0, 20.0))
    for k in range(4):
        one = fx.constant_velocity(T[k:k + 3], dt[k:k + 2], (400.0, 20.0))
        np.testing.assert_allclose(chain.r[k], one.r[0], atol=1e-12)
        for a in range(3):
            np.testing.assert_allclose(chain.J[a][k], one.J[a][0], atol=1e-9)


def test_drift_prior_and_between_factor():
    rng = np.random.default_rng(50)
    for tau in (None, 0.5):
        a, var = fx.drift_prior_coefficients(0.3, 0.02, tau)
        th_a, th_b = rng.normal(scale=0.01, size=2)
        blk = fx.drift_prior(np.array([th_a]), np.array([th_b]), a, var)
        num_a = _num_vec(lambda x, b=th_b, a=a, v=var: fx.drift_prior(x, np.array([b]), a, v).r, np.array([th_a]))
        num_b = _num_vec(lambda x, b=th_a, a=a, v=var: fx.drift_prior(np.array([b]), x, a, v).r, np.array([th_b]))
        np.testing.assert_allclose(blk.ja, num_a[:, 0], rtol=1e-7)
        np.testing.assert_allclose(blk.jb, num_b[:, 0], rtol=1e-7)
        if tau is None:
            # a random walk: gtsam's BetweenFactorVector with a zero measurement
            f = gtsam.BetweenFactorVector(0, 1, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, np.sqrt(var)))
            v = gtsam.Values()
            v.insert(0, np.array([th_a]))
            v.insert(1, np.array([th_b]))
            np.testing.assert_allclose(blk.r, f.whitenedError(v), rtol=1e-12)
            A, _ = f.linearize(v).jacobian()
            np.testing.assert_allclose([blk.ja[0], blk.jb[0]], A[0], rtol=1e-12)
    # OU: the exact AR(1) discretisation; its stationary variance is kept
    a, var = fx.drift_prior_coefficients(0.3, 0.02, 0.5)
    assert np.isclose(a, np.exp(-0.6)) and np.isclose(var / (1 - a * a), 0.02**2)
    assert fx.drift_prior_coefficients(0.3, 0.02, None) == (1.0, pytest.approx(0.02**2 * 0.3))


def test_huber_is_gtsams():
    k = 1.345
    u = np.array([0.0, 0.3, 1.0, k, 1.5, 4.0, 30.0])
    w, rho = fx.huber(u, k)
    est = gtsam.noiseModel.mEstimator.Huber.Create(k)
    np.testing.assert_allclose(w, [est.weight(x) for x in u], rtol=1e-12)
    np.testing.assert_allclose(rho, [est.loss(x) for x in u], rtol=1e-12)
    w2, rho2 = fx.huber(u, None, rejected=u > 2.0)
    assert np.all(w2[u <= 2.0] == 1.0) and np.all(w2[u > 2.0] == 0.0) and np.all(rho2[u > 2.0] == 0.0)
    np.testing.assert_allclose(rho2[u <= 2.0], 0.5 * u[u <= 2.0] ** 2)


def test_a_series_weight_counts_in_full_only_inside_the_huber_threshold():
    """``weighted_huber``: ``s`` times Huber inside the threshold; outside it the IRLS weight is the loss's
    derivative over ``u`` (central differences), continuous at ``k``, and for ``s > 1`` the influence ``u w``
    falls from ``s k`` to Huber's ``k``; a weight of 1 or less is ``s`` times Huber everywhere (0: no pull at
    all); without a weight it is Huber, without a threshold the weight times least squares; rejected sightings
    weigh 0."""
    k, s = 3.0, np.array([0.0, 0.34, 1.0, 2.5, 40.0])
    for sw in s:
        u = np.array([0.0, 0.5, 2.9, k, 3.2, 6.0, 30.0, 1e4])
        w, rho = fx.weighted_huber(u, k, np.full(u.size, sw))
        wh, rh = fx.huber(u, k)
        inside = u <= k
        np.testing.assert_allclose(w[inside], sw * wh[inside], rtol=1e-14)
        np.testing.assert_allclose(rho[inside], sw * rh[inside], rtol=1e-14)
        h = 1e-6
        up, um = u[~inside] + h, u[~inside] - h
        d = (fx.weighted_huber(up, k, np.full(up.size, sw))[1] - fx.weighted_huber(um, k, np.full(um.size, sw))[1]) / (2 * h)
        np.testing.assert_allclose(d, u[~inside] * w[~inside], rtol=1e-6)
        eps = fx.weighted_huber(np.array([k - 1e-9, k + 1e-9]), k, np.full(2, sw))
        assert np.ptp(eps[0]) <= 1e-8 * sw and np.ptp(eps[1]) <= 1e-6 * sw
        m = min(sw, 1.0)
        assert (u * w)[-1] == pytest.approx(k * (m + (sw - m) * k / u[-1]), rel=1e-12)
        if sw <= 1.0:
            np.testing.assert_allclose(w, sw * wh, rtol=1e-14)
            np.testing.assert_allclose(rho, sw * rh, rtol=1e-14)
    u = np.array([0.5, 5.0])
    assert np.array_equal(np.c_[fx.weighted_huber(u, k, None)], np.c_[fx.huber(u, k)])
    np.testing.assert_allclose(fx.weighted_huber(u, None, np.array([2.0, 3.0]))[0], [2.0, 3.0])
    w, rho = fx.weighted_huber(u, k, np.array([40.0, 40.0]), rejected=np.array([False, True]))
    assert w[1] == 0.0 and rho[1] == 0.0 and w[0] == 40.0


def test_a_series_end_that_left_the_model_does_not_pull_by_its_weight():
    """One point seen as a short series (AR(1) slow error plus white, 120 Hz, a third of a second) whose last eight
    samples drift off to 20 mm (a hand letting go): the series weights put about twenty inner samples' weight on
    the last one. With the weights counting in full only inside the Huber threshold, the IRLS estimate of the
    point moves about as little as plain Huber lets it (a quarter of a millimetre); the weights multiplied into
    the Huber weight (``s w_H``) let the end pull it four times as far."""
    from dualgrasp_fg.estimate._graph_errors import series_weights

    rng = np.random.default_rng(3)
    n, dt, sigma, k = 40, 1 / 120, 5e-4, 3.0
    t = np.arange(n) * dt
    phi = np.exp(-dt / 0.35)
    slow = np.zeros((n, 3))
    for i in range(1, n):
        slow[i] = phi * slow[i - 1] + np.sqrt(1 - phi**2) * 1.5e-4 * rng.normal(size=3)
    z = slow + 5e-5 * rng.normal(size=(n, 3))
    z[-8:] += np.linspace(0.0, 0.02, 8)[:, None] * np.array([1.0, 0.0, 0.0])
    sw = series_weights(np.zeros(n, np.int64), t, 5e-5, 1.5e-4, 0.35)
    assert sw[-1] > 10 * np.median(sw)

    def irls(weigh) -> float:
        p = np.median(z, axis=0)
        for _ in range(100):
            w = weigh(np.linalg.norm(z - p, axis=1) / sigma)
            p = (w[:, None] * z).sum(axis=0) / w.sum()
        return float(np.linalg.norm(p))

    faded = irls(lambda u: fx.weighted_huber(u, k, sw)[0])
    plain = irls(lambda u: fx.huber(u, k)[0])
    multiplied = irls(lambda u: fx.huber(u, k)[0] * sw)
    assert faded < 0.4e-3 and faded < 1.2 * plain and multiplied > 2.5 * faded, (faded, plain, multiplied)


def test_a_robust_sighting_is_gtsams_robust_factor():
    """The sighting's Huber cost on the whitened distance is gtsam's noiseModel.Robust factor error."""
    rng = np.random.default_rng(60)
    sigma, k = 0.001, 3.0
    T = _pose("ordinary", rng)
    P = rng.normal(scale=0.1, size=(4, 3))
    z = (T[:3, :3] @ P.T).T + T[:3, 3] + rng.normal(scale=0.004, size=(4, 3))
    blk = fx.sighting(np.repeat(T[None], 4, axis=0), P, z, sigma)
    _, rho = fx.huber(np.linalg.norm(blk.e, axis=1), k)
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k),
                                           gtsam.noiseModel.Isotropic.Sigma(3, sigma))
    ref = 0.0
    for j in range(4):
        f = gtsam.PriorFactorPoint3(0, z[j], noise)
        v = gtsam.Values()
        v.insert(0, gtsam.Pose3(T).transformFrom(P[j]))
        ref += f.error(v)
    assert np.isclose(rho.sum(), ref, rtol=1e-9)


def test_the_batch_layout_is_derived_from_the_factor_set():
    from dualgrasp_fg.estimate import _graph_core as core
    from dualgrasp_fg.layout import RIGID_ROLES

    assert core.NCOL == len(RIGID_ROLES) * fx.POINT_DIM + fx.KNOTS_PER_SIGHTING * fx.KNOT_DIM == 26
    assert core.KD == fx.CV_POSES * fx.POSE_DIM - 1 == 17
