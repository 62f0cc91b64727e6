"""``python -m tiltmpc_drivers.firmware eeprom PLATFORM.toml [--out FILE]``: the board's
calibration block of a platform as Intel HEX, for ``avrdude -U eeprom:w:FILE:i`` (the firmware
runs on the thesis platform's numbers where the block is missing or its CRC is wrong)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tiltmpc.errors import TiltMpcError

from . import EE_CONFIG, eeprom_image, intel_hex


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tiltmpc_drivers.firmware",
                                 description="the controller board's EEPROM calibration of a platform")
    sub = ap.add_subparsers(dest="command", required=True)
    e = sub.add_parser("eeprom", help="write the calibration block as Intel HEX")
    e.add_argument("platform", help="platform name or TOML file")
    e.add_argument("--out", default=None, help="file to write (default: standard output)")
    a = ap.parse_args(argv)
    from tiltmpc.model.platform_file import load_platform
    try:
        text = intel_hex(eeprom_image(load_platform(a.platform)), EE_CONFIG)
    except TiltMpcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if a.out is None:
        sys.stdout.write(text)
    else:
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
