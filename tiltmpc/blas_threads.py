"""One BLAS thread while tiltmpc works (the only threadpoolctl importer).

Every matrix in the toolkit is small or banded (a few thousand rows at most), and it runs on
small machines beside real-time work.  A threaded BLAS (OpenBLAS, as numpy and scipy ship it)
then costs more than it gives: each call that crosses its threading threshold wakes the pool and
waits for it, which on a loaded 2-core machine is milliseconds per call.  Measured side by side
on this project's NLP (iso4138_steady_circle, 2 CPU hogs beside it): 6.5-7.7 s of CPU with the
default threads, 2.0-2.4 s with one.

So :func:`one_blas_thread` holds numpy's and scipy's BLAS at one thread for the length of a
``with`` block (``tiltmpc.solve`` runs in one; the caller's own linear algebra outside it keeps
its threads), and :func:`limit_blas_threads` does it for the whole process (the ``tiltmpc``
command: batch workers, live runs).  A thread count the user chose in the environment
(``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``, ``GOTO_NUM_THREADS``,
``BLIS_NUM_THREADS``) is kept: then neither changes anything.
"""
from __future__ import annotations

import contextlib
import os

_USER_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "GOTO_NUM_THREADS",
              "BLIS_NUM_THREADS")
_state: dict = {}     # the ThreadpoolController (found once: 0.2 ms per block instead of ~10 ms)


def user_chose_threads() -> bool:
    """True where the environment sets a BLAS / OpenMP thread count."""
    return any(os.environ.get(v) for v in _USER_VARS)


def _controller():
    if "ctl" not in _state:
        from importlib import import_module

        from threadpoolctl import ThreadpoolController

        for lib in ("numpy", "scipy.linalg"):      # load the BLAS libraries that are to be limited
            import_module(lib)
        _state["ctl"] = ThreadpoolController()
    return _state["ctl"]


def blas_kernels() -> list[str]:
    """The BLAS libraries numpy and scipy use, each as "internal_api architecture" (e.g.
    "openblas Haswell": the kernels chosen for this CPU), sorted."""
    return sorted(f"{i.get('internal_api')} {i.get('architecture')}" for i in _controller().info()
                  if i.get("user_api") == "blas")


@contextlib.contextmanager
def one_blas_thread():
    """Hold BLAS at one thread inside the block (nothing if the user chose a count)."""
    if user_chose_threads():
        yield
        return
    with _controller().limit(limits=1, user_api="blas"):
        yield


def limit_blas_threads() -> bool:
    """One BLAS thread for the rest of the process; False (nothing changed) where the user chose
    a count.  Child processes started afterwards inherit it through ``OPENBLAS_NUM_THREADS``."""
    if user_chose_threads():
        return False
    _state["process"] = _controller().limit(limits=1, user_api="blas")
    os.environ["OPENBLAS_NUM_THREADS"] = "1"     # spawned workers, the virtual platform
    return True
