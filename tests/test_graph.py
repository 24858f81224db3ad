"""The graph estimator: Jacobians on the manifold, agreement with gtsam's own factors and optimiser,
exactness, honest covariances, robustness, bad input.

Most tests run on small hand-made recordings (``synthetic``: rigid diode sets on a smoothly moving object,
known truth), so they do not depend on the simulator; one end-to-end test runs the simulator when it is there.
"""

from __future__ import annotations

import dataclasses
import warnings

import gtsam
import numpy as np
import pytest

from dualgrasp_fg import Recording
from dualgrasp_fg import geometry as lie
from dualgrasp_fg.errors import EstimationError
from dualgrasp_fg.estimate import _graph_core as core
from dualgrasp_fg.estimate._graph_problem import build_problem, initial_guess
from dualgrasp_fg.estimate.graph import (
    DriftParams,
    ErrorModel,
    GraphParams,
    GraphWarning,
    HandoverParams,
    NoiseParams,
    SolverParams,
    estimate_graph,
)
from dualgrasp_fg.estimate.gtsam_graph import (
    D,
    P,
    X,
    build_gtsam_graph,
    constant_velocity_factor,
    drift_factor,
    sighting_factor,
)
from dualgrasp_fg.layout import FINGERS
from dualgrasp_fg.timeline import HandGrasp, Timeline, TwoHandState


# ----------------------------------------------------------------------------------------------------------------
# a hand-made demonstration with known truth
# ----------------------------------------------------------------------------------------------------------------
def synthetic(seed=0, rate=120.0, duration=6.0, n_grasps=3, sigma=0.5e-3, drift=0.0, outliers=0.0,
              dropout=0.0, overlap=0.5, motion=1.0):
    """``(recording, timeline, truth)``: a rigid object moved smoothly, held by alternating hands.

    ``truth`` has ``world_T_body`` ``[T, 4, 4]`` and per grasp the diodes in the body frame at the grasp start.
    ``drift`` [rad/√s]: random walk of each hand about its pivot axis (thumb nail -> mean of the index, middle and
    ring nails, through their middle: what the estimator assumes); ``outliers``: fraction of sightings
    replaced by points up to 5 cm away; ``dropout``: fraction of sightings lost.
    """
    rng = np.random.default_rng(seed)
    rng_bad = np.random.default_rng([seed, 1])  # outliers and dropouts: the clean data stay the same
    n = int(round(duration * rate))
    t = np.arange(n) / rate
    # smooth motion: sums of sinusoids
    f = rng.uniform(0.1, 0.5, size=(2, 3, 2))
    ph = rng.uniform(0, 2 * np.pi, size=(2, 3, 2))
    rot = motion * 0.6 * np.sum(np.sin(2 * np.pi * f[0][None] * t[:, None, None] + ph[0][None]), axis=2)
    tra = np.array([0.3, 0.1, 1.0]) + motion * 0.15 * np.sum(np.sin(2 * np.pi * f[1][None] * t[:, None, None] + ph[1][None]), axis=2)
    W = lie.se3_exp(np.concatenate([rot, np.zeros((n, 3))], axis=1))
    W[:, :3, 3] = tra
    # grasps: alternating hands, overlapping by `overlap` seconds
    seg = duration / n_grasps
    grasps, overlaps = [], []
    for k in range(n_grasps):
        s = 0 if k == 0 else int(round((k * seg - overlap / 2) * rate))
        e = n if k == n_grasps - 1 else int(round(((k + 1) * seg + overlap / 2) * rate))
        grasps.append(HandGrasp(k, k % 2, s, e, FINGERS[:4]))
    for k in range(n_grasps - 1):
        a, b = grasps[k], grasps[k + 1]
        overlaps.append(TwoHandState(k, k, k + 1, max(a.start, b.start), min(a.end, b.end)))
    diodes = np.full((n, 2, 9, 3), np.nan)
    shapes_body = []
    for g in grasps:
        centre = rng.normal(size=3)
        centre = 0.08 * centre / np.linalg.norm(centre)
        shape = centre + rng.uniform(-0.05, 0.05, size=(8, 3))
        shapes_body.append(shape)
        fr = np.arange(g.start, g.end)
        fmean = shape[1:4].mean(axis=0)
        c = 0.5 * (shape[0] + fmean)
        u = (fmean - shape[0]) / np.linalg.norm(fmean - shape[0])
        dt = 1.0 / rate
        steps = rng.normal(size=fr.size) * np.sqrt(dt) * drift
        steps[0] = 0.0
        th = np.cumsum(steps)
        R = lie.so3_exp(th[:, None] * u)
        pb = c + np.einsum("nij,kj->nki", R, shape - c)
        pw = np.einsum("nij,nkj->nki", W[fr, :3, :3], pb) + W[fr, None, :3, 3]
        diodes[fr, g.hand, :8] = pw + rng.normal(size=pw.shape) * sigma
        diodes[fr, g.hand, 8] = pw.mean(axis=1) + np.array([0, 0, -0.08]) + 0.01 * np.sin(t[fr])[:, None]
        if outliers:
            m = rng_bad.random((fr.size, 8)) < outliers
            off = rng_bad.uniform(-0.05, 0.05, size=(int(m.sum()), 3))
            sub = diodes[fr, g.hand, :8]
            sub[m] = sub[m] + off
            diodes[fr, g.hand, :8] = sub
        if dropout:
            m = rng_bad.random((fr.size, 8)) < dropout
            sub = diodes[fr, g.hand, :8]
            sub[m] = np.nan
            diodes[fr, g.hand, :8] = sub
    rec = Recording(t=t, diodes=diodes, fsr=None, meta={"source": f"synthetic-{seed}"})
    held = np.zeros(n, bool)
    held[grasps[0].start:grasps[-1].end] = True
    tl = Timeline(tuple(grasps), tuple(overlaps), np.zeros((n, 2, 5), bool), held, t.copy())
    return rec, tl, {"world_T_body": W, "shapes_body": shapes_body}


def truth_objframe(truth, f0=0):
    W = truth["world_T_body"]
    return W @ lie.inverse_pose(W[f0])[None]


def pose_errors(model, truth):
    Tt = truth_objframe(truth, model.frames[0])[model.frames]
    E = lie.pose_between(model.world_T_object, Tt)
    xi = lie.se3_log(E)
    return xi


OFFSETS = np.full((2, 5), 0.011)


