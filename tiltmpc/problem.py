"""Problems: a signal, the limits, the platform and the settings of one fit.

Loaded from TOML (``tomllib``).  Unknown keys are rejected; keys ending in
``_deg``, ``_deg_s``, ``_deg_s2``, ``_deg_s3`` or ``_g`` are converted to SI here
and nowhere else.

Example::

    name = "exp1_benchmark"
    provenance = "thesis Table II.1"
    [signal]
    kind = "trapezoid_cue"            # or "csv", "roundabout", "drift", ...
    segments = [{T = 6.0, t_acc = 1.5, t_dec = 4.5, omega_max = 0.09}]
    [limits]
    max_rate_deg_s = 6.0
    max_accel_deg_s2 = 100.0
    max_tilt_deg = 20.0
"""
from __future__ import annotations

import difflib
import inspect
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tiltmpc.errors import ProblemError, unknown_keys_message
from tiltmpc.model.geometry import AXES, PlatformGeometry, load_platform, platform_from_dict
from tiltmpc.model.pose import CUE_MODELS, MOTIONS, check_choice
from tiltmpc.signals.csv_signal import load_csv
from tiltmpc.signals.signal import Signal, with_longitudinal
from tiltmpc.signals.thesis_signals import GENERATORS
from tiltmpc.signals.importers import FORMATS, IMPORTERS, detect_format
from tiltmpc.signals.maneuvers import MANEUVERS
from tiltmpc.model.trapezoid import Segment

GENERATORS = {**GENERATORS, **MANEUVERS}   # signals' thesis generators + the maneuver library

METHODS = ("baseline", "nlp", "freeform", "mpc", "classic")


# the MPC's controller rate: below 10 Hz a 20 Hz-class platform is under-driven, above 500 Hz a
# step has under 2 ms (the MPC itself checks the same range)
MPC_RATE_RANGE_HZ = (10.0, 500.0)   # [Hz]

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
    max_iter: int = 150                   # free form iterations per start (interior point, Ipopt)
    nlp_target_ratio: float = 1.2         # NLP: fewest segments with RMS <= this x the free form's
    mpc_horizon_s: float = 2.0            # MPC horizon [s]
    mpc_rate_hz: float = 20.0             # MPC sample rate [Hz]
    mpc_preview: str = "full"             # "full", "none" or a preview time in seconds
    mpc_predictor: str = "trend"          # past the preview: "hold", "decay", "trend", "ar" (tiltmpc.methods.predict)
    mpc_predictor_tau_s: float | None = None   # [s] T of the decay / trend predictors; None: theirs (2 / 8 s)
    mpc_forecast_discount_s: float | None = None   # [s] predicted cue errors weigh less (MpcConfig.cue_weights);
                                          # None: 1 s with translation, off (0) with tilt alone
    controller_rate_hz: float = 20.0      # setpoint rate [Hz]

    def __post_init__(self):
        if self.segments is not None and (not isinstance(self.segments, int) or self.segments < 1):
            raise ProblemError(f"settings.segments = {self.segments!r} must be a positive integer or 'auto'")
        if self.final_tilt_weight < 0 or self.jerk_weight < 0:
            raise ProblemError("settings weights must be >= 0")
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
        if not self.mpc_horizon_s > 0 or not lo <= self.mpc_rate_hz <= hi:
            raise ProblemError(f"settings.mpc_horizon_s = {self.mpc_horizon_s} s must be > 0 and "
                               f"mpc_rate_hz = {self.mpc_rate_hz} Hz within [{lo:g}, {hi:g}] Hz")
        if not (math.isfinite(self.nlp_target_ratio) and self.nlp_target_ratio >= 1):
            raise ProblemError(f"settings.nlp_target_ratio = {self.nlp_target_ratio!r} must be a number >= 1 "
                               "(the NLP's RMS as a multiple of the free form's)")
        d = self.mpc_forecast_discount_s
        if d is not None and not (math.isfinite(d) and d >= 0):
            raise ProblemError(f"settings.mpc_forecast_discount_s = {d!r} s must be a number of seconds >= 0 "
                               "(0: off)")
        if self.max_iter < 1:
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
        peak = float(np.max(np.abs(self.signal.a)))
        if peak > 20 * 9.80665:
            raise ProblemError(f"signal {self.signal.name!r} peaks at {peak:.4g} m/s^2 ({peak / 9.80665:.3g} g), "
                               "above any car's 20 g: check the unit (g vs m/s2) and the scale")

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



