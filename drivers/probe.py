"""Measure a controller's watchdog over a port: how long after the host's last setpoint the
controller faults and its actuators are at rest.

One trial: HOME -> READY -> ENABLE -> ``ramp`` setpoints accelerating every leg to ``speed``
(20 Hz, validity ``valid`` s, capped by the controller at 150 ms) -> the host falls silent.
From the host's send instant of the last setpoint it measures, on the controller's own
timestamps mapped to host time by the least-delayed telemetry frame (as the run's measured cue
does), the first telemetry in FAULT with the watchdog bit (``fault_s``) and the first with every
leg velocity zero (``stop_s``); then CLEAR_FAULT.  Telemetry comes every 10 ms, so both carry up
to 10 ms of sampling; that is part of what a host can know.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from pathlib import Path

from tiltmpc.errors import TiltMpcError

from . import protocol as p
from .clock import RealClock
from .link import RunLog, _Link
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry


@dataclass(frozen=True)
class WatchdogTrial:
    valid_s: float         # validity the host asked for [s]
    period_s: float        # period of the last setpoint [s]
    speed: float           # leg speed when the host fell silent [m/s]
    fault_s: float         # host send of the last setpoint -> first FAULT(watchdog) telemetry [s]
    stop_s: float          # ... -> first telemetry with every leg at rest [s]


def _await(link: _Link, pred, timeout: float, what: str, since: float | None = None, heartbeat=0.1):
    if not link.wait(pred, timeout, heartbeat=heartbeat, since=since):
        st = p.STATES[link.latest.state] if link.latest else "unknown"
        raise TiltMpcError(f"watchdog probe: {what} within {timeout} s (controller in {st})")


def _first_after(records, t_from, pred):
    return next((r for r in records if r[0] > t_from and pred(r[1])), None)


class _Recorder:
    """(host rx, controller stamp [s], telemetry) of every telemetry frame, and the offset."""

    def __init__(self, link: _Link):
        self.rows: list = []
        self.offset = np.inf
        link.on_telemetry = self.add

    def add(self, rx: float, ts_us: int, m) -> None:
        ts = ts_us * 1e-6
        self.offset = min(self.offset, rx - ts)
        self.rows.append((ts, m))


def _trial(link: _Link, rec: _Recorder, clock, home: ArrayLike, k: int, valid: float, speed: float, T: float, ramp: int,
           last_period) -> WatchdogTrial | None:
    """One trial (module docstring); None if the host was late (spoiled)."""
    if link.latest.state == p.FAULT:
        link.send(p.Command(p.CMD_CLEAR_FAULT))
        _await(link, lambda m: m.state == p.READY, 1.0, "not READY after CLEAR_FAULT", clock.now())
    at_home = lambda m: m.state == p.READY and np.max(np.abs(np.array(m.positions) - home)) < 1e-3
    _await(link, lambda m: m.state in (p.IDLE, p.READY), 2.0, "not IDLE or READY")
    if not at_home(link.latest):
        link.send(p.Command(p.CMD_HOME))
        _await(link, at_home, 10.0, "not home", clock.now())
    link.send(p.Command(p.CMD_ENABLE))
    _await(link, lambda m: m.state in (p.RUNNING, p.FAULT), 1.0, "not RUNNING after ENABLE", clock.now(), None)
    if link.latest.state == p.FAULT:        # the host was late for the first setpoint
        return None
    sign = 1.0 if k % 2 == 0 else -1.0
    L, t_next = home.copy(), clock.now()
    for i in range(1, ramp + 1):
        v = np.full(6, sign * speed * i / ramp)
        P = T if i < ramp or last_period is None else last_period
        L = L + v * P
        clock.sleep(t_next - clock.now())
        link.send(p.Setpoint(velocities=tuple(v), targets=tuple(L), period=P, valid=valid))
        t_last, t_next = clock.now(), t_next + T
    _await(link, lambda m: m.state == p.FAULT and np.all(np.array(m.velocities) == 0.0), 1.0,
           "no watchdog stop", t_last, None)
    clock.sleep(0.03)               # let the recorder take the frame the wait saw
    t_last_c = t_last - rec.offset          # on the controller's clock
    fault = _first_after(rec.rows, t_last_c, lambda m: m.state == p.FAULT and m.faults & p.F_WATCHDOG)
    stop = _first_after(rec.rows, t_last_c, lambda m: np.all(np.array(m.velocities) == 0.0))
    if fault is None or stop is None:       # the controller faulted before the last setpoint: host late
        raise TiltMpcError("watchdog probe: no FAULT/stop after the last setpoint (the host was late: an "
                           "earlier setpoint, or ENABLE's 150 ms, expired first)")
    # an earlier setpoint expired first (>= half a period earlier); the 20 ms margin covers the
    # few ms of the host<->controller time mapping
    if fault[0] - t_last_c < min(valid, 0.15) - 0.02:
        return None
    return WatchdogTrial(valid, P, speed, fault[0] - t_last_c, stop[0] - t_last_c)


def watchdog_trials(transport, geometry: PlatformGeometry, n: int, valid: float = 0.125, speed: float = 0.1, rate: float = 20.0,
                    ramp: int = 4, last_period: float | None = None, log_path: str | Path = "/dev/null"):
    """``n`` trials on the controller behind ``transport``; see the module docstring.  The last
    setpoint covers ``last_period`` [s] (default one period): a period as long as the validity
    keeps the legs moving at ``speed`` when the watchdog trips (the worst case for the stop).

    Returns (trials, spoiled): a trial is *spoiled* (not a measurement of this watchdog) when the
    host itself was late - the controller faulted before the last setpoint's validity could run
    out (an earlier one expired, or none came within 150 ms of ENABLE); those are counted."""
    if not (0 < speed <= geometry.max_leg_speed and n >= 1):
        raise TiltMpcError(f"watchdog probe: speed {speed} m/s must be in (0, {geometry.max_leg_speed}] m/s, n >= 1")
    clock = RealClock()
    log = RunLog(log_path, {"probe": "watchdog"}, clock)
    link = _Link(transport, log, clock)
    rec = _Recorder(link)
    home = np.full(6, geometry.home_length)
    T = 1.0 / rate
    out, spoiled, why = [], 0, ""
    try:
        link.open_session(2.0)
        k = 0
        while len(out) < n:
            if spoiled > n:
                raise TiltMpcError(f"watchdog probe: {spoiled} trials spoiled by a late host or a controller "
                                   f"fault (last: {why})")
            k += 1
            try:
                trial = _trial(link, rec, clock, home, k, valid, speed, T, ramp, last_period)
            except TiltMpcError as exc:           # e.g. homing faulted because the host stalled
                trial, why = None, str(exc)
                log.write("event", text=f"trial {k} spoiled: {exc}")
            if trial is None:
                spoiled += 1
            else:
                out.append(trial)
        link.send(p.Command(p.CMD_CLEAR_FAULT))
        link.wait(lambda m: m.state == p.READY, 1.0)
        link.send(p.Command(p.CMD_HOME))
        link.wait(lambda m: m.state == p.READY and np.max(np.abs(np.array(m.positions) - home)) < 1e-3, 5.0)
    finally:
        link.close()
        link.log.close()
    return out, spoiled
