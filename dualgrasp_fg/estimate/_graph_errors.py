"""The sightings' error model estimated from the recording itself (:class:`ErrorModel` for the sandwich covariance),
and the sightings' series weights that follow from it (:func:`series_weights`, for the solve).

Two measurements, both of the recording being solved:

- **The diodes' own error** (white part, slowly varying part, its correlation time): the gloves' back-of-hand
  triads, rigid on the glove whatever the fingers do (:func:`dualgrasp_fg.noise.measure_set`, the figures of
  ``dualgrasp noise``); where a triad is missing or does not hold together, each hand's eight rigid diodes
  inside its grasps, one shape per grasp (a hand that holds is rigid, assumption A2).
- **The hands' wobble relative to the object**: invisible while one hand holds (it moves the object's estimate
  and nothing else), visible in each handover, where both hands hold the same object: the rotation between the
  object poses the two hands' diode sets give, frame by frame (``log(T_A^-1 T_B)``), varies by the difference of
  the two hands' wobbles. Its autocovariance over the handovers, about each handover's mean (the landmarks absorb
  that mean; modelled as for still frames), gives the white part; the wobble is then the posterior mean of its
  ``A^2`` under the restricted likelihood of the handovers' series (:func:`_wobble_posterior`: each hand's OU from
  zero at its grasp's start, as the sandwich models it, with what the diodes' own slow error puts into each
  frame's two fits predicted from their geometry). A handful of handovers leave the wobble open to a factor of
  two or so; the posterior mean is the covariance averaged over what they leave open.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_banded, solve_triangular

from .._fit_fast import trace_and_minors
from ..errors import EstimationError
from ..geometry import FIT_OK, rigid_fit_batch, so3_log
from ..layout import BACK1, BACK2, BACK3, RIGID_ROLES
from ..noise.model import autocovariance, segment_designs
from ..noise.sets import frame_interval, measure_set, set_lag_sums
from . import _graph_core as core
from ._graph_params import ErrorModel
from ._graph_sandwich import sandwich_covariances

__all__ = ["WHITE_FLOOR", "diode_figures", "diode_errors", "series_weights", "sighting_weights", "uses_series_weights",
           "wobble_figures",
           "estimate_error_model", "correlated_final_covariance", "correlated_covariances"]

#: metres: the smallest white part an error model gets (a measured 0 is a smoothed or noise-free record)
WHITE_FLOOR = 1e-7


def _trimmed(a: int, b: int, t: np.ndarray, trim_s: float) -> tuple[int, int]:
    """A grasp's frames without ``trim_s`` at either end (the fingers still settle or already let go there)."""
    ta, tb = t[a] + trim_s, t[b - 1] - trim_s
    return int(np.searchsorted(t, ta)), int(np.searchsorted(t, tb, side="right"))


