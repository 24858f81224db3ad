""":func:`condition_recording`: the hand-shape check, the Kalman gate and the RTS fill over a whole recording."""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import numpy as np

from ..errors import ConditioningError
from ..layout import DIODE_ROLES, HAND_PREFIX
from ..recording import Recording
from .gaps import _fillable, gap_runs
from .gate import _run_batched
from .kalman import _Model
from .noise import estimate_motion, noise_components
from .params import ConditionParams, ConditionReport
from .reference import _run_filterpy
from .shape import shape_outliers

__all__ = ["condition_recording"]


@dataclasses.dataclass(frozen=True)
class _Setup:
    """The models :func:`condition_recording` runs with, given or estimated from the recording (SI units)."""

    model: _Model  # the fill's (no gate)
    gated: _Model  # the gate's
    noise: float
    estimated: bool
    slow: float
    jerk: float
    accel: float
    vstd: float
    max_gap: int  # frames
    thr: float  # chi-square(3) quantile on d^2


def _setup(rec: Recording, p: ConditionParams) -> _Setup:
    """The noise and motion scales (given, or estimated from ``rec``) and the Kalman models built on them."""
    from scipy.special import gammaincinv

    estimated = p.noise_m is None
    white, slow = noise_components(rec)
    noise = white if p.noise_m is None else float(p.noise_m)
    jerk_est = acc_est = vel_est = math.nan
    if p.accel_std_m_s2 is None or p.velocity_std_m_s is None or p.jerk_std_m_s3 is None:
        jerk_est, acc_est, vel_est = estimate_motion(rec)
    jerk = float(p.jerk_std_m_s3) if p.jerk_std_m_s3 is not None else jerk_est
    accel = float(p.accel_std_m_s2) if p.accel_std_m_s2 is not None else acc_est
    vstd = float(p.velocity_std_m_s) if p.velocity_std_m_s is not None else vel_est
    max_gap = int(math.floor(p.max_gap_s * rec.rate + 1e-9))
    thr = float(2.0 * gammaincinv(1.5, p.gate_probability))  # chi-square(3) quantile
    if p.model == "ca":
        # A jerk j held over one frame moves the position j dt^3 / 6 off the CA prediction, while this Q spreads
        # an acceleration change j dt over dt^2 / 2: three times wider, on purpose, since real hands are jerkier
        # than any smooth model (docs/frontend-notes.md).
        model = _Model(3, noise**2, jerk**2, 2, vstd**2, accel**2, math.inf, p.reset_gap_s, p.reset_after_s)
    else:
        model = _Model(2, noise**2, accel**2, 0, vstd**2, 0.0, math.inf, p.reset_gap_s, p.reset_after_s)
    gated = dataclasses.replace(model, thr=thr, scale_window=float(p.scale_window_s))
    return _Setup(model, gated, noise, estimated, slow, jerk, accel, vstd, max_gap, thr)


