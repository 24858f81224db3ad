"""What an FSR channel's readings show when it makes no contacts: stuck high, stuck low, never crossing.

Used for the messages of :mod:`dualgrasp_fg.timeline` (the error when no grasp is found, the thresholds'
notes) and so of ``dualgrasp info``: each names the cause the data show rather than a generic "no contact".
"""

from __future__ import annotations

import numpy as np

from .layout import FINGERS

__all__ = ["fsr_stuck", "fsr_diagnosis", "no_contact_cause"]


def fsr_stuck(x: np.ndarray, fsr: np.ndarray) -> str | None:
    """What a channel that reads one value in every frame shows, or None if it varies.

    Parameters
    ----------
    x : ndarray, shape [T]
        One channel's readings (FSR units; NaN ignored).
    fsr : ndarray, shape [T, 2, 5]
        Every channel, for the recording's range: a channel held at the highest reading of the recording is
        "stuck high" (saturated, or a sensor shorted), at the lowest (or at or below zero) "stuck low"
        (disconnected).
    """
    seen = x[np.isfinite(x)]
    if seen.size == 0:
        return "has no reading in any frame"
    v = float(seen[0])
    if np.ptp(seen) > 1e-12 * max(1.0, abs(v)):
        return None
    every = np.asarray(fsr, float)
    lo, hi = float(np.nanmin(every)), float(np.nanmax(every))
    if v <= 0 or (v <= lo and lo < hi):
        return f"is stuck low (reads {v:.4g} in every frame)"
    if v >= hi:
        return f"is stuck high (reads {v:.4g}, the recording's maximum, in every frame)"
    return f"is stuck (reads {v:.4g} in every frame)"


def fsr_diagnosis(fsr: np.ndarray, on: np.ndarray) -> str | None:
    """Why no channel of ``fsr`` ``[T, 2, 5]`` makes contacts, when every channel shows the same cause.

    ``on`` ``[2, 5]`` are the contact thresholds used (``inf``: judged never to touch). Returns None when the
    channels differ (the contacts, not the sensors, are the cause).
    """
    states = []
    for h in range(2):
        for f in range(len(FINGERS)):
            x = np.asarray(fsr[:, h, f], float)
            stuck = fsr_stuck(x, fsr)
            if stuck is not None:
                states.append(stuck.split(" (")[0].replace("is ", ""))
            elif np.isfinite(on[h, f]) and not np.nanmax(x) >= on[h, f]:
                states.append("never reaches its contact threshold")
            else:
                return None
    if len(set(states)) == 1:
        return f"every FSR channel {'is ' if states[0].startswith('stuck') else ''}{states[0]}"
    return f"no FSR channel touches ({', '.join(sorted(set(states)))})"


def no_contact_cause(rec) -> str | None:
    """:func:`fsr_diagnosis` of a recording's FSR with its derived thresholds (None without FSR)."""
    from .errors import TimelineError
    from .timeline import contact_thresholds  # the thresholds live with the timeline that uses them

    fsr = getattr(rec, "fsr", None)
    if fsr is None:
        return None
    try:
        on = contact_thresholds(rec).on
    except TimelineError:
        return None
    return fsr_diagnosis(np.asarray(fsr, float), on)
