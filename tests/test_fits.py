"""The fits against the thesis: baseline, segmented-trapezoid NLP and free-form optimum.

Reference values: thesis Tables II.1 (exp 1 parameters), II.3 conditions (exp 2), II.5 (exp 3).
Each thesis problem is solved once per method (module fixtures) and checked for several properties.
"""
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tiltmpc import evaluate_segments, load_problem, solve
from tiltmpc.model.cue import G
from tiltmpc.model.platform_file import load_platform
from tiltmpc.methods.casadi_nlp import casadi_leg_lengths
from tiltmpc.problem import Limits, Problem
from tiltmpc.signals.thesis_signals import roundabout
from tiltmpc.methods.trapezoid_fit import level_cap

THESIS = Path(__file__).resolve().parent.parent / "problems" / "thesis"
NAMES = ("exp1_benchmark", "exp2_roundabout", "exp3_drift")


@pytest.fixture(scope="module")
def solved():
    out = {}
    for name in NAMES:
        p = load_problem(THESIS / f"{name}.toml")
        out[name] = (p, {m: solve(p, m) for m in ("baseline", "nlp", "freeform")})
    return out


def test_exp1_recovers_table_II_1(solved):
    p, res = solved["exp1_benchmark"]
    r = res["nlp"]
    assert r.status == "optimal"
    assert len(r.segments) == 1
    s = r.segments[0]
    # Table II.1: T = 6 s, t_acc = 1.5 s, t_dec = 4.5 s, omega_max = 0.09 rad/s (1e-3 relative)
    assert (s.T, s.t_acc, s.t_dec, s.omega_max) == pytest.approx((6.0, 1.5, 4.5, 0.09), rel=1e-3)
    assert s.t_start == pytest.approx(1.0, abs=1e-3)
    assert r.metrics.rms_error_g < 1e-4


def test_exp2_meets_thesis_fit_conditions(solved):
    p, res = solved["exp2_roundabout"]
    r = res["nlp"]
    # thesis condition b): final tilt matching the sustained lateral acceleration (within 0.2 deg)
    v, R = 25 / 3.6, 20.0
    th_sustained = math.asin(v ** 2 / R / G)
    assert abs(r.trajectory.theta[-1] - th_sustained) < math.radians(0.2)
    assert r.metrics.rms_error_g < 1e-2          # condition a) tightened to the 1e-2 g
    assert np.max(np.abs(r.trajectory.omega)) <= math.radians(3.5) * (1 + 1e-9)


def test_exp3_no_worse_than_table_II_5(solved):
    p, res = solved["exp3_drift"]
    r = res["nlp"]
    # Table II.5's own parameters on the same signal, jumps executed at the 100 deg/s^2 cap
    ref = evaluate_segments(p, p.reference.segments, p.reference.t_start, realize_jumps=True)
    assert np.max(np.abs(ref.trajectory.alpha)) <= math.radians(100) * (1 + 1e-9)
    assert r.metrics.rms_error_g <= ref.metrics.rms_error_g
    assert np.max(np.abs(r.trajectory.alpha)) <= math.radians(100) * (1 + 1e-9)
    assert len(r.segments) >= 2                   # bidirectional: several segments


@pytest.mark.parametrize("name", NAMES)
def test_every_trajectory_respects_its_limits(solved, name):
    p, res = solved[name]
    for m, r in res.items():
        if m == "baseline":
            # the thesis method caps the rate only (tilt and stroke unchecked), and its velocity
            # jumps are executed at the acceleration cap: those two caps must hold
            assert np.all(np.abs(r.trajectory.omega) <= p.limits.max_rate * (1 + 1e-9))
            assert np.all(np.abs(r.trajectory.alpha) <= p.limits.max_accel * (1 + 1e-9))
            continue
        v = r.metrics.violations
        assert not v.any(1e-9), (m, v)
        tr = r.trajectory
        assert np.all(np.abs(tr.omega) <= p.limits.max_rate * (1 + 1e-9))
        assert np.all(np.abs(tr.alpha) <= p.limits.max_accel * (1 + 1e-9))
        assert np.all(np.abs(tr.theta) <= p.limits.max_tilt)
        # the cue column is the model of the tilt columns (Eq. 4)
        assert tr.a_cue == pytest.approx(G * np.sin(tr.theta) + p.r * tr.alpha)


