"""The error of a rendered cue against its reference, and the excess over each limit.

Errors are reported in g: ``e = (a_out - a_ref) / g`` raw and with ``a_out`` low-passed
(2nd-order Butterworth at 1 Hz, zero phase; thesis Table II.2 form).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import ProblemError
from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.model.pose import PoseTrajectory
from tiltmpc.signals.signal import lowpass
from tiltmpc.units import G
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry
    from tiltmpc.problem import Limits

VIOLATION_TOL = 1e-6   # relative excess over a cap that counts as a violation (the one rule)
LIMIT_NAMES = ("rate", "accel", "tilt", "stroke", "leg_speed", "linear_accel")


@dataclass(frozen=True)
class Violations:
    """Worst excess of each limit (0 when respected), SI units, and each excess relative to its
    cap (dimensionless; the stroke's cap is the stroke length).

    The one rule of the project: a trajectory violates its limits when some relative excess is
    above :data:`VIOLATION_TOL` (round-off of a solver that meets its caps stays far below)."""

    rate_rad_s: float = 0.0
    accel_rad_s2: float = 0.0
    tilt_rad: float = 0.0
    stroke_m: float = 0.0
    relative: tuple[float, ...] = (0.0,) * 6   # rate, accel, tilt, stroke, leg speed, linear accel
    # pose fits only (a one-axis tilt fit leaves the leg speed to the execution stage: 0 there)
    leg_speed_m_s: float = 0.0       # |L(t_k+1) - L(t_k)| / dt over the platform's max_leg_speed
    linear_accel_m_s2: float = 0.0   # surge/sway acceleration over the platform's max_linear_accel

    def any(self, tol: float | None = None) -> bool:
        """Some limit exceeded by more than ``tol`` of its cap (default :data:`VIOLATION_TOL`)."""
        return max(self.relative) > (VIOLATION_TOL if tol is None else tol)

    def worst(self) -> tuple[str, float]:
        """(limit name, relative excess) of the worst limit: "rate", "accel", "tilt" or "stroke"."""
        i = max(range(len(self.relative)), key=lambda k: self.relative[k])
        return LIMIT_NAMES[i], self.relative[i]

    def exceeded(self) -> dict[str, float]:
        """The excess [SI] of each limit over the rule, keyed like :meth:`as_dict`."""
        return {k: x for (k, x), r in zip(self.as_dict().items(), self.relative) if r > VIOLATION_TOL}

    def as_dict(self) -> dict:
        return {"rate_rad_s": self.rate_rad_s, "accel_rad_s2": self.accel_rad_s2,
                "tilt_rad": self.tilt_rad, "stroke_m": self.stroke_m, "leg_speed_m_s": self.leg_speed_m_s,
                "linear_accel_m_s2": self.linear_accel_m_s2}


@dataclass(frozen=True)
class Metrics:
    """Cue error against the reference, in g, raw and after the 1 Hz low-pass."""

    rms_error_g: float
    max_abs_error_g: float
    rms_error_g_lowpass: float
    max_abs_error_g_lowpass: float
    violations: Violations = field(default_factory=Violations)
    rms_error_g_long: float = 0.0          # longitudinal channel (module doc of :func:`metrics`)
    max_abs_error_g_long: float = 0.0
    rms_error_g_lat: float | None = None   # the lateral channel's RMS when it differs from rms_error_g

    @property
    def rms_error_g_total(self) -> float:
        """sqrt(lat^2 + long^2) of the two channels' RMS errors [g]."""
        lat = self.rms_error_g if self.rms_error_g_lat is None else self.rms_error_g_lat
        return float(np.hypot(lat, self.rms_error_g_long))

    def as_dict(self) -> dict:
        return {"rms_error_g": self.rms_error_g, "max_abs_error_g": self.max_abs_error_g,
                "rms_error_g_lowpass": self.rms_error_g_lowpass,
                "max_abs_error_g_lowpass": self.max_abs_error_g_lowpass,
                "violations": self.violations.as_dict()}


def error_metrics(a_ref: ArrayLike, a_out: ArrayLike, dt: float, cutoff_hz: float = 1.0) -> tuple[float, float, float, float]:
    """(rms, max) of a_out - a_ref in g, raw and with a_out low-passed (thesis Table II.2 form).

    As in the thesis, only the rendered/measured signal is low-passed (2nd-order
    Butterworth, zero phase); the reference is used as given.
    """
    a_ref = np.asarray(a_ref, float)
    a_out = np.asarray(a_out, float)
    if a_ref.shape != a_out.shape:
        raise ProblemError(f"reference has {a_ref.size} samples but output has {a_out.size}")
    e = (a_out - a_ref) / G
    e_lp = (lowpass(a_out, dt, cutoff_hz) - a_ref) / G
    return (float(np.sqrt(np.mean(e ** 2))), float(np.max(np.abs(e))),
            float(np.sqrt(np.mean(e_lp ** 2))), float(np.max(np.abs(e_lp))))


def violations(traj: TiltTrajectory, limits: Limits, geometry: PlatformGeometry | None = None) -> Violations:
    """Worst excess over each cap of ``limits`` (a :class:`tiltmpc.problem.Limits`), and of the
    legs over the stroke of ``geometry`` (when given)."""
    def excess(x, cap):
        return float(max(np.max(np.abs(x)) - cap, 0.0)) if len(x) else 0.0

    pose = isinstance(traj, PoseTrajectory)
    stroke, stroke_len, speed, speed_cap, lin, lin_cap = 0.0, 1.0, 0.0, 1.0, 0.0, 1.0
    if geometry is not None:
        lengths = traj.leg_lengths(geometry) if pose else geometry.leg_lengths_tilt(traj.theta, traj.axis)
        stroke = float(max(np.max(lengths - geometry.leg_max), np.max(geometry.leg_min - lengths), 0.0))
        stroke_len = geometry.leg_max - geometry.leg_min
        if pose and len(lengths) > 1:
            speed, speed_cap = excess(np.diff(lengths, axis=0) / traj.dt, geometry.max_leg_speed), geometry.max_leg_speed
            lin = excess(np.concatenate([traj.surge_accel, traj.sway_accel]), geometry.max_linear_accel)
            lin_cap = geometry.max_linear_accel
    if pose and getattr(limits, "max_translation", None):
        # the translation cap counts with the stroke (both are the plate's reach)
        over = excess(np.concatenate([traj.surge, traj.sway]), limits.max_translation)
        if over / limits.max_translation > stroke / stroke_len:
            stroke, stroke_len = over, limits.max_translation
    # a pose fit's caps hold on each tilt axis
    omega, alpha, theta = ((np.concatenate([traj.roll_rate, traj.pitch_rate]),
                            np.concatenate([traj.roll_accel, traj.pitch_accel]),
                            np.concatenate([traj.roll, traj.pitch])) if pose else (traj.omega, traj.alpha, traj.theta))
    rate, accel, tilt = (excess(omega, limits.max_rate), excess(alpha, limits.max_accel),
                         excess(theta, limits.max_tilt))
    return Violations(rate_rad_s=rate, accel_rad_s2=accel, tilt_rad=tilt, stroke_m=stroke,
                      relative=(rate / limits.max_rate, accel / limits.max_accel, tilt / limits.max_tilt,
                                stroke / stroke_len, speed / speed_cap, lin / lin_cap),
                      leg_speed_m_s=speed, linear_accel_m_s2=lin)


def metrics(traj: TiltTrajectory, a_ref: ArrayLike, limits: Limits | None = None, geometry: PlatformGeometry | None = None, cutoff_hz: float = 1.0,
            a_ref_long=None) -> Metrics:
    """All metrics of a trajectory against its reference (``a_ref`` along the trajectory's cue,
    ``a_ref_long`` the longitudinal one, None = 0).

    Channels: a pose trajectory's lateral cue is f_y, its longitudinal f_x; a one-axis roll tilt
    renders no longitudinal cue; on a pitch problem (a one-axis pitch tilt, or a pose of pitch and
    surge) ``a_ref`` *is* the longitudinal channel, so the longitudinal error is the main one and
    the lateral error 0."""
    rms, mx, rms_lp, mx_lp = error_metrics(a_ref, traj.a_cue, traj.dt, cutoff_hz)
    v = violations(traj, limits, geometry) if limits is not None else Violations()
    lat = None
    if traj.axis == "roll":
        cue_long = traj.a_cue_long if isinstance(traj, PoseTrajectory) else np.zeros_like(traj.t)
        ref_long = np.zeros_like(cue_long) if a_ref_long is None else np.asarray(a_ref_long, float)
        e = (cue_long - ref_long) / G
        rl, ml = float(np.sqrt(np.mean(e ** 2))), float(np.max(np.abs(e)))
    else:
        rl, ml, lat = rms, mx, 0.0
    return Metrics(rms, mx, rms_lp, mx_lp, v, rl, ml, lat)
