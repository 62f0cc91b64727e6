"""Virtual platform: an emulated controller (PROTOCOL.md state machine and watchdog), six
actuators and a head accelerometer, served on a pseudo-terminal or a TCP socket.

:class:`Controller` is pure over (bytes, time): ``receive(data, now)`` and ``advance(now)``
return the bytes it would send, so tests drive it on a simulated clock.  :func:`serve`
runs one in real time on a file descriptor or socket.

Actuator i (1 kHz, exact discretisation)::

    u_i   = v_sp,i + kp (L_ref,i(tau) - L_i)          L_ref(tau) = L_target - v_sp (period - tau)
    v_i' = (clip(u_i, +-v_max) - v_i) / lag           L_i' = v_i, end stops clamp L_i and latch ENDSTOP

The pose comes from :func:`tiltmpc.platform.kinematics.forward_kinematics`; the accelerometer reports
the mean specific force at the head point over its 10 ms sample period, in the seat frame:
f = R^T (p_head'' + (0, 0, g)), p_head'' the window's mean acceleration and R the mean of the seat
rotations at its ends (so a pure roll gives f_y = g sin(theta) - h theta''), then
LIS302DL-like white noise, 18 mg/digit quantisation and the +-2 g range.
"""
from __future__ import annotations

import argparse
import math
import os
import select
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from tiltmpc.arguments import SEED, whole_number
from tiltmpc.model.actuators import ActuatorModel, period_start, step as actuator_step, tracking_command
from tiltmpc.model.cue import G
from tiltmpc.model.geometry import PlatformGeometry
from tiltmpc.model.platform_file import load_platform

from . import protocol as p
from . import receiver as rx
from .nonce import Nonces, boot_key, next_boot_counter, os_entropy
from .endpoints import PtyEndpoint, TcpEndpoint   # the I/O side of serve() (re-exported)


@dataclass(frozen=True)
class AccelerometerModel:
    """LIS302DL at +-2 g: 18 mg/digit (datasheet typ.), white noise (assumed 4 mg rms, ~0.2 digit).
    ``lsb_g = 0`` and ``noise_g = 0`` make an ideal sensor (``--noise-free``)."""

    lsb_g: float = 0.018
    range_g: float = 2.0
    noise_g: float = 0.004
    seed: int = 0


@dataclass(frozen=True)
class VirtualConfig:
    geometry: PlatformGeometry = field(default_factory=load_platform)
    actuator: ActuatorModel = field(default_factory=ActuatorModel)
    accel: AccelerometerModel = field(default_factory=AccelerometerModel)
    physics_hz: float = 1000.0
    telemetry_every: int = 10       # physics steps per telemetry frame (= accelerometer sample)
    boot_time: float = 0.05         # [s] BOOT -> IDLE
    heartbeat_timeout: float = 0.5  # [s] no valid frame in READY/HOMING -> see PROTOCOL.md
    watchdog_max: float = 0.15      # [s] cap on a setpoint's validity in RUNNING
    park_margin: float = 0.005      # [m] park length above leg_min
    start_at_home: bool = False     # power up at home instead of parked (saves homing time)
    boot_file: str | None = None    # boot counter file (None: counted in this process' memory)
    entropy: int | None = None      # entropy sample of the session nonces (None: the OS random source)


