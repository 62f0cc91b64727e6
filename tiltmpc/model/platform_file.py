"""Platform files: a platform TOML read into a :class:`tiltmpc.model.geometry.PlatformGeometry`.

The files shipped with the package are ``tiltmpc/data/platforms/<name>.toml`` (package data, so an
installed wheel has them too); a problem may name one, give a path, or an inline ``[platform]``
table of only the keys that differ from the thesis platform.  Keys carry their units (``_m``,
``_deg``, ...); ``_deg`` keys are converted to SI here and nowhere else.
"""
from __future__ import annotations

import functools
import json
import math
import tomllib
from dataclasses import MISSING, fields, replace
from importlib import resources
from pathlib import Path

from tiltmpc.errors import ProblemError, unknown_keys_message
from tiltmpc.model.geometry import PlatformGeometry

PLATFORM_DIR = resources.files("tiltmpc") / "data" / "platforms"
DEFAULT_PLATFORM = "thesis_6upu"


_DEG_KEYS = {"base_separation_deg": "base_separation", "top_separation_deg": "top_separation",
             "max_cone_angle_deg": "max_cone_angle", "max_angular_accel_deg_s2": "max_angular_accel"}
def _platform_keys() -> dict:
    keys = {"name": "name", "provenance": "provenance", "base_radius_m": "base_radius",
            "top_radius_m": "top_radius", "home_height_m": "home_height", "stroke_m": "stroke",
            "leg_min_m": "leg_min_override", "leg_max_m": "leg_max_override",
            "max_leg_speed_m_s": "max_leg_speed", "max_leg_accel_m_s2": "max_leg_accel",
            "head_height_m": "head_height", "payload_kg": "payload_mass",
            "max_leg_jerk_m_s3": "max_leg_jerk", "max_leg_force_n": "max_leg_force",
            "max_linear_accel_m_s2": "max_linear_accel",
            "payload_inertia_kg_m2": "payload_inertia"}
    keys.update(_DEG_KEYS)
    return keys


