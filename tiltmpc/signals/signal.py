"""The acceleration signal as a value object: :class:`Signal` and its operations.

A :class:`Signal` is SI on a uniform grid: ``Signal.t`` [s] starting at 0, ``Signal.a`` [m/s^2]
(the lateral channel) and optionally ``Signal.a_long`` [m/s^2] (the longitudinal, same grid).
Its operations: scaling, windowing, pairing a lateral with a longitudinal channel, the
second-order Butterworth low-pass (zero-phase for offline signals), resampling irregular or
duplicate timestamps onto a uniform grid by linear interpolation, white accelerometer noise,
and the raised-cosine step ``0.5 - 0.5 cos(pi x)`` the generators blend with.  The sample limit
(:func:`max_samples`, ``$TILTMPC_MAX_SAMPLES``) is checked by :func:`check_size` before
anything is allocated.

The readers (:mod:`tiltmpc.signals.csv_signal`, :mod:`tiltmpc.signals.importers`) and the
generators (:mod:`tiltmpc.signals.thesis_signals`, :mod:`tiltmpc.signals.maneuvers`) build on
this module; it imports none of them.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import SignalError
from tiltmpc.signals.tables import lines_text, number
from tiltmpc.units import ACCEL_UNITS, G, accel_factor

UNITS = ACCEL_UNITS
DEFAULT_RATE_HZ = 100.0
#: environment variable overriding :data:`DEFAULT_MAX_SAMPLES`
MAX_SAMPLES_ENV = "TILTMPC_MAX_SAMPLES"
#: most samples a signal (or data rows a log) may have: 5.5 h at 100 Hz, ~32 MB per array
DEFAULT_MAX_SAMPLES = 4_000_000
@dataclass(frozen=True)
class Signal:
    t: np.ndarray        # [s], uniform, t[0] = 0
    a: np.ndarray        # [m/s^2]
    name: str = ""
    provenance: str = ""
    warnings: tuple[str, ...] = ()   # what loading found (skipped rows, bridged gaps, unit doubts)
    scale: float = 1.0   # product of the factors applied by scaled() (hints give absolute scales)
    a_long: np.ndarray | None = None   # [m/s^2] longitudinal channel on the same grid (``a`` is the lateral), or None
    offset_s: float = 0.0   # [s] the file's time of t[0], from its first data row (a column whose first cells are empty starts later)

    def __post_init__(self):
        """Arrays as float 1-D; the grid uniform and increasing (every method takes dt = t[1] - t[0]:
        a non-uniform t would be fitted on the wrong times), its rate within RATE_RANGE_HZ."""
        name = f"signal {self.name!r}" if self.name else "signal"
        t, a = (np.asarray(x, float) for x in (self.t, self.a))
        if t.ndim != 1 or a.shape != t.shape or t.size < 2:
            raise SignalError(f"{name}: t and a must be 1-D arrays of one length >= 2; got shapes {t.shape} and {a.shape}")
        if not np.all(np.isfinite(t)):
            raise SignalError(f"{name}: t holds {int(np.sum(~np.isfinite(t)))} non-finite time(s)")
        d = np.diff(t)
        step = float(np.median(d))
        if not np.all(d > 0) or np.max(np.abs(d - step)) > 1e-6 * step:
            raise SignalError(f"{name}: t must be uniform and increasing; its steps run from {d.min():.6g} to "
                              f"{d.max():.6g} s (resample it: tiltmpc.signals.signal.resample)")
        check_rate(1.0 / step, name)
        if not np.all(np.isfinite(a)):
            raise SignalError(f"{name}: a holds {int(np.sum(~np.isfinite(a)))} non-finite sample(s); expected "
                              "finite accelerations [m/s^2]")
        if not (isinstance(self.offset_s, (int, float)) and math.isfinite(self.offset_s)):
            raise SignalError(f"{name}: offset_s = {self.offset_s!r} s must be a finite time")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "a", a)
        if self.a_long is not None:
            a_long = np.asarray(self.a_long, float)
            if a_long.shape != t.shape:
                raise SignalError(f"{name}: a_long must have t's shape {t.shape}; got {a_long.shape}")
            if not np.all(np.isfinite(a_long)):
                raise SignalError(f"{name}: a_long holds {int(np.sum(~np.isfinite(a_long)))} non-finite sample(s); "
                                  "expected finite accelerations [m/s^2]")
            object.__setattr__(self, "a_long", a_long)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def scaled(self, factor: float) -> "Signal":
        if not (math.isfinite(factor) and factor > 0):
            raise SignalError(f"scale = {factor!r} must be a positive finite number")
        return replace(self, a=self.a * factor, scale=self.scale * factor,
                       a_long=None if self.a_long is None else self.a_long * factor,
                       provenance=f"{self.provenance}, scaled by {factor:g}")

    def negated(self) -> "Signal":
        """The main channel's sign flipped: a logger that records right (or back) as positive, read
        into ISO 8855 (lateral positive left, longitudinal positive forward).  A data fix, not the
        platform's share: ``scale`` is kept (replay sends the corrected car acceleration)."""
        return replace(self, a=-self.a, provenance=f"{self.provenance}, sign flipped (negate)")

    def lowpassed(self, cutoff_hz: float = 1.0) -> "Signal":
        return replace(self, a=lowpass(self.a, self.dt, cutoff_hz),
                       a_long=None if self.a_long is None else lowpass(self.a_long, self.dt, cutoff_hz),
                       provenance=f"{self.provenance}, low-passed at {cutoff_hz:g} Hz")

    def window(self, t0: float | None = None, t1: float | None = None) -> "Signal":
        """The part in [t0, t1] (seconds of the file's time: its first data row is 0, also where a
        column starts later, ``offset_s``), re-based to start at 0.  An end past the signal's is a
        warning (the window ends there), and so is a start before the signal's."""
        off = self.offset_s
        start, end = _ends(self)
        lo = start if t0 is None else t0
        hi = end if t1 is None else t1
        for what, v in (("start", lo), ("end", hi)):
            if not (math.isfinite(v) and v >= 0):
                raise SignalError(f"window {what} = {v!r} s must be a finite time >= 0 s (seconds of the "
                                  "file's time, from its first data row)")
        tf = self.t + off
        m = (tf >= lo - 1e-9) & (tf <= hi + 1e-9)
        if m.sum() < 2:
            raise SignalError(f"window [{lo}, {hi}] s keeps fewer than 2 samples of a {self.duration:.3f} s signal "
                              f"that covers [{start:g}, {end:g}] s of its file's time (a window counts in that time, "
                              "also the window of a window)")
        warns = self.warnings
        if hi > end + 1e-9:
            warns += (f"window end {hi:g} s is past the signal's {end:g} s (seconds of its file's time, from "
                      f"its first data row): the window ends there",)
        if lo < start - 1e-9:
            warns += (f"window start {lo:g} s is before the signal's first value at {start:g} s of its file: the "
                      "window starts there",)
        return replace(self, t=self.t[m] - self.t[m][0], a=self.a[m], offset_s=float(tf[m][0]),
                       a_long=None if self.a_long is None else self.a_long[m], warnings=warns,
                       provenance=f"{self.provenance}, window [{max(lo, start):g}, {min(hi, end):g}] s of its time from 0")


