"""The diode sets' (and so the contacts') covariance under correlated errors: the sandwich of
estimate/_graph_sandwich.py for any group of unknowns, against the white marginals, the final pose's own
influence, and a dense ``H^-1 (J^T W Σ W J + H_prior) H^-1`` on a tiny problem."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dualgrasp_fg.errors import EstimationError
from dualgrasp_fg.estimate import _graph_core as core
from dualgrasp_fg.estimate import _graph_sandwich as sw
from dualgrasp_fg.estimate import graph as graph_mod
from dualgrasp_fg.estimate._graph_report import marginal_groups
from dualgrasp_fg.estimate._graph_solve import _backward, _forward, _offpiece_product
from dualgrasp_fg.estimate.graph import ErrorModel, GraphParams, NoiseParams, SolverParams, estimate_graph

from .test_graph import OFFSETS, synthetic

SIGMA = 1e-3


def _solved(duration: float, n_grasps: int, max_piece: int, weights: str):
    """A two-hand recording (10 Hz) solved to convergence, no robust weights (``w = 1 / sigma^2``, or that times
    each sighting's series weight under a told error model whose slow part dominates), pieces of at most
    ``max_piece`` frames: ``(rec, timeline, prob, result, factorisation, marginal groups)``."""
    rec, tl, _ = synthetic(seed=5, rate=10.0, duration=duration, n_grasps=n_grasps, sigma=SIGMA)
    errors = ErrorModel(white=0.5 * SIGMA, slow=SIGMA, tau=0.6) if weights == "series" else None
    params = GraphParams(noise=NoiseParams(sigma=SIGMA, outlier_gate=None, robust_k=None, covariance="white",
                                           errors=errors, weights=weights),
                         solver=SolverParams(max_piece=max_piece))
    prob, st = graph_mod._setup(rec, tl, params, None, None, {})
    res = graph_mod._gauss_newton(prob, st, None, dataclasses.replace(params.solver, rel_tol=1e-14), [], 1e-14)
    fact = res.fact if res.fact is not None else core.solve_step(prob, res.lin)[2]
    return rec, tl, prob, res, fact, marginal_groups(prob, fact, len(tl.grasps))


@pytest.fixture(scope="module", params=[(480, "white"), (4, "white"), (4, "series")])
def solved(request):
    """:func:`_solved` on a small recording (3 s, 3 grasps); pieces as long as the handovers allow, or of four
    frames (many pieces and separators: the cross-segment terms)."""
    return _solved(3.0, 3, *request.param)


def _old_final_influence(prob, lin, fact):
    """The final pose's influence as the estimator computed it before it was generalised (one off-piece product
    per column, then the pieces' forward and backward passes)."""
    N, plan = prob.N, fact.plan
    E = np.zeros((fact.n_red, 6))
    E[fact.red_index[N - 1] + np.arange(6), np.arange(6)] = 1.0
    d_red = fact.lu.solve(E)
    Gx = np.zeros((N, 6, 6))
    Gx[plan.sep_frames] = d_red[:plan.nS].reshape(-1, 6, 6)
    Gy = d_red[plan.nS:]
    v = np.stack([_offpiece_product(prob, lin, Gx[:, :, k], Gy[:, k]) for k in range(6)], axis=-1)
    for bt, fac in zip(plan.batches, fact.factors):
        rhs = np.where(bt.valid[..., None, None], v[bt.fr], 0.0)
        x = _backward(fac, _forward(fac, rhs))
        Gx[bt.fr[bt.valid]] = -x[bt.valid]
    return Gx, Gy


def test_the_general_influence_of_the_final_pose_is_the_old_one(solved):
    _, _, prob, res, fact, groups = solved
    Gx, Gy = sw.final_influence(prob, res.lin, fact)
    Gx0, Gy0 = _old_final_influence(prob, res.lin, fact)
    scale = np.abs(Gx0).max()
    np.testing.assert_allclose(Gx, Gx0, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(Gy, Gy0, rtol=0, atol=1e-10 * scale)
    # and a diode set's columns are H^-1's columns there: its rows of G are the white marginal
    Gx, Gy = sw.influence(prob, res.lin, fact, groups[1])
    np.testing.assert_allclose(Gy[groups[1] - fact.plan.nS], core.reduced_marginal(fact, groups[1]),
                               rtol=1e-9, atol=1e-12 * scale)


def test_told_white_errors_give_the_white_marginals(solved):
    _, _, prob, res, fact, groups = solved
    if prob.s_weight is not None:
        pytest.skip("the identity holds where the solve's weights are the white errors' precisions (no series weights)")
    white = core.reduced_marginals(fact, groups)
    honest = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, ErrorModel(white=SIGMA), groups)
    assert len(honest) == len(groups) == 4
    for a, b in zip(honest, white):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9 * np.abs(b).max())


