"""The joint factor-graph smoothing solve (the ``graph`` estimator).

What the paper does by hand — key-configuration averaging (eq. 8), inter-hand configurations (eq. 9) and
chaining (eqs. 6–7) — is replaced by one Gauss-Newton solve of one factor graph over the whole held period.
Its parameters are the groups of :class:`GraphParams` (``noise``, ``motion``, ``drift``, ``solver``, ``handover``,
``contacts``); below, a field is named by its group where that helps (``drift.interval``).

The factor graph
----------------
Unknowns (frames ``i`` are the held frames, ``timeline.grasps[0].start .. timeline.grasps[-1].end - 1``, all of
them, at the recording's full rate):

- ``world_T_object(i)`` (Pose3) for every held frame;
- for every grasp ``g``, its rigid diode set (all but ``WRIST``, assumption A2) in the object frame at the
  grasp's start, ``p_{g,d}`` (Point3), for each diode seen at least ``min_sightings`` times;
- with ``drift.enabled`` (off by default, see :class:`DriftParams`), for every grasp, the hand's slow drift
  relative to the object (Section III-B, "the hand makes moves, imperceptible for a human"): angles
  ``theta_{g,k}`` every ``drift.interval`` seconds of a rotation of the hand about the grasp's *pivot axis* — the thumb-to-fingers squeeze axis ``u_g`` through the grasp centre ``c_g``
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
  ``filled`` by conditioning are interpolations, not measurements: they are left out. Each sighting carries its
  series weight (``NoiseParams.weights``; :func:`._graph_errors.series_weights`): the sightings of one point are
  one time series whose errors are white plus a slowly varying part, and the generalised least squares of the
  point from its series weighs its ends and the edges of its gaps more, the frames between them less, so that the
  slow error is not counted once per frame; a sample inside a long series weighs 1. The weight counts in full
  inside the Huber threshold and a weight above 1 fades to 1 beyond it (:func:`.factors.weighted_huber`; in gtsam
  an ``mEstimator.Custom``): a sighting that has left the errors' model pulls no harder than Huber lets it.
- **one per object-marker sighting** where the recording has markers fixed on the object
  (``Recording.object_markers``; ``NoiseParams.object_markers``, on by default): marker ``j`` sits at an unknown
  ``m_j`` in the object frame, one rigid point set for the whole held period, seen in every frame,
  ``z = world_T_object(i) · m_j + n``, ``n ~ N(0, sigma_m² I)`` (``object_marker_sigma``, default ``sigma``): the
  rigid sighting's kernel (:func:`.factors.object_marker`), with the same Huber loss and outlier gate, no drift;
  laid out as point sets after the grasps (:mod:`._graph_markers`). The solved span stays the held period.
- **a constant-velocity motion prior** on every three consecutive poses: the object's body velocity
  ``v_i = Log(T_i^-1 T_{i+1}) / dt_i`` changes by white-noise acceleration of power spectral density ``Qc``
  (``accel_psd``, rotation then translation), so
  ``v_i - v_{i-1} ~ N(0, Qc (dt_{i-1} + dt_i) / 3)`` — the variance of the difference of two consecutive mean
  velocities under a white-noise-on-acceleration (WNOA) process; consecutive factors' small correlation
  (1/4) is neglected. It is weak where diodes are seen and carries the pose (with a growing covariance)
  through frames with fewer than three visible diodes. Screw motions (constant body twist) cost nothing.
- **a prior on each grasp's drift** (``drift.enabled``): by default a bounded, mean-reverting wobble about the grasp's start
  (Ornstein-Uhlenbeck, exact AR(1) between knots: ``theta_{g,k+1} = a theta_{g,k} + w``, ``a = exp(-dt/tau)``,
  ``var(w) = s² (1 - a²)``, ``s = drift.amplitude``, ``tau = drift.tau``); or (``drift.model="brownian"``) the
  random walk ``theta_{g,k+1} - theta_{g,k} ~ N(0, drift.rate² dt)``.
- **the gauge**: ``world_T_object(first held frame) = I`` (the object frame is the world frame at the first
  held frame; ARCHITECTURE). The batch solve fixes that pose exactly (an infinitely strong prior); the gtsam
  graph of :func:`build_gtsam_graph` uses a ``PriorFactorPose3`` with ``gauge_sigma``.

The solve
---------
Gauss-Newton with robust (IRLS) weights, retracting each pose on the right, ``T ← T Exp(xi)`` (GTSAM's Pose3
``Expmap``/``retract``) and moving each grasp's diode set with its grasp's frames (:mod:`._graph_retract`: exact
along the chain's drift direction for rigid grasps), with step halving if the cost rises, until the relative decrease of the cost — achieved by a full step that
met a quarter of its prediction, or predicted by the Gauss-Newton model for the next one — is below ``rel_tol`` (``SolverReport``: iterations, initial and final cost ``0.5 Σ whitened²`` with the Huber loss in
place of the square for sightings — the value ``gtsam.NonlinearFactorGraph.error`` gives on the same graph —,
wall time). The linear algebra is done by hand rather than by ``gtsam``'s optimizers (which grow
quadratically with Python factors, ../DESIGN.md): frames between *separator* frames form
pentadiagonal (in 6x6 blocks) pieces eliminated first — a block Cholesky along the frames run on all pieces at
once as numpy stacks, forward solves only, the Schur complement's Gram matrix summed frame by frame during the
forward solve — which leaves a small sparse system in the separator frames (at every change of the holding hands and
every ``max_piece`` frames) and the diode sets/drift knots (SuperLU). The initial guess drops per-frame fits
that disagree with the median of their neighbours (a flipped three-diode fit would make the first steps far
from linear). Every Jacobian is the analytic one; the tests compare them
with central differences on the manifold and with gtsam's built-in factors and ``transformFrom``.

Uncertainty
-----------
The final pose's and the diode sets' covariances (default ``NoiseParams.covariance="correlated"``; the contact
points' follow from the diode sets') are the solve's sandwich under the
errors as they are: each diode's error white plus slowly varying (Gauss-Markov), the holding hands' wobble about
their grasps (:class:`ErrorModel`, measured from the recording itself unless told; ``meta["error_model"]``). The
solve's information counts every sighting (at its series weight) as an independent measurement; where the errors
are correlated in time that information overstates what the data know, by about the number of frames in one
correlation time, and grows with the frame rate. ``covariance="white"`` gives the graph's own inverse information
instead. Every frame's covariance (``frame_covariances``) follows the same errors: the sandwich at separators at
least every 0.25 s, the frames between them interpolated (:func:`._graph_report.frames_under_errors`).

The inverse of the Gauss-Newton information at the solution: marginal covariance of the final pose, of every
frame's pose where ``frame_covariances`` is set (otherwise NaN except the gauge frame, 0, and the final frame),
(interior frames by a smoother's recursion over frame pairs on the piece factors, O(N)), of every grasp's diode set
(from the reduced system reordered into a band, by the block Takahashi recursion again, :mod:`._graph_band`),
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
from typing import Any

import numpy as np

from ..errors import EstimationError
from ..layout import RIGID_ROLES
from ..model import ObjectModel, SolverReport
from ..recording import Recording
from ..timeline import Timeline
from . import _graph_core as core
from . import factors as fx
from ._blas import single_blas_thread
from ._common import CALIBRATED_OFFSET_STD as CALIBRATED_OFFSET_STD  # re-exported (the offset_std rule)
from ._common import pivots as pivots  # re-exported (the live estimator's drift pivots)
from ._common import require_chain, shift_model, source_of, validate_inputs
from ._graph_checks import bridge_warnings, pinned_frames, row_warnings, weak_handover_policy, weak_handovers
from ._graph_errors import correlated_covariances
from ._graph_markers import rigidity_problems as marker_rigidity_problems
from ._graph_params import (
    ContactUncertainty,
    DriftParams,
    ErrorModel,
    GraphParams,
    GraphWarning,
    HandoverParams,
    MotionParams,
    NoiseParams,
    SolverParams,
)
from ._graph_problem import build_problem, check_diode_counts, diode_counts, initial_guess, robust_center
from ._graph_report import (
    SIGMA_WARN_RATIO,
    GraphExtra,
    covariances,
    frames_under_errors,
    grasp_models,
    marginal_groups,
    noise_message,
    report_extra,
    separator_groups,
    sigma_hat,
    with_frame_separators,
)
from ._graph_stretch import relax_stretches, weak_stretches
from .gtsam_graph import build_gtsam_graph, constant_velocity_factor, drift_factor, sighting_factor

__all__ = [
    "GraphParams",
    "NoiseParams",
    "ErrorModel",
    "MotionParams",
    "DriftParams",
    "SolverParams",
    "HandoverParams",
    "ContactUncertainty",
    "GraphWarning",
    "SolveResult",
    "GraphExtra",
    "estimate_graph",
    "prior_origin",
    "weak_handovers",
    "pinned_frames",
    "build_gtsam_graph",
    "sighting_factor",
    "constant_velocity_factor",
    "drift_factor",
]



@dataclasses.dataclass(frozen=True)
class SolveResult:
    """One Gauss-Newton phase: the state reached and what the covariances need from it.

    Attributes
    ----------
    state : _graph_core.State
        Poses ``T`` ``[N, 4, 4]``, diode sets ``P`` ``[n_shape, 3]`` (m, object frame), drift knots ``K`` (rad).
    lin : _graph_core.Linear or None
        The linearisation at ``state`` (None when the last step was taken without one, ``defer_last``).
    cost : float
        ``0.5 Σ whitened²`` (Huber for the sightings) at ``state``.
    iterations : int
        Gauss-Newton steps taken.
    converged : bool
        The relative decrease fell below the phase's tolerance.
    fact : _graph_core factorisation or None
        The factorised normal equations at ``lin``'s state when the last step was taken without relinearising;
        None otherwise.
    """

    state: Any
    lin: Any
    cost: float
    iterations: int
    converged: bool
    fact: Any = None


@dataclasses.dataclass(frozen=True)
class _GatedSolve:
    """The whole solve: its last phase, the sightings the outlier gate rejected, the iterations of each side."""

    result: SolveResult
    rejected: np.ndarray | None
    n_rejected: int
    iterations_before_gate: int
    iterations_after_gate: int


@dataclasses.dataclass(frozen=True)
class _Checks:
    """What :func:`estimate_graph` found before the solve (weak handovers, a cut timeline)."""

    warnings: tuple[str, ...] = ()
    solved_as: tuple[list[int], str] | None = None
    pinned: np.ndarray | None = None    # [T, 2] frames each hand fixes the rotation in (None: recompute)
    t_begin: float | None = None


# ----------------------------------------------------------------------------------------------------------------
# Gauss-Newton
# ----------------------------------------------------------------------------------------------------------------
#: a stretch the motion prior alone carries is solved until Gauss-Newton predicts a decrease below this fraction of
#: the global convergence threshold (``rel_tol`` times the cost): it then no longer holds the global solve back
STRETCH_TOL = 0.01


def _step_entry(cost: float, scale: float, predicted: float, dxi: np.ndarray, newton: int | None = None) -> dict:
    """One log entry of a step: the cost reached, the step's scale, the decrease predicted for it, its largest
    rotation and translation of a pose and the (local) frame of the largest rotation (where the solve still moves);
    where there are stretches the motion prior alone carries, the Newton steps taken on them after this step."""
    rot = np.abs(dxi[:, :3]).max(axis=1) if dxi.size else np.zeros(1)
    out = {"cost": float(cost), "step_scale": scale, "predicted_decrease": predicted,
           "max_rot": float(rot.max(initial=0)), "max_trans": float(np.abs(dxi[:, 3:]).max(initial=0)),
           "max_rot_frame": int(np.argmax(rot))}
    if newton is not None:
        out["stretch_newton_steps"] = int(newton)
    return out


class _Stretches:
    """The stretches the motion prior alone carries (:mod:`._graph_stretch`) in one Gauss-Newton phase: once
    :meth:`activate` has switched it on, ``relax`` solves each alone by Newton's method until the decrease
    Gauss-Newton predicts for it is below :data:`STRETCH_TOL` times the phase's threshold; before that, and
    without such stretches, it returns the state as it is."""

    def __init__(self, prob, rejected, solver: SolverParams, rel_tol: float) -> None:
        self.prob, self.rejected, self.rel_tol = prob, rejected, rel_tol
        self.stretches = weak_stretches(prob, solver.stretch_newton)
        self.active = False     # switched on once Gauss-Newton is near the solution (:meth:`activate`)

    def activate(self, predicted: float, cost: float, threshold: float) -> None:
        """Switch the pass on (for the rest of the phase) once the decrease Gauss-Newton predicts is below
        ``threshold`` times the cost: far from the solution (the diode sets still off) a stretch solved alone can
        be carried into another minimum; near it Gauss-Newton's slow tail is what remains."""
        self.active = self.active or (bool(self.stretches) and 0 <= predicted < threshold * max(cost, 1e-300))

    def relax(self, st, cost: float):
        """``(state, Newton steps, decrease of the cost)``."""
        if not self.active:
            return st, 0, 0.0
        return relax_stretches(self.prob, st, self.rejected, self.stretches,
                               STRETCH_TOL * self.rel_tol * max(cost, 1e-300))


