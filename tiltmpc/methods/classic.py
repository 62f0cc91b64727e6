"""The classical tilt-coordination channel (``solve(problem, "classic")``): the causal peer baseline.

The channel every classical washout carries for sustained specific force::

    f_lp   = H(s) f,    H(s) = wn^2 / (s^2 + 2 zeta wn s + wn^2)     (zeta = 1: no overshoot)
    theta_c = asin(clip(f_lp / g, -1, 1)),  clipped to the tilt interval the caps and the stroke allow
    theta  = rate limiter (|omega| <= max_rate) -> acceleration limiter (|alpha| <= max_accel) of theta_c

The limiter is a braking-curve tracker: each sample the rate it asks for is
``sign(e) min(max_rate, |e| / dt, w_brake(|e|))`` (``e = theta_c - theta``, ``w_brake`` the rate
braking at ``max_accel`` stops from within ``|e|``, one sample of travel included), and the
angular acceleration moving the rate toward it is clipped to ``max_accel``; so the tilt never
overshoots its command (nor the tilt interval) and the rate stays under its cap between samples.
The acceleration is held over each sample (theta piecewise quadratic), as a classical filter running
at the signal's rate would command it.  Every step uses only the input up to now: it is causal.

``wn`` is the channel's one tuning knob.  :func:`fit_classic` sweeps it (``ZETA`` fixed at 1) and
keeps the one with the lowest RMS cue error on the problem -- the *best-tuned* classical channel,
a tuning a lab does once per scenario, so the comparison with the MPC flatters the classical one.
The low-pass starts at steady state on the first sample (the simulator's filter has been running)
while the platform starts at rest at neutral tilt, as every other method does.

Two channels (a longitudinal one as well): a roll channel on the lateral specific force and a pitch
channel on the longitudinal one, as a classical washout carries them, each swept for its own ``wn``
on its one-axis cue, run together as the pose R = Ry(pitch) Rx(roll) (pitch = -theta_pitch, the
one-axis sign) and scored with the full rigid-body cue.  A causal channel cannot rescale its past,
so the stroke is kept by fixed tilt intervals: each axis's one-axis interval scaled by the largest
common s in (0, 1] whose whole box of (roll, pitch) keeps every leg in the stroke
(:func:`tilt_box_scale`); the limiter never leaves its interval, so the pose never leaves the stroke.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import signal as sps

from tiltmpc.model.cue import G, TiltTrajectory
from tiltmpc.errors import ProblemError
from tiltmpc.methods.result import ClassicDetails, finish
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.problem import Problem

ZETA = 1.0
#: natural frequencies swept by :func:`fit_classic` [rad/s] (0.3 rad/s ~ 20 s lag ... 30 rad/s ~ none)
OMEGA_N_SWEEP = tuple(float(x) for x in np.geomspace(0.3, 30.0, 41))


@dataclass(frozen=True)
class ClassicChannel:
    """One classical tilt channel (SI): low-pass natural frequency and damping, and its caps."""

    omega_n: float                 # [rad/s]
    max_rate: float                # [rad/s]
    max_accel: float               # [rad/s^2]
    tilt_lo: float                 # [rad] lowest tilt allowed (tilt cap and stroke)
    tilt_hi: float                 # [rad]
    zeta: float = ZETA

    def __post_init__(self):
        for key in ("omega_n", "max_rate", "max_accel", "zeta"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ProblemError(f"classic channel {key} = {v!r} must be a positive finite number (SI)")
        if not self.tilt_lo < 0 < self.tilt_hi:
            raise ProblemError(f"classic channel tilt interval [{self.tilt_lo!r}, {self.tilt_hi!r}] rad must "
                               "contain 0 rad")


def lowpass2(a: ArrayLike, dt: float, omega_n, zeta: float = ZETA) -> np.ndarray:
    """H(s) = wn^2 / (s^2 + 2 zeta wn s + wn^2) of ``a`` (zero-order hold, exact), started at steady
    state on ``a[0]``; ``omega_n`` may be an array (one row of output per value)."""
    a = np.asarray(a, float)
    wns = np.atleast_1d(np.asarray(omega_n, float))
    out = np.empty((wns.size, a.size))
    for i, wn in enumerate(wns):
        b, den, _ = sps.cont2discrete(([wn * wn], [1.0, 2 * zeta * wn, wn * wn]), dt, method="zoh")
        b = np.atleast_1d(np.squeeze(b))
        zi = sps.lfilter_zi(b, den) * a[0]
        out[i] = sps.lfilter(b, den, a, zi=zi)[0]
    return out if np.ndim(omega_n) else out[0]


def limit_tilt(theta_c, dt: float, max_rate: float, max_accel: float, lo: float, hi: float):
    """Rate- then acceleration-limited tracking of ``theta_c`` (rows: independent channels).

    Returns (theta, omega, accel): tilt and rate at the samples and the acceleration held over
    each sample's interval [t_k, t_k+1) [rad, rad/s, rad/s^2]; the platform starts at rest at 0.
    """
    tc = np.atleast_2d(np.asarray(theta_c, float))
    m, n = tc.shape
    th, om = np.zeros(m), np.zeros(m)
    TH, OM, AL = np.empty((m, n)), np.empty((m, n)), np.empty((m, n))
    for k in range(n):
        TH[:, k], OM[:, k] = th, om
        e = np.clip(tc[:, k], lo, hi) - th
        w_des = np.sign(e) * np.minimum(np.minimum(max_rate, np.abs(e) / dt), _braking_rate(np.abs(e), om * np.sign(e), max_accel, dt))
        al = np.clip((w_des - om) / dt, -max_accel, max_accel)
        # the tilt interval is a hard bound: brake onto it if this sample would cross it
        nxt = th + om * dt + al * dt * dt / 2
        al = np.where(nxt > hi, np.maximum(2 * (hi - th - om * dt) / (dt * dt), -max_accel), al)
        al = np.where(nxt < lo, np.minimum(2 * (lo - th - om * dt) / (dt * dt), max_accel), al)
        AL[:, k] = al
        th = th + om * dt + al * dt * dt / 2
        om = om + al * dt
    if np.ndim(theta_c) == 1:
        return TH[0], OM[0], AL[0]
    return TH, OM, AL


def _braking_rate(e, w_now, a: float, dt: float):
    """Largest rate [rad/s] to ask for now so that braking at ``a`` afterwards stops within ``e``.

    With the acceleration held per sample, reaching w this sample travels (w_now + w) dt / 2 and
    braking from w travels w^2 / (2 a) (plus at most a dt^2 / 2 in the last, partial step):
    w^2 / (2 a) + w dt / 2 = e - w_now dt / 2 - a dt^2 / 2, solved for w >= 0.  ``e`` >= 0 is the
    distance to the target and ``w_now`` the rate toward it [rad/s]."""
    room = np.maximum(2 * e - w_now * dt - a * dt * dt, 0.0)
    h = a * dt / 2
    return np.sqrt(h * h + a * room) - h


def channel_trajectories(t: ArrayLike, a: ArrayLike, channel: ClassicChannel, omega_n=None, r: float = 0.7):
    """(theta, omega, alpha_cell) of the channel on the uniform grid ``t`` for each ``omega_n``.

    ``alpha_cell`` is the mean over [t - dt/2, t + dt/2] (the mean of the two held values), as
    :class:`tiltmpc.model.cue.TiltTrajectory` defines alpha."""
    t = np.asarray(t, float)
    dt = float(t[1] - t[0])
    wns = np.atleast_1d(channel.omega_n if omega_n is None else omega_n)
    f = lowpass2(a, dt, wns, channel.zeta)
    theta_c = np.arcsin(np.clip(f / G, -1.0, 1.0))
    th, om, al = limit_tilt(theta_c, dt, channel.max_rate, channel.max_accel, channel.tilt_lo, channel.tilt_hi)
    al_prev = np.concatenate([np.zeros((al.shape[0], 1)), al[:, :-1]], axis=1)
    return th, om, (al + al_prev) / 2


def channel_for(problem: Problem, omega_n: float, axis: str | None = None, scale: float = 1.0) -> ClassicChannel:
    """The channel under a problem's caps: tilt cap and stroke as the tilt interval (of ``axis``,
    default the problem's, times ``scale``), rate, accel."""
    lo, hi = _interval(problem, problem.axis if axis is None else axis)
    lim = problem.limits
    return ClassicChannel(omega_n=float(omega_n), max_rate=lim.max_rate, max_accel=lim.max_accel,
                          tilt_lo=scale * lo, tilt_hi=scale * hi)


