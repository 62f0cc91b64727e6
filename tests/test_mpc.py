"""Tests of tiltmpc.methods.osqp_mpc: the QP against LQR, the exact resampling, caps, preview modes."""
import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError
from tiltmpc.solution import solve
from tiltmpc.model.geometry import leg_lengths_and_slopes
from tiltmpc.model.platform_file import load_platform
from tiltmpc.methods.mpc_qp import MpcConfig, config_from_problem, discrete_model, parse_preview
from tiltmpc.methods.osqp_mpc import MpcController, build_mpc
from tiltmpc.methods.mpc import jerk_to_trajectory, preview_window
from tiltmpc.methods.predict import Predictor
from tiltmpc.problem import Limits, Problem, Settings
from tiltmpc.signals.thesis_signals import roundabout

R_HEAD = 0.7  # [m] thesis lever


def _lqr_matrices(cfg: MpcConfig, r: float = R_HEAD):
    """Stage/terminal/input weights of the MPC cost written as x'Qx + u'Ru (linearised at theta = 0)."""
    h = cfg.dt
    C = np.array([[G, 0.0, r]])
    Q = h * cfg.w_cue * C.T @ C + h * cfg.w_rate * np.diag([0.0, 1.0, 0.0])
    Qn = Q + np.diag([cfg.w_wash_tilt, cfg.w_wash_rate, cfg.w_wash_accel])
    Rm = np.array([[h * cfg.w_jerk]])
    return Q, Qn, Rm


def _riccati_plan(cfg, x0, r=R_HEAD):
    """Finite-horizon Riccati recursion (backward), then the optimal rollout from x0."""
    A, B = discrete_model(cfg.dt)
    B = B[:, None]
    Q, Qn, Rm = _lqr_matrices(cfg, r)
    V = Qn
    gains = []
    for _ in range(cfg.steps):
        K = np.linalg.solve(Rm + B.T @ V @ B, B.T @ V @ A)
        V = Q + A.T @ V @ (A - B @ K)
        gains.append(K)
    gains.reverse()
    x, us, ths = np.asarray(x0, float), [], [x0[0]]
    for K in gains:
        u = float(-(K @ x)[0])
        x = A @ x + B[:, 0] * u
        us.append(u)
        ths.append(x[0])
    return np.array(us), np.array(ths)


LQR_CFG = dict(constrained=False, linearize=False, eps_abs=1e-10, eps_rel=1e-10, max_iter=200000,
               w_jerk=1e-3, w_rate=0.1)


def test_unconstrained_mpc_matches_finite_horizon_riccati():
    # reference: the finite-horizon LQR of the same linear model and cost (Riccati recursion)
    cfg = MpcConfig(horizon_s=1.0, rate_hz=20.0, **LQR_CFG)
    ctrl = MpcController(cfg, Limits(), load_platform(), "roll", R_HEAD)
    rng = np.random.default_rng(6)
    for _ in range(3):
        x0 = rng.normal(0, [0.05, 0.05, 0.2])
        ctrl.reset()
        cmd = ctrl.step(x0, [0.0])
        u_ref, th_ref = _riccati_plan(cfg, x0)
        assert cmd.status == "solved"
        np.testing.assert_allclose(cmd.plan_jerk, u_ref, rtol=1e-4, atol=1e-5 * np.abs(u_ref).max())
        np.testing.assert_allclose(cmd.plan_theta, th_ref, atol=1e-7)


def test_long_horizon_first_move_is_the_dare_gain():
    # infinite-horizon LQR (scipy.linalg.solve_discrete_are): u0 = -K x0 with K = (R + B'PB)^-1 B'PA;
    # a 10 s horizon is many closed-loop time constants, so the receding-horizon gain has converged
    cfg = MpcConfig(horizon_s=10.0, rate_hz=20.0, **LQR_CFG)
    A, B = discrete_model(cfg.dt)
    B = B[:, None]
    Q, _, Rm = _lqr_matrices(cfg)
    Pinf = solve_discrete_are(A, B, Q, Rm)
    K = np.linalg.solve(Rm + B.T @ Pinf @ B, B.T @ Pinf @ A)
    ctrl = MpcController(cfg, Limits(), load_platform(), "roll", R_HEAD)
    x0 = np.array([0.03, -0.02, 0.1])
    cmd = ctrl.step(x0, [0.0])
    assert cmd.jerk == pytest.approx(float(-(K @ x0)[0]), rel=1e-4)


