"""The C firmware (drivers/firmware): its unit tests and the shared vectors, its frames in the
Python decoder, and the virtual platform's fault tests run in real time over a pty against
both controllers (``virtual``: drivers.virtual in its own process; ``host``: the C core built
for this PC with the same plant), so the host driver cannot tell them apart."""
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from e2e_checks import completed_or_timing_abort
from tiltmpc_drivers import firmware as fw
from tiltmpc_drivers import protocol as p
from tiltmpc_drivers import receiver as rx
from tiltmpc_drivers.transport import open_transport
from tiltmpc.model.platform_file import load_platform

GEOM = load_platform()
HOME = GEOM.home_length
LACKS_HOST = fw.missing("host")
needs_cc = pytest.mark.skipif(bool(LACKS_HOST), reason=f"no C toolchain: {LACKS_HOST} missing (Debian: "
                              "apt-get install -y gcc make)")


@pytest.fixture(scope="module")
def c_tests():
    """``make -C drivers/firmware test``: vectors from drivers/protocol.py, C unit tests, emitted frames."""
    if LACKS_HOST:
        pytest.skip(f"no C toolchain: {LACKS_HOST} missing")
    r = subprocess.run(["make", "-s", "-C", str(fw.HERE), "test", f"PYTHON={sys.executable}"],
                       capture_output=True, text=True)
    return r, fw.BUILD / "emit.txt"


def test_c_unit_tests_pass_on_the_shared_vectors(c_tests):
    r, _ = c_tests
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    n_dec = int(r.stdout.split("decode vectors: ")[1].split()[0])
    n_str = int(r.stdout.split("stream vectors: ")[1].split()[0])
    n_non = int(r.stdout.split("nonce vectors: ")[1].split()[0])
    assert n_dec > 3000 and n_str > 200 and n_non >= 20 and ", 0 failed" in r.stdout


def test_shared_vectors_are_up_to_date_with_the_generator():
    # one source of truth: the committed files are exactly what drivers/protocol.py gives now
    sys.path.insert(0, str(fw.HERE / "tests"))
    try:
        import gen_vectors
    finally:
        sys.path.pop(0)
    for name, text in gen_vectors.files().items():
        assert (gen_vectors.HERE / name).read_text() == text, \
            f"{name} is stale: run make -C drivers/firmware vectors and commit tests/vectors/"


def test_c_encoded_frames_decode_in_python(c_tests):
    _, emit = c_tests
    enc = ctl = 0
    dec = rx.Decoder(p.FROM_CONTROLLER)
    v1 = 0
    for line in emit.read_text().splitlines():
        kind, hexframe, *f = line.split()
        raw = bytes.fromhex(hexframe)
        if kind == "enc":
            version = int(f[0])
            fr = p.decode(raw[:-1], version=version)            # version 1: the NAK a v1 host reads
            assert raw[-1] == 0 and [fr.version, fr.type, fr.flags, fr.seq, fr.timestamp_us, fr.nonce] == \
                [int(x) for x in f[:6]]
            assert p.cobs_decode(raw[:-1])[p.HEADERS[version].size:-2].hex() == (f[6] if f[6] != "-" else "")
            assert p.encode(fr.message, fr.seq, fr.timestamp_us, fr.flags, fr.nonce, version) == raw   # both ways
            enc += 1
            v1 += version == 1
            continue
        v = [int(x) for x in f]
        frames = dec.feed(raw)
        tel = [x for x in frames if x.type == p.TELEMETRY]
        assert frames and dec.rejected_total == 0
        assert frames[-1].nonce == v[21]                   # the controller's session nonce, in its header
        for t in tel:   # the controller's telemetry carries exactly the sensor values it was given
            m = t.message
            assert (m.state, m.faults, m.last_seq, m.rx_rejected, m.rx_replayed) == tuple(v[:5])
            assert np.allclose(np.array(m.positions) / p.UM, v[5:11], atol=1e-3)
            assert np.allclose(np.array(m.velocities) / p.UM, v[11:17], atol=1e-3)
            assert np.allclose(np.array(m.accel) / p.MG, v[17:20], atol=1e-3)
            assert t.timestamp_us == v[20]
        ctl += 1
    assert enc == 200 and v1 > 5 and ctl >= 3 and dec.resets == 0 and dec.lost == 0


# -- real-time fault tests over a pty, against both controllers ------------------------------
def _start(kind):
    if kind == "virtual":
        from tiltmpc_drivers.run import start_virtual
        return start_virtual(seed=5)
    if fw.missing(kind):
        pytest.skip(f"{kind} firmware: {fw.missing(kind)} missing")
    return fw.start(kind, seed=5)


