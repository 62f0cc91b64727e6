"""Stewart-platform geometry: the one description of the platform every stage uses.

Layout (the usual 6-6 Stewart layout): base anchors in pairs centred at 0/120/240 deg, top
anchors in pairs centred at 60/180/300 deg, each pair split by its separation
angle; each base anchor joins the nearest top anchor of the neighbouring pair.
Frames: base frame at the centre of the base anchor plane, z up, x forward;
the platform frame at the centre A of the top anchor plane, at (0, 0, h0) at home.

Closed form (numpy)::

    l_i = t + R p_i - b_i,   L_i = |l_i|

The casadi twin lives in :mod:`tiltmpc.methods.casadi_nlp`, the Pinocchio model in
:mod:`tiltmpc.platform.kinematics`; tests hold all three equal.

Tilt axes: ``roll`` is a rotation about +x by theta (lateral cue);
``pitch`` is a rotation about +y by -theta, so that a positive pitch tilt
renders a positive (forward) longitudinal specific force g sin(theta).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import ProblemError, WorkspaceError

AXES = ("roll", "pitch")
MAX_CONDITION = 50.0   # bound on the scaled leg-Jacobian condition number (kinematics.check_workspace's too)
HOME_MARGIN = 1e-3     # [m] the least stroke left on either side of home: a platform at a stroke end cannot move
CONE_MARGIN = math.radians(0.1)   # [rad] the fits' tilt keeps this from the joint cones (execution overshoots ~0.03 deg)


@dataclass(frozen=True, kw_only=True)
class PlatformGeometry:
    """A Stewart platform (SI units).  Its values come from a platform file
    (``tiltmpc/data/platforms/<name>.toml``, :func:`tiltmpc.model.platform_file.load_platform`), the one place they are
    written; the file's keys carry the units (``_m``, ``_deg``, ...)."""

    name: str
    base_radius: float                   # [m]
    top_radius: float                    # [m]
    base_separation: float               # [rad] angle between the two anchors of a base pair
    top_separation: float                # [rad]
    home_height: float                   # [m] base anchor plane to top anchor plane
    stroke: float                        # [m] actuator stroke
    leg_min_override: float | None = None  # [m] shortest leg; default home - stroke/2
    leg_max_override: float | None = None  # [m] longest leg; default home + stroke/2
    max_cone_angle: float                # [rad] joint cone angle limit (leg vs plate normal)
    max_leg_speed: float                 # [m/s]
    max_leg_accel: float                 # [m/s^2]
    max_leg_jerk: float                  # [m/s^3] jerk cap of the setpoint stream (execution stage)
    max_angular_accel: float             # [rad/s^2] platform spec
    max_linear_accel: float              # [m/s^2] platform spec: translational acceleration of the plate
    head_height: float                   # [m] head point above the platform centre A
    payload_mass: float                  # [kg]
    payload_inertia: tuple               # [kg m^2] principal moments (plate axes x, y, z) at A
    max_leg_force: float                 # [N] rated actuator force (tension or compression)
    provenance: str = ""
    _cache: dict = field(default_factory=dict, init=False, compare=False, repr=False, hash=False)

    def __post_init__(self):
        for key in ("base_radius", "top_radius", "home_height", "stroke", "max_leg_speed",
                    "max_leg_accel", "max_leg_jerk", "max_angular_accel", "max_linear_accel", "payload_mass",
                    "max_cone_angle",
                    "max_leg_force"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ProblemError(f"platform {self.name!r}: {key} = {v!r} must be a positive finite number")
        if not (isinstance(self.head_height, (int, float)) and math.isfinite(self.head_height) and self.head_height >= 0):
            raise ProblemError(f"platform {self.name!r}: head_height_m = {self.head_height!r} m must be a finite height "
                               ">= 0 m (the head above the plate centre, physical)")
        if self.max_cone_angle > math.pi / 2:
            raise ProblemError(f"platform {self.name!r}: max_cone_angle_deg = {math.degrees(self.max_cone_angle):.4g} deg "
                               "must lie in (0, 90] deg (the leg's angle to the plate normal)")
        for key in ("leg_min_override", "leg_max_override"):
            v = getattr(self, key)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ProblemError(f"platform {self.name!r}: {key.replace('_override', '')}_m = {v!r} m must be a "
                                   "finite length [m]")
        for key in ("base_separation", "top_separation"):
            v = getattr(self, key)
            if not 0 < v < math.radians(120):
                raise ProblemError(f"platform {self.name!r}: {key} = {math.degrees(v):.3g} deg "
                                   "must lie in (0, 120) deg")
        inertia = self.payload_inertia
        if (not isinstance(inertia, tuple) or len(inertia) != 3
                or not all(isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in inertia)):
            raise ProblemError(f"platform {self.name!r}: payload_inertia_kg_m2 = {inertia!r} must be three "
                               "non-negative principal moments [kg m^2]")
        home = self.home_length
        lo, hi = self.leg_min, self.leg_max
        if not 0 < lo < hi:
            raise ProblemError(f"platform {self.name!r}: leg limits [{lo:.4f}, {hi:.4f}] m are not "
                               "an interval of positive lengths")
        if not lo <= home <= hi:
            raise ProblemError(f"platform {self.name!r}: home leg length {home:.4f} m lies outside the "
                               f"leg limits [{lo:.4f}, {hi:.4f}] m; the platform cannot assemble at home")
        margin = min(home - lo, hi - home)
        if margin < HOME_MARGIN:
            raise ProblemError(f"platform {self.name!r}: home leg length {home:.4f} m is {margin * 1e3:.2f} mm from an end "
                               f"of the leg limits [{lo:.4f}, {hi:.4f}] m (at least {HOME_MARGIN * 1e3:g} mm): the "
                               "platform could not move from home")
        cond = self.home_condition()
        if not cond <= MAX_CONDITION:
            raise ProblemError(f"platform {self.name!r} is near a singular pose at home: scaled leg-Jacobian condition "
                               f"number {cond:.3g} exceeds {MAX_CONDITION:g} (the legs cannot hold or move the plate "
                               "in some direction: check base_separation_deg, top_separation_deg and the radii)")
        # joint cone angle at home: leg direction against the (horizontal) base and top plates
        cone = float(np.degrees(max(np.max(a) for a in self.cone_angles(self.home_translation, np.eye(3)))))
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
        return self._memo("base_anchors", lambda: self._ring(self.base_radius, self._angles()[0]))

    @property
    def top_anchors(self) -> np.ndarray:
        """(6, 3) top anchor positions p_i in the platform frame [m]."""
        return self._memo("top_anchors", lambda: self._ring(self.top_radius, self._angles()[1]))

    @staticmethod
    def _ring(radius: float, angles: np.ndarray) -> np.ndarray:
        return np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(6)], axis=1)

    def _memo(self, key, make):
        """A derived value computed once per geometry (the MPC asks for the anchors every step);
        arrays are read-only so that no caller can change the platform through them."""
        if key not in self._cache:
            value = make()
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            self._cache[key] = value
        return self._cache[key]

    @property
    def home_translation(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.home_height])

    @property
    def home_length(self) -> float:
        return self._memo("home_length", lambda: float(self.leg_lengths(self.home_translation, np.eye(3))[0]))

    @property
    def leg_min(self) -> float:
        return self.leg_min_override if self.leg_min_override is not None else self.home_length - self.stroke / 2

    @property
    def leg_max(self) -> float:
        return self.leg_max_override if self.leg_max_override is not None else self.home_length + self.stroke / 2

    # -- closed-form inverse kinematics -----------------------------------------------------
    def leg_vectors(self, translation: ArrayLike, rotation: ArrayLike) -> np.ndarray:
        """l_i = t + R p_i - b_i; translation (..., 3), rotation (..., 3, 3) -> (..., 6, 3)."""
        t = np.asarray(translation, float)
        R = np.asarray(rotation, float)
        rp = np.einsum("...jk,ik->...ij", R, self.top_anchors)
        return t[..., None, :] + rp - self.base_anchors

    def leg_jacobian(self, translation: ArrayLike, rotation: ArrayLike) -> np.ndarray:
        """(6, 6) dL/d(v, omega) of one pose, both in the world frame (closed form: row i is
        [u_i, (R p_i) x u_i] with u_i the leg's unit vector; tiltmpc.platform.kinematics has the
        same from Pinocchio's frame Jacobians)."""
        l = self.leg_vectors(translation, rotation)
        u = l / np.linalg.norm(l, axis=-1, keepdims=True)
        rp = np.einsum("jk,ik->ij", np.asarray(rotation, float), self.top_anchors)
        return np.hstack([u, np.cross(rp, u)])

    def home_condition(self) -> float:
        """Condition number of [J_v, J_omega / r_top] at home (unit-free; 1 is ideal)."""
        J = self.leg_jacobian(self.home_translation, np.eye(3))
        J[:, 3:] /= self.top_radius
        return float(np.linalg.cond(J))

    def cone_angles(self, translation: ArrayLike, rotation: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(base, top) joint cone angles [rad], (..., 6): each leg against the base normal and
        against the plate normal R e_z."""
        R = np.asarray(rotation, float)
        l = self.leg_vectors(translation, R)
        u = l / np.linalg.norm(l, axis=-1, keepdims=True)
        base = np.arccos(np.clip(u[..., 2], -1, 1))
        top = np.arccos(np.clip(np.einsum("...ij,...j->...i", u, R[..., :, 2]), -1, 1))
        return base, top

    def leg_lengths(self, translation: ArrayLike, rotation: ArrayLike) -> np.ndarray:
        return np.linalg.norm(self.leg_vectors(translation, rotation), axis=-1)

    def leg_lengths_tilt(self, theta: ArrayLike, axis: str = "roll") -> np.ndarray:
        """(N, 6) leg lengths for a pure tilt about the platform centre at home height."""
        R = tilt_rotation(np.atleast_1d(np.asarray(theta, float)), axis)
        return self.leg_lengths(np.broadcast_to(self.home_translation, R.shape[:-2] + (3,)), R)

    def tilt_range(self, axis: str = "roll") -> tuple[float, float]:
        """Largest (negative, positive) pure tilt about ``axis`` the stroke and the joint cones
        allow [rad] (a rig whose cones bind first was fitted and driven past them); the cones with
        ``CONE_MARGIN`` to spare, which the jerk-limited execution's overshoot at the edge uses."""
        return self._memo(("tilt_range", axis), lambda: (-self._tilt_limit(axis, -1.0), self._tilt_limit(axis, 1.0)))

    def cone_tilt_range(self, axis: str = "roll") -> tuple[float, float]:
        """As :meth:`tilt_range`, the joint cones alone [rad]."""
        return self._memo(("cone_tilt_range", axis),
                          lambda: (-self._tilt_limit(axis, -1.0, True), self._tilt_limit(axis, 1.0, True)))

    def _tilt_limit(self, axis: str, sign: float, cones_only: bool = False) -> float:
        def ok(th):
            R = tilt_rotation(np.atleast_1d(sign * th), axis)[0]
            base, top = self.cone_angles(self.home_translation, R)
            if max(base.max(), top.max()) > self.max_cone_angle - CONE_MARGIN:
                return False
            L = self.leg_lengths(self.home_translation, R)
            return cones_only or bool(np.all(L >= self.leg_min) and np.all(L <= self.leg_max))
        lo, hi = 0.0, math.radians(60)
        if ok(hi):
            return hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        return lo

    def check_tilt(self, t: ArrayLike, theta: ArrayLike, axis: str = "roll") -> None:
        """Raise :class:`WorkspaceError` naming leg, time and excess if any tilt leaves the stroke
        or puts a joint past its cone angle."""
        theta = np.atleast_1d(theta)
        hint = lambda k: f" (tilt {math.degrees(float(theta[k])):.2f} deg); lower max_tilt_deg or the input scale"  # noqa: E731
        check_stroke(self.leg_lengths_tilt(theta, axis), self, t, hint=hint)
        R = tilt_rotation(theta, axis)
        base, top = self.cone_angles(np.broadcast_to(self.home_translation, R.shape[:-2] + (3,)), R)
        check_cones(base, top, self, t, hint=hint)


STROKE_TOL = 1e-9   # [m] (and m/s) an excess this small is round-off of exact arithmetic, not a violation


def check_stroke(lengths: ArrayLike, geometry: PlatformGeometry, times: ArrayLike | None = None, *, name: str = "length", where=None,
                 hint: str | None = None) -> None:
    """Raise :class:`WorkspaceError` for the worst leg of ``lengths`` ((6,) or (n, 6) [m]) outside
    the stroke [leg_min, leg_max] by more than :data:`STROKE_TOL` (a non-finite length counts
    as outside).  The message names the leg, its ``name`` ("length", "target length"), the time
    (``times[k]`` [s] when given), the stroke and the excess in mm; ``where(k)`` prefixes it (e.g.
    ``"setpoint 5: "``) and ``hint`` (a string, or a function of k) ends it."""
    L = np.atleast_2d(np.asarray(lengths, float))
    lo, hi = geometry.leg_min, geometry.leg_max
    if L.size and lo - STROKE_TOL <= L.min() and L.max() <= hi + STROKE_TOL:   # NaN fails both
        return
    excess = np.where(np.isfinite(L), np.maximum(L - hi, lo - L), np.inf)
    k, i = np.unravel_index(np.argmax(excess), excess.shape)
    if excess[k, i] <= STROKE_TOL:
        return
    tk = None if times is None else float(np.atleast_1d(times)[k])
    at = "" if tk is None else f" at t = {tk:.3f} s"
    end = hint(k) if callable(hint) else (hint or "")
    raise WorkspaceError(f"{where(k) if where else ''}leg {i + 1} {name} {L[k, i]:.4f} m{at} is outside its "
                         f"stroke [{lo:.4f}, {hi:.4f}] m by {excess[k, i] * 1000:.1f} mm{end}",
                         leg=int(i + 1), value=float(L[k, i]), lower=lo, upper=hi, time=tk)


CONE_TOL = 1e-9   # [rad] an excess this small is round-off, not a joint past its cone


def check_cones(base: ArrayLike, top: ArrayLike, geometry: PlatformGeometry, times: ArrayLike | None = None, *,
                hint=None) -> None:
    """Raise :class:`WorkspaceError` for the worst joint of ``base`` / ``top`` cone angles ((6,) or
    (n, 6) [rad], :meth:`PlatformGeometry.cone_angles`) past ``max_cone_angle`` by more than
    :data:`CONE_TOL`, naming the leg, the joint, the time and both angles in degrees."""
    cap = geometry.max_cone_angle
    for joint, ang in (("base", base), ("top", top)):
        A = np.atleast_2d(np.asarray(ang, float))
        bad = np.where(np.isfinite(A), A, np.inf)
        k, i = np.unravel_index(np.argmax(bad), bad.shape)
        if bad[k, i] > cap + CONE_TOL:
            tk = None if times is None else float(np.atleast_1d(times)[k])
            at = "" if tk is None else f" at t = {tk:.3f} s"
            end = hint(k) if callable(hint) else (hint or "")
            raise WorkspaceError(f"leg {i + 1} {joint} joint cone angle {math.degrees(A[k, i]):.2f} deg{at} exceeds "
                                 f"max_cone_angle {math.degrees(cap):.2f} deg{end}", leg=int(i + 1),
                                 value=float(A[k, i]), lower=0.0, upper=cap, time=tk)


def check_leg_speed(velocities: ArrayLike, max_speed: float, times: ArrayLike | None = None, *, where=None, hint: str | None = None) -> None:
    """Raise :class:`WorkspaceError` for the fastest leg of ``velocities`` ((6,) or (n, 6) [m/s])
    above ``max_speed`` [m/s] by more than :data:`STROKE_TOL` (non-finite counts as too fast)."""
    V = np.atleast_2d(np.asarray(velocities, float))
    if V.size and np.abs(V).max() <= max_speed + STROKE_TOL:      # NaN fails it
        return
    over = np.where(np.isfinite(V), np.abs(V) - max_speed, np.inf)
    k, i = np.unravel_index(np.argmax(over), over.shape)
    if over[k, i] <= STROKE_TOL:
        return
    tk = None if times is None else float(np.atleast_1d(times)[k])
    at = "" if tk is None else f" at t = {tk:.3f} s"
    raise WorkspaceError(f"{where(k) if where else ''}leg {i + 1} speed {abs(V[k, i]):.4f} m/s{at} exceeds "
                         f"max_leg_speed {max_speed:.4f} m/s by {over[k, i]:.4f} m/s{hint or ''}",
                         leg=int(i + 1), value=float(V[k, i]), lower=-max_speed, upper=max_speed, time=tk)


def tilt_rotation(theta: ArrayLike, axis: str = "roll") -> np.ndarray:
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


def leg_lengths_and_slopes(geometry: PlatformGeometry, theta: ArrayLike, axis: str = "roll", terms=None):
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


def _exp3(w) -> np.ndarray:
    """(N, 3, 3) rotation matrices exp([w]x) of N rotation vectors (Rodrigues, [w]x^2 = w w^T - |w|^2 I)."""
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    small = th < 1e-6
    a = np.where(small, 1.0 - th2 / 6, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5 - th2 / 24, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    E = b[:, None, None] * (w[:, :, None] * w[:, None, :])
    d = 1.0 - b * th2
    E[:, 0, 0] += d
    E[:, 1, 1] += d
    E[:, 2, 2] += d
    E[:, 0, 1] -= a * w[:, 2]
    E[:, 0, 2] += a * w[:, 1]
    E[:, 1, 2] -= a * w[:, 0]
    E[:, 1, 0] += a * w[:, 2]
    E[:, 2, 0] -= a * w[:, 1]
    E[:, 2, 1] += a * w[:, 0]
    return E


def _legs(geometry: PlatformGeometry, t: ArrayLike, R: ArrayLike):
    """(leg vectors (N, 6, 3), lengths (N, 6)) of N poses: l_i = t + R p_i - b_i."""
    l = np.matmul(geometry.top_anchors[None], R.transpose(0, 2, 1)) + (t[:, None, :] - geometry.base_anchors)
    return l, np.sqrt(np.einsum("nij,nij->ni", l, l))


def leg_jacobian_local_batch(geometry: PlatformGeometry, rotations: ArrayLike, unit_legs) -> np.ndarray:
    """(N, 6, 6) d L / d (v_local, omega_local) of N poses (the plate's own-frame twist): the anchor
    moves by R (v + omega x p_i), so row i is ((R^T u_i)^T, (p_i x R^T u_i)^T)."""
    ul = np.matmul(unit_legs, rotations)                          # rows R^T u_i
    out = np.empty(ul.shape[:2] + (6,))
    out[..., :3] = ul
    p = geometry.top_anchors
    out[..., 3] = p[:, 1] * ul[..., 2] - p[:, 2] * ul[..., 1]
    out[..., 4] = p[:, 2] * ul[..., 0] - p[:, 0] * ul[..., 2]
    out[..., 5] = p[:, 0] * ul[..., 1] - p[:, 1] * ul[..., 0]
    return out


def forward_kinematics_batch(geometry: PlatformGeometry, lengths: ArrayLike, translations: ArrayLike, rotations: ArrayLike,
                             tol: float = 1e-12, max_iter: int = 25, block: int = 1):
    """Poses of N leg-length sets, all at once (the vectorised twin of
    :func:`tiltmpc.platform.kinematics.forward_kinematics`, held equal in tests).

    ``translations`` (N, 3) / ``rotations`` (N, 3, 3) are starting guesses near the solution (the
    commanded poses).  Chord Newton: each step solves J0 dq = L(q) - L with J0 the leg Jacobian at
    the guess of every ``block``-th pose (N / block inverses instead of N solves per step; the
    contraction |1 - J0^-1 J| is the small pose change across a block), then t -= R dv,
    R <- R exp(-[dw]x), on the poses still above ``tol``.  Returns (translations, rotations, J_local (N, 6, 6) at the solution);
    raises SolverError if the worst residual is above ``tol`` [m] after ``max_iter`` steps.
    """
    from tiltmpc.errors import SolverError

    L = np.asarray(lengths, float)
    t = np.array(translations, float)
    R = np.array(rotations, float)
    if len(L) == 0:
        return t, R, np.zeros((0, 6, 6)), np.zeros((0, 6, 6))
    l, Ln = _legs(geometry, t, R)
    pick = np.arange(0, len(L), block)
    Jinv = np.linalg.inv(leg_jacobian_local_batch(geometry, R[pick], l[pick] / Ln[pick, :, None]))
    Jinv = np.repeat(Jinv, block, axis=0)[:len(L)]
    res, act = np.inf, np.arange(len(L))          # the poses still above tol (most converge early)
    for _ in range(max_iter):
        r = Ln[act] - L[act]
        worst = np.max(np.abs(r), axis=1)
        res = float(np.max(worst))
        if res <= tol:
            return t, R, leg_jacobian_local_batch(geometry, R, l / Ln[..., None]), Jinv
        act, r = act[worst > tol], r[worst > tol]
        dq = np.einsum("nij,nj->ni", Jinv[act], r)
        Ra = R[act]
        t[act] -= np.matmul(Ra, dq[:, :3, None])[..., 0]
        R[act] = np.matmul(Ra, _exp3(-dq[:, 3:]))
        l[act], Ln[act] = _legs(geometry, t[act], R[act])
    raise SolverError(f"batched forward kinematics did not converge: residual {res:.3g} m > {tol:.3g} m after "
                      f"{max_iter} iterations", status="max_iter", stats={"residual_m": res})
