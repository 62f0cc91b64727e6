"""The free form over the pose (two tilt axes, translation) and its output contract."""
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

import tiltmpc
from tiltmpc.errors import ProblemError
from tiltmpc.methods.dispatch import fit
from tiltmpc.problem_file import problem_from_dict
from tiltmpc.units import G

from pose_cases import solved_both_motions, with_motion

pytest.importorskip("casadi")

# braking 50 -> 30 km/h into a 60 deg left curve of 30 m radius, accelerating out: both channels
# (a_lat = v^2 kappa, a_long = v dv/ds), x0.5 input, 6 deg/s, rigid-body cue, 25 Hz (short solves)
BRAKE_INTO_CURVE = {
    "name": "brake_into_curve_small",
    "signal": {"kind": "path", "longitudinal": True, "rate_hz": 25.0, "lead_s": 0.5, "tail_s": 1.5,
               "speed_kmh": [[0.0, 50.0], [30.0, 30.0], [71.4, 30.0], [110.0, 50.0]],
               "pieces": [{"length_m": 30.0}, {"length_m": 10.0, "kappa_start": 0.0, "kappa_end": 1 / 30},
                          {"turn_deg": 40.9, "radius_m": 30.0},
                          {"length_m": 10.0, "kappa_start": 1 / 30, "kappa_end": 0.0}, {"length_m": 30.0}],
               "scale": 0.5},
    "limits": {"max_rate_deg_s": 6.0, "max_accel_deg_s2": 100.0, "max_tilt_deg": 18.0},
    "settings": {"cue_model": "rigid-body", "motion": "tilt+translation"},
}


def _problem(motion="tilt+translation", **settings):
    return with_motion(BRAKE_INTO_CURVE, motion, **settings)


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], {k: np.array([float(r[j]) for r in rows[1:]]) for j, k in enumerate(rows[0])}


def _legs_from_columns(geom, roll, pitch, surge, sway):
    """Leg lengths recomputed from trajectory.csv's pose columns, independently of the solver and of
    tiltmpc.model.pose: R = Ry(pitch) Rx(roll) written out, l_i = t + R p_i - b_i."""
    out = np.empty((roll.size, 6))
    for k in range(roll.size):
        cr, sr, cp, sp = math.cos(roll[k]), math.sin(roll[k]), math.cos(pitch[k]), math.sin(pitch[k])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        t = np.array([surge[k], sway[k], geom.home_height])
        out[k] = np.linalg.norm(t + geom.top_anchors @ (Ry @ Rx).T - geom.base_anchors, axis=1)
    return out


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    return solved_both_motions(_problem, tmp_path_factory)


def test_trajectory_csv_legs_keep_stroke_and_speed(solved):
    for motion, (sol, d) in solved.items():
        header, c = _read_csv(Path(d) / "trajectory.csv")
        assert header == ["t", "a_ref", "theta", "omega", "alpha", "a_cue", "pitch", "pitch_rate", "pitch_accel",
                          "surge", "sway", "a_ref_long", "a_cue_long"]
        geom = sol.problem.platform
        L = _legs_from_columns(geom, c["theta"], c["pitch"], c["surge"], c["sway"])
        tol = 1e-6 * (geom.leg_max - geom.leg_min)       # the one violation rule, relative to the stroke
        assert L.min() >= geom.leg_min - tol and L.max() <= geom.leg_max + tol
        speed = np.abs(np.diff(L, axis=0)) / np.diff(c["t"])[:, None]
        assert speed.max() <= geom.max_leg_speed * (1 + 1e-6) + 1e-7     # CSV rounding of 10 digits
        lim = sol.problem.limits
        for col in ("omega", "pitch_rate"):
            assert np.abs(c[col]).max() <= lim.max_rate * (1 + 1e-6)
        for col in ("alpha", "pitch_accel"):
            assert np.abs(c[col]).max() <= lim.max_accel * (1 + 1e-6)
        pose = sol.trajectory
        assert np.abs(np.r_[pose.surge_accel, pose.sway_accel]).max() <= geom.max_linear_accel * (1 + 1e-6)
        assert np.abs(pose.roll_rate[:-1] + pose.roll_accel[:-1] * pose.dt / 2).max() <= lim.max_rate * (1 + 1e-6)
        assert c["theta"][0] == c["pitch"][0] == c["surge"][0] == c["sway"][0] == 0.0   # starts at home
        assert sol.status == "optimal" and not sol.metrics.violations.any()
        if motion == "tilt":
            assert np.all(c["surge"] == 0) and np.all(c["sway"] == 0)


