"""Host driver: streams setpoints on absolute monotonic deadlines, reads telemetry
concurrently, keeps a host-side watchdog, and always tries to bring the platform home.

A run (``drive``) is: wait for telemetry -> HOME -> READY -> ENABLE -> jerk-limited soft
start to the first pose -> the trajectory's setpoints -> jerk-limited return home ->
DISABLE.  Every setpoint of the plan is checked against the stroke and speed limit before
the platform moves, and again right before it is encoded; an out-of-stroke setpoint is
never sent.  On Ctrl-C / SIGTERM (``stop`` event), a controller fault, telemetry older
than ``telemetry_timeout``, or any error, the driver stops streaming the trajectory and
returns home (from the last commanded pose if the controller is still RUNNING, by
CLEAR_FAULT + HOME after a fault).  If the port vanishes it says so and the result has
``exit_code`` 3.  The log format is in PROTOCOL.md ("Run log").
"""
from __future__ import annotations

import gc
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from pathlib import Path

from tiltmpc.errors import TiltMpcError, WorkspaceError
from tiltmpc.model.geometry import PlatformGeometry, check_leg_speed, check_stroke
from tiltmpc.platform.setpoints import Setpoints, check_setpoints

from . import protocol as p
from . import receiver as rx
from .clock import RealClock
from .homing import Outcome, go_home, plan_move
from .link import RunLog, _Link
from .transport import TransportError

EXIT_OK, EXIT_ABORTED, EXIT_FAULT, EXIT_LINK_LOST = 0, 1, 2, 3


@dataclass(frozen=True)
class DriverConfig:
    telemetry_timeout: float = 0.25   # [s] host watchdog on telemetry age
    valid_periods: float = 2.5        # setpoint validity in periods (controller watchdog)
    move_speed: float = 0.04          # [m/s] soft start / return home leg speed cap
    move_accel: float = 0.2           # [m/s^2]
    move_jerk: float = 1.0            # [m/s^3]
    home_timeout: float = 15.0        # [s] to reach READY
    connect_timeout: float = 2.0      # [s] to hear the first telemetry


@dataclass(frozen=True)
class DriveResult:
    exit_code: int
    reason: str                       # "completed", "interrupted", "fault: ...", "link lost: ..."
    log_path: str
    traj_start_host: float | None     # [s, host monotonic] when setpoint 0 of the trajectory was sent
    sent: int                         # setpoints sent
    lateness_s: np.ndarray            # send time - deadline of each setpoint [s]
    telemetry: int                    # telemetry frames accepted
    counters: dict = field(default_factory=dict)
    wall_time_s: float = 0.0
    cpu_time_s: float = 0.0
    final_state: str | None = None    # controller state at the end, from telemetry (None: unknown)
    home_distance_m: float | None = None   # its largest leg distance from home then [m]
    outcome: str = ""                 # what happened at the end, e.g. "at home: ..." / "not home: ..."
    recovery: tuple = ()              # recovery steps the end of the run needed (a fault cleared, ...)


def _checked(targets: ArrayLike, velocities: ArrayLike, rate_hz: float, geometry: PlatformGeometry, what: str) -> None:
    t = np.arange(len(targets)) / rate_hz
    try:
        check_setpoints(Setpoints(t, np.asarray(targets), np.asarray(velocities), rate_hz, geometry.name), geometry)
    except WorkspaceError as exc:
        raise WorkspaceError(f"{what}: {exc}; nothing was sent", leg=exc.leg, value=exc.value,
                             lower=exc.lower, upper=exc.upper, time=exc.time) from None


