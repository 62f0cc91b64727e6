"""Problem files: a TOML problem read into a :class:`tiltmpc.problem.Problem`.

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
from pathlib import Path

from tiltmpc.errors import ProblemError, unknown_keys_message
from tiltmpc.model.platform_file import load_platform, platform_from_dict
from tiltmpc.signals.csv_signal import load_csv
from tiltmpc.signals.signal import Signal, with_longitudinal
from tiltmpc.signals.thesis_signals import GENERATORS
from tiltmpc.signals.importers import FORMATS, IMPORTERS, detect_format
from tiltmpc.signals.maneuvers import MANEUVERS
from tiltmpc.model.trapezoid import Segment
from tiltmpc.problem import Limits, Problem, Reference, Settings

GENERATORS = {**GENERATORS, **MANEUVERS}   # signals' thesis generators + the maneuver library

_LIMIT_UNITS = {"max_rate": ("_deg_s", "_rad_s"), "max_accel": ("_deg_s2", "_rad_s2"),
                "max_tilt": ("_deg", "_rad"), "max_jerk": ("_deg_s3", "_rad_s3"), "max_linear_jerk": ("_m_s3",),
                "max_translation": ("_m",)}
_LIMIT_SUFFIX_UNITS = {"_deg": "deg", "_rad": "rad", "_deg_s": "deg/s", "_rad_s": "rad/s", "_deg_s2": "deg/s^2",
                       "_rad_s2": "rad/s^2", "_deg_s3": "deg/s^3", "_rad_s3": "rad/s^3", "_m_s3": "m/s^3", "_m": "m"}


def _table(v, name: str, source: str) -> dict:
    if not isinstance(v, dict):
        raise ProblemError(f"{source}: {name} = {v!r} must be a TOML table")
    return v


def _number(v, name: str, source: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ProblemError(f"{source}: {name} = {v!r} must be a finite number")
    return float(v)


def _limits_from_dict(d: dict, source: str, platform) -> Limits:
    """The [limits] table in SI; the angular-acceleration cap defaults to the platform's spec where
    that is below the :class:`Limits` default."""
    kwargs = {}
    allowed = {base + suf: base for base, sufs in _LIMIT_UNITS.items() for suf in sufs}
    for k, v in d.items():
        if k not in allowed:
            raise ProblemError(f"{source}: {unknown_keys_message('[limits]', [k], allowed)}")
        unit = _LIMIT_SUFFIX_UNITS[k[len(allowed[k]):]]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProblemError(f"{source}: [limits] {k} = {v!r} must be a number of {unit}")
        if not (math.isfinite(v) and v > 0):
            raise ProblemError(f"{source}: [limits] {k} = {v} {unit} must be a finite number > 0 {unit} "
                               "(a cap is a magnitude)")
        if allowed[k] in kwargs:
            raise ProblemError(f"{source}: [limits] gives {allowed[k]} twice (in two units); keep one")
        kwargs[allowed[k]] = math.radians(v) if "_deg" in k else float(v)
    kwargs.setdefault("max_accel", Limits.default_max_accel(platform))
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
                       "longitudinal_column", "negate", "negate_longitudinal")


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
    negate, negate_long = (_flag_key(d, k, source) for k in ("negate", "negate_longitudinal"))
    if negate_long and long_col is None:
        raise ProblemError(f"{source}: [signal] negate_longitudinal = true flips longitudinal_column, "
                           "which this signal does not name")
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
        sig = sig.negated() if negate else sig
        if long_col is not None:
            check_two_columns(fmt, d.get("column"), long_col, f"{source}: [signal]")
            other = _call_checked(CSV_FORMATS[fmt], {"path": p, **d, "column": long_col},
                                  f"{source} [signal] ({fmt} csv, longitudinal_column)", common)
            sig = with_longitudinal(sig, other.negated() if negate_long else other)
        elif want_long:
            raise ProblemError(f"{source}: [signal] longitudinal = true on a CSV signal: name the column "
                               "with longitudinal_column = NAME")
    elif kind in GENERATORS:
        if negate:
            raise ProblemError(f"{source}: [signal] negate is for CSV signals (a logger's sign convention); "
                               "a generator's signal is ISO 8855 already")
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
    if lowpass_hz is not None:
        sig = sig.lowpassed(float(lowpass_hz))
    if scale != 1.0:
        sig = sig.scaled(float(scale))
    return sig


def _flag_key(d: dict, key: str, source: str) -> bool:
    """A true/false ``[signal]`` key, popped from ``d`` (default false)."""
    v = d.pop(key, False)
    if not isinstance(v, bool):
        raise ProblemError(f"{source}: [signal] {key} = {v!r} must be true or false")
    return v


def check_two_columns(fmt: str, column: str | None, longitudinal_column: str, where: str) -> None:
    """The longitudinal channel must come from another column than the lateral one (``column``,
    None: the format's default column)."""
    lateral = column if column is not None else inspect.signature(CSV_FORMATS[fmt]).parameters["column"].default
    if longitudinal_column == lateral:
        raise ProblemError(f"{where} the longitudinal column {longitudinal_column!r} is the lateral column too: "
                           "name the column of the longitudinal acceleration")


#: generator keys by unit suffix that are durations: never negative (a negative tail_s cut a braking
#: signal short, a negative lead_s moved its start before t = 0); lengths are not among them, as a
#: signed radius or offset turns or moves to the right
_NON_NEGATIVE_SUFFIXES = {"_s": "s"}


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
            unit = next((u for suffix, u in _NON_NEGATIVE_SUFFIXES.items() if k.endswith(suffix)), None)
            if unit is not None and v < 0:
                raise ProblemError(f"{source}: {k} = {v!r} {unit} must be >= 0 {unit} (a duration)")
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


def platform_path(platform: str | None, base_dir: Path) -> str | None:
    """A platform file given by a relative path is found beside the problem file, as its signal's
    CSV is (else in the current folder, where it was looked for before); a name is a shipped platform."""
    if platform is None or not Path(platform).suffix or Path(platform).is_absolute():
        return platform
    beside = Path(base_dir) / platform
    return str(beside) if beside.is_file() or not Path(platform).is_file() else platform


def problem_from_dict(data: dict, base_dir: Path = Path("."), source: str = "<problem>") -> Problem:
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ProblemError(f"{source}: {unknown_keys_message('top-level', unknown, _TOP_KEYS)}")
    if "signal" not in data:
        raise ProblemError(f"{source}: missing [signal] table")
    platform = data.get("platform")
    if isinstance(platform, dict):
        # its own provenance unless it gives one (it inherited the thesis platform's text)
        base = load_platform()
        geom = platform_from_dict({"name": "custom", "provenance": f"inline [platform] table of {source}; the keys "
                                   f"not given are {base.name}'s", **platform}, source, base=base)
    elif platform is None or isinstance(platform, str):
        geom = load_platform(platform_path(platform, base_dir))
    else:
        raise ProblemError(f"{source}: platform = {platform!r} must be a platform name or a [platform] table")
    for key in ("limits", "settings"):
        _table(data.get(key, {}), f"[{key}]", source)
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name.strip() or not name.isprintable():
        # it labels the result's rows and folders: blank, they read as no problem at all
        raise ProblemError(f"{source}: name = {name!r} must be printable text, not blank (default: the file's name)")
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
        name=name.strip(),
        signal=signal_from_dict(data["signal"], base_dir, source),
        limits=_limits_from_dict(data.get("limits", {}), source, geom),
        settings=_settings_from_dict(data.get("settings", {}), source),
        platform=geom, axis=str(data.get("axis", "roll")), method=str(data.get("method", "nlp")),
        reference=ref, provenance=str(data.get("provenance", "")),
        description=str(data.get("description", "")), path=source)
