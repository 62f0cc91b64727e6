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

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .cue import G, metrics
from .fit import FitResult, finish, reach_tilt
from .geometry import PlatformGeometry
from .problem import Problem
from .trapezoid import RateProfile, profile_to_segments
from .trapezoid_fit import TrapezoidGuess, guess_from_profile, polish, profile_from_x, sampled_cost

_INTERP = "bspline"   # C2 reference: Newton converges (a linear one has kinks at every sample)
_TOL, _ACC_TOL = 1e-11, 1e-7   # Ipopt: tol, acceptable tol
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


def final_tilt_target(problem: Problem, window_s: float = 1.0) -> float:
    """Tilt of the sustained final acceleration: asin of the reference's mean over its last second [rad].

    (A mean, not the last sample: a recorded signal's last sample carries its noise.)
    """
    sig = problem.signal
    tail = sig.a[sig.t >= sig.t[-1] - window_s]
    s = math.sin(reach_tilt(problem))
    return math.asin(max(-s, min(s, float(np.mean(tail)) / G)))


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
def _gauss(n: int):
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1) / 2, w / 2


@dataclass
class TrapezoidNlp:
    """A built segmented-trapezoid NLP: the casadi problem, its bounds and start, and its solvers.

    ``solver(warm)`` creates (once) the Ipopt solver: cold (a fresh barrier, explores) or warm
    (a small barrier and no push away from active constraints: stays in the start's basin).
    """

    nlp: dict
    opts: dict
    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    _solvers: dict = field(default_factory=dict)

    def solver(self, warm: bool = False):
        if warm not in self._solvers:
            opts = dict(self.opts)
            if warm:
                opts.update({"ipopt.mu_init": 1e-5, "ipopt.warm_start_init_point": "yes",
                             "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9,
                             "ipopt.warm_start_slack_bound_push": 1e-9})
            self._solvers[warm] = ca.nlpsol("trapezoid", "ipopt", self.nlp, opts)
        return self._solvers[warm]

    def solve(self, warm: bool = False):
        """(x, status, iterations) from the built start."""
        s = self.solver(warm)
        sol = s(x0=np.clip(self.x0, self.lbx, self.ubx), lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        stats = s.stats()
        return np.array(sol["x"]).ravel(), _status(stats), int(stats.get("iter_count", 0))


def build_trapezoid_nlp(problem: Problem, guess: TrapezoidGuess, max_iter: int | None = None) -> TrapezoidNlp:
    """The segmented-trapezoid NLP of one sign structure.

    Variables: t0, then per segment [gap, d_1..d_P, alpha_1..alpha_P], then the lifted start
    time and tilt of every segment after the first and of the final rest (multiple shooting:
    equality constraints tie them to the previous segment's end, so each quadrature node
    depends on its own segment's variables only and the Jacobian and Hessian stay sparse).
    """
    sig, lim, geom = problem.signal, problem.limits, problem.platform
    r, Tsig = problem.r, float(sig.t[-1])
    P, K = guess.phases, len(guess.segments)
    m = 1 - 1e-6                        # caps shrunk so Ipopt's tolerance cannot leak past them
    amax, wmax, tmax = lim.max_accel * m, lim.max_rate * m, lim.max_tilt * m
    ref = ca.interpolant("a_ref", _INTERP, [sig.t], sig.a)
    nq = problem.settings.quad_nodes
    legs = _leg_function(geom, problem.axis)
    nseg = 1 + (1 + 2 * P) * K
    x = ca.SX.sym("x", nseg + 2 * K)
    lifted = x[nseg:]

    terms = []   # (node times, weights * duration, cue at the nodes); reference evaluated in one call

    def phase_cost(ts, d, th0, w0, al, d_guess):
        n = int(min(max(nq, math.ceil(6 * d_guess)), 400))
        s, wq = _gauss(n)
        tau = d * ca.DM(s)
        terms.append((ts + tau, d * ca.DM(wq), G * ca.sin(th0 + w0 * tau + al * tau ** 2 / 2) + r * al))

    phase_cost(0.0, x[0], 0.0, 0.0, 0.0, guess.t0)
    g, lbg, ubg = [], [], []
    tc, th = x[0], 0.0
    lbx, ubx, x0 = [0.0], [Tsig], [guess.t0]
    lift_lb, lift_ub, lift_x0 = [], [], []
    tc_g, th_g = guess.t0, 0.0            # the guess's own start time and tilt of each segment
    for k, (gap, d_g, a_g, sg) in enumerate(guess.segments):
        if k > 0:                         # lifted start of segment k
            S, TH = lifted[2 * (k - 1)], lifted[2 * (k - 1) + 1]
            g += [S - tc, TH - th]; lbg += [0.0, 0.0]; ubg += [0.0, 0.0]
            tc, th = S, TH
            lift_lb += [0.0, -tmax]; lift_ub += [Tsig, tmax]; lift_x0 += [tc_g, th_g]
        v = x[1 + (1 + 2 * P) * k: 1 + (1 + 2 * P) * (k + 1)]
        phase_cost(tc, v[0], th, 0.0, 0.0, gap)
        tc, w = tc + v[0], 0.0
        tc_g += gap
        wg = 0.0
        for j in range(P):
            d, al = v[1 + j], v[1 + P + j]
            phase_cost(tc, d, th, w, al, d_g[j])
            th, w, tc = th + w * d + al * d ** 2 / 2, w + al * d, tc + d
            th_g, wg, tc_g = th_g + wg * d_g[j] + a_g[j] * d_g[j] ** 2 / 2, wg + a_g[j] * d_g[j], tc_g + d_g[j]
            if j < P - 1:               # interior knot: keep the segment's sign, cap the rate
                g.append(sg * w); lbg.append(0.0); ubg.append(wmax)
        g += [w, th, legs(th)]
        lbg += [0.0, -tmax] + [geom.leg_min + 1e-7] * 6
        ubg += [0.0, tmax] + [geom.leg_max - 1e-7] * 6
        first = [0.0, amax] if sg > 0 else [-amax, 0.0]
        last = [-amax, 0.0] if sg > 0 else [0.0, amax]
        # middle phases are holds (alpha = 0): the thesis' plain trapezoid
        # the first segment's rest is the lead rest t0 (a second variable for it would be degenerate)
        lbx += [0.0] * (1 + P) + [first[0]] + [0.0] * (P - 2) + [last[0]]
        ubx += [0.0 if k == 0 else Tsig] + [Tsig] * P + [first[1]] + [0.0] * (P - 2) + [last[1]]
        x0 += [0.0 if k == 0 else gap, *d_g, *a_g]
    S, TH = lifted[2 * K - 2], lifted[2 * K - 1]     # lifted start of the final rest
    g += [S - tc, TH - th]; lbg += [0.0, 0.0]; ubg += [0.0, 0.0]
    tc, th = S, TH
    lift_lb += [0.0, -tmax]; lift_ub += [Tsig, tmax]; lift_x0 += [tc_g, th_g]
    lbx, ubx, x0 = lbx + lift_lb, ubx + lift_ub, x0 + lift_x0
    g.append(tc); lbg.append(0.0); ubg.append(Tsig)
    phase_cost(tc, Tsig - tc, th, 0.0, 0.0, max(Tsig - tc_g, 0.0))
    tq = ca.vertcat(*[tt for tt, _, _ in terms])
    cq = ca.vertcat(*[c for _, _, c in terms])
    wq = ca.vertcat(*[wt for _, wt, _ in terms])
    e = cq - ref.map(tq.numel())(tq.T).T
    J_extra = 0
    if problem.settings.final_tilt_weight > 0:
        th_target = final_tilt_target(problem)
        J_extra = problem.settings.final_tilt_weight * Tsig * G ** 2 * (th - th_target) ** 2
    g = ca.vertcat(*g)
    J = (ca.dot(wq, e ** 2) + J_extra) / Tsig
    opts = dict(_IPOPT_QUIET)
    opts.update({"ipopt.max_iter": max_iter or problem.settings.max_iter, "ipopt.tol": _TOL,
                 "ipopt.acceptable_tol": _ACC_TOL, "ipopt.acceptable_iter": 5,
                 "ipopt.mu_strategy": "adaptive",
                 "hess_lag": _hessian_of_lagrangian(x, e, wq, cq, tq, ref, (J_extra) / Tsig, g, Tsig)})
    return TrapezoidNlp({"x": x, "f": J, "g": g}, opts, np.array(x0), np.array(lbx), np.array(ubx),
                        np.array(lbg), np.array(ubg))


def _hessian_of_lagrangian(x, e, w, c, tq, ref, J_extra, g, T):
    """Exact Hessian of the Lagrangian, assembled from cheap parts.

    J = sum_i w_i e_i^2 / T with e = c(x) - a_ref(t(x)); the node times t and the weights w are
    linear in x, so with E = diag(e), W = diag(w), Jt = dt/dx (constant)

        T/2 * d2J = Je' W Je + Jw' E Je + Je' E Jw + d2(sum_i w_i e_i c_i)|_(w, e frozen)
                    - Jt' diag(w e a_ref''(t)) Jt

    which evaluates the interpolant's second derivative as plain values (casadi's own Hessian
    through the mapped interpolant costs ~40x a gradient here).
    """
    n = e.numel()
    ts = ca.SX.sym("ts")
    d2 = ca.Function("a_ref_dd", [ts], [ca.hessian(ref(ts), ts)[0]]).map(n)
    times = ca.Function("times", [x], [tq, ca.jacobian(tq, x)])
    w_fix, e_fix = ca.SX.sym("w_fix", n), ca.SX.sym("e_fix", n)
    lam_g = ca.SX.sym("lam_g", g.numel())
    ev = ca.Function("ev", [x], [e, w])
    parts = ca.Function("parts", [x, w_fix, e_fix], [
        ca.jacobian(e, x), ca.jacobian(w, x),
        ca.hessian(ca.dot(w_fix * e_fix, c), x)[0]])
    rest = ca.Function("rest", [x, lam_g], [ca.hessian(J_extra, x)[0], ca.hessian(ca.dot(lam_g, g), x)[0]])
    X = ca.MX.sym("x", x.numel())
    P = ca.MX.sym("p", 0)
    LF = ca.MX.sym("lam_f")
    LG = ca.MX.sym("lam_g", g.numel())
    ee, ww = ev(X)
    Je, Jw, H2 = parts(X, ww, ee)
    tt, Jt = times(X)
    curv = ww * ee * d2(tt.T).T
    WJe = ca.diag(ww) @ Je
    EJe = ca.diag(ee) @ Je
    H_obj = 2 / T * (Je.T @ WJe + Jw.T @ EJe + EJe.T @ Jw + H2 - Jt.T @ (ca.diag(curv) @ Jt))
    H_extra, H_con = rest(X, LG)
    H = LF * (H_obj + H_extra) + H_con
    return ca.Function("nlp_hess_l", [X, P, LF, LG], [ca.triu(H)], ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])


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
    candidates, build_time, iters = [], 0.0, 0
    for name, prof in starts:
        guess = guess_from_profile(prof, problem.limits.max_accel, float(sig.t[-1]))
        if not guess.segments:
            continue
        # the baseline start gets the full iteration budget, further starts a third of it; each
        # start is solved from a cold barrier (explores) and a warm one (stays in the start's basin)
        budget = None if name == "baseline" else max(problem.settings.max_iter // 3, 10)
        start_cost = sampled_cost(problem, prof)
        t_build = time.perf_counter()
        built = build_trapezoid_nlp(problem, guess, budget)
        build_time += time.perf_counter() - t_build
        for warm in (False, True):
            xv, status, it = built.solve(warm)
            iters += it
            p = profile_from_x(xv, guess)
            m = metrics(p.sample(sig.t, r=problem.r, axis=problem.axis), sig.a, problem.limits, problem.platform)
            label = name + (" (warm)" if warm else "")
            candidates.append((not m.violations.any(1e-9), -m.rms_error_g, label, status, p, xv, guess))
            if status == "optimal" and (m.rms_error_g * G) ** 2 <= start_cost and not m.violations.any(1e-9):
                break   # the cold run converged and improved on its start: no need for the warm one
    if not base.metrics.violations.any(1e-9) and base.segments:
        # the start itself is a valid jump-free trapezoid profile: the NLP never reports worse
        candidates.append((True, -base.metrics.rms_error_g, "baseline (not improved)", "suboptimal",
                           base.profile, None, None))
    warnings = []
    if not candidates:
        p, status, chosen = RateProfile(np.array([0.0]), np.array([0.0])), "optimal", "none"
        warnings.append("the signal implies no tilt motion: the fit is the neutral pose")
    else:
        # polish the best NLP candidate (even when the unimproved baseline ranks above it)
        ranked = sorted(candidates, key=lambda c: (c[0], c[1]), reverse=True)
        i = next((i for i, c in enumerate(ranked) if c[5] is not None and c[3] != "failed"), None)
        if i is not None:
            c = ranked[i]
            q = polish(problem, c[5], c[6], c[4])
            rms_q = metrics(q.sample(sig.t, r=problem.r, axis=problem.axis), sig.a).rms_error_g
            ranked[i] = (c[0], -rms_q, *c[2:4], q, *c[5:])
        feasible, _, chosen, status, p, xv, guess = max(ranked, key=lambda c: (c[0], c[1]))
        if xv is None:
            warnings.append("the NLP found nothing better than its baseline start; the baseline profile "
                            "(velocity jumps executed at the acceleration cap) is returned")
        if not feasible:
            status = "failed"
            warnings.append("no start gave a trajectory within the limits")
        rms = metrics(p.sample(sig.t, r=problem.r, axis=problem.axis), sig.a).rms_error_g
        if base.metrics.rms_error_g < rms and not base.metrics.violations.any(1e-9):
            warnings.append(f"NLP ({rms:.3e} g) did not improve on the baseline ({base.metrics.rms_error_g:.3e} g)")
    traj = p.sample(sig.t, r=problem.r, axis=problem.axis)
    segs = profile_to_segments(p)
    return finish(problem, "nlp", status, traj, segments=segs, profile=p, build_time_s=build_time,
                  solve_time_s=time.perf_counter() - t_all, iterations=iters, warnings=warnings,
                  extra={"n_segments": len(segs), "start": chosen,
                         "baseline_rms_error_g": base.metrics.rms_error_g})


# ------------------------------------------------------------------------------------------
# free form
# ------------------------------------------------------------------------------------------
def build_freeform_nlp(problem: Problem):
    """Jerk-controlled tilt on the signal grid; returns (solver, bounds dict, N)."""
    sig = problem.signal
    lim = problem.limits
    N, h, r = sig.t.size, sig.dt, problem.r
    X = ca.SX.sym("X", 3, N)      # theta, omega, alpha
    U = ca.SX.sym("U", 1, N - 1)  # jerk
    th, om, al = X[0, :], X[1, :], X[2, :]
    dyn = ca.vertcat(
        X[0, 1:] - (th[:-1] + om[:-1] * h + al[:-1] * h ** 2 / 2 + U * h ** 3 / 6),
        X[1, 1:] - (om[:-1] + al[:-1] * h + U * h ** 2 / 2),
        X[2, 1:] - (al[:-1] + U * h))
    e = G * ca.sin(th) + r * al - ca.DM(sig.a).T
    T = max(sig.duration, h)
    J = (ca.sumsqr(e) * h + problem.settings.jerk_weight * ca.sumsqr(U) * h) / T
    if problem.settings.final_tilt_weight > 0:
        th_target = final_tilt_target(problem)
        J += problem.settings.final_tilt_weight * G ** 2 * (th[-1] - th_target) ** 2
    m = 1 - 1e-6
    # between samples the rate is quadratic in time; its Bernstein control points are omega_k,
    # omega_k + alpha_k h / 2 and omega_(k+1): capping the middle one too caps the whole interval
    mid_rate = om[:-1] + al[:-1] * h / 2
    g = ca.vertcat(ca.reshape(dyn, -1, 1), ca.reshape(mid_rate, -1, 1))
    nd = 3 * (N - 1)
    lbg = np.concatenate([np.zeros(nd), np.full(N - 1, -lim.max_rate * m)])
    ubg = np.concatenate([np.zeros(nd), np.full(N - 1, lim.max_rate * m)])
    x = ca.vertcat(ca.reshape(X, -1, 1), ca.reshape(U, -1, 1))
    # the stroke: for a pure tilt about the plate centre the six leg-length constraints hold exactly
    # on the tilt interval geometry.tilt_range (bisected on the closed-form legs, tested against the
    # casadi legs), so they become bounds on theta instead of 6 N nonlinear constraints
    lo, hi = problem.platform.tilt_range(problem.axis)
    th_lo, th_hi = max(-lim.max_tilt, lo) * m, min(lim.max_tilt, hi) * m
    ubx_states = np.tile([th_hi, lim.max_rate * m, lim.max_accel * m], N)
    lbx_states = np.tile([th_lo, -lim.max_rate * m, -lim.max_accel * m], N)
    ubx_states[:3] = lbx_states[:3] = 0.0          # start at rest, level
    jcap = lim.max_jerk * m if lim.max_jerk else np.inf
    ubx = np.concatenate([ubx_states, np.full(N - 1, jcap)])
    lbx = np.concatenate([lbx_states, np.full(N - 1, -jcap)])
    opts = dict(_IPOPT_QUIET)
    opts.update({"ipopt.max_iter": problem.settings.max_iter, "ipopt.tol": 1e-10,
                 "ipopt.acceptable_tol": 1e-7, "ipopt.mu_strategy": "adaptive"})
    solver = ca.nlpsol("freeform", "ipopt", {"x": x, "f": J, "g": g}, opts)
    return solver, {"lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}, N


def fit_freeform(problem: Problem) -> FitResult:
    from .baseline import implied_tilt

    from .cue import TiltTrajectory

    t0 = time.perf_counter()
    sig = problem.signal
    solver, bounds, N = build_freeform_nlp(problem)
    t1 = time.perf_counter()
    lim = problem.limits
    th0 = np.clip(implied_tilt(problem), -lim.max_tilt * 0.99, lim.max_tilt * 0.99)
    om0 = np.clip(np.gradient(th0, sig.dt), -lim.max_rate * 0.99, lim.max_rate * 0.99)
    x0 = np.concatenate([np.stack([th0, om0, np.zeros(N)], axis=0).T.ravel(), np.zeros(N - 1)])
    x0 = np.clip(x0, bounds["lbx"], bounds["ubx"])
    sol = solver(x0=x0, **bounds)
    stats = solver.stats()
    xv = np.array(sol["x"]).ravel()
    X = xv[:3 * N].reshape(N, 3)
    traj = TiltTrajectory(t=sig.t, theta=X[:, 0], omega=X[:, 1], alpha=X[:, 2], r=problem.r, axis=problem.axis)
    return finish(problem, "freeform", _status(stats), traj, build_time_s=t1 - t0,
                  solve_time_s=time.perf_counter() - t0, iterations=int(stats.get("iter_count", 0)),
                  extra={"ipopt_status": stats.get("return_status", "")})
