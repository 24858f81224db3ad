"""The graph solve's cost against length: the pieces that make it linear give the same numbers as the direct
ways, and the Gauss-Newton iterations do not grow with the recording's length.

Timings are not asserted (they depend on the machine and its load); what is asserted is what keeps the cost
linear: the band marginals equal the dense inverse whatever the length, the fused Schur Gram matrix equals
``Y^T Y``, the error model's per-grasp lookups equal the scans they replace, and the iteration count is flat.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from dualgrasp_fg.estimate import _graph_core as core
from dualgrasp_fg.estimate import _graph_errors as gerr
from dualgrasp_fg.estimate import _graph_solve as gsolve
from dualgrasp_fg.estimate._blas import single_blas_thread
from dualgrasp_fg.estimate._graph_band import band_diagonal, band_factor, band_marginals
from dualgrasp_fg.estimate.graph import GraphParams, NoiseParams, estimate_graph

from .test_graph import OFFSETS, _small_problem, synthetic


def _chain_spd(n_blocks: int, b: int, rng, explicit_zeros: bool = True) -> sp.csc_matrix:
    """A symmetric positive definite matrix coupling each block of ``b`` unknowns to the next (a chain in
    time, like the reduced system), shuffled, with explicit zeros tying the first unknown to every other (as the
    assembly's padding does)."""
    n = n_blocks * b
    A = np.zeros((n, n))
    for k in range(n_blocks):
        lo = k * b
        hi = min(n, lo + 2 * b)
        X = rng.normal(size=(hi - lo, hi - lo))
        A[lo:hi, lo:hi] += X @ X.T / (hi - lo)
    A += 0.1 * np.eye(n)
    p = rng.permutation(n)
    A = A[np.ix_(p, p)]
    S = sp.coo_matrix(A)
    rows, cols, vals = [S.row], [S.col], [S.data]
    if explicit_zeros:
        rows.append(np.zeros(n, dtype=np.int64))
        cols.append(np.arange(n))
        vals.append(np.zeros(n))
    return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)), A


@pytest.mark.parametrize("n_blocks", [3, 12, 40])
def test_band_marginals_equal_the_dense_inverse(n_blocks):
    rng = np.random.default_rng(n_blocks)
    S, A = _chain_spd(n_blocks, 7, rng)
    bf = band_factor(S)
    assert bf is not None
    # the explicit zeros are dropped: the band stays that of the chain, whatever its length
    assert bf.bs <= 3 * 7 * 2
    inv = np.linalg.inv(A)
    # groups of unknowns that are coupled (one chain block each, in the shuffled numbering) and single dofs
    p_inv = np.argsort(rng.permutation(A.shape[0]))   # any order: groups are given in original dofs
    groups = [np.flatnonzero(np.abs(A[k]) > 0)[:5] for k in range(0, A.shape[0], 11)] + [p_inv[:1]]
    out = band_marginals(bf, groups)
    for g, Sig in zip(groups, out):
        if Sig is None:   # spread over more than two blocks: the caller solves for it
            continue
        np.testing.assert_allclose(Sig, inv[np.ix_(g, g)], rtol=1e-9, atol=1e-12)
    assert sum(s is not None for s in out) >= len(groups) - 1


