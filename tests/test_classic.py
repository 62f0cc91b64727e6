"""tiltmpc.methods.classic: the classical tilt-coordination channel (the causal peer baseline)."""
import math
import numpy as np
import pytest

from tiltmpc.methods.classic import OMEGA_N_SWEEP, channel_for, channel_trajectories, limit_tilt, lowpass2
from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError
from tiltmpc.solution import solve
from tiltmpc.problem import METHODS, Limits, Problem
from tiltmpc.problem_file import load_problem
from tiltmpc.signals.signal import Signal
from tiltmpc.signals.thesis_signals import roundabout

EXP2 = "problems/thesis/exp2_roundabout.toml"


def test_lowpass_is_the_critically_damped_second_order():
    # step response of wn^2 / (s + wn)^2: 1 - (1 + wn t) exp(-wn t) (exact at the samples for a
    # zero-order-held step); the filter starts at steady state on the first sample
    dt, wn = 0.01, 3.0
    t = np.arange(0, 5, dt)
    x = np.ones_like(t)
    x[0] = 0.0
    y = lowpass2(x, dt, wn)
    tk = t[1:] - dt                                   # the step starts after the first sample
    np.testing.assert_allclose(y[1:], 1 - (1 + wn * tk) * np.exp(-wn * tk), atol=1e-9)
    np.testing.assert_allclose(lowpass2(np.full(50, 2.5), dt, [1.0, 10.0]), 2.5, rtol=1e-9)


def test_limiter_keeps_the_caps_and_never_overshoots():
    rng = np.random.default_rng(2)
    dt, rate, acc, lo, hi = 0.01, 0.1, 1.5, -0.2, 0.25
    target = np.cumsum(rng.normal(0, 0.05, 1500))     # a wild command, far outside the interval
    th, om, al = limit_tilt(target, dt, rate, acc, lo, hi)
    assert np.max(np.abs(om)) <= rate + 1e-12 and np.max(np.abs(al)) <= acc + 1e-12
    assert th.max() <= hi + 1e-12 and th.min() >= lo - 1e-12
    # exact integration of the held acceleration
    np.testing.assert_allclose(th[1:], th[:-1] + om[:-1] * dt + al[:-1] * dt * dt / 2, atol=1e-12)
    # a constant target inside the interval is reached and held without overshoot
    th, om, _ = limit_tilt(np.full(600, 0.2), dt, rate, acc, lo, hi)
    assert th.max() <= 0.2 + 1e-12 and th[-1] == pytest.approx(0.2, abs=acc * dt * dt)
    assert th[int(0.2 / rate / dt) + 20] == pytest.approx(0.2, abs=1e-3)    # at the rate cap, then braking


def test_channel_is_causal():
    t = np.arange(0, 8, 0.01)
    a = 1.5 * np.sin(0.8 * t)
    b = a.copy()
    b[t > 4.0] += 2.0
    ch = channel_for(load_problem(EXP2), 5.0)
    A = channel_trajectories(t, a, ch)              # (theta, omega, alpha), one row per frequency
    B = channel_trajectories(t, b, ch)
    before = t <= 4.0
    for x, y in zip(A, B):
        np.testing.assert_array_equal(x[0, before], y[0, before])
    assert np.max(np.abs(A[0] - B[0])) > 1e-3


