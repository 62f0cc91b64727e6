"""The pose free form on the platform: what the execution stage makes of a fit with translation.

The execution stage runs every leg jerk-limited under the platform file's leg speed, acceleration
and jerk caps (Ruckig) and through the actuator plant; the pose free form keeps the leg acceleration
and jerk caps too (``leg_accel_jerk_caps``), so that what it reports is what the platform does."""
import csv
import json
import math

import numpy as np
import pytest

import tiltmpc
from tiltmpc.errors import ProblemError
from tiltmpc.problem_file import problem_from_dict
from tiltmpc.units import G

from pose_cases import solved_both_motions, with_motion

pytest.importorskip("casadi")

# a double lane change of our own (not the bundled ISO 3888-1 one): 65 km/h, 3 m offset, sections
# 12/24/20/24/25 m, scaled 0.15 (0.21 g peak), 6 deg/s, rigid-body cue; 25 Hz keeps the solves short
LANE_CHANGE = {
    "name": "lane_change_65",
    "signal": {"kind": "double_lane_change", "speed_kmh": 65.0, "offset_m": 3.0,
               "sections_m": [12.0, 24.0, 20.0, 24.0, 25.0], "lead_s": 0.5, "tail_s": 2.0, "rate_hz": 25.0,
               "scale": 0.15},
    "limits": {"max_rate_deg_s": 6.0, "max_accel_deg_s2": 100.0, "max_tilt_deg": 18.0},
    "settings": {"cue_model": "rigid-body"},
}


def _problem(motion, **settings):
    return with_motion(LANE_CHANGE, motion, **settings)


def _executed_total(sol):
    ex = sol.execution
    return math.hypot(ex.metrics.rms_error_g, ex.metrics_long[0])


@pytest.fixture(scope="module")
def lane_change(tmp_path_factory):
    return solved_both_motions(_problem, tmp_path_factory)


def test_lane_change_with_sway_executes_as_fitted_and_beats_tilt(lane_change):
    tilt, trans = lane_change["tilt"][0], lane_change["tilt+translation"][0]
    assert tilt.status == trans.status == "optimal"
    fit_tr, exe_tr, exe_tilt = trans.metrics.rms_error_g_total, _executed_total(trans), _executed_total(tilt)
    # the gain survives on the platform: measured 18.2 mg executed with sway vs 42.5 mg tilt alone
    assert exe_tr < 0.6 * exe_tilt
    # fitted ~ executed: the rest is the 20 Hz velocity staircase's ripple (measured 19.4 fitted, 18.2 executed)
    assert abs(exe_tr - fit_tr) <= 0.15 * fit_tr + 2e-3
    # Ruckig follows the fitted legs without lag: the fit keeps its caps with a margin
    ex = trans.execution
    assert np.abs(ex.commanded_lengths - ex.reference_lengths).max() < 1e-5


def test_without_the_leg_caps_the_platform_renders_the_sway_late():
    """The failure the caps remove: a fit with the issue's constraints only (leg speed, no leg
    acceleration or jerk) asks the legs for more than the execution stage's caps, and the executed
    error is several times the fitted one (measured 19.3 mg fitted, 89 mg executed)."""
    sol = tiltmpc.solve(_problem("tilt+translation", leg_accel_jerk_caps=False), "freeform")
    assert _executed_total(sol) > 2 * sol.metrics.rms_error_g_total
    L = sol.trajectory.leg_lengths(sol.problem.platform)
    assert np.abs(np.diff(L, 2, axis=0)).max() / sol.trajectory.dt ** 2 > sol.problem.platform.max_leg_accel


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return {k: np.array([float(r[j]) for r in rows[1:]]) for j, k in enumerate(rows[0])}