def test_one_pass_or_many_and_chunked_sightings_give_the_same(solved, monkeypatch):
    _, _, prob, res, fact, groups = solved
    em = ErrorModel(white=SIGMA, slow=SIGMA, tau=0.7, wobble=0.01, wobble_tau=0.4)
    whole = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups)
    monkeypatch.setattr(sw, "COLUMN_BYTES", 1)          # one group per pass
    monkeypatch.setattr(sw, "SIGHTING_CHUNK", 50)
    parts = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups)
    for a, b in zip(whole, parts):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * np.abs(a).max())
    assert sw._column_chunks(groups, fact.n_red) == [[0], [1], [2], [3]]


def test_linear_in_the_error_variances(solved):
    """``Cov = A + white^2 B_w + slow^2 B_s + wobble^2 B_o``: equal steps of the variances, equal steps of Cov."""
    _, _, prob, res, fact, groups = solved

    def cov(lam):
        em = ErrorModel(white=SIGMA * np.sqrt(lam), slow=2 * SIGMA * np.sqrt(lam), tau=0.5,
                        wobble=0.02 * np.sqrt(lam), wobble_tau=0.3)
        return sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups)

    c1, c2, c3 = cov(1.0), cov(2.0), cov(3.0)
    for a, b, c in zip(c1, c2, c3):
        np.testing.assert_allclose(c - b, b - a, rtol=1e-7, atol=1e-9 * np.abs(c).max())
        assert np.trace(c - b) > 0.1 * np.trace(a)       # the correlated parts are not negligible here


