"""OutSim packets (Live for Speed's motion-simulator UDP output, also emitted by BeamNG.drive) and
the ``t,a_lat[,a_long]`` line format: decoding into the car-frame specific force, and encoding
(for ``tiltmpc replay`` and tests).

OutSim, as LFS documents it (``docs/InSim.txt`` "OutSim - MOTION SIMULATOR SUPPORT", and
``OutSimPack.txt`` for the extended packet); little-endian::

    OutSimPack (OutSim Opts = 0), 64 bytes, 68 with "OutSim ID" set:
        unsigned Time [ms] | OutSimMain | [int ID]
    OutSimPack2 (OutSim Opts != 0): blocks in this order, each present if its Opts bit is set:
        "LFST" (OSO_HEADER 0x01) | int ID (OSO_ID 0x02) | unsigned Time (OSO_TIME 0x04) |
        OutSimMain (OSO_MAIN 0x08) | inputs, drive, distance, wheels (ignored here)
    OutSimMain, 60 bytes: Vector AngVel [rad/s] | float Heading, Pitch, Roll [rad] |
        Vector Accel [m/s^2] | Vector Vel [m/s] | Vec Pos (3 ints, 1 m = 65536)

Frames.  The documentation's note 1 reads "X and Y axes are on the ground, Z is up": Accel is in
the *world* frame, not the car's.  Heading is anticlockwise from above (about Z), Pitch
anticlockwise from the right (about the car's X, which points right), Roll anticlockwise from the
front (about the car's Y, forward); the car's axes are X right, Y forward, Z up, and car-to-world
is ``R = Rz(heading) Rx(pitch) Ry(roll)`` (so a car with heading h faces (-sin h, cos h, 0)).
Gravity: the documentation says nothing of gravity being in Accel, and LFS reports the car's
kinematic acceleration (a car at rest reads 0), so by default it is taken as *not* included and
the specific force is ``f = a - g_vec = a + (0, 0, g)``; ``gravity=included`` in the input URL
is for a sender that already subtracts it.  The car-frame specific force ``R^T f`` is returned
in ISO 8855 axes: longitudinal = car Y (forward), lateral = -car X (y points left).  A steady
left turn at speed v on radius R then reads ``a_lat = +v^2 / R``.

Line format (``udp://``): ASCII lines ``t,a_lat[,a_long]`` in s and m/s^2 (ISO 8855: a_lat
positive to the left, a_long positive forward), one or more per datagram, separated by newlines.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError
from tiltmpc.units import MAX_CAR_ACCEL

OSO_HEADER, OSO_ID, OSO_TIME, OSO_MAIN = 0x01, 0x02, 0x04, 0x08
HEADER = b"LFST"
_MAIN = struct.Struct("<12f3i")          # AngVel(3) Heading Pitch Roll Accel(3) Vel(3) | Pos(3 ints)
_U32, _I32 = struct.Struct("<I"), struct.Struct("<i")
PACK_SIZE = 4 + _MAIN.size               # 64: OutSimPack without ID
DEFAULT_OPTS2 = OSO_HEADER | OSO_ID | OSO_TIME | OSO_MAIN    # assumed for "LFST" packets unless told


#: [rad] the largest |heading|, |pitch|, |roll| read: LFS sends them within +-pi; a sender that does
#: not wrap its heading has 1600 turns (an oval's laps) before a reading is malformed, where the
#: float32 angle still resolves 6e-4 rad
MAX_ANGLE_RAD = 1e4


class PacketError(ValueError):
    """A datagram that is not a usable packet (counted and ignored by the receiver)."""


@dataclass(frozen=True)
class Reading:
    """One decoded sample: sender time and car-frame specific force (ISO 8855)."""

    t: float | None      # [s] sender time (None: the packet carries none; the receive time is used)
    a_lat: float         # [m/s^2] y, positive left
    a_long: float        # [m/s^2] x, positive forward (nan when the sender gives none)


def car_specific_force(accel_world, heading: float, pitch: float, roll: float,
                       gravity_included: bool = False) -> tuple[float, float]:
    """(a_lat, a_long) [m/s^2], ISO 8855, of an OutSim world-frame acceleration (see the module doc)."""
    f = np.asarray(accel_world, float) + (0.0 if gravity_included else np.array([0.0, 0.0, G]))
    ch, sh, cp, sp, cr, sr = (math.cos(heading), math.sin(heading), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    rz = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    ry = np.array([[cr, 0.0, sr], [0.0, 1.0, 0.0], [-sr, 0.0, cr]])
    local = (rz @ rx @ ry).T @ f                 # car axes: X right, Y forward, Z up
    return float(-local[0]), float(local[1])


def _main_offset(n: int, data: bytes, opts: int | None) -> tuple[int, int | None]:
    """(offset of OutSimMain, offset of Time or None) for a datagram of ``n`` bytes."""
    if data[:4] == HEADER:
        o = DEFAULT_OPTS2 if opts is None else opts
        if not o & OSO_MAIN:
            raise PacketError(f"OutSim Opts 0x{o:x} has no OSO_MAIN block: no acceleration in the packet")
        off = 4 + (4 if o & OSO_ID else 0)
        t_off = off if o & OSO_TIME else None
        off += 4 if o & OSO_TIME else 0
        return off, t_off
    if n not in (PACK_SIZE, PACK_SIZE + 4):
        raise PacketError(f"{n}-byte datagram is neither an OutSimPack (64 or 68 bytes) nor starts with 'LFST'")
    return 4, 0


def decode_outsim(data: bytes, opts: int | None = None, gravity_included: bool = False) -> Reading:
    """Decode one OutSim datagram (OutSimPack with or without ID, or OutSimPack2 with "LFST")."""
    n = len(data)
    if n < 4:
        raise PacketError(f"{n}-byte datagram is too short for OutSim")
    off, t_off = _main_offset(n, data, opts)
    if n < off + _MAIN.size:
        raise PacketError(f"{n}-byte OutSim packet ends inside its OutSimMain block (needs {off + _MAIN.size})")
    v = _MAIN.unpack_from(data, off)
    heading, pitch, roll = v[3:6]
    acc = v[6:9]
    if not all(math.isfinite(x) for x in (*acc, heading, pitch, roll)):
        raise PacketError("OutSim packet carries a non-finite acceleration or angle")
    if max(abs(heading), abs(pitch), abs(roll)) > MAX_ANGLE_RAD:
        # a heading of 1e30 rad is no angle (its sine is round-off), whatever a sender's wrapping
        raise PacketError(f"OutSim angle {max(abs(heading), abs(pitch), abs(roll)):.3g} rad exceeds "
                          f"{MAX_ANGLE_RAD:g} rad")
    if max(abs(x) for x in acc) > 50 * G:
        raise PacketError(f"OutSim acceleration {max(abs(x) for x in acc):.3g} m/s^2 exceeds 50 g")
    a_lat, a_long = car_specific_force(acc, heading, pitch, roll, gravity_included)
    if max(abs(a_lat), abs(a_long)) > MAX_CAR_ACCEL:
        raise PacketError(f"OutSim specific force ({a_lat:.3g}, {a_long:.3g}) m/s^2 exceeds any car's "
                          f"{MAX_CAR_ACCEL / G:g} g")
    t = None if t_off is None else _U32.unpack_from(data, t_off)[0] / 1000.0
    return Reading(t, a_lat, a_long)


def encode_outsim(time_ms: int, accel_world, heading: float = 0.0, pitch: float = 0.0, roll: float = 0.0,
                  vel=(0.0, 0.0, 0.0), pos=(0.0, 0.0, 0.0), angvel=(0.0, 0.0, 0.0), header: bool = False,
                  ident: int | None = None) -> bytes:
    """One OutSim datagram: OutSimPack (+ ID), or with ``header`` an OutSimPack2 of Opts
    HEADER | TIME | MAIN (| ID when ``ident`` is given).  ``pos`` in m (sent as 1/65536 m)."""
    fixed = (max(min(int(round(p * 65536)), 2 ** 31 - 1), -2 ** 31) for p in pos)   # wraps in LFS past 32 km
    main = _MAIN.pack(*map(float, angvel), float(heading), float(pitch), float(roll), *map(float, accel_world),
                      *map(float, vel), *fixed)
    t = _U32.pack(int(time_ms) & 0xFFFFFFFF)
    if header:
        return HEADER + (_I32.pack(ident) if ident is not None else b"") + t + main
    return t + main + (_I32.pack(ident) if ident is not None else b"")


def decode_lines(data: bytes) -> tuple[list[Reading], int]:
    """(readings, malformed line count) of a line-format datagram ``t,a_lat[,a_long]`` (SI)."""
    out, bad = [], 0
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        return [], 1
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        parts = line.split(",")
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            bad += 1
            continue
        if len(vals) not in (2, 3) or not all(math.isfinite(x) for x in vals) or max(map(abs, vals[1:])) > MAX_CAR_ACCEL \
                or vals[0] < 0:
            bad += 1
            continue
        out.append(Reading(vals[0], vals[1], vals[2] if len(vals) == 3 else math.nan))
    return out, bad


def encode_line(t: float, a_lat: float, a_long: float | None = None) -> bytes:
    """One line-format record (with its newline)."""
    return (f"{t:.6f},{a_lat:.6f}" + ("" if a_long is None or not math.isfinite(a_long) else f",{a_long:.6f}")
            + "\n").encode("ascii")


def parse_url(url: str):
    """(kind, host, port, options) of ``outsim://HOST:PORT[?opts=HEX&gravity=included]`` or
    ``udp://HOST:PORT``; options: ``opts`` (int or None), ``gravity_included`` (bool)."""
    from urllib.parse import parse_qs, urlsplit

    u = urlsplit(str(url))
    if u.scheme not in ("outsim", "udp"):
        raise ProblemError(f"input {url!r} must be outsim://HOST:PORT or udp://HOST:PORT")
    try:
        port = u.port
    except ValueError:
        port = None
    if not u.hostname or port is None or not 0 < port < 65536:
        raise ProblemError(f"input {url!r} needs a host and a port in 1..65535 (e.g. outsim://127.0.0.1:4123)")
    if u.path not in ("", "/") or u.username is not None or u.password is not None or u.fragment:
        raise ProblemError(f"input {url!r}: a UDP address has no user, path or fragment (outsim://HOST:PORT)")
    q = {k: v[-1] for k, v in parse_qs(u.query).items()}
    unknown = set(q) - {"opts", "gravity"}
    if unknown or (u.scheme == "udp" and q):
        raise ProblemError(f"input {url!r}: unknown options {sorted(unknown or q)}; outsim:// takes opts=HEX "
                           "and gravity=included|excluded, udp:// none")
    opts = None
    if "opts" in q:
        try:
            opts = int(q["opts"], 16)
        except ValueError:
            raise ProblemError(f"input {url!r}: opts={q['opts']!r} must be hexadecimal (LFS 'OutSim Opts')") from None
    grav = q.get("gravity", "excluded")
    if grav not in ("included", "excluded"):
        raise ProblemError(f"input {url!r}: gravity={grav!r} must be 'included' or 'excluded'")
    return u.scheme, u.hostname, port, {"opts": opts, "gravity_included": grav == "included"}
