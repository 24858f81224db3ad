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
    is dated back to the start of that run, so frame ``i`` is final once frame ``i + m - 1`` is seen.

    Blocks of frames are taken at once (:meth:`push`): each channel's block is walked run by run of its raw
    state, not frame by frame (the same states as one frame at a time, :meth:`step`)."""

    def __init__(self, n: int, m: int):
        self.m = m
        self.state = np.zeros(n, bool)
        self.run_start = np.full(n, -1, np.int64)
        self._buf = np.zeros((1024, n), bool)   # confirmed states of every frame seen so far (first self.n rows)
        self.n = 0

    @property
    def out(self) -> np.ndarray:
        """``[frames seen, channels]`` the confirmed states (final up to :meth:`final_upto`)."""
        return self._buf[:self.n]

    def step(self, raw: np.ndarray) -> None:
        self.push(np.asarray(raw, bool)[None])

    def push(self, raw: np.ndarray) -> None:
        """Frames ``raw`` ``[k, channels]``."""
        raw = np.asarray(raw, bool)
        i0, k = self.n, raw.shape[0]
        if i0 + k > self._buf.shape[0]:
            buf = np.zeros((max(2 * self._buf.shape[0], i0 + k), self._buf.shape[1]), bool)
            buf[:i0] = self._buf[:i0]
            self._buf = buf
        for c in range(raw.shape[1]):
            self._channel(c, raw[:, c], i0)
        self.n = i0 + k

    def _channel(self, c: int, r: np.ndarray, i0: int) -> None:
        """One channel's block ``r`` (frames ``i0 ..``): alternately the next frame where the raw state differs
        (a run starts) and where it returns (the run ends), a flip once a run lasts ``m`` frames."""
        k, col = r.shape[0], self._buf[:, c]
        st, rs, pos = bool(self.state[c]), int(self.run_start[c]), 0
        while pos < k:
            if rs < 0:
                nz = np.flatnonzero(r[pos:] != st)
                j = pos + int(nz[0]) if nz.size else k
                col[i0 + pos:i0 + j] = st
                if j == k:
                    break
                rs, pos = i0 + j, j
            nz = np.flatnonzero(r[pos:] == st)
            j_end = pos + int(nz[0]) if nz.size else k
            f = rs + self.m - 1                     # the frame at which the run has lasted m frames
            if f < i0 + j_end:
                col[rs:f + 1] = not st              # dated back to the run's start
                st, rs, pos = not st, -1, f - i0 + 1
            else:
                col[i0 + pos:i0 + j_end] = st
                pos = j_end
                if j_end < k:
                    rs = -1
        self.state[c], self.run_start[c] = st, rs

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
        if fsr.shape[0]:
            # hysteresis: each frame's raw state is that of the last reading above fsr_on or below fsr_off
            on, off = fsr > self._on, fsr < self._off
            last = np.maximum.accumulate(np.where(on | off, np.arange(fsr.shape[0])[:, None], -1), axis=0)
            raw = np.where(last >= 0, np.take_along_axis(on, np.maximum(last, 0), axis=0), self._raw)
            self._raw = raw[-1].copy()
            self.contacts.push(raw)
        # grasp states are computed from final contact states only
        self._feed_grasps(self.contacts.final_upto())

    def _feed_grasps(self, upto: int) -> None:
        """The hands' raw grasp states (A5: thumb and at least three other fingers) of frames up to ``upto``."""
        if self._n_grasp_in < upto:
            c = self.contacts.out[self._n_grasp_in:upto].reshape(-1, 2, len(FINGERS))
            self.grasps.push(c[:, :, THUMB] & (c[:, :, 1:].sum(axis=2) >= 3))
            self._n_grasp_in = upto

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
