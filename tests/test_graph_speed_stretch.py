"""Stretches the motion prior alone carries (one diode seen for a second): the Newton pass of
:mod:`dualgrasp_fg.estimate._graph_stretch` works on the batch linearisation's own terms, converges, leaves the
other poses alone, and the whole solve gives the same answer without more iterations as the recording grows.
"""

from __future__ import annotations

import numpy as np
import pytest

from dualgrasp_fg.estimate import _graph_core as core
from dualgrasp_fg.estimate import _graph_stretch as gs
from dualgrasp_fg.estimate._graph_problem import build_problem, initial_guess
from dualgrasp_fg.estimate.graph import DriftParams, GraphParams, NoiseParams, SolverParams, estimate_graph
from dualgrasp_fg.geometry import se3_exp, se3_log

from .test_graph import OFFSETS, synthetic


def _with_stretches(duration: float, n_stretch: int, rate: float = 60.0, length: float = 1.0, seed: int = 3):
    """A synthetic recording (fast motion) in which, in the middle of ``n_stretch`` grasps, the holding hand shows
    one diode only for ``length`` seconds."""
    rec, tl, _ = synthetic(seed=seed, rate=rate, duration=duration, n_grasps=int(duration // 2), sigma=5e-4,
                           motion=2.0)
    D = np.array(rec.diodes)
    for k in range(n_stretch):
        g = tl.grasps[1 + 2 * k]
        mid = (g.start + g.end) // 2
        half = int(length * rate / 2)
        D[mid - half:mid + half, g.hand, 1:8] = np.nan
    return rec.with_diodes(D), tl


def _problem(drift: bool):
    rec, tl = _with_stretches(8.0, 1)
    params = GraphParams(noise=NoiseParams(sigma=5e-4), drift=DriftParams(enabled=drift, interval=0.6))
    T0, shapes = initial_guess(rec, tl, params)
    prob, _ = build_problem(rec, tl, params, init_shapes=shapes)
    P0 = np.array([shapes[g][d] for g, d in zip(prob.var_g, prob.var_d)])
    K = 0.01 * np.random.default_rng(0).normal(size=prob.n_knot)
    return prob, core.State(T0, P0, K)


@pytest.mark.parametrize("drift", [False, True])
def test_the_stretch_terms_are_the_linearisation_s_rows(drift):
    prob, st = _problem(drift)
    stretches = gs.weak_stretches(prob, 0.25)
    assert len(stretches) == 1
    (a, b), n = stretches[0], stretches[0][1] - stretches[0][0]
    assert b - a >= 60                      # the one-second stretch and its padding
    lin = core.linearize(prob, st, None, prob.fg_columns())
    w = gs._window(prob, st, a, b)
    cost, g, H = gs._terms(prob, st, None, w, st.T[w.c0:w.c1], gn=True)
    scale = np.abs(lin.D[a:b]).max()
    np.testing.assert_allclose(g, lin.gf[a:b], rtol=1e-9, atol=1e-9 * np.abs(lin.gf[a:b]).max())
    np.testing.assert_allclose(H[0], lin.D[a:b], rtol=1e-9, atol=1e-10 * scale)
    np.testing.assert_allclose(H[1, :n - 1], lin.O1[a:b - 1], rtol=1e-9, atol=1e-10 * scale)
    np.testing.assert_allclose(H[2, :n - 2], lin.O2[a:b - 2], rtol=1e-9, atol=1e-10 * scale)
    # the stretch's cost is the part of the total that its poses change
    T2 = st.T.copy()
    T2[a:b] = T2[a:b] @ se3_exp(1e-3 * np.random.default_rng(1).normal(size=(n, 6)))
    c2 = gs._terms(prob, st, None, w, T2[w.c0:w.c1], grad=False)[0]
    total = core.total_cost(prob, st, None)[0]
    total2 = core.total_cost(prob, core.State(T2, st.P, st.K), None)[0]
    assert total2 - total == pytest.approx(c2 - cost, rel=1e-8)


def test_the_hessian_predicts_the_gradient_and_the_batch_equals_one_at_a_time():
    prob, st = _problem(False)
    (a, b), = gs.weak_stretches(prob, 0.25)
    w = gs._window(prob, st, a, b)
    C = st.T[w.c0:w.c1]
    H = gs._fd_hessian(prob, st, None, w, C)
    d = 1e-4 * np.random.default_rng(2).normal(size=(b - a, 6))
    C2 = C.copy()
    C2[a - w.c0:b - w.c0] = C[a - w.c0:b - w.c0] @ se3_exp(d)
    g0 = gs._terms(prob, st, None, w, C)[1]
    g1 = gs._terms(prob, st, None, w, C2)[1]
    n = b - a
    Hd = np.einsum("nij,nj->ni", H[0], d)
    Hd[:-1] += np.einsum("nij,nj->ni", H[1, :n - 1], d[1:])
    Hd[1:] += np.einsum("nji,nj->ni", H[1, :n - 1], d[:-1])
    Hd[:-2] += np.einsum("nij,nj->ni", H[2, :n - 2], d[2:])
    Hd[2:] += np.einsum("nji,nj->ni", H[2, :n - 2], d[:-2])
    assert np.linalg.norm(g1 - g0 - Hd) < 1e-2 * np.linalg.norm(g1 - g0)
    G = gs._gradients(prob, st, None, w, np.stack([C, C2]))
    np.testing.assert_allclose(G[0], g0, rtol=1e-12, atol=1e-12 * np.abs(g0).max())
    np.testing.assert_allclose(G[1], g1, rtol=1e-12, atol=1e-12 * np.abs(g1).max())


def test_relaxing_solves_the_stretch_and_leaves_the_rest():
    prob, st = _problem(False)
    stretches = gs.weak_stretches(prob, 0.25)
    (a, b), = stretches
    before = core.total_cost(prob, st, None)[0]
    out, steps, dec = gs.relax_stretches(prob, st, None, stretches, tol=1e-6)
    after = core.total_cost(prob, out, None)[0]
    assert steps >= 2 and dec > 0
    assert before - after == pytest.approx(dec, rel=1e-6)
    keep = np.ones(prob.N, dtype=bool)
    keep[a:b] = False
    np.testing.assert_array_equal(out.T[keep], st.T[keep])
    # a solved stretch: Gauss-Newton predicts (almost) nothing more there
    w = gs._window(prob, out, a, b)
    _, g, H = gs._terms(prob, out, None, w, out.T[w.c0:w.c1], gn=True)
    step, _ = gs._direction(None, H, g)
    assert -0.5 * float(np.sum(g * step)) < 1e-6


def _solve(rec, tl, stretch_newton, rel_tol=1e-6, max_iterations=100):
    params = GraphParams(noise=NoiseParams(sigma=5e-4, covariance="white"),
                         solver=SolverParams(stretch_newton=stretch_newton, rel_tol=rel_tol,
                                             max_iterations=max_iterations))
    m = estimate_graph(rec, tl, OFFSETS, params)
    assert m.solver.converged
    return m


def test_at_480_hz_the_pass_saves_the_slow_tail_with_the_same_answer():
    """One second with one diode seen, at 480 Hz: Gauss-Newton alone ends in a slow tail of halved steps that
    turn the stretch's poses (run on, it needs hundreds); with the pass the solve takes fewer iterations and
    ends lower, and its final pose is Gauss-Newton's to a small fraction of that pose's standard deviation."""
    rec, tl = _with_stretches(4.0, 1, rate=480.0)
    plain = _solve(rec, tl, None)
    newton = _solve(rec, tl, 0.25)
    assert newton.solver.iterations < plain.solver.iterations
    assert newton.solver.final_error <= plain.solver.final_error
    assert any("stretch_newton_steps" in e for e in newton.solver.extra["log"])
    xi = se3_log(np.linalg.inv(plain.world_T_object[-1:]) @ newton.world_T_object[-1:])[0]
    std = np.sqrt(np.diag(np.asarray(plain.covariance[-1])))
    assert np.abs(xi / std).max() < 0.05, xi / std
