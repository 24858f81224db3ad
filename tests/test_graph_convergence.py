"""The chain's drift direction: a Gauss-Newton step moves each grasp's diode set with its grasp's frames
(:mod:`dualgrasp_fg.estimate._graph_retract`), which is the old additive update to first order (the same step and
fixed point) and exact along that direction, so a long chain whose initial guess has drifted converges in full
steps where the additive update had to halve them.
"""

from __future__ import annotations

import numpy as np
import pytest

from dualgrasp_fg.estimate import _graph_core as core
from dualgrasp_fg.estimate import _graph_retract as retract
from dualgrasp_fg.estimate import graph as G
from dualgrasp_fg.estimate._graph_problem import build_problem, initial_guess
from dualgrasp_fg.estimate.graph import GraphParams, NoiseParams, SolverParams
from dualgrasp_fg.geometry import se3_exp, se3_log

from .test_graph import synthetic


@pytest.fixture(scope="module")
def solved():
    """A 32 s synthetic chain (16 grasps, 60 Hz), its problem and its minimum (converged far below rel_tol)."""
    rec, tl, _ = synthetic(seed=1, rate=60.0, duration=32.0, n_grasps=16)
    params = GraphParams(noise=NoiseParams(covariance="white"))
    T0, shapes = initial_guess(rec, tl, params)
    prob, _ = build_problem(rec, tl, params, init_shapes=shapes)
    P0 = np.array([shapes[g][d] for g, d in zip(prob.var_g, prob.var_d)])
    sol = G._gauss_newton(prob, core.State(T0, P0, np.zeros(prob.n_knot)), None, SolverParams(), [], 1e-12)
    assert sol.converged
    return prob, sol.state


def _turned(prob, st, xi_g: np.ndarray) -> core.State:
    """``st`` with each grasp's frames turned by its ``xi_g`` (the mean of the grasps holding a frame) and its
    diode set by the inverse: the chain's drift direction, which the sightings see only in the handovers."""
    xi = np.zeros((prob.N, 6))
    n = np.zeros(prob.N)
    for g in range(prob.n_hand_grasps):
        a, b = prob.grasp_range[g]
        xi[a:b] += xi_g[g]
        n[a:b] += 1
    E = se3_exp(xi_g[prob.var_g])
    P = np.einsum("nji,nj->ni", E[:, :3, :3], st.P - E[:, :3, 3])
    return core.State(st.T @ se3_exp(xi / np.maximum(n, 1)[:, None]), P, st.K.copy())


def test_riding_is_the_additive_step_to_first_order_and_exact_along_a_grasp_s_drift(solved, monkeypatch):
    prob, st = solved
    rng = np.random.default_rng(0)
    g = prob.n_hand_grasps // 2
    a, b = prob.grasp_range[g]
    mine = prob.var_g == g
    # grasp g's frames all turned by one xi, its diodes by the step's linear part: its sightings do not change
    xi = np.array([0.2, -0.1, 0.15, 0.01, 0.02, -0.01])
    dxi = np.zeros((prob.N, 6))
    dxi[a:b] = xi
    P = st.P
    dP = -(np.cross(xi[:3], P) + xi[3:])
    ride = retract.ride_points(prob, P, dP, dxi)
    E = se3_exp(xi)
    assert np.abs(P[mine] @ E[:3, :3].T + E[:3, 3] - P[mine]).max() > 1e-2                  # a real turn
    np.testing.assert_allclose(ride[mine] @ E[:3, :3].T + E[:3, 3], P[mine], atol=1e-12)     # exactly undone
    monkeypatch.setattr(retract, "RIDE", False)
    added = retract.ride_points(prob, P, dP, dxi)
    assert np.abs(added[mine] @ E[:3, :3].T + E[:3, 3] - P[mine]).max() > 1e-3               # off at 2nd order
    monkeypatch.setattr(retract, "RIDE", True)
    # any step, made small: the two updates agree to first order (their difference shrinks as the square)
    d1, d2 = rng.normal(size=(prob.N, 6)), rng.normal(size=P.shape)
    diff = [np.abs(retract.ride_points(prob, P, e * d2, e * d1) - (P + e * d2)).max() for e in (1e-3, 1e-4)]
    assert diff[1] < 0.02 * diff[0]


