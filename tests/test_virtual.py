"""drivers.virtual: the controller state machine, watchdog, actuators and accelerometer on a
simulated clock (fast, deterministic)."""
import math
import struct

import numpy as np
import pytest

from tiltmpc_drivers import protocol as p
from tiltmpc_drivers import receiver as rx
from tiltmpc_drivers.virtual import AccelerometerModel, Controller, VirtualConfig
from tiltmpc.model.cue import G
from tiltmpc.model.platform_file import load_platform
from tiltmpc.signals.signal import lowpass

GEOM = load_platform()
QUIET = AccelerometerModel(noise_g=0.0, lsb_g=1e-6)        # ideal sensor for model checks


class Host:
    """Minimal host: numbered frames, decoded replies, simulated clock."""

    def __init__(self, ctrl):
        self.c, self.seq, self.now = ctrl, 0, 0.0
        self.nonce = 0                  # the session nonce, from the controller's frames
        self.dec = rx.Decoder(p.FROM_CONTROLLER)
        self.raw = bytearray()          # every byte the controller sent
        self.telemetry: list = []       # (controller time, Telemetry)
        self.replies: list = []

    def send(self, msg, raw=None):
        self.seq += 1
        frame = raw if raw is not None else p.encode(msg, self.seq, nonce=self.nonce)
        self._take(self.c.receive(frame, self.now))
        return frame

    def _take(self, data):
        self.raw += data
        for fr in self.dec.feed(data):
            self.nonce = fr.nonce
            if fr.type == p.TELEMETRY:
                self.telemetry.append((fr.timestamp_us * 1e-6, fr.message))
            else:
                self.replies.append(fr.message)

    def run(self, until, period=0.05, heartbeat=True):
        while self.now + period <= until + 1e-9:
            self.now += period
            self._take(self.c.advance_to(self.now))
            if heartbeat:
                self.send(p.Heartbeat())


def ready_host(**kw):
    c = Controller(VirtualConfig(**kw))
    h = Host(c)
    h.run(0.1)
    h.send(p.Command(p.CMD_HOME))
    h.run(3.0)
    assert c.state == p.READY, c.events
    h.send(p.Command(p.CMD_ENABLE))
    assert c.state == p.RUNNING and h.replies[-1] == p.Ack(h.seq, p.COMMAND)
    return c, h


def stream(h, lengths, rate=20.0):
    """Send end-of-period targets at ``rate`` from lengths (N, 6)."""
    T = 1.0 / rate
    for k in range(len(lengths) - 1):
        v = (lengths[k + 1] - lengths[k]) / T
        h.send(p.Setpoint(velocities=tuple(v), targets=tuple(lengths[k + 1]), period=T, valid=2.5 * T))
        h.now += T
        h._take(h.c.advance_to(h.now))


def test_boot_home_ready_and_bad_state_nak():
    c = Controller(VirtualConfig())
    h = Host(c)
    h.run(0.1)
    assert c.state == p.IDLE
    h.send(p.Command(p.CMD_ENABLE))                       # enable needs READY
    assert h.replies[-1] == p.Nak(h.seq, p.COMMAND, p.NAK_BAD_STATE)
    h.send(p.Command(p.CMD_HOME))
    h.run(3.0)
    # 0.095 m at 0.05 m/s homing speed: READY after ~2 s, every leg at home within 0.5 mm
    assert c.state == p.READY
    assert np.allclose(h.telemetry[-1][1].positions, GEOM.home_length, atol=0.6e-3)
    assert h.telemetry[-1][1].state == p.READY


def test_homing_without_heartbeat_faults():
    c = Controller(VirtualConfig())
    h = Host(c)
    h.run(0.1)
    h.send(p.Command(p.CMD_HOME))
    h.run(1.0, heartbeat=False)
    assert c.state == p.FAULT and c.faults & p.F_WATCHDOG


