"""The yardstick of the free form: a plain CasADi Opti + Ipopt transcription of the same problem.

Written the way one would write it without tuning: Opti (MX), tilt, rate and angular
acceleration on the signal's grid driven by piecewise-constant jerk with the exact
triple-integrator step, every cap a ``subject_to`` (rate at the samples and at the interval
midpoints, acceleration, tilt within the cap and the stroke's tilt interval, jerk cap if any),
the start level and at rest, objective

    (sum dt (g sin theta_k + r alpha_k - a_k)^2 + w_j sum dt u_k^2) / T  (+ the final-tilt term)

and Ipopt's default options.  It lives in benchmarks/ (not in tiltmpc) because it exists only
to be measured against :func:`tiltmpc.methods.casadi_nlp.fit_freeform` side by side (bench_fits.py).
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np

from tiltmpc.model.cue import G
from tiltmpc.methods.casadi_nlp import final_tilt_target
from tiltmpc.problem import Problem


def solve_plain(problem: Problem) -> dict:
    """Solve ``problem``'s free form with Opti; returns theta, omega, alpha, the cue RMS [g] and times."""
    t0 = time.perf_counter()
    sig, lim = problem.signal, problem.limits
    N, h, r = sig.t.size, sig.dt, problem.r
    opti = ca.Opti()
    X = opti.variable(3, N)
    U = opti.variable(1, N - 1)
    th, om, al = X[0, :], X[1, :], X[2, :]
    opti.subject_to(X[0, 1:] == th[:-1] + om[:-1] * h + al[:-1] * h ** 2 / 2 + U * h ** 3 / 6)
    opti.subject_to(X[1, 1:] == om[:-1] + al[:-1] * h + U * h ** 2 / 2)
    opti.subject_to(X[2, 1:] == al[:-1] + U * h)
    opti.subject_to(X[:, 0] == 0)
    m = 1 - 1e-6
    lo, hi = problem.platform.tilt_range(problem.axis)
    opti.subject_to(opti.bounded(max(-lim.max_tilt, lo) * m, th, min(lim.max_tilt, hi) * m))
    opti.subject_to(opti.bounded(-lim.max_rate * m, om, lim.max_rate * m))
    opti.subject_to(opti.bounded(-lim.max_rate * m, om[:-1] + al[:-1] * h / 2, lim.max_rate * m))
    opti.subject_to(opti.bounded(-lim.max_accel * m, al, lim.max_accel * m))
    if lim.max_jerk:
        opti.subject_to(opti.bounded(-lim.max_jerk * m, U, lim.max_jerk * m))
    e = G * ca.sin(th) + r * al - ca.DM(sig.a).T
    T = max(sig.duration, h)
    J = (ca.sumsqr(e) * h + problem.settings.jerk_weight * ca.sumsqr(U) * h) / T
    if problem.settings.final_tilt_weight > 0:
        J += problem.settings.final_tilt_weight * G ** 2 * (th[-1] - final_tilt_target(problem)) ** 2
    opti.minimize(J)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    t1 = time.perf_counter()
    try:
        sol = opti.solve()
        status = "optimal"
        val = sol.value
    except RuntimeError:
        status = "failed"
        val = opti.debug.value
    theta, alpha = np.ravel(val(th)), np.ravel(val(al))
    a_cue = G * np.sin(theta) + r * alpha
    rms = float(np.sqrt(np.mean((a_cue - sig.a) ** 2)) / G)
    return {"theta": theta, "omega": np.ravel(val(om)), "alpha": alpha, "rms_error_g": rms,
            "status": status, "iterations": int(opti.stats().get("iter_count", 0)),
            "build_time_s": t1 - t0, "solve_time_s": time.perf_counter() - t0}
