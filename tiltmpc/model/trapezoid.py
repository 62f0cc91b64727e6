"""Trapezoidal angular-velocity profiles, single and segmented, evaluated analytically.

Thesis parameters of one segment (Figure II.5): total time ``T``, acceleration
time ``t_acc``, deceleration time ``t_dec`` (durations, ``t_acc + t_dec <= T``)
and signed peak rate ``omega_max``.  Within a segment the rate ramps linearly
from the rate the segment starts at (the previous segment's end rate; 0 for the
first or after a rest) to ``omega_max`` over ``t_acc``, holds, and ramps to 0
over ``t_dec``; with ``t_dec = 0`` it ends at full rate and the next segment
starts from there.  ``t_acc = 0`` is an instantaneous velocity jump, as the
thesis allowed.

Every profile becomes a :class:`RateProfile`: a piecewise-linear rate through
knots (a repeated knot time is a jump), so the rate is piecewise linear, the
tilt piecewise quadratic and the angular acceleration piecewise constant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.errors import ProblemError

_EPS_T = 1e-9  # [s] times closer than this are one instant


@dataclass(frozen=True)
class Segment:
    """One thesis trapezoid (SI: s, s, s, rad/s); ``t_start`` is when it begins [s]."""

    T: float
    t_acc: float
    t_dec: float
    omega_max: float
    t_start: float | None = None

    def __post_init__(self):
        for key in ("T", "t_acc", "t_dec", "omega_max"):
            if not np.isfinite(getattr(self, key)):
                raise ProblemError(f"trapezoid segment {key} = {getattr(self, key)!r} must be finite")
        if self.T <= 0:
            raise ProblemError(f"trapezoid segment T = {self.T} s must be > 0 s")
        if self.t_acc < 0 or self.t_dec < 0:
            raise ProblemError(f"trapezoid segment t_acc = {self.t_acc} s, t_dec = {self.t_dec} s "
                               "must be >= 0 s")
        if self.t_acc + self.t_dec > self.T * (1 + 1e-9) + _EPS_T:
            raise ProblemError(f"trapezoid segment t_acc + t_dec = {self.t_acc + self.t_dec:.6g} s "
                               f"exceeds T = {self.T:.6g} s")

    def as_dict(self) -> dict:
        d = {"T": self.T, "t_acc": self.t_acc, "t_dec": self.t_dec, "omega_max": self.omega_max}
        if self.t_start is not None:
            d["t_start"] = self.t_start
        return d


@dataclass(frozen=True)
class RateProfile:
    """Piecewise-linear angular rate through knots ``(t[k], omega[k])``; zero outside them.

    ``theta0`` is the tilt before the first knot [rad].
    """

    t: np.ndarray
    omega: np.ndarray
    theta0: float = 0.0

    def __post_init__(self):
        t = np.asarray(self.t, float)
        if t.ndim != 1 or t.size != np.asarray(self.omega).size or t.size == 0:
            raise ProblemError("rate profile needs equally many knot times and rates (at least one)")
        if np.any(np.diff(t) < -_EPS_T):
            raise ProblemError("rate profile knot times must be non-decreasing")

    @cached_property
    def knot_theta(self) -> np.ndarray:
        """Tilt at each knot [rad] (trapezoidal rule is exact for linear rates)."""
        t, w = np.asarray(self.t, float), np.asarray(self.omega, float)
        inc = np.diff(t) * (w[:-1] + w[1:]) / 2
        return self.theta0 + np.concatenate([[0.0], np.cumsum(inc)])

    @cached_property
    def _pieces(self):
        """(knot times, rates, slopes per piece with a trailing 0) for fast evaluation."""
        t, w = np.asarray(self.t, float), np.asarray(self.omega, float)
        dt = np.diff(t)
        slope = np.zeros(t.size)
        ok = dt > _EPS_T
        slope[:-1][ok] = np.diff(w)[ok] / dt[ok]
        return t, w, slope

    def _locate(self, tq: ArrayLike):
        # index k of the last knot with t[k] <= tq (right-continuous at jumps)
        return np.searchsorted(self._pieces[0], tq, side="right") - 1

    def rate(self, tq: ArrayLike) -> np.ndarray:
        t, w, slope = self._pieces
        tq = np.asarray(tq, float)
        k = self._locate(tq)
        inside = (k >= 0) & (k < t.size - 1)
        kk = np.clip(k, 0, t.size - 1)
        return np.where(inside, w[kk] + slope[kk] * (tq - t[kk]), 0.0)

    def tilt(self, tq: ArrayLike) -> np.ndarray:
        t, w, slope = self._pieces
        tq = np.asarray(tq, float)
        th = self.knot_theta
        k = self._locate(tq)
        kk = np.clip(k, 0, t.size - 1)
        last = kk >= t.size - 1
        tau = tq - t[kk]
        val = th[kk] + np.where(last, 0.0, w[kk] * tau + slope[kk] * tau ** 2 / 2)
        return np.where(k < 0, self.theta0, val)

    def mean_accel(self, tq: ArrayLike, dt: float) -> np.ndarray:
        """Mean angular acceleration over [tq - dt/2, tq + dt/2] [rad/s^2]."""
        tq = np.asarray(tq, float)
        return (self.rate(tq + dt / 2) - self.rate(tq - dt / 2)) / dt

    def sample(self, t_grid: ArrayLike, r: float = 0.7, axis: str = "roll") -> TiltTrajectory:
        tg = np.asarray(t_grid, float)
        dt = float(tg[1] - tg[0]) if tg.size > 1 else 1.0
        return TiltTrajectory(t=tg, theta=self.tilt(tg), omega=self.rate(tg),
                              alpha=self.mean_accel(tg, dt), r=r, axis=axis)

    @property
    def end_time(self) -> float:
        return float(self.t[-1])

    def max_slope(self) -> float:
        """Largest |d omega / dt| over the knots; inf when the profile has a jump."""
        t, w = np.asarray(self.t, float), np.asarray(self.omega, float)
        dt, dw = np.diff(t), np.abs(np.diff(w))
        jumps = (dt <= _EPS_T) & (dw > 1e-12)
        if np.any(jumps) or abs(w[0]) > 1e-12 or abs(w[-1]) > 1e-12:
            return float("inf")
        ok = dt > _EPS_T
        return float(np.max(dw[ok] / dt[ok])) if np.any(ok) else 0.0


def tilt_and_mean_accel(t: np.ndarray, w: np.ndarray, theta0: float, tq: np.ndarray,
                        dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Tilt at ``tq`` and mean acceleration over [tq - dt/2, tq + dt/2] of B profiles at once:
    rows of knot times ``t`` and rates ``w`` (B, K), all from the tilt ``theta0`` [rad] — what
    :meth:`RateProfile.tilt` and :meth:`RateProfile.mean_accel` give row by row ((B, len(tq)) each).

    The tilt integrates the piecewise-linear rate exactly; the mean acceleration is the rate's
    difference across the cell over dt (rate 0 outside the knots)."""
    t, w, tq = np.asarray(t, float), np.asarray(w, float), np.asarray(tq, float)
    B, K = t.shape
    d = np.diff(t, axis=1)
    th_k = theta0 + np.concatenate([np.zeros((B, 1)), np.cumsum(d * (w[:, :-1] + w[:, 1:]) / 2, axis=1)], axis=1)
    k = np.empty((B, tq.size), dtype=np.intp)
    for b, row in enumerate(t):
        k[b] = np.searchsorted(row, tq, side="right")
    k = np.clip(k - 1, 0, K - 1)
    last = k >= K - 1
    flat = np.minimum(k, K - 2) + (np.arange(B) * K)[:, None]      # 1-d gathers are the cheap ones
    slope = np.zeros_like(t)
    slope[:, :-1] = np.divide(np.diff(w, axis=1), d, out=np.zeros_like(d), where=d > _EPS_T)
    tau = np.where(last, 0.0, tq - t.ravel()[flat])
    at = lambda a: a.ravel()[flat]
    th = np.where(tq < t[:, :1], theta0,
                  np.where(last, th_k[:, -1:], at(th_k) + (at(w) * tau + at(slope) * tau ** 2 / 2)))
    x = np.concatenate([tq + dt / 2, tq - dt / 2])
    rate = np.stack([np.interp(x, a, b, left=0.0, right=0.0) for a, b in zip(t, w)])
    return th, (rate[:, :tq.size] - rate[:, tq.size:]) / dt