def _dense_reference(prob, res, em: ErrorModel, rows: list[np.ndarray]) -> list[np.ndarray]:
    """``E^T H^-1 (J^T W Σ W J + H_prior) H^-1 E`` with every matrix dense: ``H`` assembled from the linear
    system's blocks and inverted whole, ``J`` the sightings' kernel blocks, ``Σ`` the errors' covariance of every
    pair of sightings (white; the slow part per track, world axes; the wobble per grasp, starting at 0)."""
    lin, st = res.lin, res.state
    N, M, S = prob.N, prob.M, prob.s_fg.size
    n = 6 * N + M
    H = np.zeros((n, n))
    for i in range(N):
        H[6 * i:6 * i + 6, 6 * i:6 * i + 6] = lin.D[i]
    for o, Ob in ((1, lin.O1), (2, lin.O2)):
        for i in range(N - o):
            H[6 * i:6 * i + 6, 6 * (i + o):6 * (i + o) + 6] = Ob[i]
            H[6 * (i + o):6 * (i + o) + 6, 6 * i:6 * i + 6] = Ob[i].T
    for f in range(prob.fg_i.size):
        for c in range(lin.Bcols.shape[1]):
            if lin.Bcols[f, c] >= 0:
                i, y = 6 * prob.fg_i[f], 6 * N + lin.Bcols[f, c]
                H[i:i + 6, y] = lin.B[f, :, c]
                H[y, i:i + 6] = lin.B[f, :, c]
    H[6 * N:, 6 * N:] = lin.Hyy.toarray()
    e, blk = core.sighting_residuals(prob, st, jacobians=True)
    w = core._irls(prob, e, None, slice(0, S))[0]
    J = np.zeros((3 * S, n))
    fr = prob.fg_i[prob.s_fg]
    Jp, Jq = blk.pose_jacobian(), blk.point_jacobian()
    for s in range(S):
        J[3 * s:3 * s + 3, 6 * fr[s]:6 * fr[s] + 6] = Jp[s]
        J[3 * s:3 * s + 3, 6 * N + 3 * prob.s_var[s]:6 * N + 3 * prob.s_var[s] + 3] = Jq[s]
    W = np.repeat(w, 3)
    H_prior = H - J.T @ (W[:, None] * J)
    dt = float(np.median(np.diff(prob.t)))
    g = prob.fg_g[prob.s_fg]
    track = prob.grasp_hand[g] * core.N_SLOTS + prob.s_slot
    R = st.T[fr, :3, :3]
    lag = np.abs(fr[:, None] - fr[None, :]) * dt
    same = track[:, None] == track[None, :]
    Sig = np.kron(np.eye(S), np.eye(3)) * em.white**2
    slow = np.where(same, em.slow**2 * np.exp(-lag / em.tau), 0.0)
    Sig += np.einsum("st,sba,tbc->satc", slow, R, R).reshape(3 * S, 3 * S)       # R_s^T R_t per pair
    j = np.cross(prob.axis[g], blk.lever - prob.centroid[g])
    i0 = (fr - prob.grasp_range[g, 0]) * dt
    ou = em.wobble**2 * (np.exp(-lag / em.wobble_tau) - np.exp(-(i0[:, None] + i0[None, :]) / em.wobble_tau))
    Sig += np.einsum("st,sa,tb->satb", np.where(g[:, None] == g[None, :], ou, 0.0), j, j).reshape(3 * S, 3 * S)
    Hi = np.linalg.inv(H)
    WJ = W[:, None] * J
    mid = WJ.T @ Sig @ WJ + H_prior
    return [Hi[r][:, :] @ mid @ Hi[:, r] for r in rows]


@pytest.mark.parametrize("band", [True, False])
def test_the_sandwich_is_the_dense_one_on_a_tiny_problem(solved, band):
    _, _, prob, res, fact, groups = solved
    em = ErrorModel(white=0.7 * SIGMA, slow=SIGMA, tau=0.6, wobble=0.01, wobble_tau=0.35)
    nS = fact.plan.nS
    rows = [6 * (prob.N - 1) + np.arange(6)] + [6 * prob.N + (gr - nS) for gr in groups[1:]]
    assert len(prob.pieces) >= 2 and fact.plan.sep_frames.size >= 4
    if prob.s_weight is not None:                         # the weighted solve's sandwich, weights far from 1
        assert prob.s_weight.max() > 3 * prob.s_weight.min()
    ref = _dense_reference(prob, res, em, rows)
    got = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups, band=band or False)
    if band:                                              # the band path is the one taken
        from dualgrasp_fg.estimate._graph_sandwich_band import band_sandwich

        dt = float(np.median(np.diff(prob.t)))
        phi_b, phi_w = np.exp(-dt / em.tau), np.exp(-dt / em.wobble_tau)
        segs = sw._segments(prob, res.state, res.lin, fact, None, em, phi_b, phi_w)
        direct = band_sandwich(prob, segs, fact, em, phi_b, phi_w, [np.asarray(g) for g in groups], force=True)
        for a, b in zip(got, direct):
            np.testing.assert_array_equal(a, b)
    white = core.reduced_marginals(fact, groups)
    for a, b, c in zip(got, ref, white):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8 * np.abs(b).max())
        assert np.trace(b) > 2 * np.trace(c)              # far from the white model's