def with_longitudinal(lateral: Signal, longitudinal: Signal) -> Signal:
    """``lateral`` with ``longitudinal.a`` as its longitudinal channel, by the file's time of each
    (``offset_s``: two columns of one file may start or end at different rows), interpolated onto
    the lateral's grid (they may lose different damaged rows); where their spans differ both are
    cut to the span they share (a warning), never extended by holding an end value; warnings and
    provenance merged."""
    (a0, a1), (b0, b1) = _ends(lateral), _ends(longitudinal)
    lo, hi = max(a0, b0), min(a1, b1)
    warns = tuple(lateral.warnings) + tuple(w for w in longitudinal.warnings if w not in lateral.warnings)
    if hi - lo < 2 * lateral.dt:
        raise SignalError(f"the lateral and the longitudinal column share no span of their file: lateral "
                          f"{_span(lateral)}, longitudinal {_span(longitudinal)}")
    if lo > a0 + 1e-9 or hi < a1 - 1e-9 or lo > b0 + 1e-9 or hi < b1 - 1e-9:
        warns += (f"the lateral column covers {_span(lateral)} of its file, the longitudinal one {_span(longitudinal)}: "
                  f"both cut to the span they share, [{lo:.3f}, {hi:.3f}] s",)
        lateral = replace(lateral, warnings=()).window(lo, hi)
    a_long = np.interp(lateral.t + lateral.offset_s, longitudinal.t + longitudinal.offset_s, longitudinal.a)
    return replace(lateral, a_long=a_long, warnings=warns,
                   provenance=f"lateral: {lateral.provenance}; longitudinal: {longitudinal.provenance}")