class _Streamer:
    """Sends setpoints on absolute deadlines t0 + k T, checking each one before encoding."""

    def __init__(self, link: _Link, geometry: PlatformGeometry, rate_hz: float, cfg: DriverConfig, log: RunLog,
                 stop: threading.Event):
        self.link, self.g, self.T, self.cfg, self.log, self.stop = link, geometry, 1.0 / rate_hz, cfg, log, stop
        self.clock = link.clock
        self.on_send = None           # f(phase, k in phase, now, lateness [s], link) after each send
        self._k_phase = 0
        self._phase = None            # of the last setpoint sent
        self.lateness: list[float] = []
        self.sent = 0
        self.last_target = None
        self.last_velocity = None     # [m/s] of the last setpoint sent (a return home starts from it)
        self.last_accel = None        # [m/s^2] its change from the one before, per period (from rest: v / T)
        self.t0 = None

    def _safe(self, target: ArrayLike, vel) -> None:
        check_stroke(target, self.g, name="target", where=lambda k: "setpoint ", hint="; not sent")
        check_leg_speed(vel, self.g.max_leg_speed, where=lambda k: "setpoint ", hint="; not sent")

    def stream(self, targets: ArrayLike, velocities: ArrayLike, phase: str, abortable: bool = True, guard=None) -> str | None:
        """Send a block; returns None when done, else the reason it stopped early.  A block that is
        not ``abortable`` (the return home) stops only when ``guard(now)`` gives a reason."""
        if self.t0 is None:
            self.t0 = self.clock.now()
        for tg, v in zip(targets, velocities):
            deadline = self._sleep_to_deadline()
            now = self.clock.now()
            why = self._why_stop(now) if abortable else guard(now) if guard else None
            if why:
                return why
            self._send(tg, v, deadline, now, phase)
        return None

    def stream_live(self, source: str, phase: str = "trajectory") -> str | None:
        """Like :meth:`stream`, but setpoint i is computed at its deadline by ``source.tick(i, late_s)``
        -> (target, velocity, log fields); a :class:`TiltMpcError` from it stops the block (its text
        is the reason).  The lateness logged is the send time's, computation included.

        A source with ``pace(deadline, clock, sleep_until)`` (live input, drivers.pacing) decides
        when its tick starts and may move the grid: it returns the tick's deadline, and every later
        one follows it."""
        if self.t0 is None:
            self.t0 = self.clock.now()
        pace = getattr(source, "pace", None)
        for i in range(source.n):
            if pace is None:
                deadline = self._sleep_to_deadline()
            else:
                deadline = pace(self.t0 + self.sent * self.T, self.clock, self._sleep_until)
                self.t0 = deadline - self.sent * self.T
            why = self._why_stop(self.clock.now())
            if why:
                return why
            if getattr(source, "finished", False):      # a live input ended: a clean end, then home
                return None
            try:
                tg, v, fields = source.tick(i, self.clock.now() - deadline)
            except TiltMpcError as exc:
                return f"live source: {exc}"
            written = self._send(tg, v, deadline, self.clock.now(), phase, fields)
            if hasattr(source, "sent"):
                source.sent(i, written)
        return None

    def _sleep_to_deadline(self) -> float:
        return self._sleep_until(self.t0 + self.sent * self.T)

    def _sleep_until(self, deadline: float) -> float:
        while True:                                   # sleep to the absolute deadline
            rest = deadline - self.clock.now()
            if rest <= 0:
                return deadline
            if self.clock.threaded:                   # coarse sleep, then a short spin (real time)
                time.sleep(rest - 0.0015 if rest > 0.002 else 0.0)
            else:
                self.clock.sleep(rest)

    def _send(self, tg, v, deadline: float, now: float, phase: str, fields=None) -> float:
        """Check, send and log one setpoint; returns the host time its frame was written [s]."""
        k = self.sent
        self._safe(tg, v)
        seq = self.link.send(p.Setpoint(velocities=tuple(v), targets=tuple(tg), period=self.T,
                                        valid=self.cfg.valid_periods * self.T))
        written = self.clock.now()
        self.lateness.append(now - deadline)
        self.sent += 1
        v_before = self.last_velocity if self.last_velocity is not None else np.zeros(6)
        self.last_target = np.asarray(tg, float)
        self.last_velocity = np.asarray(v, float)
        self.last_accel = (self.last_velocity - v_before) / self.T
        self.log.write("setpoint", seq=seq, k=k, phase=phase, deadline=round(deadline - self.log.t0, 6),
                       late_us=round((now - deadline) * 1e6, 1), L=[round(x, 6) for x in tg],
                       v=[round(x, 6) for x in v], **(fields or {}))
        # a phase starts where the one before ends (the return home's hold periods are a block of their own)
        first, self._phase = phase != self._phase, phase
        if first:
            self.log.write("event", text=f"{phase} starts", seq=seq, host=round(now - self.log.t0, 6))
        self._k_phase = 0 if first else self._k_phase + 1
        if self.on_send is not None:
            self.on_send(phase, self._k_phase, now, now - deadline, self.link)
        return written

    def _why_stop(self, now: float) -> str | None:
        link = self.link
        if link.lost:
            return f"link lost: {link.lost}"
        if self.stop.is_set():
            return "interrupted"
        if now - link.latest_rx > self.cfg.telemetry_timeout:
            return f"telemetry lost: last frame {1000 * (now - link.latest_rx):.0f} ms ago"
        if link.refused:        # streaming on, the controller ran out its last line and faulted 125 mm out
            return refusal_reason(link.refused)
        st = link.latest.state
        if st != p.RUNNING:
            why = f"fault: controller in {p.STATES[st]} (fault bits 0x{link.latest.faults:02X} " \
                  f"{[n for i, n in enumerate(p.FAULT_NAMES) if link.latest.faults >> i & 1]})"
            return why + self._watchdog_hint()
        return None

    def _watchdog_hint(self) -> str:
        """Why a watchdog fault came, where the host's own sends say: the longest gap between the
        last setpoints against their validity (a loaded host: a quieter machine, ``--realtime``)."""
        if not self.link.latest.faults & p.F_WATCHDOG or len(self.lateness) < 2:
            return ""
        late = max(self.lateness[-20:])
        valid = self.cfg.valid_periods * self.T
        if late < valid / 2:
            return ""
        return (f"; the host sent setpoints up to {late * 1e3:.0f} ms late (validity {valid * 1e3:.0f} ms): a "
                "loaded machine? run on a quieter one, or with --realtime")


