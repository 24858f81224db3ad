"""The grasp timeline (eqs. 1–2): which hand holds the object when.

Types shared by every estimator:

- :class:`HandGrasp` — one G^One state: a period in which one hand grasps the object (assumption A5:
  its thumb and at least three other fingers touch), with its frame range and fingers.
- :class:`TwoHandState` — one G^Two state, ``G_i^Two = G_i^One ∧ G_{i+1}^One``: the overlap of consecutive
  grasps of different hands (a handover).
- :class:`Timeline` — the ordered grasps and overlaps, the held frames, and what the data did not allow
  (``problems``).

Frame ranges are half-open ``[start, end)`` indices into the recording. The per-finger contacts the timeline is
built from come from the FSR channels (:mod:`dualgrasp_fg.timeline_fsr`, re-exported here), a grasps file
(:mod:`~dualgrasp_fg.timeline_file`) or the diodes alone (:mod:`~dualgrasp_fg.timeline_kinematic`).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from ._arrays import runs
from ._fsr_state import no_contact_cause
from .errors import EvaluationError, TimelineError
from .layout import FINGERS, HANDS
from .timeline_fsr import (
    ContactParams,
    ContactThresholds,
    _close_gaps,
    _frames,
    _non_negative,
    contact_thresholds,
    detect_contacts,
)

__all__ = [
    "HandGrasp", "TwoHandState", "overlaps_of", "Timeline", "timeline_from_truth",
    "ContactParams", "ContactThresholds", "contact_thresholds", "detect_contacts",
    "TimelineParams", "build_timeline",
    "contact_f1", "GraspMatch", "match_grasps", "grasp_boundary_error_s",
]


@dataclasses.dataclass(frozen=True)
class HandGrasp:
    """One G^One state. ``fingers``: fingers in contact for most of the grasp (the atom, eq. 5); ``confidence``:
    in [0, 1] where the source grades its grasps (the kinematic timeline), else None (FSR, file, truth)."""

    index: int
    hand: int
    start: int
    end: int
    fingers: tuple[str, ...]
    confidence: float | None = None

    @property
    def hand_name(self) -> str:
        return HANDS[self.hand]

    @property
    def frames(self) -> range:
        return range(self.start, self.end)

    @property
    def finger_mask(self) -> np.ndarray:
        return np.array([f in self.fingers for f in FINGERS])


@dataclasses.dataclass(frozen=True)
class TwoHandState:
    """One G^Two state: the overlap ``[start, end)`` of grasps ``first`` and ``second = first + 1``."""

    index: int
    first: int
    second: int
    start: int
    end: int


def overlaps_of(grasps) -> tuple[TwoHandState, ...]:
    """The two-hand states of consecutive grasps: grasp ``i``'s overlap ``[start, end)`` with grasp ``i + 1``."""
    return tuple(TwoHandState(i, i, i + 1, grasps[i + 1].start, min(grasps[i].end, grasps[i + 1].end))
                 for i in range(len(grasps) - 1))


