"""Stretches the motion prior alone carries, solved by Newton's method after the Gauss-Newton steps (opt-in:
``SolverParams.stretch_newton``; the solve applies it once its predicted decrease is below ``gate_tol``).

Where no holding hand shows three diodes for a while (occlusions), the sightings fix one or two points of the
object and the rest of its pose — the rotation about those points — is held by the constant-velocity prior
alone. That prior's residual is far from zero there (the object turns and accelerates) and its second
derivatives (of ``Log`` and of the lever arm that ties the rotation to the translation of the seen point) are
as large as the little curvature Gauss-Newton keeps, so Gauss-Newton converges only linearly there: on a
recording with a one-second stretch it took eight extra global iterations, each moving the stretch's poses by
growing rotations (tenths of a radian) while the cost fell by a few units out of millions. The longer the
recording, the likelier such a stretch, so the iteration count grew with the length.

Here each such stretch (with its poses next to it) is solved alone — the diode sets, drift knots and every
other pose held — by Newton's method on the stretch's own cost: the same sighting and motion-prior terms as
the batch cost, with the Hessian of its gradient taken by forward differences (a banded matrix: the motion prior
couples three consecutive poses, so frames five apart are perturbed together, 30 gradient evaluations), and
Gauss-Newton's step where that Hessian is not positive definite (far from the solution). Its gradient is the
batch linearisation's own (:mod:`._graph_core`), so a state the global solve accepts as converged is the same
fixed point as without this pass; the pass only lowers the cost, and it changes no pose outside the stretches.

What it does not change: the global Gauss-Newton step still models each stretch by Gauss-Newton's curvature, and
the rest of the step (the diode sets, the neighbouring poses) is computed against that model, so a slower tail
remains on long recordings (docs/results.md, "Speed and memory": 10 iterations instead of 11 on the 600 s speed trial,
5-6 instead of 8 on a 480 Hz synthetic stretch).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as sla

from .._arrays import runs
from ..geometry import se3_exp
from . import _graph_core as core
from . import factors as fx

__all__ = ["weak_stretches", "relax_stretches"]

#: frames added on each side of a stretch (the poses whose motion prior ties the stretch to its observed ends)
STRETCH_PAD = 3
#: forward-difference step of the Hessian (rad, m in the pose tangent)
FD_STEP = 1e-6
#: frames perturbed together by one finite-difference column: the gradient of a pose depends on the poses up
#: to two frames away, so columns five frames apart do not overlap
COLOURS = 5
#: Newton iterations at most per stretch and call
MAX_NEWTON = 30
#: the band's half-width in scalars (a pose and the next two: 3 x 6 - 1)
_U = 17


def weak_stretches(prob, min_seconds: float | None) -> list[tuple[int, int]]:
    """Local frame ranges ``[a, b)`` of the stretches in which no holding hand shows three diodes for at least
    ``min_seconds`` (None: none), padded by :data:`STRETCH_PAD` frames, merged where they overlap, the gauge
    frame 0 left out. Cached on ``prob``."""
    key = ("_stretches", min_seconds)
    cached = getattr(prob, "_stretch_cache", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    out: list[tuple[int, int]] = []
    if min_seconds is not None and prob.N > 2:
        best = np.zeros(prob.N, dtype=np.int64)
        np.maximum.at(best, prob.fg_i, np.diff(prob.fg_start))
        for a, b in zip(*runs(best < 3)):
            if prob.t[b - 1] - prob.t[a] < min_seconds:
                continue
            a, b = max(1, int(a) - STRETCH_PAD), min(prob.N, int(b) + STRETCH_PAD)
            if out and a <= out[-1][1]:
                out[-1] = (out[-1][0], b)
            elif b - a >= 1:
                out.append((a, b))
    prob._stretch_cache = (key, out)
    return out


@dataclasses.dataclass(frozen=True)
class _Window:
    """A stretch ``[a, b)`` and what its cost reads: the chain of poses ``c0:c1`` (two more on each side, where
    they exist), its (frame, grasp) pairs ``f_lo:f_hi`` and sightings ``s_lo:s_hi``, their drift (fixed)."""

    a: int
    b: int
    c0: int
    c1: int
    f_lo: int
    f_hi: int
    s_lo: int
    s_hi: int
    drift: fx.HandDrift | None


def _window(prob, st, a: int, b: int) -> _Window:
    f_lo, f_hi = (int(x) for x in np.searchsorted(prob.fg_i, [a, b]))
    s_lo, s_hi = int(prob.fg_start[f_lo]), int(prob.fg_start[f_hi])
    drift = None
    if prob.drift and prob.n_knot:
        Ra = fx.drift_rotation(core.drift_at(prob, st.K)[f_lo:f_hi], prob.axis[prob.fg_g[f_lo:f_hi]])
        fgs = prob.s_fg[s_lo:s_hi] - f_lo
        g = prob.fg_g[prob.s_fg[s_lo:s_hi]]
        drift = fx.HandDrift(rotation=Ra[fgs], centre=prob.centroid[g], axis=prob.axis[g])
    return _Window(a, b, max(0, a - 2), min(prob.N, b + 2), f_lo, f_hi, s_lo, s_hi, drift)


def _terms(prob, st, rejected, w: _Window, C: np.ndarray, grad: bool = True, gn: bool = False):
    """The stretch's cost (its sightings and every motion-prior factor on one of its poses) for the chain of
    poses ``C`` ``[c1 - c0, 4, 4]``; with ``grad`` its gradient ``[b - a, 6]`` in the stretch's poses, with ``gn``
    also Gauss-Newton's blocks ``(D [n, 6, 6], H[j, j+1] [n, 6, 6], H[j, j+2] [n, 6, 6])`` (padded)."""
    n, off = w.b - w.a, w.a - w.c0
    sl = slice(w.s_lo, w.s_hi)
    fi = prob.fg_i[prob.s_fg[sl]]
    blk = fx.sighting(C[fi - w.c0], st.P[prob.s_var[sl]], prob.s_z[sl], 1.0, drift=w.drift, jacobians=grad)
    rej = None if rejected is None else rejected[sl]
    ws, cost = core._irls(prob, blk.e, rej, sl)
    cv = fx.constant_velocity(C, np.diff(prob.t[w.c0:w.c1]), prob.accel_psd, jacobians=grad)
    cost += 0.5 * float(np.sum(cv.r * cv.r))
    if not grad:
        return cost, None, None
    nc = w.c1 - w.c0
    g = np.zeros((nc, 6))
    fgsum = core._pair_summer(prob.fg_start[w.f_lo:w.f_hi] - w.s_lo, prob.fg_start[w.f_lo + 1:w.f_hi + 1] - w.s_lo)
    Dfg, gfg, _ = core._pair_blocks(ws, blk.lever, blk.e, fgsum)
    pf = prob.fg_i[w.f_lo:w.f_hi] - w.c0
    np.add.at(g, pf, gfg)
    assert cv.J is not None
    m = cv.r.shape[0]
    for j in range(3):
        g[j:j + m] += np.einsum("nji,nj->ni", cv.J[j], cv.r)
    if not gn:
        return cost, g[off:off + n], None
    H = np.zeros((3, nc + 2, 6, 6))      # H[k][i] = block (i, i + k) of the chain
    np.add.at(H[0], pf, Dfg)
    for r_ in range(3):
        JrT = np.swapaxes(cv.J[r_], 1, 2)
        for c_ in range(r_, 3):
            H[c_ - r_, r_:r_ + m] += JrT @ cv.J[c_]
    return cost, g[off:off + n], H[:, off:off + n]


