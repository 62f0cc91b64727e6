"""drivers.protocol: byte literals annotated field by field, fuzzing, rejection counters."""
import binascii
import struct

import pytest
from hypothesis import given, settings, strategies as st

from tiltmpc_drivers import protocol as p
from tiltmpc_drivers import receiver as rx


def test_crc_check_value():
    # CRC-16/CCITT-FALSE catalogue check value (reveng.sourceforge.io/crc-catalogue)
    assert p.crc16(b"123456789") == 0x29B1 == binascii.crc_hqx(b"123456789", 0xFFFF)


def test_cobs_wikipedia_examples():
    # examples of the COBS article (Cheshire & Baker 1999 / Wikipedia)
    assert p.cobs_encode(b"\x00") == b"\x01\x01"
    assert p.cobs_encode(b"\x00\x00") == b"\x01\x01\x01"
    assert p.cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert p.cobs_encode(b"\x11\x00\x00\x00") == b"\x02\x11\x01\x01\x01"
    data = bytes(range(1, 256))              # 255 non-zero bytes: one 0xFF block then a short one
    enc = p.cobs_encode(data)
    assert enc[0] == 0xFF and enc[255] == 0x02 and 0 not in enc
    assert p.cobs_decode(enc) == data


HEARTBEAT_FRAME = bytes([
    0x03, 0x02, 0x03,        # COBS code 3: version=2, type=0x03 HEARTBEAT, then a zero (flags=0)
    0x01,                    # code 1: zero (reserved byte)
    0x02, 0x01,              # code 2: seq byte0 = 0x01, then zero (seq byte1)
    0x01,                    # zero (seq byte2)
    0x01,                    # zero (seq byte3) -> seq = 1
    0x0B, 0x04, 0x03, 0x02, 0x01,   # code 11: timestamp_us = 0x01020304 (LE),
    0x44, 0x33, 0x22, 0x11,  # nonce = 0x11223344 (LE),
    0x66, 0xC1,              # CRC-16 0x66C1 of the 16-byte header, big-endian
    0x00,                    # delimiter
])


def test_heartbeat_literal():
    assert p.encode(p.Heartbeat(), seq=1, timestamp_us=0x01020304, nonce=0x11223344) == HEARTBEAT_FRAME
    assert p.crc16(bytes([2, 3, 0, 0, 1, 0, 0, 0, 4, 3, 2, 1, 0x44, 0x33, 0x22, 0x11])) == 0x66C1
    fr = p.decode(HEARTBEAT_FRAME[:-1])
    assert (fr.version, fr.type, fr.flags, fr.seq, fr.timestamp_us, fr.nonce) == \
        (2, p.HEARTBEAT, 0, 1, 0x01020304, 0x11223344)
    assert fr.message == p.Heartbeat()


def test_command_literal():
    frame = bytes([
        0x04, 0x02, 0x02, 0x01,  # code 4: version=2, type=0x02 COMMAND, flags=0x01 SEQ_RESET; zero (reserved)
        0x07, 0x0D, 0x0C, 0x0B, 0x0A,  # code 7: seq = 0x0A0B0C0D (LE),
        0xE8, 0x03,              # timestamp_us = 1000 = 0x03E8 (LE), then zero
        0x01,                    # zero (timestamp byte 3)
        0x02, 0x01,              # code 2: nonce byte0 = 0x01, then zero (nonce byte1)
        0x04, 0xFE, 0xCA,        # code 4: nonce = 0xCAFE0001 (LE),
        0x03,                    # command = 3 (HOME), then zero (pad)
        0x01, 0x01,              # zeros (pad, pad)
        0x03, 0x61, 0x35,        # code 3: CRC 0x6135 big-endian
        0x00,                    # delimiter
    ])
    assert p.encode(p.Command(p.CMD_HOME), seq=0x0A0B0C0D, timestamp_us=1000, flags=p.FLAG_SEQ_RESET,
                    nonce=0xCAFE0001) == frame
    fr = p.decode(frame[:-1])
    assert fr.flags == p.FLAG_SEQ_RESET and fr.seq == 0x0A0B0C0D and fr.message == p.Command(p.CMD_HOME)
    assert fr.nonce == 0xCAFE0001


