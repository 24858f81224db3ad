"""The final pose's covariance under correlated errors (estimate/_graph_sandwich.py) and the error model measured
from the recording (estimate/_graph_errors.py)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from dualgrasp_fg import geometry as lie
from dualgrasp_fg.errors import EstimationError
from dualgrasp_fg.estimate import _graph_core as core
from dualgrasp_fg.estimate import graph as graph_mod
from dualgrasp_fg.estimate._graph_sandwich import _responses, _toeplitz_sum, final_influence
from dualgrasp_fg.estimate.graph import ErrorModel, GraphParams, NoiseParams, estimate_graph

from .test_graph import OFFSETS, synthetic


def test_toeplitz_sum_is_the_double_sum():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 2, 6, 3))
    X[5:9] = 0.0  # a gap: unseen frames contribute nothing but keep their place in time
    phi = 0.8
    n = X.shape[0]
    K = phi ** np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
    brute = np.einsum("ij,ikpa,jkqa->pq", K, X, X)
    np.testing.assert_allclose(_toeplitz_sum(X, phi), brute, rtol=1e-10, atol=1e-10)


def _solved(seed=3, sigma=1e-3):
    rec, tl, truth = synthetic(seed=seed, rate=40.0, duration=3.0, n_grasps=2, sigma=sigma)
    params = GraphParams(noise=NoiseParams(sigma=sigma, outlier_gate=None, robust_k=None, covariance="white"))
    prob, st = graph_mod._setup(rec, tl, params, None, None, {})
    res = graph_mod._gauss_newton(prob, st, None, dataclasses.replace(params.solver, rel_tol=1e-14), [], 1e-14)
    fact = res.fact if res.fact is not None else core.solve_step(prob, res.lin)[2]
    return rec, tl, truth, params, prob, res, fact


def test_influence_predicts_how_the_final_pose_moves_with_the_sightings():
    """``X_s = w u_s^T R_s^T`` is the linear response of the final pose to each sighting's error: re-solving with
    every sighting moved by a small random ``n`` moves the final pose by ``sum_s X_s n_s``. (Exactly so where the
    residuals are small: the Gauss-Newton information leaves out the residuals' second-order terms, which at 1 mm
    of noise change the response by several per cent.)"""
    rec, tl, truth, params, prob, res, fact = _solved(sigma=1e-6)
    Gx, Gy = final_influence(prob, res.lin, fact)
    u, w, _ = _responses(prob, res.state, Gx, Gy, None)
    R = res.state.T[prob.fg_i[prob.s_fg], :3, :3]
    X = w[:, None, None] * np.einsum("sai,sba->sib", u, R)
    n = np.random.default_rng(1).normal(size=prob.s_z.shape) * 1e-7
    prob2 = dataclasses.replace(prob, s_z=prob.s_z + n)
    res2 = graph_mod._gauss_newton(prob2, res.state, None, dataclasses.replace(params.solver, rel_tol=1e-14), [], 1e-14)
    moved = lie.se3_log(lie.pose_between(res.state.T[-1], res2.state.T[-1]))
    predicted = np.einsum("sia,sa->i", X, n)
    assert np.linalg.norm(moved) > 1e-8
    np.testing.assert_allclose(moved, predicted, rtol=2e-3, atol=1e-11)
    # and G's final block is the white model's marginal covariance
    np.testing.assert_allclose(Gx[-1], core.reduced_marginal(fact, fact.red_index[prob.N - 1] + np.arange(6)),
                               rtol=1e-9, atol=1e-15)


def test_white_errors_give_back_the_graphs_own_covariance():
    rec, tl, truth = synthetic(seed=4, rate=40.0, duration=3.0, n_grasps=3, sigma=1e-3)
    base = NoiseParams(sigma=1e-3, outlier_gate=None, robust_k=None)
    m_white = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=dataclasses.replace(base, covariance="white")))
    told = dataclasses.replace(base, errors=ErrorModel(white=1e-3))
    m_told = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=told))
    np.testing.assert_allclose(m_told.final_covariance, m_white.final_covariance, rtol=1e-6, atol=1e-16)
    assert m_told.meta["error_model"]["source"] == "told"
    # the white covariance the correlated one replaced is kept, in the model's own (unshifted) object frame
    np.testing.assert_allclose(m_told.meta["error_model"]["white_final_covariance"], m_white.final_covariance,
                               rtol=1e-9, atol=1e-18)
    # a slow part and a wobble only add uncertainty
    slow = dataclasses.replace(base, errors=ErrorModel(white=1e-3, slow=1e-3, tau=1.0, wobble=0.01, wobble_tau=0.5))
    m_slow = estimate_graph(rec, tl, OFFSETS, GraphParams(noise=slow))
    assert np.all(np.linalg.eigvalsh(m_slow.final_covariance - m_white.final_covariance) > -1e-14)
    assert np.trace(m_slow.final_covariance) > 3 * np.trace(m_white.final_covariance)


def test_parameters_are_checked():
    with pytest.raises(EstimationError, match="covariance"):
        NoiseParams(covariance="diagonal")
    with pytest.raises(EstimationError, match="ErrorModel.white"):
        ErrorModel(white=0.0)
    with pytest.raises(EstimationError, match="ErrorModel.tau"):
        ErrorModel(white=1e-4, slow=1e-4, tau=-1.0)
    assert NoiseParams(errors={"white": 1e-4}).errors == ErrorModel(white=1e-4)
    assert GraphParams().with_(covariance="white").noise.covariance == "white"


@pytest.fixture(scope="module")
def default_trials():
    """Five simulated demonstrations with the default profile's errors (white + slowly varying diode error, the
    hands' wobble, outliers, FSR noise): the graph with nothing told, both covariances of each solve."""
    from drivers.sim import simulate
    from dualgrasp_fg.evaluate import evaluate
    from dualgrasp_fg.pipeline import reconstruct

    out = []
    for seed in range(3000, 3005):
        rec = simulate("bottle", seed=seed, rate=60.0, grasps=8, noise="default")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = reconstruct(rec, "graph", features=False)
        m = evaluate(r.model, rec, timeline=r.timeline)
        em = r.model.meta["error_model"]
        cov = np.array(r.model.covariance, copy=True)
        cov[-1] = em["white_final_covariance"]
        white = evaluate(dataclasses.replace(r.model, covariance=cov), rec, timeline=r.timeline)["final_pose_nees"]
        out.append((m["final_pose_nees"], white, em))
    return out


