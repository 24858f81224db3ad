"""The ``live`` estimator: the batch graph's model solved as a bounded sliding-window smoother on a stream.

The model is the batch graph's (:mod:`dualgrasp_fg.estimate.graph`, with its
:class:`~dualgrasp_fg.estimate.graph.GraphParams`; by default the batch's default: centred world, rigid grasps):
an object pose ``world_T_object(i)`` (Pose3) at every held frame; each grasp's rigid diodes (all but ``WRIST``,
assumption A2) in the object frame at the grasp's start, ``p_{g,d}`` (Point3); with ``GraphParams.drift`` the
hand's slow drift inside a grasp (Section III-B), angles ``theta_{g,k}`` at knots of a rotation about the grasp's pivot axis ``u_g`` through ``c_g``, linearly
interpolated between knots, ``theta_{g,0} = 0``; one factor per diode sighting (eq. 4's correspondence)
``z = world_T_object(i) · (c_g + Exp(theta(t) u_g)(p_{g,d} - c_g)) + N(0, sigma² I)`` with a Huber loss
(``robust_k``) on the whitened distance and, after the first Gauss-Newton step of a window, sightings farther than
``outlier_gate`` sigmas rejected (a plain threshold: unlike the batch gate, not also relative to the frame's other
sightings, and not revisited later — a window's poses start from the previous window's, close to their final
values); the constant-velocity (white-noise-on-acceleration) prior on every three
consecutive held poses, ``Log(T_i^-1 T_{i+1}) / dt_b - Log(T_{i-1}^-1 T_i) / dt_a ~ N(0, Qc (dt_a + dt_b) / 3)``
(``accel_psd``); the drift prior between consecutive knots (Ornstein-Uhlenbeck AR(1)
``theta_{k+1} = a theta_k + w``, ``a = exp(-dt / drift_tau)``, ``var(w) = drift_amplitude² (1 - a²)``, or the
random walk); the gauge: the first held pose is the identity (the object frame is the world frame at the first
held frame), fixed exactly.

Like the batch solve (``GraphParams.centre``), the window solves in a world shifted to the object — by the
centroid of the rigid diodes in the first held frame that shows any, the batch's own rule, chosen before the
first window — so that the motion prior on body twists does not depend on where the mocap origin is; the model
is mapped back exactly (``graph.shift_model``) whenever it is read.

With drift knots, what differs from the batch model, causally forced: the batch spreads a grasp's knots evenly
over the grasp (``ceil(duration / drift_interval)`` intervals), which needs the grasp's end; here knots are every
``drift_interval`` from the grasp's start (the last one may lie after the end, held by its prior alone), except
with a :class:`GivenTimeline`, which knows the ends (then the batch's spacing). The pivot ``c_g, u_g``
(``graph.pivots``: thumb nail -> the other contacting nails) is taken from the grasp's diode estimates once its
thumb and contacting nails have been seen (``LiveParams.pivot_wait``; that window is solved once without the
grasp's drift to find them, then again with it); the batch takes it from its initial guess over the whole grasp.

Measured (``benchmarks/bench_live.py --seconds 60``, README): against the default batch solve (centred, rigid)
the live final pose (its own causal front end) is within 0.6 sigma on bottle seed 0 (within 3 sigma per
component; without centring the live window was 11.7 sigma off the centred batch with drift); on 20 s with the
batch front end's grasp periods 0.06 sigma. With drift knots on both sides it agrees within about a sigma on
20 s (1.1 sigma with the batch front end's grasp periods) but not over 60 s (3-5 sigma on bottle seed 0: the
chain of 22 grasps carries the small differences in knot placement, pivots and linearisation, and the drift is
weakly separable from the object's rotation while one hand holds it).

How it stays bounded (a sliding-window filter/smoother, the information form of a fixed-lag smoother):

- The persistent state is the diode sets of the *open* grasps (at most two hands x 8 diodes), their current
  drift knots (the knot that starts the interval of the last frame, and the next) and the last two poses (the
  constant-velocity prior needs two), with a Gaussian prior in information form ``(H, g)`` about a
  linearisation point that summarises every frame processed so far.
- Frames are taken ``batch_seconds`` at a time (default 0.1 s, 48 frames at 480 Hz). For each batch the small
  problem {two carried poses + the batch's poses + the open grasps' diodes and knots} (~360 unknowns) is solved
  by a few Gauss-Newton iterations with the prior (IRLS weights for the Huber loss, step halving, the poses
  retracted on the right ``T <- T Exp(xi)`` as in gtsam), dense and vectorised in numpy.
- Then every pose but the last two, every knot but the open grasps' current ones, and the diodes and knots of
  grasps that have ended, are marginalised into the prior (Schur complement of the Gauss-Newton information at
  the solution). A grasp's diode set keeps the estimate and marginal covariance it had when it left the window.

So the cost per batch does not depend on how long the stream has run. What the batch solve does that this one
does not: later frames do not revise poses or knots that have left the window, nor the diode sets of ended
grasps (a filter beyond the window), and marginalised factors keep their linearisation point. The final pose and its
covariance (the inverse of the prior's information, relative to the gauge) are those of the full problem up to
those linearisations.

**Poses in the model**: each frame's pose is its estimate in the window that solved it (its own batch; the
last two frames of a batch are re-estimated by the next batch), not re-smoothed afterwards. Only the final
frame has a covariance.

It has its own **causal front end** (:class:`OnlineTimeline`): FSR hysteresis per finger with a minimum
duration, the grasp state of each hand (assumption A5: thumb and at least three other fingers), each decided
with a fixed latency of a few frames; frames are processed once their state is final.

>>> live = LiveReconstructor(rate=480.0)                    # doctest: +SKIP
>>> for block in source.blocks():                           # doctest: +SKIP
...     live.push(block.t, block.diodes, block.fsr)
>>> model = live.finish()                                   # an ObjectModel with method "live"
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import scipy.linalg as sla

from ..calibration import DEFAULT_OFFSETS, contact_points
from ..errors import EstimationError
from ..geometry import (
    FIT_OK,
    hat,
    inverse_pose,
    pose_between,
    rigid_fit_batch,
    se3_exp,
    se3_log,
    se3_right_jacobian_inv,
    so3_exp,
)
from ..layout import FINGERS, HANDS, NAIL, RIGID_ROLES, WRIST
from ..model import GraspEstimate, ObjectModel, SolverReport
from .graph import GraphParams, pivots, shift_model

__all__ = ["LiveParams", "OnlineTimeline", "GivenTimeline", "LiveReconstructor", "LiveStats", "estimate_live",
           "sighting_terms", "cv_terms"]

N_RIGID = len(RIGID_ROLES)
THUMB = 0


@dataclasses.dataclass(frozen=True)
class LiveParams:
    """Parameters of the live estimator (SI units).

    - ``graph``: the model's parameters, shared with the batch graph solve (``sigma``, ``robust_k``,
      ``outlier_gate``, ``accel_psd``, ``drift`` and its prior, ``centre``, ``min_sightings``, the contact
      covariance settings); the default is the batch's default model (module docstring).
    - ``batch_seconds``: stream seconds per window solve (latency vs. Python overhead per frame).
    - ``first_estimate_jacobians``: the lever arms of the sighting Jacobians of a diode that is already in the
      prior are taken at its estimate when it entered the prior (first-estimate Jacobians), so that new frames
      add no spurious information along the object-frame gauge that the prior alone carries.
    - ``iterations``: Gauss-Newton iterations per window at most; ``step_tol``: stop when the largest step
      component is below this (rad or m).
    - front end: ``fsr_on`` / ``fsr_off`` hysteresis thresholds (FSR units; one number for every channel, or
      ``[2, 5]`` per hand and finger, e.g. the ones :func:`~dualgrasp_fg.timeline.contact_thresholds` derives
      from an earlier recording of the same gloves — :meth:`with_thresholds_of`; ``inf``: a channel that never
      touches), ``contact_min_frames`` (a contact change must last that long), ``grasp_min_frames`` (same for
      a hand's grasp state).
    - ``pivot_wait``: with drift knots, a grasp's drift pivot is taken once its thumb and every contacting nail
      have been seen, or after this many seconds with what has been seen (its drift is off until then).
    """

    graph: GraphParams = dataclasses.field(default_factory=GraphParams)
    batch_seconds: float = 0.1
    iterations: int = 5
    first_estimate_jacobians: bool = True
    step_tol: float = 1e-7
    fsr_on: Any = 0.3
    fsr_off: Any = 0.15
    contact_min_frames: int = 5
    grasp_min_frames: int = 24
    pivot_wait: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.graph, GraphParams):
            raise EstimationError(f"LiveParams.graph must be a GraphParams, got {type(self.graph).__name__}")
        for name in ("batch_seconds", "step_tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise EstimationError(f"LiveParams.{name} must be a positive number, got {v}")
        if not (np.isfinite(self.pivot_wait) and self.pivot_wait >= 0):
            raise EstimationError(f"LiveParams.pivot_wait must be a number of seconds >= 0, got {self.pivot_wait}")
        on, off = self.thresholds()
        if np.any(np.isnan(on)) or np.any(np.isnan(off)):
            raise EstimationError("LiveParams: fsr_on/fsr_off must be numbers (inf for a channel that never touches)")
        if np.any(off > on):
            h, f = np.argwhere(off > on)[0]
            raise EstimationError(f"LiveParams: fsr_off ({off[h, f]}) must not exceed fsr_on ({on[h, f]}) "
                                  f"({HANDS[h]} {FINGERS[f]})")
        for name in ("iterations", "contact_min_frames", "grasp_min_frames"):
            if int(getattr(self, name)) < 1:
                raise EstimationError(f"LiveParams.{name} must be at least 1")

    def thresholds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(on, off)`` ``[2, 5]`` per hand and finger."""
        try:
            on = np.broadcast_to(np.asarray(self.fsr_on, dtype=float), (2, len(FINGERS))).copy()
            off = np.broadcast_to(np.asarray(self.fsr_off, dtype=float), (2, len(FINGERS))).copy()
        except (TypeError, ValueError):
            raise EstimationError(f"LiveParams: fsr_on/fsr_off must be numbers or [2, 5] arrays (hand, finger), got "
                                  f"{np.shape(self.fsr_on)} and {np.shape(self.fsr_off)}") from None
        return on, off

    def with_thresholds_of(self, rec_or_session, contact_params=None) -> "LiveParams":
        """These parameters with the FSR thresholds the batch front end derives from ``rec_or_session`` (a
        Recording or CalibrationSession of the same gloves; :func:`dualgrasp_fg.timeline.contact_thresholds`:
        Otsu's split of each channel into rest and pressed, so raw-count gloves need no hand-set numbers). A
        channel that never touched in that recording gets the median thresholds of the channels that did."""
        from ..timeline import contact_thresholds

        th = contact_thresholds(rec_or_session, contact_params)
        on, off = np.array(th.on, float), np.array(th.off, float)
        seen = np.isfinite(on) & np.isfinite(off)
        if not seen.any():
            raise EstimationError("LiveParams.with_thresholds_of: no FSR channel of that recording ever touches; "
                                  "derive the thresholds from a recording with contacts, or give --fsr-on/--fsr-off")
        # a channel that never touched there: the median thresholds of those that did (same gloves, similar
        # sensors) rather than "never touches", which would hide every contact of that finger here
        on[~seen], off[~seen] = np.median(on[seen]), np.median(off[seen])
        as_rows = lambda a: tuple(tuple(float(x) for x in row) for row in a)  # noqa: E731
        return dataclasses.replace(self, fsr_on=as_rows(on), fsr_off=as_rows(off))

    @property
    def latency_frames(self) -> int:
        """Frames between a frame's arrival and its processing (the front end's decisions are final then)."""
        return (self.contact_min_frames - 1) + (self.grasp_min_frames - 1)


# -- the causal front end -------------------------------------------------------------------------------------

class _Debounce:
    """Boolean channels whose confirmed state changes only after the raw state held ``m`` frames; the change
    is dated back to the start of that run, so frame ``i`` is final once frame ``i + m - 1`` is seen."""

    def __init__(self, n: int, m: int):
        self.m = m
        self.state = np.zeros(n, bool)
        self.run_start = np.full(n, -1, np.int64)
        self.out: list[np.ndarray] = []  # confirmed states of every frame seen so far
        self.n = 0

    def step(self, raw: np.ndarray) -> None:
        i = self.n
        self.out.append(self.state.copy())
        diff = raw != self.state
        self.run_start[~diff] = -1
        new = diff & (self.run_start < 0)
        self.run_start[new] = i
        flip = diff & (i - self.run_start + 1 >= self.m)
        for c in np.flatnonzero(flip):
            s = int(self.run_start[c])
            for j in range(s, i + 1):
                self.out[j][c] = raw[c]
            self.state[c] = raw[c]
            self.run_start[c] = -1
        self.n += 1

    def final_upto(self) -> int:
        """Frames ``[0, final_upto)`` have their final state."""
        pending = self.run_start[self.run_start >= 0]
        return int(pending.min()) if pending.size else self.n


class OnlineTimeline:
    """Causal contacts and grasp states (eqs. 1–2, assumption A5) as FSR frames arrive.

    :meth:`push` takes ``[k, 2, 5]`` readings; :attr:`final` is the number of frames whose per-finger contact
    and per-hand grasp states (:meth:`contact`, :meth:`grasping`) are final.
    """

    def __init__(self, params: LiveParams):
        self.p = params
        on, off = params.thresholds()
        self._on, self._off = on.ravel(), off.ravel()
        self._raw = np.zeros(2 * len(FINGERS), bool)
        self.contacts = _Debounce(2 * len(FINGERS), params.contact_min_frames)
        self.grasps = _Debounce(2, params.grasp_min_frames)
        self._n_grasp_in = 0

    def push(self, fsr: np.ndarray) -> None:
        fsr = np.asarray(fsr, float).reshape(-1, 2 * len(FINGERS))
        for row in fsr:
            self._raw = np.where(row > self._on, True, np.where(row < self._off, False, self._raw))
            self.contacts.step(self._raw)
        # grasp states are computed from final contact states only
        upto = self.contacts.final_upto()
        while self._n_grasp_in < upto:
            c = self.contacts.out[self._n_grasp_in].reshape(2, len(FINGERS))
            self.grasps.step(c[:, THUMB] & (c[:, 1:].sum(axis=1) >= 3))
            self._n_grasp_in += 1

    @property
    def final(self) -> int:
        return min(self.grasps.final_upto(), self._n_grasp_in)

    def contact(self, i: int) -> np.ndarray:
        return self.contacts.out[i].reshape(2, len(FINGERS))

    def grasping(self, i: int) -> np.ndarray:
        return self.grasps.out[i]

    def flush(self) -> None:
        """At the end of a stream: take pending changes as they are (frames after the last one are unknown)."""
        self.contacts.run_start[:] = -1
        upto = self.contacts.n
        while self._n_grasp_in < upto:
            c = self.contacts.out[self._n_grasp_in].reshape(2, len(FINGERS))
            self.grasps.step(c[:, THUMB] & (c[:, 1:].sum(axis=1) >= 3))
            self._n_grasp_in += 1
        self.grasps.run_start[:] = -1


class GivenTimeline:
    """A front end that replays a known :class:`~dualgrasp_fg.timeline.Timeline` (e.g. the batch front end's
    on the same recording) instead of deciding contacts causally: for comparing the live estimator with the
    batch solve on the same grasp periods, and for recordings whose timeline was checked by hand."""

    def __init__(self, timeline):
        contacts = np.asarray(timeline.contacts, bool)
        self._contacts = contacts
        self._grasping = np.zeros((contacts.shape[0], 2), bool)
        for g in timeline.grasps:
            self._grasping[g.start:g.end, g.hand] = True
        t = np.asarray(timeline.times, float)
        self._durations = {(g.hand, g.start): float(t[g.end - 1] - t[g.start]) for g in timeline.grasps}
        self._n = 0

    def grasp_duration(self, hand: int, start: int) -> float | None:
        """Seconds from the first to the last frame of the grasp of ``hand`` that starts at frame ``start``
        (known in advance), or None."""
        return self._durations.get((hand, start))

    def push(self, fsr: np.ndarray) -> None:
        self._n = min(self._n + np.asarray(fsr).shape[0], self._contacts.shape[0])

    @property
    def final(self) -> int:
        return self._n

    def contact(self, i: int) -> np.ndarray:
        return self._contacts[i]

    def grasping(self, i: int) -> np.ndarray:
        return self._grasping[i]

    def flush(self) -> None:
        pass


# -- the factors, vectorised ------------------------------------------------------------------------------------

def drift_sighting_terms(T: np.ndarray, P: np.ndarray, si: np.ndarray, sj: np.ndarray, z: np.ndarray,
                         theta: np.ndarray, centroid: np.ndarray, axis: np.ndarray, sigma: float,
                         robust_k: float | None, gate: float | None = None, jacobians: bool = True,
                         P_jac: np.ndarray | None = None):
    """The sighting factors of a window with the hand's drift (the batch graph's model), whitened.

    A sighting ``z`` of diode ``p`` (object frame at the grasp's start) predicts
    ``T (c + Exp(theta u) (p - c))``: the hand turned by the drift angle ``theta`` about its pivot axis ``u``
    through ``c`` (:mod:`dualgrasp_fg.estimate.graph`, ``graph.sighting_factor``).

    Parameters
    ----------
    T : (n_p, 4, 4) poses ``world_T_object``; P : (n_d, 3) diode positions (object frame, m).
    si, sj : (S,) int, the pose and the diode of each sighting; z : (S, 3) its world position (m).
    theta : (S,) drift angle of each sighting (rad; interpolated between its grasp's knots by the caller).
    centroid, axis : (S, 3) the pivot ``c`` (m, object frame) and unit axis ``u`` of each sighting's grasp.
    sigma : mocap noise (m); robust_k : Huber threshold on the whitened distance (None: least squares);
    gate : sightings farther than this many sigmas get weight 0 (None: none).
    P_jac : (n_d, 3), optional: the diode positions at which the lever arms of the pose and drift Jacobians are
    taken (the first-estimate Jacobians of the live window; default ``P``).

    Returns
    -------
    e : (S, 3) whitened residuals; w : (S,) IRLS weights (Huber, 0 when gated);
    Jx : (S, 3, 6) ``∂e/∂xi`` for ``T <- T Exp(xi)``, Pose3 tangent order (rotation, translation):
    ``[-R hat(q), R] / sigma`` with ``q = c + Exp(theta u)(p - c)``; Jp : (S, 3, 3) ``∂e/∂p = R Exp(theta u) / sigma``;
    Jt : (S, 3) ``∂e/∂theta = R Exp(theta u) (u x (p - c)) / sigma``; cost : 0.5 Σ whitened² with the Huber loss
    in place of the square (the value of gtsam's ``noiseModel.Robust`` factors).
    """
    R = T[si, :3, :3]
    p = P[sj]
    Ra = so3_exp(theta[:, None] * axis)
    q = centroid + np.einsum("sij,sj->si", Ra, p - centroid)
    e = (np.einsum("sij,sj->si", R, q) + T[si, :3, 3] - z) / sigma
    n = np.linalg.norm(e, axis=1)
    if robust_k is None:
        w = np.ones_like(n)
        rho = 0.5 * n * n
    else:
        k = float(robust_k)
        inside = n <= k
        w = np.where(inside, 1.0, k / np.maximum(n, 1e-300))
        rho = np.where(inside, 0.5 * n * n, k * n - 0.5 * k * k)
    if gate is not None:
        out = n > gate
        w = np.where(out, 0.0, w)
        rho = np.where(out, 0.0, rho)
    if not jacobians:
        return e, w, None, None, None, float(rho.sum())
    pj = p if P_jac is None else P_jac[sj]
    RRa = R @ Ra
    qj = centroid + np.einsum("sij,sj->si", Ra, pj - centroid)
    Jx = np.concatenate([-R @ hat(qj), R], axis=2) / sigma
    Jp = RRa / sigma
    Jt = np.einsum("sij,sj->si", RRa, np.cross(axis, pj - centroid)) / sigma
    return e, w, Jx, Jp, Jt, float(rho.sum())


def sighting_terms(T: np.ndarray, P: np.ndarray, si: np.ndarray, sj: np.ndarray, z: np.ndarray, sigma: float,
                   robust_k: float | None, gate: float | None = None, jacobians: bool = True,
                   P_jac: np.ndarray | None = None):
    """The sighting factors (eq. 4's correspondences) without drift, ``z = T p + N(0, sigma² I)``, whitened.

    The arguments and the returns ``(e, w, Jx, Jp, cost)`` are those of :func:`drift_sighting_terms` with
    ``theta = 0`` (``Jx = [-R hat(p), R] / sigma``, ``Jp = R / sigma``).
    """
    S = np.shape(si)[0]
    e, w, Jx, Jp, _, cost = drift_sighting_terms(T, P, si, sj, z, np.zeros(S), np.zeros((S, 3)),
                                                 np.tile([0.0, 0.0, 1.0], (S, 1)), sigma, robust_k, gate,
                                                 jacobians, P_jac)
    return e, w, Jx, Jp, cost


def cv_terms(T: np.ndarray, t: np.ndarray, ks: np.ndarray, accel_psd, jacobians: bool = True):
    """The constant-velocity (WNOA) prior on the triples ``(k-1, k, k+1)``, ``k`` in ``ks``, whitened.

    ``r = Log(T_k^-1 T_{k+1}) / dt_b - Log(T_{k-1}^-1 T_k) / dt_a``, ``~ N(0, Qc (dt_a + dt_b) / 3)`` with
    ``Qc = diag(accel_psd)`` (rotation, translation; the batch graph's factor, ``graph.constant_velocity_factor``).
    Returns ``r (m, 6)`` and the Jacobians ``J0, J1, J2 (m, 6, 6)`` with respect to the three poses' right
    retractions, all whitened, and the cost ``0.5 Σ r²``.
    """
    q = np.repeat(np.asarray(accel_psd, dtype=np.float64), 3)
    dta = t[ks] - t[ks - 1]
    dtb = t[ks + 1] - t[ks]
    pa = se3_log(pose_between(T[ks - 1], T[ks]))
    pb = se3_log(pose_between(T[ks], T[ks + 1]))
    inv_sig = 1.0 / np.sqrt(q[None, :] * (dta + dtb)[:, None] / 3.0)
    r = (pb / dtb[:, None] - pa / dta[:, None]) * inv_sig
    if not jacobians:
        return r, None, float(0.5 * np.sum(r * r))
    Ja = se3_right_jacobian_inv(pa)
    Jna = se3_right_jacobian_inv(-pa)
    Jb = se3_right_jacobian_inv(pb)
    Jnb = se3_right_jacobian_inv(-pb)
    s = inv_sig[:, :, None]
    J0 = Jna / dta[:, None, None] * s
    J1 = (-Jnb / dtb[:, None, None] - Ja / dta[:, None, None]) * s
    J2 = Jb / dtb[:, None, None] * s
    return r, (J0, J1, J2), float(0.5 * np.sum(r * r))


@dataclasses.dataclass
class _Prior:
    """A Gaussian prior in information form on the carried poses (the first ``n_pose`` window poses), the
    diodes ``keys`` and the drift knots ``kkeys``: cost ``g·dx + 0.5 dx·H·dx`` with
    ``dx = (Log(T0^-1 T) per pose, p - p0 per diode, theta - theta0 per knot)``."""

    T0: np.ndarray          # (n_pose, 4, 4)
    keys: list              # diode keys, in dof order after the poses
    P0: np.ndarray          # (len(keys), 3)
    H: np.ndarray
    g: np.ndarray
    kkeys: list = dataclasses.field(default_factory=list)   # knot keys (grasp id, knot), after the diodes
    K0: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))