class Controller:
    """The controller of PROTOCOL.md on a simulated clock (seconds since power-up)."""

    def __init__(self, config: VirtualConfig = VirtualConfig()):
        from tiltmpc.platform.kinematics import build_model, forward_kinematics   # pinocchio: only when emulating

        self.cfg = config
        g = config.geometry
        self.model = build_model(g)
        self._fk = forward_kinematics
        self.dt = 1.0 / config.physics_hz
        self.state = p.BOOT
        self.faults = 0
        self.L = np.full(6, g.home_length if config.start_at_home else g.leg_min + config.park_margin)
        self.v = np.zeros(6)
        self.hold = self.L.copy()
        self.goal = self.L.copy()
        self.sp: tuple | None = None          # (period start, velocities, targets, period, valid, t_rx)
        self.t = 0.0
        self.steps = 0
        self.last_rx = 0.0                    # time of the last valid frame
        self.enabled_at = 0.0
        entropy = os_entropy() if config.entropy is None else config.entropy
        self.dec = rx.Decoder(p.FROM_HOST, nonces=Nonces(boot_key(next_boot_counter(config.boot_file), entropy)))
        self._version_nak_at = -config.telemetry_every   # physics step of the last version NAK
        self._ref: tuple | None = None        # (host timestamp_us, our time) of the least-delayed frame
        self.seq = 0
        self.rng = np.random.default_rng(config.accel.seed)
        self.pose = self._fk(self.model, self.L)
        self._heads: list = []                # head positions at the last sample boundaries
        self._R_last = None                   # seat rotation at the last sample boundary
        self.accel = np.array([0.0, 0.0, G])
        self.events: list[tuple[float, str]] = []
        self.lo, self.hi = g.leg_min, g.leg_max
        self.vmax = g.max_leg_speed

    @property
    def nonce(self) -> int:
        """The current session nonce (every host frame must echo it; in every frame sent)."""
        return self.dec.nonce

    # -- frames ---------------------------------------------------------------------------
    def _send(self, msg) -> bytes:
        self.seq += 1
        return p.encode(msg, self.seq, int(self.t * 1e6), p.FLAG_SEQ_RESET if self.seq == 1 else 0, self.nonce)

    def _version_nak(self) -> bytes:
        """A version-1 NAK to an authentic frame of a version-1 host, at most one per telemetry
        period (a flood of them must not crowd out the telemetry)."""
        err = self.dec.last_error
        if err is None or err.header is None or err.header[0] != 1 or err.header[1] not in p.FROM_HOST \
                or self.steps - self._version_nak_at < self.cfg.telemetry_every:
            return b""
        self._version_nak_at = self.steps
        self.seq += 1
        return p.version_nak(err.header, self.seq, int(self.t * 1e6))

    def _event(self, text: str) -> None:
        self.events.append((round(self.t, 4), text))

    def _fault(self, bits: int, why: str) -> None:
        if self.state in (p.ESTOP,):
            return
        self.faults |= bits
        if self.state != p.FAULT:
            self._event(f"fault {why} in {p.STATES[self.state]}")
        self.state = p.FAULT
        self.sp = None

    def receive(self, data: bytes, now: float, learn: bool = True) -> bytes:
        """Bytes from the host arriving at ``now`` [s] -> the bytes sent in reply (telemetry due
        first).  Frames are judged one by one, each against the state its predecessor left: a
        rejected frame changes nothing but the rejection counters (PROTOCOL.md §1)."""
        out = bytearray(self.advance_to(now))
        for chunk in self.dec.chunks(data):
            if learn:                             # ``now`` is the true arrival time
                self._learn_offset(chunk)
            out += self._frame(chunk)
        return bytes(out)

    def receive_late(self, data: bytes, t_from: float, now: float) -> bytes:
        """Bytes that waited in the line while this *emulator* stalled from ``t_from`` to ``now``
        [s]: each frame is taken at the instant its sender stamped it (mapped to this clock by the
        least-delayed frame seen so far), clamped to [t_from, now], as a firmware taking bytes on
        interrupt would have; physics runs in between."""
        out = bytearray()
        for chunk in self.dec.chunks(data):
            out += self.advance_to(self._arrival(chunk, t_from, now))
            out += self._frame(chunk)
        return bytes(out + self.advance_to(now))

    def _stamp(self, chunk: bytes) -> int | None:
        try:
            return p.decode(chunk).timestamp_us
        except p.ProtocolError:
            return None

    def _learn_offset(self, chunk: bytes) -> None:
        ts = self._stamp(chunk)
        if ts is not None and (self._ref is None or self.t < self._arrival(chunk, -math.inf, math.inf)):
            self._ref = (ts, self.t)             # the least-delayed frame so far: host stamp <-> our time

    def _arrival(self, chunk: bytes, t_from: float, now: float) -> float:
        ts = self._stamp(chunk)
        if ts is None or self._ref is None:
            return max(t_from, min(self.t, now))
        t = self._ref[1] + ((ts - self._ref[0]) % 2 ** 32) * 1e-6     # stamps are us modulo 2^32
        return min(max(t, t_from, self.t), now)

    def _frame(self, chunk: bytes) -> bytes:
        """Judge and act on one frame at the current time; the reply bytes."""
        fr = self.dec.admit(chunk, reset_allowed=self.state not in (p.RUNNING, p.HOMING, p.PARKING))
        if fr is None:
            return self._version_nak()
        self.last_rx = self.t
        restart = self.dec.last_admission.restart      # the new nonce goes out in the reply
        if fr.type == p.HEARTBEAT:
            return self._send(p.Ack(fr.seq, fr.type)) if restart else b""
        if fr.type == p.COMMAND:
            reason = self._command(fr.message.command)
        else:
            reason = self._setpoint(fr.message)
            if reason is None:
                return b""                        # setpoints are acknowledged by telemetry.last_seq
        return self._send(p.Ack(fr.seq, fr.type) if reason is None else p.Nak(fr.seq, fr.type, reason))

    def _setpoint(self, sp: p.Setpoint):
        if self.state != p.RUNNING:
            return p.NAK_BAD_STATE
        tg, vel = np.array(sp.targets), np.array(sp.velocities)
        if np.any(tg < self.lo - 1e-6) or np.any(tg > self.hi + 1e-6):
            return p.NAK_OUT_OF_STROKE
        if np.any(np.abs(vel) > self.vmax * 1.05):
            return p.NAK_OVERSPEED
        if not (0 < sp.period <= 1.0 and 0 < sp.valid <= 1.0):
            return p.NAK_BAD_VALUE
        start = period_start(self.t, None if self.sp is None else (self.sp[0], self.sp[3]))
        # the reference runs from target - v (P - tau0) to the target: both ends inside the stroke
        # (a host's own lines start at its previous target; a line that does not is refused)
        first = tg + vel * ((self.t - start) - sp.period)
        if np.any(first < self.lo - p.LINE_TOLERANCE) or np.any(first > self.hi + p.LINE_TOLERANCE):
            return p.NAK_OUT_OF_STROKE
        self.sp = (start, vel, tg, sp.period, min(sp.valid, self.cfg.watchdog_max), self.t)
        return None

    def _command(self, c: int):
        s = self.state
        if c == p.CMD_ESTOP:
            self.state, self.faults, self.sp = p.ESTOP, self.faults | p.F_ESTOP, None
            self.v[:] = 0.0
            self._event("estop")
            return None
        if c == p.CMD_HOME and s in (p.IDLE, p.READY):
            self.state, self.goal = p.HOMING, np.full(6, self.cfg.geometry.home_length)
        elif c == p.CMD_PARK and s in (p.IDLE, p.READY):
            self.state, self.goal = p.PARKING, np.full(6, self.lo + self.cfg.park_margin)
        elif c == p.CMD_ENABLE and s == p.READY:
            self.state, self.enabled_at, self.sp = p.RUNNING, self.t, None
        elif c == p.CMD_DISABLE and s in (p.RUNNING, p.READY):
            self.state, self.hold, self.sp = p.READY, self.L.copy(), None
        elif c == p.CMD_CLEAR_FAULT and s == p.FAULT:
            self.state, self.faults, self.hold = p.READY, 0, self.L.copy()
        elif c == p.CMD_CLEAR_FAULT and s == p.ESTOP:
            self.state, self.faults = p.IDLE, 0
        elif c in p.COMMANDS:
            return p.NAK_BAD_STATE
        else:
            return p.NAK_BAD_VALUE
        self._event(f"{p.COMMANDS[c]} -> {p.STATES[self.state]}")
        return None

    # -- physics --------------------------------------------------------------------------
    def _command_velocity(self) -> np.ndarray | None:
        a, s = self.cfg.actuator, self.state
        if s == p.RUNNING:
            if self.sp is None:
                if self.t - self.enabled_at > self.cfg.watchdog_max:
                    self._fault(p.F_WATCHDOG, "watchdog: no setpoint after enable")
                    return None
                return a.kp * (self.hold - self.L)
            start, vel, tg, period, valid, t_rx = self.sp
            if self.t - t_rx > valid:
                self._fault(p.F_WATCHDOG, f"watchdog: setpoint {(self.t - t_rx) * 1000:.0f} ms old > "
                                          f"{valid * 1000:.0f} ms")
                return None
            u, ref = tracking_command(vel, tg, period, self.t - start, self.L, a.kp, (self.lo, self.hi))
            if np.max(np.abs(ref - self.L)) > a.tracking_tolerance:
                self._fault(p.F_TRACKING, f"tracking error {np.max(np.abs(ref - self.L)) * 1000:.1f} mm")
                return None
            self.hold = tg
            return u
        if s in (p.HOMING, p.PARKING):
            if s == p.HOMING and self.t - self.last_rx > self.cfg.heartbeat_timeout:
                self._fault(p.F_WATCHDOG, "watchdog: host silent while homing")
                return None
            err = self.goal - self.L
            if np.max(np.abs(err)) < 0.5e-3 and np.max(np.abs(self.v)) < 1e-3:
                if s == p.HOMING:
                    self.state, self.hold = p.READY, self.goal.copy()
                else:
                    self.state = p.IDLE
                self._event(f"{p.STATES[s]} done -> {p.STATES[self.state]}")
                return np.zeros(6) if self.state == p.READY else None
            return np.clip(a.kp * err, -a.homing_speed, a.homing_speed)
        if s == p.READY:
            if self.t - self.last_rx > self.cfg.heartbeat_timeout:
                self._event("host silent in ready -> parking")
                self.state, self.goal = p.PARKING, np.full(6, self.lo + self.cfg.park_margin)
            return a.kp * (self.hold - self.L)
        return None

    def _step(self) -> None:
        a = self.cfg.actuator
        if self.state == p.BOOT and self.t >= self.cfg.boot_time:
            self.state = p.IDLE
            self._event("boot -> idle")
        u = self._command_velocity()
        if u is None:                                   # drives stopping / off
            if self.state == p.FAULT:
                dv = a.brake_decel * self.dt
                self.v = np.sign(self.v) * np.maximum(np.abs(self.v) - dv, 0.0)
            else:
                self.v[:] = 0.0
        else:
            self.L, self.v = actuator_step(self.L, self.v, u, self.dt, a.lag, self.vmax)
        if u is None:
            self.L = self.L + self.v * self.dt
        lo, hi = self.lo - a.endstop_margin, self.hi + a.endstop_margin
        hit = (self.L < lo) | (self.L > hi)
        if np.any(hit):
            self.L = np.clip(self.L, lo, hi)
            self.v[hit] = 0.0
            if self.state in (p.RUNNING, p.HOMING, p.PARKING, p.READY):
                self._fault(p.F_ENDSTOP, f"end stop on leg(s) {(np.flatnonzero(hit) + 1).tolist()}")
        self.t += self.dt
        self.steps += 1

    def _head(self) -> tuple[np.ndarray, np.ndarray]:
        self.pose = self._fk(self.model, self.L, guess=(self.pose.translation, self.pose.rotation),
                                       tol=1e-11)
        R = self.pose.rotation
        return self.pose.translation + R @ np.array([0.0, 0.0, self.cfg.geometry.head_height]), R

    def _sample_accel(self) -> np.ndarray:
        """Mean specific force over the last sample period, seat frame, with sensor effects.

        The seat frame is the mean of the rotations at the window's ends (as the execution stage
        takes it): with the end's alone, gravity would be projected 5 ms late, a bias of
        g omega 5 ms (0.3 mg at 3 deg/s) against the window's own acceleration."""
        n = self.cfg.telemetry_every
        h_short, period = self.dt, n * self.dt
        p_now, R = self._head()
        self._heads.append(p_now)
        R_start, self._R_last = self._R_last, R
        if len(self._heads) < 4 or R_start is None:
            return self.accel
        p11, p10, p1, p0 = self._heads[-4:]     # t-(n+1)dt, t-n dt, t-dt, t
        self._heads = self._heads[-2:]
        acc = ((p0 - p1) / h_short - (p10 - p11) / h_short) / period
        f = (0.5 * (R_start + R)).T @ (acc + np.array([0.0, 0.0, G]))
        m = self.cfg.accel
        if m.noise_g > 0:
            f = f + self.rng.normal(0.0, m.noise_g * G, 3)
        lsb = m.lsb_g * G
        self.accel = np.clip(np.round(f / lsb) * lsb if lsb > 0 else f, -m.range_g * G, m.range_g * G)
        return self.accel

    def advance_to(self, now: float) -> bytes:
        """Step the physics up to ``now`` [s]; return the telemetry frames produced."""
        out = bytearray()
        n = self.cfg.telemetry_every
        while self.t + self.dt <= now + 1e-12:
            self._step()
            k = self.steps % n
            if k == n - 1:
                self._heads.append(self._head()[0])
            elif k == 0:
                acc = self._sample_accel()
                out += self._send(p.Telemetry(
                    state=self.state, faults=self.faults, last_seq=self.dec.last_seq or 0,
                    rx_rejected=self.dec.rejected_total - self.dec.rejected["replay"],
                    rx_replayed=self.dec.rejected["replay"], positions=tuple(self.L),
                    velocities=tuple(self.v), accel=tuple(acc), rx_nonce=self.dec.rejected["nonce"]))
        return bytes(out)


