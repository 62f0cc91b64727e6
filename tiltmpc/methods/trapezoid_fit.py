"""Chained-trapezoid fit (no casadi): a rate profile of M levels fitted on the sampled cue.

A *chain* is a lead rest ``t0``, then for each level j = 1..M a ramp from the previous level's
rate (omega_0 = 0) to ``omega_j`` followed by a hold at ``omega_j``, then a final ramp to rest::

    ramp_j = |omega_j - omega_(j-1)| / a_max + tau_j,   hold_j = h_j,   ramp_(M+1) = |omega_M| / a_max + tau_(M+1)

so consecutive levels hand over at a non-zero rate (the rate stays continuous) and every ramp is
at most as steep as the acceleration cap by construction.  Each level is one thesis segment
(T = ramp + hold, t_acc = ramp, t_dec = 0, omega_max = omega_j); a level followed by the ramp to
rest becomes a rest-to-rest trapezoid (t_dec > 0).  The parameters (t0, omega_j in
[-omega_max, omega_max], tau_j >= 0, h_j >= 0) have box bounds only, so the fit is a bounded
nonlinear least-squares problem on the exact sampled objective — the reported metric —

    sum_i (g sin theta(t_i) + r alpha(t_i) - a_i)^2 / N   [+ w_f g^2 (theta(T) - theta*)^2]

with ``alpha`` the mean acceleration over each sample's cell (as :class:`tiltmpc.model.cue.TiltTrajectory`),
solved by scipy's trust-region reflective method (its finite differences evaluated as one batch of
parameter vectors).  The tilt cap and the stroke's tilt interval
(a pure tilt about the plate centre) and the end of the signal are penalties; the result is
then checked on the samples and, if a limit is still exceeded, the rates are scaled into it.

:func:`fit_levels` fits a given level count; :func:`fit_auto` finds the fewest levels whose RMS
is within a target (the free-form bound times ``nlp_target_ratio``).  The initial guesses are
piecewise-linear approximations of a reference rate history (the free form's), refined by
inserting the vertex of largest deviation; the rates at those knots come from the Gauss-Newton
QPs of :mod:`tiltmpc.methods.knot_rates`.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from tiltmpc.methods.knot_rates import _SHRINK, _tilt_bounds, rates_at_knots
from tiltmpc.model.cue import G
from tiltmpc.problem import Problem
from tiltmpc.model.trapezoid import RateProfile, tilt_and_mean_accel

_REFINE_SEARCH_PARAMS = 11   # counts this small get their knot times refined during the search
_REFINE_MAX_PARAMS = 60      # the chosen count is refined (finite-difference Jacobian) up to this size
_REFINE_WORTH = 2.0          # a small count is refined only if its fixed-knot RMS is within this of the target
_GUIDE_LOWPASS_HZ = 0.4     # [Hz] the smoothed guide for knot placement (below sqrt(g / r) / 2 pi)
_STALL_ITERS = 5      # a refinement that must reach a target gives up when its last ..
_STALL_GAIN = 1e-3    # .. _STALL_ITERS iterations lowered its objective by less than this (relative)
_PERIODS_PER_LEVEL = 2   # the level cap: on average a level lasts at least this many setpoint periods
_MAX_LEVELS = 400        # .. and never more levels than this
_PENALTY = 1e3       # weight of a limit's excess [residual units per rad or s]


@dataclass(frozen=True)
class Chain:
    """Levels of a chained trapezoid profile (SI: s, rad/s); see the module docstring."""

    t0: float
    rates: np.ndarray      # (M,)
    tau: np.ndarray        # (M + 1,) extra ramp time beyond the cap-limited ramp
    hold: np.ndarray       # (M,)

    @property
    def levels(self) -> int:
        return int(self.rates.size)

    def vector(self) -> np.ndarray:
        return np.concatenate([[self.t0], self.rates, self.tau, self.hold])

    @classmethod
    def from_vector(cls, z, M: int) -> "Chain":
        z = np.asarray(z, float)
        return cls(float(z[0]), z[1:1 + M], z[1 + M:2 + 2 * M], z[2 + 2 * M:2 + 3 * M])

    def profile(self, max_accel: float) -> RateProfile:
        w = np.concatenate([[0.0], self.rates, [0.0]])
        ramps = np.abs(np.diff(w)) / max_accel + np.maximum(self.tau, 0.0)
        d = np.empty(2 * self.levels + 1)
        d[0:-1:2], d[1:-1:2], d[-1] = ramps[:-1], np.maximum(self.hold, 0.0), ramps[-1]
        t = max(self.t0, 0.0) + np.concatenate([[0.0], np.cumsum(d)])
        rates = np.concatenate([[0.0], np.repeat(self.rates, 2), [0.0]])
        return RateProfile(np.concatenate([[0.0], t]), np.concatenate([[0.0], rates]))


@dataclass(frozen=True)
class ChainFit:
    chain: Chain
    profile: RateProfile
    rms: float             # [m/s^2] on the samples
    nfev: int


def tilt_and_accel(tk: np.ndarray, wk: np.ndarray, t: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Tilt at ``t`` and mean acceleration over each cell [t - dt/2, t + dt/2] of the continuous
    piecewise-linear rate through (tk, wk), at rest and level before tk[0]
    (:func:`tiltmpc.model.trapezoid.tilt_and_mean_accel` from a level start).

    ``tk`` and ``wk`` may be (B, K): B profiles with K knots each, evaluated at once ((B, N) out)."""
    one = np.ndim(tk) == 1
    th, al = tilt_and_mean_accel(np.atleast_2d(tk), np.atleast_2d(wk), 0.0, t, dt)
    return (th[0], al[0]) if one else (th, al)


