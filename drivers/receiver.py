"""The receiver's rules of the tiltmpc serial protocol: framing a byte stream, judging each frame.

:mod:`drivers.protocol` turns one frame into a message (PROTOCOL.md §1.3 steps 1-4); this module
decides what a receiver does with it (steps 5-7: direction, session nonce, sequence) and counts
every frame it does not act on.  Pure: no I/O, no clocks.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from .protocol import FLAG_SEQ_RESET, MAX_FRAME, REJECT_REASONS, Frame, ProtocolError, decode, is_estop

ADMIT_REASONS = ("direction", "nonce", "replay")    # rejections of a well-formed frame by the receiver


@dataclass(frozen=True)
class Admission:
    """What a receiver does with one well-formed frame (:func:`admit`)."""

    act: bool                # act on the frame
    reason: str | None       # rejection reason ("direction" | "nonce" | "replay") when not acted on
    last_seq: int | None     # the sequence baseline after this frame
    lost: int = 0            # frames skipped by this one's sequence number
    reset: bool = False      # an earlier numbering was restarted by this frame
    unsequenced: bool = False  # acted on outside the sequence rule (an ESTOP), baseline unchanged
    restart: bool = False    # a session reset was accepted: the controller draws a new nonce


def admit(fr: Frame, accepts: frozenset, last_seq: int | None, reset_allowed: bool,
          nonce: int | None = None) -> Admission:
    """The receiver's decision on a decoded frame (PROTOCOL.md §1.3 steps 5-7); pure.

    ``nonce``: the session nonce a controller requires (None on a host: not checked).  A
    rejected frame returns ``last_seq`` unchanged: no rejected frame moves the baseline.  An
    ESTOP with the current nonce that fails only the sequence rule is still acted on (stopping
    is always safe), without moving the baseline; one with a stale nonce is not."""
    if fr.type not in accepts:
        return Admission(False, "direction", last_seq)
    if nonce is not None and fr.nonce != nonce:
        return Admission(False, "nonce", last_seq)
    restart = bool(fr.flags & FLAG_SEQ_RESET) and reset_allowed
    base = None if restart else last_seq
    if base is not None and fr.seq <= base:
        if is_estop(fr):
            return Admission(True, None, last_seq, unsequenced=True)
        return Admission(False, "replay", last_seq)
    return Admission(True, None, fr.seq, 0 if base is None else fr.seq - base - 1,
                     reset=restart and last_seq is not None, restart=restart)


@dataclass
class Decoder:
    """Streaming receiver: bytes in, admitted frames out; counts every rejection.

    ``accepts`` is the set of types of the other side (FROM_HOST on a controller,
    FROM_CONTROLLER on a host).  A controller's receiver has ``nonces``: frames must echo the
    current one, and an accepted session reset draws the next.  :meth:`chunks` does the framing
    only; :meth:`admit` decodes and judges one frame and is the only method that changes the
    baseline ``last_seq`` or the nonce - and only for a frame it accepts.  Gaps are counted as
    ``lost``; ESTOPs acted on outside the sequence rule as ``unsequenced``.  ``last_error`` /
    ``last_admission`` describe the last frame judged; ``foreign_version`` is the version of the
    last authentic (good CRC) frame of another protocol version.
    """

    accepts: frozenset
    nonces: object = None    # a drivers.nonce.Nonces (current, advance()) on a controller
    buffer: bytearray = field(default_factory=bytearray)
    last_seq: int | None = None
    accepted: int = 0
    lost: int = 0
    rejected: dict = field(default_factory=lambda: {r: 0 for r in (*REJECT_REASONS, *ADMIT_REASONS)})
    resets: int = 0
    unsequenced: int = 0
    last_error: ProtocolError | None = None
    last_admission: Admission | None = None
    foreign_version: int | None = None

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    @property
    def nonce(self) -> int | None:
        return None if self.nonces is None else self.nonces.current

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
        self.last_error = self.last_admission = None
        try:
            fr = decode(chunk)
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            self.last_error = exc
            if exc.header is not None:
                self.foreign_version = exc.header[0]
            return None
        a = self.last_admission = admit(fr, self.accepts, self.last_seq, reset_allowed, self.nonce)
        if not a.act:
            self.rejected[a.reason] += 1
            return None
        self.last_seq = a.last_seq
        self.accepted += 1
        self.lost += a.lost
        self.resets += a.reset
        self.unsequenced += a.unsequenced
        if a.restart and self.nonces is not None:
            self.nonces.advance()
        return fr

    def feed(self, data: bytes, reset_allowed: bool = True) -> list[Frame]:
        """All frames of ``data`` admitted with the same ``reset_allowed`` (a host's receiver)."""
        return [fr for fr in (self.admit(c, reset_allowed) for c in self.chunks(data)) if fr is not None]


def counters(dec: Decoder) -> dict:
    return {"accepted": dec.accepted, "lost": dec.lost, "resets": dec.resets, "unsequenced": dec.unsequenced,
            **{f"rejected_{k}": v for k, v in dec.rejected.items()}}
