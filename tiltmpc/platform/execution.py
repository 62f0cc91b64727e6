"""The execution stage: what a fitted tilt trajectory becomes on the platform, and what the
platform will actually do with it.

One function, :func:`execute`, used by ``solve``, ``batch`` and ``run`` alike:

1. **Reference in actuator space** — the fitted pose (a tilt about the plate centre A at home
   height) at every period boundary t_k = t0 + k T of the controller rate, through Pinocchio
   (:func:`tiltmpc.platform.kinematics.legs_along`: anchor frames for L_i, frame Jacobians for dL_i/dt);
   d2L_i/dt2 = s_i alpha + s_i' omega^2 with the slopes s_i = dL_i/dtheta of the closed form.
2. **Ruckig in actuator space** (:func:`tiltmpc.platform.jerk.track`) — the six legs follow that
   reference from rest under the platform's leg speed, acceleration and jerk caps, one update per
   period, the target ``lookahead_periods`` ahead; lengths are clamped to the stroke.
3. **Setpoints** — setpoint k: target L(t_{k+1}), velocity (L(t_{k+1}) - L(t_k)) / T; checked
   against stroke, speed, and the acceleration and jerk recomputed from the velocities.
4. **Executed motion** — the actuator plant of the virtual platform (:mod:`tiltmpc.model.actuators`,
   PROTOCOL.md semantics, no sensor) under that stream at 1 kHz; forward kinematics of its leg
   lengths at t_j -+ dt/2 of the fit's grid; the plate twist from the leg rates (J^-1 L_dot);
   the specific force at the cue point c = (0, 0, -r) of the plate frame, cell mean over
   [t_j - dt/2, t_j + dt/2] as in :class:`tiltmpc.model.cue.TiltTrajectory`::

       f = R^T (a_c + (0, 0, g)),   a_c = (v_c(t_j + dt/2) - v_c(t_j - dt/2)) / dt,
       v_c = R (v_l + w_l x c)

   For a pure tilt this is Eq. 4, g sin(theta) + r theta'' (the head accelerometer's rigid-body
   cue when r = -h); it also carries what a pure tilt lacks (translation, cross-axis motion).
5. **Leg forces** — Jacobian transpose of the payload's Newton-Euler wrench (mass and principal
   inertia at A from the platform file) along the executed motion; its twin with Pinocchio's
   inverse dynamics is :func:`tiltmpc.platform.kinematics.leg_forces_along` (held equal in tests).

``executed.csv`` columns (on the fit's grid): ``t``; ``theta`` the tilt about the problem's axis
(trajectory.csv's convention: the roll of a pose); ``pitch`` the pose's pitch, R = Ry(pitch) Rx(roll)
(positive lowers the nose and renders a backward cue, as trajectory.csv's ``pitch``: -theta on a
one-axis pitch problem, the cross-axis motion on a roll problem);
``surge``, ``sway`` the plate centre's x, y offsets [m]; ``a_cue`` the cue along the problem's
axis (f_y for roll, f_x for pitch) and ``a_cue_long`` the longitudinal one (f_x) [m/s^2].
"""
from __future__ import annotations

import csv
import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.model.actuators import ActuatorModel, simulate_stream
from tiltmpc.model.cue import G, TiltTrajectory
from tiltmpc.model.pose import PoseTrajectory, leg_acceleration_terms, pose_rotation, world_angular_velocity
from tiltmpc.metrics.cue_error import Metrics, error_metrics
from tiltmpc.errors import ProblemError, WorkspaceError
from tiltmpc.methods.result import FitResult, Status
from tiltmpc.model.geometry import CONE_TOL, PlatformGeometry, forward_kinematics_batch, leg_lengths_and_slopes, tilt_leg_terms, tilt_rotation
from tiltmpc.platform.setpoints import MAX_RATE_HZ, Setpoints, check_setpoint_caps, check_setpoints, setpoint_rates
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.problem import Problem

EXECUTED_HEADER = ["t", "theta", "pitch", "surge", "sway", "a_cue", "a_cue_long"]
FK_BLOCK = 4              # poses sharing one chord-Newton Jacobian (5 ms apart at 100 Hz / 1 kHz)
LOOKAHEAD_PERIODS = 1     # Ruckig target one period ahead: a feasible reference is met exactly
_AXIS = {"roll": np.array([1.0, 0.0, 0.0]), "pitch": np.array([0.0, -1.0, 0.0])}