@pytest.fixture(scope="module", params=[(480, "white"), (4, "series")])
def long_solved(request):
    """:func:`_solved` on a recording long enough for the reduced system's band to run over several blocks (16 s,
    10 grasps)."""
    return _solved(16.0, 10, *request.param)[2:]


def test_the_band_sums_are_the_per_group_sums(long_solved):
    """The sums along the reduced system's band in time order (every group at once) are the per-group passes over
    the segments, with every error part and series weights, over six blocks of the band. By default the band
    path is not taken here: its band (84-108 rows) is wider than its 11 groups' columns make worth it."""
    from dualgrasp_fg.estimate import _graph_sandwich_band as sb

    prob, res, fact, groups = long_solved
    groups = [np.asarray(g) for g in groups] + [np.zeros(0, np.int64)]
    em = ErrorModel(white=0.7 * SIGMA, slow=SIGMA, tau=0.6, wobble=0.01, wobble_tau=0.35)
    dt = float(np.median(np.diff(prob.t)))
    phi_b, phi_w = np.exp(-dt / em.tau), np.exp(-dt / em.wobble_tau)
    segs = sw._segments(prob, res.state, res.lin, fact, None, em, phi_b, phi_w)
    band = sb._time_band(fact, segs, groups)
    assert band is not None and len(band.Sig) >= 5 and np.unique(band.lam).size == len(band.Sig)
    direct = sb.band_sandwich(prob, segs, fact, em, phi_b, phi_w, groups, force=True)
    cols = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups, band=False)
    forced = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups, band=True)
    assert direct[-1].shape == (0, 0)
    for a, b, c in zip(direct, cols, forced):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11 * np.abs(b).max(initial=0.0))
        np.testing.assert_array_equal(c, a)
    columns = sum(g.size for g in groups)
    assert band.bf.bs > sb.CHEAPER_BELOW * np.sqrt(columns)
    assert sb.band_sandwich(prob, segs, fact, em, phi_b, phi_w, groups) == [None] * len(groups)
    default = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups)
    for a, b in zip(default, cols):
        np.testing.assert_array_equal(a, b)
    # a group of two grasps' diode sets far apart in time leaves no narrow band (one block of nearly the whole
    # system): the per-group sums take over by default, and the band forced gives the same
    two = [groups[0], np.concatenate([groups[1], groups[-2]])]
    wide = sb._time_band(fact, segs, two)
    assert wide is None or wide.bf.bs > 0.8 * fact.n_red
    assert sb.band_sandwich(prob, segs, fact, em, phi_b, phi_w, two) == [None, None]
    for a, b in zip(sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, two, band=True),
                    sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, two, band=False)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11 * np.abs(b).max())


