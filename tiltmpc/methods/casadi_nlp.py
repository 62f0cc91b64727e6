"""CasADi fits (the only casadi importer): the chained-trapezoid NLP and the free-form optimum.

Chained trapezoid ("nlp")
-------------------------
The free form solved on a coarse grid (:func:`free_form_bound`) gives the target RMS
(``nlp_target_ratio`` times its RMS on the signal's samples) and a rate history; the fewest
levels of a chained trapezoid profile that meet the target are searched by
:func:`tiltmpc.methods.trapezoid_fit.fit_auto` (the structure and the knot-time refinement live
there, the Gauss-Newton knot-rate QPs in :mod:`tiltmpc.methods.knot_rates` — solved here, by a
Cholesky step where no cap binds and DAQP through casadi where one does — all free of casadi).

Free form
---------
Tilt, rate and acceleration on the signal's grid driven by piecewise-constant jerk (exact
triple-integrator discretisation), the same caps (and the stroke as its tilt interval), objective
sum dt (g sin theta_k + r alpha_k - a_k)^2 + w_j sum dt u_k^2: the best any profile can do.
"""
from __future__ import annotations

import math
import time

from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import ProblemError
from tiltmpc.model.cue import G
from tiltmpc.metrics.cue_error import metrics
from tiltmpc.methods.coarse_grid import COARSE_HZ, coarse_problem
from tiltmpc.methods.freeform_ipm import solve_ipm, spec_of
from tiltmpc.methods.result import FitResult, FreeformDetails, NlpDetails, finish
from tiltmpc.methods.targets import final_tilt_target
from tiltmpc.model.geometry import PlatformGeometry
from tiltmpc.problem import Problem
from tiltmpc.model.trapezoid import profile_to_segments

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


def casadi_leg_lengths_pose(geometry: PlatformGeometry, translation: ArrayLike, rpy):
    """Six leg lengths of a pose (translation, roll-pitch-yaw with R = Rz Ry Rx) as casadi expressions."""
    R = _rot_rpy(rpy[0], rpy[1], rpy[2])
    t = ca.vertcat(translation[0], translation[1], translation[2])
    out = []
    for p, b in zip(geometry.top_anchors, geometry.base_anchors):
        l = t + R @ ca.DM(p) - ca.DM(b)
        out.append(ca.sqrt(ca.sumsqr(l)))
    return ca.vertcat(*out)


def casadi_leg_lengths(geometry: PlatformGeometry, theta: ArrayLike, axis: str = "roll"):
    """Leg lengths of a pure tilt about the platform centre at home height (see geometry.tilt_rotation)."""
    rpy = (theta, 0, 0) if axis == "roll" else (0, -theta, 0)
    return casadi_leg_lengths_pose(geometry, geometry.home_translation, rpy)


def _status(stats: dict) -> str:
    s = stats.get("return_status", "")
    if s in ("Solve_Succeeded",):
        return "optimal"
    if s in ("Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded",
             "Search_Direction_Becomes_Too_Small"):
        return "suboptimal"
    return "failed"


# ------------------------------------------------------------------------------------------
# chained trapezoid (the "nlp" method)
# ------------------------------------------------------------------------------------------
WARM_DECIMATION = 4       # the free form starts from the coarse one where it has 4x the samples or more
RMS_FLOOR_G = 1e-4        # [g] an RMS below this meets any target (0.1 mg, far below perception)


def free_form_bound(problem: Problem, rate_hz: float = COARSE_HZ):
    """The free form solved on a coarse grid, evaluated on the signal's own samples.

    Returns (rms [m/s^2] on the samples, rate history on the samples [rad/s], the grid rate [Hz],
    the solve's status).  The coarse optimum executed exactly (cubic tilt between its samples) is a
    profile within every cap, so its RMS is an achievable level, close to the full free form's on
    signals without content above a few Hz; it costs a fraction of the full free form.
    """
    pc = coarse_problem(problem, rate_hz)
    ff = solve_freeform(pc)
    sig = problem.signal
    th, om, al = ff.on_grid(sig.t)
    rms = float(np.sqrt(np.mean((G * np.sin(th) + problem.r * al - sig.a) ** 2)))
    return rms, om, 1.0 / pc.signal.dt, ff.status


