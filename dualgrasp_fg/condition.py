"""Track conditioning: outlier gating and short-gap filling of the diode tracks (issue 4, point 1).

Every diode of both gloves is tracked by a Kalman filter, by default constant-acceleration (per axis the state
is position, velocity and acceleration; process noise ``Q_discrete_white_noise(dim=3, dt, var=(jerk*dt)**2)``
from filterpy, an acceleration change of ``jerk * dt`` per frame), or constant-velocity (``model="cv"``,
``Q_discrete_white_noise(dim=2, dt, var=accel**2)``). The noise follows the recording's own frame intervals;
the mocap noise and the motion scales (jerk, acceleration, speed) are given or estimated from the recording
(:func:`noise_components`, :func:`estimate_motion`), so the gate stays open during the recording's own fastest
moves and re-acquires a diode after a gap.

What it does to a recording
---------------------------
0. **Hand-shape check** (:func:`shape_residuals`, :func:`shape_outliers`, :attr:`ConditionParams.shape_gate`).
   The diodes of one glove move together: whatever a hand does between frames that a straight line in time
   does not follow is nearly the same for all its diodes. Per sighting and per prediction (a linear
   prediction out of two other frames: two interpolations, two extrapolations), the residual is what is left
   of the sighting's own deviation from the prediction once the hand's median deviation (per axis, over its
   diodes seen in the same three frames, at least four) is taken out. A sighting is rejected before the
   Kalman pass, which then never sees it, when every prediction that judged it puts it beyond the threshold
   — ``shape_gate`` (4) times the recording's 99th percentile of residuals, and at least 2 mm — and one of
   them also beyond five times its hand's median residual in that frame (a brief fast turn raises the whole
   hand's residuals, an outlier only its own). A verdict needs two predictions that share no frame, so that
   one bad neighbouring frame cannot condemn a good sighting; a second pass, with the first pass's
   rejections taken out, judges the sightings next to gaps. This is what catches reflections at low rates,
   where a hand moves centimetres between frames and no per-diode motion model can tell them from motion:
   at the paper's 25 Hz, on the simulator's default profile (drill, bottle, book, phone, seeds 0-2, 60 s;
   ``benchmarks/bench_frontend.py --gate-survey`` at 5a53a29), 99.2 % of the 2-6 cm outliers are rejected and
   0.0097 % of the good sightings, against 53.5 % and 0.33 % with the Kalman gate alone. From 50 Hz up the
   Kalman gate alone rejects as many outliers (50 Hz: 99.8 % either way, good sightings 0.0013 % with the check
   against 0.022 % without; 120 and 240 Hz: 98.6 % and 100 %, good sightings the same to 0.0001 %). It needs four diodes of a hand seen in three frames; elsewhere the Kalman gate
   alone decides. Cost: about 0.6 s for 120 s of both gloves at 480 Hz.
1. **Gate.** Two gated filters run over each track, one forward and one backward in time. Each keeps out of
   its own update the sightings whose squared Mahalanobis distance to its prediction
   ``d^2 = |z - x^-|^2 / (P^-_pp + r^2)`` exceeds the chi-square(3) quantile ``gate_probability`` (it *flags*
   them). The verdict on a sighting fuses the two predictions of it — the forward one from the sightings
   before it, the backward one from those after — into the leave-one-out (two-filter smoother) prediction
   ``P_c = (1/P_f + 1/P_b)^-1``, ``x_c = P_c (x_f/P_f + x_b/P_b)``, and the sighting is **rejected** when
   ``|z - x_c|^2 / (P_c + r^2)`` exceeds the same quantile (:func:`_combine`). Each side counts by what it
   knows: right after a gap, where one direction knows nothing (or has just restarted and predicts
   centimetres wide), the other decides. A filter that has used fewer than ``_CONFIRM`` (6) sightings since it
   started is not fused with a confirmed one (it may have started on an outlier), and a filter that flags the
   first sighting after its start restarts there. A filter that has flagged everything for ``reset_after_s``
   restarts from the current sighting (re-acquisition after a real jump), and a filter that has used nothing
   for ``reset_gap_s`` starts afresh. A kept sighting flagged by one filter is *contested*; a run of contested
   sightings with rejected ones right before and after it lies inside an outlier burst and is rejected too.
   (Before this, a sighting was rejected only when every informed filter flagged it; at 120 Hz that let a
   quarter of the simulator's outliers through, most of them next to a gap.)
2. **Fill.** With the rejected sightings removed, a Kalman filter + Rauch-Tung-Striebel smoother runs around
   each *interior* gap (seen on both sides, by uncontested sightings) of at most ``max_gap_s``, and its
   samples get the smoothed position. Longer gaps, and gaps at the start or end of a track, stay NaN.
3. **Report.** :class:`ConditionReport` marks every rejected, contested and filled sample (``[T, 2, 9]``
   bool) and gives the standard deviation of each filled position. Seen samples are returned unchanged (not
   smoothed): conditioning only removes and fills, it never moves a measurement. A rejected sample inside a
   short gap is then filled too, and is marked both rejected and filled.

Speed
-----
The filter equations are written out for the (position, velocity[, acceleration]) covariance that the x, y
and z axes share (isotropic measurement and process noise, and a diode is seen in all three axes or none),
and run batched over all tracks in numpy. Long tracks are cut into chunks of ``chunk_frames`` that are
processed side by side, each started ``chunk_overlap_frames`` early and ended as much later; the filter
forgets its start within far fewer frames, so the chunked result equals the sequential one to rounding
(tested against a filterpy ``KalmanFilter`` / ``rts_smoother`` reference, ``backend="filterpy"``, which is
about 150 times slower). 120 s of both gloves at 480 Hz take a few seconds (benchmarks/bench_frontend.py).

Limits
------
At low rates a hand moves centimetres between frames in ways no smooth model predicts, and the motion scales
estimated from finite differences are inflated by the mocap noise: at 25 Hz the Kalman model's spread is about
ten times the actual innovations' (median d^2 0.27 against chi-square(3)'s 2.37 on the simulator), and alone
it catches about half of the simulator's 2-6 cm reflections; the hand-shape check (step 0) covers that. Its
threshold follows the recording's own residuals: where the hand moves fast relative to the rate for much of
the recording (a hand turning at several rad/s all through, or 10 Hz) the threshold rises to centimetres and
the check loses its power rather than throwing good sightings away; a brief fast turn raises its hand's median
residual with it and is kept. A reflection that sits where the diode will be a frame later, or two outliers
among a hand's four seen diodes, can pass it. ``scale_window_s`` rescales the
Kalman gate by the track's local robust innovation scale; it is off by default.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from .errors import ConditioningError
from .layout import DIODE_ROLES, HAND_PREFIX
from .recording import Recording

__all__ = [
    "ConditionParams",
    "ConditionReport",
    "condition_recording",
    "estimate_noise",
    "noise_components",
    "estimate_motion",
    "gap_runs",
    "shape_residuals",
    "shape_outliers",
]

_CONFIRM = 6  # sightings a (re)started filter must have used before its prediction is fused with the other side's
_N_STD_FLOOR = 5e-5  # m: the noise estimate is never below 0.05 mm (no optical mocap is that precise)


@dataclasses.dataclass(frozen=True)
class ConditionParams:
    """Parameters of :func:`condition_recording` (SI units).

    Attributes
    ----------
    model : {"ca", "cv"}
        ``"ca"`` (default): constant acceleration per axis (position, velocity, acceleration), process noise
        ``Q_discrete_white_noise(3, dt, (jerk_std * dt)**2)`` (an acceleration change of ``jerk_std * dt`` per
        frame). ``"cv"``: constant velocity, ``Q_discrete_white_noise(2, dt, accel_std**2)`` (a new white
        acceleration each frame). Human movement is smooth (minimum-jerk-like), so its acceleration changes
        little from frame to frame: the CA model predicts a moving hand far more tightly, which lets the
        gate catch millimetre outliers at 25-100 Hz where the CV model must stay wide to follow the same moves.
    noise_m : float or None
        Mocap noise, standard deviation per axis of a sighting, metres. ``None``: estimated from the recording
        (:func:`estimate_noise`).
    jerk_std_m_s3, accel_std_m_s2, velocity_std_m_s : float or None
        Scales of the hand's motion: jerk (the CA process noise), acceleration (the CV process noise, and the
        CA prior on acceleration when a filter starts) and speed (the prior on velocity when a filter starts).
        ``None``: estimated from the recording (:func:`estimate_motion`: high percentiles of the diodes' own
        jerk, acceleration and speed, with floors of 200 m/s^3, 10 m/s^2 and 2 m/s), so that the gate stays
        open during the recording's own fastest moves, whatever they are — a hand exploring an object peaks
        at 10-20 m/s^2, a hand pushing a racing wheelchair at hundreds. A fixed value that is too low flags good
        sightings in quick moves; one too high lets outliers through.
    gate_probability : float
        Chi-square(3) quantile of the Mahalanobis gate: 0.9999 flags 1 good sighting in 10,000 per filter.
    max_gap_s : float
        Longest interior gap that is filled, seconds (``floor(max_gap_s * rate)`` frames).
    reset_gap_s : float
        A filter that has not used a sighting for this long starts afresh.
    reset_after_s : float
        A filter that has flagged every sighting for this long restarts from the current one.
    scale_window_s : float
        Half-width (s) of the window over which the gate measures the track's own robust innovation scale
        (see the module docstring, *Gate*); 0 turns it off (the model's spread alone).
    shape_gate : float
        The hand-shape check (module docstring, step 0): a sighting is rejected before the Kalman gate when its
        shape residual exceeds ``shape_gate`` times the 99th percentile of the recording's shape residuals.
        Default 4; 0 turns the check off (the Kalman gate alone).
    chunk_frames, chunk_overlap_frames : int
        Batching of long tracks (see the module docstring); the overlap is raised to at least four times
        the longest fillable gap.
    backend : {"numpy", "filterpy"}
        ``"numpy"``: the batched implementation. ``"filterpy"``: the same algorithm, one diode at a time, with
        filterpy's ``KalmanFilter`` (all three axes, full covariance) and ``rts_smoother`` — slow, a reference.
    """

    model: str = "ca"
    noise_m: float | None = None
    jerk_std_m_s3: float | None = None
    accel_std_m_s2: float | None = None
    velocity_std_m_s: float | None = None
    gate_probability: float = 0.9999
    max_gap_s: float = 0.05
    reset_gap_s: float = 0.25
    reset_after_s: float = 0.2
    scale_window_s: float = 0.0
    shape_gate: float = 4.0
    chunk_frames: int = 2048
    chunk_overlap_frames: int = 256
    backend: str = "numpy"

    def __post_init__(self) -> None:
        def pos(name, allow_zero=False):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
                raise ConditioningError(f"ConditionParams.{name} must be a {'non-negative' if allow_zero else 'positive'} "
                                        f"finite number, got {v!r}")

        if self.model not in ("ca", "cv"):
            raise ConditioningError(f"ConditionParams.model must be 'ca' or 'cv', got {self.model!r}")
        for n in ("noise_m", "jerk_std_m_s3", "accel_std_m_s2", "velocity_std_m_s"):
            if getattr(self, n) is not None:
                pos(n)
        for n in ("reset_gap_s", "reset_after_s"):
            pos(n)
        pos("scale_window_s", allow_zero=True)
        pos("shape_gate", allow_zero=True)
        pos("max_gap_s", allow_zero=True)
        if not 0.5 < self.gate_probability < 1.0:
            raise ConditioningError(f"ConditionParams.gate_probability must lie in (0.5, 1), got {self.gate_probability!r}")
        if self.max_gap_s >= self.reset_gap_s:
            raise ConditioningError(
                f"ConditionParams.max_gap_s ({self.max_gap_s} s) must be shorter than reset_gap_s ({self.reset_gap_s} s): "
                "a gap is only filled while the filter still carries information across it"
            )
        if int(self.chunk_frames) < 16 or int(self.chunk_overlap_frames) < 0:
            raise ConditioningError("ConditionParams.chunk_frames must be >= 16 and chunk_overlap_frames >= 0")
        if self.backend not in ("numpy", "filterpy"):
            raise ConditioningError(f"ConditionParams.backend must be 'numpy' or 'filterpy', got {self.backend!r}")


@dataclasses.dataclass(frozen=True)
class ConditionReport:
    """What :func:`condition_recording` did.

    Attributes
    ----------
    rejected : (T, 2, 9) bool
        Sightings removed by the gate (set to NaN, unless then filled).
    filled : (T, 2, 9) bool
        Samples that were not seen (or rejected) and now hold an interpolated position: never a measurement.
    fill_std_m : (T, 2, 9) float
        Standard deviation (per axis, metres) of each filled position against the true one: the RTS
        smoother's, plus the slowly varying part of the mocap error (``slow_noise_m``), which a filled sample
        carries like a seen one; NaN elsewhere.
    contested : (T, 2, 9) bool
        Kept sightings that one of the two gated filters flagged (near an outlier burst, or in a move the
        model did not expect); no gap is filled from a contested sighting.
    shape_rejected : (T, 2, 9) bool
        The part of ``rejected`` that the hand-shape check took out (step 0), before the Kalman gate.
    shape_threshold_m : float
        The shape check's threshold (metres; ``inf`` when it is off or had nothing to judge).
    model, noise_m, jerk_std_m_s3, accel_std_m_s2, velocity_std_m_s, gate_d2, max_gap_frames : the model used
        (given or estimated; ``gate_d2`` is the chi-square threshold on d^2).
    n_seen, n_rejected, n_filled, n_gaps_left : int
        Seen sightings in the input, rejected ones, filled samples, and interior gaps left unfilled
        (longer than the limit).
    seconds : float
        Wall time.
    """

    rejected: np.ndarray
    filled: np.ndarray
    fill_std_m: np.ndarray
    contested: np.ndarray
    model: str
    noise_m: float
    noise_estimated: bool
    slow_noise_m: float
    jerk_std_m_s3: float
    accel_std_m_s2: float
    velocity_std_m_s: float
    gate_d2: float
    max_gap_frames: int
    n_seen: int
    n_rejected: int
    n_filled: int
    n_gaps_left: int
    seconds: float
    shape_rejected: np.ndarray | None = None
    shape_threshold_m: float = math.inf

    def __post_init__(self) -> None:
        if self.shape_rejected is None:
            object.__setattr__(self, "shape_rejected", np.zeros_like(np.asarray(self.rejected, bool)))
        for k in ("rejected", "filled", "fill_std_m", "contested", "shape_rejected"):
            a = np.array(getattr(self, k), copy=True)
            a.setflags(write=False)
            object.__setattr__(self, k, a)

    def summary(self) -> str:
        """One line for logs and ``dualgrasp info``."""
        frac = self.n_rejected / self.n_seen if self.n_seen else 0.0
        n_shape = int(np.sum(self.shape_rejected))
        return (f"{self.n_rejected} of {self.n_seen} sightings rejected ({100 * frac:.2f} %; {n_shape} by the hand-shape "
                f"check), {self.n_filled} samples "
                f"filled (gaps <= {self.max_gap_frames} frames), {self.n_gaps_left} longer gaps left; mocap noise "
                f"{1e3 * self.noise_m:.3f} mm{' (estimated)' if self.noise_estimated else ''}, {self.model.upper()} model "
                f"(jerk {self.jerk_std_m_s3:.3g} m/s^3, acceleration {self.accel_std_m_s2:.3g} m/s^2), gate d2 > {self.gate_d2:.1f}")


# ---------------------------------------------------------------------------------------------------------
# helpers


def gap_runs(seen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of unseen samples in one track.

    Parameters
    ----------
    seen : (T,) bool

    Returns
    -------
    start, end : (G,) int
        Half-open frame ranges ``[start, end)`` of each run of ``~seen``.
    interior : (G,) bool
        The run has a seen sample on both sides.
    """
    seen = np.asarray(seen, bool)
    miss = np.r_[False, ~seen, False].astype(np.int8)
    d = np.diff(miss)
    start = np.flatnonzero(d == 1)
    end = np.flatnonzero(d == -1)
    interior = (start > 0) & (end < seen.size)
    return start, end, interior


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
    from .layout import BACK1, BACK2, BACK3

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


@dataclasses.dataclass(frozen=True)
class _Model:
    order: int  # 2: constant velocity (pos, vel); 3: constant acceleration (pos, vel, acc)
    r2: float  # measurement variance per axis
    q2: float  # process noise: Q_discrete_white_noise(order, dt, var=q2 * dt**qpow)
    qpow: int
    v02: float  # velocity prior variance at (re)initialisation
    a02: float  # acceleration prior variance (order 3)
    thr: float  # gate on d^2 (inf: no gate)
    reset_gap: float
    reset_after: float
    scale_window: float = 0.0  # half-width (s) of the gate's robust local innovation scale (0: none)


def _q(dt, sa2):
    """Entries (q00, q01, q11) of filterpy's Q_discrete_white_noise(2, dt, sa2)."""
    return sa2 * dt**4 / 4.0, sa2 * dt**3 / 2.0, sa2 * dt**2


def _q3(dt, var):
    """Entries (q00, q01, q02, q11, q12, q22) of filterpy's Q_discrete_white_noise(3, dt, var)."""
    return (var * dt**4 / 4.0, var * dt**3 / 2.0, var * dt**2 / 2.0, var * dt**2, var * dt, var * np.ones_like(dt))


# covariance entries, upper triangle row by row: order 2 (p00, p01, p11); order 3 (p00, p01, p02, p11, p12, p22)
_TRI = {2: ((0, 0), (0, 1), (1, 1)), 3: ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))}


