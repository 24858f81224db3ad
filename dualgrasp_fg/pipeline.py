"""The whole pipeline on one recording: condition -> timeline -> calibration -> estimate -> features.

>>> result = reconstruct(recording, method="graph")        # doctest: +SKIP
>>> result.model.final_world_T_object                      # doctest: +SKIP

Each stage is a library function of its own module; this module only wires them together, in the same
way for every estimator, so that their models can be compared.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from .errors import DualgraspError
from .model import ObjectModel
from .recording import Recording
from .timeline import Timeline

__all__ = ["Reconstruction", "reconstruct", "METHODS", "VARIANTS", "method_and_params"]

METHODS = ("svd", "graph")

#: named estimator variants beside :data:`METHODS` (for ``dualgrasp compare --methods`` and the benchmark
#: campaigns): name -> (method, fields of its params). ``graph+drift``: the graph with the hand-wobble knots
#: (``GraphParams.drift``, off by default).
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {"graph+drift": ("graph", {"drift": True})}


def method_and_params(name: str):
    """``(method, estimator params or None)`` of a method of :data:`METHODS` or a variant of :data:`VARIANTS`."""
    if name in VARIANTS:
        from .estimate.graph import GraphParams

        method, fields = VARIANTS[name]
        return method, GraphParams(**fields)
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


#: Floor (metres) of a calibrated finger's offset uncertainty: the press-to-press scatter of a dozen presses can
#: be small by chance, and it leaves out what is common to all presses (the plane's equation, the pad's
#: compression at the session's pressing force).
OFFSET_STD_FLOOR = 0.0001


def calibrated_offset_std(calib) -> tuple:
    """Per-finger offset uncertainty ``[2][5]`` (metres) for the graph from a :class:`GloveCalibration`.

    A finger with two or more touches: the standard error of its offset (``std / sqrt(touches)``), at least
    :data:`OFFSET_STD_FLOOR`; with one touch: ``estimate.graph.CALIBRATED_OFFSET_STD``; a finger that fell
    back to the default offset: :data:`calibration.DEFAULT_OFFSET_STD`.
    """
    from .calibration import DEFAULT_OFFSET_STD
    from .estimate.graph import CALIBRATED_OFFSET_STD

    se = np.asarray(calib.stderr, float)
    n = np.asarray(calib.n_touches)
    out = np.where(n == 0, DEFAULT_OFFSET_STD,
                   np.where(np.isfinite(se) & (n >= 2), np.maximum(np.nan_to_num(se), OFFSET_STD_FLOOR),
                            CALIBRATED_OFFSET_STD))
    return tuple(tuple(float(x) for x in row) for row in out)


def reconstruct(
    recording: Recording,
    method: str = "graph",
    *,
    condition: bool = True,
    calibration_session=None,
    table_plane=None,
    timeline: Timeline | None = None,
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
        errors out of a comparison).
    progress : callable(stage: str), optional
        Called as each stage starts (``"condition"``, ``"timeline"``, ``"calibration"``, ``"estimate"``,
        ``"features"``): the command line shows it as a progress bar.
    """
    def stage(name: str) -> None:
        if progress is not None:
            progress(name)

    from . import calibration as cal
    from . import timeline as tl

    if method not in METHODS:
        raise DualgraspError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    t0 = time.perf_counter()
    conditioning = None
    filled = None
    rec = recording
    if condition:
        from .condition import condition_recording

        stage("condition")
        rec, conditioning = condition_recording(recording, condition_params)
        filled = conditioning.filled
    if timeline is None:
        stage("timeline")
        contacts = tl.detect_contacts(rec, contact_params)
        timeline = tl.build_timeline(rec, contacts, timeline_params)
    calib = None
    if offsets is None:
        session = calibration_session if calibration_session is not None else recording.calibration
        if session is not None:
            stage("calibration")
            calib = cal.calibrate(session, plane=table_plane)
            offsets = calib.offsets
        else:
            offsets = cal.DEFAULT_OFFSETS
    stage("estimate")
    if method == "svd":
        from .estimate.svd import estimate_svd

        model = estimate_svd(rec, timeline, offsets, estimator_params, filled=filled)
    else:
        from .estimate.graph import GraphParams, estimate_graph

        gp = estimator_params if estimator_params is not None else GraphParams()
        if isinstance(gp, GraphParams) and gp.offset_std is None and calib is not None:
            gp = dataclasses.replace(gp, offset_std=calibrated_offset_std(calib))
        model = estimate_graph(rec, timeline, offsets, gp, filled=filled)
    if features:
        from .features import extract_features

        stage("features")
        model = extract_features(model, feature_params)
    total = time.perf_counter() - t0
    meta = {**dict(model.meta), "source": recording.meta.get("source", ""), "pipeline_seconds": total,
            "conditioned": bool(condition), "calibrated": calib is not None,
            "offsets_m": np.asarray(offsets, dtype=float).tolist()}
    if calib is not None:
        se = calib.stderr
        meta["calibration"] = {
            "touches": calib.n_touches.tolist(),
            "stderr_m": [[float(x) if np.isfinite(x) else None for x in row] for row in se],
            "notes": list(calib.notes),
        }
    model = dataclasses.replace(model, meta=meta)
    return Reconstruction(model=model, timeline=timeline, offsets=np.asarray(offsets), calibration=calib,
                          conditioning=conditioning, recording=rec)
