"""The errors of a recording's motion capture, measured from its own rigid marker sets.

What it measures
----------------
For every rigid marker set it is given — a glove's back-of-hand diodes (roles ``BACK1``, ``BACK2``,
``BACK3``), each hand's eight rigid diodes (nails and back, not the wrist) inside its grasps (a shape per
grasp: the paper's assumption A2 says the hand is rigid while it grasps, and the verdict tests it; between
grasps the fingers move, so the nails are used nowhere else), and any named cluster of markers the caller
knows to be rigid — a reference shape is fitted to every frame (the LS rigid fit of eq. 4, :func:`dualgrasp_fg.geometry.rigid_fit_batch`) and the residuals
``r = x - world_T_set · s`` are analysed per marker and world axis. The errors are modelled as white noise
plus a slowly varying part, a first-order Gauss–Markov (Ornstein–Uhlenbeck, discrete AR(1)) process:

.. math::

    e(t) = w(t) + b(t), \\qquad C(L) = E[e(t)\\,e(t + L\\,\\Delta t)]
    = \\sigma_w^2\\,\\delta_{L0} + \\sigma_b^2\\,e^{-L\\,\\Delta t / \\tau}.

``white_sigma_m`` (:math:`\\sigma_w`) is the frame-to-frame scatter, ``slow_sigma_m`` (:math:`\\sigma_b`)
the stationary spread of the part that wanders slowly (calibration drift, a marker's changing image on the
cameras, reflections), ``tau_s`` (:math:`\\tau`) how long that part stays put: frames closer than
:math:`\\tau` share most of it, so a solve that treats every frame as an independent measurement over-counts
the information of one correlation time about :math:`\\tau / \\Delta t` times.

The estimator: a fit of this model to the residuals' autocovariance
-------------------------------------------------------------------
:func:`autocovariance` computes the autocovariance of the residuals from every pair of samples that are
both seen (gaps and outliers simply drop pairs, no interpolation), :func:`fit_white_ar1` fits
:math:`\\sigma_b^2 e^{-L\\Delta t/\\tau}` to lags ``1..L_max`` (``L_max`` about four correlation times) and
takes :math:`\\sigma_w^2 = C(0) - \\sigma_b^2`. A slow part that does not stand out at lag 1 by three
standard errors is reported as none (``slow_sigma_m = 0``); a correlation time as long as the longest lag
fitted is a lower bound (``tau_limited``: the record is too short to see the slow part decorrelate). The autocovariance gives :math:`\\tau` directly and uses every
pair across the recording's gaps; the Allan deviation (:func:`allan_deviation`, with the model's curve
:func:`allan_model`) is computed as a check and for plots, not as the estimator, because its long averaging
windows need long gap-free stretches, which real recordings with a fifth of their samples missing lack.

The fit's own degrees of freedom
--------------------------------
A rigid fit of ``k`` seen markers absorbs 6 of their ``3k`` coordinates (3 rotation, 3 translation). To
first order the residual is ``r = (I - H) e`` with ``H = J (J^T J)^{-1} J^T`` the projection onto the rigid
motions, ``J_i = [-[q_i]_x, I]`` (GTSAM order: rotation, then translation) at the fitted positions ``q_i``.
For errors independent between coordinates with variance :math:`\\sigma^2`, ``E[r_j^2] = (1 - H_jj)
\\sigma^2`` and :math:`\\sum_j (1 - H_{jj}) = \\operatorname{tr} P = 3k - 6`: the raw residual variance is
``1 - 6/(3k)`` of the marker's (a third for ``k = 3``). At lag ``L`` the expectation is
``E[r_j(t) r_j(t+L)] = C(L) [P(t) P(t+L)]_jj`` with ``P = I - H`` (:func:`lag_sums`), which stays right while
the set turns. Every figure here is the ratio of the two sums: the *marker's* error, not the residual's;
``kept`` (the mean of ``1 - H_jj``) says how much of it the residuals held. The reference shape, estimated from all frames, absorbs ``3k`` more numbers out
of thousands of frames: neglected.

A 3-marker set leaves ``9 - 6 = 3`` residual degrees of freedom per frame, and all three lie in the plane
of the triangle (an error normal to the plane is absorbed entirely by the fit's tilt and lift). Its
per-marker, per-axis figures therefore rest on the assumption that the error is isotropic and equal for
the three markers; the set's pooled figures are the reliable ones.

Outliers, gaps, rigidity
------------------------
A sample is an outlier when a coordinate of its residual lies more than ``outlier_mads`` robust sigmas
(1.4826 MAD) from the marker-axis median; outliers are left out of the refit and of the statistics. Gaps are
the runs of frames in which a marker is not seen between its first and last sighting. A set is called not
rigid when its error is far above what a tracker makes (``max_sigma_m``), when its residual spread changes
strongly through the recording (``max_spread_ratio`` between windows' robust spreads), or when more than
``max_outlier_rate`` of its samples are outliers: a tracker's reflections are rare, while a shape that
changes (skin sliding over bone, a soft object squeezed) fails the robust test for as long as it stays
changed. ``speed_correlation`` tells a set whose error grows with its speed (motion blur, camera timing, or
a mount that flexes as it is swung).

Still frames of a calibration session
-------------------------------------
While a finger presses on the table (its FSR says so) the hand is still: each diode's residual is its offset
from its own mean over the press (trimmed at both ends), no fit needed. That mean removes the part of the
slow error that is constant over a press, so the autocovariance is compared with what the model predicts
*after* such a mean removal (:func:`~dualgrasp_fg.noise.model.fit_white_ar1_segments`); a slow part much
longer-lived than a press (about half a second) cannot be seen there (``tau_limited``).

A grasp set's shape per grasp absorbs each grasp's mean error in the same way; its figures use the same
model of the mean removal (the normalisation differs from the still frames' by ``1 - 1/n``, under 2 % for
grasps of at least 50 frames).

Units: metres and seconds throughout; the axes are the recording's world axes.
"""
from .model import (
    ErrorFigures,
    LagSums,
    NoiseParams,
    allan_deviation,
    allan_model,
    autocovariance,
    figures,
    fit_white_ar1,
    lag_sums,
    model_autocovariance,
)
from .recording import (
    NoiseReport,
    glove_sets,
    grasp_sets,
    marker_tracks,
    measure_calibration,
    measure_recording,
    measure_tracks,
)
from .sets import (
    AXES,
    GapStats,
    MarkerNoise,
    SetNoise,
    SetResiduals,
    fit_segments,
    fit_set,
    gap_stats,
    measure_set,
    set_lag_sums,
)

__all__ = [
    "AXES",
    "NoiseParams",
    "ErrorFigures",
    "LagSums",
    "GapStats",
    "MarkerNoise",
    "SetNoise",
    "SetResiduals",
    "NoiseReport",
    "fit_set",
    "fit_segments",
    "lag_sums",
    "set_lag_sums",
    "autocovariance",
    "fit_white_ar1",
    "figures",
    "model_autocovariance",
    "allan_deviation",
    "allan_model",
    "gap_stats",
    "measure_set",
    "measure_tracks",
    "measure_recording",
    "measure_calibration",
    "glove_sets",
    "grasp_sets",
    "marker_tracks",
]
