"""Causal predictors of the coming acceleration: what a controller without preview assumes.

A live driver knows the car's acceleration only up to now, ``a(s), s <= t``.  The MPC needs a
reference over its horizon, ``a(t + tau)`` for ``tau = dt .. N dt``; a predictor makes it from the
past alone (every function here reads samples with ``s <= t`` only)::

    hold   a(t + tau) = a(t)                                   (the current value held)
    decay  a(t + tau) = a(t) exp(-tau / T)                     (the manoeuvre assumed to end)
    trend  a(t + tau) = a(t) + s T (1 - exp(-tau / T))         (a damped trend: the slope s of a
                                                               least-squares line over the last
                                                               ``fit_s`` seconds, fading in T)
    ar     a(t + tau) from an AR(p) model of the increments, least-squares fitted on the last
           ``ar_window_s`` seconds (resampled at the controller period) and iterated forward (an
           unstable fit has its roots pulled onto the unit circle, so no forecast grows)

``a(t)`` itself is the last known value (the line's value at t for ``trend``, which also filters
measurement noise).  The trend ramp is bounded by ``T s``: a slope that lasts is followed, a
transient slope is not extrapolated far.  Units SI: s, m/s^2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import ProblemError

PREDICTORS = ("hold", "decay", "trend", "ar")
#: T [s] per kind, chosen on the held-out manoeuvres of benchmarks/bench_causal.py: a driving
#: manoeuvre's slope lasts (an exit ramps to zero), so the trend fades slowly; decay ends in 2 s
DEFAULT_TAU_S = {"decay": 2.0, "trend": 8.0}


@dataclass(frozen=True)
class Predictor:
    """How the reference is continued past what is known (see the module docstring)."""

    kind: str = "trend"
    tau_s: float | None = None  # [s] T of decay / trend; None: DEFAULT_TAU_S of the kind
    fit_s: float = 0.08         # [s] window of the trend's least-squares line
    ar_order: int = 4           # p of the AR model
    ar_window_s: float = 10.0   # [s] history the AR model is fitted on

    def __post_init__(self):
        if self.kind not in PREDICTORS:
            raise ProblemError(f"settings.mpc_predictor = {self.kind!r} must be one of {PREDICTORS}")
        if self.tau_s is None:
            object.__setattr__(self, "tau_s", DEFAULT_TAU_S.get(self.kind, 2.0))
        for key in ("tau_s", "fit_s", "ar_window_s"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ProblemError(f"predictor {key} = {v!r} s must be a positive number of seconds")
        if not (isinstance(self.ar_order, int) and 1 <= self.ar_order <= 20):
            raise ProblemError(f"predictor ar_order = {self.ar_order!r} must be an integer in [1, 20]")

    def predict(self, t: ArrayLike, a: ArrayLike, t_now: float, tau, dt: float) -> np.ndarray:
        """a(t_now + tau) [m/s^2] from the samples ``(t, a)`` with ``t <= t_now`` (later ones are
        ignored); ``tau`` [s] > 0 are the offsets wanted, ``dt`` the controller period [s]."""
        t = np.asarray(t, float)
        a = np.asarray(a, float)
        m = int(np.searchsorted(t, t_now + 1e-9, side="right"))
        tau = np.asarray(tau, float)
        if m == 0:
            return np.full(tau.shape, float(a[0]) if a.size else 0.0)
        t, a = t[:m], a[:m]
        a_now = float(np.interp(t_now, t, a))
        if self.kind == "hold" or m < 3:
            return np.full(tau.shape, a_now)
        if self.kind == "decay":
            return a_now * np.exp(-tau / self.tau_s)
        if self.kind == "trend":
            level, slope = _line(t, a, t_now, self.fit_s)
            return level + slope * self.tau_s * (1.0 - np.exp(-tau / self.tau_s))
        return _ar_forecast(t, a, t_now, tau, dt, self.ar_order, self.ar_window_s, a_now)


def _line(t: ArrayLike, a: ArrayLike, t_now: float, window: float) -> tuple[float, float]:
    """(value at t_now, slope) of the least-squares line through the samples of the last ``window`` s."""
    k = int(np.searchsorted(t, t_now - window - 1e-9, side="left"))
    tw, aw = t[k:], a[k:]
    if tw.size < 2 or tw[-1] - tw[0] <= 0:
        return float(a[-1]), 0.0
    x = tw - t_now
    xm, am = x.mean(), aw.mean()
    sxx = float(np.sum((x - xm) ** 2))
    slope = float(np.sum((x - xm) * (aw - am)) / sxx) if sxx > 0 else 0.0
    return am - slope * xm, slope


def _ar_forecast(t: ArrayLike, a: ArrayLike, t_now: float, tau, dt: float, p: int, window: float, a_now: float) -> np.ndarray:
    """Iterate an AR(p) model of the increments d_k = a_k - a_(k-1) (sampled every ``dt``)."""
    grid = t_now - dt * np.arange(int(window / dt), -1, -1)
    grid = grid[grid >= t[0]]
    if grid.size < 3 * p + 2:
        return np.full(np.shape(tau), a_now)
    x = np.interp(grid, t, a)
    d = np.diff(x)
    rows = np.array([d[i - p:i][::-1] for i in range(p, d.size)])
    coef, *_ = np.linalg.lstsq(rows, d[p:], rcond=None)
    rho = float(np.max(np.abs(np.roots(np.concatenate([[1.0], -coef])))))
    if rho > 1.0:                            # unstable: the increments would grow; z -> z / rho puts
        coef = coef * rho ** -np.arange(1.0, p + 1.0)   # every root on or inside the unit circle
    hist = list(d[-p:][::-1])
    steps = int(math.ceil(float(np.max(tau)) / dt - 1e-9))
    level, out = x[-1], [x[-1]]
    for _ in range(steps):
        nxt = float(np.dot(coef, hist))
        hist = [nxt] + hist[:-1]
        level += nxt
        out.append(level)
    return np.interp(tau, dt * np.arange(steps + 1), np.array(out))