def test_translation_renders_both_channels_better(solved):
    s_tilt = json.loads((Path(solved["tilt"][1]) / "summary.json").read_text())
    s_tr = json.loads((Path(solved["tilt+translation"][1]) / "summary.json").read_text())
    for s, motion in ((s_tilt, "tilt"), (s_tr, "tilt+translation")):
        assert s["motion"] == motion and s["cue_model"] == "rigid-body" and s["head_height_m"] == 0.7
        assert s["rms_error_g_total"] == pytest.approx(math.hypot(s["rms_error_g"], s["rms_error_g_long"]))
        assert s["max_abs_error_g_long"] >= s["rms_error_g_long"]
        # vestibular metrics per channel: the pitch rate stays under the 6 deg/s cap, above 3 deg/s at times
        assert 0 <= s["perceived_rms_error_g_long"] <= s["perceived_max_abs_error_g_long"]
        assert 0 <= s["time_above_rotation_threshold_s_pitch"] < s["signal_duration_s"]
    assert s_tilt["max_translation_m"] == 0.0 and s_tr["max_translation_m"] > 0.01
    # the tilt-only optimum is feasible with translation, so the bigger problem is never worse;
    # here the surge renders the braking onset the pitch rate cap cannot
    assert s_tr["rms_error_g_total"] * 2 < s_tilt["rms_error_g_total"]


def test_cue_columns_are_the_rigid_body_cue(solved):
    sol, d = solved["tilt+translation"]
    _, c = _read_csv(Path(d) / "trajectory.csv")
    pose = sol.trajectory
    fx, fy, _ = tiltmpc.model.pose.rigid_body_cue(pose.roll, pose.roll_rate, pose.roll_accel, pose.pitch,
                                                  pose.pitch_rate, pose.pitch_accel, pose.surge_accel,
                                                  pose.sway_accel, 0.7)
    assert c["a_cue"] == pytest.approx(fy, abs=1e-8) and c["a_cue_long"] == pytest.approx(fx, abs=1e-8)
    assert c["a_ref_long"] == pytest.approx(sol.problem.signal.a_long, abs=1e-8)
    # braking (a_long < 0) asks for positive pitch (nose down): the pitch follows -asin(a_long / g)
    k = np.argmin(sol.problem.signal.a_long)
    assert c["pitch"][k] > 0


def test_pose_transcription_agrees_with_the_one_axis_free_form():
    """Roll alone through the pose transcription (exact legs, leg-speed rows) = the one-axis free form
    (the stroke as a tilt interval) on a lateral-only rigid-body problem where the leg speed is slack
    (without the leg acceleration and jerk rows, which the one-axis free form does not have)."""
    from tiltmpc.methods.casadi_nlp import solve_freeform, solve_pose_freeform

    d = json.loads(json.dumps(BRAKE_INTO_CURVE))
    d["signal"]["longitudinal"] = False
    d["settings"] = {"cue_model": "rigid-body", "leg_accel_jerk_caps": False}
    pr = problem_from_dict(d)
    pose = solve_pose_freeform(pr)[0]
    one = solve_freeform(pr)
    a = pr.signal.a
    rms_pose = np.sqrt(np.mean((pose.a_cue - a) ** 2))
    rms_one = np.sqrt(np.mean((G * np.sin(one.theta) - 0.7 * one.alpha - a) ** 2))
    assert rms_pose == pytest.approx(rms_one, rel=1e-3, abs=1e-7)
    assert np.max(np.abs(pose.roll - one.theta)) < 1e-3


def test_end_at_home_and_weights():
    pr = _problem(end_at_home=True, lateral_weight=1.0, longitudinal_weight=0.0)
    r = fit(pr, "freeform")
    tr = r.trajectory
    for c in ("roll", "pitch", "surge", "sway"):
        assert np.abs(np.array(tr.coordinate(c))[:, -1]).max() < 1e-9
    # without the longitudinal weight the lateral is rendered at least as well as with it
    r1 = fit(_problem(end_at_home=True), "freeform")
    assert r.metrics.rms_error_g <= r1.metrics.rms_error_g * (1 + 1e-3) + 1e-9