def segments_to_profile(segments, t_start: float = 0.0, theta0: float = 0.0) -> RateProfile:
    """Thesis segments (start-from-previous-rate semantics) -> knots.

    A segment with its own ``t_start`` later than the end of the previous one
    starts after a rest (the previous one must then have ended at rest, else the
    rate drops to zero there, a jump).
    """
    ts, ws = [t_start], [0.0]
    tc, wc = t_start, 0.0
    for i, seg in enumerate(segments):
        if seg.t_start is not None and seg.t_start < tc - 1e-6:
            raise ProblemError(f"trapezoid segment {i + 1} starts at t_start = {seg.t_start:.6g} s, before "
                               f"the previous segment ends at {tc:.6g} s")
        if seg.t_start is not None and seg.t_start > tc + _EPS_T:
            if abs(wc) > 0:
                ts.append(tc); ws.append(0.0)
            tc, wc = seg.t_start, 0.0
            ts.append(tc); ws.append(0.0)
        ts.append(tc + seg.t_acc); ws.append(seg.omega_max)
        ts.append(tc + seg.T - seg.t_dec); ws.append(seg.omega_max)
        tc += seg.T
        wc = 0.0 if seg.t_dec > 0 else seg.omega_max
        ts.append(tc); ws.append(wc)
    if abs(wc) > 0:
        ts.append(tc); ws.append(0.0)
    return RateProfile(np.array(ts), np.array(ws), theta0)