class _Objective:
    """Residuals of a chain with M levels on a problem's samples."""

    def __init__(self, problem: Problem, M: int, theta_final: float | None):
        sig = problem.signal
        self.t, self.a, self.dt, self.r = sig.t, sig.a, sig.dt, problem.r
        self.T, self.M = float(sig.t[-1]), M
        self.amax = problem.limits.max_accel * _SHRINK
        self.lo, self.hi = _tilt_bounds(problem)
        self.scale = 1.0 / math.sqrt(sig.t.size)
        self.wf = math.sqrt(problem.settings.final_tilt_weight) * G
        self.theta_final = theta_final

    def profile(self, z) -> RateProfile:
        return Chain.from_vector(z, self.M).profile(self.amax)

    def cue_error(self, prof: RateProfile) -> np.ndarray:
        th, al = tilt_and_accel(np.asarray(prof.t, float), np.asarray(prof.omega, float), self.t, self.dt)
        return G * np.sin(th) + self.r * al - self.a

    def batch(self, Z) -> np.ndarray:
        """Residuals (rows) of the chains ``Z`` (rows: parameter vectors), evaluated at once."""
        tk, wk = _knots(np.atleast_2d(np.asarray(Z, float)), self.M, self.amax)
        th, al = tilt_and_accel(tk, wk, self.t, self.dt)
        d = np.diff(tk, axis=1)
        th_k = np.concatenate([np.zeros((tk.shape[0], 1)), np.cumsum(d * (wk[:, :-1] + wk[:, 1:]) / 2, axis=1)], axis=1)
        pts = np.concatenate([th_k, th_k[:, :-1] + wk[:, :-1] * d / 2], axis=1)
        excess = np.maximum(pts - self.hi, 0.0) + np.maximum(self.lo - pts, 0.0)
        parts = [(G * np.sin(th) + self.r * al - self.a) * self.scale,
                 _PENALTY * np.maximum(tk[:, -1:] - self.T, 0.0), _PENALTY * excess]
        if self.theta_final is not None and self.wf > 0:
            parts.append(self.wf * (th_k[:, -1:] - self.theta_final))
        return np.concatenate(parts, axis=1)

    def __call__(self, z) -> np.ndarray:
        return self.batch(z)[0]

    def map(self, fun, zs) -> list[np.ndarray]:
        """scipy's ``workers``: the finite-difference Jacobian's evaluations as one batch (the
        residuals are this objective's, so ``fun`` - scipy's wrapper of it - is not called)."""
        return list(self.batch(np.array(list(zs))))


