""":func:`simulate`: a simulated dual-hand demonstration as a :class:`dualgrasp_fg.Recording` with its truth."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

import dualgrasp_fg
from dualgrasp_fg.layout import default_layout
from dualgrasp_fg.recording import GroundTruth, Recording, TrueGrasp

from ._se3 import apply, inv_pose
from .calibration import calibration_session
from .markers import checked_count, marker_names, observe_markers, place_markers
from .noise import NoiseProfile, camera_positions, fsr_signals, get_profile, observe, visibility
from .objects import OBJECTS
from .scenario import ScenarioParams, SimulationError, grasps_for_duration, plan_demonstration, sample_frames

__all__ = ["simulate", "GENERATOR", "DEFAULT_GRASPS"]

GENERATOR = "drivers.sim 1"
DEFAULT_GRASPS = 10
_SCENARIO_FIELDS = {f.name for f in dataclasses.fields(ScenarioParams)}
_NOISE_FIELDS = {f.name for f in dataclasses.fields(NoiseProfile)} - {"name"}


def _split_overrides(overrides: dict):
    scen, noise = {}, {}
    for k, v in overrides.items():
        if k in _SCENARIO_FIELDS:
            scen[k] = v
        elif k in _NOISE_FIELDS:
            noise[k] = v
        else:
            raise SimulationError(
                f"unknown simulator parameter {k!r}; scenario parameters: {', '.join(sorted(_SCENARIO_FIELDS))}; "
                f"noise parameters: {', '.join(sorted(_NOISE_FIELDS))}"
            )
    return scen, noise


def simulate(object_name: str = "drill", seed: int = 0, rate: float = 480.0, grasps: int | None = None,
             noise: str | NoiseProfile = "default", duration: float | None = None, calibration: bool = True,
             object_markers: int = 0, **overrides) -> Recording:
    """Simulate a two-hand exploration of an object, with its ground truth.

    Parameters
    ----------
    object_name : str
        One of :data:`drivers.sim.OBJECTS` (``bottle, orange, book, hammer, drill, phone``).
    seed : int
        Everything random comes from it: the same arguments give a bit-identical recording. The truth
        (motion, grasps, hands, offsets) depends on the seed and the scenario only, not on the noise
        profile: ``noise="noise-free"`` and ``noise="default"`` with one seed show the same demonstration.
    rate : float
        Frames per second (the PhaseSpace system runs at up to 480 Hz; the paper used 25 Hz).
    grasps : int, optional
        Number of grasps (alternating hands). Default: 10, or, with ``duration``, as many as fit at a
        natural pace.
    noise : str or NoiseProfile
        A name from :data:`drivers.sim.NOISE_PROFILES` (``default``, ``low``, ``high``, ``gaussian``, ``noise-free``) or
        a profile.
    duration : float, optional
        Length of the recording in seconds (exact to a frame): the pace of the grasps is stretched or
        compressed to fill it.
    calibration : bool
        Add a table-touch calibration session (``Recording.calibration``, with its plane).
    object_markers : int
        Markers fixed on the object (0..32, default 0 = none): ``Recording.object_markers [T, N, 3]``, named
        ``OBJ1..OBJN`` in the layout's ``[object]`` section, their body-frame positions in
        ``truth.object_markers`` (:mod:`drivers.sim.markers`). They come from random streams of their own: the
        diodes, FSR, calibration and truth of a seed are the same with or without them.
    **overrides
        Any field of :class:`~drivers.sim.scenario.ScenarioParams` (e.g. ``table_height=0.72``) or of
        :class:`~drivers.sim.noise.NoiseProfile` (e.g. ``diode_sigma=0.001``, applied on top of ``noise``).

    Returns
    -------
    Recording
        ``diodes [T, 2, 9, 3]`` (m, world frame z up, NaN = unseen), ``fsr [T, 2, 5]`` (normalised, contact
        above :data:`drivers.sim.FSR_THRESHOLD`), ``truth`` (:class:`dualgrasp_fg.GroundTruth`),
        ``calibration`` and ``meta`` (``source = "sim:<object>:seed<N>"``, ``generator``, ``noise``,
        ``params`` as JSON).
    """
    seed, rate, duration = _checked(object_name, seed, rate, duration)
    n_markers = checked_count(object_markers)
    scen, noise_over = _split_overrides(overrides)
    try:
        prm = ScenarioParams(**scen)
    except TypeError as exc:
        raise SimulationError(f"bad scenario parameter: {exc}") from None
    profile = get_profile(noise)
    if noise_over:
        profile = dataclasses.replace(profile, name=profile.name + "+custom", **noise_over)
    obj = OBJECTS[object_name]
    plan, K = _plan(obj, grasps, prm, seed, duration)
    fr = sample_frames(plan, rate, profile.hand_drift, profile.hand_drift_tau, profile.hand_drift_model)
    diodes, fsr = _observe(plan, fr, obj, prm, profile, seed)
    truth = _truth(plan, fr, obj, object_name)
    layout, markers_seen = default_layout(), None
    if n_markers:
        layout = dataclasses.replace(layout, object_markers=tuple((n,) for n in marker_names(n_markers)))
        truth, markers_seen = _object_markers(fr, obj, prm, profile, seed, n_markers, truth)
    session = calibration_session(plan, rate, profile, seed, presses=int(prm.calibration_presses),
                                  interleaved=bool(prm.calibration_interleaved)) if calibration else None
    meta = _meta(object_name, seed, rate, K, duration, calibration, prm, profile, n_markers)
    return Recording(t=fr.t, diodes=diodes, fsr=fsr, layout=layout, calibration=session, truth=truth,
                     meta=meta, object_markers=markers_seen)


def _meta(object_name: str, seed: int, rate: float, K: int, duration, calibration: bool, prm: ScenarioParams,
          profile: NoiseProfile, n_markers: int) -> dict[str, str]:
    """A simulated recording's provenance (``Recording.meta``), its parameters as JSON in ``params``."""
    params = {
        "object": object_name, "seed": seed, "rate": rate, "grasps": K, "duration": duration,
        "calibration": bool(calibration), "scenario": dataclasses.asdict(prm), "noise": dataclasses.asdict(profile),
    }
    if n_markers:  # (absent without markers: such a recording's meta stays as it was)
        params["object_markers"] = n_markers
    return {
        "source": f"sim:{object_name}:seed{seed}",
        "generator": GENERATOR,
        "library_version": dualgrasp_fg.__version__,
        "noise": profile.name,
        "object": object_name,
        "seed": str(seed),
        "rate_hz": repr(rate),
        "grasps": str(K),
        "table_plane": json.dumps([0.0, 0.0, 1.0, -prm.table_height]),
        "world_frame": "z up, metres; table top z = table_height; operator at -y",
        "params": json.dumps(params, sort_keys=True),
    }


