"""The Cramér–Rao bound (CRB) of the final object pose under the simulator's true error model.

What the ``bound`` campaign measures the estimators against: the smallest covariance any unbiased estimator of the
final pose can have, given the sightings a simulated recording actually holds and the errors the simulator
actually made them with (:mod:`drivers.sim.noise`, :mod:`drivers.sim.scenario`).

The error quantity
------------------
Exactly that of :func:`dualgrasp_fg.evaluate.evaluate`: the object frame is the world frame at the model's first
held frame ``t0`` (the gauge: the pose there is the identity, no unknown), the final pose is
``world_T_object(tN)`` at the model's last held frame, and its error is ``e = Log(T_est^-1 T_true)`` in GTSAM's
Pose3 tangent order (rotation, then translation), in the pose's own frame. Each pose is parameterised as
``T = T_true Exp(xi)``; the bound is the ``6 x 6`` covariance of ``xi`` at ``tN``.

The model (linearised at the true trajectory)
---------------------------------------------
A sighting of rigid diode ``j`` of the hand holding grasp ``k`` (its eight rigid diodes; the wrist diode, which the
estimators do not use, is left out) at frame ``t`` of the span ``[t0, tN]``, inside the grasp's true hold (from the first finger's touch-down
to the last one's lift-off, where the simulator keeps the hand fixed to the object but for the wobble), is::

    z = T_t (c_k + Rot(theta_k(t) u_k) (d_kj - c_k)) + b_j(t) + w

- deterministic unknowns (no prior: the true motion is not random): the pose ``T_t`` of every frame of the span
  but ``t0``, and each grasp's diode set ``d_kj`` (object frame, at the grasp's first A5 frame where the wobble is
  zero — the simulator's ``TrueGrasp.diodes_object``);
- ``w``: white noise, ``diode_sigma`` per axis, independent between sightings;
- ``b_j``: the diode track's slowly varying error, per axis a first-order Gauss–Markov process over the whole
  recording (stationary standard deviation ``diode_bias_sigma``, ``phi = exp(-dt / diode_bias_tau)`` per frame,
  ``phi^n`` across ``n`` frames without a sighting): it runs on through gaps and from one grasp of a hand to its
  next;
- ``theta_k``: the hand's wobble, a rotation about the grasp's squeeze axis ``u_k`` through its centre ``c_k``
  (:func:`drivers.sim.scenario.drift_angle`): a cubic spline (not-a-knot) through knots every ``dk`` s whose values
  are an Ornstein–Uhlenbeck chain started at zero at the grasp's first A5 frame (forwards and backwards). The
  nuisance states are that spline's B-spline coefficients (:func:`_grasp_knots`: the same spline, four states per
  frame), their prior the knots' OU steps, so the angle at every frame is exactly the simulator's. The axis, centre
  and knot times are taken as known (the bound of an estimator told them: a lower bound still, any estimator
  that is not told them can only do worse).

Markers on the object (``Recording.object_markers``, where the recording has them; :func:`_marker_part`): marker
``j``'s sighting at any frame of the span is ``z = T_t m_j + b_j(t) + w``, its place ``m_j`` (object frame) one more
deterministic unknown, ``b_j`` its own AR(1) track with the diodes' figures (the simulator sees them through the
diodes' capture model), no wobble. Without markers the bound is what it was, bit for bit.

Sightings are the recording's own (only those that exist); the simulator's outliers are left out (a sighting more
than :data:`OUTLIER_SIGMAS` times ``sqrt(diode_sigma^2 + diode_bias_sigma^2)`` from its true position: outliers are
20–60 mm off, the noise below 1 mm).

The bound
---------
The Fisher information of the deterministic unknowns with the Gaussian nuisances (``b``, ``x``) integrated out
equals that of the augmented linear system — the nuisances as states, their priors as factors — after eliminating
them (a Schur complement), so its inverse's final-pose block is the final-pose block of the augmented information's
inverse. :func:`crb_sparse` builds that information sparse (``A^T A`` of the whitened rows: one sighting row per
axis, one AR(1) row per bias state, one OU row per knot step) and solves it for the final pose's six columns by a
sparse LU in time order (:func:`_time_order`: the factor grows linearly with the recording); :func:`crb_dense`
builds ``(J^T Sigma^-1 J)^-1`` with ``Sigma`` explicit (white + per-track AR(1) Toeplitz blocks + ``G P G^T`` of
the wobble) for small problems, the test's reference. A weak prior (:data:`POSE_PRIOR`, 1000 m and rad) on every
pose keeps frames with fewer than three diodes seen regular; it
adds at most ``N / POSE_PRIOR^2`` of information in any direction over ``N`` frames, below 1e-6 of the bound's
own (a prior of 1 m and 1 rad, summed over the thousands of frames of a span, would lower the bound by some 15 % in
the directions the slow errors and the wobble leave weakly observed).

Estimators that model part of the errors
----------------------------------------
:func:`estimator_covariance` gives the final pose's covariance, under the true errors, of the generalised least
squares of another error model of the same sightings (:func:`error_model_variant`: the slow error or the wobble
left out, counted as white or as nothing): what an estimator gives up by not modelling them (the graph weighs its
sightings as white and independent). With the true model it is the bound.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..errors import DualgraspError
from ..geometry import hat, inverse_pose, so3_exp, so3_log
from ..layout import NAIL, RIGID_ROLES

__all__ = ["BoundProblem", "BoundError", "FinalPoseBound", "ContactBound", "contact_bound",
           "crb_sparse", "crb_dense", "dense_system", "bound_problem",
           "final_pose_bound", "centroid_map", "bound_trial", "error_model_variant", "estimator_covariance",
           "wobble_axis", "wobble_angle", "wobble_lever", "told_error_model", "true_pivots", "OUTLIER_SIGMAS", "POSE_PRIOR", "N_DIODE_TRACKS"]

#: a sighting this many noise standard deviations from its true position is one of the simulator's outliers
OUTLIER_SIGMAS = 10.0
#: m and rad: the weak prior on every pose (see the module docstring)
POSE_PRIOR = 1e3


class BoundError(DualgraspError):
    """A recording the bound cannot be computed for (no simulator truth, too few sightings of the final frame)."""


@dataclasses.dataclass(frozen=True)
class BoundProblem:
    """The linearised sightings and nuisance priors of one span (SI units; ``S`` sightings, ``K`` knots).

    Attributes
    ----------
    n_pose : int
        Poses that are unknowns (the span's frames but the gauge frame ``t0``); ``final`` is the last one's index.
    pose : (S,) int
        Each sighting's pose index, ``-1`` at the gauge frame.
    j_pose : (S, 3, 6) array
        d(sighting)/d(xi) of its frame's pose (rotation, translation; ``T = T_true Exp(xi)``).
    shape, j_shape : (S,) int, (S, 3, 3) array
        The diode-set point each sighting sees (``n_shape`` of them) and d(sighting)/d(point).
    track, tick : (S,) int
        The diode track (its slow error's process) and the absolute frame number (its AR(1) steps).
    j_wobble : (S, 3) array
        d(sighting)/d(wobble angle) of the sighting's grasp.
    basis : (S, K) sparse
        The wobble angle at each sighting's frame from the wobble states (B-spline coefficients, see
        :func:`_grasp_knots`).
    knot_prior : (K, K) sparse
        The wobble states' prior as whitened rows: ``knot_prior @ c ~ N(0, I)`` (the knots' OU steps).
    white, slow, phi : float
        The white noise and the slow error's stationary std per axis [m], its AR(1) coefficient per frame.
    pose_prior : float
        Std of the weak prior on every pose (m, rad).
    sigma_white, sigma_slow : (S,) array or None
        Per sighting, its own white and slow std per axis [m] (None: ``white`` / ``slow`` for every sighting):
        for tracks whose errors differ from the diodes' (the object markers of a what-if bound, see
        :func:`bound_problem`). One track keeps one ``sigma_slow``; a sighting with ``sigma_slow == 0`` has no
        slow error (no bias state).
    slots : (n_shape,) int array or None
        The diode-set point each ``shape`` index is: ``8 k + role`` for role ``role`` (:data:`~dualgrasp_fg.layout.
        RIGID_ROLES`) of the simulator's grasp ``k``, object marker ``j`` after every grasp's (``8 n_grasps + j``).
    """

    n_pose: int
    final: int
    pose: np.ndarray
    j_pose: np.ndarray
    n_shape: int
    shape: np.ndarray
    j_shape: np.ndarray
    track: np.ndarray
    tick: np.ndarray
    j_wobble: np.ndarray
    basis: sp.csr_matrix
    knot_prior: sp.csr_matrix
    white: float
    slow: float
    phi: float
    pose_prior: float = POSE_PRIOR
    sigma_white: np.ndarray | None = None
    sigma_slow: np.ndarray | None = None
    slots: np.ndarray | None = None

    @property
    def n_sightings(self) -> int:
        return int(self.pose.size)

    def white_std(self) -> np.ndarray:
        """``(S,)``: each sighting's white std per axis [m]."""
        return np.full(self.n_sightings, self.white) if self.sigma_white is None else np.asarray(self.sigma_white)

    def slow_std(self) -> np.ndarray:
        """``(S,)``: each sighting's slow (AR(1)) stationary std per axis [m]."""
        return np.full(self.n_sightings, self.slow) if self.sigma_slow is None else np.asarray(self.sigma_slow)

    @property
    def n_knots(self) -> int:
        return int(self.basis.shape[1])


