"""The end of every run: bring the platform home, reading the controller's state, and say
what actually happened.

``go_home`` first finishes a run that is still RUNNING with a jerk-limited return home (from
the last commanded target and velocity); it stops streaming as soon as fresh telemetry shows
the controller left RUNNING or it refuses a setpoint as ``bad_state`` (it faulted, e.g. after a
link blackout or a stall).  Then, on telemetry received after each command only (a value from
before a blackout says nothing about now), it works through PROTOCOL.md §4 until the platform
is READY at home: FAULT -> CLEAR_FAULT, READY/IDLE away from home -> HOME, RUNNING -> DISABLE,
HOMING/PARKING/BOOT -> wait.  ESTOP is never cleared by the host.  The result is the final
state and the largest leg distance from home, from the last telemetry.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import TiltMpcError
from tiltmpc.platform.jerk import move_legs

from . import protocol as p
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry

AT_HOME = 1e-3          # [m] largest leg distance from home that counts as "home"
HOME_MARGIN = 1e-3      # [m] a return home that keeps the legs' acceleration stays this far inside the stroke ..
HOME_OVERSHOOT = 0.02   # [m] .. and overshoots home (or its start) by at most this more than one from zero acceleration
MAX_ATTEMPTS = 3        # per recovery command


@dataclass(frozen=True)
class Outcome:
    state: str | None             # controller state name from the last telemetry (None: never heard)
    home_distance_m: float | None  # max |L_i - L_home| from the last telemetry [m]
    fresh: bool                    # that telemetry came after the last command sent
    text: str                      # one line for the log and the user
    actions: tuple = ()            # recovery steps taken, e.g. ("fault ['watchdog']: clear_fault", ...)

    @property
    def home(self) -> bool:
        return self.fresh and self.state == "ready" and self.home_distance_m is not None \
            and self.home_distance_m <= AT_HOME


def plan_move(start, target: ArrayLike, rate_hz: float, geometry: PlatformGeometry, cfg, start_v=None,
              start_a=None):
    """(targets (n, 6), velocities (n, 6)) of a jerk-limited leg move at the controller rate, from
    the legs' velocity and acceleration (``start_v``, ``start_a``; None: rest)."""
    _, L, _ = move_legs(np.asarray(start, float), np.zeros(6) if start_v is None else start_v,
                        np.asarray(target, float), cfg.move_speed, cfg.move_accel, cfg.move_jerk,
                        rate_hz, geometry=geometry, start_accelerations=start_a)
    if len(L) < 2:
        return np.zeros((0, 6)), np.zeros((0, 6))
    return L[1:], np.diff(L, axis=0) * rate_hz


def home_plan(start, home: ArrayLike, rate: float, geometry: PlatformGeometry, cfg, v_last, a_last):
    """The return home (:func:`_home_plan`); where its braking at the move's soft caps would carry
    a joint past its cone (an abort at speed near a cone-bound tilt: 51.3 deg against 50 measured),
    the same move braked at the platform's own leg acceleration and jerk caps."""
    plan = _home_plan(start, home, rate, geometry, cfg, v_last, a_last)
    if v_last is None or not np.any(v_last) or not _past_cones(plan[0], geometry):
        return plan
    from dataclasses import replace
    hard = replace(cfg, move_accel=max(cfg.move_accel, geometry.max_leg_accel),
                   move_jerk=max(cfg.move_jerk, geometry.max_leg_jerk))
    try:
        return plan_move(start, home, rate, geometry, hard, start_v=v_last)
    except TiltMpcError:
        return plan


def _past_cones(targets, geometry: PlatformGeometry) -> bool:
    """Whether any pose of the leg ``targets`` (n, 6) puts a joint past its cone angle."""
    from tiltmpc.model.geometry import CONE_TOL, forward_kinematics_batch
    L = np.asarray(targets, float)
    if not len(L):
        return False
    n = len(L)
    try:
        Tp, Rp = forward_kinematics_batch(geometry, L, np.broadcast_to(geometry.home_translation, (n, 3)),
                                          np.broadcast_to(np.eye(3), (n, 3, 3)), tol=1e-9)[:2]
    except (TiltMpcError, np.linalg.LinAlgError):     # a pose the solver cannot place is no pose to trust
        return True
    base, top = geometry.cone_angles(Tp, Rp)
    return float(max(base.max(), top.max())) > geometry.max_cone_angle + CONE_TOL


