"""The frozen result every method returns, and :func:`finish`, the common tail that scores it.

A method fits a :class:`~tiltmpc.model.cue.TiltTrajectory` on the signal's grid; ``finish``
adds the cue metrics, the limit check (one rule: :data:`tiltmpc.metrics.cue_error.VIOLATION_TOL`),
the perception metrics and the final state, and sets the :class:`Status`.  What only one method
knows (the NLP's free-form target, the MPC's step times, ...) is a declared ``details`` object
whose :meth:`~Details.summary` gives its summary.json keys.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import StrEnum
import numpy as np

from tiltmpc.methods.targets import reach_warnings
from tiltmpc.metrics.cue_error import Metrics, metrics
from tiltmpc.metrics.vestibular import Perception, perception_metrics
from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.model.pose import PoseTrajectory
from tiltmpc.model.trapezoid import RateProfile, Segment
from tiltmpc.problem import Problem
from tiltmpc.units import G


class Status(StrEnum):
    """What a result is fit for (a ``StrEnum``: it compares and serialises as its text)."""

    OPTIMAL = "optimal"                  # the method converged and every limit holds
    SUBOPTIMAL = "suboptimal"            # usable, but the method stopped short (iterations, fallbacks, target)
    OUT_OF_REACH = "out_of_reach"        # the signal asks for more than any tilt within the caps renders
    VIOLATES_LIMITS = "violates_limits"  # some limit is exceeded: never to be sent to a platform
    FAILED = "failed"                    # the method found no trajectory

    @property
    def usable(self) -> bool:
        """A trajectory that may be sent to a platform."""
        return self in (Status.OPTIMAL, Status.SUBOPTIMAL, Status.OUT_OF_REACH)


class Details:
    """Base of the method-specific part of a result; ``summary()`` gives its summary.json keys."""

    def summary(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class BaselineDetails(Details):
    n_segments: int


@dataclass(frozen=True)
class NlpDetails(Details):
    """The chained-trapezoid NLP: its size and how close it came to the free-form bound."""

    n_segments: int
    levels: int                      # rate levels of the chosen profile
    levels_tried: tuple[int, ...]
    start: str                       # which candidate started the polish
    free_form_rms_error_g: float     # [g] the coarse free form that sets the target
    free_form_rate_hz: float
    ratio_to_free_form: float
    target_ratio: float
    target_met: bool
    free_form_time_s: float
    baseline_rms_error_g: float | None  # [g]; None where the chain met its target (no baseline run)

    def summary(self) -> dict:
        return {**asdict(self), "levels_tried": list(self.levels_tried)}


@dataclass(frozen=True)
class FreeformDetails(Details):
    ipopt_status: str                # Ipopt's return status text ("" where Ipopt did not run)
    solver: str = "ipopt"            # "banded-ipm" (tilt free form) or "ipopt"; why the fallback ran


@dataclass(frozen=True)
class MpcDetails(Details):
    """The receding-horizon run's step statistics (times in ms) and configuration."""

    step_ms_median: float
    step_ms_p99: float
    step_ms_max: float
    steps: int
    iterations_median: float
    rate_hz: float
    horizon_s: float
    preview_s: float                 # [s]; inf is full preview ("full" in the summary)
    max_jerk_rad_s3: float
    fallback_steps: int

    def summary(self) -> dict:
        d = {f"mpc_{k}": v for k, v in asdict(self).items()}
        d["mpc_preview_s"] = self.preview_s if math.isfinite(self.preview_s) else "full"
        return d


@dataclass(frozen=True)
class ClassicDetails(Details):
    omega_n_rad_s: float             # the natural frequency the sweep chose (the roll's on two channels)
    zeta: float
    sweep_rms_g: tuple[float, ...]   # [g] RMS of every natural frequency of the sweep
    # two channels: the pitch channel's own sweep, and the common scale of both tilt intervals
    pitch_omega_n_rad_s: float | None = None
    pitch_sweep_rms_g: tuple[float, ...] = ()
    tilt_box_scale: float = 1.0

    def summary(self) -> dict:
        d = {"classic_omega_n_rad_s": self.omega_n_rad_s, "classic_zeta": self.zeta,
             "classic_sweep_rms_g": list(self.sweep_rms_g)}
        if self.pitch_omega_n_rad_s is not None:
            d.update(classic_pitch_omega_n_rad_s=self.pitch_omega_n_rad_s,
                     classic_pitch_sweep_rms_g=list(self.pitch_sweep_rms_g), classic_tilt_box_scale=self.tilt_box_scale)
        return d


REST_TOLERANCE = {"tilt_rad": math.radians(0.1), "rate_rad_s": math.radians(0.1), "accel_rad_s2": math.radians(1.0)}


