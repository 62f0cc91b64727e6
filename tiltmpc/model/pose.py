"""The platform pose with two tilt axes and translation, and its rigid-body cue at the head.

Pose (ISO 8855 axes: x forward, y left, z up) = the top-plate centre's offset from home
(surge x, sway y; heave stays at home) and the rotation ``R = Ry(pitch) Rx(roll)`` (yaw 0).
Positive roll raises the left side; positive pitch lowers the nose.

Rigid-body cue (``cue_model = "rigid-body"``): the specific force an accelerometer at the head,
``h`` above the plate centre along the plate normal (physical, positive above), measures in the
plate frame::

    p_head = p + R (0, 0, h),    f = R^T (p_head'' + g e_z)

With the body angular velocity w_b = (roll', pitch' cos(roll), -pitch' sin(roll)) and its
derivative a_b, ``R^T (R e_z)'' = a_b x e_z + w_b x (w_b x e_z)``, so, with (x'', y'') the plate
centre's acceleration::

    f_x = cos(pitch) x'' - g sin(pitch) + h (pitch'' cos(roll) - 2 roll' pitch' sin(roll))
    f_y = sin(pitch) sin(roll) x'' + cos(roll) y'' + g cos(pitch) sin(roll)
          - h (roll'' + pitch'^2 sin(roll) cos(roll))
    f_z = sin(pitch) cos(roll) x'' - sin(roll) y'' + g cos(pitch) cos(roll)
          - h (roll'^2 + pitch'^2 cos(roll)^2)

lateral = f_y, longitudinal = f_x.  One axis without translation: f_y = g sin(roll) - h roll'',
the thesis' Eq. 4 (``+ r theta''``, :mod:`tiltmpc.model.cue`) with r = -h.  All SI.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import ProblemError
from tiltmpc.units import G
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry

MOTIONS = ("tilt", "tilt+translation")
CUE_MODELS = ("eq4", "rigid-body")
COORDINATES = ("roll", "pitch", "surge", "sway")


def check_choice(value: str, choices: tuple, what: str) -> str:
    """``value`` if it is one of ``choices``, else a ProblemError naming them."""
    if value not in choices:
        raise ProblemError(f"{what} = {value!r} is not one of {list(choices)}")
    return value


def pose_rotation(roll, pitch) -> np.ndarray:
    """(..., 3, 3) plate-to-base rotations R = Ry(pitch) Rx(roll)."""
    r, p = np.asarray(roll, float), np.asarray(pitch, float)
    cr, sr, cp, sp = np.cos(r), np.sin(r), np.cos(p), np.sin(p)
    z = np.zeros_like(cr + cp)
    rows = [[cp + z, sp * sr, sp * cr], [z, cr + z, -sr + z], [-sp + z, cp * sr, cp * cr]]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def rigid_body_cue(roll, roll_rate, roll_accel, pitch, pitch_rate, pitch_accel, surge_accel, sway_accel,
                   head_height: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f_x, f_y, f_z) [m/s^2]: the specific force at the head in the plate frame (module doc)."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    h, xa, ya = head_height, surge_accel, sway_accel
    fx = cp * xa - G * sp + h * (pitch_accel * cr - 2 * roll_rate * pitch_rate * sr)
    fy = sp * sr * xa + cr * ya + G * cp * sr - h * (roll_accel + pitch_rate ** 2 * sr * cr)
    fz = sp * cr * xa - sr * ya + G * cp * cr - h * (roll_rate ** 2 + (pitch_rate * cr) ** 2)
    return fx, fy, fz


@dataclass(frozen=True)
class PoseTrajectory:
    """A pose history on a uniform grid (SI): angles [rad], rates [rad/s], angular accelerations
    [rad/s^2], offsets [m], their rates [m/s] and accelerations [m/s^2]; zeros where a coordinate
    is inactive.  ``head_height`` is h of the rigid-body cue [m] (physical, positive above).

    It reads like a :class:`tiltmpc.model.cue.TiltTrajectory` of the problem's channel ``axis``:
    with ``"roll"`` (lateral, the default) ``theta``, ``omega``, ``alpha`` are the roll and ``a_cue``
    is f_y, the sway's contribution included; with ``"pitch"`` (a longitudinal-only problem) they are
    -pitch (the one-axis pitch tilt's sign: positive renders a forward cue) and ``a_cue`` is f_x, the
    surge's contribution included.  So the one-axis reports apply; ``a_cue_long`` is f_x.  The
    accelerations are the sample values of the jerk-driven states (not cell means).
    """

    t: np.ndarray
    roll: np.ndarray
    roll_rate: np.ndarray
    roll_accel: np.ndarray
    pitch: np.ndarray
    pitch_rate: np.ndarray
    pitch_accel: np.ndarray
    surge: np.ndarray
    surge_rate: np.ndarray
    surge_accel: np.ndarray
    sway: np.ndarray
    sway_rate: np.ndarray
    sway_accel: np.ndarray
    head_height: float
    jerk: tuple = ()          # per coordinate of COORDINATES: (N - 1,) jerks of each interval, or None
    axis: str = "roll"        # the channel theta/omega/alpha/a_cue read along: "roll" (lateral) or "pitch"

    def __post_init__(self):
        check_choice(self.axis, ("roll", "pitch"), "PoseTrajectory axis")

    @property
    def theta(self) -> np.ndarray:
        return self.roll if self.axis == "roll" else -self.pitch

    @property
    def omega(self) -> np.ndarray:
        return self.roll_rate if self.axis == "roll" else -self.pitch_rate

    @property
    def alpha(self) -> np.ndarray:
        return self.roll_accel if self.axis == "roll" else -self.pitch_accel

    @property
    def r(self) -> float:
        """Eq. 4's signed lever of the one-axis view (the rigid-body cue is Eq. 4 with r = -h)."""
        return -self.head_height

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.0

    def specific_force(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return rigid_body_cue(self.roll, self.roll_rate, self.roll_accel, self.pitch, self.pitch_rate,
                              self.pitch_accel, self.surge_accel, self.sway_accel, self.head_height)

    @property
    def a_cue(self) -> np.ndarray:
        """The cue along ``axis`` [m/s^2]: lateral f_y (roll), longitudinal f_x (pitch)."""
        return self.specific_force()[1 if self.axis == "roll" else 0]

    @property
    def a_cue_long(self) -> np.ndarray:
        """Longitudinal cue f_x [m/s^2]."""
        return self.specific_force()[0]

    def rotations(self) -> np.ndarray:
        return pose_rotation(self.roll, self.pitch)

    def offsets(self) -> np.ndarray:
        """(N, 3) plate-centre offsets from home [m] (heave 0)."""
        return np.stack([self.surge, self.sway, np.zeros_like(self.surge)], axis=1)

    def leg_lengths(self, geometry: PlatformGeometry) -> np.ndarray:
        """(N, 6) exact leg lengths [m] of every pose (closed form of tiltmpc.model.geometry)."""
        return geometry.leg_lengths(self.offsets() + geometry.home_translation, self.rotations())

    def coordinate(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(value, rate, acceleration) of one of :data:`COORDINATES`."""
        return getattr(self, name), getattr(self, f"{name}_rate"), getattr(self, f"{name}_accel")

    def at(self, times: ArrayLike) -> dict:
        """Each coordinate's (value, rate, acceleration) at ``times`` inside the grid: the exact
        triple integrator of the interval's jerk (``jerk``), else cubic Hermite on (value, rate)
        with the acceleration interpolated."""
        tq = np.asarray(times, float)
        k = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, self.t.size - 2)
        tau = tq - self.t[k]
        out = {}
        h = self.dt
        s = tau / h
        for i, name in enumerate(COORDINATES):
            q, v, a = self.coordinate(name)
            if self.jerk and self.jerk[i] is not None:
                u = self.jerk[i][k]
                out[name] = (q[k] + v[k] * tau + a[k] * tau ** 2 / 2 + u * tau ** 3 / 6,
                             v[k] + a[k] * tau + u * tau ** 2 / 2, a[k] + u * tau)
                continue
            # samples of another motion (trapezoid rates: corners inside the cells, cell-mean
            # accelerations): value and rate continuous across the samples
            q0, q1, v0, v1 = q[k], q[k + 1], v[k], v[k + 1]
            val = (2 * s ** 3 - 3 * s ** 2 + 1) * q0 + (s ** 3 - 2 * s ** 2 + s) * h * v0 \
                + (3 * s ** 2 - 2 * s ** 3) * q1 + (s ** 3 - s ** 2) * h * v1
            rate = (6 * s ** 2 - 6 * s) * (q0 - q1) / h + (3 * s ** 2 - 4 * s + 1) * v0 + (3 * s ** 2 - 2 * s) * v1
            out[name] = (val, rate, a[k] + (a[k + 1] - a[k]) * s)
        return out


def leg_acceleration_terms(geometry: PlatformGeometry, q, v, a, cos=np.cos, sin=np.sin, sqrt=np.sqrt) -> list:
    """The six exact leg accelerations L_i'' [m/s^2] of pose histories, one expression per leg: ``q``,
    ``v``, ``a`` = (roll, pitch, surge, sway) values, rates and accelerations (arrays of one shape, or
    any algebra with ``cos``/``sin``/``sqrt``: casadi rows for the fit).  With u = Rx(roll) p_i,
    R p_i = Ry(pitch) u, so (R p_i)' = Ry w1 and (R p_i)'' = Ry w2 with::

        w1 = (p' u_z, -r' u_z, -p' u_x + r' u_y)
        w2 = (p'' u_z - p'^2 u_x + 2 p' r' u_y, -r'' u_z - r'^2 u_y, -p'' u_x + r'' u_y - (p'^2 + r'^2) u_z)

    l = t + R p_i - b_i, l' = (x', y', 0) + Ry w1, l'' = (x'', y'', 0) + Ry w2, and
    L'' = (|l'|^2 + l . l'' - (l . l' / L)^2) / L."""
    top, base = np.asarray(geometry.top_anchors, float), np.asarray(geometry.base_anchors, float)
    if cos is np.cos:       # numpy: all six legs in one broadcast (legs on a new last axis)
        q, v, a = ([np.asarray(c, float)[..., None] for c in x] for x in (q, v, a))
        L = _leg_acceleration(top.T, base.T, geometry.home_height, q, v, a, cos, sin, sqrt)
        return [L[..., i] for i in range(len(top))]
    return [_leg_acceleration(pt, pb, geometry.home_height, q, v, a, cos, sin, sqrt) for pt, pb in zip(top, base)]


def _leg_acceleration(top, base, h0, q, v, a, cos, sin, sqrt):
    """L'' of the leg(s) with top anchor(s) ``top`` = (px, py, pz) and base anchor(s) ``base`` (the
    formula of :func:`leg_acceleration_terms`; numpy broadcasting or casadi)."""
    (r, p, x, y), (rd, pd, xd, yd), (rdd, pdd, xdd, ydd) = q, v, a
    cr, sr, cp, sp = cos(r), sin(r), cos(p), sin(p)

    def ry(wx, wy, wz):
        return cp * wx + sp * wz, wy, -sp * wx + cp * wz

    (px, py, pz), (bx, by, bz) = top, base
    ux, uy, uz = px, cr * py - sr * pz, sr * py + cr * pz
    w1 = ry(pd * uz, -rd * uz, -pd * ux + rd * uy)
    w2 = ry(pdd * uz - pd ** 2 * ux + 2 * pd * rd * uy, -rdd * uz - rd ** 2 * uy,
            -pdd * ux + rdd * uy - (pd ** 2 + rd ** 2) * uz)
    rp = ry(ux, uy, uz)
    l = (x + rp[0] - bx, y + rp[1] - by, h0 + rp[2] - bz)
    ld = (xd + w1[0], yd + w1[1], w1[2])
    ldd = (xdd + w2[0], ydd + w2[1], w2[2])
    L = sqrt(l[0] ** 2 + l[1] ** 2 + l[2] ** 2)
    dot = l[0] * ld[0] + l[1] * ld[1] + l[2] * ld[2]
    return (ld[0] ** 2 + ld[1] ** 2 + ld[2] ** 2 + l[0] * ldd[0] + l[1] * ldd[1] + l[2] * ldd[2]
            - (dot / L) ** 2) / L


def world_angular_velocity(roll, roll_rate, pitch, pitch_rate) -> np.ndarray:
    """(N, 3) angular velocity in the base frame [rad/s] of R = Ry(pitch) Rx(roll):
    w = pitch' e_y + Ry(pitch) roll' e_x."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    return np.stack([roll_rate * cp, pitch_rate + 0 * roll, -roll_rate * sp], axis=1)


#: the state entries the rigid-body cue depends on, in the order of :func:`rigid_body_cue_gradient`
CUE_STATE = ("roll", "roll_rate", "roll_accel", "pitch", "pitch_rate", "pitch_accel", "surge_accel",
             "sway_accel")


def rigid_body_cue_gradient(roll, roll_rate, roll_accel, pitch, pitch_rate, pitch_accel, surge_accel, sway_accel,
                            head_height: float) -> tuple[np.ndarray, np.ndarray]:
    """(d f_x / d s, d f_y / d s), each (..., 8): the partial derivatives of :func:`rigid_body_cue`
    with respect to the state s in :data:`CUE_STATE` order (SI; used to linearise the cue)."""
    args = np.broadcast_arrays(*(np.asarray(v, float) for v in (roll, roll_rate, roll_accel, pitch, pitch_rate,
                                                                   pitch_accel, surge_accel, sway_accel)))
    r, rr, _, p, pr, pa, xa, ya = args
    cr, sr, cp, sp = np.cos(r), np.sin(r), np.cos(p), np.sin(p)
    h = head_height
    gx, gy = np.zeros(r.shape + (8,)), np.zeros(r.shape + (8,))
    gx[..., 0] = h * (-pa * sr - 2 * rr * pr * cr)
    gx[..., 1] = -2 * h * pr * sr
    gx[..., 3] = -sp * xa - G * cp
    gx[..., 4] = -2 * h * rr * sr
    gx[..., 5] = h * cr
    gx[..., 6] = cp
    gy[..., 0] = sp * cr * xa - sr * ya + G * cp * cr - h * pr ** 2 * (cr * cr - sr * sr)
    gy[..., 2] = -h
    gy[..., 3] = cp * sr * xa - G * sp * sr
    gy[..., 4] = -2 * h * pr * sr * cr
    gy[..., 6] = sp * sr
    gy[..., 7] = cr
    return gx, gy


def pose_legs_and_jacobian(geometry: PlatformGeometry, roll, pitch, surge, sway) -> tuple[np.ndarray, np.ndarray]:
    """Exact leg lengths L (N, 6) [m] of the poses and their Jacobian dL/d(roll, pitch, surge, sway)
    (N, 6, 4) [m/rad, m/rad, -, -].  With l_i = t + R p_i - b_i (R = Ry(pitch) Rx(roll), written
    out below), ``dL_i/dq = l_i . (dl_i/dq) / L_i``: dl/dsurge = e_x, dl/dsway = e_y and the
    derivatives of R p_i.  The leg speeds of a motion are ``L' = J q'`` (q' the coordinates' rates)."""
    c = [np.atleast_1d(np.asarray(v, float))[:, None] for v in (roll, pitch, surge, sway)]
    r, p, x, y = c
    (px, py, pz), (bx, by, bz) = geometry.top_anchors.T, geometry.base_anchors.T
    cr, sr, cp, sp = np.cos(r), np.sin(r), np.cos(p), np.sin(p)
    ry, rz = cr * py - sr * pz, sr * py + cr * pz          # Rx p (its y, z)
    lx = x + cp * px + sp * rz - bx
    ly = y + ry - by
    lz = geometry.home_height - sp * px + cp * rz - bz
    L = np.sqrt(lx * lx + ly * ly + lz * lz)
    # d(Rx p)/droll = (0, -rz, ry); d(Ry v)/dpitch with v = Rx p: (-sp vx + cp vz, 0, -cp vx - sp vz)
    d_roll = (lx * sp * ry - ly * rz + lz * cp * ry) / L
    d_pitch = (lx * (-sp * px + cp * rz) + lz * (-cp * px - sp * rz)) / L
    return L, np.stack([d_roll, d_pitch, lx / L, ly / L], axis=-1)