# ----------------------------------------------------------------------------------------------------------------
# Lie helpers against gtsam
# ----------------------------------------------------------------------------------------------------------------
def test_lie_maps_match_gtsam():
    rng = np.random.default_rng(1)
    xis = np.concatenate([rng.normal(size=(20, 6)), 1e-7 * rng.normal(size=(5, 6)),
                          np.c_[rng.normal(size=(5, 3)) / 1e3 * 0 + np.array([[3.1, 0.1, 0.0]] * 5), rng.normal(size=(5, 3))]])
    for xi in xis:
        T = gtsam.Pose3.Expmap(xi)
        np.testing.assert_allclose(lie.se3_exp(xi), T.matrix(), atol=1e-12)
        np.testing.assert_allclose(lie.se3_log(T.matrix()), gtsam.Pose3.Logmap(T), atol=1e-9)
        np.testing.assert_allclose(lie.se3_ad(xi), gtsam.Pose3.adjointMap_(xi), atol=1e-15)
    for scale, tol in ((0.05, 1e-12), (0.3, 1e-6)):
        for xi in scale * rng.normal(size=(10, 6)):
            np.testing.assert_allclose(lie.se3_right_jacobian_inv(xi), gtsam.Pose3.LogmapDerivative(xi), atol=tol)
    for xi in 0.5 * rng.normal(size=(10, 6)):
        np.testing.assert_allclose(lie.so3_right_jacobian(xi[:3]), gtsam.Rot3.ExpmapDerivative(xi[:3]), atol=1e-12)
    # batched = one at a time
    Tb = lie.se3_exp(xis)
    np.testing.assert_allclose(lie.se3_log(Tb), np.array([gtsam.Pose3.Logmap(gtsam.Pose3(T)) for T in Tb]), atol=1e-9)


def _num_jac(f, x0, retract, dim, h=1e-6):
    """Central differences of ``f`` through ``retract(x0, d)`` (gtsam's numericalDerivative habit)."""
    y0 = f(x0)
    J = np.zeros((y0.size, dim))
    for k in range(dim):
        d = np.zeros(dim)
        d[k] = h
        J[:, k] = (f(retract(x0, d)) - f(retract(x0, -d))).ravel() / (2 * h)
    return J


def _custom_jacobians(factor, values):
    lin = factor.linearize(values)
    A, b = lin.jacobian()
    # undo the whitening: gtsam returns whitened [A | b]
    return A, b


def test_sighting_factor_jacobians_numerical_and_transformFrom():
    rng = np.random.default_rng(2)
    for _trial in range(5):
        T = gtsam.Pose3.Expmap(rng.normal(size=6))
        p = rng.normal(size=3) * 0.1
        z = T.transformFrom(p) + rng.normal(size=3) * 1e-3
        c = p + rng.normal(size=3) * 0.03
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        dv = 0.05 * rng.normal(size=1)
        dv2 = 0.05 * rng.normal(size=1)
        f = sighting_factor(X(0), P(0, 0), z, 1.0, None, drift_keys=(D(0, 0), D(0, 1)), alpha=0.3, centroid=c,
                            axis=u)
        vals = gtsam.Values()
        vals.insert(X(0), T)
        vals.insert(P(0, 0), p)
        vals.insert(D(0, 0), dv)
        vals.insert(D(0, 1), dv2)
        A, _ = _custom_jacobians(f, vals)

        def err(v, f=f):
            return f.unwhitenedError(v)

        def retract_key(key, kind):
            def r(v, d):
                out = gtsam.Values(v)
                if kind == "pose":
                    out.update(key, v.atPose3(key).retract(d))
                elif kind == "point":
                    out.update(key, v.atPoint3(key) + d)
                else:
                    out.update(key, v.atVector(key) + d)
                return out
            return r

        Jn = np.hstack([
            _num_jac(err, vals, retract_key(X(0), "pose"), 6),
            _num_jac(err, vals, retract_key(P(0, 0), "point"), 3),
            _num_jac(err, vals, retract_key(D(0, 0), "vec"), 1),
            _num_jac(err, vals, retract_key(D(0, 1), "vec"), 1),
        ])
        np.testing.assert_allclose(A, Jn, atol=1e-7)
        # without drift the factor is Pose3.transformFrom: compare with gtsam's built-in Jacobians
        f0 = sighting_factor(X(0), P(0, 0), z, 1.0)
        v0 = gtsam.Values()
        v0.insert(X(0), T)
        v0.insert(P(0, 0), p)
        A0, _ = _custom_jacobians(f0, v0)
        H1 = np.zeros((3, 6), order="F")
        H2 = np.zeros((3, 3), order="F")
        w = T.transformFrom(p, H1, H2)
        np.testing.assert_allclose(f0.unwhitenedError(v0), w - z, atol=1e-12)
        np.testing.assert_allclose(A0, np.hstack([H1, H2]), atol=1e-12)


def test_constant_velocity_factor_jacobians_and_between_factor():
    rng = np.random.default_rng(3)
    for _ in range(5):
        T0 = gtsam.Pose3.Expmap(rng.normal(size=6))
        T1 = T0.compose(gtsam.Pose3.Expmap(0.05 * rng.normal(size=6)))
        T2 = T1.compose(gtsam.Pose3.Expmap(0.05 * rng.normal(size=6)))
        f = constant_velocity_factor(X(0), X(1), X(2), 0.01, 0.012, (1.0, 1.0))
        v = gtsam.Values()
        for k, T in enumerate((T0, T1, T2)):
            v.insert(X(k), T)
        lin = f.linearize(v)
        A, _ = lin.jacobian()
        sig = np.sqrt(np.ones(6) * (0.01 + 0.012) / 3)
        A = A * sig[:, None]  # unwhiten

        def rk(key):
            def r(vals, d):
                out = gtsam.Values(vals)
                out.update(key, vals.atPose3(key).retract(d))
                return out
            return r

        def err(vals, f=f):
            return f.unwhitenedError(vals)

        Jn = np.hstack([_num_jac(err, v, rk(X(k)), 6) for k in range(3)])
        np.testing.assert_allclose(A, Jn, atol=1e-6)
        # the velocity terms are gtsam's BetweenFactorPose3 (identity measurement) scaled by 1/dt
        bf = gtsam.BetweenFactorPose3(X(1), X(2), gtsam.Pose3(), gtsam.noiseModel.Unit.Create(6))
        bf0 = gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(), gtsam.noiseModel.Unit.Create(6))
        np.testing.assert_allclose(f.unwhitenedError(v), bf.unwhitenedError(v) / 0.012 - bf0.unwhitenedError(v) / 0.01,
                                   atol=1e-10)
        Ab, _ = bf.linearize(v).jacobian()  # columns X1, X2
        np.testing.assert_allclose(A[:, 12:18], Ab[:, 6:12] / 0.012, atol=1e-8)


# ----------------------------------------------------------------------------------------------------------------
# the batch linearisation equals gtsam's linearisation of the same graph
# ----------------------------------------------------------------------------------------------------------------
def _small_problem(drift=True, seed=4, errors=None):
    rec, tl, truth = synthetic(seed=seed, rate=40.0, duration=3.0, n_grasps=2, sigma=1e-3, drift=0.02,
                               outliers=0.02)
    params = GraphParams(noise=NoiseParams(sigma=1e-3, errors=errors), drift=DriftParams(enabled=drift, interval=0.6),
                         solver=SolverParams(max_piece=16))
    T0, shapes = initial_guess(rec, tl, params)
    rng = np.random.default_rng(seed)
    # perturb so that the residuals are not tiny
    T0 = T0 @ lie.se3_exp(np.r_[np.zeros((1, 6)), 1e-3 * rng.normal(size=(T0.shape[0] - 1, 6))])
    prob, _ = build_problem(rec, tl, params, init_shapes=shapes)
    Pv = np.array([shapes[g][d] for g, d in zip(prob.var_g, prob.var_d)])
    K = 0.01 * rng.normal(size=prob.n_knot)
    st = core.State(T0, Pv, K)
    return rec, tl, params, prob, st, shapes