def test_configuration_errors_name_the_keys():
    with pytest.raises(ProblemError, match='needs cue_model = "rigid-body"'):
        _problem(cue_model="eq4")
    d = json.loads(json.dumps(BRAKE_INTO_CURVE))
    d["settings"] = {"head_height_m": -0.7}
    with pytest.raises(ProblemError, match=r'head_height_m = -0.7 m.*cue_model = "rigid-body" and head_height_m = 0.7'):
        problem_from_dict(d)
    d["settings"] = {"cue_model": "rigid-body"}
    with pytest.raises(ProblemError, match="two channels need|longitudinal"):
        problem_from_dict({**d, "settings": {}})
    with pytest.raises(ProblemError, match="has no longitudinal channel"):
        problem_from_dict({"signal": {"kind": "roundabout", "longitudinal": True}, "settings": d["settings"]})
    with pytest.raises(ProblemError, match="motion"):
        problem_from_dict({**d, "settings": {"cue_model": "rigid-body", "motion": "translation"}})


def test_other_methods_say_they_render_by_tilt_alone():
    pr = _problem()
    r = fit(pr, "baseline")
    # the trapezoids render both channels by roll and pitch (tiltmpc.methods.two_tilt), no translation
    assert any("translation (motion = 'tilt+translation') is fitted by the free form only" in w for w in r.warnings)
    assert not np.any(r.trajectory.surge) and not np.any(r.trajectory.sway)
    assert r.metrics.rms_error_g_long < 0.6 * np.sqrt(np.mean(pr.signal.a_long ** 2)) / G
    # one channel with translation: the one-axis methods render it by roll alone and say so
    d = json.loads(json.dumps(BRAKE_INTO_CURVE))
    d["signal"]["longitudinal"] = False
    r = fit(problem_from_dict(d), "baseline")
    assert any("renders the lateral channel by roll alone" in w for w in r.warnings)