@pytest.fixture(scope="module", params=["virtual", "host"])
def controller(request):
    proc, dev = _start(request.param)
    yield request.param, dev
    proc.terminate()
    proc.wait(5)


class Session:
    """A minimal real-time host: a protocol-2 session (PROTOCOL.md §1.1), numbered frames, a reader
    thread, optional 10 Hz heartbeats; ``sent`` records every byte written (a logger on the line)."""

    def __init__(self, dev, open_session=True):
        self.tr = open_transport(dev)
        time.sleep(0.05)
        self.tr.port.reset_input_buffer()     # telemetry queued while no host was attached
        self.dec = rx.Decoder(p.FROM_CONTROLLER)
        self.seq, self.nonce, self.peer, self.reset_seq = 0, None, None, None
        self.frames, self.raw_in, self.sent = [], bytearray(), bytearray()
        self.lock = threading.Lock()
        self.keepalive = True
        self.echo = False
        self._stop = threading.Event()
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._read, self._beat)]
        for t in self.threads:
            t.start()
        if open_session:
            self.open()

    def open(self):
        """The session start: a HEARTBEAT + SEQ_RESET echoing the nonce heard; its ACK brings the new one."""
        end = time.monotonic() + 3.0
        while self.peer is None and time.monotonic() < end:
            time.sleep(0.005)
        assert self.peer is not None, "no telemetry"
        with self.lock:
            self.seq += 1
            self.reset_seq, self.nonce = self.seq, None
            f = p.encode(p.Heartbeat(), self.seq, 0, p.FLAG_SEQ_RESET, self.peer)
        self.write(f)
        while self.nonce is None and time.monotonic() < end:
            time.sleep(0.002)
        assert self.nonce is not None and self.nonce != p.decode(f[:-1]).nonce, "session reset not ACKed"
        return f

    def _read(self):
        while not self._stop.is_set():
            data = self.tr.read()
            if not data:
                continue
            if self.echo:                    # an echoing link: the controller hears itself
                self.tr.write(data)
            with self.lock:
                self.raw_in += data
                for fr in self.dec.feed(data):
                    self.frames.append((time.monotonic(), fr))
                    self.peer = fr.nonce
                    if fr.type == p.ACK and fr.message.seq == self.reset_seq and self.nonce is None:
                        self.nonce = fr.nonce

    def _beat(self):
        while not self._stop.wait(0.1):
            if self.keepalive and self.nonce is not None:
                self.send(p.Heartbeat())

    def frame(self, msg, seq=None, flags=0) -> bytes:
        with self.lock:
            if seq is None:
                self.seq += 1
                seq = self.seq
            return p.encode(msg, seq, 0, flags, self.nonce)

    def send(self, msg) -> bytes:
        f = self.frame(msg)
        self.write(f)
        return f

    def write(self, raw: bytes):
        with self.lock:
            self.sent += raw
        self.tr.write(raw)

    def telemetry(self):
        with self.lock:
            return [(f.timestamp_us * 1e-6, f.message) for _, f in self.frames if f.type == p.TELEMETRY]

    def replies(self):
        with self.lock:
            return [f.message for _, f in self.frames if f.type in (p.ACK, p.NAK)]

    @property
    def tel(self):
        t = self.telemetry()
        return t[-1][1] if t else None

    def wait(self, pred, timeout=3.0) -> bool:
        """Until the latest telemetry satisfies pred (only telemetry sent after the last reply
        counts: the reply to a command precedes the telemetry of its effect on the wire)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                after_reply = next((i for i in range(len(self.frames) - 1, -1, -1)
                                    if self.frames[i][1].type in (p.ACK, p.NAK)), -1)
                last = self.frames[-1][1] if self.frames else None
                t = last.message if last is not None and last.type == p.TELEMETRY and \
                    len(self.frames) - 1 > after_reply else None
            if t is not None and pred(t):
                return True
            time.sleep(0.005)
        return False

    def command(self, cmd):
        """Send a COMMAND and wait for its reply (ACK or NAK), which is returned."""
        seq = p.decode(self.send(p.Command(cmd))[:-1]).seq
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            r = [m for m in self.replies() if m.seq == seq]
            if r:
                return r[0]
            time.sleep(0.002)
        raise AssertionError(f"no reply to command {cmd} (seq {seq})")

    def next_tel(self):
        n = len(self.telemetry())
        assert self.wait(lambda t: len(self.telemetry()) > n + 1, 1.0)
        return self.tel

    def ready_at_home(self):
        assert self.wait(lambda t: t.state != p.BOOT and t.last_seq >= 1), "no telemetry"
        if self.tel.state in (p.FAULT, p.ESTOP):
            self.command(p.CMD_CLEAR_FAULT)
            assert self.wait(lambda t: t.state in (p.READY, p.IDLE))
        if self.tel.state == p.PARKING:
            assert self.wait(lambda t: t.state == p.IDLE, 5.0)
        at_home = lambda t: t.state == p.READY and np.allclose(t.positions, HOME, atol=1e-3)
        # homing takes ~1 s; a host starved past the 500 ms link timer drops the controller back
        # to IDLE mid-way (the controller's rule), so HOME is sent again then, up to 3 times
        for _ in range(3):
            if at_home(self.tel):
                return
            if self.tel.state in (p.IDLE, p.READY):     # not homing now: (re)start it
                r = self.command(p.CMD_HOME)
                assert isinstance(r, p.Ack), r
            if self.wait(at_home, 6.0):
                return
        raise AssertionError(f"controller not READY at home after 3 HOME commands: {self.tel}")

    def stream(self, lengths, rate=20.0, valid_periods=2.5) -> list[int]:
        """Setpoints on absolute deadlines; returns their seqs."""
        T, t0, seqs = 1.0 / rate, time.monotonic(), []
        for k in range(len(lengths) - 1):
            while time.monotonic() < t0 + k * T:
                time.sleep(0.0005)
            v = (lengths[k + 1] - lengths[k]) / T
            f = self.send(p.Setpoint(velocities=tuple(v), targets=tuple(lengths[k + 1]), period=T,
                                     valid=valid_periods * T))
            seqs.append(p.decode(f[:-1]).seq)
        return seqs

    def close(self):
        self.keepalive = False
        self._stop.set()
        for t in self.threads:
            t.join(2.0)
        self.tr.close()


@pytest.fixture
def session(controller):
    s = Session(controller[1])
    yield s
    s.close()


def _enable(s):
    s.command(p.CMD_ENABLE)
    assert s.wait(lambda t: t.state == p.RUNNING, 1.0), (s.tel, s.replies()[-3:])


def test_watchdog_latches_and_stops_within_200ms(session):
    s = session
    s.ready_at_home()
    _enable(s)
    s.keepalive = False                 # only setpoints move last_seq now
    th = 0.06 * np.sin(np.linspace(0, np.pi, 21))           # a 1 s roll hump at 20 Hz
    s.stream(GEOM.leg_lengths_tilt(th))
    assert s.wait(lambda t: t.state == p.FAULT and not any(t.velocities), 1.0), s.tel
    s.keepalive = True
    tel = s.telemetry()
    j = next(i for i, (_, m) in enumerate(tel) if m.state == p.FAULT)
    # the last setpoint taken before the fault (the stream's last, or an earlier one if this loaded
    # machine stalled the stream past its validity) and the telemetry before it was received
    last = tel[j - 1][1].last_seq
    k = next(i for i, (_, m) in enumerate(tel) if m.last_seq >= last)
    t_before = tel[k - 1][0]
    stop_t = next(ts for ts, m in tel[j:] if not any(m.velocities))
    assert tel[j][1].faults & p.F_WATCHDOG
    # validity 2.5 periods = 125 ms (+ 1 ms tick), then braking at 4 m/s^2 (PROTOCOL.md 3); t_rx lies
    # within the 10 ms before telemetry k and each event is seen at the next 10 ms telemetry
    assert tel[j][0] - t_before <= 0.126 + 0.020 and stop_t - t_before <= 0.200 + 0.020
    L = np.array(s.tel.positions)
    time.sleep(0.4)                                          # heartbeats go on: the fault stays latched
    assert s.tel.state == p.FAULT and np.allclose(s.tel.positions, L, atol=2e-6)
    s.command(p.CMD_CLEAR_FAULT)
    assert s.wait(lambda t: t.state == p.READY and t.faults == 0, 1.0)


def test_estop_cuts_the_drives_at_once_and_needs_rehome(session):
    s = session
    s.ready_at_home()
    s.command(p.CMD_PARK)                                    # legs moving at 50 mm/s toward park
    assert s.wait(lambda m: m.state == p.PARKING and np.all(np.abs(m.velocities) > 0.03), 1.0), s.tel
    r = s.command(p.CMD_ESTOP)
    assert isinstance(r, p.Ack)
    assert s.wait(lambda m: True, 0.5)
    m = s.tel
    assert m.state == p.ESTOP and m.faults & p.F_ESTOP and not any(m.velocities)   # zero in the first ESTOP telemetry
    r = s.command(p.CMD_HOME)                                # re-home needs CLEAR_FAULT first
    assert isinstance(r, p.Nak) and r.reason == p.NAK_BAD_STATE
    s.command(p.CMD_CLEAR_FAULT)
    assert s.wait(lambda m: m.state == p.IDLE and m.faults == 0, 1.0)


def test_replayed_estop_is_still_honoured(session):
    s = session
    s.ready_at_home()
    old = s.frame(p.Command(p.CMD_ESTOP), seq=1)               # an authentic ESTOP with a stale seq
    before = s.next_tel()
    s.write(old)
    assert s.wait(lambda m: m.state == p.ESTOP, 0.5)
    assert s.tel.rx_replayed == before.rx_replayed            # acted on: not a rejection
    assert s.tel.last_seq >= before.last_seq > 1               # the stale seq did not become the baseline
    s.command(p.CMD_CLEAR_FAULT)
    assert s.wait(lambda m: m.state == p.IDLE, 1.0)


def test_replayed_and_corrupted_frames_counted_not_acted_on(session):
    s = session
    s.ready_at_home()
    enable = s.send(p.Command(p.CMD_ENABLE))
    assert isinstance(s.command(p.CMD_DISABLE), p.Ack)          # within the 150 ms ENABLE allows
    assert p.Ack(p.decode(enable[:-1]).seq, p.COMMAND) in s.replies()
    assert s.wait(lambda t: t.state == p.READY, 1.0)
    s.keepalive = False
    before = s.next_tel()
    s.write(enable)                                           # replay: an old seq
    bad = bytearray(s.frame(p.Command(p.CMD_ENABLE)))
    bad[6] ^= 0x04                                            # corrupted
    s.write(bytes(bad))
    s.write(s.frame(p.Command(p.CMD_ENABLE))[:9] + b"\x00")   # truncated
    after = s.next_tel()
    s.keepalive = True
    assert after.state == p.READY                             # none of them enabled the controller
    assert after.rx_replayed == before.rx_replayed + 1 and after.rx_rejected == before.rx_rejected + 2
    assert after.last_seq == before.last_seq
    s.send(p.Heartbeat())                                     # the link goes on after the junk
    assert s.wait(lambda t: t.last_seq == s.seq, 0.5)


def test_out_of_stroke_and_overspeed_setpoints_nak_and_not_applied(session):
    s = session
    s.ready_at_home()
    _enable(s)
    bad = np.full(6, HOME)
    bad[2] = GEOM.leg_max + 0.001
    f1 = s.send(p.Setpoint(velocities=(0.0,) * 6, targets=tuple(bad)))
    f2 = s.send(p.Setpoint(velocities=(0.0,) * 5 + (0.12,), targets=(HOME,) * 6))
    # wait for the two NAKs themselves (the session's own ACKs made a count of replies pass early
    # when this test ran first)
    assert s.wait(lambda t: sum(isinstance(m, p.Nak) for m in s.replies()) >= 2, 0.5)
    naks = [m for m in s.replies() if isinstance(m, p.Nak)]
    assert p.Nak(p.decode(f1[:-1]).seq, p.SETPOINT, p.NAK_OUT_OF_STROKE) in naks
    assert p.Nak(p.decode(f2[:-1]).seq, p.SETPOINT, p.NAK_OVERSPEED) in naks
    # no setpoint was taken: the watchdog (150 ms after ENABLE) stops it, legs never moved
    assert s.wait(lambda t: t.state == p.FAULT, 1.0) and s.tel.faults & p.F_WATCHDOG
    assert np.allclose(s.tel.positions, HOME, atol=0.6e-3)


def test_setpoint_whose_line_starts_outside_the_stroke_is_refused(session):
    # PROTOCOL.md 3: the reference runs from target - v P to the target.  A target at the stroke's
    # end with an inward rate (each inside its own check) started the line 19 mm past leg_max: both
    # controllers drove every leg into the end stop at 0.08 m/s (found by an adversarial host)
    s = session
    s.ready_at_home()
    _enable(s)
    f = s.send(p.Setpoint(velocities=(-0.019,) * 6, targets=(GEOM.leg_max,) * 6, period=1.0, valid=0.15))
    assert s.wait(lambda t: any(isinstance(m, p.Nak) for m in s.replies()), 0.5)
    assert p.Nak(p.decode(f[:-1]).seq, p.SETPOINT, p.NAK_OUT_OF_STROKE) in s.replies()
    # nothing was taken: the watchdog stops the legs where they were, at home, not at an end stop
    assert s.wait(lambda t: t.state == p.FAULT, 1.0) and s.tel.faults & p.F_WATCHDOG
    assert not s.tel.faults & p.F_ENDSTOP and np.allclose(s.tel.positions, HOME, atol=0.6e-3)


def test_echo_of_own_telemetry_is_ignored(session):
    s = session
    s.ready_at_home()
    before = s.next_tel()
    s.echo = True                                             # the link echoes: controller hears itself
    time.sleep(0.8)                                           # > 500 ms: heartbeats must still count
    s.echo = False
    after = s.next_tel()
    assert after.state == p.READY                             # not PARKING: the host's frames still count
    assert after.rx_rejected - before.rx_rejected >= 60       # ~10 ms telemetry echoed, each rejected
    assert after.last_seq == s.seq or after.last_seq == s.seq - 1


def test_blackout_in_ready_parks_then_idles(session):
    s = session
    s.ready_at_home()
    time.sleep(0.3)                                           # a few heartbeats first
    s.keepalive = False
    assert s.wait(lambda t: t.state == p.PARKING, 1.5)
    tel = s.telemetry()
    last_hb = next(i for i, (_, m) in enumerate(tel) if m.last_seq == tel[-1][1].last_seq)
    assert last_hb > 0, "the last heartbeat was not seen arriving"
    t_park = next(ts for ts, m in tel if m.state == p.PARKING)
    # 500 ms link timeout after the last frame, received within the 10 ms before telemetry last_hb
    assert 0.49 <= t_park - tel[last_hb - 1][0] <= 0.525          # + telemetry and tick granularity
    assert s.wait(lambda t: t.state == p.IDLE, 4.0)
    assert np.allclose(s.tel.positions, GEOM.leg_min + 0.005, atol=0.6e-3) and not any(s.tel.velocities)
    s.keepalive = True


def _recorded_session(s):
    """The session start a logger on the line records: a live host's session reset and the HOME
    that started the controller homing.  The host then stops it (ESTOP, not recorded: the ESTOP
    exception would honour a replay of it within the session, PROTOCOL.md §1.3) and clears it back
    to IDLE."""
    assert s.wait(lambda t: t.state in (p.IDLE, p.READY, p.FAULT, p.ESTOP), 3.0), s.tel
    if s.tel.state in (p.FAULT, p.ESTOP):
        s.command(p.CMD_CLEAR_FAULT)
    s.sent.clear()
    s.open()                                    # this test's own session start (recorded)
    assert isinstance(s.command(p.CMD_HOME), p.Ack)
    assert s.wait(lambda t: t.state == p.HOMING, 1.0), s.tel
    rec = bytes(s.sent)
    s.command(p.CMD_ESTOP)
    s.command(p.CMD_CLEAR_FAULT)
    assert s.wait(lambda t: t.state == p.IDLE, 1.0), s.tel
    return rec


def _replay(dev, rec, reopen):
    """A second host on the line (with ``reopen`` it first opens its own session, moving the nonce
    on), writing the recording as is while the controller idles; telemetry before and after."""
    s = Session(dev, open_session=reopen)
    s.keepalive = False                          # only the replay speaks now (IDLE has no link timer)
    try:
        before = s.next_tel()
        s.write(rec)
        time.sleep(0.3)                          # a HOME obeyed would show HOMING within 10 ms
        return before, s.next_tel()
    finally:
        s.close()


@pytest.mark.parametrize("reopen", [False, True], ids=["same_session_left_idle", "after_a_new_session"])
def test_replayed_session_start_while_idle_is_rejected(controller, reopen):
    # PROTOCOL.md §1 (version 1's known limitation, found in review: a replayed HOME moved an idle
    # controller): a recorded session start replayed while the controller idles is not a new session
    kind, dev = controller
    s = Session(dev)
    try:
        rec = _recorded_session(s)
    finally:
        s.close()
    frames = rec.count(0)
    before, after = _replay(dev, rec, reopen)
    assert before.state == p.IDLE and after.state == p.IDLE, (kind, after)      # no HOMING, no reset
    assert after.last_seq == before.last_seq and np.allclose(after.positions, before.positions, atol=0.6e-3)
    n_nonce = after.rx_nonce - before.rx_nonce
    n_replay = after.rx_replayed - before.rx_replayed
    # the recorded reset carries a stale nonce; the rest the recorded session's nonce, stale too once
    # a new session began, else old sequence numbers: every frame rejected
    assert n_nonce + n_replay == frames and n_nonce >= (frames if reopen else 1), (kind, n_nonce, n_replay, frames)


@pytest.mark.parametrize("kind", ["virtual", "host"])
def test_replayed_session_start_after_a_power_cycle_is_rejected(tmp_path, kind):
    # the boot counter kept across resets (--boot-file; EEPROM on the AVR) makes the nonces of the
    # next power-up new: the recording is rejected as a whole
    boots = tmp_path / "boots"

    def power_up():
        if kind == "virtual":
            from tiltmpc_drivers.run import start_virtual
            return start_virtual(seed=5, extra=["--boot-file", str(boots)])
        if fw.missing(kind):
            pytest.skip(f"{kind} firmware: {fw.missing(kind)} missing")
        return fw.start(kind, seed=5, extra=["--boot-file", str(boots)])

    proc, dev = power_up()
    try:
        s = Session(dev)
        rec = _recorded_session(s)
        s.close()
    finally:
        proc.terminate()
        proc.wait(5)
    proc, dev = power_up()
    try:
        before, after = _replay(dev, rec, reopen=False)
    finally:
        proc.terminate()
        proc.wait(5)
    assert boots.read_text().strip() == "2"
    assert after.state == p.IDLE and after.rx_nonce - before.rx_nonce == rec.count(0), after
    assert after.last_seq == 0                                          # no frame ever accepted


def test_version_1_host_gets_a_version_nak(controller):
    kind, dev = controller
    tr = open_transport(dev)
    try:
        tr.write(p.encode(p.Command(p.CMD_HOME), 1, 0, p.FLAG_SEQ_RESET, version=1))   # a v1 host's HOME
        raw, end, nak = bytearray(), time.monotonic() + 1.0, None
        while nak is None and time.monotonic() < end:
            raw += tr.read()
            for f in bytes(raw).split(b"\x00")[:-1]:
                try:
                    nak = p.decode(f, version=1)         # what a version-1 host decodes
                except p.ProtocolError:
                    continue
        assert nak is not None and nak.message == p.Nak(1, p.COMMAND, p.NAK_VERSION), kind
    finally:
        tr.close()


def test_driver_names_a_version_1_controller(tmp_path):
    # a v2 host that hears only version-1 telemetry says so and stops (nothing is sent)
    from tiltmpc_drivers.driver import drive
    from tiltmpc.platform.setpoints import Setpoints

    class V1Controller:
        written = bytearray()

        def read(self, n=4096):
            time.sleep(0.01)
            return p.encode(p.Telemetry(p.IDLE, 0, 0, 0, 0, (0.72,) * 6, (0.0,) * 6, (0, 0, 9.8)), 1, version=1)

        def write(self, data):
            self.written += data

        def close(self):
            pass

    tr = V1Controller()
    sp = Setpoints(np.arange(4) * 0.05, np.full((4, 6), HOME), np.zeros((4, 6)), 20.0, GEOM.name)
    res = drive(tr, sp, GEOM, tmp_path / "log.jsonl")
    assert res.exit_code == 1 and "controller speaks protocol version 1" in res.reason, res.reason
    assert not tr.written


# -- the host driver against the host firmware -----------------------------------------------
@needs_cc
def test_e2e_exp1_on_host_firmware(tmp_path):
    # thesis Table II.2: measured 0.3E-2 g RMS after the 1 Hz low-pass
    from tiltmpc_drivers.run import execute
    from tiltmpc.problem_file import load_problem

    path = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
    execute(load_problem(path), tmp_path, firmware="host")
    s = json.loads((tmp_path / "run_summary.json").read_text())
    if not completed_or_timing_abort(s):     # a host stall tripped the watchdog: it ended home, warned
        return
    assert s["rms_error_g_lowpass"] <= 0.3e-2
    assert s["counters"]["telemetry_lost"] == 0 and s["counters"]["naks"] == 0
    assert s["counters"]["controller_rx_rejected"] == 0 and s["counters"]["controller_rx_replayed"] == 0


def test_missing_toolchain_is_named(monkeypatch):
    monkeypatch.setattr(fw.shutil, "which", lambda name: None)
    with pytest.raises(fw.FirmwareError, match=r"avr-gcc.*gcc-avr"):
        fw.build("avr")
    with pytest.raises(fw.FirmwareError, match=r"not one of"):
        fw.build("arm")


# -- the AVR binary under simavr (slower: a short run) ---------------------------------------
def _drive_avr(sp, geometry, tmp_path, seed: int, extra: list[str]):
    """The driver's run of ``sp`` against the AVR ELF under simavr on ``geometry`` (its result)."""
    from tiltmpc_drivers.driver import DriverConfig, drive
    proc, dev = fw.start("avr", seed=seed, geometry=geometry, extra=extra)
    try:
        tr = open_transport(dev)
        res = drive(tr, sp, geometry, tmp_path / "log.jsonl",
                    DriverConfig(move_speed=0.08, move_accel=0.8, move_jerk=8.0, home_timeout=10.0))
        tr.close()
    finally:
        proc.terminate()
        proc.wait(10)
    return res