@dataclasses.dataclass
class _Drift:
    """The drift model of one window: each sighting's two knots (window knot index, -1 for a knot fixed at 0 —
    knot 0 of a grasp — or a grasp without drift), its interpolation weight ``alpha`` and its grasp's pivot
    ``c, u``; and the drift prior's pairs ``theta_b - a theta_a ~ N(0, var)`` (``ia = -1``: ``theta_a = 0``)."""

    ka: np.ndarray      # (S,)
    kb: np.ndarray      # (S,)
    alpha: np.ndarray   # (S,)
    c: np.ndarray       # (S, 3)
    u: np.ndarray       # (S, 3)
    ia: np.ndarray      # (m,)
    ib: np.ndarray      # (m,)
    a: np.ndarray       # (m,)
    var: np.ndarray     # (m,)

    @staticmethod
    def none(S: int) -> "_Drift":
        e = np.zeros(0, np.int64)
        return _Drift(np.full(S, -1, np.int64), np.full(S, -1, np.int64), np.zeros(S), np.zeros((S, 3)),
                      np.tile([0.0, 0.0, 1.0], (S, 1)), e, e, np.zeros(0), np.zeros(0))

    def theta(self, K: np.ndarray) -> np.ndarray:
        Kx = np.append(K, 0.0)  # index -1 -> 0
        return (1.0 - self.alpha) * Kx[self.ka] + self.alpha * Kx[self.kb]

    def prior_terms(self, K: np.ndarray):
        """Residuals ``r = theta_b - a theta_a`` ``(m,)`` and the cost ``0.5 Σ r² / var``."""
        Kx = np.append(K, 0.0)
        r = Kx[self.ib] - self.a * Kx[self.ia]
        return r, float(0.5 * np.sum(r * r / self.var)) if r.size else 0.0