def test_solve_command_two_channels(tmp_path):
    from tiltmpc.cli import main

    pr = _problem()
    f = tmp_path / "log.csv"
    sig = pr.signal
    np.savetxt(f, np.c_[sig.t, sig.a / 0.5, sig.a_long / 0.5], delimiter=",", header="t,a_y,a_x", comments="")
    out = tmp_path / "out"
    rc = main(["solve", "--signal", str(f), "--column", "a_y", "--longitudinal-column", "a_x", "--unit", "m/s2",
               "--scale", "0.5", "--max-rate-deg", "6", "--max-tilt-deg", "18", "--rate-hz", "25", "--cue-model",
               "rigid-body", "--motion", "tilt+translation",
               "--method", "freeform", "--out", str(out), "--no-plot", "--quiet"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["motion"] == "tilt+translation" and s["status"] == "optimal"
    ref = fit(pr, "freeform").metrics.rms_error_g_total
    assert s["rms_error_g_total"] == pytest.approx(ref, rel=0.05)
    _, ex = _read_csv(out / "executed.csv")
    assert np.abs(ex["surge"]).max() > 0.01                # the setpoints carry the full pose
    # without --cue-model two channels fit the rigid-body cue (Eq. 4 has one axis: it was refused,
    # with a message in TOML spelling); an explicit eq4 is still refused
    assert main(["solve", "--signal", str(f), "--column", "a_y", "--longitudinal-column", "a_x", "--unit", "m/s2",
                 "--scale", "0.5", "--rate-hz", "25", "--method", "baseline", "--out", str(tmp_path / "o2"),
                 "--no-plot", "--quiet"]) in (0, 1)
    assert json.loads((tmp_path / "o2" / "summary.json").read_text())["cue_model"] == "rigid-body"
    assert main(["solve", "--signal", str(f), "--column", "a_y", "--longitudinal-column", "a_x", "--unit", "m/s2",
                 "--cue-model", "eq4", "--method", "freeform", "--out", str(tmp_path / "o3"), "--no-plot",
                 "--quiet"]) == 2


def test_linear_jerk_and_translation_caps_are_opt_in_and_honoured():
    d = json.loads(json.dumps(BRAKE_INTO_CURVE))
    d["limits"].update(max_linear_jerk_m_s3=0.5, max_translation_m=0.03)
    pr = problem_from_dict(d)
    assert pr.limits.max_linear_jerk == 0.5 and _problem().limits.max_linear_jerk is None
    assert pr.limits.max_translation == 0.03 and _problem().limits.max_translation is None
    r = fit(pr, "freeform")
    tr = r.trajectory
    for c in ("surge", "sway"):
        assert np.abs(np.diff(tr.coordinate(c)[2])).max() / tr.dt <= 0.5 * (1 + 1e-6)
        assert np.abs(tr.coordinate(c)[0]).max() <= 0.03 * (1 + 1e-6)
    assert np.abs(tr.surge).max() > 0.029 and not r.metrics.violations.any()     # the cap binds


def test_live_two_axis_run_on_the_virtual_platform(tmp_path):
    """The fitted pose streamed to the virtual platform (noise-free accelerometer): both channels
    measured at the head, close to what the execution stage predicts."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from e2e_checks import completed_or_timing_abort
    from tiltmpc_drivers.run import execute, table

    d = json.loads(json.dumps(BRAKE_INTO_CURVE))
    d["signal"].update(speed_kmh=[[0.0, 50.0], [30.0, 30.0], [71.4, 30.0], [80.0, 35.0]], tail_s=0.5)
    d["signal"]["pieces"][-1]["length_m"] = 0.1
    pr = problem_from_dict(d)
    execute(pr, tmp_path, virtual=True, method="freeform", noise_free=True)
    s = json.loads((tmp_path / "run_summary.json").read_text())
    if not completed_or_timing_abort(s):
        return
    assert s["rms_error_g_total_raw"] == pytest.approx(math.hypot(s["rms_error_g_raw"], s["rms_error_g_long_raw"]))
    # the measurement is what the execution stage predicts (noise-free sensor), compared low-passed:
    # the raw figures differ by sampling (the stage's cue is the mean over each 40 ms cell of the
    # 25 Hz grid, which removes most of the 20 Hz setpoint ripple; the accelerometer's samples keep
    # it, and the host's timing jitter): measured 6.8 mg low-passed against 5.8 mg predicted (raw 19 / 3.3)
    assert s["rms_error_g_long_lowpass"] == pytest.approx(s["executed_rms_error_g_long_lowpass"], rel=0.5, abs=3e-3)
    assert s["rms_error_g_lowpass"] == pytest.approx(s["executed_rms_error_g_lowpass"], rel=0.5, abs=3e-3)
    assert "RMS error long" in table(s)


def test_casadi_pose_legs_equal_the_closed_form():
    import casadi as ca
    from tiltmpc.methods.casadi_nlp import _pose_legs
    from tiltmpc.model.platform_file import load_platform
    from tiltmpc.model.pose import pose_rotation

    geom = load_platform()
    rng = np.random.default_rng(3)
    r, p, x, y = (rng.uniform(-0.2, 0.2, 20) for _ in range(4))
    got = np.array(ca.evalf(_pose_legs(geom, ca.DM(r).T, ca.DM(p).T, ca.DM(x).T, ca.DM(y).T))).T
    want = geom.leg_lengths(geom.home_translation + np.stack([x, y, 0 * x], axis=1), pose_rotation(r, p))
    assert got == pytest.approx(want, abs=1e-14)


def test_max_iter_is_the_pose_free_forms_cap():
    # [settings] max_iter caps each Ipopt run of the pose free form (it was raised to 300 silently);
    # stopped there, the fit says so (suboptimal), never optimal
    from tiltmpc.methods.casadi_nlp import LEG_ROW_ROUNDS
    r = fit(_problem(max_iter=3), "freeform")
    assert r.status == "suboptimal"
    assert 1 <= r.iterations <= 3 * (LEG_ROW_ROUNDS + 1)


def test_end_at_home_is_said_to_be_ignored_where_it_is():
    # only the pose free form holds the end; the other methods (and the one-axis free form) said nothing
    from tiltmpc.problem import Limits, Problem, Settings
    from tiltmpc.signals.signal import Signal
    t = np.arange(0, 4.0 + 1e-9, 0.01)
    one = Problem("one", Signal(t, 0.5 * np.clip(t - 1, 0, 1)), Limits(), Settings(end_at_home=True))
    for m in ("freeform", "baseline", "classic"):
        assert any("end_at_home applies to the pose free form" in w for w in fit(one, m).warnings), m
    assert not any("end_at_home applies" in w for w in fit(_problem(end_at_home=True), "freeform").warnings)