# ---------------------------------------------------------------------------------------
# TOML loading
# ---------------------------------------------------------------------------------------
_LIMIT_UNITS = {"max_rate": ("_deg_s", "_rad_s"), "max_accel": ("_deg_s2", "_rad_s2"),
                "max_tilt": ("_deg", "_rad"), "max_jerk": ("_deg_s3", "_rad_s3"), "max_linear_jerk": ("_m_s3",),
                "max_translation": ("_m",)}


def _table(v, name: str, source: str) -> dict:
    if not isinstance(v, dict):
        raise ProblemError(f"{source}: {name} = {v!r} must be a TOML table")
    return v


def _number(v, name: str, source: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ProblemError(f"{source}: {name} = {v!r} must be a finite number")
    return float(v)


def _limits_from_dict(d: dict, source: str) -> Limits:
    kwargs = {}
    allowed = {base + suf: base for base, sufs in _LIMIT_UNITS.items() for suf in sufs}
    for k, v in d.items():
        if k not in allowed:
            raise ProblemError(f"{source}: {unknown_keys_message('[limits]', [k], allowed)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProblemError(f"{source}: [limits] {k} = {v!r} must be a number")
        if v <= 0:
            raise ProblemError(f"{source}: [limits] {k} = {v} must be > 0 (a cap is a magnitude)")
        if allowed[k] in kwargs:
            raise ProblemError(f"{source}: [limits] gives {allowed[k]} twice (in two units); keep one")
        kwargs[allowed[k]] = math.radians(v) if "_deg" in k else float(v)
    return Limits(**kwargs)


_SETTINGS_KEYS = {"head_height_m": "head_height", "segments": "segments",
                  "final_tilt_weight": "final_tilt_weight", "jerk_weight": "jerk_weight",
                  "quad_nodes": "quad_nodes", "max_iter": "max_iter", "mpc_horizon_s": "mpc_horizon_s",
                  "mpc_rate_hz": "mpc_rate_hz", "mpc_preview": "mpc_preview",
                  "mpc_predictor": "mpc_predictor", "mpc_predictor_tau_s": "mpc_predictor_tau_s",
                  "mpc_forecast_discount_s": "mpc_forecast_discount_s",
                  "controller_rate_hz": "controller_rate_hz", "nlp_target_ratio": "nlp_target_ratio",
                  "cue_model": "cue_model", "motion": "motion", "lateral_weight": "lateral_weight",
                  "longitudinal_weight": "longitudinal_weight", "end_at_home": "end_at_home",
                  "leg_accel_jerk_caps": "leg_accel_jerk_caps"}


_INT_SETTINGS = {"segments", "quad_nodes", "max_iter"}


def _settings_from_dict(d: dict, source: str) -> Settings:
    kwargs = {}
    for k, v in d.items():
        if k not in _SETTINGS_KEYS:
            raise ProblemError(f"{source}: {unknown_keys_message('[settings]', [k], _SETTINGS_KEYS)}")
        if k == "segments" and v == "auto":
            v = None
        elif k in ("mpc_predictor", "cue_model", "motion"):
            if not isinstance(v, str):
                raise ProblemError(f"{source}: [settings] {k} = {v!r} must be a string")
        elif k in ("end_at_home", "leg_accel_jerk_caps"):
            if not isinstance(v, bool):
                raise ProblemError(f"{source}: [settings] {k} = {v!r} must be true or false")
        elif k == "mpc_preview":
            if isinstance(v, bool) or not isinstance(v, (str, int, float)):
                raise ProblemError(f"{source}: [settings] mpc_preview = {v!r} must be 'full', 'none' or seconds")
            v = str(v)
        elif k in _INT_SETTINGS:
            if isinstance(v, bool) or not isinstance(v, int):
                raise ProblemError(f"{source}: [settings] {k} = {v!r} must be a whole number")
        else:
            v = _number(v, f"[settings] {k}", source)
        kwargs[_SETTINGS_KEYS[k]] = v
    return Settings(**kwargs)


def _segments(items, source: str, what: str = "reference segment") -> tuple[Segment, ...]:
    if not isinstance(items, list):
        raise ProblemError(f"{source}: {what}s = {items!r} must be a list of tables "
                           "{T, t_acc, t_dec, omega_max}")
    out = []
    for i, d in enumerate(items):
        d = _table(d, f"{what} {i + 1}", source)
        extra = set(d) - {"T", "t_acc", "t_dec", "omega_max", "t_start"}
        missing = {"T", "t_acc", "t_dec", "omega_max"} - set(d)
        if extra or missing:
            raise ProblemError(f"{source}: {what} {i + 1} has unknown keys {sorted(extra)} / lacks "
                               f"{sorted(missing)}; expected T, t_acc, t_dec, omega_max [, t_start]")
        out.append(Segment(**{k: _number(v, f"{what} {i + 1} {k}", source) for k, v in d.items()}))
    return tuple(out)


#: ``[signal]`` keys of every kind (window, scale, low-pass), handled here rather than by the loader
_COMMON_SIGNAL_KEYS = ("kind", "scale", "lowpass_hz", "t_start_s", "t_end_s", "longitudinal",
                       "longitudinal_column")


def signal_from_dict(d: dict, base_dir: Path, source: str) -> Signal:
    """Build the signal of a ``[signal]`` table (generator or CSV), then window/scale/low-pass.

    A CSV's ``format`` defaults to ``auto`` (RaceChrono when the file says so, else generic).
    """
    d = dict(_table(d, "[signal]", source))
    kind = d.pop("kind", "csv")
    scale = _number(d.pop("scale", 1.0), "[signal] scale", source)
    lowpass_hz = d.pop("lowpass_hz", None)
    if lowpass_hz is not None:
        lowpass_hz = _number(lowpass_hz, "[signal] lowpass_hz", source)
    t0, t1 = d.pop("t_start_s", None), d.pop("t_end_s", None)
    t0 = None if t0 is None else _number(t0, "[signal] t_start_s", source)
    t1 = None if t1 is None else _number(t1, "[signal] t_end_s", source)
    long_col, want_long = d.pop("longitudinal_column", None), d.pop("longitudinal", False)
    if not isinstance(want_long, bool):
        raise ProblemError(f"{source}: [signal] longitudinal = {want_long!r} must be true or false")
    if long_col is not None and not isinstance(long_col, str):
        raise ProblemError(f"{source}: [signal] longitudinal_column = {long_col!r} must be a column name")
    if kind == "csv" or kind in CSV_FORMATS:
        fmt = d.pop("format", "auto") if kind == "csv" else kind
        if "path" not in d:
            raise ProblemError(f"{source}: [signal] of kind 'csv' needs a 'path'")
        if not isinstance(d["path"], str):
            raise ProblemError(f"{source}: [signal] path = {d['path']!r} must be a string")
        p = Path(d.pop("path"))
        if not p.is_absolute():
            p = (base_dir / p).resolve()
        if fmt not in FORMATS:
            raise ProblemError(f"{source}: [signal] format {fmt!r} is not one of {list(FORMATS)}")
        if fmt == "auto":
            fmt = detect_format(p)
        common = _COMMON_SIGNAL_KEYS + (("format",) if kind == "csv" else ())
        sig = _call_checked(CSV_FORMATS[fmt], {"path": p, **d}, f"{source} [signal] ({fmt} csv)", common)
        if long_col is not None:
            other = _call_checked(CSV_FORMATS[fmt], {"path": p, **d, "column": long_col},
                                  f"{source} [signal] ({fmt} csv, longitudinal_column)", common)
            sig = with_longitudinal(sig, other)
        elif want_long:
            raise ProblemError(f"{source}: [signal] longitudinal = true on a CSV signal: name the column "
                               "with longitudinal_column = NAME")
    elif kind in GENERATORS:
        if long_col is not None:
            raise ProblemError(f"{source}: [signal] longitudinal_column is for CSV signals; a generator's "
                               "longitudinal channel is asked for with longitudinal = true")
        if want_long and "longitudinal" not in inspect.signature(GENERATORS[kind]).parameters:
            raise ProblemError(f"{source}: [signal] kind {kind!r} has no longitudinal channel (paths and "
                               "the manoeuvres built on them have one: a_long = dv/dt)")
        if want_long:
            d["longitudinal"] = True
        sig = _call_checked(GENERATORS[kind], d, f"{source} [signal] ({kind})", _COMMON_SIGNAL_KEYS)
    else:
        kinds = sorted(['csv', *CSV_FORMATS, *GENERATORS])
        close = difflib.get_close_matches(str(kind), kinds, 1, 0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ProblemError(f"{source}: [signal] kind {kind!r} is not one of {kinds}{hint}")
    if t0 is not None or t1 is not None:
        sig = sig.window(t0, t1)
    if lowpass_hz:
        sig = sig.lowpassed(float(lowpass_hz))
    if scale != 1.0:
        sig = sig.scaled(float(scale))
    return sig


def _call_checked(fn, kwargs: dict, source: str, common=()):
    """Call a generator/importer with TOML keys: unknown keys and wrongly typed values are errors.

    ``common`` are the table's keys handled by the caller (listed among the valid ones)."""
    params = inspect.signature(fn).parameters
    unknown = set(kwargs) - set(params)
    if unknown:
        allowed = [k for k in params if k != "name" and k != "provenance"] + list(common)
        raise ProblemError(f"{source}: {unknown_keys_message('[signal]', unknown, allowed)}")
    for k, v in kwargs.items():
        default = params[k].default
        if isinstance(default, (int, float)) and not isinstance(default, bool) and not isinstance(v, list):
            _number(v, k, source)     # (a list is a profile some generators accept, e.g. speed vs distance)
        elif isinstance(default, str) and not isinstance(v, str):
            raise ProblemError(f"{source}: {k} = {v!r} must be a string")
    try:
        return fn(**kwargs)
    except ProblemError:
        raise
    except (TypeError, ValueError, ZeroDivisionError, AttributeError, KeyError, IndexError) as exc:
        raise ProblemError(f"{source}: the values given are unusable ({type(exc).__name__}: {exc}); "
                           f"check the keys {sorted(kwargs)}") from None


#: CSV formats ``[signal] format = ...`` may name; importers add theirs here.
CSV_FORMATS = {"generic": load_csv, **IMPORTERS}

#: largest problem file read [bytes] (a problem is a page of TOML; this guards against a wrong path)
MAX_PROBLEM_BYTES = 1_000_000

_TOP_KEYS = {"name", "description", "provenance", "axis", "method", "platform", "signal", "limits",
             "settings", "reference"}


def load_problem(path: str | Path) -> Problem:
    p = Path(path)
    if not p.is_file():
        raise ProblemError(f"problem file {str(p)!r} does not exist" if not p.exists()
                           else f"problem file {str(p)!r} is not a regular file")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ProblemError(f"{p}: cannot be read ({exc.strerror})") from None
    if len(raw) > MAX_PROBLEM_BYTES:
        raise ProblemError(f"{p}: {len(raw)} bytes is too large for a problem file (at most {MAX_PROBLEM_BYTES})")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ProblemError(f"{p}: line {line} is not UTF-8 text; a problem file is UTF-8 TOML") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"{p}: invalid TOML: {exc}") from None
    return problem_from_dict(data, p.parent, str(p))


def problem_from_dict(data: dict, base_dir: Path = Path("."), source: str = "<problem>") -> Problem:
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ProblemError(f"{source}: {unknown_keys_message('top-level', unknown, _TOP_KEYS)}")
    if "signal" not in data:
        raise ProblemError(f"{source}: missing [signal] table")
    platform = data.get("platform")
    if isinstance(platform, dict):
        geom = platform_from_dict({"name": "custom", **platform}, source, base=load_platform())
    elif platform is None or isinstance(platform, str):
        geom = load_platform(platform)
    else:
        raise ProblemError(f"{source}: platform = {platform!r} must be a platform name or a [platform] table")
    for key in ("limits", "settings"):
        _table(data.get(key, {}), f"[{key}]", source)
    ref = None
    if "reference" in data:
        r = dict(_table(data["reference"], "[reference]", source))
        extra = set(r) - {"source", "segments", "t_start_s", "measured"}
        if extra:
            raise ProblemError(f"{source}: {unknown_keys_message('[reference]', extra, ['source', 'segments', 't_start_s', 'measured'])}")
        ref = Reference(source=str(r.get("source", "")), segments=_segments(r.get("segments", []), source),
                        t_start=_number(r.get("t_start_s", 0.0), "[reference] t_start_s", source),
                        measured=dict(_table(r.get("measured", {}), "[reference] measured", source)))
    return Problem(
        name=str(data.get("name", Path(source).stem)),
        signal=signal_from_dict(data["signal"], base_dir, source),
        limits=_limits_from_dict(data.get("limits", {}), source),
        settings=_settings_from_dict(data.get("settings", {}), source),
        platform=geom, axis=str(data.get("axis", "roll")), method=str(data.get("method", "nlp")),
        reference=ref, provenance=str(data.get("provenance", "")),
        description=str(data.get("description", "")), path=source)