def test_the_measured_error_model_is_the_simulated_one(default_trials):
    """The default profile: diodes 0.4 mm white and 0.4 mm slow (tau 1 s), wobble 0.8 mm at the back of the hand
    (about 7.6 mrad). Measured from each recording alone: within 25 % (diodes) and a factor 2 (wobble)."""
    white = np.median([em["white_m"] for _, _, em in default_trials])
    slow = np.median([em["slow_m"] for _, _, em in default_trials])
    wobble = np.median([em["wobble_rad"] for _, _, em in default_trials])
    assert white == pytest.approx(4e-4, rel=0.25)
    assert slow == pytest.approx(4e-4, rel=0.25)
    assert 0.0038 < wobble < 0.0152
    assert all(em["source"] == "measured" and em["wobble_in_covariance"] for _, _, em in default_trials)


def test_the_correlated_covariance_is_honest_where_the_white_one_is_not(default_trials):
    """Five trials cannot pin a mean NEES down (its 95 % interval for 5 honest trials is 3.3-9.6); they do show the
    difference: the white model's NEES is several times the chi-square's, the correlated one's is not."""
    corr = np.array([c for c, _, _ in default_trials])
    white = np.array([w for _, w, _ in default_trials])
    assert corr.mean() < 12.0, corr
    assert white.mean() > 3 * corr.mean(), (white, corr)


