"""The paper's method (Section III, eqs. 3–9) as a faithful baseline: SVD fits, averaging, chaining.

What it does, in the paper's words and with the readings this implementation chose where the text is
ambiguous (each marked *Reading*).

Notation. The timeline gives the grasps ``G_0 ... G_{n-1}`` (G^One states, alternating hands) and the
two-hand states ``O_i = G_i ∧ G_{i+1}`` (eq. 2, ``timeline.overlaps[i]``). A *hand configuration*
``h`` (eq. 3) is the set of one hand's rigid diodes in the world frame at one frame; the wrist diode is left
out everywhere (assumption A2, Section III-B). The LS fit of eq. 4 is :func:`dualgrasp_fg.geometry.rigid_fit`
on the diodes visible in both configurations.

1. **Key hand configuration averaging (eq. 8).** In each two-hand state ``O_i`` the k configurations of a hand
   with the most visible diodes are brought onto one of them by LS fits and averaged,
   ``ĥ = 1/k Σ_j T^{j→ref} h^j`` (each diode averaged over the configurations in which it is seen).
   *Reading:* the paper writes ``T^{jk}``, "between h^j and h^k", with ``k`` both the count and the target;
   the target (the reference) is one of the k. Here the reference is one frame ``r_i`` common to *both* hands:
   the frame of ``O_i`` with the most visible diodes of the two hands together (ties: nearest the middle of
   ``O_i``), and each hand's k configurations are that frame plus the k-1 others with the most visible diodes
   (ties: nearest to ``r_i``). Both averaged configurations of ``O_i`` then describe the object at the same
   instant, so the chain below needs no assumption that the object stands still during a handover; on
   noise-free data the result is exact. Both hands are averaged in every ``O_i`` (each grasp's hand takes
   part in two two-hand states, at its start and at its end). When no frame of ``O_i`` shows both hands with
   three fittable diodes, each hand gets its own reference (in ``O_i`` if it can, else at the nearest
   fittable frame of its grasp) and the object is taken as still between the two references — the assumption
   the paper's separate averaging makes everywhere; ``solver.extra["notes"]`` says so.

2. **Inter-hand configurations and the transformation T_i (eqs. 4 and 9).** Between consecutive two-hand
   states ``O_{i-1}`` and ``O_i`` only grasp ``G_i``'s hand holds the object. *Reading:* "the transformation
   T_i between ĥ_{i-1} and ĥ_i" can only be a fit of one hand onto itself, so ``T_i`` maps the averaged
   configuration of **grasp i's hand** in ``O_{i-1}`` onto that of the same hand in ``O_i``; it is the
   object's motion (world at ``r_{i-1}`` → world at ``r_i``). With ``m`` intermediate configurations ``h_I^t``
   of that hand, taken evenly spread over the frames of the one-hand period between the two states at which
   both fits are possible, ``T_i = mean_t T^{I_t→i} T^{i-1→I_t}`` (eq. 9; the paper's sum runs to ``n`` but
   divides by ``m``: m terms are meant). *Reading of the mean:* the arithmetic mean of matrices is not a
   rigid transformation; this implementation uses :func:`dualgrasp_fg.geometry.pose_mean`: the chordal L2
   rotation mean (SVD projection of the mean rotation matrix; see its docstring for why) and the mean of
   the translations written about the hand's centroid, so that the result does not depend on where the
   world origin is. With ``m = 0``, or when no intermediate configuration can be fitted to both ends, ``T_i``
   is the direct fit ``ĥ_{i-1} → ĥ_i`` (eq. 4). *Beyond the paper:* when neither is possible (the hand shows
   disjoint diode sets at the two states, which occlusion does cause), ``SVDParams.relay`` tracks the hand
   frame to frame between them — a chain of intermediate configurations instead of one — taking the object
   as still across frames where it shares fewer than three diodes with its tracked configuration
   (``solver.extra["relayed_transitions"]``); ``relay=False`` raises instead.

3. **Chaining into one object frame (eqs. 5–7).** The paper accumulates the atoms into the frame of the
   *latest* state, ``P_i = {T_i P_{i-1}, A_i}``. This library fixes the object frame as the world frame at
   the first held frame ``s0 = timeline.grasps[0].start`` (``world_T_object(s0) = I``, ARCHITECTURE), which is
   the same chain read the other way: ``world_T_object(r_i) = T_i · world_T_object(r_{i-1})``, starting from
   an *anchor* configuration of grasp 0's hand at ``s0`` (the first frame from ``s0`` with three fittable
   diodes; the object is taken as still before it), and each atom is brought back with
   ``world_T_object(r_i)^{-1}``. The first transformation (anchor → ``O_0``) is built like the others, with
   intermediate configurations from grasp 0's one-hand period.

4. **Atoms and contact points (eq. 5, Section III-B.3).** *Reading:* "in every state G_i^Two an atom ... is
   saved", with ``A_i ⊂ ĥ_i`` and ``ĥ_i`` "collected at the state G_i^Two when it overlaps with G_i^One": grasp
   ``i``'s configuration (and atom) is the one averaged in ``O_i``, at the end of the grasp; the last grasp,
   which has no later two-hand state, takes its configuration from ``O_{n-2}``. A recording with a single
   grasp has no two-hand state; its configuration is averaged over the whole grasp onto the anchor. The atom
   is the nail diodes of the fingers in contact that are visible in the key configurations; the contact
   points are ``calibration.contact_points(nails, fingers, offsets[hand])``. ``diodes_object`` holds the
   whole averaged configuration in the object frame; its wrist row is the mean of the wrist diode in the
   object frame over the grasp (it is not rigid, A2; it is used by the approach vector, eq. 13, only).

5. **A pose for every held frame.** The paper gives poses only at the states. *Reading:* between key
   configurations the object moves rigidly with the holding hand, so at frame ``t`` the pose is the LS fit of
   the holding hand's diodes at ``t`` onto its key configuration, composed with the chained pose of that key:
   ``world_T_object(t) = Fit(ĥ_key → h(t)) · world_T_object(r_key)``. The holding hand of frames from the
   start of ``O_i`` to the start of ``O_{i+1}`` is grasp ``i+1``'s (its key is ``O_i``); before ``O_0`` it is
   grasp 0's, with the anchor as its key. Where the hand shares fewer than three diodes with that key
   configuration, the frame is fitted onto the same hand's configuration at the *following* two-hand state
   instead (composed with that state's pose). At a frame where neither allows a fit, the last pose is
   carried (counted and listed in ``solver.extra``). The final pose (the last frame of the last grasp) is
   what the paper's pose-error experiment (Section V-A) measures.

Conditioned samples. The paper's tracks were raw; by default (``SVDParams.use_filled = False``) samples that
conditioning interpolated (``filled``) are treated as unseen, so every fit uses measured diodes only (the
gated outliers that conditioning removed stay removed). ``use_filled=True`` counts them as seen.

The SVD method gives no uncertainty: the model has ``covariance=None``.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import TypedDict

import numpy as np

from .._arrays import runs
from ..errors import EstimationError
from ..geometry import (
    COLLINEAR_TOL,
    FIT_OK,
    inverse_pose,
    pose_mean,
    rigid_fit_batch,
    transform_points,
)
from ..layout import DIODE_ROLES, HANDS, RIGID_ROLES, WRIST
from ..model import GraspEstimate, ObjectModel, SolverReport
from ..recording import Recording
from ..timeline import Timeline
from ._common import grasp_estimate, require_chain, source_of, validate_inputs, wrist_in_object
from ._svd_markers import marker_poses, marker_reference

__all__ = ["SVDParams", "SVDWarning", "SVDExtra", "estimate_svd"]

#: a stillness the baseline assumes across a handover is warned about beyond this many seconds
STILL_WARN_S = 0.1


class SVDWarning(UserWarning):
    """The SVD baseline assumed something the data does not show (the object still across a handover)."""

_NR = len(RIGID_ROLES)


@dataclasses.dataclass(frozen=True)
class SVDParams:
    """Parameters of the SVD baseline.

    Attributes
    ----------
    k : int
        Key hand configurations averaged per hand in each two-hand state (eq. 8). The paper gives no value;
        5 is a handful of the best-seen frames, a fifth of a second at the paper's 25 Hz.
    m : int
        Intermediate hand configurations per transformation (eq. 9); 0 means the direct fit of eq. 4.
        The paper gives no value; 3 by default.
    use_filled : bool
        Count samples that conditioning filled in as seen (default False: the paper had raw tracks only).
    rotation_mean : {"chordal", "karcher"}
        The rotation mean of eq. 9 (:func:`dualgrasp_fg.geometry.rotation_mean`).
    collinear_tol : float
        Relative collinearity threshold of the LS fits (:data:`dualgrasp_fg.geometry.COLLINEAR_TOL`).
    min_spread : float
        Metres: a fit whose common diodes lie within this RMS distance of one line counts as collinear (too
        few diodes) — four nails of a precision grasp are nearly in a row, and with millimetre noise the
        rotation about that row is then unknown (:func:`dualgrasp_fg.geometry.rigid_fit_batch`). Not in the
        paper; 5 mm by default, a few times the mocap noise (a wider gate leaves hands without a fittable
        frame); 0 turns it off.
    relay : bool
        Where neither the direct fit nor any single intermediate configuration can give ``T_i`` (the hand
        shows disjoint diode sets at the two states), track the hand frame to frame instead, taking the object
        as still across frames without three common diodes (noted in ``solver.extra``). False: raise, as
        the paper's method, which has no such case, would fail.
    object_markers : bool
        Where the recording has markers fixed on the object, use them as one more rigid set (beyond the paper):
        every held frame showing three of them is fitted onto their configuration at the first frame that does
        (:mod:`._svd_markers`), the key states too. False: the gloves only, as the paper.
    """

    k: int = 5
    m: int = 3
    use_filled: bool = False
    rotation_mean: str = "chordal"
    collinear_tol: float = COLLINEAR_TOL
    min_spread: float = 0.005
    relay: bool = True
    object_markers: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.k, (int, np.integer)) or self.k < 1:
            raise EstimationError(f"SVDParams: k (key configurations, eq. 8) must be an integer >= 1, got {self.k!r}")
        if not isinstance(self.m, (int, np.integer)) or self.m < 0:
            raise EstimationError(f"SVDParams: m (intermediate configurations, eq. 9) must be an integer >= 0, got {self.m!r}")
        if self.rotation_mean not in ("chordal", "karcher"):
            raise EstimationError(f"SVDParams: rotation_mean must be 'chordal' or 'karcher', got {self.rotation_mean!r}")
        if not (float(self.min_spread) >= 0 and np.isfinite(self.min_spread)):
            raise EstimationError(f"SVDParams: min_spread must be >= 0 metres, got {self.min_spread!r}")
        if not (0 < float(self.collinear_tol) < 1):
            raise EstimationError(f"SVDParams: collinear_tol must be in (0, 1), got {self.collinear_tol!r}")


@dataclasses.dataclass
class _Key:
    """A key state: averaged configurations ``[8, 3]`` per hand (world frame at ``ref``), and the pose there."""

    name: str
    ref: int
    configs: dict
    frames: dict
    world_T_object: np.ndarray | None = None
    refs: dict = dataclasses.field(default_factory=dict)  # per hand: the frame its configuration is at (default: ref)

    def __post_init__(self) -> None:
        if not self.refs:
            self.refs = {h: self.ref for h in self.configs}


class _Counter:
    def __init__(self) -> None:
        self.fits = 0


def _fit(src, dst, params: SVDParams, counter: _Counter):
    T, status = rigid_fit_batch(src, dst, collinear_tol=params.collinear_tol, min_spread=params.min_spread)
    counter.fits += int(status.size)
    return T, status


def _grasp_desc(rec: Recording, g) -> str:
    return (f"grasp {g.index} ({HANDS[g.hand]} hand, frames {g.start}..{g.end - 1}, "
            f"t={rec.t[g.start]:.3f}..{rec.t[g.end - 1]:.3f} s)")


def _self_ok(X: np.ndarray, params: SVDParams, counter: _Counter) -> np.ndarray:
    """``[B]`` bool: configurations ``[B, 8, 3]`` with at least three non-collinear visible diodes."""
    _, status = _fit(X, X, params, counter)
    return status == FIT_OK


def _average_configuration(X, h, window, ref, k, params, counter):
    """Eq. 8: the k configurations of hand ``h`` with most visible diodes in ``window`` averaged onto ``ref``."""
    window = np.asarray(window, dtype=np.int64)
    cand = window[window != ref]
    ref_cfg = X[ref, h]
    chosen = [ref]
    if k > 1 and cand.size:
        T, status = _fit(X[cand, h], ref_cfg[None], params, counter)
        counts = np.isfinite(X[cand, h, :, 0]).sum(axis=1)
        ok = status == FIT_OK
        order = np.lexsort((np.abs(cand - ref), -counts))
        order = order[ok[order]][: k - 1]
        chosen += [int(cand[i]) for i in order]
        moved = [ref_cfg] + [transform_points(T[i], X[cand[i], h]) for i in order]
    else:
        moved = [ref_cfg]
    stack = np.stack(moved)
    seen = np.isfinite(stack[..., 0])
    with np.errstate(invalid="ignore"):
        avg = np.where(seen[..., None], stack, 0.0).sum(axis=0) / seen.sum(axis=0)[:, None]
    avg[seen.sum(axis=0) == 0] = np.nan
    return avg, chosen


def _choose_ref(X, hands, window, params, counter):
    """The frame of ``window`` with the most visible diodes of ``hands`` together, each hand fittable."""
    window = np.asarray(window, dtype=np.int64)
    ok = np.ones(window.size, bool)
    score = np.zeros(window.size)
    for h in hands:
        ok &= _self_ok(X[window, h], params, counter)
        score += np.isfinite(X[window, h, :, 0]).sum(axis=1)
    if not ok.any():
        return None
    mid = 0.5 * (window[0] + window[-1])
    idx = np.flatnonzero(ok)
    best = idx[np.lexsort((np.abs(window[idx] - mid), -score[idx]))[0]]
    return int(window[best])


def _closest_pair(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    """The frames ``(x in a, y in b)`` closest in time (sorted inputs; ties: the earliest)."""
    j = np.clip(np.searchsorted(b, a), 1, max(1, b.size - 1)) if b.size > 1 else np.zeros(a.size, int)
    best: tuple[int, int, int] | None = None
    for jj in (j - 1, j) if b.size > 1 else (j,):
        d = np.abs(b[jj] - a)
        k = int(np.argmin(d))
        if best is None or d[k] < best[0] or (d[k] == best[0] and a[k] < best[1]):
            best = (int(d[k]), int(a[k]), int(b[jj[k]]))
    if best is None:
        raise EstimationError("_closest_pair: no candidate frames")
    return best[1], best[2]


def _transition(X, h, src_cfg, dst_cfg, window, m, params, counter, about):
    """Eq. 9 (or eq. 4 when ``m == 0``): the motion of hand ``h`` from ``src_cfg`` to ``dst_cfg``.

    Returns ``(T [4, 4] or None, intermediate frames used)``.
    """
    Td, sd = _fit(src_cfg, dst_cfg, params, counter)
    window = np.asarray(window, dtype=np.int64)
    if m > 0 and window.size:
        A, sa = _fit(src_cfg[None], X[window, h], params, counter)
        B, sb = _fit(X[window, h], dst_cfg[None], params, counter)
        ok = np.flatnonzero((sa == FIT_OK) & (sb == FIT_OK))
        if ok.size:
            n = ok.size
            if m >= n:
                pick = ok
            else:
                pick = ok[np.floor((np.arange(m) + 0.5) * n / m).astype(int)]
            through = B[pick] @ A[pick]
            return pose_mean(through, about=about, method=params.rotation_mean), [int(f) for f in window[pick]]
    if int(sd) == FIT_OK:
        return Td, []
    return None, []


def _relay(X, h, src_cfg, src_ref, dst_cfg, dst_ref, params, counter):
    """Fallback of eq. 9 when no single intermediate configuration bridges ``src_cfg`` -> ``dst_cfg``: the hand
    tracked frame by frame from ``src_ref`` to ``dst_ref`` (a chain of intermediate configurations), its tracked
    configuration updated with every diode it shows; across frames where it shares fewer than three diodes with
    the tracked configuration, the object is taken as still (the pose carried) and the tracked configuration
    restarts from the next fittable frame.

    Returns ``(T [4, 4], frames fitted, frames across which the pose was carried)``.
    """
    cur = src_cfg.copy()  # the hand configuration at the current frame, world coordinates there
    M = np.eye(4)  # world at src_ref -> world at the current frame
    fitted = carried = 0
    pending_gap = 0
    for f in range(src_ref + 1, dst_ref):
        x = X[f, h]
        if np.isfinite(x[:, 0]).sum() < 3:
            pending_gap += 1
            continue
        F, st = _fit(cur, x, params, counter)
        if int(st) == FIT_OK:
            M = F @ M
            cur = transform_points(F, cur)
            seen = np.isfinite(x[:, 0])
            cur[seen] = x[seen]
            fitted += 1
            pending_gap = 0
        else:
            _, st_self = _fit(x, x, params, counter)
            if int(st_self) == FIT_OK:  # restart from this frame, the object taken as still since the last one
                cur = x.copy()
                carried += pending_gap + 1
                pending_gap = 0
            else:
                pending_gap += 1
    F, st = _fit(cur, dst_cfg, params, counter)
    if int(st) == FIT_OK:
        M = F @ M
    else:
        carried += pending_gap + 1
    return M, fitted, carried


class SVDExtra(TypedDict):
    """``ObjectModel.solver.extra`` of the SVD baseline (the keys MODEL.json carries under ``solver``)."""

    fits: int
    final_error_is: str
    carried_frames: int
    frames_fitted_to_following_key: int
    carried_ranges: list[list[int]]
    anchor_frame: int
    key_frames: list[int]
    key_reference_frames: list[dict[str, int]]
    key_configurations: list[dict[str, list[int]]]
    intermediate_frames: list[list[int]]
    relayed_transitions: list[dict[str, int]]
    filled_samples_ignored: int
    notes: list[str]


def estimate_svd(
    rec: Recording,
    timeline: Timeline,
    offsets: np.ndarray,
    params: SVDParams | None = None,
    *,
    filled: np.ndarray | None = None,
) -> ObjectModel:
    """Reconstruct the object with the paper's method (Section III; module docstring for the readings).

    Parameters
    ----------
    rec : Recording
        Diode tracks ``[T, 2, 9, 3]`` in metres, world frame (conditioned or not).
    timeline : Timeline
        Grasps and two-hand states (eqs. 1–2) of ``rec``.
    offsets : (2, 5) array
        Nail-diode-to-contact offsets in metres (Section III-B.3), per hand and finger.
    params : SVDParams, optional
        k, m and the rest (defaults: :class:`SVDParams`).
    filled : (T, 2, 9) bool array, optional
        Samples that conditioning interpolated; unseen unless ``params.use_filled``.

    Returns
    -------
    ObjectModel
        ``method="svd"``; ``world_T_object`` ``[N, 4, 4]`` for every frame from the first grasp's start to the
        last grasp's end, the identity at the first (the object frame); ``covariance=None``; one
        :class:`~dualgrasp_fg.model.GraspEstimate` per grasp with its configuration and contact points in the
        object frame; ``solver.extra`` (:class:`SVDExtra`) with the key, anchor and intermediate frames, the
        number of LS fits and the frames whose pose was carried.

    Raises
    ------
    EstimationError
        A two-hand state in which a hand never shows three non-collinear diodes, a transformation that no
        configuration allows, or inconsistent inputs; the message names the grasp or state and its frames.
    """
    t_start = time.perf_counter()
    if params is None:
        params = SVDParams()
    elif not isinstance(params, SVDParams):
        raise EstimationError(f"estimate_svd: params must be SVDParams, got {type(params).__name__}")
    offsets, filled = validate_inputs(rec, timeline, offsets, filled, estimator="estimate_svd",
                                      needs="the SVD method")
    require_chain(rec, timeline, states=True)
    counter = _Counter()
    X, wrist, n_filled_masked = _tracks(rec, filled, params)
    notes: list[str] = []
    anchor, anchor_grasp_cfg = _anchor(rec, X, timeline, params, counter, notes)
    keys = [_key_state(rec, X, timeline, i, params, counter, notes) for i in range(len(timeline.overlaps))]
    intermediates, relays = _chain(rec, X, timeline, anchor, keys, params, counter, notes)
    fp = _frame_poses(X, timeline, anchor, keys, params, counter)
    if params.object_markers and rec.object_markers is not None and rec.object_markers.shape[1] >= 3:
        fp = _with_markers(rec, X, timeline, anchor, keys, fp, params, counter, notes)
    estimates = _grasp_estimates(rec, timeline, wrist, anchor, anchor_grasp_cfg, keys, fp, offsets)
    extra = _extra(counter, fp, anchor, keys, intermediates, relays, n_filled_masked, notes)
    meta = {
        "estimator": "svd",
        "object_frame": "world frame at the first held frame",
        "params": dataclasses.asdict(params),
        "uses_filled_samples": bool(params.use_filled),
    }
    return ObjectModel(
        method="svd", frames=fp.frames, t=rec.t[fp.frames], world_T_object=fp.poses, covariance=None,
        grasps=tuple(estimates),
        solver=SolverReport(iterations=0, final_error=0.5 * fp.sq_sum, seconds=time.perf_counter() - t_start,
                            converged=True, extra=extra),
        meta=meta,
    )


def _with_markers(rec: Recording, X, timeline: Timeline, anchor: _Key, keys: list[_Key], fp: "_FramePoses",
                  params: SVDParams, counter: _Counter, notes: list[str]) -> "_FramePoses":
    """The frame poses with the object markers' LS fits where a frame shows three of them, the key states' poses
    from those fits at their reference frames (:mod:`._svd_markers`)."""
    ref = marker_reference(rec, fp.frames, fp.poses, params.collinear_tol, params.min_spread)
    if ref is None:
        notes.append("the object markers never show three (not in a row) in one held frame: not used")
        return fp
    T, ok = marker_poses(rec, fp.frames, ref[0], params.collinear_tol, params.min_spread)
    counter.fits += int(ok.size)
    s0 = int(fp.frames[0])
    for key in keys:
        if ok[key.ref - s0]:
            key.world_T_object = T[key.ref - s0]
    out = _frame_poses(X, timeline, anchor, keys, params, counter)
    poses = np.where(ok[:, None, None], T, out.poses)
    poses[0] = np.eye(4)
    notes.append(f"object markers: {int(ok.sum())} of {ok.size} held frames fitted on them (reference frame "
                 f"{s0 + ref[1]})")
    return dataclasses.replace(out, poses=poses, valid=out.valid | ok, carried=np.flatnonzero(~(out.valid | ok)))


def _extra(counter: _Counter, fp: "_FramePoses", anchor: _Key, keys: list[_Key], intermediates, relays,
           n_filled_masked: int, notes: list[str]) -> SVDExtra:
    """The solver report's ``extra`` (:class:`SVDExtra`)."""
    return SVDExtra(
        fits=counter.fits,
        final_error_is="0.5 * sum of squared per-frame LS fit residuals in m^2 (unweighted)",
        carried_frames=int(fp.carried.size),
        frames_fitted_to_following_key=fp.n_following,
        carried_ranges=_ranges(fp.frames[fp.carried])[:50],
        anchor_frame=anchor.ref,
        key_frames=[k.ref for k in keys],
        key_reference_frames=[{HANDS[h]: int(r) for h, r in k.refs.items()} for k in keys],
        key_configurations=[{HANDS[h]: list(map(int, f)) for h, f in k.frames.items()} for k in keys],
        intermediate_frames=intermediates,
        relayed_transitions=relays,
        filled_samples_ignored=n_filled_masked,
        notes=notes,
    )