class _Window:
    """One window problem: poses ``T (n_p)`` at times ``t``, diodes ``P (n_d)``, drift knots ``K (n_k)``,
    sightings, the prior on the first ``n_carry`` poses and some diodes and knots, the constant-velocity triples
    whose last pose is new, the drift prior's new pairs, and poses ``fixed`` exactly (the gauge). Unknowns in
    the order poses (6 each), diodes (3 each), knots (1 each)."""

    def __init__(self, T, t, P, K, si, sj, z, drift: _Drift, prior: _Prior | None, prior_dofs, n_carry, fixed,
                 gp: GraphParams, P_fej: np.ndarray | None = None):
        self.T, self.t, self.P, self.K = T, t, P, K
        self.P_fej = P_fej  # (n_d, 3) with NaN rows: diodes without a first estimate yet
        self.si, self.sj, self.z = si, sj, z
        self.drift = drift
        self.prior, self.prior_dofs = prior, prior_dofs
        self.n_p, self.n_d, self.n_k = T.shape[0], P.shape[0], K.shape[0]
        self.ks = np.arange(max(1, n_carry - 1), self.n_p - 1)
        self.fixed_dofs = (6 * np.asarray(sorted(fixed), dtype=np.int64)[:, None] + np.arange(6)).ravel()
        self.gp = gp

    @property
    def n(self) -> int:
        return 6 * self.n_p + 3 * self.n_d + self.n_k

    def _prior_dx(self, T, P, K):
        pr = self.prior
        npose = pr.T0.shape[0]
        dxp = se3_log(pose_between(pr.T0, T[:npose])) if npose else np.zeros((0, 6))
        nd = len(pr.keys)
        dxd = P[:nd] - pr.P0               # the prior's diodes and knots come first in the window's order
        dxk = K[:len(pr.kkeys)] - pr.K0
        return dxp, np.concatenate([dxp.ravel(), dxd.ravel(), dxk])

    def _sightings(self, T, P, K, gate, jacobians=True):
        gp, dr = self.gp, self.drift
        Pj = None
        if jacobians and self.P_fej is not None:
            Pj = np.where(np.isfinite(self.P_fej), self.P_fej, P)
        return drift_sighting_terms(T, P, self.si, self.sj, self.z, dr.theta(K), dr.c, dr.u, gp.sigma, gp.robust_k,
                                    gate, jacobians, Pj)

    def cost(self, T, P, K, gate) -> float:
        c = self._sightings(T, P, K, gate, jacobians=False)[5] if self.si.size else 0.0
        if self.ks.size:
            c += cv_terms(T, self.t, self.ks, self.gp.accel_psd, jacobians=False)[2]
        c += self.drift.prior_terms(K)[1]
        if self.prior is not None:
            _, dx = self._prior_dx(T, P, K)
            c += float(self.prior.g @ dx + 0.5 * dx @ self.prior.H @ dx)
        return c

    def system(self, T, P, K, gate):
        """Gauss-Newton information ``H (n, n)`` and gradient ``g (n)`` at ``(T, P, K)``, and the cost."""
        gp, dr = self.gp, self.drift
        n_p, n_d, n_k = self.n_p, self.n_d, self.n_k
        nx = 6 * n_p
        nk0 = nx + 3 * n_d                 # first knot dof
        H = np.zeros((self.n, self.n))
        g = np.zeros(self.n)
        H4 = np.zeros((n_p, 6, n_p, 6))
        gx = np.zeros((n_p, 6))
        cost = 0.0
        if self.si.size:
            e, w, Jx, Jp, Jt, c = self._sightings(T, P, K, gate)
            cost += c
            wJx = Jx * w[:, None, None]
            wJp = Jp * w[:, None, None]
            hxx = np.zeros((n_p, 6, 6))
            np.add.at(hxx, self.si, np.swapaxes(wJx, 1, 2) @ Jx)
            ar = np.arange(n_p)
            H4[ar, :, ar, :] += hxx
            np.add.at(gx, self.si, np.einsum("sai,sa->si", wJx, e))
            hpp = np.zeros((n_d, 3, 3))
            np.add.at(hpp, self.sj, np.swapaxes(wJp, 1, 2) @ Jp)
            gpd = np.zeros((n_d, 3))
            np.add.at(gpd, self.sj, np.einsum("sai,sa->si", wJp, e))
            hxp = np.zeros((n_p * n_d, 6, 3))
            np.add.at(hxp, self.si * n_d + self.sj, np.swapaxes(wJx, 1, 2) @ Jp)
            B = hxp.reshape(n_p, n_d, 6, 3).transpose(0, 2, 1, 3).reshape(nx, 3 * n_d)
            H[:nx, nx:nk0] = B
            H[nx:nk0, :nx] = B.T
            dd = nx + 3 * np.arange(n_d)
            for a in range(3):
                for b in range(3):
                    H[dd + a, dd + b] = hpp[:, a, b]
            g[nx:nk0] = gpd.ravel()
            if n_k:
                # the drift knots: theta = (1 - alpha) theta_a + alpha theta_b
                xt = np.einsum("sai,sa->si", wJx, Jt)           # (S, 6) J_x^T J_theta
                pt = np.einsum("sai,sa->si", wJp, Jt)           # (S, 3) J_p^T J_theta
                tt = w * np.sum(Jt * Jt, axis=1)                # (S,)
                te = w * np.sum(Jt * e, axis=1)                 # (S,)
                hxk = np.zeros((n_p, n_k + 1, 6))
                hpk = np.zeros((n_d, n_k + 1, 3))
                hkk = np.zeros((n_k + 1, n_k + 1))
                gk = np.zeros(n_k + 1)
                kk = (dr.ka, dr.kb)
                bb = (1.0 - dr.alpha, dr.alpha)
                for j in range(2):
                    np.add.at(hxk, (self.si, kk[j]), bb[j][:, None] * xt)
                    np.add.at(hpk, (self.sj, kk[j]), bb[j][:, None] * pt)
                    np.add.at(gk, kk[j], bb[j] * te)
                    for l in range(2):
                        np.add.at(hkk, (kk[j], kk[l]), bb[j] * bb[l] * tt)
                Bxk = hxk[:, :n_k].transpose(0, 2, 1).reshape(nx, n_k)
                Bpk = hpk[:, :n_k].transpose(0, 2, 1).reshape(3 * n_d, n_k)
                H[:nx, nk0:] = Bxk
                H[nk0:, :nx] = Bxk.T
                H[nx:nk0, nk0:] = Bpk
                H[nk0:, nx:nk0] = Bpk.T
                H[nk0:, nk0:] = hkk[:n_k, :n_k]
                g[nk0:] = gk[:n_k]
        if self.ks.size:
            r, Js, c = cv_terms(T, self.t, self.ks, gp.accel_psd)
            cost += c
            for a in range(3):
                ia = self.ks - 1 + a
                gx[ia] += np.einsum("mri,mr->mi", Js[a], r)
                for b in range(3):
                    H4[ia, :, self.ks - 1 + b, :] += np.swapaxes(Js[a], 1, 2) @ Js[b]
        H[:nx, :nx] = H4.reshape(nx, nx)
        g[:nx] = gx.ravel()
        if dr.ib.size:
            # the drift prior (OU AR(1) or random walk between knots): r = theta_b - a theta_a ~ N(0, var)
            r, c = dr.prior_terms(K)
            cost += c
            L = 1.0 / dr.var
            hk = np.zeros((n_k + 1, n_k + 1))
            gk = np.zeros(n_k + 1)
            np.add.at(gk, dr.ib, L * r)
            np.add.at(gk, dr.ia, -dr.a * L * r)
            np.add.at(hk, (dr.ib, dr.ib), L)
            np.add.at(hk, (dr.ia, dr.ia), dr.a ** 2 * L)
            np.add.at(hk, (dr.ia, dr.ib), -dr.a * L)
            np.add.at(hk, (dr.ib, dr.ia), -dr.a * L)
            H[nk0:, nk0:] += hk[:n_k, :n_k]
            g[nk0:] += gk[:n_k]
        if self.prior is not None:
            pr = self.prior
            dxp, dx = self._prior_dx(T, P, K)
            J = np.eye(dx.size)
            for k in range(dxp.shape[0]):
                J[6 * k:6 * k + 6, 6 * k:6 * k + 6] = se3_right_jacobian_inv(dxp[k])
            Hd = J.T @ pr.H @ J
            idx = self.prior_dofs
            H[np.ix_(idx, idx)] += Hd
            g[idx] += J.T @ (pr.g + pr.H @ dx)
            cost += float(pr.g @ dx + 0.5 * dx @ pr.H @ dx)
        f = self.fixed_dofs
        if f.size:
            H[f, :] = 0.0
            H[:, f] = 0.0
            H[f, f] = 1.0
            g[f] = 0.0
        return H, g, cost

    def _step(self, T, P, K, d, lam):
        nx, nk0 = 6 * self.n_p, 6 * self.n_p + 3 * self.n_d
        return (T @ se3_exp(lam * d[:nx].reshape(-1, 6)), P + lam * d[nx:nk0].reshape(-1, 3),
                K + lam * d[nk0:])

    def solve(self, iterations: int, step_tol: float):
        """Gauss-Newton with IRLS weights and step halving; the outlier gate from the second iteration on.
        Returns ``(T, P, K, H, g, cost, iterations)`` with ``H, g`` at the solution."""
        T, P, K = self.T, self.P, self.K
        gate = None
        it = 0
        for it in range(1, iterations + 1):
            H, g, c0 = self.system(T, P, K, gate)
            d = _spd_solve(H, -g)
            lam = 1.0
            for _ in range(6):
                Tn, Pn, Kn = self._step(T, P, K, d, lam)
                c1 = self.cost(Tn, Pn, Kn, gate)
                if c1 <= c0 + 1e-12 * abs(c0):
                    break
                lam *= 0.5
            else:
                Tn, Pn, Kn, c1 = T, P, K, c0
            T, P, K = Tn, Pn, Kn
            small = lam * np.max(np.abs(d), initial=0.0) < step_tol
            flat = c0 - c1 <= self.gp.rel_tol * max(c0, 1e-300)
            if (small or flat) and (gate is not None or self.gp.outlier_gate is None):
                # converged: the information of this last linearisation, its gradient moved to the solution
                return T, P, K, H, g + lam * (H @ d), c1, it
            gate = self.gp.outlier_gate
        H, g, cost = self.system(T, P, K, gate)
        return T, P, K, H, g, cost, it


