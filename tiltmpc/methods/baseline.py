"""The plain trapezoid baseline: the thesis' method as a program.

1. The tilt the signal implies, ``theta_imp = asin(a / g)`` (clipped to the reachable tilt
   and low-passed at 1 Hz), gives a rate whose sign changes cut the signal into segments
   (or the number of segments is given: the largest tilt changes are kept).
2. Segment by segment, in time order, ``(t_acc, t_dec, omega_max)`` are least-squares fitted
   (scipy, bounded) on the segment's span and the rest that follows it, under the rate cap only,
   starting from the tilt and rate the previous segment ended with; ``T`` is the span.
   Velocity jumps between segments are allowed, as in the thesis.
3. The reported trajectory executes the profile as the platform would: every jump or ramp
   steeper than the angular-acceleration cap is run at that cap (:func:`trapezoid.limit_jumps`).
"""
from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.model.cue import G, cue
from tiltmpc.methods.result import BaselineDetails, finish
from tiltmpc.methods.targets import final_tilt_target, reach_tilt
from tiltmpc.problem import Problem
from tiltmpc.signals.signal import lowpass
from tiltmpc.model.trapezoid import RateProfile, Segment, limit_jumps, segments_to_profile, tilt_and_mean_accel


def implied_tilt(problem: Problem) -> np.ndarray:
    """asin(a / g), clipped to the reachable tilt, low-passed at 1 Hz [rad]."""
    s = math.sin(reach_tilt(problem))
    th = np.arcsin(np.clip(problem.signal.a / G, -s, s))
    return lowpass(th, problem.signal.dt, 1.0) if th.size > 12 else th


def _turning_points(th: np.ndarray, reversal: float) -> list[int]:
    """Indices where the tilt turns back by more than ``reversal`` (a zig-zag filter): the ends
    of its monotone runs, smaller wiggles ignored.  Starts at 0; the last entry is the last extreme."""
    turns, ext, direction = [0], 0, 0
    for k in range(1, th.size):
        if direction == 0:                       # not yet moved by more than ``reversal``
            if abs(th[k] - th[0]) > reversal:
                direction = 1 if th[k] > th[0] else -1
                ext = int(np.argmax(direction * th[:k + 1]))
            continue
        if direction * (th[k] - th[ext]) >= 0:
            ext = k
        elif abs(th[k] - th[ext]) > reversal:
            turns.append(ext)
            direction, ext = -direction, k
    if direction != 0 and ext != turns[-1]:
        turns.append(ext)
    return turns


def segment_spans(problem: Problem, n_segments: int | None = None,
                  min_tilt_change: float = math.radians(0.25)) -> list[tuple[int, int, int]]:
    """Index spans (start, end, sign) of monotone runs of the implied tilt.

    Runs end where the tilt turns back by more than ``min_tilt_change`` (and 2 % of the tilt's
    span); within a run, the
    stretches moving slower than 2 % of the run's own peak rate at its ends are rests (so the
    segmentation depends on the signal, never on the rate cap: a slow ramp is a run).  Runs
    changing the tilt by less than ``min_tilt_change`` are rests.  With ``n_segments`` given, only
    the runs with the largest tilt changes are kept.
    """
    th = implied_tilt(problem).copy()
    th[0] = 0.0          # the platform starts level: a signal that starts in a curve opens a segment
    w = np.gradient(th, problem.signal.dt)
    # a reversal smaller than 2 % of the tilt span is noise or filter ringing (e.g. where the
    # implied tilt is clipped at the reachable tilt), not a new run
    reversal = max(min_tilt_change, 0.02 * float(np.ptp(th)))
    turns = _turning_points(th, reversal)
    runs = []
    for i0, i1 in zip(turns[:-1], turns[1:]):
        sgn = 1 if th[i1] > th[i0] else -1
        fast = np.flatnonzero(sgn * w[i0:i1 + 1] > 0.02 * np.max(sgn * w[i0:i1 + 1]))
        if fast.size == 0 or abs(th[i1] - th[i0]) < min_tilt_change:
            continue
        runs.append((i0 + int(fast[0]), min(i0 + int(fast[-1]) + 1, i1), sgn))
    if n_segments is not None:
        runs = sorted(sorted(runs, key=lambda r: -abs(th[r[1]] - th[r[0]]))[:n_segments])
    return runs


def _local_profile(t0: float, T, t_acc, t_dec, omega: ArrayLike, w_start, theta_start, t_stop):
    """Knots of one segment starting at rate ``w_start``, then at rest until ``t_stop``.

    A segment with ``t_dec = 0`` ends at full rate: the next segment starts from there if it
    starts at once, otherwise the rate drops to zero (a jump, executed later at the cap).
    """
    end_rate = 0.0 if t_dec > 1e-9 else omega
    ts = [t0, t0 + t_acc, t0 + T - t_dec, t0 + T]
    ws = [w_start, omega, omega, end_rate]
    if t_stop > t0 + T + 1e-9:
        ts += [t0 + T, t_stop]; ws += [0.0, 0.0]
    return RateProfile(np.array(ts), np.array(ws), theta_start)


