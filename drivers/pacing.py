"""When a live tick starts, with live input (``tiltmpc run --input``): on the packets, not only on
the clock.

Without live input the driver starts tick i at its deadline ``D_i = t0 + i T`` (T the controller
period).  A 20 Hz grid that keeps its own deadlines meets a 100 Hz packet stream at whatever phase
the run started, so the newest packet is on average half an input period old when the tick starts
(and up to one period).  :class:`InputPacer` starts the tick on the packet instead:

* **lock**: while the platform is at rest (the run waits for its first packet), the first fresh
  packet arriving in the half period before a deadline starts that tick at once, and the grid is
  moved to it (``D_i := rx``: the hold at home before it is shortened by at most T / 2).  Every
  later deadline then falls where that session's packets arrive;
* **on the packet**: a tick starts, never before ``D_i``, as soon as the packet carrying its
  time is in: a fresh packet with sender time ``>= D_i - offset - eps`` (``offset`` = host - sender
  clock of the least-delayed packet, ``eps`` = half the input's own period, so the OutSim time's
  millisecond rounding or a packet less delayed than the one the grid locked on still counts);
* **fallback to the grid**: a packet that has not arrived by ``D_i + wait_s`` does not hold the
  tick longer: it starts then with what it has (its lateness is logged, and the live MPC's miss
  budget counts from ``D_i``).  A stale or waiting input starts the tick at ``D_i`` without
  waiting, so the stale washout and the miss rules (a late result is a miss, misses in a row
  abort and return home) run on the deadline grid exactly as without the pacer.

The grid is locked once per sender session and only at rest: moving it while the platform moves
would shift the commanded motion against its own setpoints.  A sender whose clock drifts against
the host's makes its packets arrive progressively off the locked grid; a locked tick then waits
for its packet (up to ``wait_s``) or takes the one before, so drift costs at most one input period
of age, never a skipped or doubled tick.
"""
from __future__ import annotations

import math

import numpy as np

#: how a tick started: locked on a packet, on its packet, waited out, on the grid (stale, waiting,
#: not yet locked)
STARTS = ("lock", "packet", "waited_out", "grid")


class InputPacer:
    """Tick starts of a live run fed by ``feed`` (a :class:`drivers.live_input.LiveInputFeed`)."""

    def __init__(self, feed, period_s: float, wait_s: float):
        self.feed, self.T, self.wait_s = feed, float(period_s), float(wait_s)
        self._session = None          # sender session the grid is locked on
        self.counts = {k: 0 for k in STARTS}
        self.wait_ms: list[float] = []   # per tick: start - deadline [ms] (>= 0; a lock: 0)

    def start(self, deadline: float, clock, sleep_until, at_rest: bool) -> float:
        """Block until the tick's start; returns its deadline [s, host] (moved by a lock).

        ``clock`` is the driver's (``now``, ``sleep``, ``threaded``), ``sleep_until(t)`` its
        absolute sleep, ``at_rest`` whether the platform is at rest (a lock may move the grid)."""
        snap = self.feed.snapshot()
        if at_rest and self._session != snap["session"]:
            moved = self._lock(deadline, clock, snap)
            if moved is not None:
                self.counts["lock"] += 1
                self.wait_ms.append(0.0)
                return moved
        sleep_until(deadline)
        how = self._on_packet(deadline, clock)
        self.counts[how] += 1
        self.wait_ms.append(max(clock.now() - deadline, 0.0) * 1e3)
        return deadline

    def _lock(self, deadline: float, clock, snap) -> float | None:
        """The arrival of a fresh packet in [D - T/2, D] (waiting for one until D), the grid's new
        deadline; None when none came (the tick then starts on the grid)."""
        lo = deadline - self.T / 2
        if snap["t"] is not None and snap["rx"] >= lo:     # one already arrived in the window
            self._session = snap["session"]
            return snap["rx"]
        seen = snap["rx"]

        def arrived():
            s = self.feed.snapshot()
            return s if s["t"] is not None and s["rx"] > seen and s["rx"] >= lo else None

        got = self._wait(clock, deadline, arrived)
        if got is None:
            return None
        self._session = got["session"]
        return got["rx"]

    def _on_packet(self, deadline: float, clock) -> str:
        """Wait (from D, up to D + wait_s) for the packet carrying the tick's time."""
        snap = self.feed.snapshot()
        now = clock.now()
        if snap["t"] is None or now - snap["rx"] > self.feed.cfg.stale_s:
            return "grid"                      # waiting or stale: the grid (washout) as before
        eps = 0.5 * min(snap["period"] if math.isfinite(snap["period"]) else self.T, self.T)

        def carried():
            s = self.feed.snapshot()
            return s if s["t"] is not None and s["t"] >= deadline - s["offset"] - eps else None

        return "packet" if self._wait(clock, deadline + self.wait_s, carried) is not None else "waited_out"

    def _wait(self, clock, until: float, ready):
        """ready()'s value once it is not None, or None at ``until`` [s, host]: woken by the
        feed's packets on the real clock, stepping a simulated one."""
        while True:
            got = ready()
            if got is not None:
                return got
            now = clock.now()
            if now >= until:
                return None
            if clock.threaded:
                with self.feed.news:
                    if ready() is None:
                        self.feed.news.wait(until - now)
            else:
                clock.sleep(min(until - now, getattr(clock, "step", until - now)))

    def stats(self) -> dict:
        """run_summary.json keys: tick starts by kind, and the wait after the deadline [ms]."""
        w = np.array(self.wait_ms, float)
        return {**{f"input_ticks_{k}": n for k, n in self.counts.items()},
                "input_tick_wait_ms_p50": float(np.percentile(w, 50)) if w.size else None,
                "input_tick_wait_ms_p99": float(np.percentile(w, 99)) if w.size else None,
                "input_tick_wait_ms_max": float(w.max()) if w.size else None, "input_tick_wait_s": self.wait_s}
