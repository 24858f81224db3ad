"""dualgrasp_fg — object models from human dual-hand exploration with motion-capture gloves.

The pipeline (see README): ``Recording`` -> condition -> timeline -> estimate (``svd`` | ``graph`` | ``live``)
-> ``ObjectModel`` -> features -> outputs. Everything is in SI units (metres, seconds, radians); Pose3
tangents are GTSAM's (rotation, then translation).

Recordings of any supported format are read with :func:`read_recording` (the reader chosen by the file's
extension; :func:`register_reader` adds a format). The benchmark campaigns (:mod:`dualgrasp_fg.bench`) are not
imported here; their Dask runners need the ``bench`` extra.
"""

__version__ = "0.1.0"

from .errors import *  # noqa: F403  (the exception hierarchy)
from .io import RecordingFile, RecordingWriter, load_recording, save_recording
from .layout import DIODE_ROLES, FINGERS, HANDS, GloveLayout, default_layout, load_layout
from .model import ObjectModel, load_model, save_model
from .pipeline import Reconstruction, reconstruct
from .readers import read_recording, reader_extensions, register_reader
from .recording import CalibrationSession, GroundTruth, Recording, TrueGrasp
from .timeline import Timeline, timeline_from_truth


def evaluate_model(result, truth_recording, **kwargs):
    """Metrics of a :class:`Reconstruction` (or a bare ObjectModel) against a simulated recording's ground truth.

    A Reconstruction also gives the front-end metrics (its timeline, contacts and calibration offsets); see
    :func:`dualgrasp_fg.evaluate.evaluate`.
    """
    from .evaluate import evaluate

    if isinstance(result, Reconstruction):
        kwargs.setdefault("timeline", result.timeline)
        kwargs.setdefault("calibration_offsets", result.offsets if result.calibration is not None else None)
        return evaluate(result.model, truth_recording, **kwargs)
    return evaluate(result, truth_recording, **kwargs)


__all__ = [
    "__version__",
    "DIODE_ROLES",
    "FINGERS",
    "HANDS",
    "GloveLayout",
    "default_layout",
    "load_layout",
    "Recording",
    "GroundTruth",
    "TrueGrasp",
    "CalibrationSession",
    "RecordingFile",
    "RecordingWriter",
    "load_recording",
    "save_recording",
    "read_recording",
    "reader_extensions",
    "register_reader",
    "ObjectModel",
    "load_model",
    "save_model",
    "Timeline",
    "timeline_from_truth",
    "Reconstruction",
    "reconstruct",
    "evaluate_model",
]
