"""The tilt-coordination cue model and its error metrics.

Cue at the head (thesis Eq. 4)::

    a_cue(t) = g * sin(theta(t)) + r * theta''(t)        [m/s^2]

with ``r`` the head height above the platform centre (0.7 m in the thesis).
Eq. 4 is used exactly as the thesis writes it; note that a rigid-body
derivation with the rotation centre *below* the head gives ``- r * theta''``
for the specific force along the seat's axis (the onset "false cue" of tilt
coordination).  ``r`` is configurable and signed, so ``r = -0.7`` selects
that convention.  All quantities are SI; g only appears in reports.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ProblemError
from .units import G  # standard gravity [m/s^2]; re-exported (tiltmpc.cue.G)


def cue(theta, alpha, r: float = 0.7):
    """Specific force the tilt renders at the head [m/s^2]: g sin(theta) + r alpha."""
    return G * np.sin(theta) + r * np.asarray(alpha)


@dataclass(frozen=True)
class TiltTrajectory:
    """A tilt history on a uniform grid, SI units.

    ``alpha`` is the mean angular acceleration over each sample's cell
    [t - dt/2, t + dt/2] (for piecewise-linear rates this is exact and stays
    finite and bounded across rate corners).  ``axis`` is ``"roll"`` (lateral
    cue) or ``"pitch"`` (longitudinal cue).
    """

    t: np.ndarray        # [s]
    theta: np.ndarray    # [rad]
    omega: np.ndarray    # [rad/s]
    alpha: np.ndarray    # [rad/s^2]
    r: float = 0.7       # head lever of the cue model [m]
    axis: str = "roll"

    @property
    def a_cue(self) -> np.ndarray:
        return cue(self.theta, self.alpha, self.r)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.0


@dataclass(frozen=True)
class Violations:
    """Worst excess of each limit (0 when respected), SI units."""

    rate_rad_s: float = 0.0
    accel_rad_s2: float = 0.0
    tilt_rad: float = 0.0
    stroke_m: float = 0.0

    def any(self, tol: float = 1e-9) -> bool:
        return max(self.rate_rad_s, self.accel_rad_s2, self.tilt_rad, self.stroke_m) > tol

    def as_dict(self) -> dict:
        return {"rate_rad_s": self.rate_rad_s, "accel_rad_s2": self.accel_rad_s2,
                "tilt_rad": self.tilt_rad, "stroke_m": self.stroke_m}


@dataclass(frozen=True)
class Metrics:
    """Cue error against the reference, in g, raw and after the 1 Hz low-pass."""

    rms_error_g: float
    max_abs_error_g: float
    rms_error_g_lowpass: float
    max_abs_error_g_lowpass: float
    violations: Violations = field(default_factory=Violations)

    def as_dict(self) -> dict:
        return {"rms_error_g": self.rms_error_g, "max_abs_error_g": self.max_abs_error_g,
                "rms_error_g_lowpass": self.rms_error_g_lowpass,
                "max_abs_error_g_lowpass": self.max_abs_error_g_lowpass,
                "violations": self.violations.as_dict()}


def error_metrics(a_ref, a_out, dt: float, cutoff_hz: float = 1.0) -> tuple[float, float, float, float]:
    """(rms, max) of a_out - a_ref in g, raw and with a_out low-passed (thesis Table II.2 form).

    As in the thesis, only the rendered/measured signal is low-passed (2nd-order
    Butterworth, zero phase); the reference is used as given.
    """
    from .signals import lowpass

    a_ref = np.asarray(a_ref, float)
    a_out = np.asarray(a_out, float)
    if a_ref.shape != a_out.shape:
        raise ProblemError(f"reference has {a_ref.size} samples but output has {a_out.size}")
    e = (a_out - a_ref) / G
    e_lp = (lowpass(a_out, dt, cutoff_hz) - a_ref) / G
    return (float(np.sqrt(np.mean(e ** 2))), float(np.max(np.abs(e))),
            float(np.sqrt(np.mean(e_lp ** 2))), float(np.max(np.abs(e_lp))))


def violations(traj: TiltTrajectory, limits, geometry=None) -> Violations:
    """Worst excess over each cap of ``limits`` (a :class:`tiltmpc.problem.Limits`)."""
    def excess(x, cap):
        return float(max(np.max(np.abs(x)) - cap, 0.0)) if len(x) else 0.0

    stroke = 0.0
    if geometry is not None:
        lengths = geometry.leg_lengths_tilt(traj.theta, traj.axis)
        stroke = float(max(np.max(lengths - geometry.leg_max), np.max(geometry.leg_min - lengths), 0.0))
    return Violations(rate_rad_s=excess(traj.omega, limits.max_rate),
                      accel_rad_s2=excess(traj.alpha, limits.max_accel),
                      tilt_rad=excess(traj.theta, limits.max_tilt),
                      stroke_m=stroke)


def metrics(traj: TiltTrajectory, a_ref, limits=None, geometry=None, cutoff_hz: float = 1.0) -> Metrics:
    """All metrics of a trajectory against its reference."""
    rms, mx, rms_lp, mx_lp = error_metrics(a_ref, traj.a_cue, traj.dt, cutoff_hz)
    v = violations(traj, limits, geometry) if limits is not None else Violations()
    return Metrics(rms, mx, rms_lp, mx_lp, v)
