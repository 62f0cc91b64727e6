"""Tests of the pose MPC (tiltmpc.methods.pose_mpc_qp, pose_mpc; runs in tiltmpc.methods.mpc):
the QP against its closed-form optimum, the cue and leg linearisations against finite differences,
the stroke and leg speed recomputed from the returned pose, the gain of translation, causality."""
import math
from dataclasses import replace

import numpy as np
import pytest

from tiltmpc.methods.dispatch import fit
from tiltmpc.methods.mpc import preview_window, run_pose_mpc
from tiltmpc.methods.mpc_qp import MpcConfig, config_from_problem, discrete_model, prediction_matrices
from tiltmpc.methods.osqp_mpc import FALLBACK
from tiltmpc.methods.pose_mpc import PoseMpcController, build_pose_mpc
from tiltmpc.model.platform_file import load_platform
from tiltmpc.model.pose import PoseTrajectory, pose_legs_and_jacobian, rigid_body_cue, rigid_body_cue_gradient
from tiltmpc.problem import Limits, Problem, Settings
from tiltmpc.signals.maneuvers import double_lane_change, path_signal
from tiltmpc.signals.signal import Signal
from tiltmpc.units import G

H = 0.7          # [m] head above the plate (thesis platform)
COORDS = ("roll", "pitch", "surge", "sway")


def _lane_change_problem(motion: str, scale: float = 0.13, rate_hz: float = 25.0, **settings) -> Problem:
    """An ISO 3888-1 double lane change of our own (70 km/h, 3 m offset), scaled, lateral only."""
    sig = double_lane_change(speed_kmh=70.0, offset_m=3.0, lead_s=0.5, tail_s=2.0, rate_hz=rate_hz)
    sig = replace(sig, a=sig.a * scale)
    return Problem("dlc", sig, limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(18.0)),
                   settings=Settings(cue_model="rigid-body", motion=motion, **settings), method="mpc")


def _brake_turn_problem(motion: str = "tilt+translation", **settings) -> Problem:
    """Braking 50 -> 30 km/h into a 30 m left curve, both channels, input x0.5 (own case)."""
    sig = path_signal([{"length_m": 25.0}, {"length_m": 10.0, "kappa_start": 0.0, "kappa_end": 1 / 30},
                       {"turn_deg": 30.0, "radius_m": 30.0}, {"length_m": 10.0, "kappa_start": 1 / 30,
                                                              "kappa_end": 0.0}, {"length_m": 10.0}],
                      speed_kmh=[[0.0, 50.0], [25.0, 30.0], [80.0, 35.0]], lead_s=0.5, tail_s=1.5, rate_hz=25.0,
                      longitudinal=True)
    sig = replace(sig, a=sig.a * 0.5, a_long=sig.a_long * 0.5)
    return Problem("brake_turn", sig, limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(18.0)),
                   settings=Settings(cue_model="rigid-body", motion=motion, **settings), method="mpc")


# ------------------------------------------------------------------------------------------
def test_cue_gradient_matches_central_differences_of_the_exact_cue():
    # reference: central differences (step 1e-6) of the exact rigid-body cue (tiltmpc.model.pose)
    rng = np.random.default_rng(11)
    s = rng.uniform(-0.4, 0.4, (30, 8))
    gx, gy = rigid_body_cue_gradient(*s.T, H)
    for j in range(8):
        d = np.zeros(8)
        d[j] = 1e-6
        fp, fm = rigid_body_cue(*(s + d).T, H), rigid_body_cue(*(s - d).T, H)
        np.testing.assert_allclose(gx[:, j], (fp[0] - fm[0]) / 2e-6, atol=1e-7)
        np.testing.assert_allclose(gy[:, j], (fp[1] - fm[1]) / 2e-6, atol=1e-7)