@dataclass(frozen=True)
class ExecutedMotion:
    t: np.ndarray        # [s] the fit's grid
    theta: np.ndarray    # [rad] tilt about the problem's axis
    pitch: np.ndarray    # [rad] pitch of R = Ry(pitch) Rx(roll) (positive lowers the nose)
    surge: np.ndarray    # [m]
    sway: np.ndarray     # [m]
    a_cue: np.ndarray    # [m/s^2] cue along the problem's axis
    a_cue_long: np.ndarray  # [m/s^2] longitudinal cue


@dataclass(frozen=True)
class Execution:
    setpoints: Setpoints
    reference_lengths: np.ndarray   # (n + 1, 6) [m] Pinocchio IK of the fitted poses at the boundaries
    commanded_lengths: np.ndarray   # (n + 1, 6) [m] after Ruckig (the setpoint targets, with the start)
    motion: ExecutedMotion
    metrics: Metrics                # executed cue against the reference
    metrics_long: tuple             # (rms, max, rms_lp, max_lp) [g] of a_cue_long vs the longitudinal ref
    leg_forces: np.ndarray          # (N, 6) [N] along the executed motion on the fit's grid
    rates: tuple                    # (max |v| [m/s], max |a| [m/s^2], max |j| [m/s^3]) of the setpoints
    tracking_error_m: float         # worst |L_ref - L| of the controller during the stream
    stroke_clamped: int             # setpoint targets the stroke clamp moved
    ruckig_fallbacks: int
    warnings: tuple
    time_s: float
    stage_times_s: tuple = ()       # (stage, wall time [s]) in order, for profiling
    cone_angle_max_rad: float = 0.0  # worst joint cone angle of the executed poses [rad]
    stroke_excess_m: float = 0.0    # the executed legs' largest excursion past the stroke [m]

    @functools.cached_property
    def tilt_rates(self) -> np.ndarray:
        """|tilt rate| [rad/s] of the executed motion, the larger of the two tilt axes, as a mean over
        one setpoint period (the stream's own resolution: the ripple within a period is the actuators')."""
        m, dt = self.motion, float(self.motion.t[1] - self.motion.t[0])
        k = max(int(round(1.0 / (self.setpoints.rate_hz * dt))), 1)
        w = np.diff(np.stack([m.theta, m.pitch]).astype(float), axis=1) / dt
        if w.shape[1] >= k:
            w = np.stack([np.convolve(x, np.ones(k) / k, mode="valid") for x in w])
        return np.abs(w).max(axis=0)

    @property
    def leg_force_max_n(self) -> float:
        return float(np.max(np.abs(self.leg_forces))) if self.leg_forces.size else 0.0