def _band(H: np.ndarray) -> np.ndarray:
    """Upper banded storage ``[18, 6n]`` (``scipy.linalg.cholesky_banded``) of the symmetric matrix whose blocks
    ``(j, j + k)`` are ``H[k][j]`` (``H`` ``[3, n, 6, 6]``; blocks past the end are ignored)."""
    n = H.shape[1]
    ab = np.zeros((_U + 1, 6 * n))
    p, q = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
    for k in range(3):
        j = np.arange(n - k)
        r = 6 * j[:, None, None] + p
        c = 6 * (j[:, None, None] + k) + q
        keep = r <= c
        ab[(_U + r - c)[keep], c[keep]] = H[k, :n - k][keep]
    return ab


def _gradients(prob, st, rejected, w: _Window, Cs: np.ndarray) -> np.ndarray:
    """The stretch's gradient ``[K, b - a, 6]`` for each of ``K`` chains of poses ``Cs`` ``[K, c1 - c0, 4, 4]``:
    :func:`_terms` for all of them in one pass of the kernels (the chains laid end to end; the motion-prior
    factors that straddle two chains are dropped)."""
    K, nc = Cs.shape[:2]
    n, off = w.b - w.a, w.a - w.c0
    sl = slice(w.s_lo, w.s_hi)
    S = w.s_hi - w.s_lo
    fi = prob.fg_i[prob.s_fg[sl]] - w.c0

    def rep(x):
        return None if x is None else np.concatenate([x] * K)

    drift = None if w.drift is None else fx.HandDrift(rotation=rep(w.drift.rotation), centre=rep(w.drift.centre),
                                                      axis=rep(w.drift.axis))
    blk = fx.sighting(Cs[:, fi].reshape(-1, 4, 4), rep(st.P[prob.s_var[sl]]), rep(prob.s_z[sl]), 1.0, drift=drift)
    sig = prob.sighting_sigma()
    sig = sig if np.ndim(sig) == 0 else rep(sig[sl])
    u = np.linalg.norm(blk.e, axis=1) / sig
    wgt, _ = fx.weighted_huber(u, prob.robust_k, None if prob.s_weight is None else rep(prob.s_weight[sl]),
                               None if rejected is None else rep(rejected[sl]))
    starts = prob.fg_start[w.f_lo:w.f_hi] - w.s_lo
    ends = prob.fg_start[w.f_lo + 1:w.f_hi + 1] - w.s_lo
    shift = (S * np.arange(K))[:, None]
    fgsum = core._pair_summer((starts + shift).ravel(), (ends + shift).ravel())
    _, gfg, _ = core._pair_blocks(wgt / sig**2, blk.lever, blk.e, fgsum)
    g = np.zeros((K, nc, 6))
    pf = prob.fg_i[w.f_lo:w.f_hi] - w.c0
    np.add.at(g, (np.repeat(np.arange(K), pf.size), np.tile(pf, K)), gfg)
    dt = np.diff(prob.t[w.c0:w.c1])
    dts = np.concatenate([np.append(dt, 1.0)] * K)[:-1]
    cv = fx.constant_velocity(Cs.reshape(-1, 4, 4), dts, prob.accel_psd)
    assert cv.J is not None
    m = nc - 2
    keep = (np.arange(K * nc - 2) % nc) < m
    r = cv.r[keep].reshape(K, m, 6)
    for j in range(3):
        g[:, j:j + m] += np.einsum("knji,knj->kni", cv.J[j][keep].reshape(K, m, 6, 6), r)
    return g[:, off:off + n]


