"""Ruckig jerk limiting: caps at every sample, tracking of feasible references, leg moves."""

import numpy as np
import pytest

from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.errors import ProblemError, WorkspaceError
from tiltmpc.model.platform_file import load_platform
from tiltmpc.platform.jerk import jerk_limit, move_legs
from tiltmpc.model.trapezoid import Segment, segments_to_profile

DT = 0.01  # [s] the signals' 100 Hz grid
EXP3 = [(1.9, 1.33, 0, 0.085), (0.4, 0.12, 0.12, -0.085), (1, 0, 0.4, 0.085), (1.7, 0.34, 0.34, -0.085),
        (0.2, 0, 0, 0.085), (0.8, 0, 0.44, -0.085)]   # thesis Table II.5


def random_trapezoids(seed, n_seg=4):
    rng = np.random.default_rng(seed)
    segs = []
    for _ in range(n_seg):
        T = rng.uniform(0.3, 1.5)
        ta = rng.uniform(0, T / 2)
        segs.append(Segment(T, ta, rng.uniform(0, T - ta), rng.uniform(-0.12, 0.12)))
    prof = segments_to_profile(segs, 0.5)
    return prof.sample(np.arange(0, prof.end_time + 1.0, DT))


def caps_hold(res, vmax, amax, jmax, rel=1e-9):
    tr = res.trajectory
    assert np.max(np.abs(tr.omega)) <= vmax * (1 + rel)
    assert np.max(np.abs(tr.alpha)) <= amax * (1 + rel)
    # alpha is the cell mean of the rate; differences of cell means are window means of the jerk
    assert np.max(np.abs(np.diff(tr.alpha))) / DT <= jmax * (1 + rel)
    assert res.max_abs_jerk <= jmax * (1 + rel)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("rate_hz", [None, 20.0])
def test_caps_hold_at_every_sample(seed, rate_hz):
    traj = random_trapezoids(seed)
    vmax, amax, jmax = 0.1, 0.8, 4.0
    res = jerk_limit(traj, vmax, amax, jmax, rate_hz=rate_hz)
    caps_hold(res, vmax, amax, jmax)
    assert res.trajectory.t is not traj.t and np.array_equal(res.trajectory.t, traj.t)
    # the output's own samples are consistent: theta' = omega (trapezoid rule, O(dt^2 jerk))
    tr = res.trajectory
    assert np.max(np.abs(np.diff(tr.theta) - 0.5 * DT * (tr.omega[1:] + tr.omega[:-1]))) < 1e-6


def test_thesis_exp3_smoothed_and_reported():
    traj = segments_to_profile([Segment(*s) for s in EXP3], 1.0).sample(np.arange(0, 9.0 + DT / 2, DT))
    assert np.max(np.abs(traj.alpha)) > 10  # velocity jumps: the raw profile has a 17 rad/s^2 cell
    res = jerk_limit(traj, 0.1, 1.0, 5.0, rate_hz=20.0, a_ref=traj.a_cue)
    caps_hold(res, 0.1, 1.0, 5.0)
    assert res.before.rms_error_g == 0.0           # a_ref is the input's own cue
    assert res.after.rms_error_g == pytest.approx(res.cue_change.rms_error_g)
    assert res.cue_change.rms_error_g > 0
    # the cue's slope is bounded by the caps: |d/dt (g sin th + r alpha)| <= g vmax + r jmax
    bound = (9.80665 * 0.1 + traj.r * 5.0) * DT
    assert np.max(np.abs(np.diff(res.trajectory.a_cue))) <= bound * (1 + 1e-9)
    assert np.max(np.abs(np.diff(traj.a_cue))) > 10 * bound
    assert res.steps == pytest.approx(9.0 * 20, abs=3)


