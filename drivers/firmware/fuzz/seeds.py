"""Seed corpus for fuzz_rx (python seeds.py DIR): for each start state, authentic frame streams
made by drivers/protocol.py (fresh, stale sequence, session reset, ESTOP, another session's
nonce, a version-1 host), so that mutations start deep.

fuzz_rx.c builds its start states with boot key tm_boot_key(1, 0): BOOT is in session 0 (no
frame heard), every other state in session 1 (its first host frame was a session reset)."""
import sys
from pathlib import Path

from tiltmpc_drivers import protocol as p
from tiltmpc_drivers.nonce import Nonces, boot_key

KEY = boot_key(1, 0)


def streams():
    home = 813201e-6
    msgs = [p.Heartbeat(), p.Command(p.CMD_HOME), p.Command(p.CMD_ENABLE), p.Command(p.CMD_ESTOP),
            p.Command(p.CMD_CLEAR_FAULT), p.Command(p.CMD_DISABLE), p.Command(p.CMD_PARK),
            p.Setpoint(velocities=(0.01,) * 6, targets=(home,) * 6),
            p.Setpoint(velocities=(0.2,) * 6, targets=(home,) * 6)]
    for state in range(8):
        k = 0 if state == p.BOOT else 1
        now, old, nxt = (Nonces(KEY, j).current for j in (k, max(k - 1, 0), k + 1))
        for i, m in enumerate(msgs):
            for seq, flags in ((100 + i, 0), (1, 0), (1, p.FLAG_SEQ_RESET), (0, 0)):
                yield bytes([state]) + p.encode(p.Heartbeat(), 99, nonce=now) + p.encode(m, seq, 0, flags, now)
            yield bytes([state]) + p.encode(m, 200 + i, nonce=old)                    # a recorded session
            yield bytes([state]) + p.encode(m, 1, 0, p.FLAG_SEQ_RESET, old)
            yield bytes([state]) + p.encode(m, 300 + i, version=1)                    # a version-1 host
            # a session reset, then the next session's frames
            yield bytes([state]) + p.encode(p.Heartbeat(), 1, 0, p.FLAG_SEQ_RESET, now) + \
                p.encode(m, 2, nonce=nxt) + p.encode(m, 3, nonce=now)
        yield bytes([state]) + b"".join(p.encode(m, 200 + i, nonce=now) for i, m in enumerate(msgs))


if __name__ == "__main__":
    d = Path(sys.argv[1])
    d.mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(streams()):
        (d / f"seed{i:04d}").write_bytes(s)