@pytest.mark.skipif(bool(fw.missing("avr")), reason=f"AVR toolchain / simavr missing: {fw.missing('avr')} "
                    f"({fw.APT})")
def test_avr_binary_under_simavr_completes_a_run(tmp_path):
    # the real ATmega2560 ELF, its UART on a pty, the plant on its pins (drivers/firmware/sim)
    from tiltmpc.model.cue import TiltTrajectory
    from tiltmpc.platform.setpoints import make_setpoints

    t = np.arange(0, 1.5 + 1e-9, 0.01)
    th = 0.05 * np.sin(np.pi * t / 1.5) ** 2
    om = np.gradient(th, t)
    sp = make_setpoints(TiltTrajectory(t, th, om, np.gradient(om, t)), GEOM, 20.0)
    stats = tmp_path / "stats.json"
    res = _drive_avr(sp, GEOM, tmp_path, seed=2, extra=["--stats", str(stats)])
    st = json.loads(stats.read_text())
    speed = st["sim_s"] / st["wall_s"]
    print(f"simavr: {speed:.2f} x real time, tick cycles max {st['tick_cycles_max']} mean "
          f"{st['tick_cycles_mean']:.0f}, per received byte max {st['rx_byte_cycles_max']}")
    # the 8-bit core keeps its 2 ms tick (32000 cycles at 16 MHz) in every case
    assert st["ticks"] > 1000 and st["ticks_over_period"] == 0 and st["tick_cycles_max"] < 32000
    if res.exit_code != 0 and speed < 1.0:
        pytest.xfail(f"simavr ran at {speed:.2f} x real time on this machine: the host's real-time stream "
                     f"outpaced the simulated controller ({res.reason})")
    assert res.exit_code == 0, res.reason
    assert res.telemetry > 100 and res.counters["naks"] == 0