def diode_figures(rec, timeline, filled=None, trim_s: float = 0.3, max_rate: float = 120.0):
    """``(white, slow, tau, notes)`` [m, m, s] of the diodes' own error, pooled over both hands: from the gloves'
    back-of-hand sets (rigid on the glove whatever the fingers do) where the layout has them and they hold
    together, else from each hand's rigid diodes inside its grasps (trimmed by ``trim_s`` at both ends, where the
    fingers still settle). NaN where neither can be measured.

    Above ``max_rate`` Hz every k-th frame is used: the figures are per sample and per second, the same at any
    sampling of a white plus Gauss-Markov process, and a fifth of a second of correlation time is still many
    samples at 120 Hz."""
    stride = max(1, int(round(1.0 / (frame_interval(rec.t) * max_rate))))
    # every k-th frame first, then the copy (a copy of the whole recording would be its largest array here)
    x_all = np.array(np.asarray(rec.diodes)[::stride], dtype=float)
    if filled is not None:
        x_all[np.asarray(filled, bool)[::stride]] = np.nan
    t = np.asarray(rec.t)[::stride]
    notes: list[str] = []
    acc = []
    backs = _in_threads(lambda hr: measure_set(f"hand {hr[0]} back", t, x_all[:, hr[0], hr[1]],
                                               [str(r) for r in hr[1]], "glove", per_marker_figures=False),
                        _back_roles(rec))
    for s in backs:
        if s.figures is not None and s.rigid and np.isfinite(s.figures.white_sigma_m):
            acc.append(s.figures)
    if not acc:
        jobs = []
        for h in range(2):
            segments = [_trimmed(-(-g.start // stride), -(-g.end // stride), t, trim_s)
                        for g in timeline.grasps if g.hand == h]
            segments = [sg for sg in segments if sg[1] - sg[0] >= 10]
            roles = [r for r in RIGID_ROLES if np.isfinite(x_all[:, h, r, 0]).any()]
            if segments and len(roles) >= 3:
                jobs.append((h, roles, segments))
        sets = _in_threads(lambda j: measure_set(f"hand {j[0]} grasps", t, x_all[:, j[0], j[1]], [str(r) for r in j[1]],
                                                 "grasp", segments=j[2], per_marker_figures=False), jobs)
        for (h, _, _), s in zip(jobs, sets):
            if s.figures is not None and np.isfinite(s.figures.white_sigma_m):
                acc.append(s.figures)
            else:
                notes.append(f"hand {h}: its grasp set could not be measured ({s.reason})")
    if not acc:
        return math.nan, math.nan, math.nan, notes
    n = np.array([f.samples for f in acc], dtype=float)
    white = float(np.sqrt(np.sum(n * np.array([f.white_sigma_m for f in acc]) ** 2) / n.sum()))
    slow = float(np.sqrt(np.sum(n * np.array([f.slow_sigma_m for f in acc]) ** 2) / n.sum()))
    taus = np.array([f.tau_s if f.slow_sigma_m > 0 else np.nan for f in acc])
    ok = np.isfinite(taus)
    tau = float(np.sum(n[ok] * taus[ok]) / n[ok].sum()) if ok.any() else math.nan
    return white, slow, tau, notes


def diode_errors(rec, timeline, filled=None, fallback_sigma: float = 4e-4):
    """``(white, slow, tau, notes)`` of :func:`diode_figures`, with the fallbacks the error model takes: where the
    diodes' error cannot be measured, ``fallback_sigma`` white and no slow part (noted); where no correlation
    time can be, no slow part; a white part at least :data:`WHITE_FLOOR`."""
    white, slow, tau, notes = diode_figures(rec, timeline, filled)
    if not np.isfinite(white):
        notes.append(f"the diodes' error could not be measured: white {fallback_sigma * 1e3:g} mm assumed")
        white, slow, tau = fallback_sigma, 0.0, 1.0
    if not np.isfinite(tau):
        slow, tau = 0.0, 1.0
    # a smoothed or noise-free record can measure no white part at all: a floor far below any tracker's
    return max(white, WHITE_FLOOR), slow, tau, notes


def series_weights(series: np.ndarray, t: np.ndarray, white: float, slow: float, tau: float) -> np.ndarray:
    """Per sighting, its weight in a least squares that counts each series' time-correlated error once.

    A series is the sightings of one point (a grasp's diode, an object marker) in time order; its errors are white
    (``white`` per axis) plus a first-order Gauss-Markov part (``slow``, correlation time ``tau``), across the
    series' real time gaps. The generalised least squares of the point's constant position from its series weighs
    the samples by ``Sigma^-1 1``: where the slow part dominates, a series' first and last samples (and those at
    the edges of its gaps) carry what the samples between them add only as much as the slow error has changed
    (an Ornstein-Uhlenbeck mean's estimate is ``(tau x(0) + integral x dt + tau x(L)) / (L + 2 tau)``), so a
    long series at a high frame rate stops counting its every frame as new information.

    The weights are scaled so that a sample in the middle of a long, unbroken series weighs 1 (the white model's
    weight, at the series' median frame interval): the balance between the sightings and the motion prior stays
    where the white model puts it inside a track, and what changes is the weight of a series' ends, its gaps and
    short series against long ones. ``slow == 0``: every weight 1.

    Parameters
    ----------
    series : (S,) int
        Each sighting's series.
    t : (S,) float
        Each sighting's time [s].
    white, slow, tau : float
        The error model's white part and slow part per axis [m], and the slow part's correlation time [s].
    """
    series = np.asarray(series)
    t = np.asarray(t, dtype=np.float64)
    S = series.size
    if S == 0 or not slow > 0:
        return np.ones(S)
    order = np.lexsort((t, series))
    ts, ks = t[order], series[order]
    link = np.r_[False, ks[1:] == ks[:-1]]                      # sample k continues sample k - 1's series
    dt = np.r_[0.0, np.diff(ts)]
    if np.any(link & ~(dt > 0)):
        raise EstimationError("series_weights: two sightings of one series at the same time (a point is seen once "
                              "per frame)")
    a = np.where(link, np.exp(-dt / tau), 0.0)
    # Sigma = white^2 I + Q^-1, Q the AR(1) chains' precision (tridiagonal); Sigma^-1 1 = Q (I + white^2 Q)^-1 1,
    # which stays well conditioned however small the white part is
    q = 1.0 / (slow * slow * (1.0 - a * a))                     # each step's precision (a first sample: stationary)
    diag = q.copy()
    diag[:-1] += (a[1:] ** 2) * q[1:]
    off = -a[1:] * q[1:]                                        # Q[k-1, k]
    w2 = white * white
    ab = np.zeros((3, S))
    ab[0, 1:] = w2 * off
    ab[1] = 1.0 + w2 * diag
    ab[2, :-1] = w2 * off
    y = solve_banded((1, 1), ab, np.ones(S))
    v = diag * y
    v[1:] += off * y[:-1]
    v[:-1] += off * y[1:]
    if not link.any():                  # no point seen twice: no series to weigh
        return np.ones(S)
    phi = math.exp(-float(np.median(dt[link])) / tau)
    interior = 1.0 / (w2 + slow * slow * (1.0 + phi) / max(1.0 - phi, 1e-300))
    out = np.empty(S)
    out[order] = np.maximum(v, 0.0) / interior
    return out


def uses_series_weights(params) -> bool:
    """Whether the solve weighs the sightings by their series: ``NoiseParams.weights``, with ``"auto"`` on for the
    correlated covariance and rigid grasps (no drift knots)."""
    w = params.noise.weights
    return w == "series" or (w == "auto" and params.noise.covariance == "correlated" and not params.drift.enabled)


def sighting_weights(rec, timeline, prob, params, filled=None):
    """``(weights [S] or None, (white, slow, tau, notes))``: :func:`series_weights` of the problem's sightings (one
    series per point variable) under the told (``NoiseParams.errors``) or measured (:func:`diode_errors`) diodes'
    error; ``(None, None)`` where the solve weighs its sightings alike (:func:`uses_series_weights`). The measured
    figures are returned for the error model to reuse (None where told)."""
    if not uses_series_weights(params):
        return None, None
    told = params.noise.errors
    figs = (told.white, told.slow, told.tau, []) if told is not None else \
        diode_errors(rec, timeline, filled, params.noise.sigma)
    frame_t = prob.t[prob.fg_i[prob.s_fg]]
    return series_weights(prob.s_var, frame_t, figs[0], figs[1], figs[2]), None if told is not None else figs


def _in_threads(fn, items) -> list:
    """``[fn(x) for x in items]``, in the solve's worker threads where there are several (the fits release the
    GIL; each item's result is its own)."""
    items = list(items)
    if core._THREADS > 1 and len(items) > 1:
        return list(core._pool().map(fn, items))
    return [fn(x) for x in items]


def _back_roles(rec):
    """``[(hand, roles)]`` of the hands whose three back-of-hand diodes are all seen somewhere."""
    roles = [BACK1, BACK2, BACK3]
    return [(h, roles) for h in range(2) if all(np.asarray(rec.visible)[:, h, r].any() for r in roles)]


def _hand_fits(prob, st, g: int, frames: np.ndarray, rejected=None, sel=None):
    """Object poses ``[n, 4, 4]`` from grasp ``g``'s sightings alone at local ``frames`` (sorted; rigid fits of its
    diodes' world sightings to their solved object-frame positions), and ``tr((sum [q]x^T [q]x)^-1)`` per frame
    (the fit's rotation variance per unit diode variance). ``sel``: grasp ``g``'s sightings, if known (cheaper
    than looking for them among all)."""
    n = frames.size
    src = np.full((n, core.N_SLOTS, 3), np.nan)
    dst = np.full((n, core.N_SLOTS, 3), np.nan)
    if sel is None:
        sel = np.flatnonzero(prob.fg_g[prob.s_fg] == g)
    if rejected is not None:
        sel = sel[~rejected[sel]]
    fr = prob.fg_i[prob.s_fg[sel]]
    rows = np.searchsorted(frames, fr)
    keep = (rows < n) & (frames[np.minimum(rows, n - 1)] == fr) if n else np.zeros(fr.size, bool)
    sel, rows = sel[keep], rows[keep]
    src[rows, prob.s_slot[sel]] = st.P[prob.s_var[sel]]
    dst[rows, prob.s_slot[sel]] = prob.s_z[sel]
    T, status = rigid_fit_batch(src, dst, fast=True)
    # a fit of three diodes turns freely about their plane's in-plane axes at the diodes' noise: four or more
    ok = (np.asarray(status) == FIT_OK) & (np.isfinite(src[..., 0]).sum(axis=1) >= 4)
    n_seen = np.isfinite(src[..., 0]).sum(axis=1)[:, None, None]
    # a frame in which the grasp shows no diode has no centroid (its fit is not ok above): 0 instead of NaN
    q = src - np.nansum(src, axis=1, keepdims=True) / np.maximum(n_seen, 1)
    q = np.nan_to_num(q)
    M = np.einsum("nki,nkj->nij", q, q)
    M = np.trace(M, axis1=1, axis2=2)[:, None, None] * np.eye(3) - M
    return T, ok, _trace_inverse(M)


def _trace_inverse(M: np.ndarray) -> np.ndarray:
    """``tr(pinv(M))`` ``[n]`` of symmetric positive semi-definite ``M`` ``[n, 3, 3]``: ``c_2(M) / det(M)`` (the sum of
    the principal 2 x 2 minors over the determinant, i.e. ``sum 1 / lambda_i``) where ``M`` is well conditioned
    (``det M > 1e-6 (tr M / 3)^3``; the same value to rounding), the pseudo-inverse (one ``eigh`` per matrix)
    elsewhere."""
    t, c2 = trace_and_minors(M)
    m00, m11, m22 = M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]
    m01, m02, m12 = M[:, 0, 1], M[:, 0, 2], M[:, 1, 2]
    det = m00 * (m11 * m22 - m12 * m12) - m01 * (m01 * m22 - m12 * m02) + m02 * (m01 * m12 - m11 * m02)
    good = (det > 1e-6 * (t / 3.0) ** 3) & np.isfinite(det) & (t > 0)
    out = np.empty(M.shape[0])
    with np.errstate(all="ignore"):
        out[good] = c2[good] / det[good]
        rest = ~good
        if rest.any():   # M is symmetric: eigh, not an SVD
            out[rest] = np.trace(np.linalg.pinv(M[rest], hermitian=True), axis1=1, axis2=2)
    return out


def _robust_centred(series: list[np.ndarray], n_mads: float = 5.0) -> np.ndarray:
    """The handovers' relative rotations ``[n_k, 3]`` about each handover's own mean, concatenated, with samples
    beyond ``n_mads`` robust sigmas (1.4826 MAD, per component over all handovers) left out (NaN): a fit thrown
    by a mislabelled or reflected diode is not the hands' wobble."""
    r = np.concatenate([x - np.nanmedian(x, axis=0) for x in series])
    mad = 1.4826 * np.nanmedian(np.abs(r - np.nanmedian(r, axis=0)), axis=0)
    bad = np.any(np.abs(r - np.nanmedian(r, axis=0)) > n_mads * np.maximum(mad, 1e-12), axis=1)
    out = []
    start = 0
    for x in series:
        y = np.where(bad[start:start + len(x), None], np.nan, x)
        out.append(y - np.nanmean(y, axis=0))
        start += len(x)
    return np.concatenate(out)


def wobble_figures(prob, st, slow: float, tau_b: float, rejected=None, min_frames: int = 8):
    """``(amplitude [rad], tau [s], notes)`` of the hands' wobble from the handovers (module docstring)."""
    windows = []
    G = prob.n_hand_grasps
    # each grasp's frames and sightings, found once (a pair of grasps overlaps only where their ranges do)
    fg_order = np.argsort(prob.fg_g, kind="stable")     # pairs are sorted by frame: so is each grasp's run
    fg_cuts = np.searchsorted(prob.fg_g[fg_order], np.arange(G + 1))
    frames_of = [prob.fg_i[fg_order[fg_cuts[g]:fg_cuts[g + 1]]] for g in range(G)]
    s_g = prob.fg_g[prob.s_fg]
    order = np.argsort(s_g, kind="stable")
    cuts = np.searchsorted(s_g[order], np.arange(G + 1))
    sights = [order[cuts[g]:cuts[g + 1]] for g in range(G)]
    rng = np.asarray(prob.grasp_range)
    # when each grasp started, where its wobble is zero (live's ranges cover only the handovers it kept)
    t0 = getattr(prob, "grasp_t0", None)
    t0 = prob.t[rng[:, 0]] if t0 is None else np.asarray(t0, float)
    for ga in range(G):
        for gb in range(ga + 1, G):
            if prob.grasp_hand[ga] == prob.grasp_hand[gb] or rng[gb, 0] >= rng[ga, 1] or rng[ga, 0] >= rng[gb, 1]:
                continue
            both = np.intersect1d(frames_of[ga], frames_of[gb])
            if both.size >= min_frames:
                windows.append((ga, gb, both))
    if not windows:
        return math.nan, math.nan, [f"no handover of at least {min_frames} frames: the wobble cannot be measured"]
    series, lengths, diode_var, anchors = [], [], [], []
    fits = _in_threads(lambda wd: (_hand_fits(prob, st, wd[0], wd[2], rejected, sights[wd[0]]),
                                   _hand_fits(prob, st, wd[1], wd[2], rejected, sights[wd[1]])), windows)
    for (ga, gb, both), ((Ta, oka, tra), (Tb, okb, trb)) in zip(windows, fits):
        rel = np.linalg.inv(Ta) @ Tb
        w = so3_log(rel[:, :3, :3])
        ok = oka & okb
        tr = tra + trb
        if ok.any():
            # a frame whose diodes lie nearly on a line turns freely about it: its rotation is the diodes' noise
            # many times over, and would set the diodes' share of the whole series
            ok &= tr <= 4.0 * np.median(tr[ok])
        if ok.sum() < min_frames:
            continue
        w[~ok] = np.nan
        series.append(w)
        lengths.append(both.size)
        diode_var.append(float(np.mean(tr[ok])))
        # each hand's wobble is zero where its grasp starts (the sandwich's model): the times since then
        anchors.append((prob.t[both] - t0[ga], prob.t[both] - t0[gb], np.where(ok, tr, np.nan)))
    if not series:
        return math.nan, math.nan, ["no handover with four diodes of each hand in enough frames: the wobble cannot "
                                    "be measured"]
    r = _robust_centred(series)
    starts = np.cumsum([0] + lengths)
    segs = list(zip(starts[:-1], starts[1:]))
    kept = np.concatenate([np.full((n, 3), 1.0 - 1.0 / n) for n in lengths])
    proj = np.sqrt(kept)[:, :, None] * np.eye(3)
    dt = frame_interval(prob.t)
    sums = set_lag_sums(r[:, None, :], proj, dt, None, segs)
    acov, pairs = autocovariance(sums)
    if pairs.size < 2 or pairs[1] == 0 or not np.all(np.isfinite(acov[:2])):
        return math.nan, math.nan, ["the handovers' relative rotation could not be fitted"]
    # the diodes' slow error puts slow^2 tr((sum [q]x^T [q]x)^-1) per hand into the three components' sum
    slow2 = slow**2 if np.isfinite(slow) else 0.0
    tau_b = tau_b if np.isfinite(tau_b) else 1.0
    white = _fit_white(acov, dt, lengths, slow2 * float(np.mean(diode_var)) / 3.0, tau_b)     # of the two fits
    handovers = [(*anc, r[a:b]) for anc, (a, b) in zip(anchors, segs)]
    amp2, tau_w = _wobble_posterior(handovers, white, slow2 / 3.0, tau_b, dt, max(lengths) * dt)
    if not np.isfinite(amp2):
        return math.nan, math.nan, ["the handovers are too short to measure the wobble"]
    return math.sqrt(amp2), tau_w, []


#: samples of one handover the wobble's posterior uses at most (a longer one is thinned: its eigendecompositions
#: cost the cube of its length)
MAX_HANDOVER_SAMPLES = 300


def _wobble_posterior(windows, white: float, diode: float, tau_b: float, dt: float, tau_max: float,
                      max_rate: float = 120.0) -> tuple[float, float]:
    """``(E[A^2], tau)``: the posterior mean of the squared wobble angle of one hand and the posterior median of
    its time constant, from the handovers' relative rotations (``windows``: each hand's time since its grasp
    started, the two fits' ``tr((sum [q]x^T [q]x)^-1)`` per frame and the rotation ``[n, 3]`` about the
    handover's mean, NaN where not fitted).

    A handful of handovers, each about one time constant long, pin the wobble down to a factor of two or so; the
    final pose's covariance is linear in ``A^2``, so the posterior mean of ``A^2`` is the covariance averaged over
    what the recording leaves open, where the most likely value would be over-confident whenever it falls short
    (and it falls to zero when the slow variance is about what the diodes' own slow error explains). The model
    is the sandwich's: per component, ``A^2 / 3`` of each hand's OU from zero at its grasp's start, the diodes'
    slow part (``diode`` per component and unit ``tr``, ``tau_b``) and a white part (``white``), both fixed; the
    handover's mean unknown (restricted likelihood). Prior: uniform in ``A`` up to ten times the largest slow spread the
    handovers show, log-uniform in ``tau`` from two frames to ``tau_max`` (the longest handover). Above
    ``max_rate`` Hz every k-th sample is used: the slow part is what is measured; a handover longer than
    :data:`MAX_HANDOVER_SAMPLES` is thinned to that many. NaN where no handover has three samples left.

    Each component is given a third of each hand's ``A^2``, where the sandwich turns each hand about its grasp's
    pivot axis: a likelihood with each hand's own axis gives nearly the same posterior mean, at three times the
    cost (docs/results.md, *What the covariance's shape rests on*)."""
    stride = max(1, int(round(1.0 / (dt * max_rate))))
    data = []
    spread = 0.0
    for ta, tb, tr, r in windows:
        ok = np.all(np.isfinite(r), axis=1) & np.isfinite(tr)
        ok[np.arange(ok.size) % stride != 0] = False
        keep = np.flatnonzero(ok)
        if keep.size < 3:
            continue
        ok[:] = False
        ok[keep[:: -(-keep.size // MAX_HANDOVER_SAMPLES)]] = True
        ta, tb, x, g = ta[ok], tb[ok], r[ok] - r[ok].mean(axis=0), np.sqrt(tr[ok])
        spread = max(spread, float(np.mean(x * x)))
        lag = np.abs(ta[:, None] - ta[None, :])
        # the diodes' slow error turns each fit by its own geometry's amount: diode * sqrt(tr_i tr_j) exp(-lag/tau_b)
        base = diode * np.outer(g, g) * np.exp(-lag / tau_b) + max(white, 1e-16) * np.eye(ta.size)
        Lb = np.linalg.cholesky(base)
        Li = solve_triangular(Lb, np.eye(ta.size), lower=True)
        y = Li @ np.concatenate([np.ones((ta.size, 1)), x], axis=1)                    # L^-1 [1, x]
        data.append((lag, ta[:, None] + ta[None, :], tb[:, None] + tb[None, :], Li, y,
                     2.0 * float(np.sum(np.log(np.diag(Lb))))))
    if not data:
        return math.nan, math.nan
    if spread <= 0:
        return 0.0, 0.5
    taus = np.geomspace(2 * dt * stride, max(tau_max, 4 * dt * stride), 12)
    amps = np.linspace(0.0, 10.0 * math.sqrt(3.0 * spread), 401)[1:]       # A, uniform prior
    a2 = amps**2
    loglik = np.zeros((taus.size, amps.size))
    for lag, sa, sb, Li, y, ld_b in data:
        c = y.shape[1] - 1
        for i, tau in enumerate(taus):
            # C = B + A^2 K = L (I + A^2 V diag(lam) V^T) L^T: one eigendecomposition for every A
            K = (2.0 * np.exp(-lag / tau) - np.exp(-sa / tau) - np.exp(-sb / tau)) / 3.0
            lam, V = np.linalg.eigh(Li @ K @ Li.T)
            lam = np.maximum(lam, 0.0)
            v = V.T @ y                                                 # [n, 1 + c]
            d = 1.0 + a2[:, None] * lam[None, :]                        # [A, n]
            s11 = (v[:, 0] ** 2) @ (1.0 / d).T
            s1x = (1.0 / d) @ (v[:, :1] * v[:, 1:])
            q = (1.0 / d) @ np.sum(v[:, 1:] ** 2, axis=1) - np.sum(s1x**2, axis=1) / s11
            ld = ld_b + np.sum(np.log(d), axis=1)
            loglik[i] -= 0.5 * (c * (ld + np.log(s11)) + q)
    post = np.exp(loglik - loglik.max())
    post /= post.sum()
    amp2 = float(np.sum(post * amps[None, :] ** 2))
    cdf = np.cumsum(post.sum(axis=1))
    return amp2, float(taus[int(np.searchsorted(cdf, 0.5))])


def _fit_white(acov: np.ndarray, dt: float, lengths: list[int], diode: float, tau_b: float) -> float:
    """Per component, the white part's variance of the handovers' relative rotations: fitted to their
    autocovariance about each handover's mean (the mean removal modelled, :func:`segment_designs`) beside the
    diodes' own slow error (``diode`` per component, ``tau_b``; fixed) and a free slow part whose time constant is
    searched from two frames to the longest handover (a slower wobble is absorbed by the means). The slow part's
    own fit on a few lags is what :func:`_wobble_posterior` replaces."""
    n_lags = int(min(len(acov) - 1, max(1, np.median(lengths) // 2)))
    y = acov[: n_lags + 1]
    grid_b, designs = segment_designs(tuple(sorted(int(n) for n in lengths)), dt, n_lags)
    ib = int(np.argmin(np.abs(np.log(grid_b / tau_b))))
    y = y - diode * designs[ib][:, 1]
    best = (np.inf, 0.0)
    for tau, G in zip(grid_b, designs):
        if tau < 2 * dt or tau > max(lengths) * dt:
            continue
        x, *_ = np.linalg.lstsq(G, y, rcond=None)
        x = np.maximum(x, 0.0)
        cost = float(np.sum((y - G @ x) ** 2))
        if cost < best[0]:
            best = (cost, float(x[0]))
    return best[1]


def estimate_error_model(rec, timeline, prob, st, filled=None, rejected=None, fallback_sigma: float = 4e-4):
    """:class:`ErrorModel` of this recording and notes on what could not be measured (the diodes' figures those the
    problem was built with, :func:`sighting_weights`, where it keeps them)."""
    figs = getattr(prob, "diode_error", None) or diode_errors(rec, timeline, filled, fallback_sigma)
    white, slow, tau = figs[:3]
    notes = list(figs[3])
    amp, tau_w, n2 = wobble_figures(prob, st, slow, tau, rejected)
    notes += n2
    if not np.isfinite(amp):
        amp, tau_w = 0.0, 0.5
    if not np.isfinite(tau_w):
        tau_w = 0.5
    return ErrorModel(white=white, slow=slow, tau=tau, wobble=amp, wobble_tau=tau_w), notes


def correlated_final_covariance(rec, timeline, prob, res, fact, rejected, params, filled=None):
    """``(cov [6, 6], record)``: the final pose's covariance under the told or measured :class:`ErrorModel`
    (:func:`correlated_covariances` of the final pose's six dofs) and what ``meta["error_model"]`` records of it."""
    dofs = fact.red_index[prob.N - 1] + np.arange(6)
    covs, record = correlated_covariances(rec, timeline, prob, res, fact, rejected, params, filled, [dofs])
    return covs[0], record


def correlated_covariances(rec, timeline, prob, res, fact, rejected, params, filled=None, groups=()):
    """``(covs, record)``: the joint covariance of each group of reduced dofs (e.g. the final pose's six, each
    grasp's diode set) under the told or measured :class:`ErrorModel`
    (:func:`~._graph_sandwich.sandwich_covariances`, on ``fact``, the factorisation at the solution) and what
    ``meta["error_model"]`` records of it."""
    told = params.noise.errors
    if told is not None:
        em, notes, source = told, [], "told"
    else:
        em, notes = estimate_error_model(rec, timeline, prob, res.state, filled, rejected, params.noise.sigma)
        source = "measured"
    covs = sandwich_covariances(prob, res.state, res.lin, fact, rejected, em, list(groups))
    record = {"source": source, "white_m": em.white, "slow_m": em.slow, "tau_s": em.tau, "wobble_rad": em.wobble,
              "wobble_tau_s": em.wobble_tau, "wobble_in_covariance": bool(em.wobble > 0 and not prob.drift),
              "notes": list(notes)}
    return covs, record
