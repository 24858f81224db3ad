"""The kinematic timeline decided by markers fixed on the object: where they are seen, they decide it outright.

Where a recording has at least three object markers (``Recording.object_markers``, named by the layout's
``[object]`` section) seen together in at least :data:`MIN_FITTED_FRACTION` of its frames (else the diode-only
rule decides), :func:`~dualgrasp_fg.timeline_kinematic.kinematic_timeline` calls
:func:`object_candidates` instead of its diode-only rule (switch it off with ``KinematicParams(object_markers=
False)``). The physics:

- **The object's frame per frame** is the rigid fit of the markers' constellation to their sightings
  (:func:`~dualgrasp_fg.evaluate_markers.marker_reference`: generalised Procrustes with
  :func:`~dualgrasp_fg.geometry.rigid_fit_batch`, sightings beyond its 5 mm gate rejected; a frame without an
  inlier fit has no object frame).
- **A holding hand is fixed in the object's frame.** Its eight rigid diodes (five nails, three back diodes)
  mapped into that frame keep still. The *relative speed* of a hand is the RMS, over its rigid diodes seen, of
  the speed of the diode in the object frame (a local linear fit over ``window_s``); the hand is *fixed* where
  it is below ``still_k`` times its noise floor (measured on the recording as the diode-only rule does: the
  median of the lower Otsu mode of its logarithm). The same bridging as the diode-only rule's still runs
  applies, with the same comparison of the hand's shape (its diodes' pair distances) on both sides of a
  stretch where the hand is unknown (a hand hidden for a moment keeps holding; the diodes' positions in the
  object frame were tried there too, but with the ``high`` noise profile the object frame's own error splits
  grasps at the 2 mm ``shape_tol_m``).
- **Where the object's frame is unknown** (fewer than three markers seen: with three markers, one turned away
  from the cameras is enough, often for a whole grasp or handover), the next evidence stands in, each in units
  of its own noise floor (:func:`stillness`): with :data:`MIN_PAIR_MARKERS` markers seen (outliers gated
  against the constellation's distances, :func:`_gated_markers`), the *pair speed* — the RMS rate of change of
  the distances between the hand's rigid diodes and those markers, constant for a hand fixed to the object and
  needing no fit; with fewer, the hand's shape speed (the diode-only rule's evidence).
- **A held object moves.** A fixed run is a grasp when the object markers give evidence (relative or pair speed)
  in at least :data:`MIN_SEEN_FRACTION` of its frames and the object moves during it by at least ``carry_m``
  (the spread of its markers' positions); a hand fixed to a still object that nobody moves is resting, not
  holding. A hand moving with a fixed shape while the object rests moves in the object's frame: not a grasp,
  whatever its shape does (the diode-only rule cannot tell it from a carrying hand where the other hand holds
  nothing).
- **A handover** is both hands fixed in the object frame at once: the two runs overlap.

Boundaries are the run's ends: where the hand stops, and starts again, moving relative to the object.
**Confidence** in [0, 1]: the geometric mean of the fraction of the run's frames with evidence from the object
markers (relative or pair speed), the fraction of the frames with any evidence in which the hand is fixed (below
``still_k`` x the floor: how well it stays fixed in the object frame), and the carry score ``min(1, extent / (2 carry_m))`` of the object's motion.
The fingers in contact come from the diode-only rule's reach test. The candidates then go through the same
chain rules (the caller's :func:`~dualgrasp_fg.timeline_kinematic._chain`): an object put down and picked up
again is a break in the chain, as on the FSR path.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from .evaluate_markers import MIN_MARKERS, marker_reference
from .geometry import inverse_pose, transform_points
from .layout import HANDS
from .timeline import HandGrasp

__all__ = ["ObjectSignals", "by_object_markers", "fitted_fraction", "has_object_markers", "object_candidates",
           "object_signals"]

#: rigid diodes of a hand seen (in a frame with an object frame) for its relative speed to count as measured
MIN_DIODES = 2
#: a hand's largest per-diode speed is left out of its relative speed where this many diodes are seen
TRIM_FROM = 4
#: object markers seen for the diode-to-marker distances to stand in where there is no object frame
MIN_PAIR_MARKERS = 2
#: a run with evidence from the object markers (a relative or pair speed) in fewer of its frames than this is
#: not a grasp
MIN_SEEN_FRACTION = 0.2
#: at least this fraction of the frames must see three object markers together for them to decide the timeline
MIN_FITTED_FRACTION = 0.25


@dataclasses.dataclass(frozen=True)
class ObjectSignals:
    """What the object-marker rule decides on (hand 0 left, 1 right).

    ``relative_speed [2, T]`` m/s (NaN where not measured), ``noise_floor [2]`` m/s (NaN for a hand never
    measured), ``in_object [2, T, 8, 3]`` m (the rigid diodes in the object's frame, NaN where unknown),
    ``fitted [T]`` (the object frame is known), ``markers [T, M, 3]`` m (the sightings, world frame),
    ``pair_speed [2, T]`` m/s and ``pair_floor [2]`` m/s (the diode-to-marker distances' rate, :func:`_pair_speeds`).
    """

    relative_speed: np.ndarray
    noise_floor: np.ndarray
    in_object: np.ndarray
    fitted: np.ndarray
    markers: np.ndarray
    pair_speed: np.ndarray
    pair_floor: np.ndarray


def has_object_markers(rec) -> bool:
    """The recording's layout names at least three object markers and some frame sees three of them at once."""
    om = getattr(rec, "object_markers", None)
    layout = getattr(rec, "layout", None)
    if om is None or layout is None or len(layout.object_markers) < MIN_MARKERS:
        return False
    seen = np.isfinite(np.asarray(om, float)[..., 0]).sum(axis=1)
    return bool(seen.size and seen.max() >= MIN_MARKERS)


def object_signals(rec, p) -> ObjectSignals:
    """The relative speed of each hand in the object's frame and its noise floor (module docstring); ``p`` a
    :class:`~dualgrasp_fg.timeline_kinematic.KinematicParams`."""
    from .timeline_kinematic import _RIGID, _local_slopes, _noise_floor, _rms_rows, _window

    ref = marker_reference(rec)
    C_T_world = inverse_pose(ref.world_T_marker)  # NaN where there is no fit
    t = np.asarray(rec.t, float)
    P = np.asarray(rec.diodes, float)[:, :, :_RIGID]
    w = _window(p, rec.rate)
    speed = np.full((2, t.size), np.nan)
    floor = np.full(2, np.nan)
    rel = np.full((2, t.size, _RIGID, 3), np.nan)
    for h in range(2):
        q = transform_points(C_T_world, P[:, h])  # [T, 8, 3]
        q[~ref.ok] = np.nan
        rel[h] = q
        s = _local_slopes(q.reshape(t.size, -1), t, w).reshape(t.size, _RIGID, 3)
        v = np.linalg.norm(s, axis=-1)  # NaN where a coordinate's slope is
        speed[h] = _rms_rows(_trimmed(v), np.isfinite(v).sum(axis=1) >= MIN_DIODES)
        floor[h] = _noise_floor(speed[h])
    M = _gated_markers(ref, np.asarray(rec.object_markers, float))
    pair, pair_floor = _pair_speeds(P, M, t, w)
    return ObjectSignals(speed, floor, rel, ref.ok.copy(), M, pair, pair_floor)


def _trimmed(v: np.ndarray) -> np.ndarray:
    """Per-diode speeds ``v [T, K]`` with each row's largest left out (NaN) where at least :data:`TRIM_FROM` are
    seen: a one-diode outlier the conditioning let through is not the hand moving (a hand that moves against
    the object moves several diodes: the whole hand, or its nails as the fingers open)."""
    out = v.copy()
    n = np.isfinite(v).sum(axis=1)
    rows = np.flatnonzero(n >= TRIM_FROM)
    out[rows, np.argmax(np.where(np.isfinite(v[rows]), v[rows], -np.inf), axis=1)] = np.nan
    return out


def _gated_markers(ref, M: np.ndarray) -> np.ndarray:
    """``M [T, M, 3]`` with the outliers NaN: the fit's inliers where it has a fit, elsewhere the sightings whose
    distance to every other one seen matches the constellation within the fit's gate (an outlier burst of one
    of two markers seen drops both)."""
    from .evaluate_markers import OUTLIER_GATE_M

    C = ref.constellation
    cd = np.linalg.norm(C[:, None] - C[None], axis=-1)
    d = np.linalg.norm(M[:, :, None] - M[:, None, :], axis=-1)
    with np.errstate(invalid="ignore"):
        bad = np.abs(d - cd) > OUTLIER_GATE_M  # NaN (unseen) compares False
    keep = np.isfinite(M[..., 0]) & ~bad.any(axis=2)
    keep[ref.ok] = ref.inlier[ref.ok]
    return np.where(keep[..., None], M, np.nan)


def _pair_speeds(P: np.ndarray, M: np.ndarray, t: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """``(pair_speed [2, T], pair_floor [2])``: the RMS rate of change of the distances between each hand's
    rigid diodes ``P [T, 2, 8, 3]`` and the object markers ``M [T, M, 3]`` seen, where at least
    :data:`MIN_PAIR_MARKERS` markers and :data:`MIN_DIODES` diodes are seen (a hand fixed to the object keeps them
    constant, with no rigid fit needed), and its noise floor."""
    from .timeline_kinematic import _local_slopes, _noise_floor, _rms_rows

    speed = np.full((2, t.size), np.nan)
    floor = np.full(2, np.nan)
    n_markers = np.isfinite(M[..., 0]).sum(axis=1)
    for h in range(2):
        D = np.linalg.norm(P[:, h, :, None, :] - M[:, None, :, :], axis=-1).reshape(t.size, -1)
        s = _local_slopes(D, t, w)
        ok = (np.isfinite(s).sum(axis=1) >= MIN_DIODES * MIN_PAIR_MARKERS) & (n_markers >= MIN_PAIR_MARKERS)
        speed[h] = _rms_rows(s, ok)
        floor[h] = _noise_floor(speed[h])
    return speed, floor


def stillness(sig: ObjectSignals, kin_sig, h: int) -> np.ndarray:
    """``[T]`` hand ``h``'s speed in units of its noise floor: relative to the object where the object's frame
    and the hand are seen, else its pair speed (diodes to the markers seen), else its shape speed (the diode-only
    rule's evidence); NaN where none is known."""
    z = sig.relative_speed[h] / sig.noise_floor[h]
    if np.isfinite(sig.pair_floor[h]):
        z = np.where(np.isfinite(z), z, sig.pair_speed[h] / sig.pair_floor[h])
    if np.isfinite(kin_sig.noise_floor[h]):
        z = np.where(np.isfinite(z), z, kin_sig.shape_speed[h] / kin_sig.noise_floor[h])
    return z


def _run_grasp(sig: ObjectSignals, z: np.ndarray, h: int, a: int, b: int, p) -> tuple[float, float, float]:
    """``(seen, fixed, extent)`` of hand ``h``'s run ``[a, b)``: the fraction of its frames with evidence from the
    object markers (a relative or pair speed), the fraction of the frames with any evidence (``z`` finite) in which the hand is
    still, and how far the object moved (m)."""
    from .timeline_kinematic import _extent

    seen = float((np.isfinite(sig.relative_speed[h, a:b]) | np.isfinite(sig.pair_speed[h, a:b])).mean())
    zz = z[a:b]
    known = np.isfinite(zz)
    fixed = float((zz[known] < p.still_k).mean()) if known.any() else 0.0
    return seen, fixed, _extent(sig.markers[a:b])


def object_candidates(rec, p, kin_sig) -> tuple[list[HandGrasp], list[str]]:
    """``(candidate grasps, notes)`` of ``rec`` decided by its object markers (module docstring); ``p`` the
    :class:`~dualgrasp_fg.timeline_kinematic.KinematicParams`, ``kin_sig`` the diode-only signals (for the
    finger rule). No candidates (an empty list) when no hand is fixed in the object frame while it moves."""
    from .timeline_kinematic import _fingers, _Run, _still_runs

    sig = object_signals(rec, p)
    rate = rec.rate
    cands: list[HandGrasp] = []
    notes: list[str] = []
    for h in range(2):
        z = stillness(sig, kin_sig, h)
        if not np.isfinite(z).any():  # a hand never seen (a one-glove recording)
            continue
        flat = kin_sig.distances[h]  # the hand's shape, compared across a stretch where it is unknown
        for a, b in _still_runs(z, flat, 1.0, p, rate):
            if b - a < p.min_grasp_s * rate:
                continue
            seen, fixed, ext = _run_grasp(sig, z, h, a, b, p)
            if ext < p.carry_m:
                if ext < 0.5 * p.carry_m and (b - a) >= 2 * p.min_grasp_s * rate:
                    notes.append(f"the {HANDS[h]} hand is fixed in the object's frame over frames {a}-{b} while the "
                                 "object rests (its markers move by "
                                 f"{ext * 1e3:.0f} mm): resting, not a grasp")
                continue
            if seen < MIN_SEEN_FRACTION:
                notes.append(f"a still run of the {HANDS[h]} hand (frames {a}-{b}) has evidence from the object "
                             f"markers in {100 * seen:.0f} % of its frames: no evidence that it holds the object, dropped")
                continue
            run = _Run(h, a, b, seen, ext)
            carry = min(1.0, ext / (2.0 * p.carry_m))
            conf = float(np.clip((max(seen, 0.0) * fixed * carry) ** (1.0 / 3.0), 0.0, 1.0))
            cands.append(HandGrasp(-1, h, a, b, _fingers(rec, run, kin_sig, p), conf))
    cands.sort(key=lambda g: (g.start, g.hand))
    return cands, notes


def fitted_fraction(rec) -> float:
    """The fraction of frames in which at least three object markers are seen together (before the fit)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        seen = np.isfinite(np.asarray(rec.object_markers, float)[..., 0]).sum(axis=1)
    return float((seen >= MIN_MARKERS).mean()) if seen.size else 0.0


def by_object_markers(rec, kin_sig, p, src: str) -> tuple[list[HandGrasp], list[str]] | None:
    """``(candidates, notes)`` for the chain rules where the object markers decide the timeline, None where they
    cannot (fewer than three named, or three seen together in less than :data:`MIN_FITTED_FRACTION` of the
    frames: the diode-only rule decides); a :class:`~dualgrasp_fg.errors.TimelineError` when they decide that
    nobody holds the object."""
    from .errors import TimelineError

    if not has_object_markers(rec) or fitted_fraction(rec) < MIN_FITTED_FRACTION:
        return None
    cands, notes = object_candidates(rec, p, kin_sig)
    if not cands:
        raise TimelineError(
            f"{src}: no grasp found from the object markers: in no stretch of at least {p.min_grasp_s} s is a hand "
            f"fixed in the object's frame while the object moves by {p.carry_m * 100:.0f} cm or more; check the "
            "layout's [object] markers (a rigid set on the object), or decide from the diodes alone with "
            "KinematicParams(object_markers=False)")
    return cands, notes