def test_an_ordered_band_cut_unevenly_gives_the_dense_inverses_blocks():
    """``band_factor`` in an order and with block cuts the caller gives (the sandwich's time order): every
    diagonal block of ``S^-1`` and the maps down the band (``band_diagonal``) are the dense inverse's, the
    marginals too; cuts that leave a block narrower than the band are refused."""
    rng = np.random.default_rng(4)
    S, A = _chain_spd(9, 6, rng, explicit_zeros=False)
    inv = np.linalg.inv(A)
    order = band_factor(S).perm
    b0 = band_factor(S).bs
    bf = band_factor(S, perm=order, cuts=lambda b: np.array([0, b + 3, 2 * b + 4, 3 * b + 9]))
    assert bf is not None and bf.bs == b0 and len(bf.Linv) == 4
    Sig, Amap = band_diagonal(bf)
    P = inv[np.ix_(bf.perm, bf.perm)]                   # the inverse in the band's order
    st = bf.starts
    for k in range(4):
        np.testing.assert_allclose(Sig[k], P[st[k]:st[k + 1], st[k]:st[k + 1]], rtol=1e-9, atol=1e-12)
    for k in range(3):                                  # Sigma_{i,k} = Sigma_{i,k+1} A_k below the block
        below = P[st[k + 1]:, st[k]:st[k + 1]]
        np.testing.assert_allclose(below, P[st[k + 1]:, st[k + 1]:st[k + 2]] @ Amap[k], rtol=1e-8, atol=1e-11)
    g = bf.perm[st[2]:st[2] + 4]
    (m,) = band_marginals(bf, [g])
    np.testing.assert_allclose(m, inv[np.ix_(g, g)], rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="span the band"):
        band_factor(S, perm=order, cuts=lambda b: np.array([0, b - 1, 2 * b]))


def test_band_marginals_leave_far_apart_groups_to_the_caller_and_reduced_marginals_solves_them():
    rng = np.random.default_rng(1)
    S, A = _chain_spd(30, 5, rng, explicit_zeros=False)
    bf = band_factor(S)
    assert bf is not None
    far = np.array([bf.perm[0], bf.perm[-1]])          # the two ends of the band
    (sig,) = band_marginals(bf, [far])
    assert sig is None
    lu = sp.linalg.splu(S.tocsc())
    fact = gsolve.Factorization(red_index=np.zeros(0, np.int64), lu=lu, n_red=S.shape[0], plan=None, factors=[],
                                S=S)
    (sig2,) = gsolve.reduced_marginals(fact, [far])
    np.testing.assert_allclose(sig2, np.linalg.inv(A)[np.ix_(far, far)], rtol=1e-9)
    assert fact.band  # computed once and kept with the factorisation


def test_a_matrix_that_is_not_positive_definite_has_no_band_factor():
    S = sp.csc_matrix(np.diag([1.0, -1.0, 2.0]))
    assert band_factor(S) is None


def test_the_fused_gram_matrix_equals_y_transpose_y():
    _, _, _, prob, st, _ = _small_problem(True)
    lin = core.linearize(prob, st, None, prob.fg_columns())
    plan = gsolve._plan(prob, lin.Bcols)
    for bt in plan.batches:
        fac = gsolve._factor_batch(prob, lin, bt)
        Rd, _ = gsolve._coupling(lin, bt)
        Y = gsolve._forward(fac, Rd)
        G, at = gsolve._forward_gram(fac, Rd, bt.n)
        P, m = bt.fr.shape
        Yf = Y.reshape(P, 6 * m, -1)
        np.testing.assert_allclose(G, np.swapaxes(Yf, 1, 2) @ Yf, rtol=1e-12, atol=1e-12 * np.abs(G).max())
        q = np.arange(P)
        np.testing.assert_array_equal(at[:, 1], Y[q, bt.n - 1])
        np.testing.assert_array_equal(at[:, 0], Y[q, np.maximum(bt.n - 2, 0)])


def test_hand_fits_with_the_grasps_sightings_given_equal_the_scan():
    _, _, _, prob, st, _ = _small_problem(False)
    rng = np.random.default_rng(0)
    rejected = rng.random(prob.s_fg.size) < 0.1
    for g in range(prob.n_hand_grasps):
        frames = np.unique(prob.fg_i[prob.fg_g == g])[::3]
        sel = np.flatnonzero(prob.fg_g[prob.s_fg] == g)
        a = gerr._hand_fits(prob, st, g, frames, rejected)
        b = gerr._hand_fits(prob, st, g, frames, rejected, sel)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


