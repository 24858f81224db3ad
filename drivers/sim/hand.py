"""The gloved hand: where its diodes sit, and how it closes on a part in a precision grasp (A4/A5).

**Hand frame** ``A`` (anatomical, one per hand, right-handed; metres): origin at the centre of the back of
the hand, ``x`` distal (wrist -> knuckles), ``z`` dorsal (out of the back of the hand), ``y = z × x``. For
the right hand ``+y`` is the thumb side; the left hand is the mirror image (its layout has ``y`` negated), so
that for both hands the index finger lies towards ``chirality * y``.

**Rigid diodes** (constant in ``A`` for the whole recording: the same glove on the same hand) — ``BACK1``
and ``BACK2`` over the index and little knuckles (the mid-hand diodes of eq. 13), ``BACK3`` over the
metacarpals nearer the wrist; with a precision grasp they sit some 6–10 cm behind the fingertips.

**Wrist diode** — on the back of the wrist, *not* rigid with the hand (A2): it turns with the forearm about
the wrist joint by the flexion and deviation angles of the wrist (a smooth random process, see
:func:`wrist_positions`), which moves it by several millimetres to a centimetre or more in ``A``.

**Nail diodes** — per grasp: a finger in contact has its nail diode at ``contact + d_f * n_out`` (``n_out``
the object's outward normal at the contact, ``d_f`` the finger's offset, 8–14 mm) — exactly the model of
:func:`dualgrasp_fg.calibration.contact_points` inverted; a finger that does not touch is curled in above
the part. Off the object the fingers open by a few centimetres.

A grasp is built from a :class:`~drivers.sim.objects.GraspSite` frame ``(c, a, y)``: the squeeze direction
is ``u = a × y``; the thumb presses on the part's ``-u`` side at row position ``+1.0 s`` (between index and
middle), the fingers on the ``+u`` side at ``(+1.5, +0.5, -0.5, -1.5) s`` along ``chirality * y`` (``s`` the
finger spacing, 17–21 mm). Contacts are found by casting rays onto the object.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._se3 import exp_so3, make_pose, unit

__all__ = ["HandModel", "hand_model", "grasp_candidates", "wrist_positions", "DEFAULT_FINGER_OFFSETS"]

#: Mean nail-diode-to-contact distances (m) by finger, thumb..little: fingertip thickness (nail plate + pulp)
#: of adult fingers; thumb thickest, little thinnest. Each simulated hand draws its own around these.
DEFAULT_FINGER_OFFSETS = np.array([0.0125, 0.0112, 0.0115, 0.0106, 0.0095])

_RAY = 0.4


@dataclasses.dataclass(frozen=True)
class HandModel:
    """One hand's fixed geometry in its frame ``A`` (see the module docstring); metres."""

    hand: int
    chirality: float
    back: np.ndarray  # [3, 3] BACK1, BACK2, BACK3
    wrist_joint: np.ndarray  # [3]
    wrist_diode: np.ndarray  # [3] at zero wrist angles
    thumb_base: np.ndarray  # [3]
    knuckles: np.ndarray  # [4, 3] index..little MCP joints
    palm: np.ndarray  # [k, 3] points on the palm and fingers used for collision checks


def hand_model(hand: int, scale: float = 1.0) -> HandModel:
    """The hand ``hand`` (0 left, 1 right) scaled by ``scale`` (1.0 = an adult hand ~19 cm long)."""
    chi = 1.0 if hand == 1 else -1.0
    m = np.array([1.0, chi, 1.0]) * scale
    back = np.array([[0.022, 0.022, 0.016], [0.020, -0.024, 0.016], [-0.028, 0.006, 0.019]]) * m
    joint = np.array([-0.072, 0.0, 0.0]) * m
    wrist = np.array([-0.086, 0.0, 0.022]) * m
    thumb = np.array([-0.035, 0.040, -0.012]) * m
    knuckles = np.array([[0.030, 0.024, 0.0], [0.032, 0.006, 0.0], [0.030, -0.012, 0.0], [0.025, -0.028, 0.0]]) * m
    palm = np.array([[0.0, 0.0, -0.012], [0.02, 0.02, -0.012], [0.02, -0.02, -0.012], [-0.03, 0.0, -0.012],
                     [-0.02, 0.03, -0.012], [0.03, 0.0, 0.0]]) * m
    return HandModel(hand, chi, back, joint, wrist, thumb, knuckles, palm)


