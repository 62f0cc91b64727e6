"""Seed corpus for fuzz_rx (python seeds.py DIR): for each start state, authentic frame streams
made by drivers/protocol.py (fresh, stale, reset, ESTOP), so that mutations start deep."""
import sys
from pathlib import Path

from tiltmpc_drivers import protocol as p


def streams():
    home = 813201e-6
    msgs = [p.Heartbeat(), p.Command(p.CMD_HOME), p.Command(p.CMD_ENABLE), p.Command(p.CMD_ESTOP),
            p.Command(p.CMD_CLEAR_FAULT), p.Command(p.CMD_DISABLE), p.Command(p.CMD_PARK),
            p.Setpoint(velocities=(0.01,) * 6, targets=(home,) * 6),
            p.Setpoint(velocities=(0.2,) * 6, targets=(home,) * 6)]
    for state in range(8):
        for k, m in enumerate(msgs):
            for seq, flags in ((100 + k, 0), (1, 0), (1, p.FLAG_SEQ_RESET), (0, 0)):
                yield bytes([state]) + p.encode(p.Heartbeat(), 99) + p.encode(m, seq, 0, flags)
        yield bytes([state]) + b"".join(p.encode(m, 200 + i) for i, m in enumerate(msgs))


if __name__ == "__main__":
    d = Path(sys.argv[1])
    d.mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(streams()):
        (d / f"seed{i:04d}").write_bytes(s)
