"""Test helpers for the features: ObjectModels built by hand or straight from a simulated recording's truth.

- :func:`synthetic_drill` — a drill-like object built from two cylinders (handle along z, core along x), with
  grasps placed by hand: handle grasps all approached from the same side, core grasps from all around.
  No simulator needed; the true contact points and part axes come with it.
- :func:`model_from_truth` — an ObjectModel whose contacts and hand configurations are the simulator's true
  ones (optionally with Gaussian noise added and a matching covariance), in the model's object-frame
  convention (the world frame at the first held frame).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dualgrasp_fg.layout import FINGERS, WRIST
from dualgrasp_fg.model import GraspEstimate, ObjectModel, SolverReport


@dataclasses.dataclass(frozen=True)
class Cylinder:
    name: str
    origin: np.ndarray  # a point on the axis (metres)
    axis: np.ndarray  # unit
    radius: float
    length: float

    def frame(self):
        a = self.axis / np.linalg.norm(self.axis)
        e = np.eye(3)[int(np.argmin(np.abs(a)))]
        u = np.cross(a, e)
        u /= np.linalg.norm(u)
        return a, u, np.cross(a, u)


def cylinder_grasp(cyl: Cylinder, s: float, phi: float, rng, offset=0.011, spacing=0.019, jitter=0.002):
    """True contacts [5, 3] and hand diodes [9, 3] of a thumb-opposing-four grasp on a cylinder.

    The hand lies on the side ``r(phi)`` of the axis (its back ~5 cm outside the surface), the thumb at azimuth
    ``phi + 90°``, the four fingers at ``phi - 90°`` spread along the axis around axial position ``s``.
    """
    a, u, v = cyl.frame()

    def radial(ang):
        return np.cos(ang) * u + np.sin(ang) * v

    def surf(ax, ang):
        return cyl.origin + ax * a + cyl.radius * radial(ang)

    contacts = np.zeros((5, 3))
    nails = np.zeros((5, 3))
    angs = [phi + np.pi / 2] + [phi - np.pi / 2] * 4
    axial = [s] + [s + k * spacing for k in (-1.5, -0.5, 0.5, 1.5)]
    for k in range(5):
        ang = angs[k] + rng.normal(0, jitter / cyl.radius)
        ax = axial[k] + rng.normal(0, jitter)
        contacts[k] = surf(ax, ang)
        nails[k] = contacts[k] + offset * radial(ang)
    r = radial(phi)
    back = cyl.origin + s * a + (cyl.radius + 0.05) * r
    diodes = np.zeros((9, 3))
    diodes[:5] = nails
    diodes[5] = back - 0.015 * a
    diodes[6] = back + 0.015 * a
    diodes[7] = back + 0.03 * np.cross(a, r)
    diodes[WRIST] = back + 0.07 * r - 0.02 * a
    return contacts, diodes


def make_grasp(gid, hand, contacts, diodes, sigma=0.0, rng=None, fingers=FINGERS, cov=True, frames_per=100):
    """A GraspEstimate from (true) contacts and diodes, with N(0, sigma^2 I) noise added to each contact."""
    contacts = np.array(contacts, float)
    if sigma > 0:
        contacts = contacts + rng.normal(0.0, sigma, contacts.shape)
    mask = np.array([f in fingers for f in FINGERS])
    contacts[~mask] = np.nan
    ccov = None
    if cov:
        ccov = np.full((5, 3, 3), np.nan)
        ccov[mask] = max(sigma, 1e-4) ** 2 * np.eye(3)
    start = gid * frames_per
    return GraspEstimate(
        id=gid, hand=hand, start=start, end=start + 2 * frames_per, t_start=start / 100.0,
        t_end=(start + 2 * frames_per) / 100.0, fingers=tuple(fingers), diodes_object=diodes, contacts=contacts,
        contact_cov=ccov,
    )


def model_of(grasps, method="svd", meta=None):
    n = max(g.end for g in grasps) if grasps else 1
    frames = np.arange(n)
    return ObjectModel(
        method=method, frames=frames, t=frames / 100.0, world_T_object=np.broadcast_to(np.eye(4), (n, 4, 4)),
        covariance=None, grasps=tuple(grasps), solver=SolverReport(), meta=meta or {},
    )


DRILL_HANDLE = Cylinder("handle", np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 0.020, 0.12)
DRILL_CORE = Cylinder("core", np.array([-0.04, 0.0, 0.17]), np.array([1.0, 0.0, 0.0]), 0.028, 0.18)


def synthetic_drill(seed=0, n_handle=6, n_core=6, sigma=0.0015, cov=True):
    """A drill-like model: ``n_handle`` grasps on the handle (approached from -x, within ±10°) and ``n_core`` on
    the core (approached from azimuths spread over 240° away from the handle), contacts with N(0, sigma²)
    noise. Returns ``(model, true_contacts {grasp id: [5, 3]}, parts [G] names, axes {part: unit axis})``."""
    rng = np.random.default_rng(seed)
    grasps, truth, parts = [], {}, []
    plan = [("handle", i) for i in range(n_handle)] + [("core", i) for i in range(n_core)]
    order = rng.permutation(len(plan))
    for gid, k in enumerate(order):
        part, i = plan[k]
        if part == "handle":
            cyl = DRILL_HANDLE
            s = rng.uniform(0.035, 0.085)
            a, u, v = cyl.frame()
            base = np.arctan2(np.array([-1.0, 0, 0]) @ v, np.array([-1.0, 0, 0]) @ u)  # hand behind the handle
            phi = base + np.radians(rng.uniform(-10, 10))
        else:
            cyl = DRILL_CORE
            s = rng.uniform(0.05, 0.13)
            a, u, v = cyl.frame()
            down = np.arctan2(np.array([0, 0, -1.0]) @ v, np.array([0, 0, -1.0]) @ u)  # the handle is below
            phi = down + np.radians(60 + 240 * (i + rng.uniform(0.1, 0.9)) / n_core)
        c, d = cylinder_grasp(cyl, s, phi, rng)
        grasps.append(make_grasp(gid, gid % 2, c, d, sigma=sigma, rng=rng, cov=cov))
        truth[gid] = c
        parts.append(part)
    return model_of(grasps), truth, parts, {"handle": DRILL_HANDLE.axis, "core": DRILL_CORE.axis}


def model_from_truth(rec, sigma=0.0, seed=0, method="truth"):
    """An ObjectModel from a simulated recording's ground truth (drivers.sim), in the model's convention.

    Contacts and rigid diodes: the true grasp's ``contacts_object`` / ``diodes_object`` (object body frame)
    mapped by ``world_T_body(t0)`` into the world frame at the first held frame ``t0``; the wrist row: the
    mean over the grasp of the true wrist position in that frame. ``sigma`` adds N(0, sigma²) noise to the
    contacts (and sets ``contact_cov = sigma² I``).
    """
    truth = rec.truth
    rng = np.random.default_rng(seed)
    t0 = truth.grasps[0].start
    t1 = truth.grasps[-1].end
    T0 = truth.world_T_object[t0]
    frames = np.arange(t0, t1)
    # world_T_objframe(t) = world_T_body(t) @ inv(world_T_body(t0))
    wto = truth.world_T_object[t0:t1] @ np.linalg.inv(T0)
    grasps = []
    for gid, tg in enumerate(truth.grasps):
        mask = np.asarray(tg.fingers, bool)
        c = np.asarray(tg.contacts_object) @ T0[:3, :3].T + T0[:3, 3]
        d = np.asarray(tg.diodes_object) @ T0[:3, :3].T + T0[:3, 3]
        # the wrist: its world position over the grasp, in the object frame, averaged
        ts = np.arange(tg.start, tg.end)
        wh = truth.world_T_hand[ts, tg.hand]
        w_world = np.einsum("tij,tj->ti", wh[:, :3, :3], truth.hand_diodes[ts, tg.hand, WRIST]) + wh[:, :3, 3]
        objT = np.linalg.inv(wto[ts - t0])
        w_obj = np.einsum("tij,tj->ti", objT[:, :3, :3], w_world) + objT[:, :3, 3]
        d[WRIST] = w_obj.mean(axis=0)
        if sigma > 0:
            c = c + rng.normal(0.0, sigma, c.shape)
        c[~mask] = np.nan
        ccov = None
        if sigma > 0:
            ccov = np.full((5, 3, 3), np.nan)
            ccov[mask] = sigma**2 * np.eye(3)
        grasps.append(GraspEstimate(
            id=gid, hand=tg.hand, start=tg.start, end=tg.end, t_start=float(rec.t[tg.start]),
            t_end=float(rec.t[tg.end - 1]), fingers=tuple(f for f, on in zip(FINGERS, mask) if on),
            diodes_object=d, contacts=c, contact_cov=ccov,
        ))
    return ObjectModel(method=method, frames=frames, t=rec.t[t0:t1], world_T_object=wto, covariance=None,
                       grasps=tuple(grasps), solver=SolverReport())


def sphere_grasp(centre, radius, approach, row, rng, offset=0.011):
    """True contacts [5, 3] and diodes [9, 3] of a thumb-opposing-four grasp on a sphere: the hand comes
    along ``approach``, the fingers lie along ``row`` (⊥ approach) on the far side of the squeeze axis."""
    a = approach / np.linalg.norm(approach)
    y = row - (row @ a) * a
    y /= np.linalg.norm(y)
    u = np.cross(a, y)
    dirs = [-u + 0.45 * y] + [u + k * 0.5 * y for k in (0.75, 0.25, -0.25, -0.75)]
    contacts = np.array([centre + radius * d / np.linalg.norm(d) for d in dirs])
    contacts += rng.normal(0.0, 0.001, contacts.shape)
    normals = (contacts - centre) / np.linalg.norm(contacts - centre, axis=1, keepdims=True)
    diodes = np.zeros((9, 3))
    diodes[:5] = contacts + offset * normals
    back = centre - (radius + 0.05) * a
    diodes[5], diodes[6], diodes[7] = back + 0.015 * y, back - 0.015 * y, back - 0.03 * u
    diodes[WRIST] = back - 0.06 * a - 0.05 * u
    return contacts, diodes


def synthetic_orange(seed=0, n=10, sigma=0.0015):
    """An orange (sphere r 40 mm): ``n`` grasps from random directions with random finger rows."""
    rng = np.random.default_rng(seed)
    centre = np.array([0.0, 0.0, 0.04])
    grasps, truth = [], {}
    for gid in range(n):
        a = rng.standard_normal(3)
        c, d = sphere_grasp(centre, 0.04, a, rng.standard_normal(3), rng)
        grasps.append(make_grasp(gid, gid % 2, c, d, sigma=sigma, rng=rng))
        truth[gid] = c
    return model_of(grasps), truth


def true_points(model, rec):
    """For a model from :func:`model_from_truth` (grasp id = true grasp index): each grasp's true contact
    points in the model's object frame (the world frame at the first held frame)."""
    T0 = rec.truth.world_T_object[int(model.frames[0])]
    out = {}
    for g in model.grasps:
        tg = rec.truth.grasps[g.id]
        p = np.asarray(tg.contacts_object) @ T0[:3, :3].T + T0[:3, 3]
        out[g.id] = p[np.asarray(tg.fingers, bool)]
    return out


