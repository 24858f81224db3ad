"""The demonstration (paper, Section II-C, Fig. 3): lift, explore with alternating grasps, put back down.

Everything here is *truth*: the continuous-time plan of the demonstration and its sampling on the frame
grid. Noise lives in :mod:`drivers.sim.noise`.

The world frame is z up, metres; the table top is the plane ``z = table_height`` (0.75 m by default) and the
operator stands at the ``-y`` side of the table. The plan:

1. The object rests on the table (upright, a random yaw) while the first hand reaches for it.
2. Grasp 0 closes (its A5 start), the object is lifted vertically to the work height.
3. Grasps alternate between the hands; each new grasp closes while the previous one still holds (a
   handover of 0.2–1.5 s), then the previous hand lets go, retracts and travels to its next grasp.
   While held, the object's centroid follows a smooth path (a clamped cubic spline through keyframes every
   1–2 s, spread over ±15 cm x ±12 cm x ±6 cm around the work point) and it turns by up to ±90° from its rest
   orientation (rotation-vector spline).
4. The last hand lowers the object vertically onto the table (a new position near the start, a new yaw) and
   lets go; both hands go back to rest on the table.

Fingers touch down and lift off at slightly different times (within ``touch_spread``); a grasp's frame range
is where A5 (thumb and at least three other fingers touching) holds. While a hand grasps, it is fixed to the
object except for a small wobble (a rotation about the thumb-finger squeeze axis through the grasp centre;
by default a bounded, mean-reverting Ornstein–Uhlenbeck path about the grasp's start configuration, of
stationary amplitude ``hand_drift`` m at the back of the hand and time constant ``hand_drift_tau``, or the
old Brownian walk — Section III-B's "moves imperceptible for a human", :func:`drift_angle`); the wrist diode
moves with the wrist angles at all times (A2).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import lfilter

from ._se3 import apply, exp_so3, log_so3, make_pose, min_jerk, rot_z, unit
from .hand import DEFAULT_FINGER_OFFSETS, HandModel, body_points, grasp_candidates, hand_model, wrist_positions

__all__ = ["ScenarioParams", "Plan", "plan_demonstration", "sample_frames", "drift_angle", "SimulationError"]

from dualgrasp_fg.errors import DualgraspError


class SimulationError(DualgraspError):
    """The simulator was asked for something it cannot produce (unknown object, impossible timing, ...)."""


@dataclasses.dataclass(frozen=True)
class ScenarioParams:
    """How the simulated person behaves (all SI units; ranges are uniform draws ``(low, high)``).

    Any field can be given to :func:`drivers.sim.simulate` as a keyword override.
    """

    table_height: float = 0.75  #: m, the table top is the plane z = table_height
    start_xy: tuple[float, float] = (0.0, 0.0)  #: m, where the object rests at the start
    place_spread: float = 0.06  #: m, the final rest position is within this of the start position
    work_height: float = 0.30  #: m above the table: the centroid's mean height while explored
    work_spread: tuple[float, float, float] = (0.15, 0.12, 0.06)  #: m, keyframes within ± this around the work point
    max_rotation_deg: float = 90.0  #: largest rotation of a keyframe from the rest orientation
    final_yaw_deg: float = 60.0  #: the object is put down turned by up to ± this about the vertical
    keyframe_interval: tuple[float, float] = (1.0, 2.0)  #: s between motion keyframes
    hold: tuple[float, float] = (1.2, 3.0)  #: s from one grasp's start to the next's, when the other hand is ready
    handover: tuple[float, float] = (0.2, 1.5)  #: s both hands hold (Fig. 3's G^Two)
    travel: tuple[float, float] = (0.9, 1.6)  #: s from letting go to touching down again (the same hand)
    lift: tuple[float, float] = (0.8, 1.2)  #: s to lift the object off the table
    lower: tuple[float, float] = (0.9, 1.3)  #: s to put it down
    rest_before: tuple[float, float] = (0.8, 1.4)  #: s before the first grasp closes
    rest_after: tuple[float, float] = (0.8, 1.4)  #: s after the last grasp opens
    touch_spread: float = 0.05  #: s, fingers of one grasp touch down (lift off) within this
    approach_time: float = 0.3  #: s, the final approach / first retreat of a hand, moving with the object
    approach_distance: float = 0.05  #: m the hand backs off along its back before/after a grasp
    finger_opening: float = 0.025  #: m the fingertips open when not grasping
    hand_scale: float = 1.0  #: hand size (1 = adult hand, knuckle width ~ 5.3 cm)
    offset_sigma: float = 0.0007  #: m, spread of the per-finger diode offsets around DEFAULT_FINGER_OFFSETS
    wrist_flex_deg: float = 10.0  #: sigma of the wrist flexion angle (moves the WRIST diode, A2)
    wrist_dev_deg: float = 6.0  #: sigma of the wrist deviation angle
    min_hand_gap: float = 0.02  #: m, closest approach of the two hands' points while both hold
    forearm_cone_deg: float = 80.0  #: the forearm points within this of the shoulder (plausible reach)
    calibration_presses: int = 12  #: presses of each finger in the table-touch calibration session (recommended protocol)
    calibration_interleaved: bool = True  #: the presses go in rounds, thumb to little (recommended); False: finger by finger
    min_dorsal_up: float = -0.3  #: the back of a grasping hand faces no further down than this (z of its normal), all through the grasp


    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                v = tuple(v)
                object.__setattr__(self, f.name, v)
            vals = v if isinstance(v, tuple) else (v,)
            if not all(isinstance(x, (int, float)) and np.isfinite(x) for x in vals):
                raise SimulationError(f"scenario parameter {f.name} must be finite numbers, got {v!r}")
            if f.name in ("start_xy", "min_dorsal_up"):
                continue
            if any(x < 0 for x in vals):
                raise SimulationError(f"scenario parameter {f.name} must be >= 0, got {v!r}")
            if isinstance(v, tuple) and len(v) == 2 and f.name != "start_xy" and v[0] > v[1]:
                raise SimulationError(f"scenario parameter {f.name} is a range (low, high), got {v!r}")
        if self.handover[0] <= 0:
            raise SimulationError("scenario parameter handover: the handover must last > 0 s (the chain needs an overlap)")
        if self.travel[0] < 2 * self.approach_time + 0.1:
            raise SimulationError(
                f"scenario parameter travel: a hand needs at least {2 * self.approach_time + 0.1:.2f} s between "
                "letting go and touching down again (retreat + approach)"
            )
        if int(self.calibration_presses) != self.calibration_presses or self.calibration_presses < 1:
            raise SimulationError(f"scenario parameter calibration_presses must be a positive integer, got {self.calibration_presses}")
        if self.hand_scale <= 0.5 or self.hand_scale > 1.5:
            raise SimulationError(f"scenario parameter hand_scale {self.hand_scale} is not a human hand (0.5..1.5)")


# -----------------------------------------------------------------------------------------------------
# object motion
# -----------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ObjectMotion:
    """The object's path: centroid position and rotation as functions of time (see the module docstring)."""

    centroid_body: np.ndarray
    R0: np.ndarray
    p_start: np.ndarray
    t_lift: tuple[float, float]
    t_lower: tuple[float, float]
    spline_p: CubicSpline
    spline_rv: CubicSpline
    p_end: np.ndarray
    rv_end: np.ndarray
    lift_top: np.ndarray
    lower_top: np.ndarray

    def pose(self, t: np.ndarray) -> np.ndarray:
        """``world_T_object [n, 4, 4]`` at times ``t [n]``."""
        t = np.atleast_1d(np.asarray(t, float))
        p = np.empty((t.size, 3))
        rv = np.zeros((t.size, 3))
        a0, a1 = self.t_lift
        b0, b1 = self.t_lower
        m = t < a0
        p[m] = self.p_start
        m = (t >= a0) & (t < a1)
        s = min_jerk((t[m] - a0) / (a1 - a0))[:, None]
        p[m] = self.p_start + s * (self.lift_top - self.p_start)
        m = (t >= a1) & (t < b0)
        p[m] = self.spline_p(t[m])
        rv[m] = self.spline_rv(t[m])
        m = (t >= b0) & (t < b1)
        s = min_jerk((t[m] - b0) / (b1 - b0))[:, None]
        p[m] = self.lower_top + s * (self.p_end - self.lower_top)
        rv[m] = self.rv_end
        m = t >= b1
        p[m] = self.p_end
        rv[m] = self.rv_end
        R = self.R0 @ exp_so3(rv)
        return make_pose(R, p - np.einsum("nij,j->ni", R, self.centroid_body))


