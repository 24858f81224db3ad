"""One BLAS thread while an estimator runs.

The batch solve does its parallel work itself (two worker threads over independent batches of pieces,
:mod:`._graph_solve`); numpy's and scipy's OpenBLAS would add threads of their own to every product above a few
hundred thousand multiply-adds (the band marginals' blocks, SuperLU's dense kernels). Both kinds then compete for
the same cores, and OpenBLAS's threads spin while waiting for work: on a loaded two-core machine such a product
took ten times as long as on one thread. The live estimator's window problems are small (a few hundred unknowns),
where the same contention made a 348 x 348 Cholesky take 350-520 ms instead of 2-5 ms.

:func:`single_blas_thread` limits every BLAS loaded in the process to one thread for the duration of a block
(``threadpoolctl``, which finds numpy's and scipy's libraries on every platform; its controller is built once, so
a block costs some tens of microseconds) and restores their settings after it. The setting is process-wide, as
OpenBLAS's own is (its ``openblas_set_num_threads_local`` changes what every thread sees in a pthreads build):
a BLAS call of another thread during the block runs on one thread too. Blocks of several threads at once (e.g.
two estimators in a Dask worker's threads) share one limit, taken by the first to enter and restored by the last
to leave (OpenBLAS may ignore that restore when the last to leave is not the thread that set the limit: BLAS then
stays on one thread). ``DUALGRASP_BLAS_THREADS=keep`` leaves BLAS as it is.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator

from threadpoolctl import ThreadpoolController

__all__ = ["single_blas_thread"]

_LOCK = threading.Lock()
_DEPTH = 0
_LIMIT = None
_CONTROLLER: ThreadpoolController | None = None


@contextlib.contextmanager
def single_blas_thread() -> Iterator[None]:
    """Every loaded BLAS on one thread inside the block (nested or concurrent blocks: the last out restores)."""
    global _DEPTH, _LIMIT, _CONTROLLER
    if os.environ.get("DUALGRASP_BLAS_THREADS", "").lower() == "keep":
        yield
        return
    with _LOCK:
        if _DEPTH == 0:
            if _CONTROLLER is None:
                _CONTROLLER = ThreadpoolController()
            _LIMIT = _CONTROLLER.limit(limits=1, user_api="blas")
        _DEPTH += 1
    try:
        yield
    finally:
        with _LOCK:
            _DEPTH -= 1
            if _DEPTH == 0 and _LIMIT is not None:
                _LIMIT.restore_original_limits()
                _LIMIT = None
