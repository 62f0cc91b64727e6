"""Shared test vectors: frames and the decoder outcomes drivers/protocol.py and drivers/receiver.py give them, written
to text files the C unit tests read (``python gen_vectors.py [OUTDIR]``, default the committed
drivers/firmware/tests/vectors/; tests/test_firmware.py checks they are up to date).
Deterministic (seeded).

decode.txt, one frame per line (COBS bytes without the delimiter)::

    <hex> ok <type> <flags> <seq> <timestamp_us> <nonce> <payload hex | ->
    <hex> reject <reason>                      (reject version: + <version> <type> <seq> of the frame)

stream.txt, one byte stream per line, fed byte by byte to a controller's receiver that allows a
session reset (drivers.receiver.Decoder with drivers.nonce.Nonces(key), controller not moving)::

    <key> <hex> <accepted> <lost> <resets> <last_seq> <nonce at the end> <cobs> <length> <crc>
          <version> <reserved> <type> <overlong> <direction> <nonce> <replay>

(``Decoder(FROM_HOST)``: frames of the controller's own direction are rejected as ``direction``).

nonce.txt: ``<boot_counter> <entropy> <key> <nonce 0> ... <nonce 7>``: the boot key and the first
eight session nonces of a power-up (drivers/nonce.py).
"""
from __future__ import annotations

import random
import sys
from pathlib import Path

from tiltmpc_drivers import protocol as p
from tiltmpc_drivers import receiver as rx
from tiltmpc_drivers.nonce import Nonces, boot_key

REASONS = ("cobs", "length", "crc", "version", "reserved", "type", "overlong", "direction", "nonce", "replay")
HERE = Path(__file__).resolve().parent / "vectors"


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
                          accel=tuple(rng.uniform(-40, 40) for _ in range(3)), rx_nonce=rng.randint(0, 70000))
        yield p.Ack(i32(0), rng.randint(0, 255))
        yield p.Nak(i32(0), rng.randint(0, 255), rng.randint(0, 255))


def outcome(raw: bytes) -> str:
    try:
        fr = p.decode(raw)
    except p.ProtocolError as exc:
        return f"reject {exc.reason}" + (" %d %d %d" % exc.header if exc.header else "")
    return f"ok {fr.type} {fr.flags} {fr.seq} {fr.timestamp_us} {fr.nonce} {p.payload_bytes(raw).hex() or '-'}"


def _flips(f: bytes):
    """Every single-bit flip (cut at a zero byte it makes) and every truncation of a frame."""
    for i in range(len(f)):
        for bit in range(8):
            bad = bytearray(f)
            bad[i] ^= 1 << bit
            yield bytes(bad).split(b"\x00")[0] if 0 in bad else bytes(bad)
    for n in range(len(f)):
        yield f[:n] if n else b"\x01"


def decode_cases(rng: random.Random):
    u32 = lambda: rng.randint(0, 2 ** 32 - 1)
    good = [p.encode(m, u32(), u32(), rng.choice((0, p.FLAG_SEQ_RESET)), u32())[:-1] for m in messages(rng)]
    yield from good
    for f in good[:3] + good[10:12] + good[-3:]:
        yield from _flips(f)
    for m in (p.Heartbeat(), p.Command(p.CMD_HOME), p.Command(p.CMD_ESTOP)):     # version-1 hosts' frames
        yield p.encode(m, u32(), u32(), rng.choice((0, p.FLAG_SEQ_RESET)), version=1)[:-1]
    hdr = lambda v=2, t=p.HEARTBEAT, fl=0, res=0: bytes([v, t, fl, res]) + bytes(12)
    for v in (0, 1, 3, 255):
        yield _frame(hdr(v=v))                             # version (1: a v1 header + 4 bytes)
    yield _frame(bytes([1, p.HEARTBEAT, 0, 0]) + bytes(8))  # a v1 HEARTBEAT: the shortest frame
    yield _frame(bytes([2, p.HEARTBEAT, 0, 0]) + bytes(8))  # a v2 header cut to 12 bytes: length
    yield _frame(bytes([2, p.HEARTBEAT, 0, 0]) + bytes(7))  # shorter than any header: length
    for t in (0x00, 0x04, 0x7F, 0x80, 0x84, 0xFF):
        yield _frame(hdr(t=t))                             # unknown type
    yield _frame(hdr(t=p.SETPOINT) + bytes(55))            # payload one byte short
    yield _frame(hdr(t=p.COMMAND) + bytes(5))              # one byte long
    yield _frame(hdr() + b"\x01")
    yield _frame(hdr(res=1))                               # reserved header byte
    yield _frame(hdr(fl=0x02))                             # undefined flag bit
    yield _frame(hdr(t=p.COMMAND) + bytes([6, 0, 1, 0]))   # pad byte
    yield _frame(hdr(t=p.COMMAND) + bytes([6, 0, 0, 0]))   # ESTOP, all zero: ok
    yield _frame(hdr(t=p.TELEMETRY) + bytes([0, 1]) + bytes(66))   # telemetry pad byte
    yield bytes([5, 1, 2])                                 # block overruns the frame
    yield b"\x55" * (p.MAX_FRAME + 1)                      # overlong
    yield b"\x55" * p.MAX_FRAME                            # longest allowed, garbage -> cobs
    for _ in range(600):
        n = rng.choice((rng.randint(1, 20), rng.randint(14, 90), rng.randint(1, 140)))
        yield bytes(rng.randint(1, 255) for _ in range(n))


