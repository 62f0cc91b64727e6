"""The method registry: which module fits which method, loaded only when that method runs.

``fit(problem, method)`` returns the method's :class:`~tiltmpc.methods.result.FitResult` on the
signal's grid (no execution stage: :func:`tiltmpc.solution.solve` adds it).  The registry names
modules rather than importing them, so casadi and osqp load only for the methods that need them.
"""
from __future__ import annotations

import importlib
from dataclasses import replace
import time

from tiltmpc.blas_threads import one_blas_thread
from tiltmpc.errors import ProblemError
from tiltmpc.methods.result import FitResult, finish
from tiltmpc.model.trapezoid import limit_jumps, segments_to_profile
from tiltmpc.problem import METHODS, Problem

# method -> (module, function); every module's function takes the Problem and returns a FitResult
REGISTRY = {
    "baseline": ("tiltmpc.methods.baseline", "fit_baseline"),
    "nlp": ("tiltmpc.methods.casadi_nlp", "fit_trapezoid_nlp"),
    "freeform": ("tiltmpc.methods.casadi_nlp", "fit_freeform"),
    "mpc": ("tiltmpc.methods.mpc", "fit_mpc"),
    "classic": ("tiltmpc.methods.classic", "fit_classic"),
}
assert set(REGISTRY) == set(METHODS)


def fit(problem: Problem, method: str | None = None) -> FitResult:
    """Fit ``problem`` with ``method`` (default: the problem's own), BLAS at one thread."""
    method = method or problem.method
    if method not in REGISTRY:
        raise ProblemError(f"method {method!r} is not one of {METHODS}")
    module, name = REGISTRY[method]
    with one_blas_thread():
        result = getattr(importlib.import_module(module), name)(problem)
    if problem.settings.end_at_home and not (method == "freeform" and problem.pose_problem):
        # only the pose free form has the end constraint; the others would silently not end there
        result = replace(result, warnings=(*result.warnings, f"end_at_home applies to the pose free form (two "
                                           f"channels or translation) only: this {method} fit is not held to end at home"))
    return result


def evaluate_segments(problem: Problem, segments, t_start: float = 0.0, realize_jumps: bool = True,
                      method: str = "reference") -> FitResult:
    """Score given thesis segments on a problem's signal (jumps executed at the accel cap)."""
    t0 = time.perf_counter()
    prof = segments_to_profile(segments, t_start)
    if realize_jumps:
        prof = limit_jumps(prof, problem.limits.max_accel)
    traj = prof.sample(problem.signal.t, r=problem.r, axis=problem.axis)
    return finish(problem, method, "optimal", traj, segments=segments, profile=prof,
                  solve_time_s=time.perf_counter() - t0)