@dataclasses.dataclass(frozen=True)
class Timeline:
    """The exploration as a sequence of overlapping grasp states (Fig. 3).

    - ``grasps``: the G^One states in time order; ``overlaps[i]`` is the G^Two state between
      ``grasps[i]`` and ``grasps[i+1]``.
    - ``contacts`` ``[T, 2, 5]`` bool: per-finger contact states the timeline was built from.
    - ``held`` ``[T]`` bool: frames in which at least one hand grasps the object (from the first grasp's
      start to the last grasp's end, as one unbroken period).
    - ``times`` ``[T]``: the recording's timestamps (for messages).
    - ``problems``: human-readable notes of what was dropped or could not be used.
    - ``dropped``: hand grasps that were detected but are not in ``grasps`` (too short, a same-hand regrasp
      the chain cannot link, the far side of a chain break kept with ``on_break="longest"``); their
      ``index`` is -1.
    """

    grasps: tuple[HandGrasp, ...]
    overlaps: tuple[TwoHandState, ...]
    contacts: np.ndarray
    held: np.ndarray
    times: np.ndarray
    problems: tuple[str, ...] = ()
    dropped: tuple[HandGrasp, ...] = ()

    def __post_init__(self) -> None:
        """Check what every estimator relies on: array lengths agree, grasps lie inside the recording in time
        order, and each two-hand state joins grasps ``i`` and ``i + 1`` inside both. A chain that breaks is left
        to the estimators (``estimate._common.require_chain``): a model's grasps read back for evaluation need not form
        one."""
        T = np.shape(self.times)[0] if np.ndim(self.times) == 1 else None
        if T is None or np.shape(self.held) != (T,):
            raise TimelineError(f"Timeline: times and held must be [T] arrays of one length, got "
                                f"{list(np.shape(self.times))} and {list(np.shape(self.held))}")
        if self.contacts is not None and np.shape(self.contacts) != (T, 2, len(FINGERS)):
            raise TimelineError(f"Timeline: contacts must be [T, 2, 5] = [{T}, 2, 5], got {list(np.shape(self.contacts))}")
        for i, g in enumerate(self.grasps):
            if not (0 <= g.start < g.end <= T) or g.hand not in (0, 1):
                raise TimelineError(f"Timeline: grasp {g.index} (hand {g.hand}, frames {g.start}..{g.end}) is outside "
                                    f"the recording's {T} frames")
            if i and g.start < self.grasps[i - 1].start:
                raise TimelineError(f"Timeline: grasps {i - 1} and {i} are not in time order")
        for i, o in enumerate(self.overlaps):
            if (o.first, o.second) != (i, i + 1) or o.second >= len(self.grasps):
                raise TimelineError(f"Timeline: two-hand state {i} joins grasps {o.first} and {o.second}, expected {i} "
                                    f"and {i + 1} of the {len(self.grasps)} grasps")
            a, b = self.grasps[i], self.grasps[i + 1]
            if not (max(a.start, b.start) <= o.start < o.end <= min(a.end, b.end)):
                raise TimelineError(f"Timeline: two-hand state {i} (frames {o.start}..{o.end}) is not inside both "
                                    f"grasps {i} and {i + 1}")

    @property
    def held_frames(self) -> np.ndarray:
        return np.flatnonzero(self.held)


def timeline_from_truth(recording) -> Timeline:
    """The timeline a perfect front end would give: from the simulated ground truth's grasps.

    Lets an estimator be measured with segmentation errors taken out. Raises ``TimelineError`` when the
    recording has no ground truth.
    """
    truth = recording.truth
    if truth is None:
        raise TimelineError(f"recording {recording.meta.get('source', '')}: has no ground truth to take a timeline from")
    grasps = tuple(
        HandGrasp(i, g.hand, g.start, g.end, tuple(f for f, on in zip(FINGERS, g.fingers) if on))
        for i, g in enumerate(truth.grasps)
    )
    overlaps = []
    for i in range(len(grasps) - 1):
        a, b = grasps[i], grasps[i + 1]
        s, e = max(a.start, b.start), min(a.end, b.end)
        if e <= s:
            raise TimelineError(f"true grasps {i} and {i + 1} do not overlap")
        overlaps.append(TwoHandState(i, i, i + 1, s, e))
    held = np.zeros(recording.n_frames, bool)
    if grasps:
        held[grasps[0].start : grasps[-1].end] = True
    return Timeline(grasps, tuple(overlaps), truth.contact.copy(), held, recording.t.copy())


# =========================================================================================================
# contacts -> the grasp timeline (issue 4, point 3; eqs. 1-2, A5)


@dataclasses.dataclass(frozen=True)
class TimelineParams:
    """Parameters of :func:`build_timeline` (seconds).

    Attributes
    ----------
    min_fingers : int
        Fingers besides the thumb that must touch for a hand to grasp (A5: 3).
    bridge_s : float
        A hand's grasp interrupted for at most this long (a finger lifted and put back) stays one grasp.
    min_grasp_s : float
        A grasp shorter than this is too short to use (its hand configuration cannot be trusted): dropped,
        with a note; an error if the chain needed it.
    min_overlap_s : float
        A two-hand state (handover) needs both hands holding for at least this long (and one frame).
    put_down_s : float
        When no hand holds the object for at least this long it was put down and picked up again;
        shorter: a handover without overlap (hands differ) or both hands letting go.
    on_break : {"error", "longest"}
        What to do when the chain of grasps breaks: raise :class:`~dualgrasp_fg.errors.TimelineError`
        (default), or keep the longest unbroken part (most grasps, then longest) and note the rest.
    """

    min_fingers: int = 3
    bridge_s: float = 0.05
    min_grasp_s: float = 0.1
    min_overlap_s: float = 0.04
    put_down_s: float = 1.0
    on_break: Literal["error", "longest"] = "error"

    def __post_init__(self) -> None:
        if self.on_break not in ("error", "longest"):
            raise TimelineError(f"TimelineParams.on_break must be 'error' or 'longest', got {self.on_break!r}")
        if not 0 <= int(self.min_fingers) <= 4:
            raise TimelineError(f"TimelineParams.min_fingers must be 0..4 (fingers besides the thumb), got {self.min_fingers!r}")
        _non_negative(self, ("bridge_s", "min_grasp_s", "min_overlap_s", "put_down_s"), " seconds")