def test_a_drifted_chain_converges_in_full_steps_to_the_same_minimum(solved, monkeypatch):
    """The chain turned along its drift direction by up to 0.3 rad at its end (what the initial guess of a long
    recording has accumulated): the additive update overshoots (quarter steps, twice as many iterations); riding
    takes full steps, and both end at the minimum."""
    prob, sol = solved
    G_ = prob.n_hand_grasps
    xi_g = np.zeros((G_, 6))
    xi_g[:, 0] = 0.3 * np.arange(G_) / G_
    xi_g[:, 2] = 0.15 * np.arange(G_) / G_
    start = _turned(prob, sol, xi_g)
    c_min = core.total_cost(prob, sol, None)[0]
    assert core.total_cost(prob, start, None)[0] > 10 * c_min
    runs = {}
    for ride in (False, True):
        monkeypatch.setattr(retract, "RIDE", ride)
        log: list[dict] = []
        r = G._gauss_newton(prob, start, None, SolverParams(), log, 1e-6)
        assert r.converged
        scales = [e["step_scale"] for e in log if "step_scale" in e]
        xi = se3_log(np.linalg.inv(sol.T[-1:]) @ r.state.T[-1:])[0]
        runs[ride] = (r.iterations, min(scales), r.cost - c_min, np.abs(xi).max())
    (it_add, s_add, dc_add, dx_add), (it_ride, s_ride, dc_ride, dx_ride) = runs[False], runs[True]
    assert s_ride == 1.0 and s_add < 1.0, runs
    assert it_ride <= 4 and it_ride + 2 <= it_add, runs
    # the same minimum: within the tolerance's reach of it (rel_tol 1e-6 of a cost of ~2.3e4), the final pose
    # within a small fraction of its white standard deviation (~1e-3 rad, 1e-3 m)
    assert 0 <= dc_ride < 0.02 and 0 <= dc_add < 0.02, runs
    assert dx_ride < 1e-4 and dx_add < 1e-4, runs


def test_a_full_steps_small_decrease_ends_the_solve_only_when_the_model_agreed():
    """A full step that achieves far less than its model predicted (4.1 of 277, under a tolerance of 7.3) says
    the model was off along it, not that the minimum is near."""
    from dualgrasp_fg.estimate.graph import MODEL_AGREEMENT, step_converged

    cost, tol = 7.3e6, 1e-6
    assert not step_converged(4.1, 277.0, cost, 1.0, tol)
    assert step_converged(4.1, 5.0, cost, 1.0, tol)
    assert step_converged(4.1, 4.1 / MODEL_AGREEMENT, cost, 1.0, tol)
    assert not step_converged(4.1, 5.0, cost, 0.5, tol)  # a cut step
    assert not step_converged(8.0, 9.0, cost, 1.0, tol)  # above the tolerance
    assert not step_converged(-1.0, 5.0, cost, 1.0, tol)  # the cost rose


def test_a_grasp_s_mean_step_leaves_out_the_frames_that_do_not_fix_its_rotation():
    # a stretch in which the holding hand shows one diode: a step turns those frames along their flat direction;
    # the grasp's diode set moves with the frames that show three of its diodes, not with that turn
    from .test_graph_speed_stretch import _with_stretches

    rec, tl = _with_stretches(8.0, 1)
    params = GraphParams(noise=NoiseParams(covariance="white"))
    T0, shapes = initial_guess(rec, tl, params)
    prob, _ = build_problem(rec, tl, params, init_shapes=shapes)
    seen = np.diff(prob.fg_start)
    few_of = np.bincount(prob.fg_g[seen < retract.MIN_SEEN], minlength=prob.n_grasps)
    g = int(few_of.argmax())
    pairs = np.flatnonzero(prob.fg_g == g)
    few = pairs[seen[pairs] < retract.MIN_SEEN]
    assert few.size >= 50                                  # the one-second stretch
    xi = np.array([0.02, -0.01, 0.015, 0.001, 0.002, -0.001])
    dxi = np.zeros((prob.N, 6))
    dxi[prob.fg_i[pairs]] = xi
    dxi[prob.fg_i[few]] = [0.8, 0.0, 0.0, 0.0, 0.05, 0.0]  # the stretch's frames turned far
    np.testing.assert_allclose(retract.grasp_mean_steps(prob, dxi)[g], xi, atol=1e-15)
    P = np.array([shapes[q][d] for q, d in zip(prob.var_g, prob.var_d)])
    mine = prob.var_g == g
    dP = -(np.cross(xi[:3], P) + xi[3:])
    E = se3_exp(xi)
    ride = retract.ride_points(prob, P, dP, dxi)
    np.testing.assert_allclose(ride[mine] @ E[:3, :3].T + E[:3, 3], P[mine], atol=1e-12)     # exactly undone


def test_a_grasp_that_never_shows_three_diodes_keeps_the_plain_mean_of_its_frames():
    import types

    # two grasps over frames 0-3 and 2-5, the second showing two diodes in every frame; and an object-marker set
    # over frames 0-5 (the problem's last "grasp"), seen by three markers in every frame
    prob = types.SimpleNamespace(grasp_range=np.array([[0, 4], [2, 6], [0, 6]]), n_hand_grasps=2,
                                 fg_i=np.array([0, 0, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 5, 5]),
                                 fg_g=np.array([0, 2, 0, 2, 0, 1, 2, 0, 1, 2, 1, 2, 1, 2]))
    prob.fg_start = np.concatenate([[0], np.cumsum([4, 3, 1, 3, 3, 2, 3, 5, 2, 3, 2, 3, 2, 3])])
    dxi = np.arange(36, dtype=float).reshape(6, 6) ** 1.5
    mean = retract.grasp_mean_steps(prob, dxi)
    np.testing.assert_allclose(mean[0], (4 * dxi[0] + 3 * dxi[2] + 5 * dxi[3]) / 12)   # frame 1 shows one diode
    np.testing.assert_allclose(mean[1], dxi[2:6].mean(axis=0))
    np.testing.assert_array_equal(mean[2], 0.0)                                        # markers: added to