def test_setpoint_wire_integers():
    sp = p.Setpoint(velocities=(0.001, -0.001, 0, 0, 0, 0.1), targets=(0.8132,) * 6, period=0.05, valid=0.15)
    frame = p.encode(sp, seq=5, timestamp_us=0)
    body = p.cobs_decode(frame[:-1])
    assert len(body) == 16 + 56 + 2                      # header + payload + CRC
    f = struct.unpack("<BBBxIII" "II6i6i", body[:-2])  # header, then payload
    assert f[:6] == (2, 0x01, 0, 5, 0, 0)                  # version, SETPOINT, flags, seq, timestamp, nonce
    f = f[1:]
    assert f[5:7] == (50_000, 150_000)                     # period, valid [us]
    assert f[7:13] == (1000, -1000, 0, 0, 0, 100_000)      # velocities [um/s]
    assert f[13:19] == (813_200,) * 6                      # targets [um]
    back = p.decode(frame[:-1]).message
    assert back.targets == pytest.approx(sp.targets, abs=1e-6) and back.valid == pytest.approx(0.15)


def test_telemetry_roundtrip_and_accel_clip():
    t = p.Telemetry(state=p.RUNNING, faults=p.F_WATCHDOG | p.F_ENDSTOP, last_seq=77, rx_rejected=3,
                    rx_replayed=1, positions=(0.8,) * 6, velocities=(0.01, 0, 0, 0, 0, -0.01),
                    accel=(0.0, 1.0, 40.0))           # 40 m/s^2 saturates the int16 mg field
    back = p.decode(p.encode(t, seq=9)[:-1]).message
    assert back.state == p.RUNNING and back.faults == 0b11 and back.last_seq == 77
    assert back.accel[1] == pytest.approx(1.0, abs=p.MG / 2)
    assert back.accel[2] == pytest.approx(32.767, abs=p.MG)


def test_encode_rejects_unrepresentable():
    with pytest.raises(p.ProtocolError, match="targets"):
        p.encode(p.Setpoint(velocities=(0,) * 6, targets=(float("nan"),) * 6), seq=1)
    with pytest.raises(p.ProtocolError, match="targets"):
        p.encode(p.Setpoint(velocities=(0,) * 6, targets=(-0.1,) * 6), seq=1)


def _frames():
    return [p.encode(p.Setpoint(velocities=(0.01, -0.02, 0, 0, 0.003, 0), targets=(0.81,) * 6), seq=3),
            HEARTBEAT_FRAME,
            p.encode(p.Telemetry(4, 0, 1, 0, 0, (0.8,) * 6, (0,) * 6, (0, 0, 9.8)), seq=2)]


def test_every_single_bit_flip_and_truncation_is_rejected():
    # exhaustive, deterministic: every bit of every byte (except the delimiter) of three frames
    for frame in _frames():
        good = frame[:-1]
        for i in range(len(good)):
            for bit in range(8):
                bad = bytearray(good)
                bad[i] ^= 1 << bit
                with pytest.raises(p.ProtocolError):
                    p.decode(bytes(bad).split(b"\x00")[0] if 0 in bad else bytes(bad))
        for n in range(len(good)):
            with pytest.raises(p.ProtocolError):
                p.decode(good[:n])