def _tracks(rec: Recording, filled, params: SVDParams):
    """``(X [T, 2, 8, 3], wrist [T, 2, 3], filled samples masked)``: the hand configurations (eq. 3, rigid
    diodes, m, world) and the wrist diode, NaN where unseen (and where filled, unless ``params.use_filled``)."""
    X = np.array(rec.diodes[:, :, list(RIGID_ROLES)], dtype=np.float64)
    wrist = np.array(rec.diodes[:, :, WRIST], dtype=np.float64)
    n_filled_masked = 0
    if filled is not None and not params.use_filled:
        fr = filled[:, :, list(RIGID_ROLES)]
        n_filled_masked = int(fr.sum())
        X[fr] = np.nan
        wrist[filled[:, :, WRIST]] = np.nan
    return X, wrist, n_filled_masked


def _anchor(rec: Recording, X, timeline: Timeline, params: SVDParams, counter: _Counter, notes: list[str]):
    """The chain's start (step 3 of the module docstring): grasp 0's hand at the first fittable frame from the
    first held frame, the object frame there (``world_T_object = I``). A single grasp also gets its configuration
    averaged over the whole grasp onto the anchor (eq. 8); otherwise that is None."""
    grasps, overlaps = timeline.grasps, timeline.overlaps
    g0 = grasps[0]
    s0 = g0.start
    first_window = np.arange(s0, overlaps[0].start if overlaps else g0.end)
    if first_window.size == 0:
        first_window = np.arange(s0, g0.end)
    okw = _self_ok(X[first_window, g0.hand], params, counter)
    if not okw.any():
        raise EstimationError(
            f"{_grasp_desc(rec, g0)}: its hand never shows three non-collinear rigid diodes before the first "
            "two-hand state, so the object frame (the world frame at the first held frame) cannot be tied to it; "
            "check the tracking of this glove or the start of the grasp"
        )
    a0 = int(first_window[np.flatnonzero(okw)[0]])
    if a0 != s0:
        notes.append(f"anchor at frame {a0}, {a0 - s0} frames after the first held frame {s0}: the object is taken "
                     "as still before it")
    anchor = _Key("anchor", a0, {g0.hand: X[a0, g0.hand].copy()}, {g0.hand: [a0]}, np.eye(4))
    if overlaps:
        return anchor, None
    return anchor, _average_configuration(X, g0.hand, np.arange(g0.start, g0.end), a0, params.k, params, counter)