# -- the bound from a problem --------------------------------------------------------------------------------
def _biased(prob: BoundProblem) -> np.ndarray:
    """The sightings with a slow error (each has three bias states, in this order)."""
    return np.flatnonzero(prob.slow_std() > 0)


def _bias_chain(prob: BoundProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sighting with a slow error (:func:`_biased`, positions in that list): the previous one of its track
    (``-1``: the first), the AR(1) coefficient across the gap, and the std of the step (its ``slow`` for a first
    sighting: the stationary prior)."""
    b = _biased(prob)
    track, tick = prob.track[b], prob.tick[b]
    order = np.lexsort((tick, track))
    prev = np.full(b.size, -1)
    same = track[order[1:]] == track[order[:-1]]
    prev[order[1:][same]] = order[:-1][same]
    gap = np.where(prev >= 0, tick - tick[np.maximum(prev, 0)], 0)
    if np.any((prev >= 0) & (gap <= 0)):
        raise BoundError("two sightings of one diode track in the same frame")
    a = np.where(prev >= 0, prob.phi ** gap.astype(float), 0.0)
    step = prob.slow_std()[b] * np.sqrt(np.maximum(1.0 - a * a, 1e-300))
    return prev, a, step


def _information(prob: BoundProblem) -> tuple[sp.csc_matrix, np.ndarray]:
    """The augmented information ``A^T A`` (unknowns: poses, diode points, bias states, knots) and the columns of
    the final pose."""
    A, cols = _augmented_rows(prob)
    return (A.T @ A).tocsc(), cols


def _augmented_rows(prob: BoundProblem) -> tuple[sp.csr_matrix, np.ndarray]:
    """The augmented system's whitened rows ``A`` (the ``3 S`` sighting rows first, one per axis, then the AR(1),
    knot and pose-prior rows) and the columns of the final pose."""
    S, K = prob.n_sightings, prob.n_knots
    o_shape = 6 * prob.n_pose
    o_bias = o_shape + 3 * prob.n_shape
    b = _biased(prob)
    o_knot = o_bias + 3 * b.size
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []

    def add(r, c, v) -> None:
        rows.append(np.ravel(r))
        cols.append(np.ravel(c))
        vals.append(np.ravel(v))

    r_s = 3 * np.arange(S)[:, None] + np.arange(3)[None, :]                       # [S, 3]: the sighting rows
    r_b = 3 * np.arange(b.size)[:, None] + np.arange(3)[None, :]                  # [B, 3]: the bias states
    iw = 1.0 / prob.white_std()
    seen = prob.pose >= 0
    r6 = np.broadcast_to(r_s[seen][:, :, None], (int(seen.sum()), 3, 6))
    add(r6, (6 * prob.pose[seen])[:, None, None] + np.arange(6) + 0 * r6, iw[seen, None, None] * prob.j_pose[seen])
    r3 = np.broadcast_to(r_s[:, :, None], (S, 3, 3))
    add(r3, (o_shape + 3 * prob.shape)[:, None, None] + np.arange(3) + 0 * r3, iw[:, None, None] * prob.j_shape)
    if b.size:
        add(r_s[b], o_bias + r_b, np.repeat(iw[b], 3))
    if K:
        B = prob.basis.tocoo()
        add(3 * B.row[:, None] + np.arange(3), np.repeat(o_knot + B.col, 3),
            iw[B.row, None] * B.data[:, None] * prob.j_wobble[B.row])
    r0 = 3 * S
    if b.size:                         # the AR(1) rows: the first sighting of a track stationary, then each step
        prev, a, step = _bias_chain(prob)
        add(r0 + r_b, o_bias + r_b, np.repeat(1.0 / step, 3))
        k = np.flatnonzero(prev >= 0)
        add(r0 + 3 * k[:, None] + np.arange(3), o_bias + 3 * prev[k][:, None] + np.arange(3),
            np.repeat(-a[k] / step[k], 3))
        r0 += 3 * b.size
    if K:                              # the knots' OU rows
        L = prob.knot_prior.tocoo()
        add(r0 + L.row, o_knot + L.col, L.data)
        r0 += L.shape[0]
    add(r0 + np.arange(o_shape), np.arange(o_shape), np.full(o_shape, 1.0 / prob.pose_prior))
    r0 += o_shape
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(r0, o_knot + K))
    return A, 6 * prob.final + np.arange(6)


def _time_order(prob: BoundProblem, n: int, final: np.ndarray) -> np.ndarray:
    """The elimination order of the augmented unknowns: by time (each frame's bias states, then its pose), a
    grasp's diode points and knots right after the last sighting that sees them, the final pose last. What stays
    coupled while the order runs through the data is then one or two grasps' points and knots and the current
    frame's states: the factor's size is linear in the recording's length."""
    tick = (prob.tick - (prob.tick[0] - prob.pose[0] - 1)).astype(float)      # frames from the gauge frame
    key = np.empty(n)
    o_shape = 6 * prob.n_pose
    o_bias = o_shape + 3 * prob.n_shape
    key[:o_shape] = np.repeat(np.arange(prob.n_pose) + 1.6, 6)      # pose p is at frame p + 1
    last = np.zeros(prob.n_shape)
    np.maximum.at(last, prob.shape, tick)
    key[o_shape:o_bias] = np.repeat(last + 0.9, 3)
    o_knot = n - prob.n_knots
    if o_knot > o_bias:
        key[o_bias:o_knot] = np.repeat(tick[_biased(prob)] + 0.5, 3)
    if prob.n_knots:
        B = prob.basis.tocoo()
        lk = np.zeros(prob.n_knots)
        np.maximum.at(lk, B.col, tick[B.row])
        key[o_knot:] = lk + 0.9
    key[final] = np.inf
    return np.argsort(key, kind="stable")


def _time_order_lu(prob: BoundProblem, H: sp.csc_matrix, cols: np.ndarray):
    """``(lu, where)``: the sparse LU of ``H`` (symmetric mode, no pivoting: ``H`` is positive definite) in the order
    of :func:`_time_order` (the final pose's ``cols`` last) and each unknown's position in that order."""
    perm = _time_order(prob, H.shape[0], cols)
    where = np.empty_like(perm)
    where[perm] = np.arange(perm.size)
    lu = splu(H[perm][:, perm].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    return lu, where


def _final_columns(prob: BoundProblem, H: sp.csc_matrix, cols: np.ndarray) -> np.ndarray:
    """``H^-1 E``: the augmented information's inverse at the final pose's six columns (all rows)."""
    lu, where = _time_order_lu(prob, H, cols)
    E = np.zeros((H.shape[0], 6))
    E[where[cols], np.arange(6)] = 1.0
    return lu.solve(E)[where]


def crb_sparse(prob: BoundProblem) -> np.ndarray:
    """The final pose's ``6 x 6`` CRB: six columns of the augmented information's inverse (:func:`_final_columns`)."""
    H, cols = _information(prob)
    X = _final_columns(prob, H, cols)[cols]
    return 0.5 * (X + X.T)


def error_model_variant(prob: BoundProblem, *, slow: bool = True, wobble: bool = True) -> BoundProblem:
    """The same sightings under a partial model of their errors: what an estimator assumes that models only some
    of them (:func:`estimator_covariance`). ``slow=False``: no slowly varying error, its variance counted as white
    (``sqrt(white^2 + slow^2)`` per axis, independent between sightings); ``wobble=False``: rigid grasps, no wobble
    states (the wobble adds nothing to the weights). Both False: the white-noise least squares, the graph's
    weighting (without its motion prior and robust loss)."""
    out = prob
    if not slow:
        w, s = prob.white_std(), prob.slow_std()
        out = dataclasses.replace(out, white=math.hypot(prob.white, prob.slow), slow=0.0,
                                  sigma_white=None if prob.sigma_white is None and prob.sigma_slow is None
                                  else np.hypot(w, s),
                                  sigma_slow=None if prob.sigma_slow is None else np.zeros(prob.n_sightings))
    if not wobble:
        out = dataclasses.replace(out, basis=sp.csr_matrix((prob.n_sightings, 0)), knot_prior=sp.csr_matrix((0, 0)))
    return out


def estimator_covariance(prob: BoundProblem, model: BoundProblem) -> np.ndarray:
    """The final pose's ``6 x 6`` covariance, under ``prob``'s true errors, of the linear estimator that is
    efficient under ``model``'s: the generalised least squares of ``model`` (its augmented least squares, with
    ``model``'s nuisance states; the same sightings and Jacobians as ``prob``, e.g. from
    :func:`error_model_variant`). ``model`` is ``prob``: the CRB. What an estimator modelling only some of the
    errors gives up: its final-pose response ``a`` to the sightings (``3 S x 6``, ``xi = a^T z``) is the model's,
    its covariance ``a^T Sigma a`` the truth's (:func:`_response_covariance`)."""
    same = (model.n_sightings == prob.n_sightings and model.final == prob.final
            and all(np.array_equal(getattr(model, k), getattr(prob, k)) for k in ("pose", "shape", "track", "tick")))
    if not same:
        raise BoundError("estimator_covariance: the model must hold the problem's sightings (error_model_variant)")
    A, cols = _augmented_rows(model)
    S3 = 3 * model.n_sightings
    iw = np.repeat(1.0 / model.white_std(), 3)
    a = iw[:, None] * (A[:S3] @ _final_columns(model, (A.T @ A).tocsc(), cols))
    return _response_covariance(prob, a)


def _response_covariance(prob: BoundProblem, a: np.ndarray) -> np.ndarray:
    """``a^T Sigma a`` for a linear response ``a`` (``3 S x 6``) to the sightings, ``Sigma`` ``prob``'s true errors:
    the white part, each track's AR(1) slow part (through the precision of its chain, :func:`_bias_chain`) and the
    wobble (through its knots' prior)."""
    S = prob.n_sightings
    a3 = a.reshape(S, 3, 6)
    C = np.einsum("s,sik,sil->kl", prob.white_std() ** 2, a3, a3)
    b = _biased(prob)
    if b.size:
        prev, coef, step = _bias_chain(prob)
        k = np.flatnonzero(prev >= 0)
        L = sp.csc_matrix((np.r_[1.0 / step, -coef[k] / step[k]], (np.r_[np.arange(b.size), k],
                                                                   np.r_[np.arange(b.size), prev[k]])),
                          shape=(b.size, b.size))                      # L b ~ N(0, I): Sigma_b = (L^T L)^-1
        lu = splu((L.T @ L).tocsc(), permc_spec="MMD_AT_PLUS_A")
        for ax in range(3):
            C += a3[b, ax].T @ lu.solve(a3[b, ax])
    if prob.n_knots:
        aG = np.asarray(prob.basis.T @ np.einsum("si,sik->sk", prob.j_wobble, a3))
        Lk = prob.knot_prior
        C += aG.T @ splu((Lk.T @ Lk).tocsc(), permc_spec="MMD_AT_PLUS_A").solve(aG)
    return 0.5 * (C + C.T)


def _knot_covariance(prob: BoundProblem) -> np.ndarray:
    """``P_c``: the wobble states' prior covariance, the inverse of ``knot_prior^T knot_prior``."""
    L = prob.knot_prior.toarray()
    return np.linalg.inv(L.T @ L)


def crb_dense(prob: BoundProblem) -> np.ndarray:
    """The same bound as :func:`crb_sparse` the textbook way, ``(J^T Sigma^-1 J + prior)^-1``, with ``Sigma`` built
    explicitly (:func:`dense_system`). Cubic in the number of sightings: for small problems (the tests' reference)."""
    J, Sigma = dense_system(prob)
    info = J.T @ np.linalg.solve(Sigma, J)
    info[: 6 * prob.n_pose, : 6 * prob.n_pose] += np.eye(6 * prob.n_pose) / prob.pose_prior**2
    X = np.linalg.inv(info)[6 * prob.final:6 * prob.final + 6, 6 * prob.final:6 * prob.final + 6]
    return 0.5 * (X + X.T)


def dense_system(prob: BoundProblem) -> tuple[np.ndarray, np.ndarray]:
    """``(J, Sigma)`` written out: the sightings' Jacobian ``[3 S, 6 n_pose + 3 n_shape]`` (poses, then diode
    points) and their error covariance — white ``I`` (or each sighting's ``sigma_white^2``), ``slow^2 phi^|i - j|``
    between sightings of one track (per axis; its ``sigma_slow^2`` where given), and the wobble's ``G P_x G^T``.
    Cubic in the number of sightings: for small problems (the tests' reference)."""
    S = prob.n_sightings
    m, n = 3 * S, 6 * prob.n_pose + 3 * prob.n_shape
    J3 = np.zeros((S, 3, n))
    for s in range(S):
        if prob.pose[s] >= 0:
            J3[s, :, 6 * prob.pose[s]:6 * prob.pose[s] + 6] = prob.j_pose[s]
        c = 6 * prob.n_pose + 3 * prob.shape[s]
        J3[s, :, c:c + 3] = prob.j_shape[s]
    J = J3.reshape(m, n)
    same = (prob.track[:, None] == prob.track[None, :]).astype(float)
    toe = same * prob.phi ** np.abs(prob.tick[:, None] - prob.tick[None, :]).astype(float)
    if prob.sigma_white is None and prob.sigma_slow is None:
        Sigma = prob.white**2 * np.eye(m) + prob.slow**2 * np.kron(toe, np.eye(3))
    else:                              # per-sighting errors (one slow std per track)
        w, sl = prob.white_std(), prob.slow_std()
        Sigma = np.diag(np.repeat(w * w, 3)) + np.kron(sl[:, None] * sl[None, :] * toe, np.eye(3))
    if prob.n_knots:
        G = (prob.basis.toarray()[:, None, :] * prob.j_wobble[:, :, None]).reshape(m, prob.n_knots)
        Sigma += G @ _knot_covariance(prob) @ G.T
    return J, Sigma


# -- the problem of a simulated recording ------------------------------------------------------------------
def _simulation(rec):
    """``(params, plan)``: the simulator's parameters (``meta["params"]``) and its demonstration plan, made again
    from them (deterministic in the seed: the same grasps, squeeze axes and touch times as the recording's)."""
    from drivers.sim.objects import OBJECTS
    from drivers.sim.scenario import ScenarioParams, plan_demonstration

    src = rec.meta.get("source", "the recording")
    if rec.truth is None or "params" not in rec.meta:
        raise BoundError(f"{src}: the bound needs a recording of drivers.sim (its truth and meta['params'])")
    p = json.loads(rec.meta["params"])
    plan = plan_demonstration(OBJECTS[p["object"]], int(p["grasps"]), ScenarioParams(**p["scenario"]), int(p["seed"]),
                              p["duration"])
    if len(plan.grasps) != len(rec.truth.grasps):
        raise BoundError(f"{src}: the simulator's plan has {len(plan.grasps)} grasps, the truth "
                         f"{len(rec.truth.grasps)}; was it made by another version of drivers.sim?")
    return p, plan


def _wobble_knots(g, t_anchor: float, noise: dict, approach_time: float, lever: float):
    """``(kt, anchor, phi, step)``: the knot times of one grasp's wobble and its OU chain, as
    :func:`drivers.sim.scenario.drift_angle` draws it (``anchor``: the index of the knot held at zero)."""
    tau, model = float(noise["hand_drift_tau"]), noise["hand_drift_model"]
    if model == "ou":
        dk = min(0.1, tau / 5.0)
        phi = math.exp(-dk / tau)
        c = math.sqrt(1.0 - phi * phi)
    else:
        dk, phi, c = 0.1, 1.0, math.sqrt(0.1)
    s = float(noise["hand_drift"]) / lever
    t_lo = float(np.min(g.down[np.isfinite(g.down)])) - approach_time - 0.5
    t_hi = float(np.max(g.up[np.isfinite(g.up)])) + approach_time + 0.5
    n_f = max(int(np.ceil((t_hi - t_anchor) / dk)) + 2, 2)
    n_b = max(int(np.ceil((t_anchor - t_lo) / dk)) + 2, 2)
    return t_anchor + dk * np.arange(-n_b, n_f + 1), n_b, phi, s * c


def _grasp_knots(g, t_anchor: float, frame_t: np.ndarray, noise: dict, approach_time: float, lever: float):
    """``(E [n, k], L [k, k])``: one grasp's wobble as ``k`` local states — the angle at ``frame_t`` is ``E c``, the
    states' prior ``L c ~ N(0, I)``, both sparse.

    The simulator's angle is the not-a-knot cubic spline through the knot values ``x`` (an OU chain from zero at
    the anchor). That spline is the cubic B-spline with knot vector ``kt[0] x4, kt[2:-2], kt[-1] x4`` whose
    coefficients ``c`` interpolate ``x``: ``x = N c`` with ``N`` banded, so the angle at any time takes four
    coefficients (exactly the same spline, local instead of the interpolant's global basis). The anchor's
    ``x_a = 0`` removes one coefficient (``c = Z c'``); the OU steps ``(x_i - phi x_prev) / step`` become
    ``L = D N Z``, banded too."""
    from scipy.interpolate import BSpline

    kt, a, phi, step = _wobble_knots(g, t_anchor, noise, approach_time, lever)
    nk = kt.size
    knots = np.concatenate([np.full(4, kt[0]), kt[2:-2], np.full(4, kt[-1])])
    N = BSpline.design_matrix(kt, knots, 3).toarray()                       # [nk, nk], 4 per row
    E = BSpline.design_matrix(np.clip(frame_t, kt[0], kt[-1]), knots, 3)
    j = int(np.argmax(np.abs(N[a])))
    keep = np.delete(np.arange(nk), j)
    Z = np.zeros((nk, nk - 1))
    Z[keep, np.arange(nk - 1)] = 1.0
    Z[j] = -N[a, keep] / N[a, j]                                            # (N Z c')_a = 0: the anchor
    D = np.zeros((nk - 1, nk))                                              # the OU steps, anchor's x = 0
    rows = np.delete(np.arange(nk), a)
    D[np.arange(nk - 1), rows] = 1.0 / step
    prev = np.where(rows > a, rows - 1, rows + 1)
    D[np.arange(nk - 1), prev] -= np.where(prev == a, 0.0, phi / step)
    L = D @ N @ Z
    return sp.csr_matrix(E @ Z), sp.csr_matrix(np.where(np.abs(L) > 1e-14 * np.abs(L).max(), L, 0.0))


def wobble_axis(g, objframe_T_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(u, c)``: a planned grasp's squeeze axis (unit) and the centre it turns about, in the object frame."""
    oTh = np.asarray(g.object_T_hand, float)
    R0 = objframe_T_body[:3, :3]
    return R0 @ oTh[:3, :3] @ g.squeeze_A, R0 @ (oTh[:3, :3] @ g.centre_A + oTh[:3, 3]) + objframe_T_body[:3, 3]


def wobble_angle(g, world_T_body: np.ndarray, world_T_hand: np.ndarray) -> np.ndarray:
    """``[n]``: the true wobble angle of a planned grasp's hand at frames with object poses ``world_T_body``
    ``[n, 4, 4]`` and hand poses ``world_T_hand`` ``[n, 4, 4]`` (the simulator's ``D(theta)`` about ``squeeze_A``)."""
    D = inverse_pose(np.asarray(g.object_T_hand, float)) @ inverse_pose(world_T_body) @ world_T_hand
    return so3_log(D[:, :3, :3]) @ g.squeeze_A


def _hold_sightings(rec, k: int, hold: tuple[int, int], first: int, last: int, world: np.ndarray, limit: float):
    """Frames and roles of grasp ``k``'s usable sightings in ``[first, last]`` and how many outliers were left
    out: rigid diodes of its hand, inside its true hold (``hold``: frames), seen, within ``limit`` of the truth."""
    tg = rec.truth.grasps[k]
    a, b = max(hold[0], first), min(hold[1], last + 1)
    if b <= a:
        return np.zeros(0, int), np.zeros(0, int), 0
    roles = np.array(RIGID_ROLES)
    z = np.asarray(rec.diodes[a:b, tg.hand][:, roles], float)
    err = np.linalg.norm(z - world[a:b, tg.hand][:, roles], axis=-1)
    seen = np.isfinite(err)
    ok = seen & (np.where(seen, err, 0.0) <= limit)
    f, j = np.nonzero(ok)
    return a + f, roles[j], int(seen.sum() - ok.sum())


def bound_problem(rec, first: int, last: int, *, pose_prior: float = POSE_PRIOR, hold: str = "touch",
                  markers: bool = True, marker_noise: tuple[float, float] | None = None) -> tuple[BoundProblem, dict]:
    """The linearised problem of frames ``first..last`` of a simulated recording (the model's held frames) and
    ``{"sightings", "outliers", "knots", "marker_sightings", "marker_outliers"}``: see the module docstring for
    the model. ``hold``: the frames of a grasp whose sightings count — ``"touch"`` (default) all the simulator
    holds the hand fixed in, ``"a5"`` only its A5 frames (``TrueGrasp.start..end``, what an FSR timeline finds: a
    bound for an estimator limited to them). ``markers``: the recording's object markers join (where it has
    them, :func:`_marker_part`); ``marker_noise``: ``(white, slow)`` std per axis [m] to give the markers instead
    of the simulator's (a what-if bound: the same sightings under another error model)."""
    src = rec.meta.get("source", "the recording")
    if hold not in ("touch", "a5"):
        raise BoundError(f"hold must be 'touch' or 'a5', got {hold!r}")
    p, plan = _simulation(rec)
    noise, truth = p["noise"], rec.truth
    if not 0 <= first < last < rec.n_frames:
        raise BoundError(f"{src}: the span {first}..{last} is not inside the recording's {rec.n_frames} frames")
    W = np.asarray(truth.world_T_object, float)
    T = W[first:last + 1] @ inverse_pose(W[first])                   # world_T_objframe of the span
    WH, HD = np.asarray(truth.world_T_hand, float), np.asarray(truth.hand_diodes, float)
    world = np.einsum("thij,thkj->thki", WH[..., :3, :3], HD) + WH[:, :, None, :3, 3]
    limit = OUTLIER_SIGMAS * math.hypot(float(noise["diode_sigma"]), float(noise["diode_bias_sigma"]))
    lever = wobble_lever(plan)
    wobble = float(noise["hand_drift"]) > 0
    parts: list[dict] = []
    knots: list[tuple] = []
    n_knot = outliers = 0
    for k, (g, tg) in enumerate(zip(plan.grasps, truth.grasps)):
        # the frames the simulator holds the hand fixed to the object (scenario._sample_grasp, step 3)
        i0, i1 = np.searchsorted(rec.t, [np.min(g.down[np.isfinite(g.down)]), np.max(g.up[np.isfinite(g.up)])])
        span = (int(i0), int(i1)) if hold == "touch" else (int(tg.start), int(tg.end))
        f, j, dropped = _hold_sightings(rec, k, span, first, last, world, limit)
        outliers += dropped
        if f.size == 0:
            continue
        Tf = T[f - first]
        q = np.einsum("sji,sj->si", Tf[:, :3, :3], world[f, tg.hand, j] - Tf[:, :3, 3])   # object frame
        u, c = wobble_axis(g, W[first])
        theta = wobble_angle(g, W[f], WH[f, tg.hand])
        Rf = Tf[:, :3, :3]
        part = dict(f=f, track=tg.hand * 9 + j, slot=8 * k + j,
                    j_pose=np.concatenate([-Rf @ hat(q), Rf], axis=-1),
                    j_shape=Rf @ so3_exp(theta[:, None] * u), j_wobble=np.einsum("sij,sj->si", Rf, np.cross(u, q - c)))
        if wobble:
            B, L = _grasp_knots(g, float(rec.t[tg.start]), rec.t[f], noise, float(p["scenario"]["approach_time"]),
                                lever)
            part["basis"] = (B, n_knot)
            knots.append(L)
            n_knot += L.shape[1]
        part["marker"] = np.zeros(f.size, bool)
        parts.append(part)
    mk, m_out = _marker_part(rec, first, T, limit, 8 * len(plan.grasps)) if markers else (None, 0)
    n_mk = 0 if mk is None else int(mk["f"].size)
    if mk is not None and n_mk:
        parts.append(mk)
    prob = _assemble(parts, knots, n_knot, noise, rec, first, last, pose_prior, src)
    if marker_noise is not None and n_mk:
        mw, ms = (float(x) for x in marker_noise)
        is_m = np.concatenate([pt["marker"] for pt in parts])
        prob = dataclasses.replace(prob, sigma_white=np.where(is_m, mw, prob.white),
                                   sigma_slow=np.where(is_m, ms, prob.slow))
    return prob, {"sightings": int(sum(pt["f"].size for pt in parts)), "outliers": outliers + m_out,
                  "knots": n_knot, "marker_sightings": n_mk, "marker_outliers": m_out}


#: bytes of the right-hand sides :func:`contact_bound` solves at a time (three columns of every unknown per contact)
CONTACT_CHUNK_BYTES = 64 * 2**20

#: the diode tracks (two hands of nine): an object marker ``j``'s slow error is track ``N_DIODE_TRACKS + j``
N_DIODE_TRACKS = 18


def _marker_part(rec, first: int, T: np.ndarray, limit: float, slot0: int) -> tuple[dict | None, int]:
    """The object markers' sightings of the span (``T``: its true ``world_T_objframe``, from frame ``first``) as a
    part of :func:`bound_problem` and how many outliers were left out; ``(None, 0)`` without markers.

    A marker ``j`` of ``truth.object_markers`` (body frame) sits at the deterministic unknown point ``slot0 + j``
    (object frame, one for the whole span), seen as ``z = T_t m_j + b_j(t) + w``: the diodes' sighting with no
    wobble, its slow error ``b_j`` a track of its own (:data:`N_DIODE_TRACKS` ``+ j``), the same AR(1) as a
    diode's (:func:`drivers.sim.markers.observe_markers` sees them through the diodes' capture model). Every
    seen sighting of the span counts but the outliers (farther than ``limit`` from the truth)."""
    m, mb = rec.object_markers, rec.truth.object_markers
    if m is None or mb is None or np.asarray(m).shape[1] == 0:
        return None, 0
    mb = np.asarray(mb, float)
    W = np.asarray(rec.truth.world_T_object, float)
    n = T.shape[0]
    Z = np.asarray(m, float)[first:first + n]
    world = np.einsum("tij,mj->tmi", W[first:first + n, :3, :3], mb) + W[first:first + n, None, :3, 3]
    err = np.linalg.norm(Z - world, axis=-1)
    seen = np.isfinite(err)
    ok = seen & (np.where(seen, err, 0.0) <= limit)
    f, j = np.nonzero(ok)
    q = (mb @ W[first, :3, :3].T + W[first, :3, 3])[j]                              # object frame
    Rf = T[f, :3, :3]
    part = dict(f=first + f, track=N_DIODE_TRACKS + j, slot=slot0 + j,
                j_pose=np.concatenate([-Rf @ hat(q), Rf], axis=-1), j_shape=np.array(Rf),
                j_wobble=np.zeros((f.size, 3)), basis=(sp.csr_matrix((f.size, 0)), 0), marker=np.ones(f.size, bool))
    return part, int(seen.sum() - ok.sum())


def _assemble(parts, knots, n_knot: int, noise: dict, rec, first: int, last: int, pose_prior: float, src: str):
    """The :class:`BoundProblem` from the grasps' pieces of :func:`bound_problem`."""
    if not parts:
        raise BoundError(f"{src}: no sightings inside the true grasps of frames {first}..{last}")
    cat = {key: np.concatenate([pt[key] for pt in parts]) for key in ("f", "track", "slot", "j_pose", "j_shape",
                                                                       "j_wobble")}
    for f, what in ((first, "the object frame's"), (last, "the final pose's")):
        if not np.any(cat["f"] == f):
            raise BoundError(f"{src}: frame {f} ({what}) has no sightings inside a true hold: the final pose's "
                             "bound is unbounded there")
    slots, shape = np.unique(cat["slot"], return_inverse=True)
    S = cat["f"].size
    if n_knot:
        blocks, r0 = [], 0
        for pt in parts:
            B, off = pt["basis"]
            Bc = B.tocoo()
            blocks.append(sp.coo_matrix((Bc.data, (Bc.row + r0, Bc.col + off)), shape=(S, n_knot)))
            r0 += B.shape[0]
        basis = sp.csr_matrix(sum(blocks[1:], blocks[0]))
        prior = sp.csr_matrix(sp.block_diag(knots))
    else:
        basis, prior = sp.csr_matrix((S, 0)), sp.csr_matrix((0, 0))
    dt = float(np.median(np.diff(rec.t)))
    return BoundProblem(
        n_pose=last - first, final=last - first - 1, pose=cat["f"] - first - 1, j_pose=cat["j_pose"],
        n_shape=int(slots.size), shape=shape, j_shape=cat["j_shape"], track=cat["track"], tick=cat["f"],
        j_wobble=cat["j_wobble"], basis=basis, knot_prior=prior,
        white=float(noise["diode_sigma"]), slow=float(noise["diode_bias_sigma"]),
        phi=math.exp(-dt / float(noise["diode_bias_tau"])), pose_prior=pose_prior, slots=slots)


# -- the bound of a recording, and the campaign's trial ----------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FinalPoseBound:
    """The final pose's CRB over one span of a simulated recording.

    ``covariance``: ``6 x 6``, Pose3 tangent (rotation, translation) in the final pose's frame, what
    ``final_pose_nees`` compares the error with; ``position_std_m``: ``sqrt(trace)`` of the bound of the final
    world position of the true contacts' centroid (where ``final_position_error_m`` is taken);
    ``rotation_std_deg``: ``sqrt(trace)`` of the rotation block (the RMS rotation error's bound), in degrees.
    """

    first: int
    last: int
    covariance: np.ndarray
    position_std_m: float
    rotation_std_deg: float
    seconds: float
    sightings: int
    outliers: int
    knots: int
    marker_sightings: int = 0


def centroid_map(rec, first: int) -> np.ndarray:
    """``A`` ``[3, 6]``: the final pose's tangent (``xi``, rotation then translation) to the motion of the true
    contact points' centroid, the point ``evaluate`` takes the position error at (object frame of the span from
    ``first``). ``sqrt(trace(A P A^T))`` is a covariance ``P``'s position std there."""
    from ..evaluate import _true_contacts_body

    W0 = np.asarray(rec.truth.world_T_object, float)[first]
    c = W0[:3, :3] @ _true_contacts_body(rec.truth).mean(axis=0) + W0[:3, 3]
    return np.hstack([-hat(c), np.eye(3)])


def final_pose_bound(rec, first: int, last: int, *, markers: bool = True,
                     marker_noise: tuple[float, float] | None = None) -> FinalPoseBound:
    """The CRB of the final pose of frames ``first..last`` (a model's ``frames[0]`` and ``frames[-1]``) of a
    recording of ``drivers.sim`` (module docstring); ``markers``, ``marker_noise``: the object markers' part, as
    for :func:`bound_problem` (``sightings`` then counts theirs too, ``marker_sightings`` theirs alone)."""
    t0 = time.perf_counter()
    prob, info = bound_problem(rec, first, last, markers=markers, marker_noise=marker_noise)
    P = crb_sparse(prob)
    A = centroid_map(rec, first)
    return FinalPoseBound(first, last, P, float(np.sqrt(np.trace(A @ P @ A.T))),
                          float(np.degrees(np.sqrt(np.trace(P[:3, :3])))), time.perf_counter() - t0,
                          info["sightings"], info["outliers"], info["knots"], info["marker_sightings"])


@dataclasses.dataclass(frozen=True)
class ContactBound:
    """The CRB of the nail diodes at the true contacts of one span (object frame of the span, as ``evaluate``'s
    ``contact_rmse_m``).

    A contact is its nail plus the offset along the pad. An estimator told every offset and pad direction exactly
    errs at the contact by its nail's error alone, so each nail's bound is a lower bound on the expected square
    error at that contact of any unbiased estimator, however it finds the pad. Over a set of contacts, the mean of
    the traces bounds the expected mean square error there (``rms_m``: its square root over every contact of the
    span; ``evaluate``'s ``contact_rmse_m`` averages over the contacts a model matches, a subset). An estimator with
    a prior (the graph's motion prior) is biased and not strictly bound by it; a single recording's error can fall
    below it.

    ``grasps``, ``fingers``: per contact, the simulator's grasp and the finger (:data:`~dualgrasp_fg.layout.
    FINGERS` index); ``covariance``: ``[C, 3, 3]``.
    """

    first: int
    last: int
    grasps: np.ndarray
    fingers: np.ndarray
    covariance: np.ndarray
    rms_m: float
    seconds: float


def contact_bound(rec, first: int, last: int, *, markers: bool = True) -> ContactBound:
    """The CRB of the nails at the true contacts of frames ``first..last`` (a model's ``frames[0]`` and
    ``frames[-1]``) of a recording of ``drivers.sim``: every finger in contact of every true grasp with sightings
    in the span (:class:`ContactBound`; ``markers`` as for :func:`bound_problem`)."""
    t0 = time.perf_counter()
    prob, _ = bound_problem(rec, first, last, markers=markers)
    assert prob.slots is not None                                   # bound_problem names every point's slot
    slot_pos = {int(sl): i for i, sl in enumerate(prob.slots)}
    ks, fs, pts = [], [], []
    for k, tg in enumerate(rec.truth.grasps):
        for f in np.flatnonzero(np.asarray(tg.fingers, bool)):
            i = slot_pos.get(8 * k + NAIL[f])
            if i is not None and np.all(np.isfinite(np.asarray(tg.contacts_object, float)[f])):
                ks.append(k)
                fs.append(int(f))
                pts.append(i)
    if not pts:
        raise BoundError(f"{rec.meta.get('source', 'the recording')}: no true contact's nail is seen in frames "
                         f"{first}..{last}")
    H, cols = _information(prob)
    lu, where = _time_order_lu(prob, H, cols)
    want = where[6 * prob.n_pose + 3 * np.asarray(pts)[:, None] + np.arange(3)]      # [C, 3], in the LU's order
    C = np.zeros((len(pts), 3, 3))
    per = max(1, CONTACT_CHUNK_BYTES // (24 * H.shape[0]))          # contacts per solve: [n, 3 per] right-hand sides
    for lo in range(0, len(pts), per):
        w = want[lo:lo + per]
        E = np.zeros((H.shape[0], w.size))
        E[w.ravel(), np.arange(w.size)] = 1.0
        X = lu.solve(E)[w.ravel()].reshape(w.shape[0], 3, w.shape[0], 3)     # only the chunk's own rows
        C[lo:lo + per] = X[np.arange(w.shape[0]), :, np.arange(w.shape[0]), :]
    C = 0.5 * (C + np.swapaxes(C, 1, 2))
    return ContactBound(first, last, np.asarray(ks), np.asarray(fs), C,
                        float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2)))), time.perf_counter() - t0)


