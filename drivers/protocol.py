"""The tiltmpc serial protocol: pure functions over bytes (no I/O, no clocks).

Wire format, protocol version 2 (drivers/PROTOCOL.md is the normative text)::

    frame   = COBS(body || crc16_be(body)) || 0x00
    body    = header || payload            (little-endian)
    header  = version u8 | type u8 | flags u8 | reserved u8 | seq u32 | timestamp_us u32 | nonce u32
              (16 bytes; version 1, which a v2 controller answers with a NAK, had no nonce: 12 bytes)

The nonce is the controller's session nonce (:class:`Nonces`): drawn at power-up and at every
accepted session reset, carried by every controller frame and echoed by every host frame, so a
recorded session cannot be replayed into a later one.

CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) = ``binascii.crc_hqx(body, 0xFFFF)``,
check value 0x29B1 for b"123456789".  Lengths are sent in micrometres, velocities
in micrometres per second, the accelerometer in milli-g (int32 / int16), so a
firmware never needs floating point to check a setpoint against its stroke.
"""
from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import TiltMpcError

VERSION = 2
HEADERS = {1: struct.Struct("<BBBBII"),      # version, type, flags, reserved, seq, timestamp_us
           2: struct.Struct("<BBBBIII")}     # ... and nonce
HEADER = HEADERS[VERSION]
MIN_BODY = HEADERS[1].size   # the shortest header of any version: its common fields are readable [bytes]
CRC_LEN = 2
MAX_BODY = HEADER.size + 68  # the longest body of any message: a TELEMETRY (16 + 68 bytes)
MAX_FRAME = MAX_BODY + CRC_LEN + 1   # longest COBS frame without its 0x00 delimiter (87; 88 on the wire)
M32 = 0xFFFFFFFF

# message types (host -> controller < 0x80 <= controller -> host)
SETPOINT, COMMAND, HEARTBEAT = 0x01, 0x02, 0x03
TELEMETRY, ACK, NAK = 0x81, 0x82, 0x83

# header flags
FLAG_SEQ_RESET = 0x01    # sender (re)started its sequence numbering with this frame
KNOWN_FLAGS = FLAG_SEQ_RESET

# direction of each type: a receiver accepts only the other side's types
FROM_HOST = frozenset({SETPOINT, COMMAND, HEARTBEAT})
FROM_CONTROLLER = frozenset({TELEMETRY, ACK, NAK})

# commands
CMD_ENABLE, CMD_DISABLE, CMD_HOME, CMD_PARK, CMD_CLEAR_FAULT, CMD_ESTOP = 1, 2, 3, 4, 5, 6
COMMANDS = {CMD_ENABLE: "enable", CMD_DISABLE: "disable", CMD_HOME: "home", CMD_PARK: "park",
            CMD_CLEAR_FAULT: "clear_fault", CMD_ESTOP: "estop"}

# controller states
BOOT, IDLE, HOMING, READY, RUNNING, FAULT, ESTOP, PARKING = range(8)
STATES = ("boot", "idle", "homing", "ready", "running", "fault", "estop", "parking")

# fault bits
F_WATCHDOG, F_ENDSTOP, F_TRACKING, F_SETPOINT, F_COMMS, F_DRIVE, F_ESTOP = (1 << i for i in range(7))
FAULT_NAMES = ("watchdog", "endstop", "tracking", "setpoint", "comms", "drive", "estop")

# NAK reasons (6: sent as a version-1 frame, to a version-1 host)
NAK_BAD_STATE, NAK_OUT_OF_STROKE, NAK_OVERSPEED, NAK_BAD_VALUE, NAK_UNKNOWN, NAK_VERSION = 1, 2, 3, 4, 5, 6
NAK_REASONS = {NAK_BAD_STATE: "bad_state", NAK_OUT_OF_STROKE: "out_of_stroke",
               NAK_OVERSPEED: "overspeed", NAK_BAD_VALUE: "bad_value", NAK_UNKNOWN: "unknown_type",
               NAK_VERSION: "version"}

