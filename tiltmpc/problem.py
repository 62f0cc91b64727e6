"""Problems: a signal, the limits, the platform and the settings of one fit (the value objects).

Read from TOML by :mod:`tiltmpc.problem_file`, which converts every unit to SI: the objects here
hold SI only (rad, rad/s, rad/s^2, m, s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tiltmpc.errors import ProblemError
from tiltmpc.model.geometry import AXES, PlatformGeometry
from tiltmpc.model.platform_file import load_platform
from tiltmpc.model.pose import CUE_MODELS, MOTIONS, check_choice
from tiltmpc.signals.signal import Signal
from tiltmpc.model.trapezoid import Segment
from tiltmpc.units import MAX_CAR_ACCEL, G

METHODS = ("baseline", "nlp", "freeform", "mpc", "classic")


# the MPC's controller rate: below 10 Hz a 20 Hz-class platform is under-driven, above 500 Hz a
# step has under 2 ms (the MPC itself checks the same range)
MPC_RATE_RANGE_HZ = (10.0, 500.0)   # [Hz]

# the free form's iteration caps by default: the banded interior point of the tilt free form
# converges in 5-16 iterations, the pose free form's Ipopt in up to ~200 on the bundled problems
FREE_FORM_MAX_ITER = {"tilt": 150, "pose": 300}

# the largest objective weight accepted: the cue errors' weights are relative (default 1), and past
# this a weight swamps the other terms and the solvers' scaling (1e200 stalled Ipopt for minutes)
MAX_WEIGHT = 1e6

@dataclass(frozen=True)
class Limits:
    """Caps of the tilt motion, SI."""

    max_rate: float = math.radians(3.0)       # [rad/s]
    max_accel: float = math.radians(100.0)    # [rad/s^2]
    max_tilt: float = math.radians(20.0)      # [rad]
    max_jerk: float | None = None             # [rad/s^3]; None = uncapped
    max_linear_jerk: float | None = None      # [m/s^3] surge/sway jerk of pose fits; None = uncapped
    max_translation: float | None = None      # [m] |surge|, |sway| of pose fits; None = the legs' reach only

    def __post_init__(self):
        for key in ("max_rate", "max_accel", "max_tilt", "max_jerk", "max_linear_jerk", "max_translation"):
            v = getattr(self, key)
            if v is None and key in ("max_jerk", "max_linear_jerk", "max_translation"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ProblemError(f"limit {key} = {v!r} must be a positive finite number (SI units)")
        if self.max_tilt >= math.pi / 2:
            raise ProblemError(f"limit max_tilt = {math.degrees(self.max_tilt):.4g} deg must be < 90 deg")

    @staticmethod
    def default_max_accel(platform: PlatformGeometry) -> float:
        """The angular-acceleration cap [rad/s^2] where a problem gives none: the default's, or the
        platform's spec where that is lower (a larger one is refused by :class:`Problem`)."""
        return min(Limits.max_accel, platform.max_angular_accel)

    def as_dict(self) -> dict:
        d = {"max_rate_rad_s": self.max_rate, "max_accel_rad_s2": self.max_accel,
             "max_tilt_rad": self.max_tilt, "max_jerk_rad_s3": self.max_jerk}
        if self.max_linear_jerk is not None:
            d["max_linear_jerk_m_s3"] = self.max_linear_jerk
        if self.max_translation is not None:
            d["max_translation_m"] = self.max_translation
        return d


