"""Byte transports: the only pyserial importer, plus an in-memory fake for tests.

``open_transport(url)`` accepts whatever ``serial.serial_for_url`` does: a device path
(``/dev/ttyUSB0``, a pty's ``/dev/pts/N``), ``loop://`` or ``socket://host:port``.
Every pyserial failure is re-raised as :class:`TransportError` (a vanished port included); a port
is opened for exclusive use (a lock other pyserial hosts respect), so a second host is refused.
"""
from __future__ import annotations

import errno
import threading
import time

import serial

from tiltmpc.errors import TiltMpcError

DEFAULT_BAUD = 230400   # 100 Hz telemetry (86-byte frames) needs >= 86 kbit/s; see PROTOCOL.md


class TransportError(TiltMpcError, OSError):
    """The link failed: port missing, disconnected, or I/O error."""


class SerialTransport:
    """A pyserial port; ``read`` waits at most ``timeout`` seconds."""

    def __init__(self, url: str, baudrate: int = DEFAULT_BAUD, timeout: float = 0.02):
        self.url = url
        try:
            # exclusive: a second host on the port (another `tiltmpc run`) is refused here; sharing
            # it, each read the other's telemetry and the first lost its link mid-trajectory
            self.port = serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, write_timeout=0.5,
                                              exclusive=True)
        except (serial.SerialException, ValueError, OSError) as exc:
            if getattr(exc, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK):
                raise TransportError(f"port {url!r} is in use by another program (another tiltmpc run?): "
                                     f"only one host may drive a platform") from None
            raise TransportError(f"cannot open port {url!r}: {exc}") from None
        self._wlock = threading.Lock()

    def read(self, n: int = 4096) -> bytes:
        try:
            first = self.port.read(1)
            if not first:
                return b""
            waiting = self.port.in_waiting
            return first + (self.port.read(min(waiting, n)) if waiting else b"")
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: pyserial's own state after close() from another thread
            raise TransportError(f"port {self.url!r} failed while reading: {exc}") from None

    def write(self, data: bytes) -> None:
        try:
            with self._wlock:
                self.port.write(data)
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            raise TransportError(f"port {self.url!r} failed while writing: {exc}") from None

    def close(self) -> None:
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass


def open_transport(url: str, baudrate: int = DEFAULT_BAUD, timeout: float = 0.02) -> SerialTransport:
    return SerialTransport(url, baudrate, timeout)


class FakeTransport:
    """In-memory link to a :class:`tiltmpc_drivers.virtual.Controller` on the real monotonic clock.

    Records every byte the host wrote (``written``); ``fail_at`` [s after creation] makes the
    link vanish like an unplugged adapter; ``drop_host_after`` [s] silently swallows the host's
    frames from then on (the controller's watchdog sees a silent host); ``mute_controller_after``
    [s] drops everything the controller sends from then on (telemetry loss).
    """

    def __init__(self, controller, fail_at: float | None = None, drop_host_after: float | None = None,
                 mute_controller_after: float | None = None):
        self.c = controller
        self.mute_controller_after = mute_controller_after
        self.t0 = time.monotonic()
        self.fail_at = fail_at
        self.drop_host_after = drop_host_after
        self.written = bytearray()
        self._lock = threading.Lock()
        self._inbox = bytearray()
        self.closed = False

    def _now(self) -> float:
        return time.monotonic() - self.t0

    def _check(self) -> None:
        if self.closed or (self.fail_at is not None and self._now() >= self.fail_at):
            raise TransportError("fake port vanished (simulated unplug)")

    def read(self, n: int = 4096) -> bytes:
        self._check()
        time.sleep(0.002)
        with self._lock:
            self._inbox += self.c.advance_to(self._now())
            if self.mute_controller_after is not None and self._now() >= self.mute_controller_after:
                self._inbox.clear()                  # controller -> host direction dead
            out, self._inbox = bytes(self._inbox[:n]), self._inbox[n:]
        return out

    def write(self, data: bytes) -> None:
        self._check()
        with self._lock:
            self.written += data
            if self.drop_host_after is not None and self._now() >= self.drop_host_after:
                return
            self._inbox += self.c.receive(data, self._now())

    def close(self) -> None:
        self.closed = True


class SimTransport:
    """In-memory link to a :class:`tiltmpc_drivers.virtual.Controller` on a :class:`tiltmpc_drivers.clock.SimClock`:
    deterministic, whatever the machine's load.  Faults (intervals in simulated seconds):

    * ``blackouts`` [(t0, t1), ...]: both directions drop every byte (a cable pulled and re-plugged);
    * ``pauses`` [(t0, t1), ...]: the controller stops running (a stalled MCU / a stopped process);
      the host's bytes wait in the line and are taken at the resume, at the earliest time they
      could have arrived (as ``tiltmpc_drivers.virtual.serve`` does);
    * ``fail_at``, ``drop_host_after``, ``mute_controller_after`` as :class:`FakeTransport`.
    """

    def __init__(self, controller, clock, blackouts=(), pauses=(), fail_at=None, drop_host_after=None,
                 mute_controller_after=None):
        self.c, self.clock = controller, clock
        self.blackouts, self.pauses = list(blackouts), list(pauses)
        self.fail_at, self.drop_host_after, self.mute_controller_after = fail_at, drop_host_after, \
            mute_controller_after
        self.written = bytearray()
        self._inbox = bytearray()
        self._queued = bytearray()     # host bytes waiting for a paused controller
        self._paused_at = None
        self.closed = False

    def _within(self, spans) -> tuple | None:
        now = self.clock.now()
        return next(((a, b) for a, b in spans if a <= now < b), None)

    def _run_controller(self) -> None:
        now = self.clock.now()
        span = self._within(self.pauses)
        if span is not None:
            self._paused_at = span[0] if self._paused_at is None else self._paused_at
            return
        if self._paused_at is not None:          # resumed: take what waited, at the earliest instant
            self._inbox += self.c.receive(bytes(self._queued), self._paused_at + 0.002)
            self._queued.clear()
            self._paused_at = None
        self._inbox += self.c.advance_to(now)

    def _check(self) -> None:
        if self.closed or (self.fail_at is not None and self.clock.now() >= self.fail_at):
            raise TransportError("simulated port vanished (unplug)")

    def read(self, n: int = 4096) -> bytes:
        self._check()
        self._run_controller()
        now = self.clock.now()
        if self._within(self.blackouts) or (self.mute_controller_after is not None
                                            and now >= self.mute_controller_after):
            self._inbox.clear()
        out, self._inbox = bytes(self._inbox[:n]), self._inbox[n:]
        return out

    def write(self, data: bytes) -> None:
        self._check()
        self.written += data
        now = self.clock.now()
        if self._within(self.blackouts) or (self.drop_host_after is not None and now >= self.drop_host_after):
            return
        self._run_controller()
        if self._paused_at is not None:
            self._queued += data
        else:
            self._inbox += self.c.receive(data, now)

    def close(self) -> None:
        self.closed = True
