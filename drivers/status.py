"""The live status line of ``tiltmpc run`` on a terminal, e.g.::

    running  t 12.3/42.0 s  tilt +4.1 deg  stroke margin 31.2 mm  error rms 12.4 mg  late 0

state = the controller's (telemetry); t = trajectory time of the setpoint just sent / its
duration; tilt = commanded tilt at that time [deg]; stroke margin = the smallest distance of any
measured leg length to its stroke end [mm]; error = RMS of (measured head specific force along
the cue axis - reference) over the trajectory so far [mg], the measurement placed on the
trajectory's clock by its host receive time; late = setpoints sent more than ``LATE`` after their
deadline.  Rewritten in place (carriage return) at most ``HZ`` times a second; silent when
disabled (``--quiet``, or stdout not a terminal).  Updates are cheap: they run in the 20 Hz loop.
"""
from __future__ import annotations

import math
import sys

import numpy as np
from numpy.typing import ArrayLike

from . import protocol as p
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry

HZ = 5.0
LATE = 0.005        # [s] a setpoint this late after its deadline counts as late
MG = 9.80665e-3     # [m/s^2] per mg


class StatusLine:
    def __init__(self, t: ArrayLike, a_ref: ArrayLike, axis: str, geometry: PlatformGeometry, duration: float, tilt_at, stream=None,
                 enabled: bool | None = None):
        self.stream = stream or sys.stdout
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.t, self.a, self.col = np.asarray(t, float), np.asarray(a_ref, float), 1 if axis == "roll" else 0
        self.lo, self.hi, self.duration, self.tilt_at = geometry.leg_min, geometry.leg_max, duration, tilt_at
        self.late = 0
        self.err2, self.n_err = 0.0, 0
        self.traj_t0 = None       # [s, host clock] trajectory time 0
        self._last_print = -math.inf
        self._shown = False

    def update(self, phase: str, k: int, now: float, lateness: float, link) -> None:
        """Called after each setpoint is sent (``k`` its index in ``phase``; ``now`` host clock)."""
        if lateness > LATE:
            self.late += 1
        if phase == "trajectory" and k == 0:
            self.traj_t0 = now
        m = link.latest
        if m is not None and self.traj_t0 is not None and phase == "trajectory":
            tt = link.latest_rx - self.traj_t0 + self.t[0]
            if self.t[0] <= tt <= self.t[-1]:
                self.err2 += (m.accel[self.col] - float(np.interp(tt, self.t, self.a))) ** 2
                self.n_err += 1
        if self.enabled and now - self._last_print >= 1.0 / HZ:
            self._last_print = now
            self._write(self.line(phase, now, m))

    def line(self, phase: str, now: float, m) -> str:
        state = p.STATES[m.state] if m is not None and m.state < len(p.STATES) else "?"
        t_traj = now - self.traj_t0 if self.traj_t0 is not None and phase == "trajectory" else 0.0
        margin = "-" if m is None else f"{1e3 * min(min(m.positions) - self.lo, self.hi - max(m.positions)):.1f}"
        err = f"{math.sqrt(self.err2 / self.n_err) / MG:.1f}" if self.n_err else "-"
        tilt = math.degrees(self.tilt_at(t_traj + self.t[0])) if phase == "trajectory" else 0.0
        return (f"{state:8s} {phase:11s} t {t_traj:5.1f}/{self.duration:.1f} s  tilt {tilt:+5.1f} deg  "
                f"stroke margin {margin} mm  error rms {err} mg  late {self.late}")

    def _write(self, text: str) -> None:
        self.stream.write("\r" + text.ljust(100)[:100])
        self.stream.flush()
        self._shown = True

    def close(self) -> None:
        """End the line (so later output starts on a fresh one)."""
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()