def test_watchdog_latches_and_stops_within_200ms():
    c, h = ready_host()
    th = 0.08 * np.sin(np.linspace(0, math.pi, 21))      # a 1 s roll hump, 20 Hz
    stream(h, GEOM.leg_lengths_tilt(th))
    t_last = h.now - 0.05                                   # time of the last setpoint sent
    assert c.state == p.RUNNING
    stopped_at = fault_at = None
    while h.now < t_last + 0.5:
        h.now += 0.001
        h.c.advance_to(h.now)
        if fault_at is None and c.state == p.FAULT:
            fault_at = h.now
        if fault_at is not None and stopped_at is None and np.all(c.v == 0.0):
            stopped_at = h.now
    assert c.faults & p.F_WATCHDOG
    assert fault_at - t_last <= 0.126 + 0.002      # valid = 2.5 periods = 125 ms
    assert stopped_at - t_last <= 0.200            # the bound
    L = c.L.copy()
    h.run(h.now + 0.5, heartbeat=True)
    assert np.array_equal(c.L, L) and c.state == p.FAULT   # latched: heartbeats do not clear it
    h.send(p.Command(p.CMD_CLEAR_FAULT))
    assert c.state == p.READY


def test_out_of_stroke_setpoint_nak_and_not_applied():
    c, h = ready_host()
    bad = np.full(6, GEOM.home_length)
    bad[2] = GEOM.leg_max + 0.001
    h.send(p.Setpoint(velocities=(0.0,) * 6, targets=tuple(bad)))
    assert h.replies[-1] == p.Nak(h.seq, p.SETPOINT, p.NAK_OUT_OF_STROKE)
    assert c.sp is None
    h.send(p.Setpoint(velocities=(0.2,) * 6, targets=(GEOM.home_length,) * 6))
    assert h.replies[-1].reason == p.NAK_OVERSPEED


def test_setpoint_line_must_start_inside_the_stroke():
    # the reference line starts at target - v (P - tau0): a host's own lines start at its previous
    # target; a target at leg_max with an inward rate over 1 s started 19 mm past it
    c, h = ready_host()
    h.send(p.Setpoint(velocities=(-0.019,) * 6, targets=(GEOM.leg_max,) * 6, period=1.0))
    assert h.replies[-1] == p.Nak(h.seq, p.SETPOINT, p.NAK_OUT_OF_STROKE) and c.sp is None
    h.send(p.Setpoint(velocities=(0.019,) * 6, targets=(GEOM.leg_min,) * 6, period=0.05))
    assert h.replies[-1] == p.Nak(h.seq, p.SETPOINT, p.NAK_OUT_OF_STROKE) and c.sp is None
    # within the rounding tolerance (4 um past the end, 5 allowed): taken
    h.send(p.Setpoint(velocities=(-1e-4,) * 6, targets=(GEOM.leg_max,) * 6, period=0.04))
    assert c.sp is not None


def test_replayed_and_corrupted_frames_counted_not_acted_on():
    c, h = ready_host()
    home = np.full(6, GEOM.home_length)
    f = h.send(p.Setpoint(velocities=(0.0,) * 6, targets=tuple(home + 0.01)))
    t_rx = c.sp[0]
    h.now += 0.05
    h.send(None, raw=f)                                     # replay: same seq
    bad = bytearray(p.encode(p.Setpoint(velocities=(0.0,) * 6, targets=tuple(home - 0.01)), h.seq + 1, nonce=c.nonce))
    bad[20] ^= 0x04 if bad[20] != 0x04 else 0x08           # corrupted (into no zero byte: one frame)
    h.send(None, raw=bytes(bad))
    h.send(None, raw=p.encode(p.Heartbeat(), h.seq + 2, nonce=c.nonce)[:9] + b"\x00")   # truncated
    assert c.sp[0] == t_rx                                  # neither replaced the setpoint
    h.run(h.now + 0.1)
    tel = h.telemetry[-1][1]
    assert tel.rx_replayed == 1 and tel.rx_rejected == 2


def test_estop_cuts_drives_immediately_and_needs_rehome():
    c, h = ready_host()
    stream(h, GEOM.leg_lengths_tilt(np.linspace(0, 0.05, 8)))
    assert np.any(c.v != 0)
    h.send(p.Command(p.CMD_ESTOP))
    assert c.state == p.ESTOP and np.all(c.v == 0)
    h.send(p.Command(p.CMD_CLEAR_FAULT))
    assert c.state == p.IDLE