def wrist_positions(model: HandModel, flex: np.ndarray, dev: np.ndarray) -> np.ndarray:
    """The wrist diode in ``A`` ``[n, 3]`` for wrist flexion ``flex`` and deviation ``dev`` (rad, ``[n]``):
    the forearm (and the diode on it) turns about the wrist joint, flexion about ``y``, deviation about
    ``z``."""
    rv = np.stack([np.zeros_like(flex), flex, dev], axis=-1)
    R = exp_so3(rv)
    return model.wrist_joint + np.einsum("nij,j->ni", R, model.wrist_diode - model.wrist_joint)


def body_points(model: HandModel) -> np.ndarray:
    """Points of the hand in ``A`` (back diodes, wrist, palm, knuckles, wrist joint) for collision checks."""
    return np.concatenate([model.back, model.wrist_diode[None], model.palm, model.knuckles, model.wrist_joint[None]])


def grasp_candidates(obj, site, model: HandModel, offsets: np.ndarray, rng: np.random.Generator, n: int):
    """``n`` candidate grasps of ``site`` on ``obj`` by hand ``model``; all arrays in the object body frame.

    Returns a dict of arrays over candidates: ``valid [n]`` (the grasp is geometrically possible: every
    finger of the grasp hits the site's part from the right side, within reach, and no part of the hand is
    inside the object), ``fingers [n,5]`` bool, ``contacts [n,5,3]`` (NaN where not touching),
    ``normals [n,5,3]``, ``object_T_hand [n,4,4]`` (frame ``A``), ``nails_A [n,5,3]`` and
    ``nail_normals_A [n,5,3]`` (nail diodes and the way they face, in ``A``), ``centre [n,3]``,
    ``approach [n,3]``, ``squeeze [n,3]`` (``u``, thumb -> fingers).
    """
    c, a, u, sc, fingers, lateral, side, origin, ray = _finger_rays(site, model, rng, n)
    hit, contacts, normals, valid = _contacts_on_part(obj, site, c, u, fingers, origin, ray)
    R, xA, yA, zA, origin_A = _hand_frame(model, rng, n, sc, a, u, fingers, contacts)
    nails = contacts + np.asarray(offsets, float)[None, :, None] * normals
    nail_n = normals.copy()
    # a finger that does not touch: curled in over the part, its nail facing the back of the hand
    kn_world = origin_A[:, None, :] + np.einsum("nij,kj->nki", R, model.knuckles)
    free = ~fingers
    target = np.where(hit[..., None], contacts, lateral + side[None, :, None] * site.half_width * u[:, None, :])
    curled = kn_world[:, 3] + 0.75 * (target[:, 4] - kn_world[:, 3]) + 0.012 * zA
    nails[:, 4] = np.where(free[:, 4, None], curled, nails[:, 4])
    nail_n[:, 4] = np.where(free[:, 4, None], zA, nail_n[:, 4])
    contacts = np.where(fingers[..., None], contacts, np.nan)
    normals = np.where(fingers[..., None], normals, np.nan)
    valid &= _reachable_and_outside(obj, model, R, origin_A, nails, kn_world, fingers)
    object_T_hand = make_pose(R, origin_A)
    Rt = np.swapaxes(R, -1, -2)
    nails_A = np.einsum("nij,nkj->nki", Rt, nails - origin_A[:, None, :])
    nail_normals_A = np.einsum("nij,nkj->nki", Rt, nail_n)
    return dict(valid=valid, fingers=fingers, contacts=contacts, normals=normals, object_T_hand=object_T_hand,
                nails_A=nails_A, nail_normals_A=nail_normals_A, centre=c, approach=a, squeeze=u)


def _finger_rays(site, model: HandModel, rng: np.random.Generator, n: int):
    """The grasp's sampled geometry and one ray per finger towards the surface (object frame).

    Returns ``(centre [n,3], approach a [n,3], squeeze u [n,3], hand scale, fingers [n,5], lateral [n,5,3]
    (each finger's place across the row), side [5] (-1 thumb, +1 fingers), ray origins [n,5,3], ray
    directions [n,5,3])``.
    """
    chi = model.chirality
    c, a, y = site.sample(rng, n, chi)
    a = unit(a)
    y = unit(y - np.sum(y * a, -1, keepdims=True) * a)
    u = np.cross(a, y)
    sc = np.linalg.norm(model.knuckles[0] - model.knuckles[3]) / 0.0533  # hand size relative to default
    s = rng.uniform(0.017, 0.021, n) * site.spacing * sc
    four = rng.random(n) < site.four_finger_p
    fingers = np.ones((n, 5), bool)
    fingers[:, 4] = four
    row = np.array([1.0, 1.5, 0.5, -0.5, -1.5])  # thumb, index, middle, ring, little (times chi * s)
    yoff = chi * (row[None, :] + rng.uniform(-0.2, 0.2, (n, 5))) * s[:, None]
    if site.wrap == (0, 0):
        wrap = np.zeros((n, 5))
    else:
        w0 = rng.uniform(site.wrap[0], site.wrap[1], n)[:, None]
        wrap = (w0 + rng.uniform(-0.1, 0.1, (n, 5))) * site.half_width
    side = np.array([-1.0, 1.0, 1.0, 1.0, 1.0])  # thumb on the -u side
    lateral = c[:, None, :] + yoff[..., None] * y[:, None, :] + wrap[..., None] * a[:, None, :]
    if site.mode == "radial":
        d = unit(side[None, :, None] * site.half_width * u[:, None, :] + (lateral - c[:, None, :]))
        origin = c[:, None, :] + _RAY * d
        ray = -d
    else:
        origin = lateral + side[None, :, None] * _RAY * u[:, None, :]
        ray = -side[None, :, None] * np.broadcast_to(u[:, None, :], (n, 5, 3))
    return c, a, u, sc, fingers, lateral, side, origin, ray