_QP_CACHE: dict = {}    # QP solvers by problem size (a solver depends only on the sparsity)


def _dense_qp(H, g, A, lba, uba, lbx, ubx) -> np.ndarray:
    """min 1/2 x'Hx + g'x s.t. lba <= Ax <= uba, lbx <= x <= ubx (small, dense: DAQP's dual active set through casadi);
    None if the solver fails."""
    n = H.shape[0]
    if n == 0:
        return np.zeros(0)
    key = (n, A.shape)
    if key not in _QP_CACHE:
        _QP_CACHE[key] = ca.conic("qp", "daqp", {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(*A.shape)},
                                  {"error_on_fail": False})
    solver = _QP_CACHE[key]
    sol = solver(h=(H + H.T) / 2, g=g, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
    return np.array(sol["x"]).ravel() if solver.stats().get("success", False) else None


def fit_trapezoid_nlp(problem: Problem) -> FitResult:
    """Chained-trapezoid NLP: the fewest levels within ``nlp_target_ratio`` of the free form.

    The free form on a coarse grid gives the target RMS and the rate history whose
    piecewise-linear approximations start each level count (see :mod:`tiltmpc.methods.trapezoid_fit`).
    A problem's ``segments = N`` fixes the count instead.  With a longitudinal channel: a chain per
    tilt axis, coupled by the stroke (:mod:`tiltmpc.methods.two_tilt`).
    """
    from tiltmpc.methods.trapezoid_fit import fit_auto

    if problem.two_channel:
        from tiltmpc.methods.two_tilt import fit_two_tilts
        return fit_two_tilts(problem, fit_trapezoid_nlp, "nlp")

    t_all = time.perf_counter()
    sig, st = problem.signal, problem.settings
    if st.segments is not None and st.segments > sig.t.size - 1:
        # a level is at least one sample step long: more were "fitted" as fewer, reported as asked
        raise ProblemError(f"settings.segments = {st.segments} is more than the signal's {sig.t.size - 1} sample "
                           f"steps ({sig.duration:.3g} s at {1.0 / sig.dt:g} Hz): the NLP fits at most one level per step")
    ff_rms, w_ref, ff_hz, ff_status = free_form_bound(problem)
    t_ff = time.perf_counter() - t_all
    th_final = final_tilt_target(problem) if st.final_tilt_weight > 0 else None
    target = max(st.nlp_target_ratio * ff_rms, RMS_FLOOR_G * G)
    warnings = []
    fit = fit_auto(problem, w_ref, target, _dense_qp, th_final, levels=st.segments)
    met, tried, reason = fit.target_met, fit.levels_tried, fit.reason
    p = fit.profile
    traj = p.sample(sig.t, r=problem.r, axis=problem.axis)
    rms_g = float(metrics(traj, sig.a).rms_error_g)
    # where the chained levels miss the target the thesis method is a candidate too (fast
    # manoeuvres where the caps bind can favour its executed velocity jumps); where they meet it
    # they are within the target of the bound and the baseline's fit is not paid for.  Nor where
    # the search stopped at the level cap still gaining with each count: the caps do not bind
    # there, the signal is smooth and resolution limits the chain, and the baseline's few
    # rest-to-rest segments (a chain of far fewer levels than were tried) are coarser still
    start, base_rms = f"free form at {ff_hz:.3g} Hz", None
    base = None
    if not met and not fit.at_level_cap:
        from tiltmpc.methods.baseline import fit_baseline
        base = fit_baseline(problem)
        base_rms = float(base.metrics.rms_error_g)
    if base is not None and base_rms < rms_g and base.profile is not None and not base.metrics.violations.any(1e-9):
        warnings.append(f"the chained levels ({rms_g:.3e} g) did not improve on the baseline "
                        f"({base_rms:.3e} g): the baseline profile is returned")
        p, traj, rms_g, start = base.profile, base.trajectory, base_rms, "baseline"
    ratio = rms_g * G / ff_rms if ff_rms > 0 else (1.0 if rms_g == 0 else math.inf)
    # "optimal" only within the target ratio of the free form; below the floor the search stops,
    # but a result the free form beats by more than the ratio is still reported as such
    # a bound the free form stopped short of (iterations) or failed to find sets no target: its RMS
    # may be far above the optimum, and "within 1.2x" of it says nothing
    bound_ok = ff_status in ("optimal", "out_of_reach")
    status = "optimal" if ratio <= st.nlp_target_ratio and bound_ok else "suboptimal"
    if not met:
        warnings.append(f"the trapezoid's RMS {rms_g:.3e} g is {ratio:.3g}x the free form's "
                        f"{ff_rms / G:.3e} g (target {st.nlp_target_ratio:g}x): {reason}")
    elif ratio > st.nlp_target_ratio:
        warnings.append(f"the trapezoid's RMS {rms_g:.3e} g is {ratio:.3g}x the free form's "
                        f"{ff_rms / G:.3e} g: the search stopped below the {RMS_FLOOR_G:g} g floor")
    if not bound_ok:
        warnings.append(f"the free form that sets the target did not converge (it is {ff_status}); the target "
                        f"and the ratio to it are unreliable")
    segs = profile_to_segments(p)
    if not segs and np.max(np.abs(sig.a)) > 0:
        warnings.append("the fit is the neutral pose (no tilt)")
    return finish(problem, "nlp", status, traj, segments=segs, profile=p, build_time_s=t_ff,
                  solve_time_s=time.perf_counter() - t_all, iterations=fit.refine_nfev, warnings=warnings,
                  details=NlpDetails(n_segments=len(segs), levels=fit.levels, levels_tried=tuple(tried), start=start,
                                     free_form_rms_error_g=ff_rms / G, free_form_rate_hz=ff_hz,
                                     ratio_to_free_form=ratio, target_ratio=st.nlp_target_ratio,
                                     target_met=bool(met), free_form_time_s=t_ff, baseline_rms_error_g=base_rms))


# ------------------------------------------------------------------------------------------
# free form
# ------------------------------------------------------------------------------------------
def build_freeform_nlp(problem: Problem):
    """Jerk-controlled tilt on the signal grid; returns (solver, bounds dict, N).

    Variables [theta_k, omega_k, alpha_k]_k then the jerks u_k, every cap a bound on a variable
    except the rate between samples.  The expressions are vectorised casadi MX (a handful of
    nodes whatever N, so building and differentiating them costs little; scalar SX graphs of a
    few thousand variables cost more to differentiate than the solve).
    """
    sig = problem.signal
    N, h, r = sig.t.size, sig.dt, problem.r
    T = max(sig.duration, h)
    n = N - 1
    x = ca.MX.sym("x", 4 * N - 1)
    X, U = ca.reshape(x[:3 * N], 3, N), x[3 * N:].T
    th, om, al = X[0, :], X[1, :], X[2, :]
    dyn = ca.vertcat(X[0, 1:] - (th[:-1] + om[:-1] * h + al[:-1] * h ** 2 / 2 + U * h ** 3 / 6),
                     X[1, 1:] - (om[:-1] + al[:-1] * h + U * h ** 2 / 2), X[2, 1:] - (al[:-1] + U * h))
    # between samples the rate is quadratic in time; its Bernstein control points are omega_k,
    # omega_k + alpha_k h / 2 and omega_(k+1): capping the middle one too caps the whole interval
    g = ca.vertcat(ca.reshape(dyn, -1, 1), ca.reshape(om[:-1] + al[:-1] * h / 2, -1, 1))
    e = G * ca.sin(th) + r * al - ca.DM(sig.a).T
    f = (ca.sumsqr(e) + problem.settings.jerk_weight * ca.sumsqr(U)) * h / T
    if problem.settings.final_tilt_weight > 0:
        f += problem.settings.final_tilt_weight * G ** 2 * (th[-1] - final_tilt_target(problem)) ** 2
    opts = dict(_IPOPT_QUIET)
    # a monotone barrier from a small start: fewer linear solves per iteration than the adaptive one
    opts.update({"ipopt.max_iter": problem.settings.free_form_max_iter(pose=False), "ipopt.tol": 1e-10,
                 "ipopt.acceptable_tol": 1e-7, "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-3,
                 # every constraint is linear: its Jacobian is evaluated once, not at each iterate
                 "ipopt.jac_c_constant": "yes", "ipopt.jac_d_constant": "yes"})
    solver = ca.nlpsol("freeform", "ipopt", {"x": x, "f": f, "g": g}, opts)
    # the caps (and the stroke as the tilt interval) as the banded interior point has them
    sp = spec_of(problem)
    ubx_states = np.tile([sp.theta_hi, sp.max_rate, sp.max_accel], N)
    lbx_states = np.tile([sp.theta_lo, -sp.max_rate, -sp.max_accel], N)
    ubx_states[:3] = lbx_states[:3] = 0.0          # start at rest, level
    bounds = {"lbx": np.concatenate([lbx_states, np.full(n, -sp.max_jerk)]),
              "ubx": np.concatenate([ubx_states, np.full(n, sp.max_jerk)]),
              "lbg": np.concatenate([np.zeros(3 * n), np.full(n, -sp.max_rate)]),
              "ubg": np.concatenate([np.zeros(3 * n), np.full(n, sp.max_rate)])}
    return solver, bounds, N


@dataclass(frozen=True)
class FreeForm:
    """A solved free form: states on the grid ``t`` and the jerk of each interval (SI)."""

    t: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    jerk: np.ndarray
    status: str
    iterations: int
    build_time_s: float
    ipopt_status: str = ""
    solver: str = "ipopt"

    def on_grid(self, tq: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(theta, omega, alpha) at times ``tq`` inside the grid: the exact triple integrator."""
        tq = np.asarray(tq, float)
        k = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, self.t.size - 2)
        tau = tq - self.t[k]
        u = self.jerk[k]
        th = self.theta[k] + self.omega[k] * tau + self.alpha[k] * tau ** 2 / 2 + u * tau ** 3 / 6
        return th, self.omega[k] + self.alpha[k] * tau + u * tau ** 2 / 2, self.alpha[k] + u * tau


def solve_freeform(problem: Problem) -> FreeForm:
    """Solve the free form of ``problem``: the banded interior point of
    :mod:`tiltmpc.methods.freeform_ipm`, from the coarse grid's optimum where that pays
    (:func:`_coarse_start`) or else (and where that start does not converge) from the implied
    tilt, and Ipopt on the same transcription where neither converges (``solver`` says which ran
    and why)."""
    from tiltmpc.methods.baseline import implied_tilt

    sig = problem.signal
    th0 = _implied_start(problem, implied_tilt)
    spec, warm = spec_of(problem), _coarse_start(problem)
    r = solve_ipm(spec, th0, max_iter=problem.settings.free_form_max_iter(pose=False), warm=warm)
    if not r.converged and warm is not None:
        r = solve_ipm(spec, th0, max_iter=problem.settings.free_form_max_iter(pose=False))
    if r.converged:   # nothing to build: build_time_s 0 (the solve is in the fit's solve_time_s)
        return FreeForm(sig.t, r.theta, r.omega, r.alpha, r.jerk, "optimal", r.iterations, 0.0, "", "banded-ipm")
    return _solve_freeform_ipopt(problem, th0, f"ipopt (banded interior point: {r.reason})")


def _implied_start(problem: Problem, implied_tilt) -> np.ndarray:
    cap = problem.limits.max_tilt * 0.99
    return np.clip(implied_tilt(problem), -cap, cap)


def _coarse_start(problem: Problem):
    """(theta, omega, alpha) on the signal's samples [rad, rad/s, rad/s^2] of the free form solved
    on the ``COARSE_HZ`` grid (its exact cubic between the coarse samples), where the signal has at
    least ``WARM_DECIMATION`` samples per coarse cell and the coarse grid at least 3 samples; None
    otherwise, or where the coarse interior point does not converge (no Ipopt for a start point).

    Why: the interior point's iterations grow with the signal's length (5 at 10 s, 20-23 at
    100-300 s at 100 Hz); from the coarse optimum the fine solve needs about half of them, and a
    coarse iteration costs a ``WARM_DECIMATION``-th of a fine one or less.  Where the grids are
    close (a 25 or 50 Hz signal) the coarse solve would cost about what it saves.  The coarse
    grid is not a sub-grid of the fine one in general, so the start meets the fine dynamics only
    to about 1e-4 (the interior point does not need it to)."""
    from tiltmpc.methods.baseline import implied_tilt

    sig = problem.signal
    pc = coarse_problem(problem)
    if 1.0 / (sig.dt * COARSE_HZ) < WARM_DECIMATION or pc is problem:
        return None
    r = solve_ipm(spec_of(pc), _implied_start(pc, implied_tilt),
                  max_iter=problem.settings.free_form_max_iter(pose=False))
    if not r.converged:
        return None
    ff = FreeForm(pc.signal.t, r.theta, r.omega, r.alpha, r.jerk, "optimal", r.iterations, 0.0, "", "banded-ipm")
    return ff.on_grid(sig.t)


def _solve_freeform_ipopt(problem: Problem, th0: np.ndarray, solver_note: str) -> FreeForm:
    t0 = time.perf_counter()
    sig, lim = problem.signal, problem.limits
    solver, bounds, N = build_freeform_nlp(problem)
    t1 = time.perf_counter()
    om0 = np.clip(np.gradient(th0, sig.dt), -lim.max_rate * 0.99, lim.max_rate * 0.99)
    x0 = np.concatenate([np.stack([th0, om0, np.zeros(N)], axis=0).T.ravel(), np.zeros(N - 1)])
    sol = solver(x0=np.clip(x0, bounds["lbx"], bounds["ubx"]), **bounds)
    stats = solver.stats()
    xv = np.array(sol["x"]).ravel()
    X = xv[:3 * N].reshape(N, 3)
    return FreeForm(sig.t, X[:, 0], X[:, 1], X[:, 2], xv[3 * N:], _status(stats),
                    int(stats.get("iter_count", 0)), t1 - t0, str(stats.get("return_status", "")), solver_note)


def fit_freeform(problem: Problem) -> FitResult:
    from tiltmpc.model.cue import TiltTrajectory

    if problem.pose_problem:
        return fit_pose_freeform(problem)
    t0 = time.perf_counter()
    ff = solve_freeform(problem)
    traj = TiltTrajectory(t=ff.t, theta=ff.theta, omega=ff.omega, alpha=ff.alpha, r=problem.r, axis=problem.axis)
    return finish(problem, "freeform", ff.status, traj, build_time_s=ff.build_time_s,
                  solve_time_s=time.perf_counter() - t0, iterations=ff.iterations,
                  details=FreeformDetails(ipopt_status=ff.ipopt_status, solver=ff.solver))


# ------------------------------------------------------------------------------------------
# pose free form (two tilt axes, translation: tiltmpc.methods.pose_fit has the maths and bounds)
# ------------------------------------------------------------------------------------------
def _pose_legs(geometry: PlatformGeometry, roll, pitch, x, y):
    """(6, N) exact leg lengths of the poses R = Ry(pitch) Rx(roll), centre home + (x, y, 0) (rows)."""
    cr, sr, cp, sp = ca.cos(roll), ca.sin(roll), ca.cos(pitch), ca.sin(pitch)
    h0 = geometry.home_height
    rows = []
    for (px, py, pz), (bx, by, bz) in zip(geometry.top_anchors, geometry.base_anchors):
        lx = x + cp * px + sp * sr * py + sp * cr * pz - bx
        ly = y + cr * py - sr * pz - by
        lz = h0 - sp * px + cp * sr * py + cp * cr * pz - bz
        rows.append(ca.sqrt(lx ** 2 + ly ** 2 + lz ** 2))
    return ca.vertcat(*rows)


def _pose_leg_accels(geometry: PlatformGeometry, q, v, a):
    """(6, N) exact leg accelerations of pose rows (:func:`tiltmpc.model.pose.leg_acceleration_terms`)."""
    from tiltmpc.model.pose import leg_acceleration_terms

    return ca.vertcat(*leg_acceleration_terms(geometry, q, v, a, ca.cos, ca.sin, ca.sqrt))


def build_pose_nlp(problem: Problem, coords: tuple[str, ...], leg_rows=None):
    """The pose free form (:mod:`tiltmpc.methods.pose_fit`) as vectorised casadi MX; returns
    (solver, bounds); the leg acceleration and jerk rows on ``leg_rows`` (samples; None: all, see
    :func:`tiltmpc.methods.pose_fit.leg_row_sets`).  Every expression is a row over the grid, so the graph has a few hundred
    nodes whatever N (the states formulation: each leg row touches one sample's four coordinates,
    which keeps the KKT system sparser than a spline-coefficient one)."""
    from tiltmpc.model.pose import COORDINATES
    from tiltmpc.methods.pose_fit import TILTS, jerk_caps, leg_rate_caps, leg_row_sets, pose_bounds, references

    sig, st = problem.signal, problem.settings
    N, h, nc = sig.t.size, sig.dt, len(coords)
    T = max(sig.duration, h)
    x = ca.MX.sym("x", 3 * nc * N)
    X = ca.reshape(x, 3 * nc, N)
    Q, V, A = X[0::3, :], X[1::3, :], X[2::3, :]
    U = (A[:, 1:] - A[:, :-1]) / h            # the jerk of each interval (no variable of its own)
    dyn = ca.vertcat(Q[:, 1:] - (Q[:, :-1] + V[:, :-1] * h + A[:, :-1] * h ** 2 / 2 + U * h ** 3 / 6),
                     V[:, 1:] - (V[:, :-1] + A[:, :-1] * h + U * h ** 2 / 2))
    # the rate between samples is quadratic; capping its middle Bernstein point caps the interval
    mid_rate = ca.vertcat(*[V[i, :-1] + A[i, :-1] * h / 2 for i, c in enumerate(coords) if c in TILTS])

    def coord(name: str, k):
        return (Q, V, A)[k][coords.index(name), :] if name in coords else 0.0

    roll, pitch = coord("roll", 0), coord("pitch", 0)
    L = _pose_legs(problem.platform, roll, pitch, coord("surge", 0), coord("sway", 0))
    cr, sr, cp, sp = ca.cos(roll), ca.sin(roll), ca.cos(pitch), ca.sin(pitch)
    hh, xa, ya = problem.head_height, coord("surge", 2), coord("sway", 2)
    rr, pr, ra, pa = coord("roll", 1), coord("pitch", 1), coord("roll", 2), coord("pitch", 2)
    a_lat, a_long = references(problem)
    f = 0
    if a_lat is not None:
        fy = sp * sr * xa + cr * ya + G * cp * sr - hh * (ra + pr ** 2 * sr * cr)
        f += st.lateral_weight * ca.sumsqr(fy - ca.DM(a_lat).T)
    if a_long is not None:
        fx = cp * xa - G * sp + hh * (pa * cr - 2 * rr * pr * sr)
        f += st.longitudinal_weight * ca.sumsqr(fx - ca.DM(a_long).T)
    f = (f + st.jerk_weight * ca.sumsqr(U)) * h / T
    jerk_rows = [U[i, :] for i, j in enumerate(jerk_caps(problem, coords)) if j is not None]
    g = ca.vertcat(ca.reshape(dyn, -1, 1), ca.reshape(mid_rate.T, -1, 1), *[r.T for r in jerk_rows],
                   ca.reshape(L, -1, 1), ca.reshape(L[:, 1:] - L[:, :-1], -1, 1))
    S, J = leg_row_sets(problem, leg_rows)
    if leg_rate_caps(problem) is not None and S.size:
        Ldd = _pose_leg_accels(problem.platform, *[[coord(c, k) for c in COORDINATES] for k in range(3)])
        # at home at rest the leg acceleration is identically 0: no row there.  The jerk rows are the
        # increments (bounded by jerk x h): divided by h, their scale stalls Ipopt short of the optimum
        S, J = S.tolist(), J.tolist()
        g = ca.vertcat(g, ca.reshape(Ldd[:, S], -1, 1), ca.reshape(Ldd[:, [k + 1 for k in J]] - Ldd[:, J], -1, 1))
    opts = dict(_IPOPT_QUIET)
    opts.update({"ipopt.max_iter": st.free_form_max_iter(pose=True), "ipopt.tol": 1e-8, "ipopt.acceptable_tol": 1e-6,
                 "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-3})
    return ca.nlpsol("pose_freeform", "ipopt", {"x": x, "f": f, "g": g}, opts), pose_bounds(problem, coords, leg_rows)


LEG_ROW_ROUNDS = 6     # constraint-generation rounds before every leg row is added


def solve_pose_freeform(problem: Problem):
    """(PoseTrajectory, status, iterations, build time [s], Ipopt status) of the pose free form; the
    leg acceleration and jerk rows generated where the caps bind (:mod:`tiltmpc.methods.pose_fit`)."""
    from tiltmpc.methods.pose_fit import (active_coordinates, initial_guess, leg_rate_caps, leg_rate_excess,
                                          pose_from_solution)

    coords = active_coordinates(problem)
    rows, iters, build = np.zeros(0, int), 0, 0.0
    for rnd in range(LEG_ROW_ROUNDS + 1):
        t0 = time.perf_counter()
        solver, b = build_pose_nlp(problem, coords, None if rnd == LEG_ROW_ROUNDS else rows)
        build += time.perf_counter() - t0
        # each round from the same start (a warm start from the last round's optimum gave the same)
        sol = solver(x0=initial_guess(problem, coords, b), lbx=b.lbx, ubx=b.ubx, lbg=b.lbg, ubg=b.ubg)
        stats = solver.stats()
        iters += int(stats.get("iter_count", 0))
        pose = pose_from_solution(problem, coords, np.array(sol["x"]).ravel())
        if leg_rate_caps(problem) is None or rnd == LEG_ROW_ROUNDS:
            break
        more = np.setdiff1d(leg_rate_excess(problem, pose), rows)
        if more.size == 0:
            break
        rows = np.union1d(rows, more)
    return pose, _status(stats), iters, build, str(stats.get("return_status", ""))


def fit_pose_freeform(problem: Problem) -> FitResult:
    """The free form over every active pose coordinate (:mod:`tiltmpc.methods.pose_fit`)."""
    t0 = time.perf_counter()
    pose, status, iters, build, ipopt_status = solve_pose_freeform(problem)
    return finish(problem, "freeform", status, pose, build_time_s=build, solve_time_s=time.perf_counter() - t0,
                  iterations=iters, details=FreeformDetails(ipopt_status=ipopt_status))