def _motion(obj, prm: ScenarioParams, t_lift, t_lower, rng) -> ObjectMotion:
    table = prm.table_height
    yaw0 = rng.uniform(-np.pi, np.pi)
    R0 = rot_z(yaw0) @ obj.rest_rotation
    cb = obj.centroid
    z0 = table + obj.rest_offset(R0)
    p_start = np.array([prm.start_xy[0], prm.start_xy[1], z0]) + R0 @ cb
    work = np.array([prm.start_xy[0], prm.start_xy[1], table + prm.work_height])
    lift_top = np.array([p_start[0], p_start[1], work[2]])
    yaw_f = np.deg2rad(rng.uniform(-prm.final_yaw_deg, prm.final_yaw_deg))
    Rf = rot_z(yaw_f) @ R0
    ang = rng.uniform(0, 2 * np.pi)
    rad = prm.place_spread * np.sqrt(rng.random())
    xy_f = np.array(prm.start_xy) + rad * np.array([np.cos(ang), np.sin(ang)])
    p_end = np.array([xy_f[0], xy_f[1], table + obj.rest_offset(Rf)]) + Rf @ cb
    rv_end = log_so3(R0.T @ Rf)
    lower_top = np.array([p_end[0], p_end[1], work[2]])
    a1, b0 = t_lift[1], t_lower[0]
    times = [a1]
    while True:
        nxt = times[-1] + rng.uniform(*prm.keyframe_interval)
        if nxt > b0 - prm.keyframe_interval[0] * 0.5:
            break
        times.append(nxt)
    times.append(b0)
    times = np.array(times)
    k = len(times) - 2  # interior keyframes
    spread = np.asarray(prm.work_spread)
    P = np.empty((len(times), 3))
    RV = np.zeros((len(times), 3))
    P[0], P[-1] = lift_top, lower_top
    RV[-1] = rv_end
    if k > 0:
        P[1:-1] = work + (rng.random((k, 3)) * 2 - 1) * spread
        axis = unit(rng.standard_normal((k, 3)))
        angle = np.deg2rad(prm.max_rotation_deg) * np.sqrt(rng.random(k))
        RV[1:-1] = axis * angle[:, None]
    sp = CubicSpline(times, P, bc_type="clamped", axis=0)
    sr = CubicSpline(times, RV, bc_type="clamped", axis=0)
    return ObjectMotion(cb, R0, p_start, tuple(t_lift), tuple(t_lower), sp, sr, p_end, rv_end, lift_top, lower_top)


