"""The hand-shape check (step 0 of the conditioning): sightings that break their hand's shape."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["shape_residuals", "shape_outliers"]

#: The shape check's predictors of a frame from two others, as frame offsets: two interpolations and two
#: extrapolations. (-1, 1) and (-2, 2) share no frame, nor do (-2, -1) and (1, 2): a verdict needs one such
#: pair, so that one bad neighbouring frame cannot spoil every prediction of a good sighting.
_SHAPE_PREDICTORS = ((-1, 1), (-2, 2), (-2, -1), (1, 2))
_SHAPE_DISJOINT = ((0, 1), (2, 3))
_SHAPE_MIN_DIODES = 4  # diodes of the hand (the sighting's included) seen in all three frames of a predictor
_SHAPE_PERCENTILE = 99.0
#: The shape check's threshold is never below this (metres): a sighting a millimetre or two off its hand's shape
#: is noise for the estimators' own robust losses, not an outlier (a mocap like Qualisys, 0.03 mm median
#: residual, would otherwise lose its fastest finger moves).
_SHAPE_FLOOR_M = 0.002
#: A sighting is rejected only if one prediction also puts its residual beyond this many times its hand's median
#: residual in that frame: in a fast turn every diode's residual grows with its distance from the hand's middle
#: (the turn is not a straight line in time), to about three times the median at most on a glove; an outlier
#: stands out of its hand's residuals by far more.
_SHAPE_LOCAL = 5.0


def _shape_terms(diodes: np.ndarray, t: np.ndarray, frames: np.ndarray | None = None):
    """Per predictor: residuals ``r [4, F, 2, 9]`` (NaN where not judged) and the hand's median residual
    ``s [4, F, 2]`` in that frame (see :func:`shape_residuals`), at ``frames`` (default all ``T``)."""
    D = np.asarray(diodes, float)
    t = np.asarray(t, float)
    T = D.shape[0]
    frames = np.arange(T) if frames is None else np.asarray(frames, np.int64)
    F = frames.size
    r = np.full((len(_SHAPE_PREDICTORS), F, 2, 9), np.nan)
    s = np.full((len(_SHAPE_PREDICTORS), F, 2), np.nan)
    for q, (a, b) in enumerate(_SHAPE_PREDICTORS):
        lo, hi = max(0, -min(a, b)), T - max(0, a, b)
        at = np.flatnonzero((frames >= lo) & (frames < hi))
        if at.size == 0:
            continue
        k = frames[at]
        w = ((t[k] - t[k + a]) / (t[k + b] - t[k + a]))[:, None, None, None]
        u = D[k] - (D[k + a] + w * (D[k + b] - D[k + a]))  # [n, 2, 9, 3], NaN unless seen in all three frames
        n = np.sum(np.isfinite(u[..., 0]), axis=2)  # [n, 2]
        srt = np.sort(u, axis=2)  # NaN last
        lo_i = np.broadcast_to(np.clip((n - 1) // 2, 0, 8)[:, :, None, None], (len(k), 2, 1, 3))
        hi_i = np.broadcast_to(np.clip(n // 2, 0, 8)[:, :, None, None], (len(k), 2, 1, 3))
        med = 0.5 * (np.take_along_axis(srt, lo_i, 2) + np.take_along_axis(srt, hi_i, 2))  # [n, 2, 1, 3]
        rq = np.linalg.norm(u - med, axis=-1)  # [n, 2, 9]
        rq[n < _SHAPE_MIN_DIODES] = np.nan
        r[q, at] = rq
        rs = np.sort(rq, axis=2)
        with np.errstate(invalid="ignore"):
            s[q, at] = 0.5 * (np.take_along_axis(rs, np.clip((n - 1) // 2, 0, 8)[..., None], 2)
                             + np.take_along_axis(rs, np.clip(n // 2, 0, 8)[..., None], 2))[..., 0]
    return r, s


def _shape_verdict(r: np.ndarray) -> np.ndarray:
    """``[T, 2, 9]`` bool: the sighting was judged by two predictors that share no frame."""
    judged = np.isfinite(r)
    return np.logical_or.reduce([judged[i] & judged[j] for i, j in _SHAPE_DISJOINT])


def _shape_flags(r: np.ndarray, s: np.ndarray, thr: float) -> np.ndarray:
    """``[..., 2, 9]`` bool: every prediction that judged the sighting puts it beyond ``thr``, and one of them
    beyond ``_SHAPE_LOCAL`` times its hand's median residual in that frame (False where none judged it)."""
    judged = np.isfinite(r)
    with np.errstate(invalid="ignore"):
        beyond = np.logical_and.reduce((r > thr) | ~judged, axis=0)
        stands_out = np.logical_or.reduce(r > _SHAPE_LOCAL * s[..., None], axis=0)  # False where not judged
    return beyond & stands_out & judged.any(axis=0)


