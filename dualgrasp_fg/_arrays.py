"""Small array helpers shared by the library's modules."""

from __future__ import annotations

import numpy as np

__all__ = ["runs"]


def runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-open ``[start, end)`` index ranges of the True runs of a 1-D bool array.

    Parameters
    ----------
    mask : (T,) array_like of bool

    Returns
    -------
    start, end : (R,) int
        ``mask[start[r]:end[r]]`` is all True and each run is maximal; runs are in increasing order.
    """
    m = np.r_[False, np.asarray(mask, bool).ravel(), False].astype(np.int8)
    d = np.diff(m)
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)