def drive(transport, setpoints: Setpoints | None, geometry: PlatformGeometry, log_path: str | Path,
          cfg: DriverConfig = DriverConfig(), stop: threading.Event | None = None, meta: dict | None = None,
          live=None, clock=None, on_send=None) -> DriveResult:
    """Run ``setpoints`` on the controller behind ``transport``; always returns a result and a log.

    ``live`` (instead of ``setpoints``, e.g. drivers.live_mpc.LiveMpc) computes the trajectory
    online: it has ``rate_hz``, ``n`` (setpoints), ``first_target`` (6,) [m] and
    ``tick(i, late_s) -> (target, velocity, log fields)``, called at each deadline.
    ``clock`` (drivers.clock; default the real one) is the time base of the whole run;
    ``on_send(phase, k, now, lateness, link)`` is called after each setpoint (drivers.status).
    """
    clock = clock or RealClock()
    stop = stop or threading.Event()
    rate = setpoints.rate_hz if live is None else float(live.rate_hz)
    log = RunLog(log_path, {"platform": geometry.name, "rate_hz": rate,
                            "n_setpoints": len(setpoints) if live is None else int(live.n), "live": live is not None,
                            "leg_min": geometry.leg_min, "leg_max": geometry.leg_max, **(meta or {})}, clock)
    wall0, cpu0 = clock.now(), clock.cpu()
    # a full garbage collection of a large process (casadi, pinocchio loaded) takes ~0.1 s, as long
    # as the setpoint validity: collect now and freeze the survivors so none runs while streaming
    gc.collect()
    gc.freeze()
    link = _Link(transport, log, clock)
    streamer = _Streamer(link, geometry, rate, cfg, log, stop)
    streamer.on_send = on_send
    code, reason, traj_start = _run(link, streamer, setpoints, live, geometry, cfg, stop, log, rate)
    code, reason, end = _return_home(link, streamer, geometry, cfg, log, rate, code, reason)
    link.close()
    gc.unfreeze()
    counters = {**{f"telemetry_{k}": v for k, v in rx.counters(link.dec).items()}, "naks": link.naks,
                "controller_rx_rejected": link.latest.rx_rejected if link.latest else None,
                "controller_rx_replayed": link.latest.rx_replayed if link.latest else None,
                "controller_rx_nonce": link.latest.rx_nonce if link.latest else None}
    lat = np.array(streamer.lateness)
    res = DriveResult(code, reason, str(log.path), traj_start, streamer.sent, lat, link.n_telemetry, counters,
                      clock.now() - wall0, clock.cpu() - cpu0, end.state, end.home_distance_m, end.text,
                      end.actions)
    log.write("summary", exit_code=code, reason=reason, sent=res.sent, telemetry=res.telemetry,
              traj_start=None if traj_start is None else round(traj_start - log.t0, 6), counters=counters,
              lateness_p99_ms=float(np.percentile(lat, 99) * 1e3) if lat.size else None,
              wall_time_s=res.wall_time_s, cpu_time_s=res.cpu_time_s, controller_final_state=end.state,
              final_home_distance_mm=None if end.home_distance_m is None else round(end.home_distance_m * 1e3, 3),
              outcome=end.text, recovery=list(end.actions))
    log.close()
    return res