def _ends(sig: Signal) -> tuple[float, float]:
    """[s] the file's times of a signal's first and last samples."""
    return sig.offset_s + float(sig.t[0]), sig.offset_s + float(sig.t[-1])


def _span(sig: Signal) -> str:
    a, b = _ends(sig)
    return f"[{a:.3f}, {b:.3f}] s"


def unit_factor(unit: str) -> float:
    """Factor of an acceleration unit to m/s^2 (any spelling :func:`tiltmpc.units.accel_unit` takes)."""
    return accel_factor(unit)


def max_samples() -> int:
    """The sample limit: ``$TILTMPC_MAX_SAMPLES`` if set, else :data:`DEFAULT_MAX_SAMPLES`."""
    raw = os.environ.get(MAX_SAMPLES_ENV, "").strip()
    if not raw:
        return DEFAULT_MAX_SAMPLES
    v = number(raw)
    if v is None or not (math.isfinite(v) and v >= 3):
        raise SignalError(f"{MAX_SAMPLES_ENV} = {raw[:20]!r} must be a whole number >= 3")
    return int(v)


#: the sample rates a signal may have [Hz]: below 5 Hz the 1 Hz band every metric keeps (its
#: low-pass) is barely resolved and a 20 Hz setpoint stream interpolates between samples 4 periods
#: apart; above 1 kHz the samples outrun any platform's bandwidth by orders of magnitude
RATE_RANGE_HZ = (5.0, 1000.0)


def check_rate(rate_hz, what: str = "signal") -> float:
    """``rate_hz`` [Hz] if it is a number within :data:`RATE_RANGE_HZ`, else a SignalError naming it."""
    lo, hi = RATE_RANGE_HZ
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float)) or not lo <= rate_hz <= hi:
        raise SignalError(f"{what}: rate_hz = {rate_hz!r} Hz must lie in [{lo:g}, {hi:g}] Hz")
    return float(rate_hz)


def check_size(duration_s: float, rate_hz: float, what: str = "signal", file_rate: bool = False) -> int:
    """The sample count of ``duration_s`` at ``rate_hz``, checked against :func:`max_samples`
    before anything is allocated (``file_rate``: a file's own rate, which may lie above the
    signal's range: it is low-passed down to it)."""
    if not file_rate:
        check_rate(rate_hz, what)
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise SignalError(f"{what}: duration {duration_s!r} s must be finite and >= 0 s")
    n = duration_s * rate_hz + 1
    if n > max_samples():
        raise SignalError(f"{what}: {duration_s:.4g} s at {rate_hz:g} Hz is {n:.4g} samples, more than the "
                          f"limit of {max_samples()} (set {MAX_SAMPLES_ENV} to raise it)")
    return int(math.floor(duration_s * rate_hz + 1e-9)) + 1


def lowpass(x, dt: float, cutoff_hz: float = 1.0, zero_phase: bool = True) -> np.ndarray:
    """Second-order Butterworth low-pass; zero-phase (forward-backward) for offline signals."""
    from scipy.signal import butter, sosfilt, sosfiltfilt

    x = np.asarray(x, float)
    fs = 1.0 / dt
    if not 0 < cutoff_hz < fs / 2:
        raise SignalError(f"low-pass cutoff {cutoff_hz} Hz must lie in (0, {fs / 2:g}) Hz "
                          f"(half the {fs:g} Hz sample rate)")
    sos = butter(2, cutoff_hz, fs=fs, output="sos")
    if not zero_phase:
        return sosfilt(sos, x)
    padlen = min(3 * int(round(fs / cutoff_hz)), x.size - 1)
    return sosfiltfilt(sos, x, padlen=max(padlen, 0))


#: a file sampled this many times faster than the grid it is resampled to is low-passed first, at
#: this fraction of the grid's rate (a quarter: the zero-phase 2nd-order filter is ~ -24 dB at the new
#: Nyquist frequency, and the cue's content, below a few Hz, passes untouched)
ALIAS_RATIO = 1.5
ANTI_ALIAS_FRACTION = 0.25