#: the bound's diagonal std columns: rotation [rad], translation [m] in the final pose's frame
_STD_KEYS = ("crb_std_rx", "crb_std_ry", "crb_std_rz", "crb_std_tx", "crb_std_ty", "crb_std_tz")


def _bound_columns(b: FinalPoseBound, model, rec, row: dict) -> dict:
    """A row's bound columns and its method's error against the bound: ``crb_whitened`` (``e^T CRB^-1 e``, 6 on
    average for an efficient estimator), the final position and rotation error over the bound's std, and, where
    the model has a final covariance, its generalised eigenvalues against the bound (all >= 1 for a covariance
    no smaller than the bound)."""
    from ..evaluate import _pose_nees

    P = b.covariance
    out = {"crb_position_std_m": b.position_std_m, "crb_rotation_std_deg": b.rotation_std_deg,
           "crb_seconds": b.seconds, "crb_sightings": b.sightings, "crb_outliers": b.outliers,
           "crb_knots": b.knots, "crb": json.dumps(np.round(P, 15).tolist()),
           **dict(zip(_STD_KEYS, np.sqrt(np.diag(P)).tolist()))}
    W = np.asarray(rec.truth.world_T_object, float)
    T_true = W[b.last] @ inverse_pose(W[b.first])
    out["crb_whitened"] = _pose_nees(np.asarray(model.world_T_object, float)[-1], T_true, P)
    if row.get("final_position_error_m") is not None:
        out["position_error_over_crb"] = row["final_position_error_m"] / b.position_std_m
        out["rotation_error_over_crb"] = row["final_rotation_error_deg"] / b.rotation_std_deg
    C = model.final_covariance
    if C is not None and np.all(np.isfinite(C)):
        L = np.linalg.cholesky(P)
        M = np.linalg.solve(L, np.linalg.solve(L, np.asarray(C, float)).T)
        ev = np.linalg.eigvalsh(0.5 * (M + M.T))
        out.update(cov_over_crb_min=float(ev[0]), cov_over_crb_max=float(ev[-1]))
    return out