def _knots(Z: np.ndarray, M: int, amax: float) -> tuple[np.ndarray, np.ndarray]:
    """Knot times and rates (B, 2M + 3) of chains (rows of ``Z``): :meth:`Chain.profile`, batched."""
    B = Z.shape[0]
    z0 = np.zeros((B, 1))
    t0, rates, tau, hold = Z[:, :1], Z[:, 1:1 + M], Z[:, 1 + M:2 + 2 * M], Z[:, 2 + 2 * M:2 + 3 * M]
    ramps = np.abs(np.diff(np.concatenate([z0, rates, z0], axis=1), axis=1)) / amax + np.maximum(tau, 0.0)
    d = np.empty((B, 2 * M + 1))
    d[:, 0:-1:2], d[:, 1:-1:2], d[:, -1] = ramps[:, :-1], np.maximum(hold, 0.0), ramps[:, -1]
    t = np.maximum(t0, 0.0) + np.concatenate([z0, np.cumsum(d, axis=1)], axis=1)
    return np.concatenate([z0, t], axis=1), np.concatenate([z0, z0, np.repeat(rates, 2, axis=1), z0], axis=1)


def _bounds(problem: Problem, M: int) -> tuple[np.ndarray, np.ndarray]:
    T, wmax = float(problem.signal.t[-1]), problem.limits.max_rate * _SHRINK
    lb = np.concatenate([[0.0], np.full(M, -wmax), np.zeros(2 * M + 1)])
    ub = np.concatenate([[T], np.full(M, wmax), np.full(2 * M + 1, T)])
    return lb, ub


def fit_levels(problem: Problem, guess: Chain, theta_final: float | None = None,
               max_nfev: int = 200, give_up_above: float | None = None) -> ChainFit:
    """Least-squares fit of a chain with ``guess.levels`` levels, started from ``guess``.

    With ``give_up_above`` [m/s^2] the fit stops early where it has stalled above that RMS
    (its objective fell by less than ``_STALL_GAIN`` over the last ``_STALL_ITERS`` iterations):
    a fit that must reach a target and will not is not run to its budget."""
    from scipy.optimize import least_squares

    M = guess.levels
    obj = _Objective(problem, M, theta_final)
    lb, ub = _bounds(problem, M)
    z0 = np.clip(guess.vector(), lb, ub)
    costs: list[float] = []

    def stalled(intermediate_result) -> None:
        costs.append(float(intermediate_result.cost))      # = |residuals|^2 / 2 >= RMS^2 / 2
        if (give_up_above is not None and len(costs) > _STALL_ITERS and costs[-1] > give_up_above ** 2 / 2
                and costs[-1] > (1 - _STALL_GAIN) * costs[-1 - _STALL_ITERS]):
            raise StopIteration                             # scipy's way to stop from a callback

    sol = least_squares(obj, z0, bounds=(lb, ub), method="trf", x_scale=1.0, tr_solver="lsmr",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev, workers=obj.map,
                        callback=stalled)
    chain = Chain.from_vector(sol.x, M)
    prof = _into_limits(problem, obj.profile(sol.x))
    rms = float(np.sqrt(np.mean(obj.cue_error(prof) ** 2)))
    return ChainFit(chain, prof, rms, int(sol.nfev))


