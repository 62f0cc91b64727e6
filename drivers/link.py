"""The host's link to a controller: numbered frames out, telemetry and replies in (a reader
thread on the real clock, polled on a simulated one), the protocol-2 session (PROTOCOL.md §1.1:
negotiation, the nonce echoed in every frame), and the JSON-lines run log.
"""
from __future__ import annotations

import json
import math
import threading
from pathlib import Path

from tiltmpc.errors import TiltMpcError

from . import protocol as p
from . import receiver as rx
from .clock import RealClock
from .transport import TransportError


#: NAK reasons of a setpoint the controller will not run: outside its stroke or leg speed (the host's
#: platform file and the controller's calibration disagree), or a bad period or validity (the host's
#: timing); the run stops on the first (drivers.driver.refusal_reason says which)
REFUSALS = (p.NAK_OUT_OF_STROKE, p.NAK_OVERSPEED, p.NAK_BAD_VALUE)


class RunLog:
    """JSON-lines log: one object per line, flushed as written (a crash keeps all lines)."""

    def __init__(self, path: str | Path, meta: dict, clock=None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = self.path.open("w")
        self.lock = threading.Lock()
        self.clock = clock or RealClock()
        self.t0 = self.clock.now()
        self.write("header", format="tiltmpc-run-log", version=1, host_t0_monotonic=self.t0, **meta)

    def write(self, kind: str, **fields) -> None:
        rec = {"t": round(self.clock.now() - self.t0, 6), "kind": kind, **fields}
        with self.lock:
            if not self.f.closed:
                self.f.write(json.dumps(rec) + "\n")
                self.f.flush()

    def close(self) -> None:
        with self.lock:
            self.f.close()


class _Link:
    """Frames out (numbered, logged), telemetry in on a reader thread (real clock) or polled at
    every step of a simulated clock."""

    def __init__(self, transport, log: RunLog, clock):
        self.tr, self.log, self.clock = transport, log, clock
        self.seq = 0
        self.dec = rx.Decoder(p.FROM_CONTROLLER)
        self.latest: p.Telemetry | None = None
        self.latest_rx = -math.inf
        self.on_telemetry = None  # f(rx [s], controller timestamp [us], Telemetry) for every frame
        self.replies: list = []
        self.lost: str | None = None
        self.n_telemetry = 0
        self.moved = False      # the host commanded motion (HOME or ENABLE sent)
        self.home_mismatch = None   # why the controller's home is not the platform file's (None: it is)
        self.naks = 0
        self.refused: str | None = None   # the first setpoint the controller refused as outside its limits
        self.nonce: int | None = None   # the session nonce, once the controller accepted our reset
        self.peer_nonce = 0             # the nonce of the controller's latest frame
        self._reset_seq: int | None = None
        self._stop = threading.Event()
        self._cv = threading.Condition()
        self.thread = None
        if clock.threaded:
            self.thread = threading.Thread(target=self._reader, name="tiltmpc-telemetry", daemon=True)
            self.thread.start()
        else:
            clock.add_hook(self.poll)

    def send(self, msg, flags: int = 0) -> int:
        """Number, stamp and write one frame echoing the session nonce (a session reset echoes the
        nonce of the controller's latest frame); returns its seq."""
        if self.lost:
            raise TransportError(self.lost)
        reset = bool(flags & p.FLAG_SEQ_RESET)
        if self.nonce is None and not reset:
            raise TiltMpcError("no protocol session with the controller (open_session first)")
        self.seq += 1
        if reset:
            self._reset_seq = self.seq
        if isinstance(msg, p.Command) and msg.command in (p.CMD_HOME, p.CMD_ENABLE):
            self.moved = True
        frame = p.encode(msg, self.seq, int((self.clock.now() - self.log.t0) * 1e6) & 0xFFFFFFFF, flags,
                         self.peer_nonce if reset else self.nonce)
        self.tr.write(frame)
        return self.seq

    def open_session(self, timeout: float, stop=None, tries: int = 5) -> None:
        """Protocol version 2 negotiation (PROTOCOL.md §1.1): hear the controller's telemetry, send
        a session reset (HEARTBEAT + SEQ_RESET) echoing its nonce, adopt the new nonce its ACK
        carries.  When no telemetry of this version comes within ``timeout`` [s], a controller
        heard speaking another version is named (ProtocolVersionError)."""
        if not self.wait(lambda m: True, timeout, heartbeat=None, stop=stop):
            if self.dec.foreign_version is not None:
                raise p.ProtocolVersionError(
                    f"controller speaks protocol version {self.dec.foreign_version}; this host speaks version "
                    f"{p.VERSION} (drivers/PROTOCOL.md): update the controller's firmware")
            raise TransportError(self.lost or f"no telemetry from the controller within {timeout} s")
        for _ in range(tries):
            self.send(p.Heartbeat(), p.FLAG_SEQ_RESET)
            end = self.clock.now() + 0.2
            while self.nonce is None and self.clock.now() < end and not self.lost:
                if stop is not None and stop.is_set():
                    raise KeyboardInterrupt
                self.idle(0.01)
            if self.nonce is not None:
                self.log.write("event", text=f"session open (protocol {p.VERSION}, nonce 0x{self.nonce:08X})")
                return
        raise TiltMpcError(f"the controller did not accept a session reset ({tries} tries; state "
                           f"{p.STATES[self.latest.state] if self.latest.state < len(p.STATES) else self.latest.state})")

    def _reader(self) -> None:
        while not self._stop.is_set() and self.poll():
            pass

    def poll(self) -> bool:
        """Read once and handle what came; False once the link is lost."""
        if self.lost or self._stop.is_set():
            return False
        try:
            data = self.tr.read()
        except TransportError as exc:
            self.lost = str(exc)
            self.log.write("event", text=f"link lost: {exc}")
            with self._cv:
                self._cv.notify_all()
            return False
        if data:
            self._handle(data, self.clock.now())
        return True

    def _session(self, fr) -> None:
        """Follow the controller's nonce: adopt it from the reply to our reset; a change after
        that means the controller restarted or another host reset the session: the link is lost."""
        self.peer_nonce = fr.nonce
        if self.nonce is None:
            if fr.type in (p.ACK, p.NAK) and fr.message.seq == self._reset_seq and self._reset_seq is not None:
                self.nonce = fr.nonce
        elif fr.nonce != self.nonce and not self.lost:
            self.lost = (f"controller session changed (nonce 0x{self.nonce:08X} -> 0x{fr.nonce:08X}): it restarted "
                         "or another host reset the session")
            self.log.write("event", text=f"link lost: {self.lost}")

    def _handle(self, data: bytes, rx: float) -> None:
        for fr in self.dec.feed(data):
            self._session(fr)
            m = fr.message
            if fr.type == p.TELEMETRY:
                self.n_telemetry += 1
                if self.on_telemetry is not None:
                    self.on_telemetry(rx, fr.timestamp_us, m)
                self.log.write("telemetry", rx=round(rx - self.log.t0, 6), seq=fr.seq, ts_us=fr.timestamp_us,
                               state=p.STATES[m.state] if m.state < len(p.STATES) else m.state,
                               faults=m.faults, last_seq=m.last_seq, rx_rejected=m.rx_rejected,
                               rx_replayed=m.rx_replayed, rx_nonce=m.rx_nonce, L=[round(x, 6) for x in m.positions],
                               v=[round(x, 6) for x in m.velocities], accel=[round(x, 5) for x in m.accel])
                with self._cv:
                    self.latest, self.latest_rx = m, rx
                    self._cv.notify_all()
            else:                            # ACK / NAK (the decoder admits controller types only)
                if fr.type == p.NAK:
                    self.naks += 1
                    # of this session's setpoints only (stale bytes of an earlier session in the port are no refusal)
                    if (m.type == p.SETPOINT and m.reason in REFUSALS and self.refused is None and self.nonce is not None
                            and self._reset_seq is not None and m.seq > self._reset_seq):
                        self.refused = f"controller refused setpoint seq {m.seq} ({p.NAK_REASONS[m.reason]})"
                self.log.write("reply", type="ack" if fr.type == p.ACK else "nak", seq=m.seq,
                               of_type=m.type, reason=p.NAK_REASONS.get(getattr(m, "reason", 0), ""))
                with self._cv:
                    self.replies.append(m)
                    self._cv.notify_all()

    def wait(self, pred, timeout: float, heartbeat: float | None = 0.1, stop=None, since: float | None = None) -> bool:
        """Wait until pred(latest telemetry) holds; send heartbeats meanwhile.  With ``since`` [s,
        clock time] only telemetry received after it counts.

        A set ``stop`` event (Ctrl-C / SIGTERM) raises KeyboardInterrupt at once."""
        clock = self.clock
        end = clock.now() + timeout
        next_hb = clock.now()
        while True:
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            if self.latest is not None and (since is None or self.latest_rx > since) and pred(self.latest):
                return True
            now = clock.now()
            if now >= end or self.lost:
                return False
            if heartbeat and now >= next_hb and self.nonce is not None:
                self.send(p.Heartbeat())
                next_hb = now + heartbeat
            self.idle(min(0.02, max(end - now, 0.0)))

    def idle(self, dt: float) -> None:
        """Let up to ``dt`` [s] pass (returns early on news from the reader thread)."""
        if self.clock.threaded:
            with self._cv:
                self._cv.wait(dt)
        else:
            self.clock.sleep(dt)

    def close(self) -> None:
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout=1.0)
