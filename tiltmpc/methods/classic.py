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


def channel_for(problem: Problem, omega_n: float) -> ClassicChannel:
    """The channel under a problem's caps: tilt cap and stroke as the tilt interval, rate, accel."""
    lo, hi = problem.platform.tilt_range(problem.axis)
    lim = problem.limits
    return ClassicChannel(omega_n=float(omega_n), max_rate=lim.max_rate, max_accel=lim.max_accel,
                          tilt_lo=max(-lim.max_tilt, lo), tilt_hi=min(lim.max_tilt, hi))


def fit_classic(problem: Problem, sweep=OMEGA_N_SWEEP):
    """``solve(problem, "classic")``: the channel at the swept natural frequency of lowest RMS error."""

    t0 = time.perf_counter()
    sig = problem.signal
    wns = np.asarray(sweep, float)
    ch = channel_for(problem, float(wns[0]))
    th, om, al = channel_trajectories(sig.t, sig.a, ch, wns, problem.r)
    err = G * np.sin(th) + problem.r * al - sig.a[None, :]
    rms = np.sqrt(np.mean(err ** 2, axis=1))
    best = int(np.argmin(rms))
    traj = TiltTrajectory(t=sig.t, theta=th[best], omega=om[best], alpha=al[best], r=problem.r, axis=problem.axis)
    warns = []
    if best in (0, wns.size - 1):
        warns.append(f"classic: the best natural frequency {wns[best]:.3g} rad/s is at the end of the sweep "
                     f"[{wns[0]:.3g}, {wns[-1]:.3g}] rad/s")
    details = ClassicDetails(omega_n_rad_s=float(wns[best]), zeta=ch.zeta,
                             sweep_rms_g=tuple(float(x / G) for x in rms))
    return finish(problem, "classic", "optimal", traj, solve_time_s=time.perf_counter() - t0,
                  iterations=int(wns.size), warnings=warns, details=details)
