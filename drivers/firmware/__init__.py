"""The C controller firmware (drivers/firmware/, see its README.md): build on demand and start.

``start(kind, seed, geometry)`` runs either the host build (the firmware core on this PC, its
hardware the plant of drivers/virtual.py) or the ATmega2560 ELF under the simavr harness; both
print the pty path on their first line, like ``tiltmpc virtual-platform``.
"""
from __future__ import annotations

import math
import shutil
import subprocess
import time
from pathlib import Path

from tiltmpc.errors import TiltMpcError
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry

HERE = Path(__file__).resolve().parent
BUILD = HERE / "build"
KINDS = ("host", "avr")
APT = "apt-get install -y gcc-avr avr-libc simavr libsimavr-dev"
# what each build needs: (file or program, Debian package)
_NEEDS = {
    "host": [("make", "make"), ("cc", "gcc")],
    "avr": [("make", "make"), ("cc", "gcc"), ("avr-gcc", "gcc-avr"), ("/usr/lib/avr/include/avr/io.h", "avr-libc"),
            ("/usr/include/simavr/sim_avr.h", "libsimavr-dev"), ("avr-size", "binutils-avr")],
}
BINARY = {"host": BUILD / "host" / "tiltmpc-fw-host", "avr": BUILD / "sim" / "tiltmpc-fw-sim"}


class FirmwareError(TiltMpcError, RuntimeError):
    """The firmware cannot be built or started (names the missing tool and its package)."""


def missing(kind: str) -> list[tuple[str, str]]:
    """(tool, Debian package) pairs the ``kind`` build needs and this machine lacks."""
    if kind not in KINDS:
        raise FirmwareError(f"firmware {kind!r} is not one of {KINDS}")
    return [(t, pkg) for t, pkg in _NEEDS[kind] if not (Path(t).exists() if t.startswith("/") else shutil.which(t))]


def build(kind: str) -> Path:
    """``make -C drivers/firmware <kind>`` (incremental); returns the program to start."""
    lack = missing(kind)
    if lack:
        pkgs = " ".join(sorted({p for _, p in lack}))
        raise FirmwareError(f"--firmware {kind} needs {', '.join(t for t, _ in lack)} (Debian package(s) {pkgs}; "
                            f"as root: apt-get install -y {pkgs})")
    target = "host" if kind == "host" else "sim"
    r = subprocess.run(["make", "-s", "-C", str(HERE), target], capture_output=True, text=True)
    if r.returncode != 0:
        tail = (r.stderr or r.stdout).strip().splitlines()[-5:]
        raise FirmwareError(f"building the {kind} firmware failed (make -C {HERE} {target}): " + " | ".join(tail))
    return BINARY[kind]


def geometry_args(geometry: PlatformGeometry) -> list[str]:
    """The plant's geometry on the command line of both builds (SI, angles in degrees)."""
    g = geometry
    vals = {"--base-radius": g.base_radius, "--top-radius": g.top_radius,
            "--base-sep-deg": math.degrees(g.base_separation), "--top-sep-deg": math.degrees(g.top_separation),
            "--home-height": g.home_height, "--head-height": g.head_height, "--leg-min": g.leg_min,
            "--leg-max": g.leg_max, "--vmax": g.max_leg_speed}
    return [x for k, v in vals.items() for x in (k, repr(float(v)))]


#: hal/avr/board.h: the calibration block's place and the magic that marks it
EE_CONFIG, EE_MAGIC, EE_CONFIG_SIZE = 0x0000, 0x544D, 24


def eeprom_image(geometry: PlatformGeometry) -> bytes:
    """The board's calibration block (hal/avr/board.h tm_board_config, 24 bytes little-endian):
    magic, leg_min, leg_max, home, park [um] and vmax [um/s], CRC-16/CCITT-FALSE of bytes 0-21;
    the stroke's ends 1 um outside the platform's (the host rounds its targets to 1 um), park
    5 mm above leg_min.  The simavr harness writes the same bytes (sim/harness.c)."""
    import struct

    from ..protocol import crc16
    g = geometry
    body = struct.pack("<Hiiiii", EE_MAGIC, round(g.leg_min * 1e6) - 1, round(g.leg_max * 1e6) + 1,
                       round(g.home_length * 1e6), round((g.leg_min + 0.005) * 1e6), round(g.max_leg_speed * 1e6))
    return body + struct.pack("<H", crc16(body))


def intel_hex(data: bytes, address: int = 0) -> str:
    """``data`` at ``address`` as Intel HEX (16-byte data records and the end record), as
    ``avrdude -U eeprom:w:FILE:i`` reads it."""
    lines = []
    for off in range(0, len(data), 16):
        chunk = data[off:off + 16]
        rec = bytes([len(chunk), (address + off) >> 8 & 0xFF, (address + off) & 0xFF, 0]) + chunk
        lines.append(":" + rec.hex().upper() + f"{(-sum(rec)) & 0xFF:02X}")
    return "\n".join(lines + [":00000001FF"]) + "\n"


def start(kind: str, seed: int = 0, geometry: PlatformGeometry | None = None, extra: list[str] | None = None, timeout: float = 10.0):
    """Build if needed and start the firmware on a pty; returns (process, device path)."""
    from tiltmpc.model.platform_file import load_platform
    prog = build(kind)
    cmd = [str(prog), "--seed", str(int(seed)), *geometry_args(geometry or load_platform()), *(extra or [])]
    if kind == "avr":
        cmd += ["--elf", str(BUILD / "avr" / "tiltmpc-fw.elf")]
        if "--eeprom" not in cmd:        # a board keeps its EEPROM (the nonces' boot counter) across power-ups
            cmd += ["--eeprom", str(BUILD / "sim" / "eeprom.bin")]
    # its own session: a terminal Ctrl-C reaches the driver only (it brings the platform home first)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, start_new_session=True)
    end = time.monotonic() + timeout
    line = ""
    while not line and time.monotonic() < end and proc.poll() is None:
        line = proc.stdout.readline().strip()
    if not line.startswith("/dev/"):
        proc.kill()
        raise FirmwareError(f"the {kind} firmware did not report its device path (got {line!r})")
    return proc, line