_BLAS_SETTERS: list | None = None


def _blas_thread_setters() -> list:
    """``openblas_set_num_threads_local`` of every OpenBLAS loaded in this process (numpy's and scipy's)."""
    global _BLAS_SETTERS
    if _BLAS_SETTERS is None:
        found = []
        try:
            with open("/proc/self/maps") as fh:
                paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ".so" in ln})
        except OSError:
            paths = []
        for path in paths:
            try:
                f = ctypes.CDLL(path).openblas_set_num_threads_local
            except (OSError, AttributeError):
                continue
            f.argtypes = [ctypes.c_int]
            f.restype = ctypes.c_int
            found.append(f)
        _BLAS_SETTERS = found
    return _BLAS_SETTERS


@contextlib.contextmanager
def single_threaded_blas():
    """Run the block with OpenBLAS single-threaded in this thread (restored afterwards).

    The window problems are small (a few hundred unknowns); on this project's 2-core machine under load,
    OpenBLAS's threads wait on each other: a 348 x 348 Cholesky took 350-520 ms with its default threads and
    2-5 ms single-threaded (measured with the load at 5). A no-op where OpenBLAS is not found.
    """
    setters = _blas_thread_setters()
    old = [f(1) for f in setters]
    try:
        yield
    finally:
        for f, o in zip(setters, old):
            f(o)