def test_leg_jacobian_matches_central_differences_of_the_exact_legs():
    # reference: central differences of the closed-form leg lengths (PlatformGeometry.leg_lengths)
    geom = load_platform()
    rng = np.random.default_rng(12)
    q = rng.uniform(-0.15, 0.15, (20, 4)) * [1, 1, 0.5, 0.5]
    L, J = pose_legs_and_jacobian(geom, *q.T)
    for j in range(4):
        d = np.zeros(4)
        d[j] = 1e-6
        Lp, _ = pose_legs_and_jacobian(geom, *(q + d).T)
        Lm, _ = pose_legs_and_jacobian(geom, *(q - d).T)
        np.testing.assert_allclose(J[..., j], (Lp - Lm) / 2e-6, atol=1e-8)
    from tiltmpc.model.pose import pose_rotation
    want = geom.leg_lengths(geom.home_translation + np.stack([q[:, 2], q[:, 3], 0 * q[:, 0]], 1),
                            pose_rotation(q[:, 0], q[:, 1]))
    np.testing.assert_allclose(L, want, atol=1e-14)


def _closed_form_plan(cfg: MpcConfig, x0: np.ndarray, ref_lat, ref_long):
    """The unconstrained QP's optimum by dense least squares (independent of OSQP): the cue
    linearised at home, f_y = g roll - h roll'' + sway'', f_x = -g pitch + h pitch'' + surge''."""
    N, h = cfg.steps, cfg.dt
    Sx, Su = prediction_matrices(*discrete_model(h), N)
    nc = len(COORDS)
    X_of_U = np.zeros((nc, 3 * (N + 1), nc * N))
    X0 = np.zeros((nc, 3 * (N + 1)))
    for i in range(nc):
        X_of_U[i][:, i::nc] = Su
        X0[i] = Sx @ x0[i]
    val, acc = slice(3, None, 3), slice(5, None, 3)      # k = 1..N
    roll, pitch, surge, sway = range(4)
    lat_M = G * X_of_U[roll][val] - H * X_of_U[roll][acc] + X_of_U[sway][acc]
    lat_c = G * X0[roll][val] - H * X0[roll][acc] + X0[sway][acc]
    lon_M = -G * X_of_U[pitch][val] + H * X_of_U[pitch][acc] + X_of_U[surge][acc]
    lon_c = -G * X0[pitch][val] + H * X0[pitch][acc] + X0[surge][acc]
    rows = [math.sqrt(h * cfg.w_cue) * lat_M, math.sqrt(h * cfg.w_cue) * lon_M, math.sqrt(h * cfg.w_jerk) *
            np.eye(nc * N)]
    rhs = [math.sqrt(h * cfg.w_cue) * (ref_lat - lat_c), math.sqrt(h * cfg.w_cue) * (ref_long - lon_c),
           np.zeros(nc * N)]
    for i in range(nc):
        # terminal washout: the tilts' weights on roll and pitch, the translations' on surge and sway
        wash = (cfg.w_wash_tilt, cfg.w_wash_rate, cfg.w_wash_accel) if i in (roll, pitch) else \
            (cfg.w_wash_translation, cfg.w_wash_translation_rate, cfg.w_wash_translation_accel)
        for j, w in enumerate(wash):
            rows.append(math.sqrt(w) * X_of_U[i][3 * N + j][None, :])
            rhs.append(-math.sqrt(w) * X0[i][3 * N + j][None])
    U, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return U.reshape(N, nc)