# -----------------------------------------------------------------------------------------------------
# the grasp timeline (continuous time)
# -----------------------------------------------------------------------------------------------------
def _timeline(K: int, prm: ScenarioParams, rng, duration: float | None):
    """Start/end times of K alternating grasps, the lift and the lowering, the total length."""
    hold = rng.uniform(*prm.hold, K)
    handover = rng.uniform(*prm.handover, K)
    travel = rng.uniform(*prm.travel, K)
    rest_before = rng.uniform(*prm.rest_before)
    rest_after = rng.uniform(*prm.rest_after)
    lift_delay = rng.uniform(0.15, 0.35)
    lift = rng.uniform(*prm.lift)
    lower = rng.uniform(*prm.lower)
    lower_delay = rng.uniform(0.5, 1.2)
    release = rng.uniform(0.2, 0.5)

    def build(scale: float):
        s = np.empty(K)
        e = np.empty(K)
        s[0] = rest_before
        t_lift = (s[0] + lift_delay, s[0] + lift_delay + lift)
        for i in range(1, K):
            cand = s[i - 1] + scale * hold[i - 1]
            if i == 1:
                cand = max(cand, t_lift[1] + 0.3)
            if i >= 2:
                cand = max(cand, e[i - 2] + travel[i])
            s[i] = cand
            e[i - 1] = s[i] + handover[i - 1]
        last_free = max(s[K - 1], e[K - 2] if K >= 2 else t_lift[1])
        b0 = max(last_free + scale * lower_delay, t_lift[1] + 0.5)
        t_lower = (b0, b0 + lower)
        e[K - 1] = t_lower[1] + release
        return s, e, t_lift, t_lower, e[K - 1] + rest_after

    if duration is None:
        s, e, tl, td, total = build(1.0)
        return s, e, tl, td, total
    lo, hi = 0.0, 1.0
    if build(0.0)[4] > duration:
        raise SimulationError(
            f"{K} grasps do not fit in {duration:g} s (they need at least {build(0.0)[4]:.1f} s); "
            "ask for fewer grasps or a longer duration"
        )
    while build(hi)[4] < duration:
        hi *= 2.0
        if hi > 1e4:
            raise SimulationError(f"{K} grasps cannot be stretched to {duration:g} s; ask for more grasps")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if build(mid)[4] < duration:
            lo = mid
        else:
            hi = mid
    s, e, tl, td, total = build(hi)
    return s, e, tl, td, float(duration)


def grasps_for_duration(duration: float, prm: ScenarioParams) -> int:
    """How many grasps fit in ``duration`` seconds at the natural pace of ``prm`` (the expected time from one
    grasp's start to the next, ``E[max(hold, handover + travel)]``, estimated once with a fixed sample)."""
    r = np.random.default_rng(12345)
    n = 20000
    cycle = float(np.mean(np.maximum(r.uniform(*prm.hold, n), r.uniform(*prm.handover, n) + r.uniform(*prm.travel, n))))
    fixed = np.mean(prm.rest_before) + np.mean(prm.rest_after) + np.mean(prm.lift) + np.mean(prm.lower) + 1.5
    return max(1, int(0.97 * (duration - fixed) / cycle))


def _touch_times(start: float, end: float, fingers: np.ndarray, spread: float, rng):
    """Per-finger touch-down / lift-off times such that A5 holds exactly on ``[start, end)``."""
    down = np.full(5, np.inf)
    up = np.full(5, -np.inf)
    idx = np.flatnonzero(fingers)
    r = rng.uniform(-spread, 0.0, idx.size)
    q = rng.uniform(0.0, spread, idx.size)
    others = idx != 0
    # A5 starts when the thumb and the third of the other fingers are down
    t_on = max(r[~others][0], np.sort(r[others])[2])
    n_o = int(others.sum())
    t_off = min(q[~others][0], np.sort(q[others])[n_o - 3])
    down[idx] = start + (r - t_on)
    up[idx] = end + (q - t_off)
    return down, up


# -----------------------------------------------------------------------------------------------------
# the plan
# -----------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class PlannedGrasp:
    index: int
    hand: int
    part: str
    start: float
    end: float
    down: np.ndarray  # [5] touch-down times (inf: finger not in the grasp)
    up: np.ndarray  # [5]
    fingers: np.ndarray  # [5] bool
    contacts: np.ndarray  # [5, 3] object frame, NaN where not touching
    normals: np.ndarray  # [5, 3]
    object_T_hand: np.ndarray  # [4, 4]
    nails_A: np.ndarray  # [5, 3]
    nail_normals_A: np.ndarray  # [5, 3]
    centre: np.ndarray
    squeeze_A: np.ndarray  # [3] the drift axis in A
    centre_A: np.ndarray  # [3] the drift centre in A


@dataclasses.dataclass
class Plan:
    """The continuous-time demonstration: object motion, grasps, hands, wrist angles, drift paths."""

    obj: object
    params: ScenarioParams
    motion: ObjectMotion
    grasps: list
    hands: tuple
    offsets: np.ndarray  # [2, 5]
    duration: float
    rest_poses: tuple  # 2 x [4, 4]
    wrist_splines: tuple  # 2 x CubicSpline -> [flex, dev]
    drift_seeds: list  # per grasp: the seed of its drift path (see drift_angle)


def _shoulder(prm: ScenarioParams, hand: int) -> np.ndarray:
    chi = 1.0 if hand == 1 else -1.0
    return np.array([prm.start_xy[0] + 0.19 * chi, prm.start_xy[1] - 0.42, prm.table_height + 0.50])