@dataclass(frozen=True)
class FinalState:
    """Tilt [rad], rate [rad/s] and angular acceleration [rad/s^2] at the last sample.

    ``at_rest``: still, |rate| <= 0.1 deg/s and |accel| <= 1 deg/s^2 (well under the 3 deg/s
    rate threshold: a platform there can stop without a perceptible jolt).  ``at_home``: at
    rest and level too (|tilt| <= 0.1 deg).  A fit of a signal that ends in a sustained
    acceleration ends at rest but tilted, which is right; one that ends moving is cut short."""

    t_s: float
    tilt_rad: float
    rate_rad_s: float
    accel_rad_s2: float

    @property
    def at_rest(self) -> bool:
        return abs(self.rate_rad_s) <= REST_TOLERANCE["rate_rad_s"] and \
            abs(self.accel_rad_s2) <= REST_TOLERANCE["accel_rad_s2"]

    @property
    def at_home(self) -> bool:
        return self.at_rest and abs(self.tilt_rad) <= REST_TOLERANCE["tilt_rad"]

    def as_dict(self) -> dict:
        return {**asdict(self), "at_rest": self.at_rest, "at_home": self.at_home,
                "rest_tolerance": dict(REST_TOLERANCE)}


@dataclass(frozen=True)
class FitResult:
    method: str
    status: Status
    trajectory: TiltTrajectory | PoseTrajectory   # on the signal's grid (a pose for two-axis/translation fits)
    a_ref: np.ndarray                 # [m/s^2] the reference it was fitted to
    metrics: Metrics
    segments: tuple[Segment, ...] | None = None   # trapezoid methods
    profile: RateProfile | None = None
    solve_time_s: float = 0.0
    build_time_s: float = 0.0
    iterations: int = 0
    warnings: tuple[str, ...] = ()
    perception: Perception | None = None
    final_state: FinalState | None = None
    details: Details | None = None

    @property
    def ok(self) -> bool:
        return Status(self.status).usable

    def summary_keys(self) -> dict:
        """The summary.json keys of the perception, final state and details."""
        d = {}
        if self.perception is not None:
            d.update(self.perception.as_dict())
        if self.final_state is not None:
            d["final_state"] = self.final_state.as_dict()
        if self.details is not None:
            d.update(self.details.summary())
        return d


def final_state(traj: TiltTrajectory) -> FinalState:
    """The :class:`FinalState` of a trajectory (its last sample)."""
    th, om, al = (float(x[-1]) for x in (traj.theta, traj.omega, traj.alpha))
    return FinalState(t_s=float(traj.t[-1]), tilt_rad=th, rate_rad_s=om, accel_rad_s2=al)


def end_warning(problem: Problem, fs: FinalState) -> str | None:
    """A tilt held to render a reference that ends at a sustained acceleration is expected (or a
    level end where ``end_at_home`` asks for it); a platform still moving, or tilted when the
    reference has ended, is worth a word."""
    held = math.asin(min(max(float(problem.signal.a[-1]) / G, -1.0), 1.0))
    if fs.at_rest and abs(fs.tilt_rad - held) <= math.radians(0.5):
        return None
    if problem.settings.end_at_home and fs.at_rest and abs(fs.tilt_rad) <= math.radians(0.5):
        return None              # level and at rest is what end_at_home asked for, not a surprise
    where = ("away from rest" if not fs.at_rest else
             f"at rest but not at the tilt that holds the reference's last value ({math.degrees(held):.2f} deg)")
    return (f"the trajectory ends {where} at t = {fs.t_s:.3g} s: tilt "
            f"{math.degrees(fs.tilt_rad):.2f} deg, rate {math.degrees(fs.rate_rad_s):.2f} deg/s, "
            f"accel {math.degrees(fs.accel_rad_s2):.3g} deg/s^2")


def finish(problem: Problem, method: str, status: Status | str, traj: TiltTrajectory, *, segments=None,
           profile=None, solve_time_s=0.0, build_time_s=0.0, iterations=0, warnings=(),
           details: Details | None = None) -> FitResult:
    """Common tail of every method: metrics, reach warning, status (the signal's load warnings first)."""
    status = Status(status)
    warns = list(problem.signal.warnings) + list(warnings)
    if problem.pose_problem and not isinstance(traj, PoseTrajectory):
        one = "lateral channel by roll" if problem.axis == "roll" else "longitudinal channel by pitch"
        warns.append(f"method {method} renders the {one} alone: the other tilt axis and translation "
                     f"(motion = {problem.settings.motion!r}, longitudinal channel "
                     f"{'given' if problem.two_channel else 'absent'}) are fitted by the free form and the MPC only")
    reach = reach_warnings(problem)
    warns += reach
    if reach and status == Status.OPTIMAL:
        status = Status.OUT_OF_REACH
    m = metrics(traj, problem.signal.a, problem.limits, problem.platform, a_ref_long=problem.signal.a_long)
    if m.violations.any() and status != Status.FAILED:
        status = Status.VIOLATES_LIMITS
        warns.append("the trajectory exceeds its limits (worst excess: " + ", ".join(
            f"{k} {x:.3g}" for k, x in m.violations.exceeded().items()) + "); it must not be sent to a platform")
    fs = final_state(traj)
    w = end_warning(problem, fs)
    if w:
        warns.append(w)
    return FitResult(method=method, status=status, trajectory=traj, a_ref=problem.signal.a, metrics=m,
                     segments=tuple(segments) if segments is not None else None, profile=profile,
                     solve_time_s=solve_time_s, build_time_s=build_time_s, iterations=iterations,
                     warnings=tuple(warns), perception=perception_metrics(
                         traj, problem.signal.a,
                         a_ref_long=problem.signal.a if problem.axis == "pitch" and problem.pose_problem
                         else problem.signal.a_long),
                     final_state=fs, details=details)
