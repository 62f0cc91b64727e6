"""Acceleration signals: CSV loading, resampling, Butterworth low-pass, scaling, generators.

Everything returned is SI on a uniform grid: ``Signal.t`` [s] starting at 0 and
``Signal.a`` [m/s^2].  Units other than SI are accepted only at this edge.
"""
from __future__ import annotations

import csv
import difflib
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.model.cue import cue
from tiltmpc.errors import SignalError
from tiltmpc.signals.tables import TIME_NAMES, describe_header, detect_time_column, head, lines_text, number, read_columns, recognisable_header, sniff_racechrono, unit_in_name
from tiltmpc.units import ACCEL_UNITS, TIME_UNITS, G, accel_factor, accel_unit, time_factor, time_unit as _time_unit, unit_plausibility

UNITS = ACCEL_UNITS
DEFAULT_RATE_HZ = 100.0
#: environment variable overriding :data:`DEFAULT_MAX_SAMPLES`
MAX_SAMPLES_ENV = "TILTMPC_MAX_SAMPLES"
#: most samples a signal (or data rows a log) may have: 5.5 h at 100 Hz, ~32 MB per array
DEFAULT_MAX_SAMPLES = 4_000_000
#: a time step at least this long [s] is not a driving signal's (likely ms read as s)
SLOWEST_STEP_S = 1.0
#: a time step shorter than this [s] (above 10 kHz) is not a driving log's either (s read as ms)
FASTEST_STEP_S = 1e-4
@dataclass(frozen=True)
class Signal:
    t: np.ndarray        # [s], uniform, t[0] = 0
    a: np.ndarray        # [m/s^2]
    name: str = ""
    provenance: str = ""
    warnings: tuple[str, ...] = ()   # what loading found (skipped rows, bridged gaps, unit doubts)
    scale: float = 1.0   # product of the factors applied by scaled() (hints give absolute scales)
    a_long: np.ndarray | None = None   # [m/s^2] longitudinal channel on the same grid (``a`` is the lateral), or None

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

    def lowpassed(self, cutoff_hz: float = 1.0) -> "Signal":
        return replace(self, a=lowpass(self.a, self.dt, cutoff_hz),
                       a_long=None if self.a_long is None else lowpass(self.a_long, self.dt, cutoff_hz),
                       provenance=f"{self.provenance}, low-passed at {cutoff_hz:g} Hz")

    def window(self, t0: float | None = None, t1: float | None = None) -> "Signal":
        """The part in [t0, t1] (seconds of this signal), re-based to start at 0."""
        lo = 0.0 if t0 is None else t0
        hi = self.t[-1] if t1 is None else t1
        m = (self.t >= lo - 1e-9) & (self.t <= hi + 1e-9)
        if m.sum() < 2:
            raise SignalError(f"window [{lo}, {hi}] s keeps fewer than 2 samples of a "
                              f"{self.duration:.3f} s signal")
        return replace(self, t=self.t[m] - self.t[m][0], a=self.a[m],
                       a_long=None if self.a_long is None else self.a_long[m],
                       provenance=f"{self.provenance}, window [{lo:g}, {hi:g}] s")


def with_longitudinal(lateral: Signal, longitudinal: Signal) -> Signal:
    """``lateral`` with ``longitudinal.a`` as its longitudinal channel (interpolated onto the lateral's
    grid: two columns of one file may lose different damaged rows), warnings and provenance merged."""
    a_long = np.interp(lateral.t, longitudinal.t, longitudinal.a)
    warns = tuple(lateral.warnings) + tuple(w for w in longitudinal.warnings if w not in lateral.warnings)
    return replace(lateral, a_long=a_long, warnings=warns,
                   provenance=f"lateral: {lateral.provenance}; longitudinal: {longitudinal.provenance}")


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


def check_size(duration_s: float, rate_hz: float, what: str = "signal") -> int:
    """The sample count of ``duration_s`` at ``rate_hz``, checked against :func:`max_samples`
    before anything is allocated."""
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise SignalError(f"{what}: rate_hz = {rate_hz!r} Hz must be a positive number of Hz")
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


