"""The whole pipeline on one recording: condition -> timeline -> calibration -> estimate -> features.

>>> result = reconstruct(recording, method="graph")        # doctest: +SKIP
>>> result.model.final_world_T_object                      # doctest: +SKIP

Each stage is a library function of its own module; this module only wires them together, in the same
way for every estimator, so that their models can be compared.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .errors import DualgraspError
from .estimate._common import OFFSET_STD_FLOOR, calibrated_offset_std
from .model import ObjectModel
from .recording import Recording
from .timeline import Timeline

__all__ = ["Reconstruction", "reconstruct", "METHODS", "VARIANTS", "method_and_params", "calibrated_offset_std",
           "OFFSET_STD_FLOOR"]

METHODS = ("svd", "graph")

#: named estimator variants beside :data:`METHODS` (for ``dualgrasp compare --methods`` and the benchmark
#: campaigns): name -> (method, fields of its params). ``graph+drift``: the graph with the hand-wobble knots
#: (``GraphParams.drift``, off by default); ``graph+white``: the graph whose final covariance is its own inverse
#: information (every sighting independent) rather than the one under the measured, correlated errors;
#: ``graph+diodes``: the motion prior on the rigid diodes' centroid (``MotionParams.origin="diodes"``, the live
#: estimator's) rather than the point about which the object moves most smoothly. The fields are
#: :meth:`GraphParams.with_`'s flat names.
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {"graph+drift": ("graph", {"drift": True}),
                                                   "graph+white": ("graph", {"covariance": "white"}),
                                                   "graph+diodes": ("graph", {"origin": "diodes"})}


def method_and_params(name: str):
    """``(method, estimator params or None)`` of a method of :data:`METHODS` or a variant of :data:`VARIANTS`."""
    if name in VARIANTS:
        from .estimate.graph import GraphParams

        method, fields = VARIANTS[name]
        return method, GraphParams().with_(**fields)
    if name not in METHODS:
        raise DualgraspError(f"unknown method {name!r}; choose one of {', '.join((*METHODS, *VARIANTS))}")
    return name, None


@dataclasses.dataclass(frozen=True)
class Reconstruction:
    """What :func:`reconstruct` produced: the model and every intermediate result it was built from."""

    model: ObjectModel
    timeline: Timeline
    offsets: np.ndarray
    calibration: Any = None
    conditioning: Any = None
    recording: Recording | None = None


def reconstruct(
    recording: Recording,
    method: str = "graph",
    *,
    condition: bool = True,
    calibration_session=None,
    table_plane=None,
    timeline: Timeline | Callable[[Recording], Timeline] | None = None,
    grasps=None,
    offsets: np.ndarray | None = None,
    features: bool = True,
    condition_params=None,
    contact_params=None,
    timeline_params=None,
    estimator_params=None,
    feature_params=None,
    progress=None,
) -> Reconstruction:
    """Run the pipeline on ``recording`` with estimator ``method`` (``"svd"`` or ``"graph"``).

    Parameters
    ----------
    condition : bool
        Condition the diode tracks (outlier gate, short-gap filling) before estimating.
    calibration_session, table_plane
        A table-touch session (defaults to ``recording.calibration``) and its plane ``[a, b, c, d]``
        (defaults to the session's own). Without either, :data:`calibration.DEFAULT_OFFSETS` is used. With a
        session, the graph's ``offset_std`` (unless given) is the calibration's own, per finger
        (:func:`calibrated_offset_std`), recorded in ``meta["params"]``.
    timeline, offsets
        Give these to skip the corresponding stage (e.g. ``timeline_from_truth`` to take segmentation
        errors out of a comparison). ``timeline`` may also be a function of the conditioned recording that
        returns the timeline (e.g. :func:`~dualgrasp_fg.timeline_kinematic.kinematic_timeline`, the grasps
        from the diodes alone).
    grasps : str, Path or rows, optional
        A grasps file (or its rows) to take the timeline from instead of the FSR channels
        (:func:`~dualgrasp_fg.timeline_file.timeline_from_grasps`, with ``timeline_params``).
    progress : callable(stage: str), optional
        Called as each stage starts (``"condition"``, ``"timeline"``, ``"calibration"``, ``"estimate"``,
        ``"features"``): the command line shows it as a progress bar.
    """
    def stage(name: str) -> None:
        if progress is not None:
            progress(name)

    if method not in METHODS:
        raise DualgraspError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    t0 = time.perf_counter()
    conditioning = None
    rec = recording
    if condition:
        from .condition import condition_recording

        stage("condition")
        rec, conditioning = condition_recording(recording, condition_params)
    if timeline is None or callable(timeline):
        stage("timeline")
        timeline = _timeline(rec, timeline, grasps, contact_params, timeline_params)
    calib, offsets = _offsets(recording, offsets, calibration_session, table_plane, stage)
    stage("estimate")
    model = _estimate(rec, method, timeline, offsets, estimator_params, calib,
                      conditioning.filled if conditioning is not None else None)
    if features:
        from .features import extract_features

        stage("features")
        model = extract_features(model, feature_params)
    meta = _meta(model, recording, time.perf_counter() - t0, condition, calib, offsets)
    model = dataclasses.replace(model, meta=meta)
    return Reconstruction(model=model, timeline=timeline, offsets=np.asarray(offsets), calibration=calib,
                          conditioning=conditioning, recording=rec)


def _timeline(rec: Recording, source, grasps, contact_params, timeline_params) -> Timeline:
    """The timeline of the (conditioned) ``rec``: from ``source(rec)`` when it is a function, else from the
    grasps file when one is given, else from the FSR channels."""
    if callable(source):  # e.g. kinematic_timeline: the grasps from the diodes alone
        return source(rec)
    if grasps is not None:
        from .timeline_file import timeline_from_grasps

        return timeline_from_grasps(rec, grasps, timeline_params)
    from . import timeline as tl

    return tl.build_timeline(rec, tl.detect_contacts(rec, contact_params), timeline_params)


def _offsets(recording: Recording, offsets, session, table_plane, stage):
    """``(calibration or None, offsets [2, 5] m)``: the given offsets, or the calibration session's (the
    recording's own unless one is given), or :data:`calibration.DEFAULT_OFFSETS`."""
    from . import calibration as cal

    if offsets is not None:
        return None, offsets
    session = session if session is not None else recording.calibration
    if session is None:
        return None, cal.DEFAULT_OFFSETS
    stage("calibration")
    calib = cal.calibrate(session, plane=table_plane)
    return calib, calib.offsets


def _estimate(rec: Recording, method: str, timeline: Timeline, offsets, params, calib, filled) -> ObjectModel:
    """The estimator's model; the graph takes the calibration's per-finger offset uncertainty unless told one."""
    if method == "svd":
        from .estimate.svd import estimate_svd

        return estimate_svd(rec, timeline, offsets, params, filled=filled)
    from .estimate.graph import GraphParams, estimate_graph

    gp = params if params is not None else GraphParams()
    if isinstance(gp, GraphParams) and gp.contacts.offset_std is None and calib is not None:
        gp = dataclasses.replace(gp, contacts=dataclasses.replace(gp.contacts, offset_std=calibrated_offset_std(calib)))
    return estimate_graph(rec, timeline, offsets, gp, filled=filled)


def _meta(model: ObjectModel, recording: Recording, seconds: float, conditioned: bool, calib, offsets) -> dict:
    """The model's provenance: the estimator's, plus the source, the pipeline's wall time [s], the offsets [m]
    and the calibration's touches, standard errors [m] and notes."""
    meta = {**dict(model.meta), "source": recording.meta.get("source", ""), "pipeline_seconds": seconds,
            "conditioned": bool(conditioned), "calibrated": calib is not None,
            "offsets_m": np.asarray(offsets, dtype=float).tolist()}
    if calib is not None:
        meta["calibration"] = {
            "touches": calib.n_touches.tolist(),
            "stderr_m": [[float(x) if np.isfinite(x) else None for x in row] for row in calib.stderr],
            "notes": list(calib.notes),
        }
    return meta
