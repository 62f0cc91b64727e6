"""Trapezoid profiles: closed forms, derivatives by finite differences, conversions."""
import math

import numpy as np
import pytest

from tiltmpc.errors import ProblemError
from tiltmpc.model.trapezoid import RateProfile, Segment, limit_jumps, profile_to_segments, segments_to_profile, simplify

TABLE_II_5 = [Segment(1.9, 1.33, 0, 0.085), Segment(0.4, 0.12, 0.12, -0.085), Segment(1, 0, 0.4, 0.085),
              Segment(1.7, 0.34, 0.34, -0.085), Segment(0.2, 0, 0, 0.085), Segment(0.8, 0, 0.44, -0.085)]


def test_single_trapezoid_closed_form():
    # Table II.1: final tilt = omega * (T - (t_acc + t_dec) / 2) = 0.09 * 3 = 0.27 rad
    p = segments_to_profile([Segment(6, 1.5, 4.5, 0.09)], t_start=1.0)
    t = np.array([0.5, 1.0, 1.75, 2.5, 7.0, 8.0])
    assert p.rate(t) == pytest.approx([0, 0, 0.045, 0.09, 0, 0], abs=1e-15)
    assert p.tilt(np.array([8.0]))[0] == pytest.approx(0.27, rel=1e-14)
    # during the ramp theta = alpha tau^2 / 2 with alpha = 0.06 rad/s^2
    assert p.tilt(np.array([2.0]))[0] == pytest.approx(0.06 * 1.0 ** 2 / 2, rel=1e-14)


def test_tilt_derivative_is_rate_and_mean_accel_is_rate_difference():
    p = segments_to_profile(TABLE_II_5[:4])
    t = np.linspace(0.05, 4.9, 97)
    h = 1e-6
    fd = (p.tilt(t + h) - p.tilt(t - h)) / (2 * h)
    assert fd == pytest.approx(p.rate(t), abs=1e-8)
    dt = 0.01
    assert p.mean_accel(t, dt) == pytest.approx((p.rate(t + dt / 2) - p.rate(t - dt / 2)) / dt, abs=1e-12)


def test_continuous_semantics_chain_and_jumps():
    # a segment with t_dec = 0 ends at full rate; the next ramps from there (thesis Table II.5 reading)
    p = segments_to_profile(TABLE_II_5)
    assert p.rate(np.array([2.0]))[0] == pytest.approx(0.085 - 0.1 / 0.12 * 0.17, abs=1e-12)
    assert p.max_slope() == math.inf                        # t_acc = 0 after a rest is a jump


def test_limit_jumps_respects_cap_and_keeps_tilt():
    amax = math.radians(100)
    p = segments_to_profile(TABLE_II_5)
    q = limit_jumps(p, amax)
    assert q.max_slope() <= amax * (1 + 1e-9)
    t = np.arange(0, 7, 0.01)
    tr = q.sample(t)
    assert np.max(np.abs(tr.alpha)) <= amax * (1 + 1e-9)
    # a jump centred between two holds keeps the tilt integral; where a neighbour is a ramp the
    # ramp is clipped there, which moves the tilt by at most |d omega| * (|d omega| / amax) / 2 per jump
    bound = sum(0.17 ** 2 / amax / 2 for _ in range(5))
    assert np.max(np.abs(q.tilt(t) - p.tilt(t))) <= bound
    # the jump between the two holds of segments 5 and 6 (t = 5.2 s) is executed symmetrically
    assert q.rate(np.array([5.2]))[0] == pytest.approx(0.0, abs=1e-12)


def test_profile_segment_round_trip():
    segs = [Segment(6, 1.5, 4.5, 0.09, 1.0)]
    back = profile_to_segments(segments_to_profile(segs))
    assert len(back) == 1
    assert (back[0].T, back[0].t_acc, back[0].t_dec, back[0].omega_max, back[0].t_start) == \
        pytest.approx((6, 1.5, 4.5, 0.09, 1.0))
    # a chained profile (ramp up, ramp to a second rate, ramp down) becomes two thesis segments
    chain = RateProfile(np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 0.05, 0.08, 0.0]))
    two = profile_to_segments(chain)
    assert [(s.T, s.t_acc, s.t_dec, s.omega_max) for s in two] == [
        pytest.approx((1.0, 1.0, 0.0, 0.05)), pytest.approx((2.0, 1.0, 1.0, 0.08))]
    again = segments_to_profile(two)
    t = np.linspace(0, 3, 31)
    assert again.tilt(t) == pytest.approx(chain.tilt(t), abs=1e-12)


def test_simplify_drops_collinear_knots():
    p = RateProfile(np.array([0, 1, 2, 3.0]), np.array([0, 1, 2, 0.0]))
    assert len(simplify(p).t) == 3


@pytest.mark.parametrize("kw, match", [
    (dict(T=0, t_acc=0, t_dec=0, omega_max=0.1), "T = 0"),
    (dict(T=1, t_acc=-0.1, t_dec=0, omega_max=0.1), "t_acc"),
    (dict(T=1, t_acc=0.6, t_dec=0.6, omega_max=0.1), "exceeds T"),
    (dict(T=1, t_acc=0.1, t_dec=0.1, omega_max=float("nan")), "omega_max"),
])
def test_segment_validation(kw, match):
    with pytest.raises(ProblemError, match=match):
        Segment(**kw)


def test_limit_jumps_never_exceeds_the_cap_on_random_profiles():
    # seeded random 1-3 segment thesis profiles (jumps, t_dec = 0 chains, short holds):
    # the executed profile's steepest piece is at most the cap (review finding: 888/20000 broke it)
    rng = np.random.default_rng(7)
    amax = math.radians(100)
    for _ in range(2000):
        segs = []
        for _ in range(rng.integers(1, 4)):
            T = rng.uniform(0.05, 2.0)
            t_acc = rng.uniform(0, T) * rng.integers(0, 2)
            t_dec = rng.uniform(0, T - t_acc) * rng.integers(0, 2)
            segs.append(Segment(T, t_acc, t_dec, rng.uniform(-0.1, 0.1)))
        q = limit_jumps(segments_to_profile(segs), amax)
        assert q.max_slope() <= amax * (1 + 1e-9)
    # the review's example: a ramp ending in a jump at the very end gets its room on the right
    q = limit_jumps(segments_to_profile([Segment(1.22, 1.21, 0, -0.1)]), amax)
    assert q.max_slope() <= amax * (1 + 1e-9)