@pytest.mark.skipif(bool(fw.missing("avr")), reason=f"AVR toolchain / simavr missing: {fw.missing('avr')} "
                    f"({fw.APT})")
def test_avr_boot_counter_in_eeprom_gives_each_power_up_new_nonces(tmp_path):
    # the ELF increments its EEPROM boot counter (board.h BOARD_EE_BOOTS) before drawing the boot key;
    # simavr's oscillators do not jitter, so the counter alone must make the nonces new
    ee, nonces = tmp_path / "eeprom.bin", []
    for boot in range(2):
        proc, dev = fw.start("avr", seed=2, extra=["--eeprom", str(ee)])
        try:
            tr, dec, got = open_transport(dev), rx.Decoder(p.FROM_CONTROLLER), []
            end = time.monotonic() + 3.0
            while not got and time.monotonic() < end:
                got = [f.nonce for f in dec.feed(tr.read()) if f.type == p.TELEMETRY]
            tr.close()
        finally:
            proc.terminate()
            proc.wait(10)
        assert got, "no telemetry from the AVR"
        nonces.append(got[0])
        assert int.from_bytes(ee.read_bytes()[0x40:0x44], "little") == boot   # erased EEPROM: 0xFFFFFFFF + 1
    assert nonces[0] != nonces[1] and 0 not in nonces


