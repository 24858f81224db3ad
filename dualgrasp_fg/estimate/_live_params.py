"""The live estimator's parameters (:class:`LiveParams`) and its run statistics (:class:`LiveStats`).

:mod:`.live` documents the estimator; both are re-exported there.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import numpy as np

from ..errors import EstimationError
from ..layout import FINGERS, HANDS
from ._graph_params import GraphParams

__all__ = ["LiveParams", "LiveStats"]

@dataclasses.dataclass(frozen=True)
class LiveParams:
    """Parameters of the live estimator (SI units).

    - ``graph``: the model's parameters, shared with the batch graph solve (``sigma``, ``robust_k``,
      ``outlier_gate``, ``accel_psd``, ``drift`` and its prior, ``centre``, ``min_sightings``, the contact
      covariance settings; ``noise.covariance``, ``"correlated"`` by default as the batch's, and ``noise.errors``:
      the final pose's covariance under the errors measured from the stream, or told — :mod:`._live_errors`);
      the default is the batch's default model but for the motion prior's point, the diodes' centroid
      (``MotionParams.origin="diodes"``, always: :mod:`.live`).
    - ``batch_seconds``: stream seconds per window solve (latency vs. Python overhead per frame).
    - ``first_estimate_jacobians``: the lever arms of the sighting Jacobians of a diode that is already in the
      prior are taken at its estimate when it entered the prior (first-estimate Jacobians), so that new frames
      add no spurious information along the object-frame gauge that the prior alone carries.
    - ``iterations``: Gauss-Newton iterations per window at most; ``step_tol``: stop when the largest step
      component is below this (rad or m).
    - front end: ``fsr_on`` / ``fsr_off`` hysteresis thresholds (FSR units; one number for every channel, or
      ``[2, 5]`` per hand and finger, e.g. the ones :func:`~dualgrasp_fg.timeline.contact_thresholds` derives
      from an earlier recording of the same gloves — :meth:`with_thresholds_of`; ``inf``: a channel that never
      touches), ``contact_min_frames`` (a contact change must last that long), ``grasp_min_frames`` (same for
      a hand's grasp state).
    - ``pivot_wait``: with drift knots, a grasp's drift pivot is taken once its thumb and every contacting nail
      have been seen, or after this many seconds with what has been seen (its drift is off until then).
    """

    graph: GraphParams = dataclasses.field(default_factory=GraphParams)
    batch_seconds: float = 0.1
    iterations: int = 5
    first_estimate_jacobians: bool = True
    step_tol: float = 1e-7
    fsr_on: Any = 0.3
    fsr_off: Any = 0.15
    contact_min_frames: int = 5
    grasp_min_frames: int = 24
    pivot_wait: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.graph, GraphParams):
            raise EstimationError(f"LiveParams.graph must be a GraphParams, got {type(self.graph).__name__}")
        for name in ("batch_seconds", "step_tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise EstimationError(f"LiveParams.{name} must be a positive number, got {v}")
        if not (np.isfinite(self.pivot_wait) and self.pivot_wait >= 0):
            raise EstimationError(f"LiveParams.pivot_wait must be a number of seconds >= 0, got {self.pivot_wait}")
        on, off = self.thresholds()
        if np.any(np.isnan(on)) or np.any(np.isnan(off)):
            raise EstimationError("LiveParams: fsr_on/fsr_off must be numbers (inf for a channel that never touches)")
        if np.any(off > on):
            h, f = np.argwhere(off > on)[0]
            raise EstimationError(f"LiveParams: fsr_off ({off[h, f]}) must not exceed fsr_on ({on[h, f]}) "
                                  f"({HANDS[h]} {FINGERS[f]})")
        for name in ("iterations", "contact_min_frames", "grasp_min_frames"):
            if int(getattr(self, name)) < 1:
                raise EstimationError(f"LiveParams.{name} must be at least 1")

    def thresholds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(on, off)`` ``[2, 5]`` per hand and finger."""
        try:
            on = np.broadcast_to(np.asarray(self.fsr_on, dtype=float), (2, len(FINGERS))).copy()
            off = np.broadcast_to(np.asarray(self.fsr_off, dtype=float), (2, len(FINGERS))).copy()
        except (TypeError, ValueError):
            raise EstimationError(f"LiveParams: fsr_on/fsr_off must be numbers or [2, 5] arrays (hand, finger), got "
                                  f"{np.shape(self.fsr_on)} and {np.shape(self.fsr_off)}") from None
        return on, off

    def with_thresholds_of(self, rec_or_session, contact_params=None) -> "LiveParams":
        """These parameters with the FSR thresholds the batch front end derives from ``rec_or_session`` (a
        Recording or CalibrationSession of the same gloves; :func:`dualgrasp_fg.timeline.contact_thresholds`:
        Otsu's split of each channel into rest and pressed, so raw-count gloves need no hand-set numbers). A
        channel that never touched in that recording gets the median thresholds of the channels that did."""
        from ..timeline import contact_thresholds

        th = contact_thresholds(rec_or_session, contact_params)
        on, off = np.array(th.on, float), np.array(th.off, float)
        seen = np.isfinite(on) & np.isfinite(off)
        if not seen.any():
            raise EstimationError("LiveParams.with_thresholds_of: no FSR channel of that recording ever touches; "
                                  "derive the thresholds from a recording with contacts, or give --fsr-on/--fsr-off")
        # a channel that never touched there: the median thresholds of those that did (same gloves, similar
        # sensors) rather than "never touches", which would hide every contact of that finger here
        on[~seen], off[~seen] = np.median(on[seen]), np.median(off[seen])
        as_rows = lambda a: tuple(tuple(float(x) for x in row) for row in a)  # noqa: E731
        return dataclasses.replace(self, fsr_on=as_rows(on), fsr_off=as_rows(off))

    @property
    def latency_frames(self) -> int:
        """Frames between a frame's arrival and its processing (the front end's decisions are final then)."""
        return (self.contact_min_frames - 1) + (self.grasp_min_frames - 1)


@dataclasses.dataclass(frozen=True)
class LiveStats:
    """How the live solve went: ``frames_in`` received, ``frames_processed``, ``held_frames`` (poses),
    ``updates`` (window solves) and their wall times (``update_seconds_mean``/``_max``, ``busy_seconds`` in
    total: everything :meth:`LiveReconstructor.push` spends after the front end), ``window_poses_max`` and
    ``window_dofs_max`` (the bounded problem), ``iterations_mean`` (Gauss-Newton per window), ``problems``;
    ``busy_cpu_seconds`` and ``update_cpu_seconds_mean``/``_max``: the same in CPU time, which other processes on
    the machine affect less than the wall times (:class:`CpuClock`: the solving thread's ``time.thread_time``, and
    during :meth:`LiveReconstructor.finish` also the graph's worker threads', where the error model's fits run;
    ``finish_cpu_seconds``: that part of ``busy_cpu_seconds``)."""

    frames_in: int
    frames_processed: int
    held_frames: int
    updates: int
    busy_seconds: float
    update_seconds_mean: float
    update_seconds_max: float
    window_poses_max: int
    window_dofs_max: int
    iterations_mean: float
    grasps: int
    problems: tuple[str, ...]
    busy_cpu_seconds: float = float("nan")
    update_cpu_seconds_mean: float = float("nan")
    update_cpu_seconds_max: float = float("nan")
    finish_cpu_seconds: float = 0.0


#: the names of the graph solve's worker threads (``._graph_solve``'s pool, which the error model's fits share)
GRAPH_WORKER_PREFIX = "dualgrasp-graph"


def _worker_clocks() -> dict[int, float] | None:
    """CPU seconds so far of each graph worker thread, by thread id; None where a thread cannot read another's
    clock (no ``time.pthread_getcpuclockid``)."""
    getid = getattr(time, "pthread_getcpuclockid", None)
    if getid is None:
        return None
    out = {}
    for th in threading.enumerate():
        if th.name.startswith(GRAPH_WORKER_PREFIX) and th.ident is not None:
            try:
                out[th.ident] = time.clock_gettime(getid(th.ident))
            except OSError:                  # the thread ended in between
                continue
    return out


class CpuClock:
    """CPU seconds since it was made of the calling thread and of the graph's worker threads: the live estimator's
    own work where part of it runs on those threads (the error model of :meth:`LiveReconstructor.finish`), without
    the CPU of other threads of the process (a stream reader, a viewer). Workers started in between count from 0;
    the pool's threads are the batch solve's too, so a graph solve running at the same time in another thread of
    the process would be counted as well. Where another thread's clock cannot be read, the process's CPU time
    (``time.process_time``: every thread) is counted instead."""

    def __init__(self) -> None:
        self._thread = time.thread_time()
        self._workers = _worker_clocks()
        self._process = time.process_time()

    def seconds(self) -> float:
        if self._workers is None:
            return time.process_time() - self._process
        now = _worker_clocks() or {}
        return time.thread_time() - self._thread + sum(v - self._workers.get(k, 0.0) for k, v in now.items())
