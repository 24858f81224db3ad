"""bench.bound: the Cramér–Rao bound of the final pose under the simulator's true error model."""

import dataclasses
import json

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.interpolate import CubicSpline

from dualgrasp_fg.bench import bound as bd
from dualgrasp_fg.bench import campaign, run_campaign, summarize
from dualgrasp_fg.geometry import inverse_pose, se3_exp, so3_exp

pytest.importorskip("drivers.sim")
from drivers.sim import simulate


@pytest.fixture(scope="module")
def tiny():
    """A few dozen frames, two grasps with a handover (10 Hz): small enough for the dense reference."""
    rec = simulate("bottle", seed=2001, rate=10.0, grasps=2, noise="default", calibration=False)
    g = rec.truth.grasps
    return rec, g[0].start, g[-1].end - 1


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def _white_ls_final_covariance(p) -> np.ndarray:
    """The final pose's covariance of the white-noise least squares (unbiased) of a bound problem under its true
    errors (white, each track's AR(1) slow part, the wobble), built densely: ``M Sigma M^T``."""
    S, n = p.n_sightings, 6 * p.n_pose + 3 * p.n_shape
    J = np.zeros((S, 3, n))
    for s in range(S):
        if p.pose[s] >= 0:
            J[s, :, 6 * p.pose[s]:6 * p.pose[s] + 6] = p.j_pose[s]
        J[s, :, 6 * p.n_pose + 3 * p.shape[s]:6 * p.n_pose + 3 * p.shape[s] + 3] = p.j_shape[s]
    J = J.reshape(3 * S, n)
    same = (p.track[:, None] == p.track[None, :]) * p.phi ** np.abs(p.tick[:, None] - p.tick[None, :]).astype(float)
    G = (p.basis.toarray()[:, None, :] * p.j_wobble[:, :, None]).reshape(3 * S, p.n_knots)
    Sigma = p.white**2 * np.eye(3 * S) + p.slow**2 * np.kron(same, np.eye(3)) + G @ bd._knot_covariance(p) @ G.T
    M = np.linalg.solve(J.T @ J, J.T)
    f = slice(6 * p.final, 6 * p.final + 6)
    cov_ls = (M @ Sigma @ M.T)[f, f]
    return cov_ls


@pytest.mark.parametrize("change", [{}, {"slow": 0.0}, {"basis": "none"}, {"white": 5e-5, "slow": 1.5e-4}])
def test_sparse_bound_equals_the_dense_textbook_one(tiny, change):
    rec, first, last = tiny
    prob, info = bd.bound_problem(rec, first, last)
    assert 30 <= prob.n_pose <= 80 and info["knots"] > 0 and prob.n_shape == 16
    if change.get("basis") == "none":  # no wobble: no knots at all
        change = dict(basis=sp.csr_matrix((prob.n_sightings, 0)), knot_prior=sp.csr_matrix((0, 0)))
    prob = dataclasses.replace(prob, **change)
    dense = bd.crb_dense(prob)
    assert _rel(bd.crb_sparse(prob), dense) < 1e-8
    assert np.all(np.linalg.eigvalsh(dense) > 0)


def test_the_bound_grows_with_each_error_and_is_below_an_unbiased_estimators_covariance(tiny):
    rec, first, last = tiny
    prob, _ = bd.bound_problem(rec, first, last)
    full = bd.crb_sparse(prob)
    white = bd.crb_sparse(dataclasses.replace(prob, slow=0.0, basis=sp.csr_matrix((prob.n_sightings, 0)),
                                              knot_prior=sp.csr_matrix((0, 0))))
    assert np.linalg.eigvalsh(full - white).min() > -1e-12 * np.abs(full).max()
    assert np.trace(full) > 2 * np.trace(white)
    # the white-noise least squares (unbiased; prior as weak as the bound's) under the true errors: never below
    p = dataclasses.replace(prob, pose_prior=1e3)
    crb = bd.crb_dense(p)
    cov_ls = _white_ls_final_covariance(p)
    gap = np.linalg.eigvalsh(np.linalg.solve(np.linalg.cholesky(crb), np.linalg.solve(np.linalg.cholesky(crb), cov_ls).T))
    assert gap.min() > 1.0 - 1e-6 and gap.max() > 1.05   # above the bound, and not by accident equal to it