def _into_limits(problem: Problem, prof: RateProfile) -> RateProfile:
    """Clip the profile to the signal and scale its rates (tilt scales with them) into the tilt caps."""
    T = float(problem.signal.t[-1])
    t, w = np.asarray(prof.t, float), np.asarray(prof.omega, float)
    if t[-1] > T:                        # a penalty leaves at most a tolerance's overrun
        t = np.minimum(t, T)
        w = w.copy()
        w[-1] = 0.0
    prof = RateProfile(t, w)
    lo, hi = _tilt_bounds(problem)
    th = prof.tilt(problem.signal.t)
    peak_hi, peak_lo = max(float(th.max()), 0.0), min(float(th.min()), 0.0)
    c = min(1.0, hi / peak_hi if peak_hi > hi else 1.0, lo / peak_lo if peak_lo < lo else 1.0)
    return prof if c >= 1.0 else RateProfile(t, w * c)


class KnotPlacer:
    """Knot times of a reference rate w(t) for any count, sharing one greedy run: ``count`` interior
    knots where a piecewise-linear approximation of w from rest to rest needs them, plus the ends
    (the chain ends at rest by the end of the signal; w need not).

    The greedy end-point fit adds one vertex at a time and never moves one, so the vertices of
    ``count`` are the first ``count`` it adds: the search asks for many counts of one reference,
    and each costs only the vertices it adds beyond the largest count asked so far."""

    def __init__(self, t: np.ndarray, w: np.ndarray):
        self.t = np.asarray(t, float)
        self.w = np.asarray(w, float).copy()
        self.w[0] = self.w[-1] = 0.0
        self.order = [0, self.t.size - 1]      # vertices in the order they were added
        self._sorted = [0, self.t.size - 1]
        self._err = np.abs(self.w)             # |w - approximation|; the first approximation is 0
        self._done = False

    def _extend(self, count: int) -> None:
        t, w, err = self.t, self.w, self._err
        while len(self.order) < count + 2 and not self._done:
            k = int(np.argmax(err))
            j = bisect.bisect_left(self._sorted, k)
            if j < len(self._sorted) and self._sorted[j] == k:
                self._done = True          # the approximation is exact: no vertex adds anything
                break
            a, b = self._sorted[j - 1], self._sorted[j]
            self._sorted.insert(j, k)
            self.order.append(k)
            seg = slice(a, b + 1)
            err[seg] = np.abs(w[seg] - np.interp(t[seg], t[[a, k, b]], w[[a, k, b]]))

    def indices(self, count: int) -> np.ndarray:
        self._extend(count)
        return np.sort(np.array(self.order[:count + 2]))

    def knot_times(self, count: int) -> np.ndarray:
        return self.t[self.indices(count)]


# ------------------------------------------------------------------------------------------
# guesses and the automatic level count
# ------------------------------------------------------------------------------------------
def chain_from_knots(prof: RateProfile, max_accel: float) -> Chain:
    """The chain (holds 0) of a piecewise-linear profile from rest at t = 0 to rest at its end."""
    t, w = np.asarray(prof.t, float), np.asarray(prof.omega, float)
    rates = w[1:-1] if w.size > 2 else np.array([0.0])
    d = np.diff(t) if w.size > 2 else np.array([0.0, float(t[-1] - t[0])])
    tau = np.maximum(d - np.abs(np.diff(np.concatenate([[0.0], rates, [0.0]]))) / max_accel, 0.0)
    return Chain(float(t[0]), rates.astype(float), tau, np.zeros(rates.size))


@dataclass(frozen=True)
class AutoFit:
    profile: RateProfile
    rms: float             # [m/s^2]
    levels: int
    levels_tried: tuple[int, ...]
    target_met: bool
    reason: str            # why the search stopped
    refine_nfev: int
    at_level_cap: bool = False   # the search stopped at the level cap, its RMS still falling with the count


def level_cap(problem: Problem) -> int:
    """The most levels the automatic count tries: one level per ``_PERIODS_PER_LEVEL`` setpoint
    periods of the signal on average (a shorter level is a step the setpoint stream at
    ``controller_rate_hz`` barely resolves), at least 8 and at most ``_MAX_LEVELS`` (the knot-rate
    QP is dense in the levels)."""
    per_s = problem.settings.controller_rate_hz / _PERIODS_PER_LEVEL
    # the 1e-9 keeps a whole product (11.7 s x 10 /s) from rounding up to the next count
    return int(min(_MAX_LEVELS, max(8, math.ceil(per_s * float(problem.signal.duration) - 1e-9))))


