"""Closed-loop MPC runs (no osqp here): preview windows, exact resampling of the jerk sequence onto
the signal grid, the receding-horizon simulation and ``fit_mpc`` (``solve(problem, "mpc")``).

The controller itself (the QP built once, ``MpcController.step``) is :mod:`tiltmpc.methods.osqp_mpc`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.model.pose import COORDINATES, PoseTrajectory
from tiltmpc.errors import ProblemError
from tiltmpc.methods.result import MpcDetails, Status, finish
from tiltmpc.methods.mpc_qp import MpcConfig, config_from_problem, discrete_model
from tiltmpc.methods.osqp_mpc import FALLBACK, SOLVED, MpcController, build_mpc
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.problem import Problem


def preview_window(t: ArrayLike, a: ArrayLike, t_now: float, config: MpcConfig) -> np.ndarray:
    """Reference the controller sees at ``t_now``: a(t_now + k dt), k = 1..N [m/s^2].

    Values up to ``t_now + preview_s`` are the signal's; later ones are predicted by
    ``config.predictor`` from the samples up to ``t_now + preview_s`` only (preview 0 and the
    "hold" predictor hold the current value, as a live driver would).  Beyond the signal's end
    its last value is held.  A predicted value is clipped to +-``config.forecast_limit`` (set with
    translation: :func:`tiltmpc.methods.mpc_qp.config_from_problem`; the band
    widened to hold the last known value when that lies outside it): a forecast beyond what the platform can
    sustain only makes the plan trade cue now for cue it will not reach (a trend extrapolated from
    an onset's slope grows past 1 g within the horizon).
    """
    tk = t_now + config.dt * np.arange(1, config.steps + 1)
    known = t_now + config.preview_s
    out = np.interp(np.minimum(tk, known), t, a)
    later = tk > known
    if np.any(later):
        guess = config.predictor.predict(t, a, known, tk[later] - known, config.dt)
        last, lim = float(np.interp(known, t, a)), config.forecast_limit
        out[later] = np.clip(guess, min(-lim, last), max(lim, last))
    return out


def piecewise_jerk(t_grid: ArrayLike, period: float, starts, jerks: ArrayLike, r: float = 0.7, axis: str = "roll",
                   t0: float = 0.0) -> TiltTrajectory:
    """The tilt of piecewise-constant jerk on ``t_grid``, exactly: interval k starts at
    ``t0 + k period`` from the state ``starts[k]`` = (theta, omega, alpha) and holds ``jerks[k]``
    (the last interval runs on past its end); before ``t0`` the state is ``starts[0]`` moving at
    its own rate.  Within an interval, with s the time into it::

        omega = omega_k + alpha_k s + u_k s^2 / 2,   theta = theta_k + omega_k s + alpha_k s^2 / 2 + u_k s^3 / 6

    theta and omega are evaluated at the grid points; alpha is the mean over each cell
    [t - dt/2, t + dt/2] = (omega(t + dt/2) - omega(t - dt/2)) / dt, as :class:`TiltTrajectory`
    defines it."""
    t_grid = np.asarray(t_grid, float)
    X = np.asarray(starts, float).reshape(-1, 3)
    U = np.asarray(jerks, float).reshape(-1)

    def at(tq: ArrayLike):
        s_all = np.asarray(tq, float) - t0
        k = np.clip(np.floor(s_all / period + 1e-12).astype(int), 0, U.size - 1)
        s = np.clip(s_all - k * period, 0.0, None)
        th0, om0, al0 = X[k].T
        om = om0 + al0 * s + U[k] * s * s / 2
        th = th0 + om0 * s + al0 * s * s / 2 + U[k] * s ** 3 / 6
        before = s_all < 0
        return np.where(before, X[0, 0] + X[0, 1] * s_all, th), np.where(before, X[0, 1], om)

    dt = float(t_grid[1] - t_grid[0])
    theta, omega = at(t_grid)
    _, om_hi = at(t_grid + dt / 2)
    _, om_lo = at(t_grid - dt / 2)
    return TiltTrajectory(t=t_grid, theta=theta, omega=omega, alpha=(om_hi - om_lo) / dt, r=r, axis=axis)


def jerk_to_trajectory(t_grid: ArrayLike, dt_c: float, jerks: ArrayLike, x0: ArrayLike = (0.0, 0.0, 0.0), r: float = 0.7,
                       axis: str = "roll") -> TiltTrajectory:
    """Integrate piecewise-constant jerk (``jerks[k]`` on [k dt_c, (k+1) dt_c)) from ``x0`` at 0
    exactly onto ``t_grid`` (:func:`piecewise_jerk`); the grid must lie within the sequence."""
    t_grid = np.asarray(t_grid, float)
    u = np.asarray(jerks, float)
    span = u.size * dt_c
    if t_grid.size and t_grid.max() + (t_grid[1] - t_grid[0]) / 2 > span + 1e-9:
        raise ProblemError(f"jerk sequence covers {span:.3f} s but the grid needs "
                           f"{t_grid.max() + (t_grid[1] - t_grid[0]) / 2:.3f} s")
    A, B = discrete_model(dt_c)
    knots = np.empty((u.size, 3))
    knots[0] = x0
    for k in range(u.size - 1):
        knots[k + 1] = A @ knots[k] + B * u[k]
    return piecewise_jerk(t_grid, dt_c, knots, u, r, axis)


def step_stats(step_ms) -> tuple[float, float, float]:
    """(median, 99th percentile, max) of step times [ms]."""
    ms = np.asarray(step_ms, float)
    return float(np.median(ms)), float(np.percentile(ms, 99)), float(ms.max())


@dataclass(frozen=True)
class MpcRun:
    """A closed-loop MPC run on a known signal (controller rate), with per-step timings."""

    jerks: np.ndarray            # [rad/s^3] one per controller step
    states: np.ndarray           # (K + 1, 3) states at the controller instants
    step_times_s: np.ndarray     # wall time of every step [s]
    iterations: np.ndarray       # OSQP iterations of every step
    statuses: tuple[str, ...]
    build_time_s: float
    dt: float                    # controller period [s]


def run_mpc(problem: Problem, config: MpcConfig | None = None, controller: MpcController | None = None) -> MpcRun:
    """Drive the controller over the whole signal (the plant is the exact model)."""
    ctrl = controller if controller is not None else build_mpc(problem, config)
    t, a = problem.signal.t, problem.signal.a
    return _closed_loop(ctrl, problem, np.zeros(3), lambda tk: (preview_window(t, a, tk, ctrl.config),))


def _closed_loop(ctrl, problem: Problem, x0: np.ndarray, previews) -> MpcRun:
    """Step ``ctrl`` at its rate over the signal from state ``x0``, feeding the exact next state
    back; ``previews(t_k)`` gives the step's reference windows (what is known at t_k)."""
    cfg, t = ctrl.config, problem.signal.t
    dt_s = float(t[1] - t[0])
    K = int(math.ceil((t[-1] + dt_s / 2) / cfg.dt - 1e-9)) + 1
    ctrl.reset()
    x = x0
    states, jerks, times, iters, stats = [x], [], [], [], []
    for k in range(K):
        cmd = ctrl.step(x, *previews(k * cfg.dt))
        x = cmd.next_state
        states.append(x)
        jerks.append(cmd.jerk)
        times.append(cmd.step_time_s)
        iters.append(cmd.iterations)
        stats.append(cmd.status)
    return MpcRun(np.array(jerks), np.array(states), np.array(times), np.array(iters, dtype=int),
                  tuple(stats), ctrl.build_time_s, cfg.dt)


def fit_mpc(problem: Problem, config: MpcConfig | None = None):
    """``solve(problem, "mpc")``: closed-loop MPC, resampled onto the signal grid -> FitResult
    (the pose MPC, :func:`fit_pose_mpc`, for a pose problem: two channels or translation)."""

    if problem.pose_problem:
        return fit_pose_mpc(problem, config)
    return _fit(problem, config, build_mpc, run_mpc,
                lambda run, ctrl: jerk_to_trajectory(problem.signal.t, run.dt, run.jerks, r=problem.r,
                                                     axis=problem.axis),
                lambda ctrl: ctrl.max_jerk)


def _fit(problem: Problem, config: MpcConfig | None, build, run_loop, trajectory, max_jerk):
    """Build the controller, run its closed loop, turn the run into ``trajectory(run, ctrl)`` and
    finish the FitResult (build and solve timed apart; ``max_jerk(ctrl)`` [rad/s^3] for the details)."""
    cfg = config if config is not None else config_from_problem(problem)
    t0 = time.perf_counter()
    ctrl = build(problem, cfg)
    build_t = time.perf_counter() - t0
    t1 = time.perf_counter()
    run = run_loop(problem, cfg, ctrl)
    traj = trajectory(run, ctrl)
    solve_t = time.perf_counter() - t1
    status, warns = _run_status(run.statuses)
    return finish(problem, "mpc", status, traj, solve_time_s=solve_t, build_time_s=build_t,
                  iterations=int(run.iterations.sum()), warnings=warns,
                  details=_details(run, cfg, max_jerk(ctrl)))


def _run_status(statuses) -> tuple[Status, list[str]]:
    """OPTIMAL only when every step met OSQP's tolerance; fallbacks and inaccurate steps are named."""
    n_fb = sum(s == FALLBACK for s in statuses)
    inaccurate = [s for s in statuses if s not in (SOLVED, FALLBACK)]
    warns = []
    if n_fb:
        warns.append(f"MPC: {n_fb} of {len(statuses)} steps found no feasible QP and reused the "
                     "previous plan")
    if inaccurate:
        warns.append(f"MPC: {len(inaccurate)} of {len(statuses)} steps stopped before OSQP's tolerance "
                     f"({sorted(set(inaccurate))})")
    return (Status.OPTIMAL if not (n_fb or inaccurate) else Status.SUBOPTIMAL), warns


def _details(run: MpcRun, cfg: MpcConfig, max_jerk: float) -> MpcDetails:
    median, p99, worst = step_stats(run.step_times_s * 1e3)
    return MpcDetails(step_ms_median=median, step_ms_p99=p99, step_ms_max=worst, steps=int(run.step_times_s.size),
                      iterations_median=float(np.median(run.iterations)), rate_hz=cfg.rate_hz,
                      horizon_s=cfg.horizon_s, preview_s=cfg.preview_s, max_jerk_rad_s3=max_jerk,
                      fallback_steps=int(sum(s == FALLBACK for s in run.statuses)))


# ------------------------------------------------------------------------------------------
# the pose MPC (roll, pitch, surge, sway: tiltmpc.methods.pose_mpc)
# ------------------------------------------------------------------------------------------
def coordinate_at(tq: ArrayLike, period: float, starts, jerks: ArrayLike, t0: float = 0.0):
    """(value, rate, acceleration) at ``tq`` of piecewise-constant jerk: interval k starts at
    ``t0 + k period`` from ``starts[k]`` and holds ``jerks[k]`` (the last runs on); before ``t0``
    the first state moves at its own rate.  Exact (the triple integrator's polynomials)."""
    X = np.asarray(starts, float).reshape(-1, 3)
    U = np.asarray(jerks, float).reshape(-1)
    s_all = np.asarray(tq, float) - t0
    k = np.clip(np.floor(s_all / period + 1e-12).astype(int), 0, U.size - 1)
    s = np.clip(s_all - k * period, 0.0, None)
    q0, v0, a0 = X[k].T
    q = q0 + v0 * s + a0 * s * s / 2 + U[k] * s ** 3 / 6
    v = v0 + a0 * s + U[k] * s * s / 2
    a = a0 + U[k] * s
    before = s_all < 0
    return (np.where(before, X[0, 0] + X[0, 1] * s_all, q), np.where(before, X[0, 1], v),
            np.where(before, 0.0, a))


def pose_from_jerks(t_grid: ArrayLike, period: float, starts, jerks, coords, head_height: float,
                    t0: float = 0.0, axis: str = "roll") -> PoseTrajectory:
    """The :class:`PoseTrajectory` on ``t_grid`` of per-coordinate piecewise-constant jerk:
    ``starts`` (K, nc, 3) the state at each interval's start, ``jerks`` (K, nc); inactive
    coordinates zero; the states are the exact sample values (:func:`coordinate_at`); ``axis`` the
    channel its one-axis view reads (:class:`PoseTrajectory`)."""
    t_grid = np.asarray(t_grid, float)
    X, U = np.asarray(starts, float), np.asarray(jerks, float)
    z = np.zeros_like(t_grid)
    cols, jerk = {}, []
    dt = float(t_grid[1] - t_grid[0]) if t_grid.size > 1 else 1.0
    for c in COORDINATES:
        if c in coords:
            i = coords.index(c)
            q, v, a = coordinate_at(t_grid, period, X[:, i], U[:, i], t0)
            jerk.append(np.diff(a) / dt)
        else:
            q = v = a = z
            jerk.append(None)
        cols[c], cols[f"{c}_rate"], cols[f"{c}_accel"] = q, v, a
    return PoseTrajectory(t=t_grid, head_height=head_height, jerk=tuple(jerk), axis=axis, **cols)


def run_pose_mpc(problem: Problem, config: MpcConfig | None = None, controller=None) -> MpcRun:
    """Drive the pose controller over the whole signal (exact plant); ``jerks`` (K, nc) and
    ``states`` (K + 1, nc, 3)."""
    from tiltmpc.methods.pose_mpc import build_pose_mpc

    ctrl = controller if controller is not None else build_pose_mpc(problem, config)
    cfg, sig = ctrl.config, problem.signal
    t = sig.t

    def previews(tk):
        lon = preview_window(t, sig.a_long, tk, cfg) if sig.a_long is not None else None
        return preview_window(t, sig.a, tk, cfg), lon

    return _closed_loop(ctrl, problem, np.zeros((ctrl.nc, 3)), previews)


def fit_pose_mpc(problem: Problem, config: MpcConfig | None = None):
    """The pose MPC's closed loop on the signal -> FitResult with a :class:`PoseTrajectory`."""
    from tiltmpc.methods.pose_mpc import build_pose_mpc

    return _fit(problem, config, build_pose_mpc, run_pose_mpc,
                lambda run, ctrl: pose_from_jerks(problem.signal.t, run.dt, run.states[:-1], run.jerks,
                                                  ctrl.coords, problem.head_height, axis=problem.axis),
                lambda ctrl: float(ctrl.max_jerk[0]))