#: [m] how far a setpoint's reference line may start outside the stroke: the line starts at
#: target - v (P - tau0), which a host's own setpoint puts at its previous target, up to the
#: rounding of targets to 1 um and rates to 1 um/s (under 1 um); beyond it the setpoint is
#: NAKed out_of_stroke (firmware: TM_LINE_TOL_UM)
LINE_TOLERANCE = 5e-6

_SETPOINT = struct.Struct("<II6i6i")       # period_us, valid_us, velocity[6] um/s, target[6] um
_COMMAND = struct.Struct("<B3x")
_TELEMETRY = struct.Struct("<BBHIHH6i6i3hH")   # state, pad, faults, last_seq, rx_rejected,
#                                   rx_replayed, position[6] um, velocity[6] um/s, accel[3] mg, rx_nonce
_ACK = struct.Struct("<IB3x")              # acked seq, acked type
_NAK = struct.Struct("<IBB2x")             # refused seq, refused type, reason
# (offset, length) of the pad bytes of each payload: they must be zero on the wire
_PADS = {COMMAND: ((1, 3),), TELEMETRY: ((1, 1),), ACK: ((5, 3),), NAK: ((6, 2),)}
PAYLOADS = {SETPOINT: _SETPOINT, COMMAND: _COMMAND, HEARTBEAT: struct.Struct(""),
            TELEMETRY: _TELEMETRY, ACK: _ACK, NAK: _NAK}
UM = 1e-6                                  # [m] per wire unit of length
MG = 9.80665e-3                            # [m/s^2] per milli-g
_I32 = 2 ** 31 - 1


class ProtocolError(TiltMpcError, ValueError):
    """A frame or message is malformed; ``reason`` is one of REJECT_REASONS.  A ``version``
    rejection of a frame with a good CRC carries ``header`` = (version, type, seq) of its common
    header fields (what a controller needs to NAK a version-1 host)."""

    def __init__(self, message: str, reason: str, header: tuple | None = None):
        super().__init__(message)
        self.reason = reason
        self.header = header


class ProtocolVersionError(TiltMpcError, RuntimeError):
    """The other side speaks another protocol version (e.g. a version-1 controller)."""


REJECT_REASONS = ("cobs", "length", "crc", "version", "reserved", "type", "overlong")


# --------------------------------------------------------------------------------------
# messages (SI units; the encoder converts to wire integers)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Setpoint:
    velocities: tuple      # six leg velocities over the period [m/s]
    targets: tuple         # six leg lengths at the end of the period [m]
    period: float = 0.05   # [s] the interval this setpoint covers
    valid: float = 0.15    # [s] after receipt; later without a new setpoint -> watchdog fault


@dataclass(frozen=True)
class Command:
    command: int


@dataclass(frozen=True)
class Heartbeat:
    pass


@dataclass(frozen=True)
class Telemetry:
    state: int
    faults: int
    last_seq: int
    rx_rejected: int
    rx_replayed: int
    positions: tuple       # [m]
    velocities: tuple      # [m/s]
    accel: tuple           # specific force at the head, seat frame (x fwd, y left, z up) [m/s^2]
    rx_nonce: int = 0      # host frames rejected for a stale or wrong session nonce (part of rx_rejected)


@dataclass(frozen=True)
class Ack:
    seq: int
    type: int


@dataclass(frozen=True)
class Nak:
    seq: int
    type: int
    reason: int


@dataclass(frozen=True)
class Frame:
    """A decoded frame: header fields plus the message."""

    type: int
    flags: int
    seq: int
    timestamp_us: int
    message: object
    version: int = VERSION
    nonce: int = 0         # the controller's session nonce (version 2)


_TYPE_OF = {Setpoint: SETPOINT, Command: COMMAND, Heartbeat: HEARTBEAT, Telemetry: TELEMETRY,
            Ack: ACK, Nak: NAK}