def _eig_ratios(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The generalised eigenvalues of ``a`` against ``b`` (1 where ``a`` is ``b``)."""
    Li = np.linalg.inv(np.linalg.cholesky(b))
    return np.linalg.eigvalsh(Li @ a @ Li.T)


@pytest.mark.parametrize("weights", ["white", "series"])
def test_every_frames_covariance_is_the_dense_sandwich_at_separators_and_near_it_between(weights):
    """Every frame's covariance under the correlated errors (16 s, 10 grasps, 10 Hz): more separators give the
    same final pose's and diode sets' sandwich; at each separator the frame's covariance is the dense
    ``H^-1 (J^T W Σ W J + H_prior) H^-1``; between them within 10 % of it in every direction but next to the gauge
    frame, where both grow from zero (within 17 % there; the frames' own inverse information is off by up to a
    factor of 25)."""
    from dualgrasp_fg.estimate._graph_report import frames_under_errors, separator_groups, with_frame_separators

    _, _, prob, res, fact, groups = _solved(16.0, 10, 480, weights)
    em = ErrorModel(white=0.7 * SIGMA, slow=SIGMA, tau=0.6, wobble=0.01, wobble_tau=0.35)
    fine, ff = with_frame_separators(prob, res.lin, seconds=0.6)
    assert with_frame_separators(fine, res.lin, ff, seconds=0.6) == (fine, ff)     # already that close
    assert ff.plan.sep_frames.size > 1.4 * fact.plan.sep_frames.size
    assert np.diff(ff.plan.sep_frames).max() <= 7                  # a pair at least every six frames (0.6 s)
    fine_groups = marginal_groups(fine, ff, len(groups) - 1)
    a = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups)
    b = sw.sandwich_covariances(fine, res.state, res.lin, ff, None, em, fine_groups + separator_groups(ff))
    for x, y in zip(a, b):
        np.testing.assert_allclose(y, x, rtol=1e-7, atol=1e-9 * np.abs(x).max())
    white = core.interior_frame_covariances(fine, ff, ff.plan.nS, res.lin)
    got = frames_under_errors(white, ff.plan.sep_frames, b[len(fine_groups):], fine.t)
    N = prob.N
    ref = _dense_reference(prob, res, em, [6 * k + np.arange(6) for k in range(N)])
    np.testing.assert_array_equal(got[0], 0.0)
    sep = np.isin(np.arange(N), ff.plan.sep_frames)
    r_got = np.array([_eig_ratios(got[k], ref[k])[[0, -1]] for k in range(1, N)])
    r_white = np.array([_eig_ratios(white[k], ref[k])[[0, -1]] for k in range(1, N)])
    np.testing.assert_allclose(r_got[sep[1:]], 1.0, rtol=1e-6)
    away = np.arange(1, N) > ff.plan.sep_frames[2]               # past the gauge's first piece
    assert 0.9 < r_got[away, 0].min() and r_got[away, 1].max() < 1.1
    assert 0.83 < r_got[:, 0].min()
    assert np.median(np.abs(r_got - 1.0)) < 0.01
    assert r_white[:, 0].min() < 0.4 and np.median(r_white[:, 0]) < 0.5
    assert np.all(np.linalg.eigvalsh(got[1:]) > 0)


def test_between_separators_each_frame_adds_the_interpolated_excess_to_its_own():
    """``frames_under_errors`` on made-up matrices: the separators keep their sandwich; a frame between two gets
    its own matrix plus the two separators' excess weighted by time; an excess below zero in a direction (a
    poorly seen separator) is not carried to its neighbours, which keep at least their own; the gauge frame is
    zero."""
    from dualgrasp_fg.estimate._graph_report import frames_under_errors

    t = np.arange(11) * 0.1
    white = np.stack([np.eye(6) * (1.0 + k) for k in range(11)])
    sep = np.array([0, 1, 10])
    C = [np.zeros((6, 6)), 3.0 * np.eye(6), 11.0 * np.eye(6) + np.diag([5.0, 0, 0, 0, 0, 0])]
    out = frames_under_errors(white, sep, C, t)
    np.testing.assert_array_equal(out[0], 0.0)
    np.testing.assert_allclose(out[10], C[2])
    np.testing.assert_allclose(out[1], C[1])
    a = (t[4] - t[1]) / (t[10] - t[1])
    want = white[4] + (1 - a) * (C[1] - white[1]) + a * (C[2] - white[10])
    np.testing.assert_allclose(out[4], want, rtol=1e-12)
    white[9] = np.eye(6)                                    # a frame far better seen than its neighbours
    C_neg = [np.zeros((6, 6)), 3.0 * np.eye(6), np.diag([1e-3, 11, 11, 11, 11, 11.0])]
    out = frames_under_errors(white, sep, C_neg, t)
    np.testing.assert_allclose(out[10], C_neg[2])
    a = (t[9] - t[1]) / (t[10] - t[1])
    raw = white[9] + (1 - a) * (C_neg[1] - white[1]) + a * (C_neg[2] - white[10])
    assert np.linalg.eigvalsh(raw).min() < 0
    kept = white[9] + (1 - a) * (C_neg[1] - white[1]) + a * np.diag([0, 0, 0, 0, 0, 0.0])
    np.testing.assert_allclose(out[9], kept, rtol=1e-12)
    for k in range(2, 10):
        assert np.linalg.eigvalsh(out[k] - white[k]).min() > -1e-12


def test_the_band_keeps_each_run_of_separators_in_one_block():
    """Every separator frame a group of its own (every frame's covariance): the band in time order still takes
    them all, over several blocks. A piece's segment sits at its first separator's block, so a block cut between
    the two frames of a separator pair would put the segments out of order, and the per-group sums, whose cost
    grows with the groups times the length, would take over."""
    from dualgrasp_fg.estimate import _graph_sandwich_band as sb
    from dualgrasp_fg.estimate._graph_report import separator_groups, with_frame_separators

    _, _, prob, res, fact, groups = _solved(16.0, 10, 480, "white")
    em = ErrorModel(white=0.7 * SIGMA, slow=SIGMA, tau=0.6, wobble=0.01, wobble_tau=0.35)
    fine, ff = with_frame_separators(prob, res.lin, seconds=1.0)
    dt = float(np.median(np.diff(prob.t)))
    phi_b, phi_w = np.exp(-dt / em.tau), np.exp(-dt / em.wobble_tau)
    segs = sw._segments(fine, res.state, res.lin, ff, None, em, phi_b, phi_w)
    every = marginal_groups(fine, ff, len(groups) - 1) + separator_groups(ff)
    for width in (90, 120, 200):
        band = sb._time_band(ff, segs, every, width)
        assert band is not None and len(band.Sig) >= 3
        first, last = band.bf.perm[band.bf.starts[1:-1]], band.bf.perm[band.bf.starts[1:-1] - 1]
        seps = (first < ff.plan.nS) & (last < ff.plan.nS)       # a block starts and the one before ends at separators
        f = ff.plan.sep_frames
        assert not np.any(np.abs(f[first[seps] // 6] - f[last[seps] // 6]) == 1)
    got = sw.sandwich_covariances(fine, res.state, res.lin, ff, None, em, every, band=True)
    ref = sw.sandwich_covariances(fine, res.state, res.lin, ff, None, em, every, band=False)
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11 * np.abs(b).max())


def test_the_estimator_gives_every_frame_its_correlated_covariance():
    """``frame_covariances`` with the correlated covariance: every frame's covariance is finite and positive
    definite (the gauge frame's zero), above the frames' own inverse information in every direction (the white
    model's, which the series weights make meaningless as a covariance), and the final pose's and the diode sets' covariances are
    those of the run without it."""
    rec, tl, _ = synthetic(seed=4, rate=20.0, duration=6.0, n_grasps=4, sigma=SIGMA)
    em = ErrorModel(white=0.5 * SIGMA, slow=SIGMA, tau=0.6, wobble=0.01, wobble_tau=0.35)
    noise = NoiseParams(sigma=SIGMA, outlier_gate=None, robust_k=None, errors=em)
    base = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=noise))
    every = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=noise, solver=SolverParams(frame_covariances=True)))
    white = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=dataclasses.replace(noise, covariance="white",
                                                                                     weights="series"),
                                                         solver=SolverParams(frame_covariances=True)))
    np.testing.assert_array_equal(every.world_T_object, base.world_T_object)
    np.testing.assert_array_equal(white.world_T_object, base.world_T_object)
    np.testing.assert_allclose(every.covariance[-1], base.covariance[-1], rtol=1e-7, atol=1e-12)
    for ga, gb in zip(every.grasps, base.grasps):
        np.testing.assert_allclose(ga.diodes_cov, gb.diodes_cov, rtol=1e-7, atol=1e-14)
    C = every.covariance
    np.testing.assert_array_equal(C[0], 0.0)
    assert np.all(np.isfinite(C)) and np.all(np.linalg.eigvalsh(C[1:]) > 0)
    assert not any("not positive definite" in w for w in every.solver.extra["warnings"])
    ratios = np.array([_eig_ratios(C[k], white.covariance[k]).min() for k in range(1, C.shape[0])])
    assert ratios.min() > 1.0 and np.median(ratios) > 2.0
    # the diode sets' white marginals beside every frame's sandwich: the frames the same
    alone = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=dataclasses.replace(noise, correlated_diodes=False),
                                                         solver=SolverParams(frame_covariances=True)))
    np.testing.assert_allclose(alone.covariance, C, rtol=1e-7, atol=1e-14)


def test_the_estimator_gives_the_diode_sets_the_correlated_covariance():
    """Through estimate_graph: the told white errors give back the white model's diode and contact covariances;
    a slow part and a wobble only add to them (positive semi-definite difference), and with the sightings weighed
    alike (``weights="white"``) the final pose is the same estimate whichever covariance is asked for."""
    rec, tl, _ = synthetic(seed=4, rate=20.0, duration=3.0, n_grasps=3, sigma=SIGMA)
    base = NoiseParams(sigma=SIGMA, outlier_gate=None, robust_k=None, weights="white")
    m_white = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=dataclasses.replace(base, covariance="white")))
    m_told = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=dataclasses.replace(base, errors=ErrorModel(SIGMA))))
    em = ErrorModel(white=SIGMA, slow=SIGMA, tau=1.0, wobble=0.01, wobble_tau=0.5)
    m_slow = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=dataclasses.replace(base, errors=em)))
    np.testing.assert_array_equal(m_slow.world_T_object, m_white.world_T_object)
    for gw, gt, gs in zip(m_white.grasps, m_told.grasps, m_slow.grasps):
        ok = np.isfinite(gw.diodes_cov[:, 0, 0])
        assert ok.sum() >= 5
        np.testing.assert_allclose(gt.diodes_cov[ok], gw.diodes_cov[ok], rtol=1e-6, atol=1e-14)
        np.testing.assert_allclose(gt.contact_cov, gw.contact_cov, rtol=1e-6, atol=1e-14)
        for d in np.flatnonzero(ok):
            assert np.linalg.eigvalsh(gs.diodes_cov[d] - gw.diodes_cov[d]).min() > -1e-14
        assert np.trace(gs.diodes_cov[ok].sum(axis=0)) > 2 * np.trace(gw.diodes_cov[ok].sum(axis=0))


def test_without_correlated_diodes_the_diode_sets_are_white_and_the_final_pose_is_not():
    """``correlated_diodes=False``: the diode sets (and contacts) get the white model's marginals, the final pose
    still the sandwich under the same errors, to the last bit of the full run's."""
    rec, tl, _ = synthetic(seed=4, rate=20.0, duration=3.0, n_grasps=3, sigma=SIGMA)
    em = ErrorModel(white=SIGMA, slow=SIGMA, tau=1.0, wobble=0.01, wobble_tau=0.5)
    # the sightings weighed alike, so that the white covariance's run solves the same problem
    base = NoiseParams(sigma=SIGMA, outlier_gate=None, robust_k=None, errors=em, weights="white")
    m_all = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=base))
    m_final = estimate_graph(rec, tl, OFFSETS, GraphParams().with_(noise=base, correlated_diodes=False))
    m_white = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=dataclasses.replace(base, covariance="white")))
    np.testing.assert_allclose(m_final.final_covariance, m_all.final_covariance, rtol=1e-10, atol=1e-18)
    assert np.trace(m_final.final_covariance) > 2 * np.trace(m_white.final_covariance)
    for gf, gw in zip(m_final.grasps, m_white.grasps):
        ok = np.isfinite(gw.diodes_cov[:, 0, 0])
        np.testing.assert_allclose(gf.diodes_cov[ok], gw.diodes_cov[ok], rtol=1e-10, atol=1e-18)
    with pytest.raises(EstimationError, match="correlated_diodes"):
        NoiseParams(correlated_diodes="yes")