def test_trajectory_csv_legs_keep_accel_and_jerk_caps(lane_change):
    """Leg lengths recomputed from trajectory.csv's pose columns (R = Ry(pitch) Rx(roll) written out):
    their second and third differences (interval means of L'' and L''') within the platform's caps."""
    sol, d = lane_change["tilt+translation"]
    c = _read_csv(d / "trajectory.csv")
    geom = sol.problem.platform
    L = np.empty((c["t"].size, 6))
    for k in range(c["t"].size):
        cr, sr, cp, sp = (f(a) for a in (c["theta"][k], c["pitch"][k]) for f in (math.cos, math.sin))
        R = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        t = np.array([c["surge"][k], c["sway"][k], geom.home_height])
        L[k] = np.linalg.norm(t + geom.top_anchors @ R.T - geom.base_anchors, axis=1)
    h = float(c["t"][1] - c["t"][0])
    acc, jerk = np.abs(np.diff(L, 2, axis=0)) / h ** 2, np.abs(np.diff(L, 3, axis=0)) / h ** 3
    assert acc.max() <= geom.max_leg_accel * (1 + 1e-3) and jerk.max() <= geom.max_leg_jerk * (1 + 1e-3)
    assert acc.max() > 0.9 * geom.max_leg_accel           # the cap binds on this manoeuvre
    assert np.abs(c["sway"]).max() > 0.02


def test_leg_accelerations_equal_finite_differences_of_the_closed_form():
    import casadi as ca
    from tiltmpc.methods.casadi_nlp import _pose_leg_accels
    from tiltmpc.model.platform_file import load_platform
    from tiltmpc.model.pose import pose_rotation

    geom = load_platform()
    t = np.linspace(0.0, 2.0, 41)
    w = np.array([1.3, 0.7, 2.1, 1.7])
    amp = np.array([0.1, -0.08, 0.05, 0.06])

    def pose(tq):
        return [amp[i] * np.sin(w[i] * tq + i) for i in range(4)], [amp[i] * w[i] * np.cos(w[i] * tq + i) for i in range(4)], \
            [-amp[i] * w[i] ** 2 * np.sin(w[i] * tq + i) for i in range(4)]

    q, v, a = pose(t)
    got = np.array(ca.evalf(_pose_leg_accels(geom, *[[ca.DM(x).T for x in y] for y in (q, v, a)]))).T

    def legs(tq):
        r, p, x, y = pose(tq)[0]
        return geom.leg_lengths(geom.home_translation + np.stack([x, y, 0 * x], axis=1), pose_rotation(r, p))

    e = 1e-4
    want = (legs(t + e) - 2 * legs(t) + legs(t - e)) / e ** 2
    assert got == pytest.approx(want, abs=1e-6)
    assert np.abs(got).max() > 0.01


def test_leg_caps_setting_is_a_boolean():
    with pytest.raises(ProblemError, match=r"leg_accel_jerk_caps = 1 must be true or false"):
        problem_from_dict({**LANE_CHANGE, "settings": {"cue_model": "rigid-body", "leg_accel_jerk_caps": 1}})
    assert _problem("tilt+translation").settings.leg_accel_jerk_caps is True


# braking of our own, longitudinal only: 60 -> 20 km/h in 4 s (-0.28 g, 0.3 s onsets), held, x0.5,
# rendered with axis = "pitch"; 25 Hz
BRAKING = {
    "name": "braking_60_20", "axis": "pitch",
    "signal": {"kind": "speed_event", "speed_kmh": [[0.0, 60.0], [4.0, 20.0], [6.0, 20.0]], "onset_s": 0.3,
               "lead_s": 0.5, "tail_s": 2.0, "rate_hz": 25.0, "scale": 0.5},
    "limits": {"max_rate_deg_s": 6.0, "max_accel_deg_s2": 100.0, "max_tilt_deg": 18.0},
    "settings": {"cue_model": "rigid-body"},
}


@pytest.fixture(scope="module")
def braking(tmp_path_factory):
    out = {}
    for motion in ("tilt", "tilt+translation"):
        d = json.loads(json.dumps(BRAKING))
        d["settings"]["motion"] = motion
        sol = tiltmpc.solve(problem_from_dict(d), "freeform")
        folder = tmp_path_factory.mktemp("brake_" + motion.replace("+", "_"))
        sol.write(folder, plot=False)
        out[motion] = (sol, folder)
    return out