def _rest_pose(prm: ScenarioParams, model: HandModel) -> np.ndarray:
    chi = model.chirality
    x = unit(np.array([-0.35 * chi, 1.0, 0.0]))
    z = np.array([0.0, 0.0, 1.0])
    y = np.cross(z, x)
    p = np.array([prm.start_xy[0] + 0.27 * chi, prm.start_xy[1] - 0.14, prm.table_height + 0.032])
    return make_pose(np.stack([x, y, z], axis=-1), p)


def _rest_shape(model: HandModel):
    nails = np.empty((5, 3))
    nails[0] = model.thumb_base + np.array([0.035, 0.022 * model.chirality, -0.012])
    nails[1:] = model.knuckles + np.array([0.055, 0.0, -0.018])
    return nails, np.tile([0.0, 0.0, 1.0], (5, 1))


def _part_sequence(obj, K: int, rng) -> list[str]:
    """The planned part of each of ``K`` grasps: drawn by the sites' weights (a person favours the parts that
    are easy to hold), then constrained the way a person explores: with ``K >= 2 P`` (``P`` graspable
    parts) every part is grasped at least twice, with ``P <= K < 2 P`` at least once — the missing visits
    replace, at random slots, grasps of parts that have more than their share."""
    sites = obj.sites
    parts = list(dict.fromkeys(s.part for s in sites))
    P = len(parts)
    w = np.array([sum(s.weight for s in sites if s.part == p) for p in parts])
    seq = list(rng.choice(P, size=K, p=w / w.sum()))
    need = 2 if K >= 2 * P else 1 if K >= P else 0
    slots = list(rng.permutation(K))
    for i in range(P):
        while seq.count(i) < need:
            counts = np.bincount(seq, minlength=P)
            k = next(k for k in slots if counts[seq[k]] > need)
            seq[k] = i
            slots.remove(k)
    return [parts[i] for i in seq]


def _replan_parts(parts: list, first: int, need: dict) -> None:
    """Make the planned ``parts[first:]`` give every part its ``need`` visits again (in place), replacing
    the soonest later slot of the part with the most visits (a retry soon leaves room for another); nothing
    before ``first`` changes."""
    while True:
        counts = {p: parts.count(p) for p in need}
        short = [p for p in need if counts[p] < need[p]]
        if not short:
            return
        surplus = [j for j in range(first, len(parts)) if counts.get(parts[j], 0) > need.get(parts[j], 0)]
        if not surplus:
            return
        j = max(surplus, key=lambda k: (counts[parts[k]], -k))  # the soonest slot of the most visited part
        parts[j] = short[0]


def plan_demonstration(obj, K: int, prm: ScenarioParams, seed: int, duration: float | None = None,
                       first_hand: int | None = None) -> Plan:
    """Plan a demonstration of ``K`` grasps of ``obj`` (truth only; deterministic in ``seed``)."""
    ss = np.random.SeedSequence([int(seed), 3])
    r_time, r_motion, r_grasp, r_hand, r_off, r_drift, r_wrist = [np.random.default_rng(s) for s in ss.spawn(7)]
    s, e, t_lift, t_lower, total = _timeline(K, prm, r_time, duration)
    motion = _motion(obj, prm, t_lift, t_lower, r_motion)
    h0 = int(r_hand.integers(2)) if first_hand is None else int(first_hand)
    scale = prm.hand_scale * r_hand.uniform(0.95, 1.05)
    hands = (hand_model(0, scale), hand_model(1, scale))
    offsets = np.clip(DEFAULT_FINGER_OFFSETS[None, :] + prm.offset_sigma * r_off.standard_normal((2, 5)), 0.008, 0.014)
    parts = _part_sequence(obj, K, r_grasp)
    P = len(obj.grasped_parts)
    need_parts = {p: (2 if K >= 2 * P else 1 if K >= P else 0) for p in obj.grasped_parts}
    grasps: list[PlannedGrasp] = []
    drift_seeds = []
    for i in range(K):
        h = (h0 + i) % 2
        done = [gg.part for gg in grasps]
        short = [p for p in obj.grasped_parts if done.count(p) < need_parts[p]]
        missing = sum(need_parts[p] - done.count(p) for p in short)
        if short and parts[i] not in short and K - i <= missing + 1:
            # few grasps left: visit a part still short of visits now, keeping one spare grasp to retry it
            j = next((j for j in range(i + 1, K) if parts[j] in short), None)
            if j is not None:
                parts[i], parts[j] = parts[j], parts[i]
        g = _choose_grasp(obj, parts[i], hands[h], offsets[h], prm, motion, s[i], grasps[-1] if grasps else None,
                          hands[1 - h], r_grasp, t_end=e[i],
                          prefer=short if K - i <= missing + 2 else [],
                          previous_same=grasps[-2] if len(grasps) >= 2 else None)
        if g["part"] != parts[i]:
            # the planned part could not be reached now: plan it again in a later slot, so the exploration
            # still covers every part as planned
            parts[i] = g["part"]
            _replan_parts(parts, i + 1, need_parts)
        fingers_t = g["fingers"]
        down, up = _touch_times(s[i], e[i], fingers_t, prm.touch_spread, r_grasp)
        R = g["object_T_hand"][:3, :3]
        o = g["object_T_hand"][:3, 3]
        u = g["squeeze"]
        grasps.append(PlannedGrasp(
            index=i, hand=h, part=g["part"], start=float(s[i]), end=float(e[i]), down=down, up=up,
            fingers=fingers_t, contacts=g["contacts"], normals=g["normals"], object_T_hand=g["object_T_hand"],
            nails_A=g["nails_A"], nail_normals_A=g["nail_normals_A"], centre=g["centre"],
            squeeze_A=R.T @ unit(u), centre_A=R.T @ (g["centre"] - o),
        ))
        # the drift's random path: a seed per grasp (the path itself is drawn in sample_frames, where the
        # noise profile's model, amplitude and time constant are known; the plan stays profile-free)
        drift_seeds.append(int(r_drift.integers(2**63 - 1)))
    # wrist angles: smooth random processes over the whole demonstration
    wrist = []
    for _hand in range(2):
        kt = np.arange(-0.5, total + 1.0, 0.4)
        vals = r_wrist.standard_normal((kt.size, 2)) * np.deg2rad([prm.wrist_flex_deg, prm.wrist_dev_deg])
        wrist.append(CubicSpline(kt, vals, axis=0))
    rest = (_rest_pose(prm, hands[0]), _rest_pose(prm, hands[1]))
    return Plan(obj, prm, motion, grasps, hands, offsets, float(total), rest, tuple(wrist), drift_seeds)


