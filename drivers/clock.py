"""Clocks of the host driver: the real monotonic clock, or a simulated one for tests.

The driver reads time, sleeps and waits only through a clock.  :class:`RealClock` is
``time.monotonic`` / ``time.sleep`` with the telemetry read on its own thread.  With a
:class:`SimClock` nothing runs on its own: ``sleep(dt)`` advances simulated time in steps of
``step`` seconds and after each step calls the registered hooks (the driver's link polls its
transport there), so a whole run - controller, faults, host - is deterministic and independent
of the machine's load.
"""
from __future__ import annotations

import time


class RealClock:
    threaded = True     # the driver reads telemetry on a thread and waits on a condition

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt)

    def add_hook(self, fn) -> None:       # real time needs no polling
        pass

    def cpu(self) -> float:
        return time.process_time()


class SimClock:
    """Simulated seconds; ``sleep`` advances it by ``step`` [s] at a time, calling the hooks."""

    threaded = False

    def __init__(self, start: float = 0.0, step: float = 0.001):
        if not step > 0:
            raise ValueError(f"SimClock step = {step!r} s must be > 0 s")
        self.t, self.step, self.hooks = float(start), float(step), []

    def now(self) -> float:
        return self.t

    def add_hook(self, fn) -> None:
        self.hooks.append(fn)

    def sleep(self, dt: float) -> None:
        end = self.t + max(dt, 0.0)
        while True:                       # at least one step: a zero sleep still lets time pass
            self.t = min(self.t + self.step, end) if end > self.t else self.t + self.step
            for fn in self.hooks:
                fn()
            if self.t >= end - 1e-12:
                return

    def cpu(self) -> float:
        return 0.0
