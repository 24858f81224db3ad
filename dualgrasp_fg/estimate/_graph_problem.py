"""The graph estimator's problem and initial guess: :func:`build_problem` lays out the factor graph of
:mod:`dualgrasp_fg.estimate.graph` (the private layout of ``_graph_core``); :func:`initial_guess` gives its
starting poses and diode sets from per-frame LS fits (eq. 4) chained through the handovers.

Poses are ``world_T_object`` ``[N, 4, 4]`` over the held frames (local index 0 = the first held frame, where the
object frame is the world frame); diode sets are ``[8, 3]`` per grasp (rigid roles, metres, object frame).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence

import numpy as np

from .._arrays import runs
from ..errors import EstimationError
from ..geometry import FIT_OK, interp_poses, pose_between, rigid_fit_batch, so3_log
from ..geometry import inverse_pose as pose_inv
from ..layout import DIODE_ROLES
from ..model import ObjectModel
from ..recording import Recording
from ..timeline import HandGrasp, Timeline
from . import _graph_core as core
from . import _graph_markers as mk
from ._common import pivots, source_of
from ._graph_errors import sighting_weights
from ._graph_params import DriftParams, GraphParams, GraphWarning

__all__ = ["build_problem", "split_pieces", "initial_guess", "held_diodes", "diode_counts", "check_diode_counts", "robust_center"]

#: rounds of joint refit + spike filter + diode sets in the initial guess; a second round changed no solution.
JOINT_REFITS = 1


def held_diodes(rec: Recording, filled) -> np.ndarray:
    """The diode sightings ``[T, 2, 9, 3]`` (m, world), NaN where unseen or ``filled`` (interpolated, not
    measured)."""
    Z = np.asarray(rec.diodes, dtype=np.float64)
    if filled is not None:
        Z = Z.copy()
        Z[filled] = np.nan
    return Z


def diode_counts(rec: Recording, timeline: Timeline, filled) -> np.ndarray:
    """``[G, 8]`` sightings of each rigid diode during each grasp."""
    Z = held_diodes(rec, filled)
    return np.array([np.isfinite(Z[g.start:g.end, g.hand, :8, 0]).sum(axis=0) for g in timeline.grasps])


def check_diode_counts(rec: Recording, timeline: Timeline, params: GraphParams, counts: np.ndarray) -> None:
    """A grasp whose hand shows fewer than three usable rigid diodes cannot carry the object frame."""
    src = source_of(rec)
    need = params.solver.min_sightings
    for gi, g in enumerate(timeline.grasps):
        ok = counts[gi] >= need
        if ok.sum() < 3:
            raise EstimationError(
                f"{src}: grasp {gi} ({g.hand_name} hand, t={rec.t[g.start]:.3f}..{rec.t[g.end - 1]:.3f} s) has only "
                f"{int(ok.sum())} rigid diodes seen at least {need} times "
                f"({[DIODE_ROLES[d] for d in range(8) if ok[d]]}); the object pose cannot be carried through this "
                "grasp (the graph is not fully constrained); check the glove's diodes in this period or lower "
                "GraphParams.solver.min_sightings")


# ----------------------------------------------------------------------------------------------------------------
# the problem
# ----------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Pairs:
    """The (frame, grasp) pairs, sorted by frame then grasp, and each grasp's drift knots."""

    i: np.ndarray                # [F] local frame
    g: np.ndarray                # [F] grasp
    k: np.ndarray                # [F] knot interval
    alpha: np.ndarray            # [F] position in the interval, [0, 1]
    knot_t: list                 # per grasp: [K_g + 1] knot times [s]
    knot_var: list               # per grasp: [K_g + 1] knot variable or -1 (knot 0, or no drift)
    n_knot: int


