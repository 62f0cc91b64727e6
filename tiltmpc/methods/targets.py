"""What a tilt can reach: the largest tilt, the scale that brings a signal within it, the final tilt.

The largest renderable sustained acceleration is ``g sin(theta_max)`` with ``theta_max`` the
smaller of the tilt cap and the stroke's reach along the problem's axis.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from tiltmpc.problem import Problem
from tiltmpc.units import G


def reach_tilt(problem: Problem) -> float:
    """Largest tilt both the tilt cap and the stroke allow along the problem's axis [rad]."""
    lo, hi = problem.platform.tilt_range(problem.axis)
    return min(problem.limits.max_tilt, -lo, hi)


def suggested_scale(problem: Problem) -> float | None:
    """The largest absolute signal scale whose peak fits g sin(theta_max), or None if it fits.

    The signal may already be scaled (``Signal.scale``): with peak ``p`` after that scale ``s``,
    the answer is ``s * g sin(theta_max) / p``, rounded down to 3 significant digits (so that
    passing it as the scale brings every sample within reach)."""
    a_max = G * math.sin(reach_tilt(problem))
    peak = float(np.max(np.abs(problem.signal.a)))
    if peak <= a_max * (1 + 1e-9):
        return None
    s = getattr(problem.signal, "scale", 1.0) * a_max / peak
    q = 10.0 ** (math.floor(math.log10(s)) - 2)
    return math.floor(s / q * (1 + 1e-12)) * q


def reach_warning(problem: Problem) -> str | None:
    """Say how much of the signal no tilt can render (|a| > g sin theta_max), and the scale to pass."""
    th = reach_tilt(problem)
    a_max = G * math.sin(th)
    a = np.abs(problem.signal.a)
    out = a > a_max * (1 + 1e-9)
    if not np.any(out):
        return None
    peak = float(a.max())
    applied = getattr(problem.signal, "scale", 1.0)
    now = f" (the scale applied now is {applied:.6g})" if applied != 1.0 else ""
    hint = " (or check the unit: is it m/s2 read as g?)" if peak > 3 * G else ""
    return (f"{100 * out.mean():.1f} % of the signal ({out.sum()} samples, peak {peak / G:.3f} g) exceeds "
            f"the largest renderable {a_max / G:.3f} g (tilt {math.degrees(th):.2f} deg); "
            f"try scale <= {suggested_scale(problem):.3g}{now}{hint}")


def axis_problem(problem: Problem, axis: str) -> Problem:
    """The one-axis, one-channel problem of ``axis``: the lateral channel for roll, the longitudinal
    one for pitch, tilt alone."""
    sig = problem.signal
    one = replace(sig, a=sig.a if axis == "roll" else sig.a_long, a_long=None)
    return replace(problem, axis=axis, signal=one, settings=replace(problem.settings, motion="tilt"))


def reach_warnings(problem: Problem) -> list[str]:
    """:func:`reach_warning` of every channel: the problem's own and, on a two-channel problem, the
    longitudinal one by pitch (prefixed "longitudinal: "; the pose fits checked the lateral alone)."""
    out = [reach_warning(problem)]
    if problem.two_channel:
        w = reach_warning(axis_problem(problem, "pitch"))
        out.append(f"longitudinal: {w}" if w else None)
    return [w for w in out if w]


def final_tilt_target(problem: Problem, window_s: float = 1.0) -> float:
    """Tilt of the sustained final acceleration: asin of the reference's mean over its last second [rad].

    (A mean, not the last sample: a recorded signal's last sample carries its noise.)
    """
    sig = problem.signal
    tail = sig.a[sig.t >= sig.t[-1] - window_s]
    s = math.sin(reach_tilt(problem))
    return math.asin(max(-s, min(s, float(np.mean(tail)) / G)))