def _halved(prob, st, rejected, dxi, dy, cost: float, scale: float, floor: float | None, halvings: int = 7,
            ps=None):
    """Halve the step on the cost alone (cheaper than a linearisation) until it does not raise ``cost``: the
    candidate state, its cost and scale. ``floor``: stop below this scale instead of after ``halvings``. With
    ``ps`` (:class:`_Stretches`) each candidate's stretches are solved first."""

    def candidate(scale):
        c = core.apply_step(prob, st, dxi, dy, scale)
        return ps.relax(c, cost)[0] if ps is not None and ps.stretches else c

    cand = candidate(scale)
    c_try = core.total_cost(prob, cand, rejected)[0]
    n = 0
    while not c_try <= cost and (scale > floor if floor is not None else n < halvings):
        scale *= 0.5
        n += 1
        cand = candidate(scale)
        c_try = core.total_cost(prob, cand, rejected)[0]
    return cand, c_try, scale


#: A full step's small achieved decrease ends the solve only when it is at least this share of the decrease the
#: Gauss-Newton model predicted for it (:func:`_gauss_newton`).
MODEL_AGREEMENT = 0.25


def step_converged(achieved: float, predicted: float, cost: float, scale: float, rel_tol: float) -> bool:
    """Whether an accepted step's decrease ends the solve: below ``rel_tol`` times the cost, from a full step
    (``scale`` 1) that achieved at least :data:`MODEL_AGREEMENT` of the decrease the model ``predicted``. A cut
    step, or a full one far short of its model, achieves little because the model was off along it, not because
    the minimum is near; the next step's predicted decrease decides then."""
    rel = achieved / max(cost, 1e-300)
    return bool(0 <= rel < rel_tol and scale == 1.0 and achieved >= MODEL_AGREEMENT * predicted)


