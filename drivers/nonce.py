"""Session nonces of protocol version 2 (drivers/PROTOCOL.md §1.1): a controller draws one at
power-up and at every accepted session reset; every host frame must echo the current one.

Uniqueness, not secrecy, is what closes the replay of a recorded session: within one power-up
``mix32(key + k)`` differs for every session k (mix32 is a bijection); across power-ups the key
differs, because the boot counter does (and the entropy sample, where there is one).  The nonce
is no authenticator: CRC-16 is not a MAC, and a party that reads the line and writes frames
can forge any frame.  drivers/firmware/core/tm_ctrl.c implements the same functions.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path


from tiltmpc.errors import ProblemError

M32 = 0xFFFFFFFF


# --------------------------------------------------------------------------------------
def mix32(x: int) -> int:
    """MurmurHash3's 32-bit finaliser: a bijection of the 32-bit integers (xor-shifts and odd
    multiplications are invertible), so distinct inputs give distinct nonces."""
    x &= M32
    x ^= x >> 16
    x = (x * 0x85EBCA6B) & M32
    x ^= x >> 13
    x = (x * 0xC2B2AE35) & M32
    return x ^ (x >> 16)


def boot_key(boot_counter: int, entropy: int) -> int:
    """The key of one power-up: the boot counter (kept across resets, incremented before use)
    mixed with a hardware entropy sample (0 where there is none)."""
    return mix32((boot_counter ^ mix32(entropy)) & M32)


@dataclass
class Nonces:
    """A controller's session nonces: ``current = mix32(key + k)`` for session k = 0, 1, ... since
    power-up (0 skipped: no host field ever holds a valid nonce by default).  Distinct within a
    power-up because mix32 is a bijection; across power-ups the keys differ."""

    key: int
    k: int = 0
    current: int = field(init=False)

    def __post_init__(self):
        self.current = self._draw()

    def _draw(self) -> int:
        while True:
            n = mix32((self.key + self.k) & M32)
            if n:
                return n
            self.k += 1

    def advance(self) -> int:
        """The next session's nonce (at an accepted session reset)."""
        self.k += 1
        self.current = self._draw()
        return self.current


def next_boot_counter(path: str | Path | None, _memory=[0]) -> int:
    """The boot counter, incremented before use: kept in the file ``path`` (created at 0), or in
    this process' memory when None (each controller started in the process counts as a boot)."""
    if path is None:
        _memory[0] = (_memory[0] + 1) & M32
        return _memory[0]
    p = Path(path)
    try:
        n = int(p.read_text().strip() or 0)
    except FileNotFoundError:
        n = 0
    except ValueError:
        raise ProblemError(f"boot counter file {p} does not hold a whole number") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(f"boot counter file {p} cannot be read ({getattr(exc, 'strerror', None) or exc})") from None
    n = (n + 1) & M32
    try:
        p.write_text(f"{n}\n")
    except OSError as exc:
        raise ProblemError(f"boot counter file {p} cannot be written ({exc.strerror})") from None
    return n


def os_entropy() -> int:
    """32 bits from the operating system's random source (the host's hardware entropy)."""
    return int.from_bytes(os.urandom(4), "little")