@pytest.mark.parametrize("drift,slow", [(False, False), (True, False), (False, True)])
def test_batch_linearization_equals_gtsam(drift, slow):
    """With ``slow``, a told error model whose slowly varying part dominates: the sightings' series weights
    (``NoiseParams.weights``) are far from 1, and gtsam sees them through each factor's robust loss
    (:func:`~dualgrasp_fg.estimate.factors.weighted_huber` as an ``mEstimator.Custom``)."""
    errors = ErrorModel(white=2e-4, slow=1e-3, tau=0.5) if slow else None
    rec, tl, params, prob, st, shapes = _small_problem(drift, errors=errors)
    if slow:
        assert prob.s_weight is not None and prob.s_weight.max() > 5 * prob.s_weight.min()
    # gtsam graph at the same values
    graph, values, prob2 = build_gtsam_graph(rec, tl, params, world_T_object=st.T, shapes=shapes,
                                             centroids=prob.centroid, axes=prob.axis, gauge=False)
    for j, (g, d) in enumerate(zip(prob.var_g, prob.var_d)):
        values.update(P(g, d), st.P[j])
    for g in range(prob.n_grasps):
        for k, kv in enumerate(prob.knot_var[g]):
            if kv >= 0 and values.exists(D(g, k)):
                values.update(D(g, k), np.array([st.K[kv]]))
    lin = core.linearize(prob, st, None, prob.fg_columns())
    # the batch fixes frame 0 (gauge); gtsam has no gauge prior here: the cost is the same
    assert lin.cost == pytest.approx(graph.error(values), rel=1e-10)
    # dense normal equations from gtsam, in our variable order
    order = gtsam.Ordering()
    keys = [X(i) for i in range(prob.N)] + [P(g, d) for g, d in zip(prob.var_g, prob.var_d)]
    kn = []
    for g in range(prob.n_grasps):
        for k, kv in enumerate(prob.knot_var[g]):
            if kv >= 0:
                kn.append((kv, D(g, k)))
    keys += [k for _, k in sorted(kn)]
    for k in keys:
        order.push_back(k)
    Hg, eta = graph.linearize(values).hessian(order)
    # ours, dense
    N, M = prob.N, prob.M
    H = np.zeros((6 * N + M, 6 * N + M))
    g = np.zeros(6 * N + M)
    for i in range(N):
        H[6 * i:6 * i + 6, 6 * i:6 * i + 6] += lin.D[i]
        if i + 1 < N:
            H[6 * i:6 * i + 6, 6 * i + 6:6 * i + 12] += lin.O1[i]
            H[6 * i + 6:6 * i + 12, 6 * i:6 * i + 6] += lin.O1[i].T
        if i + 2 < N:
            H[6 * i:6 * i + 6, 6 * i + 12:6 * i + 18] += lin.O2[i]
            H[6 * i + 12:6 * i + 18, 6 * i:6 * i + 6] += lin.O2[i].T
    g[:6 * N] = lin.gf.ravel()
    for f in range(prob.fg_i.size):
        i = prob.fg_i[f]
        ok = lin.Bcols[f] >= 0
        c = 6 * N + lin.Bcols[f][ok]
        H[6 * i:6 * i + 6, c] += lin.B[f][:, ok]
        H[c, 6 * i:6 * i + 6] += lin.B[f][:, ok].T
    H[6 * N:, 6 * N:] += lin.Hyy.toarray()
    g[6 * N:] = lin.gy
    # compare away from frame 0 (clamped by the gauge in ours)
    sl = slice(6, None)
    np.testing.assert_allclose(H[sl, sl], Hg[sl, sl], rtol=1e-7, atol=1e-6 * np.abs(Hg).max())
    np.testing.assert_allclose(g[sl], -eta[sl], rtol=1e-7, atol=1e-6 * np.abs(eta).max())


def test_structured_solve_equals_dense_solve():
    rec, tl, params, prob, st, shapes = _small_problem(True)
    lin = core.linearize(prob, st, None, prob.fg_columns())
    dxi, dy, _ = core.solve_step(prob, lin)
    H = _dense_information(prob, lin)
    g = np.r_[lin.gf.ravel(), lin.gy]
    ref = np.linalg.solve(H, -g)
    np.testing.assert_allclose(np.r_[dxi.ravel(), dy], ref, atol=1e-9 * np.abs(ref).max())
    assert len(prob.pieces) >= 3  # the test exercises the separators


def _dense_information(prob, lin):
    N, M = prob.N, prob.M
    H = np.zeros((6 * N + M, 6 * N + M))
    for i in range(N):
        H[6 * i:6 * i + 6, 6 * i:6 * i + 6] += lin.D[i]
        if i + 1 < N:
            H[6 * i:6 * i + 6, 6 * i + 6:6 * i + 12] += lin.O1[i]
            H[6 * i + 6:6 * i + 12, 6 * i:6 * i + 6] += lin.O1[i].T
        if i + 2 < N:
            H[6 * i:6 * i + 6, 6 * i + 12:6 * i + 18] += lin.O2[i]
            H[6 * i + 12:6 * i + 18, 6 * i:6 * i + 6] += lin.O2[i].T
    for f in range(prob.fg_i.size):
        i = prob.fg_i[f]
        ok = lin.Bcols[f] >= 0
        c = 6 * N + lin.Bcols[f][ok]
        H[6 * i:6 * i + 6, c] += lin.B[f][:, ok]
        H[c, 6 * i:6 * i + 6] += lin.B[f][:, ok].T
    H[6 * N:, 6 * N:] += lin.Hyy.toarray()
    return H


def test_frame_and_reduced_covariances_equal_the_dense_inverse():
    """Every frame's covariance (block Takahashi recursion on the piece factors plus the reduced-system
    correction) and the joint marginals of the globals are blocks of the inverse of the full information."""
    rec, tl, params, prob, st, shapes = _small_problem(True)
    lin = core.linearize(prob, st, None, prob.fg_columns())
    _, _, fact = core.solve_step(prob, lin)
    H = _dense_information(prob, lin)
    N = prob.N
    Sig = np.linalg.inv(H[6:, 6:])           # frame 0 is the gauge (fixed)
    nS = 6 * int(prob.sep.sum())
    cov = core.interior_frame_covariances(prob, fact, nS, lin)
    ref = np.array([Sig[6 * (i - 1):6 * i, 6 * (i - 1):6 * i] for i in range(1, N)])
    np.testing.assert_allclose(cov[1:], ref, rtol=1e-7, atol=1e-12 * np.abs(ref).max())
    g = 1
    vars_g = prob.shape_index[g][prob.shape_index[g] >= 0]
    dofs = (3 * vars_g[:, None] + np.arange(3)).ravel()
    (sg,) = core.reduced_marginals(fact, [nS + dofs])
    rows = 6 * (N - 1) + dofs
    np.testing.assert_allclose(sg, Sig[np.ix_(rows, rows)], rtol=1e-7, atol=1e-12 * np.abs(sg).max())
    assert len(prob.pieces) >= 3 and max(b - a for a, b in prob.pieces) > 3