# --------------------------------------------------------------------------------------
# real-time serving
# --------------------------------------------------------------------------------------
STALL_HIDDEN = 0.5     # [s] emulator stalls up to this are hidden (frames taken at their send time)


def parent_gone(pid: int | None) -> bool:
    """True when ``pid`` is no longer this process' parent (it died: we were re-parented)."""
    return pid is not None and os.getppid() != pid


def serve(endpoint, controller: Controller, stop=lambda: False, duration: float | None = None) -> Controller:
    """Run ``controller`` in real time on ``endpoint`` until ``stop()`` or ``duration`` [s]."""
    t0 = time.monotonic()
    tick = 0.002                                  # [s] service period of the I/O loop
    k = 0
    last = 0.0
    while not stop():
        now = time.monotonic() - t0
        if duration is not None and now >= duration:
            break
        data = endpoint.read()
        stall = now - last
        if not data:
            out = controller.advance_to(now)
        elif 2 * tick < stall <= STALL_HIDDEN:
            # a scheduling stall of this emulator: a firmware would have taken the bytes on interrupt
            out = controller.receive_late(data, last, now)
        else:
            # normal service, or a stall longer than the link timer, taken as a stall of the
            # controller itself (a hung firmware): the bytes are taken at the resume
            out = controller.receive(data, min(now, last + tick), learn=stall <= 2 * tick) \
                + controller.advance_to(now)
        last = now
        if out:
            endpoint.write(out)
        k += 1
        deadline = t0 + k * tick
        wait = deadline - time.monotonic()
        if wait > 0:
            select.select([endpoint.fileno()], [], [], wait)
        elif wait < -0.1:                         # overran badly (suspended): resynchronise
            k = int((time.monotonic() - t0) / tick)
    return controller


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tiltmpc virtual-platform", description="emulated tiltmpc controller")
    add_arguments(ap)
    return run_from_args(ap.parse_args(argv))


