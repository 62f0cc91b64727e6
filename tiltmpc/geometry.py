"""Stewart-platform geometry: the one description of the platform every stage uses.

Layout (the usual 6-6 Stewart layout): base anchors in pairs centred at 0/120/240 deg, top
anchors in pairs centred at 60/180/300 deg, each pair split by its separation
angle; each base anchor joins the nearest top anchor of the neighbouring pair.
Frames: base frame at the centre of the base anchor plane, z up, x forward;
the platform frame at the centre A of the top anchor plane, at (0, 0, h0) at home.

Closed form (numpy)::

    l_i = t + R p_i - b_i,   L_i = |l_i|

The casadi twin lives in :mod:`tiltmpc.nlp`, the Pinocchio model in
:mod:`tiltmpc.kinematics`; tests hold all three equal.

Tilt axes: ``roll`` is a rotation about +x by theta (lateral cue);
``pitch`` is a rotation about +y by -theta, so that a positive pitch tilt
renders a positive (forward) longitudinal specific force g sin(theta).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ProblemError, WorkspaceError, unknown_keys_message

PLATFORM_DIR = Path(__file__).resolve().parent.parent / "problems" / "platforms"
DEFAULT_PLATFORM = "thesis_6upu"
AXES = ("roll", "pitch")


@dataclass(frozen=True)
class PlatformGeometry:
    name: str = DEFAULT_PLATFORM
    base_radius: float = 0.45            # [m]
    top_radius: float = 0.35             # [m]
    base_separation: float = math.radians(20.0)  # [rad] angle between the two anchors of a base pair
    top_separation: float = math.radians(20.0)   # [rad]
    home_height: float = 0.76            # [m] base anchor plane to top anchor plane
    stroke: float = 0.20                 # [m] actuator stroke
    leg_min_override: float | None = None  # [m] shortest leg; default home - stroke/2
    leg_max_override: float | None = None  # [m] longest leg; default home + stroke/2
    max_cone_angle: float = math.radians(45.0)   # [rad] joint cone angle limit (leg vs plate normal)
    max_leg_speed: float = 0.10          # [m/s]
    max_leg_accel: float = 0.40          # [m/s^2]
    max_angular_accel: float = math.radians(100.0)  # [rad/s^2] platform spec
    head_height: float = 0.70            # [m] head point above the platform centre A
    payload_mass: float = 300.0          # [kg]
    provenance: str = ""
    _cache: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    def __post_init__(self):
        for key in ("base_radius", "top_radius", "home_height", "stroke", "max_leg_speed",
                    "max_leg_accel", "max_angular_accel", "payload_mass", "max_cone_angle"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ProblemError(f"platform {self.name!r}: {key} = {v!r} must be a positive finite number")
        for key in ("base_separation", "top_separation"):
            v = getattr(self, key)
            if not 0 < v < math.radians(120):
                raise ProblemError(f"platform {self.name!r}: {key} = {math.degrees(v):.3g} deg "
                                   "must lie in (0, 120) deg")
        home = self.home_length
        lo, hi = self.leg_min, self.leg_max
        if not 0 < lo < hi:
            raise ProblemError(f"platform {self.name!r}: leg limits [{lo:.4f}, {hi:.4f}] m are not "
                               "an interval of positive lengths")
        if not lo <= home <= hi:
            raise ProblemError(f"platform {self.name!r}: home leg length {home:.4f} m lies outside the "
                               f"leg limits [{lo:.4f}, {hi:.4f}] m; the platform cannot assemble at home")
        # joint cone angle at home: leg direction against the (horizontal) base and top plates
        legs = self.leg_vectors(self.home_translation, np.eye(3))
        cone = float(np.degrees(np.max(np.arccos(np.clip(legs[:, 2] / np.linalg.norm(legs, axis=1), -1, 1)))))
        if cone > math.degrees(self.max_cone_angle):
            raise ProblemError(f"platform {self.name!r} cannot assemble at home: joint cone angle {cone:.1f} deg exceeds the "
                               f"{math.degrees(self.max_cone_angle):.1f} deg limit (legs too flat: raise "
                               "home_height_m or move the anchors)")

    # -- anchors ---------------------------------------------------------------------------
    def _angles(self):
        sb, st = self.base_separation / 2, self.top_separation / 2
        centres = np.radians([0.0, 120.0, 240.0])
        base = []
        top = []
        for c in centres:
            # leg pair around base pair centre c: base anchor c-sb joins the top anchor of the
            # pair at c-60 nearest to it (c-60+st); base anchor c+sb joins pair c+60 at c+60-st.
            base += [c - sb, c + sb]
            top += [c - math.radians(60) + st, c + math.radians(60) - st]
        return np.array(base), np.array(top)

    @property
    def base_anchors(self) -> np.ndarray:
        """(6, 3) base anchor positions b_i in the base frame [m]."""
        a, _ = self._angles()
        return np.stack([self.base_radius * np.cos(a), self.base_radius * np.sin(a), np.zeros(6)], axis=1)

    @property
    def top_anchors(self) -> np.ndarray:
        """(6, 3) top anchor positions p_i in the platform frame [m]."""
        _, a = self._angles()
        return np.stack([self.top_radius * np.cos(a), self.top_radius * np.sin(a), np.zeros(6)], axis=1)

    @property
    def home_translation(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.home_height])

    @property
    def home_length(self) -> float:
        return float(self.leg_lengths(self.home_translation, np.eye(3))[0])

    @property
    def leg_min(self) -> float:
        return self.leg_min_override if self.leg_min_override is not None else self.home_length - self.stroke / 2

    @property
    def leg_max(self) -> float:
        return self.leg_max_override if self.leg_max_override is not None else self.home_length + self.stroke / 2

    # -- closed-form inverse kinematics -----------------------------------------------------
    def leg_vectors(self, translation, rotation) -> np.ndarray:
        """l_i = t + R p_i - b_i; translation (..., 3), rotation (..., 3, 3) -> (..., 6, 3)."""
        t = np.asarray(translation, float)
        R = np.asarray(rotation, float)
        rp = np.einsum("...jk,ik->...ij", R, self.top_anchors)
        return t[..., None, :] + rp - self.base_anchors

    def leg_lengths(self, translation, rotation) -> np.ndarray:
        return np.linalg.norm(self.leg_vectors(translation, rotation), axis=-1)

    def leg_lengths_tilt(self, theta, axis: str = "roll") -> np.ndarray:
        """(N, 6) leg lengths for a pure tilt about the platform centre at home height."""
        R = tilt_rotation(np.atleast_1d(np.asarray(theta, float)), axis)
        return self.leg_lengths(np.broadcast_to(self.home_translation, R.shape[:-2] + (3,)), R)

    def tilt_range(self, axis: str = "roll") -> tuple[float, float]:
        """Largest (negative, positive) pure tilt about ``axis`` the stroke allows [rad]."""
        key = ("tilt_range", axis)
        if key not in self._cache:
            self._cache[key] = (-self._tilt_limit(axis, -1.0), self._tilt_limit(axis, 1.0))
        return self._cache[key]

    def _tilt_limit(self, axis: str, sign: float) -> float:
        def ok(th):
            L = self.leg_lengths_tilt(sign * th, axis)
            return bool(np.all(L >= self.leg_min) and np.all(L <= self.leg_max))
        lo, hi = 0.0, math.radians(60)
        if ok(hi):
            return hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        return lo

    def check_tilt(self, t, theta, axis: str = "roll") -> None:
        """Raise :class:`WorkspaceError` naming leg, time and excess if any tilt leaves the stroke."""
        L = self.leg_lengths_tilt(theta, axis)
        over = L - self.leg_max
        under = self.leg_min - L
        worst = np.maximum(over, under)
        k, i = np.unravel_index(np.argmax(worst), worst.shape)
        if worst[k, i] > 1e-9:
            tk = float(np.atleast_1d(t)[k])
            raise WorkspaceError(
                f"leg {i + 1} length {L[k, i]:.4f} m at t = {tk:.3f} s is outside its stroke "
                f"[{self.leg_min:.4f}, {self.leg_max:.4f}] m by {worst[k, i] * 1000:.1f} mm "
                f"(tilt {math.degrees(float(np.atleast_1d(theta)[k])):.2f} deg); lower max_tilt_deg "
                "or the input scale", leg=int(i + 1), value=float(L[k, i]),
                lower=self.leg_min, upper=self.leg_max, time=tk)


def tilt_rotation(theta, axis: str = "roll") -> np.ndarray:
    """Rotation matrices (..., 3, 3) of a pure tilt (see module doc for the pitch sign)."""
    th = np.asarray(theta, float)
    c, s = np.cos(th), np.sin(th)
    z, o = np.zeros_like(th), np.ones_like(th)
    if axis == "roll":
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "pitch":   # rotation about y by -theta
        rows = [[c, z, -s], [z, o, z], [s, z, c]]
    else:
        raise ProblemError(f"tilt axis {axis!r} is not one of {AXES}")
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


_DEG_KEYS = {"base_separation_deg": "base_separation", "top_separation_deg": "top_separation",
             "max_cone_angle_deg": "max_cone_angle", "max_angular_accel_deg_s2": "max_angular_accel"}
def _platform_keys() -> dict:
    keys = {"name": "name", "provenance": "provenance", "base_radius_m": "base_radius",
            "top_radius_m": "top_radius", "home_height_m": "home_height", "stroke_m": "stroke",
            "leg_min_m": "leg_min_override", "leg_max_m": "leg_max_override",
            "max_leg_speed_m_s": "max_leg_speed", "max_leg_accel_m_s2": "max_leg_accel",
            "head_height_m": "head_height", "payload_kg": "payload_mass"}
    keys.update(_DEG_KEYS)
    return keys


def platform_from_dict(data: dict, source: str = "<dict>") -> PlatformGeometry:
    """Build a geometry from TOML keys (SI, with ``_deg`` keys converted here)."""
    keys = _platform_keys()
    kwargs = {}
    for k, v in data.items():
        if k not in keys:
            raise ProblemError(f"{source}: {unknown_keys_message('[platform]', [k], keys)}")
        if k in ("name", "provenance"):
            kwargs[keys[k]] = str(v)
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProblemError(f"{source}: platform key {k!r} = {v!r} must be a number")
        kwargs[keys[k]] = math.radians(v) if k in _DEG_KEYS else float(v)
    return PlatformGeometry(**kwargs)


def load_platform(name_or_path: str | Path | None = None) -> PlatformGeometry:
    """Load ``problems/platforms/<name>.toml`` or a TOML path; None gives the thesis platform."""
    if name_or_path is None:
        name_or_path = DEFAULT_PLATFORM
    p = Path(name_or_path)
    if not p.suffix:
        p = PLATFORM_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        known = sorted(q.stem for q in PLATFORM_DIR.glob("*.toml"))
        raise ProblemError(f"platform {str(name_or_path)!r} not found (looked for {p}); known: {known}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"{p}: invalid TOML: {exc}") from None
    data.setdefault("name", p.stem)
    return platform_from_dict(data, str(p))


_TILT_AXIS_VECTORS = {"roll": np.array([1.0, 0.0, 0.0]), "pitch": np.array([0.0, -1.0, 0.0])}


def tilt_leg_terms(geometry: PlatformGeometry, axis: str = "roll"):
    """Constant, cos and sin coefficients (each (6, 3)) of the leg vectors of a pure tilt.

    Rodrigues with the tilt axis ``k`` (+x for roll, -y for pitch, see the module doc)::

        l_i(theta) = h + c_i - b_i + (p_i - c_i) cos(theta) + (k x p_i) sin(theta),  c_i = k (k . p_i)
    """
    if axis not in _TILT_AXIS_VECTORS:
        raise ProblemError(f"tilt axis {axis!r} is not one of {tuple(_TILT_AXIS_VECTORS)}")
    k = _TILT_AXIS_VECTORS[axis]
    p = geometry.top_anchors
    c = np.outer(p @ k, k)
    return geometry.home_translation + c - geometry.base_anchors, p - c, np.cross(k, p)


def leg_lengths_and_slopes(geometry: PlatformGeometry, theta, axis: str = "roll", terms=None):
    """Leg lengths L_i(theta) [m] and slopes dL_i/dtheta [m/rad] of a pure tilt, each (N, 6).

    ``dL_i/dtheta = l_i . dl_i/dtheta / L_i`` with the closed form of :func:`tilt_leg_terms`;
    pass ``terms`` (its result) to skip recomputing the anchors.
    """
    const, cc, ss = terms if terms is not None else tilt_leg_terms(geometry, axis)
    th = np.atleast_1d(np.asarray(theta, float))[:, None, None]
    co, si = np.cos(th), np.sin(th)
    lv = const + cc * co + ss * si
    dl = ss * co - cc * si
    L = np.sqrt(np.einsum("nij,nij->ni", lv, lv))
    return L, np.einsum("nij,nij->ni", lv, dl) / L