def _spd_solve(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return sla.cho_solve(sla.cho_factor(H, check_finite=False), b, check_finite=False)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(H, b, rcond=None)[0]


def _marginalise(H: np.ndarray, g: np.ndarray, keep: np.ndarray):
    """Schur complement: the information ``(H_kk - H_km H_mm^-1 H_mk, g_k - H_km H_mm^-1 g_m)`` on ``keep``."""
    m = np.setdiff1d(np.arange(H.shape[0]), keep)
    Hkk = H[np.ix_(keep, keep)]
    if m.size == 0:
        return Hkk, g[keep]
    Hkm = H[np.ix_(keep, m)]
    try:
        fac = sla.cho_factor(H[np.ix_(m, m)], check_finite=False)
        X = sla.cho_solve(fac, np.column_stack([Hkm.T, g[m]]), check_finite=False)
    except np.linalg.LinAlgError:
        X = np.linalg.lstsq(H[np.ix_(m, m)], np.column_stack([Hkm.T, g[m]]), rcond=None)[0]
    Hk = Hkk - Hkm @ X[:, :-1]
    gk = g[keep] - Hkm @ X[:, -1]
    return 0.5 * (Hk + Hk.T), gk


def _cov_blocks(H: np.ndarray, dofs: np.ndarray) -> np.ndarray:
    """Rows/columns ``dofs`` of ``H^-1``."""
    E = np.zeros((H.shape[0], dofs.size))
    E[dofs, np.arange(dofs.size)] = 1.0
    return _spd_solve(H, E)[dofs]


# -- the reconstructor ----------------------------------------------------------------------------------------

@dataclasses.dataclass
class _Grasp:
    id: int
    hand: int
    start: int
    end: int | None = None
    t_start: float = float("nan")
    t_end: float = float("nan")
    contact_counts: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(len(FINGERS), np.int64))
    frames: int = 0
    wrist_sum: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    wrist_n: int = 0
    knot_dt: float = float("nan")       # seconds between the grasp's drift knots
    pivot_c: np.ndarray | None = None   # drift pivot centre (object frame of the solve) and unit axis
    pivot_u: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class LiveStats:
    """How the live solve went: ``frames_in`` received, ``frames_processed``, ``held_frames`` (poses),
    ``updates`` (window solves) and their wall times (``update_seconds_mean``/``_max``, ``busy_seconds`` in
    total: everything :meth:`LiveReconstructor.push` spends after the front end), ``window_poses_max`` and
    ``window_dofs_max`` (the bounded problem), ``iterations_mean`` (Gauss-Newton per window), ``problems``."""

    frames_in: int
    frames_processed: int
    held_frames: int
    updates: int
    busy_seconds: float
    update_seconds_mean: float
    update_seconds_max: float
    window_poses_max: int
    window_dofs_max: int
    iterations_mean: float
    grasps: int
    problems: tuple[str, ...]