def test_fitted_normals_carry_their_nails_errors():
    """Each grasp's nails off by its own rigid shift (the pose chain's error, 2 mm per axis): the fit's residuals
    do not show it, its normals err by degrees (mean (angle / std)^2 some 40 against its 2 degrees of freedom).
    Told the nails' covariance (per grasp, the shift common to its nails), the normals' uncertainty covers most of
    it: about 5 here, not 2, since the robust (soft-L1) fit is less efficient than the least squares the
    propagation assumes (docs/limits.md). The directions themselves do not change."""
    from dualgrasp_fg.contact_surface import surface_directions

    from .test_contact_surface import OFFS, _angles_deg, _sphere_grasps

    z_told, z_not = [], []
    s = 0.002
    cov = np.full((15, 15), 0.0)
    for a in range(5):
        for b in range(5):
            cov[3 * a:3 * a + 3, 3 * b:3 * b + 3] = s**2 * np.eye(3)      # one shift for all five nails
    cov += 1e-12 * np.eye(15)
    for seed in range(2):
        rng = np.random.default_rng(seed)
        nails, normals = _sphere_grasps(rng, n=10)
        nails = nails + rng.normal(0, s, (10, 1, 3))
        fingers = np.ones(nails.shape[:2], bool)
        offs = np.tile(OFFS, (10, 1))
        plain = surface_directions(nails, fingers, offs, 0.25)
        told = surface_directions(nails, fingers, offs, 0.25, nail_cov=np.tile(cov, (10, 1, 1)))
        np.testing.assert_array_equal(told.directions, plain.directions)
        fit = fingers & (told.shape != "rule")
        ang = np.radians(_angles_deg(told.directions, normals, fingers))
        fit_f = fit[fingers]
        z_told.append((ang[fit_f] / told.direction_std[fit]) ** 2)
        z_not.append((ang[fit_f] / plain.direction_std[fit]) ** 2)
    z_told, z_not = np.concatenate(z_told), np.concatenate(z_not)
    assert z_told.size > 80
    assert 1.0 < z_told.mean() < 8.0, z_told.mean()
    assert z_not.mean() > 4 * z_told.mean(), (z_not.mean(), z_told.mean())


