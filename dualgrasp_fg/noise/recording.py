"""Whole recordings: the gloves' back-of-hand sets, named clusters, a calibration session's still frames,
and named marker tracks read through any glove reader. See the package docstring."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._arrays import runs
from ..errors import RecordingError
from ..layout import BACK1, BACK2, BACK3, DIODE_ROLES, HAND_PREFIX, HANDS, RIGID_ROLES, GloveLayout, role_name
from .model import NoiseParams, figures, json_number
from .sets import (
    SetNoise,
    frame_interval,
    measure_set,
    outlier_mask,
    per_marker,
    set_lag_sums,
    standardised,
)

__all__ = ["NoiseReport", "measure_tracks", "measure_recording", "measure_calibration", "glove_sets", "grasp_sets",
           "marker_tracks"]


@dataclasses.dataclass(frozen=True)
class NoiseReport:
    """Everything :func:`measure_recording` (or :func:`measure_tracks`) found.

    Attributes
    ----------
    source : str
    frames : int
    rate_hz : float
    sets : tuple of SetNoise
        The rigid-fit sets (gloves' back-of-hand diodes, named clusters).
    calibration : tuple of SetNoise
        Per hand, the still frames of the calibration session (empty without one).
    notes : tuple of str
    """

    source: str
    frames: int
    rate_hz: float
    sets: tuple[SetNoise, ...]
    calibration: tuple[SetNoise, ...] = ()
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"format": "dualgrasp-noise", "version": 1, "units": "m, s", "source": self.source,
                "frames": self.frames, "rate_hz": json_number(self.rate_hz),
                "model": "white + first-order Gauss-Markov (AR(1)) per marker axis, fitted to the residual "
                         "autocovariance, corrected for the rigid fit's absorbed degrees of freedom",
                "sets": [s.to_dict() for s in self.sets],
                "calibration": [s.to_dict() for s in self.calibration], "notes": list(self.notes)}


# -- whole recordings -------------------------------------------------------------------------------------
def measure_tracks(t: np.ndarray, tracks: Mapping[str, np.ndarray], sets: Mapping[str, Sequence[str]],
                   params: NoiseParams | None = None, source: str = "", kind: str = "cluster") -> NoiseReport:
    """Measure named rigid sets of marker tracks (any reader's output; no Recording needed).

    Parameters
    ----------
    t : (T,) array
        Seconds.
    tracks : dict of str to (T, 3) array
        Metres, NaN where unseen.
    sets : dict of str to sequence of str
        Set name to its markers' names (at least 3 each), e.g. ``{"pillow": ["pillow_top", ...]}``.
    params : NoiseParams, optional
    source : str
        Named in the report.

    Raises
    ------
    RecordingError
        A set with fewer than 3 markers, a marker not in ``tracks``, a track of the wrong shape.
    """
    t = np.asarray(t, float)
    dt = frame_interval(t)
    out = []
    for name, members in sets.items():
        members = list(members)
        if len(members) < 3:
            raise RecordingError(f"set {name!r}: a rigid set needs at least 3 markers, got {members}")
        missing = [m for m in members if m not in tracks]
        if missing:
            raise RecordingError(f"set {name!r}: marker(s) {', '.join(missing)} not found; the recording has "
                                 f"{', '.join(sorted(tracks)) or 'no named markers'}")
        pts = np.stack([np.asarray(tracks[m], float) for m in members], axis=1)
        if pts.shape != (t.size, len(members), 3):
            raise RecordingError(f"set {name!r}: tracks must be [{t.size}, 3] metres, got {list(pts.shape)}")
        out.append(measure_set(name, t, pts, members, kind, params))
    return NoiseReport(source=source, frames=int(t.size), rate_hz=1.0 / dt, sets=tuple(out))


def glove_sets(rec) -> dict[str, list[str]]:
    """The gloves' back-of-hand sets of a Recording, ``{"left back": ["L_BACK1", ...]}``, for the hands whose
    three back diodes are all seen somewhere (names: the layout's first name of each role)."""
    out = {}
    for h in range(2):
        if all(rec.visible[:, h, r].any() for r in (BACK1, BACK2, BACK3)):
            out[f"{HANDS[h]} back"] = [_role_label(rec.layout, h, r) for r in (BACK1, BACK2, BACK3)]
    return out


def _role_label(layout: GloveLayout, h: int, r: int) -> str:
    names = layout.markers[h][r]
    return names[0] if names else f"{HAND_PREFIX[h]}_{DIODE_ROLES[r]}"


def measure_recording(rec, clusters: Mapping[str, Sequence[str]] | None = None,
                      tracks: Mapping[str, np.ndarray] | None = None,
                      params: NoiseParams | None = None) -> NoiseReport:
    """Measure a Recording: its gloves' back-of-hand sets, the object's markers (the layout's ``[object]`` section)
    as one set, the named clusters, its calibration's still frames.

    Parameters
    ----------
    rec : Recording
    clusters : dict of str to sequence of str, optional
        Rigid clusters by marker name. A name is looked up in ``tracks`` first, then among the glove diodes'
        names in the recording's layout (e.g. ``"R_THUMB"`` or a lab's name for it).
    tracks : dict of str to (T, 3) array, optional
        Metres, marker tracks at ``rec.t`` that are not glove diodes (:func:`marker_tracks`).
    params : NoiseParams, optional
    """
    p = params or NoiseParams()
    named = {_role_label(rec.layout, h, r): rec.diodes[:, h, r] for h in range(2) for r in range(len(DIODE_ROLES))}
    gloves = measure_tracks(rec.t, named, glove_sets(rec), p, kind="glove")
    sets = list(gloves.sets)
    objects = {}
    if rec.object_markers is not None:
        objects = dict(zip(rec.layout.object_marker_names(), np.moveaxis(rec.object_markers, 1, 0)))
        if len(objects) >= 3:  # the object's own markers: a rigid set if the object is rigid
            sets += measure_tracks(rec.t, objects, {"object": list(objects)}, p).sets
    if clusters:
        pool = {**named, **objects, **dict(tracks or {})}
        sets += measure_tracks(rec.t, pool, clusters, p).sets
    notes = []
    if rec.fsr is not None:
        grasp, gnotes = grasp_sets(rec, p)
        sets += grasp
        notes += gnotes
    if not glove_sets(rec):
        notes.append("no glove has all three back-of-hand diodes (BACK1..3) seen: no glove set")
    calib: tuple[SetNoise, ...] = ()
    if rec.calibration is not None:
        calib, cnotes = measure_calibration(rec.calibration, rec.layout, p)
        notes += cnotes
    return NoiseReport(source=str(rec.meta.get("source", "")), frames=rec.n_frames, rate_hz=gloves.rate_hz,
                       sets=tuple(sets), calibration=calib, notes=tuple(notes))


def grasp_sets(rec, params: NoiseParams | None = None) -> tuple[list[SetNoise], list[str]]:
    """Each hand's rigid diodes (nails and back, not the wrist) while it grasps, one shape per grasp.

    Assumption A2 (the paper): the hand is rigid while it grasps — its fingers hold their places on the
    object. The grasps come from the FSR timeline (:func:`~dualgrasp_fg.timeline.build_timeline`); the verdict
    tests A2 on the recording: a hand whose fingers shift inside its grasps is not rigid.
    """
    from ..errors import DualgraspError
    from ..timeline import build_timeline, detect_contacts

    try:
        timeline = build_timeline(rec, detect_contacts(rec))
    except DualgraspError as exc:
        return [], [f"no grasp sets: the grasp timeline cannot be built ({exc})"]
    out = []
    for h in range(2):
        segments = [(g.start, g.end) for g in timeline.grasps if g.hand == h]
        roles = [r for r in RIGID_ROLES if rec.visible[:, h, r].any()]
        if not segments or len(roles) < 3:
            continue
        out.append(measure_set(f"{HANDS[h]} grasp", rec.t, rec.diodes[:, h, roles],
                               [_role_label(rec.layout, h, r) for r in roles], "grasp", params, segments))
    return out, []


# -- still frames of a calibration session ----------------------------------------------------------------
def _still_stretches(session, h: int, params: NoiseParams) -> list[tuple[int, int]]:
    """Trimmed frame ranges in which a finger of hand ``h`` presses on the table (its FSR says so)."""
    from ..timeline import detect_contacts

    contacts = detect_contacts(session)
    s, e = runs(np.asarray(contacts[:, h].any(axis=1), bool))
    out = []
    for a, b in zip(s, e):
        cut = int(math.floor(params.still_trim * (b - a)))
        if b - a - 2 * cut >= params.min_still_frames:
            out.append((int(a + cut), int(b - cut)))
    return out


def _still_residuals(x: np.ndarray, stretches: Sequence[tuple[int, int]], n_mads: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals of diodes ``x`` ``[T, k, 3]`` about their mean in each stretch, ``kept = 1 - 1/n`` and the
    outliers ``[T, k]`` (:func:`~dualgrasp_fg.noise.sets.outlier_mask`, left out of the means and residuals)."""
    bad = np.zeros(x.shape[:2], bool)
    for _ in range(2):  # the second pass: means without the outliers the first pass found
        y = np.where(bad[..., None], np.nan, x)
        r = np.full(x.shape, np.nan)
        kept = np.full(x.shape, np.nan)
        for a, b in stretches:
            seg = y[a:b]
            v = np.isfinite(seg)
            n = v.sum(axis=0)
            mean = np.where(n > 0, np.where(v, seg, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)
            ok = v & (n >= 2)
            r[a:b] = np.where(ok, seg - mean, np.nan)
            kept[a:b] = np.where(ok, 1.0 - 1.0 / np.maximum(n, 1), np.nan)
        bad |= outlier_mask(standardised(r, kept), n_mads) & np.isfinite(r[..., 0])
    return np.where(bad[..., None], np.nan, r), np.where(bad[..., None], np.nan, kept), bad


def measure_calibration(session, layout: GloveLayout, params: NoiseParams | None = None
                        ) -> tuple[tuple[SetNoise, ...], list[str]]:
    """White and slow figures of each hand's rigid diodes from a calibration session's still frames.

    Parameters
    ----------
    session : CalibrationSession
        With FSR readings (the presses are found from them).
    layout : GloveLayout
        For the diodes' names.
    params : NoiseParams, optional

    Returns
    -------
    sets : tuple of SetNoise
        One per hand with still stretches (``kind="still"``, ``rigid=None``).
    notes : list of str
    """
    p = params or NoiseParams()
    if getattr(session, "fsr", None) is None:
        return (), ["the calibration session has no FSR readings: its still frames cannot be found"]
    dt = frame_interval(session.t)
    x_all = np.asarray(session.diodes, float)
    out, notes = [], []
    for h in range(2):
        stretches = _still_stretches(session, h, p)
        if not stretches:
            notes.append(f"calibration session: the {HANDS[h]} hand has no press of {p.min_still_frames} frames")
            continue
        roles = [r for r in RIGID_ROLES if np.isfinite(x_all[:, h, r, 0]).any()]
        x = x_all[:, h, roles]
        r, kept, bad = _still_residuals(x, stretches, p.outlier_mads)
        seen = np.all(np.isfinite(x), axis=-1)
        fitted = np.isfinite(kept[..., 0]) | bad
        T = len(r)
        # the mean over a press is a projection in time, not across coordinates: P is diagonal, sqrt(kept) so
        # that a pair's product is the kept fraction
        proj = np.sqrt(np.nan_to_num(kept.reshape(T, -1)))[:, :, None] * np.eye(3 * len(roles))
        sums = set_lag_sums(r, proj, dt, p, stretches)
        lengths = [b - a for a, b in stretches]
        markers = per_marker([_role_label(layout, h, q) for q in roles], seen, r, kept, sums, bad, fitted, dt, p,
                             lengths)
        fig = figures(sums, r.reshape(T, -1), kept.reshape(T, -1), dt, p, segment_lengths=lengths)
        frames = sum(b - a for a, b in stretches)
        dof = int(round(3 * len(roles) * (1 - len(stretches) / max(frames, 1))))
        out.append(SetNoise(name=f"{HANDS[h]} still", kind="still", markers=markers, figures=fig,
                            frames_used=frames, residual_dof=dof,
                            outlier_rate=float(bad.sum() / max(int(fitted.sum()), 1)), rigid=None,
                            reason=f"{len(stretches)} presses of {min(lengths)}-{max(lengths)} frames; diodes about "
                                   "their mean in each press, the model fitted to what that mean removal leaves"))
    return tuple(out), notes


# -- reading named marker tracks through any glove reader -------------------------------------------------
def marker_tracks(read: Callable[..., Any], path: str | Path, names: Sequence[str], layout: GloveLayout | None = None
                  ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Named marker tracks of a file, read through a glove reader (``read(path, layout=...)``, e.g.
    ``drivers.c3d.read``), in batches of 18 names mapped onto the 2 x 9 diode slots of a layout made for it.

    The library's readers keep only the glove diodes a layout names; this lets any of them return other
    markers too, converted like the diodes (metres, the layout's up axis onto +z).

    Parameters
    ----------
    read : callable
        ``read(path, layout=GloveLayout) -> Recording``.
    path : str or Path
    names : sequence of str
        Marker names as the file spells them.
    layout : GloveLayout, optional
        Only its ``up_axis`` is used (default ``"z"``).

    Returns
    -------
    t : (T,) ndarray
        Seconds.
    tracks : dict of str to (T, 3) ndarray
        Metres, NaN where unseen; a name the file does not have is absent.
    """
    up = layout.up_axis if layout is not None else "z"
    names = list(dict.fromkeys(names))
    slots = [(h, r) for h in range(2) for r in range(len(DIODE_ROLES))]
    t = np.zeros(0)
    tracks: dict[str, np.ndarray] = {}
    for i in range(0, len(names), len(slots)):
        batch = dict(zip(slots, names[i: i + len(slots)]))
        markers = tuple(tuple((batch[(h, r)],) if (h, r) in batch else () for r in range(len(DIODE_ROLES)))
                        for h in range(2))
        fsr = tuple(tuple(() for _ in range(5)) for _ in range(2))
        rec = read(path, layout=GloveLayout(markers=markers, fsr=fsr, up_axis=up, name="noise: marker tracks"))
        t = np.asarray(rec.t, float)
        found = dict(item.split("=", 1) for item in rec.meta.get("markers_found", "").split(",") if "=" in item)
        for (h, r), n in batch.items():
            if role_name(h, r) in found or (not found and rec.visible[:, h, r].any()):
                tracks[n] = np.array(rec.diodes[:, h, r])
    return t, tracks
