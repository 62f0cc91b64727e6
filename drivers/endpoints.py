"""Byte endpoints the virtual platform serves on: a pseudo-terminal pair or a TCP server.

Non-blocking reads return b"" when nothing is there; writes drop data nobody reads
(telemetry is periodic, a missed frame is replaced 10 ms later).
"""
from __future__ import annotations

import os
import socket
import tty


class PtyEndpoint:
    """A pseudo-terminal pair: the controller holds the master; the host opens ``path``."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)                  # no echo, no newline translation
        self.path = os.ttyname(self.slave)
        os.set_blocking(self.master, False)

    def fileno(self) -> int:
        return self.master

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:                          # EIO: no host has the slave open
            return b""

    def write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except (BlockingIOError, OSError):       # nobody reading: drop (telemetry is periodic)
            pass

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpEndpoint:
    """A TCP server for one host at a time (``socket://127.0.0.1:PORT`` on the host side)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        self.server = socket.create_server((host, port))
        self.server.setblocking(False)
        self.path = f"socket://{host}:{self.server.getsockname()[1]}"
        self.conn: socket.socket | None = None

    def fileno(self) -> int:
        return (self.conn or self.server).fileno()

    def read(self) -> bytes:
        if self.conn is None:
            try:
                self.conn, _ = self.server.accept()
                self.conn.setblocking(False)
            except BlockingIOError:
                return b""
        try:
            data = self.conn.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            self.conn.close()
            self.conn = None
        return data

    def write(self, data: bytes) -> None:
        if self.conn is not None:
            try:
                self.conn.sendall(data)
            except OSError:
                pass

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.server.close()