def platform_from_dict(data: dict, source: str = "<dict>", base: PlatformGeometry | None = None) -> PlatformGeometry:
    """Build a geometry from TOML keys (SI, with ``_deg`` keys converted here).  Without ``base``
    every key is required; with it (a platform file or a problem's inline ``[platform]`` table
    derived from the thesis platform) the keys not given are ``base``'s."""
    keys = _platform_keys()
    kwargs = {}
    for k, v in data.items():
        if k not in keys:
            raise ProblemError(f"{source}: {unknown_keys_message('[platform]', [k], keys)}")
        if k in ("name", "provenance"):
            if not isinstance(v, str) or not v.replace("\n", " ").isprintable():   # printed in reports
                raise ProblemError(f"{source}: platform key {k!r} = {v!r} must be printable text")
            kwargs[keys[k]] = v
            continue
        if k == "payload_inertia_kg_m2":
            if not (isinstance(v, list) and len(v) == 3
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise ProblemError(f"{source}: platform key {k!r} = {v!r} must be a list of three numbers "
                                   "[Ixx, Iyy, Izz] in kg m^2")
            kwargs[keys[k]] = tuple(float(x) for x in v)
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProblemError(f"{source}: platform key {k!r} = {v!r} must be a number")
        kwargs[keys[k]] = math.radians(v) if k in _DEG_KEYS else float(v)
    lo, hi = kwargs.get("leg_min_override"), kwargs.get("leg_max_override")
    if "stroke" in kwargs and (lo is None) != (hi is None):
        # one end and a stroke: centred on home, the other end is not the one given + the stroke
        given, v = ("leg_min_m", lo) if lo is not None else ("leg_max_m", hi)
        other, w = ("leg_max_m", v + kwargs["stroke"]) if lo is not None else ("leg_min_m", v - kwargs["stroke"])
        raise ProblemError(f"{source}: stroke_m = {kwargs['stroke']:g} m with {given} = {v:g} m alone is ambiguous: give "
                           f"{other} too ({other} = {w:g} m for that stroke from {given}), or drop {given} for a "
                           "stroke centred on home")
    if "stroke" in kwargs and lo is not None and hi is not None and abs((hi - lo) - kwargs["stroke"]) > 1e-6:
        raise ProblemError(f"{source}: stroke_m = {kwargs['stroke']:g} m and leg_min_m / leg_max_m = "
                           f"[{lo:g}, {hi:g}] m ({hi - lo:g} m apart) disagree: give the stroke or the leg limits")
    if base is not None:
        return replace(base, **kwargs)
    fields_of = {v: k for k, v in keys.items()}
    missing = sorted(fields_of[f.name] for f in fields(PlatformGeometry)
                     if f.init and f.default is MISSING and f.default_factory is MISSING and f.name not in kwargs)
    if missing:
        raise ProblemError(f"{source}: the platform file lacks {', '.join(missing)} (the keys of "
                           "tiltmpc/data/platforms/thesis_6upu.toml)")
    return PlatformGeometry(**kwargs)


def platform_file(name_or_path: str | Path | None = None):
    """The file of a platform: a TOML path as given, or a name of the shipped platforms
    (``tiltmpc/data/platforms/<name>.toml``); None is the thesis platform.  Raises ProblemError
    naming the known platforms when there is no such file."""
    name_or_path = DEFAULT_PLATFORM if name_or_path is None else name_or_path
    p = Path(name_or_path)
    f = p if p.suffix else PLATFORM_DIR.joinpath(f"{name_or_path}.toml")
    if not f.is_file():
        known = sorted(q.name[:-5] for q in PLATFORM_DIR.iterdir() if q.name.endswith(".toml"))
        raise ProblemError(f"platform {str(name_or_path)!r} not found (looked for {f}); known: {known}")
    return f


def _read_platform(f, base: PlatformGeometry | None) -> PlatformGeometry:
    try:
        data = tomllib.loads(f.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"{f}: invalid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ProblemError(f"{f}: not UTF-8 text; a platform file is UTF-8 TOML") from None
    except OSError as exc:
        raise ProblemError(f"{f}: cannot be read ({exc.strerror or exc})") from None
    if "signal" in data:
        raise ProblemError(f"{f} is a problem file, not a platform file; its platform is "
                           f"{data.get('platform', DEFAULT_PLATFORM)!r} (its `platform` key)")
    data.setdefault("name", f.name[:-5] if f.name.endswith(".toml") else f.name)
    return platform_from_dict(data, str(f), base=base)


@functools.cache
def _thesis_platform() -> PlatformGeometry:
    """The shipped thesis platform, read once (package data does not change while running; every
    Problem without a platform and every derived platform file starts from it)."""
    return _read_platform(platform_file(DEFAULT_PLATFORM), None)


def load_platform(name_or_path: str | Path | None = None) -> PlatformGeometry:
    """Load a platform file (:func:`platform_file`); None gives the thesis platform.  A file other
    than the thesis platform's may leave keys out: those are the thesis platform's."""
    f = platform_file(name_or_path)
    if f == platform_file(DEFAULT_PLATFORM):
        return _thesis_platform()
    return _read_platform(f, _thesis_platform())


def platform_toml(geometry: PlatformGeometry) -> str:
    """The platform as a complete platform file (every key, SI and ``_deg`` as read):
    ``load_platform`` of it gives ``geometry`` back to the last bit (floats are written with
    ``repr``).  A process started on a platform (the virtual platform of ``tiltmpc run``) is given
    this file, whatever the platform came from: a shipped name, a path, or a problem's inline table."""
    lines = []
    one_end = (geometry.leg_min_override is None) != (geometry.leg_max_override is None)
    for key, attr in _platform_keys().items():
        v = getattr(geometry, attr)
        if one_end and attr in ("stroke", "leg_min_override", "leg_max_override"):
            # one end given, the other from home and the stroke: a file with stroke_m and one end is
            # refused as ambiguous, so both ends are written, and the stroke that lies between them
            v = {"stroke": geometry.leg_max - geometry.leg_min, "leg_min_override": geometry.leg_min,
                 "leg_max_override": geometry.leg_max}[attr]
        if v is None:                        # leg_min / leg_max not overridden: from home and stroke
            continue
        if key in _DEG_KEYS:
            v = _degrees_back(v)
        if isinstance(v, str):
            # a JSON string is a TOML basic string, once characters outside the BMP are written as
            # themselves (JSON's surrogate-pair escapes are no Unicode scalar values to TOML)
            lines.append(f"{key} = {json.dumps(v, ensure_ascii=False)}")
        elif isinstance(v, tuple):
            lines.append(f"{key} = [{', '.join(repr(float(x)) for x in v)}]")
        else:
            lines.append(f"{key} = {float(v)!r}")
    return "\n".join(lines) + "\n"


def _degrees_back(rad: float) -> float:
    """The degrees d nearest math.degrees(rad) with math.radians(d) == rad, where a few ulps find
    one (degrees and back may differ in the last bit), else math.degrees(rad)."""
    d = math.degrees(rad)
    for toward in (math.inf, -math.inf):
        x = d
        for _ in range(4):
            if math.radians(x) == rad:
                return x
            x = math.nextafter(x, toward)
    return d