@dataclass(frozen=True)
class _Swept:
    """One channel's sweep: the best run's (theta, omega, alpha), its wn and every wn's RMS [m/s^2]."""

    theta: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    omega_n: float
    rms: np.ndarray
    at_end: bool       # the best wn is an end of the sweep


def _sweep(t, a, channel: ClassicChannel, wns: np.ndarray, r: float) -> _Swept:
    th, om, al = channel_trajectories(t, a, channel, wns, r)
    rms = np.sqrt(np.mean((G * np.sin(th) + r * al - np.asarray(a)[None, :]) ** 2, axis=1))
    best = int(np.argmin(rms))
    return _Swept(th[best], om[best], al[best], float(wns[best]), rms, best in (0, wns.size - 1))


def _end_warning(name: str, s: _Swept, wns: np.ndarray) -> list[str]:
    return [f"classic: the best natural frequency {name}{s.omega_n:.3g} rad/s is at the end of the sweep "
            f"[{wns[0]:.3g}, {wns[-1]:.3g}] rad/s"] if s.at_end else []


def fit_classic(problem: Problem, sweep=OMEGA_N_SWEEP):
    """``solve(problem, "classic")``: the channel at the swept natural frequency of lowest RMS error
    (on two channels a roll and a pitch channel, each swept: module doc)."""
    t0 = time.perf_counter()
    wns = np.asarray(sweep, float)
    if problem.two_channel:
        return _fit_two_channels(problem, wns, t0)
    sig = problem.signal
    ch = channel_for(problem, float(wns[0]))
    s = _sweep(sig.t, sig.a, ch, wns, problem.r)
    traj = TiltTrajectory(t=sig.t, theta=s.theta, omega=s.omega, alpha=s.alpha, r=problem.r, axis=problem.axis)
    details = ClassicDetails(omega_n_rad_s=s.omega_n, zeta=ch.zeta, sweep_rms_g=tuple(float(x / G) for x in s.rms))
    return finish(problem, "classic", "optimal", traj, solve_time_s=time.perf_counter() - t0,
                  iterations=int(wns.size), warnings=_end_warning("", s, wns), details=details)


