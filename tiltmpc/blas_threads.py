"""One BLAS thread per process (the only threadpoolctl importer).

Every matrix in the toolkit is small or banded (a few thousand rows at most), and it runs on
small machines beside real-time work.  A threaded BLAS (OpenBLAS, as numpy and scipy ship it)
then costs more than it gives: each call that crosses its threading threshold wakes the pool and
waits for it, which on a loaded 2-core machine is milliseconds per call.  Measured side by side
on this project's NLP (iso4138_steady_circle, 2 CPU hogs beside it): 6.5-7.7 s of CPU with the
default threads, 2.1-2.4 s with one.  So importing tiltmpc limits BLAS to one thread, unless the
user chose a count (``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` or ``MKL_NUM_THREADS`` set):
that choice is kept.
"""
from __future__ import annotations

import os

_USER_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_limiter = None       # the active limit (threadpool_limits.restore_original_limits() undoes it)


def limit_blas_threads() -> bool:
    """Limit the BLAS libraries loaded by numpy and scipy to one thread; False where the user
    chose a thread count through the environment (then nothing is changed)."""
    global _limiter
    if any(os.environ.get(v) for v in _USER_VARS):
        return False
    # child processes (batch workers, the virtual platform) import tiltmpc and limit their own
    from importlib import import_module

    from threadpoolctl import threadpool_limits

    for lib in ("numpy", "scipy.linalg"):      # load the BLAS libraries that are to be limited
        import_module(lib)

    _limiter = threadpool_limits(limits=1, user_api="blas")
    return True
