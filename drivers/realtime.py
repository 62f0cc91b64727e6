"""Real-time scheduling for a live run (``tiltmpc run --realtime``).

On a loaded host the driver's setpoints go out late (measured: p99 3-14 ms at load ~4 on
2 cores, default scheduling), and a setpoint that arrives after its period has ended leaves the
legs without feed-forward (PROTOCOL.md): the platform stalls and the head accelerometer shows a
spike.  Under SCHED_FIFO the same runs had p99 lateness below 0.5 ms (benchmarks/RESULTS.md,
"execution notes").  The driver sleeps between setpoints and the virtual platform between
physics steps, so neither holds a core.

:func:`realtime_priority` sets the calling thread to SCHED_FIFO for the duration of a ``with``
block; threads it starts and processes it spawns in that time inherit the policy (Linux).  Where
the policy is not permitted (no CAP_SYS_NICE, not Linux) the run goes on with default scheduling
and the refusal is reported.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass

PRIORITY = 10     # SCHED_FIFO priority (1-99): above every normal process, below kernel threads


@dataclass
class RealtimeState:
    requested: bool
    granted: bool = False
    reason: str = ""

    def summary(self) -> dict:
        """``run_summary.json`` keys: realtime_priority (granted or not) and why not."""
        return {"realtime_priority": self.granted,
                "realtime_priority_note": self.reason if self.requested else "not requested"}


@contextmanager
def realtime_priority(enabled: bool, priority: int = PRIORITY):
    """SCHED_FIFO at ``priority`` for the calling thread inside the block (when ``enabled``);
    yields a :class:`RealtimeState` saying whether it was granted; the previous policy is restored."""
    state = RealtimeState(enabled)
    if not enabled:
        yield state
        return
    if not hasattr(os, "sched_setscheduler"):
        state.reason = "real-time scheduling is not available on this system"
        yield state
        return
    old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        state.granted, state.reason = True, f"SCHED_FIFO priority {priority}"
    except OSError as exc:        # EPERM without CAP_SYS_NICE / RLIMIT_RTPRIO
        state.reason = f"SCHED_FIFO refused ({exc.strerror}): default scheduling"
    try:
        yield state
    finally:
        if state.granted:
            os.sched_setscheduler(0, old_policy, old_param)