def tilt_box_scale(problem: Problem, grid: int = 41, steps: int = 40) -> float:
    """Largest s in (0, 1] such that every roll in s [lo_r, hi_r] with every pitch tilt in
    s [lo_p, hi_p] (the one-axis intervals of :func:`channel_for`) keeps every leg in the stroke:
    the exact legs checked on a ``grid`` x ``grid`` lattice of the box (its edges and corners
    included), bisected on s."""
    from tiltmpc.methods.two_tilt import largest_scale
    from tiltmpc.model.pose import pose_legs_and_jacobian

    geo = problem.platform
    (rl, rh), (pl, ph) = (_interval(problem, ax) for ax in ("roll", "pitch"))
    u = np.linspace(0.0, 1.0, grid)
    R, P = np.meshgrid(rl + (rh - rl) * u, pl + (ph - pl) * u)
    z = np.zeros(R.size)

    def inside(s: float) -> bool:
        L, _ = pose_legs_and_jacobian(geo, s * R.ravel(), -s * P.ravel(), z, z)
        return bool(L.min() >= geo.leg_min and L.max() <= geo.leg_max)

    return largest_scale(inside, steps)


def _interval(problem: Problem, axis: str) -> tuple[float, float]:
    lo, hi = problem.platform.tilt_range(axis)
    m = problem.limits.max_tilt
    return max(-m, lo), min(m, hi)


def _fit_two_channels(problem: Problem, wns: np.ndarray, t0: float):
    """Roll on the lateral channel, pitch on the longitudinal one, in the common tilt box (module doc)."""
    from tiltmpc.methods.two_tilt import tilt_pose

    sig = problem.signal
    s = tilt_box_scale(problem)
    r, p = (_sweep(sig.t, a, channel_for(problem, float(wns[0]), axis, s), wns, problem.r)
            for axis, a in (("roll", sig.a), ("pitch", sig.a_long)))
    pose = tilt_pose(sig.t, r, p, problem.head_height)
    warns = _end_warning("", r, wns) + _end_warning("of the pitch ", p, wns)
    if s < 1.0:
        warns.append(f"classic: roll and pitch share the stroke: both tilt intervals scaled by {s:.4g}")
    if problem.settings.motion != "tilt":
        warns.append("classic renders both channels by roll and pitch alone: it has no translation channel")
    details = ClassicDetails(omega_n_rad_s=r.omega_n, zeta=ZETA, sweep_rms_g=tuple(float(x / G) for x in r.rms),
                             pitch_omega_n_rad_s=p.omega_n, pitch_sweep_rms_g=tuple(float(x / G) for x in p.rms),
                             tilt_box_scale=s)
    return finish(problem, "classic", "optimal", pose, solve_time_s=time.perf_counter() - t0,
                  iterations=2 * int(wns.size), warnings=warns, details=details)