def _contacts_on_part(obj, site, c, u, fingers, origin, ray):
    """``(hit [n,5], contacts [n,5,3], normals [n,5,3], valid [n])``: where the rays meet the surface, and
    whether every finger of a grasp presses on the site's part, near its centre, with a plausible width."""
    t = obj.raycast(origin, ray)
    hit = np.isfinite(t)
    contacts = origin + np.where(hit, t, 0.0)[..., None] * ray
    normals = obj.normal(contacts)
    parts = obj.part_of(contacts)
    pi = obj.part_names.index(site.part)
    good = hit & (parts == pi)
    # pressing into the surface, not grazing it
    facing = np.einsum("nfi,nfi->nf", normals, -ray) > 0.35
    good &= facing
    near = np.linalg.norm(contacts - c[:, None, :], axis=-1) < 0.09
    good &= near
    valid = np.all(good | ~fingers, axis=1)
    width = np.einsum("ni,ni->n", contacts[:, 1:4].mean(axis=1) - contacts[:, 0], u)
    valid &= (width > 0.008) & (width < 0.11)
    return hit, contacts, normals, valid


def _hand_frame(model: HandModel, rng: np.random.Generator, n: int, sc, a, u, fingers, contacts):
    """``(R [n,3,3], xA, yA, zA, origin_A [n,3])``: the hand frame ``A`` in the object frame.

    Its distal axis is tilted from ``u`` towards the part by a random angle, the back of the hand faces away
    from the part, and across the row the knuckles sit over the fingers in contact.
    """
    beta = rng.uniform(np.deg2rad(5), np.deg2rad(35), n)[:, None]
    xA = np.cos(beta) * u + np.sin(beta) * a
    zA = -np.cos(beta) * a + np.sin(beta) * u
    yA = np.cross(zA, xA)
    R = np.stack([xA, yA, zA], axis=-1)  # columns: A axes in the object frame
    centroid = np.where(fingers[..., None], contacts, 0.0).sum(1) / fingers.sum(1)[:, None]
    Lz = rng.uniform(0.055, 0.075, n) * sc
    Lx = rng.uniform(-0.035, -0.005, n) * sc
    origin_A = centroid + Lz[:, None] * zA + Lx[:, None] * xA
    fing = fingers.copy()
    fing[:, 0] = False
    row_c = np.where(fing[..., None], contacts, 0.0).sum(1) / fing.sum(1)[:, None]
    shift = np.einsum("ni,ni->n", row_c - origin_A, yA) - model.knuckles.mean(0)[1]
    return R, xA, yA, zA, origin_A + shift[:, None] * yA


def _reachable_and_outside(obj, model: HandModel, R, origin_A, nails, kn_world, fingers) -> np.ndarray:
    """``[n]``: the fingertips within reach of their knuckles (4-10 cm, thumb 3-11 cm from its base) and
    nothing of the hand inside the object."""
    reach = np.linalg.norm(nails[:, 1:] - kn_world, axis=-1)
    lo = np.where(fingers[:, 1:], 0.035, 0.02)
    valid = np.all((reach > lo) & (reach < 0.105), axis=1)
    th_base = origin_A + np.einsum("nij,j->ni", R, model.thumb_base)
    th = np.linalg.norm(nails[:, 0] - th_base, axis=-1)
    valid &= (th > 0.025) & (th < 0.11)
    body = origin_A[:, None, :] + np.einsum("nij,kj->nki", R, body_points(model))
    mids = (kn_world + nails[:, 1:]) / 2
    valid &= np.all(obj.sdf(body) > 0.012, axis=1)
    valid &= np.all(obj.sdf(mids) > 0.004, axis=1)
    valid &= np.all(obj.sdf(nails) > 0.004, axis=1)
    return valid