@dataclass(frozen=True)
class Settings:
    """How to fit (not what): cue lever, segmentation, weights, solver options."""

    head_height: float | None = None      # [m] head above the plate centre (physical, >= 0); None = the platform's
    cue_model: str = "eq4"                # "eq4" (thesis: g sin + h theta'') or "rigid-body" (tiltmpc.model.pose)
    motion: str = "tilt"                  # "tilt" or "tilt+translation" (sway/surge too)
    lateral_weight: float = 1.0           # objective weight of the lateral error [-]
    longitudinal_weight: float = 1.0      # objective weight of the longitudinal error [-]
    end_at_home: bool = False             # the free form ends level, centred and at rest
    leg_accel_jerk_caps: bool = True      # pose free form: legs also within the platform's leg accel/jerk caps
    segments: int | None = None           # number of trapezoid segments; None = automatic
    final_tilt_weight: float = 0.0        # weight on (theta_end - asin(a_end / g))^2 [1/rad^2]
    jerk_weight: float = 1e-6             # free-form regularisation of the jerk [s^6 m^2/s^4]
    quad_nodes: int = 16                  # Gauss-Legendre nodes per NLP phase
    max_iter: int | None = None           # free form iterations per start (interior point, Ipopt); None:
                                          # FREE_FORM_MAX_ITER (the pose free form's Ipopt needs more)
    nlp_target_ratio: float = 1.2         # NLP: fewest segments with RMS <= this x the free form's
    mpc_horizon_s: float = 2.0            # MPC horizon [s]
    mpc_rate_hz: float = 20.0             # MPC sample rate [Hz]
    mpc_preview: str = "full"             # "full", "none" or a preview time in seconds
    mpc_predictor: str = "trend"          # past the preview: "hold", "decay", "trend", "ar" (tiltmpc.methods.predict)
    mpc_predictor_tau_s: float | None = None   # [s] T of the decay / trend predictors; None: theirs (2 / 8 s)
    mpc_forecast_discount_s: float | None = None   # [s] predicted cue errors weigh less (MpcConfig.cue_weights);
                                          # None: 1 s with translation, off (0) with tilt alone
    controller_rate_hz: float = 20.0      # setpoint rate [Hz]

    def free_form_max_iter(self, pose: bool) -> int:
        """The free form's iteration cap: ``max_iter`` where given, else the solver's default."""
        return self.max_iter if self.max_iter is not None else FREE_FORM_MAX_ITER["pose" if pose else "tilt"]

    def __post_init__(self):
        for key in ("segments", "quad_nodes", "max_iter"):       # whole numbers (numpy's too), never a bool
            v = getattr(self, key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))):
                raise ProblemError(f"settings.{key} = {v!r} must be a whole number")
            if isinstance(v, np.integer):
                object.__setattr__(self, key, int(v))
        for key in ("end_at_home", "leg_accel_jerk_caps"):
            if not isinstance(getattr(self, key), bool):
                raise ProblemError(f"settings.{key} = {getattr(self, key)!r} must be true or false")
        if self.segments is not None and (not isinstance(self.segments, int) or self.segments < 1):
            raise ProblemError(f"settings.segments = {self.segments!r} must be a positive integer or 'auto'")
        for key, value, unit in (("final_tilt_weight", self.final_tilt_weight, "1/rad^2"),
                                 ("jerk_weight", self.jerk_weight, "s^6 m^2/s^4"),
                                 ("lateral_weight", self.lateral_weight, "-"),
                                 ("longitudinal_weight", self.longitudinal_weight, "-")):
            if not 0 <= value <= MAX_WEIGHT:
                raise ProblemError(f"settings.{key} = {value!r} [{unit}] must lie in [0, {MAX_WEIGHT:g}] "
                                   "(a weight beyond that swamps the objective's other terms)")
        if self.head_height is not None and not math.isfinite(self.head_height):
            raise ProblemError(f"settings.head_height_m = {self.head_height!r} must be finite")
        if self.head_height is not None and self.head_height < 0:
            raise ProblemError(
                f"settings.head_height_m = {self.head_height:g} m: the head's height above the plate is "
                "physical (>= 0 m); the negative spelling of the rigid-body cue is no longer read: write "
                f'cue_model = "rigid-body" and head_height_m = {-self.head_height:g}')
        check_choice(self.cue_model, CUE_MODELS, "settings.cue_model")
        check_choice(self.motion, MOTIONS, "settings.motion")
        if not (self.lateral_weight >= 0 and self.longitudinal_weight >= 0
                and self.lateral_weight + self.longitudinal_weight > 0):
            raise ProblemError(f"settings.lateral_weight = {self.lateral_weight!r} and longitudinal_weight = "
                               f"{self.longitudinal_weight!r} must be >= 0, not both 0")
        if self.cue_model == "eq4" and self.motion != "tilt":
            raise ProblemError(f'settings.motion = "{self.motion}" needs cue_model = "rigid-body" (Eq. 4 '
                               "is the thesis' one-axis tilt model)")
        if not 4 <= self.quad_nodes <= 200:
            raise ProblemError(f"settings.quad_nodes = {self.quad_nodes} must lie in [4, 200]")
        lo, hi = MPC_RATE_RANGE_HZ
        if not (math.isfinite(self.mpc_horizon_s) and self.mpc_horizon_s > 0):
            raise ProblemError(f"settings.mpc_horizon_s = {self.mpc_horizon_s} s must be a finite time > 0 s")
        if not lo <= self.mpc_rate_hz <= hi:     # one message per setting (both were named for either)
            raise ProblemError(f"settings.mpc_rate_hz = {self.mpc_rate_hz} Hz must lie in [{lo:g}, {hi:g}] Hz")
        tau = self.mpc_predictor_tau_s
        if tau is not None and not (math.isfinite(tau) and tau > 0):
            raise ProblemError(f"settings.mpc_predictor_tau_s = {tau!r} s must be a positive number of seconds")
        if not (math.isfinite(self.nlp_target_ratio) and self.nlp_target_ratio >= 1):
            raise ProblemError(f"settings.nlp_target_ratio = {self.nlp_target_ratio!r} must be a number >= 1 "
                               "(the NLP's RMS as a multiple of the free form's)")
        d = self.mpc_forecast_discount_s
        if d is not None and not (math.isfinite(d) and d >= 0):
            raise ProblemError(f"settings.mpc_forecast_discount_s = {d!r} s must be a number of seconds >= 0 "
                               "(0: off)")
        if self.max_iter is not None and self.max_iter < 1:
            raise ProblemError(f"settings.max_iter = {self.max_iter} must be >= 1")
        if not 1 <= self.controller_rate_hz <= 200:
            raise ProblemError(f"settings.controller_rate_hz = {self.controller_rate_hz} Hz must lie "
                               "in [1, 200] Hz")