def test_the_wobble_model_is_the_simulators():
    """Every true diode position inside a grasp is ``T_t (c + Rot(theta_t u)(d - c))`` with the truth's diode set
    ``d`` and the angles of the spline through the knots (anchored at zero), as :mod:`drivers.sim` draws them
    (at 60 Hz: six frames per knot, so that another knot grid could not fit the angles)."""
    rec = simulate("bottle", seed=2001, rate=60.0, grasps=2, noise="default", calibration=False)
    first = rec.truth.grasps[0].start
    p, plan = bd._simulation(rec)
    W, WH, HD = rec.truth.world_T_object, rec.truth.world_T_hand, rec.truth.hand_diodes
    for g, tg in zip(plan.grasps, rec.truth.grasps):
        # the hold: from the first finger's touch-down to the last one's lift-off (A5 lies inside it)
        i0, i1 = np.searchsorted(rec.t, [np.min(g.down[np.isfinite(g.down)]), np.max(g.up[np.isfinite(g.up)])])
        assert i0 <= tg.start < tg.end <= i1
        f = np.arange(i0, i1)
        u, c = bd.wobble_axis(g, W[first])
        theta = bd.wobble_angle(g, W[f], WH[f, tg.hand])
        assert theta[tg.start - i0] == pytest.approx(0.0, abs=1e-12) and np.abs(theta).max() > 1e-4
        d = W[first, :3, :3] @ tg.diodes_object[:8].T + W[first, :3, 3:4]                # [3, 8] object frame
        T = W[f] @ inverse_pose(W[first])
        p_obj = c[None, :, None] + so3_exp(theta[:, None] * u) @ (d - c[:, None])[None]
        world = np.einsum("tij,tjk->tki", T[:, :3, :3], p_obj) + T[:, None, :3, 3]
        true = np.einsum("tij,tkj->tki", WH[f, tg.hand, :3, :3], HD[f, tg.hand, :8]) + WH[f, tg.hand, None, :3, 3]
        assert np.abs(world - true).max() < 1e-9
        # the angles lie on the simulator's spline: the knots (anchor at zero) fit them exactly
        kt, anchor, phi, step = bd._wobble_knots(g, float(rec.t[tg.start]), p["noise"], p["scenario"]["approach_time"],
                                                 0.1)
        Bcs = np.delete(CubicSpline(kt, np.eye(kt.size))(rec.t[f]), anchor, axis=1)
        x, *_ = np.linalg.lstsq(Bcs, theta, rcond=None)
        assert np.abs(Bcs @ x - theta).max() < 1e-9 * np.abs(theta).max()


def _ou_knot_covariance(n_b: int, n_f: int, phi: float, step: float) -> np.ndarray:
    """The knots' covariance written out: two OU chains from zero at the anchor (index ``n_b``), independent."""
    m = np.abs(np.arange(n_b + n_f + 1) - n_b)                           # steps from the anchor
    side = np.sign(np.arange(n_b + n_f + 1) - n_b)
    lo = np.minimum(m[:, None], m[None, :])
    geo = np.array([np.sum(phi ** (2 * np.arange(k))) for k in range(m.max() + 1)])
    return np.where(side[:, None] * side[None, :] > 0, step**2 * phi ** np.abs(m[:, None] - m[None, :]) * geo[lo], 0.0)


def test_the_local_wobble_states_give_the_simulators_angle_covariance():
    """``E (L^T L)^-1 E^T`` of the B-spline states equals the not-a-knot spline's basis times the OU knots'
    covariance (written out), at every frame of a grasp."""
    rec = simulate("bottle", seed=2001, rate=60.0, grasps=2, noise="default", calibration=False)
    p, plan = bd._simulation(rec)
    g, tg = plan.grasps[1], rec.truth.grasps[1]
    t = rec.t[tg.start:tg.end]
    E, L = bd._grasp_knots(g, float(rec.t[tg.start]), t, p["noise"], p["scenario"]["approach_time"], 0.1)
    assert E.shape[0] == t.size and max(np.diff(E.indptr)) <= 4       # local: four states per frame
    ours = E.toarray() @ np.linalg.inv((L.T @ L).toarray()) @ E.toarray().T
    kt, anchor, phi, step = bd._wobble_knots(g, float(rec.t[tg.start]), p["noise"], p["scenario"]["approach_time"], 0.1)
    Bcs = CubicSpline(kt, np.eye(kt.size))(t)
    ref = Bcs @ _ou_knot_covariance(anchor, kt.size - anchor - 1, phi, step) @ Bcs.T
    assert _rel(ours, ref) < 1e-9
    assert ref[0, 0] < 1e-6 * ref.max()                               # zero at the grasp's first A5 frame