def test_static_tilt_specific_force():
    # static tilt: f = R^T (0, 0, g) -> f_y = g sin(theta), f_z = g cos(theta) (closed form)
    c, h = ready_host(accel=QUIET)
    th = np.linspace(0.0, 0.1, 21)
    stream(h, GEOM.leg_lengths_tilt(np.concatenate([th, np.full(20, 0.1)])))
    a = np.array(h.telemetry[-1][1].accel)
    assert a[1] == pytest.approx(G * math.sin(0.1), abs=2e-3)
    assert a[2] == pytest.approx(G * math.cos(0.1), abs=2e-3)


def test_dynamic_roll_has_physical_sign():
    # roll theta = A sin(w t): head specific force is g sin(theta) - h theta'' (rigid body), not +h
    c, h = ready_host(accel=QUIET)
    A, w, rate = 0.06, 2 * math.pi * 0.5, 20.0
    t = np.arange(0, 4.0 + 1e-9, 1 / rate)
    theta = A * np.sin(w * t) * np.minimum(t / 1.0, 1.0)
    t_start = h.now
    stream(h, GEOM.leg_lengths_tilt(theta))
    ts = np.array([x[0] for x in h.telemetry]) - 0.005 - t_start
    fy = np.array([x[1].accel[1] for x in h.telemetry])
    # 20 Hz velocity steps make a 20 Hz ripple: compare after the same 2 Hz low-pass on both
    fy = lowpass(fy, 0.01, 2.0)
    m = (ts > 1.5) & (ts < 3.8)
    best = {}
    for sign in (-1.0, +1.0):
        errs = []
        for lag in np.arange(0.0, 0.15, 0.005):      # the drives lag the setpoints
            tt = ts[m] - lag
            th = A * np.sin(w * tt)
            model = G * np.sin(th) + sign * GEOM.head_height * (-A * w ** 2 * np.sin(w * tt))
            errs.append(np.sqrt(np.mean((fy[m] - lowpass(model, 0.01, 2.0)) ** 2)))
        best[sign] = min(errs)
    assert best[-1.0] < 0.05 * G * A                        # physical model fits within 5 %
    assert best[+1.0] > 5 * best[-1.0]


def test_accelerometer_noise_quantisation_seeded():
    c1, h1 = ready_host()
    c2, h2 = ready_host()
    h1.run(h1.now + 1.0)
    h2.run(h2.now + 1.0)
    a1 = np.array([x[1].accel for x in h1.telemetry[-90:]])
    a2 = np.array([x[1].accel for x in h2.telemetry[-90:]])
    assert np.array_equal(a1, a2)                           # same seed, same samples
    lsb = 0.018 * G
    assert np.allclose(a1 / lsb, np.round(a1 / lsb), atol=0.06)   # 18 mg digits (wire: 1 mg)
    assert np.all(np.abs(a1) <= 2 * G + 1e-9)
    assert 0 < np.std(a1[:, 2]) < 0.02 * G                 # 1 g sits near a digit edge: flicker


# -- rejected frames change nothing but the rejection counters (PROTOCOL.md §1) ------------
def raw_frame(mtype, payload=b"", seq=1, flags=0, reserved=0, version=2, ts=0, nonce=0):
    """A frame built field by field (the encoder cannot make the malformed ones)."""
    body = struct.pack("<BBBBIII", version, mtype, flags, reserved, seq, ts, nonce) + payload
    return p.cobs_encode(body + p.crc16(body).to_bytes(2, "big")) + b"\x00"


def snapshot(c):
    return (c.state, c.faults, c.dec.last_seq, c.sp, c.last_rx, c.L.tobytes())


def rx_rejected(c):
    return c.dec.rejected_total - c.dec.rejected["replay"]       # what telemetry reports as rx_rejected


