"""Physical constants and the unit spellings accepted at the edges (CLI, TOML, log headers).

One parser for every entry point, case-insensitive: ``g``, ``G``, ``Gs``, ``mg``,
``m/s2``, ``m/s^2``, ``m/s²``, ``ms-2`` ... for accelerations, ``s``, ``ms``, ``us`` for
time columns.  Inside tiltmpc everything is SI (m/s², s); these factors convert to SI:
``a_SI = value * factor``.
"""
from __future__ import annotations

import math

from tiltmpc.errors import SignalError

G = 9.80665  # standard gravity [m/s^2] (CGPM 1901)

#: canonical acceleration units -> factor to m/s^2
ACCEL_UNITS = {"g": G, "mg": G / 1000.0, "m/s2": 1.0}
#: accepted spellings (lower case, spaces removed) -> canonical unit
_ACCEL_ALIASES = {"g": "g", "gs": "g", "g0": "g", "mg": "mg", "milli-g": "mg", "millig": "mg",
                  "m/s2": "m/s2", "m/s^2": "m/s2", "m/s²": "m/s2", "ms-2": "m/s2", "ms^-2": "m/s2",
                  "m.s-2": "m/s2", "m/s/s": "m/s2", "mps2": "m/s2", "m/sec2": "m/s2", "m/sec^2": "m/s2",
                  "ms2": "m/s2"}      # `lat_acc_ms2`: no time unit is squared in a column name

#: time units of a time column -> factor to s
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_TIME_ALIASES = {"s": "s", "sec": "s", "secs": "s", "second": "s", "seconds": "s",
                 "ms": "ms", "msec": "ms", "millisecond": "ms", "milliseconds": "ms",
                 "us": "us", "µs": "us", "μs": "us", "usec": "us", "microseconds": "us",
                 "ns": "ns", "nanoseconds": "ns"}

#: [m/s^2] beyond any car's specific force (20 g): a larger reading is a unit, scale or sensor error
MAX_CAR_ACCEL = 20 * G
#: |a| below this peak [m/s^2] in a column said to be m/s2 looks like g (a car's 0.15 g)
LOOKS_LIKE_G_BELOW = 1.5
#: a peak above this [g] in a column said to be g looks like m/s2 (past a road tyre's grip)
LOOKS_LIKE_MS2_ABOVE = 2.5


def _key(unit: str) -> str:
    return "".join(str(unit).split()).lower()


def accel_unit(unit: str) -> str:
    """The canonical name (``g``, ``mg``, ``m/s2``) of an acceleration unit spelling."""
    canon = _ACCEL_ALIASES.get(_key(unit))
    if canon is None:
        raise SignalError(f"unit {unit!r} is not an acceleration unit; use one of g, mg, m/s2 "
                          f"(case-insensitive; also {', '.join(sorted(set(_ACCEL_ALIASES) - set(ACCEL_UNITS)))})")
    return canon


def accel_factor(unit: str) -> float:
    """Factor from ``unit`` to m/s^2 (``accel_factor('G') == 9.80665``)."""
    return ACCEL_UNITS[accel_unit(unit)]


def time_unit(unit: str) -> str:
    """The canonical name (``s``, ``ms``, ``us``, ``ns``) of a time unit spelling."""
    canon = _TIME_ALIASES.get(_key(unit))
    if canon is None:
        raise SignalError(f"time unit {unit!r} is not one of s, ms, us, ns (case-insensitive)")
    return canon


def time_factor(unit: str) -> float:
    """Factor from ``unit`` to seconds."""
    return TIME_UNITS[time_unit(unit)]


def unit_plausibility(peak_si: float, unit: str, column: str) -> str | None:
    """A warning when a driving signal's peak |a| [m/s^2] does not fit the unit it was read in.

    A column of m/s^2 whose peak is under 1.5 (0.15 g: barely a lane change) is more likely
    in g; one of g whose peak exceeds 2.5 g (more than road tyres give) is more likely m/s^2.
    """
    canon = accel_unit(unit)
    if not math.isfinite(peak_si) or peak_si == 0:
        return None
    raw = peak_si / ACCEL_UNITS[canon]
    if canon == "m/s2" and peak_si < LOOKS_LIKE_G_BELOW:
        return (f"column {column!r} read as m/s2 peaks at only {raw:.3g} m/s2 ({peak_si / G:.3f} g): "
                f"if it is in g, pass unit g (--unit g); it would peak at {raw:.3g} g")
    if canon == "g" and peak_si / G > LOOKS_LIKE_MS2_ABOVE:
        return (f"column {column!r} read as g peaks at {raw:.3g} g, more than a car's tyres give: "
                f"if it is in m/s2, pass unit m/s2 (--unit m/s2); it would peak at {raw / G:.3f} g")
    return None
