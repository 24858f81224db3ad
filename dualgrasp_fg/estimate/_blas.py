"""One BLAS thread while the graph estimator runs its own worker threads.

The batch solve does its parallel work itself (two worker threads over independent batches of pieces,
:mod:`._graph_solve`); numpy's and scipy's OpenBLAS would add threads of their own to every product above a few
hundred thousand multiply-adds (the band marginals' blocks, SuperLU's dense kernels). Both kinds then compete for
the same cores, and OpenBLAS's threads spin while waiting for work: on a loaded two-core machine such a product
took ten times as long as on one thread. :func:`single_blas_thread` sets every loaded OpenBLAS to one thread for
the duration of a block and restores each one's setting after it.

The libraries are found among the process's mapped files (``/proc/self/maps``; elsewhere nothing is changed),
with the entry points OpenBLAS exports under its plain and its scipy-openblas names. ``DUALGRASP_BLAS_THREADS=keep``
leaves BLAS as it is. The setting is process-wide: a BLAS call of another thread during the block runs on one
thread too.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import threading
from collections.abc import Iterator

__all__ = ["single_blas_thread", "openblas_handles"]

#: (get, set) entry-point names, tried in turn: plain OpenBLAS, scipy-openblas 32- and 64-bit integer builds
_NAMES = (("openblas_get_num_threads", "openblas_set_num_threads"),
          ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
          ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
          ("openblas_get_num_threads64_", "openblas_set_num_threads64_"))

_LOCK = threading.Lock()
_DEPTH = 0
_SAVED: list[tuple] = []


def openblas_handles() -> list[tuple]:
    """``[(get, set)]`` of every OpenBLAS mapped into this process (empty where none is found)."""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        return []
    out = []
    for p in paths:
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        for get_name, set_name in _NAMES:
            get, set_ = getattr(lib, get_name, None), getattr(lib, set_name, None)
            if get is not None and set_ is not None:
                get.restype = ctypes.c_int
                set_.argtypes = [ctypes.c_int]
                out.append((get, set_))
                break
    return out


@contextlib.contextmanager
def single_blas_thread() -> Iterator[None]:
    """Every loaded OpenBLAS on one thread inside the block (nested blocks: the outermost restores)."""
    global _DEPTH, _SAVED
    if os.environ.get("DUALGRASP_BLAS_THREADS", "").lower() == "keep":
        yield
        return
    with _LOCK:
        if _DEPTH == 0:
            _SAVED = [(h, h[0]()) for h in openblas_handles()]
            for (_, set_), _n in _SAVED:
                set_(1)
        _DEPTH += 1
    try:
        yield
    finally:
        with _LOCK:
            _DEPTH -= 1
            if _DEPTH == 0:
                for (_, set_), n in _SAVED:
                    set_(int(n))
                _SAVED = []