def _sandwich_columns(b: FinalPoseBound, rec, r) -> dict:
    """The graph at the truth against the bound: the smallest and largest generalised eigenvalues of its own
    sandwich covariance (:func:`graph_sandwich_at_truth`: ``sandwich_truth_over_crb_min/max``) and of its true
    covariance (:func:`graph_true_covariance_at_truth`: ``true_cov_over_crb_min/max``; all >= 1 if the bound is
    right and the motion prior negligible), and their time."""
    t0 = time.perf_counter()
    at = _graph_at_truth(rec, r)
    L = np.linalg.cholesky(b.covariance)
    out: dict = {}
    true_cov, out["true_cov_outside_holds"] = graph_true_covariance_at_truth(rec, r, at=at)
    for name, C in (("sandwich_truth", graph_sandwich_at_truth(rec, r, at=at)), ("true_cov", true_cov)):
        M = np.linalg.solve(L, np.linalg.solve(L, C).T)
        ev = np.linalg.eigvalsh(0.5 * (M + M.T))
        out.update({f"{name}_over_crb_min": float(ev[0]), f"{name}_over_crb_max": float(ev[-1])})
    out["sandwich_truth_seconds"] = time.perf_counter() - t0
    return out


def bound_trial(spec) -> list[dict]:
    """One trial of the ``bound`` campaign: the honesty campaign's trial (every method of ``spec["methods"]``
    reconstructs the simulated recording, evaluated, with the graph's error-model columns) and the CRB of each
    model's final pose, timed (``crb_seconds``), with each method's error against it (:func:`_bound_columns`)."""
    from ..pipeline import method_and_params
    from .campaigns import method_rows

    spans: dict = {}

    def bound_columns(rec, r, row: dict) -> dict:
        span = (int(r.model.frames[0]), int(r.model.frames[-1]))
        if span not in spans:                      # the methods that solved the same frames share one bound
            spans[span] = final_pose_bound(rec, *span)
        out = _bound_columns(spans[span], r.model, rec, row)
        base_method, est_params = method_and_params(row["method"])
        if base_method == "graph" and est_params is None:
            out.update(_sandwich_columns(spans[span], rec, r))
        return out

    return method_rows(spec, bound_columns)