def _frame_grasp_pairs(grasps: Sequence[HandGrasp], t: np.ndarray, f0: int, drift: DriftParams,
                       n_marker_sets: int = 0) -> _Pairs:
    """Every held frame of every grasp, with its drift knot interval (knots every ``drift.interval`` seconds from
    the grasp's start when the drift is modelled); then every held frame of each object-marker set (point set
    ``len(grasps) + s``, no drift)."""
    fg_i, fg_g, fg_k, fg_al = [], [], [], []
    knot_t, knot_var = [], []
    nk = 0
    N = t.shape[0]
    for s in range(n_marker_sets):
        fg_i.append(np.arange(N))
        fg_g.append(np.full(N, len(grasps) + s))
        fg_k.append(np.zeros(N, dtype=np.int64))
        fg_al.append(np.zeros(N))
    for gi, g in enumerate(grasps):
        fr = np.arange(g.start, g.end)
        i_loc = fr - f0
        tt = t[i_loc]
        if drift.enabled and g.end - g.start >= 2:
            K = max(1, int(np.ceil((tt[-1] - tt[0]) / drift.interval - 1e-9)))
            kt = np.linspace(tt[0], tt[-1], K + 1)
            k = np.clip(np.searchsorted(kt, tt, side="right") - 1, 0, K - 1)
            al = np.clip((tt - kt[k]) / (kt[k + 1] - kt[k]), 0.0, 1.0)
            kv = np.concatenate([[-1], nk + np.arange(K)])
            nk += K
        else:
            kt = np.array([tt[0], tt[-1] if tt[-1] > tt[0] else tt[0] + 1.0])
            k = np.zeros(fr.size, dtype=np.int64)
            al = np.zeros(fr.size)
            kv = np.array([-1, -1])
        knot_t.append(kt)
        knot_var.append(kv)
        fg_i.append(i_loc)
        fg_g.append(np.full(fr.size, gi))
        fg_k.append(k)
        fg_al.append(al)
    for _ in range(n_marker_sets):
        knot_t.append(np.array([t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0]))
        knot_var.append(np.array([-1, -1]))
    i_all, g_all = np.concatenate(fg_i), np.concatenate(fg_g)
    order = np.lexsort((g_all, i_all))
    return _Pairs(i=i_all[order], g=g_all[order], k=np.concatenate(fg_k)[order], alpha=np.concatenate(fg_al)[order],
                  knot_t=knot_t, knot_var=knot_var, n_knot=nk)


def _shape_variables(counts: np.ndarray, min_sightings: int):
    """``(shape_index [G, 8], var_g, var_d)``: a variable for each diode of a grasp seen ``min_sightings`` times."""
    G = counts.shape[0]
    shape_index = np.full((G, 8), -1, dtype=np.int64)
    var_g: list[int] = []
    var_d: list[int] = []
    for gi in range(G):
        for d in range(8):
            if counts[gi, d] >= min_sightings:
                shape_index[gi, d] = len(var_g)
                var_g.append(gi)
                var_d.append(d)
    return shape_index, np.asarray(var_g, dtype=np.int64), np.asarray(var_d, dtype=np.int64)


def _separators(grasps: Sequence[HandGrasp], f0: int, N: int, max_piece: int):
    """``(sep [N] bool, pieces [(a, b)])``: the first and last two frames, a pair at every change of the set of
    holding hands and a pair every ``max_piece`` frames; the pieces are the runs between them (a piece's globals
    are its grasps' diodes and the drift knots it spans)."""
    sep = np.zeros(N, dtype=bool)
    sep[:2] = True
    sep[-2:] = True
    change = np.zeros(N + 1, dtype=bool)
    for g in grasps:
        change[g.start - f0] = True
        change[g.end - f0] = True
    ce = np.flatnonzero(change[1:N]) + 1
    sep[ce] = True
    sep[ce - 1] = True
    return split_pieces(sep, max_piece)


def split_pieces(sep: np.ndarray, max_piece: int):
    """``(sep, pieces)``: the separators ``sep`` ``[N]`` with a pair added every ``max_piece`` frames of every run
    between them (a copy), and the pieces, the runs between the separators."""
    sep = np.array(sep, dtype=bool)
    for i, j in zip(*runs(~sep)):
        if j - i > max_piece:
            for c in range(int(i) + max_piece, int(j) - 2, max_piece + 2):
                sep[c] = sep[c + 1] = True
    return sep, [(int(a), int(b)) for a, b in zip(*runs(~sep))]


