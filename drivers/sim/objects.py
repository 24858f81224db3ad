"""Simulated objects: unions of convex primitives with named parts, and where a person grasps them.

Every object is described in its own **body frame** (metres, z up when the object rests on the table in its
rest orientation). An object is a union of primitives (:class:`Sphere`, :class:`Box`, :class:`Cylinder`,
each placed by a rotation and a centre in the body frame and labelled with the part it belongs to) and a
list of :class:`GraspSite` s: the ways a person grasps one part (a precision grasp across the part, A4), each
with a weight (how often a person exploring the object picks it) and a sampler of grasp frames.

What every object offers (all vectorised, points ``[..., 3]`` in the body frame):

- :meth:`SimObject.sdf` — signed distance to the surface (negative inside, exact for a union's outside).
- :meth:`SimObject.normal` — outward unit normal of a surface point.
- :meth:`SimObject.part_of` — the part label of a surface point.
- :meth:`SimObject.sample_surface` — area-uniform surface samples with normals and part labels.
- :meth:`SimObject.raycast` — first hit of rays (grasp contacts are found by casting rays onto the part).
- :meth:`SimObject.blocks` — whether segments (diode -> camera) pass through the object (occlusion).
- :meth:`SimObject.rest_offset` — the height of the body origin above the table in the rest orientation.

The six objects of the paper (Section V): :data:`OBJECTS` maps ``bottle, orange, book, hammer, drill,
phone`` to their models. Sizes are those of common household objects (assumptions, given per object).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from ._se3 import unit

__all__ = ["Sphere", "Box", "Cylinder", "GraspSite", "SimObject", "OBJECTS", "object_names"]

_FAR = 0.5  # metres: where grasp rays start, outside every object


# ---------------------------------------------------------------------------------------------------------
# primitives (each works in its own local frame; the object places it by R, centre)
# ---------------------------------------------------------------------------------------------------------
class _Primitive:
    part: str
    R: np.ndarray
    centre: np.ndarray

    def _init_pose(self, R, centre):
        self.R = np.eye(3) if R is None else np.asarray(R, float)
        self.centre = np.zeros(3) if centre is None else np.asarray(centre, float)

    def to_local(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, float) - self.centre) @ self.R

    def dir_to_local(self, d: np.ndarray) -> np.ndarray:
        return np.asarray(d, float) @ self.R

    def from_local(self, q: np.ndarray) -> np.ndarray:
        return q @ self.R.T + self.centre

    def dir_from_local(self, d: np.ndarray) -> np.ndarray:
        return d @ self.R.T

    # to be provided: sdf_local, normal_local, interval_local, sample_local, area, lowest_z


class Sphere(_Primitive):
    """A sphere of radius ``r`` (m) centred at ``centre``."""

    def __init__(self, r: float, part: str, centre=None):
        self.r = float(r)
        self.part = part
        self._init_pose(None, centre)

    @property
    def area(self) -> float:
        return 4.0 * np.pi * self.r**2

    def sdf_local(self, q):
        return np.linalg.norm(q, axis=-1) - self.r

    def normal_local(self, q):
        return unit(q)

    def interval_local(self, o, d):
        a = np.einsum("...i,...i->...", d, d)
        b = np.einsum("...i,...i->...", o, d)
        c = np.einsum("...i,...i->...", o, o) - self.r**2
        disc = b * b - a * c
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        a = np.where(a > 0, a, 1.0)
        tin = np.where(ok, (-b - sq) / a, np.inf)
        tout = np.where(ok, (-b + sq) / a, -np.inf)
        return tin, tout

    def sample_local(self, n, rng):
        v = unit(rng.standard_normal((n, 3)))
        return v * self.r, v

    def lowest_z(self, R_obj):
        return float((R_obj @ self.centre)[2] - self.r)


class Box(_Primitive):
    """A box of half extents ``half`` (m, along its local x, y, z)."""

    def __init__(self, half, part: str, R=None, centre=None):
        self.half = np.asarray(half, float)
        self.part = part
        self._init_pose(R, centre)

    @property
    def area(self) -> float:
        a, b, c = 2 * self.half
        return 2.0 * (a * b + b * c + a * c)

    def sdf_local(self, q):
        d = np.abs(q) - self.half
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=-1)
        inside = np.minimum(np.max(d, axis=-1), 0.0)
        return outside + inside

    def normal_local(self, q):
        d = np.abs(q) / self.half
        k = np.argmax(d, axis=-1)
        n = np.zeros(q.shape)
        np.put_along_axis(n, k[..., None], np.sign(np.take_along_axis(q, k[..., None], axis=-1)), axis=-1)
        return n

    def interval_local(self, o, d):
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (-self.half - o) * inv
            t2 = (self.half - o) * inv
        lo = np.minimum(t1, t2)
        hi = np.maximum(t1, t2)
        # a ray parallel to a slab: inside it for all t, or never
        par = d == 0
        inside = np.abs(o) <= self.half
        lo = np.where(par, np.where(inside, -np.inf, np.inf), lo)
        hi = np.where(par, np.where(inside, np.inf, -np.inf), hi)
        tin = np.max(lo, axis=-1)
        tout = np.min(hi, axis=-1)
        miss = tin > tout
        return np.where(miss, np.inf, tin), np.where(miss, -np.inf, tout)

    def sample_local(self, n, rng):
        a, b, c = 2 * self.half
        areas = np.array([b * c, b * c, a * c, a * c, a * b, a * b])
        face = rng.choice(6, size=n, p=areas / areas.sum())
        q = (rng.random((n, 3)) * 2 - 1) * self.half
        axis = face // 2
        sign = np.where(face % 2 == 0, 1.0, -1.0)
        q[np.arange(n), axis] = sign * self.half[axis]
        nrm = np.zeros((n, 3))
        nrm[np.arange(n), axis] = sign
        return q, nrm

    def lowest_z(self, R_obj):
        Rw = R_obj @ self.R
        return float((R_obj @ self.centre)[2] - np.abs(Rw[2]) @ self.half)


class Cylinder(_Primitive):
    """A closed cylinder of radius ``r`` and half length ``h`` (m) along its local z axis."""

    def __init__(self, r: float, h: float, part: str, R=None, centre=None):
        self.r = float(r)
        self.h = float(h)
        self.part = part
        self._init_pose(R, centre)

    @property
    def area(self) -> float:
        return 2 * np.pi * self.r * 2 * self.h + 2 * np.pi * self.r**2

    def sdf_local(self, q):
        dr = np.linalg.norm(q[..., :2], axis=-1) - self.r
        dz = np.abs(q[..., 2]) - self.h
        outside = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
        inside = np.minimum(np.maximum(dr, dz), 0.0)
        return outside + inside

    def normal_local(self, q):
        rho = np.linalg.norm(q[..., :2], axis=-1)
        side = (self.r - rho) < (self.h - np.abs(q[..., 2]))  # nearer to the side than to a cap
        n_side = np.concatenate([q[..., :2] / np.where(rho > 0, rho, 1.0)[..., None], np.zeros(q.shape[:-1] + (1,))], -1)
        n_cap = np.zeros(q.shape)
        n_cap[..., 2] = np.sign(q[..., 2])
        return np.where(side[..., None], n_side, n_cap)

    def interval_local(self, o, d):
        # caps: slab in z
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d[..., 2]
            z1 = (-self.h - o[..., 2]) * inv
            z2 = (self.h - o[..., 2]) * inv
        zlo = np.minimum(z1, z2)
        zhi = np.maximum(z1, z2)
        par = d[..., 2] == 0
        inz = np.abs(o[..., 2]) <= self.h
        zlo = np.where(par, np.where(inz, -np.inf, np.inf), zlo)
        zhi = np.where(par, np.where(inz, np.inf, -np.inf), zhi)
        # side: |o_xy + t d_xy| <= r
        a = d[..., 0] ** 2 + d[..., 1] ** 2
        b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
        c = o[..., 0] ** 2 + o[..., 1] ** 2 - self.r**2
        disc = b * b - a * c
        ok = (disc >= 0) & (a > 0)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        aa = np.where(a > 0, a, 1.0)
        rlo = np.where(ok, (-b - sq) / aa, np.where((a == 0) & (c <= 0), -np.inf, np.inf))
        rhi = np.where(ok, (-b + sq) / aa, np.where((a == 0) & (c <= 0), np.inf, -np.inf))
        tin = np.maximum(zlo, rlo)
        tout = np.minimum(zhi, rhi)
        miss = tin > tout
        return np.where(miss, np.inf, tin), np.where(miss, -np.inf, tout)

    def sample_local(self, n, rng):
        a_side = 2 * np.pi * self.r * 2 * self.h
        a_cap = np.pi * self.r**2
        kind = rng.choice(3, size=n, p=np.array([a_side, a_cap, a_cap]) / (a_side + 2 * a_cap))
        phi = rng.random(n) * 2 * np.pi
        q = np.zeros((n, 3))
        nrm = np.zeros((n, 3))
        s = kind == 0
        q[s, 0], q[s, 1] = self.r * np.cos(phi[s]), self.r * np.sin(phi[s])
        q[s, 2] = (rng.random(s.sum()) * 2 - 1) * self.h
        nrm[s, 0], nrm[s, 1] = np.cos(phi[s]), np.sin(phi[s])
        c = ~s
        rho = self.r * np.sqrt(rng.random(c.sum()))
        q[c, 0], q[c, 1] = rho * np.cos(phi[c]), rho * np.sin(phi[c])
        sign = np.where(kind[c] == 1, 1.0, -1.0)
        q[c, 2] = sign * self.h
        nrm[c, 2] = sign
        return q, nrm

    def lowest_z(self, R_obj):
        a = (R_obj @ self.R)[2, 2]
        return float((R_obj @ self.centre)[2] - abs(a) * self.h - self.r * np.sqrt(max(0.0, 1 - a * a)))


# ---------------------------------------------------------------------------------------------------------
# grasp sites
# ---------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class GraspSite:
    """One way of grasping one part: a sampler of grasp frames, vectorised over candidates.

    ``sample(rng, n, chirality) -> (c, a, y)``, each ``[n, 3]`` in the body frame: the grasp centre ``c``
    (a point inside the part, between thumb and fingers), the approach direction ``a`` (unit, from the hand
    towards the part) and the finger-row axis ``y`` (unit, ``⊥ a``; the index finger lies towards ``+y``
    for the right hand, ``-y`` for the left: ``chirality`` is ``+1`` right, ``-1`` left). The squeeze
    direction (thumb -> fingers) is ``u = a × y`` (see :func:`drivers.sim.hand.grasp_candidates`).

    ``mode``: ``"row"`` casts parallel rays along ``±u`` (cylinders, boxes), ``"radial"`` casts rays towards
    ``c`` (spheres). ``spacing`` scales the finger spacing; ``four_finger_p`` is the probability that all
    four fingers touch (else thumb, index, middle, ring); ``wrap`` the range of the fingertips' offset
    towards the far side of the part, as a fraction of ``half_width``.
    """

    part: str
    weight: float
    sample: Callable
    mode: str = "row"
    spacing: float = 1.0
    four_finger_p: float = 0.6
    half_width: float = 0.03
    wrap: tuple[float, float] = (-0.2, 0.5)


def _perp_basis(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = unit(e)
    t = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    p = unit(np.cross(e, t))
    q = np.cross(e, p)
    return p, q


def cylinder_site(prim: Cylinder, part: str, weight: float, *, psi=(0.0, 2 * np.pi), along=(-1.0, 1.0),
                  index_towards: int = 0, margin: float = 0.035, **kw) -> GraspSite:
    """Grasps across a cylinder: the finger row along its axis, the approach ⊥ the axis at an angle ``psi``
    (radians, measured in the cylinder's local x-y plane; a range) and a height ``along`` (fraction of the
    usable half length). ``index_towards``: +1 index towards the cylinder's +z end, -1 towards -z, 0 either."""
    e = prim.dir_from_local(np.array([0.0, 0.0, 1.0]))
    px = prim.dir_from_local(np.array([1.0, 0.0, 0.0]))
    py = prim.dir_from_local(np.array([0.0, 1.0, 0.0]))
    usable = max(prim.h - margin, 0.0)

    def sample(rng, n, chirality):
        ang = rng.uniform(psi[0], psi[1], n)
        a = -(np.cos(ang)[:, None] * px + np.sin(ang)[:, None] * py)  # from outside towards the axis
        z = rng.uniform(along[0], along[1], n) * usable
        c = prim.centre + z[:, None] * e
        if index_towards == 0:
            s = rng.choice([-1.0, 1.0], n)
        else:
            s = np.full(n, float(index_towards))
        y = (s * chirality)[:, None] * e
        return c, a, np.broadcast_to(y, (n, 3)).copy()

    kw.setdefault("half_width", prim.r)
    return GraspSite(part, weight, sample, **kw)