def test_unconstrained_pose_mpc_equals_the_closed_form_qp_optimum():
    cfg = MpcConfig(horizon_s=1.0, rate_hz=20.0, constrained=False, linearize=False, eps_abs=1e-10, eps_rel=1e-10,
                    max_iter=200000, w_jerk=1e-3)
    ctrl = PoseMpcController(cfg, COORDS, Limits(), load_platform(), H, two_channel=True)
    rng = np.random.default_rng(5)
    for _ in range(2):
        x0 = rng.normal(0, [0.03, 0.03, 0.2], (4, 3))
        ref_lat, ref_long = rng.normal(0, 1.0, cfg.steps), rng.normal(0, 1.0, cfg.steps)
        ctrl.reset()
        cmd = ctrl.step(x0, ref_lat, ref_long)
        want = _closed_form_plan(cfg, x0, ref_lat, ref_long)
        assert cmd.status == "solved"
        np.testing.assert_allclose(cmd.plan_jerk, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def _legs_from_csv_columns(geom, c):
    """Leg lengths from trajectory.csv's pose columns, written out independently of the solver and of
    tiltmpc.model.pose: R = Ry(pitch) Rx(roll), l_i = (surge, sway, home height) + R p_i - b_i."""
    out = np.empty((c["t"].size, 6))
    for k in range(c["t"].size):
        cr, sr, cp, sp = (f(c[n][k]) for n, f in (("theta", math.cos), ("theta", math.sin), ("pitch", math.cos),
                                                   ("pitch", math.sin)))
        R = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        t = np.array([c["surge"][k], c["sway"][k], geom.home_height])
        out[k] = np.linalg.norm(t + geom.top_anchors @ R.T - geom.base_anchors, axis=1)
    return out


def test_legs_stay_in_the_stroke_and_under_the_speed_cap_recomputed_from_trajectory_csv(tmp_path):
    # a lane change scaled so hard that the stroke and the leg speed bind; the legs are recomputed
    # from the written pose columns (not the QP's linearisation)
    import csv

    import tiltmpc
    pr = _lane_change_problem("tilt+translation", scale=0.3, rate_hz=40.0)   # two cells per controller period
    sol = tiltmpc.solve(pr, "mpc")
    sol.write(tmp_path, plot=False)
    with open(tmp_path / "trajectory.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    c = {k: np.array([float(r[j]) for r in rows[1:]]) for j, k in enumerate(rows[0])}
    geom = pr.platform
    L = _legs_from_csv_columns(geom, c)
    stroke = geom.leg_max - geom.leg_min
    assert L.max() <= geom.leg_max + 1e-6 * stroke and L.min() >= geom.leg_min - 1e-6 * stroke
    speed = np.abs(np.diff(L, axis=0)) / np.diff(c["t"])[:, None]
    assert speed.max() <= geom.max_leg_speed * (1 + 1e-6) + 1e-7      # CSV rounding of 10 digits
    assert speed.max() > 0.8 * geom.max_leg_speed       # the cap was reached: the check is not vacuous
    pose = sol.trajectory
    assert isinstance(pose, PoseTrajectory)
    assert np.abs(pose.sway_accel).max() <= geom.max_linear_accel * (1 + 1e-6)
    assert np.abs(c["omega"]).max() <= pr.limits.max_rate * (1 + 1e-6)
    # between the samples (the jerk is constant on each cell of this grid, so PoseTrajectory.at is exact)
    dense = pose.at(np.linspace(0.0, pose.t[-1], 8 * pose.t.size))
    assert np.abs(dense["roll"][1]).max() <= pr.limits.max_rate * (1 + 1e-6)
    assert not sol.metrics.violations.any()


def test_translation_renders_a_lane_change_better_than_tilt_alone():
    tilt = fit(_lane_change_problem("tilt"), "mpc")
    trans = fit(_lane_change_problem("tilt+translation"), "mpc")
    # one channel by tilt alone is the tilt MPC's problem (the same rigid-body cue, r = -h)
    assert isinstance(trans.trajectory, PoseTrajectory)
    assert not any("roll alone" in w for w in trans.warnings + tilt.warnings)
    assert np.abs(trans.trajectory.sway).max() > 1e-3                   # it used the sway
    assert trans.metrics.rms_error_g_total < tilt.metrics.rms_error_g_total / 1.2
    assert trans.ok and tilt.ok


def test_two_channel_fit_renders_both_channels():
    res = fit(_brake_turn_problem(), "mpc")
    pose = res.trajectory
    assert res.status in ("optimal", "suboptimal") and not res.metrics.violations.any()
    assert np.abs(pose.pitch).max() > math.radians(1.0) and np.abs(pose.surge).max() > 1e-3
    # the cue of the returned pose, recomputed, is what the metrics score
    fx, fy, _ = rigid_body_cue(pose.roll, pose.roll_rate, pose.roll_accel, pose.pitch, pose.pitch_rate,
                               pose.pitch_accel, pose.surge_accel, pose.sway_accel, H)
    pr = _brake_turn_problem()
    rms_long = float(np.sqrt(np.mean((fx - pr.signal.a_long) ** 2)) / G)
    assert res.metrics.rms_error_g_long == pytest.approx(rms_long, rel=1e-9)
    assert res.metrics.rms_error_g_long < 0.3 * float(np.sqrt(np.mean(pr.signal.a_long ** 2)) / G)


def test_no_peeking_beyond_the_preview():
    # two signals equal up to t_c and different after: with preview p the commands of every step
    # at t_k with t_k + p < t_c are identical (the MPC saw the same known samples)
    full = _brake_turn_problem()
    keep = full.signal.t <= 4.0               # the first 4 s suffice (the known samples end before)
    base = replace(full, signal=replace(full.signal, t=full.signal.t[keep], a=full.signal.a[keep],
                                        a_long=full.signal.a_long[keep]))
    t = base.signal.t
    t_c = 3.0
    later = t > t_c
    other = replace(base.signal, a=np.where(later, -base.signal.a, base.signal.a),
                    a_long=np.where(later, base.signal.a_long + 1.0, base.signal.a_long))
    for preview in ("0.5", "none"):
        p = 0.5 if preview == "0.5" else 0.0
        runs = []
        for sig in (base.signal, other):
            pr = replace(base, signal=sig, settings=replace(base.settings, mpc_preview=preview, mpc_horizon_s=1.0))
            runs.append(run_pose_mpc(pr, config_from_problem(pr)))
        dt = runs[0].dt
        k_safe = int(math.floor((t_c - p) / dt - 1e-9))     # steps with k dt + p < t_c
        np.testing.assert_array_equal(runs[0].jerks[:k_safe], runs[1].jerks[:k_safe])
        assert not np.array_equal(runs[0].jerks, runs[1].jerks)   # the change did matter later
    # the window helper never returns a value of a sample later than t_now + preview
    cfg = MpcConfig(preview_s=0.5)
    w1 = preview_window(t, base.signal.a_long, 2.0, cfg)
    w2 = preview_window(t, other.a_long, 2.0, cfg)
    np.testing.assert_array_equal(w1, w2)


@pytest.mark.parametrize("preview", ["full", "none"])
def test_prepared_pose_steps_are_bit_identical_and_a_stale_preparation_is_ignored(preview):
    # prepare(state) computes the state's part of the next step ahead (live: before the packet);
    # the closed loop with it is the same numbers, and one prepared for another state is not used
    pr = _brake_turn_problem(mpc_preview=preview)
    sig, cfg = pr.signal, config_from_problem(pr)
    runs = []
    for mode in ("plain", "prepared", "stale"):
        c = build_pose_mpc(pr, cfg)
        x, out = np.zeros((c.nc, 3)), []
        for k in range(50):
            if mode != "plain":
                c.prepare(x if mode == "prepared" else x + 1e-3)
            cmd = c.step(x, preview_window(sig.t, sig.a, k * cfg.dt, cfg),
                         preview_window(sig.t, sig.a_long, k * cfg.dt, cfg))
            out.append(np.concatenate([cmd.jerk, [cmd.iterations], cmd.plan_states.ravel()]))
            x = cmd.next_state
        runs.append(np.array(out))
    assert np.array_equal(runs[0], runs[1]) and np.array_equal(runs[0], runs[2])


def test_an_infeasible_step_falls_back_and_is_never_called_optimal():
    pr = _lane_change_problem("tilt+translation")
    ctrl = build_pose_mpc(pr)
    x0 = np.zeros((2, 3))
    x0[0] = [0.0, 0.0, 50.0]               # roll accel far above the cap: no jerk brings it back in one step
    cmd = ctrl.step(x0, [1.0])
    assert cmd.status == FALLBACK
    from tiltmpc.methods.mpc import _run_status
    status, warns = _run_status(("solved", FALLBACK, "solved"))
    assert status == "suboptimal" and "reused the previous plan" in warns[0]


def test_pose_mpc_bad_inputs_raise_problem_errors():
    from tiltmpc.errors import ProblemError
    ctrl = build_pose_mpc(_lane_change_problem("tilt+translation"))
    with pytest.raises(ProblemError, match="state"):
        ctrl.step(np.zeros(5), [0.0])
    with pytest.raises(ProblemError, match="preview"):
        ctrl.step(np.zeros((2, 3)), [math.nan])


def test_one_channel_tilt_problem_keeps_the_tilt_mpc():
    # an eq4 one-axis problem is not a pose problem: the tilt MPC (TiltTrajectory) as before
    sig = Signal(np.arange(0, 6, 0.04), 0.5 * np.sin(np.arange(0, 6, 0.04)))
    pr = Problem("one", sig, settings=Settings(), method="mpc")
    assert not pr.pose_problem
    assert not isinstance(fit(pr, "mpc").trajectory, PoseTrajectory)


# ------------------------------------------------------------------------------------------
def test_live_pose_mpc_without_misses_commands_the_offline_closed_loop():
    # drivers.live_mpc: with every step accepted the live ticks apply the offline run's jerks
    from tiltmpc_drivers.live_mpc import LiveMpcConfig, LivePoseMpc, build_live
    pr = _brake_turn_problem()
    keep = pr.signal.t <= 3.0
    pr = replace(pr, signal=replace(pr.signal, t=pr.signal.t[keep], a=pr.signal.a[keep], a_long=pr.signal.a_long[keep]))
    live = build_live(pr, "full", LiveMpcConfig(budget_fraction=2.0, solver_fraction=2.0))
    assert isinstance(live, LivePoseMpc)
    live.timer = lambda: 0.0                    # a frozen clock: no step is late
    for i in range(live.n):
        target, vel, fields = live.tick(i)
    off = run_pose_mpc(pr, replace(live.ctrl.config, time_limit_s=0.0))
    np.testing.assert_allclose(np.array(live.jerks), off.jerks[:live.n], rtol=1e-6, atol=1e-9)
    pose = live.trajectory(pr.signal.t)
    geom = pr.platform
    np.testing.assert_allclose(live.targets[-1], pose.leg_lengths(geom)[np.searchsorted(pr.signal.t, live.n * live.T
                                                                                        - 1e-9)], atol=1e-9)
    assert "theta" in fields and live.stats()["mpc_missed_steps"] == 0


def test_live_two_axis_pose_mpc_run_on_the_virtual_platform(tmp_path):
    """`tiltmpc run --virtual --method mpc` on a two-channel problem with translation: both
    measured errors reported (noise-free accelerometer)."""
    import json
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from e2e_checks import completed_or_timing_abort
    from tiltmpc_drivers.run import execute, table

    pr = _brake_turn_problem()
    keep = pr.signal.t <= 5.0
    pr = replace(pr, signal=replace(pr.signal, t=pr.signal.t[keep], a=pr.signal.a[keep], a_long=pr.signal.a_long[keep]))
    execute(pr, tmp_path, virtual=True, method="mpc", noise_free=True)
    s = json.loads((tmp_path / "run_summary.json").read_text())
    if not completed_or_timing_abort(s):
        return
    assert s["mpc_live"] and s["method"] == "mpc"
    assert s["rms_error_g_total_raw"] == pytest.approx(math.hypot(s["rms_error_g_raw"], s["rms_error_g_long_raw"]))
    # scored after the thesis' 1 Hz low-pass (its Table II.2 measure): the raw figure also holds
    # the 15-25 Hz ripple of the 20 Hz velocity setpoints (measured here on a loaded machine:
    # 30 mg raw, 17 mg low-passed against an 82 mg signal with the leg acceleration and jerk caps;
    # 39-51 mg raw, 14-15 mg low-passed without them)
    assert s["rms_error_g_long_lowpass"] < 0.5 * float(np.sqrt(np.mean(pr.signal.a_long ** 2)) / G)
    assert "RMS error long" in table(s)
    # lab report: two-channel setpoint records carried the roll alone and no reference: the pitch and
    # both channels' references are logged (the reference within the signal's range)
    recs = [json.loads(x) for x in (tmp_path / "run_log.jsonl").read_text().splitlines()]
    traj = [r for r in recs if r["kind"] == "setpoint" and r["phase"] == "trajectory" and "a_ref" in r]
    assert traj and all("pitch" in r and "a_ref_long" in r for r in traj)
    assert min(r["a_ref_long"] for r in traj) < -1.0 and max(abs(r["a_ref_long"]) for r in traj) <= 1.01 * np.max(np.abs(pr.signal.a_long))
    assert min(r["pitch"] for r in traj) < -0.01 or max(r["pitch"] for r in traj) > 0.01


def test_one_channel_pitch_problem_with_surge_renders_the_longitudinal_channel():
    # a pitch problem's one channel is the longitudinal one (f_x): braking 60 -> 25 km/h in 4 s
    # (-0.25 g), own case; pitch alone (the tilt MPC on the same rigid-body cue) as the yardstick
    from tiltmpc.signals.maneuvers import speed_event
    sig = speed_event(speed_kmh=[[0.0, 60.0], [4.0, 25.0]], onset_s=0.5, lead_s=0.5, tail_s=2.0, rate_hz=40.0)
    pr = Problem("stop", sig, axis="pitch", limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(18.0)),
                 settings=Settings(cue_model="rigid-body", motion="tilt+translation"), method="mpc")
    res = fit(pr, "mpc")
    pose = res.trajectory
    assert isinstance(pose, PoseTrajectory) and pose.axis == "pitch"
    assert pose.pitch.max() > math.radians(3.0) and np.abs(pose.surge).max() > 1e-3   # braking: nose down, surge
    fx = rigid_body_cue(pose.roll, pose.roll_rate, pose.roll_accel, pose.pitch, pose.pitch_rate, pose.pitch_accel,
                        pose.surge_accel, pose.sway_accel, H)[0]
    assert res.metrics.rms_error_g == pytest.approx(float(np.sqrt(np.mean((fx - sig.a) ** 2)) / G), rel=1e-9)
    tilt = fit(replace(pr, settings=replace(pr.settings, motion="tilt")), "mpc")
    assert res.metrics.rms_error_g < 0.9 * tilt.metrics.rms_error_g
    assert res.metrics.rms_error_g < 0.3 * float(np.sqrt(np.mean(sig.a ** 2)) / G)


def test_causal_plans_on_fast_legs_stay_feasible_and_inside_the_stroke(monkeypatch):
    """A platform with 0.5 m/s legs and a roundabout pass beyond the renderable, no preview: the
    translations' near-rest terminal weights keep every step's QP feasible.  With the tilts' small
    terminal weights on them the plans built up sway speed they could not stop within the stroke;
    the QP turned infeasible and the shifted fallback plans ran the sway out (32 m here).  Both runs
    take the forecast as predicted (no clip, no discount: those alone also spare this case)."""
    from tiltmpc.methods import mpc as mpc_module
    from tiltmpc.signals.maneuvers import roundabout_pass
    sig = roundabout_pass(radius_m=16.0, circulate_kmh=26.0, circulate_deg=180.0)
    pr = Problem("fast_legs", sig, limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(18.0)),
                 platform=replace(load_platform(), max_leg_speed=0.5),
                 settings=Settings(cue_model="rigid-body", motion="tilt+translation", mpc_preview="none",
                                   mpc_forecast_discount_s=0.0),
                 method="mpc")
    from tiltmpc.methods.mpc import fit_pose_mpc
    from tiltmpc.methods.mpc_qp import config_from_problem as cfp
    res = fit_pose_mpc(pr, cfp(pr, forecast_limit=math.inf))   # the forecast as predicted: the weights alone
    assert res.details.fallback_steps == 0
    assert not res.metrics.violations.any(1e-9)
    assert res.status == "out_of_reach"            # the signal exceeds the renderable; said so, nothing else
    tr, geom = res.trajectory, pr.platform          # the exact legs of the pose columns, independently
    L, _ = pose_legs_and_jacobian(geom, tr.theta, tr.pitch, tr.surge, tr.sway)
    assert L.min() >= geom.leg_min - 1e-9 and L.max() <= geom.leg_max + 1e-9
    make = mpc_module.config_from_problem
    monkeypatch.setattr(mpc_module, "config_from_problem", lambda p, **kw: replace(
        make(p, **kw), w_wash_translation_rate=1e-2, w_wash_translation_accel=1e-5, forecast_limit=math.inf,
        forecast_discount_s=0.0))
    old = fit(pr, "mpc")
    assert old.details.fallback_steps > 100 and old.status == "violates_limits"