def wobble_lever(plan) -> float:
    """m: the lever at which the simulator states its hands' wobble (``hand_drift``, m at the back of the hand):
    the mean distance of the back diodes from the hand's origin plus 7 cm, as ``drivers.sim.scenario.sample_frames``
    turns it into an angle."""
    return float(np.mean(np.linalg.norm(plan.hands[0].back, axis=1))) + 0.07


def told_error_model(noise, plan):
    """The graph's :class:`~dualgrasp_fg.estimate.graph.ErrorModel` told the simulator's true figures: the noise
    profile's diode white part (at least the graph's floor of 1e-7 m), slow part and its time, and the wobble's
    angle at :func:`wobble_lever` and its time. ``noise``: the profile's fields (a mapping)."""
    from ..estimate._graph_params import ErrorModel

    return ErrorModel(white=max(float(noise["diode_sigma"]), 1e-7), slow=float(noise["diode_bias_sigma"]),
                      tau=float(noise["diode_bias_tau"]), wobble=float(noise["hand_drift"]) / wobble_lever(plan),
                      wobble_tau=float(noise["hand_drift_tau"]))


def _true_grasp_of(truth, g) -> int:
    """The index of the true grasp of ``g``'s hand that overlaps the timeline's grasp ``g`` most (frames)."""
    return max((k for k, tg in enumerate(truth.grasps) if tg.hand == g.hand),
               key=lambda k: min(truth.grasps[k].end, g.end) - max(truth.grasps[k].start, g.start))


