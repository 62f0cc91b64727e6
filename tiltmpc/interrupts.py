"""Ctrl-C through libraries that swallow it.

CasADi catches a KeyboardInterrupt raised inside Ipopt's callbacks, prints a warning and returns a
result (a finished fit, or one marked failed): the command then went on as if nothing had been
pressed - ``solve`` wrote the result, ``run`` sent the fit to the platform.  :func:`sigint_seen`
records every Ctrl-C in its block (and still raises KeyboardInterrupt at once, as Python's own
handler does); :func:`interruptible` raises it again at the block's end if a library swallowed it.
"""
from __future__ import annotations

import contextlib
import signal
import threading


@contextlib.contextmanager
def sigint_seen():
    """Yield a list that holds True once a Ctrl-C came during the block (main thread only; where
    SIGINT is ignored, as in a batch's workers, nothing is recorded)."""
    seen: list[bool] = []
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield seen
        return

    def handler(signum, frame):
        seen.append(True)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield seen
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def interruptible():
    """Run the block; a Ctrl-C during it ends it with KeyboardInterrupt, whatever a library inside
    did with the interrupt (its result is not used)."""
    with sigint_seen() as seen:
        yield
    if seen:
        raise KeyboardInterrupt