def test_echoed_telemetry_changes_nothing_and_host_frames_still_count():
    c, h = ready_host()
    stream(h, GEOM.leg_lengths_tilt(np.linspace(0, 0.02, 5)))
    own = [f + b"\x00" for f in bytes(h.raw).split(b"\x00") if f and p.decode(f).type == p.TELEMETRY][-1]
    assert p.decode(own[:-1]).seq > h.seq + 10           # the controller's numbering runs far ahead
    before = rx_rejected(c)
    state0 = snapshot(c)
    c.receive(own, h.now)                                # an echoing line sends it back
    assert snapshot(c) == state0                         # state, faults, baseline, setpoint, link timer
    assert rx_rejected(c) == before + 1
    stream(h, GEOM.leg_lengths_tilt(np.linspace(0.02, 0.03, 4)))   # later host setpoints are taken
    assert c.state == p.RUNNING and c.dec.last_seq == h.seq and c.dec.rejected["replay"] == 0
    h.send(p.Command(p.CMD_ESTOP))
    assert c.state == p.ESTOP and h.replies[-1] == p.Ack(h.seq, p.COMMAND)


def test_crafted_high_seq_frames_in_idle_do_not_lock_the_host_out():
    c = Controller(VirtualConfig())
    h = Host(c)
    h.run(0.1)
    assert c.state == p.IDLE
    tel = p.decode(bytes(h.raw).split(b"\x00")[0]).message
    crafted = [p.encode(tel, 0xFFFFFFF0),                                    # controller type
               raw_frame(0x7F, seq=0xFFFFFFF1),                              # unknown type
               raw_frame(p.HEARTBEAT, seq=0xFFFFFFF2, reserved=0x01),        # reserved byte set
               raw_frame(p.HEARTBEAT, seq=0xFFFFFFF3, flags=0x80),           # unknown flag bit
               raw_frame(p.COMMAND, bytes([p.CMD_HOME, 0, 0, 1]), seq=0xFFFFFFF4),   # pad byte set
               raw_frame(p.HEARTBEAT, seq=0xFFFFFFF5, version=3),            # other version
               raw_frame(p.COMMAND, bytes([p.CMD_HOME]), seq=0xFFFFFFF6)]    # short payload
    base = snapshot(c)
    for f in crafted:
        c.receive(f, h.now)
        assert snapshot(c) == base, f
    h.run(h.now + 0.05)
    assert h.telemetry[-1][1].rx_rejected == len(crafted) and h.telemetry[-1][1].rx_replayed == 0
    h.send(p.Command(p.CMD_HOME))                        # the genuine host is still heard
    assert c.state == p.HOMING and h.replies[-1] == p.Ack(h.seq, p.COMMAND)


def test_reserved_bits_are_a_rejection_not_ignored():
    c = Controller(VirtualConfig())
    h = Host(c)
    h.run(0.1)
    for kw in ({"reserved": 0x40}, {"flags": 0x02}, {"flags": p.FLAG_SEQ_RESET | 0x10}):
        h.seq += 1
        c.receive(raw_frame(p.COMMAND, bytes([p.CMD_HOME, 0, 0, 0]), seq=h.seq, nonce=c.nonce, **kw), h.now)
        assert c.state == p.IDLE, kw                     # the HOME in it was not obeyed
    assert not h.replies
    h.send(p.Command(p.CMD_HOME))
    assert c.state == p.HOMING


def test_estop_is_honoured_whatever_its_sequence_number():
    c, h = ready_host()
    stream(h, GEOM.leg_lengths_tilt(np.linspace(0, 0.05, 8)))
    last = c.dec.last_seq
    bad_crc = bytearray(p.encode(p.Command(p.CMD_ESTOP), 1, nonce=c.nonce))
    bad_crc[-3] ^= 0x01
    c.receive(bytes(bad_crc), h.now)                     # not authentic: not acted on
    c.receive(p.encode(p.Command(p.CMD_ESTOP), 1, flags=0x04, nonce=c.nonce), h.now)   # reserved flag
    c.receive(p.encode(p.Command(p.CMD_ESTOP), 1, nonce=c.nonce ^ 1), h.now)   # another session's nonce
    assert c.state == p.RUNNING and c.dec.rejected["nonce"] == 1
    c.receive(p.encode(p.Command(p.CMD_ESTOP), 1, nonce=c.nonce), h.now)   # seq 1 <= baseline: a "replay", yet an ESTOP
    assert c.state == p.ESTOP and np.all(c.v == 0) and c.dec.last_seq == last
    h.send(p.Command(p.CMD_CLEAR_FAULT))                 # the baseline did not move: host frames count
    assert c.state == p.IDLE