def part_axes(rec):
    """Axis (unit, model object frame) of every cylindrical part of the simulated object: the cylinder's local
    z axis in the body frame (drivers.sim.objects), rotated by ``world_T_body(t0)``."""
    from drivers.sim import OBJECTS
    from drivers.sim.objects import Cylinder as SimCylinder

    obj = OBJECTS[rec.truth.object_name]
    t0 = rec.truth.grasps[0].start
    R0 = rec.truth.world_T_object[t0][:3, :3]
    return {p.part: R0 @ p.R[:, 2] for p in obj.primitives if isinstance(p, SimCylinder)}


def majority_parts(model, parts_of_grasp):
    """Body id -> the most common true part among its grasps (``parts_of_grasp``: grasp id -> part)."""
    out = {}
    for b in model.bodies:
        ps = [parts_of_grasp[i] for i in b.grasps if i in parts_of_grasp]
        if ps:
            out[b.id] = max(sorted(set(ps)), key=ps.count)
    return out


def pinch_grasp(centre, normal, row, out, thickness, rng, spacing=0.019, n_fingers=4, thumb_side=1.0, jitter=0.001):
    """True contacts [5, 3] and diodes [9, 3] of a pinch across a plate of ``thickness`` (as the simulator's
    book and phone ends are held): the thumb on one face, the fingers in a row along ``row`` on the other, the
    hand coming from ``out`` (in the plate, away from the part's inside). ``centre`` lies on the plate's mid
    plane; ``thumb_side`` +1 puts the thumb on the ``-normal`` face, -1 on the ``+normal`` face. The thumb
    sits at row position +1.0 spacing (between index and middle), the fingers at 1.5, 0.5, -0.5, -1.5."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    y = np.asarray(row, float) / np.linalg.norm(row)
    a = np.asarray(out, float) / np.linalg.norm(out)
    centre = np.asarray(centre, float)
    contacts = np.full((5, 3), np.nan)
    pos = [1.0, 1.5, 0.5, -0.5, -1.5][: 1 + n_fingers]
    side = [-thumb_side] + [thumb_side] * n_fingers
    for k, (s, sd) in enumerate(zip(pos, side)):
        contacts[k] = centre + sd * thickness / 2 * n + (s + rng.uniform(-0.2, 0.2)) * spacing * y
        contacts[k] += rng.normal(0.0, jitter, 3) * (1 - np.abs(n))  # along the face only: it is flat
    diodes = np.zeros((9, 3))
    for k in range(5):
        nail = contacts[k] if np.all(np.isfinite(contacts[k])) else centre + pos[min(k, len(pos) - 1)] * spacing * y
        diodes[k] = nail + 0.011 * side[min(k, len(side) - 1)] * n
    back = centre + 0.06 * a - thumb_side * 0.03 * n
    diodes[5], diodes[6], diodes[7] = back + 0.015 * y, back - 0.015 * y, back + 0.03 * a
    diodes[WRIST] = back + 0.07 * a
    return contacts, diodes


BOOK_HALF = np.array([0.115, 0.08, 0.015])  # the simulator's book: 230 x 160 x 30 mm, covers at z = +-15 mm


def synthetic_book(seed=0, per_edge=2, sigma=0.0015, edges=("spine", "fore_edge", "head", "tail")):
    """A book (230 x 160 x 30 mm, centred at the origin, covers normal to z) pinched across its thickness from
    outside its edges, ``per_edge`` grasps per edge, as ``drivers.sim``'s book: grasp centres 20-35 mm in from
    the edge, spread along it, the thumb on either cover. Returns ``(model, true_contacts {grasp id: [5, 3]},
    edges [G])``."""
    rng = np.random.default_rng(seed)
    X, Y, Z = BOOK_HALF
    z = np.array([0.0, 0.0, 1.0])
    plan = [e for e in edges for _ in range(per_edge)]
    plan = [plan[k] for k in rng.permutation(len(plan))]
    grasps, truth = [], {}
    for gid, e in enumerate(plan):
        depth = rng.uniform(0.02, 0.035)
        if e in ("spine", "fore_edge"):
            sx = -1.0 if e == "spine" else 1.0
            centre = np.array([sx * (X - depth), rng.uniform(-Y + 0.045, Y - 0.045), 0.0])
            row, out = np.array([0.0, 1.0, 0.0]), np.array([sx, 0.0, 0.0])
        else:
            sy = 1.0 if e == "head" else -1.0
            centre = np.array([rng.uniform(-X + 0.06, X - 0.06), sy * (Y - depth), 0.0])
            row, out = np.array([1.0, 0.0, 0.0]), np.array([0.0, sy, 0.0])
        c, d = pinch_grasp(centre, z, row, out, 2 * Z, rng, thumb_side=float(rng.choice([-1.0, 1.0])))
        grasps.append(make_grasp(gid, gid % 2, c, d, sigma=sigma, rng=rng))
        truth[gid] = c
    return model_of(grasps), truth, plan


def two_plates(seed=0, per_plate=3, gap=0.12, sigma=0.0015, rows=("y", "y")):
    """Two boxes 60 x 52 x 40 mm with their faces on the same two planes (z = 0.005, 0.045), centred at
    ``x = -/+ (gap / 2 + 0.03)`` — the simulator's telephone receiver without its handle: each end pinched
    top to bottom from beyond the end, the finger row across (``"y"``) or along (``"x"``) the receiver.
    Returns ``(model, true_contacts, parts [G])``."""
    rng = np.random.default_rng(seed)
    z = np.array([0.0, 0.0, 1.0])
    grasps, truth, parts = [], {}, []
    half = gap / 2 + 0.03
    for gid in range(2 * per_plate):
        k = gid % 2
        sx = -1.0 if k == 0 else 1.0
        centre = np.array([sx * (half + rng.uniform(0.004, 0.012)), rng.uniform(-0.004, 0.004), 0.025])
        row = np.array([0.0, 1.0, 0.0]) if rows[k] == "y" else np.array([1.0, 0.0, 0.0])
        c, d = pinch_grasp(centre, z, row, np.array([sx, 0.0, 0.0]), 0.04, rng, spacing=0.016,
                           n_fingers=int(rng.choice([3, 4])), thumb_side=1.0)
        grasps.append(make_grasp(gid, gid % 2, c, d, sigma=sigma, rng=rng,
                                 fingers=FINGERS[: 1 + int(np.sum(np.isfinite(c[1:, 0])))]))
        truth[gid] = c
        parts.append("earpiece" if k == 0 else "mouthpiece")
    return model_of(grasps), truth, parts