def test_frame_covariances_hold_over_long_pieces_the_motion_prior_dominates():
    """The pieces' diagonal blocks of ``A^-1`` over hundreds of frames whose information is mostly the motion
    prior's (second differences weighted ``w``, against a sighting share of 1-10 % of ``w``, as at 480 Hz): the
    dense inverse's blocks, each positive definite. The band-only Takahashi recursion, exact in exact arithmetic,
    grew a rounding error by about 1.8 per frame there (1e41 over this piece)."""
    from types import SimpleNamespace

    from dualgrasp_fg.estimate import _graph_solve as gs

    rng = np.random.default_rng(7)
    N = 303
    w = 1e6 * (1.0 + 0.2 * rng.random(N))
    Q = np.linalg.qr(rng.normal(size=(N, 6, 6)))[0]
    D = Q @ (w[:, None, None] * np.eye(6) * rng.uniform(0.01, 0.1, (N, 1, 6))) @ np.swapaxes(Q, 1, 2)
    O1, O2 = np.zeros((N - 1, 6, 6)), np.zeros((N - 2, 6, 6))
    for r in range(N - 2):                                    # w_r (x_r - 2 x_r+1 + x_r+2)^2
        for x, c in enumerate((1.0, 4.0, 1.0)):
            D[r + x] += w[r] * c * np.eye(6)
        O1[r] -= 2.0 * w[r] * np.eye(6)
        O1[r + 1] -= 2.0 * w[r] * np.eye(6)
        O2[r] += w[r] * np.eye(6)
    lin = SimpleNamespace(D=D, O1=O1, O2=O2)
    m = 301                                                   # odd: the pair recursion pads one frame
    n = np.array([301, 150])
    a = np.array([1, 2])
    fr = a[:, None] + np.arange(m)[None, :]
    valid = np.arange(m)[None, :] < n[:, None]
    bt = SimpleNamespace(fr=np.where(valid, fr, 0), valid=valid, n=n, a=a)
    fac = gs._factor_batch(None, lin, bt)
    got = gs._takahashi_diag(fac)
    for q in range(2):
        k = int(n[q])
        A = np.zeros((6 * k, 6 * k))
        for j in range(k):
            f = a[q] + j
            A[6 * j:6 * j + 6, 6 * j:6 * j + 6] = D[f]
            if j + 1 < k:
                A[6 * j:6 * j + 6, 6 * j + 6:6 * j + 12] = O1[f]
                A[6 * j + 6:6 * j + 12, 6 * j:6 * j + 6] = O1[f].T
            if j + 2 < k:
                A[6 * j:6 * j + 6, 6 * j + 12:6 * j + 18] = O2[f]
                A[6 * j + 12:6 * j + 18, 6 * j:6 * j + 6] = O2[f].T
        Ai = np.linalg.inv(A)
        ref = np.array([Ai[6 * j:6 * j + 6, 6 * j:6 * j + 6] for j in range(k)])
        np.testing.assert_allclose(got[q, :k], ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
        assert np.linalg.eigvalsh(got[q, :k]).min() > 0


def test_ou_drift_prior_is_the_exact_ar1_discretisation():
    """The drift prior between knots is theta_b = a theta_a + w, a = exp(-dt/tau), var w = s^2 (1 - a^2):
    its stationary variance is s^2 whatever the knot spacing; the random walk option keeps var w = q dt."""
    rec, tl, params, prob, st, shapes = _small_problem(True)
    pairs = core.drift_pairs(prob)
    assert pairs and prob.drift_tau == params.drift.tau
    s2 = params.drift.amplitude ** 2
    kt = prob.knot_t[0]
    for (_va, _vb, a, var), dt in zip(pairs, np.diff(kt)):
        assert a == pytest.approx(np.exp(-dt / params.drift.tau))
        # a stationary state stays stationary: a^2 s^2 + var = s^2
        assert a * a * s2 + var == pytest.approx(s2)
    rw = dataclasses.replace(params, drift=dataclasses.replace(params.drift, model="brownian"))
    prob_rw, _ = build_problem(rec, tl, rw, init_shapes=shapes)
    for (_va, _vb, a, var), dt in zip(core.drift_pairs(prob_rw), np.diff(kt)):
        assert a == 1.0 and var == pytest.approx(rw.drift.rate ** 2 * dt)
    # the gtsam factor of the same prior: error and Jacobians
    f = drift_factor(D(0, 1), D(0, 2), 0.8, 0.01)
    v = gtsam.Values()
    v.insert(D(0, 1), np.array([0.3]))
    v.insert(D(0, 2), np.array([0.1]))
    assert f.error(v) == pytest.approx(0.5 * ((0.1 - 0.8 * 0.3) / 0.01) ** 2)
    J = f.linearize(v).jacobian()[0]
    np.testing.assert_allclose(J, np.array([[-0.8, 1.0]]) / 0.01)
    with pytest.raises(EstimationError, match="DriftParams.model must be"):
        GraphParams(drift=DriftParams(model="spline"))


def test_initial_guess_drops_spiking_fits():
    """A few consecutive per-frame fits thrown far off (a swapped diode on a three-diode frame) are detected by
    the median of their neighbours and replaced by interpolation; a smooth fast motion is not flagged."""
    from dualgrasp_fg.estimate._graph_problem import _spikes

    n = 400
    t = np.arange(n) / 480.0
    xi = np.zeros((n, 6))
    xi[:, 2] = 2.5 * t            # 2.5 rad/s about z
    xi[:, 3] = 0.8 * t            # 0.8 m/s
    T = lie.se3_exp(xi)
    have = np.ones(n, bool)
    have[::7] = False
    assert not _spikes(T, have, t).any()
    bad = np.array([100, 101, 102, 103, 250])
    T2 = T.copy()
    T2[bad] = T2[bad] @ lie.se3_exp(np.array([[0.0, 2.8, 0.0, 0.05, 0.0, 0.0]]))
    T2[300] = T2[300] @ lie.se3_exp(np.array([[0.0, 0.0, 0.0, 0.0, 0.03, 0.0]]))   # 3 cm off, same angle
    flagged = np.flatnonzero(_spikes(T2, have, t))
    np.testing.assert_array_equal(flagged, np.r_[bad, 300])


# ----------------------------------------------------------------------------------------------------------------
# the estimator
# ----------------------------------------------------------------------------------------------------------------
def test_noise_free_is_exact():
    rec, tl, truth = synthetic(seed=5, rate=100.0, duration=5.0, n_grasps=3, sigma=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", GraphWarning)
        # told that the noise is tiny and that the hands do not drift, the estimator reproduces the truth
        m = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=NoiseParams(sigma=1e-5), drift=DriftParams(enabled=False)))
    xi = pose_errors(m, truth)
    assert np.abs(xi).max() < 1e-6
    W0 = truth["world_T_body"][0]
    for ge, sb in zip(m.grasps, truth["shapes_body"]):
        true_obj = sb @ W0[:3, :3].T + W0[:3, 3]
        np.testing.assert_allclose(ge.diodes_object[:8], true_obj, atol=1e-6)
    # the initial guess is already exact here, so the Gauss-Newton model predicts no decrease: 0 steps is right
    assert m.solver.converged and m.solver.final_error <= m.solver.initial_error
    np.testing.assert_allclose(m.world_T_object[0], np.eye(4), atol=1e-12)