def sphere_site(prim: Sphere, part: str, weight: float, **kw) -> GraspSite:
    """Grasps around a sphere from any direction (radial rays)."""

    def sample(rng, n, chirality):
        a = unit(rng.standard_normal((n, 3)))
        y = unit(np.cross(a, unit(rng.standard_normal((n, 3)))))
        c = np.broadcast_to(prim.centre, (n, 3)).copy()
        return c, a, y

    kw.setdefault("half_width", prim.r)
    kw.setdefault("mode", "radial")
    return GraspSite(part, weight, sample, **kw)


def box_site(prim: Box, part: str, weight: float, *, approach: Sequence[float], row: Sequence[float],
             centre_lo: Sequence[float], centre_hi: Sequence[float], tilt: float = 0.25, **kw) -> GraspSite:
    """Grasps across a box: approach direction ``approach`` and finger row ``row`` given in the box's local
    frame (the squeeze runs along the third axis), the grasp centre uniform in the local box
    ``[centre_lo, centre_hi]``, the approach tilted at random by up to ``tilt`` rad about the squeeze axis."""
    a0 = prim.dir_from_local(unit(np.asarray(approach, float)))
    y0 = prim.dir_from_local(unit(np.asarray(row, float)))
    lo = np.asarray(centre_lo, float)
    hi = np.asarray(centre_hi, float)

    def sample(rng, n, chirality):
        q = lo + rng.random((n, 3)) * (hi - lo)
        c = prim.from_local(q)
        th = rng.uniform(-tilt, tilt, n)[:, None]
        a = np.cos(th) * a0 + np.sin(th) * y0
        y = np.cos(th) * y0 - np.sin(th) * a0
        s = rng.choice([-1.0, 1.0], n)[:, None]
        return c, a, s * y

    kw.setdefault("half_width", float(np.min(prim.half)))
    return GraspSite(part, weight, sample, **kw)


