"""Per-finger contacts from the gloves' force sensors (issue 4, point 2): the contact masks the grasp timeline
(:func:`dualgrasp_fg.timeline.build_timeline`, eqs. 1-2) is built from.

Each FSR channel is smoothed, thresholded (per channel, from the recording's own contrast: Otsu's threshold with a
noise floor, :func:`contact_thresholds`) and cleaned of short dropouts and blips (:func:`detect_contacts`).
Everything here is also importable from :mod:`dualgrasp_fg.timeline`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._arrays import runs
from ._fsr_state import fsr_stuck
from .errors import TimelineError
from .layout import FINGERS, HANDS

__all__ = ["ContactParams", "ContactThresholds", "contact_thresholds", "detect_contacts", "channel_name"]




def _close_gaps(mask: np.ndarray, max_len: int) -> np.ndarray:
    """Fill interior False runs of at most ``max_len`` samples (bridging short dropouts)."""
    if max_len < 1:
        return mask
    out = mask.copy()
    s, e = runs(~mask)
    for a, b in zip(s, e):
        if a > 0 and b < mask.size and b - a <= max_len:
            out[a:b] = True
    return out


def _drop_short(mask: np.ndarray, min_len: int) -> np.ndarray:
    """Clear True runs shorter than ``min_len`` samples."""
    if min_len <= 1:
        return mask
    out = mask.copy()
    s, e = runs(mask)
    for a, b in zip(s, e):
        if b - a < min_len:
            out[a:b] = False
    return out


def _frames(seconds: float, rate: float, minimum: int = 0) -> int:
    return max(minimum, int(round(seconds * rate)))


def _non_negative(obj, names: tuple[str, ...], unit: str = "") -> None:
    """Raise a TimelineError naming the first of ``obj``'s fields ``names`` that is not a finite number >= 0."""
    for name in names:
        v = getattr(obj, name)
        if not (np.isfinite(v) and v >= 0):
            raise TimelineError(f"{type(obj).__name__}.{name} must be >= 0{unit}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class ContactParams:
    """Parameters of :func:`detect_contacts`.

    Attributes
    ----------
    on_threshold, off_threshold : float, (2, 5) array or None
        Hysteresis thresholds in the FSR's own units, per channel (``[hand, finger]``) or one for all. A contact
        is a run of readings above ``off_threshold`` that reaches ``on_threshold`` somewhere. ``None``: derived
        from the recording (:func:`contact_thresholds`).
    on_fraction, off_fraction : float
        Derived thresholds: ``baseline + fraction * (pressed - baseline)``, where ``baseline`` and ``pressed``
        are the medians of the two modes of the channel's readings (split by Otsu's method); the off
        threshold is never closer to the baseline than ``noise_k`` noise standard deviations.
    noise_k : float
        Minimum distance of the off threshold from the baseline, in baseline noise standard deviations.
    min_contrast : float
        A channel whose two modes are less than this many noise standard deviations apart never touches
        (a finger that was not used, or a dead sensor): no contacts, and a note in :class:`ContactThresholds`.
    median_s : float
        Width of a running median applied to each channel first (removes single-sample spikes; at least one
        frame, i.e. none, at low rates).
    min_on_s : float
        Contacts shorter than this are false touches and dropped.
    min_off_s : float
        Releases shorter than this inside a contact are bridged (the FSR flickering under a slipping pad).
    """

    on_threshold: float | np.ndarray | None = None
    off_threshold: float | np.ndarray | None = None
    on_fraction: float = 0.5
    off_fraction: float = 0.15
    noise_k: float = 6.0
    min_contrast: float = 12.0
    median_s: float = 0.006
    min_on_s: float = 0.04
    min_off_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("on_fraction", "off_fraction"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0.0 <= v <= 1.0):
                raise TimelineError(f"ContactParams.{name} must be a fraction in [0, 1], got {v!r}")
        _non_negative(self, ("noise_k", "min_contrast", "median_s", "min_on_s", "min_off_s"))


@dataclasses.dataclass(frozen=True)
class ContactThresholds:
    """The thresholds :func:`detect_contacts` used, per channel ``[2, 5]`` (FSR units), and notes.

    ``baseline``/``pressed``/``noise`` are NaN for channels whose thresholds were given rather than derived.
    ``on`` is ``inf`` for a channel judged never to touch.
    """

    on: np.ndarray
    off: np.ndarray
    baseline: np.ndarray
    pressed: np.ndarray
    noise: np.ndarray
    notes: tuple[str, ...] = ()


def _otsu(v: np.ndarray) -> float:
    """Otsu's threshold of the values ``v`` (256-bin histogram between the 0.1 and 99.9 percentiles)."""
    lo, hi = np.percentile(v, [0.1, 99.9])
    if not hi > lo:
        return float(hi)
    h, edges = np.histogram(np.clip(v, lo, hi), bins=256, range=(lo, hi))
    c = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(h)
    w1 = w0[-1] - w0
    m0 = np.cumsum(h * c)
    mt = m0[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 / w0[-1] - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1
    return float(edges[int(np.argmax(between)) + 1])


def channel_name(layout, h: int, f: int) -> str:
    try:
        names = layout.fsr[h][f]
        if names:
            return names[0]
    except (AttributeError, IndexError, TypeError):
        pass
    return f"{'LR'[h]}_FSR_{FINGERS[f].upper()}"




def _smoothed(fsr: np.ndarray, rate: float, p: ContactParams) -> np.ndarray:
    w = _frames(p.median_s, rate, 1)
    if w <= 1:
        return np.asarray(fsr, float)
    from scipy.ndimage import median_filter

    w += 1 - w % 2  # odd width, centred
    return median_filter(np.asarray(fsr, float), size=(w, 1, 1), mode="nearest")


def _per_channel(value, name: str) -> np.ndarray | None:
    if value is None:
        return None
    a = np.asarray(value, float)
    if a.ndim == 0:
        a = np.full((2, len(FINGERS)), float(a))
    if a.shape != (2, len(FINGERS)):
        raise TimelineError(f"ContactParams.{name} must be one number or a [2, 5] array (hand x finger), got shape {list(a.shape)}")
    return a


def contact_thresholds(rec_or_fsr, params: ContactParams | None = None, rate: float | None = None) -> ContactThresholds:
    """Hysteresis thresholds per FSR channel, given (``params``) or derived from the readings.

    Derivation, per channel: the (median-filtered) readings are split into two modes by Otsu's method;
    ``baseline`` and ``pressed`` are the modes' medians and ``noise`` the baseline mode's robust standard
    deviation (1.4826 MAD). Then ``on = baseline + on_fraction (pressed - baseline)`` and
    ``off = baseline + max(off_fraction (pressed - baseline), noise_k noise)``. A channel with
    ``pressed - baseline < min_contrast * noise`` (or with too few high readings to make one contact) never
    touches. Nothing here depends on the FSR's units or gain, so it works for any glove whose sensors rest
    low and read high when pressed.

    Parameters
    ----------
    rec_or_fsr : Recording, CalibrationSession or (T, 2, 5) array
    rate : float, optional
        Frame rate, Hz (needed with a bare array).
    """
    p = params if params is not None else ContactParams()
    fsr, rate, layout, src = _fsr_of(rec_or_fsr, rate)
    v = _smoothed(fsr, rate, p)
    on = _per_channel(p.on_threshold, "on_threshold")
    off = _per_channel(p.off_threshold, "off_threshold")
    nan = np.full((2, len(FINGERS)), np.nan)
    base, pressed, noise = nan.copy(), nan.copy(), nan.copy()
    notes = []
    if on is not None and off is None:
        off = on.copy()
    if off is not None and on is None:
        on = off.copy()
    if on is not None and off is not None:
        if np.any(off > on):
            h, f = np.argwhere(off > on)[0]
            raise TimelineError(f"{src}: FSR channel {channel_name(layout, h, f)}: off_threshold {off[h, f]} is above "
                                f"on_threshold {on[h, f]}; the hysteresis needs off <= on")
        return ContactThresholds(on, off, base, pressed, noise, ())
    on, off = nan.copy(), nan.copy()
    min_on = _frames(p.min_on_s, rate, 1)
    for h in range(2):
        for f in range(len(FINGERS)):
            x = v[:, h, f]
            tau = _otsu(x)
            lo_mode, hi_mode = x[x < tau], x[x >= tau]
            name = channel_name(layout, h, f)
            stuck = fsr_stuck(fsr[:, h, f], fsr)
            if stuck is not None or lo_mode.size == 0 or hi_mode.size < min_on:
                on[h, f] = off[h, f] = np.inf
                what = stuck or f"never reads high for {min_on} frames"
                notes.append(f"{src}: FSR channel {name} ({HANDS[h]} {FINGERS[f]}) {what}: no contacts")
                continue
            b = float(np.median(lo_mode))
            s = max(1.4826 * float(np.median(np.abs(lo_mode - b))), 1e-12 * max(1.0, abs(b)))
            pr = float(np.median(hi_mode))
            base[h, f], pressed[h, f], noise[h, f] = b, pr, s
            if pr - b < p.min_contrast * s:
                on[h, f] = off[h, f] = np.inf
                notes.append(f"{src}: FSR channel {name} ({HANDS[h]} {FINGERS[f]}) never clearly touches (its readings "
                             f"form one mode: contrast {(pr - b) / s:.1f} noise sigma < {p.min_contrast}): no contacts")
                continue
            on[h, f] = b + p.on_fraction * (pr - b)
            off[h, f] = min(b + max(p.off_fraction * (pr - b), p.noise_k * s), on[h, f])
    return ContactThresholds(on, off, base, pressed, noise, tuple(notes))


def _fsr_of(obj, rate):
    fsr = getattr(obj, "fsr", obj)
    src = "recording"
    layout = getattr(obj, "layout", None)
    meta = getattr(obj, "meta", None)
    if meta is not None:
        src = f"recording {meta.get('source', '')}".rstrip()
    elif hasattr(obj, "fsr"):
        src = "calibration session"
    if fsr is None:
        raise TimelineError(f"{src}: has no FSR readings, so contacts (and grasps) cannot be detected from them; "
                            "read the file with a layout that names the FSR channels, or find the grasps from the "
                            "diodes (timeline=kinematic_timeline, --timeline kinematic) or give them (grasps=...)")
    fsr = np.asarray(fsr, float)
    if fsr.ndim != 3 or fsr.shape[1:] != (2, len(FINGERS)):
        raise TimelineError(f"{src}: FSR readings must have shape [T, 2, 5], got {list(fsr.shape)}")
    if rate is None:
        t = getattr(obj, "t", None)
        if t is None or len(t) < 2:
            raise TimelineError(f"{src}: the frame rate is needed to detect contacts from a bare FSR array")
        rate = float(1.0 / np.median(np.diff(np.asarray(t, float))))
    return fsr, float(rate), layout, src


def detect_contacts(rec, params: ContactParams | None = None, *, rate: float | None = None,
                    thresholds: ContactThresholds | None = None) -> np.ndarray:
    """Per-finger contact states ``[T, 2, 5]`` bool from the FSR readings (issue 4, point 2).

    Each channel is median-filtered (``median_s``), thresholded with hysteresis — a contact is a run of
    readings above the *off* threshold that reaches the *on* threshold, found over the whole recording, so
    its start and end are where the signal leaves and rejoins the baseline band, not where it first crosses
    the on level — then releases shorter than ``min_off_s`` are bridged and contacts shorter than
    ``min_on_s`` dropped (false touches, spikes). Thresholds: ``params`` or :func:`contact_thresholds`.

    Parameters
    ----------
    rec : Recording, CalibrationSession or (T, 2, 5) array (then ``rate`` in Hz is needed)
    """
    p = params if params is not None else ContactParams()
    fsr, rate, _, _ = _fsr_of(rec, rate)
    th = thresholds if thresholds is not None else contact_thresholds(rec, p, rate=rate)
    v = _smoothed(fsr, rate, p)
    out = np.zeros(fsr.shape, bool)
    min_on = _frames(p.min_on_s, rate, 1)
    min_off = _frames(p.min_off_s, rate, 0)
    for h in range(2):
        for f in range(len(FINGERS)):
            if not np.isfinite(th.on[h, f]):
                continue
            x = v[:, h, f]
            above_off = x > th.off[h, f]
            above_on = x >= th.on[h, f]
            s, e = runs(above_off)
            c = np.zeros(x.size, bool)
            if s.size:
                cs = np.r_[0, np.cumsum(above_on)]
                hit = cs[e] - cs[s]
                for a, b in zip(s[hit > 0], e[hit > 0]):
                    c[a:b] = True
            c = _close_gaps(c, min_off)
            c = _drop_short(c, min_on)
            out[:, h, f] = c
    return out