def _fit_segment(problem: Problem, spans, n: int, theta_s: float, w_s: float, th_imp, th_final):
    """Least-squares trapezoid (T, t_acc, t_dec, omega) of span ``n`` from the tilt ``theta_s``
    [rad] and rate ``w_s`` [rad/s] the previous segment left, with its start and the time the
    next span starts [s]; parametrised in [0, 1] so that every bound is a box (the best of four
    starts)."""
    from scipy.optimize import least_squares

    sig, wmax, r = problem.signal, problem.limits.max_rate, problem.r
    w_final = problem.settings.final_tilt_weight
    i0, i1, sgn = spans[n]
    t0 = sig.t[i0]
    i_stop = spans[n + 1][0] if n + 1 < len(spans) else sig.t.size - 1
    t_stop = sig.t[i_stop]
    span = max(sig.t[i1] - t0, sig.dt)
    T_max = max(t_stop - t0, span)         # a segment may run on into the rest that follows it
    tq = sig.t[i0:i_stop + 1]
    aq = sig.a[i0:i_stop + 1]

    def unpack(x):
        T = sig.dt + x[3] * (T_max - sig.dt)
        t_acc = x[0] * T
        t_dec = x[1] * (T - t_acc)
        return T, t_acc, t_dec, sgn * x[2]

    last = n + 1 == len(spans)

    def batch(X):
        """Residuals of parameter rows ``X``, all evaluated at once (the knots of
        :func:`_local_profile`, a rest that does not follow as two knots at the segment's end)."""
        T, t_acc, t_dec, om = unpack(np.asarray(X, float).T)
        end = t0 + T
        zero = np.zeros_like(T)
        ts = np.stack([np.full_like(T, t0), t0 + t_acc, t0 + T - t_dec, end, end,
                       np.where(t_stop > end + 1e-9, t_stop, end)], axis=1)
        ws = np.stack([np.full_like(T, w_s), om, om, np.where(t_dec > 1e-9, 0.0, om), zero, zero], axis=1)
        th, al = tilt_and_mean_accel(ts, ws, theta_s, tq, sig.dt)
        e = cue(th, al, r) - aq
        if last and w_final > 0:   # the fit condition on the final tilt, as in the NLP's objective
            e = np.concatenate([e, math.sqrt(w_final * sig.t.size) * G * (th[:, -1:] - th_final)], axis=1)
        return e

    def resid(x):
        return batch(np.asarray(x, float)[None])[0]

    def workers(fun, xs):     # scipy's finite differences as one batch of this objective's residuals
        return list(batch(np.array(list(xs))))

    dth = abs(th_imp[i1] - theta_s)
    u_span = (span - sig.dt) / max(T_max - sig.dt, 1e-12)
    best = None
    for x0 in ([0.3, 0.5, min(1.5 * dth / span, wmax), u_span], [0.1, 0.9, min(dth / span, wmax), u_span],
               [0.5, 1.0, wmax, 1.0], [0.0, 0.0, min(dth / span, wmax), u_span]):
        x0 = np.clip(np.array(x0, float), 0.0, [1.0, 1.0, wmax, 1.0])
        sol = least_squares(resid, x0, bounds=([0, 0, 0, 0], [1, 1, wmax, 1]), method="trf",
                            diff_step=1e-4, max_nfev=40, workers=workers)
        if best is None or sol.cost < best.cost:
            best = sol
    return (*unpack(best.x), t0, t_stop)


def fit_baseline(problem: Problem):
    """The thesis method: one trapezoid per span of the implied tilt, fitted span by span in
    time order (each from the state the previous one left), then the rate jumps executed at the
    acceleration cap.  With a longitudinal channel: a trapezoid set per tilt axis, coupled by the
    stroke (:mod:`tiltmpc.methods.two_tilt`)."""
    if problem.two_channel:
        from tiltmpc.methods.two_tilt import fit_two_tilts
        return fit_two_tilts(problem, fit_baseline, "baseline")
    t_start = time.perf_counter()
    sig = problem.signal
    spans = segment_spans(problem, problem.settings.segments)
    th_imp = implied_tilt(problem)
    th_final = final_tilt_target(problem) if problem.settings.final_tilt_weight > 0 else None
    segments: list[Segment] = []
    theta_s, w_s = 0.0, 0.0
    for n in range(len(spans)):
        T, t_acc, t_dec, om, t0, t_stop = _fit_segment(problem, spans, n, theta_s, w_s, th_imp, th_final)
        contiguous = abs(t0 + T - t_stop) < 1e-9 and n + 1 < len(spans)
        prof = _local_profile(t0, T, t_acc, t_dec, om, w_s, theta_s, t_stop)
        theta_s = float(prof.tilt(np.array([t_stop]))[0])
        w_s = (0.0 if t_dec > 1e-9 else om) if contiguous else 0.0
        if abs(om) > 1e-9:                     # a segment fitted to zero rate is a rest
            segments.append(Segment(float(T), float(t_acc), float(t_dec), float(om), float(t0)))
    profile = segments_to_profile(segments) if segments else RateProfile(np.array([0.0]), np.array([0.0]))
    realized = limit_jumps(profile, problem.limits.max_accel)
    traj = realized.sample(sig.t, r=problem.r, axis=problem.axis)
    return finish(problem, "baseline", "optimal", traj, segments=segments, profile=realized,
                  solve_time_s=time.perf_counter() - t_start, iterations=len(segments),
                  details=BaselineDetails(n_segments=len(segments)))
