"""Simulated dual-hand demonstrations with ground truth.

>>> from drivers.sim import simulate
>>> rec = simulate("drill", seed=0, rate=480.0, grasps=10, noise="default")   # doctest: +SKIP
>>> rec.truth.grasps[0].part                                                   # doctest: +SKIP

- :func:`simulate` — the one entry point: a :class:`dualgrasp_fg.Recording` with ``truth`` and a table-touch
  ``calibration`` session.
- :data:`OBJECTS` — the object models (bottle, orange, book, hammer, drill, phone): surface sampling, normals,
  part labels, grasp sites (:mod:`drivers.sim.objects`).
- :data:`NOISE_PROFILES`, :class:`NoiseProfile` — the capture's imperfections (:mod:`drivers.sim.noise`).
- :class:`ScenarioParams` — how the simulated person behaves (:mod:`drivers.sim.scenario`).
- Object markers (``simulate(..., object_markers=N)``): placement and sightings in :mod:`drivers.sim.markers`.

World frame: z up, metres, table top ``z = 0.75`` (``ScenarioParams.table_height``), operator at ``-y``.
"""

from .core import DEFAULT_GRASPS, GENERATOR, simulate
from .hand import DEFAULT_FINGER_OFFSETS
from .noise import FSR_THRESHOLD, NOISE_PROFILES, NoiseProfile
from .objects import OBJECTS, SimObject
from .scenario import ScenarioParams, SimulationError

__all__ = [
    "simulate",
    "OBJECTS",
    "SimObject",
    "NOISE_PROFILES",
    "NoiseProfile",
    "ScenarioParams",
    "SimulationError",
    "FSR_THRESHOLD",
    "DEFAULT_FINGER_OFFSETS",
    "DEFAULT_GRASPS",
    "GENERATOR",
]