#: m/s, the fastest a point of a free hand moves between two grasps (a quick human reach peaks at ~1.5-2.5 m/s)
MAX_TRANSIT_SPEED = 2.2
#: the z of the back of the hand's normal that a grasp of a part still short of visits may reach while held
HARD_DORSAL_UP = -0.85


def _choose_grasp(obj, part, model, offsets, prm, motion, t_start, other, other_model, rng, t_end=None,
                  prefer=(), previous_same=None):
    """A plausible grasp of ``part`` held from ``t_start`` to ``t_end``: geometrically valid, the forearm
    towards the operator's shoulder at the start, clear of the other hand (still holding during the
    handover), and for the whole hold (the object moves the hand with it: every 0.1 s from the approach to
    the retreat) above the table and with the back of the hand not turned towards the floor (forearm
    pronation/supination limits — a joint limit holds at every instant, not only when the grasp closes)."""
    W = motion.pose(np.array([t_start]))[0]
    t_end = t_start if t_end is None else max(float(t_end), t_start)
    ta, tb = t_start - prm.approach_time, t_end + prm.approach_time
    W_hold = motion.pose(np.linspace(ta, tb, max(3, int(np.ceil((tb - ta) / 0.1)) + 1)))  # [m, 4, 4]
    limits = _GraspLimits(W=W, W_hold=W_hold, shoulder=_shoulder(prm, model.hand),
                          cone=np.cos(np.deg2rad(prm.forearm_cone_deg)),
                          transit=_free_hand_move(previous_same, motion, prm, model, t_start))
    body_A = body_points(model)
    cache: dict[str, list] = {}

    def batches(p):
        """Up to four batches of 128 geometric candidates on part ``p``, drawn once and reused."""
        got = cache.setdefault(p, [])
        sites = [st for st in obj.sites if st.part == p]
        for k in range(4):
            if k == len(got):
                site = sites[int(rng.integers(len(sites)))]
                c = grasp_candidates(obj, site, model, offsets, rng, 128)
                pts_A = np.concatenate([body_A[None].repeat(len(c["valid"]), 0), c["nails_A"]], axis=1)
                got.append((c, pts_A))
            yield got[k]

    for p, relax in _tries(obj, part, prefer):
        for c, pts_A in batches(p):
            ok = _acceptable(c, pts_A, relax, limits, prm, model, other, other_model)
            if ok.any():
                k = int(np.flatnonzero(ok)[0])
                out = {key: v[k] for key, v in c.items()}
                out["part"] = p
                out["relax"] = relax
                return out
    raise SimulationError(
        f"object {obj.name!r}: found no plausible grasp for the {('left', 'right')[model.hand]} hand at "
        f"t={t_start:.2f} s; try another seed"
    )


@dataclasses.dataclass(frozen=True)
class _GraspLimits:
    """What a candidate grasp is checked against: the object's pose at the grasp (``W``) and every 0.1 s of
    the hold (``W_hold [m, 4, 4]``), the shoulder the forearm points to, the cosine of the forearm cone, and
    the free hand's transit from its previous grasp (:func:`_free_hand_move`) or None."""

    W: np.ndarray
    W_hold: np.ndarray
    shoulder: np.ndarray
    cone: float
    transit: tuple | None


def _free_hand_move(previous_same, motion, prm, model, t_start: float):
    """The free hand's move from its previous grasp's retreat to this approach, or None for its first grasp:
    ``(hand points at the start [k, 3], the object's pose at the end, the approach offset, seconds)``.

    It must be humanly fast: the peak speed of a min-jerk move is 1.875 x the mean, and every point of the hand
    stays under :data:`MAX_TRANSIT_SPEED`.
    """
    if previous_same is None:
        return None
    t_from = float(np.max(previous_same.up[np.isfinite(previous_same.up)])) + prm.approach_time
    t_to = t_start - prm.touch_spread - prm.approach_time
    back = make_pose(np.eye(3), np.array([0.0, 0.0, prm.approach_distance]))
    P_from = motion.pose(np.array([t_from]))[0] @ previous_same.object_T_hand @ back
    return (apply(P_from, body_points(model)), motion.pose(np.array([t_to]))[0], back, max(t_to - t_from, 1e-3))


def _tries(obj, part, prefer) -> list[tuple[str, int]]:
    """The ``(part, relax)`` pairs to try, in order.

    The planned part first: strictly, then reaching around (no forearm-direction check); a part still short
    of visits (``prefer``) then with the forearm turned further (the back of the hand down to -0.7 all
    through the hold, then to HARD_DORSAL_UP: the person twists the forearm to reach a part that faces
    away); then the other parts, the short ones first; only then the planned part with the forearm turned
    further (a person would rather take another part than hold the object with the palm turned up); as a
    last resort (rare: long recordings), any part with only the table and the object as limits.
    """
    others = [p for p in prefer if p != part] + [p for p in obj.grasped_parts if p != part and p not in prefer]
    levels = {p: (0, 1, 2, 4) if p in prefer else (0, 1) for p in [part] + others}
    return [(part, r) for r in levels[part]] + [(p, r) for p in others for r in levels[p]] + \
        [(p, 2) for p in [part] + others if p not in prefer] + [(p, 3) for p in [part] + others]