def condition_recording(rec: Recording, params: ConditionParams | None = None) -> tuple[Recording, ConditionReport]:
    """Gate outliers and fill short gaps of every diode track (see :mod:`dualgrasp_fg.condition`).

    Parameters
    ----------
    rec : Recording
        Diodes ``[T, 2, 9, 3]`` metres, NaN where unseen.
    params : ConditionParams, optional

    Returns
    -------
    Recording
        ``rec`` with rejected sightings set to NaN and interior gaps of at most ``max_gap_s`` filled with the
        RTS-smoothed position; provenance in ``meta["conditioning"]``.
    ConditionReport
        ``rejected`` / ``filled`` masks ``[T, 2, 9]``, fill standard deviations and counts.
    """
    p = params if params is not None else ConditionParams()
    if not isinstance(p, ConditionParams):
        raise ConditioningError(f"params must be ConditionParams, got {type(p).__name__}")
    t0 = time.perf_counter()
    t = np.asarray(rec.t, float)
    T = t.size
    su = _setup(rec, p)
    raw = np.asarray(rec.diodes, float)
    shape_rej = np.zeros((T, 2, 9), bool)
    shape_thr = math.inf
    if p.shape_gate > 0:
        shape_rej, shape_thr = shape_outliers(raw, t, p.shape_gate)
    D = raw.reshape(T, 18, 3).transpose(1, 0, 2)  # [18, T, 3]
    seen_in = ~np.isnan(D[..., 0])
    pre = shape_rej.reshape(T, 18).T  # [18, T]: taken out before the Kalman pass
    fill_mask = functools.partial(_fillable, max_gap=su.max_gap)
    rejected, contested, pos, var = _gate_and_smooth(D, pre, t, su, p, fill_mask)
    tracks = np.flatnonzero((seen_in & ~pre).any(axis=1))
    clean_seen = seen_in & ~rejected
    want = fill_mask(clean_seen, contested)
    good = want & np.isfinite(pos[..., 0]) & np.isfinite(var)
    out = np.where(rejected[..., None], np.nan, D)
    out[good] = pos[good]
    fill_std = np.full((18, T), np.nan)
    fill_std[good] = np.sqrt(np.maximum(var[good], 0.0) + su.slow**2)
    n_left = 0
    for i in tracks:
        s, e, inner = gap_runs(clean_seen[i])
        n_left += int(np.sum(inner & (e - s > su.max_gap)))

    def back(a):
        return np.moveaxis(a, 0, 1).reshape((T, 2, 9) + a.shape[2:])

    report = ConditionReport(
        rejected=back(rejected), filled=back(good), fill_std_m=back(fill_std), contested=back(contested & ~rejected),
        noise_m=su.noise, noise_estimated=su.estimated, slow_noise_m=su.slow, model=p.model, jerk_std_m_s3=su.jerk,
        accel_std_m_s2=su.accel, velocity_std_m_s=su.vstd, gate_d2=su.thr, max_gap_frames=su.max_gap,
        n_seen=int(seen_in.sum()), n_rejected=int(rejected.sum()), n_filled=int(good.sum()), n_gaps_left=n_left,
        seconds=time.perf_counter() - t0, shape_rejected=shape_rej, shape_threshold_m=shape_thr,
    )
    return rec.with_diodes(back(out), conditioning=_provenance(p, su, report, shape_rej, shape_thr)), report


def _gate_and_smooth(D: np.ndarray, pre: np.ndarray, t: np.ndarray, su: _Setup, p: ConditionParams, fill_mask):
    """The Kalman gate and the RTS smoother over the tracks ``D`` ``[18, T, 3]``, the sightings ``pre``
    ``[18, T]`` (the shape check's) taken out first. Returns rejected (``pre`` included) and contested
    ``[18, T]``, and the smoothed positions ``[18, T, 3]`` and variances ``[18, T]`` around the fillable gaps."""
    T = D.shape[1]
    D_kf = np.where(pre[..., None], np.nan, D)
    tracks = np.flatnonzero((~np.isnan(D[..., 0]) & ~pre).any(axis=1))
    rejected = np.zeros((18, T), bool)
    contested = np.zeros((18, T), bool)
    pos = np.full((18, T, 3), np.nan)
    var = np.full((18, T), np.nan)
    if tracks.size:
        Z = D_kf[tracks]
        if p.backend == "numpy":
            overlap = max(int(p.chunk_overlap_frames), 4 * su.max_gap)
            r, c, ps, vs = _run_batched(Z, t, su.model, su.gated, int(p.chunk_frames), overlap, fill_mask)
        else:
            r, c, ps, vs = _run_filterpy(Z, t, su.model, su.gated, fill_mask)
        rejected[tracks], contested[tracks], pos[tracks], var[tracks] = r, c, ps, vs
    rejected |= pre
    return rejected, contested, pos, var


def _provenance(p: ConditionParams, su: _Setup, report: ConditionReport, shape_rej: np.ndarray,
                shape_thr: float) -> str:
    """The one line ``meta["conditioning"]`` keeps of what was done."""
    shape = ("hand-shape check off" if p.shape_gate == 0 else
             "hand-shape check: nothing to judge" if not math.isfinite(shape_thr) else
             f"hand-shape check (x{p.shape_gate:g}, {1e3 * shape_thr:.2f} mm, {int(shape_rej.sum())} rejected)")
    return (f"condition_recording: {shape} + "
            f"{p.model.upper()} Kalman gate (p={p.gate_probability}) + RTS fill <= {p.max_gap_s} s; "
            f"noise {1e3 * su.noise:.3f} mm{' estimated' if su.estimated else ''}, jerk {su.jerk:.3g} m/s^3, "
            f"accel {su.accel:.3g} m/s^2; {report.n_rejected} rejected, {report.n_filled} filled ({p.backend})")


def diode_name(hand: int, role: int) -> str:
    """``L_THUMB``-style name of a diode, for messages."""
    return f"{HAND_PREFIX[hand]}_{DIODE_ROLES[role]}"