def _gauss_newton(prob, st, rejected, solver: SolverParams, log, rel_tol, max_iterations=None,
                  defer_last=False) -> SolveResult:
    """Gauss-Newton with step halving until the relative decrease of the cost is below ``rel_tol``.

    Convergence is declared when either the decrease the Gauss-Newton model predicts for the next step
    (``-g.delta / 2``, exact for the quadratic model) or the decrease an accepted full step achieved is below
    ``rel_tol`` times the cost, the latter only when that step achieved at least :data:`MODEL_AGREEMENT` of its
    predicted decrease (a halved step, or a full one far short of its model, that achieves little says the model
    was off, not that the minimum is near). In the first case that last step is taken without a new linearisation and the
    returned ``lin`` and ``fact`` (the factorised normal equations, reused for the covariances) are those of
    the state just before it; otherwise ``fact`` is None. With ``defer_last`` the last allowed iteration's step
    is accepted on the cost alone and not linearised (``lin`` is None): the caller changes the graph there (the
    outlier gate) and linearises the changed graph itself.
    """
    cols = prob.fg_columns()
    ps = _Stretches(prob, rejected, solver, rel_tol)
    lin = core.linearize(prob, st, rejected, cols)
    cost = lin.cost
    iters = 0
    fact = None
    n_max = int(solver.max_iterations if max_iterations is None else max_iterations)
    for it in range(n_max):
        dxi, dy, fact = core.solve_step(prob, lin, keep=False)
        predicted = -0.5 * (float(np.sum(lin.gf * dxi)) + float(lin.gy @ dy))
        ps.activate(predicted, cost, solver.gate_tol)
        if 0 <= predicted < rel_tol * max(cost, 1e-300):
            # converged: take this last (tiny) step without a new linearisation when it does not raise the
            # cost (in the flat directions a negligible decrease can still move the poses by ~1e-8)
            cand = ps.relax(core.apply_step(prob, st, dxi, dy, 1.0), cost)[0]
            c_new = core.total_cost(prob, cand, rejected)[0]
            if c_new <= cost:
                st, cost = cand, c_new
            log.append({"cost": float(cost), "predicted_decrease": predicted, "converged": True})
            return SolveResult(st, lin, cost, iters, True, fact)
        if defer_last and it == n_max - 1:
            cand, c_try, scale = _halved(prob, st, rejected, dxi, dy, cost, 1.0, floor=0.01, ps=ps)
            log.append({**_step_entry(c_try, scale, predicted, dxi), "linearised": False})
            converged = False
            if c_try <= cost:
                converged = step_converged(cost - c_try, predicted, cost, scale, rel_tol)
                st, cost = cand, c_try
            return SolveResult(st, None, cost, iters + 1, converged, None)
        scale = 1.0
        cand = core.apply_step(prob, st, dxi, dy, scale)
        cand, n_newton, _ = ps.relax(cand, cost)
        # the old linearisation and factorisation are freed while the candidate's is built (the largest arrays
        # of the solve); a step that raises the cost after halving, which is rare, linearises the old state again
        fact = None
        del lin
        lin_c = core.linearize(prob, cand, rejected, cols)
        if not (lin_c.cost <= cost or not np.isfinite(cost)):
            del lin_c
            cand, _, scale = _halved(prob, st, rejected, dxi, dy, cost, 0.5, floor=None, halvings=6, ps=ps)
            lin_c = core.linearize(prob, cand, rejected, cols)
        iters += 1
        dec = cost - lin_c.cost
        log.append(_step_entry(lin_c.cost, scale, predicted, dxi, n_newton if ps.active else None))
        if lin_c.cost <= cost:
            st, lin = cand, lin_c
        else:
            del lin_c
            lin = core.linearize(prob, st, rejected, cols)
        small = max(np.abs(dxi).max(initial=0), np.abs(dy).max(initial=0)) * scale < 1e-10
        done = step_converged(dec, predicted, cost, scale, rel_tol)
        cost = lin.cost
        if done or (dec < 0 and scale < 0.01) or small:
            return SolveResult(st, lin, cost, iters, True, None)
    return SolveResult(st, lin, cost, iters, False, fact)