# ---------------------------------------------------------------------------------------------------------
# the object
# ---------------------------------------------------------------------------------------------------------
class SimObject:
    """A union of primitives with named parts and grasp sites (see the module docstring).

    Parameters
    ----------
    name : str
    primitives : sequence of primitives
    sites : sequence of GraspSite
    part_names : tuple of str, optional
        All parts (default: the primitives' labels in order of first appearance).
    part_fn : callable, optional
        ``part_fn(points [N, 3]) -> [N] int`` index into ``part_names`` for surface points, for objects whose
        parts are regions of one primitive (the book's edges). Default: the part of the nearest primitive.
    true_parts : dict, optional
        The object's parts as the ground truth gives them, when the regions the scenario plans its visits by
        (``part_names``) are not parts: region name -> true part name (the book's four edges -> ``"book"``).
        Default: every region is a part. :attr:`truth_part_names` and :meth:`true_part` apply it.
    description : str
        Sizes and where they come from.
    rest_rotation : (3, 3) array, optional
        The body's orientation (before a random yaw) when it rests on the table (default: as modelled,
        body z up). The book stands on its tail edge, as on a shelf.
    """

    def __init__(self, name, primitives, sites, part_names=None, part_fn=None, description="", rest_rotation=None,
                 true_parts=None):
        self.name = name
        self.rest_rotation = np.eye(3) if rest_rotation is None else np.asarray(rest_rotation, float)
        self.primitives = tuple(primitives)
        self.sites = tuple(sites)
        if part_names is None:
            part_names = tuple(dict.fromkeys(p.part for p in self.primitives))
        self.part_names = tuple(part_names)
        self._true_parts = dict(true_parts or {})
        self._part_fn = part_fn
        self.description = description
        self._prim_part = np.array([self.part_names.index(p.part) for p in self.primitives])
        areas = np.array([p.area for p in self.primitives])
        self._areas = areas / areas.sum()
        pts, _, _ = self.sample_surface(4000, np.random.default_rng(0))
        self.centroid = pts.mean(axis=0)
        self.bounding_radius = float(np.max(np.linalg.norm(pts - self.centroid, axis=1)))

    def __repr__(self) -> str:
        return f"SimObject({self.name!r}, parts={self.part_names})"

    # -- geometry ---------------------------------------------------------------------------------------
    def _sdfs(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        return np.stack([prim.sdf_local(prim.to_local(p)) for prim in self.primitives], axis=-1)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance ``[...]`` (m) of points ``[..., 3]`` to the surface; negative inside."""
        return np.min(self._sdfs(p), axis=-1)

    def nearest_primitive(self, p: np.ndarray) -> np.ndarray:
        """Index of the primitive whose surface a point lies on (the smallest |sdf| among those not inside
        another primitive)."""
        s = self._sdfs(p)
        inside_other = (s < -1e-9).sum(axis=-1, keepdims=True) > (s < -1e-9)
        score = np.where(inside_other, np.inf, np.abs(s))
        return np.argmin(score, axis=-1)

    def normal(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normals ``[..., 3]`` at surface points ``[..., 3]``."""
        p = np.asarray(p, float)
        k = self.nearest_primitive(p)
        out = np.zeros(p.shape)
        for i, prim in enumerate(self.primitives):
            m = k == i
            if m.any():
                out[m] = prim.dir_from_local(prim.normal_local(prim.to_local(p[m])))
        return out

    def part_of(self, p: np.ndarray) -> np.ndarray:
        """Part index ``[...]`` (into ``part_names``) of surface points ``[..., 3]``."""
        p = np.asarray(p, float)
        if self._part_fn is not None:
            return self._part_fn(p)
        return self._prim_part[self.nearest_primitive(p)]

    def sample_surface(self, n: int, rng: np.random.Generator):
        """``n`` surface points uniform by area: ``(points [n,3], normals [n,3], parts [n] int)``."""
        pts, nrm = [], []
        need = n
        while need > 0:
            m = int(need * 1.3) + 16
            which = rng.choice(len(self.primitives), size=m, p=self._areas)
            for i, prim in enumerate(self.primitives):
                k = int((which == i).sum())
                if not k:
                    continue
                q, nq = prim.sample_local(k, rng)
                p = prim.from_local(q)
                # drop points buried inside another primitive
                others = [j for j in range(len(self.primitives)) if j != i]
                if others:
                    s = np.min(np.stack([self.primitives[j].sdf_local(self.primitives[j].to_local(p)) for j in others], -1), -1)
                    keep = s > 1e-9  # (points on a face shared with another primitive are inside the union)
                    p, nq = p[keep], nq[keep]
                pts.append(p)
                nrm.append(prim.dir_from_local(nq))
            need = n - sum(len(x) for x in pts)
        P = np.concatenate(pts)
        N = np.concatenate(nrm)
        keep = rng.permutation(len(P))[:n]  # the batches are grouped by primitive: draw across all of them
        P, N = P[keep], N[keep]
        return P, N, self.part_of(P)

    def intervals(self, o: np.ndarray, d: np.ndarray):
        """Per primitive, the line parameters ``(tin, tout)`` ``[k, ...]`` where ``o + t d`` is inside it."""
        tins, touts = [], []
        for prim in self.primitives:
            tin, tout = prim.interval_local(prim.to_local(o), prim.dir_to_local(d))
            tins.append(tin)
            touts.append(tout)
        return np.stack(tins), np.stack(touts)

    def raycast(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Distance ``t >= 0`` along unit rays ``o + t d`` to the first surface hit (``inf`` for a miss).
        Rays must start outside the object."""
        tin, tout = self.intervals(o, d)
        tin = np.where((tout >= 0) & (tin >= 0), tin, np.inf)
        return np.min(tin, axis=0)

    def blocks(self, p: np.ndarray, q: np.ndarray, near: float = 2e-3) -> np.ndarray:
        """Whether the segments from ``p`` to ``q`` (``[..., 3]``) pass through the object, ignoring the
        first ``near`` metres from ``p`` (a diode sitting on the surface does not hide itself)."""
        d = q - p
        L = np.linalg.norm(d, axis=-1)
        t0 = near / np.where(L > 0, L, 1.0)
        out = np.zeros(np.broadcast_shapes(p.shape, q.shape)[:-1], bool)
        for prim in self.primitives:
            tin, tout = prim.interval_local(prim.to_local(p), prim.dir_to_local(d))
            out |= (tout > t0) & (tin < 1.0) & (tin <= tout)
        return out

    def rest_offset(self, R: np.ndarray) -> float:
        """Height of the body origin above the table when the body has world rotation ``R`` and rests on it."""
        return -min(prim.lowest_z(R) for prim in self.primitives)

    @property
    def grasped_parts(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(s.part for s in self.sites))

    def true_part(self, region: str) -> str:
        """The true part (``GroundTruth``) a planned region belongs to (itself unless ``true_parts`` says)."""
        return self._true_parts.get(region, region)

    @property
    def truth_part_names(self) -> tuple[str, ...]:
        """The parts the ground truth names (``GroundTruth.part_names``)."""
        return tuple(dict.fromkeys(self.true_part(p) for p in self.part_names))


# ---------------------------------------------------------------------------------------------------------
# the six objects
# ---------------------------------------------------------------------------------------------------------
def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _bottle() -> SimObject:
    body = Cylinder(0.035, 0.09, "body", centre=[0, 0, 0.09])
    neck = Cylinder(0.014, 0.04, "neck", centre=[0, 0, 0.215])
    sites = [
        cylinder_site(body, "body", 0.7),
        cylinder_site(neck, "neck", 0.3, margin=0.012, spacing=0.85, four_finger_p=0.1, along=(-1, 1)),
    ]
    return SimObject("bottle", [body, neck], sites,
                     description="1 l bottle: body r 35 mm, 180 mm tall; neck r 14 mm, 75 mm (above 180 mm)")


def _orange() -> SimObject:
    fruit = Sphere(0.04, "fruit", centre=[0, 0, 0.04])
    return SimObject("orange", [fruit], [sphere_site(fruit, "fruit", 1.0, spacing=0.9, four_finger_p=0.4)],
                     description="orange: sphere r 40 mm")


_BOOK_HALF = np.array([0.115, 0.08, 0.015])
_BOOK_PARTS = ("spine", "fore_edge", "head", "tail")


def _book_part(p: np.ndarray) -> np.ndarray:
    q = np.asarray(p, float) - np.array([0, 0, _BOOK_HALF[2]])
    dx = _BOOK_HALF[0] - np.abs(q[..., 0])
    dy = _BOOK_HALF[1] - np.abs(q[..., 1])
    return np.where(dx < dy, np.where(q[..., 0] < 0, 0, 1), np.where(q[..., 1] > 0, 2, 3))


def _book() -> SimObject:
    box = Box(_BOOK_HALF, "spine", centre=[0, 0, _BOOK_HALF[2]])
    X, Y = _BOOK_HALF[:2]
    # thumb on one cover, fingers on the other, the hand coming from outside an edge
    sites = [
        box_site(box, "spine", 0.25, approach=[1, 0, 0], row=[0, 1, 0], centre_lo=[-X + 0.02, -Y + 0.045, 0],
                 centre_hi=[-X + 0.035, Y - 0.045, 0], wrap=(0, 0)),
        box_site(box, "fore_edge", 0.25, approach=[-1, 0, 0], row=[0, 1, 0], centre_lo=[X - 0.035, -Y + 0.045, 0],
                 centre_hi=[X - 0.02, Y - 0.045, 0], wrap=(0, 0)),
        box_site(box, "head", 0.25, approach=[0, -1, 0], row=[1, 0, 0], centre_lo=[-X + 0.06, Y - 0.035, 0],
                 centre_hi=[X - 0.06, Y - 0.02, 0], wrap=(0, 0)),
        box_site(box, "tail", 0.25, approach=[0, 1, 0], row=[1, 0, 0], centre_lo=[-X + 0.06, -Y + 0.02, 0],
                 centre_hi=[X - 0.06, -Y + 0.035, 0], wrap=(0, 0)),
    ]
    # one true part: a book is one rigid block whichever edge the hand takes it by (the features make one body of
    # it, dualgrasp_fg.features step 3a); the four edge regions are where the scenario plans its visits, so that
    # each edge is visited, and where a grasp's contacts must land
    return SimObject("book", [box], sites, part_names=_BOOK_PARTS, part_fn=_book_part, rest_rotation=_rx(np.pi / 2),
                     true_parts={p: "book" for p in _BOOK_PARTS},
                     description="book 230 x 160 x 30 mm standing on its tail edge, one part; the scenario plans "
                     "its visits by the regions nearest each edge")


def _hammer() -> SimObject:
    # lying on the table: shaft along x, head at +x across y
    shaft = Cylinder(0.015, 0.15, "shaft", R=_ry(np.pi / 2), centre=[0.0, 0, 0.015])
    head = Box([0.014, 0.055, 0.0125], "head", centre=[0.164, 0.0, 0.0155])
    sites = [
        cylinder_site(shaft, "shaft", 0.75, along=(-1.0, 0.55)),
        box_site(head, "head", 0.25, approach=[0, 0, -1], row=[0, 1, 0], centre_lo=[0, -0.02, 0],
                 centre_hi=[0, 0.02, 0], half_width=0.014, wrap=(0, 0), tilt=0.6, four_finger_p=0.3),
    ]
    return SimObject("hammer", [shaft, head], sites,
                     description="claw hammer: shaft r 15 mm, 300 mm; head 28 x 110 x 25 mm at the +x end")


def _drill() -> SimObject:
    # standing on its battery: handle tilted ~15 deg, core horizontal along x on top
    battery = Box([0.045, 0.035, 0.025], "battery", centre=[0.0, 0.0, 0.025])
    tilt = np.deg2rad(15.0)
    handle = Cylinder(0.02, 0.06, "handle", R=_ry(-tilt), centre=[0.0 - 0.06 * np.sin(tilt) * 0.0, 0.0, 0.11])
    core = Cylinder(0.032, 0.1, "core", R=_ry(np.pi / 2), centre=[0.04, 0.0, 0.2])
    sites = [
        # the handle: always the same way, from behind (-x) with the index up under the core
        cylinder_site(handle, "handle", 0.45, psi=(np.deg2rad(168), np.deg2rad(192)), along=(-0.6, 0.6),
                      index_towards=+1, margin=0.03, four_finger_p=0.5),
        # the core: from many directions around its axis
        cylinder_site(core, "core", 0.55, along=(-0.1, 1.0), margin=0.035),
    ]
    return SimObject("drill", [battery, handle, core], sites,
                     description="cordless drill: battery 90 x 70 x 50 mm, handle r 20 mm 120 mm (15 deg), "
                     "core r 32 mm 200 mm horizontal")


def _phone() -> SimObject:
    # an old telephone receiver lying on the table: handle along x, ear- and mouthpiece at the ends
    handle = Cylinder(0.015, 0.07, "handle", R=_ry(np.pi / 2), centre=[0, 0, 0.045])
    ear = Box([0.03, 0.026, 0.02], "earpiece", centre=[-0.09, 0, 0.025])
    mouth = Box([0.03, 0.026, 0.02], "mouthpiece", centre=[0.09, 0, 0.025])
    sites = [
        cylinder_site(handle, "handle", 0.4, margin=0.03, along=(-0.5, 0.5), psi=(np.deg2rad(20), np.deg2rad(340))),
        # an end: pinched top to bottom from beyond the end, the finger row across the receiver
        box_site(ear, "earpiece", 0.3, approach=[1, 0, 0], row=[0, 1, 0], centre_lo=[-0.012, -0.004, 0.0],
                 centre_hi=[-0.004, 0.004, 0.0], wrap=(0, 0), tilt=0.35, four_finger_p=0.15, spacing=0.85),
        box_site(mouth, "mouthpiece", 0.3, approach=[-1, 0, 0], row=[0, 1, 0], centre_lo=[0.004, -0.004, 0.0],
                 centre_hi=[0.012, 0.004, 0.0], wrap=(0, 0), tilt=0.35, four_finger_p=0.15, spacing=0.85),
    ]
    return SimObject("phone", [handle, ear, mouth], sites, part_names=("earpiece", "handle", "mouthpiece"),
                     description="telephone receiver: handle r 15 mm 140 mm; ends 60 x 52 x 40 mm boxes")


OBJECTS: dict[str, SimObject] = {
    "bottle": _bottle(),
    "orange": _orange(),
    "book": _book(),
    "hammer": _hammer(),
    "drill": _drill(),
    "phone": _phone(),
}


def object_names() -> tuple[str, ...]:
    return tuple(OBJECTS)