def test_decoder_counts_corrupt_truncated_replayed_and_lost():
    dec = rx.Decoder(p.FROM_HOST)
    f1 = p.encode(p.Heartbeat(), seq=1)
    f2 = p.encode(p.Heartbeat(), seq=2)
    f5 = p.encode(p.Heartbeat(), seq=5)
    corrupt = bytearray(p.encode(p.Heartbeat(), seq=3))
    corrupt[8] ^= 0x10
    stream = f1 + f2[:7] + b"\x00" + bytes(corrupt) + f2 + f2 + f1 + f5 + b"\x00\x00"
    frames = dec.feed(stream[:10]) + dec.feed(stream[10:])      # split mid-frame on purpose
    assert [f.seq for f in frames] == [1, 2, 5]
    assert dec.rejected["replay"] == 2           # second f2 and the late f1
    assert dec.rejected["crc"] + dec.rejected["cobs"] + dec.rejected["length"] == 2   # truncated + corrupt
    assert dec.lost == 2                          # seq 3 and 4 never accepted
    assert rx.counters(dec)["accepted"] == 3


def test_seq_reset_only_when_allowed():
    dec = rx.Decoder(p.FROM_HOST)
    dec.feed(p.encode(p.Heartbeat(), seq=100))
    reset = p.encode(p.Heartbeat(), seq=1, flags=p.FLAG_SEQ_RESET)
    assert dec.feed(reset, reset_allowed=False) == []
    assert dec.rejected["replay"] == 1
    assert [f.seq for f in dec.feed(reset, reset_allowed=True)] == [1]
    assert dec.resets == 1


def test_garbage_without_delimiter_is_bounded():
    dec = rx.Decoder(p.FROM_HOST)
    dec.feed(b"\x55" * (p.MAX_FRAME + 1))
    assert dec.rejected["overlong"] == 1 and len(dec.buffer) == 0


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_decode_random_bytes(data):
    try:
        fr = p.decode(data)
    except p.ProtocolError as exc:
        assert exc.reason in p.REJECT_REASONS
        return
    # accepted only if it is a genuine frame: re-encoding gives the same bytes
    assert p.encode(fr.message, fr.seq, fr.timestamp_us, fr.flags, fr.nonce)[:-1] == data


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=60), max_size=8), st.integers(0, 2))
def test_fuzz_stream_garbage_around_valid_frames(garbage, which):
    frame = _frames()[which]
    dec = rx.Decoder(p.FROM_HOST | p.FROM_CONTROLLER)
    stream = b"\x00".join(garbage) + b"\x00" + frame + b"".join(garbage)
    out = dec.feed(stream)
    assert len(out) >= 1 and any(f.message == p.decode(frame[:-1]).message for f in out)
    for f in out:   # nothing but genuine frames comes out
        assert p.encode(f.message, f.seq, f.timestamp_us, f.flags, f.nonce) in stream


# -- the receiver's decision: no rejected frame changes any state but the counters ----------
def _raw(mtype, payload=b"", seq=1, flags=0, reserved=0, version=2, nonce=0):
    body = struct.pack("<BBBBIII", version, mtype, flags, reserved, seq, 0, nonce) + payload
    return p.cobs_encode(body + p.crc16(body).to_bytes(2, "big"))


def test_decode_rejects_nonzero_reserved_header_flags_and_pads():
    assert p.decode(_raw(p.HEARTBEAT)).message == p.Heartbeat()
    for kw, payload in (({"reserved": 1}, b""), ({"flags": 0x02}, b""), ({"flags": 0x81}, b"")):
        with pytest.raises(p.ProtocolError) as e:
            p.decode(_raw(p.HEARTBEAT, payload, **kw))
        assert e.value.reason == "reserved"
    with pytest.raises(p.ProtocolError, match="pad") as e:
        p.decode(_raw(p.COMMAND, bytes([p.CMD_ESTOP, 0, 1, 0])))
    assert e.value.reason == "reserved"
    with pytest.raises(p.ProtocolError) as e:            # the version is checked first
        p.decode(_raw(p.HEARTBEAT, version=3, reserved=1))
    assert e.value.reason == "version"


def _state(dec):
    return (dec.last_seq, dec.accepted, dec.lost, dec.resets, dec.unsequenced, bytes(dec.buffer))