def _outlier_gate(prob, st, gate: float) -> np.ndarray:
    """``[S]`` bool: sightings farther than ``gate`` sigmas from their prediction *and* more than three times
    the median distance of their hand's sightings in the same frame.

    The second condition keeps the gate local: an outlier is a sighting that disagrees with its neighbours,
    whereas a frame whose every sighting is far off is a pose not yet converged (for instance in a stretch the
    motion prior carries), whose sightings are needed. A hand with fewer than three sightings in a frame is
    never gated (nothing to compare with).
    """
    e = core.sighting_errors(prob, st)
    u = np.linalg.norm(e, axis=1) / prob.sighting_sigma()
    F = prob.fg_i.shape[0]
    U = np.full((F, 8), np.nan)
    U[prob.s_fg, prob.s_slot] = u
    med = robust_center(U, axis=1)
    n = np.isfinite(U).sum(axis=1)
    med = np.where(n >= 3, med, np.inf)
    return (u > gate) & (u > 3.0 * med[prob.s_fg])


def _solve(prob, st, params: GraphParams, log: list) -> _GatedSolve:
    """The solve with its outlier gate: a loose first convergence (``gate_tol``, or ``gate_after`` iterations),
    the gate, convergence to ``rel_tol`` without the rejected sightings, then the gate once more at the solution."""
    sp, gate = params.solver, params.noise.outlier_gate
    if gate is None:
        r = _gauss_newton(prob, st, None, sp, log, sp.rel_tol)
        return _GatedSolve(r, None, 0, r.iterations, 0)
    tol1 = max(sp.rel_tol, sp.gate_tol)
    return _regate_at_solution(prob, _gate_and_continue(prob, st, params, log, tol1), gate, sp, log)