def test_told_the_true_pivots_the_graphs_sandwich_is_its_true_covariance():
    """The graph's sandwich at the truth, told the simulator's error figures and each grasp's true pivot (squeeze
    axis and centre), equals the graph's true covariance there (written independently: the simulator's spline
    through OU knots, where the sandwich has a per-frame OU) within 5 % in every direction (at 30 Hz, three frames
    per knot, the two differ by up to 5 %; by 1 % at 120 Hz); with the graph's own pivots (from the nails) it does
    not: the pivot is what sets the wobble's shape where the wobble dominates (``measured``). A pivot per grasp
    must be given, and the problem keeps its own."""
    from dualgrasp_fg.pipeline import reconstruct

    rec = simulate("bottle", seed=2001, rate=30.0, grasps=4, noise="measured")
    r = reconstruct(rec, method="graph", features=False)
    at = bd._graph_at_truth(rec, r)
    C, _ = bd.graph_true_covariance_at_truth(rec, r, at=at)
    L = np.linalg.cholesky(C)

    def against(S):
        M = np.linalg.solve(L, np.linalg.solve(L, S).T)
        return np.linalg.eigvalsh(0.5 * (M + M.T))

    axes, centres = bd.true_pivots(rec, r)
    assert axes.shape == centres.shape == (len(r.timeline.grasps), 3)
    own = at[0].axis.copy(), at[0].centroid.copy()
    told = against(bd.graph_sandwich_at_truth(rec, r, at=at, pivots=(axes, centres)))
    assert np.array_equal(at[0].axis, own[0]) and np.array_equal(at[0].centroid, own[1])   # put back
    assert told.min() > 0.95 and told.max() < 1.05, told
    mine = against(bd.graph_sandwich_at_truth(rec, r, at=at))
    assert mine.min() < 0.8 and mine.max() > 1.25, mine
    with pytest.raises(bd.BoundError, match="pivots must be"):
        bd.graph_sandwich_at_truth(rec, r, at=at, pivots=(axes[0], centres[0]))


def test_the_sighting_jacobians_match_central_differences(tiny):
    rec, first, last = tiny
    prob, _ = bd.bound_problem(rec, first, last)
    W, WH, HD = rec.truth.world_T_object, rec.truth.world_T_hand, rec.truth.hand_diodes
    rng = np.random.default_rng(0)
    for s in rng.choice(np.flatnonzero(prob.pose >= 0), 5, replace=False):
        t, h, j = int(prob.tick[s]), int(prob.track[s]) // 9, int(prob.track[s]) % 9
        T = W[t] @ inverse_pose(W[first])
        world = WH[t, h, :3, :3] @ HD[t, h, j] + WH[t, h, :3, 3]
        q = inverse_pose(T)[:3, :3] @ world + inverse_pose(T)[:3, 3]
        num = np.zeros((3, 6))
        for i in range(6):
            dx = np.zeros(6)
            dx[i] = 1e-6
            Tp, Tm = T @ se3_exp(dx), T @ se3_exp(-dx)
            num[:, i] = ((Tp[:3, :3] @ q + Tp[:3, 3]) - (Tm[:3, :3] @ q + Tm[:3, 3])) / 2e-6
        assert np.abs(num - prob.j_pose[s]).max() < 1e-7


