"""The yardstick of the pose free form: a plain CasADi Opti + Ipopt transcription of the same problem.

Written without tuning, independently of :mod:`tiltmpc.methods.casadi_nlp`: Opti (MX), for each
active coordinate (roll, pitch, surge, sway) value, rate, acceleration on the signal's grid and a
piecewise-constant jerk with the exact triple-integrator step; every cap a ``subject_to`` (tilt,
rate at the samples and at the interval midpoints, angular acceleration, translational
acceleration, tilt jerk if capped), the six leg lengths of the full pose (R = Ry(pitch) Rx(roll),
anchors from the platform geometry) within the stroke at every sample and their steps under
max_leg_speed * dt, start at home at rest; objective

    (w_lat sum dt (f_y - a_lat)^2 + w_long sum dt (f_x - a_long)^2 + w_j sum dt u^2) / T

with f = R^T (p_head'' + g e_z) written out again here, and Ipopt's default options.  It lives in
benchmarks/ because it exists only to be measured against ``fit_freeform`` side by side
(bench_two_axis.py).
"""
from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from tiltmpc.problem import Problem

G = 9.80665


def solve_plain_pose(problem: Problem, coords: tuple[str, ...]) -> dict:
    """Solve the pose free form with Opti; returns the total cue RMS [g] and times."""
    t0 = time.perf_counter()
    sig, lim, geo, st = problem.signal, problem.limits, problem.platform, problem.settings
    N, h = sig.t.size, sig.dt
    T = sig.t[-1] - sig.t[0]
    opti = ca.Opti()
    var = {}
    for c in coords:
        q, v, a, u = opti.variable(1, N), opti.variable(1, N), opti.variable(1, N), opti.variable(1, N - 1)
        opti.subject_to(q[1:] == q[:-1] + v[:-1] * h + a[:-1] * h ** 2 / 2 + u * h ** 3 / 6)
        opti.subject_to(v[1:] == v[:-1] + a[:-1] * h + u * h ** 2 / 2)
        opti.subject_to(a[1:] == a[:-1] + u * h)
        opti.subject_to(ca.vertcat(q[0], v[0], a[0]) == 0)
        if c in ("roll", "pitch"):
            opti.subject_to(opti.bounded(-lim.max_tilt, q, lim.max_tilt))
            opti.subject_to(opti.bounded(-lim.max_rate, v, lim.max_rate))
            opti.subject_to(opti.bounded(-lim.max_rate, v[:-1] + a[:-1] * h / 2, lim.max_rate))
            opti.subject_to(opti.bounded(-lim.max_accel, a, lim.max_accel))
            if lim.max_jerk:
                opti.subject_to(opti.bounded(-lim.max_jerk, u, lim.max_jerk))
        else:
            opti.subject_to(opti.bounded(-geo.max_linear_accel, a, geo.max_linear_accel))
        var[c] = (q, v, a, u)
    zero = (ca.DM.zeros(1, N),) * 3

    def get(c, k):
        return var[c][k] if c in var else zero[k]

    r, p, x, y = get("roll", 0), get("pitch", 0), get("surge", 0), get("sway", 0)
    cr, sr, cp, sp = ca.cos(r), ca.sin(r), ca.cos(p), ca.sin(p)
    for (px, py, pz), b in zip(geo.top_anchors, geo.base_anchors):
        # R p = Ry(p) Rx(r) p, written out
        rx = cp * px + sp * sr * py + sp * cr * pz
        ry = cr * py - sr * pz
        rz = -sp * px + cp * sr * py + cp * cr * pz
        L = ca.sqrt((x + rx - b[0]) ** 2 + (y + ry - b[1]) ** 2 + (geo.home_height + rz - b[2]) ** 2)
        opti.subject_to(opti.bounded(geo.leg_min, L, geo.leg_max))
        opti.subject_to(opti.bounded(-geo.max_leg_speed * h, L[1:] - L[:-1], geo.max_leg_speed * h))
    hh = problem.head_height
    rd, pd, rdd, pdd = get("roll", 1), get("pitch", 1), get("roll", 2), get("pitch", 2)
    xdd, ydd = get("surge", 2), get("sway", 2)
    fy = sp * sr * xdd + cr * ydd + G * cp * sr - hh * (rdd + pd ** 2 * sr * cr)
    fx = cp * xdd - G * sp + hh * (pdd * cr - 2 * rd * pd * sr)
    obj = st.lateral_weight * ca.sumsqr(fy - sig.a.reshape(1, -1))
    if sig.a_long is not None:
        obj += st.longitudinal_weight * ca.sumsqr(fx - sig.a_long.reshape(1, -1))
    obj += st.jerk_weight * sum(ca.sumsqr(var[c][3]) for c in coords)
    opti.minimize(obj * h / T)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": 3000})
    t1 = time.perf_counter()
    try:
        sol = opti.solve()
        status = "optimal"
    except RuntimeError:
        sol, status = opti.debug, "failed"
    e_lat = np.array(sol.value(fy)).ravel() - sig.a
    e_long = np.array(sol.value(fx)).ravel() - (sig.a_long if sig.a_long is not None else 0.0)
    rms = math.hypot(np.sqrt(np.mean(e_lat ** 2)), np.sqrt(np.mean(e_long ** 2))) / G
    return {"rms_total_g": rms, "status": status, "build_s": t1 - t0, "total_s": time.perf_counter() - t0}