def _gate_and_continue(prob, st0, params: GraphParams, log: list, tol1: float) -> _GatedSolve:
    """The first phase (to ``tol1``, or ``gate_after`` iterations), then the gate's outliers rejected at its state
    and convergence to ``rel_tol`` without them."""
    sp, gate = params.solver, float(params.noise.outlier_gate or 0.0)
    r1 = _gauss_newton(prob, st0, None, sp, log, tol1, sp.gate_after, defer_last=True)
    early = r1.iterations >= int(sp.gate_after) and not r1.converged
    rej = _outlier_gate(prob, r1.state, gate)
    n_rej = int(rej.sum())
    rejected = rej if n_rej else None
    if n_rej:
        log.append({"phase": "outlier gate", "rejected": n_rej})
    if not (n_rej or tol1 > sp.rel_tol or not r1.converged or r1.lin is None):
        return _GatedSolve(r1, rejected, n_rej, r1.iterations, 0)
    state1, it1 = r1.state, r1.iterations
    del r1   # its linearisation and factorisation, the solve's largest arrays, are not kept through the next phase
    try:
        r2 = _gauss_newton(prob, state1, rejected, sp, log, sp.rel_tol)
    except EstimationError:
        if not early:
            raise
        # the gate came before the first phase had converged and left part of the graph without sightings:
        # converge fully without it first (the slower, safe order), then gate again
        log.append({"phase": "outlier gate undone: the graph became singular; gating after convergence"})
        r1b = _gauss_newton(prob, st0, None, sp, log, tol1)
        rej = _outlier_gate(prob, r1b.state, gate)
        n_rej = int(rej.sum())
        rejected = rej if n_rej else None
        log.append({"phase": "outlier gate", "rejected": n_rej})
        r2 = _gauss_newton(prob, r1b.state, rejected, sp, log, sp.rel_tol)
        return _GatedSolve(r2, rejected, n_rej, it1 + r1b.iterations, r2.iterations)
    return _GatedSolve(r2, rejected, n_rej, it1, r2.iterations)


def _regate_at_solution(prob, s: _GatedSolve, gate: float, sp: SolverParams, log: list) -> _GatedSolve:
    """The gate once more at the solution: a sighting rejected while its frame was still off, and now within the
    gate, is put back (and a new outlier taken out); the solve continues once if anything changed."""
    rej2 = _outlier_gate(prob, s.result.state, gate)
    old = s.rejected if s.rejected is not None else np.zeros_like(rej2)
    if (s.rejected is None and not rej2.any()) or not np.any(old != rej2):
        return s
    log.append({"phase": "outlier gate at the solution", "restored": int(np.sum(old & ~rej2)),
                "rejected": int(np.sum(rej2 & ~old))})
    new = rej2 if rej2.any() else None
    try:
        out = _gauss_newton(prob, s.result.state, new, sp, log, sp.rel_tol)
    except EstimationError:
        # the new set would leave part of the graph without sightings: keep the solution as it is
        log.append({"phase": "outlier gate at the solution not applied: the graph became singular"})
        return s
    return _GatedSolve(out, new, int(rej2.sum()), s.iterations_before_gate, s.iterations_after_gate + out.iterations)