def _home_plan(start, home: ArrayLike, rate: float, geometry: PlatformGeometry, cfg, v_last, a_last):
    """The return home's (targets, velocities): jerk-limited from the legs' last commanded velocity
    ``v_last``, and from their acceleration ``a_last`` (clipped to the move's cap) where that plan
    stays within the leg speed cap and ``HOME_MARGIN`` inside the stroke, is at most two seconds
    longer and overshoots home (or its start) by at most ``HOME_OVERSHOOT`` more than the plan from
    zero acceleration; else that plan, which the stream has always been able to send.  From zero
    acceleration the stream's acceleration dropped in one period (4.07 m/s^3 of leg jerk after an
    abort at 0.21 m/s^2); from the acceleration alone, a plan could pass the leg speed cap
    (0.103 m/s: refused, the platform left away from home).  After a hold (``v_last`` zero: the legs
    were stopped) the move starts from rest."""
    plain = plan_move(start, home, rate, geometry, cfg, start_v=v_last)
    if v_last is None or a_last is None or not np.any(v_last):
        return plain
    a0 = np.clip(a_last, -cfg.move_accel, cfg.move_accel)
    try:       # a setpoint's rate is its period's mean: the end's is half a period on
        cand = plan_move(start, home, rate, geometry, cfg, start_v=v_last + a0 / (2 * rate), start_a=a0)
    except TiltMpcError:
        return plain
    lo, hi = np.minimum(start, home), np.maximum(start, home)
    over = lambda tg: float(np.max(np.maximum(tg - hi, 0) + np.maximum(lo - tg, 0))) if len(tg) else 0.0
    tg = np.asarray(cand[0])
    ok = (len(tg) and np.max(np.abs(cand[1])) <= geometry.max_leg_speed
          and np.all(tg >= geometry.leg_min + HOME_MARGIN) and np.all(tg <= geometry.leg_max - HOME_MARGIN)
          and len(tg) <= len(plain[0]) + 2 * rate and over(tg) <= over(plain[0]) + HOME_OVERSHOOT)
    return cand if ok else plain


def _names(faults: int) -> list[str]:
    return [n for i, n in enumerate(p.FAULT_NAMES) if faults >> i & 1]


def _distance(m, home: ArrayLike) -> float:
    return float(np.max(np.abs(np.asarray(m.positions) - home)))


def _stream_home(link, streamer, geometry: PlatformGeometry, cfg, rate, home: ArrayLike) -> str | None:
    """Return home from RUNNING; the reason it stopped early, else None."""
    t_start, n_replies = link.clock.now(), len(link.replies)

    def guard(now):
        if link.latest_rx > t_start and link.latest.state != p.RUNNING:
            return f"controller left running ({p.STATES[link.latest.state]})"
        if link.refused:             # a refusal heard late (of the trajectory's last setpoint, or of this stream)
            return link.refused
        if any(isinstance(r, p.Nak) and r.type == p.SETPOINT and r.reason == p.NAK_BAD_STATE
               for r in link.replies[n_replies:]):
            return "controller refused a setpoint (bad_state)"
        return None

    if streamer.last_target is None:
        start, v0, a0 = np.array(link.latest.positions), None, None
    else:
        start, v0, a0 = streamer.last_target, streamer.last_velocity, streamer.last_accel
    tg, v = home_plan(start, home, rate, geometry, cfg, v0, a0)
    why = streamer.stream(tg, v, "return_home", abortable=False, guard=guard)
    if why is None:       # hold the last target for a few periods, then release
        why = streamer.stream([home] * 3, [np.zeros(6)] * 3, "return_home", abortable=False, guard=guard)
    return why