def test_feasible_reference_is_tracked_without_lag():
    # a smooth tilt whose rate, acceleration and jerk are inside the caps: theta = A sin(w t)
    t = np.arange(0, 6 + DT / 2, DT)
    A, w = 0.05, 1.2
    # cell-mean acceleration of omega = A w cos(w t) over [t - dt/2, t + dt/2]
    alpha = A * w * (np.cos(w * (t + DT / 2)) - np.cos(w * (t - DT / 2))) / DT
    traj = TiltTrajectory(t, A * np.sin(w * t), A * w * np.cos(w * t), alpha)
    # a short look-ahead follows a feasible reference closely (a long one trades tracking of smooth
    # references for anticipation of rate jumps; measured: 2.2e-5 rad at 0.05 s, 8.5e-4 rad at 0.2 s)
    res = jerk_limit(traj, 0.5, 2.0, 10.0, lookahead_s=0.05)
    dev = np.abs(res.trajectory.theta - traj.theta)
    assert np.max(dev[:-50]) < 5e-5    # the last 0.5 s: the target time is pinned to the end
    assert res.cue_change.rms_error_g < 1e-3


def test_bad_caps_and_start_state():
    traj = random_trapezoids(0)
    with pytest.raises(ProblemError, match="max_jerk"):
        jerk_limit(traj, 0.1, 1.0, 0.0)
    with pytest.raises(ProblemError, match="max_rate"):
        jerk_limit(traj, float("nan"), 1.0, 1.0)
    fast = TiltTrajectory(traj.t, traj.theta, traj.omega + 0.5, traj.alpha)
    with pytest.raises(ProblemError, match="starts at rate"):
        jerk_limit(fast, 0.1, 1.0, 1.0)


def test_move_legs_to_home_synchronised_and_capped():
    g = load_platform()
    rng = np.random.default_rng(7)
    start = g.home_length + rng.uniform(-0.08, 0.08, 6)
    v0 = rng.uniform(-0.05, 0.05, 6)
    vmax, amax, jmax, rate = g.max_leg_speed, g.max_leg_accel, 2.0, 20.0
    t, L, V = move_legs(start, v0, np.full(6, g.home_length), vmax, amax, jmax, rate, geometry=g)
    assert np.allclose(np.diff(t), 1 / rate) and t[0] == 0.0
    assert np.allclose(L[0], start) and np.allclose(V[0], v0)
    assert np.allclose(L[-1], g.home_length, atol=1e-12) and np.allclose(V[-1], 0, atol=1e-12)
    assert np.max(np.abs(V)) <= vmax * (1 + 1e-9)
    assert np.all((L >= g.leg_min) & (L <= g.leg_max))
    # samples are consistent with a jerk-bounded motion: |dV| <= amax * period
    assert np.max(np.abs(np.diff(V, axis=0))) <= amax / rate * (1 + 1e-9)


def test_move_legs_clamps_to_stroke_and_rejects_bad_targets():
    g = load_platform()
    # heading for the top end stop at full speed from 5 mm below it: braking needs more than 5 mm
    start = np.full(6, g.leg_max - 0.005)
    t, L, V = move_legs(start, np.full(6, 0.1), start, 0.1, 0.4, 2.0, 50.0, geometry=g)
    assert np.max(L) <= g.leg_max and np.any(L == g.leg_max)
    assert np.all(V[L == g.leg_max] == 0.0)
    with pytest.raises(WorkspaceError, match="leg 3 target length .* outside its stroke"):
        tgt = np.full(6, g.home_length)
        tgt[2] = g.leg_max + 0.01
        move_legs(np.full(6, g.home_length), np.zeros(6), tgt, 0.1, 0.4, 2.0, 20.0, geometry=g)
    with pytest.raises(ProblemError, match="start_lengths"):
        move_legs([0.8] * 5, np.zeros(6), np.full(6, 0.8), 0.1, 0.4, 2.0, 20.0)
    with pytest.raises(ProblemError, match="max_jerk"):
        move_legs(np.full(6, 0.8), np.zeros(6), np.full(6, 0.8), 0.1, 0.4, -1.0, 20.0)
