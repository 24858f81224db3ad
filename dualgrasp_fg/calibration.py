"""Glove calibration (Section III-B.3): from nail diodes to fingertip contact points.

The diodes sit on the finger nails, so a tracked nail position ``f`` lies an offset ``d`` (8–14 mm for a
human finger) away from the real contact point ``f'`` on the object, across the fingertip (paper, Fig. 5).

- :func:`contact_points` turns one grasp's nail positions into contact points, given the per-finger offsets.
- The offsets come from a table-touch session (see the functions below, added by the front end), or the
  documented :data:`DEFAULT_OFFSETS` where no calibration session exists.

The direction in which the offset is removed is not measured by the gloves; this library takes it from the
grasp itself (see :func:`contact_points`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._arrays import runs
from .errors import CalibrationError, DualgraspError
from .layout import FINGERS, HANDS, NAIL

__all__ = [
    "DEFAULT_OFFSETS",
    "contact_points",
    "offset_directions",
    "contact_model_covariance",
    "direction_error_moments",
    "CONTACT_DIRECTION_STD",
    "RULE_ERRORS",
    "rule_across_row",
    "rule_direction_moments",
    "DEFAULT_OFFSET_STD",
    "GloveCalibration",
    "RECOMMENDED_PRESSES",
    "calibrate",
    "offset_error_m",
]

#: Nail-diode-to-pad distances [2, 5] in metres (left, right x thumb..little) used when a recording has no
#: calibration session: 11 mm, the middle of the 8–14 mm range of adult fingertip thickness (nail plate plus
#: pulp) that the glove design allows. Expect up to ~3 mm contact error per finger from this default.
DEFAULT_OFFSETS = np.full((2, len(FINGERS)), 0.011)
DEFAULT_OFFSETS.setflags(write=False)


def offset_directions(nails: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """Unit directions ``[5, 3]`` from each nail diode towards its finger's pad (NaN where not applicable).

    In a precision grasp (A4) the pads press towards the inside of the grasp. With the thumb in the atom,
    the grasp's middle points ``m_j = (f_thumb + f_j) / 2`` (eq. 10) give the grasp center ``c`` (eq. 11)
    and direction ``D`` (their first principal component): each pad faces ``c`` across the grasp, so the
    direction is ``c - f``, with its component along ``D`` removed (the finger row runs along ``D``; the
    squeeze is across it) when the middle points are clearly elongated. Without the thumb, the centroid of
    the contacting nails takes the place of ``c``.

    Parameters
    ----------
    nails : (5, 3) array
        Nail diode positions of one grasp (any frame), NaN for unseen fingers.
    fingers : (5,) bool array
        Fingers in contact.
    """
    nails = np.asarray(nails, dtype=float)
    fingers = np.asarray(fingers, dtype=bool) & np.all(np.isfinite(nails), axis=1)
    out = np.full((5, 3), np.nan)
    idx = np.flatnonzero(fingers)
    if idx.size < 2:
        return out
    D = None
    if fingers[0] and idx.size >= 2:
        others = idx[idx != 0]
        mids = (nails[0] + nails[others]) / 2
        c = mids.mean(axis=0)
        if len(mids) >= 2:
            X = mids - c
            _, s, vt = np.linalg.svd(X, full_matrices=False)
            # elongated: the first principal spread clearly dominates the second
            if s[0] > 1e-6 and (len(s) < 2 or s[1] < 0.5 * s[0]):
                D = vt[0]
    else:
        c = nails[idx].mean(axis=0)
    for j in idx:
        v = c - nails[j]
        if D is not None:
            v = v - (v @ D) * D
        n = np.linalg.norm(v)
        if n > 1e-9:
            out[j] = v / n
    return out


def contact_points(nails: np.ndarray, fingers: np.ndarray, offsets: np.ndarray,
                   directions: np.ndarray | None = None) -> np.ndarray:
    """Estimated contact points f' ``[5, 3]`` of one grasp (NaN for fingers not in contact or unseen).

    ``f'_j = f_j + d_j u_j`` with ``d_j = offsets[j]`` (metres) and ``u_j`` the given unit pad ``directions``
    ``[5, 3]`` (e.g. from the object's surface, :func:`dualgrasp_fg.contact_surface.surface_directions`) or, by
    default, the paper's rule :func:`offset_directions`. The rule works in any frame (object or world): it uses
    only the relative positions of the nails.
    """
    u = offset_directions(nails, fingers) if directions is None else np.asarray(directions, float)
    return np.asarray(nails, float) + np.asarray(offsets, float)[:, None] * u


# ---------------------------------------------------------------------------------------------------------
# table-touch calibration (Section III-B.3; issue 4, point 4)

#: Angular uncertainty (rad, 1 sigma) of :func:`offset_directions`: the pad direction is taken from the grasp's
#: geometry, not measured; 0.25 rad (14 degrees) is a middle value of the rule's error over object shapes
#: (docs/frontend-notes.md).
CONTACT_DIRECTION_STD = 0.25
#: Offset uncertainty (m, 1 sigma) when no calibration session gave the offsets: adult fingertips span
#: 8–14 mm (uniform: sigma = 6 mm / sqrt(12)).
DEFAULT_OFFSET_STD = 0.0017


def contact_model_covariance(nails: np.ndarray, fingers: np.ndarray, offsets: np.ndarray,
                             offset_std: float | np.ndarray = DEFAULT_OFFSET_STD,
                             direction_std: float | np.ndarray = CONTACT_DIRECTION_STD,
                             directions: np.ndarray | None = None,
                             direction_moment: np.ndarray | None = None) -> np.ndarray:
    """Covariance ``[5, 3, 3]`` of the error of :func:`contact_points` itself, beyond that of the nails.

    ``f' = f + d u``: an offset error ``delta d ~ N(0, offset_std²)`` moves the contact along ``u``, a direction
    error of ``direction_std`` radians (one value, or one per finger) moves it by ``d * direction_std`` across
    ``u``: ``Sigma = offset_std² u uᵀ + (d direction_std)² (I - u uᵀ)`` (first order). ``directions`` as in
    :func:`contact_points`. Add it to the propagated nail covariance to get an honest contact covariance. NaN
    rows where there is no contact.

    ``direction_moment`` ``[5, 3, 3]`` (optional): the second moment ``M = E[(u_true - u)(u_true - u)ᵀ]`` of the
    direction's error (:func:`rule_direction_moments`); where its row is finite it replaces the first-order
    term: ``Sigma = offset_std² u uᵀ + d² M``, which also holds for large errors (a direction 90° off moves the
    contact by ``d`` towards the nail as well as ``d`` across).

    With given ``directions`` (a surface fit's, whose uncertainty can be anything up to none at all) the angular
    error is taken as a von Mises-Fisher scatter of concentration ``1 / direction_std²`` and the term is its
    second moment (:func:`direction_error_moments`): the first-order term while the angle is small, and for a
    direction not known at all that of a uniform one, ``d² (I/3 + u uᵀ)``. A direction error moves the contact
    by at most ``2 d``; the first-order term grows without bound.
    """
    u = offset_directions(nails, fingers) if directions is None else np.asarray(directions, float)
    d = np.asarray(offsets, float).reshape(5)
    so = np.broadcast_to(np.asarray(offset_std, float), (5,))
    sd = np.broadcast_to(np.asarray(direction_std, float), (5,))
    M = np.full((5, 3, 3), np.nan) if direction_moment is None else np.asarray(direction_moment, float)
    out = np.full((5, 3, 3), np.nan)
    for j in range(5):
        if not np.all(np.isfinite(u[j])):
            continue
        P = np.outer(u[j], u[j])
        if np.all(np.isfinite(M[j])):
            out[j] = so[j] ** 2 * P + d[j] ** 2 * M[j]
        elif directions is not None and not np.isnan(sd[j]):
            across, along = direction_error_moments(float(sd[j]))
            out[j] = so[j] ** 2 * P + d[j] ** 2 * (across * (np.eye(3) - P) + along * P)
        elif np.isfinite(sd[j]):
            out[j] = so[j] ** 2 * P + (d[j] * sd[j]) ** 2 * (np.eye(3) - P)
    return out


def direction_error_moments(std: float) -> tuple[float, float]:
    """``(across, along)``: the second moment of ``u_true - u`` across ``u`` (per axis) and along it, for a unit
    direction scattered about ``u`` by a von Mises-Fisher distribution of concentration ``k = 1 / std²``.

    With ``A = coth k - 1/k`` (the mean cosine), ``E[sin² θ] = 2 A / k`` and ``E[(1 - cos θ)²] = 2 - 2 A - 2 A / k``:
    ``(std², 2 std⁴)`` to leading order for a small ``std``, ``(1/3, 4/3)`` (a uniform direction) as ``std``
    grows without bound.
    """
    if np.isnan(std):
        return float("nan"), float("nan")
    if std < 0:
        raise CalibrationError(f"direction_error_moments: the angular std must be >= 0 radians, got {std!r}")
    if std == 0:
        return 0.0, 0.0
    if not np.isfinite(std):
        return 1.0 / 3.0, 4.0 / 3.0
    k = 1.0 / std**2
    if k > 50.0:                    # coth k = 1 to rounding: the series, without the cancellation
        return (1.0 - 1.0 / k) / k, 2.0 / k**2
    if k < 1e-4:
        return 1.0 / 3.0 - k**2 / 45.0, 4.0 / 3.0 - 2.0 * k / 3.0
    A = 1.0 / np.tanh(k) - 1.0 / k
    return float(A / k), float(2.0 - 2.0 * A - 2.0 * A / k)


#: How the paper rule's direction error is modelled (``ContactUncertainty.rule_error``): ``"fixed"`` one angular
#: uncertainty for every contact (:data:`CONTACT_DIRECTION_STD`, the first-order model); ``"geometry"`` that angle
#: with its pull along the pad, except where the grasp's geometry leaves the rule no way to tell the direction
#: (:func:`rule_across_row`);
#: ``"calibrated"`` as ``"geometry"``, with the angular error's moments measured on the recording itself
#: (:func:`dualgrasp_fg.contact_surface.rule_error_from_comparisons`).
RULE_ERRORS = ("fixed", "geometry", "calibrated")


def rule_across_row(nails: np.ndarray, fingers: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Where :func:`offset_directions` cannot tell the pad direction: ``(mask [5] bool, row direction [3])``.

    Without the thumb's nail (the thumb not in contact, or its diode seen too rarely to be estimated) the rule
    takes the contacting nails' centroid for the grasp's centre; when those nails lie in a row (their second
    principal spread under half the first, as the rule's own elongation test; always so for two nails), each
    ``c - f`` runs along the row, while a pad faces across its finger row (the neighbouring fingers lie along
    it): the rule's direction is then about 90° off, whichever way across the row the pad faces. Such contacts
    are flagged, with the row's unit direction (None when none is flagged).
    """
    nails = np.asarray(nails, dtype=float)
    fm = np.asarray(fingers, dtype=bool) & np.all(np.isfinite(nails), axis=1)
    idx = np.flatnonzero(fm)
    mask = np.zeros(5, bool)
    if fm[0] or idx.size < 2:
        return mask, None
    X = nails[idx] - nails[idx].mean(axis=0)
    _, s, vt = np.linalg.svd(X, full_matrices=False)
    if s[0] <= 1e-6 or (len(s) >= 2 and s[1] >= 0.5 * s[0]):
        return mask, None
    mask[idx] = True
    return mask, vt[0]


def rule_direction_moments(nails: np.ndarray, fingers: np.ndarray, direction_std: float | np.ndarray,
                           mode: str = "geometry", sin2: float | None = None,
                           chord2: float | None = None, directions: np.ndarray | None = None) -> np.ndarray:
    """Second moments ``M = E[(u_true - u)(u_true - u)ᵀ]`` ``[5, 3, 3]`` of the paper rule's direction error, for
    :func:`contact_model_covariance` (NaN rows where there is no contact).

    A rule failure is not a Gaussian scatter: its errors reach 90°. A covariance cannot hold their shape, but it
    can hold their second moment, which is what makes the NEES (``eᵀ Σ⁻¹ e``) honest on average and the GOBB
    margins wide enough; the along-``u`` part ``E[(1 - cos θ)²]`` (a large error also pulls the contact towards
    the nail) is kept.

    - ``mode="fixed"``: ``direction_std² (I - u uᵀ)``, the first-order model of one angular uncertainty.
    - ``mode="geometry"``: the same with its along-``u`` part, ``2 σ⁴ u uᵀ + σ² (I - u uᵀ)`` (``σ`` =
      ``direction_std``: a Rayleigh angle's ``E[(1 - cos θ)²]``; a direction off by ``θ`` also pulls the contact
      ``d (1 - cos θ)`` towards the nail, which a calibrated offset's small uncertainty does not cover), except at
      :func:`rule_across_row` contacts: the pad faces somewhere across
      the row ``D``, each way alike, so ``u_true`` is taken uniform on the circle across ``D``:
      ``M = (I - D Dᵀ) / 2 + u uᵀ`` (its mean is zero).
    - ``mode="calibrated"``: as ``"geometry"``, with ``M = chord2 u uᵀ + (sin2 / 2)(I - u uᵀ)`` elsewhere, from
      the angle ``θ`` 's measured moments ``sin2 = E[sin² θ]`` and ``chord2 = E[(1 - cos θ)²]`` (isotropic across
      ``u``; :func:`dualgrasp_fg.contact_surface.rule_error_from_comparisons`).

    ``directions`` ``[5, 3]`` (optional): the directions used where they are not the rule's (a surface fit's at a
    :func:`rule_across_row` contact, whose fit was checked against the rule's wrong direction), ``u`` above.
    """
    if mode not in RULE_ERRORS:
        raise CalibrationError(f"rule_direction_moments: mode must be one of {', '.join(RULE_ERRORS)}, got {mode!r}")
    if mode == "calibrated" and (sin2 is None or chord2 is None):
        raise CalibrationError("rule_direction_moments: mode='calibrated' needs the measured sin2 and chord2")
    s2, c2 = float(sin2 or 0.0), float(chord2 or 0.0)
    u = offset_directions(nails, fingers)
    if directions is not None:
        given = np.asarray(directions, float)
        u = np.where(np.all(np.isfinite(given), axis=1)[:, None], given, u)
    sd = np.broadcast_to(np.asarray(direction_std, float), (5,))
    row, D = rule_across_row(nails, fingers) if mode != "fixed" else (np.zeros(5, bool), None)
    out = np.full((5, 3, 3), np.nan)
    for j in np.flatnonzero(np.all(np.isfinite(u), axis=1)):
        P = np.outer(u[j], u[j])
        if row[j] and D is not None:
            out[j] = 0.5 * (np.eye(3) - np.outer(D, D)) + P
        elif mode == "calibrated":
            out[j] = c2 * P + 0.5 * s2 * (np.eye(3) - P)
        elif mode == "geometry":
            # a Rayleigh angle of sd per axis: E[sin² θ] = 2 sd², E[(1 - cos θ)²] = 2 sd⁴ (to leading order)
            out[j] = 2 * sd[j] ** 4 * P + sd[j] ** 2 * (np.eye(3) - P)
        else:
            out[j] = sd[j] ** 2 * (np.eye(3) - P)
    return out


#: nail-diode distances to the table outside this range (metres) mean a wrong plane, unit or session
_PLAUSIBLE = (0.002, 0.040)

#: Presses per finger of the recommended table-touch protocol (README, "Glove calibration"): 12 rounds of
#: thumb-to-little presses, each held about half a second, both hands at once (about 100 s). A press's error
#: (the pad's compression, the tracker's slowly varying error) is nearly constant through it and independent
#: between presses, so the offset's error falls as 1/sqrt(presses); 12 rounds keep every finger within about
#: 0.5 mm (README; docs/frontend-notes.md).
RECOMMENDED_PRESSES = 12


@dataclasses.dataclass(frozen=True)
class GloveCalibration:
    """Per-finger nail-diode-to-contact offsets from a table-touch session.

    Attributes
    ----------
    offsets : (2, 5) array, metres
        ``offsets[hand, finger]``: distance from the nail diode to the pad's contact point (the ``d_j`` of
        :func:`contact_points`); :data:`DEFAULT_OFFSETS` for a finger that never touched.
    std : (2, 5) array, metres
        Standard deviation of the touches' values (each touch's median nail-to-plane distance) about their
        mean — the press-to-press scatter; NaN for a finger with fewer than two touches. The offset's standard
        error is ``std / sqrt(n_touches)`` (:attr:`stderr`).
    n_touches : (2, 5) int
        Number of separate touches (FSR contact runs as long as at least half the finger's median one) used.
    plane : (4,) array
        The table plane ``[a, b, c, d]`` (unit normal) the distances were taken to.
    notes : tuple of str
        What fell back to a default, and why.
    """

    offsets: np.ndarray
    std: np.ndarray
    n_touches: np.ndarray
    plane: np.ndarray
    notes: tuple[str, ...] = ()

    @property
    def stderr(self) -> np.ndarray:
        """``[2, 5]`` metres: standard error of each offset, ``std / sqrt(n_touches)`` (NaN where defaulted)."""
        return _stderr(self.std, self.n_touches)

    def __post_init__(self) -> None:
        for k, dt in (("offsets", float), ("std", float), ("n_touches", np.int64), ("plane", float)):
            a = np.array(getattr(self, k), dtype=dt, copy=True)
            a.setflags(write=False)
            object.__setattr__(self, k, a)


def _plane_of(session, plane) -> np.ndarray:
    from .recording import normalise_plane

    src = plane if plane is not None else getattr(session, "plane", None)
    if src is None:
        raise CalibrationError(
            "calibration session: no table plane; give its equation a,b,c,d (a x + b y + c z + d = 0, metres, "
            "the mocap's world frame), e.g. --table-plane 0,0,1,0 for a table at z = 0"
        )
    try:
        return normalise_plane(src, "calibration table plane")
    except DualgraspError as exc:
        raise CalibrationError(str(exc)) from None


def calibrate(session, plane=None, contacts: np.ndarray | None = None, params=None,
              trim: float = 0.2) -> GloveCalibration:
    """Nail-diode-to-contact offsets from a table-touch session (Section III-B.3).

    The operator presses each fingertip flat on a table whose plane is known. While a finger touches
    (its FSR says so, :func:`~dualgrasp_fg.timeline.detect_contacts`), its pad lies on the plane, so the nail
    diode's distance to the plane ``|n . l + d|`` is the finger's offset. Per finger and touch: the median of
    the distances of the central ``1 - 2 trim`` of the touch (the pressing phase, away from touch-down and
    lift-off; robust to the odd outlier sighting). The offset is the mean of these per-touch medians: the
    error of a touch (the pad's compression, the tracker's slowly varying error) is nearly constant within it
    and independent between touches, so each touch is one sample and weighs the same. Touches shorter than
    half the finger's median touch are not presses (FSR false touches, often with the finger in the air) and
    are left out, and so, with three touches or more, is a touch whose value lies more than 2 mm and 3 robust
    sigmas from the touches' median.

    Parameters
    ----------
    session : CalibrationSession
        ``t [T]``, ``diodes [T, 2, 9, 3]`` metres, ``fsr [T, 2, 5]``, optional ``plane``.
    plane : (4,) array-like, optional
        ``[a, b, c, d]`` of the table; overrides ``session.plane``. One of the two is required.
    contacts : (T, 2, 5) bool, optional
        When the fingers touch; default: detected from ``session.fsr``.
    params : ContactParams, optional
        For the contact detection.
    trim : float
        Fraction of each touch left out at either end.

    Returns
    -------
    GloveCalibration
        A finger that never touched (or whose nail was never seen while touching) gets
        :data:`DEFAULT_OFFSETS` and a note.

    Raises
    ------
    CalibrationError
        No plane; no FSR and no ``contacts``; contacts of the wrong shape; a finger whose nail sits
        implausibly far from (or on) the plane while touching (wrong plane, unit or session).
    """
    P = _plane_of(session, plane)
    t = np.asarray(session.t, float)
    diodes = np.asarray(session.diodes, float)
    contacts = _session_contacts(session, contacts, params, t.size)
    if not 0 <= trim < 0.5:
        raise CalibrationError(f"calibrate: trim must be in [0, 0.5), got {trim}")
    offsets = np.array(DEFAULT_OFFSETS, float)
    std = np.full((2, len(FINGERS)), np.nan)
    n_touch = np.zeros((2, len(FINGERS)), np.int64)
    notes = []
    for h in range(2):
        for f, finger in enumerate(FINGERS):
            dist = np.abs(diodes[:, h, NAIL[f]] @ P[:3] + P[3])
            starts, meds = _touch_levels(dist, contacts[:, h, f], trim)
            n = len(meds)
            name = f"{HANDS[h]} {finger}"
            if not meds:
                why = "never touches" if starts.size == 0 else "is never seen while touching"
                notes.append(f"{name}: {why} in the calibration session; the default offset "
                             f"{1e3 * DEFAULT_OFFSETS[h, f]:.1f} mm is used")
                continue
            offsets[h, f] = _checked_offset(_touch_mean(np.asarray(meds)), name, P, t, int(starts[0]))
            # the spread of the touches' values (each touch one sample); one touch gives none (NaN, noted)
            std[h, f] = float(np.std(meds, ddof=1)) if n >= 2 else float("nan")
            if n == 1:
                notes.append(f"{name}: one touch only, so its offset's error cannot be estimated (std is NaN)")
            n_touch[h, f] = n
    few = _few_touches_note(std, n_touch)
    if few is not None:
        notes.append(few)
    return GloveCalibration(offsets, std, n_touch, P, tuple(notes))


def _session_contacts(session, contacts: np.ndarray | None, params, T: int) -> np.ndarray:
    """``[T, 2, 5]`` bool: when each finger touches, as given or detected from the session's FSR."""
    from .timeline import detect_contacts

    if contacts is None:
        if getattr(session, "fsr", None) is None:
            raise CalibrationError(
                "calibration session: has no FSR readings, so the touches cannot be found; record the session "
                "with the gloves' FSR, or pass contacts=[T, 2, 5] bool"
            )
        try:
            contacts = detect_contacts(session, params)
        except DualgraspError as exc:
            raise CalibrationError(f"calibration session: {exc}") from None
    contacts = np.asarray(contacts, bool)
    if contacts.shape != (T, 2, len(FINGERS)):
        raise CalibrationError(f"calibration session: contacts must have shape [{T}, 2, 5], got {list(contacts.shape)}")
    return contacts


def _touch_levels(dist: np.ndarray, touching: np.ndarray, trim: float) -> tuple[np.ndarray, list[float]]:
    """One finger's presses and their values: the start frames ``[R]`` of its presses, and per press with a
    sighting the median nail-to-plane distance ``dist`` ``[T]`` (metres) over its central ``1 - 2 trim``."""
    starts, ends = runs(touching)
    if starts.size:
        # a deliberate press lasts about as long as the finger's other presses; a much shorter FSR run is a
        # false touch, not a press
        keep = (ends - starts) >= 0.5 * np.median(ends - starts)
        starts, ends = starts[keep], ends[keep]
    meds = []
    for a, b in zip(starts, ends):
        cut = int(np.floor(trim * (b - a)))
        d = dist[a + cut : b - cut]
        d = d[np.isfinite(d)]
        if d.size:
            meds.append(float(np.median(d)))
    return starts, meds


def _checked_offset(med: float, name: str, P: np.ndarray, t: np.ndarray, first: int) -> float:
    """``med`` (metres), after checking that a nail sits a plausible distance above its pad."""
    if not _PLAUSIBLE[0] <= med <= _PLAUSIBLE[1]:
        raise CalibrationError(
            f"calibration session: the {name} nail diode is {1e3 * med:.1f} mm from the table plane "
            f"{np.round(P, 4).tolist()} while touching (t={t[first]:.3f} s, frame {first}); a nail sits "
            f"{1e3 * _PLAUSIBLE[0]:.0f}-{1e3 * _PLAUSIBLE[1]:.0f} mm above the pad: check the plane equation "
            "(metres, same world frame as the diodes) and that the session is a table-touch session"
        )
    return med


def _few_touches_note(std: np.ndarray, n_touch: np.ndarray) -> str | None:
    """The note for the calibrated fingers with fewer than :data:`RECOMMENDED_PRESSES` touches (None if none)."""
    few = (n_touch > 0) & (n_touch < RECOMMENDED_PRESSES)
    if not few.any():
        return None
    se = np.where(few, _stderr(std, n_touch), np.nan)
    spread = (f"; their offsets' standard errors are {1e3 * np.nanmin(se):.2f}-{1e3 * np.nanmax(se):.2f} mm"
              if np.isfinite(se).any() else "")
    return (f"{int(few.sum())} of {int((n_touch > 0).sum())} calibrated fingers have fewer than the recommended "
            f"{RECOMMENDED_PRESSES} touches ({int(n_touch[few].min())}-{int(n_touch[few].max())}){spread}; the "
            "error falls as 1/sqrt(touches): record rounds of thumb-to-little presses (README, Glove calibration)")


def _stderr(std: np.ndarray, n_touches: np.ndarray) -> np.ndarray:
    """Standard error of each offset, ``std / sqrt(n_touches)`` (NaN where ``std`` is: fewer than two touches)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n_touches > 0, std / np.sqrt(np.maximum(n_touches, 1)), np.nan)


def _touch_mean(levels: np.ndarray) -> float:
    """Mean of the touches' values without those more than 2 mm *and* 3 robust sigmas from their median (a
    touch not on the table); the 2 mm floor keeps every press of a normal session (their errors are ~0.5 mm)."""
    if levels.size >= 3:
        med = float(np.median(levels))
        dev = np.abs(levels - med)
        keep = (dev <= 2e-3) | (dev <= 3.0 * 1.4826 * float(np.median(dev)))
        levels = levels[keep]
    return float(np.mean(levels))


def offset_error_m(offsets, truth) -> float:
    """Largest absolute error (metres) of estimated offsets against the true ones, over both hands' fingers.

    The *max* rather than the mean: the calibration is only as good as its worst finger (every contact point
    of that finger carries its error). ``offsets``: ``(2, 5)`` array or a :class:`GloveCalibration`;
    ``truth``: GroundTruth, a Recording with one, or a ``(2, 5)`` array.
    """
    from .errors import EvaluationError

    est = np.asarray(getattr(offsets, "offsets", offsets), float)
    if isinstance(truth, np.ndarray):
        true = np.asarray(truth, float)
    else:
        tr = truth if hasattr(truth, "diode_offsets") else getattr(truth, "truth", None)
        if tr is None:
            raise EvaluationError("offset_error_m: no ground truth offsets to compare with")
        true = np.asarray(tr.diode_offsets, float)
    if est.shape != true.shape:
        raise EvaluationError(f"offset_error_m: offsets have shape {list(est.shape)}, the truth {list(true.shape)}")
    return float(np.max(np.abs(est - true)))