def _key_state(rec: Recording, X, timeline: Timeline, i: int, params: SVDParams, counter: _Counter,
               notes: list[str]) -> _Key:
    """Eq. 8 in two-hand state ``i``: both hands' k best-seen configurations averaged onto one reference frame
    common to both (or, when no frame shows both, onto a reference of each, :func:`_split_references`)."""
    o = timeline.overlaps[i]
    ha, hb = timeline.grasps[i].hand, timeline.grasps[i + 1].hand
    window = np.arange(o.start, o.end)
    ref = _choose_ref(X, (ha, hb), window, params, counter)
    if ref is None:
        return _split_references(rec, X, timeline, i, params, counter, notes)
    configs, frames, refs = {}, {}, {}
    for h in (ha, hb):
        refs[h] = ref
        configs[h], frames[h] = _average_configuration(X, h, window, ref, params.k, params, counter)
    return _Key(f"two-hand state {i}", ref, configs, frames, refs=refs)


def _split_references(rec: Recording, X, timeline: Timeline, i: int, params: SVDParams, counter: _Counter,
                      notes: list[str]) -> _Key:
    """Eq. 8 when no frame of two-hand state ``i`` shows both hands fittably: each hand gets its own reference (in
    the state if it can, else in the rest of its grasp), the two as close in time as possible, and the object is
    taken as still between them (what the paper's separate averaging assumes everywhere)."""
    o = timeline.overlaps[i]
    ha, hb = timeline.grasps[i].hand, timeline.grasps[i + 1].hand
    window = np.arange(o.start, o.end)
    cands, windows = {}, {}
    for h, g in ((ha, timeline.grasps[i]), (hb, timeline.grasps[i + 1])):
        okw = _self_ok(X[window, h], params, counter)
        if okw.any():
            cands[h], windows[h] = window[okw], window
            continue
        gframes = np.arange(g.start, g.end)
        okg = _self_ok(X[gframes, h], params, counter)
        if not okg.any():
            raise EstimationError(
                f"two-hand state {i} (frames {o.start}..{o.end - 1}, t={rec.t[o.start]:.3f}.."
                f"{rec.t[o.end - 1]:.3f} s): the {HANDS[h]} hand of {_grasp_desc(rec, g)} never shows three "
                "non-collinear rigid diodes in the whole grasp, so its key configuration (eq. 8) cannot be "
                "formed; the SVD method cannot chain through this handover (try the graph method)"
            )
        cands[h], windows[h] = gframes[okg], gframes
    refs = dict(zip((ha, hb), _closest_pair(cands[ha], cands[hb])))
    configs, frames = {}, {}
    for h in (ha, hb):
        w = windows[h]
        if w is not window:  # outside the state: average near the reference only
            w = w[np.abs(w - refs[h]) <= max(1, o.end - o.start)]
        configs[h], frames[h] = _average_configuration(X, h, w, refs[h], params.k, params, counter)
    notes.append(
        f"two-hand state {i} (frames {o.start}..{o.end - 1}): no frame shows both hands with three diodes; "
        f"references {refs[ha]} ({HANDS[ha]}) and {refs[hb]} ({HANDS[hb]}), the object taken as still between them"
    )
    still = abs(float(rec.t[refs[hb]] - rec.t[refs[ha]]))
    if still > STILL_WARN_S:
        warnings.warn(
            f"{source_of(rec)}: two-hand state {i} (t={rec.t[o.start]:.3f}..{rec.t[o.end - 1]:.3f} s): no frame "
            f"shows three diodes of both hands, so the baseline takes the object as still for {still:.3f} s "
            f"(frames {min(refs[ha], refs[hb])}..{max(refs[ha], refs[hb])}); the poses after it carry whatever "
            "the object turned meanwhile", SVDWarning, stacklevel=5)
    return _Key(f"two-hand state {i}", refs[ha], configs, frames, refs=refs)