def test_admit_is_pure_and_rejections_keep_the_baseline():
    tel = p.Telemetry(4, 0, 1, 0, 0, (0.8,) * 6, (0,) * 6, (0, 0, 9.8))
    hb = lambda seq, **kw: p.decode(p.encode(p.Heartbeat(), seq, **kw)[:-1])
    a = rx.admit(p.decode(p.encode(tel, 0xFFFFFFF0)[:-1]), p.FROM_HOST, 7, True)
    assert (a.act, a.reason, a.last_seq) == (False, "direction", 7)
    assert rx.admit(hb(7), p.FROM_HOST, 7, True) == rx.Admission(False, "replay", 7)
    assert rx.admit(hb(10), p.FROM_HOST, 7, True) == rx.Admission(True, None, 10, lost=2)
    assert rx.admit(hb(1, flags=p.FLAG_SEQ_RESET), p.FROM_HOST, 7, False) == rx.Admission(False, "replay", 7)
    assert rx.admit(hb(1, flags=p.FLAG_SEQ_RESET), p.FROM_HOST, 7, True) == rx.Admission(True, None, 1, reset=True, restart=True)
    assert rx.admit(hb(3), p.FROM_HOST, None, False) == rx.Admission(True, None, 3)   # first frame: baseline
    estop = p.decode(p.encode(p.Command(p.CMD_ESTOP), 2)[:-1])
    assert rx.admit(estop, p.FROM_HOST, 7, False) == rx.Admission(True, None, 7, unsequenced=True)
    home = p.decode(p.encode(p.Command(p.CMD_HOME), 2)[:-1])
    assert rx.admit(home, p.FROM_HOST, 7, False) == rx.Admission(False, "replay", 7)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([p.HEARTBEAT, p.COMMAND, p.TELEMETRY, 0x7F]),
                          st.integers(0, 2 ** 32 - 1), st.integers(0, 255), st.integers(0, 255)),
                max_size=12))
def test_fuzz_rejected_frames_never_move_the_decoder(frames):
    # a stream of arbitrary header fields: each frame either is accepted (and then its seq is the new
    # baseline, or it is an ESTOP), or only a rejection counter moves
    dec = rx.Decoder(p.FROM_HOST)
    dec.feed(p.encode(p.Heartbeat(), 1000))
    payloads = {p.HEARTBEAT: b"", p.COMMAND: bytes([p.CMD_ESTOP, 0, 0, 0]), 0x7F: b"",
                p.TELEMETRY: p.encode(p.Telemetry(4, 0, 1, 0, 0, (0.8,) * 6, (0,) * 6, (0, 0, 9.8)), 1)}
    for mtype, seq, flags, reserved in frames:
        pl = payloads[mtype]
        if mtype == p.TELEMETRY:
            pl = p.payload_bytes(pl[:-1])
        before, rej = _state(dec), dec.rejected_total
        out = dec.feed(_raw(mtype, pl, seq, flags, reserved) + b"\x00")
        if out:
            assert dec.rejected_total == rej and (dec.last_seq == seq or out[0].message == p.Command(p.CMD_ESTOP))
        else:
            assert _state(dec) == before and dec.rejected_total == rej + 1


# -- protocol version 2: the session nonce and the version-1 NAK (PROTOCOL.md §1.1, §1.2) ----------
def test_mix32_reference_values_and_bijection():
    from tiltmpc_drivers.nonce import mix32
    # MurmurHash3 fmix32 (Appleby, MurmurHash3.cpp): fmix32(0) = 0, fmix32(1) = 0x514E28B7
    assert mix32(0) == 0 and mix32(1) == 0x514E28B7
    xs = range(0, 1 << 16)
    assert len({mix32(x) for x in xs}) == len(xs)          # no collision on 65536 inputs (a bijection)


def test_nonces_skip_zero_and_never_repeat_within_a_power_up():
    from tiltmpc_drivers.nonce import Nonces, boot_key, mix32
    # key + k = 0 would give nonce 0 (mix32(0) = 0): it is skipped
    n = Nonces(key=0xFFFFFFFE)
    seq = [n.current] + [n.advance() for _ in range(999)]
    assert 0 not in seq and len(set(seq)) == 1000 and n.k == 1000
    assert Nonces(boot_key(5, 0)).current == mix32(mix32(5))


