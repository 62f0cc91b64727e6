"""Shared test vectors: frames and the decoder outcomes drivers/protocol.py gives them, written
to text files the C unit tests read (``python gen_vectors.py OUTDIR``).  Deterministic (seeded).

decode.txt, one frame per line (COBS bytes without the delimiter)::

    <hex> ok <type> <flags> <seq> <timestamp_us> <payload hex | ->
    <hex> reject <reason>

stream.txt, one byte stream per line, fed byte by byte to a receiver that allows a sequence
reset (drivers.protocol.Decoder, controller not moving)::

    <hex> <accepted> <lost> <resets> <last_seq> <cobs> <length> <crc> <version> <reserved> <type>
          <overlong> <direction> <replay>

(a controller's receiver: ``Decoder(FROM_HOST)``, so frames of the controller's own direction
are rejected as ``direction``).
"""
from __future__ import annotations

import random
import sys
from pathlib import Path

from tiltmpc_drivers import protocol as p

REASONS = ("cobs", "length", "crc", "version", "reserved", "type", "overlong", "direction", "replay")


def _frame(body: bytes) -> bytes:
    """COBS frame (no delimiter) of an arbitrary body with a correct CRC."""
    return p.cobs_encode(body + p.crc16(body).to_bytes(2, "big"))


def messages(rng: random.Random):
    i32 = lambda lo=-2 ** 31, hi=2 ** 31 - 1: rng.randint(lo, hi)
    yield p.Heartbeat()
    for c in range(0, 9):
        yield p.Command(c)
    for _ in range(30):
        yield p.Setpoint(velocities=tuple(rng.uniform(-0.2, 0.2) for _ in range(6)),
                         targets=tuple(rng.uniform(0.0, 2.0) for _ in range(6)),
                         period=rng.uniform(1e-6, 2.0), valid=rng.uniform(1e-6, 2.0))
    for _ in range(20):
        yield p.Telemetry(state=rng.randint(0, 7), faults=rng.randint(0, 0x7F), last_seq=i32(0),
                          rx_rejected=rng.randint(0, 70000), rx_replayed=rng.randint(0, 70000),
                          positions=tuple(rng.uniform(-1, 1) for _ in range(6)),
                          velocities=tuple(rng.uniform(-1, 1) for _ in range(6)),
                          accel=tuple(rng.uniform(-40, 40) for _ in range(3)))
        yield p.Ack(i32(0), rng.randint(0, 255))
        yield p.Nak(i32(0), rng.randint(0, 255), rng.randint(0, 255))


def outcome(raw: bytes) -> str:
    try:
        fr = p.decode(raw)
    except p.ProtocolError as exc:
        return f"reject {exc.reason}"
    payload = p.cobs_decode(raw)[12:-2]
    return f"ok {fr.type} {fr.flags} {fr.seq} {fr.timestamp_us} {payload.hex() or '-'}"


def decode_cases(rng: random.Random):
    good = []
    for m in messages(rng):
        good.append(p.encode(m, rng.randint(0, 2 ** 32 - 1), rng.randint(0, 2 ** 32 - 1),
                             rng.choice((0, p.FLAG_SEQ_RESET)))[:-1])
    yield from good
    for f in good[:3] + good[10:12] + good[-3:]:           # every bit flip and truncation
        for i in range(len(f)):
            for bit in range(8):
                bad = bytearray(f)
                bad[i] ^= 1 << bit
                yield bytes(bad).split(b"\x00")[0] if 0 in bad else bytes(bad)
        for n in range(len(f)):
            yield f[:n] if n else b"\x01"
    hdr = lambda v=1, t=p.HEARTBEAT, fl=0, res=0: bytes([v, t, fl, res]) + bytes(8)
    for v in (0, 2, 255):
        yield _frame(hdr(v=v))                             # version
    for t in (0x00, 0x04, 0x7F, 0x80, 0x84, 0xFF):
        yield _frame(hdr(t=t))                             # unknown type
    yield _frame(hdr(t=p.SETPOINT) + bytes(55))            # payload one byte short
    yield _frame(hdr(t=p.COMMAND) + bytes(5))              # one byte long
    yield _frame(hdr() + b"\x01")
    yield _frame(hdr(res=1))                               # reserved header byte
    yield _frame(hdr(fl=0x02))                             # undefined flag bit
    yield _frame(hdr(t=p.COMMAND) + bytes([6, 0, 1, 0]))   # pad byte
    yield _frame(hdr(t=p.COMMAND) + bytes([6, 0, 0, 0]))   # ESTOP, all zero: ok
    yield bytes([5, 1, 2])                                 # block overruns the frame
    yield b"\x55" * (p.MAX_FRAME + 1)                      # overlong
    yield b"\x55" * p.MAX_FRAME                            # longest allowed, garbage -> cobs
    for _ in range(600):
        n = rng.choice((rng.randint(1, 20), rng.randint(14, 90), rng.randint(1, 140)))
        yield bytes(rng.randint(1, 255) for _ in range(n))


def stream_cases(rng: random.Random):
    hb = lambda s, fl=0: p.encode(p.Heartbeat(), s, 0, fl)
    yield hb(1) + hb(2) + hb(2) + hb(1) + hb(5) + b"\x00\x00"
    yield hb(100) + hb(1, p.FLAG_SEQ_RESET) + hb(2) + hb(2)
    yield b"\x55" * 200 + b"\x00" + hb(7) + b"\x13" * 140 + hb(8)
    for _ in range(300):
        parts, seq = [], rng.randint(1, 1000)
        for _ in range(rng.randint(1, 12)):
            k = rng.random()
            if k < 0.5:
                seq = max(seq + rng.randint(-3, 3), 0)
                # no COMMAND: it would move the C controller's state (HOME), and with it the
                # reset rule, which protocol.Decoder here does not model
                m = rng.choice((p.Heartbeat(), p.Setpoint(velocities=(0.01,) * 6, targets=(0.8,) * 6),
                                p.Ack(seq, 2)))              # an ACK: the controller's own direction
                parts.append(p.encode(m, seq, rng.randint(0, 9), rng.choice((0, 0, 0, p.FLAG_SEQ_RESET))))
            elif k < 0.7:
                f = bytearray(p.encode(p.Heartbeat(), seq + 1))
                f[rng.randrange(len(f) - 1)] ^= 1 << rng.randrange(8)
                parts.append(bytes(f))
            elif k < 0.9:
                parts.append(bytes(rng.randint(0, 255) for _ in range(rng.randint(0, 40))))
            else:
                parts.append(b"\x00" * rng.randint(1, 3))
        yield b"".join(parts)


def stream_outcome(data: bytes) -> str:
    dec = p.Decoder(p.FROM_HOST)
    for b in data:                                         # byte by byte, like a UART
        dec.feed(bytes([b]), reset_allowed=True)
    r = dec.rejected
    return " ".join(str(x) for x in (dec.accepted, dec.lost, dec.resets, dec.last_seq or 0, *(r[k] for k in REASONS)))


def main(out: str) -> None:
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    rng = random.Random(20261215)
    lines = [f"{raw.hex() or '-'} {outcome(raw)}" for raw in decode_cases(rng)]
    (d / "decode.txt").write_text("\n".join(lines) + "\n")
    streams = list(stream_cases(rng))
    (d / "stream.txt").write_text("\n".join(f"{s.hex()} {stream_outcome(s)}" for s in streams) + "\n")
    print(f"{len(lines)} decode vectors, {len(streams)} stream vectors -> {d}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "build/vectors")