def test_the_bound_campaign_runs_one_trial_end_to_end():
    c = campaign("bound", quick=True)
    assert c.trial == "dualgrasp_fg.bench.bound:bound_trial" and all(t["campaign"] == "bound" for t in c.trials)
    full = campaign("bound")
    honesty = campaign("honesty")
    assert [(t["seed"], t["noise"], t["rate"]) for t in full.trials] == \
        [(t["seed"], t["noise"], t["rate"]) for t in honesty.trials]
    one = dataclasses.replace(c, trials=c.trials[:1])
    res = run_campaign(one)
    assert not res.failures and {r["method"] for r in res.rows} == {"svd", "graph"}
    for r in res.rows:
        P = np.array(json.loads(r["crb"]))
        assert P.shape == (6, 6) and np.all(np.linalg.eigvalsh(P) > 0)
        assert r["crb_std_rx"] == pytest.approx(np.sqrt(P[0, 0]))
        assert 0 < r["crb_position_std_m"] < 0.02 and 0 < r["crb_rotation_std_deg"] < 10
        assert r["crb_whitened"] > 0 and r["position_error_over_crb"] == pytest.approx(
            r["final_position_error_m"] / r["crb_position_std_m"])
    graph = next(r for r in res.rows if r["method"] == "graph")
    assert graph["cov_over_crb_min"] <= graph["cov_over_crb_max"]
    # (b): the graph linearised at the truth — its true covariance (Cramér–Rao: above the bound) and its own sandwich
    assert 0.95 < graph["true_cov_over_crb_min"] <= graph["true_cov_over_crb_max"] < 10
    assert graph["sandwich_truth_over_crb_min"] <= graph["sandwich_truth_over_crb_max"]
    s = summarize("bound", res.rows)
    assert {d["method"] for d in s} == {"svd", "graph"} and all(d["with_bound"] == 1 for d in s)
    g = next(d for d in s if d["method"] == "graph")
    assert g["position_ratio"] == pytest.approx(graph["position_error_over_crb"])


def test_a_recording_without_simulator_truth_is_refused(tiny):
    rec, first, last = tiny
    with pytest.raises(bd.BoundError, match="drivers.sim"):
        bd.bound_problem(dataclasses.replace(rec, meta={k: v for k, v in rec.meta.items() if k != "params"}),
                         first, last)
    with pytest.raises(bd.BoundError, match="span"):
        bd.bound_problem(rec, last, first)


def test_with_white_noise_only_the_bound_is_the_graphs_own_covariance():
    """(c): white diode noise only, no wobble, the graph told the noise and its motion prior made negligible: its
    white marginal covariance of the final pose (linearised at its solution) is the bound on the same frames (each
    grasp's A5 frames, what its FSR timeline holds) within a few per cent in every direction, and above the bound
    on every frame the hand is held fixed in (more sightings)."""
    import dualgrasp_fg as dg
    from dualgrasp_fg.bench.campaigns import simulate_trial
    from dualgrasp_fg.estimate.graph import GraphParams

    rec = simulate_trial(dict(object="bottle", seed=2000, rate=30.0, grasps=4, noise="white"))
    prm = GraphParams().with_(sigma=0.0004, covariance="white", accel_psd=(1e8, 1e8))
    r = dg.reconstruct(rec, "graph", estimator_params=prm)
    span = int(r.model.frames[0]), int(r.model.frames[-1])

    def gen_eig(P):
        L = np.linalg.cholesky(P)
        M = np.linalg.solve(L, np.linalg.solve(L, r.model.final_covariance).T)
        return np.linalg.eigvalsh(0.5 * (M + M.T))

    a5 = gen_eig(bd.crb_sparse(bd.bound_problem(rec, *span, hold="a5")[0]))
    assert 0.95 < a5.min() and a5.max() < 1.06
    touch = gen_eig(bd.final_pose_bound(rec, *span).covariance)
    assert touch.min() > 0.99 and touch.max() > a5.max()