def _fd_hessian(prob, st, rejected, w: _Window, C: np.ndarray) -> np.ndarray:
    """The Hessian of the stretch's gradient by forward differences, ``[3, n, 6, 6]`` as :func:`_band` reads it
    (symmetrised): every frame ``j = col (mod COLOURS)`` perturbed along one tangent axis ``i`` at once, the
    ``COLOURS x 6`` chains and the unperturbed one in one :func:`_gradients`."""
    n, off = w.b - w.a, w.a - w.c0
    cases = [(col, i) for col in range(COLOURS) for i in range(6)]
    Cs = np.broadcast_to(C, (len(cases) + 1,) + C.shape).copy()
    for k, (col, i) in enumerate(cases):
        fr = off + np.arange(col, n, COLOURS)
        d = np.zeros((fr.size, 6))
        d[:, i] = FD_STEP
        Cs[k, fr] = C[fr] @ se3_exp(d)
    G = _gradients(prob, st, rejected, w, Cs)
    Hc = np.zeros((n, 5, 6, 6))     # Hc[j, 2 + d][:, i]: d g[j + d] / d x[j, i]
    for k, (col, i) in enumerate(cases):
        fr = np.arange(col, n, COLOURS)
        diff = (G[k] - G[-1]) / FD_STEP
        for dd in range(-2, 3):
            ok = (fr + dd >= 0) & (fr + dd < n)
            Hc[fr[ok], 2 + dd, :, i] = diff[fr[ok] + dd]
    H = np.zeros((3, n, 6, 6))
    H[0] = 0.5 * (Hc[:, 2] + np.swapaxes(Hc[:, 2], 1, 2))
    for k in (1, 2):     # block (j, j + k): from column j + k (rows j) and from column j (rows j + k), transposed
        H[k, :n - k] = 0.5 * (Hc[k:, 2 - k] + np.swapaxes(Hc[:n - k, 2 + k], 1, 2))
    return H