def _graph_at_truth(rec, r, params=None):
    """``(prob, st, lin, fact, rejected, plan, noise)``: the graph's problem of ``r`` (its reconstruction of
    ``rec``) linearised and factorised at the truth: the true poses, each grasp's true diodes (object frame, at its
    first A5 frame), no wobble knots, the graph's own outlier gate at the truth."""
    from ..estimate import _graph_core as core
    from ..estimate.graph import GraphParams, _outlier_gate, _setup

    p, plan = _simulation(rec)
    truth = rec.truth
    params = params or GraphParams()
    filled = r.conditioning.filled if r.conditioning is not None else None
    prob, st0 = _setup(r.recording if r.recording is not None else rec, r.timeline, params, filled, None, {})
    W = np.asarray(truth.world_T_object, float)
    f0 = int(prob.f0)
    P = np.array(st0.P, copy=True)
    for gi, g in enumerate(r.timeline.grasps):                      # each grasp's true diodes, object frame
        k = _true_grasp_of(truth, g)
        m = prob.var_g == gi
        d = truth.grasps[k].diodes_object[prob.var_d[m]]
        P[m] = d @ W[f0, :3, :3].T + W[f0, :3, 3]
    st = core.State(T=W[f0:f0 + prob.N] @ inverse_pose(W[f0]), P=P, K=np.zeros(prob.n_knot))
    rejected = _outlier_gate(prob, st, float(params.noise.outlier_gate or np.inf))
    lin = core.linearize(prob, st, rejected, prob.fg_columns())
    _, _, fact = core.solve_step(prob, lin)
    return prob, st, lin, fact, rejected, plan, p