def test_the_bound_is_of_the_error_evaluate_measures(tiny):
    """Final poses drawn as ``T_true Exp(xi)``, ``xi ~ N(0, CRB)``: evaluate's own error measures (position at the
    true contacts' centroid, rotation angle, ``e^T P^-1 e``) have the RMS the bound's std columns say."""
    from dualgrasp_fg.evaluate import _pose_nees, _true_contacts_body, rotation_angle_deg

    rec, first, last = tiny
    b = bd.final_pose_bound(rec, first, last)
    W = rec.truth.world_T_object
    T = W[last] @ inverse_pose(W[first])
    c = W[first, :3, :3] @ _true_contacts_body(rec.truth).mean(axis=0) + W[first, :3, 3]
    xi = np.random.default_rng(0).standard_normal((4000, 6)) @ np.linalg.cholesky(b.covariance).T
    Te = T @ se3_exp(xi)
    pos = np.linalg.norm(Te[:, :3, :3] @ c + Te[:, :3, 3] - (T[:3, :3] @ c + T[:3, 3]), axis=1)
    rot = rotation_angle_deg(Te[:, :3, :3], T[:3, :3])
    assert np.sqrt(np.mean(pos**2)) == pytest.approx(b.position_std_m, rel=0.03)
    assert np.sqrt(np.mean(rot**2)) == pytest.approx(b.rotation_std_deg, rel=0.03)
    assert np.mean([_pose_nees(x, T, b.covariance) for x in Te[:500]]) == pytest.approx(6.0, rel=0.1)


def test_the_contact_bound_is_the_dense_bound_of_each_contacts_nail(tiny):
    """The nails' blocks of the textbook inverse, one per finger in contact of each true grasp; a later grasp of
    the chain is bounded less tightly than the first (its nails carry the handover's error)."""
    from dualgrasp_fg.layout import NAIL

    rec, first, last = tiny
    b = bd.contact_bound(rec, first, last)
    prob, _ = bd.bound_problem(rec, first, last)
    J, Sigma = bd.dense_system(prob)
    info = J.T @ np.linalg.solve(Sigma, J)
    info[: 6 * prob.n_pose, : 6 * prob.n_pose] += np.eye(6 * prob.n_pose) / prob.pose_prior**2
    inv = np.linalg.inv(info)
    expected = [(k, f) for k, tg in enumerate(rec.truth.grasps) for f in np.flatnonzero(tg.fingers)]
    assert list(zip(b.grasps.tolist(), b.fingers.tolist())) == expected
    slot = {int(x): i for i, x in enumerate(prob.slots)}
    for c, (k, f) in enumerate(expected):
        i = slot[8 * k + NAIL[f]]
        seen_by = np.unique(prob.track[prob.shape == i])          # the point's sightings are that hand's nail
        assert seen_by.tolist() == [9 * rec.truth.grasps[k].hand + NAIL[f]]
        o = 6 * prob.n_pose + 3 * i
        assert _rel(b.covariance[c], inv[o:o + 3, o:o + 3]) < 1e-8
    tr = np.trace(b.covariance, axis1=1, axis2=2)
    assert b.rms_m == pytest.approx(np.sqrt(tr.mean()))
    assert np.median(tr[b.grasps == 1]) > 2 * np.median(tr[b.grasps == 0])


# -- the object markers ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_markers(tiny):
    """``tiny`` with three markers on the object (their own random streams: the same diodes, bit for bit)."""
    rec0, first, last = tiny
    rec = simulate("bottle", seed=2001, rate=10.0, grasps=2, noise="default", calibration=False, object_markers=3)
    assert np.array_equal(rec.diodes, rec0.diodes, equal_nan=True)
    return rec, first, last


@pytest.mark.parametrize("marker_noise", [None, (4e-4, 0.0), (1e-4, 2e-4)])
def test_with_object_markers_the_sparse_bound_equals_the_dense_one(tiny_markers, marker_noise):
    rec, first, last = tiny_markers
    prob, info = bd.bound_problem(rec, first, last, marker_noise=marker_noise)
    is_m = prob.track >= bd.N_DIODE_TRACKS
    assert info["marker_sightings"] == is_m.sum() > 2 * (last - first) and prob.n_shape == 16 + 3
    assert set(prob.track[is_m]) == {18, 19, 20} and np.all(prob.j_wobble[is_m] == 0)
    assert prob.basis[np.flatnonzero(is_m)].nnz == 0                       # no wobble on the object's own markers
    if marker_noise is not None:
        assert np.all(prob.white_std()[is_m] == marker_noise[0]) and np.all(prob.white_std()[~is_m] == prob.white)
    dense = bd.crb_dense(prob)
    assert _rel(bd.crb_sparse(prob), dense) < 1e-8
    assert np.all(np.linalg.eigvalsh(dense) > 0)