def test_matches_gtsam_optimizer_on_a_small_recording():
    rec, tl, truth = synthetic(seed=6, rate=30.0, duration=3.0, n_grasps=2, sigma=1e-3, drift=0.02)
    # estimate_graph solves in a world centred at the object (graph._centre with origin="diodes"); give it one that
    # already is, so that gtsam's graph below is the very same problem
    from dualgrasp_fg.estimate.graph import MotionParams, _centre

    rec = rec.with_diodes(np.asarray(rec.diodes) - _centre(rec, tl))
    # the covariance compared is the graph's own inverse information (covariance="white"), which gtsam computes
    params = GraphParams(noise=NoiseParams(sigma=1e-3, outlier_gate=None, covariance="white"),
                         motion=MotionParams(origin="diodes"),
                         drift=DriftParams(enabled=True, interval=1.0), solver=SolverParams(rel_tol=1e-12))
    m = estimate_graph(rec, tl, OFFSETS, params)
    # same centroids as the batch solve: rebuild with those of its problem
    T0, shapes = initial_guess(rec, tl, params)
    probb, _ = build_problem(rec, tl, params, init_shapes=shapes)
    graph, values, prob = build_gtsam_graph(rec, tl, params, world_T_object=T0, shapes=shapes,
                                            centroids=probb.centroid, axes=probb.axis)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setRelativeErrorTol(1e-14)
    lm.setAbsoluteErrorTol(1e-14)
    lm.setMaxIterations(100)
    res = gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()
    Tg = np.array([res.atPose3(X(i)).matrix() for i in range(prob.N)])
    np.testing.assert_allclose(m.world_T_object, Tg, atol=2e-8)
    assert m.solver.final_error == pytest.approx(graph.error(res), rel=1e-6)
    # the final pose's marginal covariance agrees with gtsam's Marginals
    marg = gtsam.Marginals(graph, res)
    np.testing.assert_allclose(m.final_covariance, marg.marginalCovariance(X(prob.N - 1)), rtol=1e-4,
                               atol=1e-12)
    g = 1
    d = int(np.flatnonzero(prob.shape_index[g] >= 0)[0])
    np.testing.assert_allclose(m.grasps[g].diodes_cov[d], marg.marginalCovariance(P(g, d)), rtol=1e-4, atol=1e-14)


def test_frame_covariances_match_final_and_grow_in_gaps():
    rec, tl, truth = synthetic(seed=7, rate=60.0, duration=4.0, n_grasps=2, sigma=1e-3)
    d = np.array(rec.diodes)
    gap = slice(100, 130)           # 0.5 s with no sighting of the holding hand
    d[gap] = np.nan
    rec = rec.with_diodes(d)
    p_all = GraphParams(noise=NoiseParams(sigma=1e-3), solver=SolverParams(frame_covariances=True, max_piece=20),
                        handover=HandoverParams(max_bridge=0.2))
    with pytest.warns(GraphWarning, match="fewer than three diodes"):
        m = estimate_graph(rec, tl, OFFSETS, p_all)
    m1 = estimate_graph(rec, tl, OFFSETS, p_all.with_(frame_covariances=False, max_bridge=5.0))
    np.testing.assert_allclose(m.final_covariance, m1.final_covariance, rtol=1e-8)
    c = m.covariance
    assert np.all(np.isfinite(c))
    tr = np.trace(c[:, 3:, 3:], axis1=1, axis2=2)
    assert tr[115] > 20 * np.median(tr[20:90])
    assert np.all(np.linalg.eigvalsh(c[1:]) > 0)


def test_outliers_do_not_pull():
    kw = dict(seed=8, rate=100.0, duration=4.0, n_grasps=2, sigma=0.5e-3)
    rec0, tl, truth = synthetic(**kw)
    rec1, _, _ = synthetic(outliers=0.01, **kw)
    m0 = estimate_graph(rec0, tl, OFFSETS)
    m1 = estimate_graph(rec1, tl, OFFSETS)
    # the final position error at the object (the first held frame's diode centroid, in the object frame),
    # not at the object frame's origin, which is the world origin a metre away
    from dualgrasp_fg.estimate.graph import _centre

    c = np.r_[_centre(rec0, tl), 1.0]
    Tt = truth_objframe(truth, m0.frames[0])[m0.frames[-1]]

    def err(m):
        return float(np.linalg.norm((m.world_T_object[-1] @ c - Tt @ c)[:3]))

    e0, e1 = err(m0), err(m1)
    assert m1.solver.extra["n_rejected"] > 0
    assert e1 < 1.5 * e0 + 2e-5
    plain = estimate_graph(rec1, tl, OFFSETS, GraphParams(noise=NoiseParams(robust_k=None, outlier_gate=None)))
    assert err(plain) > 1.5 * e1  # plain least squares is pulled by the outliers (1.7x here)


def test_drift_is_modelled():
    kw = dict(seed=9, rate=100.0, duration=6.0, n_grasps=3, sigma=0.3e-3, drift=0.01)
    rec, tl, truth = synthetic(**kw)
    m = estimate_graph(rec, tl, OFFSETS,
                       GraphParams(noise=NoiseParams(sigma=0.3e-3), drift=DriftParams(enabled=True, rate=0.01)))
    assert m.solver.extra["n_drift_knots"] > 0
    assert m.solver.converged


