"""Track conditioning: outlier gating and short-gap filling of the diode tracks.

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
   where a hand moves centimetres between frames and no per-diode motion model can tell them from motion;
   from about 50 Hz up the Kalman gate alone rejects as many. It needs four diodes of a hand seen in three
   frames; elsewhere the Kalman gate alone decides.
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
and run batched over all tracks in numpy (:mod:`.kalman`, :mod:`.gate`). Long tracks are cut into chunks of
``chunk_frames`` that are processed side by side, each started ``chunk_overlap_frames`` early and ended as
much later; the filter forgets its start within far fewer frames, so the chunked result equals the sequential
one to rounding (tested against a filterpy ``KalmanFilter`` / ``rts_smoother`` reference,
``backend="filterpy"``, :mod:`.reference`).

Limits
------
At low rates a hand moves centimetres between frames in ways no smooth model predicts, and the motion scales
estimated from finite differences are inflated by the mocap noise, so the Kalman model's spread is far wider
than the actual innovations and alone it catches only part of the reflections; the hand-shape check (step 0)
covers that. Its threshold follows the recording's own residuals: where the hand moves fast relative to the
rate for much of the recording (a hand turning at several rad/s all through, or 10 Hz) the threshold rises to
centimetres and the check loses its power rather than throwing good sightings away; a brief fast turn raises
its hand's median residual with it and is kept. A reflection that sits where the diode will be a frame later,
or two outliers among a hand's four seen diodes, can pass it. ``scale_window_s`` rescales the Kalman gate by
the track's local robust innovation scale; it is off by default.

Figures (rates, rejection rates, timings) and their history: ``docs/frontend-notes.md``.
"""

from __future__ import annotations

from .core import condition_recording
from .core import diode_name as diode_name  # kept importable from here, as before
from .gaps import gap_runs
from .kalman import _q as _q  # re-exported: tests compare it with filterpy
from .kalman import _q3 as _q3  # re-exported: tests compare it with filterpy
from .noise import estimate_motion, estimate_noise, noise_components
from .params import ConditionParams, ConditionReport
from .shape import shape_outliers, shape_residuals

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
