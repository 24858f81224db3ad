"""The live estimator's front ends: which hands grasp at each frame of a stream, decided as frames arrive.

:class:`OnlineTimeline` decides contacts and grasps causally from the FSR readings (hysteresis per finger, a
minimum duration per change, assumption A5 per hand), each with a fixed latency of a few frames;
:class:`GivenTimeline` replays a known :class:`~dualgrasp_fg.timeline.Timeline`. Both answer the same
questions (:attr:`final`, :meth:`contact`, :meth:`grasping`) for :class:`~dualgrasp_fg.estimate.live.LiveReconstructor`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..layout import FINGERS

if TYPE_CHECKING:
    from .live import LiveParams

__all__ = ["OnlineTimeline", "GivenTimeline"]

THUMB = 0


class _Debounce:
    """Boolean channels whose confirmed state changes only after the raw state held ``m`` frames; the change
    is dated back to the start of that run, so frame ``i`` is final once frame ``i + m - 1`` is seen."""

    def __init__(self, n: int, m: int):
        self.m = m
        self.state = np.zeros(n, bool)
        self.run_start = np.full(n, -1, np.int64)
        self.out: list[np.ndarray] = []  # confirmed states of every frame seen so far
        self.n = 0

    def step(self, raw: np.ndarray) -> None:
        i = self.n
        self.out.append(self.state.copy())
        diff = raw != self.state
        self.run_start[~diff] = -1
        new = diff & (self.run_start < 0)
        self.run_start[new] = i
        flip = diff & (i - self.run_start + 1 >= self.m)
        for c in np.flatnonzero(flip):
            s = int(self.run_start[c])
            for j in range(s, i + 1):
                self.out[j][c] = raw[c]
            self.state[c] = raw[c]
            self.run_start[c] = -1
        self.n += 1

    def final_upto(self) -> int:
        """Frames ``[0, final_upto)`` have their final state."""
        pending = self.run_start[self.run_start >= 0]
        return int(pending.min()) if pending.size else self.n


class OnlineTimeline:
    """Causal contacts and grasp states (eqs. 1–2, assumption A5) as FSR frames arrive.

    :meth:`push` takes ``[k, 2, 5]`` readings; :attr:`final` is the number of frames whose per-finger contact
    and per-hand grasp states (:meth:`contact`, :meth:`grasping`) are final.
    """

    def __init__(self, params: LiveParams):
        self.p = params
        on, off = params.thresholds()
        self._on, self._off = on.ravel(), off.ravel()
        self._raw = np.zeros(2 * len(FINGERS), bool)
        self.contacts = _Debounce(2 * len(FINGERS), params.contact_min_frames)
        self.grasps = _Debounce(2, params.grasp_min_frames)
        self._n_grasp_in = 0

    def push(self, fsr: np.ndarray) -> None:
        fsr = np.asarray(fsr, float).reshape(-1, 2 * len(FINGERS))
        for row in fsr:
            self._raw = np.where(row > self._on, True, np.where(row < self._off, False, self._raw))
            self.contacts.step(self._raw)
        # grasp states are computed from final contact states only
        self._feed_grasps(self.contacts.final_upto())

    def _feed_grasps(self, upto: int) -> None:
        """The hands' raw grasp states (A5: thumb and at least three other fingers) of frames up to ``upto``."""
        while self._n_grasp_in < upto:
            c = self.contacts.out[self._n_grasp_in].reshape(2, len(FINGERS))
            self.grasps.step(c[:, THUMB] & (c[:, 1:].sum(axis=1) >= 3))
            self._n_grasp_in += 1

    @property
    def final(self) -> int:
        return min(self.grasps.final_upto(), self._n_grasp_in)

    def contact(self, i: int) -> np.ndarray:
        return self.contacts.out[i].reshape(2, len(FINGERS))

    def grasping(self, i: int) -> np.ndarray:
        return self.grasps.out[i]

    def flush(self) -> None:
        """At the end of a stream: take pending changes as they are (frames after the last one are unknown)."""
        self.contacts.run_start[:] = -1
        self._feed_grasps(self.contacts.n)
        self.grasps.run_start[:] = -1


class GivenTimeline:
    """A front end that replays a known :class:`~dualgrasp_fg.timeline.Timeline` (e.g. the batch front end's
    on the same recording) instead of deciding contacts causally: for comparing the live estimator with the
    batch solve on the same grasp periods, and for recordings whose timeline was checked by hand."""

    def __init__(self, timeline):
        contacts = np.asarray(timeline.contacts, bool)
        self._contacts = contacts
        self._grasping = np.zeros((contacts.shape[0], 2), bool)
        for g in timeline.grasps:
            self._grasping[g.start:g.end, g.hand] = True
        t = np.asarray(timeline.times, float)
        self._durations = {(g.hand, g.start): float(t[g.end - 1] - t[g.start]) for g in timeline.grasps}
        self._n = 0

    def grasp_duration(self, hand: int, start: int) -> float | None:
        """Seconds from the first to the last frame of the grasp of ``hand`` that starts at frame ``start``
        (known in advance), or None."""
        return self._durations.get((hand, start))

    def push(self, fsr: np.ndarray) -> None:
        self._n = min(self._n + np.asarray(fsr).shape[0], self._contacts.shape[0])

    @property
    def final(self) -> int:
        return self._n

    def contact(self, i: int) -> np.ndarray:
        return self._contacts[i]

    def grasping(self, i: int) -> np.ndarray:
        return self._grasping[i]

    def flush(self) -> None:
        pass