def _run(link, streamer, setpoints, live, geometry: PlatformGeometry, cfg, stop, log, rate) -> tuple[int, str, float | None]:
    """(exit code, reason, host time the trajectory started) of the session up to the end of the
    trajectory: checks, session, homing, ENABLE, soft start, trajectory.  Never raises for a
    transport, tiltmpc or unexpected error: each ends the run with its code (the caller then
    takes the platform home)."""
    code, reason, traj_start = EXIT_OK, "completed", None
    try:
        if live is None:
            _checked(setpoints.lengths, setpoints.velocities, rate, geometry, "trajectory setpoints")
            first = setpoints.lengths[0] - setpoints.velocities[0] / rate
        else:
            first = np.asarray(live.first_target, float)
        _checked(first[None, :], np.zeros((1, 6)), rate, geometry, "first pose")
        _ready_at_home(link, geometry, cfg, stop, log)
        # plan the soft start while READY holds the legs still: after ENABLE the first setpoint must
        # reach the controller within its 150 ms watchdog, and planning can take a loaded host longer
        tg, v = plan_move(np.array(link.latest.positions), first, rate, geometry, cfg)
        link.send(p.Command(p.CMD_ENABLE))
        if not link.wait(lambda m: m.state == p.RUNNING, 1.0, heartbeat=None):
            raise TiltMpcError("controller did not enter RUNNING after ENABLE")
        why = streamer.stream(tg, v, "soft_start")
        if why is None:
            traj_start = streamer.t0 + streamer.sent * streamer.T
            why = streamer.stream(setpoints.lengths, setpoints.velocities, "trajectory") if live is None \
                else streamer.stream_live(live, "trajectory")
        if why is not None:
            code, reason = _code(why), why
            log.write("event", text=f"abort: {why}")
    except TransportError as exc:
        code, reason = EXIT_LINK_LOST, f"link lost: {exc}"
        log.write("event", text=reason)
    except (TiltMpcError, KeyboardInterrupt) as exc:
        code, reason = EXIT_ABORTED, f"error: {exc}" if not isinstance(exc, KeyboardInterrupt) else "interrupted"
        log.write("event", text=reason)
    except Exception as exc:                            # any bug: still go home; the error is the reason
        code, reason = EXIT_ABORTED, f"error: {type(exc).__name__}: {exc}"
        log.write("event", text=reason)
    return code, reason, traj_start


def _ready_at_home(link, geometry: PlatformGeometry, cfg: DriverConfig, stop, log) -> None:
    """Open the session and bring the controller to READY with the legs at home (HOME if needed);
    a controller in FAULT or ESTOP is left to be cleared at the platform."""
    home = np.full(6, geometry.home_length)
    link.open_session(cfg.connect_timeout, stop=stop)
    st = link.latest.state
    log.write("event", text=f"controller in {p.STATES[st]}")
    if st in (p.FAULT, p.ESTOP):
        raise TiltMpcError(f"controller is in {p.STATES[st]} (fault bits 0x{link.latest.faults:02X}); "
                           "clear it at the platform first")
    if st != p.READY or np.max(np.abs(np.array(link.latest.positions) - home)) > 1e-3:
        link.wait(lambda m: m.state in (p.IDLE, p.READY), cfg.connect_timeout, stop=stop)
        link.send(p.Command(p.CMD_HOME))
        _wait_homed(link, home, cfg, stop, log)