def test_chain_break_and_too_few_diodes_are_named():
    rec, tl, truth = synthetic(seed=10, rate=50.0, duration=3.0, n_grasps=2)
    d = np.array(rec.diodes)
    g1 = tl.grasps[1]
    d[g1.start:g1.end, g1.hand, 2:8] = np.nan
    with pytest.raises(EstimationError, match=r"grasp 1 \(right hand, t=.*only 2 rigid diodes"):
        estimate_graph(rec.with_diodes(d), tl, OFFSETS)
    # the new hand hidden through the overlap and 0.2 s beyond: a weak handover, named with times
    d = np.array(rec.diodes)
    o = tl.overlaps[0]
    d[o.start:o.end + 10, g1.hand] = np.nan
    with pytest.raises(EstimationError, match=r"weak handover from grasp 0 .* across 0\.2\d\d s"):
        estimate_graph(rec.with_diodes(d), tl, OFFSETS)
    # ... hidden through the overlap only: the prior bridges the one frame to its end, with a warning
    d = np.array(rec.diodes)
    d[o.start:o.end, g1.hand] = np.nan
    with pytest.warns(GraphWarning, match=r"weak handover from grasp 0 .* across 0\.020 s"):
        estimate_graph(rec.with_diodes(d), tl, OFFSETS)
    bad = Timeline((tl.grasps[0], dataclasses.replace(tl.grasps[1], start=tl.grasps[0].end + 5)), (), tl.contacts,
                   tl.held, tl.times)
    with pytest.raises(EstimationError, match="chain break: grasp 0"):
        estimate_graph(rec, bad, OFFSETS)


def test_weak_handovers_are_named_and_handled_as_asked():
    from dualgrasp_fg.estimate.graph import weak_handovers

    rec, tl, truth = synthetic(seed=12, rate=60.0, duration=6.0, n_grasps=3)
    o, g0 = tl.overlaps[0], tl.grasps[0]
    d = np.array(rec.diodes)
    # the old hand shows one rigid diode from 0.2 s before the first two-hand state to its end
    d[o.start - 12:g0.end, g0.hand, 1:8] = np.nan
    weak_rec = rec.with_diodes(d)
    assert weak_handovers(rec, tl) == []
    (w,) = weak_handovers(weak_rec, tl)
    assert (w["first"], w["second"], w["old_shows"]) == (0, 1, 1) and w["gap_s"] == pytest.approx(13 / 60.0)
    # default: an error that names the handover, the gap and the ways out
    with pytest.raises(EstimationError, match=r"weak handover from grasp 0 \(.* hand\) to grasp 1 .*at most 1 of "
                       r"the .* hand.*across 0\.21\d s.*on_weak_handover='longest'"):
        estimate_graph(weak_rec, tl, OFFSETS)
    # longest: grasps 1..2 are solved, grasp 0 is left out and said so
    with pytest.warns(GraphWarning, match=r"timeline grasps 1\.\.2, .* are solved as the model's grasps 0\.\.1.*"
                                          r"timeline grasps 0 are left out"):
        m = estimate_graph(weak_rec, tl, OFFSETS, GraphParams(handover=HandoverParams(on_weak_handover="longest")))
    assert len(m.grasps) == 2 and m.frames[0] == tl.grasps[1].start
    assert m.solver.extra["timeline_grasps"] == [1, 2] and "left out" in m.solver.extra["notes"][0]
    xi = pose_errors(m, truth)
    assert np.abs(xi[-1, :3]).max() < 0.02
    # the mirror: weak at the last handover, the run (grasps 0..1) ends where grasp 1's hand last shows three
    # diodes, not where the prior alone would carry it
    o1, g1 = tl.overlaps[1], tl.grasps[1]
    d2 = np.array(rec.diodes)
    d2[o1.start - 12:g1.end, g1.hand, 1:8] = np.nan
    m = estimate_graph(rec.with_diodes(d2), tl, OFFSETS, GraphParams(handover=HandoverParams(on_weak_handover="longest")))
    assert m.solver.extra["timeline_grasps"] == [0, 1]
    assert m.frames[-1] == o1.start - 13
    xi = pose_errors(m, truth)
    assert np.abs(xi[-1, :3]).max() < 0.02
    # bridge: solved across the gap, with the warning
    with pytest.warns(GraphWarning, match="bridged by the motion prior as asked"):
        m = estimate_graph(weak_rec, tl, OFFSETS, GraphParams(handover=HandoverParams(on_weak_handover="bridge")))
    assert len(m.grasps) == 3 and any("weak handover" in x for x in m.solver.extra["warnings"])
    # a gap within max_handover_gap is bridged with a warning
    with pytest.warns(GraphWarning, match=r"the motion prior bridges it \(within max_handover_gap=0\.3 s\)"):
        estimate_graph(weak_rec, tl, OFFSETS, GraphParams(handover=HandoverParams(max_handover_gap=0.3)))
    # an intact recording gives no such warning
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        estimate_graph(rec, tl, OFFSETS)
    assert not [x for x in caught if "weak handover" in str(x.message)]
    # a solve cut short says so
    with pytest.warns(GraphWarning, match="stopped after 1 iterations without converging"):
        m = estimate_graph(rec, tl, OFFSETS, GraphParams(solver=SolverParams(max_iterations=1, gate_after=1),
                                                         noise=NoiseParams(outlier_gate=None)))
    assert not m.solver.converged


def test_noisier_sightings_than_sigma_are_reported():
    rec, tl, _ = synthetic(seed=13, rate=60.0, duration=4.0, n_grasps=2, sigma=2e-3)
    with pytest.warns(GraphWarning, match=r"per-axis sigma of [12]\.\d\d mm, \d\.\d times GraphParams\.noise\.sigma=0\.50 mm"):
        m = estimate_graph(rec, tl, OFFSETS)
    assert m.solver.extra["sigma_hat_m"] == pytest.approx(2e-3, rel=0.2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=NoiseParams(sigma=2e-3)))
    assert not [w for w in caught if "scatter" in str(w.message)]
    assert m.solver.extra["sigma_hat_m"] == pytest.approx(2e-3, rel=0.2)


def test_diodes_in_a_row_and_a_diode_seen_only_beside_them_do_not_fix_the_rotation():
    from dualgrasp_fg.estimate.graph import pinned_frames

    n = 200
    t = np.arange(n) / 100.0
    shape = np.array([[0.0, 0.03, 0.02],                          # a thumb, off the row
                      [0.00, 0, 0], [0.02, 0, 0.0005], [0.04, 0, 0], [0.06, 0, 0.0005],  # four nails in a row
                      [0.01, -0.06, 0.0], [0.05, -0.07, 0.01], [0.03, -0.09, 0.0], [0.03, -0.08, -0.05]])
    diodes = np.full((n, 2, 9, 3), np.nan)
    diodes[:, 0] = shape + 0.5  # held still: the geometry is what matters
    diodes[:100, 0, 0] = np.nan       # the thumb hidden while the back of the hand is seen ...
    diodes[100:, 0, 5:8] = np.nan     # ... and the back hidden once the thumb appears
    rec = Recording(t=t, diodes=diodes, fsr=None, meta={"source": "row"})
    g = HandGrasp(0, 0, 0, n, tuple(FINGERS))
    held = np.ones(n, bool)
    tl = Timeline((g,), (), np.zeros((n, 2, 5), bool), held, t.copy())
    pin = pinned_frames(rec, tl)
    assert pin[:100].all() and not pin[100:].any()
    # once the thumb is also seen beside the back of the hand, its place is known and it fixes the rotation
    d2 = diodes.copy()
    d2[40:60, 0, 0] = shape[0] + 0.5
    assert pinned_frames(rec.with_diodes(d2), tl).all()
    # without the back diodes' frames the row alone (0.2 mm off its line) never fixes it
    d3 = diodes.copy()
    d3[:, 0, 5:8] = np.nan
    d3[:, 0, 0] = np.nan
    assert not pinned_frames(rec.with_diodes(d3), tl).any()
    # a grasp whose hand shows nothing but the row is a weak handover for the chain, however many diodes it shows
    from dualgrasp_fg.estimate.graph import weak_handovers

    d4 = np.full((n, 2, 9, 3), np.nan)
    d4[:150, 0] = shape + 0.5
    d4[100:, 1, 1:5] = shape[1:5] + 0.6
    g0, g1 = HandGrasp(0, 0, 0, 150, tuple(FINGERS)), HandGrasp(1, 1, 100, n, tuple(FINGERS))
    tl2 = Timeline((g0, g1), (TwoHandState(0, 0, 1, 100, 150),), np.zeros((n, 2, 5), bool), held, t.copy())
    (w,) = weak_handovers(rec.with_diodes(d4), tl2)
    assert w["never"] == 1 and w["gap_s"] == np.inf and "never shows three rigid diodes that fix the rotation" in w["message"]
    with pytest.raises(EstimationError, match="grasp 1's right hand never shows three rigid diodes that fix"):
        estimate_graph(rec.with_diodes(d4), tl2, OFFSETS)