def simplify(profile: RateProfile, tol: float = 1e-9) -> RateProfile:
    """Drop knots that lie on the straight line through their neighbours."""
    t, w = list(np.asarray(profile.t, float)), list(np.asarray(profile.omega, float))
    keep_t, keep_w = [t[0]], [w[0]]
    for k in range(1, len(t) - 1):
        t0, w0 = keep_t[-1], keep_w[-1]
        t1, w1, t2, w2 = t[k], w[k], t[k + 1], w[k + 1]
        if t2 - t0 > _EPS_T and t1 - t0 > _EPS_T and t2 - t1 > _EPS_T:
            w_line = w0 + (w2 - w0) * (t1 - t0) / (t2 - t0)
            if abs(w_line - w1) <= tol:
                continue
        if abs(t1 - t0) <= _EPS_T and abs(w1 - w0) <= tol:
            continue
        keep_t.append(t1); keep_w.append(w1)
    if len(t) > 1:
        if abs(t[-1] - keep_t[-1]) > _EPS_T or abs(w[-1] - keep_w[-1]) > tol:
            keep_t.append(t[-1]); keep_w.append(w[-1])
    return RateProfile(np.array(keep_t), np.array(keep_w), profile.theta0)


def profile_to_segments(profile: RateProfile, tol: float = 1e-7) -> list[Segment]:
    """Knots of a continuous profile -> thesis segments with ``t_start`` set.

    Each segment is [ramp to omega] [hold] [ramp to 0 | nothing]; a ramp that
    does not end at zero closes the current segment with ``t_dec = 0`` and
    opens the next one (which starts from that rate).  Rests separate segments.
    """
    p = simplify(profile, tol)
    t, w = np.asarray(p.t, float), np.asarray(p.omega, float)
    segs: list[Segment] = []
    cur = None  # dict(t_start, t_acc, hold, t_dec, omega)

    def close():
        nonlocal cur
        if cur is not None:
            T = cur["t_acc"] + cur["hold"] + cur["t_dec"]
            if T > _EPS_T:
                segs.append(Segment(T, cur["t_acc"], cur["t_dec"], cur["omega"], cur["t_start"]))
        cur = None

    for k in range(len(t) - 1):
        d = t[k + 1] - t[k]
        w0, w1 = w[k], w[k + 1]
        flat = abs(w1 - w0) <= tol
        if flat and abs(w0) <= tol:          # rest
            close()
            continue
        if flat:                             # hold at w0
            if cur is None:
                cur = dict(t_start=t[k], t_acc=0.0, hold=0.0, t_dec=0.0, omega=w0)
            if cur["t_dec"] > 0:             # hold after a ramp that did not reach 0
                close()
                cur = dict(t_start=t[k], t_acc=0.0, hold=0.0, t_dec=0.0, omega=w0)
            cur["hold"] += d
            continue
        if abs(w1) <= tol and cur is not None and abs(cur["omega"] - w0) <= tol and cur["t_dec"] == 0:
            cur["t_dec"] = d                 # ramp down to rest: the segment's deceleration
            close()
            continue
        close()                              # a new ramp starts a new segment
        cur = dict(t_start=t[k], t_acc=d, hold=0.0, t_dec=0.0, omega=w1)
        if abs(w1) <= tol:                   # a ramp straight to zero from a previous rate
            cur.update(t_acc=0.0, t_dec=d, omega=w0)
            close()
    close()
    return segs