def _step(link, cfg, home: ArrayLike, log, planned: bool = False) -> tuple[str, bool, str | None]:
    """One recovery action from the current (fresh) state: (what was done, go on, action text);
    ``planned``: the run's own end (the DISABLE after a completed return home), logged as such."""
    m = link.latest
    st, d = m.state, _distance(m, home)
    if st == p.READY and d <= AT_HOME:
        return "home", False, None
    if st == p.ESTOP:
        return "in estop: the host never clears an emergency stop", False, None
    cmd, until, timeout = {
        p.FAULT: (p.CMD_CLEAR_FAULT, lambda t: t.state != p.FAULT, 1.0),
        p.READY: (p.CMD_HOME, lambda t: t.state == p.READY and _distance(t, home) <= AT_HOME, cfg.home_timeout),
        p.IDLE: (p.CMD_HOME, lambda t: t.state == p.READY and _distance(t, home) <= AT_HOME, cfg.home_timeout),
        p.RUNNING: (p.CMD_DISABLE, lambda t: t.state != p.RUNNING, 1.0),
    }.get(st, (None, lambda t: t.state != st, cfg.home_timeout))     # HOMING, PARKING, BOOT: wait
    since = link.clock.now()
    action = None
    if cmd is not None:
        action = None if planned else f"{p.STATES[st]} {_names(m.faults)} {d * 1e3:.1f} mm from home: {p.COMMANDS[cmd]}"
        log.write("event", text=f"{'end of run' if planned else 'recovery'}: controller in {p.STATES[st]} "
                                f"({d * 1e3:.1f} mm from home, faults 0x{m.faults:02X} {_names(m.faults)}): "
                                f"{p.COMMANDS[cmd]}")
        link.send(p.Command(cmd))
    link.wait(until, timeout, since=since)
    return (p.COMMANDS[cmd] if cmd is not None else f"waited in {p.STATES[st]}"), True, action


def go_home(link, streamer, geometry: PlatformGeometry, cfg, log, rate: float, moved: bool) -> Outcome:
    """Bring the platform home after a run (see the module docstring); ``moved``: the host had
    sent HOME or ENABLE (a controller found in FAULT at connection is left for the operator)."""
    home = np.full(6, geometry.home_length)
    if link.lost or link.latest is None:
        return _outcome(link, home, fresh=False, note="link lost" if link.lost else "no telemetry")
    if link.home_mismatch:            # homing again would only bring it back there
        return _outcome(link, home, fresh=True, note="left at the controller's own home (the platform file "
                                                     "does not match it)")
    planned = False                 # the return home completed: the DISABLE that follows is no recovery
    # after a refused setpoint the host's stroke is not the controller's: no stream home (its lines
    # started where the controller would not go and were refused too, until its watchdog faulted);
    # DISABLE at once, then the controller's own HOME within its own calibration
    if moved and link.latest.state == p.RUNNING and not link.refused:
        why = _stream_home(link, streamer, geometry, cfg, rate, home)
        if why:
            log.write("event", text=f"return home stopped: {why}")
        else:                       # home and held: the run's own DISABLE follows
            planned = True
    if not moved:
        return _outcome(link, home, fresh=True, note="the host did not move the platform")
    attempts: dict[str, int] = {}
    actions: list[str] = []
    while not link.lost:
        since = link.clock.now()
        if not link.wait(lambda m: True, 1.0, since=since):     # telemetry from now, not from before
            return _outcome(link, home, fresh=False, note="no fresh telemetry", actions=actions)
        end = planned and link.latest.state == p.RUNNING      # the run's own DISABLE, once
        did, go_on, action = _step(link, cfg, home, log, planned=end)
        planned = planned and not end
        attempts[did] = attempts.get(did, 0) + 1
        if action:
            actions.append(action)
        if not go_on or attempts[did] > MAX_ATTEMPTS:
            return _outcome(link, home, fresh=True, note=None if did == "home" else did, actions=actions)
    return _outcome(link, home, fresh=False, note="link lost", actions=actions)


def _outcome(link, home: ArrayLike, fresh: bool, note: str | None, actions=()) -> Outcome:
    m = link.latest
    if m is None:
        return Outcome(None, None, False, f"final state unknown ({note})")
    st, d = p.STATES[m.state] if m.state < len(p.STATES) else str(m.state), _distance(m, home)
    if not fresh:
        text = f"home not confirmed: the last telemetry, from before the link failed, showed {st} " \
               f"{d * 1e3:.1f} mm from home" + (f"; {note}" if note else "")
    elif st == "ready" and d <= AT_HOME:
        text = f"at home: controller ready, {d * 1e3:.1f} mm from home"
    else:
        text = f"not home: controller in {st}, {d * 1e3:.1f} mm from home" + (f"; {note}" if note else "")
    if actions:
        text += f" (recovered: {'; '.join(actions)})"
    return Outcome(st, d, fresh, text, tuple(actions))