def test_bad_input_errors():
    rec, tl, _ = synthetic(seed=11, rate=30.0, duration=2.0, n_grasps=2)
    with pytest.raises(EstimationError, match="offsets"):
        estimate_graph(rec, tl, np.zeros(3))
    with pytest.raises(EstimationError, match="filled must be"):
        estimate_graph(rec, tl, OFFSETS, filled=np.zeros((3, 2, 9), bool))
    with pytest.raises(EstimationError, match="sigma"):
        GraphParams(noise=NoiseParams(sigma=-1.0))
    with pytest.raises(EstimationError, match="Recording"):
        estimate_graph("nope", tl, OFFSETS)


def test_filled_samples_are_not_measurements():
    rec, tl, truth = synthetic(seed=12, rate=60.0, duration=3.0, n_grasps=2, sigma=0.5e-3)
    d = np.array(rec.diodes)
    filled = np.zeros(d.shape[:3], bool)
    filled[40:60, :, :8] = True
    d[filled] = 0.5  # garbage where "filled"
    rec2 = rec.with_diodes(d)
    m = estimate_graph(rec2, tl, OFFSETS, filled=filled)
    m_ref = estimate_graph(rec.with_diodes(np.where(filled[..., None], np.nan, rec.diodes)), tl, OFFSETS)
    np.testing.assert_allclose(m.world_T_object, m_ref.world_T_object, atol=1e-12)


def test_model_is_an_object_model_with_contacts_and_covariances():
    rec, tl, truth = synthetic(seed=13, rate=60.0, duration=3.0, n_grasps=2, sigma=0.5e-3)
    m = estimate_graph(rec, tl, OFFSETS)
    assert m.method == "graph" and m.frames[0] == tl.grasps[0].start and m.frames[-1] == tl.grasps[-1].end - 1
    for g in m.grasps:
        pts = g.contact_points()
        assert pts.shape == (4, 3)
        for f in range(4):
            ev = np.linalg.eigvalsh(g.contact_cov[f])
            assert np.all(ev > 0) and np.all(ev < (5e-3) ** 2)  # the object frame's origin is ~1 m away
    d = m.to_dict()
    assert d["method"] == "graph" and d["final"]["covariance"] is not None


def test_nees_is_honest_on_synthetic_trials():
    """Mean NEES of the final pose over 50 white-Gaussian-noise trials (no drift in the data, none modelled)
    within the 95 % interval (5.08, 7.00)."""
    nees = []
    for s in range(50):
        rec, tl, truth = synthetic(seed=100 + s, rate=40.0, duration=2.5, n_grasps=2, sigma=1e-3, motion=0.5)
        m = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=NoiseParams(sigma=1e-3, outlier_gate=None,
                                                                           covariance="white"),
                                                         drift=DriftParams(enabled=False)))
        e = pose_errors(m, truth)[-1]
        nees.append(float(e @ np.linalg.solve(m.final_covariance, e)))
    mean = float(np.mean(nees))
    assert 5.08 < mean < 7.00, mean


def test_moving_the_whole_world_does_not_change_the_object_model():
    """STYLE habit 3: a rigid change of the mocap world frame (here 2.6 m and 70 degrees) moves the model with it."""
    import dataclasses as dc

    from scipy.spatial.transform import Rotation

    import drivers.sim as sim
    from dualgrasp_fg.timeline import timeline_from_truth

    rec = sim.simulate("bottle", seed=1, rate=40.0, grasps=4, noise="default", calibration=False)
    tl = timeline_from_truth(rec)
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec([0.3, -0.5, 1.1]).as_matrix()
    G[:3, 3] = [2.0, -1.5, 0.7]
    moved = dc.replace(rec, diodes=np.asarray(rec.diodes) @ G[:3, :3].T + G[:3, 3], truth=None)
    a = estimate_graph(rec, tl, rec.truth.diode_offsets)
    b = estimate_graph(moved, tl, rec.truth.diode_offsets)
    ca = np.concatenate([g.contacts for g in a.grasps])
    cb = (np.concatenate([g.contacts for g in b.grasps]) - G[:3, 3]) @ G[:3, :3]
    ok = np.isfinite(ca[:, 0])
    assert ok.sum() >= 8 and np.isfinite(cb[ok]).all()
    np.testing.assert_allclose(cb[ok], ca[ok], atol=1e-4)  # the solver's tolerance, not the world origin
    back = np.linalg.inv(G) @ b.world_T_object @ G
    np.testing.assert_allclose(back[:, :3, :3], a.world_T_object[:, :3, :3], atol=1e-4)
    np.testing.assert_allclose(back[:, :3, 3], a.world_T_object[:, :3, 3], atol=1e-4)


