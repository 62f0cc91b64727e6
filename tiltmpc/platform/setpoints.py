"""Tilt trajectory -> actuator setpoints at the controller rate.

Setpoint k is sent at ``t[k] = t0 + k T`` (T = 1 / rate_hz) and covers the period
[t[k], t[k] + T]::

    lengths[k]    = L(theta(t[k] + T))                    end-of-period target [m]
    velocities[k] = (L(theta(t[k] + T)) - L(theta(t[k]))) / T   mean leg rate [m/s]

so a velocity-commanded actuator (the thesis' controller) holding ``velocities[k]`` for one
period lands exactly on ``lengths[k]``, and a controller that drifts can correct toward the
target.  The tilt between trajectory samples is the cubic Hermite interpolant of (theta, omega).
The motion is a pure tilt about the plate centre at home height, about ``traj.axis``.

Every setpoint is checked against the stroke and the leg speed limit before it exists
(:func:`check_setpoints`); a trajectory needing more stroke than exists raises
:class:`~tiltmpc.errors.WorkspaceError` naming the leg, the time and the excess.
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.errors import ProblemError, WorkspaceError
from tiltmpc.model.geometry import PlatformGeometry, check_leg_speed, check_stroke

SETPOINT_HEADER = ["t", "L1", "L2", "L3", "L4", "L5", "L6", "v1", "v2", "v3", "v4", "v5", "v6"]
MAX_RATE_HZ = 200.0


@dataclass(frozen=True)
class Setpoints:
    t: np.ndarray            # (N,) [s] send time of each setpoint (start of its period)
    lengths: np.ndarray      # (N, 6) [m] leg lengths to reach at t + 1/rate_hz
    velocities: np.ndarray   # (N, 6) [m/s] leg rates over the period
    rate_hz: float           # controller rate [Hz]
    platform: str            # PlatformGeometry.name
    leg_min: float = math.nan  # [m] stroke the setpoints were checked against
    leg_max: float = math.nan  # [m]
    build_time_s: float = 0.0

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def __len__(self) -> int:
        return len(self.t)


def make_setpoints(traj: TiltTrajectory, geometry: PlatformGeometry, rate_hz: float = 20.0) -> Setpoints:
    """Setpoints of ``traj`` on ``geometry`` at ``rate_hz`` (0 < rate_hz <= 200 Hz)."""
    start = time.perf_counter()
    rate = float(rate_hz)
    if not (math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        raise ProblemError(f"setpoint rate_hz = {rate_hz!r} Hz must lie in (0, {MAX_RATE_HZ:g}] Hz")
    t = np.asarray(traj.t, float)
    if len(t) < 2:
        raise ProblemError(f"a trajectory of {len(t)} samples gives no setpoints (need at least 2)")
    # the trajectory itself first: no setpoint exists for a trajectory that leaves the stroke
    geometry.check_tilt(t, traj.theta, traj.axis)
    period = 1.0 / rate
    n = int(math.floor((t[-1] - t[0]) / period + 1e-9))
    if n < 1:
        raise ProblemError(f"trajectory of {t[-1] - t[0]:.4g} s is shorter than one setpoint period "
                           f"{period:.4g} s")
    tk = t[0] + np.arange(n + 1) * period
    tk[-1] = min(tk[-1], t[-1])
    theta = traj.hermite()(tk)
    targets, velocities = tilt_period_setpoints(theta, geometry, traj.axis, rate)
    sp = Setpoints(t=tk[:-1], lengths=targets, velocities=velocities, rate_hz=rate,
                   platform=geometry.name, leg_min=geometry.leg_min, leg_max=geometry.leg_max)
    check_setpoints(sp, geometry)
    return Setpoints(sp.t, sp.lengths, sp.velocities, rate, geometry.name, geometry.leg_min,
                     geometry.leg_max, time.perf_counter() - start)


def tilt_period_setpoints(theta: ArrayLike, geometry: PlatformGeometry, axis: str = "roll", rate_hz: float = 20.0):
    """(targets (n, 6) [m], velocities (n, 6) [m/s]) of the n periods between the n + 1 tilts
    ``theta`` [rad] at period boundaries: ``L(theta[k+1])`` and ``(L(theta[k+1]) - L(theta[k])) rate_hz``.

    The conversion of :func:`make_setpoints`; a live driver calls it per tick with two tilts.
    """
    L = geometry.leg_lengths_tilt(np.asarray(theta, float), axis)   # (n + 1, 6) at period boundaries
    return L[1:], np.diff(L, axis=0) * float(rate_hz)


def check_setpoints(sp: Setpoints, geometry: PlatformGeometry) -> None:
    """Raise WorkspaceError (leg, time, value, bounds) for the first setpoint outside the stroke
    or above the leg speed limit; ProblemError if the arrays are malformed."""
    L = np.asarray(sp.lengths, float)
    V = np.asarray(sp.velocities, float)
    n = len(sp.t)
    if L.shape != (n, 6) or V.shape != (n, 6):
        raise ProblemError(f"setpoints need lengths and velocities of shape ({n}, 6); got {L.shape}, {V.shape}")
    if not (np.all(np.isfinite(L)) and np.all(np.isfinite(V))):
        raise ProblemError("setpoints contain non-finite lengths or velocities")
    check_stroke(L, geometry, sp.t + 1.0 / sp.rate_hz, name="target length", where=lambda k: f"setpoint {k}: ")
    check_leg_speed(V, geometry.max_leg_speed, sp.t, where=lambda k: f"setpoint {k}: ",
                    hint="; lower max_rate_deg_s or the input scale")


def setpoint_rates(sp: Setpoints) -> tuple[float, float, float]:
    """(max |v| [m/s], max |a| [m/s^2], max |j| [m/s^3]) of a setpoint stream, from its velocities
    alone: v_k, a_k = (v_k - v_{k-1}) / T, j_k = (a_k - a_{k-1}) / T, the stream starting from rest.

    v_k is the mean leg rate over period k, so these are window means of the leg's rate,
    acceleration and jerk: a motion inside the caps gives a stream inside them."""
    V = np.vstack([np.zeros((1, 6)), np.asarray(sp.velocities, float)])
    A = np.diff(V, axis=0) * sp.rate_hz
    J = np.diff(A, axis=0) * sp.rate_hz
    return (float(np.max(np.abs(V))), float(np.max(np.abs(A))) if A.size else 0.0,
            float(np.max(np.abs(J))) if J.size else 0.0)


def check_setpoint_caps(sp: Setpoints, geometry: PlatformGeometry, rtol: float = 1e-6) -> None:
    """Raise WorkspaceError if the stream's leg acceleration or jerk (:func:`setpoint_rates`)
    exceeds max_leg_accel / max_leg_jerk (relative tolerance ``rtol``)."""
    _, a, j = setpoint_rates(sp)
    for name, value, cap, unit in (("acceleration", a, geometry.max_leg_accel, "m/s^2"),
                                   ("jerk", j, geometry.max_leg_jerk, "m/s^3")):
        if value > cap * (1 + rtol):
            raise WorkspaceError(f"setpoint stream leg {name} {value:.4g} {unit} exceeds max_leg_{name[:5]} "
                                 f"{cap:.4g} {unit}", value=value, lower=-cap, upper=cap)


def write_setpoints_csv(path: str | Path, sp: Setpoints) -> None:
    """CSV with header exactly ``t,L1..L6,v1..v6`` (s, m, m/s)."""
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(SETPOINT_HEADER)
        for k in range(len(sp.t)):
            w.writerow([f"{sp.t[k]:.6f}"] + [f"{x:.9f}" for x in sp.lengths[k]]
                       + [f"{x:.9f}" for x in sp.velocities[k]])


def read_setpoints_csv(path: str | Path, platform: str = "", rate_hz: float | None = None) -> Setpoints:
    """Read a file written by :func:`write_setpoints_csv` (rate from the time column if not given)."""
    p = Path(path)
    with p.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or rows[0] != SETPOINT_HEADER:
        raise ProblemError(f"{p}: header must be exactly {','.join(SETPOINT_HEADER)}; got "
                           f"{','.join(rows[0]) if rows else '<empty file>'}")
    try:
        data = np.array([[float(x) for x in r] for r in rows[1:]], float).reshape(-1, 13)
    except ValueError as exc:
        raise ProblemError(f"{p}: setpoint rows must be 13 numbers: {exc}") from None
    if rate_hz is None:
        if len(data) < 2:
            raise ProblemError(f"{p}: need rate_hz for a file of {len(data)} setpoints")
        rate_hz = 1.0 / float(np.median(np.diff(data[:, 0])))
    return Setpoints(data[:, 0], data[:, 1:7], data[:, 7:13], float(rate_hz), platform)


def setpoints_summary(geometry: PlatformGeometry) -> dict:
    """The summary.json keys of the platform a solution's setpoints are for."""
    return {"platform": geometry.name, "leg_min_m": geometry.leg_min, "leg_max_m": geometry.leg_max}