def build_problem(rec: Recording, timeline: Timeline, params: GraphParams, *, filled=None,
                  centroids: np.ndarray | None = None, axes: np.ndarray | None = None,
                  init_shapes: Sequence[np.ndarray] | None = None):
    """The factor graph's structure for ``rec`` (private layout, see ``_graph_core``), its sightings and notes.

    ``init_shapes`` (one ``[8, 3]`` per grasp, object frame) give the drift pivots (:func:`pivots`) unless
    ``centroids`` and ``axes`` are given. Returns ``(problem, notes)``.
    """
    grasps = timeline.grasps
    G = len(grasps)
    f0, f1 = grasps[0].start, grasps[-1].end
    t = np.asarray(rec.t[f0:f1], dtype=np.float64)
    Z = held_diodes(rec, filled)
    n_sets = mk.n_marker_sets(rec, params)
    pairs = _frame_grasp_pairs(grasps, t, f0, params.drift, n_sets)
    counts = diode_counts(rec, timeline, filled)
    check_diode_counts(rec, timeline, params, counts)
    counts = np.concatenate([counts, mk.marker_counts(mk.marker_sightings(rec, params, f0, f1))])
    shape_index, var_g, var_d = _shape_variables(counts, params.solver.min_sightings)
    # sightings, sorted by (frame, grasp) pair; the object markers' sets after the grasps
    hand_pair = pairs.g < G
    Zf = np.full((pairs.i.size, 8, 3), np.nan)                # [F, 8, 3]
    hands = np.asarray([grasps[g].hand for g in pairs.g[hand_pair]], dtype=np.int64)
    Zf[hand_pair] = Z[pairs.i[hand_pair] + f0, hands][:, :8]
    Zf = mk.with_markers(rec, Zf, pairs.g, pairs.i, G, params, f0, f1)
    s_fg, s_slot = np.nonzero(np.isfinite(Zf[..., 0]) & (shape_index[pairs.g] >= 0))
    if centroids is None or axes is None:
        c_auto, u_auto = pivots(timeline, None if init_shapes is None else init_shapes[:G])
        centroids = c_auto if centroids is None else centroids
        axes = u_auto if axes is None else axes
    centroids, axes = _marker_pivots(centroids, axes, G, n_sets, init_shapes)
    sep, pieces = _separators(grasps, f0, f1 - f0, params.solver.max_piece)
    drift, noise = params.drift, params.noise
    prob = core.Problem(
        f0=f0, t=t, n_grasps=G + n_sets, grasp_hand=np.array([g.hand for g in grasps] + [2 + s for s in range(n_sets)]),
        grasp_range=np.array([[g.start - f0, g.end - f0] for g in grasps] + [[0, f1 - f0]] * n_sets),
        n_marker_sets=n_sets, marker_sigma=noise.marker_sigma,
        s_fg=s_fg, s_slot=s_slot, s_var=shape_index[pairs.g[s_fg], s_slot], s_z=Zf[s_fg, s_slot],
        fg_i=pairs.i, fg_g=pairs.g, fg_k=pairs.k, fg_alpha=pairs.alpha,
        fg_start=np.searchsorted(s_fg, np.arange(pairs.i.size + 1)),
        var_g=var_g, var_d=var_d, shape_index=shape_index, centroid=np.asarray(centroids, dtype=np.float64),
        axis=np.asarray(axes, dtype=np.float64),
        knot_t=pairs.knot_t, knot_var=pairs.knot_var, n_knot=pairs.n_knot,
        drift_sigma=drift.sigma, drift_tau=float(drift.tau) if drift.model == "ou" else None,
        drift=bool(drift.enabled) and pairs.n_knot > 0,
        accel_psd=np.repeat(np.asarray(params.motion.accel_psd, dtype=np.float64), 3), sigma=float(noise.sigma),
        robust_k=None if noise.robust_k is None else float(noise.robust_k),
        sep=sep, pieces=pieces,
    )
    prob.s_weight, prob.diode_error = sighting_weights(rec, timeline, prob, params, filled)
    return prob, []