def test_admission_checks_the_nonce_before_the_sequence():
    hb = lambda seq, nonce, **kw: p.decode(p.encode(p.Heartbeat(), seq, nonce=nonce, **kw)[:-1])
    assert rx.admit(hb(10, 5), p.FROM_HOST, 7, True, nonce=6) == rx.Admission(False, "nonce", 7)
    assert rx.admit(hb(10, 6), p.FROM_HOST, 7, True, nonce=6) == rx.Admission(True, None, 10, lost=2)
    reset = hb(1, 5, flags=p.FLAG_SEQ_RESET)
    assert rx.admit(reset, p.FROM_HOST, 7, True, nonce=6) == rx.Admission(False, "nonce", 7)   # a recorded start
    estop = p.decode(p.encode(p.Command(p.CMD_ESTOP), 2, nonce=5)[:-1])
    assert rx.admit(estop, p.FROM_HOST, 7, False, nonce=6) == rx.Admission(False, "nonce", 7)
    assert rx.admit(estop, p.FROM_HOST, 7, False, nonce=5).unsequenced
    assert rx.admit(hb(30, 99), p.FROM_HOST, 7, True).act      # a host's receiver does not judge nonces


def test_controller_decoder_redraws_the_nonce_at_an_accepted_reset_only():
    from tiltmpc_drivers.nonce import Nonces
    dec = rx.Decoder(p.FROM_HOST, nonces=Nonces(key=1234))
    n0 = dec.nonce
    start = p.encode(p.Heartbeat(), 1, flags=p.FLAG_SEQ_RESET, nonce=n0)
    assert dec.feed(start, reset_allowed=False) and dec.nonce == n0      # not allowed: an ordinary frame
    assert dec.feed(p.encode(p.Heartbeat(), 2, flags=p.FLAG_SEQ_RESET, nonce=n0)) and dec.nonce != n0
    n1 = dec.nonce
    assert dec.feed(start) == [] and dec.rejected["nonce"] == 1 and dec.nonce == n1 and dec.last_seq == 2
    assert dec.feed(p.encode(p.Heartbeat(), 3, nonce=n1))


def test_version_1_frames_are_rejected_with_their_header_for_the_nak():
    v1 = p.encode(p.Command(p.CMD_HOME), 42, version=1)
    assert len(p.cobs_decode(v1[:-1])) == 12 + 4 + 2         # version 1: a 12-byte header, no nonce
    with pytest.raises(p.ProtocolError) as e:
        p.decode(v1[:-1])
    assert e.value.reason == "version" and e.value.header == (1, p.COMMAND, 42)
    nak = p.decode(p.version_nak(e.value.header, 9, 100)[:-1], version=1)
    assert (nak.version, nak.seq, nak.message) == (1, 9, p.Nak(42, p.COMMAND, p.NAK_VERSION))
    dec = rx.Decoder(p.FROM_CONTROLLER)
    dec.feed(p.encode(p.Telemetry(1, 0, 0, 0, 0, (0.8,) * 6, (0,) * 6, (0, 0, 9.8)), 1, version=1))
    assert dec.foreign_version == 1 and dec.rejected["version"] == 1


def test_max_frame_is_the_longest_frame():
    # the longest message is TELEMETRY: 16 + 68 body + 2 CRC bytes, + 1 COBS code = 87 (+ 0x00)
    tel = p.Telemetry(4, 0x7F, 2 ** 32 - 1, 65535, 65535, (0.9,) * 6, (0.1,) * 6, (1.0, 2.0, 9.8), 65535)
    assert len(p.encode(tel, 2 ** 32 - 1, 2 ** 32 - 1, nonce=2 ** 32 - 1)) == p.MAX_FRAME + 1 == 88
    assert p.MAX_BODY == max(p.HEADER.size + s.size for s in p.PAYLOADS.values())