def test_kept_linearisation_slopes_are_rebased_to_be_exact_at_the_new_point():
    # while A keeps the slopes OSQP factored (RELINEARIZE_TOL), each row's bounds move by
    # (a_old - a_new) z_bar: the row then has the fresh row's value at the linearisation point
    # z_bar, only its slope is stale.  Checked with both A matrices written out in full.
    pr = _brake_turn_problem()
    sig, cfg = pr.signal, config_from_problem(pr)
    c = build_pose_mpc(pr, cfg)
    x = np.zeros((c.nc, 3))
    for k in range(60):
        x = c.step(x, preview_window(sig.t, sig.a, k * cfg.dt, cfg),
                   preview_window(sig.t, sig.a_long, k * cfg.dt, cfg)).next_state
    assert 1 < c.refactorizations < 40                         # slopes kept on most steps
    qp, sent = c.qp, c._ax_sent.copy()
    bar = c._linearization_point(x, c._bar)
    new = c._state_data(x, c._bar)
    assert np.max(np.abs(new - sent)) > 1e-6 * np.max(np.abs(sent))      # the slopes did move
    shift = c._rebase(sent - new, x, bar)
    z_bar = np.zeros(qp.nz)
    z_bar[:qp.nx] = np.concatenate([x[None], bar]).ravel() / qp.dsc[:qp.nx]
    A_old, A_new = qp.A.copy(), qp.A.copy()
    A_old.data[qp.ax_idx], A_new.data[qp.ax_idx] = sent, new
    for bound in (qp.l, qp.u):
        ok = np.isfinite(bound)
        np.testing.assert_allclose((A_old @ z_bar - (bound + shift))[ok], (A_new @ z_bar - bound)[ok], atol=1e-12)
    assert np.max(np.abs(shift)) > 0