def _counts(max_levels: int):
    """Knot counts to try: one by one up to 6, then growing by half each time (bisected later),
    ending at ``max_levels`` itself when the growth would step over it."""
    m = 1
    while m <= max_levels:
        yield m
        nxt = m + 1 if m < 6 else int(round(m * 1.5))
        m = max_levels if m < max_levels < nxt else nxt


def _rms(problem: Problem, prof: RateProfile) -> float:
    sig = problem.signal
    th, al = tilt_and_accel(np.asarray(prof.t, float), np.asarray(prof.omega, float), sig.t, sig.dt)
    e = G * np.sin(th) + problem.r * al - sig.a
    return float(np.sqrt(np.mean(e ** 2)))


def fit_auto(problem: Problem, w_ref: np.ndarray, target_rms: float, qp, theta_final: float | None = None,
             levels: int | None = None, max_levels: int | None = None, refine_nfev: int = 30) -> AutoFit:
    """The fewest knots (levels) whose RMS cue error is <= ``target_rms`` [m/s^2].

    For each count the knots sit where a piecewise-linear approximation of the reference rate
    ``w_ref`` (on the signal's samples) needs them and the rates are fitted by
    :func:`rates_at_knots`.  Counts grow (1, 2, ..., 6, 9, 14, 21, ...) until the target is
    met, then the gap to the last count that missed is bisected; the search also stops on
    diminishing returns (three counts in a row improving the RMS by less than 1 % in total) or at
    ``max_levels``.  ``levels`` fixes the count instead.  After the search, small counts whose
    fixed-knot RMS is within ``_REFINE_WORTH`` of the target (and the chosen count, up to a size,
    where it missed) are refined with their knot times free (:func:`fit_levels`, at most
    ``refine_nfev`` evaluations), kept if better and within the limits; the fewest refined count
    that meets the target wins.
    """
    t = problem.signal.t
    max_levels = max_levels or level_cap(problem)
    fits: dict[int, tuple[RateProfile, float]] = {}

    amax = problem.limits.max_accel * _SHRINK
    nfev = 0

    def refine(prof, rms, budget, give_up_above=None):
        nonlocal nfev
        ref = fit_levels(problem, chain_from_knots(prof, amax), theta_final, max_nfev=budget,
                         give_up_above=give_up_above)
        nfev += ref.nfev
        return (ref.profile, ref.rms) if ref.rms < rms and _within_limits(problem, ref.profile) else (prof, rms)

    guides = [w_ref]
    if t.size > 12:
        # the free form may swing the tilt at the cue model's unobservable frequency sqrt(g / r)
        # (~0.6 Hz); knots placed on those swings miss the signal's own course, so a smoothed
        # rate is a second guide (corners are placed better by the raw one)
        from tiltmpc.signals.signal import lowpass
        guides.append(lowpass(np.asarray(w_ref, float), float(t[1] - t[0]), _GUIDE_LOWPASS_HZ))

    placers = [KnotPlacer(t, w) for w in guides]

    def qp_fit(m, placer):
        tk = placer.knot_times(m)
        prof = rates_at_knots(problem, tk, np.interp(tk[1:-1], t, w_ref), qp, theta_final)
        return prof, _rms(problem, prof)

    order = list(range(len(placers)))       # the guide that won last is tried first

    def prefer(i, fit):
        order.remove(i)
        order.insert(0, i)
        return fit

    def best_fit(m):
        """The best guide's fit within the limits (checked best first: the check costs more than
        the RMS).  In the search, a fit within the limits that meets the target ends the count at
        once: the count meets it either way, and the other guides would only lower an RMS already
        met.  A fixed count (``levels``) is the result itself: every guide is tried for it."""
        cands = []
        for i in order:
            f = qp_fit(m, placers[i])
            if levels is None and f[1] <= target_rms and _within_limits(problem, f[0]):
                return prefer(i, f)
            cands.append((f, i))
        for f, i in sorted(cands, key=lambda c: c[0][1]):
            if _within_limits(problem, f[0]):
                return prefer(i, f)
        return next(f for f, i in cands if i == 0)[0], math.inf     # the raw guide's, as a fallback

    def at(m):
        if m not in fits:
            fits[m] = best_fit(m)
            if levels is not None and refine_nfev > 0 and 3 * m + 2 <= _REFINE_SEARCH_PARAMS:
                fits[m] = refine(*fits[m], refine_nfev)
        return fits[m][1]

    refined: set[int] = set()
    if levels is not None:
        at(levels)
        hit, met, reason = levels, at(levels) <= target_rms, "the level count is fixed by the problem"
        refined = {levels} if 3 * levels + 2 <= _REFINE_SEARCH_PARAMS else set()
    else:
        hit, met, reason = _search(at, target_rms, max_levels)
        if refine_nfev > 0:
            refined, small_hit = _refine_small_counts(fits, hit, met, target_rms,
                                                      lambda f: refine(*f, refine_nfev, target_rms))
            if small_hit is not None:
                hit, met, reason = small_hit, True, "target met"
    if not met:
        hit = min(fits, key=lambda m: fits[m][1])
    prof, rms = fits[hit]
    # knot-time refinement of the chosen count (small ones too where the target was missed and
    # they were not refined above): only where it may still reach the target
    if refine_nfev > 0 and 3 * hit + 2 <= _REFINE_MAX_PARAMS and rms > target_rms and hit not in refined:
        prof, rms = refine(prof, rms, refine_nfev)
    return AutoFit(prof, rms, hit, tuple(sorted(fits)), rms <= target_rms,
                   "target met" if rms <= target_rms else reason, nfev,
                   at_level_cap=(math.isfinite(rms) and rms > target_rms and levels is None
                                 and reason.startswith("the level cap")))