# ------------------------------------------------------------------------------------------
THESIS = "problems/thesis/{}.toml"


def _problem(sig, max_rate_deg=6.0, **settings):
    return Problem("t", sig, limits=Limits(max_rate=math.radians(max_rate_deg)),
                   settings=Settings(**settings), method="mpc")


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_leg_slopes_match_geometry_and_finite_differences(axis):
    geom = load_platform()
    th = np.linspace(-0.3, 0.3, 13)
    L, s = leg_lengths_and_slopes(geom, th, axis)
    np.testing.assert_allclose(L, geom.leg_lengths_tilt(th, axis), atol=1e-12)
    eps = 1e-6  # central differences of geometry.leg_lengths_tilt, error O(eps^2)
    fd = (geom.leg_lengths_tilt(th + eps, axis) - geom.leg_lengths_tilt(th - eps, axis)) / (2 * eps)
    np.testing.assert_allclose(s, fd, atol=1e-8)


def test_jerk_to_trajectory_is_exact_for_constant_jerk():
    # closed form from rest: theta = j t^3/6, omega = j t^2/2, cell-mean alpha = j t (t >= dt/2)
    j, dt = 2.0, 0.01
    t = np.arange(0, 1.0 + 1e-9, dt)
    tr = jerk_to_trajectory(t, 1 / 30, np.full(31, j))          # 30 Hz: not a multiple of the grid
    np.testing.assert_allclose(tr.theta, j * t ** 3 / 6, atol=1e-12)
    np.testing.assert_allclose(tr.omega, j * t ** 2 / 2, atol=1e-12)
    np.testing.assert_allclose(tr.alpha[1:], j * t[1:], atol=1e-12)
    assert tr.alpha[0] == pytest.approx(j * dt / 8)                # (omega(dt/2) - 0) / dt
    with pytest.raises(ProblemError, match="covers"):
        jerk_to_trajectory(t, 1 / 30, np.full(5, j))