@pytest.mark.parametrize("name", NAMES)
def test_nlp_at_least_as_good_as_baseline(solved, name):
    p, res = solved[name]
    assert res["nlp"].metrics.rms_error_g <= res["baseline"].metrics.rms_error_g * (1 + 1e-9)


def test_exp2_nlp_within_the_target_ratio_of_the_free_form(solved):
    # the chained levels reach nlp_target_ratio (1.2) of the NLP's own (coarse) free-form bound on
    # exp2, the thesis roundabout (67 levels: the level cap must allow them), and say so
    p, res = solved["exp2_roundabout"]
    r, f = res["nlp"], res["freeform"]
    assert r.status == "optimal" and r.details.target_met
    assert r.details.ratio_to_free_form <= p.settings.nlp_target_ratio
    # against the full free form: the coarse bound's own offset allowed (as the held-out test)
    coarse_over_full = r.details.free_form_rms_error_g / f.metrics.rms_error_g
    assert r.metrics.rms_error_g <= p.settings.nlp_target_ratio * max(coarse_over_full, 1.0) * f.metrics.rms_error_g
    assert r.details.levels <= level_cap(p)


def test_level_cap_is_one_level_per_two_setpoint_periods():
    from dataclasses import replace
    from tiltmpc.signals.signal import Signal
    t = np.arange(0.0, 11.7 + 1e-9, 0.01)
    p = Problem("cap", Signal(t, np.zeros_like(t)), Limits())
    assert p.settings.controller_rate_hz == 20.0
    assert level_cap(p) == math.ceil(11.7 * 20.0 / 2)                            # 117
    assert level_cap(replace(p, settings=replace(p.settings, controller_rate_hz=50.0))) == 293
    short = Problem("short", Signal(t[:51], np.zeros(51)), Limits())           # 0.5 s: the floor
    assert level_cap(short) == 8
    long = Problem("long", Signal(np.arange(0.0, 100.0, 0.05), np.zeros(2000)), Limits())
    assert level_cap(long) == 400                                                  # the dense QP's ceiling