def _stream(rng: random.Random, key: int) -> bytes:
    """One byte stream; each host frame echoes the nonce the receiver holds at that point (as a
    live host does), a stale one (a replay across sessions) or a random one."""
    track = rx.Decoder(p.FROM_HOST, nonces=Nonces(key))
    parts, seq, old = [], rng.randint(1, 1000), [track.nonce]

    def add(b: bytes):
        parts.append(b)
        before = track.nonce
        track.feed(b, reset_allowed=True)
        if track.nonce != before:
            old.append(track.nonce)

    for _ in range(rng.randint(1, 12)):
        k = rng.random()
        nonce = rng.choice([track.nonce] * 6 + [rng.choice(old), rng.randint(0, 2 ** 32 - 1)])
        if k < 0.5:
            seq = max(seq + rng.randint(-3, 3), 0)
            # no COMMAND: it would move the C controller's state (HOME), and with it the
            # reset rule, which protocol.Decoder here does not model
            m = rng.choice((p.Heartbeat(), p.Setpoint(velocities=(0.01,) * 6, targets=(0.8,) * 6),
                            p.Ack(seq, 2)))              # an ACK: the controller's own direction
            add(p.encode(m, seq, rng.randint(0, 9), rng.choice((0, 0, 0, p.FLAG_SEQ_RESET)), nonce))
        elif k < 0.6:
            add(p.encode(p.Heartbeat(), seq + 1, 0, rng.choice((0, p.FLAG_SEQ_RESET)), version=1))
        elif k < 0.75:
            f = bytearray(p.encode(p.Heartbeat(), seq + 1, nonce=nonce))
            f[rng.randrange(len(f) - 1)] ^= 1 << rng.randrange(8)
            add(bytes(f))
        elif k < 0.9:
            add(bytes(rng.randint(0, 255) for _ in range(rng.randint(0, 40))))
        else:
            add(b"\x00" * rng.randint(1, 3))
    return b"".join(parts)


def stream_cases(rng: random.Random):
    key = 0x2545F491
    n = Nonces(key).current
    n1 = Nonces(key, 1).current
    hb = lambda s, fl=0, nonce=n: p.encode(p.Heartbeat(), s, 0, fl, nonce)
    yield key, hb(1) + hb(2) + hb(2) + hb(1) + hb(5) + b"\x00\x00"
    yield key, hb(100) + hb(1, p.FLAG_SEQ_RESET) + hb(2) + hb(2, nonce=n1) + hb(1, p.FLAG_SEQ_RESET)
    yield key, b"\x55" * 200 + b"\x00" + hb(7) + b"\x13" * 140 + hb(8)
    for _ in range(300):
        key = rng.randint(0, 2 ** 32 - 1)
        yield key, _stream(rng, key)


def stream_outcome(key: int, data: bytes) -> str:
    dec = rx.Decoder(p.FROM_HOST, nonces=Nonces(key))
    for b in data:                                         # byte by byte, like a UART
        dec.feed(bytes([b]), reset_allowed=True)
    r = dec.rejected
    return " ".join(str(x) for x in (dec.accepted, dec.lost, dec.resets, dec.last_seq or 0, dec.nonce,
                                     *(r[k] for k in REASONS)))


def nonce_cases(rng: random.Random):
    cases = [(1, 0), (0, 0), (2 ** 32 - 1, 0), (7, 0xDEADBEEF)] + \
        [(rng.randint(0, 2 ** 32 - 1), rng.randint(0, 2 ** 32 - 1)) for _ in range(20)]
    for boots, entropy in cases:
        n = Nonces(boot_key(boots, entropy))
        yield [boots, entropy, n.key, n.current] + [n.advance() for _ in range(7)]


def files() -> dict[str, str]:
    """File name -> text of every vector file."""
    rng = random.Random(20261215)
    dec = "\n".join(f"{raw.hex() or '-'} {outcome(raw)}" for raw in decode_cases(rng)) + "\n"
    streams = "\n".join(f"{k} {s.hex()} {stream_outcome(k, s)}" for k, s in stream_cases(rng)) + "\n"
    nonces = "\n".join(" ".join(map(str, row)) for row in nonce_cases(rng)) + "\n"
    return {"decode.txt": dec, "stream.txt": streams, "nonce.txt": nonces}


def main(out: str | None = None) -> None:
    d = Path(out) if out else HERE
    d.mkdir(parents=True, exist_ok=True)
    for name, text in files().items():
        (d / name).write_text(text)
        print(f"{name}: {text.count(chr(10))} vectors -> {d}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