def test_resampled_trajectory_passes_through_the_controller_states():
    sig = roundabout(hold_s=0.5)
    p = _problem(sig)
    from tiltmpc.methods.mpc import run_mpc
    run = run_mpc(p)
    tr = jerk_to_trajectory(sig.t, run.dt, run.jerks, r=p.r)
    # 20 Hz knots fall on every 5th sample of the 100 Hz grid
    k = np.arange(0, sig.t.size, 5)
    np.testing.assert_allclose(tr.theta[k], run.states[k // 5, 0], atol=1e-12)
    np.testing.assert_allclose(tr.omega[k], run.states[k // 5, 1], atol=1e-12)


def test_preview_window_modes():
    t = np.arange(0, 10, 0.01)
    a = t.copy()                                           # a(t) = t: the window shows the times it used
    full = MpcConfig(horizon_s=1.0, rate_hz=20.0)
    np.testing.assert_allclose(preview_window(t, a, 2.0, full), 2.0 + 0.05 * np.arange(1, 21))
    hold = Predictor(kind="hold")
    none = MpcConfig(horizon_s=1.0, rate_hz=20.0, preview_s=0.0, predictor=hold)
    np.testing.assert_allclose(preview_window(t, a, 2.0, none), 2.0)
    half = MpcConfig(horizon_s=1.0, rate_hz=20.0, preview_s=0.5, predictor=hold)
    w = preview_window(t, a, 2.0, half)
    np.testing.assert_allclose(w[:10], 2.0 + 0.05 * np.arange(1, 11))
    np.testing.assert_allclose(w[10:], 2.5)
    # the damped trend continues the ramp: 2 + T (1 - exp(-tau / T)) for slope 1, T = 2 s
    trend = MpcConfig(horizon_s=1.0, rate_hz=20.0, preview_s=0.0, predictor=Predictor(kind="trend", tau_s=2.0))
    tau = 0.05 * np.arange(1, 21)
    np.testing.assert_allclose(preview_window(t, a, 2.0, trend), 2.0 + 2.0 * (1 - np.exp(-tau / 2.0)), atol=1e-9)
    assert parse_preview("full") == math.inf and parse_preview("none") == 0.0
    assert parse_preview("0.75") == 0.75 and parse_preview(1) == 1.0


def test_live_step_with_only_the_current_value_equals_no_preview():
    # a live driver knows only a(t_now); step() holds it, as preview "none" does offline
    cfg = MpcConfig(horizon_s=1.0, preview_s=0.0)
    geom = load_platform()
    c1 = MpcController(cfg, Limits(), geom, "roll", R_HEAD)
    c2 = MpcController(cfg, Limits(), geom, "roll", R_HEAD)
    x = np.array([0.01, 0.02, 0.0])
    a1 = c1.step(x, [0.8])
    a2 = c2.step(x, np.full(cfg.steps, 0.8))
    assert a1.jerk == pytest.approx(a2.jerk, rel=1e-9, abs=1e-12)


def test_prepared_steps_are_bit_identical_and_a_stale_preparation_is_ignored():
    # prepare(state) does the state's part of the next step ahead (live: before the packet); the
    # closed loop with it must be the same numbers (same single OSQP update), and a preparation
    # for another state must not leak into a step
    sig = roundabout()
    pr = Problem(name="rb", signal=sig, limits=Limits(max_rate=math.radians(6)), platform=load_platform(),
                 settings=Settings(mpc_preview="none"))
    cfg = config_from_problem(pr)
    runs = []
    for mode in ("plain", "prepared", "stale"):
        c, x, out = build_mpc(pr, cfg), np.zeros(3), []
        for k in range(60):
            if mode == "prepared":
                c.prepare(x)
            elif mode == "stale":
                c.prepare(x + np.array([0.01, 0.0, 0.0]))      # not the state stepped from
            cmd = c.step(x, preview_window(sig.t, sig.a, k * cfg.dt, cfg))
            out.append((cmd.jerk, cmd.iterations, *cmd.plan_theta))
            x = cmd.next_state
        runs.append(np.array(out))
    assert np.array_equal(runs[0], runs[1]) and np.array_equal(runs[0], runs[2])


def test_closed_loop_respects_caps_and_stroke_out_of_reach():
    # 0.37 g sustained exceeds the 0.317 g the stroke allows (roll reach 18.5 deg): caps and the
    # linearised stroke rows must still hold on the resampled 100 Hz trajectory
    sig = roundabout(hold_s=2.0).scaled(1.5)
    res = solve(_problem(sig), "mpc")
    assert res.status == "out_of_reach"
    assert not res.metrics.violations.any(tol=1e-9), res.metrics.violations
    lo, hi = load_platform().tilt_range("roll")
    assert np.max(res.trajectory.theta) > 0.97 * hi          # it uses the stroke it has
    assert np.max(np.abs(res.trajectory.omega)) <= math.radians(6.0)


def test_solve_mpc_returns_a_full_result():
    sig = roundabout(hold_s=0.5)
    res = solve(_problem(sig, mpc_horizon_s=1.0), "mpc")
    assert res.method == "mpc" and res.ok
    np.testing.assert_array_equal(res.trajectory.t, sig.t)
    keys = res.summary_keys()    # the summary.json keys of the MPC's details and the perception
    for key in ("mpc_step_ms_median", "mpc_step_ms_p99", "mpc_steps", "perceived_rms_error_g",
                "time_above_rotation_threshold_s"):
        assert key in keys
    assert res.details.steps == math.ceil((sig.t[-1] + 0.005) * 20) + 1
    assert res.details.step_ms_p99 >= res.details.step_ms_median > 0
    assert res.build_time_s > 0 and res.solve_time_s > 0 and res.iterations > 0
    assert res.metrics.rms_error_g < 0.005


def test_terminal_washout_pulls_the_plan_toward_neutral():
    geom = load_platform()
    ends = []
    for w in (0.0, 1e4):
        # a 1 s horizon at the 3 deg/s default cap could only undo 0.05 rad: allow a faster rate
        c = MpcController(MpcConfig(horizon_s=1.0, w_wash_tilt=w), Limits(max_rate=0.5), geom, "roll", R_HEAD)
        ends.append(abs(c.step([0.1, 0.0, 0.0], [G * math.sin(0.1)]).plan_theta[-1]))
    assert ends[1] < 0.5 * ends[0]


def test_qp_is_built_once_and_steps_keep_the_sparsity():
    sig = roundabout(hold_s=0.2)
    ctrl = build_mpc(_problem(sig, mpc_horizon_s=1.0))
    A0 = ctrl.qp.A.copy()
    solver = ctrl._solver
    x = np.zeros(3)
    for k in range(40):                                 # 2 s: the platform has tilted by then
        x = ctrl.step(x, preview_window(sig.t, sig.a, k * ctrl.dt, ctrl.config)).next_state
    A1 = solver._derivative_cache["A"]
    assert ctrl._solver is solver
    np.testing.assert_array_equal(A1.indices, A0.indices)
    np.testing.assert_array_equal(A1.indptr, A0.indptr)
    assert not np.allclose(A1.data, A0.data)           # the cue and stroke linearisation moved


def test_bad_settings_and_inputs_raise_problem_errors():
    with pytest.raises(ProblemError, match="mpc_rate_hz"):
        MpcConfig(rate_hz=5.0)
    with pytest.raises(ProblemError, match="mpc_horizon_s"):
        MpcConfig(horizon_s=-1.0)
    with pytest.raises(ProblemError, match="mpc_preview"):
        parse_preview("soon")
    with pytest.raises(ProblemError, match="cap_margin"):
        MpcConfig(cap_margin=1.0)
    with pytest.raises(ProblemError, match="mpc_preview"):
        config_from_problem(_problem(roundabout(hold_s=0.2), mpc_preview="-2"))
    c = MpcController(MpcConfig(horizon_s=0.5), Limits(), load_platform(), "roll", R_HEAD)
    with pytest.raises(ProblemError, match="MPC state"):
        c.step([0.0, 0.0], [0.0])
    with pytest.raises(ProblemError, match="preview"):
        c.step([0.0, 0.0, 0.0], [np.nan])
    with pytest.raises(ProblemError, match="preview"):
        c.step([0.0, 0.0, 0.0], [])


def test_full_preview_mpc_is_within_1p3_of_the_freeform_optimum():
    # 2 s horizon at 20 Hz, full preview, thesis problems exp2 and exp3
    # (exp1's optimum renders its own trapezoid cue exactly, rms 0: there the absolute gap is held)
    from tiltmpc.problem_file import load_problem
    for name in ("exp2_roundabout", "exp3_drift"):
        p = load_problem(THESIS.format(name))
        ff = solve(p, "freeform")
        mpc = solve(p, "mpc")
        assert mpc.details.horizon_s == 2.0 and mpc.details.rate_hz == 20.0
        assert mpc.metrics.rms_error_g <= 1.3 * ff.metrics.rms_error_g, name
        assert not mpc.metrics.violations.any(tol=1e-9)
    p = load_problem(THESIS.format("exp1_benchmark"))
    assert solve(p, "mpc").metrics.rms_error_g < 1e-3     # thesis measured 6e-3 g (Table II.2)


def test_no_preview_costs_accuracy():
    from dataclasses import replace
    from tiltmpc.problem_file import load_problem
    p = load_problem(THESIS.format("exp3_drift"))
    full = solve(p, "mpc").metrics.rms_error_g
    none = solve(replace(p, settings=replace(p.settings, mpc_preview="none")), "mpc").metrics.rms_error_g
    assert none > 1.2 * full


def test_infeasible_step_falls_back_instead_of_raising():
    # a measured rate of 10x the cap cannot be brought back within one period at this jerk cap:
    # the QP is primal infeasible; step() returns a finite command marked "fallback" (an outcome)
    c = MpcController(MpcConfig(horizon_s=0.5), Limits(max_rate=0.05, max_jerk=0.1), load_platform(),
                      "roll", R_HEAD)
    cmd = c.step([0.0, 0.5, 0.0], [0.0])
    assert cmd.status == "fallback"
    assert np.isfinite(cmd.jerk) and abs(cmd.jerk) <= 0.1
    cmd2 = c.step(cmd.next_state, [0.0])                # and the controller keeps working
    assert np.all(np.isfinite(cmd2.next_state))


def test_applied_jerk_keeps_the_rate_cap_between_instants():
    # review finding: a log starting mid-corner drove the rate 0.2 % over its cap between two
    # 20 Hz instants (QP tolerance); the applied jerk is now clipped so the executed trajectory,
    # resampled at 50 Hz, keeps every cap
    from pathlib import Path
    from tiltmpc import load_problem, solve
    root = Path(__file__).resolve().parents[1] / "problems"
    p = load_problem(root / "logs" / "racechrono_tianma_corners.toml") if \
        (root.parent.parent / "shared" / "data" / "racechrono_tianma_lap9.csv").is_file() else None
    if p is None:
        pytest.skip("real logs not on this machine")
    r = solve(p, "mpc")
    assert not r.metrics.violations.any(1e-9), r.metrics.violations


def test_predictors_use_the_past_only_and_continue_simple_signals():
    t = np.arange(0, 12, 0.01)
    tau = 0.05 * np.arange(1, 41)
    for kind in ("hold", "decay", "trend", "ar"):
        p = Predictor(kind=kind)
        a = np.sin(0.7 * t)
        b = a.copy()
        b[t > 6.0] += 5.0                                    # the future differs: the forecast may not
        np.testing.assert_array_equal(p.predict(t, a, 6.0, tau, 0.05), p.predict(t, b, 6.0, tau, 0.05))
    # decay: a(t) exp(-tau / T); trend on a ramp: the damped line; AR(4) on a sinusoid (increments
    # of a sinusoid obey an exact order-2 recursion, so the fitted model continues it)
    assert Predictor(kind="decay", tau_s=1.0).predict(t, np.full(t.size, 2.0), 6.0, tau, 0.05) == \
        pytest.approx(2.0 * np.exp(-tau))
    w = 0.7
    ar = Predictor(kind="ar").predict(t, np.sin(w * t), 6.0, tau, 0.05)
    np.testing.assert_allclose(ar, np.sin(w * (6.0 + tau)), atol=2e-3)
    with pytest.raises(ProblemError, match="mpc_predictor"):
        Predictor(kind="crystal_ball")


def test_predictor_time_constants_default_per_kind_and_settings_override_them():
    # trend fades its slope in 8 s, decay ends in 2 s (chosen on benchmarks/bench_causal.py's
    # held-out manoeuvres); settings.mpc_predictor_tau_s, when given, sets either
    assert Predictor().tau_s == 8.0 and Predictor(kind="decay").tau_s == 2.0
    p = _problem(roundabout())
    assert config_from_problem(p).predictor.tau_s == 8.0
    from dataclasses import replace
    q = replace(p, settings=replace(p.settings, mpc_predictor="decay", mpc_predictor_tau_s=0.5))
    assert config_from_problem(q).predictor == Predictor(kind="decay", tau_s=0.5)


def replace_cfg(cfg, **kw):
    from dataclasses import replace
    return replace(cfg, **kw)


def test_forecast_is_clipped_to_the_sustainable_cue_and_the_known_part_never():
    # a trend from a steep ramp would pass 1 g within the horizon; past what is known it is clipped
    # to forecast_limit, or to the last known value when that is already larger (held, not cut)
    t = np.arange(0, 10, 0.01)
    a = 2.0 * t                                            # 2 m/s^3 ramp
    trend = Predictor(kind="trend", tau_s=8.0)
    cfg = MpcConfig(horizon_s=2.0, rate_hz=20.0, preview_s=0.0, predictor=trend, forecast_limit=5.0)
    free = MpcConfig(horizon_s=2.0, rate_hz=20.0, preview_s=0.0, predictor=trend)
    w, raw = preview_window(t, a, 2.0, cfg), preview_window(t, a, 2.0, free)
    assert raw.max() > 7.0                                  # unclipped: 4 + 2 T (1 - exp(-2 / T))
    np.testing.assert_allclose(w, np.minimum(raw, 5.0), atol=1e-12)
    np.testing.assert_allclose(preview_window(t, a, 3.0, cfg), 6.0, atol=1e-9)   # known 6 > 5: held
    # a forecast falling from above the band through 0 is held at the known value above, -limit below
    fall = 4.0 + 20.0 * (5.0 - t)
    wf = preview_window(t, fall, 5.0, replace_cfg(cfg, forecast_limit=3.0))
    assert wf.max() <= 4.0 + 1e-9 and wf.min() == pytest.approx(-3.0)
    part = MpcConfig(horizon_s=2.0, rate_hz=20.0, preview_s=1.0, predictor=trend, forecast_limit=1.0)
    wp = preview_window(t, a, 2.0, part)
    np.testing.assert_allclose(wp[:20], 2.0 * (2.0 + 0.05 * np.arange(1, 21)))  # the preview is the signal's
    assert np.all(np.abs(wp[20:]) <= 6.0 + 1e-12)                              # its last known value: 6
    # from a problem with translation: g sin(theta_max), the cue a tilt can sustain, theta_max the
    # tilt cap or the stroke's pure-tilt range when smaller (the thesis platform: ~18.5 deg of roll
    # under a 20 deg cap); tilt alone: no clip
    p = _problem(roundabout())
    assert config_from_problem(p).forecast_limit == math.inf
    p = _problem(roundabout(), cue_model="rigid-body", motion="tilt+translation")
    p = Problem("t", p.signal, limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(20.0)),
                settings=p.settings, method="mpc")
    lo, hi = p.platform.tilt_range("roll")
    th = min(p.limits.max_tilt, max(-lo, hi))
    assert th < p.limits.max_tilt
    assert config_from_problem(p).forecast_limit == pytest.approx(G * math.sin(th), rel=1e-15)
    with pytest.raises(ProblemError, match="forecast_limit"):
        MpcConfig(forecast_limit=0.0)


def test_cue_weights_discount_only_the_forecast_part_of_the_horizon():
    # w(tau) = 1 within the preview; past it f + (1 - f) exp(-(tau - preview) / T); T = 0: all 1
    tau = 0.05 * np.arange(1, 41)
    none = MpcConfig(preview_s=0.0, forecast_discount_s=1.0, forecast_floor=0.5)
    np.testing.assert_allclose(none.cue_weights(), 0.5 + 0.5 * np.exp(-tau), rtol=1e-14)
    part = MpcConfig(preview_s=0.5, forecast_discount_s=1.0, forecast_floor=0.2)
    np.testing.assert_allclose(part.cue_weights(), 0.2 + 0.8 * np.exp(-np.maximum(tau - 0.5, 0)), rtol=1e-14)
    np.testing.assert_array_equal(MpcConfig(forecast_discount_s=1.0).cue_weights(), 1.0)   # full preview
    np.testing.assert_array_equal(MpcConfig(preview_s=0.0).cue_weights(), 1.0)             # off
    with pytest.raises(ProblemError, match="forecast_floor"):
        MpcConfig(forecast_floor=1.5)
    with pytest.raises(ProblemError, match="forecast_discount_s"):
        MpcConfig(forecast_discount_s=-1.0)


def test_discounted_cue_weights_enter_both_the_quadratic_and_the_linear_term():
    # the QP's 1/2 z'Pz + q'z must be sum_k h w c_k (y_k - a_k)^2 (+ the other terms) up to a constant
    # in a_k: c_k in P alone, or in q alone, would track c_k a_k instead of a_k.  Tilt MPC: the whole
    # cost written out; pose MPC (two channels, channel weights): the cue outputs' part
    from dataclasses import replace
    from tiltmpc.methods.pose_mpc import build_pose_mpc
    from tiltmpc.problem import Settings
    from tiltmpc.signals.signal import Signal
    rng = np.random.default_rng(7)
    pr = _problem(roundabout())
    cfg = replace(config_from_problem(pr), preview_s=0.3, forecast_discount_s=0.7, forecast_floor=0.3,
                  w_rate=0.2, w_accel=0.01)
    ctrl = build_mpc(pr, cfg)
    qp, N, h, c = ctrl.qp, ctrl.N, ctrl.dt, cfg.cue_weights()
    assert c[0] == 1.0 and c[-1] < 0.5
    ref = rng.normal(size=N)
    q = ctrl._reference_q(ref).copy()
    P = qp.P.toarray()
    for _ in range(3):
        zs = rng.normal(size=qp.nz)
        z = zs * qp.dsc
        th, om, al = z[0:qp.nx:3], z[1:qp.nx:3], z[2:qp.nx:3]
        u, y = z[qp.iu:qp.iu + N], z[qp.iy:qp.iy + N]
        hand = h * np.sum(cfg.w_cue * c * (y - ref) ** 2 + cfg.w_rate * om[1:] ** 2 + cfg.w_accel * al[1:] ** 2
                          + cfg.w_jerk * u ** 2) \
            + cfg.w_wash_tilt * th[N] ** 2 + cfg.w_wash_rate * om[N] ** 2 + cfg.w_wash_accel * al[N] ** 2
        qp_cost = 0.5 * zs @ P @ zs + q @ zs + h * np.sum(cfg.w_cue * c * ref ** 2)
        assert qp_cost == pytest.approx(hand, rel=1e-12)
    t = np.arange(0.0, 6.0, 0.05)
    sig = Signal(t=t, a=np.sin(t), a_long=np.cos(t), name="two", provenance="tests")
    pp = Problem("two", sig, limits=Limits(max_rate=math.radians(6.0)), method="mpc",
                 settings=Settings(cue_model="rigid-body", motion="tilt+translation", mpc_preview="none",
                                   lateral_weight=0.7, longitudinal_weight=1.3))
    pc = build_pose_mpc(pp, config_from_problem(pp))
    qp, N, c = pc.qp, pc.N, pc.config.cue_weights()
    assert c[-1] < 0.6
    refs = [rng.normal(size=N) for _ in qp.channels]
    q = pc._reference_q(refs).copy()
    P = qp.P.toarray()
    rows = slice(qp.iy, qp.iy + len(qp.channels) * N)
    zs = np.zeros(qp.nz)
    zs[rows] = rng.normal(size=len(qp.channels) * N)
    w = [pc.weights[ch == "long"] for ch in qp.channels]
    y = (zs * qp.dsc)[rows].reshape(len(qp.channels), N)
    hand = sum(pc.dt * np.sum(w[i] * c * (y[i] - refs[i]) ** 2) for i in range(len(qp.channels)))
    const = sum(pc.dt * np.sum(w[i] * c * refs[i] ** 2) for i in range(len(qp.channels)))
    assert 0.5 * zs @ P @ zs + q @ zs + const == pytest.approx(hand, rel=1e-12)


def test_forecast_discount_defaults_on_with_translation_only_and_settings_set_it():
    from dataclasses import replace
    from tiltmpc.methods.mpc_qp import FORECAST_DISCOUNT_S
    p = _problem(roundabout())
    assert config_from_problem(p).forecast_discount_s == 0.0
    rb = replace(p.settings, cue_model="rigid-body", motion="tilt+translation")
    assert config_from_problem(replace(p, settings=rb)).forecast_discount_s == FORECAST_DISCOUNT_S
    rb0 = replace(rb, mpc_forecast_discount_s=0.0)
    assert config_from_problem(replace(p, settings=rb0)).forecast_discount_s == 0.0
    tilt = replace(p.settings, mpc_forecast_discount_s=0.25)
    assert config_from_problem(replace(p, settings=tilt)).forecast_discount_s == 0.25
    with pytest.raises(ProblemError, match=r"mpc_forecast_discount_s = -1\.0 s must be"):
        Settings(mpc_forecast_discount_s=-1.0)


def test_canal_threshold_term_costs_only_the_rate_above_the_threshold():
    # slacks s_k >= |omega_k| - threshold, s_k >= 0, cost w s_k^2: a threshold above every rate the
    # run reaches leaves the plan as without the block (OSQP tolerance); a threshold below them
    # lowers the rate above it, while the hard rate cap (the problem's) holds either way
    sig = roundabout(hold_s=2.0)
    p = _problem(sig)
    base = MpcConfig(horizon_s=1.0, preview_s=0.0)
    geom = load_platform()
    assert MpcController(base, p.limits, geom, "roll", R_HEAD).qp.i_slack is None
    from tiltmpc.methods.mpc import fit_mpc
    from dataclasses import replace
    r0 = fit_mpc(p, base)
    high = fit_mpc(p, replace(base, w_rate_excess=10.0, rate_threshold=1.5 * p.limits.max_rate))
    # equal up to OSQP's tolerance (1e-3 in the normalised variables), accumulated in closed loop
    np.testing.assert_allclose(high.trajectory.theta, r0.trajectory.theta, atol=2e-3)
    assert high.metrics.rms_error_g == pytest.approx(r0.metrics.rms_error_g, rel=0.05, abs=2e-4)
    thr = math.radians(1.0)
    low = fit_mpc(p, replace(base, w_rate_excess=100.0, rate_threshold=thr))
    # what the term costs, the mean squared rate above the threshold, falls (a squared excess
    # spreads a needed rate rather than cutting its duration, so time above it is no property)
    excess = [np.mean(np.maximum(np.abs(r.trajectory.omega) - thr, 0.0) ** 2) for r in (r0, low)]
    assert excess[1] < 0.8 * excess[0], excess
    for r in (r0, high, low):
        assert not r.metrics.violations.any(tol=1e-9), r.metrics.violations
    with pytest.raises(ProblemError, match="w_rate_excess"):
        MpcConfig(w_rate_excess=-1.0)


def test_data_osqp_would_refuse_is_a_fallback_not_a_silent_reuse():
    # OSQP's update() prints an error and keeps the previous step's data on l > u or a non-finite q,
    # returning nothing: the MPC solved the previous step again and counted nothing (a 0.1 mm stroke)
    from tiltmpc.methods.osqp_mpc import _INVALID, QpWorkspace, valid_qp_data
    assert valid_qp_data(np.zeros(2), np.zeros(2), np.ones(2), None)
    assert not valid_qp_data(np.array([0.0, np.nan]), None, None, None)
    assert not valid_qp_data(None, np.array([1.0]), np.array([0.0]), None)
    assert _INVALID.x is None and _INVALID.info.status == "invalid data"
    import scipy.sparse as sparse
    from tiltmpc.methods.mpc_qp import MpcConfig
    ws = QpWorkspace(sparse.csc_matrix(np.eye(2)), np.zeros(2), sparse.csc_matrix(np.eye(2)), -np.ones(2),
                     np.ones(2), MpcConfig())
    ws.update(l=np.array([2.0, 0.0]), u=np.array([1.0, 1.0]))
    assert not ws.solve().usable
    ws.update(l=-np.ones(2), u=np.ones(2))
    assert ws.solve().usable