def _predict(P, x, d, h, m: _Model, q):
    """In place: P <- F P F^T + Q, x <- F x, for F = [[1, d, d^2/2], [0, 1, d], [0, 0, 1]] (its top-left 2x2
    for order 2). Entry-major layout: ``P`` [entries, N], ``x`` [order, 3, N]; ``h = d^2 / 2``."""
    if m.order == 2:
        a, b, e = P
        a += d * (2 * b + d * e) + q[0]
        b += d * e + q[1]
        e += q[2]
        x[0] += d * x[1]
        return
    a, b, c, e, f, g = P
    r01 = b + d * e + h * f
    r02 = c + d * f + h * g
    r12 = f + d * g
    a += d * b + h * c + d * r01 + h * r02 + q[0]
    b[:] = r01 + d * r02 + q[1]
    c[:] = r02 + q[2]
    e += d * f + d * r12 + q[3]
    f[:] = r12 + q[4]
    g += q[5]
    x[0] += d * x[1] + h * x[2]
    x[1] += d * x[2]


def _forward(z: np.ndarray, dt: np.ndarray, m: _Model, store: bool, predictions: bool = False):
    """One Kalman filter pass over N tracks (gated when ``m.thr`` is finite).

    ``z`` [N, L, 3] (NaN: not seen), ``dt`` [N, L] (``dt[:, k]`` from step k-1 to k). The x, y and z axes
    share one covariance (``m.order`` x ``m.order``, kept as its upper-triangle entries). Returns ``flag``
    [N, L] (sighting flagged by the gate), ``informed`` [N, L] (the filter had information when the sighting
    came) and, with ``store``, the filtered states [N, L, 3, order], filtered and predicted covariance entries
    [N, L, entries] and ``linked`` [N, L] (step k was predicted from step k-1) for :func:`_rts`; with
    ``predictions``, instead, the predicted position [N, L, 3] and its variance per axis [N, L] at each step
    (from the sightings before it; NaN where the filter had no information) and whether the filter was still
    unconfirmed there (fewer than ``_CONFIRM`` sightings used since its start), for :func:`_combine`.
    """
    N, L, _ = z.shape
    n = m.order
    tri = _TRI[n]
    ne = len(tri)
    I = np.array([i for i, _ in tri])
    J = np.array([j for _, j in tri])
    seen_t = np.ascontiguousarray(~np.isnan(z[..., 0]).T)  # [L, N]
    zz = np.ascontiguousarray(np.where(np.isnan(z), 0.0, z).transpose(1, 2, 0))  # [L, 3, N]
    dtt = np.ascontiguousarray(dt.T)  # [L, N]
    var = m.q2 * dtt ** m.qpow
    q = np.ascontiguousarray(np.stack(_q(dtt, var) if n == 2 else _q3(dtt, var), axis=1))  # [L, ne, N]
    ht = dtt * dtt / 2
    x = np.zeros((n, 3, N))
    P = np.zeros((ne, N))
    P0 = np.zeros(ne)
    P0[tri.index((0, 0))] = m.r2
    P0[tri.index((1, 1))] = m.v02
    if n == 3:
        P0[tri.index((2, 2))] = m.a02
    init = np.zeros(N, bool)
    since = np.zeros(N)  # time since the last used sighting
    rej = np.zeros(N)  # duration of the current run of flagged sightings
    inrej = np.zeros(N, bool)
    nused = np.zeros(N, np.int64)  # sightings used since the filter (re)started
    flag = np.zeros((L, N), bool)
    informed = np.zeros((L, N), bool)
    if store:
        xs = np.full((L, n, 3, N), np.nan)
        Pf = np.full((L, ne, N), np.nan)
        Pp = np.full((L, ne, N), np.nan)
        linked = np.zeros((L, N), bool)
    if predictions:
        xp = np.full((L, 3, N), np.nan)
        vp = np.full((L, N), np.nan)
        young = np.zeros((L, N), bool)
    gate = math.isfinite(m.thr)
    no = np.zeros(N, bool)
    for k in range(L):
        if k > 0:
            d = dtt[k]
            _predict(P, x, d, ht[k], m, q[k])
            since += d
            rej += d
            # a filter that has not used a sighting for reset_gap starts afresh
            init &= since <= m.reset_gap
        sk = seen_t[k]
        if store:
            linked[k] = init
            Pp[k] = P
        inf_k = init & sk
        if predictions:
            xp[k][:, init] = x[0][:, init]
            vp[k][init] = P[0][init]
            young[k] = init & (nused < _CONFIRM)
        S = P[0] + m.r2
        y = zz[k] - x[0]  # [3, N]
        if gate:
            d2 = np.einsum("ij,ij->j", y, y) / S
            fl = inf_k & (d2 > m.thr)
            # re-acquisition: a filter that flagged everything for reset_after restarts here, and so does one
            # that flags the first sighting after its start (it started on an outlier)
            restart = fl & ((inrej & (rej >= m.reset_after)) | (nused == 1))
            fl ^= restart
            flag[k] = fl
            upd = inf_k & ~fl & ~restart
            informed[k] = inf_k & ~restart
        else:
            restart = no
            fl = no
            upd = inf_k
            informed[k] = inf_k
        if upd.any():
            w = np.where(upd, 1.0 / S, 0.0)
            p0 = P[:n] * w  # K = P[0, i] / S (entries (0, i) come first)
            x += p0[:, None, :] * y[None]
            P -= P[I] * p0[J]  # P_ij -= P_0i P_0j / S  (P[I] is P[0, i] via entry (0, i))
        new = sk & (~init | restart)
        if new.any():
            x[:, :, new] = 0.0
            x[0, :, new] = zz[k][:, new].T
            P[:, new] = P0[:, None]
            init |= new
            if store:
                linked[k, new] = False
        used = upd | new
        since[used] = 0.0
        nused[upd] += 1
        nused[new] = 1
        if gate:
            rej[fl & ~inrej] = 0.0  # a run of flagged sightings starts
            inrej = (inrej | fl) & ~used
        if store:
            xs[k][:, :, init] = x[:, :, init]
            Pf[k][:, init] = P[:, init]
    if store:
        return flag.T, informed.T, (xs.transpose(3, 0, 2, 1), Pf.transpose(2, 0, 1), Pp.transpose(2, 0, 1), linked.T)
    if predictions:
        return flag.T, informed.T, (xp.transpose(2, 0, 1), vp.T, young.T)
    return flag.T, informed.T, None