def test_solve_classic_picks_the_best_swept_frequency_and_keeps_every_limit():
    assert "classic" in METHODS
    p = load_problem(EXP2)
    r = solve(p, "classic")
    assert r.method == "classic" and r.ok and not r.metrics.violations.any(1e-9)
    sweep = np.array(r.details.sweep_rms_g)
    assert r.metrics.rms_error_g == pytest.approx(sweep.min(), rel=1e-9)
    assert r.details.omega_n_rad_s in OMEGA_N_SWEEP and r.details.zeta == 1.0
    # out of reach (0.55 g peak on an 18.5 deg stroke): the tilt stays inside stroke and cap
    big = Problem("big", roundabout(hold_s=2.0).scaled(2.2), limits=Limits(max_rate=math.radians(6.0)))
    rb = solve(big, "classic")
    assert rb.status == "out_of_reach" and not rb.metrics.violations.any(1e-9)
    # braking into the stroke's edge at the acceleration cap, the jerk-limited legs overshot it by
    # 0.09 mm, and the clamp broke the leg jerk cap (no setpoints: violates_limits); the execution
    # stage now scales the legs' excursion (here by 0.9991) and the stream keeps every cap
    assert rb.execution is not None and any("excursion from home was scaled" in w for w in rb.warnings)
    assert rb.execution.rates[2] <= big.platform.max_leg_jerk and rb.execution.stroke_clamped == 0
    lo, hi = big.platform.tilt_range("roll")
    assert rb.trajectory.theta.max() > 0.95 * min(hi, big.limits.max_tilt)


def test_bad_channel_values_are_problem_errors():
    from tiltmpc.methods.classic import ClassicChannel
    with pytest.raises(ProblemError, match="omega_n"):
        ClassicChannel(omega_n=0.0, max_rate=0.1, max_accel=1.0, tilt_lo=-0.3, tilt_hi=0.3)
    with pytest.raises(ProblemError, match="tilt interval"):
        ClassicChannel(omega_n=1.0, max_rate=0.1, max_accel=1.0, tilt_lo=0.1, tilt_hi=0.3)


def test_cli_solve_classic(tmp_path):
    from tiltmpc.cli import main
    assert main(["solve", EXP2, "--method", "classic", "--out", str(tmp_path), "--no-plot"]) == 0
    import json
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["method"] == "classic" and s["classic_omega_n_rad_s"] > 0
    head = (tmp_path / "trajectory.csv").read_text().splitlines()[0]
    assert head.startswith("t,a_ref,theta,omega,alpha,a_cue,")     # columns are only ever appended


def test_signal_of_a_problem_unchanged_by_classic():
    sig = Signal(np.arange(0, 3, 0.01), np.full(300, 0.5), "flat")
    r = solve(Problem("flat", sig), "classic")
    np.testing.assert_array_equal(r.a_ref, sig.a)
    assert r.trajectory.theta[-1] == pytest.approx(math.asin(0.5 / G), abs=1e-3)


def test_compare_shows_the_causal_mpc_against_classic():
    from tiltmpc.batch.compare import compare
    from tiltmpc.batch.compare_report import comparison_markdown
    rows = [{"problem": "p", "method": m, "status": "optimal", "rms_error_g": str(v), "max_abs_error_g": "0.1",
             "worst_violation": "0", "mpc_nopreview_rms_error_g": "0.03" if m == "mpc" else ""}
            for m, v in (("baseline", 0.05), ("mpc", 0.01), ("classic", 0.04))]
    md = comparison_markdown(compare(rows))
    assert "MPC no-preview / classic RMS" in md and "| 0.75 |" in md          # 0.03 / 0.04
    assert "mpc without preview vs classic" in md and "<= ×0.8 on 1 of 1" in md


def _two_channel_problem(scale: float = 1.0):
    """Braking into a left turn (both channels), rigid-body cue, 6 deg/s (tests' own signal)."""
    from tiltmpc.problem import Settings
    t = np.arange(0.0, 12.0, 0.01)
    ramp = lambda t0, t1: np.clip((t - t0) / (t1 - t0), 0.0, 1.0)   # noqa: E731
    lat = 2.5 * scale * (ramp(4.0, 5.5) - ramp(9.0, 10.5))
    lon = -3.0 * scale * (ramp(1.0, 1.8) - ramp(5.0, 6.0))
    sig = Signal(t=t, a=lat, a_long=lon, name="brake_turn", provenance="tests/test_classic.py")
    return Problem("brake_turn", sig, limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(18.0)),
                   settings=Settings(cue_model="rigid-body"), method="classic")


