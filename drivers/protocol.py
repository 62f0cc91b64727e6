"""The tiltmpc serial protocol: pure functions over bytes (no I/O, no clocks).

Wire format (drivers/PROTOCOL.md is the normative text)::

    frame   = COBS(body || crc16_be(body)) || 0x00
    body    = header || payload            (little-endian)
    header  = version u8 | type u8 | flags u8 | reserved u8 | seq u32 | timestamp_us u32   (12 bytes)

CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) = ``binascii.crc_hqx(body, 0xFFFF)``,
check value 0x29B1 for b"123456789".  Lengths are sent in micrometres, velocities
in micrometres per second, the accelerometer in milli-g (int32 / int16), so a
firmware never needs floating point to check a setpoint against its stroke.
"""
from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field

import numpy as np

from tiltmpc.errors import TiltMpcError

VERSION = 1
HEADER = struct.Struct("<BBBBII")    # version, type, flags, reserved, seq, timestamp_us
CRC_LEN = 2
MAX_BODY = 128           # longest body any message has (telemetry: 12 + 68) with margin [bytes]
MAX_FRAME = MAX_BODY + CRC_LEN + MAX_BODY // 254 + 2   # longest COBS frame incl. delimiter [bytes]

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

# NAK reasons
NAK_BAD_STATE, NAK_OUT_OF_STROKE, NAK_OVERSPEED, NAK_BAD_VALUE, NAK_UNKNOWN = 1, 2, 3, 4, 5
NAK_REASONS = {NAK_BAD_STATE: "bad_state", NAK_OUT_OF_STROKE: "out_of_stroke",
               NAK_OVERSPEED: "overspeed", NAK_BAD_VALUE: "bad_value", NAK_UNKNOWN: "unknown_type"}

_SETPOINT = struct.Struct("<II6i6i")       # period_us, valid_us, velocity[6] um/s, target[6] um
_COMMAND = struct.Struct("<B3x")
_TELEMETRY = struct.Struct("<BBHIHH6i6i3hxx")   # state, pad, faults, last_seq, rx_rejected,
#                                              rx_replayed, position[6] um, velocity[6] um/s, accel[3] mg
_ACK = struct.Struct("<IB3x")              # acked seq, acked type
_NAK = struct.Struct("<IBB2x")             # refused seq, refused type, reason
# (offset, length) of the pad bytes of each payload: they must be zero on the wire
_PADS = {COMMAND: ((1, 3),), TELEMETRY: ((1, 1), (66, 2)), ACK: ((5, 3),), NAK: ((6, 2),)}
PAYLOADS = {SETPOINT: _SETPOINT, COMMAND: _COMMAND, HEARTBEAT: struct.Struct(""),
            TELEMETRY: _TELEMETRY, ACK: _ACK, NAK: _NAK}
UM = 1e-6                                  # [m] per wire unit of length
MG = 9.80665e-3                            # [m/s^2] per milli-g
_I32 = 2 ** 31 - 1


