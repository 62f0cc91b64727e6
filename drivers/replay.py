"""``tiltmpc replay``: send a problem's signal (or a CSV) as OutSim or line-format UDP packets, so a
live run (``tiltmpc run ... --input outsim://...``) can be tried without a simulator.

OutSim needs a world-frame acceleration and the car's heading (see :mod:`drivers.outsim`); the
sender synthesises a car that produces the signal exactly: driving at a constant ``speed`` v
[m/s] with yaw rate ``a_lat / v`` (a lateral specific force is a turn), so at heading h it faces
``fwd = (-sin h, cos h, 0)``, its left is ``(-cos h, -sin h, 0)`` and its world acceleration is
``a_lat left + a_long fwd`` (gravity not included, as LFS sends it); velocity and position are
integrated along.  Roll and pitch stay 0.  Line format (``udp://``): ``t,a_lat,a_long``.

Without ``realtime`` every packet goes out at once (a burst, for tests); with it packet k leaves
at ``start + t_k`` on the monotonic clock.
"""
from __future__ import annotations

import math
import socket
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tiltmpc.errors import ProblemError, SignalError
from tiltmpc.units import MAX_CAR_ACCEL, G

from .outsim import encode_line, encode_outsim, parse_url


@dataclass(frozen=True)
class Track:
    """A signal resampled for sending: time [s] and car-frame specific force [m/s^2] (ISO 8855)."""

    t: np.ndarray
    a_lat: np.ndarray
    a_long: np.ndarray
    warnings: tuple[str, ...] = ()   # what loading the signal found (a unit in doubt, skipped rows)
    provenance: str = ""             # which file, columns and units were read (Signal.provenance)


def load_track(path: str | Path, rate_hz: float = 100.0, column: str | None = None, unit: str | None = None,
               time_column: str | None = None, long_column: str | None = None, rows_after_header: int = 0,
               negate: tuple[bool, bool] = (False, False)) -> Track:
    """A problem TOML (its signal: roll -> a_lat, pitch -> a_long; both channels of a two-channel
    problem; before the problem's ``[signal] scale``, which the live run applies) or a CSV
    column, at ``rate_hz`` (``negate``: flip the column's, the longitudinal column's sign)."""
    from tiltmpc.problem_file import load_problem
    from tiltmpc.signals.csv_signal import load_csv
    from tiltmpc.signals.signal import with_longitudinal
    from tiltmpc.signals.tables import unit_in_name
    from tiltmpc.units import accel_unit

    if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 2000.0):
        raise ProblemError(f"--rate-hz = {rate_hz!r} Hz must lie in [1, 2000] Hz")
    p = Path(path)
    if p.suffix == ".toml":
        # the car's acceleration, as a simulator would send it: a live run applies the problem's
        # [signal] scale to what it receives (sending the scaled signal, it was applied twice)
        pr = load_problem(p)
        sig, axis, unit_read = pr.signal, pr.axis, "the problem's unit"
        if sig.scale != 1.0:
            sig = replace(sig.scaled(1.0 / sig.scale), provenance=f"{sig.provenance} (sent before that scale, "
                                                                  "which the live run applies)")
    else:
        column = column or "a_lat"
        # read as solve reads the same file (load_csv: the unit given, else the column name's, else
        # g); replay defaulting to m/s^2 sent a live run a cue 9.8x too small
        unit_read = unit if unit is not None else (unit_in_name(column, accel_unit) or "g")
        try:
            sig, axis = load_csv(p, column, unit, time_column, rows_after_header=rows_after_header), "roll"
            sig = sig.negated() if negate[0] else sig
        except SignalError as exc:
            if "no time column found" not in str(exc):
                raise
            # replay's --rate-hz is the packet rate, not the file's: the file must carry its own time
            raise SignalError(f"{p}: no time column found; replay sends packets at the file's own times: name "
                              f"its time column with --time-column NAME") from None
        if long_column is not None:
            other = load_csv(p, long_column, unit, time_column, rows_after_header=rows_after_header)
            sig = with_longitudinal(sig, other.negated() if negate[1] else other)
    peak = max(float(np.max(np.abs(x))) for x in (sig.a, sig.a_long) if x is not None)
    if peak > MAX_CAR_ACCEL:
        raise ProblemError(f"{p.name}: the signal peaks at {peak:.4g} m/s^2 ({peak / G:.3g} g), "
                           f"above any car's {MAX_CAR_ACCEL / G:g} g: check --unit (read as {unit_read}) and the column")
    t = np.arange(0.0, sig.duration + 1e-9, 1.0 / rate_hz)
    a = np.interp(t + sig.t[0], sig.t, sig.a)
    if sig.a_long is not None:           # two channels: the lateral and the longitudinal together
        return Track(t, a, np.interp(t + sig.t[0], sig.t, sig.a_long), sig.warnings, sig.provenance)
    zero = np.zeros_like(t)
    return Track(t, a if axis == "roll" else zero, a if axis == "pitch" else zero, sig.warnings, sig.provenance)


