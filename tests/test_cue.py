"""Cue model and metrics."""
import math

import numpy as np
import pytest

from tiltmpc.model.cue import G, TiltTrajectory, cue
from tiltmpc.metrics.cue_error import error_metrics, metrics, violations
from tiltmpc.model.platform_file import load_platform
from tiltmpc.problem import Limits


def test_cue_eq4():
    # thesis Eq. 4 with r = 0.7 m: 5 deg tilt and 0.1 rad/s^2
    assert cue(math.radians(5), 0.1) == pytest.approx(G * math.sin(math.radians(5)) + 0.07)
    assert cue(0.2, 1.0, r=-0.7) == pytest.approx(G * math.sin(0.2) - 0.7)


def test_error_metrics_in_g():
    dt = 0.01
    ref = np.zeros(1000)
    out = np.full(1000, 0.05 * G)
    rms, mx, rms_lp, mx_lp = error_metrics(ref, out, dt)
    assert (rms, mx) == pytest.approx((0.05, 0.05))
    assert (rms_lp, mx_lp) == pytest.approx((0.05, 0.05), rel=1e-6)   # a constant passes the low-pass


def test_violations():
    t = np.arange(0, 1, 0.01)
    th = np.full_like(t, math.radians(25))
    tr = TiltTrajectory(t, th, np.full_like(t, 0.1), np.zeros_like(t))
    lim = Limits(max_rate=0.06, max_tilt=math.radians(20))
    v = violations(tr, lim, load_platform())
    assert v.rate_rad_s == pytest.approx(0.04)
    assert v.tilt_rad == pytest.approx(math.radians(5))
    assert v.accel_rad_s2 == 0.0
    assert v.stroke_m > 0                                   # 25 deg roll exceeds the 18.5 deg stroke limit
    m = metrics(tr, tr.a_cue, lim)
    assert m.rms_error_g == 0.0 and m.violations.any()