def add_arguments(ap) -> None:
    ap.add_argument("--platform", default=None, help="platform name or TOML (default thesis_6upu)")
    ap.add_argument("--tcp", type=whole_number("--tcp", 0, 65535, "a TCP port"), default=None, metavar="PORT",
                    help="serve TCP instead of a pty (0 = any)")
    ap.add_argument("--seed", type=SEED, default=0, help="accelerometer noise seed (>= 0)")
    ap.add_argument("--noise-free", action="store_true", help="ideal accelerometer: no noise, no quantisation")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--boot-file", default=None, metavar="FILE",
                    help="boot counter of the session nonces, kept across restarts (default: in memory)")
    ap.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                    help="exit as soon as process PID is no longer the parent (it died, even by kill -9)")


def run_from_args(args) -> int:
    accel = AccelerometerModel(noise_g=0.0, lsb_g=0.0) if getattr(args, "noise_free", False) \
        else AccelerometerModel(seed=args.seed)
    cfg = VirtualConfig(geometry=load_platform(args.platform), accel=accel,
                        boot_file=getattr(args, "boot_file", None))
    ep = TcpEndpoint(port=args.tcp) if args.tcp is not None else PtyEndpoint()
    print(ep.path, flush=True)
    try:
        # a host killed by SIGKILL cannot stop its child: the child watches its parent instead
        serve(ep, Controller(cfg), stop=lambda: parent_gone(args.parent_pid), duration=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        ep.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
