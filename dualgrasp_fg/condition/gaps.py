"""Runs of unseen samples in a diode track, and the gaps the conditioning fills."""

from __future__ import annotations

import numpy as np

from .._arrays import runs

__all__ = ["gap_runs"]


def gap_runs(seen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of unseen samples in one track.

    Parameters
    ----------
    seen : (T,) bool

    Returns
    -------
    start, end : (G,) int
        Half-open frame ranges ``[start, end)`` of each run of ``~seen``.
    interior : (G,) bool
        The run has a seen sample on both sides.
    """
    seen = np.asarray(seen, bool)
    start, end = runs(~seen)
    interior = (start > 0) & (end < seen.size)
    return start, end, interior


def _fillable(seen: np.ndarray, contested: np.ndarray, max_gap: int) -> np.ndarray:
    """``[n, T]`` bool: the frames of the interior gaps of at most ``max_gap`` frames of the tracks ``seen``
    ``[n, T]`` that are bounded by uncontested sightings (the gaps the conditioning fills)."""
    want = np.zeros_like(seen)
    if max_gap < 1:
        return want
    for i in range(seen.shape[0]):
        s, e, inner = gap_runs(seen[i])
        for a, b in zip(s[inner], e[inner]):
            if b - a <= max_gap and not contested[i, a - 1] and not contested[i, b]:
                want[i, a:b] = True
    return want