def limit_jumps(profile: RateProfile, max_accel: float) -> RateProfile:
    """Execute every rate change steeper than ``max_accel`` (jumps included) at that cap.

    Each too-steep piece is widened to |d omega| / max_accel around its midpoint, into the
    pieces on either side (a side that runs out of room hands the rest to the other side) —
    what a platform with an angular-acceleration cap does with the thesis' velocity jumps.
    A neighbour that got shorter may itself become too steep: passes repeat until none is.
    Where the pieces around a jump leave no room at all, the rate is slew-limited on a fine
    grid instead, so the result never exceeds the cap.
    """
    if not (math.isfinite(max_accel) and max_accel > 0):
        raise ProblemError(f"max_accel = {max_accel} rad/s^2 must be > 0 rad/s^2")
    profile = simplify(profile)
    t = list(np.asarray(profile.t, float))
    w = list(np.asarray(profile.omega, float))
    if abs(w[0]) > 0:
        t.insert(0, t[0]); w.insert(0, 0.0)
    if abs(w[-1]) > 0:
        t.append(t[-1]); w.append(0.0)
    t, w = np.array(t), np.array(w)
    n = len(t)
    for _ in range(50):
        changed = False
        for k in range(n - 1):
            dw = abs(w[k + 1] - w[k])
            need = dw / max_accel
            if dw == 0 or t[k + 1] - t[k] >= need * (1 - 1e-9):
                continue
            left = t[k - 1] if k > 0 else -np.inf
            right = t[k + 2] if k + 2 < n else np.inf
            width = min(need, right - left)
            mid = 0.5 * (t[k] + t[k + 1])
            lo, hi = mid - width / 2, mid + width / 2
            if lo < left:
                lo, hi = left, hi + (left - lo)
            if hi > right:
                lo, hi = max(lo - (hi - right), left), right
            if (lo, hi) != (t[k], t[k + 1]):
                t[k], t[k + 1] = lo, hi
                changed = True
        if not changed:
            break
    out = RateProfile(t, w, profile.theta0)
    if out.max_slope() <= max_accel * (1 + 1e-9):
        return out
    return _slew_limited(out, max_accel)


def _slew_limited(profile: RateProfile, max_accel: float) -> RateProfile:
    """Causal slew-rate limiting of a profile's rate on a fine grid (ends at rest)."""
    t = np.asarray(profile.t, float)
    w = np.asarray(profile.omega, float)
    h = max(float(np.min(np.abs(np.diff(w))[np.abs(np.diff(w)) > 0])) / max_accel / 20, 1e-4) \
        if np.any(np.diff(w)) else 1e-3
    tail = float(np.max(np.abs(w))) / max_accel
    grid = np.arange(t[0], t[-1] + tail + h, h)
    target = profile.rate(grid)
    out = np.empty_like(target)
    prev = 0.0
    step = max_accel * h
    for i, v in enumerate(target):
        prev = min(max(v, prev - step), prev + step)
        out[i] = prev
    out[-1] = 0.0 if abs(out[-1]) <= step else out[-1]
    return simplify(RateProfile(grid, out, profile.theta0), tol=1e-12)