def _chain(rec: Recording, X, timeline: Timeline, anchor: _Key, keys: list[_Key], params: SVDParams,
           counter: _Counter, notes: list[str]):
    """Chaining (eqs. 6-7): ``world_T_object(r_i) = T_i · world_T_object(r_{i-1})`` with each ``T_i`` the motion
    of grasp ``i``'s hand between consecutive key states, from intermediate configurations (eq. 9), the direct
    fit (eq. 4), or (``params.relay``) the hand tracked frame to frame. Sets each key's ``world_T_object``;
    returns the intermediate frames used per transition and the relayed transitions."""
    grasps, overlaps = timeline.grasps, timeline.overlaps
    intermediates: list[list[int]] = []
    relays: list[dict] = []
    prev = anchor
    for i, key in enumerate(keys):
        g = grasps[i]
        h = g.hand
        src_cfg, dst_cfg = prev.configs[h], key.configs[h]
        src_ref, dst_ref = prev.refs[h], key.refs[h]
        lo = (src_ref + 1) if i == 0 else overlaps[i - 1].end
        window = np.arange(max(lo, src_ref + 1), min(overlaps[i].start, dst_ref))
        if window.size == 0:  # no one-hand period: any frame strictly between the two references
            window = np.arange(src_ref + 1, dst_ref)
        T, used = _transition(X, h, src_cfg, dst_cfg, window, params.m, params, counter, np.nanmean(src_cfg, axis=0))
        if T is None and params.relay:
            T, n_fit, n_carried = _relay(X, h, src_cfg, src_ref, dst_cfg, dst_ref, params, counter)
            relays.append({"transition": i, "grasp": g.index, "frames_fitted": n_fit, "frames_carried": n_carried})
            notes.append(
                f"{_grasp_desc(rec, g)}: no intermediate configuration bridges {prev.name} (frame {src_ref}) and "
                f"{key.name} (frame {dst_ref}); the hand was tracked frame to frame ({n_fit} fits), the object taken "
                f"as still across {n_carried} frames where it showed fewer than three common diodes"
            )
        if T is None:
            common = int(np.sum(np.isfinite(src_cfg[:, 0]) & np.isfinite(dst_cfg[:, 0])))
            raise EstimationError(
                f"{_grasp_desc(rec, g)}: its key configurations at {prev.name} (frame {src_ref}) and {key.name} "
                f"(frame {dst_ref}) share {common} visible rigid diodes (need 3, not collinear) and no intermediate "
                "configuration between them can be fitted to both; the transformation T_i (eqs. 4, 9) cannot be "
                "computed (SVDParams.relay=False). Try the graph method, or condition the recording"
            )
        key.world_T_object = T @ prev.world_T_object
        intermediates.append(used)
        prev = key
    return intermediates, relays