def _acceptable(c, pts_A, relax: int, lim: _GraspLimits, prm, model, other, other_model) -> np.ndarray:
    """``[n]`` bool: the candidates ``c`` that pass the checks of level ``relax`` (see :func:`_tries`)."""
    ok = c["valid"].copy()
    if not ok.any():
        return ok
    T = lim.W @ c["object_T_hand"]
    OH = c["object_T_hand"]
    p_obj = np.einsum("nij,nkj->nki", OH[:, :3, :3], pts_A) + OH[:, None, :3, 3]  # [n, k, 3]
    z_hold = np.einsum("mj,nkj->nmk", lim.W_hold[:, 2, :3], p_obj) + lim.W_hold[None, :, 2, 3, None]
    ok &= np.all(z_hold > prm.table_height + 0.01, axis=(1, 2))
    dorsal_up = np.einsum("mj,nj->nm", lim.W_hold[:, 2, :3], OH[:, :3, 2])  # [n, m] z of the back's normal
    if relax == 0:
        joint = T[:, :3, :3] @ model.wrist_joint + T[:, :3, 3]
        fore = -T[:, :3, 0]
        to_sh = unit(lim.shoulder - joint)
        ok &= np.einsum("ni,ni->n", fore, to_sh) > lim.cone
    # the back of the hand does not face the floor (forearm pronation/supination limits)
    if relax != 3:
        floor = prm.min_dorsal_up if relax < 2 else -0.7 if relax == 2 else HARD_DORSAL_UP
        ok &= np.all(dorsal_up > floor, axis=1)
    if lim.transit is not None and relax != 3 and ok.any():
        p_from, W_to, back, dt = lim.transit
        idx = np.flatnonzero(ok)
        P_to = W_to @ c["object_T_hand"][idx] @ back
        p_to = np.einsum("nij,kj->nki", P_to[:, :3, :3], body_points(model)) + P_to[:, None, :3, 3]
        peak = 1.875 * np.max(np.linalg.norm(p_to - p_from[None], axis=-1), axis=1) / dt
        ok[idx] = peak < MAX_TRANSIT_SPEED
    if other is not None and ok.any():
        po = np.concatenate([apply(other.object_T_hand, body_points(other_model)),
                             apply(other.object_T_hand, other.nails_A)])
        idx = np.flatnonzero(ok)
        ch = c["object_T_hand"][idx]
        pn = np.einsum("nij,nkj->nki", ch[:, :3, :3], pts_A[idx]) + ch[:, None, :3, 3]
        dmin = np.min(np.linalg.norm(pn[:, :, None, :] - po[None, None, :, :], axis=-1), axis=(1, 2))
        ok[idx] = dmin > (prm.min_hand_gap if relax != 3 else 0.005)
    return ok


# -----------------------------------------------------------------------------------------------------
# sampling the plan on the frame grid
# -----------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Frames:
    """The plan on the frame grid; world positions are noise-free."""

    t: np.ndarray
    world_T_object: np.ndarray  # [T,4,4]
    world_T_hand: np.ndarray  # [T,2,4,4]
    hand_diodes: np.ndarray  # [T,2,9,3]
    hand_normals: np.ndarray  # [T,2,9,3] the way each LED faces, in the hand frame
    contact: np.ndarray  # [T,2,5]
    grasp_frames: list  # (start, end) per grasp
    world_diodes: np.ndarray  # [T,2,9,3]


def _interp_pose(P1, P2, s):
    R1, R2 = P1[:3, :3], P2[:3, :3]
    rv = log_so3(R1.T @ R2)
    R = R1 @ exp_so3(s[:, None] * rv)
    p = P1[:3, 3] + s[:, None] * (P2[:3, 3] - P1[:3, 3])
    return make_pose(R, p)


def _drift_pose(g: PlannedGrasp, theta: np.ndarray) -> np.ndarray:
    """``D(theta) [n,4,4]``: rotation by theta about the squeeze axis through the grasp centre, in A."""
    R = exp_so3(theta[:, None] * g.squeeze_A)
    p = g.centre_A - np.einsum("nij,j->ni", R, g.centre_A)
    return make_pose(R, p)