def test_kept_slopes_change_the_closed_loop_less_than_the_qp_tolerance_does(monkeypatch):
    # what keeping A's slopes costs, against what OSQP's own tolerance makes: each channel's RMS
    # moves less between kept and fresh slopes (eps 1e-3) than fresh slopes move from eps 1e-3 to
    # 1e-4 (measured here: lateral 0.346 / 0.255 / 0.103 mg kept / fresh / fresh at 1e-4,
    # longitudinal 7.328 / 7.329 / 7.277 mg), or than 2 % of the fresh figure
    from tiltmpc.methods import mpc as mpc_module, pose_mpc
    pr = _brake_turn_problem()
    kept = fit(pr, "mpc")
    monkeypatch.setattr(pose_mpc, "RELINEARIZE_TOL", 0.0)      # A's values sent every step
    fresh = fit(pr, "mpc")
    make = mpc_module.config_from_problem
    monkeypatch.setattr(mpc_module, "config_from_problem",
                        lambda p, **kw: replace(make(p, **kw), eps_abs=1e-4, eps_rel=1e-4))
    tight = fit(pr, "mpc")
    assert kept.status == fresh.status == tight.status == "optimal"
    for name in ("rms_error_g", "rms_error_g_long"):
        a, b, c = (getattr(r.metrics, name) for r in (kept, fresh, tight))
        assert abs(a - b) <= max(abs(b - c), 0.02 * b), (name, a, b, c)