RESEND_HOME_S = 1.0   # [s] a controller still IDLE this long after HOME is asked again


def _homed_elsewhere(m, home: np.ndarray) -> bool:
    """READY with all six legs at one length that is not the platform file's home length: after
    HOMING, the controller homes to another platform's home (the wrong platform file)."""
    L = np.array(m.positions)
    return m.state == p.READY and np.ptp(L) <= 1e-3 and abs(float(np.mean(L)) - home[0]) > 1e-3


def _wait_homed(link, home: np.ndarray, cfg: DriverConfig, stop, log) -> None:
    """Wait for READY *at home* (a frame already in flight when HOME left may still say READY).
    A host starved past the heartbeat timeout lets the controller's link timer drop HOMING back to
    IDLE (PROTOCOL.md): HOME is then sent again, at most once per RESEND_HOME_S, until the timeout."""
    at_home = lambda m: m.state == p.READY and np.max(np.abs(np.array(m.positions) - home)) <= 1e-3
    seen = {"homing": False}

    def done(m):             # at home, or homed somewhere else (checked below)
        seen["homing"] = seen["homing"] or m.state == p.HOMING
        return at_home(m) or (seen["homing"] and _homed_elsewhere(m, home))

    end = link.clock.now() + cfg.home_timeout
    while not link.wait(done, min(RESEND_HOME_S, max(end - link.clock.now(), 0.0)), stop=stop) \
            or not at_home(link.latest):
        if seen["homing"] and _homed_elsewhere(link.latest, home):
            L = float(np.mean(link.latest.positions))
            link.home_mismatch = (f"the controller homed its legs to {L:.4f} m, the platform file's home leg "
                                  f"length is {home[0]:.4f} m: the platform file does not describe this "
                                  "controller's platform (the problem's `platform`, or the one the controller "
                                  "was started with)")
            raise TiltMpcError(link.home_mismatch)
        if link.clock.now() >= end or link.lost:
            raise TiltMpcError(f"controller did not reach READY within {cfg.home_timeout} s "
                               f"(state {p.STATES[link.latest.state]})")
        if link.latest.state == p.IDLE:
            log.write("event", text="controller back in IDLE while homing (link timer): HOME sent again")
            link.send(p.Command(p.CMD_HOME))


def _return_home(link, streamer, geometry: PlatformGeometry, cfg, log, rate, code: int, reason: str):
    """(exit code, reason, Outcome) after taking the platform home: a lost link, or a platform
    that moved and did not end at home cleanly, is said in the reason."""
    try:
        end = go_home(link, streamer, geometry, cfg, log, rate, link.moved)
    except (TiltMpcError, KeyboardInterrupt) as exc:
        end = Outcome(None, None, False, f"not home: return home failed: {exc}")
    log.write("event", text=end.text)
    if end.home and link.moved:
        log.write("event", text="returned home")
    if link.lost and code != EXIT_LINK_LOST:
        code, reason = EXIT_LINK_LOST, f"link lost: {link.lost}"
    if link.refused and code == EXIT_OK:      # heard only after the trajectory's last setpoint
        code, reason = EXIT_ABORTED, refusal_reason(link.refused)
    if link.moved and (code or not end.home or end.actions):   # say where the platform really is
        code, reason = EXIT_ABORTED if code == EXIT_OK and not end.home else code, f"{reason}; {end.text}"
    return code, reason, end


def refusal_reason(refused: str) -> str:
    """Why a refused setpoint stops the run: outside the controller's stroke or speed, the platform
    file is not the controller's; a bad value (period or validity outside (0, 1] s), the host's timing."""
    if refused.endswith("(bad_value)"):
        return (f"{refused}: its period or validity is outside the controller's (0, 1] s (a setpoint rate under "
                "2.5 Hz?)")
    return (f"{refused}: the host's platform file and the controller's calibration disagree (its stroke or leg "
            "speed): check that both describe this platform")


def _code(why: str) -> int:
    return EXIT_LINK_LOST if why.startswith("link lost") else EXIT_FAULT if why.startswith("fault") else EXIT_ABORTED