def drift_angle(seed: int, t_anchor: float, t_lo: float, t_hi: float, amplitude: float, tau: float,
                model: str = "ou", lever: float = 0.1):
    """The drift angle ``theta(t)`` (rad) of one grasp's hand about its squeeze axis, zero at ``t_anchor``.

    Knots every ``dk = min(0.1, tau / 5)`` s from ``t_anchor`` (forwards to ``t_hi``, backwards to ``t_lo``),
    joined by a cubic spline (a hand's wobble is smooth). ``model``:

    - ``"ou"`` — Ornstein–Uhlenbeck about the grasp's start configuration (the elastic equilibrium of a
      firm grip), exact discretisation on the knots: ``x[k+1] = phi x[k] + s sqrt(1 - phi^2) e[k]``,
      ``phi = exp(-dk / tau)``, ``s = amplitude / lever``; from ``x(t_anchor) = 0`` its standard deviation
      rises as ``s sqrt(1 - exp(-2 |t - t_anchor| / tau))`` to the stationary ``s``: the back of the hand
      (``lever`` from the axis) wobbles by ``amplitude`` (m, standard deviation), bounded in time.
    - ``"brownian"`` — the random walk ``x[k+1] = x[k] + s sqrt(dk) e[k]`` (``amplitude`` in m/sqrt(s)):
      unbounded, its spread grows as ``sqrt(|t - t_anchor|)`` over the grasp.

    Backwards from the anchor the same recursion runs on its own innovations (an OU is time-reversible).
    Returns a callable of times (``[n]`` -> ``[n]``).
    """
    if amplitude <= 0:
        return lambda tt: np.zeros(np.shape(tt))
    rng = np.random.default_rng(seed)
    if model == "ou":
        dk = min(0.1, tau / 5.0)
        phi = np.exp(-dk / tau)
        c = np.sqrt(1.0 - phi * phi)
    else:
        dk = 0.1
        phi, c = 1.0, np.sqrt(dk)
    s = amplitude / lever
    n_f = max(int(np.ceil((t_hi - t_anchor) / dk)) + 2, 2)
    n_b = max(int(np.ceil((t_anchor - t_lo) / dk)) + 2, 2)
    e = rng.standard_normal(n_f + n_b)
    fwd = lfilter([c], [1.0, -phi], e[:n_f])
    bwd = lfilter([c], [1.0, -phi], e[n_f:])
    kt = t_anchor + dk * np.arange(-n_b, n_f + 1)
    x = s * np.concatenate([bwd[::-1], [0.0], fwd])
    return CubicSpline(kt, x)


def sample_frames(plan: Plan, rate: float, drift: float, drift_tau: float = 0.5, drift_model: str = "ou") -> Frames:
    """Sample ``plan`` at ``rate`` Hz.

    ``drift`` — the hand's drift inside a grasp at the back of the hand: the stationary standard deviation
    (m) of an Ornstein–Uhlenbeck wobble of time constant ``drift_tau`` (s) with ``drift_model = "ou"``, or
    the rate (m/sqrt(s)) of a Brownian walk with ``"brownian"`` (see :func:`drift_angle`). Zero at each
    grasp's first A5 frame, so ``TrueGrasp.diodes_object`` there is the truth of the grasp."""
    T = int(round(plan.duration * rate))
    T = max(T, 2)
    t = np.arange(T) / rate
    W = plan.motion.pose(t)
    WH = np.zeros((T, 2, 4, 4))
    HD = np.zeros((T, 2, 9, 3))
    HN = np.zeros((T, 2, 9, 3))
    contact, grasp_frames = _contacts_and_grasp_frames(plan, t)
    drift_args = (drift, drift_tau, drift_model, float(np.mean(np.linalg.norm(plan.hands[0].back, axis=1))) + 0.07)
    for h in range(2):
        model = plan.hands[h]
        rest_nails, rest_n = _rest_shape(model)
        # fill: rest everywhere first
        WH[:, h] = plan.rest_poses[h]
        HD[:, h, :5] = rest_nails
        HN[:, h, :5] = rest_n
        prev = (plan.rest_poses[h], (rest_nails, rest_n), None)  # the last retreat's pose, shape and time
        for k, g in enumerate(plan.grasps):
            if g.hand == h:
                prev = _sample_grasp(plan, t, W, WH, HD, HN, k, g, grasp_frames[k][0], prev, drift_args)
        prev_end_pose, prev_end_shape, prev_end_t = prev
        if prev_end_t is not None:
            _transit(t, WH, HD, HN, h, prev_end_t, prev_end_t + 0.9, prev_end_pose, plan.rest_poses[h], prev_end_shape,
                     (rest_nails, rest_n), avoid=_avoid(plan, prev_end_t + 0.45), fill_tail=True)
        HD[:, h, 5:8] = model.back
        HN[:, h, 5:8] = np.tile([0.0, 0.0, 1.0], (3, 1))
        fd = plan.wrist_splines[h](t)
        HD[:, h, 8] = wrist_positions(model, fd[:, 0], fd[:, 1])
        wn = exp_so3(np.stack([np.zeros(T), fd[:, 0], fd[:, 1]], -1)) @ np.array([0.0, 0.0, 1.0])
        HN[:, h, 8] = wn
    world = HD @ np.swapaxes(WH[..., :3, :3], -1, -2) + WH[:, :, None, :3, 3]
    return Frames(t, W, WH, HD, HN, contact, grasp_frames, world)