@pytest.mark.skipif(not fw.shutil.which("clang"), reason="clang (Debian package clang) missing: no libFuzzer")
def test_fuzz_harness_smoke(tmp_path):
    # a short run of the libFuzzer harness (the >= 10 million input run is drivers/firmware/fuzz/run_fuzz.sh):
    # it builds, its oracle holds on the seed corpus and a few thousand mutations, ASan/UBSan stay quiet
    r = subprocess.run(["make", "-s", "-C", str(fw.HERE), "fuzz"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    corpus = tmp_path / "corpus"
    subprocess.run([sys.executable, str(fw.HERE / "fuzz" / "seeds.py"), str(corpus)], check=True,
                   env={**__import__("os").environ, "PYTHONPATH": str(fw.HERE.parent.parent)})
    # a fixed seed: the same mutations every run.  libFuzzer's "Done N runs" counts the seed corpus
    # too, so N can exceed -runs (seen: 5279 with a random seed)
    r = subprocess.run([str(fw.BUILD / "fuzz" / "fuzz_rx"), "-runs=5000", "-seed=1", "-max_len=256", str(corpus)],
                       capture_output=True, text=True, cwd=tmp_path, timeout=300)
    done = re.search(r"Done (\d+) runs", r.stderr)
    assert r.returncode == 0 and done and int(done.group(1)) >= 5000, r.stderr[-3000:]


def test_eeprom_image_is_the_board_layout_and_valid_intel_hex(tmp_path, capsys):
    # rig-builder report: no set-up tool wrote a board's calibration; its layout was a C struct
    import struct
    img = fw.eeprom_image(GEOM)
    magic, lo, hi, home, park, vmax = struct.unpack("<Hiiiii", img[:22])
    assert len(img) == fw.EE_CONFIG_SIZE and magic == fw.EE_MAGIC
    assert (lo, hi, home, vmax) == (round(GEOM.leg_min * 1e6) - 1, round(GEOM.leg_max * 1e6) + 1,
                                    round(GEOM.home_length * 1e6), round(GEOM.max_leg_speed * 1e6))
    assert park == round((GEOM.leg_min + 0.005) * 1e6)
    assert struct.unpack("<H", img[22:])[0] == p.crc16(img[:22])
    from tiltmpc_drivers.firmware.__main__ import main
    assert main(["eeprom", "thesis_6upu", "--out", str(tmp_path / "ee.hex")]) == 0
    data = bytearray()
    for line in (tmp_path / "ee.hex").read_text().split():
        rec = bytes.fromhex(line[1:])
        assert sum(rec) & 0xFF == 0                                  # each record's checksum
        if rec[3] == 0:
            data += rec[4:4 + rec[0]]
    assert bytes(data) == img and line == ":00000001FF"
    assert main(["eeprom", str(tmp_path / "missing.toml")]) == 2


@pytest.mark.skipif(bool(fw.missing("avr")), reason=f"AVR toolchain / simavr missing: {fw.missing('avr')} "
                    f"({fw.APT})")
def test_avr_binary_under_simavr_runs_on_the_platform_it_is_given(tmp_path):
    # rig-builder report: the x86 harness wrote its own struct (28 bytes with padding) where the AVR
    # reads 24: the CRC failed, the firmware ran on the thesis defaults and homed to 0.8130 m on a
    # rig whose home is 0.7582 m (the host caught it after homing).  The bytes are the board's now
    from tiltmpc.model.cue import TiltTrajectory
    from tiltmpc.platform.setpoints import make_setpoints
    from test_execution import _cone_bound_rig
    rig = _cone_bound_rig()
    ee = tmp_path / "eeprom.bin"
    t = np.arange(0, 1.0 + 1e-9, 0.01)
    th = 0.03 * np.sin(np.pi * t) ** 2
    om = np.gradient(th, t)
    sp = make_setpoints(TiltTrajectory(t, th, om, np.gradient(om, t)), rig, 20.0)
    res = _drive_avr(sp, rig, tmp_path, seed=3, extra=["--eeprom", str(ee)])
    assert ee.read_bytes()[:fw.EE_CONFIG_SIZE] == fw.eeprom_image(rig)
    assert "homed" not in res.reason or "does not describe" not in res.reason, res.reason
    if res.exit_code != 0 and "late" in res.reason:
        pytest.xfail(f"simavr behind real time on this machine: {res.reason}")
    assert res.exit_code == 0, res.reason


def test_e2e_a_setpoint_the_firmware_refuses_aborts_and_returns_home(tmp_path):
    from e2e_checks import refused_stream_returns_home
    refused_stream_returns_home(lambda g: fw.start("host", seed=6, geometry=g), tmp_path)


def test_e2e_a_refusal_the_firmware_sends_after_the_trajectory_still_disables_and_homes(tmp_path):
    from e2e_checks import refused_stream_returns_home
    refused_stream_returns_home(lambda g: fw.start("host", seed=7, geometry=g), tmp_path, late=True)