def _checked(object_name: str, seed, rate, duration) -> tuple[int, float, float | None]:
    """``(seed, rate, duration)`` as int, float and float or None; a ``SimulationError`` for a bad one."""
    if object_name not in OBJECTS:
        raise SimulationError(f"unknown object {object_name!r}; choose one of {', '.join(OBJECTS)}")
    try:
        seed = int(seed)
    except (TypeError, ValueError):
        raise SimulationError(f"seed must be a non-negative integer, got {seed!r}") from None
    if seed < 0:
        raise SimulationError(f"seed must be a non-negative integer, got {seed}")
    try:
        rate = float(rate)
    except (TypeError, ValueError):
        raise SimulationError(f"rate must be a number of frames per second, got {rate!r}") from None
    if not (1.0 <= rate <= 2000.0):
        raise SimulationError(f"rate {rate:g} Hz is outside 1..2000 Hz (a PhaseSpace system runs at 25..480 Hz)")
    if duration is not None:
        duration = float(duration)
        if not np.isfinite(duration) or duration <= 0:
            raise SimulationError(f"duration must be a positive number of seconds, got {duration}")
    return seed, rate, duration


def _plan(obj, grasps: int | None, prm: ScenarioParams, seed: int, duration: float | None):
    """``(plan, K)``: the demonstration's plan of ``K`` grasps (``grasps``, or as many as fit in ``duration``)."""
    if grasps is None:
        K = DEFAULT_GRASPS if duration is None else grasps_for_duration(duration, prm)
    else:
        try:
            K = int(grasps)
        except (TypeError, ValueError):
            raise SimulationError(f"grasps must be a positive integer, got {grasps!r}") from None
        if K < 1:
            raise SimulationError(f"grasps must be at least 1, got {K}")
    while True:
        try:
            return plan_demonstration(obj, K, prm, seed, duration), K
        except SimulationError:
            if grasps is not None or duration is None or K <= 1:
                raise
            K -= 1  # the natural-pace estimate was a little optimistic for this seed