def test_series_weights_are_the_gls_weights_of_each_series_mean():
    """Per series, the weights are ``Sigma^-1 1`` of its white + first-order Gauss-Markov errors over its real time
    gaps, up to one scale for all series; a sample inside a long unbroken series weighs 1 and its ends far more;
    without a slow part every weight is 1."""
    from dualgrasp_fg.estimate._graph_errors import series_weights

    rng = np.random.default_rng(4)
    t = np.r_[np.sort(rng.uniform(0.0, 2.0, 60)), 5.0 + np.arange(400) / 120.0]
    ser = np.r_[np.full(60, 7), np.full(400, 2)]
    perm = rng.permutation(t.size)                       # the sightings in any order
    white, slow, tau = 1e-4, 3e-4, 0.35
    v = np.empty(t.size)
    v[perm] = series_weights(ser[perm], t[perm], white, slow, tau)
    scale = []
    for k in (7, 2):
        tk = t[ser == k]
        Sig = white**2 * np.eye(tk.size) + slow**2 * np.exp(-np.abs(tk[:, None] - tk[None, :]) / tau)
        ref = np.linalg.solve(Sig, np.ones(tk.size))
        np.testing.assert_allclose(v[ser == k] / ref, v[ser == k][0] / ref[0], rtol=1e-9)
        scale.append(v[ser == k][0] / ref[0])
    assert scale[0] == pytest.approx(scale[1], rel=1e-9)
    long = v[ser == 2]
    assert long[200] == pytest.approx(1.0, rel=1e-6)
    assert long[0] > 10 and long[-1] > 10
    np.testing.assert_array_equal(series_weights(ser, t, white, 0.0, tau), np.ones(t.size))
    np.testing.assert_array_equal(series_weights(np.arange(4), np.arange(4.0), white, slow, tau), np.ones(4))
    with pytest.raises(EstimationError, match="same time"):
        series_weights(np.zeros(3, int), np.array([0.0, 0.1, 0.1]), white, slow, tau)


def test_the_solve_weighs_by_series_only_where_its_covariance_models_the_errors():
    """``weights="auto"``: series weights with the correlated covariance, none with the white one (whose inverse
    information is the covariance only of a solve that weighs as the white model does) nor with drift knots; each
    value as told."""
    from dualgrasp_fg.estimate._graph_problem import build_problem, initial_guess

    rec, tl, _ = synthetic(seed=5, rate=40.0, duration=3.0, n_grasps=2, sigma=1e-3)
    em = ErrorModel(white=2e-4, slow=1e-3, tau=0.5)
    got = {}
    for cov in ("correlated", "white"):
        for w in ("auto", "series", "white"):
            params = GraphParams(noise=NoiseParams(sigma=1e-3, errors=em, covariance=cov, weights=w))
            _, shapes = initial_guess(rec, tl, params)
            prob, _ = build_problem(rec, tl, params, init_shapes=shapes)
            got[cov, w] = prob.s_weight
    assert got["correlated", "auto"] is not None and got["white", "series"] is not None
    np.testing.assert_array_equal(got["correlated", "auto"], got["white", "series"])
    assert got["correlated", "auto"].max() > 5 * got["correlated", "auto"].min()
    assert got["white", "auto"] is None and got["correlated", "white"] is None and got["white", "white"] is None
    for drift, w, on in ((True, "auto", False), (True, "series", True)):
        params = GraphParams(noise=NoiseParams(sigma=1e-3, errors=em, weights=w),
                             drift=graph_mod.DriftParams(enabled=drift))
        _, shapes = initial_guess(rec, tl, params)
        prob, _ = build_problem(rec, tl, params, init_shapes=shapes)
        assert (prob.s_weight is not None) == on
    with pytest.raises(EstimationError, match="weights"):
        NoiseParams(weights="gls")


def _handover_windows(rng, n_windows: int, amp: float, tau: float = 0.5, n: int = 90, dt: float = 1 / 120,
                      diode: float = (1.5e-4) ** 2 / 3, tr: float = 600.0, white: float = 1e-7):
    """Relative rotations of ``n_windows`` handovers drawn from the wobble posterior's own model: hand A two
    seconds into its grasp, hand B from its start, ``amp`` rad per hand (``A^2 / 3`` per component), the diodes'
    slow part (``diode`` per unit ``tr``, 0.35 s) and a white part; each about its own mean."""
    out = []
    for _ in range(n_windows):
        t = np.arange(n) * dt
        ta, tb = t + 2.0, t
        lag = np.abs(t[:, None] - t[None, :])
        K = (2 * np.exp(-lag / tau) - np.exp(-(ta[:, None] + ta) / tau) - np.exp(-(tb[:, None] + tb) / tau)) / 3
        C = amp**2 * K + diode * tr * np.exp(-lag / 0.35) + white * np.eye(n)
        x = np.linalg.cholesky(C) @ rng.normal(size=(n, 3))
        out.append((ta, tb, np.full(n, tr), x - x.mean(axis=0)))
    return out