@dataclasses.dataclass(frozen=True)
class _FramePoses:
    """A pose for every held frame (step 5 of the module docstring)."""

    frames: np.ndarray       # [N] recording frames
    poses: np.ndarray        # [N, 4, 4] world_T_object
    valid: np.ndarray        # [N] bool: fitted (not carried)
    carried: np.ndarray      # local indices of the frames that carry the last pose
    sq_sum: float            # sum of squared fit residuals [m²]
    n_following: int         # frames fitted onto the following key instead


def _frame_poses(X, timeline: Timeline, anchor: _Key, keys: list[_Key], params: SVDParams,
                 counter: _Counter) -> _FramePoses:
    """Every held frame's pose: the LS fit (eq. 4) of the holding hand onto its key configuration, composed with
    that key's chained pose (or the following key's where the preceding one shares too few diodes); frames
    without a fit carry the last pose (the gauge before the first)."""
    grasps, overlaps = timeline.grasps, timeline.overlaps
    s0, end = grasps[0].start, grasps[-1].end
    frames = np.arange(s0, end)
    N = frames.size
    poses = np.tile(np.eye(4), (N, 1, 1))
    valid = np.zeros(N, bool)
    sq_sum = 0.0
    n_following = 0
    bounds = [s0] + [o.start for o in overlaps] + [end]
    seg_keys = [anchor] + keys
    for j in range(len(seg_keys)):
        lo, hi = bounds[j], bounds[j + 1]
        if hi <= lo:
            continue
        h = grasps[j].hand
        idx = np.arange(lo, hi) - s0
        todo = np.ones(hi - lo, bool)
        for c, key in enumerate([seg_keys[j]] + ([keys[j]] if j < len(keys) else [])):
            if not todo.any():
                break
            cfg = key.configs[h]
            rows = np.flatnonzero(todo)
            M, status = _fit(cfg[None], X[lo + rows, h], params, counter)
            ok = status == FIT_OK
            poses[idx[rows[ok]]] = M[ok] @ key.world_T_object
            valid[idx[rows[ok]]] = True
            todo[rows[ok]] = False
            if c > 0:
                n_following += int(ok.sum())
            r = transform_points(M[ok], np.broadcast_to(cfg, (int(ok.sum()),) + cfg.shape)) - X[lo + rows[ok], h]
            sq_sum += float(np.nansum(r * r))
    carried = np.flatnonzero(~valid)
    if carried.size:
        last = np.maximum.accumulate(np.where(valid, np.arange(N), -1))
        has = last >= 0
        poses[has & ~valid] = poses[last[has & ~valid]]
        poses[~has] = np.eye(4)
    poses[0] = np.eye(4)  # the gauge: the object frame is the world frame at the first held frame
    return _FramePoses(frames, poses, valid, carried, sq_sum, n_following)