def _refine_small_counts(fits: dict, hit: int, met: bool, target_rms: float, refine):
    """Small counts with their knot times free may meet the target with fewer levels.  The
    refinement costs the most of the search, so it runs after it, fewest first, and only where
    the fixed-knot fit is within ``_REFINE_WORTH`` of the target (it rarely gains more).
    Returns (the counts refined, the fewest that now meets the target or None); ``fits`` is
    updated in place."""
    refined = set()
    for m in sorted(k for k in fits if 3 * k + 2 <= _REFINE_SEARCH_PARAMS and (k < hit or not met)):
        if fits[m][1] <= _REFINE_WORTH * target_rms:
            fits[m] = refine(fits[m])
            refined.add(m)
            if fits[m][1] <= target_rms:
                return refined, m
    return refined, None


def _search(at, target_rms: float, max_levels: int):
    history, last_miss = [], 0
    reason = f"the level cap ({max_levels}) was reached"
    for m in _counts(max_levels):
        history.append(at(m))
        if history[-1] <= target_rms:
            lo, hi = last_miss, m           # fewest: bisect (lo misses, hi meets)
            while hi - lo > 1:
                mid = (lo + hi) // 2
                lo, hi = (lo, mid) if at(mid) <= target_rms else (mid, hi)
            return hi, True, "target met"
        last_miss = m
        if m > 6 and history[-1] > 0.99 * history[-4]:
            reason = "diminishing returns: three more level counts improved the RMS by < 1 %"
            break
    return last_miss, False, reason


def _within_limits(problem: Problem, prof: RateProfile) -> bool:
    from tiltmpc.metrics.cue_error import violations

    tr = prof.sample(problem.signal.t, r=problem.r, axis=problem.axis)
    return not violations(tr, problem.limits, problem.platform).any(1e-12) and \
        prof.end_time <= float(problem.signal.t[-1]) + 1e-9
