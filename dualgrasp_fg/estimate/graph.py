"""The joint factor-graph smoothing solve (the ``graph`` estimator).

What the paper does by hand — key-configuration averaging (eq. 8), inter-hand configurations (eq. 9) and
chaining (eqs. 6–7) — is replaced by one Gauss-Newton solve of one factor graph over the whole held period.

The factor graph
----------------
Unknowns (frames ``i`` are the held frames, ``timeline.grasps[0].start .. timeline.grasps[-1].end - 1``, all of
them, at the recording's full rate):

- ``world_T_object(i)`` (Pose3) for every held frame;
- for every grasp ``g``, its rigid diode set (all but ``WRIST``, assumption A2) in the object frame at the
  grasp's start, ``p_{g,d}`` (Point3), for each diode seen at least ``min_sightings`` times;
- with ``drift=True`` (off by default, see :class:`GraphParams`), for every grasp, the hand's slow drift
  relative to the object (Section III-B, "the hand makes moves, imperceptible for a human"): angles ``theta_{g,k}`` every ``drift_interval`` seconds of a rotation of the hand
  about the grasp's *pivot axis* — the thumb-to-fingers squeeze axis ``u_g`` through the grasp centre ``c_g``
  (from the nails: ``c_g = (f_thumb + mean_j f_j) / 2``, eq. 11's centre of the middle points) — linearly
  interpolated between knots; ``theta_{g,0} = 0`` (the diode set is defined at the grasp's start). A precision
  grasp (A4) resists rotation about the line through its opposing contacts only by torsional friction at the
  fingertips, so that is where the hand slips; the simulator models the same motion.

Factors:

- **one per diode sighting** (eq. 4's correspondence, at every frame): the measured world position ``z`` of
  diode ``d`` of grasp ``g``'s hand at frame ``i`` is
  ``z = world_T_object(i) · (c_g + Exp(theta(t) u_g) (p_{g,d} - c_g)) + n``, ``n ~ N(0, sigma² I)``, with a
  Huber loss on the whitened distance (``gtsam.noiseModel.Robust`` with ``mEstimator.Huber(robust_k)``), so
  that outliers (reflections, swaps) do not pull the solution; after a first, loose convergence (``gate_tol``,
  or ``gate_after`` iterations), sightings farther than ``outlier_gate`` sigmas *and* three times the median of
  their hand's sightings in that frame are rejected outright and the solve continues without them; at the
  end the gate is evaluated again and a sighting it no longer rejects is put back (the solve then continues
  once more). Samples marked
  ``filled`` by conditioning are interpolations, not measurements: they are left out.
- **a constant-velocity motion prior** on every three consecutive poses: the object's body velocity
  ``v_i = Log(T_i^-1 T_{i+1}) / dt_i`` changes by white-noise acceleration of power spectral density ``Qc``
  (``accel_psd``, rotation then translation), so
  ``v_i - v_{i-1} ~ N(0, Qc (dt_{i-1} + dt_i) / 3)`` — the variance of the difference of two consecutive mean
  velocities under a white-noise-on-acceleration (WNOA) process; consecutive factors' small correlation
  (1/4) is neglected. It is weak where diodes are seen and carries the pose (with a growing covariance)
  through frames with fewer than three visible diodes. Screw motions (constant body twist) cost nothing.
- **a prior on each grasp's drift** (``drift=True``): by default a bounded, mean-reverting wobble about the grasp's start
  (Ornstein-Uhlenbeck, exact AR(1) between knots: ``theta_{g,k+1} = a theta_{g,k} + w``, ``a = exp(-dt/tau)``,
  ``var(w) = s² (1 - a²)``, ``s = drift_amplitude``, ``tau = drift_tau``); or (``drift_model="brownian"``) the
  random walk ``theta_{g,k+1} - theta_{g,k} ~ N(0, drift_rate² dt)``.
- **the gauge**: ``world_T_object(first held frame) = I`` (the object frame is the world frame at the first
  held frame; ARCHITECTURE). The batch solve fixes that pose exactly (an infinitely strong prior); the gtsam
  graph of :func:`build_gtsam_graph` uses a ``PriorFactorPose3`` with ``gauge_sigma``.

The solve
---------
Gauss-Newton with robust (IRLS) weights, retracting each pose on the right, ``T ← T Exp(xi)`` (GTSAM's Pose3
``Expmap``/``retract``), with step halving if the cost rises, until the relative decrease of the cost — achieved by a step, or
predicted by the Gauss-Newton model for the next one — is below ``rel_tol`` (``SolverReport``: iterations, initial and final cost ``0.5 Σ whitened²`` with the Huber loss in
place of the square for sightings — the value ``gtsam.NonlinearFactorGraph.error`` gives on the same graph —,
wall time). The linear algebra is done by hand rather than by ``gtsam``'s optimizers (which grow
quadratically with Python factors on this machine, ../DESIGN.md): frames between *separator* frames form
pentadiagonal (in 6x6 blocks) pieces eliminated first — a block Cholesky along the frames run on all pieces at
once as numpy stacks, forward solves only, the Schur complement as one symmetric product (BLAS ``dsyrk``) per
piece — which leaves a small sparse system in the separator frames (at every change of the holding hands and
every ``max_piece`` frames) and the diode sets/drift knots (SuperLU). The initial guess drops per-frame fits
that disagree with the median of their neighbours (a flipped three-diode fit would make the first steps far
from linear). Every Jacobian is the analytic one; the tests compare them
with central differences on the manifold and with gtsam's built-in factors and ``transformFrom``.

Uncertainty
-----------
The inverse of the Gauss-Newton information at the solution: marginal covariance of the final pose, of every
frame's pose where ``frame_covariances`` is set (otherwise NaN except the gauge frame, 0, and the final frame),
(interior frames by the block Takahashi recursion on the piece factors, O(N)), of every grasp's diode set,
and of the contact points (``calibration.contact_points`` propagated to first
order through its numerical Jacobian, plus the rule's own error, ``calibration.contact_model_covariance``). Pose covariances are 6x6 in GTSAM's tangent order (rotation, then
translation), in the pose's own frame (``T_true = T_est Exp(xi)``, CONTRACT); all relative to the gauge.

Initial guess: per-frame LS fits (eq. 4, :func:`dualgrasp_fg.geometry.rigid_fit_batch`) of each hand's diodes
onto its diode set, chained through the handovers (a diode set is the median of its sightings brought into
the object frame), or an :class:`ObjectModel` (e.g. the SVD baseline's) passed as ``initial``.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Sequence

import numpy as np

from ..calibration import (CONTACT_DIRECTION_STD, DEFAULT_OFFSET_STD, DEFAULT_OFFSETS, contact_model_covariance,
                           contact_points)
from ..errors import EstimationError
from ..geometry import FIT_OK, interp_poses, rigid_fit_batch
from ..geometry import inverse_pose as pose_inv
from ..layout import DIODE_ROLES, FINGERS, HANDS, RIGID_ROLES, WRIST
from ..model import GraspEstimate, ObjectModel, SolverReport
from ..recording import Recording
from ..timeline import Timeline, overlaps_of
from . import _graph_core as core

__all__ = [
    "GraphParams",
    "GraphWarning",
    "estimate_graph",
    "weak_handovers",
    "pinned_frames",
    "build_problem",
    "initial_guess",
    "shift_model",
    "pivots",
    "build_gtsam_graph",
    "sighting_factor",
    "constant_velocity_factor",
    "drift_factor",
    "X",
    "P",
    "D",
]


class GraphWarning(UserWarning):
    """A part of the graph is only weakly constrained (frames bridged by the motion prior alone, ...)."""


#: Offset uncertainty [m] for calibrated offsets given without their session (``pipeline.reconstruct``
#: passes the session's own per-finger standard errors instead): the front end's error on simulated sessions of
#: 6 presses per finger, about 0.2 mm rms, rounded up (0.15 mm with the recommended 12 rounds; README).
CALIBRATED_OFFSET_STD = 0.0003


@dataclasses.dataclass(frozen=True)
class GraphParams:
    """Parameters of the graph estimator (SI units).

    Attributes
    ----------
    sigma : float
        Standard deviation of a diode sighting per axis [m] (the mocap noise).
    robust_k : float or None
        Huber threshold on the whitened 3-D distance ``|z - ẑ| / sigma`` (None: plain least squares). 3.0 keeps
        97 % of Gaussian sightings in the quadratic region (chi with 3 dof), so the covariances stay honest.
    outlier_gate : float or None
        After the first (loose) convergence, sightings farther than this many sigmas, and more than three times
        the median distance of their hand's sightings in that frame, are rejected (None: never).
    accel_psd : (2,) floats
        ``Qc`` of the constant-velocity prior: white-noise angular acceleration [rad²/s³] and linear
        acceleration [m²/s³] power spectral densities. Larger is weaker.
    drift : bool
        Model the hand's drift inside a grasp (Section III-B) as a wobble about the grasp's squeeze axis on knots
        (below); False (default): each grasp's diode set is rigid (the paper's assumption A2). Off by default
        because, measured on the simulator's default profile, the wobble knots fit the slowly varying mocap
        error (treated as white, it is over-counted; the knots reach 4 sigma of their prior at 480 Hz) and
        carry it through the handovers: bottle, 10 grasps, 120 Hz, seeds 0-9: worst final error 3.51 mm /
        4.37 deg with drift, 3.08 mm / 2.67 deg without; 60 s at 480 Hz (bottle seeds 2-4, drill seed 0):
        final position 6.2-10.9 mm with drift, 2.0-5.1 mm without. It also doubles the solve time. Turn it
        on where the hands visibly wobble and the mocap error is close to white (with the simulator's
        white-noise profile plus the wobble, drift on gives honest covariances, mean NEES 6.17 over 60 trials).
    drift_interval : float
        Seconds between drift knots.
    drift_model : {"ou", "brownian"}
        The drift's prior between knots. ``"ou"`` (default): a bounded, mean-reverting wobble about the grasp's
        start configuration (a firm grip has an elastic equilibrium), the Ornstein-Uhlenbeck process sampled at
        the knots, AR(1): ``theta_{k+1} = a theta_k + w``, ``a = exp(-dt / drift_tau)``,
        ``var(w) = drift_amplitude² (1 - a²)``, ``theta_0 = 0``. ``"brownian"``: the random walk
        ``theta_{k+1} - theta_k ~ N(0, drift_rate² dt)``.
    drift_amplitude : float
        Stationary standard deviation of the OU drift angle [rad]. Default 0.0076: 0.8 mm at the back of the
        hand over a lever of 0.105 m (its back diodes' distance from the pivot) — the simulator's default
        ``hand_drift`` (0.8 mm). A value for real gloves would come from a recording with a held reference.
    drift_tau : float
        Time constant of the OU drift [s]. Default 0.5 (the simulator's default ``hand_drift_tau``).
    drift_rate : float
        Random-walk intensity of the drift angle [rad/√s] (``drift_model="brownian"``). Default 0.0076:
        0.8 mm/√s at the back of the hand over a lever of 0.105 m.
    min_sightings : int
        A diode of a grasp becomes a variable when it is seen at least this often during the grasp.
    max_piece : int
        Longest run of frames eliminated as one banded block (a separator pair is put every ``max_piece``).
    max_iterations : int
        Gauss-Newton iterations at most per phase (before the outlier gate: at most ``gate_after``; after it).
        A well-linked recording converges in 3-11 (measured, 30-600 s at 480 Hz); a handover the motion prior
        alone bridges (see the weak-handover warning) can take 60-90, hence the default of 100. Stopping short
        is reported as a :class:`GraphWarning` and ``solver.converged = False``.
    rel_tol : float
        Convergence: relative decrease of the cost below this (the decrease an accepted step achieved, or the
        one the Gauss-Newton model predicts for the next step).
    gate_tol : float
        The outlier gate is applied once the relative decrease is below this (a loose first convergence: the
        residuals are then within a fraction of a sigma of their final values); the solve then continues to
        ``rel_tol`` without the rejected sightings.
    gate_after : int
        ... or after at most this many Gauss-Newton iterations, whichever comes first (the first steps from the
        initial guess carry the poses to within a fraction of the gate of their final values; outliers are
        centimetres off, i.e. tens of sigmas).
    frame_covariances : bool
        Compute the marginal covariance of every frame's pose (slower); otherwise only the final pose's.
    centre : bool
        Solve in a world shifted to the object (the rigid diodes' centroid at the first held frame) and map the
        result back, so that the model does not depend on where the mocap origin is (the motion prior is on
        body twists, whose translational part depends on the frame origin). False solves in the recording's
        world as it is (the live estimator's model).
    contact_direction_std, offset_std : float, float or None
        The contact rule's own error (:func:`dualgrasp_fg.calibration.contact_model_covariance`), added to the
        contact covariances propagated from the diode sets: the angular uncertainty [rad] of the pad direction,
        and the offset uncertainty [m]: one value, or one per finger as ``[2, 5]`` nested sequences (hand x
        thumb..little; ``pipeline.reconstruct`` passes the calibration session's own), or None:
        :data:`~dualgrasp_fg.calibration.DEFAULT_OFFSET_STD` when the offsets are the defaults,
        :data:`CALIBRATED_OFFSET_STD` otherwise.
    max_bridge : float
        Warn (:class:`GraphWarning`) when the motion prior alone carries the pose for longer than this [s].
    min_spread : float
        Metres: diodes spread less than this across the line that fits them best do not fix the rotation about
        it (:func:`pinned_frames`); stretches without such a set longer than ``max_bridge`` are warned about.
    max_handover_gap, on_weak_handover : float, {"error", "longest", "bridge"}
        A *weak handover* is one in which no frame shows three rigid diodes of both hands, so that only the
        motion prior ties the new grasp's diode set to the object frame, across the time between the last
        frame the old hand pins and the first the new hand shows (:func:`weak_handovers`). Measured on the
        simulator: across 0.2-0.5 s the solution turned 90-107 deg off (the prior is weak enough to let the
        object turn that far at almost no cost) while its linearised covariance claimed a few degrees. Up to
        ``max_handover_gap`` seconds (default 0.1) the prior bridges it, with a warning. Beyond it,
        ``on_weak_handover`` decides: ``"error"`` (default) raises an EstimationError naming the handover;
        ``"longest"`` solves the longest run of grasps linked by sound handovers, cut at its ends where the
        hand there stops showing three diodes, and warns which grasps were left out; ``"bridge"`` lets the
        prior bridge it anyway, with a warning.
    gauge_sigma : float
        Standard deviation of the gauge prior in :func:`build_gtsam_graph` (the batch solve fixes it exactly).
    """

    sigma: float = 0.5e-3
    robust_k: float | None = 3.0
    outlier_gate: float | None = 8.0
    accel_psd: tuple[float, float] = (400.0, 20.0)
    drift: bool = False
    drift_interval: float = 0.25
    drift_model: str = "ou"
    drift_amplitude: float = 0.0076
    drift_tau: float = 0.5
    drift_rate: float = 0.0076
    min_sightings: int = 3
    max_piece: int = 480
    max_iterations: int = 100
    rel_tol: float = 1e-6
    gate_tol: float = 1e-4
    gate_after: int = 2
    frame_covariances: bool = False
    contact_direction_std: float = CONTACT_DIRECTION_STD
    offset_std: float | tuple | None = None
    centre: bool = True
    max_bridge: float = 0.5
    min_spread: float = 5e-3
    max_handover_gap: float = 0.1
    on_weak_handover: str = "error"
    gauge_sigma: float = 1e-9

    def __post_init__(self):
        def pos(name, v):
            if not (np.isfinite(v) and v > 0):
                raise EstimationError(f"GraphParams.{name} must be a positive number, got {v!r}")

        pos("sigma", self.sigma)
        if self.robust_k is not None:
            pos("robust_k", self.robust_k)
        if self.outlier_gate is not None:
            pos("outlier_gate", self.outlier_gate)
        if len(self.accel_psd) != 2:
            raise EstimationError(f"GraphParams.accel_psd must be (rotation, translation), got {self.accel_psd!r}")
        for v in self.accel_psd:
            pos("accel_psd", v)
        pos("drift_rate", self.drift_rate)
        pos("drift_amplitude", self.drift_amplitude)
        pos("drift_tau", self.drift_tau)
        if self.drift_model not in ("ou", "brownian"):
            raise EstimationError(f"GraphParams.drift_model must be 'ou' or 'brownian', got {self.drift_model!r}")
        pos("drift_interval", self.drift_interval)
        if int(self.min_sightings) < 1:
            raise EstimationError(f"GraphParams.min_sightings must be >= 1, got {self.min_sightings!r}")
        if int(self.max_piece) < 4:
            raise EstimationError(f"GraphParams.max_piece must be >= 4, got {self.max_piece!r}")
        if int(self.max_iterations) < 1:
            raise EstimationError(f"GraphParams.max_iterations must be >= 1, got {self.max_iterations!r}")
        pos("rel_tol", self.rel_tol)
        pos("gate_tol", self.gate_tol)
        if int(self.gate_after) < 1:
            raise EstimationError(f"GraphParams.gate_after must be >= 1, got {self.gate_after!r}")
        pos("max_bridge", self.max_bridge)
        if not (np.isfinite(self.min_spread) and self.min_spread >= 0):
            raise EstimationError(f"GraphParams.min_spread must be >= 0 metres, got {self.min_spread!r}")
        if not (np.isfinite(self.max_handover_gap) and self.max_handover_gap >= 0):
            raise EstimationError(f"GraphParams.max_handover_gap must be >= 0 seconds, got {self.max_handover_gap!r}")
        if self.on_weak_handover not in ("error", "longest", "bridge"):
            raise EstimationError("GraphParams.on_weak_handover must be 'error', 'longest' or 'bridge', got "
                                  f"{self.on_weak_handover!r}")
        pos("gauge_sigma", self.gauge_sigma)
        if self.offset_std is not None:
            try:
                a = np.broadcast_to(np.asarray(self.offset_std, float), (2, 5))
            except (TypeError, ValueError):
                raise EstimationError("GraphParams.offset_std must be one number or [2, 5] (hand x finger) metres, "
                                      f"got {self.offset_std!r}") from None
            if not np.all(np.isfinite(a) & (a >= 0)):
                raise EstimationError(f"GraphParams.offset_std must be finite and >= 0 metres, got {self.offset_std!r}")
            if isinstance(self.offset_std, (list, np.ndarray)):  # hashable and JSON-ready, as the other fields
                object.__setattr__(self, "offset_std", tuple(tuple(float(x) for x in row) for row in np.asarray(a)))


# ----------------------------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------------------------
def _src(rec: Recording) -> str:
    return rec.meta.get("source", "") or "recording"


def _validate(rec: Recording, timeline: Timeline, offsets, filled):
    if not isinstance(rec, Recording):
        raise EstimationError(f"estimate_graph: expected a Recording, got {type(rec).__name__}")
    T = rec.n_frames
    src = _src(rec)
    if not isinstance(timeline, Timeline):
        raise EstimationError(f"{src}: estimate_graph needs a Timeline, got {type(timeline).__name__}")
    if not timeline.grasps:
        raise EstimationError(f"{src}: the timeline has no grasps; the graph needs at least one held period")
    if np.shape(timeline.times) != (T,):
        raise EstimationError(f"{src}: the timeline was built for another recording ({np.shape(timeline.times)} "
                              f"frames, the recording has {T}); build the timeline from this recording")
    prev_end = None
    for g in timeline.grasps:
        if not (0 <= g.start < g.end <= T) or g.hand not in (0, 1):
            raise EstimationError(f"{src}: grasp {g.index} (hand {g.hand}, frames {g.start}..{g.end}) is outside the "
                                  f"recording's {T} frames")
    for i in range(len(timeline.grasps) - 1):
        a, b = timeline.grasps[i], timeline.grasps[i + 1]
        if b.start >= a.end:
            raise EstimationError(
                f"{src}: chain break: grasp {i} ({a.hand_name} hand) ends at t={rec.t[a.end - 1]:.3f} s before grasp "
                f"{i + 1} ({b.hand_name} hand) starts at t={rec.t[b.start]:.3f} s; no two-hand state joins them, so "
                "the object frame cannot be carried across (fix the timeline or split the recording)")
        if b.start < a.start:
            raise EstimationError(f"{src}: grasps {i} and {i + 1} are not in time order")
    try:
        off = np.asarray(offsets, dtype=np.float64)
    except (TypeError, ValueError):
        raise EstimationError(f"{src}: offsets must be a [2, 5] array of metres, got {offsets!r}") from None
    if off.shape != (2, 5) or not np.all(np.isfinite(off)):
        raise EstimationError(f"{src}: offsets must be a finite [2, 5] array of metres (hand x finger), "
                              f"got shape {list(off.shape)}")
    if filled is not None:
        filled = np.asarray(filled, dtype=bool)
        if filled.shape != (T, 2, len(DIODE_ROLES)):
            raise EstimationError(f"{src}: filled must be [T, 2, 9] = [{T}, 2, 9] bool, got {list(filled.shape)}")
    return off, filled, prev_end


def _held_diodes(rec: Recording, filled):
    Z = np.asarray(rec.diodes, dtype=np.float64)
    if filled is not None:
        Z = Z.copy()
        Z[filled] = np.nan
    return Z


# ----------------------------------------------------------------------------------------------------------------
# the problem
# ----------------------------------------------------------------------------------------------------------------
def _diode_counts(rec: Recording, timeline: Timeline, filled) -> np.ndarray:
    """``[G, 8]`` sightings of each rigid diode during each grasp."""
    Z = _held_diodes(rec, filled)
    return np.array([np.isfinite(Z[g.start:g.end, g.hand, :8, 0]).sum(axis=0) for g in timeline.grasps])


def _check_diode_counts(rec: Recording, timeline: Timeline, params: GraphParams, counts: np.ndarray) -> None:
    """A grasp whose hand shows fewer than three usable rigid diodes cannot carry the object frame."""
    src = _src(rec)
    for gi, g in enumerate(timeline.grasps):
        ok = counts[gi] >= params.min_sightings
        if ok.sum() < 3:
            raise EstimationError(
                f"{src}: grasp {gi} ({g.hand_name} hand, t={rec.t[g.start]:.3f}..{rec.t[g.end - 1]:.3f} s) has only "
                f"{int(ok.sum())} rigid diodes seen at least {params.min_sightings} times "
                f"({[DIODE_ROLES[d] for d in range(8) if ok[d]]}); the object pose cannot be carried through this "
                "grasp (the graph is not fully constrained); check the glove's diodes in this period or lower "
                "GraphParams.min_sightings")


def pivots(timeline: Timeline, shapes: Sequence[np.ndarray] | None):
    """Drift pivot centres ``[G, 3]`` and unit axes ``[G, 3]`` from the grasps' diode sets (object frame).

    Axis: thumb nail -> mean of the other contacting nails (the squeeze direction); centre: the middle of the
    two (the grasp centre, eq. 11). Without the thumb or another finger: the nails' centroid and their first
    principal direction.
    """
    G = len(timeline.grasps)
    C = np.zeros((G, 3))
    U = np.tile([0.0, 0.0, 1.0], (G, 1))
    if shapes is None:
        return C, U
    for gi, g in enumerate(timeline.grasps):
        sh = np.asarray(shapes[gi], dtype=np.float64)
        fm = np.asarray(g.finger_mask, dtype=bool) & np.isfinite(sh[:5, 0])
        others = [j for j in range(1, 5) if fm[j]]
        if fm[0] and others:
            f = sh[others].mean(axis=0)
            C[gi] = 0.5 * (sh[0] + f)
            d = f - sh[0]
            if np.linalg.norm(d) > 1e-6:
                U[gi] = d / np.linalg.norm(d)
                continue
        ok = np.isfinite(sh[:, 0])
        if ok.sum() >= 2:
            X = sh[ok] - sh[ok].mean(axis=0)
            C[gi] = sh[ok].mean(axis=0)
            U[gi] = np.linalg.svd(X, full_matrices=False)[2][0]
        elif ok.any():
            C[gi] = sh[ok].mean(axis=0)
    return C, U



def _runs_between(sep: np.ndarray) -> list[tuple[int, int]]:
    """The maximal runs ``[i, j)`` of frames that are not separators."""
    runs, i, N = [], 0, len(sep)
    while i < N:
        if sep[i]:
            i += 1
            continue
        j = i
        while j < N and not sep[j]:
            j += 1
        runs.append((i, j))
        i = j
    return runs

def build_problem(rec: Recording, timeline: Timeline, params: GraphParams, *, filled=None,
                  centroids: np.ndarray | None = None, axes: np.ndarray | None = None,
                  init_shapes: Sequence[np.ndarray] | None = None):
    """The factor graph's structure for ``rec`` (private layout, see ``_graph_core``), its sightings and notes.

    ``init_shapes`` (one ``[8, 3]`` per grasp, object frame) give the drift pivots (:func:`pivots`) unless
    ``centroids`` and ``axes`` are given. Returns ``(problem, notes)``.
    """
    grasps = timeline.grasps
    f0 = grasps[0].start
    f1 = grasps[-1].end
    N = f1 - f0
    t = np.asarray(rec.t[f0:f1], dtype=np.float64)
    Z = _held_diodes(rec, filled)
    G = len(grasps)
    notes: list[str] = []
    src = _src(rec)

    # (frame, grasp) pairs and sightings
    fg_i, fg_g, fg_k, fg_al = [], [], [], []
    knot_t, knot_var = [], []
    nk = 0
    counts = np.zeros((G, 8), dtype=np.int64)
    for gi, g in enumerate(grasps):
        fr = np.arange(g.start, g.end)
        vis = np.isfinite(Z[fr, g.hand][:, :8, 0])
        counts[gi] = vis.sum(axis=0)
        i_loc = fr - f0
        tt = t[i_loc]
        if params.drift and g.end - g.start >= 2:
            dur = tt[-1] - tt[0]
            K = max(1, int(np.ceil(dur / params.drift_interval - 1e-9)))
            kt = np.linspace(tt[0], tt[-1], K + 1)
            k = np.clip(np.searchsorted(kt, tt, side="right") - 1, 0, K - 1)
            al = np.clip((tt - kt[k]) / (kt[k + 1] - kt[k]), 0.0, 1.0)
            kv = np.concatenate([[-1], nk + np.arange(K)])
            nk += K
        else:
            kt = np.array([tt[0], tt[-1] if tt[-1] > tt[0] else tt[0] + 1.0])
            k = np.zeros(fr.size, dtype=np.int64)
            al = np.zeros(fr.size)
            kv = np.array([-1, -1])
        knot_t.append(kt)
        knot_var.append(kv)
        fg_i.append(i_loc)
        fg_g.append(np.full(fr.size, gi))
        fg_k.append(k)
        fg_al.append(al)
    fg_i = np.concatenate(fg_i)
    fg_g = np.concatenate(fg_g)
    fg_k = np.concatenate(fg_k)
    fg_al = np.concatenate(fg_al)
    order = np.lexsort((fg_g, fg_i))
    fg_i, fg_g, fg_k, fg_al = fg_i[order], fg_g[order], fg_k[order], fg_al[order]
    F = fg_i.size

    shape_index = np.full((G, 8), -1, dtype=np.int64)
    var_g, var_d = [], []
    _check_diode_counts(rec, timeline, params, counts)
    for gi in range(G):
        for d in range(8):
            if counts[gi, d] >= params.min_sightings:
                shape_index[gi, d] = len(var_g)
                var_g.append(gi)
                var_d.append(d)
    var_g = np.asarray(var_g, dtype=np.int64)
    var_d = np.asarray(var_d, dtype=np.int64)

    # sightings, sorted by fg
    hands = np.asarray([grasps[g].hand for g in fg_g])
    Zf = Z[fg_i + f0, hands][:, :8]                        # [F, 8, 3]
    vis = np.isfinite(Zf[..., 0]) & (shape_index[fg_g] >= 0)
    s_fg, s_slot = np.nonzero(vis)
    s_z = Zf[s_fg, s_slot]
    s_var = shape_index[fg_g[s_fg], s_slot]
    fg_start = np.searchsorted(s_fg, np.arange(F + 1))

    if centroids is None or axes is None:
        c_auto, u_auto = pivots(timeline, init_shapes)
        centroids = c_auto if centroids is None else centroids
        axes = u_auto if axes is None else axes

    # separators: the first and last two frames, a pair at every change of the set of holding hands, and a
    # pair every max_piece frames (a piece's globals are its grasps' diodes and the drift knots it spans)
    sep = np.zeros(N, dtype=bool)
    sep[:2] = True
    sep[-2:] = True
    change = np.zeros(N + 1, dtype=bool)
    for gi, g in enumerate(grasps):
        a, b = g.start - f0, g.end - f0
        change[a] = True
        change[b] = True
    ce = np.flatnonzero(change[1:N]) + 1
    sep[ce] = True
    sep[ce - 1] = True
    # chunk long interior runs
    for i, j in _runs_between(sep):
        if j - i > params.max_piece:
            for c in range(i + params.max_piece, j - 2, params.max_piece + 2):
                sep[c] = sep[c + 1] = True
    pieces = _runs_between(sep)

    prob = core.Problem(
        f0=f0, t=t, n_grasps=G, grasp_hand=np.array([g.hand for g in grasps]),
        grasp_range=np.array([[g.start - f0, g.end - f0] for g in grasps]),
        s_fg=s_fg, s_slot=s_slot, s_var=s_var, s_z=s_z,
        fg_i=fg_i, fg_g=fg_g, fg_k=fg_k, fg_alpha=fg_al, fg_start=fg_start,
        var_g=var_g, var_d=var_d, shape_index=shape_index, centroid=np.asarray(centroids, dtype=np.float64),
        axis=np.asarray(axes, dtype=np.float64),
        knot_t=knot_t, knot_var=knot_var, n_knot=nk,
        drift_sigma=float(params.drift_amplitude if params.drift_model == "ou" else params.drift_rate),
        drift_tau=float(params.drift_tau) if params.drift_model == "ou" else None,
        drift=bool(params.drift) and nk > 0,
        accel_psd=np.repeat(np.asarray(params.accel_psd, dtype=np.float64), 3), sigma=float(params.sigma),
        robust_k=None if params.robust_k is None else float(params.robust_k),
        sep=sep, pieces=pieces,
    )
    return prob, notes


# ----------------------------------------------------------------------------------------------------------------
# initial guess
# ----------------------------------------------------------------------------------------------------------------
def _robust_center(X: np.ndarray, axis=0) -> np.ndarray:
    """``np.nanmedian(X, axis)`` (NaN where a column has no finite value), by one sort instead of a median per
    column."""
    X = np.moveaxis(np.asarray(X, dtype=np.float64), axis, 0)
    if X.shape[0] == 0:
        return np.full(X.shape[1:], np.nan)
    srt = np.sort(X, axis=0)                    # NaN last
    cnt = np.isfinite(X).sum(axis=0)
    lo = np.take_along_axis(srt, np.maximum((cnt - 1) // 2, 0)[None], axis=0)[0]
    hi = np.take_along_axis(srt, np.maximum(cnt // 2, 0)[None], axis=0)[0]
    return np.where(cnt > 0, 0.5 * (lo + hi), np.nan)


def _to_object(T: np.ndarray, Zw: np.ndarray) -> np.ndarray:
    """World points ``Zw`` ``[n, k, 3]`` into the object frame of poses ``T`` ``[n, 4, 4]``."""
    Ti = pose_inv(T)
    return Zw @ np.swapaxes(Ti[:, :3, :3], 1, 2) + Ti[:, None, :3, 3]


def _rigid_fits(src: np.ndarray, dst: np.ndarray):
    """:func:`~dualgrasp_fg.geometry.rigid_fit_batch` over a stack ``[n, k, 3]``, split in two threads when the
    stack is large (LAPACK releases the GIL; the fits are independent)."""
    n = dst.shape[0]
    if core._THREADS < 2 or n < 1000:
        return rigid_fit_batch(src, dst)
    h = n // 2
    parts = list(core._pool().map(lambda sl: rigid_fit_batch(src[sl], dst[sl]), (slice(0, h), slice(h, n))))
    return np.concatenate([parts[0][0], parts[1][0]]), np.concatenate([parts[0][1], parts[1][1]])


def _fit(shape: np.ndarray, Zw: np.ndarray, gate: float):
    """Per-frame LS fits of ``shape`` ``[k, 3]`` (object) onto ``Zw`` ``[n, k, 3]`` (world), one outlier pass."""
    src = np.broadcast_to(shape, Zw.shape)
    T, status = _rigid_fits(src, Zw)
    ok = status == FIT_OK
    if ok.any():
        pred = src @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3]
        r = np.linalg.norm(pred - Zw, axis=-1)
        bad = r > gate
        rows = np.flatnonzero(np.any(bad & ok[:, None], axis=1))
        if rows.size:
            # refit only the frames with a point beyond the gate, without those points
            keep = ~(bad[rows] | ~np.isfinite(r[rows]))
            T2, st2 = _rigid_fits(src[rows], np.where(keep[..., None], Zw[rows], np.nan))
            good = st2 == FIT_OK
            T[rows[good]] = T2[good]
    return T, ok


def initial_guess(rec: Recording, timeline: Timeline, params: GraphParams, *, filled=None,
                  initial: ObjectModel | None = None):
    """Initial poses ``[N, 4, 4]`` (``T[0] = I``) and diode sets (``G`` arrays ``[8, 3]``, object frame).

    Per-frame LS fits (eq. 4) of each hand's diodes onto its diode set, chained through the handovers; or the
    poses and diode sets of ``initial`` (an ObjectModel over the same held frames) where it has them.
    """
    grasps = timeline.grasps
    f0, f1 = grasps[0].start, grasps[-1].end
    N = f1 - f0
    Z = _held_diodes(rec, filled)
    src = _src(rec)
    gate = max(20 * params.sigma, 3e-3)
    T = np.full((N, 4, 4), np.nan)
    have = np.zeros(N, dtype=bool)
    shapes = [np.full((8, 3), np.nan) for _ in grasps]
    if initial is not None:
        if len(initial.frames) == N and initial.frames[0] == f0:
            T = np.array(initial.world_T_object, dtype=np.float64)
            T = T @ pose_inv(T[0])[None] if np.all(np.isfinite(T[0])) else T
            have = np.all(np.isfinite(T.reshape(N, -1)), axis=1)
            for gi, ge in enumerate(initial.grasps[:len(grasps)]):
                shapes[gi] = np.array(ge.diodes_object[:8], dtype=np.float64)
        else:
            warnings.warn(f"{src}: the initial model covers other frames than this timeline; ignoring it", GraphWarning)
            initial = None
    if initial is None:
        for gi, g in enumerate(grasps):
            fr = np.arange(g.start, g.end)
            Zg = Z[fr, g.hand, :8]
            loc = fr - f0
            if gi == 0:
                nvis = np.isfinite(Zg[..., 0]).sum(axis=1)
                okf = np.flatnonzero(nvis >= 3)
                if okf.size == 0:
                    raise EstimationError(
                        f"{src}: grasp 0 ({g.hand_name} hand, t={rec.t[g.start]:.3f}..{rec.t[g.end - 1]:.3f} s) never "
                        "shows three rigid diodes in one frame; the object frame cannot be anchored")
                ref = Zg[okf[0]]
                # gather diodes not seen in the reference frame by a first pass of fits
                Tm, ok = _fit(ref, Zg, gate)
                obj = _to_object(Tm[ok], Zg[ok])
                shape = _robust_center(obj)
                shape = np.where(np.isfinite(shape), shape, ref)
            else:
                known = have[loc]
                Tk = T
                if not known.any():
                    # no fitted frame in the handover: carry the previous hand's poses across it
                    prev = grasps[gi - 1]
                    Tk = _fill_poses(T, have)
                    known = (fr >= prev.start) & (fr < prev.end)
                obj = _to_object(Tk[loc[known]], Zg[known])
                shape = _robust_center(obj)
                nseen = int(np.isfinite(shape[:, 0]).sum())
                if nseen < 3:
                    # the new hand shows its diodes only after the old hand's last fitted frame (a weak handover
                    # that the parameters let the motion prior bridge): start from the object held still across
                    # the gap, as the SVD baseline does
                    last = np.flatnonzero(have)
                    t_last = rec.t[f0 + last[-1]] if last.size else -np.inf
                    reach = params.max_handover_gap
                    if params.on_weak_handover == "bridge":
                        # as far as the new hand's first frame with three diodes, and 0.1 s of them
                        later = (rec.t[fr] > t_last) & (np.isfinite(Zg[..., 0]).sum(axis=1) >= 3)
                        if later.any():
                            reach = max(reach, float(rec.t[fr[later][0]] - t_last) + 0.1)
                    near = (rec.t[fr] > t_last) & (rec.t[fr] - t_last <= reach + 1e-9)
                    if near.any():
                        Tk = _fill_poses(T, have)
                        obj = _to_object(Tk[loc[known | near]], Zg[known | near])
                        shape = _robust_center(obj)
                        nseen = int(np.isfinite(shape[:, 0]).sum())
                if nseen < 3:
                    prev = grasps[gi - 1]
                    o0, o1 = max(prev.start, g.start), min(prev.end, g.end)
                    raise EstimationError(
                        f"{src}: chain break at the handover from grasp {gi - 1} ({prev.hand_name} hand) to grasp {gi} "
                        f"({g.hand_name} hand), t={rec.t[o0]:.3f}..{rec.t[o1 - 1]:.3f} s: only {nseen} diodes of the new "
                        "hand are seen while the old hand's pose is known (3 are needed to carry the object frame)")
            Tm, ok = _fit(shape, Zg, gate)
            new = ok & ~have[loc]
            T[loc[new]] = Tm[new]
            have[loc[new]] = True
            obj = _to_object(T[loc[have[loc]]], Zg[have[loc]])
            refined = _robust_center(obj)
            shapes[gi] = np.where(np.isfinite(refined), refined, shape)
        # joint refit of every frame with every active hand, then the diode sets again
        for _ in range(JOINT_REFITS):
            T, have = _joint_refit(grasps, Z, f0, N, shapes, T, have, gate)
            have = have & ~_spikes(T, have, rec.t[f0:f1])
            for gi, g in enumerate(grasps):
                fr = np.arange(g.start, g.end)
                loc = fr - f0
                hv = have[loc]
                if hv.any():
                    obj = _to_object(T[loc[hv]], Z[fr[hv], g.hand, :8])
                    r = _robust_center(obj)
                    shapes[gi] = np.where(np.isfinite(r), r, shapes[gi])
    if not have.any():
        raise EstimationError(f"{src}: no held frame shows three rigid diodes of a holding hand")
    T = _fill_poses(T, have)
    # the gauge: re-express everything so that T[0] = I
    G0 = pose_inv(T[0])
    T = T @ G0[None]
    T[0] = np.eye(4)
    Ginv = pose_inv(G0)  # object_new_T_object_old = T_old[0]
    shapes = [np.einsum("ij,kj->ki", Ginv[:3, :3], s) + Ginv[:3, 3] for s in shapes]
    return T, shapes


#: rounds of joint refit + spike filter + diode sets in the initial guess. One: a second round changed no
#: solution (bottle 10 grasps 120 Hz seeds 0-9, drill seeds 4-6 and phone seeds 0-2 at 240 Hz 30 s: the same
#: final errors, iterations and costs) and cost 0.04-0.12 s per 30 s of data at 240 Hz
JOINT_REFITS = 1

_CHI3_MEDIAN = 1.5381722  # median of a chi distribution with 3 degrees of freedom (sqrt of chi2(3)'s 2.36597)
#: warn when the sightings' robust scale at the solution exceeds GraphParams.sigma by this factor
SIGMA_WARN_RATIO = 1.5


def _spikes(T: np.ndarray, have: np.ndarray, t: np.ndarray, window: int = 12, rate_rot: float = 1.5,
            rate_trans: float = 0.5, tol_rot: float = 0.03, tol_trans: float = 0.005) -> np.ndarray:
    """``[N]`` bool: fitted poses that disagree with most of their fitted neighbours.

    A per-frame fit on three diodes has no redundancy, and a run of bad sightings (a swap, a reflection)
    can move a few consecutive fits by centimetres or degrees without a large residual; such spikes make the
    motion prior of the first Gauss-Newton steps far from linear. A pose is a spike when the componentwise
    median of ``Log(T_i^-1 T_j)`` over its ``window`` fitted neighbours on each side (a smooth motion's
    increments cancel in the median) exceeds ``tol + rate * max|t_j - t_i|`` (rotation [rad], translation
    [m]); runs of fewer than ``window`` bad frames are found.
    """
    idx = np.flatnonzero(have)
    out = np.zeros(have.shape, dtype=bool)
    if idx.size < 2 * window + 1:
        return out
    pos = np.arange(idx.size)
    xis = np.empty((2 * window, idx.size, 6))
    dt = np.zeros(idx.size)
    Ti = T[idx]

    def neighbour(nk):
        n, k = nk
        p2 = pos + k
        p2 = np.where(p2 < 0, p2 + 2 * window + 1, p2)                      # at the ends: from the other side
        p2 = np.where(p2 >= idx.size, p2 - 2 * window - 1, p2)
        nb = idx[p2]
        xis[n] = _log_between(Ti, T[nb])
        return np.abs(t[nb] - t[idx])

    offsets = list(enumerate([k for k in range(-window, window + 1) if k]))
    gaps = list(core._pool().map(neighbour, offsets)) if core._THREADS > 1 and idx.size >= 4000 else \
        [neighbour(nk) for nk in offsets]
    for g in gaps:
        dt = np.maximum(dt, g)
    med = np.median(xis, axis=0)
    bad = (np.linalg.norm(med[:, :3], axis=1) > tol_rot + rate_rot * dt) | \
          (np.linalg.norm(med[:, 3:], axis=1) > tol_trans + rate_trans * dt)
    out[idx[bad]] = True
    return out


def _log_between(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    """``Log(Ta^-1 Tb)`` ``[n, 6]`` with the translation taken plainly (``R_a^T (t_b - t_a)``), robust at any angle."""
    from ..geometry import pose_between, so3_log

    E = pose_between(Ta, Tb)
    return np.concatenate([so3_log(E[:, :3, :3]), E[:, :3, 3]], axis=1)


def _fill_poses(T: np.ndarray, have: np.ndarray) -> np.ndarray:
    """Frames without a fit: geodesic interpolation between fitted neighbours, constant at the ends."""
    T = T.copy()
    idx = np.flatnonzero(have)
    miss = np.flatnonzero(~have)
    if miss.size and idx.size:
        nxt = np.searchsorted(idx, miss)
        lo = idx[np.clip(nxt - 1, 0, idx.size - 1)]
        hi = idx[np.clip(nxt, 0, idx.size - 1)]
        lo = np.where(nxt == 0, hi, lo)
        hi = np.where(nxt == idx.size, lo, hi)
        span = np.where(hi > lo, hi - lo, 1)
        al = np.clip((miss - lo) / span, 0.0, 1.0)
        T[miss] = interp_poses(T[lo], T[hi], al)
    return T


def _joint_refit(grasps, Z, f0, N, shapes, T, have, gate):
    """Refit each frame on all the holding hands' diodes together."""
    src_all = np.full((N, 16, 3), np.nan)
    dst_all = np.full((N, 16, 3), np.nan)
    slot = np.zeros(N, dtype=np.int64)
    for gi, g in enumerate(grasps):
        fr = np.arange(g.start, g.end)
        loc = fr - f0
        s = slot[loc]
        for k in range(2):
            m = s == k
            if not m.any():
                continue
            src_all[loc[m], 8 * k:8 * k + 8] = shapes[gi]
            dst_all[loc[m], 8 * k:8 * k + 8] = Z[fr[m], g.hand, :8]
        slot[loc] = np.minimum(s + 1, 1)
    Tn, status = _rigid_fits(src_all, dst_all)
    ok = status == FIT_OK
    pred = src_all @ np.swapaxes(Tn[:, :3, :3], 1, 2) + Tn[:, None, :3, 3]
    r = np.linalg.norm(pred - dst_all, axis=-1)
    bad = (r > gate) & ok[:, None]
    if bad.any():
        rows = np.any(bad, axis=1)
        d2 = dst_all[rows].copy()
        d2[bad[rows]] = np.nan
        T2, st2 = _rigid_fits(src_all[rows], d2)
        Tr = Tn[rows]
        good = st2 == FIT_OK
        Tr[good] = T2[good]
        Tn[rows] = Tr
    T = T.copy()
    T[ok] = Tn[ok]
    return T, have | ok


# ----------------------------------------------------------------------------------------------------------------
# the estimator
# ----------------------------------------------------------------------------------------------------------------
def _gauss_newton(prob, st, rejected, params, log, rel_tol, max_iterations=None, defer_last=False):
    """Gauss-Newton with step halving until the relative decrease of the cost is below ``rel_tol``.

    Convergence is declared when either the decrease the Gauss-Newton model predicts for the next step
    (``-g.delta / 2``, exact for the quadratic model) or the decrease an accepted step achieved is below
    ``rel_tol`` times the cost. In the first case that last step is taken without a new linearisation and the
    returned ``lin`` and ``fact`` (the factorised normal equations, reused for the covariances) are those of
    the state just before it; otherwise ``fact`` is None. With ``defer_last`` the last allowed iteration's step
    is accepted on the cost alone and not linearised (``lin`` is None): the caller changes the graph there (the
    outlier gate) and linearises the changed graph itself.
    """
    cols = prob.fg_columns()
    lin = core.linearize(prob, st, rejected, cols)
    cost = lin.cost
    iters = 0
    converged = False
    fact = None
    n_max = int(params.max_iterations if max_iterations is None else max_iterations)
    for it in range(n_max):
        dxi, dy, fact = core.solve_step(prob, lin, keep=False)
        predicted = -0.5 * (float(np.sum(lin.gf * dxi)) + float(lin.gy @ dy))
        if 0 <= predicted < rel_tol * max(cost, 1e-300):
            # converged: take this last (tiny) step without a new linearisation when it does not raise the
            # cost (in the flat directions a negligible decrease can still move the poses by ~1e-8); the
            # factorisation and linearisation returned are those of the state just before it
            cand = core.apply_step(prob, st, dxi, dy, 1.0)
            c_new = core.total_cost(prob, cand, rejected)[0]
            if c_new <= cost:
                st, cost = cand, c_new
            log.append({"cost": float(cost), "predicted_decrease": predicted, "converged": True})
            converged = True
            break
        scale = 1.0
        cand = core.apply_step(prob, st, dxi, dy, scale)
        if defer_last and it == n_max - 1:
            c_try = core.total_cost(prob, cand, rejected)[0]
            while not c_try <= cost and scale > 0.01:
                scale *= 0.5
                cand = core.apply_step(prob, st, dxi, dy, scale)
                c_try = core.total_cost(prob, cand, rejected)[0]
            iters += 1
            log.append({"cost": float(c_try), "step_scale": scale, "predicted_decrease": predicted,
                        "max_rot": float(np.abs(dxi[:, :3]).max(initial=0)),
                        "max_trans": float(np.abs(dxi[:, 3:]).max(initial=0)), "linearised": False})
            if c_try <= cost:
                converged = 0 <= (cost - c_try) / max(cost, 1e-300) < rel_tol
                st, cost = cand, c_try
            return st, None, cost, iters, converged, cols, None
        lin_c = core.linearize(prob, cand, rejected, cols)
        if not (lin_c.cost <= cost or not np.isfinite(cost)):
            # step halving on the cost alone (cheaper than a linearisation); linearise the accepted step
            for _ in range(7):
                scale *= 0.5
                cand = core.apply_step(prob, st, dxi, dy, scale)
                c_try = core.total_cost(prob, cand, rejected)[0]
                if c_try <= cost:
                    break
            lin_c = core.linearize(prob, cand, rejected, cols)
        iters += 1
        dec = cost - lin_c.cost
        log.append({"cost": float(lin_c.cost), "step_scale": scale, "predicted_decrease": predicted,
                    "max_rot": float(np.abs(dxi[:, :3]).max(initial=0)),
                    "max_trans": float(np.abs(dxi[:, 3:]).max(initial=0))})
        fact = None
        if lin_c.cost <= cost:
            st, lin = cand, lin_c
        rel = dec / max(cost, 1e-300)
        cost = lin.cost
        if 0 <= rel < rel_tol or (dec < 0 and scale < 0.01):
            converged = True
            break
        small = (np.abs(dxi[:, 3:]).max(initial=0) * scale < 1e-10 and np.abs(dxi[:, :3]).max(initial=0) * scale < 1e-10
                 and np.abs(dy).max(initial=0) * scale < 1e-10)
        if small:
            converged = True
            break
    return st, lin, cost, iters, converged, cols, fact


def _outlier_gate(prob, st, gate: float) -> np.ndarray:
    """``[S]`` bool: sightings farther than ``gate`` sigmas from their prediction *and* more than three times
    the median distance of their hand's sightings in the same frame.

    The second condition keeps the gate local: an outlier is a sighting that disagrees with its neighbours,
    whereas a frame whose every sighting is far off is a pose not yet converged (for instance in a stretch the
    motion prior carries), whose sightings are needed. A hand with fewer than three sightings in a frame is
    never gated (nothing to compare with).
    """
    e, *_ = core.sighting_residuals(prob, st)
    u = np.linalg.norm(e, axis=1) / prob.sigma
    F = prob.fg_i.shape[0]
    U = np.full((F, 8), np.nan)
    U[prob.s_fg, prob.s_slot] = u
    med = _robust_center(U, axis=1)
    n = np.isfinite(U).sum(axis=1)
    med = np.where(n >= 3, med, np.inf)
    return (u > gate) & (u > 3.0 * med[prob.s_fg])


def estimate_graph(rec: Recording, timeline: Timeline, offsets, params: GraphParams | None = None, *,
                   filled=None, initial: ObjectModel | None = None) -> ObjectModel:
    """Reconstruct the object with the joint factor-graph smoothing solve (module docstring).

    Parameters
    ----------
    rec : Recording
        Diode tracks ``[T, 2, 9, 3]`` in metres (world frame).
    timeline : Timeline
        The grasps (G^One states, eq. 1) and their overlaps (G^Two, eq. 2).
    offsets : (2, 5) array
        Nail-diode-to-contact offsets [m] per hand and finger (Section III-B.3).
    params : GraphParams, optional
    filled : (T, 2, 9) bool array, optional
        Samples that conditioning interpolated; they are not measurements and are left out.
    initial : ObjectModel, optional
        An initial guess (e.g. the SVD baseline's model over the same held frames).

    Returns
    -------
    ObjectModel
        ``method="graph"``; poses of every held frame (object frame = world at the first held frame) with
        covariances (final pose always; every frame with ``params.frame_covariances``), grasps' diode sets and
        contact points with covariances, and the solver report. With ``on_weak_handover="longest"`` the model
        covers only the run of grasps it kept (``solver.extra["timeline_grasps"]`` gives their timeline
        indices). Warnings (:class:`GraphWarning`, also in ``solver.extra["warnings"]``): weak handovers
        within ``max_handover_gap``, stretches the motion prior alone carries, a solve stopped short, sightings
        noisier than ``sigma``.

    Raises
    ------
    EstimationError
        A chain break, a weak handover beyond ``max_handover_gap`` (with ``on_weak_handover="error"``), or a
        grasp with fewer than three usable rigid diodes (naming grasp, hand and time), or bad input.
    """
    t_begin = time.perf_counter()
    params = params or GraphParams()
    if not isinstance(params, GraphParams):
        raise EstimationError(f"estimate_graph: params must be GraphParams, got {type(params).__name__}")
    offsets, filled, _ = _validate(rec, timeline, offsets, filled)
    timeline, notes, solved_as, pin = _weak_handover_policy(rec, timeline, params, filled)
    for w in notes:
        warnings.warn(w, GraphWarning, stacklevel=2)
    notes = (notes, solved_as, pin if solved_as is None else None, t_begin)
    # Solve in a world shifted to the diodes' centroid at the first held frame, so that the object frame's
    # origin sits at the object rather than wherever the mocap system put its origin: the motion prior is on
    # body twists, whose translational part depends on that origin through the lever arm (omega x r). The
    # result is then the same whatever the world origin (tested), and is mapped back exactly below.
    if not params.centre:
        return _estimate_graph(rec, timeline, offsets, params, filled, initial, notes)
    w0 = _centre(rec, timeline)
    shifted = rec.with_diodes(np.asarray(rec.diodes) - w0)
    if initial is not None:
        initial = shift_model(initial, -w0)
    model = _estimate_graph(shifted, timeline, offsets, params, filled, initial, notes)
    return shift_model(model, w0)


def _centre(rec: Recording, timeline: Timeline) -> np.ndarray:
    """Centroid ``[3]`` of the rigid diodes seen in the first held frames (a point at the object)."""
    g0 = timeline.grasps[0]
    for f in range(g0.start, g0.end):
        z = np.asarray(rec.diodes[f])[:, list(RIGID_ROLES)].reshape(-1, 3)
        z = z[np.all(np.isfinite(z), axis=1)]
        if len(z):
            return z.mean(axis=0)
    z = np.asarray(rec.diodes).reshape(-1, 3)
    z = z[np.all(np.isfinite(z), axis=1)]
    return z.mean(axis=0) if len(z) else np.zeros(3)


def shift_model(model: ObjectModel, w: np.ndarray) -> ObjectModel:
    """The model of the same solution in a world moved by ``+w`` (object frame = world at the first held frame).

    ``world_T_object = Tr(w) · T · Tr(-w)``; object-frame points move by ``+w``; a body-frame pose covariance
    (rotation, translation) becomes ``A Σ Aᵀ`` with ``A = Ad(Tr(w)) = [[I, 0], [w^, I]]``; point covariances
    are unchanged.
    """
    w = np.asarray(w, dtype=float).reshape(3)
    Tw, Tmw = np.eye(4), np.eye(4)
    Tw[:3, 3], Tmw[:3, 3] = w, -w
    poses = Tw @ np.asarray(model.world_T_object) @ Tmw
    cov = model.covariance
    if cov is not None:
        A = np.eye(6)
        A[3:, :3] = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        cov = A @ np.asarray(cov) @ A.T
    grasps = tuple(dataclasses.replace(g, diodes_object=np.asarray(g.diodes_object) + w,
                                       contacts=np.asarray(g.contacts) + w) for g in model.grasps)
    return dataclasses.replace(model, world_T_object=poses, covariance=cov, grasps=grasps)


def _estimate_graph(rec: Recording, timeline: Timeline, offsets, params: GraphParams, filled, initial,
                    pre=((), None, None, None)) -> ObjectModel:
    # the wall time counts from estimate_graph's start (the weak-handover checks come before this)
    t_ig = time.perf_counter()
    t_start = pre[3] if pre[3] is not None else t_ig
    src = _src(rec)
    timings = {"checks": t_ig - t_start}
    _check_diode_counts(rec, timeline, params, _diode_counts(rec, timeline, filled))
    T0, shapes0 = initial_guess(rec, timeline, params, filled=filled, initial=initial)
    timings["initial_guess"] = time.perf_counter() - t_ig
    t1 = time.perf_counter()
    prob, notes = build_problem(rec, timeline, params, filled=filled, init_shapes=shapes0)
    P0 = np.array([shapes0[g][d] for g, d in zip(prob.var_g, prob.var_d)]).reshape(-1, 3)
    bad = ~np.all(np.isfinite(P0), axis=1)
    if bad.any():
        # a diode seen often enough but never in a frame with a fitted pose: start it at its grasp's centroid
        P0[bad] = prob.centroid[prob.var_g[bad]]
    st = core.State(T=T0, P=P0, K=np.zeros(prob.n_knot))
    timings["build"] = time.perf_counter() - t1
    pinned = pre[2].any(axis=1) if pre[2] is not None else None
    warn_list = _bridge_warnings(rec, prob, params) + _row_warnings(rec, timeline, prob, params, filled, pinned)
    for w in warn_list:
        warnings.warn(w, GraphWarning, stacklevel=2)
    pre_warnings, solved_as = pre[0], pre[1]
    warn_list = list(pre_warnings) + warn_list
    if solved_as is not None:
        notes = [solved_as[1], *notes]

    t2 = time.perf_counter()
    log: list[dict] = []
    initial_cost = core.total_cost(prob, st, None)[0]
    gated = params.outlier_gate is not None
    tol1 = max(params.rel_tol, params.gate_tol) if gated else params.rel_tol
    st0 = st
    st, lin, cost, it1, conv1, cols, fact = _gauss_newton(prob, st, None, params, log, tol1,
                                                          params.gate_after if gated else None, defer_last=gated)
    early = gated and it1 >= int(params.gate_after) and not conv1
    rejected = None
    n_rej = 0
    it2 = 0
    conv2 = conv1
    if gated:
        rej = _outlier_gate(prob, st, params.outlier_gate)
        n_rej = int(rej.sum())
        if n_rej:
            rejected = rej
            log.append({"phase": "outlier gate", "rejected": n_rej})
        if n_rej or tol1 > params.rel_tol or not conv1 or lin is None:
            try:
                st, lin, cost, it2, conv2, cols, fact = _gauss_newton(prob, st, rejected, params, log, params.rel_tol)
            except EstimationError:
                if not early:
                    raise
                # the gate came before the first phase had converged and left part of the graph without
                # sightings: converge fully without it first (the slower, safe order), then gate again
                log.append({"phase": "outlier gate undone: the graph became singular; gating after convergence"})
                st, lin, cost, it1b, conv1, cols, fact = _gauss_newton(prob, st0, None, params, log, tol1)
                it1 += it1b
                rej = _outlier_gate(prob, st, params.outlier_gate)
                n_rej = int(rej.sum())
                rejected = rej if n_rej else None
                log.append({"phase": "outlier gate", "rejected": n_rej})
                st, lin, cost, it2, conv2, cols, fact = _gauss_newton(prob, st, rejected, params, log, params.rel_tol)
        # the gate once more at the solution: a sighting rejected while its frame was still off, and now within
        # the gate, is put back (and a new outlier taken out); the solve continues once if anything changed
        rej2 = _outlier_gate(prob, st, params.outlier_gate)
        if rejected is not None or rej2.any():
            old = rejected if rejected is not None else np.zeros_like(rej2)
            if np.any(old != rej2):
                log.append({"phase": "outlier gate at the solution", "restored": int(np.sum(old & ~rej2)),
                            "rejected": int(np.sum(rej2 & ~old))})
                try:
                    out = _gauss_newton(prob, st, rej2 if rej2.any() else None, params, log, params.rel_tol)
                except EstimationError:
                    # the new set would leave part of the graph without sightings: keep the solution as it is
                    log.append({"phase": "outlier gate at the solution not applied: the graph became singular"})
                else:
                    st, lin, cost, it3, conv2, cols, fact = out
                    it2 += it3
                    rejected = rej2 if rej2.any() else None
                    n_rej = int(rej2.sum())
    timings["solve"] = time.perf_counter() - t2
    if not conv2:
        last = [e for e in log if "cost" in e]
        w = (f"{src}: the Gauss-Newton solve stopped after {it1 + it2} iterations without converging (relative "
             f"decrease still above rel_tol={params.rel_tol:g}; last step scale {last[-1].get('step_scale', 1.0):g}): "
             "the model is not a minimum of the graph's cost; look for the weak handovers or bridged stretches "
             "named above, or raise GraphParams.max_iterations")
        warn_list.append(w)
        warnings.warn(w, GraphWarning, stacklevel=2)

    # covariances from the information at the solution
    t3 = time.perf_counter()
    off_std = params.offset_std
    if off_std is None:
        off_std = DEFAULT_OFFSET_STD if np.allclose(offsets, DEFAULT_OFFSETS) else CALIBRATED_OFFSET_STD
    off_std = np.broadcast_to(np.asarray(off_std, float), (2, 5))
    if fact is None:  # the last accepted step was not followed by a factorisation at the new state
        _, _, fact = core.solve_step(prob, lin, keep=params.frame_covariances)
    N = prob.N
    six = np.arange(6)
    nS = 6 * int(prob.sep.sum())
    cov = np.full((N, 6, 6), np.nan)
    cov[0] = 0.0
    groups = [fact.red_index[N - 1] + six]
    for gi in range(len(timeline.grasps)):
        vars_g = prob.shape_index[gi]
        ok = vars_g >= 0
        groups.append(nS + (3 * vars_g[ok][:, None] + np.arange(3)[None, :]).ravel())
    sigs = core.reduced_marginals(fact, groups)
    if params.frame_covariances:
        cov = core.interior_frame_covariances(prob, fact, nS, lin)
    else:
        cov[N - 1] = sigs[0]
    # diode sets
    grasp_models = []
    e, *_ = core.sighting_residuals(prob, st)
    Zall = _held_diodes(rec, filled)
    for gi, g in enumerate(timeline.grasps):
        vars_g = prob.shape_index[gi]
        ok = vars_g >= 0
        Sig = sigs[1 + gi]
        diodes = np.full((9, 3), np.nan)
        dcov = np.full((9, 3, 3), np.nan)
        diodes[:8][ok] = st.P[vars_g[ok]]
        for j, d in enumerate(np.flatnonzero(ok)):
            dcov[d] = Sig[3 * j:3 * j + 3, 3 * j:3 * j + 3]
        # wrist: mean over the grasp in the object frame (not rigid, A2)
        fr = np.arange(g.start, g.end)
        wv = Zall[fr, g.hand, WRIST]
        sel = np.isfinite(wv[:, 0])
        if sel.any():
            Ti = pose_inv(st.T[fr[sel] - prob.f0])
            wo = np.einsum("nij,nj->ni", Ti[:, :3, :3], wv[sel]) + Ti[:, :3, 3]
            diodes[WRIST] = wo.mean(axis=0)
        contacts, ccov = _contacts_with_cov(diodes[:5], g.finger_mask, offsets[g.hand], ok[:5], Sig, ok)
        # plus the contact rule's own error (offset along the pad direction, direction across it)
        ccov = ccov + contact_model_covariance(diodes[:5], g.finger_mask & ok[:5], offsets[g.hand],
                                               offset_std=off_std[g.hand], direction_std=params.contact_direction_std)
        grasp_models.append(GraspEstimate(
            id=gi, hand=g.hand, start=g.start, end=g.end, t_start=float(rec.t[g.start]), t_end=float(rec.t[g.end - 1]),
            fingers=g.fingers, diodes_object=diodes, contacts=contacts, diodes_cov=dcov, contact_cov=ccov))
    timings["covariance"] = time.perf_counter() - t3

    costs = core.total_cost(prob, st, rejected)[1]
    u = np.linalg.norm(e, axis=1) / prob.sigma
    # the sightings' own scale: the median 3-D distance of the kept sightings over that of a chi with 3 dof,
    # corrected for the diode sets fitted to them (residuals shrink by sqrt(1 - unknowns / residuals)). The poses
    # are not counted: the motion prior takes most of their freedom at high rates (counting them overstated the
    # scale by 1.39x at 480 Hz with 60 % of the sightings dropped); with free poses (low rates, many diodes per
    # frame) the estimate is then up to ~13 % low
    kept = e if rejected is None else e[~rejected]
    n_res, n_unk = 3 * kept.shape[0], 3 * prob.n_shape
    sigma_hat = (float(np.median(np.linalg.norm(kept, axis=1)) / _CHI3_MEDIAN / np.sqrt(1.0 - n_unk / n_res))
                 if n_res > n_unk else float("nan"))
    if sigma_hat > SIGMA_WARN_RATIO * params.sigma:
        w = (f"{src}: the sightings scatter about the solution like a per-axis sigma of {1e3 * sigma_hat:.2f} mm, "
             f"{sigma_hat / params.sigma:.1f} times GraphParams.sigma={1e3 * params.sigma:.2f} mm: the Huber loss "
             f"down-weights {np.mean(u > (params.robust_k or np.inf)):.0%} of them, the gate rejected {n_rej}, and "
             "the covariances assume the smaller noise (too small by about that factor in standard deviation). "
             f"Give the mocap's noise: GraphParams(sigma={sigma_hat:.2g})")
        warn_list.append(w)
        warnings.warn(w, GraphWarning, stacklevel=2)
    seconds = time.perf_counter() - t_start
    frames = np.arange(prob.f0, prob.f0 + N)
    drift_final = [float(st.K[kv[-1]]) if kv[-1] >= 0 else 0.0 for kv in prob.knot_var]
    extra = {
        "final_error_is": "0.5 * sum of whitened squared residuals (Huber loss for sightings), as gtsam's graph.error",
        "n_frames": int(N),
        "n_sightings": int(prob.s_fg.size),
        "n_rejected": n_rej,
        "n_downweighted": int(np.sum(u > (params.robust_k or np.inf))),
        "n_shape_variables": int(prob.n_shape),
        "n_drift_knots": int(prob.n_knot),
        "n_separator_frames": int(prob.sep.sum()),
        "n_pieces": len(prob.pieces),
        "iterations_before_gate": it1,
        "iterations_after_gate": it2,
        "cost_terms": costs,
        "sigma_hat_m": sigma_hat,
        "rms_residual_m": float(np.sqrt(np.mean(np.sum((e if rejected is None else e[~rejected]) ** 2, axis=1)) / 3))
        if e.size and (rejected is None or not rejected.all()) else float("nan"),
        "drift_angle_at_end_rad": drift_final,
        "log": log,
        "timings": timings,
        "warnings": warn_list,
        "notes": notes,
        # the timeline's grasp index of each model grasp (they differ when on_weak_handover='longest' cut it)
        "timeline_grasps": list(solved_as[0]) if solved_as is not None else list(range(len(timeline.grasps))),
    }
    meta = {
        "estimator": "graph",
        "object_frame": "world frame at the first held frame",
        "covariance_convention": "Pose3 tangent (rotation, translation), body frame; diode/contact covariances in the object frame",
        "params": dataclasses.asdict(params),
    }
    return ObjectModel(
        method="graph", frames=frames, t=rec.t[frames], world_T_object=st.T, covariance=cov,
        grasps=tuple(grasp_models),
        solver=SolverReport(iterations=it1 + it2, final_error=float(cost), seconds=seconds,
                            converged=bool(conv2), initial_error=float(initial_cost), extra=extra),
        meta=meta)


def _best_count(prob) -> np.ndarray:
    """``[N]`` the most sightings any holding hand has in each held frame."""
    best = np.zeros(prob.N, dtype=np.int64)
    np.maximum.at(best, prob.fg_i, np.diff(prob.fg_start))
    return best


def _long_stretches(rec, prob, params, weak: np.ndarray) -> list[str]:
    """``"<src>: held frames a..b (t=.. s, d s)"`` of each run of ``weak`` frames longer than ``max_bridge``."""
    edges = np.diff(np.concatenate([[0], weak.astype(np.int8), [0]]))
    src = _src(rec)
    out = []
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        dur = prob.t[b - 1] - prob.t[a] if b - 1 > a else 0.0
        if dur > params.max_bridge:
            out.append(f"{src}: held frames {prob.f0 + a}..{prob.f0 + b - 1} (t={prob.t[a]:.3f}..{prob.t[b - 1]:.3f} s, "
                       f"{dur:.2f} s)")
    return out


def _bridge_warnings(rec, prob, params) -> list[str]:
    """Periods in which no holding hand shows three diodes (the motion prior alone carries the pose)."""
    return [f"{where} show fewer than three diodes of any holding hand; the motion prior alone carries the object "
            "pose there (its covariance, a linearisation, says how well while the stretch is short and can "
            "understate a long one)" for where in _long_stretches(rec, prob, params, _best_count(prob) < 3)]


def _spread2(n, s, S):
    """RMS spread ``[m]`` along the second principal axis of point sets given by count ``n``, sum ``s`` and
    sum of outer products ``S`` (NaN where fewer than three points)."""
    nn = np.maximum(n, 1)[:, None]
    m = s / nn
    C = S / nn[..., None] - m[:, :, None] * m[:, None, :]
    ev = np.linalg.eigvalsh(C)                                    # ascending: ev[:, 1] is the middle one
    return np.where(n >= 3, np.sqrt(np.maximum(ev[:, 1], 0.0)), np.nan)


def pinned_frames(rec: Recording, timeline: Timeline, filled=None, min_spread: float = 5e-3) -> np.ndarray:
    """``[T]`` bool: frames in which some holding hand shows rigid diodes that fix the object's rotation.

    A hand fixes it in a frame when at least three of its visible rigid diodes are *anchored* and spread more
    than ``min_spread`` (RMS, metres) across the line that fits them best: four nails of a precision grasp lie
    nearly in a row, and about that row the millimetre errors of the mocap then leave the rotation open (the
    SVD baseline's ``min_spread``, 5 mm, for the same reason). A diode is anchored in a grasp when some frame
    shows it together with three or more other diodes of that grasp spread more than ``min_spread``: a diode
    seen only beside a row (a thumb that appears once the back of the hand has gone out of view) has no place
    in the grasp but the one those same frames give it, so it cannot fix their rotation.
    """
    return _pinned_by_hand(rec, timeline, filled, min_spread).any(axis=1)


def _pinned_by_hand(rec: Recording, timeline: Timeline, filled, min_spread: float) -> np.ndarray:
    """``[T, 2]`` bool: :func:`pinned_frames` for each hand during its grasps."""
    Z = _held_diodes(rec, filled)
    out = np.zeros((rec.n_frames, 2), dtype=bool)
    rig = list(RIGID_ROLES)
    for g in timeline.grasps:
        X = Z[g.start:g.end, g.hand][:, rig]                      # [n, 8, 3]
        vis = np.isfinite(X[..., 0])
        if not vis.any():
            continue
        X = np.where(vis[..., None], X - np.nanmean(X[vis], axis=0), 0.0)  # centred: no cancellation
        n = vis.sum(axis=1)
        s = X.sum(axis=1)
        S = np.einsum("nki,nkj->nij", X, X)
        anchored = np.zeros(len(rig), dtype=bool)
        # anchoring asks whether such a frame exists: every k-th frame of a long grasp is enough (about 500)
        k = max(1, len(n) // 500)
        for d in range(len(rig)):
            sel = vis[::k, d] & (n[::k] >= 4)
            if sel.any():
                x = X[::k][sel, d]
                sp = _spread2(n[::k][sel] - 1, s[::k][sel] - x, S[::k][sel] - x[:, :, None] * x[:, None, :])
                anchored[d] = bool(np.any(sp >= min_spread))
        va = vis & anchored[None, :]
        Xa = np.where(va[..., None], X, 0.0)
        sp = _spread2(va.sum(axis=1), Xa.sum(axis=1), np.einsum("nki,nkj->nij", Xa, Xa))
        out[g.start:g.end, g.hand] |= sp >= min_spread
    return out


def _row_warnings(rec, timeline, prob, params, filled, pinned=None) -> list[str]:
    """Stretches in which the holding hands show three diodes or more but none fixes the rotation
    (:func:`pinned_frames`), longer than ``max_bridge``."""
    if pinned is None:
        pinned = pinned_frames(rec, timeline, filled, params.min_spread)
    weak = (_best_count(prob) >= 3) & ~pinned[prob.f0:prob.f0 + prob.N]
    return [f"{where}: the diodes the holding hands show there lie nearly in a row (less than "
            f"{1e3 * params.min_spread:g} mm across it, counting only diodes whose place in their grasp other frames "
            "fix), so only the motion prior holds the rotation about that row; errors of tens of degrees can follow, "
            "and the covariance does not show them" for where in _long_stretches(rec, prob, params, weak)]


def weak_handovers(rec: Recording, timeline: Timeline, filled=None, min_spread: float = 5e-3, *,
                   _pinned=None) -> list[dict]:
    """The handovers of ``timeline`` in which no frame shows both hands fixing the object's rotation: three
    rigid diodes or more of each, spread more than ``min_spread`` across the line that fits them best and
    placed in their grasp by other frames too (:func:`pinned_frames`).

    In such a handover only the motion prior ties the new grasp's diode set to the object frame, across the
    ``gap_s`` seconds between the nearest pair of frames, one in which the old hand is seen with three diodes
    and one in which the new hand is (either may come first; the SVD baseline takes the object as still there).
    The two-hand states are taken from consecutive grasps (the overlap of grasp ``i`` and ``i + 1``), whatever
    ``timeline.overlaps`` holds. Returns one dict per weak
    handover: ``overlap`` (its index), ``first``, ``second`` (grasp indices), ``t`` (the two-hand state's
    start and end times), ``gap_s`` and ``gap_t`` (the bridged stretch), ``old_shows`` and ``new_shows`` (the
    most rigid diodes each hand shows in one frame of the two-hand state), and ``message``. ``filled``
    samples (``[T, 2, 9]``, from conditioning) are not sightings.
    """
    seen = _rigid_seen(rec, filled)
    pin = _pinned_by_hand(rec, timeline, filled, min_spread) if _pinned is None else _pinned
    t = rec.t
    src = _src(rec)
    out = []
    for o in overlaps_of(timeline.grasps):
        ga, gb = timeline.grasps[o.first], timeline.grasps[o.second]
        both = pin[o.start:o.end, ga.hand] & pin[o.start:o.end, gb.hand]
        if both.any():
            continue
        old_ok = ga.start + np.flatnonzero(pin[ga.start:ga.end, ga.hand])
        new_ok = gb.start + np.flatnonzero(pin[gb.start:gb.end, gb.hand])
        old_shows = int(seen[o.start:o.end, ga.hand].max(initial=0))
        new_shows = int(seen[o.start:o.end, gb.hand].max(initial=0))
        if old_ok.size == 0 or new_ok.size == 0:
            k, g = (o.first, ga) if old_ok.size == 0 else (o.second, gb)
            if not np.any(seen[g.start:g.end, g.hand] >= 3):
                continue  # never three diodes at all: an error of its own (_check_diode_counts)
            msg = (f"{src}: weak handover from grasp {o.first} ({ga.hand_name} hand) to grasp {o.second} "
                   f"({gb.hand_name} hand), t={t[o.start]:.3f}..{t[o.end - 1]:.3f} s: grasp {k}'s {g.hand_name} hand "
                   f"never shows three rigid diodes that fix the rotation in its whole grasp (t={t[g.start]:.3f}.."
                   f"{t[g.end - 1]:.3f} s: fewer than three, or nearly in a row), so only the motion prior carries "
                   "the object frame through it")
            out.append(dict(overlap=o.index, first=o.first, second=o.second, t=(float(t[o.start]), float(t[o.end - 1])),
                            gap_s=float("inf"), gap_t=(float(t[g.start]), float(t[g.end - 1])), old_shows=old_shows,
                            new_shows=new_shows, message=msg, never=k))
            continue
        j = np.searchsorted(old_ok, new_ok)
        lo = old_ok[np.clip(j - 1, 0, old_ok.size - 1)]
        hi = old_ok[np.clip(j, 0, old_ok.size - 1)]
        near = np.where(np.abs(t[new_ok] - t[lo]) <= np.abs(t[new_ok] - t[hi]), lo, hi)
        gaps = np.abs(t[new_ok] - t[near])
        k = int(np.argmin(gaps))
        fa, fb = int(near[k]), int(new_ok[k])
        t0, t1 = sorted((float(t[fa]), float(t[fb])))
        msg = (f"{src}: weak handover from grasp {o.first} ({ga.hand_name} hand) to grasp {o.second} "
               f"({gb.hand_name} hand), t={t[o.start]:.3f}..{t[o.end - 1]:.3f} s: no frame shows three rigid diodes "
               f"of both hands that fix the rotation (at most {old_shows} of the {ga.hand_name} and {new_shows} of the "
               f"{gb.hand_name} hand in one frame of the two-hand state; fewer than three, or nearly in a row), so "
               f"only the motion prior ties grasp {o.second}'s diode set to the object frame, across "
               f"{t1 - t0:.3f} s (t={t0:.3f}..{t1:.3f} s)")
        out.append(dict(overlap=o.index, first=o.first, second=o.second, t=(float(t[o.start]), float(t[o.end - 1])),
                        gap_s=t1 - t0, gap_t=(t0, t1), old_shows=old_shows, new_shows=new_shows, message=msg,
                        never=None))
    return out


def _rigid_seen(rec: Recording, filled) -> np.ndarray:
    """``[T, 2]`` rigid diodes of each hand seen in each frame (filled samples are not sightings)."""
    Z = _held_diodes(rec, filled)
    return np.isfinite(Z[..., 0])[:, :, list(RIGID_ROLES)].sum(axis=2)


def _sub_timeline(timeline: Timeline, a: int, b: int, note: str, pinned: np.ndarray, cut_before: bool,
                  cut_after: bool) -> Timeline:
    """Grasps ``a..b-1`` of ``timeline`` (renumbered from 0) with their overlaps; the others go to ``dropped``.

    At a weak handover the run ends (``cut_after``) with the last frame in which its last grasp's hand fixes the
    rotation (``pinned`` ``[T, 2]``), and begins (``cut_before``) with the first frame in which its first grasp's
    hand does: the frames beyond them only the motion prior would carry."""
    grasps = list(timeline.grasps[a:b])
    if cut_before:
        g = grasps[0]
        ok = np.flatnonzero(pinned[g.start:g.end, g.hand])
        grasps[0] = dataclasses.replace(g, start=g.start + int(ok[0]))
    if cut_after:
        g = grasps[-1]
        ok = np.flatnonzero(pinned[g.start:g.end, g.hand])
        grasps[-1] = dataclasses.replace(g, end=g.start + int(ok[-1]) + 1)
    grasps = tuple(dataclasses.replace(g, index=i) for i, g in enumerate(grasps))
    overlaps = overlaps_of(grasps)
    held = np.zeros_like(np.asarray(timeline.held))
    held[grasps[0].start:max(g.end for g in grasps)] = True
    left = [dataclasses.replace(g, index=-1) for k, g in enumerate(timeline.grasps) if not a <= k < b]
    dropped = tuple(sorted((*timeline.dropped, *left), key=lambda g: (g.start, g.hand)))
    return dataclasses.replace(timeline, grasps=grasps, overlaps=overlaps, held=held,
                               problems=(*timeline.problems, note), dropped=dropped)


def _weak_handover_policy(rec: Recording, timeline: Timeline, params: GraphParams, filled):
    """``(timeline, warnings, solved_as, pinned)`` after applying ``params.on_weak_handover`` to the weak handovers
    (GraphParams); ``solved_as`` is None, or (with ``"longest"``) the original indices of the grasps kept and the
    note that says so; ``pinned`` the ``[T, 2]`` frames each hand fixes the rotation in (None when the timeline
    was cut)."""
    pin = _pinned_by_hand(rec, timeline, filled, params.min_spread)
    weak = weak_handovers(rec, timeline, filled, params.min_spread, _pinned=pin)
    if not weak:
        return timeline, [], None, pin
    limit = params.max_handover_gap
    bad = [w for w in weak if w["gap_s"] > limit]
    notes = [w["message"] + (f"; the motion prior bridges it (within max_handover_gap={limit:g} s)"
                             if w["gap_s"] <= limit else "") for w in weak if w["gap_s"] <= limit]
    if not bad:
        return timeline, notes, None, pin
    risk = ("across that long a gap the prior lets the object turn tens of degrees at almost no cost, and the "
            "linearised covariance does not show it")
    if params.on_weak_handover == "bridge":
        return timeline, notes + [w["message"] + f"; bridged by the motion prior as asked (on_weak_handover='bridge'): "
                                  f"{risk}" for w in bad], None, pin
    if params.on_weak_handover == "error":
        w = bad[0]
        more = f" ({len(bad) - 1} more weak handover(s) after it)" if len(bad) > 1 else ""
        longer = "" if w["never"] is not None else f", longer than GraphParams.max_handover_gap={limit:g} s"
        raise EstimationError(
            w["message"] + f"{longer}; {risk}{more}. Keep the longest "
            "soundly linked run of grasps with GraphParams(on_weak_handover='longest') (command line: "
            "--weak-handover longest), bridge it anyway with on_weak_handover='bridge', or record that handover "
            "again with both hands in view for a moment")
    # longest run of grasps linked by sound handovers (a grasp that never fixes the rotation is in none)
    gs = timeline.grasps
    never = {w["never"] for w in bad if w["never"] is not None}
    cuts = sorted(w["second"] for w in bad)
    bounds = [0, *cuts, len(gs)]
    runs = [(bounds[i], bounds[i + 1]) for i in range(len(bounds) - 1)]
    runs = [(a, b) for a, b in runs if not any(k in never for k in range(a, b))]
    if not runs:
        raise EstimationError(bad[0]["message"] + "; no run of grasps is soundly linked (on_weak_handover='longest')")
    t = rec.t
    a, b = max(runs, key=lambda r: (r[1] - r[0], t[gs[r[1] - 1].end - 1] - t[gs[r[0]].start]))
    sub = _sub_timeline(timeline, a, b, "", pin, cut_before=a > 0, cut_after=b < len(gs))
    s0, s1 = sub.grasps[0].start, sub.grasps[-1].end
    note = (f"{_src(rec)}: timeline grasps {a}..{b - 1}, from t={t[s0]:.3f} to t={t[s1 - 1]:.3f} s (frames "
            f"{s0}..{s1 - 1}), are solved as the model's grasps 0..{b - a - 1}: the longest run linked by sound "
            "handovers, cut where the hand at its ends stops showing three diodes (on_weak_handover='longest'); "
            f"timeline grasps {', '.join(str(k) for k in range(len(gs)) if not a <= k < b)} are left out")
    sub = dataclasses.replace(sub, problems=(*timeline.problems, note))
    kept = [w for w in weak if a <= w["first"] and w["second"] < b]
    notes = [w["message"] + f"; the motion prior bridges it (within max_handover_gap={limit:g} s)" for w in kept]
    return sub, [*(w["message"] for w in bad), note, *notes], (list(range(a, b)), note), None


def _contacts_with_cov(nails, finger_mask, offsets, nail_ok, Sig, ok8):
    """Contact points ``[5, 3]`` and their covariances ``[5, 3, 3]`` (first-order, numerical Jacobian)."""
    contacts = contact_points(nails, finger_mask, offsets)
    ccov = np.full((5, 3, 3), np.nan)
    idx = np.flatnonzero(nail_ok)
    if idx.size == 0 or Sig.size == 0:
        return contacts, ccov
    # position of each nail's dofs in Sig (Sig is over the grasp's ok diodes, in diode order)
    pos = np.cumsum(ok8) - 1
    dofs = (3 * pos[idx][:, None] + np.arange(3)[None, :]).ravel()
    S = Sig[np.ix_(dofs, dofs)]
    h = 1e-6
    J = np.zeros((15, dofs.size))
    for j in range(dofs.size):
        n_idx, c = idx[j // 3], j % 3
        a = nails.copy()
        b = nails.copy()
        a[n_idx, c] += h
        b[n_idx, c] -= h
        ca = contact_points(a, finger_mask, offsets)
        cb = contact_points(b, finger_mask, offsets)
        J[:, j] = np.nan_to_num((ca - cb).ravel() / (2 * h))
    C = J @ S @ J.T
    for f in range(5):
        if np.all(np.isfinite(contacts[f])):
            blk = C[3 * f:3 * f + 3, 3 * f:3 * f + 3]
            ccov[f] = 0.5 * (blk + blk.T)
    return contacts, ccov


# ----------------------------------------------------------------------------------------------------------------
# the same factors as gtsam objects (the tests' reference): estimate/gtsam_graph.py, re-exported here
# ----------------------------------------------------------------------------------------------------------------
from .gtsam_graph import (  # noqa: E402  (gtsam_graph reads this module's problem builders when called)
    D,
    P,
    X,
    build_gtsam_graph,
    constant_velocity_factor,
    drift_factor,
    sighting_factor,
)