def _full(Pe: np.ndarray, n: int) -> np.ndarray:
    """Covariance entries [..., len(tri)] -> symmetric matrices [..., n, n]."""
    M = np.empty(Pe.shape[:-1] + (n, n))
    for e, (i, j) in enumerate(_TRI[n]):
        M[..., i, j] = M[..., j, i] = Pe[..., e]
    return M


def _rts(dt, xs, Pf, Pp, linked):
    """Rauch-Tung-Striebel backward pass; returns smoothed positions [N, L, 3] and their variance [N, L].

    ``C_k = P_k F^T (P^-_{k+1})^-1``, ``x^s_k = x_k + C_k (x^s_{k+1} - F x_k)``,
    ``P^s_k = P_k + C_k (P^s_{k+1} - P^-_{k+1}) C_k^T``; no smoothing across a filter restart (``linked``).
    """
    N, L = dt.shape
    n = xs.shape[-1]
    xsm = xs.copy()
    Ps = _full(Pf, n)
    for k in range(L - 2, -1, -1):
        ok = linked[:, k + 1] & np.isfinite(Pf[:, k, 0])
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        d = dt[idx, k + 1]
        F = np.zeros((idx.size, n, n))
        for i in range(n):
            F[:, i, i] = 1.0
        F[:, 0, 1] = d
        if n == 3:
            F[:, 1, 2] = d
            F[:, 0, 2] = d * d / 2
        Pk = Ps[idx, k]  # still the filtered covariance at k
        Ppk = _full(Pp[idx, k + 1], n)
        C = np.linalg.solve(Ppk, F @ Pk).transpose(0, 2, 1)  # P F^T Pp^-1 (Pp, P symmetric)
        xf = xs[idx, k]  # [i, 3, n]
        r = xsm[idx, k + 1] - xf @ F.transpose(0, 2, 1)
        xsm[idx, k] = xf + r @ C.transpose(0, 2, 1)
        Ps[idx, k] = Pk + C @ (Ps[idx, k + 1] - Ppk) @ C.transpose(0, 2, 1)
    return xsm[..., 0], Ps[..., 0, 0]


