"""The yardstick of the pose free form: a plain CasADi Opti + Ipopt transcription of the same problem.

Written without tuning, independently of :mod:`tiltmpc.methods.casadi_nlp`: Opti (MX), for each
active coordinate (roll, pitch, surge, sway) value, rate, acceleration on the signal's grid and a
piecewise-constant jerk with the exact triple-integrator step; every cap a ``subject_to`` (tilt,
rate at the samples and at the interval midpoints, angular acceleration, translational
acceleration, tilt jerk if capped), the six leg lengths of the full pose (R = Ry(pitch) Rx(roll),
anchors from the platform geometry) within the stroke at every sample and their steps under
max_leg_speed * dt, with ``leg_accel_jerk_caps`` (the default) the leg accelerations at the samples
(L'' = (|l'|^2 + l . l'' - L'^2) / L with R'' = Ry'' Rx p'^2 + 2 Ry' Rx' p' r' + Ry Rx'' r'^2
+ Ry' Rx p'' + Ry Rx' r'', the rotation matrices' derivatives written out) within 98 % of
max_leg_accel and their steps within 98 % of max_leg_jerk * dt, start at home at rest; objective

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


def _leg_accel(geo, top, base, s):
    """L'' of one leg from the rotation matrices' time derivatives (module doc); ``s`` = values,
    rates, accelerations of (roll, pitch, surge, sway)."""
    r, p, x, y, rd, pd, xd, yd, rdd, pdd, xdd, ydd = s
    cr, sr, cp, sp = ca.cos(r), ca.sin(r), ca.cos(p), ca.sin(p)
    P = ca.DM(top)

    def mat(rows):
        return [[rows[i][j] for j in range(3)] for i in range(3)]

    Rx, dRx, ddRx = (mat(m) for m in ([[1, 0, 0], [0, cr, -sr], [0, sr, cr]], [[0, 0, 0], [0, -sr, -cr], [0, cr, -sr]],
                                      [[0, 0, 0], [0, -cr, sr], [0, -sr, -cr]]))
    Ry, dRy, ddRy = (mat(m) for m in ([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], [[-sp, 0, cp], [0, 0, 0], [-cp, 0, -sp]],
                                      [[-cp, 0, -sp], [0, 0, 0], [sp, 0, -cp]]))

    def mul(A, B):
        return [[sum(A[i][k] * B[k][j] for k in range(3)) for j in range(3)] for i in range(3)]

    def app(A, v):
        return [sum(A[i][k] * float(v[k]) for k in range(3)) for i in range(3)]

    Rp, dRyRx, RydRx = app(mul(Ry, Rx), P), app(mul(dRy, Rx), P), app(mul(Ry, dRx), P)
    ddp = [app(mul(ddRy, Rx), P), app(mul(dRy, dRx), P), app(mul(Ry, ddRx), P)]
    l = [x + Rp[0] - base[0], y + Rp[1] - base[1], geo.home_height + Rp[2] - base[2]]
    ld = [xd + pd * dRyRx[0] + rd * RydRx[0], yd + pd * dRyRx[1] + rd * RydRx[1], pd * dRyRx[2] + rd * RydRx[2]]
    lddr = [pd ** 2 * ddp[0][i] + 2 * pd * rd * ddp[1][i] + rd ** 2 * ddp[2][i] + pdd * dRyRx[i] + rdd * RydRx[i]
            for i in range(3)]
    ldd = [xdd + lddr[0], ydd + lddr[1], lddr[2]]
    L = ca.sqrt(l[0] ** 2 + l[1] ** 2 + l[2] ** 2)
    Ld = (l[0] * ld[0] + l[1] * ld[1] + l[2] * ld[2]) / L
    return (ld[0] ** 2 + ld[1] ** 2 + ld[2] ** 2 + l[0] * ldd[0] + l[1] * ldd[1] + l[2] * ldd[2] - Ld ** 2) / L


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
        if st.leg_accel_jerk_caps:
            Ldd = _leg_accel(geo, (px, py, pz), b, [get(c, k) for k in range(3) for c in ("roll", "pitch", "surge", "sway")])
            cap_a, cap_j = 0.98 * geo.max_leg_accel, 0.98 * geo.max_leg_jerk * h
            end = N - 1 if st.end_at_home else N
            opti.subject_to(opti.bounded(-cap_a, Ldd[1:end], cap_a))
            opti.subject_to(opti.bounded(-cap_j, Ldd[1:] - Ldd[:-1], cap_j))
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