def graph_sandwich_at_truth(rec, r, params=None, at=None, pivots=None) -> np.ndarray:
    """The graph's own correlated covariance of the final pose (:mod:`dualgrasp_fg.estimate._graph_sandwich`)
    linearised at the truth instead of its solution, with the simulator's error figures told (white, slow part and
    its time, the wobble's stationary angle and time) — its own model of the errors (an OU wobble per frame about
    its own pivot axis, rigid grasps, its motion prior), so not bound to lie above the CRB by any theorem; the
    ``bound`` campaign reports how far it lies. ``r``: the graph's :class:`~dualgrasp_fg.pipeline.Reconstruction`
    of ``rec``; ``params``: the :class:`~dualgrasp_fg.estimate.graph.GraphParams` to build the graph with
    (default: the defaults); ``at``: :func:`_graph_at_truth`'s result, when already computed; ``pivots``:
    ``(axes [G, 3], centres [G, 3])`` of the timeline's grasps to turn each hand about instead of the graph's own
    (e.g. :func:`true_pivots`; object frame of the problem)."""
    from ..estimate._graph_sandwich import sandwich_final_covariance

    prob, st, lin, fact, rejected, plan, p = at or _graph_at_truth(rec, r, params)
    em = told_error_model(p["noise"], plan)
    if pivots is None:
        return sandwich_final_covariance(prob, st, lin, fact, rejected, em)
    G = len(r.timeline.grasps)
    axes, centres = (np.asarray(x, float) for x in pivots)
    if axes.shape != (G, 3) or centres.shape != (G, 3):
        raise BoundError(f"graph_sandwich_at_truth: pivots must be two [{G}, 3] arrays (one axis and one centre per "
                         f"grasp of the timeline), got {axes.shape} and {centres.shape}")
    if prob.drift:
        raise BoundError("graph_sandwich_at_truth: pivots with the drift knots on: the knots' Jacobians would turn "
                         "about the new pivots while the factorisation keeps the old ones (solve without drift)")
    own = prob.axis[:G].copy(), prob.centroid[:G].copy()
    try:
        prob.axis[:G], prob.centroid[:G] = axes, centres
        return sandwich_final_covariance(prob, st, lin, fact, rejected, em)
    finally:
        prob.axis[:G], prob.centroid[:G] = own


