"""Vestibular perception models and perceived-motion metrics of a tilt cue.

Published linear models (Telban & Cardullo; Young & Meiry; as found in public motion-cueing code)::

    otolith, Telban & Cardullo:  H_oto(s)   = 0.4 (10 s + 1) / ((5 s + 1)(0.016 s + 1))
    otolith, Young & Meiry:      H_oto(s)   = 0.4 (13.2 s + 1) / ((5.33 s + 1)(0.66 s + 1))
    canal, Telban & Cardullo:    H_canal(s) = 458.4 s^2 / ((5.73 s + 1)(80 s + 1))

Inputs and outputs: the otolith maps the specific force along the interaural
(roll tilt) or naso-occipital (pitch tilt) axis [m/s^2] to a perceived specific
force; the canal maps the rotation rate [rad/s] to a perceived rate (its gain
458.4 / (5.73 * 80) = 1 at high frequency, 0 at DC).

Discretisation is exact for the piecewise-linear interpolation of the samples
(first-order hold, ``scipy.signal.cont2discrete(method="foh")``; ``"zoh"`` is
exact for samples held constant).  Filters start at steady state for the first
sample (the subject has been feeling that value for long).

Metric conventions (decided here, stated in every report that uses them):

* The otolith models are used normalised to unit static gain, so that the
  perceived error reads in g of sustained specific force (the published 0.4 is
  a firing-rate gain common to cue and reference and would only rescale it).
* The perceived reference is the otolith response to the car's acceleration;
  the car itself is taken not to rotate (the problems carry only the
  translational acceleration), so its perceived rotation is 0 and every
  perceived rotation of the platform is a false cue.
* ``time_above_rotation_threshold_s``: time the tilt rate |omega| itself exceeds
  the 3 deg/s tilt-coordination threshold (Groen & Bles 2004, used by the thesis);
  ``time_above_canal_threshold_s``: time the canal model's perceived rate exceeds
  the same 3 deg/s, which the thesis calls the semicircular canals' detection
  threshold.  The canal output decays during a sustained rate (time constant
  5.73 s) and is below |omega| at every frequency, so it is the less strict one.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import signal as sps

from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.cue import TiltTrajectory

ROTATION_THRESHOLD = math.radians(3.0)   # [rad/s] Groen & Bles (2004), thesis sec. I.3


@dataclass(frozen=True)
class TransferFunction:
    """A continuous SISO transfer function num(s) / den(s) (coefficients, highest power first)."""

    name: str
    num: tuple[float, ...]
    den: tuple[float, ...]
    source: str = ""

    @property
    def static_gain(self) -> float:
        return float(self.num[-1] / self.den[-1])

    def normalized(self) -> "TransferFunction":
        """The same dynamics with unit static gain (for models with a non-zero DC gain)."""
        k = self.static_gain
        if k == 0:
            raise ProblemError(f"vestibular model {self.name!r} has zero static gain; cannot normalise it")
        return TransferFunction(self.name + " (unit static gain)", tuple(c / k for c in self.num), self.den,
                                self.source)

    def frequency_response(self, w) -> np.ndarray:
        """Complex H(j w) at angular frequencies ``w`` [rad/s]."""
        s = 1j * np.asarray(w, float)
        return np.polyval(self.num, s) / np.polyval(self.den, s)


OTOLITH_TELBAN = TransferFunction("otolith Telban-Cardullo", (0.4 * 10.0, 0.4),
                                  tuple(np.polymul([5.0, 1.0], [0.016, 1.0])),
                                  "Telban & Cardullo (2005), NASA CR-2005-213747")
OTOLITH_YOUNG_MEIRY = TransferFunction("otolith Young-Meiry", (0.4 * 13.2, 0.4),
                                       tuple(np.polymul([5.33, 1.0], [0.66, 1.0])),
                                       "Young & Meiry (1968)")
CANAL_TELBAN = TransferFunction("canal Telban-Cardullo", (458.4, 0.0, 0.0),
                                tuple(np.polymul([5.73, 1.0], [80.0, 1.0])),
                                "Telban & Cardullo (2005), NASA CR-2005-213747")
OTOLITHS = {"telban": OTOLITH_TELBAN, "young_meiry": OTOLITH_YOUNG_MEIRY}


def discretize(tf: TransferFunction, dt: float, method: str = "foh") -> tuple[np.ndarray, np.ndarray]:
    """Exact discrete (b, a) of ``tf`` at sample time ``dt`` [s] ("foh" or "zoh" input hold)."""
    if method not in ("foh", "zoh"):
        raise ProblemError(f"discretisation method {method!r} is not one of ('foh', 'zoh')")
    if not (math.isfinite(dt) and dt > 0):
        raise ProblemError(f"sample time dt = {dt!r} s must be > 0 s")
    b, a, _ = sps.cont2discrete((np.asarray(tf.num, float), np.asarray(tf.den, float)), dt, method=method)
    b = np.atleast_1d(np.squeeze(b))
    return b / a[0], a / a[0]


def response(tf: TransferFunction, x, dt: float, method: str = "foh", steady_start: bool = True) -> np.ndarray:
    """Output of ``tf`` to the sampled input ``x`` (uniform ``dt``), exact for the chosen hold."""
    x = np.asarray(x, float)
    if x.ndim != 1 or x.size == 0 or not np.all(np.isfinite(x)):
        raise ProblemError(f"vestibular model input must be a non-empty finite 1-D signal; got shape {x.shape}")
    b, a = discretize(tf, dt, method)
    if steady_start:
        zi = sps.lfilter_zi(b, a) * x[0]
        return sps.lfilter(b, a, x, zi=zi)[0]
    return sps.lfilter(b, a, x)


def perceived_specific_force(a: ArrayLike, dt: float, otolith: str = "telban", method: str = "foh") -> np.ndarray:
    """Perceived specific force [m/s^2] of ``a`` [m/s^2] (otolith at unit static gain)."""
    if otolith not in OTOLITHS:
        raise ProblemError(f"otolith model {otolith!r} is not one of {sorted(OTOLITHS)}")
    return response(OTOLITHS[otolith].normalized(), a, dt, method)


def perceived_rotation_rate(omega: ArrayLike, dt: float, method: str = "foh") -> np.ndarray:
    """Perceived rotation rate [rad/s] of the rate ``omega`` [rad/s] (Telban-Cardullo canal)."""
    return response(CANAL_TELBAN, omega, dt, method)


def time_above(x, threshold: float, dt: float) -> float:
    """Total time |x| exceeds ``threshold`` [s] (samples above times dt)."""
    return float(np.count_nonzero(np.abs(np.asarray(x, float)) > threshold) * dt)


@dataclass(frozen=True)
class Perception:
    """Perceived-motion metrics of a trajectory against its reference (units in the names):
    the otolith-filtered cue error [g], the time the tilt rate and the canal output spend above
    the rotation threshold [s], the largest perceived rotation and the threshold [deg/s]."""

    perceived_rms_error_g: float
    perceived_max_abs_error_g: float
    time_above_rotation_threshold_s: float
    time_above_canal_threshold_s: float
    max_perceived_rotation_deg_s: float
    rotation_threshold_deg_s: float
    otolith_model: str
    longitudinal: dict | None = None    # the same figures of the longitudinal channel and the pitch (pose fits)

    def as_dict(self) -> dict:
        """The summary.json keys (the field names; the longitudinal ones with ``_long`` / ``_pitch``)."""
        d = asdict(self)
        d.update(d.pop("longitudinal") or {})
        return d


def perception_metrics(traj: TiltTrajectory, a_ref: ArrayLike, otolith: str = "telban",
                       rotation_threshold: float = ROTATION_THRESHOLD, a_ref_long=None) -> Perception:
    """Perceived-motion metrics of a :class:`TiltTrajectory` against the reference ``a_ref`` [m/s^2]:
    otolith(cue) - otolith(a_ref) in g, |omega| and the canal output against the threshold.

    A pose trajectory (:class:`tiltmpc.model.pose.PoseTrajectory`) or a longitudinal reference
    ``a_ref_long`` adds the longitudinal channel: ``perceived_rms_error_g_long``,
    ``perceived_max_abs_error_g_long`` (f_x against ``a_ref_long``, 0 where absent) and the pitch
    rate's ``time_above_rotation_threshold_s_pitch``, ``time_above_canal_threshold_s_pitch``."""
    a_ref = np.asarray(a_ref, float)
    cue = np.asarray(traj.a_cue, float)
    if cue.shape != a_ref.shape:
        raise ProblemError(f"reference has {a_ref.size} samples but the trajectory has {cue.size}")
    if not (math.isfinite(rotation_threshold) and rotation_threshold > 0):
        raise ProblemError(f"rotation threshold {rotation_threshold!r} rad/s must be > 0 rad/s")
    dt = traj.dt
    err = (perceived_specific_force(cue, dt, otolith) - perceived_specific_force(a_ref, dt, otolith)) / G
    w_perc = perceived_rotation_rate(traj.omega, dt)
    long = None
    if hasattr(traj, "a_cue_long") or a_ref_long is not None:
        cue_l = np.asarray(traj.a_cue_long, float) if hasattr(traj, "a_cue_long") else np.zeros_like(cue)
        ref_l = np.zeros_like(cue) if a_ref_long is None else np.asarray(a_ref_long, float)
        err_l = (perceived_specific_force(cue_l, dt, otolith) - perceived_specific_force(ref_l, dt, otolith)) / G
        w_p = np.asarray(getattr(traj, "pitch_rate", np.zeros_like(cue)), float)
        long = {"perceived_rms_error_g_long": float(np.sqrt(np.mean(err_l ** 2))),
                "perceived_max_abs_error_g_long": float(np.max(np.abs(err_l))),
                "time_above_rotation_threshold_s_pitch": time_above(w_p, rotation_threshold, dt),
                "time_above_canal_threshold_s_pitch": time_above(perceived_rotation_rate(w_p, dt),
                                                                 rotation_threshold, dt)}
    return Perception(perceived_rms_error_g=float(np.sqrt(np.mean(err ** 2))),
                      perceived_max_abs_error_g=float(np.max(np.abs(err))),
                      time_above_rotation_threshold_s=time_above(traj.omega, rotation_threshold, dt),
                      time_above_canal_threshold_s=time_above(w_perc, rotation_threshold, dt),
                      max_perceived_rotation_deg_s=float(np.degrees(np.max(np.abs(w_perc)))),
                      rotation_threshold_deg_s=float(np.degrees(rotation_threshold)),
                      otolith_model=otolith, longitudinal=long)