# ----------------------------------------------------------------------------------------------------------------
# the estimator
# ----------------------------------------------------------------------------------------------------------------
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
        covariances (final pose always; every frame with ``params.solver.frame_covariances``), grasps' diode sets
        and contact points with covariances, and the solver report (``solver.extra``: :class:`GraphExtra`). With
        ``on_weak_handover="longest"`` the model covers only the run of grasps it kept
        (``solver.extra["timeline_grasps"]`` gives their timeline indices). Warnings (:class:`GraphWarning`, also
        in ``solver.extra["warnings"]``): weak handovers within ``max_handover_gap``, stretches the motion prior
        alone carries, a solve stopped short, sightings noisier than ``sigma``.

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
    offsets, filled = validate_inputs(rec, timeline, offsets, filled, estimator="estimate_graph", needs="the graph")
    require_chain(rec, timeline)
    decision = weak_handover_policy(rec, timeline, params, filled)
    for w in decision.warnings:
        warnings.warn(w, GraphWarning, stacklevel=2)
    timeline = decision.timeline
    checks = _Checks(decision.warnings, decision.solved_as, decision.pinned, t_begin)
    # Solve in a world shifted so that the object frame's origin sits at the object (MotionParams.origin) rather
    # than wherever the mocap system put its origin: the motion prior is on body twists, whose translational part
    # depends on that origin through the lever arm (omega x r). The result is then the same whatever the world
    # origin (tested), and is mapped back exactly below.
    if not params.solver.centre:
        with single_blas_thread():
            return _estimate_graph(rec, timeline, offsets, params, filled, initial, checks)
    w0 = _centre(rec, timeline)
    shifted = _shift(rec, w0)
    if initial is not None:
        initial = shift_model(initial, -w0)
    guess = None
    if params.motion.origin == "smoothest":
        t_ig = time.perf_counter()
        with single_blas_thread():
            T0, shapes0 = _checked_guess(shifted, timeline, params, filled, initial)
        g0 = timeline.grasps[0]
        c = prior_origin(T0, rec.t[g0.start:g0.start + T0.shape[0]], params.motion.accel_psd)
        # the guess is re-expressed, not recomputed, in the world moved by a further -c: the solve starts where it
        # would have with the diodes' origin (the guess's own outlier tests stay at the diodes' centroid)
        guess = (*_shift_guess(T0, shapes0, c), time.perf_counter() - t_ig)
        del T0, shapes0   # not kept through the solve
        w0 = w0 + c
        shifted, initial = _shift(rec, w0), None   # the guess replaces the warm-start model
    with single_blas_thread():   # the solve's own worker threads do the parallel work (._blas)
        model = _estimate_graph(shifted, timeline, offsets, params, filled, initial, checks, guess)
    return shift_model(model, w0)


#: Metres: the farthest the prior's origin may lie from the rigid diodes' centroid (a point of a hand-held
#: object is within reach of the hands' diodes; a longer solution means the motion hardly turns).
MAX_ORIGIN_SHIFT = 0.3
#: The least decrease of the prior's cost (``0.5 |r|²``, whitened) for which the origin moves: half the 95 % point
#: of a chi-square with 3 degrees of freedom, which fitting three unknowns to pure noise stays below in 19 cases of 20.
MIN_ORIGIN_GAIN = 3.9