def _contacts_and_grasp_frames(plan: Plan, t: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """``(contact [T, 2, 5] bool, [(first, end) frame of each grasp's A5 period])``."""
    contact = np.zeros((t.shape[0], 2, 5), bool)
    grasp_frames = []
    for g in plan.grasps:
        for f in np.flatnonzero(g.fingers):
            a, b = np.searchsorted(t, [g.down[f], g.up[f]], side="left")
            contact[a:b, g.hand, f] = True
    for g in plan.grasps:
        a5 = contact[:, g.hand, 0] & (contact[:, g.hand, 1:].sum(axis=1) >= 3)
        lo, hi = np.searchsorted(t, [g.start - 0.2, g.end + 0.2])
        idx = np.flatnonzero(a5[lo:hi]) + lo
        grasp_frames.append((int(idx[0]), int(idx[-1]) + 1))
    return contact, grasp_frames


def _sample_grasp(plan: Plan, t, W, WH, HD, HN, k: int, g, sfr: int, prev, drift_args):
    """Write grasp ``k`` of hand ``g.hand`` into ``WH``, ``HD``, ``HN``: the transit from ``prev`` (the last
    retreat's pose, shape and time), the approach, the hold (with the drift, zero at frame ``sfr``, the
    grasp's first A5 frame) and the retreat. Returns the retreat's end as the next ``prev``."""
    prm = plan.params
    h = g.hand
    prev_end_pose, prev_end_shape, prev_end_t = prev
    drift, drift_tau, drift_model, back_r = drift_args  # back_r: the lever of the back diodes
    t_down = float(np.min(g.down[np.isfinite(g.down)]))
    t_up = float(np.max(g.up[np.isfinite(g.up)]))
    a0 = t_down - prm.approach_time
    r1 = t_up + prm.approach_time
    theta = drift_angle(plan.drift_seeds[k], float(t[sfr]), a0 - 0.5, r1 + 0.5, drift, drift_tau, drift_model, back_r)
    open_n = g.nail_normals_A
    backoff = make_pose(np.eye(3), np.array([0.0, 0.0, prm.approach_distance]))
    # 1. transit from the previous pose (rest or the last retreat) to this approach's start
    start_pose = plan.motion.pose(np.array([a0]))[0] @ g.object_T_hand @ _drift_pose(g, theta(np.array([a0])))[0] @ backoff
    start_shape = (g.nails_A + prm.finger_opening * open_n, open_n)
    tr0 = prev_end_t if prev_end_t is not None else max(0.0, a0 - 0.9)
    _transit(t, WH, HD, HN, h, tr0, a0, prev_end_pose, start_pose, prev_end_shape, start_shape,
             avoid=_avoid(plan, 0.5 * (tr0 + a0)))
    # 2. approach: backed off along the back of the hand, fingers open, moving with the object
    j0, j1 = np.searchsorted(t, [a0, t_down])
    if j1 > j0:
        sj = 1.0 - min_jerk((t[j0:j1] - a0) / prm.approach_time)
        off = make_pose(np.eye(3)[None].repeat(j1 - j0, 0), sj[:, None] * np.array([0, 0, prm.approach_distance]))
        WH[j0:j1, h] = W[j0:j1] @ g.object_T_hand @ _drift_pose(g, theta(t[j0:j1])) @ off
        HD[j0:j1, h, :5] = g.nails_A[None] + sj[:, None, None] * prm.finger_opening * open_n[None]
        HN[j0:j1, h, :5] = open_n
    # 3. the grasp: fixed to the object but for the drift (zero at the grasp's first A5 frame)
    i0, i1 = np.searchsorted(t, [t_down, t_up])
    if i1 > i0:
        WH[i0:i1, h] = W[i0:i1] @ g.object_T_hand @ _drift_pose(g, theta(t[i0:i1]))
        HD[i0:i1, h, :5] = g.nails_A
        HN[i0:i1, h, :5] = open_n
    # 4. retreat
    q0, q1 = np.searchsorted(t, [t_up, r1])
    end_drift = _drift_pose(g, theta(np.array([t_up])))[0]
    if q1 > q0:
        sq = min_jerk((t[q0:q1] - t_up) / prm.approach_time)
        off = make_pose(np.eye(3)[None].repeat(q1 - q0, 0), sq[:, None] * np.array([0, 0, prm.approach_distance]))
        WH[q0:q1, h] = W[q0:q1] @ g.object_T_hand @ end_drift @ off
        HD[q0:q1, h, :5] = g.nails_A[None] + sq[:, None, None] * prm.finger_opening * open_n[None]
        HN[q0:q1, h, :5] = open_n
    end_pose = plan.motion.pose(np.array([r1]))[0] @ g.object_T_hand @ end_drift @ backoff
    return end_pose, (g.nails_A + prm.finger_opening * open_n, open_n), r1


def _avoid(plan: Plan, tm: float):
    """The object's centroid at ``tm`` and the clearance a free hand keeps from it."""
    c = apply(plan.motion.pose(np.array([tm]))[0], plan.obj.centroid)
    return c, plan.obj.bounding_radius + 0.06


def _transit(t, WH, HD, HN, h, t0, t1, P0, P1, S0, S1, avoid=None, fill_tail=False):
    """Min-jerk move of hand ``h`` from pose ``P0``/shape ``S0`` at ``t0`` to ``P1``/``S1`` at ``t1`` (with
    ``fill_tail`` the hand stays at ``P1`` to the end of the recording). ``avoid = (centre, radius)``:
    where the straight path would pass closer than ``radius`` to ``centre`` (the object), the hand goes
    round it on a quadratic Bézier curve whose midpoint is ``radius`` away."""
    i0, i1 = np.searchsorted(t, [t0, t1])
    if i1 > i0:
        s = min_jerk((t[i0:i1] - t0) / max(t1 - t0, 1e-9))
        Ps = _interp_pose(P0, P1, s)
        if avoid is not None:
            centre, radius = avoid
            a, b = P0[:3, 3], P1[:3, 3]
            m = 0.5 * (a + b)
            d = m - centre
            if np.linalg.norm(d) < radius:
                d = d if np.linalg.norm(d) > 1e-6 else np.array([0.0, 0.0, 1.0])
                ctrl = 2.0 * (centre + radius * unit(d)) - m
                Ps[:, :3, 3] = ((1 - s) ** 2)[:, None] * a + (2 * s * (1 - s))[:, None] * ctrl + (s**2)[:, None] * b
        WH[i0:i1, h] = Ps
        HD[i0:i1, h, :5] = S0[0][None] + s[:, None, None] * (S1[0] - S0[0])[None]
        n = S0[1][None] + s[:, None, None] * (S1[1] - S0[1])[None]
        HN[i0:i1, h, :5] = unit(n)
    if fill_tail:
        WH[i1:, h] = P1
        HD[i1:, h, :5] = S1[0]
        HN[i1:, h, :5] = S1[1]