def _combine(z, fwd_flag, fwd_inf, fwd_pred, bwd_flag, bwd_inf, bwd_pred, r2: float):
    """The gate's verdict on each sighting from both filters' predictions of it.

    The forward filter predicts sighting k from the sightings before it, ``N(x_f, P_f)`` per axis, the backward
    filter from those after it, ``N(x_b, P_b)``; given the track they are independent, so the leave-one-out
    (two-filter smoother) prediction of k is their fusion ``P_c = (1/P_f + 1/P_b)^-1``,
    ``x_c = P_c (x_f / P_f + x_b / P_b)`` (only the informed side where one knows nothing). A sighting is
    judged by ``d^2 = |z - x_c|^2 / (P_c + r^2)`` (see :func:`_decide`): each side counts by what it knows, so
    a filter that has just restarted after a gap (a wide prediction) no longer vetoes what the other side
    clearly sees as an outlier, and a sighting surrounded by good ones is judged on both sides at once.

    Parameters
    ----------
    z : (n, T, 3) sightings (NaN: unseen)
    fwd_flag, fwd_inf, bwd_flag, bwd_inf : (n, T) bool
        Each filter's own gate flags and whether it had information there.
    fwd_pred, bwd_pred : ((n, T, 3), (n, T), (n, T) bool)
        Each filter's predicted position, its variance per axis and whether it was unconfirmed (from
        :func:`_forward`). An unconfirmed side (fewer than ``_CONFIRM`` sightings since it started: it may have
        started on an outlier) is left out where the other side is confirmed.

    Returns
    -------
    d2 : (n, T) float
        The fused squared Mahalanobis distance (NaN where neither filter was informed or nothing was seen).
    s : (n, T) float
        Its denominator ``P_c + r^2`` (metres^2 per axis).
    flagged : (n, T) bool
        Flagged by at least one informed filter's own gate.
    """
    ff = fwd_flag & fwd_inf
    bf = bwd_flag & bwd_inf
    # a filter that has only just (re)started may have started on an outlier: its prediction is not fused
    # with a confirmed one from the other side (track confirmation); two unconfirmed sides are fused
    fuse_f = fwd_inf & ~(fwd_pred[2] & bwd_inf & ~bwd_pred[2])
    fuse_b = bwd_inf & ~(bwd_pred[2] & fwd_inf & ~fwd_pred[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        wf = np.where(fuse_f, 1.0 / fwd_pred[1], 0.0)
        wb = np.where(fuse_b, 1.0 / bwd_pred[1], 0.0)
        w = wf + wb
        xc = (np.where(fuse_f[..., None], fwd_pred[0], 0.0) * wf[..., None]
              + np.where(fuse_b[..., None], bwd_pred[0], 0.0) * wb[..., None]) / w[..., None]
        S = 1.0 / w + r2
        d2 = np.sum((z - xc) ** 2, axis=-1) / S
    ok = (fwd_inf | bwd_inf) & (w > 0) & ~np.isnan(d2)
    return np.where(ok, d2, np.nan), np.where(ok, S, np.nan), ff | bf


def _decide(d2, S, flagged, t, r2: float, thr: float, scale_window_s: float):
    """Rejected and contested sightings from the fused distances of :func:`_combine`, with a robust scale.

    The model's predicted spread is set for the recording's fastest moves (:func:`estimate_motion`), so where
    the hand moves gently — most of the time, and at low frame rates by far the largest part of the spread —
    it is too wide and lets centimetre outliers through. Each sighting's ``d^2`` is therefore rescaled by the
    local robust innovation scale ``kappa = median(d^2) / median(chi2_3)`` over the track's own sightings within
    ``scale_window_s`` of it (medians of 0.25 s bins, then the median of the bins in the window; blind to the
    odd outlier), never widened (``kappa <= 1``) and never narrower than the sighting's own white noise
    (``kappa S >= r^2``): ``d^2_eff = |z - x_c|^2 / max(kappa S, r^2)``. Where the model fits
    (480 Hz, kappa ~ 1) this changes nothing. Works on (n, T) arrays; ``t`` (T,) timestamps.
    """
    from scipy.stats import chi2

    n, T = d2.shape
    kappa = np.ones((n, T))
    if scale_window_s > 0 and T > 1:
        med = float(chi2.median(3))
        b = np.floor((t - t[0]) / 0.25).astype(np.int64)
        nb = int(b[-1]) + 1
        half = max(1, int(round(scale_window_s / 0.25)))
        for i in range(n):
            ok = np.isfinite(d2[i])
            if ok.sum() < 20:
                continue
            order = np.lexsort((d2[i][ok], b[ok]))  # by bin, then by value
            bins = b[ok][order]
            vals = d2[i][ok][order]
            starts = np.searchsorted(bins, np.arange(nb))
            ends = np.searchsorted(bins, np.arange(nb), side="right")
            cnt = ends - starts
            bm = np.full(nb, np.nan)
            has = cnt > 0
            bm[has] = vals[starts[has] + (cnt[has] - 1) // 2]  # lower median of each bin
            pad = np.r_[np.full(half, np.nan), bm, np.full(half, np.nan)]
            win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
            with np.errstate(all="ignore"):
                import warnings

                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    loc = np.nanmedian(win, axis=1)
            loc = np.where(np.isfinite(loc), loc / med, 1.0)
            kappa[i] = np.minimum(loc[b], 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        eff = d2 * S / np.maximum(kappa * S, r2)
    rejected = np.isfinite(eff) & (eff > thr)
    return rejected, flagged & ~rejected


def _sandwich(rejected: np.ndarray, contested: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Reject runs of contested sightings that have rejected sightings right before and right after them.

    A long outlier burst (a reflection that lasts tens of frames) makes each filter coast on its prediction
    until its gate has grown wide enough to take a few of the burst's sightings, which the other filter then
    flags: such a contested run inside a burst is part of it. Works on [n, T] arrays; returns the new
    ``rejected``.
    """
    out = rejected.copy()
    for i in np.flatnonzero((contested & seen).any(axis=1)):
        k = np.flatnonzero(seen[i])  # the seen frames in order
        r = rejected[i, k]
        c = contested[i, k]
        m = np.r_[False, c, False].astype(np.int8)
        d = np.diff(m)
        for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
            if a > 0 and b < k.size and r[a - 1] and r[b]:
                out[i, k[a:b]] = True
    return out


def _windows(T: int, chunk: int, overlap: int):
    """(window start, window end, emit start, emit end) covering [0, T)."""
    out = []
    for es in range(0, T, chunk):
        ee = min(T, es + chunk)
        out.append((max(0, es - overlap), min(T, ee + overlap), es, ee))
    return out


def _run_batched(Z: np.ndarray, t: np.ndarray, m: _Model, gated: _Model, chunk: int, overlap: int, fill_mask):
    """Gate and smooth tracks Z [n, T, 3]; returns rejected [n, T], smoothed pos [n, T, 3], var [n, T].

    The gate runs on chunks of the tracks side by side (see the module docstring); the smoother runs on one
    window per gap to fill, reaching ``overlap`` frames to either side of it.
    """
    n, T, _ = Z.shape
    dt_full = np.r_[0.0, np.diff(t)]
    nominal = float(np.median(np.diff(t)))

    def batch(src, spans):
        """Rows (track, window start, window end) of src [n, T, 3] -> padded z [B, L, 3], dt [B, L]."""
        L = max(we - ws for _, ws, we in spans)
        zb = np.full((len(spans), L, 3), np.nan)
        db = np.full((len(spans), L), nominal)
        for r, (i, ws, we) in enumerate(spans):
            zb[r, : we - ws] = src[i, ws:we]
            db[r, : we - ws] = dt_full[ws:we]
        db[:, 0] = 0.0
        return zb, db

    win = _windows(T, chunk, overlap)
    spans = [(i, ws, we) for ws, we, _, _ in win for i in range(n)]
    zb, db = batch(Z, spans)
    dr = np.roll(db[:, ::-1], 1, axis=1)
    dr[:, 0] = 0.0

    def gate_pass(src):
        """Both gated filters over the tracks ``src`` (sightings removed as NaN), judging every sighting of Z."""
        sb_, _ = batch(src, spans)
        unseen = np.isnan(sb_[..., 0])
        ff, fi, fp = _forward(sb_, db, gated, store=False, predictions=True)
        bf, bi, bp = _forward(sb_[:, ::-1], dr, gated, store=False, predictions=True)
        bf, bi, bp = bf[:, ::-1], bi[:, ::-1], tuple(a[:, ::-1] for a in bp)
        # a sighting removed from src is still judged by the filters' predictions of it
        fi = fi | (unseen & np.isfinite(fp[1]))
        bi = bi | (unseen & np.isfinite(bp[1]))
        db2, sb, flb = _combine(zb, ff, fi, fp, bf, bi, bp, gated.r2)
        d2 = np.empty((n, T))
        S = np.empty((n, T))
        flagged = np.empty((n, T), bool)
        for r, (i, ws, we) in enumerate(spans):
            es, ee = win[r // n][2:]
            d2[i, es:ee] = db2[r, es - ws : ee - ws]
            S[i, es:ee] = sb[r, es - ws : ee - ws]
            flagged[i, es:ee] = flb[r, es - ws : ee - ws]
        return _decide(d2, S, flagged, t, gated.r2, gated.thr, gated.scale_window)

    rejected, contested = gate_pass(Z)
    seen = ~np.isnan(Z[..., 0])
    rejected = _sandwich(rejected, contested, seen)
    contested &= ~rejected

    clean = np.where(rejected[..., None], np.nan, Z)
    pos = np.full((n, T, 3), np.nan)
    var = np.full((n, T), np.nan)
    gaps = []  # (track, gap start, gap end)
    if fill_mask is not None:
        want = fill_mask(~np.isnan(clean[..., 0]), contested)
        for i in np.flatnonzero(want.any(axis=1)):
            s, e, _ = gap_runs(~want[i])
            gaps += [(i, a, b) for a, b in zip(s, e)]
    if gaps:
        fspans = [(i, max(0, a - overlap), min(T, b + overlap)) for i, a, b in gaps]
        zf, dfb = batch(clean, fspans)
        _, _, st = _forward(zf, dfb, m, store=True)
        sp, sv = _rts(dfb, *st)
        for r, ((i, a, b), (_, ws, _)) in enumerate(zip(gaps, fspans)):
            pos[i, a:b] = sp[r, a - ws : b - ws]
            var[i, a:b] = sv[r, a - ws : b - ws]
    return rejected, contested, pos, var


# ---------------------------------------------------------------------------------------------------------
# the filterpy reference: one track at a time, 6-state KalmanFilter, filterpy's rts_smoother


def _filterpy_pass(z: np.ndarray, t: np.ndarray, m: _Model, store: bool):
    """The same filter as :func:`_forward` (+ :func:`_rts`) for one track, with filterpy's 3n-state
    ``KalmanFilter`` (full covariance over x, y, z) and ``KalmanFilter.rts_smoother``."""
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    T = z.shape[0]
    n = m.order
    kf = KalmanFilter(dim_x=3 * n, dim_z=3)
    # state order (x, vx[, ax], y, vy[, ay], z, vz[, az]): order_by_dim=True blocks
    kf.H = np.zeros((3, 3 * n))
    for a in range(3):
        kf.H[a, a * n] = 1.0
    kf.R = np.eye(3) * m.r2
    prior = [m.r2, m.v02, m.a02][:n] * 3

    def FQ(d):
        F1 = np.array([[1.0, d, d * d / 2], [0.0, 1.0, d], [0.0, 0.0, 1.0]])[:n, :n]
        Q = Q_discrete_white_noise(dim=n, dt=d, var=m.q2 * d**m.qpow, block_size=3, order_by_dim=True)
        return np.kron(np.eye(3), F1), Q

    flag = np.zeros(T, bool)
    informed = np.zeros(T, bool)
    xp = np.full((T, 3), np.nan)  # predicted position and its variance per axis (before each update)
    vp = np.full(T, np.nan)
    young = np.zeros(T, bool)
    init = False
    since = rej = 0.0
    nused = 0
    inrej = False
    segs, cur = [], None  # filtered (k, x, P, F, Q) of each stretch between restarts
    for k in range(T):
        if k > 0:
            d = t[k] - t[k - 1]
            F, Q = FQ(d)
            if init:
                kf.F, kf.Q = F, Q
                kf.predict()
            since += d
            rej += d
        else:
            F, Q = FQ(0.0)
        if init and since > m.reset_gap:
            init = False
        seen = not np.isnan(z[k, 0])
        restart = False
        if init:
            xp[k] = kf.x[[0, n, 2 * n], 0]
            vp[k] = kf.P[0, 0]
            young[k] = nused < _CONFIRM
        if init and seen:
            y = z[k] - kf.H @ kf.x[:, 0]
            S = kf.H @ kf.P @ kf.H.T + kf.R
            d2 = float(y @ np.linalg.solve(S, y))
            fl = d2 > m.thr
            if fl and ((inrej and rej >= m.reset_after) or nused == 1):
                restart, fl = True, False
            flag[k] = fl
            informed[k] = not restart
            if not fl and not restart:
                kf.update(z[k])
            used = not fl
        else:
            used = seen
        if used and init and not restart:
            nused += 1
        if seen and (not init or restart):
            nused = 1
            kf.x = np.zeros((3 * n, 1))
            kf.x[[0, n, 2 * n], 0] = z[k]
            kf.P = np.diag(prior)
            init = True
            if store:
                cur = []
                segs.append(cur)
        if used:
            since = 0.0
        if flag[k] and not inrej:
            rej = 0.0
        inrej = (inrej or flag[k]) and not used
        if store and init:
            cur.append((k, kf.x[:, 0].copy(), kf.P.copy(), F, Q))
        elif store:
            cur = None
    if not store:
        return flag, informed, (xp, vp, young)
    pos = np.full((T, 3), np.nan)
    var = np.full(T, np.nan)
    for seg in segs:
        ks = [s[0] for s in seg]
        xsm, Psm, _, _ = kf.rts_smoother(np.array([s[1] for s in seg]), np.array([s[2] for s in seg]),
                                         [s[3] for s in seg], [s[4] for s in seg])
        pos[ks] = xsm[:, [0, n, 2 * n]]
        var[ks] = Psm[:, 0, 0]
    return flag, informed, pos, var


def _run_filterpy(Z, t, m, gated, fill_mask):
    n, T, _ = Z.shape
    rejected = np.zeros((n, T), bool)
    pos = np.full((n, T, 3), np.nan)
    var = np.full((n, T), np.nan)
    tr = -t[::-1]
    contested = np.zeros((n, T), bool)
    for i in range(n):
        ff, fi, fp = _filterpy_pass(Z[i], t, gated, store=False)
        bf, bi, bp = _filterpy_pass(Z[i][::-1], tr, gated, store=False)
        d2, S, fl = _combine(Z[i][None], ff[None], fi[None], tuple(a[None] for a in fp), bf[None, ::-1],
                             bi[None, ::-1], tuple(a[None, ::-1] for a in bp), gated.r2)
        rejected[i], contested[i] = (a[0] for a in _decide(d2, S, fl, t, gated.r2, gated.thr, gated.scale_window))
    rejected = _sandwich(rejected, contested, ~np.isnan(Z[..., 0]))
    contested &= ~rejected
    clean = np.where(rejected[..., None], np.nan, Z)
    if fill_mask is not None:
        want = fill_mask(~np.isnan(clean[..., 0]), contested)
        for i in np.flatnonzero(want.any(axis=1)):
            _, _, pos[i], var[i] = _filterpy_pass(clean[i], t, m, store=True)
    return rejected, contested, pos, var


# ---------------------------------------------------------------------------------------------------------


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


def condition_recording(rec: Recording, params: ConditionParams | None = None) -> tuple[Recording, ConditionReport]:
    """Gate outliers and fill short gaps of every diode track (see the module docstring).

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
    from scipy.special import gammaincinv

    p = params if params is not None else ConditionParams()
    if not isinstance(p, ConditionParams):
        raise ConditioningError(f"params must be ConditionParams, got {type(p).__name__}")
    t0 = time.perf_counter()
    t = np.asarray(rec.t, float)
    T = t.size
    rate = rec.rate
    estimated = p.noise_m is None
    white, slow = noise_components(rec)
    noise = white if estimated else float(p.noise_m)
    if p.accel_std_m_s2 is None or p.velocity_std_m_s is None or p.jerk_std_m_s3 is None:
        jerk_est, acc_est, vel_est = estimate_motion(rec)
    jerk = float(p.jerk_std_m_s3) if p.jerk_std_m_s3 is not None else jerk_est
    accel = float(p.accel_std_m_s2) if p.accel_std_m_s2 is not None else acc_est
    vstd = float(p.velocity_std_m_s) if p.velocity_std_m_s is not None else vel_est
    max_gap = int(math.floor(p.max_gap_s * rate + 1e-9))
    thr = float(2.0 * gammaincinv(1.5, p.gate_probability))  # chi-square(3) quantile
    if p.model == "ca":
        # A jerk j held over one frame moves the position j dt^3 / 6 off the CA prediction, while this Q spreads
        # an acceleration change j dt over dt^2 / 2: three times wider, on purpose. Real hands are jerkier than
        # any smooth model (on the two real recordings in shared/real-data, sigma = j / 3 flagged 0.5-0.7 % of
        # the sightings, almost all of them plausible fast moves; sigma = j flags 0-0.2 %).
        model = _Model(3, noise**2, jerk**2, 2, vstd**2, accel**2, math.inf, p.reset_gap_s, p.reset_after_s)
    else:
        model = _Model(2, noise**2, accel**2, 0, vstd**2, 0.0, math.inf, p.reset_gap_s, p.reset_after_s)
    gated = dataclasses.replace(model, thr=thr, scale_window=float(p.scale_window_s))

    raw = np.asarray(rec.diodes, float)
    shape_rej = np.zeros((T, 2, 9), bool)
    shape_thr = math.inf
    if p.shape_gate > 0:
        shape_rej, shape_thr = shape_outliers(raw, t, p.shape_gate)
    D = raw.reshape(T, 18, 3).transpose(1, 0, 2)  # [18, T, 3]
    seen_in = ~np.isnan(D[..., 0])
    pre = shape_rej.reshape(T, 18).T  # [18, T]: taken out before the Kalman pass
    D_kf = np.where(pre[..., None], np.nan, D)
    tracks = np.flatnonzero((seen_in & ~pre).any(axis=1))

    def fill_mask(seen, contested):
        """[n, T] -> frames of interior gaps of at most max_gap frames, bounded by uncontested sightings."""
        want = np.zeros_like(seen)
        if max_gap < 1:
            return want
        for i in range(seen.shape[0]):
            s, e, inner = gap_runs(seen[i])
            for a, b in zip(s[inner], e[inner]):
                if b - a <= max_gap and not contested[i, a - 1] and not contested[i, b]:
                    want[i, a:b] = True
        return want

    rejected = np.zeros((18, T), bool)
    contested = np.zeros((18, T), bool)
    pos = np.full((18, T, 3), np.nan)
    var = np.full((18, T), np.nan)
    if tracks.size:
        Z = D_kf[tracks]
        if p.backend == "numpy":
            overlap = max(int(p.chunk_overlap_frames), 4 * max_gap)
            r, c, ps, vs = _run_batched(Z, t, model, gated, int(p.chunk_frames), overlap, fill_mask)
        else:
            r, c, ps, vs = _run_filterpy(Z, t, model, gated, fill_mask)
        rejected[tracks], contested[tracks], pos[tracks], var[tracks] = r, c, ps, vs
    rejected |= pre
    clean_seen = seen_in & ~rejected
    want = fill_mask(clean_seen, contested)
    good = want & np.isfinite(pos[..., 0]) & np.isfinite(var)
    out = np.where(rejected[..., None], np.nan, D)
    out[good] = pos[good]
    fill_std = np.full((18, T), np.nan)
    fill_std[good] = np.sqrt(np.maximum(var[good], 0.0) + slow**2)
    n_left = 0
    for i in tracks:
        s, e, inner = gap_runs(clean_seen[i])
        n_left += int(np.sum(inner & (e - s > max_gap)))

    def back(a):
        return np.moveaxis(a, 0, 1).reshape((T, 2, 9) + a.shape[2:])

    diodes = back(out)
    report = ConditionReport(
        rejected=back(rejected), filled=back(good), fill_std_m=back(fill_std), contested=back(contested & ~rejected),
        noise_m=noise, noise_estimated=estimated, slow_noise_m=slow,
        model=p.model, jerk_std_m_s3=jerk, accel_std_m_s2=accel, velocity_std_m_s=vstd, gate_d2=thr, max_gap_frames=max_gap, n_seen=int(seen_in.sum()),
        n_rejected=int(rejected.sum()), n_filled=int(good.sum()), n_gaps_left=n_left, seconds=time.perf_counter() - t0,
        shape_rejected=shape_rej, shape_threshold_m=shape_thr,
    )
    shape = ("hand-shape check off" if p.shape_gate == 0 else
             "hand-shape check: nothing to judge" if not math.isfinite(shape_thr) else
             f"hand-shape check (x{p.shape_gate:g}, {1e3 * shape_thr:.2f} mm, {int(shape_rej.sum())} rejected)")
    prov = (f"condition_recording: {shape} + "
            f"{p.model.upper()} Kalman gate (p={p.gate_probability}) + RTS fill <= {p.max_gap_s} s; "
            f"noise {1e3 * noise:.3f} mm{' estimated' if estimated else ''}, jerk {jerk:.3g} m/s^3, accel {accel:.3g} m/s^2; "
            f"{report.n_rejected} rejected, {report.n_filled} filled ({p.backend})")
    return rec.with_diodes(diodes, conditioning=prov), report


def diode_name(hand: int, role: int) -> str:
    """``L_THUMB``-style name of a diode, for messages."""
    return f"{HAND_PREFIX[hand]}_{DIODE_ROLES[role]}"