def _shape_min(r: np.ndarray) -> np.ndarray:
    """``[T, 2, 9]``: the smallest residual over the predictions, where the sighting has a verdict (else NaN)."""
    with np.errstate(invalid="ignore"):
        best = np.fmin.reduce(r, axis=0)
    return np.where(_shape_verdict(r), best, np.nan)


def shape_residuals(diodes: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Hand-shape residual ``[T, 2, 9]`` (metres) of every sighting: how far it breaks its hand's shape.

    For a sighting of diode ``i`` at frame ``k`` and a predictor ``(a, b)`` (two other frames, see
    ``_SHAPE_PREDICTORS``), ``u_i`` is the sighting minus its linear prediction (in time) from frames ``k+a``
    and ``k+b``. A move of the whole hand that a straight line does not follow is nearly the same in every
    ``u`` of that hand and frame, so the median ``u`` (per axis, over the hand's diodes seen in all three
    frames, this one included, at least four) takes it out: ``|u_i - median(u)|`` is what the hand's motion
    does not explain, a fraction of a millimetre for a hand moving and turning at a moderate pace, even at
    25 Hz. The residual is its minimum over the predictors that judged the sighting: an outlier breaks every
    prediction of itself, while an outlier in one of the other frames spoils only the predictions that use
    that frame, and one among the hand's other diodes barely moves the median. NaN where the check gives no
    verdict: fewer than four of the hand's diodes seen, or no two predictions sharing no frame (at the ends,
    and next to gaps).
    """
    return _shape_min(_shape_terms(diodes, t)[0])


def shape_outliers(diodes: np.ndarray, t: np.ndarray, factor: float) -> tuple[np.ndarray, float]:
    """Sightings ``[T, 2, 9]`` the hand-shape check rejects, and its threshold (metres; ``inf`` when fewer than
    100 sightings could be judged).

    The threshold is ``factor`` times the recording's 99th percentile of :func:`shape_residuals` (and at
    least 2 mm). Outliers are far fewer than 1 % of the sightings, so the percentile is the good sightings'
    own: the threshold follows the recording's rate, noise and motion. A sighting is rejected when every
    prediction that judged it puts it beyond that threshold *and* one of them beyond ``_SHAPE_LOCAL`` (5)
    times its hand's median residual in that frame: a brief fast turn raises every diode's residual together
    (by its distance from the hand's middle), an outlier only its own.

    Two passes: the first judges the sightings that two predictions sharing no frame can judge; the second,
    with the first's rejections taken out, judges the rest that two predictions still can — a sighting next
    to a gap, whose two predictions share the frame on the other side (after the first pass, that frame is
    not an outlier the first pass could see).
    """
    D = np.asarray(diodes, float)
    r, s = _shape_terms(D, t)
    best = _shape_min(r)
    verdict = np.isfinite(best)
    judged = best[verdict]
    if judged.size < 100:
        return np.zeros(best.shape, bool), math.inf
    thr = max(float(factor * np.percentile(judged, _SHAPE_PERCENTILE)), _SHAPE_FLOOR_M)
    out = verdict & _shape_flags(r, s, thr)
    # second pass: sightings without a verdict that two predictions judged
    rest = ~verdict & (np.isfinite(r).sum(axis=0) >= 2)
    frames = np.flatnonzero(rest.any(axis=(1, 2)))
    if frames.size:
        D2 = np.where(out[..., None], np.nan, D)
        r2, s2 = _shape_terms(D2, t, frames)
        again = (np.isfinite(r2).sum(axis=0) >= 2) & _shape_flags(r2, s2, thr)
        out[frames] |= again & rest[frames]
    return out, thr
