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
centroid of the rigid diodes in the first held frame that shows any, chosen before the first window — so that
the motion prior on body twists does not depend on where the mocap origin is; the model is mapped back exactly
(``_common.shift_model``) whenever it is read. That is the batch's ``MotionParams.origin="diodes"``; the batch's
default, the point about which the whole trajectory moves most smoothly, needs frames no window has seen yet, so
the live model is that of the batch with ``origin="diodes"`` whatever ``LiveParams.graph`` says.

With drift knots, what differs from the batch model, causally forced: the batch spreads a grasp's knots evenly
over the grasp (``ceil(duration / drift_interval)`` intervals), which needs the grasp's end; here knots are every
``drift_interval`` from the grasp's start (the last one may lie after the end, held by its prior alone), except
with a :class:`GivenTimeline`, which knows the ends (then the batch's spacing). The pivot ``c_g, u_g``
(``_common.pivots``: thumb nail -> the other contacting nails) is taken from the grasp's diode estimates once its
thumb and contacting nails have been seen (``LiveParams.pivot_wait``; that window is solved once without the
grasp's drift to find them, then again with it); the batch takes it from its initial guess over the whole grasp.

How close the live estimate comes to the batch solve on simulated recordings is measured by
``benchmarks/bench_live.py`` (README). With drift knots the two drift apart over long chains of grasps: the drift
is weakly separable from the object's rotation while one hand holds it, and knot placement and pivots differ.

How it stays bounded (a sliding-window filter/smoother, the information form of a fixed-lag smoother):

- The persistent state is the diode sets of the *open* grasps (at most two hands x 8 diodes), their current
  drift knots (the knot that starts the interval of the last frame, and the next) and the last two poses (the
  constant-velocity prior needs two), with a Gaussian prior in information form ``(H, g)`` about a
  linearisation point that summarises every frame processed so far.
- Frames are taken ``batch_seconds`` at a time (default 0.1 s, 48 frames at 480 Hz). For each batch the small
  problem {two carried poses + the batch's poses + the open grasps' diodes and knots} (~360 unknowns) is solved
  by a few Gauss-Newton iterations with the prior (IRLS weights for the Huber loss, step halving, the poses
  retracted on the right ``T <- T Exp(xi)`` as in gtsam), vectorised in numpy; the information is factored as a
  banded pose block (the motion prior couples poses two apart) and a dense border of diodes and knots
  (:mod:`._live_banded`), so a window's cost grows linearly with its number of frames, not cubically.
- Then every pose but the last two, every knot but the open grasps' current ones, and the diodes and knots of
  grasps that have ended, are marginalised into the prior (Schur complement of the Gauss-Newton information at
  the solution). A grasp's diode set keeps the estimate and marginal covariance it had when it left the window.

So the cost per batch does not depend on how long the stream has run. What the batch solve does that this one
does not: later frames do not revise poses or knots that have left the window, nor the diode sets of ended
grasps (a filter beyond the window), and marginalised factors keep their linearisation point. The final pose and its
covariance (the inverse of the prior's information, relative to the gauge) are those of the full problem up to
those linearisations.

**The final pose's covariance** follows the batch's ``NoiseParams.covariance`` (``LiveParams.graph.noise``), with
the same default. ``"correlated"`` (default): under the errors as they are — each diode's slowly varying error
(first-order Gauss-Markov), the hands' wobble about their grasps — the covariance the batch's sandwich gives, built
as the stream goes (:mod:`._live_errors`): beside each window's information, the true covariance of the carried
unknowns' error and its correlation with the error processes that reach into the next window are propagated
through the window's solve and marginalisation (a Schmidt / consider propagation), per unit variance and for a grid
of correlation times; :meth:`LiveReconstructor.finish` measures the error model from the frames received with the
batch's own function (or takes ``NoiseParams.errors`` as told) and sums the parts (``meta["error_model"]`` as the
batch's, with the white one in ``white_final_covariance``). ``"white"``: the inverse of the prior's information,
the graph's own white-noise model (as before; over-confident wherever the errors are correlated in time).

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

import dataclasses
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import scipy.linalg as sla

from ..calibration import DEFAULT_OFFSETS, contact_points, rule_direction_moments
from ..errors import EstimationError
from ..geometry import (
    FIT_OK,
    inverse_pose,
    rigid_fit_batch,
)
from ..layout import FINGERS, HANDS, NAIL, RIGID_ROLES, WRIST
from ..model import GraspEstimate, ObjectModel, SolverReport
from . import factors as fx
from ._blas import single_blas_thread
from ._common import contacts_with_covariance, offset_std, pivots, shift_model
from ._live_errors import ErrorPropagation
from ._live_front import THUMB, GivenTimeline, OnlineTimeline
from ._live_params import CpuClock, LiveParams, LiveStats
from ._live_window import (
    _Drift,
    _Grasp,
    _Prior,
    _Window,
    _WindowInput,
    cv_terms,
    drift_sighting_terms,
    sighting_terms,
)

__all__ = ["LiveParams", "OnlineTimeline", "GivenTimeline", "LiveReconstructor", "LiveStats", "estimate_live",
           "sighting_terms", "drift_sighting_terms", "cv_terms"]

N_RIGID = len(RIGID_ROLES)


# -- the reconstructor ----------------------------------------------------------------------------------------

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
        # the motion prior's point is the rigid diodes' centroid (MotionParams.origin="diodes"): the batch's default,
        # the point about which the whole trajectory moves most smoothly, needs frames a window has not seen yet
        # and the pad directions are the paper's rule (a surface fit needs every grasp of the recording): the model's
        # params say so
        self.gp = dataclasses.replace(self.p.graph, motion=dataclasses.replace(self.p.graph.motion, origin="diodes"),
                                      contacts=dataclasses.replace(self.p.graph.contacts, direction="paper"))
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
        self._errors = ErrorPropagation(self.gp) if self.gp.noise.covariance == "correlated" else None
        self._error_record: dict | None = None
        self._problems: list[str] = []
        self._busy = 0.0
        self._busy_cpu = 0.0                     # the same in CPU time (less affected by load; LiveStats)
        self._finish_cpu = 0.0
        self._update_times: list[float] = []
        self._update_cpu: list[float] = []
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
        t0, c0 = time.perf_counter(), time.thread_time()
        while self._next < upto:
            self._frame(self._next)
            self._next += 1
            if len(self._pending) >= self.batch_frames:
                self._solve()
        self._busy += time.perf_counter() - t0
        self._busy_cpu += time.thread_time() - c0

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
        dkeys, inv = np.unique(keys, return_inverse=True)     # per diode, not per sighting
        known = np.array([k in self._dval for k in dkeys.tolist()], bool)[inv]

        def fit(sel_frames, use):
            src = np.full((B, 16, 3), np.nan)
            dst = np.full((B, 16, 3), np.nan)
            col = pslot * 8 + keys % 8
            Pu = np.array([self._dval.get(k, (np.nan,) * 3) for k in dkeys.tolist()], float).reshape(-1, 3)
            src[pl[use], col[use]] = Pu[inv[use]]
            dst[pl[use], col[use]] = z[use]
            Tf, st = rigid_fit_batch(src[sel_frames], dst[sel_frames])
            return Tf, np.asarray(st) == FIT_OK

        allf = np.arange(B)
        Tf, ok = fit(allf, known) if known.any() else (None, np.zeros(B, bool))
        last = np.maximum.accumulate(np.where(ok, allf, -1))     # the last frame with a fit (-1: none yet)
        T = np.where((last >= 0)[:, None, None], Tf[np.maximum(last, 0)], prev) if Tf is not None else \
            np.repeat(np.asarray(prev, float)[None], B, axis=0)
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
        with single_blas_thread():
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
        ivl = float(self.gp.drift.interval)
        dur = getattr(self.front, "grasp_duration", lambda h, i: None)(hand, start)
        if dur is None or not dur > 0:
            return ivl
        return dur / max(1, int(np.ceil(dur / ivl - 1e-9)))

    def _drift_coeffs(self, dt: float | None = None) -> tuple[float, float]:
        """``(a, var)`` of the drift prior between consecutive knots ``dt`` apart (default ``drift_interval``):
        ``theta_b = a theta_a + w``, ``w ~ N(0, var)`` (``_graph_core.drift_pairs``: OU AR(1) or random walk)."""
        gp = self.gp
        dt = float(gp.drift.interval if dt is None else dt)
        if gp.drift.model == "ou":
            return fx.drift_prior_coefficients(dt, gp.drift.amplitude, gp.drift.tau)
        return fx.drift_prior_coefficients(dt, gp.drift.rate, None)

    def _set_pivot(self, g: _Grasp, shape8: np.ndarray) -> None:
        """The grasp's drift pivot (``_common.pivots``: thumb nail -> mean of the other contacting nails, through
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
        C, U = pivots(tl, [shape8])  # type: ignore[arg-type]  # pivots reads grasps[].finger_mask only
        g.pivot_c, g.pivot_u = C[0], U[0]

    def _solve_window(self) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        pend, self._pending = self._pending, []
        wi = self._window_input(pend)
        T, P, K, H, g, kkeys, win, it = self._solve_with_pivots(wi)
        self._store_window(wi, T, P, K, kkeys)
        keep = self._marginalise_window(wi, win, T, P, K, H, g, kkeys)
        if self._errors is not None:
            self._errors.window(self, wi, win, H, keep)
        self._update_times.append(time.perf_counter() - t0)
        self._update_cpu.append(time.thread_time() - c0)
        self._iters.append(it)
        self._window_max = max(self._window_max, wi.n_p)
        self._dofs_max = max(self._dofs_max, win.n)

    def _window_input(self, pend) -> _WindowInput:
        """The window's frames, (frame, grasp) pairs and sightings (in the centred world), its unknowns' initial
        values (carried poses, per-frame LS fits, known diodes) and each pair's drift knot interval."""
        F = np.array([i for i, _ in pend], np.int64)
        tt = np.array([self._t[i] for i in F])
        if self._w0 is None:
            self._w0 = self._centre(int(F[0])) if self.gp.solver.centre else np.zeros(3)
        D = np.array([self._d[i] for i in F]) - self._w0            # the solve's (centred) world
        pl_, pslot_, pg_ = [], [], []
        for b, (_, gids) in enumerate(pend):
            for s, gid in enumerate(gids):
                pl_.append(b)
                pslot_.append(s)
                pg_.append(gid)
        pl, pslot, pg = np.array(pl_), np.array(pslot_), np.array(pg_)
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
        n_p = n_carry + F.size
        base = len(self._poses) - n_carry          # global index of window pose 0
        P_fej = None
        if self.p.first_estimate_jacobians:
            P_fej = np.array([self._pfej.get(k, (np.nan,) * 3) for k in wkeys], float).reshape(-1, 3)
        # the drift: each pair's knot interval and weight (knots every knot_dt from the grasp's start; knot 0 is 0)
        ivl = np.array([self._grasps[g].knot_dt for g in pg])
        pair_t = tt[pl] - np.array([self._grasps[g].t_start for g in pg])
        pair_k = np.floor(pair_t / ivl + 1e-9).astype(np.int64)
        return _WindowInput(
            F=F, tt=tt, D=D, pl=pl, pg=pg, hands=hands, pair=pair, z=z, pr=pr, n_carry=n_carry, n_p=n_p, base=base,
            T=np.concatenate([np.array(self._poses[len(self._poses) - n_carry:]).reshape(n_carry, 4, 4), Tnew]),
            tw=np.concatenate([np.array(self._pose_t[len(self._pose_t) - n_carry:]), tt]),
            P=np.array([self._dval[k] for k in wkeys]).reshape(-1, 3), si=n_carry + pl[pair],
            sj=np.array([kidx[k] for k in uk.tolist()], np.int64)[np.searchsorted(uk, keys)], wkeys=wkeys,
            fixed=[0 - base] if base <= 0 < base + n_p else [], P_fej=P_fej, pair_k=pair_k,
            pair_al=np.clip(pair_t / ivl - pair_k, 0.0, 1.0))

    def _window_drift(self, wi: _WindowInput, kkeys: list, kpos: dict, active: set) -> _Drift:
        """The window's drift model: new knots of the ``active`` grasps (appended to ``kkeys``/``kpos``), the
        drift prior between consecutive knots, and each sighting's knots and interpolation weight."""
        ia, ib, a_c, var_c = [], [], [], []
        for gid in sorted(active):
            ac, vc = self._drift_coeffs(self._grasps[gid].knot_dt)
            sel = wi.pg == gid
            lo = min([m for (h, m) in kkeys if h == gid], default=1)
            for m in range(max(lo, 1), int(wi.pair_k[sel].max()) + 2):
                if (gid, m) in kpos:
                    continue
                kpos[(gid, m)] = len(kkeys)
                kkeys.append((gid, m))
                ia.append(kpos.get((gid, m - 1), -1))
                ib.append(kpos[(gid, m)])
                a_c.append(ac)
                var_c.append(vc)
        sg = wi.pg[wi.pair]
        # per (frame, grasp) pair, then per sighting
        pg, pk = wi.pg.tolist(), wi.pair_k.tolist()
        act = np.array([g in active for g in pg], bool)
        ka = np.array([kpos.get((g, m), -1) for g, m in zip(pg, pk)], np.int64)
        kb = np.array([kpos.get((g, m + 1), -1) for g, m in zip(pg, pk)], np.int64)
        ka[~act] = -1
        kb[~act] = -1
        act, ka, kb = act[wi.pair], ka[wi.pair], kb[wi.pair]
        dr = _Drift.none(wi.pair.size)
        dr.ka, dr.kb, dr.alpha = ka, kb, np.where(act, wi.pair_al[wi.pair], 0.0)
        for gid in active:
            m = sg == gid
            dr.c[m] = self._grasps[gid].pivot_c
            dr.u[m] = self._grasps[gid].pivot_u
        dr.ia, dr.ib = np.array(ia, np.int64), np.array(ib, np.int64)
        dr.a, dr.var = np.array(a_c, float), np.array(var_c, float)
        return dr

    def _build_window(self, wi: _WindowInput, T, P, kval: dict):
        """The window problem with drift for every grasp whose pivot is known, and its knots' keys."""
        active = {int(g) for g in wi.pg if self._grasps[g].pivot_c is not None} if self.gp.drift.enabled else set()
        pr = wi.pr
        kkeys = list(pr.kkeys) if pr is not None else []
        kpos = {k: j for j, k in enumerate(kkeys)}
        dr = self._window_drift(wi, kkeys, kpos, active)
        K = np.array([kval.get(k, 0.0) for k in kkeys], float)
        if pr is not None:
            n_p, n_d = wi.n_p, len(wi.wkeys)
            prior_dofs = np.concatenate([np.arange(6 * wi.n_carry), 6 * n_p + np.arange(3 * len(pr.keys)),
                                         6 * n_p + 3 * n_d + np.arange(len(pr.kkeys))])
        else:
            prior_dofs = np.zeros(0, np.int64)
        win = _Window(T, wi.tw, P, K, wi.si, wi.sj, wi.z, dr, pr, prior_dofs, wi.n_carry, wi.fixed, self.gp,
                      wi.P_fej)
        return win, kkeys

    def _solve_with_pivots(self, wi: _WindowInput):
        """Solve the window; a grasp's first window(s) find its drift pivot from the solution without its drift,
        and the window is solved again with the drift of the grasps whose pivot is now known."""
        new_pivot = sorted({int(g) for g in wi.pg if self._grasps[g].pivot_c is None}) if self.gp.drift.enabled else []
        kval = dict(self._kval)
        win, kkeys = self._build_window(wi, wi.T, wi.P, kval)
        T, P, K, H, g, cost, it = win.solve(self.p.iterations, self.p.step_tol)
        for gid in new_pivot:
            sh = np.full((N_RIGID, 3), np.nan)
            for j, k in enumerate(wi.wkeys):
                if k // N_RIGID == gid:
                    sh[k % N_RIGID] = P[j]
            self._set_pivot(self._grasps[gid], sh)
        if any(self._grasps[gid].pivot_c is not None for gid in new_pivot):
            kval.update(zip(kkeys, K.tolist()))
            win, kkeys = self._build_window(wi, T, P, kval)
            T, P, K, H, g, cost, it2 = win.solve(self.p.iterations, self.p.step_tol)
            it += it2
        self._cost = cost
        return T, P, K, H, g, kkeys, win, it

    def _store_window(self, wi: _WindowInput, T, P, K, kkeys) -> None:
        """Keep the window's poses, diodes and knots, and the wrist diodes' object-frame positions."""
        for w in range(wi.n_carry):
            self._poses[wi.base + w] = T[w]
        self._poses.extend(T[wi.n_carry:])
        self._pose_frames.extend(wi.F.tolist())
        self._pose_t.extend(wi.tt.tolist())
        for j, k in enumerate(wi.wkeys):
            self._dval[k] = P[j]
        for k, v in zip(kkeys, K.tolist()):
            self._kval[k] = v
        wr = wi.D[wi.pl, wi.hands, WRIST]
        sel = np.isfinite(wr[:, 0])
        if sel.any():
            Ti = inverse_pose(T[wi.n_carry + wi.pl[sel]])
            wo = np.einsum("sij,sj->si", Ti[:, :3, :3], wr[sel]) + Ti[:, :3, 3]
            for gid, w in zip(wi.pg[sel].tolist(), wo):
                self._grasps[gid].wrist_sum += w
                self._grasps[gid].wrist_n += 1

    def _marginalise_window(self, wi: _WindowInput, win: _Window, T, P, K, H, g, kkeys) -> np.ndarray:
        """The next prior: marginalise every pose but the last two, the diodes of grasps that have ended, and
        every knot but the open grasps' current ones (the knot that starts the interval of their last frame, and
        the next); an ended grasp's diodes keep their marginal covariance."""
        wkeys, n_p = wi.wkeys, wi.n_p
        nk = min(2, n_p)
        keep_d = [j for j, k in enumerate(wkeys) if self._grasps[k // N_RIGID].end is None]
        drop_d = [j for j, k in enumerate(wkeys) if self._grasps[k // N_RIGID].end is not None]
        k_last = {}
        for gid, kq in zip(wi.pg.tolist(), wi.pair_k.tolist()):
            k_last[gid] = kq                       # pairs are in frame order: the last one wins
        keep_k = [j for j, (gid, m) in enumerate(kkeys) if self._grasps[gid].end is None and m >= k_last.get(gid, 0)]
        nx = 6 * n_p
        nk0 = nx + 3 * len(wkeys)
        if drop_d:
            self._check_handovers({wkeys[j] // N_RIGID for j in drop_d}, wi.tt[-1])
            dofs = (nx + 3 * np.array(drop_d)[:, None] + np.arange(3)).ravel()
            S = win.cov_blocks(H, dofs)
            for a, j in enumerate(drop_d):
                self._dcov[wkeys[j]] = S[3 * a:3 * a + 3, 3 * a:3 * a + 3]
        keep = np.concatenate([np.arange(6 * (n_p - nk), nx),
                               (nx + 3 * np.array(keep_d, np.int64)[:, None] + np.arange(3)).ravel(),
                               nk0 + np.array(keep_k, np.int64)])
        Hk, gk = win.marginalise(H, g, keep)
        for j in keep_d:
            self._pfej.setdefault(wkeys[j], P[j].copy())
        self._prior = _Prior(T0=T[n_p - nk:].copy(), keys=[wkeys[j] for j in keep_d],
                             P0=P[keep_d].copy().reshape(-1, 3), H=Hk, g=gk,
                             kkeys=[kkeys[j] for j in keep_k], K0=K[keep_k].copy())
        return keep

    def _check_handovers(self, ended: set, t: float) -> None:
        """A grasp that ended hands the object frame on to the grasps still open: note it when none of them
        shows three diodes seen ``min_sightings`` times (the batch solve calls this a chain break)."""
        still = [g for g in self._open.values() if g.id not in ended]
        if not still:
            return
        for gid in sorted(ended):
            n_ok = {h.id: sum(self._dcount.get(h.id * N_RIGID + j, 0) >= self.gp.solver.min_sightings for j in range(N_RIGID))
                    for h in still}
            if max(n_ok.values()) < 3:
                g = self._grasps[gid]
                self._problems.append(
                    f"handover from grasp {gid} ({HANDS[g.hand]}) at t={g.t_end:.3f} s: the hand that keeps the "
                    f"object shows only {max(n_ok.values())} diodes seen at least {self.gp.solver.min_sightings} times; "
                    "the object frame is carried across by the motion prior alone (its covariance says how well)")

    # -- output --------------------------------------------------------------------------------------------
    def finish(self, covariance: bool = True) -> ObjectModel:
        """Process every remaining frame (the front end takes pending changes as they are), solve the last
        window and return the final :class:`ObjectModel` (with the final pose's covariance and every diode's)."""
        if not self._finished:
            # the busy time of the whole finish, once (the frames processed here are inside it, not added again);
            # its CPU with the graph's worker threads', where the error model's fits run (CpuClock)
            t0, clock, busy, busy_cpu = time.perf_counter(), CpuClock(), self._busy, self._busy_cpu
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
                elif self._errors is not None:   # under the errors as they are (_live_errors); the white one kept
                    white, (self._final_cov, self._error_record) = self._final_cov, self._errors.final_covariance(self)
                    self._error_record["white_final_covariance"] = white.tolist()
                for j, k in enumerate(pr.keys):
                    o = 6 * n_pose + 3 * j
                    self._dcov[k] = S[o:o + 3, o:o + 3]
            self._busy = busy + time.perf_counter() - t0
            self._finish_cpu = clock.seconds()
            self._busy_cpu = busy_cpu + self._finish_cpu
            self._finished = True
        return self.snapshot()

    @property
    def stats(self) -> LiveStats:
        ut = np.array(self._update_times) if self._update_times else np.zeros(1)
        uc = np.array(self._update_cpu) if self._update_cpu else np.zeros(1)
        return LiveStats(frames_in=len(self._t), frames_processed=self._next, held_frames=len(self._poses),
                         updates=len(self._update_times), busy_seconds=self._busy,
                         update_seconds_mean=float(ut.mean()), update_seconds_max=float(ut.max()),
                         window_poses_max=self._window_max, window_dofs_max=self._dofs_max,
                         iterations_mean=float(np.mean(self._iters)) if self._iters else 0.0,
                         grasps=len(self._grasps), problems=tuple(self._problems), busy_cpu_seconds=self._busy_cpu,
                         update_cpu_seconds_mean=float(uc.mean()), update_cpu_seconds_max=float(uc.max()),
                         finish_cpu_seconds=self._finish_cpu)

    @property
    def processed_time(self) -> float:
        """Stream time (s) of the last processed frame (NaN before the first)."""
        return self._t[self._next - 1] if self._next else float("nan")

    def snapshot(self) -> ObjectModel:
        """The model as it stands: every solved pose and grasp so far (cheap; covariances only after
        :meth:`finish`, and for the diode sets of grasps that have ended)."""
        grasps: list[GraspEstimate] = []
        for g in self._grasps:
            if g.frames == 0:
                continue
            dio = np.full((9, 3), np.nan)
            dcov = np.full((9, 3, 3), np.nan)
            for j in range(N_RIGID):
                k = g.id * N_RIGID + j
                if k in self._dval and self._dcount.get(k, 0) >= self.gp.solver.min_sightings:
                    dio[RIGID_ROLES[j]] = self._dval[k]
                    if k in self._dcov:
                        dcov[RIGID_ROLES[j]] = self._dcov[k]
            if g.wrist_n:
                dio[WRIST] = g.wrist_sum / g.wrist_n
            mask = g.contact_counts * 2 > g.frames
            fingers = tuple(f for f, on in zip(FINGERS, mask) if on)
            contacts = contact_points(dio[list(NAIL)], mask, self.offsets[g.hand])
            # the nails' covariance through contact_points, plus the contact rule's own error (as the batch graph)
            nails, ncov = dio[list(NAIL)], dcov[list(NAIL)]
            use = mask & np.all(np.isfinite(nails), axis=1) & np.all(np.isfinite(ncov.reshape(5, -1)), axis=1)
            # the paper rule's error as the batch graph models it; its "calibrated" needs the whole recording's
            # surface fit, so live takes "geometry" for it
            moment = (None if self.gp.contacts.rule_error == "fixed" else
                      rule_direction_moments(nails, mask, self.gp.contacts.direction_std, "geometry"))
            _, ccov = contacts_with_covariance(
                nails, mask, self.offsets[g.hand], sla.block_diag(*ncov[use]), use,
                offset_std_hand=offset_std(self.offsets, self.gp.contacts.offset_std)[g.hand],
                direction_std=self.gp.contacts.direction_std, direction_moment=moment)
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
            "update_cpu_seconds_mean": st.update_cpu_seconds_mean, "update_cpu_seconds_max": st.update_cpu_seconds_max,
            "busy_cpu_seconds": st.busy_cpu_seconds, "finish_cpu_seconds": st.finish_cpu_seconds,
            "window_poses_max": st.window_poses_max, "window_dofs_max": st.window_dofs_max,
            "iterations_mean": st.iterations_mean, "frames_processed": st.frames_processed,
            "drift": (f"knots every {self.gp.drift.interval} s from each grasp's start, {self.gp.drift.model} prior, "
                      "marginalised with the poses") if self.gp.drift.enabled else "not modelled (each grasp's diode set is rigid)",
            "n_drift_knots": len(self._kval),
            "centre_m": None if self._w0 is None else [float(x) for x in self._w0],
            "poses": "each frame's pose as estimated in the window that solved it (not re-smoothed)",
        }
        model = ObjectModel(
            method="live", frames=np.array(self._pose_frames, np.int64), t=np.array(self._pose_t),
            world_T_object=np.array(self._poses).reshape(N, 4, 4), covariance=cov, grasps=tuple(grasps),
            solver=SolverReport(iterations=int(sum(self._iters)), final_error=self._cost, seconds=st.busy_seconds,
                                converged=True, extra=extra),
            meta={"problems": list(self._problems),
                  "params": dataclasses.asdict(dataclasses.replace(self.p, graph=self.gp)),
                  "object_frame": "world frame at the first held frame",
                  "covariance_convention": "Pose3 tangent (rotation, translation), body frame; diode/contact "
                                           "covariances in the object frame"},
        )
        if self._error_record is not None:
            model = dataclasses.replace(model, meta={**model.meta, "error_model": self._error_record})
        # the solve's world is the recording's shifted by -w0 (GraphParams.centre): map the model back exactly
        return shift_model(model, self._w0) if self._w0 is not None and np.any(self._w0) else model


def estimate_live(rec, offsets: np.ndarray | None = None, params: LiveParams | None = None,
                  chunk_frames: int = 48, timeline=None) -> ObjectModel:
    """Run the live estimator over a whole recording, ``chunk_frames`` at a time, as a stream would feed it
    (for tests and benchmarks: the same code path as ``dualgrasp live``). With ``timeline`` (a
    :class:`~dualgrasp_fg.timeline.Timeline` of ``rec``) its grasp periods replace the causal front end's
    (:class:`GivenTimeline`). Markers fixed on the object (``rec.object_markers``) are not used by the live
    window (a stream carries the gloves only): the model's ``meta["problems"]`` says so."""
    model = _estimate_live(rec, offsets, params, chunk_frames, timeline)
    if rec.object_markers is None or not rec.object_markers.shape[1]:
        return model
    note = (f"recording {rec.meta.get('source', '')}: its {rec.object_markers.shape[1]} object markers are not used "
            "by the live estimator (the gloves' diodes only); estimate_graph uses them")
    return dataclasses.replace(model, meta={**model.meta, "problems": list(model.meta.get("problems", [])) + [note]})


def _estimate_live(rec, offsets, params, chunk_frames: int, timeline) -> ObjectModel:
    """:func:`estimate_live` without the object markers' note."""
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