def test_estop_after_a_sequence_lockout_attempt():
    # the case: an echoed frame must not make a later ESTOP a "replay"
    c, h = ready_host()
    stream(h, GEOM.leg_lengths_tilt(np.linspace(0, 0.04, 6)))
    tel = p.decode([f for f in bytes(h.raw).split(b"\x00") if f][-1]).message
    c.receive(p.encode(tel, 0xFFFFFFF0), h.now)
    h.send(p.Command(p.CMD_ESTOP))
    assert c.state == p.ESTOP


def test_frames_found_after_an_emulator_stall_are_taken_at_their_send_time():
    # the emulator process stalls 150 ms (> the 125 ms validity) while the host streams on time; a
    # firmware would have taken each setpoint on interrupt, so no watchdog fault may result
    c, h = ready_host()
    T = 0.05
    lengths = GEOM.leg_lengths_tilt(np.linspace(0, 0.03, 12))

    def frame(k, h=h):
        v = (lengths[k + 1] - lengths[k]) / T
        h.seq += 1
        return p.encode(p.Setpoint(velocities=tuple(v), targets=tuple(lengths[k + 1]), period=T, valid=2.5 * T),
                        h.seq, int(h.now * 1e6), nonce=h.c.nonce)

    for k in range(4):                        # on time: the controller learns the host's clock offset
        c.receive(frame(k), h.now)
        h.now += T
    t_stall = h.now - T + 0.002
    late = b""
    for k in range(4, 8):                     # four setpoints written while the emulator is stalled
        late += frame(k)
        h.now += T
    c.receive_late(late, t_stall, h.now)
    assert c.state == p.RUNNING, c.events
    assert abs(c.sp[0] - (h.now - T)) < 0.002      # the last one is dated when it was sent
    # the same bytes all taken at the resume instant would have faulted (what a hung firmware sees)
    c2, h2 = ready_host()
    for k in range(4):
        c2.receive(frame(k, h2), h2.now)
        h2.now += T
    late = b"".join(frame(k, h2) for k in range(4, 8))
    h2.now += 4 * T
    c2.receive(late, h2.now - T + 0.002)
    c2.advance_to(h2.now + 4 * T)
    assert c2.state == p.FAULT and c2.faults & p.F_WATCHDOG


# -- protocol version 2: session nonces (PROTOCOL.md §1.1) ------------------------------------
def open_session(h):
    """A v2 session start: HEARTBEAT + SEQ_RESET echoing the nonce heard; the ACK brings the new one."""
    old = h.nonce
    h.seq += 1
    frame = p.encode(p.Heartbeat(), h.seq, flags=p.FLAG_SEQ_RESET, nonce=old)
    h._take(h.c.receive(frame, h.now))
    assert h.replies[-1] == p.Ack(h.seq, p.HEARTBEAT) and h.nonce != old   # a fresh nonce for the session
    return frame


def recorded_session(c):
    """Every byte a host sent for a session start that homed the controller (what a logger on the
    line would have recorded)."""
    h = Host(c)
    h.run(0.1)
    sent = bytearray(open_session(h))
    sent += h.send(p.Command(p.CMD_HOME))
    for k in range(40):                     # heartbeats while homing (the 500 ms link timer)
        h.run(h.now + 0.1, heartbeat=False)
        sent += h.send(p.Heartbeat())
    assert c.state == p.READY
    sent += h.send(p.Command(p.CMD_PARK))
    h.run(h.now + 4.0, heartbeat=False)
    assert c.state == p.IDLE
    return bytes(sent), h


def test_replayed_session_start_while_idle_is_rejected():
    # PROTOCOL.md §1 (version 1's known limitation): a recorded session start replayed while the
    # controller is idle was taken as a new session and its HOME obeyed; with the nonce it is not
    c = Controller(VirtualConfig())
    rec, h = recorded_session(c)
    n_frames = rec.count(0)
    for reopen in (False, True):           # as left by the recorded host, then after a new session
        if reopen:
            open_session(h)
        before, resets, nonce = snapshot(c), c.dec.resets, c.nonce
        h.now += 0.01
        c.receive(rec, h.now)
        assert snapshot(c) == before and c.state == p.IDLE       # nothing acted on: no HOME, no reset
        assert c.dec.resets == resets and c.nonce == nonce
        h.run(h.now + 0.05, heartbeat=False)
    tel = h.telemetry[-1][1]
    # the recorded reset carries a stale nonce; the frames after it the then-current one (stale after
    # the new session) or an old seq: every frame rejected, none as a new session
    assert tel.rx_nonce >= n_frames + 1 and tel.rx_replayed + tel.rx_nonce == 2 * n_frames


