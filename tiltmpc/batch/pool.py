"""Run one function over many tasks: in this process, in local worker processes, or on a Dask
cluster (the only dask importer) — yielding each result as it finishes, and stoppable at once.

Ctrl-C: queued tasks are cancelled and running workers stopped (``terminate``) before the
KeyboardInterrupt goes on to the caller, so it can keep what finished.  Workers ignore SIGINT
(the terminal sends it to the whole process group): stopping them is the parent's job.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from tiltmpc.errors import ProblemError, SolverError
from tiltmpc.interrupts import sigint_seen

class Progress:
    """A one-line progress bar on stderr (no dependency); silent when disabled."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.total, self.done, self.enabled = total, 0, enabled
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()

    def update(self, label: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        frac = self.done / max(self.total, 1)
        bar = "#" * int(30 * frac)
        el = time.perf_counter() - self.t0
        self.stream.write(f"\r[{bar:<30}] {self.done}/{self.total} {el:6.1f} s  {label[:40]:<40}")
        if self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()

    def stop(self) -> None:
        if self.enabled and 0 < self.done < self.total:
            self.stream.write("\n")
            self.stream.flush()


def execute(fn, tasks, jobs: int = 1, dask: str | None = None, progress: Progress | None = None,
            keep_fd: int | None = None, discard=None):
    """Yield ``fn(task)`` for every task as each finishes (any order once ``jobs`` > 1 or Dask).

    ``keep_fd``: a descriptor of the parent's (the folder lock) that forked workers must close.
    ``discard(task)``: called for an in-process task that a Ctrl-C interrupted but whose
    function returned anyway (a library that swallowed the interrupt): its value is dropped."""
    progress = progress or Progress(len(tasks), enabled=False)
    if not tasks:
        return
    if dask:
        yield from _execute_dask(fn, tasks, jobs, dask, progress)
    elif jobs <= 1:
        with sigint_seen() as seen:
            for t in tasks:
                row = fn(t)
                if seen:
                    if discard is not None:
                        discard(t)
                    raise KeyboardInterrupt
                progress.update(_label(row))
                yield row
    else:
        yield from _execute_pool(fn, tasks, jobs, progress, keep_fd)


def _label(row) -> str:
    return f"{row.get('problem', '')} {row.get('method', '')}" if isinstance(row, dict) else ""


def _worker_init(keep_fd) -> None:
    """In each worker: Ctrl-C is the parent's to handle (it stops the pool), and a forked copy
    of the parent's lock must not outlive the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if keep_fd is not None:
        with contextlib.suppress(OSError):
            os.close(keep_fd)


def _execute_pool(fn, tasks, jobs: int, progress: Progress, keep_fd):
    pool = ProcessPoolExecutor(max_workers=jobs, initializer=_worker_init, initargs=(keep_fd,))
    finished = False
    futs = []
    try:
        futs = [pool.submit(fn, t) for t in tasks]
        for f in as_completed(futs):
            try:
                row = f.result()
            except BrokenProcessPool:
                raise SolverError("a batch worker process died (killed, or out of memory); the "
                                  "finished results are kept: rerun to continue") from None
            progress.update(_label(row))
            yield row
        finished = True
    finally:
        if finished:
            pool.shutdown(wait=True)
        else:                      # Ctrl-C or an error: drop the queue, stop the running tasks
            procs = list((getattr(pool, "_processes", None) or {}).values())
            for f in futs:
                f.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(timeout=5)


def _execute_dask(fn, tasks, jobs: int, address: str, progress: Progress):
    try:
        from distributed import Client, LocalCluster, as_completed as dask_completed
    except ImportError:
        raise ProblemError("--dask needs the dask extra: pip install 'tiltmpc[dask]'") from None
    cluster = None
    try:
        if address == "local":
            cluster = LocalCluster(n_workers=max(jobs, 1), threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        else:
            client = Client(address, timeout=10)
    except OSError as exc:
        if cluster is not None:
            cluster.close()
        raise ProblemError(f"cannot reach the Dask scheduler at {address!r}: {exc}") from None
    futs, finished = [], False
    try:
        futs = client.map(fn, tasks, pure=False)
        for f in dask_completed(futs):
            row = f.result()
            progress.update(_label(row))
            yield row
        finished = True
    finally:
        if not finished:
            with contextlib.suppress(Exception):
                client.cancel(futs, force=True)
        with contextlib.suppress(Exception):
            client.close()
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()
