"""The live estimator's structured fast paths against their plain references: the window information factored as
a banded pose block and a dense border (against the dense Cholesky of the whole window, window by window and over
whole runs), the rigid sightings' normal equations from per-pose moments (against the per-sighting Jacobians), the
FSR front end taken in blocks (against the frame-by-frame debounce), and the correlated errors' Toeplitz pass
(against its definition)."""

from __future__ import annotations

import numpy as np
import pytest

from dualgrasp_fg.estimate import _live_window as lw
from dualgrasp_fg.estimate._live_banded import POSE_BAND, WindowFactor
from dualgrasp_fg.estimate._live_errors import TAU_GRID, _toeplitz
from dualgrasp_fg.estimate._live_front import _Debounce
from dualgrasp_fg.estimate.graph import DriftParams, GraphParams
from dualgrasp_fg.estimate.live import LiveParams, LiveReconstructor


def _run(rec, gp: GraphParams, capture: list | None = None, dense: bool = False, monkeypatch=None):
    """The live estimator over ``rec``; with ``capture``, every window and its solution are kept."""
    if capture is not None:
        solve = lw._Window.solve

        def keep(self, iterations, step_tol):
            out = solve(self, iterations, step_tol)
            capture.append((self, out))
            return out

        monkeypatch.setattr(lw._Window, "solve", keep)
    if monkeypatch is not None:
        monkeypatch.setattr(lw._Window, "dense", dense)
    live = LiveReconstructor(rate=rec.rate, params=LiveParams(graph=gp))
    for s in range(0, rec.n_frames, 48):
        live.push(rec.t[s:s + 48], rec.diodes[s:s + 48], rec.fsr[s:s + 48])
    return live.finish(), live


@pytest.fixture(scope="module")
def rec():
    from drivers.sim import simulate

    return simulate("bottle", seed=0, rate=240.0, duration=8.0)


@pytest.fixture(scope="module")
def windows(rec):
    """Windows of a drift-knot run (the richest structure: knots in the border, carried knots in the prior)."""
    mp = pytest.MonkeyPatch()
    got: list = []
    try:
        _run(rec, GraphParams(drift=DriftParams(enabled=True)), capture=got, monkeypatch=mp)
    finally:
        mp.undo()
    return got


