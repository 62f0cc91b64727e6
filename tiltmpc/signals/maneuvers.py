"""Driving maneuvers from path geometry and a speed profile (the signal library's generators).

Lateral maneuvers drive a path made of pieces whose curvature ``kappa(s)`` [1/m] blends
from ``kappa_start`` to ``kappa_end`` along the piece's arc length (``shape = "linear"`` is a
clothoid, ``"cosine"`` a raised-cosine blend with continuous curvature rate), at a speed
``v(s)`` [m/s] that is piecewise linear in arc length.  Time follows from
``t(s) = integral ds / v(s)`` and the specific force of a point-mass car is

    a_lat(t) = v(t)^2 * kappa(s(t))        [m/s^2]   (positive = to the left, kappa > 0)

Longitudinal maneuvers (braking, accelerating) take a speed-vs-time profile whose
acceleration is smoothed with a raised-cosine window of ``onset_s`` (Delta v is kept
exactly), ``a_long = dv/dt``; they are rendered by pitch.

``MANEUVERS`` maps the ``[signal] kind`` names problem files may use to these generators;
their keyword arguments are the TOML keys (SI or unit-suffixed: ``_m``, ``_kmh``, ``_s``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import SignalError, unknown_keys_message
from tiltmpc.signals.signal import DEFAULT_RATE_HZ, Signal, check_rate, check_size, max_samples, smoothstep
from tiltmpc.units import G

_DS = 0.05  # [m] arc-length step of the path integration


@dataclass(frozen=True)
class PathPiece:
    """One piece of road: ``length`` [m], curvature blending ``kappa_start`` -> ``kappa_end`` [1/m]."""

    length: float
    kappa_start: float = 0.0
    kappa_end: float = 0.0
    shape: str = "linear"          # "linear" (clothoid / arc / straight) or "cosine"

    def __post_init__(self):
        if not (math.isfinite(self.length) and self.length > 0):
            raise SignalError(f"path piece length_m = {self.length!r} must be > 0 m")
        for k in ("kappa_start", "kappa_end"):
            v = getattr(self, k)
            if not math.isfinite(v) or abs(v) > 1.0:
                raise SignalError(f"path piece {k} = {v!r} 1/m must be finite with |kappa| <= 1 1/m "
                                  "(radius >= 1 m)")
        if self.shape not in ("linear", "cosine"):
            raise SignalError(f"path piece shape {self.shape!r} is not 'linear' or 'cosine'")

    def curvature(self, u) -> np.ndarray:
        """Curvature at fraction ``u`` in [0, 1] of the piece [1/m]."""
        w = np.clip(u, 0.0, 1.0) if self.shape == "linear" else smoothstep(u)
        return self.kappa_start + (self.kappa_end - self.kappa_start) * w

    @property
    def turn(self) -> float:
        """Heading change over the piece [rad] (exact for both shapes: the blends are symmetric)."""
        return self.length * 0.5 * (self.kappa_start + self.kappa_end)


def piece_from_dict(d: dict, i: int = 0) -> PathPiece:
    """A TOML piece: ``length_m`` or ``turn_deg`` (arcs), and ``radius_m`` (signed arc) or
    ``kappa_start``/``kappa_end`` [1/m]; optional ``shape``."""
    allowed = {"length_m", "turn_deg", "radius_m", "kappa_start", "kappa_end", "shape"}
    extra = set(d) - allowed
    if extra:
        raise SignalError(f"path piece {i + 1}: {unknown_keys_message('path piece', extra, allowed)}")
    if "radius_m" in d:
        if "kappa_start" in d or "kappa_end" in d:
            raise SignalError(f"path piece {i + 1}: give radius_m or kappa_start/kappa_end, not both")
        r = float(d["radius_m"])
        if r == 0 or not math.isfinite(r):
            raise SignalError(f"path piece {i + 1}: radius_m = {r!r} must be non-zero (signed: + left)")
        k0 = k1 = 1.0 / r
    else:
        k0 = float(d.get("kappa_start", 0.0))
        k1 = float(d.get("kappa_end", k0))
    if ("length_m" in d) == ("turn_deg" in d):
        raise SignalError(f"path piece {i + 1}: give exactly one of length_m and turn_deg")
    if "turn_deg" in d:
        km = 0.5 * (k0 + k1)
        if km == 0:
            raise SignalError(f"path piece {i + 1}: turn_deg needs a curved piece (mean curvature 0)")
        length = abs(math.radians(float(d["turn_deg"])) / km)
    else:
        length = float(d["length_m"])
    return PathPiece(length, k0, k1, str(d.get("shape", "linear")))


def _path_curvature(pieces, s) -> np.ndarray:
    edges = np.concatenate([[0.0], np.cumsum([p.length for p in pieces])])
    kappa = np.zeros_like(s)
    for p, a, b in zip(pieces, edges[:-1], edges[1:]):
        m = (s >= a) & (s <= b)
        kappa[m] = p.curvature((s[m] - a) / p.length)
    return kappa


def _speed_of_s(speed, s, total: float) -> np.ndarray:
    """Speed [m/s] along the path from a constant km/h or ``[[s_m, kmh], ...]`` knots."""
    if isinstance(speed, (int, float)):
        pts = np.array([[0.0, float(speed)]])
    else:
        try:
            pts = np.array([[float(a), float(b)] for a, b in speed])
        except (TypeError, ValueError):
            raise SignalError(f"speed profile {speed!r} must be a number [km/h] or a list of "
                              "[s_m, speed_kmh] pairs") from None
        if pts.size == 0 or np.any(np.diff(pts[:, 0]) < 0):
            raise SignalError("speed profile knots [s_m, speed_kmh] must be non-empty with "
                              "non-decreasing s_m")
    if np.any(pts[:, 1] <= 0) or not np.all(np.isfinite(pts)):
        raise SignalError(f"speed profile values {pts[:, 1].tolist()} km/h must be > 0 km/h along a path")
    return np.interp(s, pts[:, 0], pts[:, 1]) / 3.6


def path_signal(pieces, speed_kmh: float = 50.0, lead_s: float = 1.0, tail_s: float = 2.0,
                rate_hz: float = DEFAULT_RATE_HZ, name: str = "path", provenance: str = "",
                longitudinal: bool = False, onset_s: float = 0.5) -> Signal:
    """Lateral specific force of driving ``pieces`` (PathPiece or TOML dicts) at ``speed_kmh``.

    ``speed_kmh`` is a constant or ``[[s_m, kmh], ...]`` (linear in arc length).  ``lead_s``
    and ``tail_s`` add straight driving (zero lateral force) before and after.  With
    ``longitudinal`` the signal carries the longitudinal channel a_long = dv/dt = v dv/ds too, its
    steps at the speed knots smoothed over ``onset_s`` (:func:`smooth_onsets`).
    """
    pieces = [p if isinstance(p, PathPiece) else piece_from_dict(dict(p), i) for i, p in enumerate(pieces)]
    if not pieces:
        raise SignalError("a path needs at least one piece")
    check_rate(rate_hz, "path")
    if lead_s < 0 or tail_s < 0:
        raise SignalError(f"lead_s = {lead_s} s and tail_s = {tail_s} s must be >= 0 s")
    total = sum(p.length for p in pieces)
    if total / _DS > max_samples():
        raise SignalError(f"path of {total:.4g} m needs {total / _DS:.4g} integration steps of {_DS} m, more "
                          f"than the limit of {max_samples()} (set TILTMPC_MAX_SAMPLES to raise it)")
    n = max(int(math.ceil(total / _DS)), 2)
    s = np.linspace(0.0, total, n + 1)
    v = _speed_of_s(speed_kmh, s, total)
    inv = 1.0 / v
    t_s = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(s))])
    drive_s = float(t_s[-1])
    duration = lead_s + drive_s + tail_s
    if duration > 3600:
        raise SignalError(f"maneuver lasts {duration:.0f} s; at most 3600 s")
    t = np.arange(check_size(duration, rate_hz, name)) / rate_hz
    tau = np.clip(t - lead_s, 0.0, drive_s)
    s_t = np.interp(tau, t_s, s)
    v_t = np.interp(s_t, s, v)
    kappa = _path_curvature(pieces, s_t)
    driving = (t >= lead_s) & (t <= lead_s + drive_s)
    a = np.where(driving, v_t ** 2 * kappa, 0.0)
    # longitudinal: a_long = dv/dt = v dv/ds of the speed profile (piecewise linear in s)
    dv_ds = np.interp(s_t, 0.5 * (s[1:] + s[:-1]), np.diff(v) / np.diff(s))
    # a speed knot is a step in v dv/ds: smoothed like speed_event's onsets (Delta v kept)
    a_long = smooth_onsets(np.where(driving, v_t * dv_ds, 0.0), onset_s, rate_hz)
    return Signal(t, a, name=name, a_long=a_long if longitudinal else None, provenance=provenance or
                  f"path of {len(pieces)} pieces, {total:.0f} m, a = v^2 kappa(s), a_long = v dv/ds")


# --------------------------------------------------------------------------------------
# Named maneuvers (each builds a path, then calls path_signal)
# --------------------------------------------------------------------------------------
def steady_circle(radius_m: float = 40.0, speed_kmh: float = 50.0, entry_m: float = 30.0,
                  turn_deg: float = 360.0, lead_s: float = 1.0, tail_s: float = 2.0,
                  rate_hz: float = DEFAULT_RATE_HZ, longitudinal: bool = False) -> Signal:
    """ISO 4138 steady-state circular driving: clothoid entry, arc of ``radius_m``, clothoid exit.

    Plateau a_y = v^2 / R.  ``turn_deg`` is the heading change of the whole figure.
    """
    k = 1.0 / radius_m
    clo = PathPiece(entry_m, 0.0, k)
    arc_turn = math.radians(turn_deg) - 2 * clo.turn
    if arc_turn <= 0:
        raise SignalError(f"steady_circle: turn_deg = {turn_deg} is used up by the entry/exit "
                          f"clothoids ({math.degrees(2 * clo.turn):.1f} deg); shorten entry_m")
    pieces = [clo, PathPiece(arc_turn / k, k, k), PathPiece(entry_m, k, 0.0)]
    v = np.max(_speed_of_s(speed_kmh, np.zeros(1), 0.0)) if isinstance(speed_kmh, (int, float)) else \
        max(float(b) for _, b in speed_kmh) / 3.6
    return path_signal(pieces, speed_kmh, lead_s, tail_s, rate_hz, name="steady_circle", longitudinal=longitudinal,
                       provenance=f"ISO 4138 steady-state circle: R = {radius_m} m, v = {speed_kmh} km/h, "
                                  f"peak a_y = v^2/R = {v * v / radius_m / G:.3f} g")


def _lane_change_pieces(length_m: float, offset_m: float) -> list[PathPiece]:
    """An S of clothoids (curvature 0 -> k -> -k -> 0 over L/4, L/2, L/4) shifting by ``offset_m``.

    Small-angle offset y(L) = integral_0^L (L - s) kappa(s) ds is linear in k, so k is found
    from one unit evaluation.
    """
    def pieces(k):
        return [PathPiece(length_m / 4, 0.0, k), PathPiece(length_m / 2, k, -k),
                PathPiece(length_m / 4, -k, 0.0)]
    s = np.linspace(0.0, length_m, 4001)
    f = (length_m - s) * _path_curvature(pieces(1.0), s)
    unit = float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(s)))
    return pieces(offset_m / unit)


def double_lane_change(speed_kmh: float = 80.0, offset_m: float = 3.5,
                       sections_m=(15.0, 30.0, 25.0, 25.0, 30.0), lead_s: float = 1.0,
                       tail_s: float = 2.0, rate_hz: float = DEFAULT_RATE_HZ, longitudinal: bool = False) -> Signal:
    """ISO 3888-1 double lane change: entry lane, change over 30 m, 25 m side lane, change back
    over 25 m, exit lane (section lengths ``sections_m``), offset ``offset_m``, constant speed."""
    secs = [float(x) for x in sections_m]
    if len(secs) != 5 or min(secs) <= 0:
        raise SignalError(f"double_lane_change sections_m = {secs} must be 5 positive lengths [m]")
    pieces = ([PathPiece(secs[0])] + _lane_change_pieces(secs[1], offset_m) + [PathPiece(secs[2])]
              + _lane_change_pieces(secs[3], -offset_m) + [PathPiece(secs[4])])
    return path_signal(pieces, speed_kmh, lead_s, tail_s, rate_hz, name="double_lane_change", longitudinal=longitudinal,
                       provenance=f"ISO 3888-1 double lane change: sections {secs} m, offset {offset_m} m, "
                                  f"v = {speed_kmh} km/h")


def slalom(speed_kmh: float = 50.0, cone_spacing_m: float = 36.0, offset_m: float = 1.5,
           cones: int = 6, lead_s: float = 1.0, tail_s: float = 2.0,
           rate_hz: float = DEFAULT_RATE_HZ, longitudinal: bool = False) -> Signal:
    """Slalom through ``cones`` cones ``cone_spacing_m`` apart, passing each ``offset_m`` to the side.

    The path y = offset sin(pi s / d) has curvature ~ -offset (pi/d)^2 sin(pi s / d); it is built
    from raised-cosine curvature blends between +-k, which are exactly that sinusoid, with
    half-amplitude lead-in and lead-out pieces.
    """
    if not isinstance(cones, int) or cones < 2:
        raise SignalError(f"slalom cones = {cones!r} must be an integer >= 2")
    if not (cone_spacing_m > 0 and speed_kmh > 0):
        raise SignalError(f"slalom cone_spacing_m = {cone_spacing_m} m and speed_kmh = {speed_kmh} km/h must be > 0")
    # the duration the cones imply, checked before the pieces are built
    check_size(lead_s + cones * cone_spacing_m / (speed_kmh / 3.6) + tail_s, rate_hz, "slalom")
    d = cone_spacing_m
    k = offset_m * (math.pi / d) ** 2
    pieces = [PathPiece(d / 2, 0.0, k, "cosine")]
    sign = 1.0
    for _ in range(cones - 1):
        pieces.append(PathPiece(d, sign * k, -sign * k, "cosine"))
        sign = -sign
    pieces.append(PathPiece(d / 2, sign * k, 0.0, "cosine"))
    v = speed_kmh / 3.6
    return path_signal(pieces, speed_kmh, lead_s, tail_s, rate_hz, name="slalom", longitudinal=longitudinal,
                       provenance=f"slalom: {cones} cones every {d} m, offset {offset_m} m, v = {speed_kmh} km/h "
                                  f"(peak v^2 k = {v * v * k / G:.3f} g)")


def sine_with_dwell(speed_kmh: float = 80.0, peak_g: float = 0.5, freq_hz: float = 0.7,
                    dwell_s: float = 0.5, lead_s: float = 1.0, tail_s: float = 3.0,
                    rate_hz: float = DEFAULT_RATE_HZ) -> Signal:
    """Sine with dwell (FMVSS 126 / UN R13-H): a 0.7 Hz sine of path curvature, held at its
    second peak for ``dwell_s``; constant speed, a = v^2 kappa(t) with peak ``peak_g``.

    The curvature follows the steering input through the steady-state gain (the car's own
    dynamics are not modelled): sin over 3/4 period, dwell at -1, then the last quarter.
    """
    if not (0 < freq_hz <= 5 and dwell_s >= 0 and peak_g > 0):
        raise SignalError(f"sine_with_dwell freq_hz = {freq_hz} Hz must lie in (0, 5], dwell_s = {dwell_s} s "
                          f">= 0, peak_g = {peak_g} g > 0")
    period = 1.0 / freq_hz
    drive = period + dwell_s
    t = np.arange(check_size(lead_s + drive + tail_s, rate_hz, "sine_with_dwell")) / rate_hz
    tau = t - lead_s
    w = np.zeros_like(t)
    m1 = (tau >= 0) & (tau < 0.75 * period)
    w[m1] = np.sin(2 * math.pi * freq_hz * tau[m1])
    m2 = (tau >= 0.75 * period) & (tau < 0.75 * period + dwell_s)
    w[m2] = -1.0
    m3 = (tau >= 0.75 * period + dwell_s) & (tau <= drive)
    w[m3] = np.sin(2 * math.pi * freq_hz * (tau[m3] - dwell_s))
    return Signal(t, peak_g * G * w, name="sine_with_dwell",
                  provenance=f"sine with dwell: {freq_hz} Hz, dwell {dwell_s} s, peak {peak_g} g at "
                             f"{speed_kmh} km/h (kappa_peak = {peak_g * G / (speed_kmh / 3.6) ** 2:.4f} 1/m)")


def roundabout_pass(radius_m: float = 15.0, entry_radius_m: float = 20.0, exit_radius_m: float = 25.0,
                    circulate_deg: float = 180.0, deflect_deg: float = 30.0, transition_m: float = 8.0,
                    approach_kmh: float = 50.0, circulate_kmh: float = 22.0, approach_m: float = 60.0,
                    depart_m: float = 60.0, lead_s: float = 1.0, tail_s: float = 2.0,
                    rate_hz: float = DEFAULT_RATE_HZ, longitudinal: bool = False) -> Signal:
    """A full pass through a right-hand-traffic roundabout (counter-clockwise circulation).

    Approach (braking from ``approach_kmh`` to ``circulate_kmh`` over ``approach_m``), entry
    deflection to the right (arc of ``entry_radius_m`` turning ``deflect_deg``), circulation to
    the left on ``radius_m`` for ``circulate_deg``, exit to the right on ``exit_radius_m``, then
    accelerating away over ``depart_m``: the lateral force changes sign twice (bidirectional).
    Clothoids of ``transition_m`` join the arcs.
    """
    ke, kc, kx = -1.0 / entry_radius_m, 1.0 / radius_m, -1.0 / exit_radius_m
    tm = transition_m
    pieces = [PathPiece(approach_m), PathPiece(tm, 0.0, ke)]
    pieces.append(PathPiece(_arc_len(deflect_deg, ke), ke, ke))
    pieces.append(PathPiece(tm, ke, kc))
    pieces.append(PathPiece(_arc_len(circulate_deg, kc), kc, kc))
    pieces.append(PathPiece(tm, kc, kx))
    pieces.append(PathPiece(_arc_len(deflect_deg, kx), kx, kx))
    pieces += [PathPiece(tm, kx, 0.0), PathPiece(depart_m)]
    ring_start = approach_m
    ring_end = sum(p.length for p in pieces) - depart_m
    speed = [[0.0, approach_kmh], [ring_start, circulate_kmh], [ring_end, circulate_kmh],
             [ring_end + depart_m, approach_kmh]]
    return path_signal(pieces, speed, lead_s, tail_s, rate_hz, name="roundabout_pass", longitudinal=longitudinal,
                       provenance=f"roundabout pass: ring R = {radius_m} m for {circulate_deg} deg at "
                                  f"{circulate_kmh} km/h, entry/exit deflection {deflect_deg} deg")


def _arc_len(turn_deg: float, k: float) -> float:
    """Length of an arc of curvature ``k`` turning ``turn_deg`` (the joining clothoids add their own turn)."""
    if not turn_deg > 0:
        raise SignalError(f"arc turn {turn_deg} deg must be > 0 deg")
    return math.radians(turn_deg) / abs(k)


def speed_event(speed_kmh: float = ((0.0, 0.0), (10.0, 100.0)), onset_s: float = 0.5, lead_s: float = 1.0,
                tail_s: float = 3.0, rate_hz: float = DEFAULT_RATE_HZ) -> Signal:
    """Longitudinal specific force of a speed-vs-time profile: braking or accelerating (pitch axis).

    ``speed_kmh`` = ``[[t_s, kmh], ...]`` knots, linear between them (constant acceleration);
    the acceleration is smoothed with a raised-cosine window of ``onset_s`` (the jerk of a
    real brake or throttle application), which keeps every Delta v exact.  a = dv/dt.
    """
    try:
        pts = np.array([[float(a), float(b)] for a, b in speed_kmh])
    except (TypeError, ValueError):
        raise SignalError(f"speed_kmh = {speed_kmh!r} must be a list of [t_s, speed_kmh] pairs") from None
    if len(pts) < 2 or np.any(np.diff(pts[:, 0]) <= 0) or np.any(pts[:, 1] < 0):
        raise SignalError("speed_kmh knots [t_s, kmh] need >= 2 entries, increasing t_s and speeds >= 0 km/h")
    if onset_s < 0:
        raise SignalError(f"onset_s = {onset_s} s must be >= 0 s")
    duration = lead_s + pts[-1, 0] - pts[0, 0] + tail_s
    t = np.arange(check_size(duration, rate_hz, "speed_event")) / rate_hz
    tau = t - lead_s + pts[0, 0]
    seg_a = np.diff(pts[:, 1] / 3.6) / np.diff(pts[:, 0])        # [m/s^2] per knot interval
    k = np.searchsorted(pts[:, 0], tau, side="right") - 1
    inside = (k >= 0) & (k < len(seg_a))
    a = np.where(inside, seg_a[np.clip(k, 0, len(seg_a) - 1)], 0.0)
    a = smooth_onsets(a, onset_s, rate_hz)
    return Signal(t, a, name="speed_event",
                  provenance=f"speed profile {pts.tolist()} [s, km/h], onset {onset_s} s, a = dv/dt")


def smooth_onsets(a: ArrayLike, onset_s: float, rate_hz: float) -> np.ndarray:
    """``a`` convolved with a raised-cosine window of ``onset_s`` (unit sum: every Delta v is kept),
    the jerk of a real brake or throttle application instead of a step."""
    n = min(int(round(onset_s * rate_hz)), a.size)
    if n < 2:
        return a
    win = 0.5 - 0.5 * np.cos(2 * np.pi * (np.arange(n) + 0.5) / n)
    return np.convolve(a, win / win.sum(), mode="same")


def _path_from_toml(pieces, speed_kmh: float = 50.0, lead_s: float = 1.0, tail_s: float = 2.0,
                    rate_hz: float = DEFAULT_RATE_HZ, longitudinal: bool = False, onset_s: float = 0.5) -> Signal:
    return path_signal(pieces, speed_kmh, lead_s, tail_s, rate_hz, longitudinal=longitudinal, onset_s=onset_s)


#: ``[signal] kind`` names of this module, merged into the problem loader's generator lookup.
MANEUVERS = {
    "path": _path_from_toml,
    "steady_circle": steady_circle,
    "double_lane_change": double_lane_change,
    "slalom": slalom,
    "sine_with_dwell": sine_with_dwell,
    "roundabout_pass": roundabout_pass,
    "speed_event": speed_event,
}
