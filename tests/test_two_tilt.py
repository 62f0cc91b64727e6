"""The trapezoid methods on roll and pitch together (tilt only): a trapezoid set per tilt axis,
coupled by the stroke, returned as a pose (tiltmpc.methods.two_tilt)."""
import csv
import json
import math

import numpy as np
import pytest

import tiltmpc
from tiltmpc.methods.dispatch import fit
from tiltmpc.methods.targets import axis_problem
from tiltmpc.model.pose import PoseTrajectory
from tiltmpc.problem import Limits, Problem, Settings
from tiltmpc.problem_file import problem_from_dict
from tiltmpc.signals.signal import Signal
from tiltmpc.units import G

# braking 55 -> 25 km/h into a 70 deg right curve of 35 m radius, accelerating out to 45 km/h: both
# channels (a_lat = v^2 kappa, a_long = v dv/ds), x0.5, 6 deg/s, rigid-body cue, tilt only; 25 Hz
BRAKE_TURN = {
    "name": "brake_turn_right",
    "signal": {"kind": "path", "longitudinal": True, "rate_hz": 25.0, "lead_s": 0.5, "tail_s": 1.5,
               "speed_kmh": [[0.0, 55.0], [35.0, 25.0], [85.0, 25.0], [120.0, 45.0]],
               "pieces": [{"length_m": 35.0}, {"length_m": 10.0, "kappa_start": 0.0, "kappa_end": -1 / 35},
                          {"turn_deg": -53.6, "radius_m": 35.0},
                          {"length_m": 10.0, "kappa_start": -1 / 35, "kappa_end": 0.0}, {"length_m": 35.0}],
               "scale": 0.5},
    "limits": {"max_rate_deg_s": 6.0, "max_accel_deg_s2": 100.0, "max_tilt_deg": 18.0},
    "settings": {"cue_model": "rigid-body"},
}


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return {k: np.array([float(r[j]) for r in rows[1:]]) for j, k in enumerate(rows[0])}


def _legs(geom, roll, pitch):
    """Leg lengths of R = Ry(pitch) Rx(roll) about the plate centre at home, written out."""
    out = np.empty((roll.size, 6))
    for k in range(roll.size):
        cr, sr, cp, sp = math.cos(roll[k]), math.sin(roll[k]), math.cos(pitch[k]), math.sin(pitch[k])
        R = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        out[k] = np.linalg.norm(np.array([0.0, 0.0, geom.home_height]) + geom.top_anchors @ R.T - geom.base_anchors,
                                axis=1)
    return out


@pytest.fixture(scope="module")
def brake_turn(tmp_path_factory):
    pr = problem_from_dict(BRAKE_TURN)
    out = {}
    for method in ("baseline", "nlp"):
        sol = tiltmpc.solve(pr, method)
        d = tmp_path_factory.mktemp(method)
        sol.write(d, plot=False)
        out[method] = (sol, d)
    return pr, out


def test_trapezoid_methods_fit_a_set_per_tilt_axis(brake_turn):
    pr, out = brake_turn
    a_long_rms = float(np.sqrt(np.mean(pr.signal.a_long ** 2))) / G
    for method, (sol, d) in out.items():
        s = json.loads((d / "summary.json").read_text())
        assert isinstance(sol.trajectory, PoseTrajectory) and sol.status in ("optimal", "suboptimal")
        assert s["segments"] and s["pitch"]["segments"] and s["stroke_scale"] == 1.0
        # the pitch renders the longitudinal channel (a roll alone leaves all of it: a_long_rms)
        assert s["rms_error_g_long"] < 0.6 * a_long_rms
        assert not any("by roll alone" in w for w in s["warnings"])
        # each axis is the one-axis method's fit of its own channel (the stroke does not bind here);
        # the pose's cue adds only the small cross-axis terms of the rigid body
        for axis, key in (("roll", "rms_error_g"), ("pitch", "rms_error_g_long")):
            one = fit(axis_problem(pr, axis), method)
            want = one.trajectory.theta if axis == "roll" else -one.trajectory.theta
            assert getattr(sol.trajectory, axis) == pytest.approx(want, abs=1e-12)
            assert s[key] == pytest.approx(one.metrics.rms_error_g, rel=0.05, abs=2e-4)
        c = _read_csv(d / "trajectory.csv")
        L = _legs(pr.platform, c["theta"], c["pitch"])
        geom = pr.platform
        assert L.min() >= geom.leg_min and L.max() <= geom.leg_max
        assert np.abs(c["pitch_rate"]).max() <= pr.limits.max_rate * (1 + 1e-6)
        assert np.abs(c["pitch_accel"]).max() <= pr.limits.max_accel * (1 + 1e-6)
        # the execution stage runs the combined pose: executed close to fitted on both channels
        assert s["executed_rms_error_g_long"] == pytest.approx(s["rms_error_g_long"], rel=0.2, abs=1e-3)