def test_object_markers_only_add_information(tiny, tiny_markers):
    """The bound with markers lies below the bound without, in every direction (information only grows), and well
    below (three markers seen in most frames); left out, the markers' recording gives the plain one bit for bit."""
    rec0, first, last = tiny
    rec, _, _ = tiny_markers
    plain = bd.crb_sparse(bd.bound_problem(rec0, first, last)[0])
    assert np.array_equal(bd.crb_sparse(bd.bound_problem(rec, first, last, markers=False)[0]), plain)
    with_m = bd.crb_sparse(bd.bound_problem(rec, first, last)[0])
    assert np.linalg.eigvalsh(plain - with_m).min() > -1e-12 * np.abs(plain).max()
    assert np.trace(with_m[:3, :3]) < 0.5 * np.trace(plain[:3, :3])
    # quieter markers, a lower bound again; their noise told as the simulator's own, the scalar bound
    quiet = bd.crb_sparse(bd.bound_problem(rec, first, last, marker_noise=(4e-4, 0.0))[0])
    assert np.linalg.eigvalsh(with_m - quiet).min() > -1e-12 * np.abs(with_m).max()
    assert np.trace(quiet) < np.trace(with_m)
    p = json.loads(rec.meta["params"])["noise"]
    same = bd.crb_sparse(bd.bound_problem(rec, first, last, marker_noise=(p["diode_sigma"], p["diode_bias_sigma"]))[0])
    assert _rel(same, with_m) < 1e-9
    b = bd.final_pose_bound(rec, first, last)
    assert b.marker_sightings > 0 and b.position_std_m < bd.final_pose_bound(rec0, first, last).position_std_m


def test_the_marker_sightings_are_the_simulators_and_their_jacobians_match(tiny_markers):
    """Each marker sighting kept lies within the noise of ``T_t m_j`` (the truth's marker, object frame), and its
    pose Jacobian is the central difference of ``T Exp(xi) m_j``."""
    rec, first, last = tiny_markers
    prob, _ = bd.bound_problem(rec, first, last)
    W = rec.truth.world_T_object
    m_obj = rec.truth.object_markers @ W[first, :3, :3].T + W[first, :3, 3]
    for s in np.flatnonzero((prob.track >= bd.N_DIODE_TRACKS) & (prob.pose >= 0))[::37]:
        t, j = int(prob.tick[s]), int(prob.track[s]) - bd.N_DIODE_TRACKS
        T = W[t] @ inverse_pose(W[first])
        assert np.linalg.norm(rec.object_markers[t, j] - (T[:3, :3] @ m_obj[j] + T[:3, 3])) < 0.004
        assert np.allclose(prob.j_shape[s], T[:3, :3])
        num = np.zeros((3, 6))
        for i in range(6):
            dx = np.zeros(6)
            dx[i] = 1e-6
            Tp, Tm = T @ se3_exp(dx), T @ se3_exp(-dx)
            num[:, i] = ((Tp[:3, :3] @ m_obj[j] + Tp[:3, 3]) - (Tm[:3, :3] @ m_obj[j] + Tm[:3, 3])) / 2e-6
        assert np.abs(num - prob.j_pose[s]).max() < 1e-7


def test_with_object_markers_an_unbiased_estimators_covariance_lies_above_the_bound(tiny_markers):
    """The white-noise least squares of diodes and markers together (unbiased) under the true errors, among them
    each marker's own AR(1) track: never below the bound, and above it somewhere."""
    rec, first, last = tiny_markers
    p, _ = bd.bound_problem(rec, first, last)
    cov_ls = _white_ls_final_covariance(p)
    L = np.linalg.cholesky(bd.crb_sparse(p))
    gap = np.linalg.eigvalsh(np.linalg.solve(L, np.linalg.solve(L, cov_ls).T))
    assert gap.min() > 1.0 - 1e-6 and gap.max() > 1.05


def test_the_graphs_true_covariance_refuses_a_solve_with_object_markers():
    """It covers the gloves' diodes only: with the markers in the solve it says so instead of indexing past the
    hands."""
    import dualgrasp_fg as dg

    rec = simulate("bottle", seed=2001, rate=20.0, grasps=2, noise="default", object_markers=3)
    r = dg.reconstruct(rec, "graph")
    with pytest.raises(bd.BoundError, match="object markers"):
        bd.graph_true_covariance_at_truth(rec, r)