class LiveReconstructor:
    """Incremental reconstruction of a stream (module docstring).

    Parameters
    ----------
    rate : float
        Nominal frame rate (Hz): a window holds ``round(batch_seconds * rate)`` held frames.
    offsets : (2, 5) array
        Nail-diode-to-contact distances (m), default :data:`~dualgrasp_fg.calibration.DEFAULT_OFFSETS`.
    params : LiveParams
    """

    def __init__(self, rate: float = 480.0, offsets: np.ndarray | None = None, params: LiveParams | None = None,
                 front=None):
        self.p = params or LiveParams()
        self.gp = self.p.graph
        self.rate = float(rate)
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise EstimationError(f"live: the frame rate must be a positive number of Hz, got {rate!r}")
        self.offsets = np.asarray(DEFAULT_OFFSETS if offsets is None else offsets, float)
        if self.offsets.shape != (2, len(FINGERS)):
            raise EstimationError(f"live: offsets must be [2, 5] metres, got {list(self.offsets.shape)}")
        self.batch_frames = max(1, int(round(self.p.batch_seconds * self.rate)))
        self.front = OnlineTimeline(self.p) if front is None else front
        self._t: list[float] = []
        self._d: list[np.ndarray] = []
        self._next = 0
        self._grasps: list[_Grasp] = []
        self._open: dict[int, _Grasp] = {}
        self._pending: list[tuple[int, tuple[int, ...]]] = []  # (frame, open grasp ids) not yet solved
        self._last_held = -1
        self._pose_frames: list[int] = []
        self._pose_t: list[float] = []
        self._poses: list[np.ndarray] = []
        self._dval: dict[int, np.ndarray] = {}   # diode key (8 * grasp + diode) -> object-frame position
        self._dcov: dict[int, np.ndarray] = {}
        self._dcount: dict[int, int] = {}
        self._pfej: dict[int, np.ndarray] = {}   # first estimates of diodes in the prior (their Jacobians' lever arms)
        self._kval: dict[tuple[int, int], float] = {}  # drift knot (grasp id, knot) -> angle (rad)
        self._w0: np.ndarray | None = None       # the solve's world = the recording's world shifted by -w0
        self._prior: _Prior | None = None
        self._final_cov: np.ndarray | None = None
        self._problems: list[str] = []
        self._busy = 0.0
        self._update_times: list[float] = []
        self._iters: list[int] = []
        self._window_max = 0
        self._dofs_max = 0
        self._cost = float("nan")
        self._finished = False

    # -- input ---------------------------------------------------------------------------------------
    def push(self, t: np.ndarray, diodes: np.ndarray, fsr: np.ndarray) -> int:
        """Add ``k`` frames (``t [k]`` s, ``diodes [k, 2, 9, 3]`` m, ``fsr [k, 2, 5]``) and process every frame
        whose front-end state is final; returns the number of frames processed so far."""
        if self._finished:
            raise EstimationError("live: push after finish()")
        t = np.asarray(t, float).reshape(-1)
        k = t.shape[0]
        if k == 0:
            return self._next
        if fsr is None:
            raise EstimationError("live: the live estimator needs FSR readings to find the grasps")
        diodes = np.asarray(diodes, float)
        if diodes.shape != (k, 2, 9, 3):
            raise EstimationError(f"live: expected diodes [k, 2, 9, 3] = [{k}, 2, 9, 3] metres, got {list(diodes.shape)}")
        fsr = np.asarray(fsr, float)
        if fsr.shape != (k, 2, len(FINGERS)):
            raise EstimationError(f"live: expected FSR readings [k, 2, 5] = [{k}, 2, 5], got {list(fsr.shape)}")
        if not np.all(np.diff(t) > 0) or (self._t and t[0] <= self._t[-1]):
            prev = self._t[-1] if self._t else float("-inf")
            raise EstimationError(f"live: frame times must increase; got {t[0]:.6f} s after {prev:.6f} s "
                                  "(restart the live session when the stream restarts)")
        self._t.extend(t.tolist())
        self._d.extend(diodes)
        self.front.push(fsr)
        self._process(self.front.final)
        return self._next

    def _process(self, upto: int) -> None:
        t0 = time.perf_counter()
        while self._next < upto:
            self._frame(self._next)
            self._next += 1
            if len(self._pending) >= self.batch_frames:
                self._solve()
        self._busy += time.perf_counter() - t0

    # -- one frame: grasp bookkeeping (eqs. 1-2) ---------------------------------------------------------
    def _frame(self, i: int) -> None:
        grasping = self.front.grasping(i)
        t = self._t[i]
        for h in range(2):
            if grasping[h] and h not in self._open:
                g = _Grasp(id=len(self._grasps), hand=h, start=i, t_start=t, knot_dt=self._knot_dt(h, i))
                self._grasps.append(g)
                if self._poses or self._pending:
                    if not self._open and self._last_held != i - 1:
                        self._problems.append(
                            f"grasp {g.id} ({HANDS[h]}) at t={t:.3f} s starts after both hands let go: the chain "
                            "breaks here; only the (weak) motion prior carries the object frame across")
                self._open[h] = g
            elif not grasping[h] and h in self._open:
                g = self._open.pop(h)
                g.end, g.t_end = i, self._t[i - 1]
        if not self._open:
            return
        contact = self.front.contact(i)
        for g in self._open.values():
            g.frames += 1
            g.contact_counts += contact[g.hand]
        self._pending.append((i, tuple(g.id for g in self._open.values())))
        self._last_held = i

    # -- one window solve --------------------------------------------------------------------------------
    def _initial_poses(self, D, pl, pslot, keys, z, prev):
        """Per-frame LS fits (eq. 4) of the known diode estimates onto the sightings; frames without three
        known diodes take the previous pose; new diodes are placed by the first frame that sees them."""
        B = D.shape[0]
        known = np.array([k in self._dval for k in keys], bool)

        def fit(sel_frames, use):
            src = np.full((B, 16, 3), np.nan)
            dst = np.full((B, 16, 3), np.nan)
            col = pslot * 8 + keys % 8
            src[pl[use], col[use]] = np.array([self._dval[k] for k in keys[use]]).reshape(-1, 3)
            dst[pl[use], col[use]] = z[use]
            Tf, st = rigid_fit_batch(src[sel_frames], dst[sel_frames])
            return Tf, np.asarray(st) == FIT_OK

        T = np.empty((B, 4, 4))
        allf = np.arange(B)
        Tf, ok = fit(allf, known) if known.any() else (None, np.zeros(B, bool))
        for b in range(B):
            if ok[b]:
                T[b] = Tf[b]
            else:
                T[b] = prev
            prev = T[b]
        gauge = not self._poses
        if gauge:
            T[0] = np.eye(4)
            ok[0] = True
        new = ~known
        if new.any():
            uk, first = np.unique(keys[new], return_index=True)
            s = np.flatnonzero(new)[first]
            Ti = inverse_pose(T[pl[s]])
            pos = np.einsum("sij,sj->si", Ti[:, :3, :3], z[s]) + Ti[:, :3, 3]
            for k, p in zip(uk.tolist(), pos):
                self._dval[k] = p
            bad = np.flatnonzero(~ok)
            if bad.size:
                Tf2, ok2 = fit(bad, np.ones(keys.size, bool))
                T[bad[ok2]] = Tf2[ok2]
        return T

    def _solve(self) -> None:
        if not self._pending:
            return
        with single_threaded_blas():
            self._solve_window()

    def _centre(self, first: int) -> np.ndarray:
        """The batch graph's world shift (``GraphParams.centre``): the centroid of the rigid diodes (both hands)
        in the first held frame that shows any — frame ``first`` on, among the frames received so far (causal:
        it is chosen once, before the first window solve, and the model is mapped back exactly at the end)."""
        rig = list(RIGID_ROLES)
        for i in range(first, len(self._d)):
            z = self._d[i][:, rig].reshape(-1, 3)
            z = z[np.all(np.isfinite(z), axis=1)]
            if len(z):
                return z.mean(axis=0)
        return np.zeros(3)

    def _knot_dt(self, hand: int, start: int) -> float:
        """Seconds between a new grasp's knots: ``drift_interval``; where the front end knows the grasp's end in
        advance (:class:`GivenTimeline`), the batch graph's spacing ``duration / ceil(duration / drift_interval)``
        (its knots evenly over the grasp, the last one at its end)."""
        ivl = float(self.gp.drift_interval)
        dur = getattr(self.front, "grasp_duration", lambda h, i: None)(hand, start)
        if dur is None or not dur > 0:
            return ivl
        return dur / max(1, int(np.ceil(dur / ivl - 1e-9)))

    def _drift_coeffs(self, dt: float | None = None) -> tuple[float, float]:
        """``(a, var)`` of the drift prior between consecutive knots ``dt`` apart (default ``drift_interval``):
        ``theta_b = a theta_a + w``, ``w ~ N(0, var)`` (``_graph_core.drift_pairs``: OU AR(1) or random walk)."""
        gp = self.gp
        dt = float(gp.drift_interval if dt is None else dt)
        if gp.drift_model == "ou":
            a = float(np.exp(-dt / gp.drift_tau))
            return a, float(gp.drift_amplitude ** 2 * (1.0 - a * a))
        return 1.0, float(gp.drift_rate ** 2 * dt)

    def _set_pivot(self, g: _Grasp, shape8: np.ndarray) -> None:
        """The grasp's drift pivot (``graph.pivots``: thumb nail -> mean of the other contacting nails, through
        their middle), from its diode estimates after its first window; left unset while fewer than two of its
        diodes are known."""
        known = np.isfinite(shape8[:, 0])
        mask = g.contact_counts * 2 > max(g.frames, 1)
        nails = known[:5] & mask
        complete = bool(nails[THUMB] and nails[1:].any() and not np.any(mask & ~known[:5]))
        # wait (the grasp's drift stays off) until every contacting nail has been seen, at most pivot_wait seconds
        if known.sum() < 2 or (not complete and g.frames < self.p.pivot_wait * self.rate):
            return
        tl = SimpleNamespace(grasps=[SimpleNamespace(finger_mask=mask)])
        C, U = pivots(tl, [shape8])
        g.pivot_c, g.pivot_u = C[0], U[0]

    def _solve_window(self) -> None:
        t0 = time.perf_counter()
        pend, self._pending = self._pending, []
        F = np.array([i for i, _ in pend], np.int64)
        B = F.size
        tt = np.array([self._t[i] for i in F])
        if self._w0 is None:
            self._w0 = self._centre(int(F[0])) if self.gp.centre else np.zeros(3)
        D = np.array([self._d[i] for i in F]) - self._w0            # the solve's (centred) world
        pl, pslot, pg = [], [], []
        for b, (_, gids) in enumerate(pend):
            for s, gid in enumerate(gids):
                pl.append(b)
                pslot.append(s)
                pg.append(gid)
        pl, pslot, pg = np.array(pl), np.array(pslot), np.array(pg)
        hands = np.array([self._grasps[g].hand for g in pg])
        Z = D[pl, hands, :N_RIGID]                                  # [pairs, 8, 3]
        pair, slot = np.nonzero(np.isfinite(Z[..., 0]))
        z = Z[pair, slot]
        keys = pg[pair] * N_RIGID + slot
        uk, cnt = np.unique(keys, return_counts=True)
        for k, c in zip(uk.tolist(), cnt.tolist()):
            self._dcount[k] = self._dcount.get(k, 0) + c

        pr = self._prior
        n_carry = pr.T0.shape[0] if pr is not None else 0
        prev = self._poses[-1] if self._poses else np.eye(4)
        Tnew = self._initial_poses(D, pl[pair], pslot[pair], keys, z, prev)
        wkeys = list(pr.keys) if pr is not None else []
        have = set(wkeys)
        for k in uk.tolist():
            if k not in have:
                wkeys.append(k)
                have.add(k)
        kidx = {k: j for j, k in enumerate(wkeys)}
        n_p = n_carry + B
        T = np.concatenate([np.array(self._poses[len(self._poses) - n_carry:]).reshape(n_carry, 4, 4), Tnew])
        tw = np.concatenate([np.array(self._pose_t[len(self._pose_t) - n_carry:]), tt])
        P = np.array([self._dval[k] for k in wkeys]).reshape(-1, 3)
        si = n_carry + pl[pair]
        sj = np.array([kidx[k] for k in keys.tolist()], np.int64)
        base = len(self._poses) - n_carry          # global index of window pose 0
        fixed = [0 - base] if base <= 0 < base + n_p else []
        P_fej = None
        if self.p.first_estimate_jacobians:
            P_fej = np.array([self._pfej.get(k, (np.nan,) * 3) for k in wkeys], float).reshape(-1, 3)

        # the drift: each (frame, grasp) pair's knot interval and weight (knots every drift_interval from the
        # grasp's start; knot 0 is 0)
        ivl = np.array([self._grasps[g].knot_dt for g in pg])
        pair_t = tt[pl] - np.array([self._grasps[g].t_start for g in pg])
        pair_k = np.floor(pair_t / ivl + 1e-9).astype(np.int64)
        pair_al = np.clip(pair_t / ivl - pair_k, 0.0, 1.0)
        new_pivot = []
        if self.gp.drift:
            new_pivot = sorted({int(g) for g in pg if self._grasps[g].pivot_c is None})

        def build(T, P, kval):
            """The window with drift for every grasp whose pivot is known."""
            active = {int(g) for g in pg if self._grasps[g].pivot_c is not None} if self.gp.drift else set()
            kkeys = list(pr.kkeys) if pr is not None else []
            kpos = {k: j for j, k in enumerate(kkeys)}
            ia, ib, a_c, var_c = [], [], [], []
            for gid in sorted(active):
                ac, vc = self._drift_coeffs(self._grasps[gid].knot_dt)
                sel = pg == gid
                lo = min([m for (h, m) in kkeys if h == gid], default=1)
                for m in range(max(lo, 1), int(pair_k[sel].max()) + 2):
                    if (gid, m) in kpos:
                        continue
                    kpos[(gid, m)] = len(kkeys)
                    kkeys.append((gid, m))
                    ia.append(kpos.get((gid, m - 1), -1))
                    ib.append(kpos[(gid, m)])
                    a_c.append(ac)
                    var_c.append(vc)
            K = np.array([kval.get(k, 0.0) for k in kkeys], float)
            act = np.array([int(g) in active for g in pg[pair]], bool)
            ka = np.array([kpos.get((int(g), int(m)), -1) for g, m in zip(pg[pair], pair_k[pair])], np.int64)
            kb = np.array([kpos.get((int(g), int(m) + 1), -1) for g, m in zip(pg[pair], pair_k[pair])], np.int64)
            ka[~act] = -1
            kb[~act] = -1
            dr = _Drift.none(pair.size)
            dr.ka, dr.kb, dr.alpha = ka, kb, np.where(act, pair_al[pair], 0.0)
            for gid in active:
                m = pg[pair] == gid
                dr.c[m] = self._grasps[gid].pivot_c
                dr.u[m] = self._grasps[gid].pivot_u
            dr.ia, dr.ib = np.array(ia, np.int64), np.array(ib, np.int64)
            dr.a, dr.var = np.array(a_c, float), np.array(var_c, float)
            if pr is not None:
                prior_dofs = np.concatenate([np.arange(6 * n_carry), 6 * n_p + np.arange(3 * len(pr.keys)),
                                             6 * n_p + 3 * len(wkeys) + np.arange(len(pr.kkeys))])
            else:
                prior_dofs = np.zeros(0, np.int64)
            win = _Window(T, tw, P, K, si, sj, z, dr, pr, prior_dofs, n_carry, fixed, self.gp, P_fej)
            return win, kkeys

        kval = dict(self._kval)
        win, kkeys = build(T, P, kval)
        T, P, K, H, g, cost, it = win.solve(self.p.iterations, self.p.step_tol)
        for gid in new_pivot:
            # a grasp's first window(s): its pivot from the solution without its drift
            sh = np.full((N_RIGID, 3), np.nan)
            for j, k in enumerate(wkeys):
                if k // N_RIGID == gid:
                    sh[k % N_RIGID] = P[j]
            self._set_pivot(self._grasps[gid], sh)
        if any(self._grasps[gid].pivot_c is not None for gid in new_pivot):
            # then the window again with the drift of the grasps whose pivot is now known
            kval.update(zip(kkeys, K.tolist()))
            win, kkeys = build(T, P, kval)
            T, P, K, H, g, cost, it2 = win.solve(self.p.iterations, self.p.step_tol)
            it += it2
        self._cost = cost

        # store the window's estimates
        for w in range(n_carry):
            self._poses[base + w] = T[w]
        self._poses.extend(T[n_carry:])
        self._pose_frames.extend(F.tolist())
        self._pose_t.extend(tt.tolist())
        for j, k in enumerate(wkeys):
            self._dval[k] = P[j]
        for k, v in zip(kkeys, K.tolist()):
            self._kval[k] = v
        wr = D[pl, hands, WRIST]
        sel = np.isfinite(wr[:, 0])
        if sel.any():
            Ti = inverse_pose(T[n_carry + pl[sel]])
            wo = np.einsum("sij,sj->si", Ti[:, :3, :3], wr[sel]) + Ti[:, :3, 3]
            for gid, w in zip(pg[sel].tolist(), wo):
                self._grasps[gid].wrist_sum += w
                self._grasps[gid].wrist_n += 1

        # marginalise every pose but the last two, the diodes of grasps that have ended, and every knot but the
        # open grasps' current ones (the knot that starts the interval of their last frame, and the next)
        nk = min(2, n_p)
        keep_d = [j for j, k in enumerate(wkeys) if self._grasps[k // N_RIGID].end is None]
        drop_d = [j for j, k in enumerate(wkeys) if self._grasps[k // N_RIGID].end is not None]
        k_last = {}
        for gid, kq in zip(pg.tolist(), pair_k.tolist()):
            k_last[gid] = kq                       # pairs are in frame order: the last one wins
        keep_k = [j for j, (gid, m) in enumerate(kkeys) if self._grasps[gid].end is None and m >= k_last.get(gid, 0)]
        nx = 6 * n_p
        nk0 = nx + 3 * len(wkeys)
        if drop_d:
            self._check_handovers({wkeys[j] // N_RIGID for j in drop_d}, tt[-1])
            dofs = (nx + 3 * np.array(drop_d)[:, None] + np.arange(3)).ravel()
            S = _cov_blocks(H, dofs)
            for a, j in enumerate(drop_d):
                self._dcov[wkeys[j]] = S[3 * a:3 * a + 3, 3 * a:3 * a + 3]
        keep = np.concatenate([np.arange(6 * (n_p - nk), nx),
                               (nx + 3 * np.array(keep_d, np.int64)[:, None] + np.arange(3)).ravel(),
                               nk0 + np.array(keep_k, np.int64)])
        Hk, gk = _marginalise(H, g, keep)
        for j in keep_d:
            self._pfej.setdefault(wkeys[j], P[j].copy())
        self._prior = _Prior(T0=T[n_p - nk:].copy(), keys=[wkeys[j] for j in keep_d],
                             P0=P[keep_d].copy().reshape(-1, 3), H=Hk, g=gk,
                             kkeys=[kkeys[j] for j in keep_k], K0=K[keep_k].copy())
        dt = time.perf_counter() - t0
        self._update_times.append(dt)
        self._iters.append(it)
        self._window_max = max(self._window_max, n_p)
        self._dofs_max = max(self._dofs_max, win.n)

    def _check_handovers(self, ended: set, t: float) -> None:
        """A grasp that ended hands the object frame on to the grasps still open: note it when none of them
        shows three diodes seen ``min_sightings`` times (the batch solve calls this a chain break)."""
        still = [g for g in self._open.values() if g.id not in ended]
        if not still:
            return
        for gid in sorted(ended):
            n_ok = {h.id: sum(self._dcount.get(h.id * N_RIGID + j, 0) >= self.gp.min_sightings for j in range(N_RIGID))
                    for h in still}
            if max(n_ok.values()) < 3:
                g = self._grasps[gid]
                self._problems.append(
                    f"handover from grasp {gid} ({HANDS[g.hand]}) at t={g.t_end:.3f} s: the hand that keeps the "
                    f"object shows only {max(n_ok.values())} diodes seen at least {self.gp.min_sightings} times; "
                    "the object frame is carried across by the motion prior alone (its covariance says how well)")

    # -- output --------------------------------------------------------------------------------------------
    def finish(self, covariance: bool = True) -> ObjectModel:
        """Process every remaining frame (the front end takes pending changes as they are), solve the last
        window and return the final :class:`ObjectModel` (with the final pose's covariance and every diode's)."""
        if not self._finished:
            t0 = time.perf_counter()
            self.front.flush()
            self._process(self.front.final)
            self._solve()
            for h in list(self._open):
                g = self._open.pop(h)
                g.end, g.t_end = self._next, self._t[-1] if self._t else float("nan")
            pr = self._prior
            if covariance and pr is not None and self._poses:
                S = np.linalg.inv(pr.H) if pr.H.size else np.zeros((0, 0))
                n_pose = pr.T0.shape[0]
                self._final_cov = 0.5 * (S[6 * (n_pose - 1):6 * n_pose, 6 * (n_pose - 1):6 * n_pose]
                                         + S[6 * (n_pose - 1):6 * n_pose, 6 * (n_pose - 1):6 * n_pose].T)
                if len(self._poses) == 1:
                    self._final_cov = np.zeros((6, 6))
                for j, k in enumerate(pr.keys):
                    o = 6 * n_pose + 3 * j
                    self._dcov[k] = S[o:o + 3, o:o + 3]
            self._busy += time.perf_counter() - t0
            self._finished = True
        return self.snapshot()

    @property
    def stats(self) -> LiveStats:
        ut = np.array(self._update_times) if self._update_times else np.zeros(1)
        return LiveStats(frames_in=len(self._t), frames_processed=self._next, held_frames=len(self._poses),
                         updates=len(self._update_times), busy_seconds=self._busy,
                         update_seconds_mean=float(ut.mean()), update_seconds_max=float(ut.max()),
                         window_poses_max=self._window_max, window_dofs_max=self._dofs_max,
                         iterations_mean=float(np.mean(self._iters)) if self._iters else 0.0,
                         grasps=len(self._grasps), problems=tuple(self._problems))

    @property
    def processed_time(self) -> float:
        """Stream time (s) of the last processed frame (NaN before the first)."""
        return self._t[self._next - 1] if self._next else float("nan")

    def snapshot(self) -> ObjectModel:
        """The model as it stands: every solved pose and grasp so far (cheap; covariances only after
        :meth:`finish`, and for the diode sets of grasps that have ended)."""
        grasps = []
        for g in self._grasps:
            if g.frames == 0:
                continue
            dio = np.full((9, 3), np.nan)
            dcov = np.full((9, 3, 3), np.nan)
            for j in range(N_RIGID):
                k = g.id * N_RIGID + j
                if k in self._dval and self._dcount.get(k, 0) >= self.gp.min_sightings:
                    dio[RIGID_ROLES[j]] = self._dval[k]
                    if k in self._dcov:
                        dcov[RIGID_ROLES[j]] = self._dcov[k]
            if g.wrist_n:
                dio[WRIST] = g.wrist_sum / g.wrist_n
            mask = g.contact_counts * 2 > g.frames
            fingers = tuple(f for f, on in zip(FINGERS, mask) if on)
            contacts = contact_points(dio[list(NAIL)], mask, self.offsets[g.hand])
            # the nails' covariance through contact_points, plus the contact rule's own error (as the batch graph)
            ccov = _contact_covariance(dio[list(NAIL)], mask, self.offsets[g.hand], dcov[list(NAIL)],
                                       self.gp.contact_direction_std,
                                       None if self.gp.offset_std is None else
                                       np.broadcast_to(np.asarray(self.gp.offset_std, float), (2, 5))[g.hand],
                                       self.offsets)
            ccov[~mask] = np.nan
            end = g.end if g.end is not None else self._next
            t_end = g.t_end if g.end is not None else self.processed_time
            grasps.append(GraspEstimate(
                id=len(grasps), hand=g.hand, start=g.start, end=end, t_start=g.t_start, t_end=t_end,
                fingers=fingers, diodes_object=dio, contacts=contacts, diodes_cov=dcov,
                contact_cov=ccov if np.isfinite(ccov).any() else None,
            ))
        N = len(self._poses)
        cov = None
        if N and self._final_cov is not None:
            cov = np.full((N, 6, 6), np.nan)
            cov[0] = 0.0
            cov[-1] = self._final_cov
        st = self.stats
        extra: dict[str, Any] = {
            "estimator": "sliding-window Gauss-Newton with Schur-complement marginalisation",
            "batch_seconds": self.p.batch_seconds, "updates": st.updates, "busy_seconds": st.busy_seconds,
            "update_seconds_mean": st.update_seconds_mean, "update_seconds_max": st.update_seconds_max,
            "window_poses_max": st.window_poses_max, "window_dofs_max": st.window_dofs_max,
            "iterations_mean": st.iterations_mean, "frames_processed": st.frames_processed,
            "drift": (f"knots every {self.gp.drift_interval} s from each grasp's start, {self.gp.drift_model} prior, "
                      "marginalised with the poses") if self.gp.drift else "not modelled (each grasp's diode set is rigid)",
            "n_drift_knots": len(self._kval),
            "centre_m": None if self._w0 is None else [float(x) for x in self._w0],
            "poses": "each frame's pose as estimated in the window that solved it (not re-smoothed)",
        }
        model = ObjectModel(
            method="live", frames=np.array(self._pose_frames, np.int64), t=np.array(self._pose_t),
            world_T_object=np.array(self._poses).reshape(N, 4, 4), covariance=cov, grasps=tuple(grasps),
            solver=SolverReport(iterations=int(sum(self._iters)), final_error=self._cost, seconds=st.busy_seconds,
                                converged=True, extra=extra),
            meta={"problems": list(self._problems), "params": dataclasses.asdict(self.p),
                  "object_frame": "world frame at the first held frame",
                  "covariance_convention": "Pose3 tangent (rotation, translation), body frame; diode/contact "
                                           "covariances in the object frame"},
        )
        # the solve's world is the recording's shifted by -w0 (GraphParams.centre): map the model back exactly
        return shift_model(model, self._w0) if self._w0 is not None and np.any(self._w0) else model


def estimate_live(rec, offsets: np.ndarray | None = None, params: LiveParams | None = None,
                  chunk_frames: int = 48, timeline=None) -> ObjectModel:
    """Run the live estimator over a whole recording, ``chunk_frames`` at a time, as a stream would feed it
    (for tests and benchmarks: the same code path as ``dualgrasp live``). With ``timeline`` (a
    :class:`~dualgrasp_fg.timeline.Timeline` of ``rec``) its grasp periods replace the causal front end's
    (:class:`GivenTimeline`)."""
    if timeline is not None:
        if np.shape(timeline.contacts)[0] != rec.n_frames:
            raise EstimationError(f"recording {rec.meta.get('source', '')}: the timeline has "
                                  f"{np.shape(timeline.contacts)[0]} frames, the recording {rec.n_frames}; build "
                                  "the timeline from this recording")
        live = LiveReconstructor(rate=rec.rate, offsets=offsets, params=params, front=GivenTimeline(timeline))
        for s in range(0, rec.n_frames, chunk_frames):
            e = min(s + chunk_frames, rec.n_frames)
            live.push(rec.t[s:e], rec.diodes[s:e], np.zeros((e - s, 2, len(FINGERS))))
        return live.finish()
    if rec.fsr is None:
        raise EstimationError(f"recording {rec.meta.get('source', '')}: has no FSR readings; the live estimator "
                              "needs them to find the grasps")
    live = LiveReconstructor(rate=rec.rate, offsets=offsets, params=params)
    for s in range(0, rec.n_frames, chunk_frames):
        e = min(s + chunk_frames, rec.n_frames)
        live.push(rec.t[s:e], rec.diodes[s:e], rec.fsr[s:e])
    return live.finish()


def _contact_covariance(nails, mask, offsets_hand, nail_cov, direction_std, offset_std, offsets_all):
    """``[5, 3, 3]``: the nails' covariances (taken independent) propagated through ``contact_points`` by a
    central-difference Jacobian, plus :func:`dualgrasp_fg.calibration.contact_model_covariance` — the same
    contact uncertainty model as the batch graph estimator."""
    from ..calibration import DEFAULT_OFFSET_STD, DEFAULT_OFFSETS, contact_model_covariance
    from .graph import CALIBRATED_OFFSET_STD

    ok = mask & np.all(np.isfinite(nails), axis=1) & np.all(np.isfinite(nail_cov.reshape(5, -1)), axis=1)
    out = np.full((5, 3, 3), np.nan)
    if not ok.any():
        return out
    h = 1e-6
    C = np.zeros((15, 15))
    for n in np.flatnonzero(ok):
        J = np.zeros((15, 3))
        for c in range(3):
            a, b = nails.copy(), nails.copy()
            a[n, c] += h
            b[n, c] -= h
            J[:, c] = np.nan_to_num((contact_points(a, mask, offsets_hand) - contact_points(b, mask, offsets_hand)).ravel() / (2 * h))
        C += J @ nail_cov[n] @ J.T
    if offset_std is None:
        offset_std = DEFAULT_OFFSET_STD if np.allclose(offsets_all, DEFAULT_OFFSETS) else CALIBRATED_OFFSET_STD
    model = contact_model_covariance(nails, ok, offsets_hand, offset_std=offset_std, direction_std=direction_std)
    for f in np.flatnonzero(ok):
        blk = C[3 * f:3 * f + 3, 3 * f:3 * f + 3]
        out[f] = 0.5 * (blk + blk.T) + model[f]
    return out