def _observe(plan, fr, obj, prm: ScenarioParams, profile: NoiseProfile, seed: int):
    """``(diodes [T, 2, 9, 3], fsr [T, 2, 5])``: what the cameras see of the true diodes, and the FSR signals."""
    ss = np.random.SeedSequence([seed, 5])
    r_diode, r_fsr_shape, r_fsr_noise = [np.random.default_rng(s) for s in ss.spawn(3)]
    t = fr.t
    normals = np.einsum("thij,thkj->thki", fr.world_T_hand[..., :3, :3], fr.hand_normals)
    work = np.array([prm.start_xy[0], prm.start_xy[1], prm.table_height + prm.work_height])
    cams = camera_positions(profile.cameras, work)
    seen = visibility(fr.world_diodes, normals, cams, profile, fr.world_T_object, obj)
    diodes, _info = observe(t, fr.world_diodes, seen, profile, r_diode)
    touches = [(g.hand, int(f), g.down[f], g.up[f]) for g in plan.grasps for f in np.flatnonzero(g.fingers)]
    _clean, fsr = fsr_signals(t, touches, profile, r_fsr_shape, r_fsr_noise)
    return diodes, fsr


def _object_markers(fr, obj, prm: ScenarioParams, profile: NoiseProfile, seed: int, n: int, truth: GroundTruth):
    """``(truth with object_markers [n, 3], sightings [T, n, 3])``: markers placed and seen from their own streams."""
    r_place, r_seen = (np.random.default_rng(np.random.SeedSequence([seed, k])) for k in (11, 12))
    m_body, n_body = place_markers(obj, n, r_place)
    work = np.array([prm.start_xy[0], prm.start_xy[1], prm.table_height + prm.work_height])
    seen = observe_markers(fr.t, fr.world_T_object, m_body, n_body, obj, profile, work, r_seen)
    return dataclasses.replace(truth, object_markers=m_body), seen


def _truth(plan, fr, obj, object_name: str) -> GroundTruth:
    """The ground truth of the demonstration: poses, hands, contacts, grasps (diodes in the object frame)."""
    true_grasps = []
    for g, (a, b) in zip(plan.grasps, fr.grasp_frames):
        d_obj = apply(inv_pose(fr.world_T_object[a]), fr.world_diodes[a, g.hand])
        true_grasps.append(TrueGrasp(hand=g.hand, start=a, end=b, fingers=tuple(bool(x) for x in g.fingers),
                                     part=obj.true_part(g.part), contacts_object=g.contacts, diodes_object=d_obj))
    return GroundTruth(
        world_T_object=fr.world_T_object, world_T_hand=fr.world_T_hand, hand_diodes=fr.hand_diodes,
        contact=fr.contact, grasps=tuple(true_grasps), diode_offsets=plan.offsets, object_name=object_name,
        part_names=obj.truth_part_names,
    )