def test_the_pose_block_is_banded_and_the_factor_is_the_dense_algebra(windows):
    """Every window's pose-pose information lies within the band; the factor's step, marginal information,
    rows of ``H^-1`` and diode covariances are the dense path's to rounding."""
    checked = 0
    for win, (*_, H, g, _, _) in windows[1::3]:
        nx = 6 * win.n_p
        A = H[:nx, :nx]
        r, c = np.nonzero(A)
        assert np.abs(r - c).max() <= POSE_BAND
        fac = WindowFactor.of(H, win.n_p)
        assert fac is not None and fac.nb == 6 * max(win.n_p - 2, 0)
        b = np.random.default_rng(checked).normal(size=H.shape[0])
        ref = lw._spd_solve(H, b)
        assert np.allclose(fac.solve(b), ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
        keep = np.concatenate([np.arange(nx - 12, nx), nx + np.arange(0, 3 * win.n_d, 2)])
        Hk, gk = fac.marginal_information(g, keep)
        Hr, gr = lw._marginalise(H, g, keep)
        assert np.allclose(Hk, Hr, rtol=1e-9, atol=1e-9 * np.abs(Hr).max())
        assert np.allclose(gk, gr, rtol=1e-9, atol=1e-9 * np.abs(gr).max())
        rows = win.inverse_rows(H, keep)
        E = np.zeros((H.shape[0], keep.size))
        E[keep, np.arange(keep.size)] = 1.0
        Mr = np.linalg.solve(H, E).T
        assert np.allclose(rows, Mr, rtol=1e-8, atol=1e-9 * np.abs(Mr).max())
        dofs = nx + np.arange(3 * win.n_d)
        assert np.allclose(win.cov_blocks(H, dofs), lw._cov_blocks(H, dofs), rtol=1e-8,
                           atol=1e-9 * np.abs(lw._cov_blocks(H, dofs)).max())
        checked += 1
    assert checked >= 5 and any(w.n_k for w, _ in windows) and any(w.prior is not None for w, _ in windows)


def test_a_singular_border_falls_back_to_the_dense_path():
    H = np.eye(20)
    H[19, 19] = 0.0
    assert WindowFactor.of(H, 2) is None


@pytest.mark.parametrize("drift", [False, True])
def test_a_whole_run_equals_the_dense_path(rec, drift, monkeypatch):
    """The live final pose, every pose and the final covariance (correlated and white) with the structured
    factor equal the dense Cholesky's to the solver's rounding."""
    gp = GraphParams(drift=DriftParams(enabled=drift))
    fast, _ = _run(rec, gp, monkeypatch=monkeypatch)
    dense, _ = _run(rec, gp, dense=True, monkeypatch=monkeypatch)
    assert np.array_equal(fast.frames, dense.frames)
    d = np.abs(fast.world_T_object - dense.world_T_object).max()
    assert d < 1e-9
    sd = np.sqrt(np.diag(dense.final_covariance))
    assert np.allclose(fast.final_covariance, dense.final_covariance, rtol=1e-7, atol=1e-9 * sd.max() ** 2)
    w_f = np.array(fast.meta["error_model"]["white_final_covariance"])
    w_d = np.array(dense.meta["error_model"]["white_final_covariance"])
    assert np.allclose(w_f, w_d, rtol=1e-7, atol=1e-9 * np.abs(w_d).max())


def test_rigid_moments_give_the_per_sighting_normal_equations(rec, monkeypatch):
    """A rigid window's information and gradient from per-pose moments equal those of the per-sighting
    Jacobians (the general path, forced by identity drift rotations)."""
    got: list = []
    _run(rec, GraphParams(), capture=got, monkeypatch=monkeypatch)
    from dualgrasp_fg.estimate import factors as fx

    def identity_drift(self, K):
        return fx.HandDrift(rotation=np.broadcast_to(np.eye(3), (self.ka.size, 3, 3)).copy(), centre=self.c,
                            axis=self.u)

    from dualgrasp_fg.geometry import se3_exp

    rng = np.random.default_rng(3)
    for win, (T, P, K, *_rest) in got[2::5][:4]:
        assert win.drift.hand(K) is None
        gate = win.lin[3]
        # away from the solution (there the gradient's terms cancel to rounding)
        T = T @ se3_exp(rng.normal(scale=1e-3, size=(T.shape[0], 6)))
        P = P + rng.normal(scale=1e-3, size=P.shape)
        H, g, c = win.system(T, P, K, gate)
        with monkeypatch.context() as m:
            m.setattr(lw._Drift, "hand", identity_drift)
            Hg, gg, cg = win.system(T, P, K, gate)
        assert np.allclose(H, Hg, rtol=1e-10, atol=1e-12 * np.abs(Hg).max())
        assert np.allclose(g, gg, rtol=1e-10, atol=1e-12 * np.abs(gg).max())
        assert np.isclose(c, cg, rtol=1e-12)


class _FrameByFrame:
    """The debounce one frame at a time (the front end's reference rule)."""

    def __init__(self, n, m):
        self.m, self.state, self.run_start, self.out, self.n = m, np.zeros(n, bool), np.full(n, -1), [], 0

    def step(self, raw):
        i = self.n
        self.out.append(self.state.copy())
        diff = raw != self.state
        self.run_start[~diff] = -1
        self.run_start[diff & (self.run_start < 0)] = i
        for c in np.flatnonzero(diff & (i - self.run_start + 1 >= self.m)):
            for j in range(int(self.run_start[c]), i + 1):
                self.out[j][c] = raw[c]
            self.state[c], self.run_start[c] = raw[c], -1
        self.n += 1


def test_the_block_debounce_is_the_frame_by_frame_one():
    rng = np.random.default_rng(0)
    for trial in range(60):
        m, n, T = int(rng.integers(1, 8)), int(rng.integers(1, 6)), int(rng.integers(1, 300))
        raw = np.cumsum(rng.random((T, n)) < rng.uniform(0.02, 0.6), axis=0) % 2 == 1
        ref, blk = _FrameByFrame(n, m), _Debounce(n, m)
        s = 0
        while s < T:
            k = int(rng.integers(1, 60))
            for r in raw[s:s + k]:
                ref.step(r)
            blk.push(raw[s:s + k])
            s += k
            assert np.array_equal(np.array(ref.out), blk.out), trial
            assert np.array_equal(ref.run_start, blk.run_start) and blk.final_upto() <= blk.n


@pytest.mark.parametrize("L", [5, 1, 2])
def test_the_toeplitz_pass_is_its_definition(L):
    """Many rows per frame (the diodes' tracks) and few (the wobble's grasps: the frame-major pass)."""
    rng = np.random.default_rng(1)
    nk, B = 7, 40
    Y = rng.normal(size=(B, L, nk))
    t = np.cumsum(rng.uniform(0.0008, 0.0012, B))
    t[20:] += 0.3                                             # a gap, as between held periods
    taus = TAU_GRID[:, None]
    R = np.exp(-np.abs(t[:, None] - t[None]) / taus[:, :, None])
    ref = np.einsum("gkl,kci,lcj->gij", R, Y, Y)
    assert np.allclose(_toeplitz(Y, t, taus), ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_stats_report_the_window_solves_cpu_time(rec, monkeypatch):
    _, live = _run(rec, GraphParams().with_(covariance="white"), monkeypatch=monkeypatch)
    st = live.stats
    assert st.updates > 0 and 0 < st.update_cpu_seconds_mean <= st.update_cpu_seconds_max
    assert 0 < st.busy_cpu_seconds and st.update_cpu_seconds_mean * st.updates <= st.busy_cpu_seconds * 1.01


def test_finish_counts_its_busy_time_once(rec):
    """Frames left for :meth:`finish` (here all of them: the front end holds every state until the end) are
    inside finish's busy time, not added a second time by the processing it calls."""
    import time

    from dualgrasp_fg.estimate._live_front import OnlineTimeline

    class Held(OnlineTimeline):
        hold = True

        @property
        def final(self) -> int:
            return 0 if self.hold else super().final

        def flush(self) -> None:
            self.hold = False
            super().flush()

    p = LiveParams(graph=GraphParams().with_(covariance="white"))
    live = LiveReconstructor(rate=rec.rate, params=p, front=Held(p))
    n = rec.n_frames // 2
    for s in range(0, n, 48):
        e = min(s + 48, n)
        live.push(rec.t[s:e], rec.diodes[s:e], rec.fsr[s:e])
    assert live.stats.frames_processed == 0
    c0, t0 = time.thread_time(), time.perf_counter()
    live.finish()
    cpu, wall = time.thread_time() - c0, time.perf_counter() - t0
    st = live.stats
    assert st.frames_processed == n and st.updates > 0
    assert 0.5 * cpu <= st.busy_cpu_seconds <= cpu * 1.02 + 1e-3
    assert st.busy_seconds <= wall * 1.02 + 1e-3


class _Kept:
    """Keeps a captured window's last linearisation (``lin``, ``lin_sightings``, ``lin_priors``, the cached factor) while a test
    builds other systems on it (the fixture's windows are shared by the module's tests)."""

    def __init__(self, win):
        self.win = win

    def __enter__(self):
        self.saved = (self.win.lin, self.win.lin_sightings, self.win.lin_priors, self.win._fac)
        return self.saved

    def __exit__(self, *exc):
        self.win.lin, self.win.lin_sightings, self.win.lin_priors, self.win._fac = self.saved


def test_the_systems_cost_under_another_gate_is_the_cost_function(windows):
    """The line search tests a full step with the cost the next system computes at its point (``_system``, also
    under the step's own gate): it is :meth:`_Window.cost` with that gate, bit for bit, with and without the
    outlier gate and away from the solution (where gating rejects sightings)."""
    from dualgrasp_fg.geometry import se3_exp

    rng = np.random.default_rng(5)
    checked = 0
    for win, (T, P, K, *_rest) in windows[::4][:6]:
        T = T @ se3_exp(rng.normal(scale=3e-3, size=(T.shape[0], 6)))
        P = P + rng.normal(scale=3e-3, size=P.shape)
        with _Kept(win):
            for gate, other in [(8.0, None), (None, 8.0), (8.0, 8.0), (2.0, None)]:
                H, g, c, c_other = win._system(T, P, K, gate, other)
                assert c == win.cost(T, P, K, gate) and c_other == win.cost(T, P, K, other)
                H0, g0, c0 = win.system(T, P, K, gate)
                assert np.array_equal(H, H0) and np.array_equal(g, g0) and c == c0
        assert win.cost(T, P, K, 2.0) < win.cost(T, P, K, None)   # the gate rejected sightings here
        checked += 1
    assert checked >= 4


def _solve_with_line_search(win, iterations: int, step_tol: float):
    """The window solve as it was before the model-based convergence test and the shared costs: a cost
    evaluation per tried step, six halvings at most (the reference of the test below)."""
    T, P, K = win.T, win.P, win.K
    gate = None
    for _ in range(iterations):
        H, g, c0 = win.system(T, P, K, gate)
        d = win.spd_solve(H, -g)
        final = gate is not None or win.gp.noise.outlier_gate is None
        if np.max(np.abs(d), initial=0.0) < step_tol and final:
            return (*win._step(T, P, K, d, 1.0), H)
        lam = 1.0
        for _ in range(6):
            Tn, Pn, Kn = win._step(T, P, K, d, lam)
            c1 = win.cost(Tn, Pn, Kn, gate)
            if c1 <= c0 + 1e-12 * abs(c0):
                break
            lam *= 0.5
        else:
            Tn, Pn, Kn, c1 = T, P, K, c0
        T, P, K = Tn, Pn, Kn
        small = lam * np.max(np.abs(d), initial=0.0) < step_tol
        if (small or c0 - c1 <= win.gp.solver.rel_tol * max(c0, 1e-300)) and final:
            return T, P, K, H
        gate = win.gp.noise.outlier_gate
    return T, P, K, win.system(T, P, K, gate)[0]


def test_the_solve_converges_where_the_line_search_did(windows):
    """Every window's solution lies within the solver's tolerance of the old line search's: their difference,
    in the metric of the window's information, is below ``sqrt(2 rel_tol cost)`` (the step the model-based test
    may take without a cost evaluation); the returned cost is the cost function's at the solution to that
    tolerance, and the returned information and sightings are those of one linearisation point."""
    from dualgrasp_fg.geometry import pose_between, se3_log

    checked = 0
    for win, (T, P, K, _H, _g, cost, _it) in windows[::3]:
        with _Kept(win) as (lin, *_):
            Tr, Pr, Kr, Hr = _solve_with_line_search(win, 5, 1e-7)
            H2 = win.system(*lin)[0]
        assert np.array_equal(_H, H2)
        dx = np.concatenate([se3_log(pose_between(Tr, T)).ravel(), (P - Pr).ravel(), K - Kr])
        dx[win.fixed_dofs] = 0.0
        tol = win.gp.solver.rel_tol
        assert float(dx @ Hr @ dx) <= 2.0 * tol * cost + 1e-18
        assert abs(cost - win.cost(T, P, K, win.gp.noise.outlier_gate)) <= 2.0 * tol * cost
        checked += 1
    assert checked >= 5


def test_the_propagation_reuses_the_last_systems_sightings(windows):
    """The error propagation's sighting maps from the blocks the last system kept equal those recomputed at its
    linearisation point."""
    from dualgrasp_fg.estimate._live_errors import _sighting_maps

    for win, (*_sol, H, _g, _c, _it) in windows[1::7][:4]:
        M = win.inverse_rows(H, np.arange(6 * win.n_p - 12, 6 * win.n_p))
        a = _sighting_maps(win, M)
        kept, win.lin_sightings = win.lin_sightings, None
        try:
            b = _sighting_maps(win, M)
        finally:
            win.lin_sightings = kept
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_the_window_terms_are_the_per_sighting_algebra(windows):
    """The error propagation's sighting maps ``R_s J_s M^T`` (rigid: through each pose's rotated rows of ``M``) and the
    priors' model covariance ``M H_prior M^T`` (from the motion and drift priors' own Jacobians) equal the plain
    algebra: every sighting's full Jacobian row against ``M``, and ``M (H - H_sightings - H_carried) M^T``."""
    from dualgrasp_fg.estimate._live_errors import _prior_model, _sighting_maps

    kinds, pairs = set(), 0
    for i, (win, (_T, _P, _K, H, *_rest)) in enumerate(windows):
        if i % 5 and not win.drift.ib.size:
            continue
        pairs += win.drift.ib.size
        nx, nk0, n = 6 * win.n_p, 6 * win.n_p + 3 * win.n_d, win.n
        keep = np.arange(nx - 12, n)
        M = win.inverse_rows(H, keep)
        M[:, win.fixed_dofs] = 0.0
        M[np.isin(keep, win.fixed_dofs)] = 0.0
        RMJ, w, blk = _sighting_maps(win, M)
        kinds.add(blk.rotation is None)
        S = win.si.size
        JT = np.zeros((S, n, 3))                     # every sighting's whitened Jacobian row (transposed), object axes
        rows = np.arange(S)[:, None]
        JT[rows, 6 * win.si[:, None] + np.arange(6)] = blk.pose_jacobian().transpose(0, 2, 1)
        JT[rows, nx + 3 * win.sj[:, None] + np.arange(3)] = blk.point_jacobian().transpose(0, 2, 1)
        if blk.jt is not None and win.n_k:
            dr = win.drift
            for k, b in ((dr.ka, 1.0 - dr.alpha), (dr.kb, dr.alpha)):
                s = np.flatnonzero(k >= 0)
                JT[s, nk0 + k[s]] += b[s, None] * blk.jt[s]
        J = JT.transpose(0, 2, 1)
        J[:, :, win.fixed_dofs] = 0.0
        R = win.lin[0][win.si, :3, :3]
        ref = R @ (J @ M.T)
        assert np.allclose(RMJ, ref, rtol=0, atol=1e-10 * np.abs(ref).max())
        Hs = np.einsum("s,sai,saj->ij", w, J, J)
        Hp = np.zeros((n, n))
        if win.prior is not None:
            Jp = win.prior_jacobian(*win.lin[:3])[1]
            Hp[np.ix_(win.prior_dofs, win.prior_dofs)] = Jp.T @ win.prior.H @ Jp
            Hp[win.fixed_dofs] = 0.0
            Hp[:, win.fixed_dofs] = 0.0
        model = M @ (H - Hs - Hp) @ M.T
        got = _prior_model(win, M)
        assert np.allclose(got, model, rtol=0, atol=1e-12 * np.abs(M[:, keep]).max())
        assert np.allclose(got, got.T) and np.linalg.eigvalsh(got).min() > -1e-12 * np.abs(got).max()
    assert kinds == {True, False} and pairs        # rigid windows, windows with drift knots and the drift prior


def test_the_borders_tail_columns_are_solved_on_the_tail_alone():
    """``L^-1 B`` with columns that are zero above some row (the carried poses' unknowns meet only the last poses):
    solved on the tail of the banded factor, they equal the whole banded solve's columns (and zero above)."""
    import scipy.linalg as sla

    from dualgrasp_fg.estimate._live_banded import _lower_solve, _tb_solve

    rng = np.random.default_rng(3)
    nb, u = 60, POSE_BAND
    A = np.zeros((nb, nb))
    for k in range(u + 1):
        A += np.diag(rng.uniform(-0.1, 0.1, nb - k), -k)
    A = A + A.T + np.eye(nb) * 4.0
    ab = np.array([np.concatenate([np.diagonal(A, -k), np.zeros(k)]) for k in range(u + 1)])
    cb = sla.cholesky_banded(ab, lower=True)
    B = rng.normal(size=(nb, 9))
    B[:47, [1, 4, 5]] = 0.0                             # tail columns, zero above row 47 (or later)
    B[:52, 5] = 0.0
    Z = _lower_solve(cb, B)
    ref = _tb_solve(cb, B, "N")
    assert np.allclose(Z, ref, rtol=1e-13, atol=1e-13 * np.abs(ref).max())
    assert np.all(Z[:47, [1, 4, 5]] == 0.0)
    L = np.linalg.cholesky(A)
    assert np.allclose(L @ Z, B, atol=1e-12)


def test_finish_counts_the_cpu_of_the_graphs_worker_threads(rec, monkeypatch):
    """The error model measured at :meth:`finish` runs its fits on the graph's worker threads: their CPU time is
    in ``busy_cpu_seconds`` (``finish_cpu_seconds``), not only the waiting thread's."""
    import time

    from dualgrasp_fg.estimate import _graph_solve, _live_errors

    def burn(seconds: float) -> None:
        c = time.thread_time()
        while time.thread_time() - c < seconds:
            pass

    measure = _live_errors.ErrorPropagation.measure

    def measure_on_a_worker(self, live):
        _graph_solve._pool().submit(burn, 0.3).result()         # the calling thread waits, the worker spins
        return measure(self, live)

    monkeypatch.setattr(_live_errors.ErrorPropagation, "measure", measure_on_a_worker)
    live = LiveReconstructor(rate=rec.rate)
    n = rec.n_frames // 4
    for s in range(0, n, 48):
        e = min(s + 48, n)
        live.push(rec.t[s:e], rec.diodes[s:e], rec.fsr[s:e])
    before = live.stats.busy_cpu_seconds
    c0 = time.thread_time()
    live.finish()
    own = time.thread_time() - c0
    st = live.stats
    assert st.finish_cpu_seconds >= own + 0.29 and st.busy_cpu_seconds >= before + own + 0.29
    assert st.busy_cpu_seconds - before == pytest.approx(st.finish_cpu_seconds)