def _grasp_estimates(rec: Recording, timeline: Timeline, wrist, anchor: _Key, anchor_grasp_cfg, keys: list[_Key],
                     fp: _FramePoses, offsets) -> list[GraspEstimate]:
    """Each grasp's configuration in the object frame, its atom and contact points (eq. 5, Section III-B.3): the
    configuration averaged in the grasp's closing two-hand state (the last grasp: its opening one) brought back by
    that key's pose; the wrist row is the wrist's mean over the grasp in the object frame."""
    s0 = timeline.grasps[0].start
    inv_poses = inverse_pose(fp.poses)
    estimates = []
    for gi, g in enumerate(timeline.grasps):
        if not keys:
            cfg, _ = anchor_grasp_cfg
            W = anchor.world_T_object
        else:
            key = keys[gi] if gi < len(keys) else keys[-1]
            cfg, W = key.configs[g.hand], key.world_T_object
        if W is None:
            raise EstimationError(f"{_grasp_desc(rec, g)}: its key state was never chained (an internal error)")
        diodes_object = np.full((len(DIODE_ROLES), 3), np.nan)
        diodes_object[list(RIGID_ROLES)] = transform_points(inverse_pose(W), cfg)
        gframes = np.arange(g.start, g.end)
        wv = wrist[gframes, g.hand]
        sel = np.isfinite(wv[:, 0]) & fp.valid[gframes - s0]
        if sel.any():
            diodes_object[WRIST] = wrist_in_object(inv_poses[gframes[sel] - s0], wv[sel])
        estimates.append(grasp_estimate(rec, gi, g, diodes_object, offsets[g.hand]))
    return estimates


def _ranges(idx: np.ndarray) -> list[list[int]]:
    """Sorted frame indices as half-open ``[start, end)`` runs."""
    m = np.zeros(int(idx[-1]) + 2 if idx.size else 0, bool)
    m[idx] = True
    return [[int(a), int(b)] for a, b in zip(*runs(m))]
