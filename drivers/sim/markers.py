"""Markers fixed on the simulated object: where they sit on its surface and what the cameras report of them.

A lab that puts a marker cluster on the object gets, besides the gloves' diodes, the object's own motion from
rigid markers. The simulator models that the simple way:

- **Placement** (:func:`place_markers`): ``n`` markers on the object's surface, well spread: farthest-point
  sampling over area-uniform surface samples, starting from the sample farthest from the centroid. A sample
  whose normal points down when the object rests on the table (``n_z < -0.5`` in the rest orientation) is
  never chosen — a marker there would keep the object off the table. Each marker's centre stands
  :data:`MARKER_STANDOFF` off the surface along the normal (a 10 mm retro-reflective sphere on its base).
  The placement comes from its own random stream (``SeedSequence([seed, 11])``), so adding markers changes
  neither the demonstration nor the gloves' data of a seed.
- **Sightings** (:func:`observe_markers`): ``world = world_T_object @ m_j`` through the diodes' capture model
  (:func:`drivers.sim.noise.visibility` and :func:`drivers.sim.noise.observe`: at least ``min_cameras``
  cameras, lines of sight through the object blocked, dropout bursts, white plus slowly varying error,
  outlier bursts), drawn from their own random stream (``SeedSequence([seed, 12])``). A passive marker is
  seen from the half-space in front of its face (half-angle 90 degrees about the surface normal, not the
  LEDs' ``led_half_angle_deg``), so a marker on the far side of the object from the cameras is hidden, by
  the object or by facing away. The hands do not occlude object markers here (a simplification: a real
  grip hides the markers under the fingers now and then).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .noise import NoiseProfile, camera_positions, observe, visibility
from .objects import SimObject
from .scenario import SimulationError

__all__ = ["MARKER_STANDOFF", "MAX_OBJECT_MARKERS", "marker_names", "place_markers", "observe_markers"]

#: m, the marker's centre above the surface (a 10 mm sphere on a thin base)
MARKER_STANDOFF = 0.005
#: the most markers :func:`drivers.sim.simulate` places on one object
MAX_OBJECT_MARKERS = 32
_SURFACE_SAMPLES = 3000


def marker_names(n: int) -> tuple[str, ...]:
    """``("OBJ1", ..., "OBJ<n>")``: the object markers' names in a simulated recording's layout."""
    return tuple(f"OBJ{j + 1}" for j in range(n))


def checked_count(n) -> int:
    """``n`` as an int in ``0..MAX_OBJECT_MARKERS``, else a :class:`SimulationError` saying the range."""
    try:
        k = int(n)
    except (TypeError, ValueError):
        raise SimulationError(f"object_markers must be a whole number of markers, got {n!r}") from None
    if k != n or not 0 <= k <= MAX_OBJECT_MARKERS:
        raise SimulationError(f"object_markers must be a whole number in 0..{MAX_OBJECT_MARKERS}, got {n!r}")
    return k


def place_markers(obj: SimObject, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(points [n, 3], normals [n, 3])``: ``n`` well-spread markers on ``obj`` in its body frame (metres).

    Farthest-point sampling over :data:`_SURFACE_SAMPLES` area-uniform surface samples (module docstring),
    each point moved :data:`MARKER_STANDOFF` out along its outward normal.
    """
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    pts, nrm, _ = obj.sample_surface(_SURFACE_SAMPLES, rng)
    up = (nrm @ obj.rest_rotation.T)[:, 2]  # the normal's world z in the rest orientation
    keep = up >= -0.5
    pts, nrm = pts[keep], nrm[keep]
    chosen = [int(np.argmax(np.linalg.norm(pts - obj.centroid, axis=1)))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(1, n):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(pts - pts[k], axis=1))
    return pts[chosen] + MARKER_STANDOFF * nrm[chosen], nrm[chosen]


def observe_markers(t: np.ndarray, world_T_object: np.ndarray, markers: np.ndarray, normals: np.ndarray,
                    obj: SimObject, profile: NoiseProfile, work: np.ndarray,
                    rng: np.random.Generator) -> np.ndarray:
    """``[T, M, 3]``: the cameras' sightings of body-frame ``markers`` ``[M, 3]`` (NaN where unseen).

    ``normals`` ``[M, 3]`` are the markers' outward surface normals (body frame), ``work`` the work point the
    cameras look at (as for the diodes); the capture model is the diodes' (module docstring).
    """
    R = world_T_object[:, None, :3, :3]
    world = np.einsum("tmij,mj->tmi", R, markers) + world_T_object[:, None, :3, 3]
    world_n = np.einsum("tmij,mj->tmi", R, normals)
    cams = camera_positions(profile.cameras, work)
    seen = visibility(world, world_n, cams, dataclasses.replace(profile, led_half_angle_deg=90.0), world_T_object, obj)
    out, _info = observe(t, world, seen, profile, rng)
    return out