def test_outlier_gate_is_local_and_an_early_gate_that_breaks_the_graph_is_undone(monkeypatch):
    """The gate rejects a sighting that disagrees with its hand's other sightings in that frame, not the
    sightings of a frame whose pose is still far off (all of them disagree: nothing to compare with); and if an
    early gate (``gate_after``) leaves the graph singular, the solve converges without it and gates again."""
    from dualgrasp_fg.estimate import graph as graph_mod

    rec, tl, truth = synthetic(seed=12, rate=60.0, duration=3.0, n_grasps=2, sigma=0.5e-3)
    params = GraphParams()
    T0, shapes = initial_guess(rec, tl, params)
    prob, _ = build_problem(rec, tl, params, init_shapes=shapes)
    Pv = np.array([shapes[g][d] for g, d in zip(prob.var_g, prob.var_d)])
    st = core.State(T0.copy(), Pv, np.zeros(prob.n_knot))
    # frames 40..49 rotated by 5 degrees: every sighting there is far off
    far = np.arange(40, 50)
    st.T[far] = st.T[far] @ lie.se3_exp(np.tile([0.0, 0.0, np.radians(5.0), 0, 0, 0], (far.size, 1)))
    # one sighting elsewhere moved by 3 cm: an outlier among good ones
    pair = int(np.flatnonzero((prob.fg_i == 20) & (np.diff(prob.fg_start) >= 4))[0])
    s_out = int(prob.fg_start[pair])
    z = prob.s_z.copy()
    z[s_out] += [0.03, 0.0, 0.0]
    prob.s_z = z
    e, *_ = core.sighting_residuals(prob, st)
    u = np.linalg.norm(e, axis=1) / prob.sigma
    in_far = np.isin(prob.fg_i[prob.s_fg], far)
    assert (u[in_far] > params.noise.outlier_gate).mean() > 0.5           # a plain threshold would drop them
    rej = graph_mod._outlier_gate(prob, st, params.noise.outlier_gate)
    assert rej[s_out] and not rej[in_far].any() and rej.sum() == 1

    # an early gate that rejects a whole grasp's sightings makes the graph singular: undone, gated again
    calls = []
    real_gate = graph_mod._outlier_gate

    def bad_first_gate(prob_, st_, gate):
        calls.append(1)
        if len(calls) == 1:
            return prob_.fg_g[prob_.s_fg] == 1
        return real_gate(prob_, st_, gate)

    ref = estimate_graph(rec, tl, OFFSETS, GraphParams(solver=SolverParams(gate_after=25, rel_tol=1e-9, gate_tol=1e-9)))
    monkeypatch.setattr(graph_mod, "_outlier_gate", bad_first_gate)
    m = estimate_graph(rec, tl, OFFSETS, GraphParams(solver=SolverParams(gate_after=1, rel_tol=1e-9, gate_tol=1e-9)))
    assert len(calls) == 3  # the bad early gate, the one after convergence, the check at the solution
    assert any("undone" in str(entry.get("phase", "")) for entry in m.solver.extra["log"])
    np.testing.assert_allclose(m.world_T_object[-1], ref.world_T_object[-1], atol=1e-6)


def test_sightings_the_early_gate_rejected_wrongly_are_put_back(monkeypatch):
    """The gate is evaluated again at the solution: good sightings an early gate rejected are restored and the
    solve continues, ending where a solve that never rejected them ends."""
    from dualgrasp_fg.estimate import graph as graph_mod

    rec, tl, truth = synthetic(seed=13, rate=60.0, duration=3.0, n_grasps=2, sigma=0.5e-3)
    params = GraphParams(solver=SolverParams(rel_tol=1e-10, gate_tol=1e-10))
    ref = estimate_graph(rec, tl, OFFSETS, params)
    assert ref.solver.extra["n_rejected"] == 0
    real_gate = graph_mod._outlier_gate
    calls = []

    def wrong_first_gate(prob_, st_, gate):
        calls.append(1)
        out = real_gate(prob_, st_, gate)
        if len(calls) == 1:
            out = out.copy()
            out[::7] = True          # good sightings, spread over the recording
        return out

    monkeypatch.setattr(graph_mod, "_outlier_gate", wrong_first_gate)
    m = estimate_graph(rec, tl, OFFSETS, params)
    restore = [e for e in m.solver.extra["log"] if e.get("phase") == "outlier gate at the solution"]
    assert restore and restore[0]["restored"] > 10 and restore[0]["rejected"] == 0
    assert m.solver.extra["n_rejected"] == 0 and m.solver.converged
    np.testing.assert_allclose(m.world_T_object[-1], ref.world_T_object[-1], atol=1e-8)


def _solve_in_child(_):
    # long enough (4800 frames) for every threaded part of the solve to use the pool
    rec, tl, truth = synthetic(seed=3, rate=480.0, duration=10.0, n_grasps=3, sigma=0.5e-3)
    return float(estimate_graph(rec, tl, OFFSETS).world_T_object[-1][0, 3])


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork on this platform")
def test_the_graph_runs_in_a_forked_child_after_the_parent_used_its_threads():
    """The solve's worker threads do not survive a fork; a child (multiprocessing's fork start method, as
    joblib and Pool use on Linux) must make its own rather than wait on the parent's forever."""
    import multiprocessing as mp

    from dualgrasp_fg.estimate import _graph_core

    if _graph_core._THREADS < 2:
        pytest.skip("the solve runs single-threaded here (DUALGRASP_THREADS=1 or one core)")
    _graph_core._pool().submit(int).result()            # the parent's pool exists
    here = _solve_in_child(0)
    with mp.get_context("fork").Pool(1) as pool:
        there = pool.map_async(_solve_in_child, [0]).get(timeout=60)[0]
    assert there == pytest.approx(here, abs=1e-12)


def test_graph_params_groups_check_themselves_and_build_conveniently():
    """The nested groups validate themselves; the flat names of ``with_`` reach the same fields; a flat value where
    a group belongs is refused with a hint; ``meta["params"]`` is the nested form and JSON-ready."""
    import json

    from dualgrasp_fg.estimate.graph import ContactUncertainty, MotionParams

    p = GraphParams(noise=NoiseParams(sigma=4e-4), drift=DriftParams(enabled=True, interval=0.5))
    assert p == GraphParams().with_(sigma=4e-4, drift=True, drift_interval=0.5)
    assert dataclasses.replace(p, solver=SolverParams(max_iterations=7)).solver.max_iterations == 7
    assert p.with_(on_weak_handover="longest").handover == HandoverParams(on_weak_handover="longest")
    assert p.with_(offset_std=[[1e-4] * 5, [2e-4] * 5]).contacts.offset_std == ((1e-4,) * 5, (2e-4,) * 5)
    with pytest.raises(EstimationError, match=r"GraphParams.drift must be a DriftParams.*with_\(sigma=4e-4\)"):
        GraphParams(drift=True)
    with pytest.raises(EstimationError, match="no parameter 'sigmaa'"):
        GraphParams().with_(sigmaa=1.0)
    for bad, match in ((lambda: NoiseParams(robust_k=0.0), "NoiseParams.robust_k"),
                       (lambda: MotionParams(accel_psd=(1.0,)), "MotionParams.accel_psd"),
                       (lambda: SolverParams(max_piece=2), "SolverParams.max_piece must be >= 4"),
                       (lambda: HandoverParams(on_weak_handover="skip"), "on_weak_handover must be"),
                       (lambda: ContactUncertainty(offset_std=-1.0), "offset_std must be finite and >= 0"),
                       (lambda: GraphParams(gauge_sigma=0.0), "gauge_sigma")):
        with pytest.raises(EstimationError, match=match):
            bad()
    meta = json.loads(json.dumps(dataclasses.asdict(p)))
    assert meta["noise"]["sigma"] == 4e-4 and meta["drift"]["enabled"] is True
