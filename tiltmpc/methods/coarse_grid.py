"""The coarse grid a fit starts from: the problem resampled at about 20 Hz (no casadi).

The NLP's target and start (the free form on this grid, :func:`tiltmpc.methods.casadi_nlp.free_form_bound`)
and the free form's warm start (:func:`tiltmpc.methods.casadi_nlp._coarse_start`) both solve the
problem on it.  The coarse reference at a sample is the fine signal's mean over the cell centred on
that sample (SI: s, m/s^2).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from tiltmpc.problem import Problem
from tiltmpc.signals.signal import Signal

COARSE_HZ = 20.0          # [Hz] grid of the free form that sets the NLP's target and start


def coarse_problem(problem: Problem, rate_hz: float = COARSE_HZ) -> Problem:
    """The problem on a uniform grid of about ``rate_hz`` over the same span (the reference is
    averaged over each coarse cell before it is sampled); the problem itself where the signal is
    not finer than that grid or too short for it to have 3 samples (a signal's least)."""
    sig = problem.signal
    k = max(1, int(round(1.0 / (sig.dt * rate_hz))))
    n_c = int(math.ceil((sig.t.size - 1) / k)) + 1
    if k == 1 or n_c < 3:
        return problem
    t_c = np.linspace(0.0, float(sig.t[-1]), n_c)
    a_avg = np.convolve(np.pad(sig.a, k, mode="edge"), _cell_mean_kernel(k), mode="same")[k:-k]
    return replace(problem, signal=Signal(t_c, np.interp(t_c, sig.t, a_avg), sig.name, sig.provenance))


def _cell_mean_kernel(k: int) -> np.ndarray:
    """Weights of the mean over a cell k fine samples wide centred on a sample: k samples for odd
    k (midpoint rule), k + 1 with halved ends for even k (trapezoid rule; k samples alone would
    centre the mean half a sample late, a lag the coarse bound then pays for on smooth signals)."""
    if k % 2:
        return np.ones(k) / k
    w = np.ones(k + 1)
    w[[0, -1]] = 0.5
    return w / k
