"""CasADi/Ipopt fits (the only casadi importer): the segmented-trapezoid NLP and the free-form optimum.

Segmented trapezoid
-------------------
A lead rest of ``t0``, then K segments, then a rest to the end of the signal.  Segment k
(sign s_k from its initial guess) is three phases of constant angular acceleration::

    ramp (d_a, alpha_a)  ->  hold (d_h, 0)  ->  ramp (d_d, alpha_d),   alpha_a d_a + alpha_d d_d = 0

so each segment starts and ends at rest and the rate is continuous everywhere (no velocity
jumps).  Caps: |alpha| <= max_accel (bounds), s_k alpha_a d_a <= max_rate, |theta| <= max_tilt
and the six leg lengths within the stroke at every segment end (the tilt is monotone inside a
segment, so its extremes are there: the constraints are exact).  Objective: the integral of
(g sin theta + r alpha - a_ref(t))^2 over the signal, each phase integrated by Gauss-Legendre
quadrature at nodes that move with the phase durations; a_ref(t) is a casadi B-spline
interpolant of the samples.  Optional weight on the final tilt matching asin(a_end / g).

Free form
---------
Tilt, rate and acceleration on the signal's grid driven by piecewise-constant jerk (exact
triple-integrator discretisation), the same caps (and the stroke at every sample), objective
sum dt (g sin theta_k + r alpha_k - a_k)^2 + w_j sum dt u_k^2: the best any profile can do.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .cue import G
from .fit import FitResult, finish
from .geometry import PlatformGeometry
from .problem import Problem
from .trapezoid import RateProfile, limit_jumps, profile_to_segments

_INTERP = "linear"
_IPOPT_QUIET = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}


# ------------------------------------------------------------------------------------------
# leg lengths in casadi (tested equal to geometry.py and Pinocchio)
# ------------------------------------------------------------------------------------------
def _rot_rpy(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = ca.cos(roll), ca.sin(roll), ca.cos(pitch), ca.sin(pitch), ca.cos(yaw), ca.sin(yaw)
    Rx = ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, cr, -sr), ca.horzcat(0, sr, cr))
    Ry = ca.vertcat(ca.horzcat(cp, 0, sp), ca.horzcat(0, 1, 0), ca.horzcat(-sp, 0, cp))
    Rz = ca.vertcat(ca.horzcat(cy, -sy, 0), ca.horzcat(sy, cy, 0), ca.horzcat(0, 0, 1))
    return Rz @ Ry @ Rx


def casadi_leg_lengths_pose(geometry: PlatformGeometry, translation, rpy):
    """Six leg lengths of a pose (translation, roll-pitch-yaw with R = Rz Ry Rx) as casadi expressions."""
    R = _rot_rpy(rpy[0], rpy[1], rpy[2])
    t = ca.vertcat(translation[0], translation[1], translation[2])
    out = []
    for p, b in zip(geometry.top_anchors, geometry.base_anchors):
        l = t + R @ ca.DM(p) - ca.DM(b)
        out.append(ca.sqrt(ca.sumsqr(l)))
    return ca.vertcat(*out)


def casadi_leg_lengths(geometry: PlatformGeometry, theta, axis: str = "roll"):
    """Leg lengths of a pure tilt about the platform centre at home height (see geometry.tilt_rotation)."""
    rpy = (theta, 0, 0) if axis == "roll" else (0, -theta, 0)
    return casadi_leg_lengths_pose(geometry, geometry.home_translation, rpy)


def _leg_function(geometry: PlatformGeometry, axis: str) -> ca.Function:
    th = ca.SX.sym("theta")
    return ca.Function("legs", [th], [casadi_leg_lengths(geometry, th, axis)])


def _status(stats: dict) -> str:
    s = stats.get("return_status", "")
    if s in ("Solve_Succeeded",):
        return "optimal"
    if s in ("Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded",
             "Search_Direction_Becomes_Too_Small"):
        return "suboptimal"
    return "failed"


# ------------------------------------------------------------------------------------------
# segmented trapezoid
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrapezoidGuess:
    """Initial guess / sign structure: lead rest and per segment (d_a, d_h, d_d, omega_peak)."""

    t0: float
    segments: tuple[tuple[float, float, float, float], ...]


def guess_from_profile(profile: RateProfile, max_accel: float, duration: float,
                       min_tilt: float = 1e-4) -> TrapezoidGuess:
    """Cut a profile at its zero-rate instants into single-sign runs, one trapezoid guess each."""
    p = limit_jumps(profile, max_accel)
    t, w = np.asarray(p.t, float), np.asarray(p.omega, float)
    # refine knots with zero crossings inside pieces
    tt, ww = [t[0]], [w[0]]
    for k in range(len(t) - 1):
        if w[k] * w[k + 1] < 0:
            tz = t[k] + (t[k + 1] - t[k]) * w[k] / (w[k] - w[k + 1])
            tt.append(tz); ww.append(0.0)
        tt.append(t[k + 1]); ww.append(w[k + 1])
    t, w = np.array(tt), np.array(ww)
    segs = []
    k = 0
    while k < len(t) - 1:
        if abs(w[k]) < 1e-12 and abs(w[k + 1]) < 1e-12:
            k += 1
            continue
        j = k + 1
        while j < len(t) - 1 and abs(w[j]) > 1e-12:
            j += 1
        ts, ws = t[k:j + 1], w[k:j + 1]
        dth = float(np.sum(np.diff(ts) * (ws[:-1] + ws[1:]) / 2))
        if abs(dth) >= min_tilt:
            ipk = int(np.argmax(np.abs(ws)))
            jpk = len(ws) - 1 - int(np.argmax(np.abs(ws[::-1])))
            wp = float(ws[ipk])
            d_a, d_d = ts[ipk] - ts[0], ts[-1] - ts[jpk]
            d_a = max(d_a, abs(wp) / max_accel)
            d_d = max(d_d, abs(wp) / max_accel)
            d_h = max(abs(dth / wp) - (d_a + d_d) / 2, 0.0) if wp else 0.0
            segs.append((float(ts[0]), d_a, d_h, d_d, wp))
        k = j
    if not segs:
        return TrapezoidGuess(0.0, ())
    t0 = segs[0][0]
    out, tc = [], t0
    for ts0, d_a, d_h, d_d, wp in segs:
        gap = max(ts0 - tc, 0.0)
        out.append((gap, d_a, d_h, d_d, wp))
        tc = max(tc, ts0) + d_a + d_h + d_d
    total = t0 + sum(g + a + h + d for g, a, h, d, _ in out)
    if total > duration:  # squeeze the holds and gaps to fit into the signal
        f = duration / total * 0.999
        out = [(g * f, a, h * f, d, wp) for g, a, h, d, wp in out]
        t0 *= f
    # fold the rests between segments into the holds of the previous segment's structure:
    # the NLP has no gaps, so a gap becomes part of the next segment's lead (hold at zero is
    # expressed as a zero-acceleration start ramp). Keep it simple: add the gap to t0 for the
    # first segment and as an extra zero-rate phase for the others via a separate lead list.
    return TrapezoidGuess(t0, tuple((g, a, h, d, wp) for g, a, h, d, wp in out))


def _gauss(n: int):
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1) / 2, w / 2


def build_trapezoid_nlp(problem: Problem, guess: TrapezoidGuess):
    """Build the segmented-trapezoid NLP for a sign structure; return (solver, x0, lbx, ubx, lbg, ubg, unpack)."""
    sig = problem.signal
    lim = problem.limits
    r, Tsig = problem.r, float(sig.t[-1])
    K = len(guess.segments)
    ref = ca.interpolant("a_ref", _INTERP, [sig.t], sig.a)
    nq = problem.settings.quad_nodes
    legs = _leg_function(problem.platform, problem.axis)

    # variables: t0, then per segment: gap, d_a, d_h, d_d, alpha_a, alpha_d
    x = ca.SX.sym("x", 1 + 6 * K)
    t0 = x[0]
    J = 0
    g_list, lbg, ubg = [], [], []
    tc, th, = t0, 0.0
    pieces = []   # (t_start, duration, theta_start, omega_start, alpha, nodes)

    def add_phase(ts, d, th0, w0, al, n):
        s, wq = _gauss(n)
        tq = ts + d * ca.DM(s)
        tau = d * ca.DM(s)
        thq = th0 + w0 * tau + al * tau ** 2 / 2
        e = G * ca.sin(thq) + r * al - ref(tq)
        return d * ca.dot(ca.DM(wq), e ** 2)

    def nodes_for(d_guess):
        return int(min(max(nq, math.ceil(6 * d_guess)), 400))

    J += add_phase(0.0, t0, 0.0, 0.0, 0.0, nodes_for(guess.t0))
    theta_ends = []
    for k, (gap, d_a, d_h, d_d, wp) in enumerate(guess.segments):
        v = x[1 + 6 * k: 1 + 6 * (k + 1)]
        gp, da, dh, dd, aa, ad = v[0], v[1], v[2], v[3], v[4], v[5]
        # gap: rest at the current tilt
        J += add_phase(tc, gp, th, 0.0, 0.0, nodes_for(gap)); tc = tc + gp
        J += add_phase(tc, da, th, 0.0, aa, nodes_for(d_a))
        w = aa * da; th = th + aa * da ** 2 / 2; tc = tc + da
        J += add_phase(tc, dh, th, w, 0.0, nodes_for(d_h))
        th = th + w * dh; tc = tc + dh
        J += add_phase(tc, dd, th, w, ad, nodes_for(d_d))
        th = th + w * dd + ad * dd ** 2 / 2; tc = tc + dd
        s = 1.0 if wp >= 0 else -1.0
        g_list += [aa * da + ad * dd, s * aa * da]; lbg += [0.0, 0.0]; ubg += [0.0, lim.max_rate * (1 - 1e-6)]
        theta_ends.append(th)
        g_list.append(legs(th)); lbg += [problem.platform.leg_min + 1e-7] * 6; ubg += [problem.platform.leg_max - 1e-7] * 6
        g_list.append(th); lbg.append(-lim.max_tilt * (1 - 1e-6)); ubg.append(lim.max_tilt * (1 - 1e-6))
    g_list.append(tc); lbg.append(0.0); ubg.append(Tsig)
    # tail: rest at the final tilt until the end of the signal
    tail_guess = Tsig - guess.t0 - sum(sum(sg[:4]) for sg in guess.segments)
    J += add_phase(tc, Tsig - tc, th, 0.0, 0.0, nodes_for(max(tail_guess, 0.0)))
    if problem.settings.final_tilt_weight > 0:
        th_target = math.asin(max(-1.0, min(1.0, float(sig.a[-1]) / G)))
        J += problem.settings.final_tilt_weight * Tsig * G ** 2 * (th - th_target) ** 2
    J = J / Tsig
    nlp = {"x": x, "f": J, "g": ca.vertcat(*g_list)}
    opts = dict(_IPOPT_QUIET)
    opts.update({"ipopt.max_iter": problem.settings.max_iter, "ipopt.tol": 1e-12,
                 "ipopt.acceptable_tol": 1e-8, "ipopt.mu_strategy": "adaptive"})
    solver = ca.nlpsol("trapezoid", "ipopt", nlp, opts)
    # bounds and initial guess
    lbx, ubx, x0 = [0.0], [Tsig], [guess.t0]
    amax = lim.max_accel * (1 - 1e-6)
    for gap, d_a, d_h, d_d, wp in guess.segments:
        s = 1.0 if wp >= 0 else -1.0
        lbx += [0.0, 0.0, 0.0, 0.0] + ([0.0, -amax] if s > 0 else [-amax, 0.0])
        ubx += [Tsig] * 4 + ([amax, 0.0] if s > 0 else [0.0, amax])
        x0 += [gap, d_a, d_h, d_d, wp / d_a if d_a > 0 else 0.0, -wp / d_d if d_d > 0 else 0.0]
    return solver, np.array(x0), np.array(lbx), np.array(ubx), np.array(lbg), np.array(ubg)


def profile_from_x(xv, K: int) -> RateProfile:
    """Solution vector -> rate knots."""
    xv = np.asarray(xv, float).ravel()
    tc = max(xv[0], 0.0)
    ts, ws = [0.0, tc], [0.0, 0.0]
    for k in range(K):
        gp, da, dh, dd, aa, ad = np.maximum(xv[1 + 6 * k: 4 + 6 * k + 1], 0.0).tolist()[:4] + \
            xv[5 + 6 * k: 7 + 6 * k].tolist()
        tc += gp; ts.append(tc); ws.append(0.0)
        w = aa * da
        tc += da; ts.append(tc); ws.append(w)
        tc += dh; ts.append(tc); ws.append(w)
        tc += dd; ts.append(tc); ws.append(0.0)   # end at rest (equality constraint)
    return RateProfile(np.array(ts), np.array(ws))


def _solve_from(problem: Problem, guess: TrapezoidGuess):
    t_build = time.perf_counter()
    solver, x0, lbx, ubx, lbg, ubg = build_trapezoid_nlp(problem, guess)
    t_solve = time.perf_counter()
    x0 = np.clip(x0, lbx, ubx)
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    prof = profile_from_x(np.array(sol["x"]), len(guess.segments))
    status = _status(stats)
    if status != "failed":
        prof = _polish(problem, prof)
    return prof, status, int(stats.get("iter_count", 0)), t_solve - t_build, time.perf_counter() - t_solve


def _sampled_cost(problem: Problem, prof: RateProfile) -> float:
    tr = prof.sample(problem.signal.t, r=problem.r, axis=problem.axis)
    return float(np.mean((tr.a_cue - problem.signal.a) ** 2))


def _polish(problem: Problem, prof: RateProfile, max_params: int = 120) -> RateProfile:
    """Refine an NLP solution on the exact sampled objective (the reported metric).

    The quadrature objective sees a sampled reference through an interpolant, which biases
    the breakpoints by a fraction of a sample where the reference has corners.  Here each
    segment is re-parameterised with box bounds only (rest before it, extra ramp times beyond
    |omega| / max_accel, hold, peak rate), so the acceleration and rate caps hold by
    construction; the result is kept only if it lowers the sampled cost and stays within
    every limit (tilt, stroke and the signal's end are checked after the fact).
    """
    from scipy.optimize import least_squares

    from .cue import violations as limit_violations

    lim = problem.limits
    amax = lim.max_accel * (1 - 1e-6)
    wmax = lim.max_rate * (1 - 1e-6)
    t, w = np.asarray(prof.t, float), np.asarray(prof.omega, float)
    # knots come in groups of 4 per segment after the lead pair: (gap end, peak, hold end, rest)
    segs = []
    prev_end = t[1]
    for k in range(2, len(t) - 3, 4):
        gap = t[k] - prev_end
        d_a, d_h, d_d = t[k + 1] - t[k], t[k + 2] - t[k + 1], t[k + 3] - t[k + 2]
        wp = w[k + 1]
        segs.append([gap, max(d_a - abs(wp) / amax, 0.0), d_h, max(d_d - abs(wp) / amax, 0.0), wp])
        prev_end = t[k + 3]
    if not segs or 5 * len(segs) + 1 > max_params:
        return prof
    signs = [1.0 if s[4] >= 0 else -1.0 for s in segs]
    x0 = np.concatenate([[t[1]], np.concatenate([[s[0], s[1], s[2], s[3], abs(s[4])] for s in segs])])
    lb = np.zeros_like(x0)
    ub = np.full_like(x0, float(problem.signal.t[-1]))
    ub[5::5] = wmax
    x0 = np.clip(x0, lb, ub)
    sig = problem.signal

    def build(x):
        tc = x[0]
        ts, ws = [0.0, tc], [0.0, 0.0]
        for k, sg in enumerate(signs):
            gap, ta, dh, td, wa = x[1 + 5 * k: 6 + 5 * k]
            wp = sg * wa
            for d, rate in ((gap, 0.0), (wa / amax + ta, wp), (dh, wp), (wa / amax + td, 0.0)):
                tc += d; ts.append(tc); ws.append(rate)
        return RateProfile(np.array(ts), np.array(ws))

    def resid(x):
        tr = build(x).sample(sig.t, r=problem.r, axis=problem.axis)
        return (tr.a_cue - sig.a) / math.sqrt(sig.t.size)

    try:
        sol = least_squares(resid, x0, bounds=(lb, ub), method="trf", diff_step=1e-7, max_nfev=100,
                            ftol=1e-15, xtol=1e-15, gtol=1e-15,
                            x_scale="jac")
    except (ValueError, np.linalg.LinAlgError):
        return prof
    cand = build(sol.x)
    if cand.end_time > sig.t[-1] + 1e-9:
        return prof
    tr = cand.sample(sig.t, r=problem.r, axis=problem.axis)
    if limit_violations(tr, lim, problem.platform).any(1e-12):
        return prof
    return cand if _sampled_cost(problem, cand) < _sampled_cost(problem, prof) else prof


def fit_trapezoid_nlp(problem: Problem) -> FitResult:
    """Segmented-trapezoid NLP, started from the baseline (and the problem's reference, if any)."""
    from .baseline import fit_baseline
    from .trapezoid import segments_to_profile

    t_all = time.perf_counter()
    sig = problem.signal
    base = fit_baseline(problem)
    starts = [("baseline", base.profile)]
    if problem.reference is not None and problem.reference.segments:
        starts.append(("reference", segments_to_profile(problem.reference.segments, problem.reference.t_start)))
    candidates = []
    build_time = 0.0
    iters = 0
    for name, prof in starts:
        guess = guess_from_profile(prof, problem.limits.max_accel, float(sig.t[-1]))
        if not guess.segments:
            continue
        p, status, it, tb, ts = _solve_from(problem, guess)
        build_time += tb
        iters += it
        traj = p.sample(sig.t, r=problem.r, axis=problem.axis)
        res = finish(problem, "nlp", status, traj, profile=p)
        candidates.append((not res.metrics.violations.any(1e-7), -res.metrics.rms_error_g, name, res, p))
    warnings = []
    if not candidates:
        p = RateProfile(np.array([0.0]), np.array([0.0]))
        status = "optimal"
        warnings.append("the signal implies no tilt motion: the fit is the neutral pose")
        chosen = "none"
    else:
        feasible, _, chosen, res, p = max(candidates, key=lambda c: (c[0], c[1]))
        status = res.status if feasible else "failed"
        if not feasible:
            warnings.append("no start gave a trajectory within the limits")
        if base.metrics.rms_error_g < res.metrics.rms_error_g and not base.metrics.violations.any(1e-7):
            warnings.append(f"NLP ({res.metrics.rms_error_g:.3e} g) did not improve on the baseline "
                            f"({base.metrics.rms_error_g:.3e} g)")
    traj = p.sample(sig.t, r=problem.r, axis=problem.axis)
    segs = profile_to_segments(p)
    return finish(problem, "nlp", status, traj, segments=segs, profile=p, build_time_s=build_time,
                  solve_time_s=time.perf_counter() - t_all, iterations=iters, warnings=warnings,
                  extra={"n_segments": len(segs), "start": chosen,
                         "baseline_rms_error_g": base.metrics.rms_error_g})