def test_causal_translation_plan_trusts_a_clipped_and_discounted_forecast():
    """No preview, a double lane change: the trend forecast at each onset ramps past anything the
    platform sustains, and a plan that trusted it spent the sway's velocity budget against the
    error now (the sway ends each horizon nearly at rest) to render that forecast later.  Clipped
    to g sin(max tilt) and discounted past the present (the defaults with translation), the same
    controller errs clearly less (measured on benchmarks/bench_pose_mpc.py's held-out lane change
    77 -> 67 mg; here 65 -> 57 mg), every cap kept."""
    from tiltmpc.methods.mpc import fit_pose_mpc
    from tiltmpc.methods.mpc_qp import config_from_problem
    from tiltmpc.signals.maneuvers import double_lane_change
    sig = double_lane_change(speed_kmh=50.0).scaled(0.25)
    pr = Problem("dlc_causal", sig, limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(18.0)),
                 settings=Settings(cue_model="rigid-body", motion="tilt+translation", mpc_preview="none"),
                 method="mpc")
    new = fit(pr, "mpc")
    old = fit_pose_mpc(pr, config_from_problem(pr, forecast_limit=math.inf, forecast_discount_s=0.0))
    assert new.details.fallback_steps == 0 and not new.metrics.violations.any(1e-9)
    assert new.metrics.rms_error_g < 0.92 * old.metrics.rms_error_g