def prior_origin(T: np.ndarray, t: np.ndarray, accel_psd) -> np.ndarray:
    """The point ``[3]`` (object frame of ``T``) about which the constant-velocity prior finds ``T`` smoothest.

    Moving the object frame's origin to ``c`` (every pose ``T_k Tr(c)``) maps each body twist by
    ``Ad(Tr(-c))``: the rotation stays, the translation gains ``omega x c``. The prior's residuals
    (:func:`.factors.constant_velocity`) are therefore linear in ``c``, and their smallest sum of squares is a
    least-squares problem in three unknowns, set up here by differences (exact for a linear map). A move that
    lowers the prior's cost by less than ``MIN_ORIGIN_GAIN`` is not made; where the motion hardly turns, ``c`` is
    poorly determined, and it is shortened to ``MAX_ORIGIN_SHIFT``.

    Parameters
    ----------
    T : (N, 4, 4) array
        A trajectory ``world_T_object`` (at least three poses; fewer give zero).
    t : (N,) array
        Its times [s].
    accel_psd : (2,) floats
        ``MotionParams.accel_psd``.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape[0] < 3:
        return np.zeros(3)
    dt = np.diff(np.asarray(t, dtype=np.float64))
    q = np.repeat(np.asarray(accel_psd, dtype=np.float64), 3)
    chunk = core.MOTION_CHUNK   # factors per call, as the solve's own linearisation of the prior

    def residuals(c):
        X = np.eye(4)
        X[:3, 3] = c
        TX = T @ X
        return np.concatenate([fx.constant_velocity(TX[lo:lo + chunk + 2], dt[lo:lo + chunk + 1], q,
                                                    jacobians=False).r.ravel()
                               for lo in range(0, T.shape[0] - 2, chunk)])

    r0 = residuals(np.zeros(3))
    step = 0.1
    M = np.stack([(residuals(step * e) - r0) / step for e in np.eye(3)], axis=1)
    c = np.linalg.lstsq(M, -r0, rcond=None)[0]
    if 0.5 * (r0 @ r0 - np.sum((r0 + M @ c) ** 2)) < MIN_ORIGIN_GAIN:
        return np.zeros(3)
    n = float(np.linalg.norm(c))
    return c * (MAX_ORIGIN_SHIFT / n) if n > MAX_ORIGIN_SHIFT else c


def _shift(rec: Recording, w: np.ndarray) -> Recording:
    """``rec`` in a world moved by ``-w``."""
    out = rec.with_diodes(np.asarray(rec.diodes) - w)
    if rec.object_markers is not None:
        out = dataclasses.replace(out, object_markers=np.asarray(rec.object_markers) - w)
    return out


def _shift_guess(T: np.ndarray, shapes: list, c: np.ndarray):
    """An initial guess (``T[0] = I``) in a world moved by ``-c``: ``Tr(-c) T Tr(c)``, object-frame points ``- c``."""
    X, Xinv = np.eye(4), np.eye(4)
    X[:3, 3], Xinv[:3, 3] = c, -c
    return Xinv[None] @ T @ X[None], [np.asarray(s) - c for s in shapes]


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


def _not_positive_definite(cov: np.ndarray) -> np.ndarray:
    """Indices of the ``[n, 6, 6]`` covariances that are not finite or not positive definite."""
    ok = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1)
    ok[ok] = np.linalg.eigvalsh(0.5 * (cov[ok] + np.swapaxes(cov[ok], 1, 2)))[:, 0] > 0
    return np.flatnonzero(~ok)


def _check_frame_covariances(rec: Recording, t: np.ndarray, cov: np.ndarray, warn_list: list[str]) -> None:
    """Warn where a frame's covariance (the gauge frame 0 aside) is not finite or not positive definite."""
    bad = _not_positive_definite(cov[1:])
    if bad.size:
        _warn(f"{rec.meta.get('source', '')}: the covariances of {bad.size} of {len(cov) - 1} frames came out not "
              f"positive definite (numerically; the first at t = {t[1 + bad[0]]:.3f} s): do not use them", warn_list)


def _warn(w: str, out: list[str]) -> None:
    out.append(w)
    warnings.warn(w, GraphWarning, stacklevel=3)


def _covariances(rec: Recording, timeline: Timeline, prob, res, solve, params: GraphParams, filled,
                 warn_list: list[str]):
    """``(frame covariances [N, 6, 6], diode sets' covariances, error model or None)`` of the solved graph:
    the white errors' inverse information, or, with ``covariance="correlated"``, the sandwich under the errors
    estimated from the recording (the final pose, the diode sets and, with ``frame_covariances``, every frame)."""
    correlated = params.noise.covariance == "correlated"
    every_frame = params.solver.frame_covariances
    cov, sigs, fact = covariances(prob, res, len(timeline.grasps), every_frame and not correlated)
    error_model = None
    if correlated:
        white = cov[-1].copy()
        # every frame's: the sandwich at separators a fraction of the errors' time constants apart, the frames
        # between them interpolated from their own inverse information (frames_under_errors)
        pc, fc = with_frame_separators(prob, res.lin, fact) if every_frame else (prob, fact)
        # the diode sets' covariances too, under the same errors (the contacts' and the GOBBs' come from them)
        groups = marginal_groups(pc, fc, len(timeline.grasps))
        groups = groups if params.noise.correlated_diodes else groups[:1]
        n_set = len(groups)
        seps = separator_groups(fc) if every_frame else []
        corr, error_model = correlated_covariances(rec, timeline, pc, res, fc, solve.rejected, params, filled,
                                                   groups + seps)
        if every_frame:
            own = core.interior_frame_covariances(pc, fc, fc.plan.nS, res.lin)
            cov = frames_under_errors(own, fc.plan.sep_frames, corr[n_set:], pc.t)
            del pc, fc, own   # the second factorisation is not kept
        cov[-1] = corr[0]
        if params.noise.correlated_diodes:
            sigs = corr[:n_set]
        error_model["white_final_covariance"] = white.tolist()
    if every_frame:
        _check_frame_covariances(rec, prob.t, cov, warn_list)
    return cov, sigs, error_model