def _ints(values: ArrayLike, scale: float, name: str, lo: int = -_I32 - 1, hi: int = _I32) -> list[int]:
    if isinstance(values, (tuple, list)) and len(values) in (3, 6):
        # the common case (every frame) without numpy: round() rounds half to even as np.rint;
        # anything unusual (NaN, inf, out of range, not numbers) takes the checked path below
        try:
            q = [round(float(x) / scale) for x in values]
        except (TypeError, ValueError, OverflowError):
            q = None
        if q is not None and all(lo <= x <= hi for x in q):
            return q
    v = np.asarray(values, float).reshape(-1)
    if v.size not in (3, 6) or not np.all(np.isfinite(v)):
        raise ProtocolError(f"{name} must be finite numbers, got {values!r}", "length")
    q = np.rint(v / scale)
    if np.any(q < lo) or np.any(q > hi):
        raise ProtocolError(f"{name} {values!r} does not fit the wire range [{lo * scale}, {hi * scale}]",
                            "length")
    return [int(x) for x in q]


def _payload(msg) -> bytes:
    if isinstance(msg, Setpoint):
        us = [int(round(x * 1e6)) for x in (msg.period, msg.valid)]
        if not all(0 < x < 2 ** 32 for x in us):
            raise ProtocolError(f"setpoint period {msg.period} s / valid {msg.valid} s must be in (0, 4294) s",
                                "length")
        return _SETPOINT.pack(*us, *_ints(msg.velocities, UM, "setpoint velocities [m/s]"),
                              *_ints(msg.targets, UM, "setpoint targets [m]", 0))
    if isinstance(msg, Command):
        return _COMMAND.pack(msg.command)
    if isinstance(msg, Heartbeat):
        return b""
    if isinstance(msg, Telemetry):
        return _TELEMETRY.pack(msg.state, 0, msg.faults & 0xFFFF, msg.last_seq & 0xFFFFFFFF,
                               min(msg.rx_rejected, 0xFFFF), min(msg.rx_replayed, 0xFFFF),
                               *_ints(msg.positions, UM, "positions [m]"),
                               *_ints(msg.velocities, UM, "velocities [m/s]"),
                               *_ints(np.clip(msg.accel, -32.767, 32.767), MG, "accel [m/s^2]", -32767, 32767),
                               min(msg.rx_nonce, 0xFFFF))
    if isinstance(msg, Ack):
        return _ACK.pack(msg.seq, msg.type)
    if isinstance(msg, Nak):
        return _NAK.pack(msg.seq, msg.type, msg.reason)
    raise ProtocolError(f"cannot encode {type(msg).__name__}", "type")


def _message(mtype: int, payload: bytes):
    f = PAYLOADS[mtype].unpack(payload)
    if mtype == SETPOINT:
        return Setpoint(velocities=tuple(x * UM for x in f[2:8]), targets=tuple(x * UM for x in f[8:14]),
                        period=f[0] * 1e-6, valid=f[1] * 1e-6)
    if mtype == COMMAND:
        return Command(f[0])
    if mtype == HEARTBEAT:
        return Heartbeat()
    if mtype == TELEMETRY:
        return Telemetry(state=f[0], faults=f[2], last_seq=f[3], rx_rejected=f[4], rx_replayed=f[5],
                         positions=tuple(x * UM for x in f[6:12]), velocities=tuple(x * UM for x in f[12:18]),
                         accel=tuple(x * MG for x in f[18:21]), rx_nonce=f[21])
    if mtype == ACK:
        return Ack(f[0], f[1])
    return Nak(f[0], f[1], f[2])


# --------------------------------------------------------------------------------------
# COBS, CRC, frames
# --------------------------------------------------------------------------------------
def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE; crc16(b"123456789") == 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """Consistent-overhead byte stuffing: output contains no 0x00.

    Each zero-delimited run becomes (length + 1, run); a run of 254 non-zero bytes is emitted as
    (0xFF, 254 bytes) with no implied zero.  Done on whole runs (``bytes.split``), not byte by
    byte: it is on the path of every live setpoint."""
    out = bytearray()
    for run in data.split(b"\x00"):
        while len(run) >= 254:
            out.append(255)
            out += run[:254]
            run = run[254:]
        out.append(len(run) + 1)
        out += run
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise ProtocolError("COBS: zero byte inside a frame", "cobs")
        end = i + code
        if end > n:
            raise ProtocolError(f"COBS: block of {code - 1} bytes overruns the {n}-byte frame", "cobs")
        block = data[i + 1:end]
        if 0 in block:
            raise ProtocolError("COBS: zero byte inside a frame", "cobs")
        out += block
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