def true_pivots(rec, r) -> tuple[np.ndarray, np.ndarray]:
    """``(axes [G, 3], centres [G, 3])``: the simulator's squeeze axis and the centre its wobble turns about
    (:func:`wobble_axis`) for each grasp of ``r``'s timeline (the true grasp of its hand it overlaps most), in the
    object frame of :func:`_graph_at_truth`'s problem (the world at the timeline's first held frame); the graph's
    own are that problem's ``axis`` and ``centroid``."""
    _, plan = _simulation(rec)
    truth = rec.truth
    W0 = np.asarray(truth.world_T_object, float)[int(r.timeline.grasps[0].start)]
    G = len(r.timeline.grasps)
    axes, centres = np.zeros((G, 3)), np.zeros((G, 3))
    for gi, g in enumerate(r.timeline.grasps):
        k = _true_grasp_of(truth, g)
        axes[gi], centres[gi] = wobble_axis(plan.grasps[k], W0)
    return axes, centres


def graph_true_covariance_at_truth(rec, r, params=None, at=None) -> tuple[np.ndarray, int]:
    """``(cov, n)``: the true covariance of the graph's final pose, linearised at the truth — its response to each
    sighting (``G = H^-1 E_final``, the graph's own weights) under the simulator's true errors (the white part,
    each track's AR(1) across the real frame gaps, the true wobble about each squeeze axis as the spline of OU
    knots), plus the graph's motion-prior term (``G^T H_prior G``, as its sandwich counts it). For an unbiased
    linear estimator (motion prior switched off) it lies above the CRB by the Cramér–Rao theorem: the check of
    the bound against an estimator it does not share code with. ``n``: the graph's sightings outside every true
    hold, left out of the wobble term. Sightings farther than :data:`OUTLIER_SIGMAS` from the truth (the
    simulator's outliers) count in no error term. ``at``: as for :func:`graph_sandwich_at_truth`."""
    from ..estimate._graph_sandwich import _responses, _rows, _toeplitz_sum, final_influence

    prob, st, lin, fact, rejected, plan, p = at or _graph_at_truth(rec, r, params)
    if prob.n_marker_sets:
        raise BoundError("graph_true_covariance_at_truth: the graph solved with object markers; the true "
                         "covariance at the truth covers the gloves' diodes only (reconstruct without "
                         "NoiseParams.object_markers, or simulate without --object-markers)")
    noise, truth, N, f0 = p["noise"], rec.truth, prob.N, int(prob.f0)
    Gx, Gy = final_influence(prob, lin, fact)
    u, w, _ = _responses(prob, st, Gx, Gy, rejected)
    Um = _rows(np.sqrt(w)[:, None, None] * np.swapaxes(u, 1, 2))
    cov = Gx[N - 1] - Um @ Um.T                                   # the motion prior's term
    fr = prob.fg_i[prob.s_fg]
    hand = prob.grasp_hand[prob.fg_g[prob.s_fg]]
    role = prob.s_slot
    WH, HD = np.asarray(truth.world_T_hand, float), np.asarray(truth.hand_diodes, float)
    world = np.einsum("sij,sj->si", WH[f0 + fr, hand, :3, :3], HD[f0 + fr, hand, role]) + WH[f0 + fr, hand, :3, 3]
    limit = OUTLIER_SIGMAS * math.hypot(float(noise["diode_sigma"]), float(noise["diode_bias_sigma"]))
    ok = np.linalg.norm(np.asarray(rec.diodes, float)[f0 + fr, hand, role] - world, axis=1) <= limit
    X = (w * ok)[:, None, None] * np.einsum("sai,sba->sib", u, st.T[fr, :3, :3])    # world error -> final pose
    Xm = _rows(X)
    cov += float(noise["diode_sigma"]) ** 2 * (Xm @ Xm.T)
    if float(noise["diode_bias_sigma"]) > 0:
        Xt = np.zeros((N, 18, 6, 3))
        np.add.at(Xt, (fr, hand * 9 + role), X)
        phi = math.exp(-float(np.median(np.diff(rec.t))) / float(noise["diode_bias_tau"]))
        cov += float(noise["diode_bias_sigma"]) ** 2 * _toeplitz_sum(Xt, phi)
    outside = 0
    if float(noise["hand_drift"]) > 0:
        lever = wobble_lever(plan)
        W = np.asarray(truth.world_T_object, float)
        for g, tg in zip(plan.grasps, truth.grasps):
            i0, i1 = np.searchsorted(rec.t, [np.min(g.down[np.isfinite(g.down)]), np.max(g.up[np.isfinite(g.up)])])
            m = (hand == tg.hand) & (f0 + fr >= i0) & (f0 + fr < i1) & ok
            if not m.any():
                continue
            E, L = _grasp_knots(g, float(rec.t[tg.start]), rec.t[f0 + fr[m]], noise,
                                float(p["scenario"]["approach_time"]), lever)
            ax, c = wobble_axis(g, W[f0])
            q = np.einsum("sji,sj->si", st.T[fr[m], :3, :3], world[m] - st.T[fr[m], :3, 3])
            jt = np.einsum("sij,sj->si", st.T[fr[m], :3, :3], np.cross(ax, q - c))       # d world / d angle
            Y = (E.T @ np.einsum("sib,sb->si", X[m], jt)).T                             # [6, k]
            cov += Y @ np.linalg.solve((L.T @ L).toarray(), Y.T)
        inside = np.zeros(fr.size, bool)
        for g, tg in zip(plan.grasps, truth.grasps):
            i0, i1 = np.searchsorted(rec.t, [np.min(g.down[np.isfinite(g.down)]), np.max(g.up[np.isfinite(g.up)])])
            inside |= (hand == tg.hand) & (f0 + fr >= i0) & (f0 + fr < i1)
        outside = int(np.sum(~inside))
    return 0.5 * (cov + cov.T), outside