def test_excursion_is_the_held_jerk_brake_exactly_and_its_bound_covers_it():
    # excursion(v, a): the peak travel of the brake u = max(-jm, (-amax - a) / h) held per period,
    # checked against the same brake integrated on a fine grid; _excursion_bound >= it always
    # (random caps and periods too: a brake landing one rounding step off -amax leaves a jerk of
    # 1e-16 in the next period, whose rate root the plain quadratic formula lost, 1.4 % low here)
    from tiltmpc.methods.pose_mpc import _excursion_bound, excursion
    rng = np.random.default_rng(3)
    cases = [(0.00024073754278178738, 0.027280973371334637, 0.02908892495090134, 0.9718540990691988,
              0.07020147837001717)]
    cases += [(rng.uniform(-0.1, 0.15), rng.uniform(-0.4, 0.4), 0.4, 2.0, 0.05) for _ in range(40)]
    for _ in range(40):
        amax, jm, h = rng.uniform(0.02, 1.0), rng.uniform(0.3, 5.0), rng.uniform(0.01, 0.1)
        cases.append((rng.uniform(-0.05, 0.1), rng.uniform(-amax, amax), amax, jm, h))
    for v, a, amax, jm, h in cases:
        d = excursion(v, a, amax, jm, h)
        q, vv, aa, top = 0.0, v, a, 0.0
        s = np.linspace(0.0, h, 2001)
        while not (vv <= 0 and aa <= 0):
            u = max(-jm, (-amax - aa) / h)
            top = max(top, float(np.max(q + vv * s + aa * s ** 2 / 2 + u * s ** 3 / 6)))
            q, vv, aa = q + vv * h + aa * h * h / 2 + u * h ** 3 / 6, vv + aa * h + u * h * h / 2, aa + u * h
        assert d == pytest.approx(top, abs=1e-9)
        assert _excursion_bound(v, a, amax, jm, h) >= d - 1e-15