def resample(t: ArrayLike, a: ArrayLike, rate_hz: float = DEFAULT_RATE_HZ, max_gap_s: float = 1.0, name: str = "signal",
             lines=None, warnings: list | None = None, t_start: float | None = None):
    """Irregular / duplicate timestamps -> uniform grid by linear interpolation, from ``t_start``
    (default: the first finite sample's time) on.

    Duplicate timestamps are averaged (a warning where their values differ); samples faster than
    ``rate_hz`` by ``ALIAS_RATIO`` are low-passed before (a warning); decreasing time, NaN-only data and gaps
    longer than ``max_gap_s`` are errors.  Gaps over 4 median steps (and 0.05 s) that
    are bridged are reported in ``warnings`` (by file line when ``lines`` is given).
    """
    t = np.asarray(t, float)
    a = np.asarray(a, float)
    lines = np.arange(1, t.size + 1) if lines is None else np.asarray(lines)
    ok = np.isfinite(t) & np.isfinite(a)
    if ok.sum() < 2:
        raise SignalError(f"{name}: fewer than 2 finite samples ({int(ok.sum())} of {t.size})")
    t, a, lines = t[ok], a[ok], lines[ok]
    d = np.diff(t)
    if np.any(d < 0):
        k = int(np.argmax(d < 0))
        raise SignalError(f"{name}: time is not monotonic: line {lines[k + 1]} at {t[k + 1]:.6g} s comes "
                          f"after {t[k]:.6g} s; expected non-decreasing timestamps")
    if np.any(d == 0):
        ut, first, inv = np.unique(t, return_index=True, return_inverse=True)
        mean = np.bincount(inv, weights=a) / np.bincount(inv)
        # values that differ from their group's first (not from the mean: 3 x 0.1 does not average to 0.1)
        differ = np.flatnonzero(np.bincount(inv, weights=(a != a[first][inv]).astype(float)) > 0)
        if warnings is not None and differ.size:
            warnings.append(f"{name}: {differ.size} timestamp(s) repeated with different values, from "
                            f"{ut[differ[0]]:.6g} s ({lines_text(lines[first[differ]])}): each one's values "
                            "were averaged")
        a, t, lines = mean, ut, lines[first]
        d = np.diff(t)
    if t.size < 2:
        raise SignalError(f"{name}: all samples share one timestamp")
    if np.max(d) > max_gap_s:
        k = int(np.argmax(d))
        raise SignalError(f"{name}: gap of {d[k]:.3f} s between {t[k]:.3f} s and {t[k + 1]:.3f} s "
                          f"(lines {lines[k]}-{lines[k + 1]}) exceeds the allowed {max_gap_s:g} s")
    t0 = float(t[0]) if t_start is None else float(t_start)
    n = check_size(float(t[-1] - t0), rate_hz, name)
    big = np.flatnonzero(d > max(4 * float(np.median(d)), 0.05))
    if warnings is not None and big.size:
        warnings.append(f"{name}: {big.size} gap(s) in time, up to {d[big].max():.3f} s, bridged by linear "
                        f"interpolation (after {lines_text(lines[big])})")
    native = 1.0 / float(np.median(d))
    if native > ALIAS_RATIO * rate_hz and t.size > 12:
        # fewer samples than the file's: the content between the new ones would alias (a 1 kHz spike
        # between two 100 Hz samples vanished), so the samples are low-passed on their own rate first
        tf = t[0] + np.arange(check_size(float(t[-1] - t[0]), native, name, file_rate=True)) / native
        cut = ANTI_ALIAS_FRACTION * rate_hz
        t, a = tf, lowpass(np.interp(tf, t, a), 1.0 / native, cut)
        if warnings is not None:
            warnings.append(f"{name}: sampled at {native:.4g} Hz, resampled to {rate_hz:g} Hz after a {cut:g} Hz "
                            f"low-pass (anti-aliasing; give --rate-hz {native:.4g} to keep every sample)")
    tu = np.arange(n) / rate_hz
    return tu, np.interp(tu + t0, t, a)


def smoothstep(x):
    """0 -> 1 raised-cosine step on [0, 1] (C1)."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def add_noise(sig: Signal, noise_g: float, seed: int, cutoff_hz: float | None = 1.0) -> Signal:
    """White accelerometer noise of ``noise_g`` g rms, then the thesis' 1 Hz low-pass."""
    rng = np.random.default_rng(seed)
    a = sig.a + rng.normal(0.0, noise_g * G, sig.a.size)
    if cutoff_hz:
        a = lowpass(a, sig.dt, cutoff_hz)
    return replace(sig, a=a)