def _marker_pivots(centroids, axes, G: int, n_sets: int, init_shapes):
    """The drift pivots ``[G + n_sets, 3]`` with the object markers' sets appended: their centroid and a zero
    axis (no drift: the rotation about it is the identity and its Jacobian 0)."""
    C = np.asarray(centroids, dtype=np.float64)[:G]
    U = np.asarray(axes, dtype=np.float64)[:G]
    if not n_sets:
        return C, U
    cm = np.zeros((n_sets, 3))
    if init_shapes is not None and len(init_shapes) >= G + n_sets:
        for s in range(n_sets):
            sh = np.asarray(init_shapes[G + s], dtype=np.float64)
            ok = np.isfinite(sh[:, 0])
            cm[s] = sh[ok].mean(axis=0) if ok.any() else 0.0
    return np.concatenate([C, cm]), np.concatenate([U, np.zeros((n_sets, 3))])


# ----------------------------------------------------------------------------------------------------------------
# initial guess
# ----------------------------------------------------------------------------------------------------------------
def robust_center(X: np.ndarray, axis=0) -> np.ndarray:
    """``np.nanmedian(X, axis)`` (NaN where a column has no finite value), by one sort instead of a median per
    column."""
    X = np.moveaxis(np.asarray(X, dtype=np.float64), axis, 0)
    if X.shape[0] == 0:
        return np.full(X.shape[1:], np.nan)
    srt = np.sort(X, axis=0)                    # NaN last
    cnt = np.isfinite(X).sum(axis=0)
    lo = np.take_along_axis(srt, np.maximum((cnt - 1) // 2, 0)[None], axis=0)[0]
    hi = np.take_along_axis(srt, np.maximum(cnt // 2, 0)[None], axis=0)[0]
    return np.where(cnt > 0, 0.5 * (lo + hi), np.nan)


def _to_object(T: np.ndarray, Zw: np.ndarray) -> np.ndarray:
    """World points ``Zw`` ``[n, k, 3]`` into the object frame of poses ``T`` ``[n, 4, 4]``."""
    Ti = pose_inv(T)
    return Zw @ np.swapaxes(Ti[:, :3, :3], 1, 2) + Ti[:, None, :3, 3]


def _rigid_fits(src: np.ndarray, dst: np.ndarray):
    """:func:`~dualgrasp_fg.geometry.rigid_fit_batch` (its ``fast`` path: the same fits to rounding) over a stack
    ``[n, k, 3]``, split in two threads when the stack is large (numpy releases the GIL; the fits are
    independent)."""
    n = dst.shape[0]
    if core._THREADS < 2 or n < 1000:
        return rigid_fit_batch(src, dst, fast=True)
    h = n // 2
    parts = list(core._pool().map(lambda sl: rigid_fit_batch(src[sl], dst[sl], fast=True),
                                  (slice(0, h), slice(h, n))))
    return np.concatenate([parts[0][0], parts[1][0]]), np.concatenate([parts[0][1], parts[1][1]])


def _fit(shape: np.ndarray, Zw: np.ndarray, gate: float):
    """Per-frame LS fits of ``shape`` ``[k, 3]`` (object) onto ``Zw`` ``[n, k, 3]`` (world), one outlier pass."""
    src = np.broadcast_to(shape, Zw.shape)
    T, status = _rigid_fits(src, Zw)
    ok = status == FIT_OK
    if ok.any():
        pred = src @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3]
        r = np.linalg.norm(pred - Zw, axis=-1)
        bad = r > gate
        rows = np.flatnonzero(np.any(bad & ok[:, None], axis=1))
        if rows.size:
            # refit only the frames with a point beyond the gate, without those points
            keep = ~(bad[rows] | ~np.isfinite(r[rows]))
            T2, st2 = _rigid_fits(src[rows], np.where(keep[..., None], Zw[rows], np.nan))
            good = st2 == FIT_OK
            T[rows[good]] = T2[good]
    return T, ok


@dataclasses.dataclass
class _Guess:
    """The initial guess being built: poses ``T`` ``[N, 4, 4]``, which are fitted (``have`` ``[N]``), diode sets."""

    T: np.ndarray
    have: np.ndarray
    shapes: list


def _from_model(initial: ObjectModel, grasps: Sequence[HandGrasp], f0: int, N: int, src: str) -> _Guess | None:
    """The poses (re-expressed so that the first is the identity) and diode sets of an initial model over the same
    held frames, or None (with a warning) when it covers other frames."""
    if not (len(initial.frames) == N and initial.frames[0] == f0):
        warnings.warn(f"{src}: the initial model covers other frames than this timeline; ignoring it", GraphWarning,
                      stacklevel=4)
        return None
    T = np.array(initial.world_T_object, dtype=np.float64)
    T = T @ pose_inv(T[0])[None] if np.all(np.isfinite(T[0])) else T
    shapes = [np.full((8, 3), np.nan) for _ in grasps]
    for gi, ge in enumerate(initial.grasps[:len(grasps)]):
        shapes[gi] = np.array(ge.diodes_object[:8], dtype=np.float64)
    return _Guess(T=T, have=np.all(np.isfinite(T.reshape(N, -1)), axis=1), shapes=shapes)


def _anchor_shape(rec: Recording, g: HandGrasp, Zg: np.ndarray, gate: float) -> np.ndarray:
    """Grasp 0's diode set ``[8, 3]``: its hand in the first frame showing three rigid diodes (the object frame),
    completed by the diodes that a first pass of fits brings into it."""
    okf = np.flatnonzero(np.isfinite(Zg[..., 0]).sum(axis=1) >= 3)
    if okf.size == 0:
        raise EstimationError(
            f"{source_of(rec)}: grasp 0 ({g.hand_name} hand, t={rec.t[g.start]:.3f}..{rec.t[g.end - 1]:.3f} s) never "
            "shows three rigid diodes in one frame; the object frame cannot be anchored")
    ref = Zg[okf[0]]
    Tm, ok = _fit(ref, Zg, gate)
    shape = robust_center(_to_object(Tm[ok], Zg[ok]))
    return np.where(np.isfinite(shape), shape, ref)


def _handover_shape(rec: Recording, grasps: Sequence[HandGrasp], gi: int, Zg: np.ndarray, guess: _Guess, f0: int,
                    params: GraphParams) -> np.ndarray:
    """Grasp ``gi``'s diode set ``[8, 3]``: its hand's sightings brought into the object frame by the poses already
    known (the previous hand's) across the handover."""
    g, prev = grasps[gi], grasps[gi - 1]
    T, have = guess.T, guess.have
    fr = np.arange(g.start, g.end)
    loc = fr - f0
    known = have[loc]
    Tk = T
    if not known.any():
        # no fitted frame in the handover: carry the previous hand's poses across it
        Tk = _fill_poses(T, have)
        known = (fr >= prev.start) & (fr < prev.end)
    shape = robust_center(_to_object(Tk[loc[known]], Zg[known]))
    nseen = int(np.isfinite(shape[:, 0]).sum())
    if nseen < 3:
        # the new hand shows its diodes only after the old hand's last fitted frame (a weak handover that the
        # parameters let the motion prior bridge): start from the object held still across the gap, as the SVD
        # baseline does
        last = np.flatnonzero(have)
        t_last = rec.t[f0 + last[-1]] if last.size else -np.inf
        reach = params.handover.max_handover_gap
        if params.handover.on_weak_handover == "bridge":
            # as far as the new hand's first frame with three diodes, and 0.1 s of them
            later = (rec.t[fr] > t_last) & (np.isfinite(Zg[..., 0]).sum(axis=1) >= 3)
            if later.any():
                reach = max(reach, float(rec.t[fr[later][0]] - t_last) + 0.1)
        near = (rec.t[fr] > t_last) & (rec.t[fr] - t_last <= reach + 1e-9)
        if near.any():
            Tk = _fill_poses(T, have)
            shape = robust_center(_to_object(Tk[loc[known | near]], Zg[known | near]))
            nseen = int(np.isfinite(shape[:, 0]).sum())
    if nseen < 3:
        o0, o1 = max(prev.start, g.start), min(prev.end, g.end)
        raise EstimationError(
            f"{source_of(rec)}: chain break at the handover from grasp {gi - 1} ({prev.hand_name} hand) to grasp {gi} "
            f"({g.hand_name} hand), t={rec.t[o0]:.3f}..{rec.t[o1 - 1]:.3f} s: only {nseen} diodes of the new "
            "hand are seen while the old hand's pose is known (3 are needed to carry the object frame)")
    return shape


def _chain_fits(rec: Recording, grasps: Sequence[HandGrasp], Z: np.ndarray, f0: int, N: int, params: GraphParams,
                gate: float) -> _Guess:
    """Per-frame LS fits (eq. 4) of each grasp's hand onto its diode set, grasp after grasp: each new diode set is
    placed by the poses the previous hands fixed."""
    guess = _Guess(T=np.full((N, 4, 4), np.nan), have=np.zeros(N, dtype=bool),
                   shapes=[np.full((8, 3), np.nan) for _ in grasps])
    for gi, g in enumerate(grasps):
        fr = np.arange(g.start, g.end)
        Zg = Z[fr, g.hand, :8]
        loc = fr - f0
        shape = _anchor_shape(rec, g, Zg, gate) if gi == 0 else _handover_shape(rec, grasps, gi, Zg, guess, f0, params)
        Tm, ok = _fit(shape, Zg, gate)
        new = ok & ~guess.have[loc]
        guess.T[loc[new]] = Tm[new]
        guess.have[loc[new]] = True
        hv = guess.have[loc]
        refined = robust_center(_to_object(guess.T[loc[hv]], Zg[hv]))
        guess.shapes[gi] = np.where(np.isfinite(refined), refined, shape)
    return guess


def _refine(rec: Recording, grasps: Sequence[HandGrasp], Z: np.ndarray, f0: int, N: int, guess: _Guess,
            gate: float) -> _Guess:
    """Joint refits of every frame on all its holding hands, spikes dropped, then the diode sets again."""
    T, have, shapes = guess.T, guess.have, list(guess.shapes)
    for _ in range(JOINT_REFITS):
        T, have = _joint_refit(grasps, Z, f0, N, shapes, T, have, gate)
        have = have & ~_spikes(T, have, rec.t[f0:f0 + N])
        for gi, g in enumerate(grasps):
            fr = np.arange(g.start, g.end)
            hv = have[fr - f0]
            if hv.any():
                r = robust_center(_to_object(T[fr[hv] - f0], Z[fr[hv], g.hand, :8]))
                shapes[gi] = np.where(np.isfinite(r), r, shapes[gi])
    return _Guess(T=T, have=have, shapes=shapes)


def initial_guess(rec: Recording, timeline: Timeline, params: GraphParams, *, filled=None,
                  initial: ObjectModel | None = None):
    """Initial poses ``[N, 4, 4]`` (``T[0] = I``) and diode sets (``G`` arrays ``[8, 3]``, object frame), then
    the object markers' sets where the recording has them (:mod:`._graph_markers`).

    Per-frame LS fits (eq. 4) of each hand's diodes onto its diode set, chained through the handovers; or the
    poses and diode sets of ``initial`` (an ObjectModel over the same held frames) where it has them.
    """
    grasps = timeline.grasps
    f0 = grasps[0].start
    N = grasps[-1].end - f0
    Z = held_diodes(rec, filled)
    src = source_of(rec)
    gate = max(20 * params.noise.sigma, 3e-3)
    guess = _from_model(initial, grasps, f0, N, src) if initial is not None else None
    if guess is None:
        guess = _refine(rec, grasps, Z, f0, N, _chain_fits(rec, grasps, Z, f0, N, params, gate), gate)
    if not guess.have.any():
        raise EstimationError(f"{src}: no held frame shows three rigid diodes of a holding hand")
    T = _fill_poses(guess.T, guess.have)
    if initial is None:
        T, guess.shapes = _marker_refit(rec, grasps, Z, f0, T, guess, params, gate)
    # the gauge: re-express everything so that T[0] = I
    G0 = pose_inv(T[0])
    T = T @ G0[None]
    T[0] = np.eye(4)
    Ginv = pose_inv(G0)  # object_new_T_object_old = T_old[0]
    shapes = [np.einsum("ij,kj->ki", Ginv[:3, :3], s) + Ginv[:3, 3] for s in guess.shapes]
    # the object markers' sets (when the recording has them and they are used), placed by these poses
    return T, shapes + mk.marker_shapes(mk.marker_sightings(rec, params, f0, f0 + N), T)


def _marker_refit(rec: Recording, grasps: Sequence[HandGrasp], Z: np.ndarray, f0: int, T: np.ndarray, guess: _Guess,
                  params: GraphParams, gate: float) -> tuple[np.ndarray, list]:
    """Poses and diode sets refitted on the object markers, where the solve uses them: their configuration in
    the object frame from grasp 0's fitted frames (where the object frame is anchored), the LS fit of it onto every
    frame whose markers fix the pose (:func:`._graph_markers.pinned_by_markers`), then each grasp's diode set
    again from those poses. The hands' chain can be far off after a handover they leave weak; the markers are not.
    Unchanged without markers, or when grasp 0 has no frame with both."""
    pin = mk.pinned_by_markers(rec, params)
    if pin is None:
        return T, guess.shapes
    N = T.shape[0]
    Zm = np.asarray(rec.object_markers, dtype=np.float64)[f0:f0 + N]
    pin = pin[f0:f0 + N]
    g0 = grasps[0]
    sel = np.flatnonzero(guess.have[:g0.end - f0] & pin[:g0.end - f0])
    if sel.size == 0:
        return T, guess.shapes
    config = robust_center(_to_object(T[sel], Zm[sel]))                  # [M, 3], object frame
    Tm, ok = _fit(config, Zm, gate)
    ok &= pin
    T = T.copy()
    T[ok] = Tm[ok]
    shapes = list(guess.shapes)
    for gi, g in enumerate(grasps):
        fr = np.arange(g.start, g.end)
        use = ok[fr - f0] | guess.have[fr - f0]
        if use.any():
            r = robust_center(_to_object(T[fr[use] - f0], Z[fr[use], g.hand, :8]))
            shapes[gi] = np.where(np.isfinite(r), r, shapes[gi])
    return T, shapes


def _spikes(T: np.ndarray, have: np.ndarray, t: np.ndarray, window: int = 12, rate_rot: float = 1.5,
            rate_trans: float = 0.5, tol_rot: float = 0.03, tol_trans: float = 0.005) -> np.ndarray:
    """``[N]`` bool: fitted poses that disagree with most of their fitted neighbours.

    A per-frame fit on three diodes has no redundancy, and a run of bad sightings (a swap, a reflection)
    can move a few consecutive fits by centimetres or degrees without a large residual; such spikes make the
    motion prior of the first Gauss-Newton steps far from linear. A pose is a spike when the componentwise
    median of ``Log(T_i^-1 T_j)`` over its ``window`` fitted neighbours on each side (a smooth motion's
    increments cancel in the median) exceeds ``tol + rate * max|t_j - t_i|`` (rotation [rad], translation
    [m]); runs of fewer than ``window`` bad frames are found.
    """
    idx = np.flatnonzero(have)
    out = np.zeros(have.shape, dtype=bool)
    if idx.size < 2 * window + 1:
        return out
    n = idx.size
    pos = np.arange(n)
    xis = np.empty((2 * window, n, 6))
    dt = np.zeros(n)
    Ti = T[idx]

    def neighbours(p2):
        p2 = np.where(p2 < 0, p2 + 2 * window + 1, p2)                      # at the ends: from the other side
        return idx[np.where(p2 >= n, p2 - 2 * window - 1, p2)]

    def pair(k):
        # offset +k: Log(T_i^-1 T_{i+k}); offset -k from the same pairs reversed (rows k..n-1: row i is pair
        # i - k's reverse, Log(E^-1) = (-w, -R_E^T t_E)), the ends and rotations near pi (where Log(R^T) and
        # -Log(R) may take opposite axes) computed as +k's
        nb = neighbours(pos + k)
        E = pose_between(Ti, T[nb])
        xp = np.concatenate([so3_log(E[:, :3, :3]), E[:, :3, 3]], axis=1)
        xm = np.zeros_like(xp)
        xm[k:, :3] = -xp[:n - k, :3]
        xm[k:, 3:] = -np.einsum("nji,nj->ni", E[:n - k, :3, :3], xp[:n - k, 3:])
        nb_m = neighbours(pos - k)
        redo = np.flatnonzero((pos < k) | (np.linalg.norm(xm[:, :3], axis=1) > 3.0))
        if redo.size:
            xm[redo] = _log_between(Ti[redo], T[nb_m[redo]])
        xis[window - k] = xm
        xis[window + k - 1] = xp
        return np.maximum(np.abs(t[nb] - t[idx]), np.abs(t[nb_m] - t[idx]))

    ks = list(range(1, window + 1))
    gaps = list(core._pool().map(pair, ks)) if core._THREADS > 1 and n >= 4000 else [pair(k) for k in ks]
    for g in gaps:
        dt = np.maximum(dt, g)
    med = np.median(xis, axis=0)
    bad = (np.linalg.norm(med[:, :3], axis=1) > tol_rot + rate_rot * dt) | \
          (np.linalg.norm(med[:, 3:], axis=1) > tol_trans + rate_trans * dt)
    out[idx[bad]] = True
    return out


def _log_between(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    """``Log(Ta^-1 Tb)`` ``[n, 6]`` with the translation taken plainly (``R_a^T (t_b - t_a)``), robust at any angle."""
    E = pose_between(Ta, Tb)
    return np.concatenate([so3_log(E[:, :3, :3]), E[:, :3, 3]], axis=1)


def _fill_poses(T: np.ndarray, have: np.ndarray) -> np.ndarray:
    """Frames without a fit: geodesic interpolation between fitted neighbours, constant at the ends."""
    T = T.copy()
    idx = np.flatnonzero(have)
    miss = np.flatnonzero(~have)
    if miss.size and idx.size:
        nxt = np.searchsorted(idx, miss)
        lo = idx[np.clip(nxt - 1, 0, idx.size - 1)]
        hi = idx[np.clip(nxt, 0, idx.size - 1)]
        lo = np.where(nxt == 0, hi, lo)
        hi = np.where(nxt == idx.size, lo, hi)
        span = np.where(hi > lo, hi - lo, 1)
        al = np.clip((miss - lo) / span, 0.0, 1.0)
        T[miss] = interp_poses(T[lo], T[hi], al)
    return T


def _joint_refit(grasps, Z, f0, N, shapes, T, have, gate):
    """Refit each frame on all the holding hands' diodes together."""
    src_all = np.full((N, 16, 3), np.nan)
    dst_all = np.full((N, 16, 3), np.nan)
    slot = np.zeros(N, dtype=np.int64)
    for gi, g in enumerate(grasps):
        fr = np.arange(g.start, g.end)
        loc = fr - f0
        s = slot[loc]
        for k in range(2):
            m = s == k
            if not m.any():
                continue
            src_all[loc[m], 8 * k:8 * k + 8] = shapes[gi]
            dst_all[loc[m], 8 * k:8 * k + 8] = Z[fr[m], g.hand, :8]
        slot[loc] = np.minimum(s + 1, 1)
    Tn, status = _rigid_fits(src_all, dst_all)
    ok = status == FIT_OK
    pred = src_all @ np.swapaxes(Tn[:, :3, :3], 1, 2) + Tn[:, None, :3, 3]
    r = np.linalg.norm(pred - dst_all, axis=-1)
    bad = (r > gate) & ok[:, None]
    if bad.any():
        rows = np.any(bad, axis=1)
        d2 = dst_all[rows].copy()
        d2[bad[rows]] = np.nan
        T2, st2 = _rigid_fits(src_all[rows], d2)
        Tr = Tn[rows]
        good = st2 == FIT_OK
        Tr[good] = T2[good]
        Tn[rows] = Tr
    T = T.copy()
    T[ok] = Tn[ok]
    return T, have | ok
