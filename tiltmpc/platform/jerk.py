"""Jerk limiting with Ruckig (the only module that imports ruckig).

Two uses:

* :func:`jerk_limit` turns a tilt trajectory (with the rate corners of trapezoid profiles, i.e.
  unbounded jerk) into a jerk-limited one.  Ruckig's online ``update()`` loop runs at the
  controller rate as a tracking filter: at each tick t_k the target is the reference state
  (theta, omega, alpha) at t_k + lookahead, with ``minimum_duration`` = lookahead, so a feasible
  reference is followed without lag and an infeasible one is smoothed.  The trajectory Ruckig
  holds between ticks is evaluated exactly on the reference's own grid, so the result is a
  :class:`~tiltmpc.model.cue.TiltTrajectory` on the same grid (alpha is the cell mean, as there).
* :func:`move_legs` is a time-synchronised jerk-limited move of the six legs from any state to a
  target (soft start, return to home, park).

Community-edition Ruckig ignores position limits: targets are clipped and samples clamped here.
Intermediate waypoints call a cloud service in the PyPI build: they are never used.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from tiltmpc.metrics.cue_error import Metrics, metrics
from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.errors import ProblemError, SolverError
from tiltmpc.model.geometry import check_stroke
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry

_OK = (Result.Working, Result.Finished)


@dataclass(frozen=True)
class JerkResult:
    trajectory: TiltTrajectory   # jerk-limited, on the input's grid
    cue_change: Metrics          # the new cue against the old one: how far jerk limiting moved it
    before: Metrics | None       # input trajectory against a_ref (if given)
    after: Metrics | None        # output trajectory against a_ref (if given)
    max_abs_rate: float          # [rad/s] over the output samples
    max_abs_accel: float         # [rad/s^2] (cell means)
    max_abs_jerk: float          # [rad/s^3] (differences of cell means)
    rate_hz: float               # Ruckig update rate
    lookahead_s: float
    steps: int                   # Ruckig update() calls
    solve_time_s: float          # wall time of the whole filter


def _positive(name: str, value, unit: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ProblemError(f"{name} = {value!r} {unit} must be a positive finite number")
    return v


def jerk_limit(traj: TiltTrajectory, max_rate: float, max_accel: float, max_jerk: float,
               rate_hz: float | None = None, lookahead_s: float = 0.25, max_tilt: float | None = None,
               a_ref: ArrayLike | None = None) -> JerkResult:
    """Jerk-limited copy of ``traj`` respecting |omega| <= max_rate [rad/s], |alpha| <= max_accel
    [rad/s^2] and |jerk| <= max_jerk [rad/s^3] at every sample.

    ``rate_hz`` is the Ruckig update rate (default: the trajectory's own sample rate);
    ``max_tilt`` [rad] clips the targets; ``a_ref`` [m/s^2] (the reference on the same grid)
    adds before/after metrics.  Raises ProblemError for bad caps or a start state outside them;
    any reference, however far beyond the caps, gives a motion that keeps them.

    ``lookahead_s`` trades two things: a short one follows a feasible smooth reference closely
    (0.05 s: ~2e-5 rad on a 0.05 rad sine) but only reacts to a rate jump once it happened; a
    long one anticipates jumps (0.5 s: 0.012 rad worst deviation on thesis experiment 3 vs 0.033
    rad at 0.1 s) but cuts corners of smooth references.
    """
    vmax = _positive("max_rate", max_rate, "rad/s")
    amax = _positive("max_accel", max_accel, "rad/s^2")
    jmax = _positive("max_jerk", max_jerk, "rad/s^3")
    look = _positive("lookahead_s", lookahead_s, "s")
    t = np.asarray(traj.t, float)
    if len(t) < 2:
        raise ProblemError(f"jerk_limit needs at least 2 samples; got {len(t)}")
    dt = float(t[1] - t[0])
    rate = 1.0 / dt if rate_hz is None else _positive("rate_hz", rate_hz, "Hz")
    if rate > 10_000:
        raise ProblemError(f"rate_hz = {rate:g} Hz is above the 10000 Hz this filter supports")
    if abs(traj.omega[0]) > vmax or abs(traj.alpha[0]) > amax:
        raise ProblemError(f"the trajectory starts at rate {traj.omega[0]:.4g} rad/s and acceleration "
                           f"{traj.alpha[0]:.4g} rad/s^2, outside max_rate {vmax:.4g} rad/s / max_accel "
                           f"{amax:.4g} rad/s^2")
    spline = traj.hermite()
    d1, d2 = spline.derivative(1), spline.derivative(2)
    lim = math.inf if max_tilt is None else _positive("max_tilt", max_tilt, "rad")

    # evaluation times: the grid and the cell midpoints (alpha = cell mean of the rate)
    ev_t = np.concatenate([t, t + 0.5 * dt])
    start = (np.array([traj.theta[0]]), np.array([traj.omega[0]]), np.array([traj.alpha[0]]))
    tk = float(t[0]) + np.arange(int(math.ceil((t[-1] + dt - t[0]) * rate)) + 1) / rate
    tt = np.minimum(tk + look, float(t[-1]))
    targets = (np.clip(spline(tt), -lim, lim)[:, None], d1(tt)[:, None], d2(tt)[:, None])
    run = track(targets, start, [vmax], [amax], [jmax], tk, tt, ev_t)
    n = len(t)
    theta, omega = run.position[:n, 0], run.velocity[:n, 0]
    w_half = run.velocity[n:, 0]                               # omega at t + dt/2
    alpha = np.empty(n)
    alpha[1:] = (w_half[1:] - w_half[:-1]) / dt                # mean over [t - dt/2, t + dt/2]
    alpha[0] = (w_half[0] - omega[0]) / (0.5 * dt)             # first cell starts at t0
    new = TiltTrajectory(t=t.copy(), theta=theta, omega=omega, alpha=alpha, r=traj.r, axis=traj.axis)
    jerk = np.diff(alpha) / dt if n > 1 else np.zeros(1)
    before = after = None
    if a_ref is not None:
        before, after = metrics(traj, a_ref), metrics(new, a_ref)
    return JerkResult(new, metrics(new, traj.a_cue), before, after, float(np.max(np.abs(omega))),
                      float(np.max(np.abs(alpha))), float(np.max(np.abs(jerk))), rate, look, len(tk),
                      run.solve_time_s)


@dataclass(frozen=True)
class Tracked:
    """States of a tracking run at the requested evaluation times, (n_eval, dofs) each."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    fallbacks: int          # ticks whose target Ruckig refused, replaced by a safer one
    solve_time_s: float


def _targets(p, v, a: ArrayLike, vmax, amax, jmax):
    """Targets clipped to what Ruckig accepts: |v| <= vmax and |a| <= sqrt(2 jmax (vmax - |v|))
    (a jerk-limited ramp of a to 0 must not carry v past its cap)."""
    v = np.clip(v, -vmax, vmax)
    a_t = np.minimum(amax, 0.999 * np.sqrt(2 * jmax * (vmax - np.abs(v))))
    return p, v, np.clip(a, -a_t, a_t)


def _calculate(otg, inp, traj) -> Result | str:
    """Ruckig's ``calculate``: its Result, or the error as text where it raised one (an input it
    refuses, or a result code its Python enum does not list: ``ValueError: -101 is not a valid
    Result`` on caps far below the motion asked for)."""
    try:
        return otg.calculate(inp, traj)
    except (RuckigError, ValueError) as exc:
        return f"{type(exc).__name__}: {exc}"


def _plan(otg, inp, traj: TiltTrajectory, p, v, a: ArrayLike) -> bool:
    inp.target_position, inp.target_velocity, inp.target_acceleration = p, v, a
    return _calculate(otg, inp, traj) in _OK


def track(targets: ArrayLike, start, max_velocity, max_accel, max_jerk, ticks, target_times, eval_times) -> Tracked:
    """Ruckig as a jerk-limited tracking filter of a reference in any number of DoFs (the online
    loop of ``update()``, written with ``calculate()`` so that a refused target leaves the plan intact).

    ``targets`` = (p, v, a) each (len(ticks), dofs): the reference state at ``target_times`` (one per
    tick, >= the tick); ``start`` = (p0, v0, a0) inside the caps; ``ticks`` the update instants
    (uniform).  At tick t_k the target is the reference state at its target time (t_k + a look-ahead)
    with ``minimum_duration`` the time to it, so a feasible reference is
    followed without lag and an infeasible one is smoothed.  A target Ruckig refuses (it can, far
    beyond the caps) is replaced by the same position at the target rate with no acceleration, then
    by rest at that position, and as a last resort the trajectory already planned is followed one
    more tick: every piece is a Ruckig trajectory from the state reached, so the caps always hold.
    The trajectory held between ticks is evaluated exactly at ``eval_times``.
    """
    vmax, amax, jmax = (np.asarray(x, float) for x in (max_velocity, max_accel, max_jerk))
    dofs = len(vmax)
    ticks = np.asarray(ticks, float)
    dtc = float(ticks[1] - ticks[0])
    tp, tv, ta = (x.tolist() for x in _targets(*(np.asarray(x, float) for x in targets), vmax, amax, jmax))
    min_duration = np.maximum(np.asarray(target_times, float) - ticks, dtc).tolist()
    ev_t = np.asarray(eval_times, float)
    order = np.argsort(ev_t, kind="stable")
    # the evaluation instants of each tick: those before the next tick (all the rest at the last)
    cut = np.searchsorted(ev_t[order], ticks + dtc, side="left")
    cut[-1] = len(order)
    rel = (ev_t - np.repeat(ticks, np.diff(np.concatenate([[0], cut])))[np.argsort(order, kind="stable")]).tolist()
    states, order = [None] * len(ev_t), order.tolist()
    zero = [0.0] * dofs
    otg = Ruckig(dofs)
    inp = InputParameter(dofs)
    inp.current_position, inp.current_velocity, inp.current_acceleration = (list(map(float, x)) for x in start)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = vmax.tolist(), amax.tolist(), jmax.tolist()
    plans = [Trajectory(dofs), Trajectory(dofs)]   # the plan followed and a scratch one
    t_start = time.perf_counter()
    j, fallbacks, tau0 = 0, 0, None                # tau0: plan time of the current tick
    cut = cut.tolist()
    for k in range(len(ticks)):
        inp.minimum_duration = min_duration[k]
        p, v, a = tp[k], tv[k], ta[k]
        scratch = plans[1]
        if _plan(otg, inp, scratch, p, v, a) or _plan(otg, inp, scratch, p, v, zero) \
                or _plan(otg, inp, scratch, p, zero, zero):
            plans.reverse()
            tau0 = 0.0
        elif tau0 is None:
            raise SolverError(f"Ruckig refused every target at t = {ticks[k]:.3f} s from the start state",
                              status="ruckig_error")
        else:
            fallbacks += 1
        tr = plans[0]
        for idx in order[j:cut[k]]:
            states[idx] = tr.at_time(tau0 + rel[idx])
        j = cut[k]
        tau0 += dtc
        inp.current_position, inp.current_velocity, inp.current_acceleration = tr.at_time(tau0)
    pos, vel, acc = (np.array(x, float).reshape(len(ev_t), dofs) for x in zip(*states)) if states else \
        (np.empty((0, dofs)),) * 3
    return Tracked(pos, vel, acc, fallbacks, time.perf_counter() - t_start)


def move_legs(start_lengths: ArrayLike, start_velocities: ArrayLike, target_lengths: ArrayLike, max_velocity, max_accel, max_jerk,
              rate_hz: float, geometry: PlatformGeometry | None = None, start_accelerations: ArrayLike | None = None):
    """Jerk-limited, time-synchronised move of the six legs to ``target_lengths`` [m], ending at rest.

    Returns ``(t (N,), lengths (N, 6), velocities (N, 6))`` sampled at ``rate_hz`` from t = 0, the
    last sample at the target.  With ``geometry`` the target must lie in the stroke
    (WorkspaceError otherwise) and every sample is clamped to it (velocity zeroed where clamped):
    Ruckig itself ignores position limits.
    """
    x0 = np.asarray(start_lengths, float).reshape(-1)
    v0 = np.asarray(start_velocities, float).reshape(-1)
    x1 = np.asarray(target_lengths, float).reshape(-1)
    a0 = np.zeros(6) if start_accelerations is None else np.asarray(start_accelerations, float).reshape(-1)
    for name, arr in (("start_lengths", x0), ("start_velocities", v0), ("target_lengths", x1),
                      ("start_accelerations", a0)):
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            raise ProblemError(f"{name} must be six finite numbers; got {arr!r}")
    caps = []
    for name, cap, unit in (("max_velocity", max_velocity, "m/s"), ("max_accel", max_accel, "m/s^2"),
                            ("max_jerk", max_jerk, "m/s^3")):
        c = np.broadcast_to(np.asarray(cap, float), (6,))
        if not np.all(np.isfinite(c) & (c > 0)):
            raise ProblemError(f"{name} = {cap!r} {unit} must be positive and finite")
        caps.append([float(x) for x in c])
    rate = _positive("rate_hz", rate_hz, "Hz")
    lo, hi = (-math.inf, math.inf) if geometry is None else (geometry.leg_min, geometry.leg_max)
    if geometry is not None:
        check_stroke(x1, geometry, name="target length")
    inp = InputParameter(6)
    inp.current_position, inp.current_velocity = x0.tolist(), v0.tolist()
    inp.current_acceleration = a0.tolist()
    inp.target_position, inp.target_velocity, inp.target_acceleration = x1.tolist(), [0.0] * 6, [0.0] * 6
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = caps
    traj = Trajectory(6)
    res = _calculate(Ruckig(6), inp, traj)
    if res not in _OK:
        raise SolverError(f"Ruckig could not plan the leg move ({res}) from {np.round(x0, 4).tolist()} m "
                          f"to {np.round(x1, 4).tolist()} m", status=str(res))
    n = int(math.ceil(traj.duration * rate - 1e-9)) + 1
    ts = np.arange(n) / rate
    L = np.empty((n, 6))
    V = np.empty((n, 6))
    for k, tk in enumerate(ts):
        p, v, _ = traj.at_time(min(float(tk), traj.duration))
        L[k], V[k] = p, v
    clamped = (L < lo) | (L > hi)
    L = np.clip(L, lo, hi)
    V[clamped] = 0.0
    return ts, L, V