def test_search_at_the_level_cap_does_not_fit_the_baseline():
    # a smooth signal whose free form renders it almost exactly: more levels keep helping, the
    # search ends at the (here lowered) cap, and the thesis baseline's coarser segments are not fitted
    from dataclasses import replace
    p0 = Problem("c", _clothoid_tightening().scaled(0.5), Limits(max_rate=math.radians(6)))
    p = replace(p0, settings=replace(p0.settings, controller_rate_hz=1.0))       # cap: a level per 2 s
    cap = level_cap(p)
    assert cap == max(8, math.ceil(p.signal.duration / 2 - 1e-9)) < 20
    r = solve(p, "nlp")
    assert not r.details.target_met and r.details.levels == cap
    assert r.details.baseline_rms_error_g is None
    assert any(f"level cap ({cap})" in w for w in r.warnings), r.warnings
    assert r.status == "suboptimal" and not r.metrics.violations.any(1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_nlp_within_1_5x_of_free_form(solved, name):
    p, res = solved[name]
    assert res["nlp"].metrics.rms_error_g <= 1.5 * res["freeform"].metrics.rms_error_g + 1e-6


def test_casadi_leg_lengths_equal_closed_form():
    g = load_platform()
    import casadi as ca
    th = ca.SX.sym("th")
    f = ca.Function("f", [th], [casadi_leg_lengths(g, th, "roll")])
    for angle in np.linspace(-0.3, 0.3, 7):
        assert np.array(f(angle)).ravel() == pytest.approx(g.leg_lengths_tilt(angle)[0], abs=1e-12)


def test_short_stroke_is_honoured():
    """A deliberately short stroke: the fit stays inside it where the long-stroke fit would not."""
    sig = roundabout(25.0, 20.0, straight_s=1.0, transition_m=30.0, hold_s=2.0)
    lim = Limits(max_rate=math.radians(6))
    long = Problem("long", sig, lim, platform=replace(load_platform(), stroke=0.4))
    short = Problem("short", sig, lim, platform=replace(load_platform(), stroke=0.12))
    r_long = solve(long, "nlp")
    lengths = short.platform.leg_lengths_tilt(r_long.trajectory.theta)
    assert lengths.max() > short.platform.leg_max + 1e-3        # would violate the short stroke
    r_short = solve(short, "nlp")
    L = short.platform.leg_lengths_tilt(r_short.trajectory.theta)
    assert L.max() <= short.platform.leg_max and L.min() >= short.platform.leg_min
    assert r_short.status in ("out_of_reach", "suboptimal")
    assert any("try scale <=" in w for w in r_short.warnings)


def test_out_of_reach_signal_returns_best_feasible_with_warning():
    sig = roundabout(40.0, 20.0, straight_s=1.0, transition_m=20.0, hold_s=2.0)   # 0.63 g sustained
    p = Problem("big", sig, Limits(max_rate=math.radians(6)))
    r = solve(p, "nlp")
    assert r.status == "out_of_reach" and r.ok
    assert not r.metrics.violations.any(1e-9)
    (w,) = [w for w in r.warnings if "exceeds the largest renderable" in w]
    # reachable: g sin(18.46 deg) = 0.317 g of a 0.63 g sustained signal -> scale <= 0.50
    assert "try scale <= 0.50" in w
    # the thesis baseline caps the rate only: it tilts past the stroke, and says so
    b = solve(p, "baseline")
    assert b.status == "violates_limits" and not b.ok
    assert any("must not be sent to a platform" in w for w in b.warnings)


def test_baseline_segments_follow_sign_changes():
    # a slow sine over 1.5 periods: the implied tilt rises, falls, rises, falls: four runs
    t = np.arange(0, 12.0, 0.01)
    from tiltmpc.signals.signal import Signal
    a = 0.15 * G * np.sin(2 * np.pi * t / 8.0)
    p = Problem("sine", Signal(t, a), Limits(max_rate=math.radians(6)))
    r = solve(p, "baseline")
    signs = [np.sign(s.omega_max) for s in r.segments if abs(s.omega_max) > 1e-4]
    assert signs == [1, -1, 1, -1]


def test_tilt_interval_is_the_casadi_stroke_constraint():
    # the free form bounds theta by geometry.tilt_range instead of six leg constraints per sample:
    # inside the interval every casadi leg length is within the stroke, just outside one is not
    import casadi as ca
    g = load_platform()
    th = ca.SX.sym("th")
    for axis in ("roll", "pitch"):
        f = ca.Function("f", [th], [casadi_leg_lengths(g, th, axis)])
        lo, hi = g.tilt_range(axis)
        for edge, out in ((hi, 1e-6), (lo, -1e-6)):
            inside = np.array(f(edge - np.sign(out) * 1e-6)).ravel()
            outside = np.array(f(edge + out)).ravel()
            assert np.all((inside >= g.leg_min) & (inside <= g.leg_max))
            assert np.any((outside < g.leg_min) | (outside > g.leg_max))


# ------------------------------------------------------------------------------------------
# held-out signals (made here, never bundled) and the automatic segment count
# ------------------------------------------------------------------------------------------
def _clothoid_tightening():
    """Clothoid into a 120 m curve that tightens through a second clothoid to 45 m, braking
    from 70 to 45 km/h along it (the rate changes level without stopping)."""
    from tiltmpc.signals.maneuvers import PathPiece, path_signal
    pieces = [PathPiece(40.0), PathPiece(60.0, 0.0, 1 / 120), PathPiece(50.0, 1 / 120, 1 / 120),
              PathPiece(40.0, 1 / 120, 1 / 45), PathPiece(35.0, 1 / 45, 1 / 45), PathPiece(30.0, 1 / 45, 0.0)]
    return path_signal(pieces, [[0.0, 70.0], [120.0, 60.0], [255.0, 45.0]], lead_s=1.0, tail_s=1.0,
                       rate_hz=50.0)


def _mixed_drive():
    """A 40 s drive at 20 Hz: left and right curves of several radii at varying speed."""
    from tiltmpc.signals.maneuvers import PathPiece, path_signal
    pieces = []
    for k in (1 / 90, -1 / 150, 1 / 60, -1 / 200, 1 / 110):
        pieces += [PathPiece(80.0), PathPiece(35.0, 0.0, k), PathPiece(45.0, k, k), PathPiece(35.0, k, 0.0)]
    sig = path_signal(pieces, [[0.0, 55.0], [400.0, 40.0], [800.0, 60.0]], lead_s=1.0, tail_s=1.0, rate_hz=20.0)
    return sig.window(0.0, 40.0)


HELD_OUT = {
    "clothoid_tightening_6dps_x0.5": (lambda: _clothoid_tightening().scaled(0.5), math.radians(6)),
    "clothoid_tightening_3dps_x0.6": (lambda: _clothoid_tightening().scaled(0.6), math.radians(3)),
    "mixed_drive_6dps": (_mixed_drive, math.radians(6)),
}


@pytest.fixture(scope="module")
def held_out():
    out = {}
    for name, (make, rate) in HELD_OUT.items():
        p = Problem(name, make(), Limits(max_rate=rate))
        out[name] = (p, solve(p, "nlp"), solve(p, "freeform"))
    return out


@pytest.mark.parametrize("name", sorted(HELD_OUT))
def test_nlp_within_target_of_free_form_or_says_why(held_out, name):
    p, r, f = held_out[name]
    ratio = r.metrics.rms_error_g / f.metrics.rms_error_g
    assert not r.metrics.violations.any(1e-9)
    assert r.details.ratio_to_free_form == pytest.approx(r.metrics.rms_error_g / r.details.free_form_rms_error_g)
    if r.status == "optimal":
        # within nlp_target_ratio (1.2) of the free form; the NLP's own free form is solved
        # on a coarse grid, so against the full one allow what the coarse estimate itself is off by
        coarse_over_full = r.details.free_form_rms_error_g / f.metrics.rms_error_g
        assert ratio <= p.settings.nlp_target_ratio * max(coarse_over_full, 1.0) * (1 + 1e-9)
        assert coarse_over_full < 1.1             # the coarse bound is a close estimate
    else:
        assert r.status == "suboptimal"
        assert any("free form" in w for w in r.warnings), r.warnings


@pytest.mark.parametrize("name", sorted(HELD_OUT))
def test_automatic_count_is_the_fewest_tried(held_out, name):
    p, r, _ = held_out[name]
    n, tried = r.details.levels, r.details.levels_tried
    assert n in tried
    if r.details.target_met and n > 1:
        assert n - 1 in tried                      # the next smaller count was tried and missed
    assert r.details.n_segments == len(r.segments) <= n


def test_chained_segments_hand_over_at_speed(held_out):
    """A curve that tightens is fitted by segments that hand over without stopping (t_dec = 0)."""
    p, r, _ = held_out["clothoid_tightening_6dps_x0.5"]
    assert any(s.t_dec == 0 for s in r.segments[:-1])
    # the profile is executable as given: continuous rate, every ramp within the acceleration cap
    assert r.profile.max_slope() <= p.limits.max_accel * (1 + 1e-9)


def test_fixed_segment_count_is_honoured():
    from dataclasses import replace
    p0, _, _ = (lambda pr: (pr, None, None))(Problem("c", _clothoid_tightening().scaled(0.5),
                                                     Limits(max_rate=math.radians(6))))
    p = replace(p0, settings=replace(p0.settings, segments=2))
    r = solve(p, "nlp")
    assert r.details.levels == 2 and r.details.levels_tried == (2,)
    assert len(r.segments) <= 2


def _slow_ramp(max_rate):
    # a case of its own kind: 0 -> 0.08 g over 150 s (tilt rate ~0.5 % of a 3 deg/s cap)
    from tiltmpc.signals.signal import Signal
    t = np.arange(0.0, 150.0 + 1e-9, 0.1)
    return Problem("slow_ramp", Signal(t, 0.08 * G * t / t[-1]), Limits(max_rate=max_rate))


@pytest.mark.parametrize("max_rate", [math.radians(3), math.radians(400)])
def test_slow_ramp_is_tilted_not_rest(max_rate):
    p = _slow_ramp(max_rate)
    th_end = math.asin(0.08)
    for method in ("baseline", "nlp"):
        r = solve(p, method)
        assert r.trajectory.theta[-1] == pytest.approx(th_end, rel=0.02), method
        assert r.metrics.rms_error_g < 1e-3, method          # no-tilt would be 0.046 g
        if r.status == "optimal" and method == "nlp":
            assert r.details.ratio_to_free_form <= p.settings.nlp_target_ratio


def test_segmentation_does_not_depend_on_the_rate_cap():
    from tiltmpc.methods.baseline import segment_spans
    for make in (lambda lim: _slow_ramp(lim), lambda lim: Problem("c", _mixed_drive(), Limits(max_rate=lim))):
        spans = [segment_spans(make(math.radians(c))) for c in (1.0, 3.0, 6.0, 500.0)]
        assert spans[0] and all(s == spans[0] for s in spans)


def test_nlp_never_optimal_when_the_free_form_is_better_than_the_target():
    # a signal with a fast oscillation the trapezoid cannot follow within a few levels of the cap
    from dataclasses import replace
    from tiltmpc.signals.signal import Signal
    t = np.arange(0.0, 12.0, 0.02)
    p0 = Problem("wobble", Signal(t, 0.05 * G * np.sin(2 * np.pi * 0.8 * t) * (t > 1)),
                 Limits(max_rate=math.radians(6)))
    p = replace(p0, settings=replace(p0.settings, segments=1))
    r = solve(p, "nlp")
    assert r.details.ratio_to_free_form > p.settings.nlp_target_ratio
    assert r.status == "suboptimal"
    assert any("free form" in w for w in r.warnings)


def test_a_fixed_count_is_the_best_guide_whatever_the_target():
    # with segments = N the count's fit is the result: every knot-placement guide is tried for it,
    # so the target (which only steers the search) must not change it (review finding: an early
    # exit on the first guide meeting the target cost slalom 1.3 % RMS at 6 levels)
    from tiltmpc.methods.casadi_nlp import _dense_qp, free_form_bound
    from tiltmpc.methods.trapezoid_fit import fit_auto

    p = load_problem(THESIS.parent / "maneuvers" / "slalom.toml")
    _, w_ref, _, _ = free_form_bound(p)
    met = fit_auto(p, w_ref, math.inf, _dense_qp, levels=6, refine_nfev=0)
    missed = fit_auto(p, w_ref, 0.0, _dense_qp, levels=6, refine_nfev=0)
    assert met.rms == missed.rms


def test_nlp_is_not_optimal_against_a_free_form_bound_that_did_not_converge():
    # adversarial report: with max_iter = 1 the coarse free form stopped (suboptimal, RMS 3x its
    # optimum) and the NLP said `optimal`, "0.97x the free form", 3.1x the real bound
    base = load_problem(THESIS / "exp2_roundabout.toml")
    pr = replace(base, settings=replace(base.settings, max_iter=1))
    res = solve(pr, "nlp")
    assert res.status == "suboptimal"
    assert any("did not converge (it is suboptimal)" in w for w in res.warnings), res.warnings


def test_a_fixed_count_beyond_one_level_per_sample_step_is_refused():
    # adversarial report: segments = 100000 on 1171 samples reported `levels: 100000` for 1166 fitted
    from tiltmpc.errors import ProblemError
    base = load_problem(THESIS / "exp2_roundabout.toml")
    with pytest.raises(ProblemError, match=r"settings.segments = 100000 is more than the signal's 1170 sample steps"):
        solve(replace(base, settings=replace(base.settings, segments=100000)), "nlp")