def test_replayed_session_start_after_a_power_cycle_is_rejected(tmp_path):
    # the boot counter (a file here, EEPROM on the AVR) makes the next power-up's nonces new even
    # without an entropy source (entropy 0: the worst case)
    cfg = VirtualConfig(boot_file=str(tmp_path / "boots"), entropy=0)
    rec, _ = recorded_session(Controller(cfg))
    c = Controller(cfg)                     # powered up again
    assert (tmp_path / "boots").read_text().strip() == "2"
    h = Host(c)
    h.run(0.1)
    before = snapshot(c)
    c.receive(rec, h.now)
    assert snapshot(c) == before and c.state == p.IDLE
    h.run(h.now + 0.05, heartbeat=False)
    assert h.telemetry[-1][1].rx_nonce == rec.count(0)      # every recorded frame: a stale nonce
    open_session(h)                                         # the live host still gets in
    h.send(p.Command(p.CMD_HOME))
    assert c.state == p.HOMING


def test_nonces_differ_per_session_and_power_up(tmp_path):
    cfg = VirtualConfig(boot_file=str(tmp_path / "boots"), entropy=0)
    seen = set()
    for boot in range(3):
        c = Controller(cfg)
        h = Host(c)
        h.run(0.1)
        seen.add(h.nonce)
        for _ in range(5):
            open_session(h)
            seen.add(h.nonce)
    assert len(seen) == 18 and 0 not in seen


def test_version_1_host_gets_a_version_nak():
    c = Controller(VirtualConfig())
    h = Host(c)
    h.run(0.1)
    before = snapshot(c)
    v1 = p.encode(p.Command(p.CMD_HOME), 7, flags=p.FLAG_SEQ_RESET, version=1)     # a version-1 host's HOME
    out = c.receive(v1, h.now)
    assert snapshot(c) == before and c.state == p.IDLE
    nak = p.decode(out.split(b"\x00")[0], version=1)          # what the version-1 host decodes
    assert nak.version == 1 and nak.message == p.Nak(7, p.COMMAND, p.NAK_VERSION)
    assert p.NAK_REASONS[nak.message.reason] == "version"
    # at most one per telemetry period: a flood cannot crowd out the telemetry
    assert c.receive(v1 * 20, h.now) == b""
    h.run(h.now + 0.05, heartbeat=False)
    assert c.receive(v1, h.now).count(0) == 1
    assert c.dec.rejected["version"] == 22


# -- the grace past a setpoint's period (PROTOCOL.md "RUNNING: tracking and watchdog") ------
def test_tracking_command_goes_on_for_half_a_period_then_holds():
    from tiltmpc.model.actuators import tracking_command

    v, tg, L, P, kp = np.full(6, 0.02), np.full(6, 0.80), np.full(6, 0.79), 0.05, 8.0
    u, ref = tracking_command(v, tg, P, 0.02, L, kp)                 # within: target - v (P - tau)
    np.testing.assert_allclose(ref, tg - v * 0.03)
    np.testing.assert_allclose(u, v + kp * (ref - L))
    u, ref = tracking_command(v, tg, P, 0.06, L, kp)                 # grace: the line goes on
    np.testing.assert_allclose(ref, tg + v * 0.01)
    np.testing.assert_allclose(u, v + kp * (ref - L))
    u, ref = tracking_command(v, tg, P, 0.09, L, kp)                 # past 1.5 P: held, loop only
    np.testing.assert_allclose(ref, tg + v * 0.025)
    np.testing.assert_allclose(u, kp * (ref - L))