def test_the_rigid_segments_are_the_general_ones(solved, monkeypatch):
    """The rigid grasps' segments (world axes, one dense layout per piece, the pieces in the worker threads) give
    the sums of the general per-sighting ones (drift knots' path), to rounding."""
    _, _, prob, res, fact, groups = solved
    em = ErrorModel(white=0.7 * SIGMA, slow=SIGMA, tau=0.6, wobble=0.01, wobble_tau=0.35)
    fast = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups)
    calls = []

    def general(prob, st, w_all, model, phi_b, phi_w, lo, hi, idx, sel, gx):
        calls.append(hi - lo)
        return sw._segment(prob, st, None, model, phi_b, phi_w, lo, hi, idx, sel, gx[prob.fg_i[prob.s_fg[sel]] - lo])

    monkeypatch.setattr(sw, "_segment_rigid", general)
    old = sw.sandwich_covariances(prob, res.state, res.lin, fact, None, em, groups)
    assert len(calls) == len(prob.pieces) + fact.plan.sep_frames.size
    for a, b in zip(fast, old):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())


def test_frames_whose_covariance_is_not_positive_definite_are_found():
    """The estimator's check on every frame's covariance (a warning names how many and the first): finite
    positive definite blocks pass, a NaN, an indefinite and a singular block do not."""
    from dualgrasp_fg.estimate.graph import _not_positive_definite

    C = np.stack([np.eye(6)] * 5)
    C[1, 0, 0] = np.nan
    C[3] = np.diag([1.0, 1, 1, 1, 1, -1e-9])
    C[4] = np.diag([1.0, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(_not_positive_definite(C), [1, 3, 4])
    np.testing.assert_array_equal(_not_positive_definite(np.stack([np.eye(6)] * 3)), [])
