"""Solve a problem with one method and return one frozen result.

``solve(problem, method)`` is the single entry point every consumer (CLI,
batch, benchmarks, drivers) uses; the methods live in :mod:`baseline`,
:mod:`nlp` (segmented trapezoid and free-form, casadi) and :mod:`mpc` (osqp).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .cue import G, Metrics, TiltTrajectory, metrics
from .errors import ProblemError
from .problem import METHODS, Problem
from .trapezoid import RateProfile, Segment


@dataclass(frozen=True)
class FitResult:
    method: str
    status: str                       # "optimal", "suboptimal", "out_of_reach", "violates_limits", "failed"
    trajectory: TiltTrajectory        # on the signal's grid
    a_ref: np.ndarray                 # [m/s^2] the reference it was fitted to
    metrics: Metrics
    segments: tuple[Segment, ...] | None = None   # trapezoid methods
    profile: RateProfile | None = None
    solve_time_s: float = 0.0
    build_time_s: float = 0.0
    iterations: int = 0
    warnings: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)
    execution: object | None = None   # tiltmpc.execution.Execution: setpoints and executed motion

    @property
    def ok(self) -> bool:
        return self.status in ("optimal", "suboptimal", "out_of_reach")   # not "violates_limits"


def reach_tilt(problem: Problem) -> float:
    """Largest tilt both the tilt cap and the stroke allow along the problem's axis [rad]."""
    lo, hi = problem.platform.tilt_range(problem.axis)
    return min(problem.limits.max_tilt, -lo, hi)


def reach_warning(problem: Problem) -> str | None:
    """Say how much of the signal no tilt can render (|a| > g sin theta_max), and suggest a scale."""
    th = reach_tilt(problem)
    a_max = G * math.sin(th)
    a = np.abs(problem.signal.a)
    out = a > a_max * (1 + 1e-9)
    if not np.any(out):
        return None
    peak = float(a.max())
    ratio = a_max / peak
    digits = max(2 - int(math.floor(math.log10(ratio))) - 1, 2)
    scale = math.floor(ratio * 10 ** digits) / 10 ** digits
    hint = " (or check the unit: is it m/s2 read as g?)" if peak > 3 * G else ""
    return (f"{100 * out.mean():.1f} % of the signal ({out.sum()} samples, peak {peak / G:.3f} g) exceeds "
            f"the largest renderable {a_max / G:.3f} g (tilt {math.degrees(th):.2f} deg); "
            f"try scale <= {scale:.{digits}f}{hint}")


def finish(problem: Problem, method: str, status: str, traj: TiltTrajectory, *, segments=None,
           profile=None, solve_time_s=0.0, build_time_s=0.0, iterations=0, warnings=(), extra=None) -> FitResult:
    """Common tail of every method: metrics, reach warning, status."""
    warns = list(warnings)
    w = reach_warning(problem)
    if w:
        warns.append(w)
        if status == "optimal":
            status = "out_of_reach"
    m = metrics(traj, problem.signal.a, problem.limits, problem.platform)
    v = m.violations
    if v.any(1e-9) and status != "failed":
        status = "violates_limits"
        warns.append("the trajectory exceeds its limits (worst excess: " + ", ".join(
            f"{k} {x:.3g}" for k, x in v.as_dict().items() if x > 1e-9) + "); it must not be sent to a platform")
    from .vestibular import perception_metrics
    extra = {**perception_metrics(traj, problem.signal.a), **dict(extra or {})}
    return FitResult(method=method, status=status, trajectory=traj, a_ref=problem.signal.a, metrics=m,
                     segments=tuple(segments) if segments is not None else None, profile=profile,
                     solve_time_s=solve_time_s, build_time_s=build_time_s, iterations=iterations,
                     warnings=tuple(warns), extra=dict(extra or {}))


def solve(problem: Problem, method: str | None = None, execute: bool = True) -> FitResult:
    """Fit ``problem`` with ``method``; with ``execute`` the result carries its execution stage
    (jerk-limited setpoints and the executed motion, :func:`tiltmpc.execution.attach`)."""
    from .execution import attach
    method = method or problem.method
    if method not in METHODS:
        raise ProblemError(f"method {method!r} is not one of {METHODS}")
    if method == "baseline":
        from .baseline import fit_baseline as fit
    elif method == "nlp":
        from .nlp import fit_trapezoid_nlp as fit
    elif method == "freeform":
        from .nlp import fit_freeform as fit
    else:
        from .mpc import fit_mpc as fit
    result = fit(problem)
    return attach(result, problem) if execute else result


def evaluate_segments(problem: Problem, segments, t_start: float = 0.0, realize_jumps: bool = True,
                      method: str = "reference") -> FitResult:
    """Score given thesis segments on a problem's signal (jumps executed at the accel cap)."""
    from .trapezoid import limit_jumps, segments_to_profile

    t0 = time.perf_counter()
    prof = segments_to_profile(segments, t_start)
    if realize_jumps:
        prof = limit_jumps(prof, problem.limits.max_accel)
    traj = prof.sample(problem.signal.t, r=problem.r, axis=problem.axis)
    return finish(problem, method, "optimal", traj, segments=segments, profile=prof,
                  solve_time_s=time.perf_counter() - t0)
