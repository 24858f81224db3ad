"""The recording's own scales: the mocap noise and the motion of the diodes (the Kalman models' defaults)."""

from __future__ import annotations

import math

import numpy as np

from ..layout import BACK1, BACK2, BACK3
from ..recording import Recording

__all__ = ["estimate_noise", "noise_components", "estimate_motion"]

_N_STD_FLOOR = 5e-5  # m: the noise estimate is never below 0.05 mm (no optical mocap is that precise)


def estimate_noise(rec: Recording) -> float:
    """White mocap noise per axis (metres); see :func:`noise_components`."""
    return noise_components(rec)[0]


def noise_components(rec: Recording) -> tuple[float, float]:
    """Mocap error per axis (metres): ``(white, slow)``.

    ``white`` is the smaller of two upper bounds of the frame-to-frame noise, never below 0.05 mm; ``slow``
    the part of the error that varies too slowly for second differences to see (a drifting calibration,
    ``sqrt(rigid^2 - white^2)``, 0 without rigid pairs).

    - *Rigid pairs*: the three back-of-hand diodes (``BACK1..3``) are rigid with the hand (A2), so the distance
      between two of them varies only by the noise projected on their baseline: variance ``2 sigma^2``
      (plus whatever the glove's skin stretches). ``1.4826 MAD(distance) / sqrt(2)``, median over the pairs.
    - *Second differences*: for white noise the second difference of three consecutive sightings has
      variance ``6 sigma^2``: ``1.4826 median|Δ²x| / sqrt(6)``. The hand's acceleration adds ``a dt^2``
      (0.04 mm for 10 m/s^2 at 480 Hz, but centimetres at 25 Hz).

    Both use medians of absolute deviations, blind to outliers; each errs only upwards, so the smaller is
    kept. At low rates the rigid-pair bound is the one that holds.
    """
    d = np.asarray(rec.diodes)
    bounds = []
    pairs = []
    for h in range(2):
        for i, j in ((BACK1, BACK2), (BACK1, BACK3), (BACK2, BACK3)):
            dist = np.linalg.norm(d[:, h, i] - d[:, h, j], axis=-1)
            dist = dist[np.isfinite(dist)]
            if dist.size >= 100:
                pairs.append(1.4826 * float(np.median(np.abs(dist - np.median(dist)))) / math.sqrt(2.0))
    if pairs:
        bounds.append(float(np.median(pairs)))
    dt = np.diff(rec.t)
    even = np.abs(dt[1:] - dt[:-1]) < 0.05 * np.median(dt)  # evenly spaced triples only
    sec = (d[2:] - 2 * d[1:-1] + d[:-2])[even]
    vals = np.abs(sec[np.isfinite(sec)])
    if vals.size >= 30:
        bounds.append(1.4826 * float(np.median(vals)) / math.sqrt(6.0))
    if not bounds:
        return _N_STD_FLOOR * 10, 0.0  # too little data to estimate: 0.5 mm
    white = max(min(bounds), _N_STD_FLOOR)
    slow = math.sqrt(max(0.0, float(np.median(pairs)) ** 2 - white**2)) if pairs else 0.0
    return white, slow


def estimate_motion(rec: Recording, window_s: float = 0.02) -> tuple[float, float, float]:
    """Scales of the diodes' motion: ``(jerk m/s^3, acceleration m/s^2, speed m/s)``.

    Finite differences over a lag of ``m`` frames, ``m * dt`` about ``window_s`` (at least one frame), so that
    mocap noise hardly enters at high rates: speed ``|Δ_m x| / (m dt)``, acceleration ``|Δ²_m x| / (m dt)^2``,
    jerk ``|Δ³_m x| / (m dt)^3``. Returns the 99th percentile of the jerk and of the acceleration and the
    99.9th of the speed, over all diodes and frames, with floors of 200 m/s^3, 10 m/s^2 and 2 m/s (a hand's
    comfortable motion). An isolated outlier spoils three or four differences, so outliers up to about
    0.25 % of the sightings leave the estimates alone.
    """
    d = np.asarray(rec.diodes)
    dt = float(np.median(np.diff(rec.t)))
    m = max(1, int(round(window_s / dt)))
    if d.shape[0] <= 3 * m:
        return 200.0, 10.0, 2.0

    def pct(v, q, floor):
        v = v[np.isfinite(v)]
        return max(float(np.percentile(v, q)), floor) if v.size >= 100 else floor

    # every s-th starting frame is plenty for percentiles (about 10^5 differences)
    s = max(1, int(d.shape[0] * d.shape[1] * d.shape[2] // 100_000))
    n = d.shape[0] - 3 * m
    i0 = np.arange(0, n, s)

    def at(k):
        return d[i0 + k]

    vel = np.linalg.norm(at(m) - at(0), axis=-1) / (m * dt)
    acc = np.linalg.norm(at(2 * m) - 2 * at(m) + at(0), axis=-1) / (m * dt) ** 2
    jerk = np.linalg.norm(at(3 * m) - 3 * at(2 * m) + 3 * at(m) - at(0), axis=-1) / (m * dt) ** 3
    return pct(jerk, 99, 200.0), pct(acc, 99, 10.0), pct(vel, 99.9, 2.0)