def outsim_packets(track: Track, speed: float = 20.0, header: bool = False, ident: int | None = None,
                   t0_ms: int = 0) -> list[bytes]:
    """The track as OutSim datagrams from the synthesised car (see the module docstring)."""
    if not (math.isfinite(speed) and speed > 0):
        raise ProblemError(f"replay speed = {speed!r} m/s must be > 0 m/s")
    t = track.t
    dt = np.diff(t, prepend=t[0])
    heading = np.cumsum(track.a_lat / speed * dt)
    pos = np.zeros(2)
    out = []
    for k in range(t.size):
        h = heading[k]
        fwd, left = np.array([-math.sin(h), math.cos(h)]), np.array([-math.cos(h), -math.sin(h)])
        acc = track.a_lat[k] * left + track.a_long[k] * fwd
        vel = speed * fwd
        pos = pos + vel * dt[k]
        out.append(encode_outsim(t0_ms + int(round(t[k] * 1000)), (acc[0], acc[1], 0.0), heading=h,
                                 vel=(vel[0], vel[1], 0.0), pos=(pos[0], pos[1], 0.0),
                                 angvel=(0.0, 0.0, track.a_lat[k] / speed), header=header, ident=ident))
    return out


def line_packets(track: Track) -> list[bytes]:
    return [encode_line(float(t), float(a), float(b)) for t, a, b in zip(track.t, track.a_lat, track.a_long)]


def send(url: str, track: Track, realtime: bool = False, speed: float = 20.0, header: bool = False,
         ident: int | None = None, stop=None) -> dict:
    """Send ``track`` to ``url`` (outsim:// or udp://); returns counts and the wall time."""
    kind, host, port, _ = parse_url(url)
    pk = outsim_packets(track, speed, header, ident) if kind == "outsim" else line_packets(track)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    t_start = time.monotonic()
    try:
        for tk, data in zip(track.t, pk):
            if stop is not None and stop.is_set():
                break
            if realtime:
                rest = t_start + float(tk - track.t[0]) - time.monotonic()
                if rest > 0:
                    time.sleep(rest)
            try:
                sock.sendto(data, (host, port))
            except OSError as exc:
                raise ProblemError(f"cannot send to {host}:{port}: {exc.strerror or exc}") from None
            sent += 1
    finally:
        sock.close()
    return {"packets": sent, "wall_time_s": time.monotonic() - t_start, "kind": kind}


def replay_command(source: str, to: str, rate_hz: float = 100.0, realtime: bool = False, column=None,
                   unit: str | None = None, time_column=None, speed_kmh: float = 72.0, header: bool = False,
                   ident: int | None = None, long_column: str | None = None, rows_after_header: int = 0,
                   negate: tuple[bool, bool] = (False, False)) -> int:
    """CLI body of ``tiltmpc replay``."""
    kind, problem_file = parse_url(to)[0], Path(source).suffix == ".toml"    # as load_track reads it
    wrong = [flag for flag, given, applies in (
        ("--header", header, kind == "outsim"), ("--id", ident is not None, kind == "outsim"),
        ("--column", column is not None, not problem_file),
        ("--unit", unit is not None, not problem_file),
        ("--longitudinal-column", long_column is not None, not problem_file),
        ("--rows-after-header", rows_after_header != 0, not problem_file),
        ("--time-column", time_column is not None, not problem_file),
        ("--negate", negate[0], not problem_file),
        ("--negate-longitudinal", negate[1], not problem_file)) if given and not applies]
    if wrong:
        why = "a problem file names its signal" if problem_file else "line packets have no header or ID"
        raise ProblemError(f"{', '.join(wrong)} do(es) not apply here ({why})")
    if negate[1] and long_column is None:
        raise ProblemError("--negate-longitudinal flips --longitudinal-column, which is not given")
    track = load_track(source, rate_hz, column, unit, time_column, long_column, rows_after_header, negate)
    for w in track.warnings:
        print(f"warning: {w}", file=sys.stderr)
    r = send(to, track, realtime, speed_kmh / 3.6, header, ident)
    print(f"signal: {track.provenance}")
    print(f"sent {r['packets']} {r['kind']} packets ({track.t[-1]:.2f} s of signal at {rate_hz:g} Hz) to {to} "
          f"in {r['wall_time_s']:.2f} s")
    return 0