def _t_at(times: np.ndarray, k: int) -> float:
    """Time of frame ``k``; the frame after the last one is extrapolated by one frame interval."""
    if k < times.size:
        return float(times[k])
    dt = float(np.median(np.diff(times))) if times.size > 1 else 0.0
    return float(times[-1] + (k - times.size + 1) * dt)


def _describe(g: HandGrasp, times, label: str | None = None) -> str:
    lab = label if label is not None else (f"grasp {g.index}" if g.index >= 0 else "a grasp")
    return (f"{lab} ({g.hand_name} hand, t={_t_at(times, g.start):.3f}-{_t_at(times, g.end):.3f} s, "
            f"frames {g.start}-{g.end})")


def build_timeline(rec, contacts: np.ndarray | None = None, params: TimelineParams | None = None) -> Timeline:
    """The grasp timeline (eqs. 1-2) from per-finger contacts.

    A hand grasps in every frame in which its thumb and at least ``min_fingers`` other fingers touch (A5);
    its grasps are the runs of such frames, with interruptions up to ``bridge_s`` bridged. All grasps of both
    hands, ordered by start, form the G^One sequence; consecutive grasps must overlap (a G^Two state, eq. 2)
    for at least ``min_overlap_s``, or the chain of transformations breaks.

    Decisions (documented in the issue note):

    - **A grasp too short to use** (``min_grasp_s``) is dropped with a note in ``problems``; if it was the only
      link between its neighbours the chain break names it.
    - **A hand grasping twice in a row while the other hand holds throughout** (let go and regrasp inside
      the other hand's grasp): the earlier of the two is dropped with a note, since each G^One state links
      only to the next one (eq. 2) and the later one carries the chain on. A hand grasping twice in a row with
      no other hand holding in between is a chain break (both hands let go).
    - **Chain breaks** — a handover without overlap (the hands took turns with no moment where both held,
      or held together for less than ``min_overlap_s``), both hands letting go, and the object put down and
      picked up again (no hand holding for ``put_down_s`` or longer) — raise
      :class:`~dualgrasp_fg.errors.TimelineError` naming the grasps, the time (s and frame) and why; with
      ``on_break="longest"`` the longest unbroken part is kept and the break goes into ``problems``.
    - **No grasp at all** raises :class:`~dualgrasp_fg.errors.TimelineError`.
    - A grasp that starts at the first frame or ends at the last one may have been cut by the recording:
      kept, with a note.

    Parameters
    ----------
    rec : Recording
    contacts : (T, 2, 5) bool, optional
        Default :func:`detect_contacts` with default parameters.
    params : TimelineParams, optional

    Returns
    -------
    Timeline
        ``fingers`` of a grasp are those touching during at least half of it.
    """
    p = params if params is not None else TimelineParams()
    src = f"recording {rec.meta.get('source', '')}".rstrip() if hasattr(rec, "meta") else "recording"
    times = np.asarray(rec.t, float)
    T = times.size
    if contacts is None:
        contacts = detect_contacts(rec)
    contacts = np.asarray(contacts, bool)
    if contacts.shape != (T, 2, len(FINGERS)):
        raise TimelineError(f"{src}: contacts must have shape [{T}, 2, 5] (frames x hands x fingers), got {list(contacts.shape)}")
    ctx = _Context(src, times, float(1.0 / np.median(np.diff(times))), p)
    cands = _candidates(contacts, p.min_fingers, _frames(p.bridge_s, ctx.rate, 0))
    if not cands:
        diag = no_contact_cause(rec)  # stuck or silent sensors, named as the data show them
        raise TimelineError(f"{src}: no grasp found: " + (
            f"{diag}; check the gloves' FSR wiring and channel names (dualgrasp info shows each channel)" if diag
            else f"in no frame do a hand's thumb and at least {p.min_fingers} other fingers touch (assumption A5); "
            "check the FSR channels and contact thresholds (dualgrasp info shows them)"))
    problems: list[str] = []
    dropped: list[HandGrasp] = []
    short, usable = _split_short(ctx, cands, problems, dropped)
    best = _longest_chain(ctx, usable, short, problems, dropped)
    grasps = tuple(dataclasses.replace(g, index=i) for i, g in enumerate(best))
    if grasps[0].start == 0:
        problems.append(f"{_describe(grasps[0], times)} starts at the first frame: it may have begun before the recording")
    if grasps[-1].end == T:
        problems.append(f"{_describe(grasps[-1], times)} ends at the last frame: it may have gone on after the recording")
    if len(grasps) == 1:
        problems.append(f"only one grasp ({_describe(grasps[0], times)}): there is no two-hand state to link grasps")
    held = np.zeros(T, bool)
    held[grasps[0].start : max(g.end for g in grasps)] = True
    dropped_t = tuple(sorted((dataclasses.replace(g, index=-1) for g in dropped), key=lambda g: (g.start, g.hand)))
    return Timeline(grasps, overlaps_of(grasps), contacts.copy(), held, times.copy(), tuple(problems), dropped_t)