def test_the_wobble_posterior_finds_the_wobble_its_model_draws():
    """Thirty handovers of a second, drawn from its own model at 7.6 mrad and 0.5 s: the wobble within 15 %, the
    time constant within a factor two; the figures are the same at 480 Hz, where every fourth sample is used."""
    from dualgrasp_fg.estimate._graph_errors import _wobble_posterior

    rng = np.random.default_rng(5)
    wins = _handover_windows(rng, 30, 7.6e-3, n=120)
    a2, tau = _wobble_posterior(wins, 1e-7, (1.5e-4) ** 2 / 3, 0.35, 1 / 120, 1.0)
    assert np.sqrt(a2) == pytest.approx(7.6e-3, rel=0.15) and 0.25 < tau < 1.0, (np.sqrt(a2), tau)
    step = np.tile(np.arange(4) / 480, 120)
    fine = [(np.repeat(ta, 4) + step, np.repeat(tb, 4) + step, np.repeat(tr, 4), np.repeat(x, 4, axis=0))
            for ta, tb, tr, x in wins]
    a2_f, tau_f = _wobble_posterior(fine, 1e-7, (1.5e-4) ** 2 / 3, 0.35, 1 / 480, 1.0)
    assert a2_f == pytest.approx(a2, rel=1e-9) and tau_f == pytest.approx(tau, rel=0.2)


def test_the_wobble_posterior_is_what_the_handovers_cannot_rule_out():
    """No wobble at all: the posterior mean is small against a real hand's (about 7.6 mrad), a tenth of it or
    less (a wobble faster than a few frames looks like the white part); over many short recordings drawn with a
    wobble, it seldom falls short of the truth (the mean of ``A^2 / E[A^2]``, what an honest covariance needs,
    stays near one)."""
    from dualgrasp_fg.estimate._graph_errors import _wobble_posterior

    rng = np.random.default_rng(6)
    args = (1e-7, (1.5e-4) ** 2 / 3, 0.35, 1 / 120, 90 / 120)
    few = _wobble_posterior(_handover_windows(rng, 5, 0.0), *args)[0]
    many = _wobble_posterior(_handover_windows(rng, 60, 0.0), *args)[0]
    assert np.sqrt(few) < 1.5e-3 and np.sqrt(many) < 0.76e-3, (np.sqrt(few), np.sqrt(many))
    ratio = [7.6e-3**2 / _wobble_posterior(_handover_windows(rng, 9, 7.6e-3), *args)[0] for _ in range(12)]
    assert 0.6 < np.mean(ratio) < 1.3 and np.max(ratio) < 3.0, ratio


def test_the_wobble_posterior_says_when_it_cannot_measure_and_thins_long_handovers():
    """Handovers of two samples each: NaN (a note, not a wobble of zero). One handover of 2,400 samples at 120 Hz
    is thinned to :data:`MAX_HANDOVER_SAMPLES` and still finds a wobble of the size it was drawn with."""
    from dualgrasp_fg.estimate import _graph_errors as ge

    rng = np.random.default_rng(7)
    args = (1e-7, (1.5e-4) ** 2 / 3, 0.35, 1 / 120, 0.75)
    short = [(ta[:2], tb[:2], tr[:2], x[:2]) for ta, tb, tr, x in _handover_windows(rng, 3, 7.6e-3)]
    assert all(np.isnan(v) for v in ge._wobble_posterior(short, *args))
    (ta, tb, tr, x), = _handover_windows(rng, 1, 7.6e-3, n=2400)
    a2, _ = ge._wobble_posterior([(ta, tb, tr, x)], 1e-7, (1.5e-4) ** 2 / 3, 0.35, 1 / 120, 2.0)
    assert 2e-3 < np.sqrt(a2) < 2.5e-2 and ge.MAX_HANDOVER_SAMPLES == 300
