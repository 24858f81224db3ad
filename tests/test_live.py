"""The live estimator: its causal front end, its factors (against gtsam and the batch graph's, Jacobians on the
manifold), accuracy on a hand-made demonstration, a bounded window, and agreement with the batch graph solve:
within its 3 sigma with drift knots, and closely without them (the same model)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dualgrasp_fg import Recording
from dualgrasp_fg.errors import EstimationError
from dualgrasp_fg.estimate.live import (
    LiveParams,
    LiveReconstructor,
    OnlineTimeline,
    cv_terms,
    estimate_live,
    sighting_terms,
)
from dualgrasp_fg.layout import RIGID_ROLES


def handmade_demo(seconds: float = 12.0, rate: float = 480.0, seed: int = 0, sigma: float = 0.0005,
                  unseen: float = 0.05, grasp_s: float = 2.5, step_s: float = 2.0):
    """A hand-made two-hand exploration (no simulator): the object moves smoothly while the hands take turns
    holding it, each grasp overlapping the next by ``grasp_s - step_s`` seconds.

    Returns ``(recording, truth)`` where ``truth`` has ``world_T_objframe [T, 4, 4]`` (the object pose in the
    object-frame convention: the world frame at ``t0``), ``t0`` (first held frame), ``grasps`` (hand, start,
    end frames) and ``diodes_object`` per grasp (object frame of the convention).
    """
    rng = np.random.default_rng(seed)
    T = int(round(seconds * rate))
    t = np.arange(T) / rate
    first = int(0.5 * rate)
    move_from = first + int(0.3 * rate)
    # object body pose: static until move_from, then a smooth rotation and translation
    s = np.clip((t - t[move_from]), 0, None)
    rotvec = np.stack([0.6 * np.sin(0.7 * s), 0.4 * np.sin(0.5 * s + 0.3) - 0.4 * np.sin(0.3), 0.8 * np.sin(0.3 * s)], 1)
    R = Rotation.from_rotvec(rotvec).as_matrix()
    pos = np.array([0.4, 0.1, 0.9]) + np.stack([0.1 * np.sin(0.4 * s), 0.08 * np.sin(0.6 * s), 0.05 * np.sin(0.5 * s)], 1)
    W = np.zeros((T, 4, 4))
    W[:, :3, :3], W[:, :3, 3], W[:, 3, 3] = R, pos, 1.0
    # grasps: alternating hands
    grasps = []
    start, h = first, 0
    while start + int(grasp_s * rate) <= T - int(0.3 * rate):
        grasps.append((h, start, start + int(grasp_s * rate)))
        start += int(step_s * rate)
        h = 1 - h
    diodes = np.full((T, 2, 9, 3), np.nan)
    fsr = 0.05 + 0.02 * rng.random((T, 2, 5))
    body_cfgs = []
    for (h, s0, s1) in grasps:
        # a hand configuration in the object body frame: nails on a 4 cm sphere around a random direction,
        # back-of-hand diodes 8-10 cm out, wrist further
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        a = np.cross(d, [0, 0, 1.0])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        cfg = np.zeros((9, 3))
        for j, ang in enumerate(np.linspace(-0.9, 0.9, 4)):
            cfg[1 + j] = 0.04 * (np.cos(ang) * d + np.sin(ang) * a) + 0.012 * b
        cfg[0] = 0.04 * d - 0.03 * b
        cfg[5:8] = 0.09 * d + np.array([0.03 * a, -0.03 * a, 0.02 * b]) + rng.normal(scale=0.005, size=(3, 3))
        cfg[8] = 0.14 * d
        body_cfgs.append(cfg)
        sl = slice(s0, s1)
        diodes[sl, h] = np.einsum("tij,kj->tki", R[sl], cfg) + pos[sl, None]
        diodes[sl, h, 8] += rng.normal(scale=0.003, size=(s1 - s0, 3))  # the wrist is not rigid
        fingers = np.array([1, 1, 1, 1, rng.random() < 0.5], bool)
        fsr[sl, h, fingers] = 0.8 + 0.05 * rng.standard_normal((s1 - s0, int(fingers.sum())))
    # a hand that does not hold the object: somewhere beside it
    free = np.isnan(diodes[:, :, 0, 0])
    beside = np.array([[0.2, 0.4, 0.9], [0.2, -0.3, 0.9]])
    for hh in range(2):
        rows = np.flatnonzero(free[:, hh])
        diodes[rows, hh] = beside[hh] + 0.03 * rng.standard_normal((len(rows), 9, 3))
    diodes = diodes + sigma * rng.standard_normal(diodes.shape)
    diodes[rng.random((T, 2, 9)) < unseen] = np.nan
    rec = Recording(t=t, diodes=diodes, fsr=fsr, meta={"source": f"handmade-{seed}"})
    W0inv = np.linalg.inv(W[first])
    truth = {
        "world_T_objframe": W @ W0inv, "t0": first, "grasps": grasps,
        # diode positions in the object frame of the convention: W0 @ body
        "diodes_object": [(W[first] @ np.c_[c, np.ones(9)].T).T[:, :3] for c in body_cfgs],
    }
    return rec, truth


def pose_error(A, B):
    """Rotation (rad) and translation (m) of ``inv(A) @ B``."""
    D = np.linalg.inv(A) @ B
    return float(np.linalg.norm(Rotation.from_matrix(D[:3, :3]).as_rotvec())), float(np.linalg.norm(D[:3, 3]))


# -- front end ----------------------------------------------------------------------------------------------

def test_debounce_ignores_short_touches_and_backdates_changes():
    p = LiveParams(contact_min_frames=5, grasp_min_frames=10)
    tl = OnlineTimeline(p)
    fsr = np.full((200, 2, 5), 0.05)
    fsr[20:23, 0, 1] = 0.9            # a 3-frame false touch: ignored
    fsr[50:150, 0, :4] = 0.9          # a grasp of the left hand (thumb + 3 fingers) from 50 to 150
    fsr[100:102, 0, 2] = 0.0          # a 2-frame dropout of the middle finger: bridged
    for s in range(0, 200, 7):
        tl.push(fsr[s:s + 7])
    assert tl.final >= 200 - p.latency_frames - 1
    n = tl.final
    contact = np.array([tl.contact(i) for i in range(n)])
    grasp = np.array([tl.grasping(i) for i in range(n)])
    assert not contact[:, 0, 1][:50].any()
    assert contact[50:150, 0, :4].all() and not contact[150:n, 0, :4].any()
    assert np.flatnonzero(grasp[:, 0]).tolist() == list(range(50, 150))  # dated back to the true start
    assert not grasp[:, 1].any()


def test_hysteresis_holds_between_thresholds():
    tl = OnlineTimeline(LiveParams(fsr_on=0.5, fsr_off=0.3, contact_min_frames=1, grasp_min_frames=1))
    tl.push(np.array([[[0.6] + [0.0] * 4] * 2, [[0.4] + [0.0] * 4] * 2, [[0.2] + [0.0] * 4] * 2]))
    assert [bool(tl.contact(i)[0, 0]) for i in range(3)] == [True, True, False]


def test_thresholds_derived_from_an_earlier_recording_work_on_raw_counts():
    """A glove that reports raw counts (here 1000 x the normalised reading + 200): the fixed defaults see a
    contact everywhere; thresholds derived from an earlier recording of the same gloves by the batch rule
    (LiveParams.with_thresholds_of) find the true contacts as well as the defaults do on the normalised signal
    — including the right little finger, which never touched in the earlier recording (median thresholds)."""
    from drivers.sim import simulate

    rec = simulate("bottle", seed=3, rate=120.0, grasps=4, calibration=False)
    earlier = simulate("bottle", seed=4, rate=120.0, grasps=4, calibration=False)
    raw = lambda r: dataclasses.replace(r, fsr=1000.0 * np.asarray(r.fsr) + 200.0)  # noqa: E731

    def contacts(params, fsr):
        tl = OnlineTimeline(params)
        tl.push(fsr)
        tl.flush()
        return np.array([tl.contact(i) for i in range(fsr.shape[0])])

    truth = np.asarray(rec.truth.contact)
    ref = (contacts(LiveParams(), np.asarray(rec.fsr)) == truth).mean(axis=0)
    assert contacts(LiveParams(), np.asarray(raw(rec).fsr)).all()          # the defaults are for normalised FSR
    assert truth[:, 1, 4].any() and not np.asarray(earlier.truth.contact)[:, 1, 4].any()
    p = LiveParams().with_thresholds_of(raw(earlier))
    on, off = p.thresholds()
    assert on.shape == (2, 5) and np.all(np.isfinite(on)) and np.all(off <= on) and np.all(off > 200)
    got = (contacts(p, np.asarray(raw(rec).fsr)) == truth).mean(axis=0)
    assert np.all(got > ref - 0.01) and got.min() > 0.99


def test_params_are_checked():
    with pytest.raises(EstimationError, match="fsr_off"):
        LiveParams(fsr_on=0.2, fsr_off=0.5)
    on = np.full((2, 5), 0.3)
    off = np.full((2, 5), 0.1)
    off[1, 3] = 0.4
    with pytest.raises(EstimationError, match="right ring"):
        LiveParams(fsr_on=on, fsr_off=off)
    with pytest.raises(EstimationError, match=r"\[2, 5\] arrays"):
        LiveParams(fsr_on=np.ones(3))
    with pytest.raises(EstimationError, match="batch_seconds"):
        LiveParams(batch_seconds=0.0)
    with pytest.raises(EstimationError, match="GraphParams"):
        LiveParams(graph={"sigma": 0.001})


# -- the factor -----------------------------------------------------------------------------------------------

def _numerical_pose_jacobian(fun, T, eps=1e-7):
    """Central differences of ``fun(T)`` through the right retraction ``T Exp(d)``, Pose3 tangent order."""
    from dualgrasp_fg.geometry import se3_exp

    cols = []
    for c in range(6):
        d = np.zeros(6)
        d[c] = eps
        cols.append((fun(T @ se3_exp(d)) - fun(T @ se3_exp(-d))) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_sighting_terms_match_gtsam_and_numerical_derivatives_on_the_manifold():
    import gtsam

    rng = np.random.default_rng(3)
    X = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    T = X.matrix()[None]
    P = rng.normal(scale=0.1, size=(3, 3))
    z = np.array([X.transformFrom(p) for p in P]) + rng.normal(scale=0.003, size=(3, 3))  # some beyond Huber's k
    si, sj = np.zeros(3, int), np.arange(3)
    sigma = 0.001
    e, w, Jx, Jp, cost = sighting_terms(T, P, si, sj, z, sigma, 3.0)
    # the residual is gtsam's transformFrom, whitened; the cost is gtsam's robust factor error
    for j in range(3):
        assert np.allclose(e[j] * sigma, X.transformFrom(P[j]) - z[j], atol=1e-12)
    v = gtsam.Values()
    v.insert(gtsam.symbol("x", 0), X)
    huber = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(3.0),
                                           gtsam.noiseModel.Isotropic.Sigma(3, sigma))
    ref = 0.0
    for j in range(3):
        f = gtsam.PriorFactorPoint3(gtsam.symbol("z", j), z[j], huber)
        vv = gtsam.Values()
        vv.insert(gtsam.symbol("z", j), X.transformFrom(P[j]))
        ref += f.error(vv)
    assert np.isclose(cost, ref, rtol=1e-9)
    assert np.all(w[np.linalg.norm(e, axis=1) <= 3.0] == 1.0) and np.any(w < 1.0)
    # Jacobians: central differences on the manifold (pose) and in R^3 (diodes)
    for j in range(3):
        num = _numerical_pose_jacobian(lambda TT, j=j: sighting_terms(TT[None], P[j:j + 1], si[:1], sj[:1],
                                                                      z[j:j + 1], sigma, None)[0][0], T[0])
        assert np.allclose(Jx[j], num, atol=1e-5 * np.abs(num).max())
        nump = np.zeros((3, 3))
        for c in range(3):
            d = np.zeros(3)
            d[c] = 1e-7
            nump[:, c] = (sighting_terms(T, P[j:j + 1] + d, si[:1], sj[:1], z[j:j + 1], sigma, None)[0][0]
                          - sighting_terms(T, P[j:j + 1] - d, si[:1], sj[:1], z[j:j + 1], sigma, None)[0][0]) / 2e-7
        assert np.allclose(Jp[j], nump, atol=1e-5 * np.abs(nump).max())
    # the outlier gate removes a sighting from the cost and the weights
    e2, w2, *_, c2 = sighting_terms(T, P, si, sj, z, sigma, 3.0, gate=0.5)
    assert np.all(w2[np.linalg.norm(e2, axis=1) > 0.5] == 0.0) and c2 < cost


def test_cv_terms_match_the_batch_graph_factor_and_numerical_derivatives():
    import gtsam

    from dualgrasp_fg.estimate.gtsam_graph import constant_velocity_factor
    from dualgrasp_fg.geometry import se3_exp

    rng = np.random.default_rng(5)
    T = np.stack([se3_exp(rng.normal(scale=0.3, size=6)) for _ in range(4)])
    t = np.array([0.0, 0.002, 0.0045, 0.0066])
    psd = (400.0, 20.0)
    ks = np.array([1, 2])
    r, Js, cost = cv_terms(T, t, ks, psd)
    ref = 0.0
    for m, k in enumerate(ks):
        f = constant_velocity_factor(0, 1, 2, t[k] - t[k - 1], t[k + 1] - t[k], psd)
        v = gtsam.Values()
        for a in range(3):
            v.insert(a, gtsam.Pose3(T[k - 1 + a]))
        ref += f.error(v)
        assert np.allclose(f.whitenedError(v), r[m], rtol=1e-9, atol=1e-9)
        for a in range(3):
            def fun(TT, a=a, k=k):
                TTs = T.copy()
                TTs[k - 1 + a] = TT
                return cv_terms(TTs, t, np.array([k]), psd)[0][0]
            num = _numerical_pose_jacobian(fun, T[k - 1 + a])
            assert np.allclose(Js[a][m], num, atol=1e-5 * np.abs(num).max())
    assert np.isclose(cost, ref, rtol=1e-9)


def test_drift_sighting_terms_match_the_batch_graphs_gtsam_factor_and_numerical_derivatives():
    """The live sighting with the hand's drift is the batch graph's factor (``gtsam_graph.sighting_factor`` with drift
    keys, a gtsam CustomFactor): same whitened error and Jacobians; and those Jacobians are central differences on
    the manifold (pose), in R^3 (diode) and in the drift angle."""
    import gtsam

    from dualgrasp_fg.estimate.gtsam_graph import sighting_factor
    from dualgrasp_fg.estimate.live import drift_sighting_terms

    rng = np.random.default_rng(11)
    X = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    T = X.matrix()[None]
    p = rng.normal(scale=0.05, size=3)
    c = rng.normal(scale=0.03, size=3)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    th_a, th_b, alpha = 0.01, -0.02, 0.3
    z = rng.normal(size=3)
    sigma = 0.0005
    f = sighting_factor(gtsam.symbol("x", 0), gtsam.symbol("p", 0), z, sigma, None,
                        drift_keys=(gtsam.symbol("d", 1), gtsam.symbol("d", 2)), alpha=alpha, centroid=c, axis=u)
    v = gtsam.Values()
    v.insert(gtsam.symbol("x", 0), X)
    v.insert(gtsam.symbol("p", 0), p)
    v.insert(gtsam.symbol("d", 1), np.array([th_a]))
    v.insert(gtsam.symbol("d", 2), np.array([th_b]))
    th = np.array([(1 - alpha) * th_a + alpha * th_b])
    one = np.zeros(1, int)

    def terms(TT, pp, tt):
        return drift_sighting_terms(TT, pp[None], one, one, z[None], tt, c[None], u[None], sigma, None)

    e, w, Jx, Jp, Jt, cost = terms(T, p, th)
    assert np.allclose(e[0], f.whitenedError(v), rtol=1e-9, atol=1e-9)
    assert np.isclose(cost, f.error(v), rtol=1e-9)
    lin = f.linearize(v)
    A, _ = lin.jacobian()                  # whitened [3, 6 + 3 + 1 + 1] in the factor's key order
    assert np.allclose(Jx[0], A[:, :6], rtol=1e-7, atol=1e-7 * np.abs(A).max())
    assert np.allclose(Jp[0], A[:, 6:9], rtol=1e-7, atol=1e-7 * np.abs(A).max())
    assert np.allclose((1 - alpha) * Jt[0], A[:, 9], rtol=1e-7, atol=1e-7 * np.abs(A).max())
    assert np.allclose(alpha * Jt[0], A[:, 10], rtol=1e-7, atol=1e-7 * np.abs(A).max())
    num = _numerical_pose_jacobian(lambda TT: terms(TT[None], p, th)[0][0], T[0])
    assert np.allclose(Jx[0], num, atol=1e-5 * np.abs(num).max())
    eps = 1e-7
    nump = np.stack([(terms(T, p + eps * d, th)[0][0] - terms(T, p - eps * d, th)[0][0]) / (2 * eps)
                     for d in np.eye(3)], axis=1)
    assert np.allclose(Jp[0], nump, atol=1e-5 * np.abs(nump).max())
    numt = (terms(T, p, th + eps)[0][0] - terms(T, p, th - eps)[0][0]) / (2 * eps)
    assert np.allclose(Jt[0], numt, atol=1e-5 * np.abs(numt).max())
    # theta = 0 is the rigid sighting
    e0 = drift_sighting_terms(T, p[None], one, one, z[None], np.zeros(1), c[None], u[None], sigma, None)[0]
    assert np.allclose(e0, sighting_terms(T, p[None], one, one, z[None], sigma, None)[0], atol=1e-12)


def test_live_drift_prior_is_the_batch_graphs():
    """The prior between two knots ``drift_interval`` apart: the batch graph's ``drift_pairs`` (OU AR(1) and
    random walk)."""
    from types import SimpleNamespace

    from dualgrasp_fg.estimate import _graph_core as core
    from dualgrasp_fg.estimate.graph import DriftParams, GraphParams

    for gp in (GraphParams(), GraphParams(drift=DriftParams(model="brownian", interval=0.4)),
               GraphParams(drift=DriftParams(tau=0.2, amplitude=0.01))):
        live = LiveReconstructor(rate=480.0, params=LiveParams(graph=gp))
        prob = SimpleNamespace(drift=True, n_grasps=1, knot_var=[np.array([-1, 0, 1])],
                               knot_t=[np.array([0.0, 1.0, 2.0]) * gp.drift.interval],
                               drift_sigma=gp.drift.amplitude if gp.drift.model == "ou" else gp.drift.rate,
                               drift_tau=gp.drift.tau if gp.drift.model == "ou" else None)
        for _, _, a, var in core.drift_pairs(prob):
            assert np.allclose(live._drift_coeffs(), (a, var), rtol=1e-12)


def test_window_gradient_is_the_cost_gradient_with_drift_knots_and_a_prior():
    """A window problem with drift knots (one fixed at 0), the drift prior, the motion prior and a prior on a
    carried pose, a diode and a knot: its gradient is the central-difference gradient of its cost (poses through
    the right retraction) and its information is symmetric positive definite."""
    from dualgrasp_fg.estimate.graph import GraphParams, NoiseParams
    from dualgrasp_fg.estimate.live import _Drift, _Prior, _Window
    from dualgrasp_fg.geometry import se3_exp

    rng = np.random.default_rng(4)
    n_p, n_d, n_k = 5, 4, 3
    T = np.stack([se3_exp(np.r_[0.1 * i, 0.02 * i, 0.0, 0.01 * i, 0.0, 0.005 * i] + rng.normal(scale=0.01, size=6))
                  for i in range(n_p)])
    t = np.arange(n_p) / 480.0
    P = rng.normal(scale=0.05, size=(n_d, 3))
    K = rng.normal(scale=0.01, size=n_k)
    si = np.repeat(np.arange(n_p), n_d)
    sj = np.tile(np.arange(n_d), n_p)
    S = si.size
    z = np.einsum("sij,sj->si", T[si, :3, :3], P[sj]) + T[si, :3, 3] + rng.normal(scale=0.001, size=(S, 3))
    dr = _Drift.none(S)
    dr.ka = np.where(si < 3, -1, 0)                 # knot 0 of the grasp (fixed) then window knots 0, 1, 2
    dr.kb = np.where(si < 3, 0, np.where(si < 4, 1, 2))
    dr.alpha = rng.random(S)
    dr.c[:] = [0.01, 0.0, 0.02]
    dr.u[:] = [0.0, 0.6, 0.8]
    dr.ia, dr.ib = np.array([-1, 0, 1]), np.array([0, 1, 2])
    dr.a, dr.var = np.full(3, 0.6), np.full(3, 1e-4)
    gp = GraphParams(noise=NoiseParams(robust_k=None, outlier_gate=None))
    Hp = np.diag(rng.uniform(1e2, 1e4, 6 + 3 + 1))
    pr = _Prior(T0=T[:1] @ se3_exp(rng.normal(scale=0.01, size=6)), keys=[0], P0=P[:1] + 0.001,
                H=Hp, g=rng.normal(size=10), kkeys=[(0, 1)], K0=K[:1] + 0.001)
    prior_dofs = np.concatenate([np.arange(6), 6 * n_p + np.arange(3), 6 * n_p + 3 * n_d + np.arange(1)])
    win = _Window(T, t, P, K, si, sj, z, dr, pr, prior_dofs, 1, [], gp, None)
    H, g, cost = win.system(T, P, K, None)
    assert np.isclose(cost, win.cost(T, P, K, None), rtol=1e-12)
    assert np.allclose(H, H.T) and np.all(np.linalg.eigvalsh(H) > 0)
    eps = 1e-6
    num = np.zeros(win.n)
    for c in range(win.n):
        d = np.zeros(win.n)
        d[c] = eps
        num[c] = (win.cost(*win._step(T, P, K, d, 1.0), None) - win.cost(*win._step(T, P, K, -d, 1.0), None)) / (2 * eps)
    assert np.allclose(g, num, rtol=1e-4, atol=1e-6 * np.abs(num).max())


# -- the whole estimator -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def demo():
    return handmade_demo(seconds=8.0, seed=0)


@pytest.fixture(scope="module")
def live_model(demo):
    from dualgrasp_fg.estimate.graph import GraphParams

    rec, _ = demo
    # the white model's covariance, as the batch solves these tests compare with (test_live_errors: the correlated)
    live = LiveReconstructor(rate=rec.rate, params=LiveParams(graph=GraphParams().with_(covariance="white")))
    for s in range(0, rec.n_frames, 48):
        live.push(rec.t[s:s + 48], rec.diodes[s:s + 48], rec.fsr[s:s + 48])
    return live.finish(), live.stats


def test_live_finds_the_grasps(demo, live_model):
    rec, truth = demo
    model, stats = live_model
    assert len(model.grasps) == len(truth["grasps"])
    for g, (h, s0, s1) in zip(model.grasps, truth["grasps"]):
        assert g.hand == h
        assert abs(g.start - s0) <= 2 and abs(g.end - s1) <= 2  # contact_min_frames of hysteresis delay at most
    assert stats.problems == ()


def test_live_final_pose_and_configurations_are_accurate(demo, live_model):
    rec, truth = demo
    model, _ = live_model
    assert model.method == "live"
    assert np.allclose(model.world_T_object[0], np.eye(4), atol=1e-6)  # the gauge
    f = model.frames[-1]
    # the position error at the object itself (CONTRACT: at the centroid of the true contact points)
    c = np.r_[np.mean(truth["diodes_object"][-1][:5], axis=0), 1.0]
    at_object = np.linalg.norm((model.world_T_object[-1] - truth["world_T_objframe"][f]) @ c)
    rot, _ = pose_error(truth["world_T_objframe"][f], model.world_T_object[-1])
    assert at_object < 0.001 and rot < np.deg2rad(1.5), (at_object, np.rad2deg(rot))
    for g, cfg in zip(model.grasps, truth["diodes_object"]):
        err = np.linalg.norm(g.diodes_object[list(RIGID_ROLES)] - cfg[list(RIGID_ROLES)], axis=1)
        assert np.nanmax(err) < 0.002, err
    # its covariance is honest enough to be used: the error within a generous chi-square bound (6 dof)
    D = np.linalg.inv(model.world_T_object[-1]) @ truth["world_T_objframe"][f]
    xi = np.r_[Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]
    nees = float(xi @ np.linalg.solve(model.final_covariance, xi))
    assert nees < 30.0, nees


def test_live_problem_stays_bounded(demo, live_model):
    rec, _ = demo
    _, stats = live_model
    p = LiveParams()
    batch = round(p.batch_seconds * rec.rate)
    assert stats.frames_processed == rec.n_frames
    # a window holds one batch of frames plus the two carried poses, and the diodes and drift knots of at most
    # two grasps (a grasp's knots in a window: the two carried ones and those its new frames reach)
    assert stats.window_poses_max <= batch + 2
    knots = int(np.ceil(p.batch_seconds / p.graph.drift.interval)) + 2
    assert stats.window_dofs_max <= 6 * (batch + 2) + (3 * 8 + knots) * 2
    # (whether it keeps up in wall time is measured by benchmarks/bench_live.py, not asserted on a shared machine)
    assert stats.updates >= stats.held_frames // batch


def test_estimate_live_matches_the_streaming_path(demo, live_model):
    rec, _ = demo
    m2 = estimate_live(rec, chunk_frames=48)
    assert np.allclose(m2.world_T_object, live_model[0].world_T_object, atol=1e-12)


def test_live_without_fsr_is_an_error(demo):
    rec, _ = demo
    import dataclasses

    with pytest.raises(EstimationError, match="FSR"):
        estimate_live(dataclasses.replace(rec, fsr=None))


def _batch(rec, **over):
    from dualgrasp_fg.calibration import DEFAULT_OFFSETS
    from dualgrasp_fg.estimate.graph import GraphParams, estimate_graph
    from dualgrasp_fg.timeline import build_timeline, detect_contacts

    tl = build_timeline(rec, detect_contacts(rec))
    # live's final covariance is the graph's own inverse information: compare with the batch's
    return estimate_graph(rec, tl, DEFAULT_OFFSETS, GraphParams().with_(**{"covariance": "white", **over}))


def _tangent(A, B):
    D = np.linalg.inv(A) @ B
    return np.r_[Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]


def test_live_agrees_with_the_batch_graph_within_its_3_sigma(demo, live_model):
    rec, _ = demo
    model, _ = live_model
    batch = _batch(rec)
    P = batch.final_covariance
    assert P is not None
    assert batch.frames[-1] == model.frames[-1]
    xi = _tangent(batch.world_T_object[-1], model.world_T_object[-1])
    assert np.all(np.abs(xi) <= 3 * np.sqrt(np.diag(P))), (xi, np.sqrt(np.diag(P)))


def test_live_equals_the_batch_solve_of_the_same_model(demo, live_model):
    """The live window solves the default batch graph's model but for the prior's point (GraphParams(): centred
    world, rigid grasps; origin="diodes"): the marginalisation loses only linearisation, so the final pose and its
    covariance agree closely (not just within 3 sigma). Measured: 0.02 sigma, sigma ratios 0.998-1.000."""
    rec, _ = demo
    model, _ = live_model
    assert model.meta["params"]["graph"]["motion"]["origin"] == "diodes"
    assert model.meta["params"]["graph"]["contacts"]["direction"] == "paper"    # live has no surface fit
    batch = _batch(rec, origin="diodes")
    P = batch.final_covariance
    sd = np.sqrt(np.diag(P))
    xi = _tangent(batch.world_T_object[-1], model.world_T_object[-1])
    assert np.all(np.abs(xi) <= 0.2 * sd), xi / sd
    ratio = np.sqrt(np.diag(model.final_covariance)) / sd
    assert np.all(np.abs(ratio - 1.0) < 0.05), ratio
    # the diode sets agree too (the last grasp's, still in the window at the end)
    last_l, last_b = model.grasps[-1], batch.grasps[-1]
    err = np.linalg.norm(last_l.diodes_object[:8] - last_b.diodes_object[:8], axis=1)
    assert np.nanmax(err) < 3 * np.sqrt(np.nanmax(np.trace(last_b.diodes_cov[:8], axis1=1, axis2=2))), err
    assert model.solver.extra["centre_m"] is not None


def test_live_with_drift_knots_equals_the_batch_solve_with_them(demo):
    """With the hand's drift on (GraphParams(drift=True): knots with their OU prior, marginalised with the
    poses; knots every drift_interval from a grasp's start instead of evenly over it, the pivot from the grasp's
    first window) the live final pose is still the batch's to a fraction of its sigma. Measured: 0.02 sigma; the
    standard deviations within 3.7-5.2 % (3.4-4.8 % before the error figures' reference shapes were taken in their
    principal axes: the live covariance follows the measured figures)."""
    from dualgrasp_fg.estimate.graph import DriftParams, GraphParams

    rec, _ = demo
    gp = GraphParams(drift=DriftParams(enabled=True))
    model = estimate_live(rec, params=LiveParams(graph=gp))
    batch = _batch(rec, drift=True, origin="diodes")
    sd = np.sqrt(np.diag(batch.final_covariance))
    xi = _tangent(batch.world_T_object[-1], model.world_T_object[-1])
    assert np.all(np.abs(xi) <= 0.2 * sd), xi / sd
    assert np.all(np.abs(np.sqrt(np.diag(model.final_covariance)) / sd - 1.0) < 0.06)
    assert model.solver.extra["n_drift_knots"] > 0


def _moved(rec, G):
    """The recording seen from a world moved by the rigid transform ``G`` (4x4): every diode ``G · z``."""
    import dataclasses

    return dataclasses.replace(rec, diodes=np.einsum("ij,...j->...i", G[:3, :3], rec.diodes) + G[:3, 3])


def test_live_model_does_not_depend_on_where_the_mocap_origin_is(demo, live_model):
    """Moving the mocap world by a rigid transform ``G`` (3 m away, turned) moves the model with it and changes
    nothing else: poses ``G T G^-1``, object-frame points ``G p`` (the object frame is the world at the first
    held frame), as the centred batch graph (GraphParams.centre). Without centring the solve is not equivariant
    (the motion prior is on body twists, whose translation depends on the origin)."""
    from dualgrasp_fg.estimate.graph import GraphParams, SolverParams

    rec, _ = demo
    model, _ = live_model
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec([0.3, -0.5, 1.1]).as_matrix()
    G[:3, 3] = [2.5, -1.7, 0.9]
    moved = estimate_live(_moved(rec, G))
    assert np.array_equal(moved.frames, model.frames)
    expect = G @ model.world_T_object @ np.linalg.inv(G)
    assert np.allclose(moved.world_T_object, expect, atol=1e-9)
    for a, b in zip(moved.grasps, model.grasps):
        assert np.allclose(a.diodes_object, b.diodes_object @ G[:3, :3].T + G[:3, 3], atol=1e-9, equal_nan=True)
        assert np.allclose(a.contacts, b.contacts @ G[:3, :3].T + G[:3, 3], atol=1e-9, equal_nan=True)
    raw = LiveParams(graph=GraphParams(solver=SolverParams(centre=False)))
    m0, m1 = estimate_live(rec, params=raw), estimate_live(_moved(rec, G), params=raw)
    d = np.abs(m1.world_T_object[-1] - G @ m0.world_T_object[-1] @ np.linalg.inv(G)).max()
    assert d > 1e-4, d  # measured: 2.6e-2 without centring, 1.9e-13 with it


def test_push_rejects_bad_blocks():
    live = LiveReconstructor(rate=480.0)
    with pytest.raises(EstimationError, match="diodes"):
        live.push(np.arange(3) / 480.0, np.zeros((3, 2, 8, 3)), np.zeros((3, 2, 5)))
    live.push(np.arange(3) / 480.0, np.zeros((3, 2, 9, 3)), np.zeros((3, 2, 5)))
    with pytest.raises(EstimationError, match="increase"):
        live.push(np.arange(3) / 480.0, np.zeros((3, 2, 9, 3)), np.zeros((3, 2, 5)))


@pytest.fixture(scope="module")
def sim20():
    import drivers.sim as sim
    from dualgrasp_fg.timeline import build_timeline, detect_contacts

    rec = sim.simulate("bottle", seed=0, duration=20.0)  # default noise: bias, outliers, hand drift, occlusion
    return rec, build_timeline(rec, detect_contacts(rec))


def test_live_matches_the_default_batch_on_a_simulated_recording_with_default_noise(sim20):
    """On the same grasp periods (the batch front end's timeline), the live final pose is the default batch
    graph solve's (GraphParams(): centred, rigid grasps) to a small fraction of its sigma (measured 0.06;
    first-estimate Jacobians: without them this recording gave 4-6.5 sigma; without centring 3.4 sigma off the
    centred batch), and with drift knots on both sides within 1.5 sigma (measured 1.09 with the batch's knot
    spacing, which the given timeline allows, and the pivot once the contacting nails are seen)."""
    from dualgrasp_fg.calibration import DEFAULT_OFFSETS
    from dualgrasp_fg.estimate.graph import DriftParams, GraphParams, estimate_graph

    rec, tl = sim20
    assert len(tl.grasps) >= 4
    for gp, tol in ((GraphParams(), 0.3), (GraphParams(drift=DriftParams(enabled=True)), 1.5)):
        m = estimate_live(rec, params=LiveParams(graph=gp.with_(covariance="white")), timeline=tl)  # as the batch's
        batch = estimate_graph(rec, tl, DEFAULT_OFFSETS, gp.with_(covariance="white"))
        sd = np.sqrt(np.diag(batch.final_covariance))
        xi = _tangent(batch.world_T_object[-1], m.world_T_object[-1])
        assert np.all(np.abs(xi) <= tol * sd), (gp.drift, xi / sd)
        assert np.all(np.abs(np.sqrt(np.diag(m.final_covariance)) / sd - 1.0) < 0.1), gp.drift


@pytest.mark.lsl
def test_live_cli_over_lsl_equals_estimate_live_on_what_it_received(tmp_path):
    """``dualgrasp replay`` -> ``dualgrasp live`` on loopback: the model it writes is ``estimate_live`` of the
    frames it received (``--record``), and its report says it kept up."""
    import json
    import subprocess
    import sys
    import uuid
    from pathlib import Path

    import pylsl  # noqa: F401

    from dualgrasp_fg import load_recording, save_recording
    from dualgrasp_fg.model import load_model

    rec, _ = handmade_demo(seconds=5.0, seed=2)
    src = tmp_path / "src.h5"
    save_recording(rec, src)
    name = f"live{uuid.uuid4().hex[:8]}"
    repo = Path(__file__).resolve().parents[1]
    cli = [sys.executable, "-m", "dualgrasp_fg.cli"]
    live = subprocess.Popen(cli + ["live", "--name", name, "--out", str(tmp_path / "m.json"), "--record",
                                   str(tmp_path / "got.h5"), "--report", str(tmp_path / "r.json"), "--idle", "2",
                                   "--quiet"], cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rp = subprocess.run(cli + ["replay", str(src), "--name", name, "--wait", "30", "--quiet"], cwd=repo,
                        capture_output=True, text=True, timeout=60)
    try:
        _, err = live.communicate(timeout=60)
    finally:
        if live.poll() is None:
            live.kill()
    assert rp.returncode == 0, rp.stderr
    assert live.returncode == 0, err
    got = load_recording(tmp_path / "got.h5")
    assert got.n_frames == rec.n_frames
    model = load_model(tmp_path / "m.json")
    ref = estimate_live(got)
    assert len(model.grasps) == len(ref.grasps) >= 1
    assert np.array_equal(model.frames, ref.frames)
    assert np.allclose(model.world_T_object, ref.world_T_object, atol=1e-9)
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["frames"] == rec.n_frames and report["held_frames"] == len(ref.frames)
    assert report["window_poses_max"] <= round(LiveParams().batch_seconds * rec.rate) + 2


def test_live_cli_fsr_from_a_missing_file_is_one_clear_line(tmp_path, capsys):
    from dualgrasp_fg.cli import main

    rc = main(["live", "--fsr-from", str(tmp_path / "nope.h5"), "--timeout", "0.1", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "nope.h5" in err and len(err.strip().splitlines()) == 1


def test_live_contacts_carry_the_paper_rules_error_as_the_batch_models_it(demo):
    """Live's contact covariances use the batch graph's model of the paper rule's error (``"geometry"``: the
    fixed angle with its pull along the pad, the pad anywhere across a thumbless finger row); ``"fixed"`` gives
    the first-order model. The geometry model adds a positive semi-definite term to every contact's covariance."""
    from dualgrasp_fg.estimate.graph import GraphParams

    rec, _ = demo
    live = LiveReconstructor(rate=rec.rate, params=LiveParams(graph=GraphParams().with_(covariance="white")))
    for s in range(0, rec.n_frames, 48):
        live.push(rec.t[s:s + 48], rec.diodes[s:s + 48], rec.fsr[s:s + 48])
    geo = live.finish()
    live.gp = live.gp.with_(contact_rule_error="fixed")
    fixed = live.snapshot()
    grew = 0
    for a, b in zip(geo.grasps, fixed.grasps):
        assert (a.contact_cov is None) == (b.contact_cov is None)
        if a.contact_cov is None:
            continue
        ok = np.all(np.isfinite(a.contact_cov.reshape(5, -1)), axis=1)
        assert np.array_equal(ok, np.all(np.isfinite(b.contact_cov.reshape(5, -1)), axis=1))
        for j in np.flatnonzero(ok):
            assert np.linalg.eigvalsh(a.contact_cov[j] - b.contact_cov[j]).min() > -1e-15
            grew += np.trace(a.contact_cov[j]) > np.trace(b.contact_cov[j]) * (1 + 1e-9)
    assert grew > 0
