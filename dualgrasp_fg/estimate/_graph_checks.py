"""The graph estimator's checks of what the data can constrain: frames in which a hand fixes the object's
rotation (:func:`pinned_frames`), weak handovers (:func:`weak_handovers`) and the policy for them
(``GraphParams.handover.on_weak_handover``), and the warnings about stretches only the motion prior carries.

Frame arrays are over the recording (``[T]``, ``[T, 2]``) unless said to be over the held frames of a problem.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._arrays import runs
from .._fit_fast import trace_and_minors
from ..errors import EstimationError
from ..layout import RIGID_ROLES
from ..recording import Recording
from ..timeline import Timeline, overlaps_of
from ._common import source_of
from ._graph_markers import pinned_by_markers
from ._graph_params import GraphParams
from ._graph_problem import held_diodes

__all__ = ["pinned_frames", "weak_handovers", "weak_handover_policy", "HandoverDecision", "bridge_warnings",
           "row_warnings"]


def _best_count(prob) -> np.ndarray:
    """``[N]`` the most sightings any holding hand has in each held frame."""
    best = np.zeros(prob.N, dtype=np.int64)
    np.maximum.at(best, prob.fg_i, np.diff(prob.fg_start))
    return best


def _long_stretches(rec, prob, params, weak: np.ndarray) -> list[str]:
    """``"<src>: held frames a..b (t=.. s, d s)"`` of each run of ``weak`` frames longer than ``max_bridge``."""
    src = source_of(rec)
    out = []
    for a, b in zip(*runs(weak)):
        dur = prob.t[b - 1] - prob.t[a] if b - 1 > a else 0.0
        if dur > params.handover.max_bridge:
            out.append(f"{src}: held frames {prob.f0 + a}..{prob.f0 + b - 1} (t={prob.t[a]:.3f}..{prob.t[b - 1]:.3f} s, "
                       f"{dur:.2f} s)")
    return out


def bridge_warnings(rec, prob, params) -> list[str]:
    """Periods in which no holding hand shows three diodes (the motion prior alone carries the pose)."""
    return [f"{where} show fewer than three diodes of any holding hand; the motion prior alone carries the object "
            "pose there (its covariance, a linearisation, says how well while the stretch is short and can "
            "understate a long one)" for where in _long_stretches(rec, prob, params, _best_count(prob) < 3)]


def _spread2(n, s, S):
    """RMS spread ``[m]`` along the second principal axis of point sets given by count ``n``, sum ``s`` and
    sum of outer products ``S`` (NaN where fewer than three points)."""
    C = _covariances(n, s, S)
    ev = np.linalg.eigvalsh(C)                                    # ascending: ev[:, 1] is the middle one
    return np.where(n >= 3, np.sqrt(np.maximum(ev[:, 1], 0.0)), np.nan)


def _covariances(n, s, S):
    """``[n, 3, 3]`` covariances of point sets given by count ``n``, sum ``s`` and sum of outer products ``S``."""
    nn = np.maximum(n, 1)[:, None]
    m = s / nn
    return S / nn[..., None] - m[:, :, None] * m[:, None, :]


def _spread_at_least(n, s, S, min_spread: float) -> np.ndarray:
    """``_spread2(n, s, S) >= min_spread`` ``[n]`` bool without an eigenvalue call where the answer is certain:
    the trace ``t`` and the sum ``c`` of the principal 2 x 2 minors of the covariance bound its middle eigenvalue,
    ``c / (3 t) <= lambda <= 3 c / t``; the sets whose bounds straddle ``min_spread^2`` (by a margin far beyond
    their rounding) are decided by :func:`_spread2` itself, so the answers are its own."""
    t, c = trace_and_minors(_covariances(n, s, S))
    thr = min_spread**2
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = c / (3 * t), 3 * c / t
    yes = lo > thr * (1 + 1e-6)
    no = hi < thr * (1 - 1e-6)
    out = yes & (n >= 3)
    unsure = np.flatnonzero(~(yes | no) & (n >= 3))
    if unsure.size:
        out[unsure] = _spread2(n[unsure], s[unsure], S[unsure]) >= min_spread
    return out


def pinned_frames(rec: Recording, timeline: Timeline, filled=None, min_spread: float = 5e-3) -> np.ndarray:
    """``[T]`` bool: frames in which some holding hand shows rigid diodes that fix the object's rotation.

    A hand fixes it in a frame when at least three of its visible rigid diodes are *anchored* and spread more
    than ``min_spread`` (RMS, metres) across the line that fits them best: four nails of a precision grasp lie
    nearly in a row, and about that row the millimetre errors of the mocap then leave the rotation open (the
    SVD baseline's ``min_spread``, 5 mm, for the same reason). A diode is anchored in a grasp when some frame
    shows it together with three or more other diodes of that grasp spread more than ``min_spread``: a diode
    seen only beside a row (a thumb that appears once the back of the hand has gone out of view) has no place
    in the grasp but the one those same frames give it, so it cannot fix their rotation.
    """
    return np.asarray(_pinned_by_hand(rec, timeline, filled, min_spread).any(axis=1))


def _pinned_by_hand(rec: Recording, timeline: Timeline, filled, min_spread: float) -> np.ndarray:
    """``[T, 2]`` bool: :func:`pinned_frames` for each hand during its grasps."""
    Z = held_diodes(rec, filled)
    out = np.zeros((rec.n_frames, 2), dtype=bool)
    rig = list(RIGID_ROLES)
    for g in timeline.grasps:
        X = Z[g.start:g.end, g.hand][:, rig]                      # [n, 8, 3]
        vis = np.isfinite(X[..., 0])
        if not vis.any():
            continue
        X = np.where(vis[..., None], X - np.nanmean(X[vis], axis=0), 0.0)  # centred: no cancellation
        n = vis.sum(axis=1)
        s = X.sum(axis=1)
        S = np.einsum("nki,nkj->nij", X, X)
        anchored = np.zeros(len(rig), dtype=bool)
        # anchoring asks whether such a frame exists: every k-th frame of a long grasp is enough (about 500)
        k = max(1, len(n) // 500)
        for d in range(len(rig)):
            sel = vis[::k, d] & (n[::k] >= 4)
            if sel.any():
                x = X[::k][sel, d]
                anchored[d] = bool(np.any(_spread_at_least(n[::k][sel] - 1, s[::k][sel] - x,
                                                            S[::k][sel] - x[:, :, None] * x[:, None, :], min_spread)))
        va = vis & anchored[None, :]
        Xa = np.where(va[..., None], X, 0.0)
        out[g.start:g.end, g.hand] |= _spread_at_least(va.sum(axis=1), Xa.sum(axis=1),
                                                        np.einsum("nki,nkj->nij", Xa, Xa), min_spread)
    return out


def row_warnings(rec, timeline, prob, params, filled, pinned=None) -> list[str]:
    """Stretches in which the holding hands show three diodes or more but none fixes the rotation
    (:func:`pinned_frames`), longer than ``max_bridge``."""
    if pinned is None:
        pinned = pinned_frames(rec, timeline, filled, params.handover.min_spread)
    weak = (_best_count(prob) >= 3) & ~pinned[prob.f0:prob.f0 + prob.N]
    return [f"{where}: the diodes the holding hands show there lie nearly in a row (less than "
            f"{1e3 * params.handover.min_spread:g} mm across it, counting only diodes whose place in their grasp other frames "
            "fix), so only the motion prior holds the rotation about that row; errors of tens of degrees can follow, "
            "and the covariance does not show them" for where in _long_stretches(rec, prob, params, weak)]


def weak_handovers(rec: Recording, timeline: Timeline, filled=None, min_spread: float = 5e-3, *,
                   _pinned=None) -> list[dict]:
    """The handovers of ``timeline`` in which no frame shows both hands fixing the object's rotation: three
    rigid diodes or more of each, spread more than ``min_spread`` across the line that fits them best and
    placed in their grasp by other frames too (:func:`pinned_frames`).

    In such a handover only the motion prior ties the new grasp's diode set to the object frame, across the
    ``gap_s`` seconds between the nearest pair of frames, one in which the old hand is seen with three diodes
    and one in which the new hand is (either may come first; the SVD baseline takes the object as still there).
    The two-hand states are taken from consecutive grasps (the overlap of grasp ``i`` and ``i + 1``), whatever
    ``timeline.overlaps`` holds. Returns one dict per weak
    handover: ``overlap`` (its index), ``first``, ``second`` (grasp indices), ``t`` (the two-hand state's
    start and end times), ``gap_s`` and ``gap_t`` (the bridged stretch), ``old_shows`` and ``new_shows`` (the
    most rigid diodes each hand shows in one frame of the two-hand state), and ``message``. ``filled``
    samples (``[T, 2, 9]``, from conditioning) are not sightings.
    """
    seen = _rigid_seen(rec, filled)
    pin = _pinned_by_hand(rec, timeline, filled, min_spread) if _pinned is None else _pinned
    t = rec.t
    src = source_of(rec)
    out = []
    for o in overlaps_of(timeline.grasps):
        ga, gb = timeline.grasps[o.first], timeline.grasps[o.second]
        both = pin[o.start:o.end, ga.hand] & pin[o.start:o.end, gb.hand]
        if both.any():
            continue
        old_ok = ga.start + np.flatnonzero(pin[ga.start:ga.end, ga.hand])
        new_ok = gb.start + np.flatnonzero(pin[gb.start:gb.end, gb.hand])
        old_shows = int(seen[o.start:o.end, ga.hand].max(initial=0))
        new_shows = int(seen[o.start:o.end, gb.hand].max(initial=0))
        if old_ok.size == 0 or new_ok.size == 0:
            k, g = (o.first, ga) if old_ok.size == 0 else (o.second, gb)
            if not np.any(seen[g.start:g.end, g.hand] >= 3):
                continue  # never three diodes at all: an error of its own (_check_diode_counts)
            msg = (f"{src}: weak handover from grasp {o.first} ({ga.hand_name} hand) to grasp {o.second} "
                   f"({gb.hand_name} hand), t={t[o.start]:.3f}..{t[o.end - 1]:.3f} s: grasp {k}'s {g.hand_name} hand "
                   f"never shows three rigid diodes that fix the rotation in its whole grasp (t={t[g.start]:.3f}.."
                   f"{t[g.end - 1]:.3f} s: fewer than three, or nearly in a row), so only the motion prior carries "
                   "the object frame through it")
            out.append(dict(overlap=o.index, first=o.first, second=o.second, t=(float(t[o.start]), float(t[o.end - 1])),
                            gap_s=float("inf"), gap_t=(float(t[g.start]), float(t[g.end - 1])), old_shows=old_shows,
                            new_shows=new_shows, message=msg, never=k))
            continue
        j = np.searchsorted(old_ok, new_ok)
        lo = old_ok[np.clip(j - 1, 0, old_ok.size - 1)]
        hi = old_ok[np.clip(j, 0, old_ok.size - 1)]
        near = np.where(np.abs(t[new_ok] - t[lo]) <= np.abs(t[new_ok] - t[hi]), lo, hi)
        gaps = np.abs(t[new_ok] - t[near])
        k = int(np.argmin(gaps))
        fa, fb = int(near[k]), int(new_ok[k])
        t0, t1 = sorted((float(t[fa]), float(t[fb])))
        msg = (f"{src}: weak handover from grasp {o.first} ({ga.hand_name} hand) to grasp {o.second} "
               f"({gb.hand_name} hand), t={t[o.start]:.3f}..{t[o.end - 1]:.3f} s: no frame shows three rigid diodes "
               f"of both hands that fix the rotation (at most {old_shows} of the {ga.hand_name} and {new_shows} of the "
               f"{gb.hand_name} hand in one frame of the two-hand state; fewer than three, or nearly in a row), so "
               f"only the motion prior ties grasp {o.second}'s diode set to the object frame, across "
               f"{t1 - t0:.3f} s (t={t0:.3f}..{t1:.3f} s)")
        out.append(dict(overlap=o.index, first=o.first, second=o.second, t=(float(t[o.start]), float(t[o.end - 1])),
                        gap_s=t1 - t0, gap_t=(t0, t1), old_shows=old_shows, new_shows=new_shows, message=msg,
                        never=None))
    return out


def _rigid_seen(rec: Recording, filled) -> np.ndarray:
    """``[T, 2]`` rigid diodes of each hand seen in each frame (filled samples are not sightings)."""
    Z = held_diodes(rec, filled)
    return np.isfinite(Z[..., 0])[:, :, list(RIGID_ROLES)].sum(axis=2)


def _sub_timeline(timeline: Timeline, a: int, b: int, note: str, pinned: np.ndarray, cut_before: bool,
                  cut_after: bool) -> Timeline:
    """Grasps ``a..b-1`` of ``timeline`` (renumbered from 0) with their overlaps; the others go to ``dropped``.

    At a weak handover the run ends (``cut_after``) with the last frame in which its last grasp's hand fixes the
    rotation (``pinned`` ``[T, 2]``), and begins (``cut_before``) with the first frame in which its first grasp's
    hand does: the frames beyond them only the motion prior would carry."""
    grasps = list(timeline.grasps[a:b])
    if cut_before:
        g = grasps[0]
        ok = np.flatnonzero(pinned[g.start:g.end, g.hand])
        grasps[0] = dataclasses.replace(g, start=g.start + int(ok[0]))
    if cut_after:
        g = grasps[-1]
        ok = np.flatnonzero(pinned[g.start:g.end, g.hand])
        grasps[-1] = dataclasses.replace(g, end=g.start + int(ok[-1]) + 1)
    renumbered = tuple(dataclasses.replace(g, index=i) for i, g in enumerate(grasps))
    overlaps = overlaps_of(renumbered)
    held = np.zeros_like(np.asarray(timeline.held))
    held[renumbered[0].start:max(g.end for g in renumbered)] = True
    left = [dataclasses.replace(g, index=-1) for k, g in enumerate(timeline.grasps) if not a <= k < b]
    dropped = tuple(sorted((*timeline.dropped, *left), key=lambda g: (g.start, g.hand)))
    return dataclasses.replace(timeline, grasps=renumbered, overlaps=overlaps, held=held,
                               problems=(*timeline.problems, note), dropped=dropped)


@dataclasses.dataclass(frozen=True)
class HandoverDecision:
    """What :func:`weak_handover_policy` decided.

    Attributes
    ----------
    timeline : Timeline
        The timeline to solve (cut to the longest soundly linked run with ``on_weak_handover="longest"``).
    warnings : tuple of str
        The weak handovers bridged or cut, for :class:`~dualgrasp_fg.estimate.graph.GraphWarning`.
    solved_as : (list of int, str) or None
        With a cut timeline: the original indices of the grasps kept and the note that says so.
    pinned : (T, 2) bool or None
        Frames each hand fixes the rotation in (:func:`pinned_frames`; None when the timeline was cut).
    """

    timeline: Timeline
    warnings: tuple[str, ...] = ()
    solved_as: tuple[list[int], str] | None = None
    pinned: np.ndarray | None = None


def weak_handover_policy(rec: Recording, timeline: Timeline, params: GraphParams, filled) -> HandoverDecision:
    """Apply ``params.handover.on_weak_handover`` to the weak handovers (:func:`weak_handovers`): bridge those
    within ``max_handover_gap`` with a warning; beyond it raise, bridge anyway, or keep the longest soundly linked
    run of grasps. Where the solve uses object markers and every grasp's hand fixes the object in some frame in
    which the markers do too, no handover is weak (the markers tie each grasp to the object frame), and the
    markers' frames count as pinned for the row warnings."""
    pin = _pinned_by_hand(rec, timeline, filled, params.handover.min_spread)
    mpin = pinned_by_markers(rec, params)
    if mpin is not None and all(np.any(pin[g.start:g.end, g.hand] & mpin[g.start:g.end]) for g in timeline.grasps):
        # every grasp's hand fixes the object together with the object markers in some frame: each diode set is
        # tied to the object frame by the markers directly, whatever the handovers show
        return HandoverDecision(timeline, (), None, pin | mpin[:, None])
    weak = weak_handovers(rec, timeline, filled, params.handover.min_spread, _pinned=pin)
    limit = params.handover.max_handover_gap
    bad = [w for w in weak if w["gap_s"] > limit]
    notes = [w["message"] + f"; the motion prior bridges it (within max_handover_gap={limit:g} s)"
             for w in weak if w["gap_s"] <= limit]
    if not bad:
        return HandoverDecision(timeline, tuple(notes), None, pin)
    risk = ("across that long a gap the prior lets the object turn tens of degrees at almost no cost, and the "
            "linearised covariance does not show it")
    if params.handover.on_weak_handover == "bridge":
        return HandoverDecision(timeline, (*notes, *(w["message"] + "; bridged by the motion prior as asked "
                                                     f"(on_weak_handover='bridge'): {risk}" for w in bad)), None, pin)
    if params.handover.on_weak_handover == "error":
        w = bad[0]
        more = f" ({len(bad) - 1} more weak handover(s) after it)" if len(bad) > 1 else ""
        longer = "" if w["never"] is not None else f", longer than GraphParams.handover.max_handover_gap={limit:g} s"
        raise EstimationError(
            w["message"] + f"{longer}; {risk}{more}. Keep the longest soundly linked run of grasps with "
            "GraphParams(handover=HandoverParams(on_weak_handover='longest')) (command line: --weak-handover "
            "longest), bridge it anyway with on_weak_handover='bridge', or record that handover again with both "
            "hands in view for a moment")
    return _longest_sound_run(rec, timeline, weak, bad, pin, limit)


def _longest_sound_run(rec: Recording, timeline: Timeline, weak: list[dict], bad: list[dict], pin: np.ndarray,
                       limit: float) -> HandoverDecision:
    """``on_weak_handover="longest"``: the longest run of grasps linked by sound handovers (a grasp that never
    fixes the rotation is in none), cut where the hand at its ends stops fixing it."""
    gs = timeline.grasps
    never = {w["never"] for w in bad if w["never"] is not None}
    cuts = sorted(w["second"] for w in bad)
    bounds = [0, *cuts, len(gs)]
    runs = [(bounds[i], bounds[i + 1]) for i in range(len(bounds) - 1)]
    runs = [(a, b) for a, b in runs if not any(k in never for k in range(a, b))]
    if not runs:
        raise EstimationError(bad[0]["message"] + "; no run of grasps is soundly linked (on_weak_handover='longest')")
    t = rec.t
    a, b = max(runs, key=lambda r: (r[1] - r[0], t[gs[r[1] - 1].end - 1] - t[gs[r[0]].start]))
    sub = _sub_timeline(timeline, a, b, "", pin, cut_before=a > 0, cut_after=b < len(gs))
    s0, s1 = sub.grasps[0].start, sub.grasps[-1].end
    note = (f"{source_of(rec)}: timeline grasps {a}..{b - 1}, from t={t[s0]:.3f} to t={t[s1 - 1]:.3f} s (frames "
            f"{s0}..{s1 - 1}), are solved as the model's grasps 0..{b - a - 1}: the longest run linked by sound "
            "handovers, cut where the hand at its ends stops showing three diodes (on_weak_handover='longest'); "
            f"timeline grasps {', '.join(str(k) for k in range(len(gs)) if not a <= k < b)} are left out")
    sub = dataclasses.replace(sub, problems=(*timeline.problems, note))
    kept = [w for w in weak if a <= w["first"] and w["second"] < b]
    notes = [w["message"] + f"; the motion prior bridges it (within max_handover_gap={limit:g} s)" for w in kept]
    return HandoverDecision(sub, (*(w["message"] for w in bad), note, *notes), (list(range(a, b)), note), None)