@dataclasses.dataclass(frozen=True)
class _Context:
    """What the phases of :func:`build_timeline` share: the recording's name, its timestamps [s] and rate [Hz]."""

    src: str
    times: np.ndarray
    rate: float
    params: TimelineParams


def _candidates(contacts: np.ndarray, min_fingers: int, bridge: int) -> list[HandGrasp]:
    """Every hand's grasps (A5: thumb and ``min_fingers`` others touch; gaps up to ``bridge`` frames bridged),
    ordered by start; ``fingers``: those touching during at least half of the grasp."""
    cands: list[HandGrasp] = []
    for h in range(2):
        g = contacts[:, h, 0] & (contacts[:, h, 1:].sum(axis=1) >= min_fingers)
        for a, b in zip(*runs(_close_gaps(g, bridge))):
            frac = contacts[a:b, h].mean(axis=0)
            fingers = tuple(f for f, fr in zip(FINGERS, frac) if fr >= 0.5)
            cands.append(HandGrasp(-1, h, int(a), int(b), fingers))
    cands.sort(key=lambda g: (g.start, g.hand))
    return cands


def _split_short(ctx: _Context, cands: list[HandGrasp], problems: list[str], dropped: list[HandGrasp]):
    """``(short, usable)`` grasps by ``min_grasp_s``; the short ones are noted and dropped (none usable: an error)."""
    p, rate = ctx.params, ctx.rate
    min_len = _frames(p.min_grasp_s, rate, 1)
    short = [g for g in cands if g.end - g.start < min_len]
    usable = [g for g in cands if g.end - g.start >= min_len]
    for g in short:
        problems.append(f"{_describe(g, ctx.times, 'a grasp')} lasts {(g.end - g.start) / rate:.3f} s, shorter than "
                        f"min_grasp_s={p.min_grasp_s} s: too short to use, dropped")
        dropped.append(g)
    if not usable:
        g = max(short, key=lambda g: g.end - g.start)
        raise TimelineError(
            f"{ctx.src}: no usable grasp: the longest, {_describe(g, ctx.times, 'a grasp')}, lasts only "
            f"{(g.end - g.start) / rate:.3f} s (< min_grasp_s={p.min_grasp_s} s), too short to use; hold the object "
            f"longer, or lower TimelineParams.min_grasp_s"
        )
    return short, usable


def _short_between(ctx: _Context, short: list[HandGrasp], a: int, b: int) -> str:
    """The too-short grasps that started between frames a and b (the candidates for the missing link)."""
    inside = [g for g in short if a < g.start < b]
    if not inside:
        return ""
    return "; in between, " + ", ".join(_describe(g, ctx.times, "a grasp") for g in inside) + " was too short to use"