def _iterations(duration: float) -> int:
    # noisy, with outliers (the gate runs) and a third of the sightings lost
    rec, tl, _ = synthetic(seed=3, rate=60.0, duration=duration, n_grasps=int(duration // 2), sigma=2e-3,
                           outliers=0.02, dropout=0.3)
    params = GraphParams(noise=NoiseParams(sigma=2e-3, covariance="white"))
    m = estimate_graph(rec, tl, OFFSETS, params)
    assert m.solver.converged
    return int(m.solver.iterations)


def test_iterations_do_not_grow_with_length():
    """Four times the recording (and the grasps), the same Gauss-Newton iterations: the convergence test is
    relative to the whole cost, and the initial guess's error does not accumulate along the chain."""
    short, long = _iterations(8.0), _iterations(32.0)
    assert short >= 3                  # a solve with work to do (the gate, steps after it)
    assert long <= short + 1, (short, long)


def _blas_threads() -> list[int]:
    from threadpoolctl import threadpool_info
    return [d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"]


def test_blas_is_single_threaded_inside_and_restored_after(monkeypatch):
    monkeypatch.delenv("DUALGRASP_BLAS_THREADS", raising=False)
    before = _blas_threads()
    if not before:
        pytest.skip("no BLAS that threadpoolctl can control in this process")
    with single_blas_thread():
        assert _blas_threads() == [1] * len(before)
        with single_blas_thread():   # nested: still one, and the inner block does not restore
            pass
        assert _blas_threads() == [1] * len(before)
    assert _blas_threads() == before


@pytest.mark.parametrize("drift", [False, True])
def test_the_sandwich_in_chunks_equals_the_sandwich_at_once(monkeypatch, drift):
    from dualgrasp_fg.estimate import _graph_sandwich as sw
    from dualgrasp_fg.estimate._graph_params import ErrorModel

    _, _, _, prob, st, _ = _small_problem(drift)
    lin = core.linearize(prob, st, None, prob.fg_columns())
    _, _, fact = core.solve_step(prob, lin)
    em = ErrorModel(white=4e-4, slow=3e-4, tau=0.5, wobble=2e-3, wobble_tau=0.3)
    rejected = np.random.default_rng(2).random(prob.s_fg.size) < 0.05
    monkeypatch.setattr(sw, "SIGHTING_CHUNK", 10**9)
    whole = sw.sandwich_final_covariance(prob, st, lin, fact, rejected, em)
    monkeypatch.setattr(sw, "SIGHTING_CHUNK", 37)
    chunked = sw.sandwich_final_covariance(prob, st, lin, fact, rejected, em)
    assert prob.s_fg.size > 10 * 37
    np.testing.assert_allclose(chunked, whole, rtol=1e-10, atol=1e-12 * np.abs(whole).max())
    # and the chunks' responses are the rows of the responses of all sightings
    Gx, Gy = sw.final_influence(prob, lin, fact)
    u, w, _ = sw._responses(prob, st, Gx, Gy, rejected)
    u2, w2, _ = sw._responses(prob, st, Gx, Gy, rejected, slice(40, 90))
    np.testing.assert_allclose(u2, u[40:90], rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(w2, w[40:90])


@pytest.mark.parametrize("drift", [False, True])
def test_residuals_and_linearisation_in_parts_equal_them_at_once(monkeypatch, drift):
    _, _, _, prob, st, _ = _small_problem(drift)
    cols = prob.fg_columns()
    e_all = core.sighting_residuals(prob, st)[0]
    lin_all = core.linearize(prob, st, None, cols)
    monkeypatch.setattr(core, "RESIDUAL_CHUNK", 23)
    monkeypatch.setattr(core, "PAIR_CHUNK", 17)
    monkeypatch.setattr(core, "MOTION_CHUNK", 7)
    assert prob.s_fg.size > 10 * 23 and prob.fg_i.size > 4 * 17 and prob.N > 4 * 7
    np.testing.assert_array_equal(core.sighting_errors(prob, st), e_all)
    lin = core.linearize(prob, st, None, cols)
    for name in ("D", "O1", "O2", "gf", "B", "gy"):
        a, b = getattr(lin, name), getattr(lin_all, name)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max(), err_msg=name)
    assert lin.cost == pytest.approx(lin_all.cost, rel=1e-13)