def test_two_channel_classic_runs_a_roll_and_a_pitch_channel_inside_a_common_tilt_box():
    # roll on the lateral channel, pitch on the longitudinal one, each swept for its own wn; the
    # stroke kept by fixed intervals s [lo, hi] per axis (s: tilt_box_scale), so the pose is inside
    # the stroke whatever both channels do (checked on the exact legs of the result's pose)
    from tiltmpc.methods.classic import ClassicChannel, tilt_box_scale
    from tiltmpc.model.pose import pose_legs_and_jacobian
    pr = _two_channel_problem()
    res = solve(pr, "classic", execute=False)
    d, m, tr, geo = res.details, res.metrics, res.trajectory, pr.platform
    s = tilt_box_scale(pr)
    assert 0 < s <= 1 and d.tilt_box_scale == s and d.pitch_omega_n_rad_s in OMEGA_N_SWEEP
    assert not m.violations.any(1e-9)
    L, _ = pose_legs_and_jacobian(geo, tr.roll, tr.pitch, tr.surge, tr.sway)
    assert L.min() >= geo.leg_min and L.max() <= geo.leg_max
    # every corner of the box is inside at s and some corner leaves it just above s (when s < 1)
    lo_r, hi_r = geo.tilt_range("roll")
    lo_p, hi_p = geo.tilt_range("pitch")
    cap = pr.limits.max_tilt
    corners = [(r, p) for r in (max(-cap, lo_r), min(cap, hi_r)) for p in (max(-cap, lo_p), min(cap, hi_p))]

    def legs(k):
        return pose_legs_and_jacobian(geo, [k * r for r, _ in corners], [-k * p for _, p in corners], [0] * 4, [0] * 4)[0]
    assert legs(s).min() >= geo.leg_min and legs(s).max() <= geo.leg_max
    if s < 1:
        out = legs(s * 1.01)
        assert out.min() < geo.leg_min or out.max() > geo.leg_max
    # each axis is the one-axis channel at its chosen wn within its scaled interval
    for axis, a, theta, wn in (("roll", pr.signal.a, tr.roll, d.omega_n_rad_s),
                               ("pitch", pr.signal.a_long, -tr.pitch, d.pitch_omega_n_rad_s)):
        lo, hi = geo.tilt_range(axis)
        ch = ClassicChannel(omega_n=wn, max_rate=pr.limits.max_rate, max_accel=pr.limits.max_accel,
                            tilt_lo=s * max(-cap, lo), tilt_hi=s * min(cap, hi))
        th, _, _ = channel_trajectories(pr.signal.t, a, ch, r=pr.r)
        np.testing.assert_allclose(theta, th[0], atol=1e-15)
    # both channels rendered: the longitudinal error well under the signal's own RMS
    assert m.rms_error_g_long < 0.5 * float(np.sqrt(np.mean(pr.signal.a_long ** 2))) / G
    assert {"classic_pitch_omega_n_rad_s", "classic_tilt_box_scale"} <= set(d.summary())


def test_two_channel_classic_is_causal():
    # the signal changed after t* leaves the pose before t* as it was (the sweep's wn held fixed)
    from tiltmpc.methods.classic import fit_classic
    from dataclasses import replace
    pr = _two_channel_problem()
    a = fit_classic(pr, sweep=(5.0,)).trajectory
    sig = pr.signal
    late = sig.t > 6.0
    other = replace(sig, a=np.where(late, -sig.a, sig.a), a_long=np.where(late, 1.0, sig.a_long))
    b = fit_classic(replace(pr, signal=other), sweep=(5.0,)).trajectory
    k = int(np.argmax(late))
    np.testing.assert_array_equal(a.roll[:k], b.roll[:k])
    np.testing.assert_array_equal(a.pitch[:k], b.pitch[:k])
    assert not np.array_equal(a.roll, b.roll)
