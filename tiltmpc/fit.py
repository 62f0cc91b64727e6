"""Solve a problem with one method and return one frozen result.

``solve(problem, method)`` is the single entry point every consumer (CLI,
batch, benchmarks, drivers) uses; the methods live in :mod:`baseline`,
:mod:`nlp` (segmented trapezoid and free-form, casadi), :mod:`mpc` (osqp) and
:mod:`classic` (the classical tilt-coordination channel, the causal peer baseline).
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

    @property
    def ok(self) -> bool:
        return self.status in ("optimal", "suboptimal", "out_of_reach")   # not "violates_limits"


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


def final_state(traj: TiltTrajectory) -> dict:
    """Tilt [rad], rate [rad/s] and angular acceleration [rad/s^2] at the last sample.

    ``at_rest``: still, |rate| <= 0.1 deg/s and |accel| <= 1 deg/s^2 (well under the 3 deg/s
    rate threshold: a platform there can stop without a perceptible jolt).  ``at_home``: at
    rest and level too (|tilt| <= 0.1 deg).  A fit of a signal that ends in a sustained
    acceleration ends at rest but tilted, which is right; one that ends moving is cut short."""
    th, om, al = (float(x[-1]) for x in (traj.theta, traj.omega, traj.alpha))
    tol = {"tilt_rad": math.radians(0.1), "rate_rad_s": math.radians(0.1), "accel_rad_s2": math.radians(1.0)}
    at_rest = abs(om) <= tol["rate_rad_s"] and abs(al) <= tol["accel_rad_s2"]
    return {"t_s": float(traj.t[-1]), "tilt_rad": th, "rate_rad_s": om, "accel_rad_s2": al,
            "at_rest": at_rest, "at_home": at_rest and abs(th) <= tol["tilt_rad"], "rest_tolerance": tol}


def finish(problem: Problem, method: str, status: str, traj: TiltTrajectory, *, segments=None,
           profile=None, solve_time_s=0.0, build_time_s=0.0, iterations=0, warnings=(), extra=None) -> FitResult:
    """Common tail of every method: metrics, reach warning, status (the signal's load warnings first)."""
    warns = list(problem.signal.warnings) + list(warnings)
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
    fs = final_state(traj)
    # a tilt held to render a reference that ends at a sustained acceleration is expected; a
    # platform still moving, or tilted when the reference has ended, is worth a word
    held = math.asin(min(max(float(problem.signal.a[-1]) / G, -1.0), 1.0))
    if not fs["at_rest"] or abs(fs["tilt_rad"] - held) > math.radians(0.5):
        warns.append(f"the trajectory ends away from rest at t = {fs['t_s']:.3g} s: tilt "
                     f"{math.degrees(fs['tilt_rad']):.2f} deg, rate {math.degrees(fs['rate_rad_s']):.2f} deg/s, "
                     f"accel {math.degrees(fs['accel_rad_s2']):.3g} deg/s^2")
    from .vestibular import perception_metrics
    extra = {**perception_metrics(traj, problem.signal.a), "final_state": fs, **dict(extra or {})}
    return FitResult(method=method, status=status, trajectory=traj, a_ref=problem.signal.a, metrics=m,
                     segments=tuple(segments) if segments is not None else None, profile=profile,
                     solve_time_s=solve_time_s, build_time_s=build_time_s, iterations=iterations,
                     warnings=tuple(warns), extra=dict(extra or {}))


def solve(problem: Problem, method: str | None = None) -> FitResult:
    method = method or problem.method
    if method not in METHODS:
        raise ProblemError(f"method {method!r} is not one of {METHODS}")
    if method == "baseline":
        from .baseline import fit_baseline
        return fit_baseline(problem)
    if method == "nlp":
        from .nlp import fit_trapezoid_nlp
        return fit_trapezoid_nlp(problem)
    if method == "freeform":
        from .nlp import fit_freeform
        return fit_freeform(problem)
    if method == "classic":
        from .classic import fit_classic
        return fit_classic(problem)
    from .mpc import fit_mpc
    return fit_mpc(problem)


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
