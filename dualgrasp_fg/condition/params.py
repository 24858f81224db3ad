"""The parameters and the report of :func:`~dualgrasp_fg.condition.condition_recording`."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import ConditioningError

__all__ = ["ConditionParams", "ConditionReport"]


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
        (:mod:`dualgrasp_fg.condition`, step 1); 0 turns it off (the model's spread alone).
    shape_gate : float
        The hand-shape check (:mod:`dualgrasp_fg.condition`, step 0): a sighting is rejected before the Kalman
        gate when its shape residual exceeds ``shape_gate`` times the 99th percentile of the recording's shape
        residuals.
        Default 4; 0 turns the check off (the Kalman gate alone).
    chunk_frames, chunk_overlap_frames : int
        Batching of long tracks (:mod:`dualgrasp_fg.condition`, *Speed*); the overlap is raised to at least four
        times the longest fillable gap.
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
        n_shape = int(np.sum(self.shape_rejected)) if self.shape_rejected is not None else 0
        return (f"{self.n_rejected} of {self.n_seen} sightings rejected ({100 * frac:.2f} %; {n_shape} by the hand-shape "
                f"check), {self.n_filled} samples "
                f"filled (gaps <= {self.max_gap_frames} frames), {self.n_gaps_left} longer gaps left; mocap noise "
                f"{1e3 * self.noise_m:.3f} mm{' (estimated)' if self.noise_estimated else ''}, {self.model.upper()} model "
                f"(jerk {self.jerk_std_m_s3:.3g} m/s^3, acceleration {self.accel_std_m_s2:.3g} m/s^2), gate d2 > {self.gate_d2:.1f}")
