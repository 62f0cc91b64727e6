"""Acceleration signals: CSV loading, resampling, Butterworth low-pass, scaling, generators.

Everything returned is SI on a uniform grid: ``Signal.t`` [s] starting at 0 and
``Signal.a`` [m/s^2].  Units other than SI are accepted only at this edge.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .cue import G, cue
from .errors import SignalError

UNITS = {"g": G, "m/s2": 1.0, "m/s^2": 1.0}
DEFAULT_RATE_HZ = 100.0


@dataclass(frozen=True)
class Signal:
    t: np.ndarray        # [s], uniform, t[0] = 0
    a: np.ndarray        # [m/s^2]
    name: str = ""
    provenance: str = ""
    scale: float = 1.0   # product of the factors applied by scaled() (hints give absolute scales)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def scaled(self, factor: float) -> "Signal":
        if not (math.isfinite(factor) and factor > 0):
            raise SignalError(f"scale = {factor!r} must be a positive finite number")
        return replace(self, a=self.a * factor, scale=self.scale * factor)

    def lowpassed(self, cutoff_hz: float = 1.0) -> "Signal":
        return replace(self, a=lowpass(self.a, self.dt, cutoff_hz))

    def window(self, t0: float | None = None, t1: float | None = None) -> "Signal":
        """The part in [t0, t1] (seconds of this signal), re-based to start at 0."""
        lo = 0.0 if t0 is None else t0
        hi = self.t[-1] if t1 is None else t1
        m = (self.t >= lo - 1e-9) & (self.t <= hi + 1e-9)
        if m.sum() < 2:
            raise SignalError(f"window [{lo}, {hi}] s keeps fewer than 2 samples of a "
                              f"{self.duration:.3f} s signal")
        return replace(self, t=self.t[m] - self.t[m][0], a=self.a[m])


def unit_factor(unit: str) -> float:
    if unit not in UNITS:
        raise SignalError(f"unit {unit!r} is not one of {sorted(UNITS)}")
    return UNITS[unit]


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


def resample(t, a, rate_hz: float = DEFAULT_RATE_HZ, max_gap_s: float = 1.0, name: str = "signal"):
    """Irregular / duplicate timestamps -> uniform grid by linear interpolation.

    Duplicate timestamps are averaged; decreasing time, NaN-only data and gaps
    longer than ``max_gap_s`` are errors.
    """
    t = np.asarray(t, float)
    a = np.asarray(a, float)
    ok = np.isfinite(t) & np.isfinite(a)
    if ok.sum() < 2:
        raise SignalError(f"{name}: fewer than 2 finite samples ({int(ok.sum())} of {t.size})")
    t, a = t[ok], a[ok]
    d = np.diff(t)
    if np.any(d < 0):
        k = int(np.argmax(d < 0))
        raise SignalError(f"{name}: time is not monotonic: sample {k + 1} at {t[k + 1]:.6g} s comes "
                          f"after {t[k]:.6g} s; expected non-decreasing timestamps")
    if np.any(d == 0):
        ut, inv = np.unique(t, return_inverse=True)
        a = np.bincount(inv, weights=a) / np.bincount(inv)
        t = ut
        d = np.diff(t)
    if t.size < 2:
        raise SignalError(f"{name}: all samples share one timestamp")
    if np.max(d) > max_gap_s:
        k = int(np.argmax(d))
        raise SignalError(f"{name}: gap of {d[k]:.3f} s between {t[k]:.3f} s and {t[k + 1]:.3f} s "
                          f"exceeds the allowed {max_gap_s:g} s")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise SignalError(f"{name}: resample rate {rate_hz!r} Hz must be > 0 Hz")
    n = int(math.floor((t[-1] - t[0]) * rate_hz + 1e-9)) + 1
    tu = np.arange(n) / rate_hz
    return tu, np.interp(tu + t[0], t, a)


def read_csv_columns(path, skip_rows: int = 0, header_row: int = 0) -> dict[str, list[str]]:
    """Columns of a CSV by header name (first occurrence of a duplicated name wins)."""
    p = Path(path)
    if not p.is_file():
        raise SignalError(f"signal file {str(p)!r} does not exist")
    with p.open(newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(fh))[skip_rows:]
    if len(rows) <= header_row:
        raise SignalError(f"{p}: empty CSV (no header row)")
    header = [h.strip() for h in rows[header_row]]
    body = rows[header_row + 1:]
    if not body:
        raise SignalError(f"{p}: CSV has a header but no data rows")
    cols: dict[str, list[str]] = {}
    for j, h in enumerate(header):
        if h and h not in cols:
            cols[h] = [r[j] if j < len(r) else "" for r in body]
    return cols


def _floats(values, name: str, path) -> np.ndarray:
    out = np.empty(len(values))
    for i, v in enumerate(values):
        try:
            out[i] = float(v) if v.strip() else np.nan
        except ValueError:
            raise SignalError(f"{path}: column {name!r} row {i + 1} value {v!r} is not a number") from None
    return out


def load_csv(path, column: str, unit: str = "g", time_column: str | None = None,
             rate_hz: float | None = None, skip_rows: int = 0, rows_after_header: int = 0,
             max_gap_s: float = 1.0) -> Signal:
    """Load one acceleration column of a CSV onto a uniform grid (SI).

    ``time_column`` None means the column ``t`` or ``time`` if present, else the
    samples are taken at ``rate_hz`` (default 100 Hz).  ``rows_after_header``
    skips unit/source rows under the header (RaceChrono exports have two).
    """
    factor = unit_factor(unit)
    cols = read_csv_columns(path, skip_rows)
    if rows_after_header:
        cols = {k: v[rows_after_header:] for k, v in cols.items()}
    if column not in cols:
        raise SignalError(f"{path}: no column {column!r}; columns are {list(cols)}")
    a = _floats(cols[column], column, path) * factor
    if np.any(np.isinf(a)):
        k = int(np.argmax(np.isinf(a)))
        raise SignalError(f"{path}: column {column!r} row {k + 1} is infinite; expected a finite acceleration")
    if not np.any(np.isfinite(a)):
        raise SignalError(f"{path}: column {column!r} has no numeric values (all empty or NaN)")
    if time_column is None:
        time_column = next((c for c in ("t", "time", "Time", "time_s") if c in cols), None)
    if time_column is not None:
        if time_column not in cols:
            raise SignalError(f"{path}: no time column {time_column!r}; columns are {list(cols)}")
        t = _floats(cols[time_column], time_column, path)
    else:
        t = np.arange(a.size) / (rate_hz or DEFAULT_RATE_HZ)
    tu, au = resample(t, a, rate_hz or DEFAULT_RATE_HZ, max_gap_s, name=f"{path}:{column}")
    return Signal(tu, au, name=Path(path).stem, provenance=f"{path} column {column!r} [{unit}]")


def write_csv(path, sig: Signal, unit: str = "m/s2") -> None:
    f = unit_factor(unit)
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "a"])
        for t, a in zip(sig.t, sig.a):
            w.writerow([f"{t:.6f}", f"{a / f:.9g}"])


# --------------------------------------------------------------------------------------
# Generators of the thesis signals
# --------------------------------------------------------------------------------------
def _grid(duration: float, rate_hz: float) -> np.ndarray:
    return np.arange(int(round(duration * rate_hz)) + 1) / rate_hz


def trapezoid_cue(segments, t_start: float = 1.0, duration: float = 9.0, rate_hz: float = DEFAULT_RATE_HZ,
                  r: float = 0.7) -> Signal:
    """Experiment 1: the cue a trapezoid profile renders (Table II.1 -> Figure II.7)."""
    from .trapezoid import segments_to_profile

    prof = segments_to_profile(segments, t_start)
    tr = prof.sample(_grid(duration, rate_hz), r=r)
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
    t = _grid(straight_s + t_tr + hold_s, rate_hz)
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
    t = _grid(total, rate_hz)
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
    from .trapezoid import Segment

    segs = [Segment(**{k: float(v) for k, v in d.items()}) for d in segments]
    return trapezoid_cue(segs, lead_s, duration_s, rate_hz, r_m)


#: signal kinds a problem file may name in ``[signal] kind = ...``: generator functions whose
#: keyword arguments are the TOML keys (checked against the signature, unknown keys rejected).
GENERATORS = {
    "trapezoid_cue": _trapezoid_cue_from_toml,
    "roundabout": roundabout,
    "drift": drift,
}