def _direction(H_newton: np.ndarray | None, H_gn: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, bool]:
    """Newton's step where its Hessian is positive definite, else Gauss-Newton's: ``(step [n, 6], newton)``."""
    for H, newton in ((H_newton, True), (H_gn, False)):
        if H is None:
            continue
        try:
            cb = sla.cholesky_banded(_band(H), lower=False)
        except np.linalg.LinAlgError:
            continue
        return -sla.cho_solve_banded((cb, False), g.ravel()).reshape(-1, 6), newton
    return np.zeros_like(g), False


def _relax_one(prob, st, rejected, w: _Window, T: np.ndarray, tol: float) -> tuple[int, float]:
    """Newton's method on one stretch of ``T`` (changed in place) until the decrease Gauss-Newton predicts for
    its next step is below ``tol``: the Newton steps taken and the decrease of the cost they achieved."""
    C = T[w.c0:w.c1].copy()
    off, n = w.a - w.c0, w.b - w.a
    steps = 0
    first = None
    for _ in range(MAX_NEWTON):
        cost, g, Hgn = _terms(prob, st, rejected, w, C, gn=True)
        first = cost if first is None else first
        d, _ = _direction(None, Hgn, g)
        if not -0.5 * float(np.sum(g * d)) >= tol:
            break       # converged by Gauss-Newton's own measure (the global solve's): no Hessian needed
        d, _ = _direction(_fd_hessian(prob, st, rejected, w, C), Hgn, g)
        scale = 1.0
        while True:
            Cn = C.copy()
            Cn[off:off + n] = C[off:off + n] @ se3_exp(scale * d)
            c_new = _terms(prob, st, rejected, w, Cn, grad=False)[0]
            if c_new <= cost or scale < 1e-3:
                break
            scale *= 0.5
        if not c_new <= cost:
            break
        C = Cn
        cost = c_new
        steps += 1
    T[w.a:w.b] = C[off:off + n]
    return steps, (first - cost) if steps else 0.0


def relax_stretches(prob, st, rejected, stretches: list[tuple[int, int]], tol: float):
    """``(state, Newton steps, decrease of the cost)``: ``st`` with the poses of each stretch
    (:func:`weak_stretches`) solved alone by Newton's method (module docstring) until the decrease Gauss-Newton
    predicts for it is below ``tol`` (cost units), the diode sets, drift knots and the other poses held; ``st``
    itself when there are none."""
    if not stretches:
        return st, 0, 0.0
    T = st.T.copy()
    steps, dec = 0, 0.0
    for a, b in stretches:
        k, d = _relax_one(prob, st, rejected, _window(prob, st, a, b), T, tol)
        steps, dec = steps + k, dec + d
    if not steps:
        return st, 0, 0.0
    return core.State(T=T, P=st.P, K=st.K), steps, dec