def test_the_stroke_couples_the_axes():
    """Lateral +0.27 g and longitudinal -0.27 g held together: each axis alone is inside its tilt
    range (about 15.7 deg of 18), the two together are not; both rate profiles are scaled by one
    factor until every leg of the combined pose is inside the stroke."""
    t = np.arange(0.0, 12.0 + 1e-9, 0.04)
    u = np.clip((t - 1.0) / 3.0, 0.0, 1.0)
    ramp = 0.5 - 0.5 * np.cos(math.pi * u)
    sig = Signal(t, 0.27 * G * ramp, "combined hold", "synthetic", a_long=-0.27 * G * ramp)
    pr = Problem("combined_hold", sig, Limits(max_rate=math.radians(6), max_accel=math.radians(100),
                                              max_tilt=math.radians(18)), Settings(cue_model="rigid-body"))
    r = fit(pr, "baseline")
    geom = pr.platform
    c = r.details.stroke_scale
    assert 0.5 < c < 1.0 and any("leave the stroke" in w for w in r.warnings)
    L = _legs(geom, r.trajectory.roll, r.trajectory.pitch)
    assert L.min() >= geom.leg_min and L.max() <= geom.leg_max
    assert max(L.max() - geom.leg_max, geom.leg_min - L.min()) > -1e-4      # scaled to the stroke, not below
    one = {ax: fit(axis_problem(pr, ax), "baseline").trajectory.theta for ax in ("roll", "pitch")}
    raw = _legs(geom, one["roll"], -one["pitch"])
    assert raw.max() > geom.leg_max or raw.min() < geom.leg_min        # unscaled, the pair leaves it
    assert r.trajectory.roll == pytest.approx(c * one["roll"], abs=1e-9)
    assert not r.metrics.violations.any()


def test_translation_problem_says_the_trapezoids_tilt_only():
    d = json.loads(json.dumps(BRAKE_TURN))
    d["settings"]["motion"] = "tilt+translation"
    r = fit(problem_from_dict(d), "baseline")
    assert isinstance(r.trajectory, PoseTrajectory) and not np.any(r.trajectory.sway)
    assert any("translation (motion = 'tilt+translation') is fitted by the free form only" in w for w in r.warnings)


def test_how_a_two_tilt_fit_ends_is_said_once():
    # each axis' own end warning repeated the whole pose's with a "roll: " prefix
    t = np.arange(0, 6.0 + 1e-9, 0.01)
    a = np.where(t < 5.99, 1.0 * np.clip(t - 1.0, 0.0, 1.0), 0.0)       # held, then gone at the last sample
    p = Problem("end", Signal(t, a, a_long=np.zeros_like(t)), Limits(max_rate=math.radians(6)),
                Settings(cue_model="rigid-body"))
    r = fit(p, "baseline")
    ends = [w for w in r.warnings if "the trajectory ends" in w]
    assert len(ends) == 1 and ends[0].startswith("the trajectory ends"), r.warnings


def test_a_longitudinal_channel_out_of_reach_is_said_by_every_method():
    # new-user report: on a lap whose braking peaked at 0.339 g (0.310 g renderable) baseline and NLP
    # said out_of_reach, the free form and the MPC optimal: the pose fits checked the lateral alone
    from dataclasses import replace
    from tiltmpc.methods.dispatch import fit
    from tiltmpc.methods.targets import reach_warnings
    from tiltmpc.problem_file import load_problem
    from pathlib import Path
    p = load_problem(Path(__file__).resolve().parent.parent / "problems" / "two_axis" / "braking_into_curve.toml")
    sig = p.signal
    p = replace(p, signal=replace(sig, a_long=sig.a_long * 0.35 / (abs(sig.a_long).max() / 9.80665)))
    w = reach_warnings(p)
    assert len(w) == 1 and w[0].startswith("longitudinal: ") and "peak 0.350 g" in w[0]
    for method in ("baseline", "freeform"):
        r = fit(p, method)
        assert r.status == "out_of_reach", (method, r.status)
        assert sum("peak 0.350 g" in x for x in r.warnings) == 1, (method, r.warnings)
