"""The glove calibration session (Section III-B.3): every finger presses on a table of known plane.

Each hand, independently and at the same time, presses each of its fingers ``presses`` times on the table
top ``z = table_height`` (plane ``[0, 0, 1, -table_height]``). With ``interleaved`` (the recommended
protocol) the presses go in rounds — thumb to little, then again — so that one finger's presses are a round
(about 8 s) apart, well beyond the ~1 s correlation time of the tracker's slowly varying error; otherwise each
finger makes all its presses (about 1.6 s apart) before the next finger, thumb to little. Each press lands at a
fresh spot in front of that hand: the finger extended down, the others curled 3–4 cm higher, the hand turned
by a random yaw and tilted by up to 10°. During a press the nail diode sits ``d_f`` above the plane along its
normal (``d_f`` the true offset of that finger, :attr:`GroundTruth.diode_offsets`), changed per press by the
pad's compression (``NoiseProfile.calib_press_sigma``); its FSR reads a touch for the press. The session is seen by
the same cameras with the same noise as the demonstration (no object in the scene).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from dualgrasp_fg.recording import CalibrationSession

from ._se3 import exp_so3, log_so3, make_pose, min_jerk, rot_z
from .hand import wrist_positions
from .noise import NoiseProfile, camera_positions, fsr_signals, observe, visibility

__all__ = ["calibration_session"]


def _shape(model, finger: int):
    """Nails ``[5, 3]`` in ``A`` while ``finger`` presses (extended down), the others curled."""
    chi = model.chirality
    nails = np.empty((5, 3))
    nails[0] = model.thumb_base + np.array([0.03, 0.02 * chi, -0.022])
    nails[1:] = model.knuckles + np.array([0.045, 0.0, -0.03])
    if finger == 0:
        nails[0] = model.thumb_base + np.array([0.045, 0.025 * chi, -0.068])
    else:
        nails[finger] = model.knuckles[finger - 1] + np.array([0.055, 0.0, -0.068])
    return nails


def calibration_session(plan, rate: float, profile: NoiseProfile, seed: int, presses: int = 12,
                        interleaved: bool = True) -> CalibrationSession:
    """The table-touch session for the hands and offsets of ``plan`` (see the module docstring)."""
    ss = np.random.SeedSequence([int(seed), 7])
    r_plan, r_shape, r_noise, r_fsr = [np.random.default_rng(s) for s in ss.spawn(4)]
    prm = plan.params
    table = prm.table_height
    schedule, t_end = _press_schedule(plan, profile, r_plan, presses, interleaved)
    T = int(round(t_end * rate))
    t = np.arange(T) / rate
    WH = np.zeros((T, 2, 4, 4))
    HD = np.zeros((T, 2, 9, 3))
    for h in range(2):
        model = plan.hands[h]
        _press_motion(model, schedule[h], t, WH[:, h], HD[:, h])
        HD[:, h, 5:8] = model.back
        kt = np.arange(-0.5, t_end + 1.0, 0.4)
        ang = CubicSpline(kt, r_shape.standard_normal((kt.size, 2)) * np.deg2rad([prm.wrist_flex_deg, prm.wrist_dev_deg]), axis=0)(t)
        HD[:, h, 8] = wrist_positions(model, ang[:, 0], ang[:, 1])
    world = np.einsum("thij,thkj->thki", WH[..., :3, :3], HD) + WH[:, :, None, :3, 3]
    up_axis = np.einsum("thij,j->thi", WH[..., :3, :3], np.array([0.0, 0.0, 1.0]))
    normals = np.broadcast_to(up_axis[:, :, None, :], world.shape)
    cams = camera_positions(profile.cameras, np.array([prm.start_xy[0], prm.start_xy[1], table + prm.work_height]))
    seen = visibility(world, normals, cams, profile)
    diodes, _ = observe(t, world, seen, profile, r_noise)
    touches = [(h, f, down, up) for h in range(2) for f, down, up, *_ in schedule[h]]
    _, fsr = fsr_signals(t, touches, profile, r_shape, r_fsr)
    return CalibrationSession(t=t, diodes=diodes, fsr=fsr, plane=np.array([0.0, 0.0, 1.0, -table]))


def _press_schedule(plan, profile: NoiseProfile, r_plan: np.random.Generator, presses: int, interleaved: bool):
    """``(per hand: [(finger, t_down, t_up, R, touch point [3], offset d)], the session's end time)``: the
    presses of each finger on the table, at random places and orientations in front of the operator."""
    prm = plan.params
    schedule = []
    t_end = 0.0
    for h in range(2):
        chi = plan.hands[h].chirality
        tt = 0.4 + r_plan.uniform(0, 0.2)
        items = []
        order = [f for _ in range(presses) for f in range(5)] if interleaved else \
            [f for f in range(5) for _ in range(presses)]
        for f in order:
            yaw = r_plan.uniform(-0.5, 0.5) + np.pi / 2 - 0.3 * chi
            tilt = exp_so3(np.deg2rad(10.0) * np.sqrt(r_plan.random()) * np.append(
                np.array([np.cos(a := r_plan.uniform(0, 2 * np.pi)), np.sin(a)]), 0.0))
            R = tilt @ rot_z(yaw)
            p = np.array([prm.start_xy[0] + chi * r_plan.uniform(0.12, 0.28),
                          prm.start_xy[1] + r_plan.uniform(-0.08, 0.08), prm.table_height])
            d = plan.offsets[h, f] + profile.calib_press_sigma * r_plan.standard_normal()
            down = tt + 0.35
            up = down + r_plan.uniform(0.4, 0.7)
            items.append((f, down, up, R, p, d))
            tt = up + 0.3 + r_plan.uniform(0.3, 0.6)
        schedule.append(items)
        t_end = max(t_end, tt + 0.3)
    return schedule, t_end


def _press_motion(model, items, t: np.ndarray, WH: np.ndarray, HD: np.ndarray) -> None:
    """Fill one hand's poses ``WH [T, 4, 4]`` and nail diodes ``HD [T, 9, 3]`` (``[:, :5]``) for its presses:
    at each press's contact, and 3 cm above it before and after, joined by minimum-jerk moves."""
    n = np.array([0.0, 0.0, 1.0])
    keys_t, keys_P, keys_shape = [], [], []
    for f, down, up, R, p, d in items:
        nails = _shape(model, f)
        target = p + d * n
        o = target - R @ nails[f]
        above = make_pose(R, o + 0.03 * n)
        at = make_pose(R, o)
        keys_t += [down - 0.35, down, up, up + 0.3]
        keys_P += [above, at, at, above]
        keys_shape += [nails] * 4
    WH[:] = keys_P[0]
    HD[:, :5] = keys_shape[0]
    for k in range(len(keys_t) - 1):
        a, b = np.searchsorted(t, [keys_t[k], keys_t[k + 1]])
        if b <= a:
            continue
        s = min_jerk((t[a:b] - keys_t[k]) / (keys_t[k + 1] - keys_t[k]))
        P0, P1 = keys_P[k], keys_P[k + 1]
        # the rotation is the same at both ends within a press; between presses slerp-free blend is fine
        # because consecutive keys of different presses are joined through the 'above' poses
        if np.allclose(P0[:3, :3], P1[:3, :3]):
            R = np.broadcast_to(P0[:3, :3], (b - a, 3, 3))
        else:
            R = P0[:3, :3] @ exp_so3(s[:, None] * log_so3(P0[:3, :3].T @ P1[:3, :3]))
        WH[a:b] = make_pose(R, P0[:3, 3] + s[:, None] * (P1[:3, 3] - P0[:3, 3]))
        HD[a:b, :5] = keys_shape[k] + s[:, None, None] * (keys_shape[k + 1] - keys_shape[k])
        WH[b:] = P1
        HD[b:, :5] = keys_shape[k + 1]