def _break_message(ctx: _Context, short: list[HandGrasp], prev: list[HandGrasp], g: HandGrasp, k_prev: int,
                   k_next: int) -> str:
    """Why the chain breaks between the grasps ``prev`` ends with and ``g`` (eq. 2 needs a two-hand state)."""
    times, rate, p = ctx.times, ctx.rate, ctx.params
    last = max(prev, key=lambda c: c.end)
    t_end, t_start = _t_at(times, last.end), _t_at(times, g.start)
    gap = t_start - t_end
    what_a = f"grasp {k_prev} ({last.hand_name} hand, t={_t_at(times, last.start):.3f}-{t_end:.3f} s)"
    what_b = f"grasp {k_next} ({g.hand_name} hand, from t={t_start:.3f} s, frame {g.start})"
    if gap < 0:
        ov = (last.end - g.start)
        why = (f"handover with too short an overlap: both hands hold for only {ov} frame(s) ({ov / rate:.3f} s, "
               f"< min_overlap_s={p.min_overlap_s} s) from t={t_start:.3f} s (frame {g.start}), not enough for a "
               f"two-hand state (eq. 2)")
    elif gap >= p.put_down_s:
        why = (f"object put down and picked up again: no hand holds it from t={t_end:.3f} s (frame {last.end}) to "
               f"t={t_start:.3f} s (frame {g.start}), {gap:.2f} s")
    elif g.hand != last.hand:
        why = (f"handover without overlap: the {last.hand_name} hand let go at t={t_end:.3f} s (frame {last.end}), "
               f"{gap:.3f} s before the {g.hand_name} hand took the object, so no two-hand state (eq. 2) links them")
    else:
        why = (f"both hands let go: no hand holds the object from t={t_end:.3f} s (frame {last.end}) until the "
               f"{g.hand_name} hand grasps again at t={t_start:.3f} s (frame {g.start}), {gap:.3f} s")
    return (f"{ctx.src}: the chain of grasps breaks between {what_a} and {what_b}: {why}"
            f"{_short_between(ctx, short, prev[-1].start, g.start)}; the object's motion across the break is unknown")


def _longest_chain(ctx: _Context, usable: list[HandGrasp], short: list[HandGrasp], problems: list[str],
                   dropped: list[HandGrasp]) -> list[HandGrasp]:
    """Link the usable grasps into unbroken chains (each overlapping the next by ``min_overlap_s``; a same-hand
    regrasp inside the other hand's grasp replaces the earlier one) and keep the longest (``on_break``)."""
    p = ctx.params
    min_ov = _frames(p.min_overlap_s, ctx.rate, 1)
    chains: list[list[HandGrasp]] = [[usable[0]]]
    breaks: list[str] = []
    order = {id(g): k for k, g in enumerate(usable)}
    for g in usable[1:]:
        chain = chains[-1]
        last = chain[-1]
        ov = min(last.end, g.end) - g.start
        if g.hand != last.hand and ov >= min_ov:
            chain.append(g)
            continue
        if g.hand == last.hand and len(chain) >= 2 and min(chain[-2].end, g.end) - g.start >= min_ov:
            problems.append(
                f"{_describe(last, ctx.times, 'a grasp')} dropped: the {last.hand_name} hand let go and grasped again "
                f"at t={_t_at(ctx.times, g.start):.3f} s (frame {g.start}) while the {chain[-2].hand_name} hand held "
                "throughout; each grasp links only to the next one (eq. 2), so the later grasp is kept and this one's "
                "contacts are not used"
            )
            dropped.append(last)
            chain[-1] = g
            continue
        msg = _break_message(ctx, short, chain, g, order[id(last)], order[id(g)])
        if p.on_break == "error":
            raise TimelineError(msg + "; redo that part with both hands holding for a moment, or keep the longest "
                                "unbroken part with TimelineParams(on_break='longest')")
        breaks.append(msg)
        chains.append([g])
    best = max(chains, key=lambda c: (len(c), c[-1].end - c[0].start))
    if len(chains) > 1:
        problems.extend(breaks)
        for c in chains:
            if c is not best:
                problems.append(
                    f"{len(c)} grasp(s) from t={_t_at(ctx.times, c[0].start):.3f} s to t={_t_at(ctx.times, c[-1].end):.3f} s "
                    f"(frames {c[0].start}-{c[-1].end}) are not used: the longest unbroken part is kept (on_break='longest')"
                )
                dropped.extend(c)
    return best


# =========================================================================================================
# metrics against a simulated truth (issue 4, point 6)