def resample(t: ArrayLike, a: ArrayLike, rate_hz: float = DEFAULT_RATE_HZ, max_gap_s: float = 1.0, name: str = "signal",
             lines=None, warnings: list | None = None):
    """Irregular / duplicate timestamps -> uniform grid by linear interpolation.

    Duplicate timestamps are averaged; decreasing time, NaN-only data and gaps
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
        a = np.bincount(inv, weights=a) / np.bincount(inv)
        t, lines = ut, lines[first]
        d = np.diff(t)
    if t.size < 2:
        raise SignalError(f"{name}: all samples share one timestamp")
    if np.max(d) > max_gap_s:
        k = int(np.argmax(d))
        raise SignalError(f"{name}: gap of {d[k]:.3f} s between {t[k]:.3f} s and {t[k + 1]:.3f} s "
                          f"(lines {lines[k]}-{lines[k + 1]}) exceeds the allowed {max_gap_s:g} s")
    n = check_size(float(t[-1] - t[0]), rate_hz, name)
    big = np.flatnonzero(d > max(4 * float(np.median(d)), 0.05))
    if warnings is not None and big.size:
        warnings.append(f"{name}: {big.size} gap(s) in time, up to {d[big].max():.3f} s, bridged by linear "
                        f"interpolation (after {lines_text(lines[big])})")
    tu = np.arange(n) / rate_hz
    return tu, np.interp(tu + t[0], t, a)


def check_time_base(t_s, column: str, unit: str, where: str) -> None:
    """Refuse a time axis whose median step is >= 1 s: a driving log is sampled faster, and such a
    step is nearly always milliseconds (or a sample counter) read as seconds; likewise a step
    under 0.1 ms (seconds read as ms or us).  The error names the likely unit."""
    t_s = np.asarray(t_s, float)
    d = np.diff(t_s[np.isfinite(t_s)])
    d = d[d > 0]
    if d.size == 0:
        return
    step = float(np.median(d))
    cur = time_factor(unit)
    if step < FASTEST_STEP_S:
        bigger = next((u for u, f in sorted(TIME_UNITS.items(), key=lambda x: x[1])
                       if f > cur and FASTEST_STEP_S <= step / cur * f < SLOWEST_STEP_S), "s")
        raise SignalError(f"{where}: time column {column!r} read in {unit} has a median step of {step / cur:g} "
                          f"{unit}: {1 / step:.0f} Hz is faster than any driving log; it looks like {bigger}: "
                          f"pass --time-unit {bigger} (time_unit = \"{bigger}\" in the problem's [signal])")
    if step < SLOWEST_STEP_S:
        return
    raw = step / cur
    integer = bool(np.all(t_s[np.isfinite(t_s)] == np.round(t_s[np.isfinite(t_s)])))
    likely = next((u for u, f in sorted(TIME_UNITS.items(), key=lambda x: -x[1])
                   if f < cur and 1e-4 <= raw * f < SLOWEST_STEP_S), None)
    kind = "whole numbers stepping by " if integer else "a median step of "
    msg = (f"{where}: time column {column!r} read in {unit} has {kind}{raw:g} {unit}: {1 / step:.3g} Hz is "
           "too slow for a driving signal")
    if likely:
        msg += (f"; it looks like {likely} ({1 / (raw * TIME_UNITS[likely]):.4g} Hz): pass --time-unit "
                f"{likely} (time_unit = \"{likely}\" in the problem's [signal])")
    if integer and raw == 1:
        msg += "; if it counts samples, give their rate instead (--rate-hz N) and name no time column"
    raise SignalError(msg)


def prepare(t: ArrayLike, a: ArrayLike, lines, *, where: str, column: str, time_column: str, time_unit: str, unit: str,
            rate_hz: float, max_gap_s: float, ragged=(), width: int = 0) -> tuple:
    """Clean loaded samples, check the time base, resample: ``(t, a, warnings)`` (SI).

    Rows with an empty / NaN cell (or a non-finite time) are skipped and bridged by
    interpolation, ragged rows were skipped by the reader: each is a warning naming the
    lines.  An infinite acceleration is an error (a sensor fault, not a missing value).
    """
    warns: list[str] = []
    if ragged:
        warns.append(f"{where}: {len(ragged)} row(s) with a field count other than the header's {width} "
                     f"were skipped ({lines_text(ragged)})")
    if np.any(np.isinf(a)):
        k = int(np.argmax(np.isinf(a)))
        raise SignalError(f"{where}: line {lines[k]}, column {column!r} is infinite; expected a finite acceleration")
    if not np.any(np.isfinite(a)):
        raise SignalError(f"{where}: column {column!r} has no numeric values (all empty or NaN)")
    for what, bad in ((f"column {column!r}", ~np.isfinite(a)), (f"time column {time_column!r}", ~np.isfinite(t))):
        if bad.any():
            warns.append(f"{where}: {what} is empty, NaN or infinite in {bad.sum()} row(s) ({lines_text(lines[bad])}); "
                         "they were skipped and bridged by linear interpolation")
    check_time_base(t, time_column, time_unit, where)
    tu, au = resample(t, a, rate_hz, max_gap_s, name=where, lines=lines, warnings=warns)
    w = unit_plausibility(float(np.max(np.abs(au))), unit, column)
    if w:
        warns.append(f"{where}: {w}")
    return tu, au, tuple(warns)


def _missing_column(path: str | Path, column: str, header, first, line: int) -> SignalError:
    if sniff_racechrono(first):
        return SignalError(f"{path}: looks like a RaceChrono export: use --format racechrono "
                           "(format = \"racechrono\" in the problem's [signal])")
    hint = ""
    if recognisable_header(header):
        close = difflib.get_close_matches(column, [h.strip() for h in header], 1, 0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
    return SignalError(f"{path}: no column {column!r}{hint}; {describe_header(header, line)}")


def _generic_layout(path: str | Path, column: str, time_column: str | None, rate_hz: float, skip_rows: int,
                    rows_after_header: int) -> tuple:
    """Header line and names, first data line, and the time column (given, detected or None)."""
    first = head(path, skip_rows + rows_after_header + 201)
    if len(first) <= skip_rows:
        raise SignalError(f"{path}: empty CSV (no header row)")
    header_line, header = first[skip_rows]
    header = [h.strip() for h in header]
    body = first[skip_rows + 1 + rows_after_header:]
    if column not in header:
        raise _missing_column(path, column, header, first, header_line)
    if not any(any(c.strip() for c in r) for _, r in body):
        raise SignalError(f"{path}: CSV has a header but no data rows")
    how = "given"
    if time_column is None:
        time_column, how = detect_time_column(header, [r for _, r in body], column)
    elif time_column not in header:
        raise SignalError(f"{path}: no time column {time_column!r}; {describe_header(header, header_line)}")
    if time_column is None and not rate_hz:
        named = [h for h in header if h and h.lower() in TIME_NAMES]
        hint = (f"; {named[0]!r} holds no plain numbers: for date-times use --format can --time-column "
                f"{named[0]!r} (format = \"can\")" if named else "")
        raise SignalError(f"{path}: no time column found (looked for {', '.join(TIME_NAMES)}, case-insensitive, "
                          "and for a column of increasing numbers): name it with --time-column NAME "
                          f"(time_column in TOML) or give the sample rate with --rate-hz N (rate_hz){hint}")
    return header_line, header, body[0][0], time_column, how


def load_csv(path: str | Path, column: str, unit: str | None = None, time_column: str | None = None,
             rate_hz: float | None = None, skip_rows: int = 0, rows_after_header: int = 0,
             max_gap_s: float = 1.0, time_unit: str | None = None) -> Signal:
    """Load one acceleration column of a CSV onto a uniform grid (SI).

    ``time_column`` None means: detect it (:func:`detect_time_column`); if the file has none,
    the samples are taken at ``rate_hz``, which must then be given (never assumed).  With a
    time column ``rate_hz`` is the resampling rate (default 100 Hz).  ``unit`` None is the
    unit the column's name carries (``ay [m/s2]``, ``Lateral Gs``), else g; ``time_unit`` None
    likewise (``Time (ms)``), else s.  ``rows_after_header`` skips unit/source rows under the
    header.  What loading found is in ``Signal.warnings``; which time column and units were
    used is in ``Signal.provenance``.
    """
    header_line, header, first_line, time_column, how = _generic_layout(path, column, time_column, rate_hz,
                                                                        skip_rows, rows_after_header)
    unit_how = "given" if unit is not None else "from its name"
    unit = accel_unit(unit) if unit is not None else unit_in_name(column, accel_unit)
    if unit is None:
        unit, unit_how = "g", "default: pass --unit m/s2 if it is not g"
    picks = {column: header.index(column)}
    if time_column is not None:
        picks[time_column] = header.index(time_column)
        if time_unit is None:
            time_unit = unit_in_name(time_column, _time_unit)
        time_unit = _time_unit(time_unit or "s")
    cols = read_columns(path, header_line, len(header), picks, max_samples(), first_line=first_line)
    if cols.lines.size == 0:
        raise SignalError(f"{path}: CSV has a header but no data rows")
    a = cols.values[column] * accel_factor(unit)
    if time_column is not None:
        t = cols.values[time_column] * time_factor(time_unit)
        what = f"time {time_column!r} [{time_unit}] ({'auto-detected' if how != 'given' else 'given'})"
        rate = rate_hz or DEFAULT_RATE_HZ
    else:
        # rows at the given rate, counted by line so that a skipped (ragged) row keeps its time slot
        t = (cols.lines - cols.lines[0]) / rate_hz
        time_column, time_unit, what, rate = "(row index)", "s", f"no time column: rows at the given {rate_hz:g} Hz", rate_hz
    tu, au, warns = prepare(t, a, cols.lines, where=f"{Path(path).name}", column=column, time_column=time_column,
                            time_unit=time_unit, unit=unit, rate_hz=rate, max_gap_s=max_gap_s,
                            ragged=cols.ragged, width=cols.width)
    return Signal(tu, au, name=Path(path).stem, warnings=warns,
                  provenance=f"{path} column {column!r} [{unit}, {unit_how}], {what}, "
                             f"{tu[-1]:.2f} s at {rate:g} Hz")


def write_csv(path: str | Path, sig: Signal, unit: str = "m/s2") -> None:
    f = unit_factor(unit)
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "a"])
        for t, a in zip(sig.t, sig.a):
            w.writerow([f"{t:.6f}", f"{a / f:.9g}"])


# --------------------------------------------------------------------------------------
# Generators of the thesis signals
# --------------------------------------------------------------------------------------
def _grid(duration: float, rate_hz: float, what: str = "signal") -> np.ndarray:
    check_size(duration, rate_hz, what)
    return np.arange(int(round(duration * rate_hz)) + 1) / rate_hz


def trapezoid_cue(segments, t_start: float = 1.0, duration: float = 9.0, rate_hz: float = DEFAULT_RATE_HZ,
                  r: float = 0.7) -> Signal:
    """Experiment 1: the cue a trapezoid profile renders (Table II.1 -> Figure II.7)."""
    from tiltmpc.model.trapezoid import segments_to_profile

    prof = segments_to_profile(segments, t_start)
    tr = prof.sample(_grid(duration, rate_hz, "trapezoid_cue"), r=r)
    return Signal(tr.t, cue(tr.theta, tr.alpha, r), name="trapezoid_cue",
                  provenance="cue of a thesis trapezoid profile (Eq. 4)")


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


def roundabout(speed_kmh: float = 25.0, radius_m: float = 20.0, straight_s: float = 1.5,
               transition_m: float = 50.0, hold_s: float = 3.0, rate_hz: float = DEFAULT_RATE_HZ,
               noise_g: float = 0.0, seed: int = 0, direction: float = 1.0) -> Signal:
    """Experiment 2: roundabout entry at constant speed.

    Straight (kappa = 0), a transition curve whose curvature grows linearly with
    arc length to 1/R (a clothoid), then the circular arc; a = v^2 kappa(s).
    """
    for name, v in (("speed_kmh", speed_kmh), ("radius_m", radius_m), ("transition_m", transition_m)):
        if not v > 0:
            raise SignalError(f"roundabout {name} = {v} must be > 0")
    v = speed_kmh / 3.6
    t_tr = transition_m / v
    t = _grid(straight_s + t_tr + hold_s, rate_hz, "roundabout")
    s = v * np.clip(t - straight_s, 0.0, None)
    kappa = np.clip(s / transition_m, 0.0, 1.0) / radius_m
    sig = Signal(t, direction * v ** 2 * kappa, name="roundabout",
                 provenance=f"roundabout entry: v = {speed_kmh} km/h, R = {radius_m} m, "
                            f"clothoid {transition_m} m")
    return add_noise(sig, noise_g, seed) if noise_g > 0 else sig


# drift phases: (name, duration [s], course-rate factor, target sideslip [deg])
DRIFT_PHASES = (("A", 2.4, 1.0, 0.0), ("B", 0.7, 1.0, 35.0), ("C", 2.0, 0.9, 35.0), ("D", 1.5, 0.45, 0.0))


def drift(speed_kmh: float = 50.0, radius_m: float = 50.0, curve_deg: float = 90.0, lead_s: float = 0.8,
          tail_s: float = 1.0, head_ahead_m: float = 0.5, phases=DRIFT_PHASES, blend_s: float = 0.3,
          entry_s: float = 2.4, exit_s: float = 0.8, rate_hz: float = DEFAULT_RATE_HZ) -> Signal:
    """Experiment 3: kinematic drift model of a 90 deg curve (unscaled; the problem scales it).

    The course (velocity direction) chi turns at ``factor * v / R`` per phase and
    the heading psi = chi + beta carries a sideslip beta (spin in B, held in C,
    corrected in D); after D the car curves normally until the course has turned
    ``curve_deg``, then exits straight.  The interaural acceleration at a head
    ``head_ahead_m`` ahead of the centre of gravity is

        a_y = v chi' cos(beta) + d psi''.

    Phase changes are blended with raised-cosine steps of ``blend_s``; the curve's
    entry and exit (transition curves) with ``entry_s`` and ``exit_s``.
    """
    v = speed_kmh / 3.6
    w0 = v / radius_m
    # phase boundaries, plus the final normal-curving phase that completes the turn
    durs = [p[1] for p in phases]
    turned = sum(p[1] * p[2] for p in phases) * w0
    rest = math.radians(curve_deg) - turned
    if rest < 0:
        raise SignalError(f"drift phases already turn {math.degrees(turned):.1f} deg > {curve_deg} deg")
    durs.append(rest / w0)
    factors = [p[2] for p in phases] + [1.0]
    betas = [math.radians(p[3]) for p in phases] + [0.0]
    total = lead_s + sum(durs) + tail_s
    t = _grid(total, rate_hz, "drift")
    edges = lead_s + np.concatenate([[0.0], np.cumsum(durs)])
    # course-rate factor: piecewise constant, blended at each edge; 0 before/after the curve
    f = np.zeros_like(t)
    levels = [0.0] + factors + [0.0]
    for k, e in enumerate(edges):
        width = entry_s if k == 0 else exit_s if k == len(edges) - 1 else blend_s
        f += (levels[k + 1] - levels[k]) * smoothstep((t - e) / width + 0.5)
    # sideslip: moves to the phase's target over the phase (raised cosine)
    beta = np.zeros_like(t)
    prev = 0.0
    for k, b in enumerate(betas):
        beta += (b - prev) * smoothstep((t - edges[k]) / durs[k])
        prev = b
    chi_dot = w0 * f
    dt = 1.0 / rate_hz
    psi_dot = chi_dot + np.gradient(beta, dt)
    psi_ddot = np.gradient(psi_dot, dt)
    a = v * chi_dot * np.cos(beta) + head_ahead_m * psi_ddot
    return Signal(t, a, name="drift",
                  provenance=f"drift model: {curve_deg} deg curve, R = {radius_m} m, v = {speed_kmh} km/h, "
                             "phases A-D (thesis II.2.4.3)")


def _trapezoid_cue_from_toml(segments, lead_s: float = 1.0, duration_s: float = 9.0,
                             rate_hz: float = DEFAULT_RATE_HZ, r_m: float = 0.7) -> Signal:
    from tiltmpc.model.trapezoid import Segment

    segs = [Segment(**{k: float(v) for k, v in d.items()}) for d in segments]
    return trapezoid_cue(segs, lead_s, duration_s, rate_hz, r_m)


#: signal kinds a problem file may name in ``[signal] kind = ...``: generator functions whose
#: keyword arguments are the TOML keys (checked against the signature, unknown keys rejected).
GENERATORS = {
    "trapezoid_cue": _trapezoid_cue_from_toml,
    "roundabout": roundabout,
    "drift": drift,
}
