"""The tilt-coordination cue model (the metrics of its error: :mod:`tiltmpc.metrics.cue_error`).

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

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.units import G  # standard gravity [m/s^2]


def cue(theta: ArrayLike, alpha: ArrayLike, r: float = 0.7):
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

    def hermite(self):
        """The C1 cubic Hermite interpolant of (theta, omega) between the samples (a scipy
        ``CubicHermiteSpline``: called it gives theta [rad], ``.derivative(1)`` omega [rad/s])."""
        from scipy.interpolate import CubicHermiteSpline
        return CubicHermiteSpline(np.asarray(self.t, float), np.asarray(self.theta, float),
                                  np.asarray(self.omega, float))

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.0