def _truth_of(truth):
    t = getattr(truth, "truth", None) if not hasattr(truth, "contact") else truth
    if t is None:
        raise EvaluationError("no ground truth to compare with (a simulated recording carries one)")
    return t


def contact_f1(contacts: np.ndarray, truth) -> float:
    """F1 score of detected contacts against the true contact states, over every frame, hand and finger.

    ``F1 = 2 TP / (2 TP + FP + FN)`` with every (frame, hand, finger) one sample; 1.0 when neither has a
    contact.

    Parameters
    ----------
    contacts : (T, 2, 5) bool
    truth : GroundTruth, Recording with ``truth``, or (T, 2, 5) bool
    """
    c = np.asarray(contacts, bool)
    tr = np.asarray(truth, bool) if isinstance(truth, np.ndarray) else np.asarray(_truth_of(truth).contact, bool)
    if c.shape != tr.shape:
        raise EvaluationError(f"contacts have shape {list(c.shape)} but the true contacts {list(tr.shape)}")
    tp = int(np.sum(c & tr))
    fp = int(np.sum(c & ~tr))
    fn = int(np.sum(~c & tr))
    if tp + fp + fn == 0:
        return 1.0
    return 2.0 * tp / (2.0 * tp + fp + fn)


@dataclasses.dataclass(frozen=True)
class GraspMatch:
    """Detected grasps matched to true grasps (:func:`match_grasps`).

    ``pairs``: ``(detected index, true index)``; ``start_error_s``/``end_error_s``: signed detected minus true
    boundary times of each pair; ``missed``: true grasps without a match; ``spurious``: detected grasps
    without one.
    """

    pairs: tuple[tuple[int, int], ...]
    start_error_s: np.ndarray
    end_error_s: np.ndarray
    missed: tuple[int, ...]
    spurious: tuple[int, ...]


def match_grasps(timeline, truth) -> GraspMatch:
    """One-to-one matching of detected grasps (``timeline.grasps``) to true grasps.

    A detected and a true grasp may match when they are of the same hand and overlap in time; pairs are taken
    greedily by decreasing intersection-over-union of their frame ranges. Boundary times are the times of the
    start frame and of the (exclusive) end frame.

    Parameters
    ----------
    timeline : Timeline (or a sequence of HandGrasp)
    truth : Recording with ``truth`` (its ``t`` gives the times) — or GroundTruth when ``timeline`` has ``times``
    """
    tr = _truth_of(truth)
    times = np.asarray(getattr(truth, "t", None) if hasattr(truth, "t") else timeline.times, float)
    det = list(getattr(timeline, "grasps", timeline))
    tg = list(tr.grasps)
    cand = []
    for i, d in enumerate(det):
        for j, g in enumerate(tg):
            if d.hand != g.hand:
                continue
            inter = min(d.end, g.end) - max(d.start, g.start)
            if inter <= 0:
                continue
            union = max(d.end, g.end) - min(d.start, g.start)
            cand.append((inter / union, i, j))
    cand.sort(key=lambda c: (-c[0], c[1], c[2]))
    used_d, used_t, pairs = set(), set(), []
    for _, i, j in cand:
        if i in used_d or j in used_t:
            continue
        used_d.add(i)
        used_t.add(j)
        pairs.append((i, j))
    pairs.sort()
    se = np.array([_t_at(times, det[i].start) - _t_at(times, tg[j].start) for i, j in pairs])
    ee = np.array([_t_at(times, det[i].end) - _t_at(times, tg[j].end) for i, j in pairs])
    return GraspMatch(tuple(pairs), se, ee, tuple(j for j in range(len(tg)) if j not in used_t),
                      tuple(i for i in range(len(det)) if i not in used_d))


def grasp_boundary_error_s(timeline, truth) -> float:
    """Mean absolute error (seconds) of the start and end times of detected grasps matched to true ones.

    The mean runs over both boundaries of every matched pair (:func:`match_grasps`: same hand, overlapping,
    greedy by intersection-over-union). Unmatched grasps — missed true ones and spurious detected ones — do
    not enter the mean (they show in ``contact_f1`` and in :func:`match_grasps`' ``missed``/``spurious``);
    NaN when nothing matches.
    """
    m = match_grasps(timeline, truth)
    if not m.pairs:
        return float("nan")
    return float(np.mean(np.abs(np.r_[m.start_error_s, m.end_error_s])))