class ProtocolError(TiltMpcError, ValueError):
    """A frame or message is malformed; ``reason`` is one of REJECT_REASONS."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


REJECT_REASONS = ("cobs", "length", "crc", "version", "reserved", "type", "overlong")
ADMIT_REASONS = ("direction", "replay")    # rejections of a well-formed frame by the receiver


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


_TYPE_OF = {Setpoint: SETPOINT, Command: COMMAND, Heartbeat: HEARTBEAT, Telemetry: TELEMETRY,
            Ack: ACK, Nak: NAK}


def _ints(values, scale: float, name: str, lo: int = -_I32 - 1, hi: int = _I32) -> list[int]:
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
                               *_ints(np.clip(msg.accel, -32.767, 32.767), MG, "accel [m/s^2]", -32767, 32767))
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
                         accel=tuple(x * MG for x in f[18:21]))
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
    """Consistent-overhead byte stuffing: output contains no 0x00."""
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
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


def encode(msg, seq: int, timestamp_us: int = 0, flags: int = 0) -> bytes:
    """One message -> one complete frame including the trailing 0x00 delimiter."""
    mtype = _TYPE_OF.get(type(msg))
    if mtype is None:
        raise ProtocolError(f"cannot encode {type(msg).__name__}", "type")
    body = HEADER.pack(VERSION, mtype, flags & 0xFF, 0, seq & 0xFFFFFFFF, timestamp_us & 0xFFFFFFFF) + _payload(msg)
    return cobs_encode(body + crc16(body).to_bytes(2, "big")) + b"\x00"


def decode(frame: bytes) -> Frame:
    """One frame (without its 0x00 delimiter) -> Frame; raises ProtocolError with a reason.

    Pure: the checks of PROTOCOL.md §1 steps 1-4, in that order.  A frame that passes is
    canonical (re-encoding it gives the same bytes): reserved header byte, unknown flag bits
    and payload pad bytes are all zero."""
    if len(frame) > MAX_FRAME:
        raise ProtocolError(f"frame of {len(frame)} bytes exceeds {MAX_FRAME}", "overlong")
    raw = cobs_decode(frame)
    if len(raw) < HEADER.size + CRC_LEN:
        raise ProtocolError(f"frame body of {len(raw)} bytes is shorter than header + CRC "
                            f"({HEADER.size + CRC_LEN})", "length")
    body, crc = raw[:-CRC_LEN], int.from_bytes(raw[-CRC_LEN:], "big")
    if crc16(body) != crc:
        raise ProtocolError(f"CRC 0x{crc:04X} != computed 0x{crc16(body):04X}", "crc")
    version, mtype, flags, reserved, seq, ts = HEADER.unpack_from(body)
    if version != VERSION:
        raise ProtocolError(f"protocol version {version} is not {VERSION}", "version")
    if reserved or flags & ~KNOWN_FLAGS:
        raise ProtocolError(f"reserved header byte 0x{reserved:02X} / flags 0x{flags:02X} carry bits that "
                            f"must be zero (known flags 0x{KNOWN_FLAGS:02X})", "reserved")
    if mtype not in PAYLOADS:
        raise ProtocolError(f"unknown message type 0x{mtype:02X}", "type")
    payload = body[HEADER.size:]
    if len(payload) != PAYLOADS[mtype].size:
        raise ProtocolError(f"type 0x{mtype:02X} payload is {len(payload)} bytes, expected "
                            f"{PAYLOADS[mtype].size}", "length")
    if any(payload[i:i + n] != bytes(n) for i, n in _PADS.get(mtype, ())):
        raise ProtocolError(f"type 0x{mtype:02X} pad bytes must be zero", "reserved")
    return Frame(mtype, flags, seq, ts, _message(mtype, payload), version)


def is_estop(fr: Frame) -> bool:
    return fr.type == COMMAND and fr.message.command == CMD_ESTOP


@dataclass(frozen=True)
class Admission:
    """What a receiver does with one well-formed frame (:func:`admit`)."""

    act: bool                # act on the frame
    reason: str | None       # rejection reason ("direction" | "replay") when not acted on
    last_seq: int | None     # the sequence baseline after this frame
    lost: int = 0            # frames skipped by this one's sequence number
    reset: bool = False      # an earlier numbering was restarted by this frame
    unsequenced: bool = False  # acted on outside the sequence rule (an ESTOP), baseline unchanged


def admit(fr: Frame, accepts: frozenset, last_seq: int | None, reset_allowed: bool) -> Admission:
    """The receiver's decision on a decoded frame (PROTOCOL.md §1 steps 5-6); pure.

    A rejected frame returns ``last_seq`` unchanged: no rejected frame moves the baseline.
    An ESTOP that fails only the sequence rule is still acted on (stopping is always safe),
    without moving the baseline."""
    if fr.type not in accepts:
        return Admission(False, "direction", last_seq)
    restart = bool(fr.flags & FLAG_SEQ_RESET) and reset_allowed
    base = None if restart else last_seq
    if base is not None and fr.seq <= base:
        if is_estop(fr):
            return Admission(True, None, last_seq, unsequenced=True)
        return Admission(False, "replay", last_seq)
    return Admission(True, None, fr.seq, 0 if base is None else fr.seq - base - 1,
                     reset=restart and last_seq is not None)


@dataclass
class Decoder:
    """Streaming receiver: bytes in, admitted frames out; counts every rejection.

    ``accepts`` is the set of types of the other side (FROM_HOST on a controller,
    FROM_CONTROLLER on a host).  :meth:`chunks` does the framing only; :meth:`admit` decodes
    and judges one frame and is the only method that changes the baseline ``last_seq`` -
    and only for a frame it accepts.  Gaps are counted as ``lost``; ESTOPs acted on outside
    the sequence rule as ``unsequenced``.
    """

    accepts: frozenset
    buffer: bytearray = field(default_factory=bytearray)
    last_seq: int | None = None
    accepted: int = 0
    lost: int = 0
    rejected: dict = field(default_factory=lambda: {r: 0 for r in (*REJECT_REASONS, *ADMIT_REASONS)})
    resets: int = 0
    unsequenced: int = 0

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def chunks(self, data: bytes) -> list[bytes]:
        """Complete frames (delimiter stripped) found after adding ``data`` to the buffer."""
        out = []
        self.buffer += data
        while True:
            i = self.buffer.find(0)
            if i < 0:
                if len(self.buffer) > MAX_FRAME:      # garbage without delimiter: drop, count once
                    self.rejected["overlong"] += 1
                    self.buffer.clear()
                return out
            chunk = bytes(self.buffer[:i])
            del self.buffer[:i + 1]
            if chunk:                                  # idle delimiters are allowed
                out.append(chunk)

    def admit(self, chunk: bytes, reset_allowed: bool = True) -> Frame | None:
        """Decode and judge one frame; the Frame if it is to be acted on, else None (counted)."""
        try:
            fr = decode(chunk)
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            return None
        a = admit(fr, self.accepts, self.last_seq, reset_allowed)
        if not a.act:
            self.rejected[a.reason] += 1
            return None
        self.last_seq = a.last_seq
        self.accepted += 1
        self.lost += a.lost
        self.resets += a.reset
        self.unsequenced += a.unsequenced
        return fr

    def feed(self, data: bytes, reset_allowed: bool = True) -> list[Frame]:
        """All frames of ``data`` admitted with the same ``reset_allowed`` (a host's receiver)."""
        return [fr for fr in (self.admit(c, reset_allowed) for c in self.chunks(data)) if fr is not None]


def counters(dec: Decoder) -> dict:
    return {"accepted": dec.accepted, "lost": dec.lost, "resets": dec.resets, "unsequenced": dec.unsequenced,
            **{f"rejected_{k}": v for k, v in dec.rejected.items()}}