def test_stop_ahead_brakes_hardest_where_no_jerk_keeps_the_cap():
    # a state past the cap moving out (or one that can no longer stop inside it) gets the hardest
    # brake toward the inside, not the plan's jerk; one far inside keeps the plan's
    from tiltmpc.methods.mpc_qp import discrete_model
    from tiltmpc.methods.pose_mpc import stop_ahead
    A, B = discrete_model(0.05)
    for x0, want in (([0.031, 0.02, 0.1], -4.0), ([0.0295, 0.08, 0.4], -4.0), ([-0.031, -0.02, -0.1], 4.0),
                     ([0.0, 0.01, 0.0], 4.0)):
        x0 = np.array(x0)
        u = stop_ahead(4.0 if want < 0 or x0[0] == 0 else -4.0, -4.0, 4.0, x0, x0 @ A.T, B, 0.03, 0.4, 4.0, 0.05)
        assert u == want


def test_translation_cap_holds_when_plans_overrun_it_by_the_solver_tolerance():
    """OSQP meets the plan's translation box only to its tolerance (~1 % of the cap: eps_rel times
    the stroke rows' size); a plan that ran past it left a state the jerk-limited brake could not
    stop inside (0.3-0.4 mm over a 30-50 mm cap, status violates_limits, 6 of 9 causal runs here).
    stop_ahead keeps each next state within reach of a stop inside the cap."""
    from tiltmpc.signals.signal import Signal
    t = np.arange(0.0, 14.0, 0.01)
    ramp = lambda t0, t1: np.clip((t - t0) / (t1 - t0), 0.0, 1.0)   # noqa: E731
    lat = 2.5 * (ramp(4.0, 4.5) - ramp(7.0, 7.4)) - 1.5 * (ramp(9, 9.3) - ramp(11, 11.5))
    lon = -3.0 * (ramp(1.0, 1.3) - ramp(3.0, 3.3)) + np.sin(2 * np.pi * 0.4 * t) * (t > 8)
    sig = Signal(t=t, a=lat, a_long=lon, name="steps", provenance="tests/test_pose_mpc.py")
    for cap, pred in ((0.03, "decay"), (0.03, "trend"), (0.05, "decay")):
        pr = Problem("steps", sig, limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(18.0),
                                                 max_translation=cap),
                     settings=Settings(cue_model="rigid-body", motion="tilt+translation", mpc_preview="none",
                                       mpc_predictor=pred), method="mpc")
        res = fit(pr, "mpc")
        tr = res.trajectory
        assert max(np.abs(tr.surge).max(), np.abs(tr.sway).max()) <= cap, (cap, pred)
        assert not res.metrics.violations.any(1e-9) and res.details.fallback_steps == 0
