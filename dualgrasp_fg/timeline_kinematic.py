"""A grasp timeline from the diodes alone: for gloves without force sensors.

The physics is the paper's assumption A2 and what follows from it:

- **A holding hand keeps its shape.** While a hand grasps, its nails stay fixed relative to the back of the
  hand: the distances between its eight rigid diodes (five nails, three back diodes; the wrist diode is not
  rigid) stay constant. Fingers that close on the object or open to let go change them. The *shape speed* of
  a hand is the RMS, over the pairs of its rigid diodes seen, of the rate of change of their distance (a local
  linear fit over ``window_s``); a hand is *still* where it is below ``still_k`` times its noise floor, which
  is measured on the recording itself (the median of the lower mode of the shape speed, split by Otsu's
  method on its logarithm), so the rule does not depend on the mocap's noise or units.
- **A held object is carried.** A still hand that does not move is resting, not holding: a grasp's hand
  moves by at least ``carry_m`` (the spread of its diodes' positions) while its shape holds.
- **In a handover both hands move as one rigid body.** While both hold the object the distances between the
  two hands' rigid diodes stay constant too (the *cross speed* is low). A still, carried run of one hand that
  overlaps a run of the other hand but is rigid with none of them (never for ``min_rigid_s`` on end) is a
  free hand moving with a fixed shape, and is dropped; so is one that overlaps no run of the other hand at all
  (where other runs are linked by handovers): no handover can link it into the chain of grasps. And a hand
  holds during a handover only while the two move as one: a run that ends inside the other hand's run ends at
  its last rigid frame where ``min_rigid_s`` or more of measured non-rigid motion follows (a hand that lets go
  can keep its shape a while, e.g. with only its nails in view), and one that begins inside it begins at its
  first rigid frame likewise.

Where too few diodes of a hand are seen to measure its shape (fewer than ``min_pairs`` pairs with a nail in them),
the shape is *unknown*, not moving: a still run goes on across such a stretch when the shape on both sides
agrees within ``shape_tol_m`` (a hand hidden behind the object keeps holding it), and is cut there otherwise.

**Which fingers touch** (chosen by measurement on the simulator, see :func:`_fingers`): every nail is fixed
relative to the back during a still run (the shape speed is taken over all of them), so the choice is by how
far each nail reaches: a finger that reaches from the back of the hand about as far as the other fingers do
touches; a finger curled in towards the palm (its reach below ``reach_fraction`` of the median reach of the
other fingers) does not. The thumb always counts (A5).

**Confidence** of each grasp, in [0, 1]: the geometric mean of the fraction of its frames in which its
shape was measured, how far it was carried (``min(1, extent / (2 carry_m))``) and how rigid it was with the
other hand over its handovers (0.5 where it has none: a one-hand recording, or an isolated grasp).

**Markers fixed on the object**, where a recording has three or more (seen together in at least a quarter
of its frames), decide it instead (:mod:`dualgrasp_fg.timeline_objects`: a hand holds while it stays fixed in the
object's frame and the object moves); ``KinematicParams(object_markers=False)`` ignores them.

The candidates then go through the same chain rules as the FSR path
(:func:`~dualgrasp_fg.timeline.build_timeline`: too-short grasps dropped, a same-hand regrasp inside the other
hand's grasp replacing the earlier one, breaks an error or, with ``on_break="longest"``, the longest unbroken
part kept). Give it a conditioned recording (:func:`~dualgrasp_fg.condition.condition_recording`, as
:func:`~dualgrasp_fg.pipeline.reconstruct` does): an outlier left in the tracks looks like a finger moving.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Literal

import numpy as np
from scipy.ndimage import uniform_filter1d

from ._arrays import runs
from .errors import TimelineError
from .layout import DIODE_ROLES, FINGERS, HANDS
from .timeline import (
    HandGrasp,
    Timeline,
    TimelineParams,
    _Context,
    _longest_chain,
    _split_short,
    _t_at,
    overlaps_of,
)
from .timeline_fsr import _otsu

__all__ = ["KinematicParams", "KinematicSignals", "kinematic_signals", "kinematic_timeline"]

#: the rigid diodes of a hand (nails then back diodes) and the back diodes among them
_RIGID = 8
_BACK = (5, 6, 7)
_PAIRS = np.triu_indices(_RIGID, 1)
#: the pairs with a nail in them (the three back-to-back pairs cannot change: they only add noise)
_WITH_NAIL = _PAIRS[0] < 5


@dataclasses.dataclass(frozen=True)
class KinematicParams:
    """Parameters of :func:`kinematic_timeline` (SI units; the module docstring explains each rule).

    Attributes
    ----------
    window_s : float
        Width of the local linear fit that gives the shape and cross speeds (s).
    still_k : float
        A hand is still where its shape speed is below ``still_k`` x its noise floor (> 1).
    moving_k : float
        A hand is clearly moving (its fingers open or close) where its shape speed is above ``moving_k`` x its
        noise floor; a still run goes on across a stretch in which it is not (> ``still_k``).
    rigid_k : float
        Two hands move as one body where their cross speed is below ``rigid_k`` x the noise floor (> 1).
    bridge_s : float
        Moving blips up to this long inside a still run are bridged (s).
    blip_s : float
        ... and up to this long where the shape on both sides agrees (a diode that reappears shifts a distance
        for a moment; letting go and grasping again takes longer and changes the shape).
    min_grasp_s : float
        A still run shorter than this is not a grasp (s).
    carry_m : float
        A grasp's hand moves at least this far while its shape holds (m): the spread of its diodes' positions,
        the largest over the diodes and axes of the 5-95 percentile range.
    min_rigid_s : float
        Two overlapping runs of different hands are a handover when the hands move as one body for at least
        this long on end (s). On the simulator the free hand's brief matches of the object's motion last up to
        0.11 s, true handovers (0.2 s or longer) are rigid for 0.24 s or more.
    rigid_move_m : float
        ... while they move together by at least this much (m; two hands at rest are trivially rigid).
    min_overlap_s : float
        The chain's ``min_overlap_s`` (:class:`~dualgrasp_fg.timeline.TimelineParams`).
    min_pairs : int
        Pairs of rigid diodes with a nail in them (of 25) that must be seen for a hand's shape to count as
        measured in a frame.
    shape_tol_m : float
        A still run goes on across a stretch where its shape is unknown when the median pair distances on
        both sides differ by at most this (RMS, m).
    reach_fraction : float
        A finger touches when its nail's reach from the back of the hand is at least this fraction of the
        median reach of the other (non-thumb) fingers.
    on_break : {"error", "longest"}
        What to do when the chain of grasps breaks (as :class:`~dualgrasp_fg.timeline.TimelineParams`).
    object_markers : bool
        Where the recording has at least three markers fixed on the object, seen together in at least a
        quarter of its frames, they decide the timeline (:mod:`dualgrasp_fg.timeline_objects`); False ignores them.
    """

    window_s: float = 0.1
    still_k: float = 2.0
    rigid_k: float = 3.0
    moving_k: float = 8.0
    bridge_s: float = 0.05
    blip_s: float = 0.15
    min_grasp_s: float = 0.25
    carry_m: float = 0.03
    min_rigid_s: float = 0.15
    rigid_move_m: float = 0.01
    min_overlap_s: float = 0.04
    min_pairs: int = 3
    shape_tol_m: float = 0.002
    reach_fraction: float = 0.9
    on_break: Literal["error", "longest"] = "error"
    object_markers: bool = True

    def __post_init__(self) -> None:
        def bad(name: str, want: str) -> TimelineError:
            return TimelineError(f"KinematicParams.{name} must be {want}, got {getattr(self, name)!r}")

        def finite(name: str) -> bool:
            v = getattr(self, name)
            return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))

        for name in ("window_s", "blip_s", "min_grasp_s", "carry_m", "min_rigid_s", "rigid_move_m", "min_overlap_s", "shape_tol_m"):
            if not (finite(name) and getattr(self, name) > 0):
                raise bad(name, "a finite number > 0")
        if not (finite("bridge_s") and self.bridge_s >= 0):
            raise bad("bridge_s", "a finite number >= 0 (seconds)")
        for name in ("still_k", "rigid_k", "moving_k"):
            if not (finite(name) and getattr(self, name) > 1):
                raise bad(name, "a finite number > 1 (a multiple of the noise floor)")
        if not (finite("reach_fraction") and 0 <= self.reach_fraction <= 1):
            raise bad("reach_fraction", "a fraction in [0, 1]")
        if not (isinstance(self.min_pairs, int) and not isinstance(self.min_pairs, bool) and 1 <= self.min_pairs <= 25):
            raise bad("min_pairs", "an integer 1..25 (pairs of diodes with a nail in them)")
        if self.on_break not in ("error", "longest"):
            raise bad("on_break", "'error' or 'longest'")
        if not isinstance(self.object_markers, bool):
            raise bad("object_markers", "True or False")


@dataclasses.dataclass(frozen=True)
class KinematicSignals:
    """What the kinematic timeline is decided on, per frame (``[T]`` arrays, hand 0 left, 1 right).

    ``shape_speed [2, T]`` m/s (NaN where the shape is not measured), ``noise_floor [2]`` m/s (NaN for a hand
    never measured), ``cross_speed [T]`` m/s (NaN where too few diodes of both hands are seen), ``distances
    [2, T, 28]`` m (the rigid diodes' pair distances, NaN where unseen; the three back-to-back pairs last),
    ``positions [T, 2, 8, 3]`` m (the rigid diodes in the world frame).
    """

    shape_speed: np.ndarray
    noise_floor: np.ndarray
    cross_speed: np.ndarray
    distances: np.ndarray
    positions: np.ndarray


def _window(p: KinematicParams, rate: float) -> int:
    """Frames of the local fit: odd, at least 3."""
    return max(3, int(round(p.window_s * rate))) | 1


def _local_slopes(x: np.ndarray, t: np.ndarray, w: int) -> np.ndarray:
    """NaN-aware slope of a local linear fit of ``x [T, K]`` over ``t [T]`` in a centred window of ``w``
    frames; NaN where fewer than 60 % of the window's samples are seen."""
    seen = np.isfinite(x)
    m = seen.astype(float)
    xx = np.where(seen, x, 0.0)
    tt = (t - t.mean())[:, None]

    def box(a: np.ndarray) -> np.ndarray:
        return uniform_filter1d(a, w, axis=0, mode="constant")

    n, st, sx, stt, stx = box(m), box(m * tt), box(xx), box(m * tt * tt), box(xx * tt)
    den = n * stt - st * st
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (n * stx - st * sx) / den
    s[(n < 0.6) | ~(den > 0)] = np.nan
    return s


def _rms_rows(s: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """RMS of each row of ``s`` over its finite entries; NaN where ``ok`` is False."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = np.sqrt(np.nanmean(s * s, axis=1))
    return np.where(ok, r, np.nan)


def _noise_floor(speed: np.ndarray) -> float:
    """The median of the lower mode (Otsu on the log) of a speed signal: what "still" reads on this recording."""
    v = speed[np.isfinite(speed) & (speed > 0)]
    if v.size < 10:
        return float("nan")
    lv = np.log(v)
    tau = _otsu(lv)
    low = lv[lv < tau]
    return float(np.exp(np.median(low if low.size else lv)))


def kinematic_signals(rec, params: KinematicParams | None = None) -> KinematicSignals:
    """The shape speed of each hand, its noise floor and the two hands' cross speed (module docstring)."""
    p = params if params is not None else KinematicParams()
    t = np.asarray(rec.t, float)
    w = _window(p, rec.rate)
    P = np.asarray(rec.diodes, float)[:, :, :_RIGID]
    D = np.linalg.norm(P[:, :, _PAIRS[0]] - P[:, :, _PAIRS[1]], axis=-1)  # [T, 2, 28]
    speed = np.full((2, t.size), np.nan)
    floor = np.full(2, np.nan)
    for h in range(2):
        s = _local_slopes(D[:, h][:, _WITH_NAIL], t, w)
        speed[h] = _rms_rows(s, np.isfinite(s).sum(axis=1) >= p.min_pairs)
        floor[h] = _noise_floor(speed[h])
    C = np.linalg.norm(P[:, 0, :, None, :] - P[:, 1, None, :, :], axis=-1).reshape(t.size, -1)
    sc = _local_slopes(C, t, w)
    cross = _rms_rows(sc, np.isfinite(sc).sum(axis=1) >= p.min_pairs)
    return KinematicSignals(speed, floor, cross, np.moveaxis(D, 1, 0), P)


# ---------------------------------------------------------------------------------------------------------
# still runs of one hand, and which of them are grasps


def _bridge(mask: np.ndarray, max_len: int) -> np.ndarray:
    """Fill interior False runs of at most ``max_len`` samples."""
    out = mask.copy()
    for a, b in zip(*runs(~mask)):
        if a > 0 and b < mask.size and b - a <= max_len:
            out[a:b] = True
    return out


def _shape_of(D: np.ndarray) -> np.ndarray:
    """The median pair distances ``[28]`` of a stretch ``D [n, 28]`` (NaN for pairs never seen)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(D, axis=0)


def _same_shape(a: np.ndarray, b: np.ndarray, tol: float) -> bool | None:
    """Two median shapes agree: RMS difference over the pairs both have within ``tol``; None when they have
    fewer than 3 pairs in common (no evidence either way)."""
    both = np.isfinite(a) & np.isfinite(b)
    if int(both.sum()) < 3:
        return None
    return float(np.sqrt(np.mean((a[both] - b[both]) ** 2))) <= tol


def _still_runs(speed: np.ndarray, D: np.ndarray, floor: float, p: KinematicParams, rate: float):
    """Half-open ``(start, end)`` runs in which one hand keeps its shape (module docstring): still frames,
    blips up to ``bridge_s`` bridged, and blips up to ``blip_s`` or stretches in which the hand is not clearly
    moving (its shape unknown, or its speed below ``moving_k`` x ``floor``) crossed where the shape on both
    sides agrees (or, with too few diodes in common to compare, a stretch both short and calm)."""
    known = np.isfinite(speed)
    still = _bridge(known & (speed < p.still_k * floor), int(round(p.bridge_s * rate)))
    moving = known & (speed >= p.moving_k * floor)
    blip = int(round(p.blip_s * rate))
    pieces = [(int(a), int(b)) for a, b in zip(*runs(still))]
    merged: list[tuple[int, int]] = []
    for a, b in pieces:
        if merged:
            a0, b0 = merged[-1]
            same = _same_shape(_shape_of(D[a0:b0]), _shape_of(D[a:b]), p.shape_tol_m)
            short, calm = a - b0 <= blip, not moving[b0:a].any()
            if (same and (short or calm)) or (same is None and short and calm):
                merged[-1] = (a0, b)
                continue
        merged.append((a, b))
    return merged


def _extent(P: np.ndarray) -> float:
    """How far a hand moved over a stretch ``P [n, 8, 3]``: the largest 5-95 percentile range of a diode's
    coordinate (m); 0 when nothing is seen."""
    if not np.isfinite(P).any():
        return 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = np.nanpercentile(P, 95, axis=0) - np.nanpercentile(P, 5, axis=0)
    return float(np.nanmax(r)) if np.isfinite(r).any() else 0.0


@dataclasses.dataclass(frozen=True)
class _Run:
    """A still, carried run of one hand: frames ``[start, end)``, the fraction of them measured, the extent
    carried (m)."""

    hand: int
    start: int
    end: int
    seen: float
    extent: float


def _carried_runs(rec, sig: KinematicSignals, p: KinematicParams) -> list[_Run]:
    """Every hand's still runs that last ``min_grasp_s`` and are carried by ``carry_m``, ordered by start."""
    rate = rec.rate
    P = np.asarray(rec.diodes, float)[:, :, :_RIGID]
    out: list[_Run] = []
    for h in range(2):
        if not np.isfinite(sig.noise_floor[h]):
            continue
        for a, b in _still_runs(sig.shape_speed[h], sig.distances[h], float(sig.noise_floor[h]), p, rate):
            if b - a < p.min_grasp_s * rate:
                continue
            ext = _extent(P[a:b, h])
            if ext >= p.carry_m:
                seen = float(np.isfinite(sig.shape_speed[h, a:b]).mean())
                out.append(_Run(h, a, b, seen, ext))
    out.sort(key=lambda r: (r.start, r.hand))
    return out


def _rigid_fraction(sig: KinematicSignals, a: _Run, b: _Run, p: KinematicParams, rate: float) -> float | None:
    """How rigid runs ``a`` and ``b`` (of different hands) are over their overlap: the fraction of its
    measured frames in which the cross speed is low, 0 when no rigid stretch lasts ``min_rigid_s`` while the
    hands move together by ``rigid_move_m``; None
    when they overlap for less than ``min_rigid_s``."""
    s, e = max(a.start, b.start), min(a.end, b.end)
    need = max(1, int(round(p.min_rigid_s * rate)))
    if e - s < need:
        return None
    floor = float(np.nanmean(sig.noise_floor))
    x = sig.cross_speed[s:e]
    known = np.isfinite(x)
    if not known.any():
        return 0.0
    rigid = known & (x < p.rigid_k * floor)
    P = sig.positions[s:e, a.hand]
    moved = [_extent(P[i:j]) >= p.rigid_move_m for i, j in zip(*runs(rigid)) if j - i >= need]
    if not any(moved):  # two hands at rest are trivially "rigid": they must move together
        return 0.0
    return float(rigid.sum() / known.sum())


def _linked(runs_: list[_Run], sig: KinematicSignals, p: KinematicParams, rate: float):
    """``(kept runs, their rigidity scores, notes)``: a run that overlaps runs of the other hand (for
    ``min_rigid_s`` or longer) but is rigid with none of them is a free hand, dropped; so is, where some runs
    are linked by a handover, a run that overlaps none of the other hand's (no handover could link it); the score of a kept run is its best rigid fraction with the
    runs it overlaps (0.5 where it overlaps none)."""
    kept, scores, notes = [], [], []
    fractions = [[f for o in runs_ if o.hand != r.hand and (f := _rigid_fraction(sig, r, o, p, rate)) is not None]
                 for r in runs_]
    any_handover = any(f > 0 for fr in fractions for f in fr)
    for r, fr in zip(runs_, fractions):
        good = [f for f in fr if f > 0]
        if fr and not good:
            notes.append(f"a still, carried run of the {HANDS[r.hand]} hand (frames {r.start}-{r.end}) moves against "
                         "the other hand wherever they overlap: a free hand with a fixed shape, not a grasp")
            continue
        alone = not any(min(r.end, o.end) > max(r.start, o.start) for o in runs_ if o.hand != r.hand)
        if any_handover and alone:
            notes.append(f"a still, carried run of the {HANDS[r.hand]} hand (frames {r.start}-{r.end}) overlaps no run "
                         "of the other hand: no handover links it to the others (a free hand moving with a fixed "
                         "shape, e.g. on its way back to rest), not a grasp")
            continue
        kept.append(r)
        scores.append(max(good) if good else 0.5)
    return kept, scores, notes


def _trimmed_to_rigid(runs_: list[_Run], sig: KinematicSignals, p: KinematicParams,
                      rate: float) -> tuple[list[_Run], list[str]]:
    """``(runs, notes)``: the runs with each handover's loose ends cut. A hand that lets go inside the other hand's
    run holds only while the two hands move as one body: where a run ends inside the other hand's run and its
    last rigid stretch there (``min_rigid_s`` of low cross speed, unmeasured frames not counting against it, while
    the hands move together by ``rigid_move_m``) is followed by ``min_rigid_s`` or more of measured high cross
    speed, the run ends at that stretch's last rigid frame (a hand that has let go can keep its shape a while,
    e.g. with only its nails in view); a run that begins inside the other's begins at its first rigid stretch's
    first rigid frame likewise. A cut run's measured fraction and extent are its new frames'; each cut is noted.
    Overlaps without such a stretch are left as they are (:func:`_linked` judges them)."""
    need = max(1, int(round(p.min_rigid_s * rate)))
    floor = float(np.nanmean(sig.noise_floor))
    out, notes = [], []
    for r in runs_:
        start, end = r.start, r.end
        for o in runs_:
            if o.hand == r.hand or min(r.end, o.end) - max(r.start, o.start) < need:
                continue
            s, e = max(r.start, o.start), min(r.end, o.end)
            x = sig.cross_speed[s:e]
            rigid = np.isfinite(x) & (x < p.rigid_k * floor)
            loose = np.isfinite(x) & ~rigid
            P = sig.positions[s:e, r.hand]
            stretches = []                      # (first, last + 1) rigid frame of each stretch that counts
            for i, j in zip(*runs(~loose)):
                k = np.flatnonzero(rigid[i:j])
                if k.size >= need and _extent(P[i:j]) >= p.rigid_move_m:
                    stretches.append((int(i + k[0]), int(i + k[-1] + 1)))
            if not stretches:
                continue
            if o.start < r.end < o.end and loose[stretches[-1][1]:].sum() >= need:      # r lets go inside o
                end = min(end, s + stretches[-1][1])
            if o.start < r.start < o.end and loose[:stretches[0][0]].sum() >= need:     # r takes over inside o
                start = max(start, s + stretches[0][0])
        if (start, end) != (r.start, r.end):
            notes.append(f"the {HANDS[r.hand]} hand's grasp (frames {r.start}-{r.end}) is cut to frames {start}-{end}: "
                         "beyond them it does not move as one with the other hand's grasp")
            r = dataclasses.replace(r, start=start, end=end,
                                    seen=float(np.isfinite(sig.shape_speed[r.hand, start:end]).mean()),
                                    extent=_extent(sig.positions[start:end, r.hand]))
        out.append(r)
    return out, notes


def _rigidity_scores(runs_: list[_Run], sig: KinematicSignals, p: KinematicParams, rate: float) -> list[float]:
    """Each run's best rigid fraction with the other hand's runs it overlaps (0.5 where it overlaps none), as
    :func:`_linked` scores them."""
    out = []
    for r in runs_:
        good = [f for o in runs_ if o.hand != r.hand and (f := _rigid_fraction(sig, r, o, p, rate)) is not None
                and f > 0]
        out.append(max(good) if good else 0.5)
    return out


# ---------------------------------------------------------------------------------------------------------
# fingers, confidence and the timeline


def _fingers(rec, r: _Run, sig: KinematicSignals, p: KinematicParams) -> tuple[str, ...]:
    """The fingers in contact during run ``r``: the thumb (A5), and each other finger whose nail reaches from
    the back of the hand (the centroid of the back diodes; median over the run) at least ``reach_fraction`` of
    the median reach of the other three fingers.

    Measured on the simulator (six objects, 180 grasps, noise-free shapes; only the little finger is ever left
    out there): a little finger that does not touch is curled in towards the palm, its nail 0.70-0.87 of the
    ring finger's reach from the back centroid; a touching one reaches 0.95-1.18 of it. If fewer than three fingers besides the thumb pass, the three that reach
    furthest are taken (a hand that holds has the thumb and three others on the object, A5)."""
    P = np.asarray(rec.diodes, float)[r.start:r.end, r.hand, :_RIGID]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        back = np.nanmean(P[:, list(_BACK)], axis=1)  # [n, 3]
        reach = np.nanmedian(np.linalg.norm(P[:, 1:5] - back[:, None, :], axis=-1), axis=0)  # [4]
    if not np.isfinite(reach).any():
        return FINGERS[:4]
    ratio = np.full(4, np.nan)
    for k in range(4):
        others = np.delete(reach, k)
        if np.isfinite(reach[k]) and np.isfinite(others).any():
            ratio[k] = reach[k] / np.nanmedian(others)
    on = np.nan_to_num(ratio, nan=1.0) >= p.reach_fraction  # a nail never seen: no evidence against it
    if on.sum() < 3:
        on[np.argsort(-np.nan_to_num(ratio, nan=1.0), kind="stable")[:3]] = True
    return ("thumb",) + tuple(f for f, k in zip(FINGERS[1:], on) if k)


def _confidence(r: _Run, rigid: float, p: KinematicParams) -> float:
    """Geometric mean of the measured fraction, the carry score and the rigidity score (module docstring)."""
    carry = min(1.0, r.extent / (2.0 * p.carry_m))
    return float(np.clip((max(r.seen, 0.0) * carry * rigid) ** (1.0 / 3.0), 0.0, 1.0))


def _require_diodes(rec, src: str) -> None:
    """A hand needs its back diodes and at least two nails seen somewhere, or it cannot show its shape."""
    vis = np.asarray(rec.visible)
    usable = []
    for h in range(2):
        backs = vis[:, h, list(_BACK)].any(axis=0)
        nails = vis[:, h, :5].any(axis=0)
        usable.append(bool(backs.any() and nails.sum() >= 2))
    if not any(usable):
        missing = []
        for h in range(2):
            never = [DIODE_ROLES[k] for k in range(_RIGID) if not vis[:, h, k].any()]
            missing.append(f"{HANDS[h]} hand never shows {', '.join(never) if never else 'enough of them together'}")
        raise TimelineError(
            f"{src}: the kinematic timeline needs a glove's back diodes (BACK1-3) and at least two nail diodes "
            f"to see its shape, but the {'; the '.join(missing)}; map them in the layout (dualgrasp info shows what "
            "each hand has), or give the grasps with --timeline file --grasps GRASPS.csv")


def kinematic_timeline(rec, params: KinematicParams | None = None) -> Timeline:
    """The grasp timeline of ``rec`` from its diodes alone (module docstring), for recordings without FSR.

    Parameters
    ----------
    rec : Recording
        Preferably conditioned (outliers gated, short gaps filled); its ``fsr`` is not used.
    params : KinematicParams, optional

    Returns
    -------
    Timeline
        The same type :func:`~dualgrasp_fg.timeline.build_timeline` gives; each grasp's ``confidence`` is set
        (in [0, 1]); ``contacts [T, 2, 5]`` are the grasps' fingers over their frames; ``problems`` names the
        runs dropped and why.

    Raises
    ------
    TimelineError
        No hand shows its shape (too few diodes), no grasp found, or a break in the chain of grasps (with
        ``on_break="error"``).
    """
    p = params if params is not None else KinematicParams()
    if not isinstance(p, KinematicParams):
        raise TimelineError(f"kinematic_timeline: params must be KinematicParams, got {type(p).__name__}")
    if not (hasattr(rec, "diodes") and hasattr(rec, "t")):
        raise TimelineError(f"kinematic_timeline: expected a Recording, got {type(rec).__name__}")
    src = f"recording {rec.meta.get('source', '')}".rstrip() if hasattr(rec, "meta") else "recording"
    _require_diodes(rec, src)
    rate = rec.rate
    sig = kinematic_signals(rec, p)
    if p.object_markers:
        from .timeline_objects import by_object_markers

        decided = by_object_markers(rec, sig, p, src)
        if decided is not None:
            return _chain(rec, *decided, p, src)
    carried = _carried_runs(rec, sig, p)
    if not carried:
        raise TimelineError(
            f"{src}: no grasp found from the diodes: in no stretch of at least {p.min_grasp_s} s does a hand keep "
            f"its shape (nails fixed relative to the back of the hand) while it moves by {p.carry_m * 100:.0f} cm or "
            "more; check that the nail and back diodes are mapped (dualgrasp info), or give the grasps with "
            "--timeline file --grasps GRASPS.csv")
    kept, rigid, problems = _linked(carried, sig, p, rate)
    if not kept:
        raise TimelineError(f"{src}: no grasp found from the diodes: every stretch in which a hand keeps its shape "
                            "while it moves is a free hand (" + "; ".join(problems) + ")")
    kept, cut = _trimmed_to_rigid(kept, sig, p, rate)
    if cut:
        problems = problems + cut
        rigid = _rigidity_scores(kept, sig, p, rate)
    cands = [HandGrasp(-1, r.hand, r.start, r.end, _fingers(rec, r, sig, p), _confidence(r, s, p))
             for r, s in zip(kept, rigid)]
    return _chain(rec, cands, problems, p, src)


def _chain(rec, cands: list[HandGrasp], problems: list[str], p: KinematicParams, src: str) -> Timeline:
    """The candidates through the FSR path's chain rules, as a :class:`Timeline`."""
    times = np.asarray(rec.t, float)
    tp = TimelineParams(min_grasp_s=p.min_grasp_s, min_overlap_s=p.min_overlap_s, on_break=p.on_break)
    ctx = _Context(f"{src} (kinematic timeline)", times, float(rec.rate), tp)
    dropped: list[HandGrasp] = []
    try:
        short, usable = _split_short(ctx, cands, problems, dropped)
        best = _longest_chain(ctx, usable, short, problems, dropped)
    except TimelineError as exc:  # the chain rules' advice, in this function's parameters
        raise TimelineError(str(exc).replace("TimelineParams(", "KinematicParams(")) from None
    grasps = tuple(dataclasses.replace(g, index=i) for i, g in enumerate(best))
    if len(grasps) == 1:
        problems.append("only one grasp: there is no two-hand state to link grasps")
    if grasps[-1].end == times.size:
        problems.append(f"the last grasp ends at the last frame (t={_t_at(times, times.size - 1):.3f} s): it may "
                        "have gone on after the recording")
    contacts = np.zeros((times.size, 2, len(FINGERS)), bool)
    for g in grasps:
        contacts[g.start:g.end, g.hand] |= g.finger_mask
    held = np.zeros(times.size, bool)
    held[grasps[0].start : max(g.end for g in grasps)] = True
    dropped_t = tuple(sorted((dataclasses.replace(g, index=-1) for g in dropped), key=lambda g: (g.start, g.hand)))
    return Timeline(grasps, overlaps_of(grasps), contacts, held, times.copy(), tuple(problems), dropped_t)