def encode(msg, seq: int, timestamp_us: int = 0, flags: int = 0, nonce: int = 0, version: int = VERSION) -> bytes:
    """One message -> one complete frame including the trailing 0x00 delimiter.  ``version`` 1
    (no nonce) only to answer a version-1 host (:func:`version_nak`) or to play one in tests."""
    mtype = _TYPE_OF.get(type(msg))
    if mtype is None:
        raise ProtocolError(f"cannot encode {type(msg).__name__}", "type")
    head = (version, mtype, flags & 0xFF, 0, seq & M32, timestamp_us & M32) + ((nonce & M32,) if version >= 2 else ())
    body = HEADERS[version].pack(*head) + _payload(msg)
    return cobs_encode(body + crc16(body).to_bytes(2, "big")) + b"\x00"


def version_nak(fr_header: tuple, seq: int, timestamp_us: int) -> bytes:
    """A controller's answer to a frame of another version: a version-1 NAK ``version`` of the
    frame's (seq, type), which a version-1 host decodes (PROTOCOL.md §1.2)."""
    _, mtype, their_seq = fr_header
    return encode(Nak(their_seq, mtype, NAK_VERSION), seq, timestamp_us, version=1)


def decode(frame: bytes, version: int = VERSION) -> Frame:
    """One frame (without its 0x00 delimiter) -> Frame; raises ProtocolError with a reason.

    Pure: the checks of PROTOCOL.md §1.3 steps 1-4, in that order.  A frame that passes is
    canonical (re-encoding it gives the same bytes): reserved header byte, unknown flag bits
    and payload pad bytes are all zero.  ``version`` is the one this receiver speaks."""
    if len(frame) > MAX_FRAME:
        raise ProtocolError(f"frame of {len(frame)} bytes exceeds {MAX_FRAME}", "overlong")
    raw = cobs_decode(frame)
    if len(raw) < MIN_BODY + CRC_LEN:
        raise ProtocolError(f"frame body of {len(raw)} bytes is shorter than the shortest header + CRC "
                            f"({MIN_BODY + CRC_LEN})", "length")
    body, crc = raw[:-CRC_LEN], int.from_bytes(raw[-CRC_LEN:], "big")
    if crc16(body) != crc:
        raise ProtocolError(f"CRC 0x{crc:04X} != computed 0x{crc16(body):04X}", "crc")
    if body[0] != version:
        raise ProtocolError(f"protocol version {body[0]} is not {version}", "version",
                            (body[0], body[1], int.from_bytes(body[4:8], "little")))
    head = HEADERS[version]
    if len(body) < head.size:
        raise ProtocolError(f"frame body of {len(body)} bytes is shorter than the version-{version} header "
                            f"({head.size})", "length")
    _, mtype, flags, reserved, seq, ts, *nonce = head.unpack_from(body)
    if reserved or flags & ~KNOWN_FLAGS:
        raise ProtocolError(f"reserved header byte 0x{reserved:02X} / flags 0x{flags:02X} carry bits that "
                            f"must be zero (known flags 0x{KNOWN_FLAGS:02X})", "reserved")
    if mtype not in PAYLOADS:
        raise ProtocolError(f"unknown message type 0x{mtype:02X}", "type")
    payload = body[head.size:]
    if len(payload) != PAYLOADS[mtype].size:
        raise ProtocolError(f"type 0x{mtype:02X} payload is {len(payload)} bytes, expected "
                            f"{PAYLOADS[mtype].size}", "length")
    if any(payload[i:i + n] != bytes(n) for i, n in _PADS.get(mtype, ())):
        raise ProtocolError(f"type 0x{mtype:02X} pad bytes must be zero", "reserved")
    return Frame(mtype, flags, seq, ts, _message(mtype, payload), version, nonce[0] if nonce else 0)


def payload_bytes(frame: bytes) -> bytes:
    """The payload of a well-formed version-2 frame (delimiter stripped), as on the wire."""
    return cobs_decode(frame)[HEADER.size:-CRC_LEN]


def is_estop(fr: Frame) -> bool:
    return fr.type == COMMAND and fr.message.command == CMD_ESTOP