@dataclass(frozen=True)
class Reference:
    """A published result to hold the fit against (e.g. the thesis' own parameters)."""

    source: str = ""
    segments: tuple[Segment, ...] = ()
    t_start: float = 0.0                   # [s] when the first segment starts
    measured: dict = field(default_factory=dict)   # e.g. {"rms_error_g": 0.011}


@dataclass(frozen=True)
class Problem:
    name: str
    signal: Signal
    limits: Limits = field(default_factory=Limits)
    settings: Settings = field(default_factory=Settings)
    platform: PlatformGeometry = field(default_factory=load_platform)   # the thesis platform
    axis: str = "roll"
    method: str = "nlp"
    reference: Reference | None = None
    provenance: str = ""
    description: str = ""
    path: str | None = None

    def __post_init__(self):
        if self.axis not in AXES:
            raise ProblemError(f"axis {self.axis!r} is not one of {AXES}")
        if self.method not in METHODS:
            raise ProblemError(f"method {self.method!r} is not one of {METHODS}")
        if self.signal.t.size < 3:
            raise ProblemError(f"signal {self.signal.name!r} has {self.signal.t.size} samples; need >= 3")
        spec = self.platform.max_angular_accel
        if self.limits.max_accel > spec * (1 + 1e-9):
            raise ProblemError(f"[limits] max_accel = {math.degrees(self.limits.max_accel):.4g} deg/s^2 exceeds the "
                               f"platform {self.platform.name!r}'s max_angular_accel_deg_s2 = "
                               f"{math.degrees(spec):.4g} deg/s^2: lower it (a problem file that gives none takes the platform's)")
        if self.signal.a_long is not None and self.settings.cue_model == "eq4":
            raise ProblemError(f"signal {self.signal.name!r} has a longitudinal channel: two channels need "
                               'cue_model = "rigid-body" (Eq. 4 is the thesis\' one-axis model)')
        if self.signal.a_long is not None and self.axis != "roll":
            raise ProblemError(f"axis = {self.axis!r} with two channels: the lateral channel is the roll's and the "
                               "longitudinal the pitch's; leave axis at \"roll\"")
        if self.signal.a_long is not None and (self.signal.a_long.shape != self.signal.a.shape
                                               or not np.all(np.isfinite(self.signal.a_long))):
            raise ProblemError(f"signal {self.signal.name!r}: the longitudinal channel must be finite and have "
                               f"the lateral's {self.signal.a.size} samples")
        if not np.all(np.isfinite(self.signal.a)):
            raise ProblemError(f"signal {self.signal.name!r} has non-finite samples")
        for what, a in (("", self.signal.a), ("'s longitudinal channel", self.signal.a_long)):
            peak = 0.0 if a is None else float(np.max(np.abs(a)))
            if peak > MAX_CAR_ACCEL:
                raise ProblemError(f"signal {self.signal.name!r}{what} peaks at {peak:.4g} m/s^2 ({peak / G:.3g} g), "
                                   f"above any car's {MAX_CAR_ACCEL / G:g} g: check the unit (g vs m/s2) and the scale")

    @property
    def head_height(self) -> float:
        """Head height above the plate centre [m] (physical, positive above)."""
        return self.settings.head_height if self.settings.head_height is not None else self.platform.head_height

    @property
    def r(self) -> float:
        """Signed lever of the one-axis cue g sin(theta) + r theta'' [m]: h for Eq. 4, -h for the
        rigid-body cue (tiltmpc.model.pose)."""
        return self.head_height if self.settings.cue_model == "eq4" else -self.head_height

    @property
    def two_channel(self) -> bool:
        """The signal has a longitudinal channel."""
        return self.signal.a_long is not None

    @property
    def pose_problem(self) -> bool:
        """Solved over the pose (two axes and/or translation) rather than one tilt."""
        return self.two_channel or self.settings.motion != "tilt"