def _model_estimator_dense(prob, model) -> np.ndarray:
    """The final pose's covariance under ``prob``'s errors of the GLS that assumes ``model``'s, written out:
    ``M Sigma M^T`` with ``M = (J^T Sigma_m^-1 J + prior)^-1 J^T Sigma_m^-1``."""
    J, Sigma = bd.dense_system(prob)
    _, Sigma_m = bd.dense_system(model)
    Wj = np.linalg.solve(Sigma_m, J)
    info = J.T @ Wj
    info[: 6 * prob.n_pose, : 6 * prob.n_pose] += np.eye(6 * prob.n_pose) / prob.pose_prior**2
    M = np.linalg.solve(info, Wj.T)[6 * prob.final:6 * prob.final + 6]
    return M @ Sigma @ M.T


def _gen_eig(C, P):
    L = np.linalg.cholesky(P)
    M = np.linalg.solve(L, np.linalg.solve(L, C).T)
    return np.linalg.eigvalsh(0.5 * (M + M.T))


@pytest.mark.parametrize("slow, wobble", [(True, True), (True, False), (False, True), (False, False)])
def test_an_estimator_modelling_part_of_the_errors_has_the_dense_covariance_and_lies_above_the_bound(tiny, slow,
                                                                                                   wobble):
    rec, first, last = tiny
    prob, _ = bd.bound_problem(rec, first, last)
    model = bd.error_model_variant(prob, slow=slow, wobble=wobble)
    assert (model.n_knots > 0) == wobble and (bd._biased(model).size > 0) == slow
    cov = bd.estimator_covariance(prob, model)
    assert _rel(cov, _model_estimator_dense(prob, model)) < 1e-7
    crb = bd.crb_sparse(prob)
    ev = _gen_eig(cov, crb)
    if slow and wobble:                                    # the model is the truth: the estimator is efficient
        assert _rel(cov, crb) < 1e-7
    else:                                                  # any other linear unbiased estimator lies above it
        assert ev.min() > 1.0 - 1e-7 and ev.max() > 1.01


def test_the_white_model_is_the_white_least_squares_and_a_wrong_model_is_refused(tiny):
    rec, first, last = tiny
    prob, _ = bd.bound_problem(rec, first, last)
    white = bd.error_model_variant(prob, slow=False, wobble=False)
    assert white.white == pytest.approx(np.hypot(prob.white, prob.slow)) and white.n_knots == 0
    assert _rel(bd.estimator_covariance(prob, white), _white_ls_final_covariance(prob)) < 1e-6
    with pytest.raises(bd.BoundError, match="must hold the problem's sightings"):
        bd.estimator_covariance(prob, dataclasses.replace(white, final=white.final - 1))
    with pytest.raises(bd.BoundError, match="must hold the problem's sightings"):
        bd.estimator_covariance(prob, dataclasses.replace(white, shape=np.roll(white.shape, 1)))


@pytest.mark.parametrize("slow, wobble", [(False, True), (True, False)])
def test_a_partial_model_keeps_the_markers_own_errors(tiny_markers, slow, wobble):
    """Per-sighting errors (object markers with their own white and slow std): the partial model folds each
    sighting's own slow std into its white one, and the covariance is still the dense one."""
    rec, first, last = tiny_markers
    prob, info = bd.bound_problem(rec, first, last, marker_noise=(1e-4, 2e-4))
    is_m = prob.track >= bd.N_DIODE_TRACKS
    assert info["marker_sightings"] > 0 and is_m.any()
    model = bd.error_model_variant(prob, slow=slow, wobble=wobble)
    if not slow:
        assert np.allclose(model.white_std()[is_m], np.hypot(1e-4, 2e-4))
        assert np.allclose(model.white_std()[~is_m], np.hypot(prob.white, prob.slow))
        assert bd._biased(model).size == 0
    cov = bd.estimator_covariance(prob, model)
    assert _rel(cov, _model_estimator_dense(prob, model)) < 1e-7
    assert _gen_eig(cov, bd.crb_sparse(prob)).min() > 1.0 - 1e-7