def test_tracking_command_coast_stops_at_the_stroke_end():
    from tiltmpc.model.actuators import tracking_command

    v = np.array([0.02, -0.02, 0.02, -0.02, 0.0, 0.02])
    tg = np.array([0.90, 0.72, 0.85, 0.80, 0.90, 0.8997])
    L, lo, hi = tg.copy(), 0.72, 0.90
    u, ref = tracking_command(v, tg, 0.05, 0.06, L, 8.0, (lo, hi))
    # legs 0, 1 at the end moving outward: held there, no feed-forward; leg 5 reaches hi 15 ms past P
    np.testing.assert_allclose(ref, [hi, lo, 0.85 + 0.0002, 0.80 - 0.0002, 0.90, 0.8999])
    np.testing.assert_allclose(u[:2], 8.0 * (ref[:2] - L[:2]))
    np.testing.assert_allclose(u[2:4], v[2:4] + 8.0 * (ref[2:4] - L[2:4]))
    u, ref = tracking_command(v, tg, 0.05, 0.07, L, 8.0, (lo, hi))
    assert ref[5] == hi and u[5] == pytest.approx(8.0 * (hi - L[5]))   # leg 5 stopped at hi
    assert np.all((ref >= lo) & (ref <= hi))


def test_a_late_setpoint_costs_no_stop_and_go():
    # a roll ramp streamed twice, once on time and once with setpoint 7 arriving 5 ms late: with
    # the grace the legs keep their speed through the gap; without feed-forward for those 5 ms the
    # drive's 30 ms lag would lose 1 - exp(-5/30) = 15 % of it (12.7 % measured with GRACE = 0), and
    # a late setpoint starting its period on arrival would leave the position loop pulling the legs
    # back onto the late line (kp 5 ms = 4 % of v; 2.8 % measured). Started on the schedule
    # (actuators.period_start) a ramp's late setpoint changes nothing: 0.01 % measured
    def leg_speeds(late_k):
        c, h = ready_host()
        T, n = 0.05, 12
        Ls = GEOM.leg_lengths_tilt(np.radians(2.0) * np.arange(n + 1) / n)
        out = []
        for k in range(n):
            vel = (Ls[k + 1] - Ls[k]) / T
            h.send(p.Setpoint(velocities=tuple(vel), targets=tuple(Ls[k + 1]), period=T, valid=2.5 * T))
            gap = T + 0.005 * ((k + 1 == late_k) - (k == late_k))
            for _ in range(round(gap / 0.001)):
                h.now += 0.001
                h._take(c.advance_to(h.now))
                out.append(c.v.copy())
        assert c.state == p.RUNNING, c.events
        return np.array(out), np.max(np.abs(vel))

    on_time, vmax = leg_speeds(None)
    late, _ = leg_speeds(7)
    dip = np.max(np.abs(late - on_time)) / vmax
    assert dip < 1e-3, dip


def test_a_setpoint_in_the_grace_starts_on_the_schedule():
    from tiltmpc.model.actuators import GRACE, period_start

    P = 0.05
    assert period_start(1.0, None) == 1.0                          # the first one: on arrival
    assert period_start(1.003 + P, (1.0, P)) == pytest.approx(1.0 + P)   # 3 ms late: on the schedule
    assert period_start(1.0 + P - 0.002, (1.0, P)) == 1.0 + P - 0.002    # early: on arrival
    late = 1.0 + P * (1 + GRACE) + 0.001                           # after the grace: on arrival
    assert period_start(late, (1.0, P)) == late


def test_the_watchdog_counts_from_the_arrival_not_the_schedule():
    # a setpoint 20 ms late starts its period 20 ms back; its validity still runs from its arrival
    c, h = ready_host()
    T, L = 0.05, np.full(6, GEOM.home_length)
    h.send(p.Setpoint(velocities=(0.0,) * 6, targets=tuple(L), period=T, valid=2.5 * T))
    h.now += T + 0.02
    h._take(c.advance_to(h.now))
    h.send(p.Setpoint(velocities=(0.0,) * 6, targets=tuple(L), period=T, valid=2.5 * T))
    t_rx = h.now
    while c.state == p.RUNNING and h.now < t_rx + 0.3:
        h.now += 0.001
        h._take(c.advance_to(h.now))
    assert c.faults & p.F_WATCHDOG
    assert 2.5 * T < h.now - t_rx <= 2.5 * T + 0.002
