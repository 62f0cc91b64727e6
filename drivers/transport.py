"""Byte transports: the only pyserial importer, plus an in-memory fake for tests.

``open_transport(url)`` accepts whatever ``serial.serial_for_url`` does: a device path
(``/dev/ttyUSB0``, a pty's ``/dev/pts/N``), ``loop://`` or ``socket://host:port``.
Every pyserial failure is re-raised as :class:`TransportError` (a vanished port included).
"""
from __future__ import annotations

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
            self.port = serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, write_timeout=0.5)
        except (serial.SerialException, ValueError, OSError) as exc:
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
    """In-memory link to a :class:`drivers.virtual.Controller` on the real monotonic clock.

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