def test_pitch_only_braking_with_surge_beats_tilt(braking):
    s = {m: json.loads((d / "summary.json").read_text()) for m, (_, d) in braking.items()}
    tilt, trans = s["tilt"], s["tilt+translation"]
    # with tilt alone the braking's rate corner executes past the 6 deg/s cap (7.8 deg/s measured: the
    # execution stage says so, suboptimal); surge takes the onset and the legs follow the fit
    assert trans["status"] == "optimal" and tilt["status"] in ("optimal", "suboptimal")
    assert trans["executed_max_rate_deg_s"] < tilt["executed_max_rate_deg_s"]
    assert trans["axis"] == "pitch" and trans["motion"] == "tilt+translation"
    # the one channel is the longitudinal one: its error is the main error
    assert trans["rms_error_g_long"] == trans["rms_error_g"] == trans["rms_error_g_total"]
    # surge renders the onsets the 6 deg/s pitch rate cannot (measured 22.0 -> 6.9 mg fitted,
    # 22.2 -> 7.6 mg executed)
    assert trans["rms_error_g"] < 0.5 * tilt["rms_error_g"]
    assert trans["executed_rms_error_g"] < 0.5 * tilt["executed_rms_error_g"]
    assert trans["max_translation_m"] > 0.05


def test_pitch_only_trajectory_csv_is_the_pose_and_keeps_the_stroke(braking):
    sol, d = braking["tilt+translation"]
    c = _read_csv(d / "trajectory.csv")
    geom = sol.problem.platform
    # theta is the one-axis pitch tilt (positive renders a forward cue), pitch the pose's
    assert np.array_equal(c["theta"], -c["pitch"]) and np.all(c["sway"] == 0)
    assert np.array_equal(c["a_cue"], c["a_cue_long"]) and np.array_equal(c["a_ref"], c["a_ref_long"])
    k = int(np.argmin(c["a_ref"]))
    assert c["pitch"][k] > 0 and c["a_cue"][k] < 0            # braking: nose down, backward cue
    # legs recomputed from the pose columns (roll 0): R = Ry(pitch) written out, l = t + R p - b
    L = np.empty((c["t"].size, 6))
    for i in range(c["t"].size):
        cp, sp = math.cos(c["pitch"][i]), math.sin(c["pitch"][i])
        R = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        L[i] = np.linalg.norm(np.array([c["surge"][i], 0.0, geom.home_height]) + geom.top_anchors @ R.T
                              - geom.base_anchors, axis=1)
    tol = 1e-6 * (geom.leg_max - geom.leg_min)
    assert L.min() >= geom.leg_min - tol and L.max() <= geom.leg_max + tol
    h = float(c["t"][1] - c["t"][0])
    assert np.abs(np.diff(L, axis=0)).max() / h <= geom.max_leg_speed * (1 + 1e-6) + 1e-7
    assert np.abs(np.diff(L, 2, axis=0)).max() / h ** 2 <= geom.max_leg_accel * (1 + 1e-3)
    # the surge's cue, recomputed: f_x = cos(pitch) x'' - g sin(pitch) + h pitch'' (roll 0)
    xdd = sol.trajectory.surge_accel
    fx = np.cos(c["pitch"]) * xdd - G * np.sin(c["pitch"]) + 0.7 * c["pitch_accel"]
    assert c["a_cue"] == pytest.approx(fx, abs=1e-8)


def test_solve_command_pitch_with_surge(tmp_path, braking):
    """Ad hoc: a longitudinal log column with --axis pitch --motion tilt+translation."""
    from tiltmpc.cli import main

    sig = braking["tilt+translation"][0].problem.signal
    f = tmp_path / "log.csv"
    np.savetxt(f, np.c_[sig.t, sig.a / 0.5], delimiter=",", header="t,a_x", comments="")
    out = tmp_path / "out"
    rc = main(["solve", "--signal", str(f), "--column", "a_x", "--unit", "m/s2", "--scale", "0.5", "--axis", "pitch",
               "--max-rate-deg", "6", "--max-tilt-deg", "18", "--cue-model", "rigid-body", "--motion",
               "tilt+translation", "--method", "freeform", "--out", str(out), "--no-plot", "--quiet"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    want = json.loads((braking["tilt+translation"][1] / "summary.json").read_text())
    assert s["axis"] == "pitch" and s["motion"] == "tilt+translation" and s["status"] == "optimal"
    assert s["rms_error_g"] == pytest.approx(want["rms_error_g"], rel=0.05)
    assert np.abs(_read_csv(out / "executed.csv")["surge"]).max() > 0.05