def execute(traj: TiltTrajectory | PoseTrajectory, a_ref: ArrayLike, geometry: PlatformGeometry, rate_hz: float = 20.0,
            actuator: ActuatorModel = ActuatorModel(), lookahead_periods: int = LOOKAHEAD_PERIODS,
            a_ref_long=None) -> Execution:
    """The execution stage of ``traj`` (see the module doc; a pose trajectory's full pose is
    executed, ``a_ref_long`` is its longitudinal reference); raises WorkspaceError if the fitted
    poses leave the stroke, ProblemError for a bad rate or a trajectory shorter than one period."""
    from tiltmpc.platform.kinematics import build_model, legs_along

    start = time.perf_counter()
    rate = float(rate_hz)
    if not (math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        raise ProblemError(f"setpoint rate_hz = {rate_hz!r} Hz must lie in (0, {MAX_RATE_HZ:g}] Hz")
    t = np.asarray(traj.t, float)
    period = 1.0 / rate
    n = int(math.floor((t[-1] - t[0]) / period + 1e-9)) if len(t) > 1 else 0
    if n < 2:     # the jerk-limited tracking steps from one setpoint instant to the next
        raise ProblemError(f"trajectory of {t[-1] - t[0]:.4g} s is shorter than two setpoint periods "
                           f"({2 * period:.4g} s at {rate:g} Hz)")
    tk = t[0] + np.arange(n + 1) * period
    if isinstance(traj, PoseTrajectory):
        L_ref, Ld_ref, Ldd_ref = _pose_leg_reference(traj, geometry, tk)
    else:
        geometry.check_tilt(t, traj.theta, traj.axis)
        th, om, al = _tilt_at(traj, tk)
        Tr, Rr = np.broadcast_to(geometry.home_translation, (n + 1, 3)).copy(), tilt_rotation(th, traj.axis)
        L_ref, Ld_ref = legs_along(build_model(geometry), Tr, Rr, np.zeros((n + 1, 3)),
                                   om[:, None] * _AXIS[traj.axis])
        Ldd_ref = _leg_accel(geometry, traj.axis, th, om, al)
    marks = [("reference (Pinocchio IK)", time.perf_counter())]
    caps = [np.full(6, c) for c in (geometry.max_leg_speed, geometry.max_leg_accel, geometry.max_leg_jerk)]
    m = max(int(lookahead_periods), 1)
    idx = np.minimum(np.arange(n) + m, n)
    run, scale = _track_inside(L_ref, Ld_ref, Ldd_ref, geometry, caps, tk, idx)
    Lc = np.clip(run.position, geometry.leg_min, geometry.leg_max)
    clamped = int(np.count_nonzero(Lc != run.position))
    sp = Setpoints(tk[:-1], Lc[1:], np.diff(Lc, axis=0) * rate, rate, geometry.name, geometry.leg_min,
                   geometry.leg_max)
    check_setpoints(sp, geometry)
    try:
        check_setpoint_caps(sp, geometry)
    except WorkspaceError as exc:
        if not clamped:
            raise
        # the fit is within its caps: it runs into the stroke's edge faster than the legs can brake
        raise WorkspaceError(f"{exc}: the jerk-limited legs overshot the stroke where the fit runs into its edge "
                             f"and the stroke clamp ({clamped} samples) broke the jerk cap; lower max_tilt_deg, "
                             "max_translation_m or the input scale", leg=exc.leg, value=exc.value,
                             lower=exc.lower, upper=exc.upper, time=exc.time) from None
    marks.append(("Ruckig and setpoints", time.perf_counter()))
    motion, forces, track_err, warns, cone, stroke_excess = _executed(traj, geometry, sp, Lc[0], actuator, a_ref)
    marks.append(("executed motion (plant, FK, forces)", time.perf_counter()))
    warns = list(warns)
    if scale < 1:
        warns.append(f"execution: the jerk-limited legs overshot the stroke where the fit brakes into its edge; "
                     f"the legs' excursion from home was scaled by {scale:.6g} to keep them in it")
    if clamped:
        warns.append(f"execution: the stroke clamp moved {clamped} jerk-limited leg samples")
    if run.fallbacks:
        warns.append(f"execution: Ruckig refused {run.fallbacks} tracking targets (safer targets used)")
    a_ref = np.asarray(a_ref, float)
    m_exec = Metrics(*error_metrics(a_ref, motion.a_cue, traj.dt))
    ref_long = a_ref if traj.axis == "pitch" else np.zeros_like(a_ref) if a_ref_long is None else a_ref_long
    m_long = error_metrics(ref_long, motion.a_cue_long, traj.dt)
    sp = Setpoints(sp.t, sp.lengths, sp.velocities, rate, geometry.name, geometry.leg_min, geometry.leg_max,
                   time.perf_counter() - start)
    marks.append(("metrics", time.perf_counter()))
    stages = tuple((name, b - a) for (name, b), (_, a) in zip(marks, [("", start)] + marks[:-1]))
    return Execution(sp, L_ref, Lc, motion, m_exec, m_long, forces, setpoint_rates(sp), track_err, clamped,
                     run.fallbacks, tuple(warns), time.perf_counter() - start, stages, cone, stroke_excess)


#: tracking runs with the reference scaled toward home, where the jerk-limited legs overshoot the
#: stroke (a fit riding its edge): a clamp there would break the leg jerk cap
INSET_ROUNDS = 4


def _track_inside(L_ref, Ld_ref, Ldd_ref, geometry: PlatformGeometry, caps, tk, idx):
    """(Ruckig tracking run, scale) of the leg reference, whose jerk-limited legs stay in the stroke.

    Ruckig follows the reference under the leg caps but knows no position limit: where a fit brakes
    into the stroke's edge faster than the jerk cap allows, the legs overshoot it (a tenth of a
    millimetre), and clamping them there steps the stream's acceleration past the jerk cap.  Then the
    reference's excursion from home is scaled by c < 1 (L = L0 + c (L_ref - L0), its rate and
    acceleration by c: the same motion, smaller), c chosen so that the run's extreme lands on the
    stroke, for at most ``INSET_ROUNDS`` rounds.  Returns c = 1 where no round was needed."""
    from tiltmpc.platform.jerk import track

    lo, hi, home = geometry.leg_min, geometry.leg_max, geometry.home_length
    c = 1.0
    for rnd in range(INSET_ROUNDS + 1):
        # (c = 1 is the reference itself, bit for bit)
        ref = (L_ref, Ld_ref, Ldd_ref) if c == 1.0 else (home + c * (L_ref - home), c * Ld_ref, c * Ldd_ref)
        run = track(tuple(x[idx] for x in ref), (ref[0][0], np.zeros(6), np.zeros(6)), *caps, tk[:-1], tk[idx], tk)
        top, bottom = float(np.max(run.position)), float(np.min(run.position))
        if (top <= hi and bottom >= lo) or rnd == INSET_ROUNDS:
            return run, c            # (still outside after the last round: the caller's clamp says so)
        c *= (1 - 1e-6) * min((hi - home) / (top - home) if top > hi else 1.0,
                              (home - lo) / (home - bottom) if bottom < lo else 1.0)


def _tilt_at(traj: TiltTrajectory, times: ArrayLike):
    """(theta, omega, alpha) of the fitted tilt at ``times``: the cubic Hermite interpolant of
    (theta, omega) and, for alpha, the fit's own cell means interpolated (the Hermite second
    derivative would put the rate corners of trapezoids where they are not)."""
    sp = traj.hermite()
    return sp(times), sp.derivative(1)(times), np.interp(times, traj.t, traj.alpha)


def _pose_leg_reference(traj: PoseTrajectory, geometry: PlatformGeometry, times: ArrayLike):
    """(L, dL/dt, d2L/dt2) (each (N, 6)) of a pose trajectory at ``times``: each coordinate's state
    there (:meth:`PoseTrajectory.at`), legs and rates through Pinocchio, d2L/dt2 exact from it
    (:func:`tiltmpc.model.pose.leg_acceleration_terms`); raises WorkspaceError if a fitted pose
    leaves the stroke."""
    from tiltmpc.errors import WorkspaceError
    from tiltmpc.platform.kinematics import build_model, legs_along

    L_fit = traj.leg_lengths(geometry)
    worst = np.maximum(L_fit - geometry.leg_max, geometry.leg_min - L_fit)
    k, i = np.unravel_index(np.argmax(worst), worst.shape)
    if worst[k, i] > 1e-9:
        raise WorkspaceError(f"leg {i + 1} length {L_fit[k, i]:.4f} m at t = {traj.t[k]:.3f} s is outside its stroke "
                             f"[{geometry.leg_min:.4f}, {geometry.leg_max:.4f}] m by {worst[k, i] * 1000:.1f} mm",
                             leg=int(i + 1), value=float(L_fit[k, i]), lower=geometry.leg_min,
                             upper=geometry.leg_max, time=float(traj.t[k]))

    def poses(tq: ArrayLike):
        c = traj.at(tq)
        T = geometry.home_translation + np.stack([c["surge"][0], c["sway"][0], 0 * tq], axis=1)
        return c, T, pose_rotation(c["roll"][0], c["pitch"][0])

    c, T, R = poses(times)
    v = np.stack([c["surge"][1], c["sway"][1], 0 * times], axis=1)
    w = world_angular_velocity(c["roll"][0], c["roll"][1], c["pitch"][0], c["pitch"][1])
    L, Ld = legs_along(build_model(geometry), T, R, v, w)
    names = ("roll", "pitch", "surge", "sway")
    Ldd = leg_acceleration_terms(geometry, *[[c[n][i] for n in names] for i in range(3)])
    return L, Ld, np.stack(Ldd, axis=1)


def _leg_accel(geometry: PlatformGeometry, axis: str, theta: ArrayLike, omega: ArrayLike, alpha: ArrayLike, h: float = 1e-5):
    """(N, 6) d2L/dt2 = s alpha + s' omega^2 (s = dL/dtheta; s' by a central difference, O(h^2))."""
    terms = tilt_leg_terms(geometry, axis)
    _, s = leg_lengths_and_slopes(geometry, theta, axis, terms)
    _, sp = leg_lengths_and_slopes(geometry, theta + h, axis, terms)
    _, sm = leg_lengths_and_slopes(geometry, theta - h, axis, terms)
    return s * alpha[:, None] + (sp - sm) / (2 * h) * (omega ** 2)[:, None]


def _executed(traj: TiltTrajectory, geometry: PlatformGeometry, sp: Setpoints, L0, actuator: ActuatorModel, a_ref: ArrayLike):
    """(ExecutedMotion, leg forces (N, 6), tracking error [m], warnings, worst joint cone angle
    [rad] of the executed poses, the legs' largest excursion past the stroke [m]) of the setpoint
    stream."""
    t = np.asarray(traj.t, float)
    dt, rate = traj.dt, sp.rate_hz
    physics_hz = rate * max(round(1000.0 / rate), 1)
    # past the stream's end (at most a period plus half a cell of the fit's grid) the legs go on at
    # their last rate: the driver's return home starts jerk-limited from it, without a step
    extra = max(int(math.ceil((t[-1] + dt - sp.t[-1] - sp.period) * rate)) + 1, 0)
    ve = np.vstack([sp.velocities, np.repeat(sp.velocities[-1:], extra, axis=0)])
    tg = np.vstack([sp.lengths, sp.lengths[-1] + np.arange(1, extra + 1)[:, None] * sp.velocities[-1] / rate])
    mot = simulate_stream(L0, tg, ve, rate, geometry.max_leg_speed, actuator, physics_hz)
    # the legs' own excursion past the stroke over the stream (the targets are inside it; the drive's
    # lag overshoots them); past its end the motion is an extrapolation, the return home's to plan
    within = mot.t <= len(sp.t) / rate + 1e-9
    Lw = mot.lengths[within]
    stroke_excess = float(max(np.max(Lw - geometry.leg_max), np.max(geometry.leg_min - Lw), 0.0))
    warns = []
    if mot.tracking_error > actuator.tracking_tolerance:
        warns.append(f"execution: the controller's tracking error reaches {mot.tracking_error * 1e3:.1f} mm "
                     f"(> {actuator.tracking_tolerance * 1e3:.0f} mm: it would fault)")
    # the plant's samples at t_j -+ dt/2 (the leg rate of the physics step ending there)
    half = int(round(0.5 * dt * physics_hz))
    base = np.rint((t - sp.t[0]) * physics_hz).astype(int)
    last = len(mot.t) - 1
    i_m, i_p = np.clip(base - half, 0, last), np.clip(base + half, 0, last)
    # cell j's end is cell j + 1's start: forward kinematics once per distinct plant sample
    uniq, inv = np.unique(np.concatenate([i_m, i_p]), return_inverse=True)
    L, Ld = mot.lengths[uniq], mot.velocities[uniq]
    Ld[uniq == 0] = 0.0                                  # at rest before the stream starts
    tg_fit = mot.t[uniq] + sp.t[0]
    if isinstance(traj, PoseTrajectory):
        T0 = geometry.home_translation + np.stack([np.interp(tg_fit, t, traj.surge), np.interp(tg_fit, t, traj.sway),
                                                   0 * tg_fit], axis=1)
        R0 = pose_rotation(np.interp(tg_fit, t, traj.roll), np.interp(tg_fit, t, traj.pitch))
    else:
        T0 = np.broadcast_to(geometry.home_translation, (len(uniq), 3))
        R0 = tilt_rotation(_tilt_guess(geometry, traj.axis, np.interp(tg_fit, t, traj.theta), L), traj.axis)
    # 1e-10 m: far below what the cue resolves (g x 1e-10 rad), one chord step less than 1e-12
    Tp, Rp, J, Jinv = forward_kinematics_batch(geometry, L, T0, R0, tol=1e-10, block=FK_BLOCK)
    # the joints on the poses the legs really reach (the fits keep the stroke; a pose fit not the cones)
    cone = float(max(np.max(a) for a in geometry.cone_angles(Tp, Rp)))
    xi = _solve_refined(J, Jinv, Ld)[inv]                # plate twist, LOCAL (v_l, w_l)
    Tp, Rp, J = Tp[inv], Rp[inv], J[inv]
    N = len(t)
    c = np.array([0.0, 0.0, -traj.r])
    v_c = np.einsum("nij,nj->ni", Rp, xi[:, :3] + np.cross(xi[:, 3:], c))
    span = ((i_p - i_m) / physics_hz)[:, None]
    span[span == 0] = dt
    a_c = (v_c[N:] - v_c[:N]) / span
    R = 0.5 * (Rp[:N] + Rp[N:])
    f = np.einsum("nji,nj->ni", R, a_c + np.array([0.0, 0.0, G]))
    roll = 0.5 * (np.arctan2(Rp[:N, 2, 1], Rp[:N, 2, 2]) + np.arctan2(Rp[N:, 2, 1], Rp[N:, 2, 2]))
    # R = Ry(pitch) Rx(roll): R[2, 0] = -sin(pitch)
    pitch = -0.5 * (np.arcsin(np.clip(Rp[:N, 2, 0], -1, 1)) + np.arcsin(np.clip(Rp[N:, 2, 0], -1, 1)))
    off = 0.5 * (Tp[:N] + Tp[N:]) - geometry.home_translation
    theta, a_cue = (roll, f[:, 1]) if traj.axis == "roll" else (-pitch, f[:, 0])
    motion = ExecutedMotion(t.copy(), theta, pitch, off[:, 0], off[:, 1], a_cue, f[:, 0])
    forces = _leg_forces(geometry, R, 0.5 * (xi[:N] + xi[N:]), (xi[N:] - xi[:N]) / span,
                         0.5 * (J[:N] + J[N:]))
    return motion, forces, mot.tracking_error, warns, cone, stroke_excess


def _tilt_guess(geometry: PlatformGeometry, axis: str, theta: ArrayLike, lengths: ArrayLike):
    """The pure tilt nearest to leg lengths (N, 6): one Gauss-Newton step from ``theta``,
    theta + s . (L - L(theta)) / s . s (s = dL/dtheta); a start that saves forward kinematics
    the chord steps of the lag between fitted and executed tilt."""
    L0, s = leg_lengths_and_slopes(geometry, theta, axis, tilt_leg_terms(geometry, axis))
    return theta + np.einsum("ni,ni->n", s, lengths - L0) / np.einsum("ni,ni->n", s, s)


def _solve_refined(J: ArrayLike, Jinv, b):
    """x with J x = b for N systems, from an approximate inverse and two refinement steps."""
    x = np.einsum("nij,nj->ni", Jinv, b)
    for _ in range(2):
        x += np.einsum("nij,nj->ni", Jinv, b - np.einsum("nij,nj->ni", J, x))
    return x


def _leg_forces(geometry: PlatformGeometry, R: ArrayLike, xi, xi_dot, J: ArrayLike):
    """(N, 6) leg forces [N]: J_local^T f = w, the payload's Newton-Euler wrench in the plate frame
    (COM at A): w = (m (v' + w x v) + m g R^T e_z, I w' + w x I w)."""
    m, I = geometry.payload_mass, np.asarray(geometry.payload_inertia, float)
    v, w = xi[:, :3], xi[:, 3:]
    force = m * (xi_dot[:, :3] + np.cross(w, v)) + m * G * R[:, 2, :]
    torque = I * xi_dot[:, 3:] + np.cross(w, I * w)
    return np.linalg.solve(np.transpose(J, (0, 2, 1)), np.concatenate([force, torque], axis=1)[..., None])[..., 0]


def write_executed_csv(path: str | Path, ex: Execution) -> None:
    """CSV with header exactly ``t,theta,pitch,surge,sway,a_cue,a_cue_long`` (s, rad, rad, m, m, m/s^2, m/s^2)."""
    mo = ex.motion
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(EXECUTED_HEADER)
        for row in zip(mo.t, mo.theta, mo.pitch, mo.surge, mo.sway, mo.a_cue, mo.a_cue_long):
            w.writerow([f"{v:.10g}" for v in row])


#: the executed period-mean tilt rate may pass the cap by this much before it is said: the drives'
#: own tracking (30 ms lag, position feedback) adds up to ~15 % at a rate corner even where the legs'
#: commands follow the fit exactly (13.5 % measured on a lane change with sway, commands 1.5e-9 m
#: from the fit's legs); the legs' lag behind a fit whose acceleration steps adds 50-75 %
EXECUTED_RATE_TOL = 0.20


def summary_keys(ex: Execution, fitted: Metrics) -> dict:
    """summary.json keys of an execution, beside the fitted figures (errors in g, SI otherwise)."""
    m, (rl, ml, rll, mll) = ex.metrics, ex.metrics_long
    v, a, j = ex.rates
    return {"executed_rms_error_g": m.rms_error_g, "executed_max_abs_error_g": m.max_abs_error_g,
            "executed_rms_error_g_lowpass": m.rms_error_g_lowpass,
            "executed_max_abs_error_g_lowpass": m.max_abs_error_g_lowpass,
            "executed_rms_error_g_long": rl, "executed_max_abs_error_g_long": ml,
            "executed_rms_error_g_long_lowpass": rll, "executed_max_abs_error_g_long_lowpass": mll,
            "executed_gap_rms_g": m.rms_error_g - fitted.rms_error_g,
            "executed_gap_ratio": m.rms_error_g / fitted.rms_error_g if fitted.rms_error_g > 0 else None,
            "executed_stroke_excess_mm": round(ex.stroke_excess_m * 1e3, 3),
            "executed_max_rate_deg_s": round(math.degrees(float(np.max(ex.tilt_rates, initial=0.0))), 3),
            "leg_force_max_n": ex.leg_force_max_n, "executed_cone_angle_max_deg": round(math.degrees(ex.cone_angle_max_rad), 3),  # [deg] to 0.001
            "setpoint_max_leg_speed_m_s": v, "setpoint_max_leg_accel_m_s2": a, "setpoint_max_leg_jerk_m_s3": j,
            "executed_tracking_error_m": ex.tracking_error_m, "execution_time_s": ex.time_s}


def limit_problems(ex: Execution, geometry: PlatformGeometry, actuator: ActuatorModel = ActuatorModel()) -> list[str]:
    """Why the executed motion must not be sent (empty if it may): leg force, joint cones,
    controller faults."""
    out = []
    if ex.leg_force_max_n > geometry.max_leg_force * (1 + 1e-9):
        out.append(f"peak leg force {ex.leg_force_max_n:.0f} N exceeds max_leg_force_n {geometry.max_leg_force:.0f} N")
    if ex.cone_angle_max_rad > geometry.max_cone_angle + CONE_TOL:
        out.append(f"a joint reaches a cone angle of {math.degrees(ex.cone_angle_max_rad):.2f} deg, past max_cone_angle_deg "
                   f"{math.degrees(geometry.max_cone_angle):.2f} deg (the fit keeps the stroke, not the joints: lower "
                   "max_tilt_deg, max_translation_m or the input scale)")
    if ex.stroke_excess_m > actuator.endstop_margin:
        out.append(f"the executed legs reach {ex.stroke_excess_m * 1e3:.2f} mm past the stroke, past the end stops "
                   f"{actuator.endstop_margin * 1e3:g} mm beyond it (the drives lag the setpoints where the fit runs "
                   "into the stroke's edge: lower max_tilt_deg, max_translation_m or the input scale)")
    if ex.tracking_error_m > actuator.tracking_tolerance:
        out.append(f"controller tracking error {ex.tracking_error_m * 1e3:.1f} mm exceeds "
                   f"{actuator.tracking_tolerance * 1e3:.0f} mm (it would fault)")
    return out


def angular_caps(geometry: PlatformGeometry, axis: str, max_tilt: float, max_rate: float,
                 max_accel: float, n: int = 181) -> tuple[float, float, float]:
    """(rate [rad/s], accel [rad/s^2], jerk [rad/s^3]) caps of a pure tilt about ``axis`` within
    |theta| <= max_tilt whose legs keep the platform's leg speed, acceleration and jerk caps.

    With s = dL/dtheta (worst leg and tilt): L' = s w, L'' = s a + s' w^2,
    L''' = s j + 3 s' w a + s'' w^3, each bounded with the other terms at the given caps (rate
    min(max_rate, ...), accel min(max_accel, ...)).  A fit that uses these as its own caps
    (trapezoid ramps: the angular jerk) produces what the execution stage passes unchanged."""
    if not max_tilt > 0:
        raise ProblemError(f"max_tilt = {max_tilt!r} rad must be positive")
    th = np.linspace(-max_tilt, max_tilt, n)
    h = 1e-4
    terms = tilt_leg_terms(geometry, axis)
    slope = [leg_lengths_and_slopes(geometry, th + k * h, axis, terms)[1] for k in (-1, 0, 1)]
    s = float(np.max(np.abs(slope[1])))
    s1 = float(np.max(np.abs((slope[2] - slope[0]) / (2 * h))))
    s2 = float(np.max(np.abs((slope[2] - 2 * slope[1] + slope[0]) / h ** 2)))
    w = min(max_rate, geometry.max_leg_speed / s)
    a = min(max_accel, max(geometry.max_leg_accel - s1 * w ** 2, 0.0) / s)
    j = max(geometry.max_leg_jerk - 3 * s1 * w * a - s2 * w ** 3, 0.0) / s
    return w, a, j


@dataclass(frozen=True)
class Stage:
    """What the execution stage makes of a fit: its status and warnings after the stage, the
    :class:`Execution` (None when the trajectory has no valid setpoints) and why not."""

    status: Status
    warnings: tuple[str, ...]
    execution: Execution | None
    setpoints_error: str | None = None


#: an executed RMS this many times the fitted one, and this far above it [g], is a warning: the
#: platform cannot do what the fit says.  10 mg: above the 20 Hz stream's own floor (executed minus
#: fitted up to 3.4 mg on the bundled problems, where a fit is near exact) and twice the otolith's
#: lowest threshold
EXECUTED_GAP_FACTOR = 10.0
EXECUTED_GAP_G = 1e-2


def attach(result: FitResult, problem: Problem) -> Stage:
    """The execution stage of ``result``; the status becomes ``violates_limits`` when the executed
    motion would overload a leg or fault the controller.  A trajectory with no valid setpoints
    (it leaves the stroke, or the platform's workspace check refuses a pose) has no execution, says
    why in ``setpoints_error`` and is ``violates_limits`` too: it cannot be sent to a platform."""
    try:
        ex = execute(result.trajectory, result.a_ref, problem.platform, problem.settings.controller_rate_hz,
                     a_ref_long=problem.signal.a_long)
    except (WorkspaceError, ProblemError) as exc:
        status = result.status if result.status == Status.FAILED else Status.VIOLATES_LIMITS
        return Stage(status, (*result.warnings, f"execution: no setpoints: {exc}; it must not be sent to a platform"),
                     None, str(exc))
    warns = list(result.warnings) + list(ex.warnings)
    fitted, executed = result.metrics.rms_error_g, ex.metrics.rms_error_g
    if executed > EXECUTED_GAP_FACTOR * fitted and executed - fitted > EXECUTED_GAP_G:
        warns.append(f"execution: the platform renders {executed:.3g} g RMS of this fit's {fitted:.3g} g (the "
                     "setpoint stream under its leg speed, acceleration and jerk caps): compare the fit's caps "
                     "with the platform's")
    endstops = ActuatorModel().endstop_margin       # past them limit_problems refuses the fit
    if 0 < ex.stroke_excess_m <= endstops:
        warns.append(f"execution: the legs pass the stroke by {ex.stroke_excess_m * 1e3:.2f} mm (the drives' lag past "
                     f"their targets; the end stops are {endstops * 1e3:g} mm beyond it)")
    status = result.status
    over = rate_excess(ex, problem.limits.max_rate)
    if over:
        warns.append(over)
        if status == Status.OPTIMAL:         # what the platform does breaks a cap the fit kept
            status = Status.SUBOPTIMAL
    bad = limit_problems(ex, problem.platform)
    if bad and status != Status.FAILED:
        status = Status.VIOLATES_LIMITS
        warns += [f"execution: {b}; it must not be sent to a platform" for b in bad]
    return Stage(status, tuple(warns), ex)


def rate_excess(ex: Execution, max_rate: float) -> str | None:
    """The warning where the executed tilt rate passes ``max_rate`` by more than
    ``EXECUTED_RATE_TOL`` (its period mean): the jerk-limited legs lag a fit that turns sharply and
    catch up faster than it, a tilt rate the canals may perceive that the fit itself kept under."""
    w = ex.tilt_rates
    if not w.size or w.max() <= max_rate * (1 + EXECUTED_RATE_TOL):
        return None
    dt = float(ex.motion.t[1] - ex.motion.t[0])
    above = float(np.count_nonzero(w > max_rate * (1 + EXECUTED_RATE_TOL)) * dt)
    return (f"execution: the platform's tilt rate reaches {math.degrees(w.max()):.3g} deg/s (mean over a setpoint "
            f"period), past the {math.degrees(max_rate):.3g} deg/s cap, for {above:.2f} s: the jerk-limited legs lag "
            "the fit where it turns sharply and catch up faster (a cap on the fit's jerk, limits max_jerk_deg_s3, "
            "keeps them with it)")