def _estimate_graph(rec: Recording, timeline: Timeline, offsets, params: GraphParams, filled, initial,
                    checks: _Checks = _Checks(), guess=None) -> ObjectModel:
    """The solve in ``rec``'s world: set up, solve with the gate, covariances, grasps, report."""
    # the wall time counts from estimate_graph's start (the weak-handover checks come before this)
    t_ig = time.perf_counter()
    t_start = checks.t_begin if checks.t_begin is not None else t_ig
    timings = {"checks": t_ig - t_start}
    prob, st = _setup(rec, timeline, params, filled, initial, timings, guess)
    pinned = checks.pinned.any(axis=1) if checks.pinned is not None else None
    warn_list: list[str] = []
    for w in bridge_warnings(rec, prob, params) + row_warnings(rec, timeline, prob, params, filled, pinned):
        _warn(w, warn_list)
    warn_list = list(checks.warnings) + warn_list
    t2 = time.perf_counter()
    log: list[dict] = []
    initial_cost = core.total_cost(prob, st, None)[0]
    solve = _solve(prob, st, params, log)
    timings["solve"] = time.perf_counter() - t2
    res = solve.result
    if not res.converged:
        last = [e for e in log if "cost" in e]
        _warn(f"{source_of(rec)}: the Gauss-Newton solve stopped after "
              f"{solve.iterations_before_gate + solve.iterations_after_gate} iterations without converging (relative "
              f"decrease still above rel_tol={params.solver.rel_tol:g}; last step scale "
              f"{last[-1].get('step_scale', 1.0):g}): the model is not a minimum of the graph's cost; look for the weak "
              "handovers or bridged stretches named above, or raise GraphParams.solver.max_iterations", warn_list)
    t3 = time.perf_counter()
    cov, sigs, error_model = _covariances(rec, timeline, prob, res, solve, params, filled, warn_list)
    grasps, contact_model = grasp_models(rec, timeline, prob, res.state, sigs, offsets, params, filled)
    timings["covariance"] = time.perf_counter() - t3
    e = core.sighting_errors(prob, res.state)
    s_hat = sigma_hat(prob, e, solve.rejected)
    if s_hat > SIGMA_WARN_RATIO * params.noise.sigma:
        _warn(noise_message(rec, prob, e, s_hat, params, solve.n_rejected), warn_list)
    for msg in marker_rigidity_problems(rec, params, res.state.T, prob.f0, s_hat):
        _warn(msg, warn_list)
    notes = [checks.solved_as[1]] if checks.solved_as is not None else []
    kept = list(checks.solved_as[0]) if checks.solved_as is not None else list(range(len(timeline.grasps)))
    extra = report_extra(prob, res, solve, e, s_hat, log, timings, warn_list, notes, kept)
    meta = {
        "estimator": "graph",
        "object_frame": "world frame at the first held frame",
        "covariance_convention": "Pose3 tangent (rotation, translation), body frame; diode/contact covariances in the object frame",
        "params": dataclasses.asdict(params),
        "contacts": contact_model,
    }
    if error_model is not None:
        meta["error_model"] = error_model
    frames = np.arange(prob.f0, prob.f0 + prob.N)
    return ObjectModel(
        method="graph", frames=frames, t=rec.t[frames], world_T_object=res.state.T, covariance=cov,
        grasps=tuple(grasps),
        solver=SolverReport(iterations=solve.iterations_before_gate + solve.iterations_after_gate,
                            final_error=float(res.cost), seconds=time.perf_counter() - t_start,
                            converged=bool(res.converged), initial_error=float(initial_cost), extra=extra),
        meta=meta)


def _checked_guess(rec: Recording, timeline: Timeline, params: GraphParams, filled, initial):
    """The initial guess (:func:`initial_guess`), after the check that every grasp has three rigid diodes seen
    often enough (so that a grasp without them is named, not failed on inside the guess)."""
    check_diode_counts(rec, timeline, params, diode_counts(rec, timeline, filled))
    return initial_guess(rec, timeline, params, filled=filled, initial=initial)


def _setup(rec: Recording, timeline: Timeline, params: GraphParams, filled, initial, timings: dict, guess=None):
    """``(problem, initial state)``: the initial guess (:func:`initial_guess`, or ``guess = (T, shapes, seconds)``
    computed before, its time counted as the guess's) and the problem's layout."""
    t_ig = time.perf_counter()
    if guess is None:
        T0, shapes0 = _checked_guess(rec, timeline, params, filled, initial)
        timings["initial_guess"] = time.perf_counter() - t_ig
    else:
        T0, shapes0, timings["initial_guess"] = guess
        timings["checks"] -= timings["initial_guess"]
    t1 = time.perf_counter()
    prob, _ = build_problem(rec, timeline, params, filled=filled, init_shapes=shapes0)
    P0 = np.array([shapes0[g][d] for g, d in zip(prob.var_g, prob.var_d)]).reshape(-1, 3)
    bad = ~np.all(np.isfinite(P0), axis=1)
    if bad.any():
        # a diode seen often enough but never in a frame with a fitted pose: start it at its grasp's centroid
        P0[bad] = prob.centroid[prob.var_g[bad]]
    st = core.State(T=T0, P=P0, K=np.zeros(prob.n_knot))
    timings["build"] = time.perf_counter() - t1
    return prob, st
