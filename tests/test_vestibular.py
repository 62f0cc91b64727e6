"""Tests of tiltmpc.metrics.vestibular against closed-form responses of the published models."""
import math

import numpy as np
import pytest

from tiltmpc.model.cue import G, TiltTrajectory
from tiltmpc.errors import ProblemError
from tiltmpc.metrics.vestibular import CANAL_TELBAN, OTOLITH_TELBAN, OTOLITH_YOUNG_MEIRY, ROTATION_THRESHOLD, perceived_rotation_rate, perceived_specific_force, perception_metrics, response, time_above

MODELS = [OTOLITH_TELBAN, OTOLITH_YOUNG_MEIRY, CANAL_TELBAN]


def _step_terms(tf):
    """Step response y(t) = r0 + sum r_i exp(p_i t) by Heaviside cover-up (distinct real poles)."""
    num, den = np.asarray(tf.num, float), np.asarray(tf.den, float)
    poles = np.roots(den)
    dden = np.polyder(den)
    r = [np.polyval(num, p) / (np.polyval(dden, p) * p) for p in poles]
    return tf.static_gain, poles.real, np.real(r)


def _step_closed_form(tf, t):
    r0, p, r = _step_terms(tf)
    return r0 + sum(ri * np.exp(pi * t) for pi, ri in zip(p, r))


def _ramp_closed_form(tf, t):
    """Response to x(t) = t: the integral of the step response."""
    r0, p, r = _step_terms(tf)
    return r0 * t + sum(ri * (np.exp(pi * t) - 1.0) / pi for pi, ri in zip(p, r))


def test_gains_of_the_published_models():
    # static gains from the transfer functions in tiltmpc/vestibular.py: 0.4, 0.4, 0; canal -> 458.4 / (5.73 * 80) = 1 at HF
    assert OTOLITH_TELBAN.static_gain == pytest.approx(0.4)
    assert OTOLITH_YOUNG_MEIRY.static_gain == pytest.approx(0.4)
    assert OTOLITH_TELBAN.normalized().static_gain == pytest.approx(1.0)
    assert CANAL_TELBAN.static_gain == 0.0
    assert abs(CANAL_TELBAN.frequency_response([1e4])[0]) == pytest.approx(458.4 / (5.73 * 80), rel=1e-3)
    with pytest.raises(ProblemError, match="zero static gain"):
        CANAL_TELBAN.normalized()


@pytest.mark.parametrize("tf", MODELS, ids=lambda m: m.name)
def test_zoh_step_response_is_exact_at_the_samples(tf):
    # a held step is exactly what ZOH assumes: discrete samples = continuous closed form
    dt = 0.01
    t = np.arange(0, 20, dt)
    y = response(tf, np.ones_like(t), dt, method="zoh", steady_start=False)
    # the first sample (t = 0) sees the step through the direct term only; compare from t = dt
    np.testing.assert_allclose(y[1:], _step_closed_form(tf, t[1:]), atol=1e-9)


@pytest.mark.parametrize("tf", MODELS, ids=lambda m: m.name)
def test_foh_ramp_response_is_exact(tf):
    # FOH is exact for piecewise-linear input: a ramp from 0 matches its closed-form response
    dt = 0.01
    t = np.arange(0, 15, dt)
    y = response(tf, t, dt, method="foh", steady_start=False)
    np.testing.assert_allclose(y, _ramp_closed_form(tf, t), atol=1e-8 * t[-1])


def test_steady_start_holds_a_constant_input():
    # a subject feeling 0.1 g for long perceives 0.1 g (unit static gain), no transient
    a = np.full(500, 0.1 * G)
    np.testing.assert_allclose(perceived_specific_force(a, 0.01), a, rtol=1e-9)
    np.testing.assert_allclose(perceived_rotation_rate(np.full(500, 0.05), 0.01), 0.0, atol=1e-9)


def test_canal_time_above_threshold_matches_closed_form():
    # a 4 deg/s rate step held for 8 s: the canal output 4 deg/s * step(t) decays below 3 deg/s at the
    # crossing of the closed-form step response; the raw rate stays above for all 8 s
    dt = 0.01
    t = np.arange(0, 12, dt)
    w = np.where((t > 0.5) & (t <= 8.5), math.radians(4.0), 0.0)
    tr = TiltTrajectory(t=t, theta=np.cumsum(w) * dt, omega=w, alpha=np.gradient(w, dt))
    m = perception_metrics(tr, tr.a_cue)
    # closed form: y = 4 [s(t - 0.5) - s(t - 8.5)] deg/s; after the stop the canal reports a rotation the
    # other way (post-rotatory after-effect), which also crosses the threshold
    tt = np.arange(0, 12, 1e-4)
    s = lambda x: np.where(x >= 0, _step_closed_form(CANAL_TELBAN, np.maximum(x, 0)), 0.0)
    y = 4.0 * (s(tt - 0.5) - s(tt - 8.5))
    onset = tt[np.argmax((tt > 0.5) & (y < 3.0))] - 0.5
    assert 1.0 < onset < 3.0 and np.min(y) < -3.0
    assert m.time_above_rotation_threshold_s == pytest.approx(8.0, abs=dt)
    assert m.time_above_canal_threshold_s == pytest.approx(np.mean(np.abs(y) > 3.0) * 12, abs=3 * dt)
    assert m.max_perceived_rotation_deg_s == pytest.approx(4.0, rel=0.01)
    assert m.rotation_threshold_deg_s == pytest.approx(3.0)
    # the cue equals the reference: nothing perceived wrong
    assert m.perceived_rms_error_g == 0.0


def test_perceived_error_of_a_constant_offset():
    # a sustained 0.01 g offset is perceived as 0.01 g (unit static gain, steady start)
    rng = np.random.default_rng(3)
    t = np.arange(0, 5, 0.01)
    th = 0.05 * np.sin(0.5 * t) + 0.002 * rng.standard_normal(t.size)
    tr = TiltTrajectory(t=t, theta=th, omega=np.gradient(th, 0.01), alpha=np.zeros_like(t))
    m = perception_metrics(tr, tr.a_cue - 0.01 * G)
    assert m.perceived_rms_error_g == pytest.approx(0.01, rel=1e-9)
    assert m.perceived_max_abs_error_g == pytest.approx(0.01, rel=1e-9)


def test_time_above_and_bad_input():
    assert time_above([0.0, 2.0, -3.0, 1.0], 1.5, 0.1) == pytest.approx(0.2)
    t = np.arange(10) * 0.01
    tr = TiltTrajectory(t=t, theta=np.zeros(10), omega=np.zeros(10), alpha=np.zeros(10))
    with pytest.raises(ProblemError, match="samples"):
        perception_metrics(tr, np.zeros(9))
    with pytest.raises(ProblemError, match="otolith model"):
        perception_metrics(tr, np.zeros(10), otolith="nope")
    with pytest.raises(ProblemError, match="threshold"):
        perception_metrics(tr, np.zeros(10), rotation_threshold=-1.0)
    with pytest.raises(ProblemError, match="finite"):
        perceived_rotation_rate([0.0, np.nan], 0.01)
    assert ROTATION_THRESHOLD == pytest.approx(math.radians(3.0))
