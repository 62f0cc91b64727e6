"""The parts of the segmented-trapezoid fit that need no casadi: structure, guesses, polish.

A fit's sign structure and initial guess (:class:`TrapezoidGuess`, cut from any rate profile by
:func:`guess_from_profile`), the layout of the NLP's variable vector as rate knots
(:func:`profile_from_x`), and the polish of a solution on the exact sampled objective
(:func:`polish`).  :mod:`tiltmpc.nlp` builds and solves the NLP itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .cue import G
from .problem import Problem
from .trapezoid import RateProfile, limit_jumps

POLISH_BELOW = 0.02 * G   # [m/s^2] polish fits whose RMS error is below 0.02 g


@dataclass(frozen=True)
class TrapezoidGuess:
    """Sign structure and initial guess: lead rest ``t0``; per segment (gap, durations, accelerations).

    Each segment has ``P`` phases of constant acceleration: a ramp, P - 2 holds, a ramp (P = 3 is
    the thesis' trapezoid).
    """

    t0: float
    segments: tuple[tuple[float, tuple[float, ...], tuple[float, ...], float], ...]  # gap, d, alpha, sign

    @property
    def phases(self) -> int:
        return len(self.segments[0][1]) if self.segments else 3


def guess_from_profile(profile: RateProfile, max_accel: float, duration: float, phases: int = 3,
                       min_tilt: float = 1e-4) -> TrapezoidGuess:
    """Cut a profile at its zero-rate instants into single-sign runs, one trapezoid guess each."""
    p = limit_jumps(profile, max_accel)
    t, w = np.asarray(p.t, float), np.asarray(p.omega, float)
    tt, ww = [t[0]], [w[0]]
    for k in range(len(t) - 1):         # add the zero crossings inside pieces as knots
        if w[k] * w[k + 1] < 0:
            tt.append(t[k] + (t[k + 1] - t[k]) * w[k] / (w[k] - w[k + 1])); ww.append(0.0)
        tt.append(t[k + 1]); ww.append(w[k + 1])
    t, w = np.array(tt), np.array(ww)
    # runs moving the tilt by less than 2 % of the profile's tilt span are noise: rests
    span = float(np.ptp(RateProfile(t, w).knot_theta))
    min_tilt = max(min_tilt, 0.02 * span)
    runs = []
    k = 0
    while k < len(t) - 1:
        if abs(w[k]) < 1e-12 and abs(w[k + 1]) < 1e-12:
            k += 1
            continue
        j = k + 1
        while j < len(t) - 1 and abs(w[j]) > 1e-12:
            j += 1
        ts, ws = t[k:j + 1], w[k:j + 1]
        dth = float(np.sum(np.diff(ts) * (ws[:-1] + ws[1:]) / 2))
        if abs(dth) >= min_tilt:
            ipk = int(np.argmax(np.abs(ws)))
            jpk = len(ws) - 1 - int(np.argmax(np.abs(ws[::-1])))
            wp = float(ws[ipk])
            d_a = max(ts[ipk] - ts[0], abs(wp) / max_accel)
            d_d = max(ts[-1] - ts[jpk], abs(wp) / max_accel)
            d_h = max(abs(dth / wp) - (d_a + d_d) / 2, 0.0)
            runs.append((float(ts[0]), d_a, d_h, d_d, wp))
        k = j
    if not runs:
        return TrapezoidGuess(0.0, ())
    t0 = runs[0][0]
    segs, tc = [], t0
    for ts0, d_a, d_h, d_d, wp in runs:
        gap = max(ts0 - tc, 0.0)
        mid = phases - 2
        d = (d_a,) + (d_h / mid,) * mid + (d_d,)
        a = (wp / d_a,) + (0.0,) * mid + (-wp / d_d,)
        segs.append((gap, d, a, 1.0 if wp >= 0 else -1.0))
        tc = max(tc, ts0) + d_a + d_h + d_d
    total = t0 + sum(g + sum(d) for g, d, _, _ in segs)
    if total > duration:                # squeeze rests and holds to fit into the signal
        f = duration / total * 0.999
        segs = [(g * f, (d[0],) + tuple(x * f for x in d[1:-1]) + (d[-1],), a, sg) for g, d, a, sg in segs]
        t0 *= f
    return TrapezoidGuess(t0, tuple(segs))


def knots(t0, segs):
    """[(gap, durations, knot rates after each phase)] -> RateProfile."""
    tc = max(t0, 0.0)
    ts, ws = [0.0, tc], [0.0, 0.0]
    for gap, d, rates in segs:
        tc += gap; ts.append(tc); ws.append(0.0)
        for dj, wj in zip(d, rates):
            tc += dj; ts.append(tc); ws.append(wj)
        ws[-1] = 0.0                      # each segment ends at rest (an equality of the NLP)
    return RateProfile(np.array(ts), np.array(ws))


def profile_from_x(xv, guess: TrapezoidGuess) -> RateProfile:
    xv = np.asarray(xv, float).ravel()
    P = guess.phases
    segs = []
    for k in range(len(guess.segments)):
        v = xv[1 + (1 + 2 * P) * k: 1 + (1 + 2 * P) * (k + 1)]
        d = np.maximum(v[1:1 + P], 0.0)
        segs.append((max(v[0], 0.0), d, np.cumsum(v[1 + P:] * d)))
    return knots(xv[0], segs)


def sampled_cost(problem: Problem, prof: RateProfile) -> float:
    tr = prof.sample(problem.signal.t, r=problem.r, axis=problem.axis)
    return float(np.mean((tr.a_cue - problem.signal.a) ** 2))


def polish(problem: Problem, xv, guess: TrapezoidGuess, prof: RateProfile, max_params: int = 150) -> RateProfile:
    """Refine an NLP solution on the exact sampled objective (the reported metric).

    The quadrature objective sees the sampled reference through an interpolant, which biases
    breakpoints by a fraction of a sample where the reference has corners.  Here each segment
    is re-parameterised with box bounds only — rest before it, knot rates s*omega_j in
    [0, max_rate], and phase durations |omega_j - omega_(j-1)| / max_accel + tau_j, tau_j >= 0 —
    so the rate and acceleration caps hold by construction.  The result is kept only if it
    lowers the sampled cost and stays within every limit (tilt, stroke, end of the signal).
    """
    from scipy.optimize import least_squares

    from .cue import violations as limit_violations

    lim, sig = problem.limits, problem.signal
    m = 1 - 1e-6
    amax, wmax = lim.max_accel * m, lim.max_rate * m
    P, K = guess.phases, len(guess.segments)
    if K == 0 or 1 + K * 2 * P > max_params:
        return prof
    if math.sqrt(sampled_cost(problem, prof)) > POLISH_BELOW:
        return prof       # the interpolation bias is far below such an error: not worth the time
    signs = [sg for _, _, _, sg in guess.segments]
    z0 = [max(xv[0], 0.0)]
    for k in range(K):
        v = xv[1 + (1 + 2 * P) * k: 1 + (1 + 2 * P) * (k + 1)]
        d = np.maximum(v[1:1 + P], 0.0)
        rates = np.concatenate([[0.0], np.cumsum(v[1 + P:] * d)])
        rates[-1] = 0.0
        mags = np.clip(signs[k] * rates[1:-1], 0.0, wmax)
        full = np.concatenate([[0.0], mags, [0.0]])
        tau = np.maximum(d - np.abs(np.diff(full)) / amax, 0.0)
        z0 += [max(v[0], 0.0), *mags, *tau]
    z0 = np.array(z0)
    lb = np.zeros_like(z0)
    ub = np.full_like(z0, float(sig.t[-1]))
    for k in range(K):
        base = 1 + k * 2 * P
        ub[base + 1: base + P] = wmax
    # the first segment's rest is the lead rest z[0]; pin it (least_squares needs lb < ub)
    ub[1] = 1e-12
    z0[0], z0[1] = z0[0] + z0[1], 0.0

    def build(z):
        segs = []
        for k in range(K):
            base = 1 + k * 2 * P
            mags = np.concatenate([[0.0], z[base + 1: base + P], [0.0]])
            d = np.abs(np.diff(mags)) / amax + z[base + P: base + 2 * P]
            segs.append((z[base], d, signs[k] * mags[1:]))
        return knots(z[0], segs)

    def resid(z):
        prof_z = build(z)
        tr = prof_z.sample(sig.t, r=problem.r, axis=problem.axis)
        overrun = max(prof_z.end_time - float(sig.t[-1]), 0.0)   # keep the profile inside the signal
        return np.append((tr.a_cue - sig.a) / math.sqrt(sig.t.size), 1e3 * overrun)

    z0 = np.clip(z0, lb, ub)
    opts = dict(bounds=(lb, ub), method="trf", diff_step=1e-7, ftol=1e-15, xtol=1e-15, gtol=1e-15,
                x_scale="jac", tr_solver="lsmr")
    try:
        # a short first pass; continue only where it pays (exact or near-exact references)
        sol = least_squares(resid, z0, max_nfev=3, **opts)
        if sol.cost < 0.99 * 0.5 * float(np.sum(resid(z0) ** 2)):
            sol = least_squares(resid, sol.x, max_nfev=100, **opts)
    except (ValueError, np.linalg.LinAlgError):
        return prof
    cand = build(sol.x)
    if cand.end_time > sig.t[-1] + 1e-9:
        return prof
    tr = cand.sample(sig.t, r=problem.r, axis=problem.axis)
    if limit_violations(tr, lim, problem.platform).any(1e-12):
        return prof
    return cand if sampled_cost(problem, cand) < sampled_cost(problem, prof) else prof
