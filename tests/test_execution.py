"""The execution stage: jerk-limited leg setpoints, Pinocchio on the path, the executed motion, leg
forces, the shared actuator plant, and the prediction of what the virtual platform measures."""
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tiltmpc.platform import kinematics as kin
from tiltmpc.model.actuators import ActuatorModel, _loop, simulate_stream
from tiltmpc.model.cue import G, TiltTrajectory
from tiltmpc.platform.execution import EXECUTED_HEADER, angular_caps, execute
from tiltmpc.model.geometry import forward_kinematics_batch, tilt_rotation
from tiltmpc.model.platform_file import load_platform
from tiltmpc.problem_file import load_problem
from tiltmpc.platform.setpoints import read_setpoints_csv, setpoint_rates
from tiltmpc.model.trapezoid import Segment, segments_to_profile

ROOT = Path(__file__).resolve().parent.parent
THESIS = ROOT / "problems" / "thesis"
DT = 0.01


@pytest.fixture(scope="module")
def geom():
    return load_platform()


def thesis_exp3(axis="roll"):
    # thesis Table II.5: trapezoids with velocity jumps (rate steps: unbounded acceleration and jerk)
    segs = [(1.9, 1.33, 0, 0.085), (0.4, 0.12, 0.12, -0.085), (1, 0, 0.4, 0.085), (1.7, 0.34, 0.34, -0.085),
            (0.2, 0, 0, 0.085), (0.8, 0, 0.44, -0.085)]
    prof = segments_to_profile([Segment(*s) for s in segs], 1.0)
    return prof.sample(np.arange(0, 9.0 + DT / 2, DT), axis=axis)


def assert_caps(sp, g, rtol=1e-6):
    v, a, j = setpoint_rates(sp)
    assert v <= g.max_leg_speed * (1 + rtol)
    assert a <= g.max_leg_accel * (1 + rtol)
    assert j <= g.max_leg_jerk * (1 + rtol)
    assert np.all(sp.lengths >= g.leg_min) and np.all(sp.lengths <= g.leg_max)


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_infinite_jerk_input_gives_capped_stream(geom, axis):
    traj = thesis_exp3(axis)
    ex = execute(traj, traj.a_cue, geom)
    assert_caps(ex.setpoints, geom)
    # the caps are what limits the stream here (the raw profile needs far more)
    assert ex.rates[2] == pytest.approx(geom.max_leg_jerk, rel=1e-6)
    assert len(ex.setpoints) == 180 and ex.setpoints.rate_hz == 20.0
    # Pinocchio IK on the production path equals the closed form (geometry) to 1e-12
    tk = ex.setpoints.t[0] + np.arange(len(ex.setpoints) + 1) / 20.0
    th = np.interp(tk, traj.t, traj.theta)
    from scipy.interpolate import CubicHermiteSpline
    th = CubicHermiteSpline(traj.t, traj.theta, traj.omega)(tk)
    assert np.max(np.abs(ex.reference_lengths - geom.leg_lengths_tilt(th, axis))) < 1e-12


def test_every_solve_output_respects_leg_caps_from_csv(tmp_path, geom):
    from tiltmpc.cli import main
    for method in ("baseline", "freeform", "mpc"):
        out = tmp_path / method
        assert main(["solve", str(THESIS / "exp3_drift.toml"), "--method", method, "--out", str(out), "--no-plot"]) == 0
        sp = read_setpoints_csv(out / "setpoints.csv")           # recomputed from the file alone
        assert_caps(sp, geom, rtol=1e-5)                         # 9-decimal CSV rounding
        s = json.loads((out / "summary.json").read_text())
        for k in ("executed_rms_error_g", "executed_max_abs_error_g", "executed_rms_error_g_lowpass",
                  "executed_max_abs_error_g_lowpass", "executed_rms_error_g_long", "executed_gap_rms_g",
                  "leg_force_max_n"):
            assert math.isfinite(s[k]), k
        assert s["executed_gap_rms_g"] == pytest.approx(s["executed_rms_error_g"] - s["rms_error_g"])
        head = (out / "executed.csv").read_text().splitlines()
        assert head[0] == ",".join(EXECUTED_HEADER) and len(head) == 1 + s["signal_duration_s"] * 100 + 1


def test_smooth_freeform_executes_as_fitted():
    from tiltmpc.solution import solve
    pr = load_problem(THESIS / "exp1_benchmark.toml")
    r = solve(pr, "freeform")
    mo = r.execution.motion
    assert np.array_equal(mo.t, r.trajectory.t)
    assert np.sqrt(np.mean((mo.a_cue - r.trajectory.a_cue) ** 2)) / G < 1e-3
    # a roll problem: nothing longitudinal, no pitch, (almost) no translation
    assert np.max(np.abs(mo.pitch)) < 1e-5 and np.max(np.abs(mo.a_cue_long)) / G < 1e-4
    assert np.max(np.abs(mo.surge)) < 1e-5 and np.max(np.abs(mo.sway)) < 1e-5


def test_perfect_plant_reproduces_eq4(geom):
    # a smooth tilt at 100 Hz setpoints with a fast drive: the executed cue is Eq. 4 of the tilt
    t = np.arange(0, 6 + DT / 2, DT)
    A, w = 0.05, 1.2
    th = A * (1 - np.cos(w * t))
    om = A * w * np.sin(w * t)
    al = A * w * (np.sin(w * (t + DT / 2)) - np.sin(w * (t - DT / 2))) / DT
    for axis in ("roll", "pitch"):
        traj = TiltTrajectory(t, th, om, al, r=-0.7, axis=axis)
        ex = execute(traj, traj.a_cue, geom, rate_hz=100.0, actuator=ActuatorModel(lag=0.002, kp=50.0))
        late = t > 0.3        # from rest: the tilt's first 0.3 s start with an acceleration step
        assert np.sqrt(np.mean((ex.motion.a_cue - traj.a_cue)[late] ** 2)) / G < 2e-4
        assert np.max(np.abs(ex.motion.theta - th)) < 2e-4
        if axis == "pitch":
            assert np.allclose(ex.motion.pitch, -ex.motion.theta) and np.allclose(ex.motion.a_cue_long, ex.motion.a_cue)


def test_actuator_filter_equals_step_loop(geom):
    rng = np.random.default_rng(3)
    n, rate = 40, 20.0
    L = geom.home_length + np.cumsum(rng.uniform(-2e-3, 2e-3, (n + 1, 6)), axis=0)
    tg, vel = L[1:], np.diff(L, axis=0) * rate
    mot = simulate_stream(L[0], tg, vel, rate, geom.max_leg_speed)
    assert not mot.speed_clipped
    m = ActuatorModel()
    dt, P = 1e-3, 1 / rate
    tau = np.arange(50) * dt
    ref = (tg[:, None, :] - vel[:, None, :] * (P - tau)[None, :, None]).reshape(-1, 6)
    L_loop, v_loop = _loop(L[0], np.repeat(vel, 50, axis=0), ref, dt, m, geom.max_leg_speed)
    assert np.max(np.abs(mot.lengths - L_loop)) < 1e-12 and np.max(np.abs(mot.velocities - v_loop)) < 1e-10


def test_virtual_platform_uses_the_same_plant():
    import tiltmpc_drivers.virtual as dv
    from tiltmpc.model import actuators
    assert dv.ActuatorModel is actuators.ActuatorModel
    assert dv.actuator_step is actuators.step and dv.tracking_command is actuators.tracking_command


def test_batched_fk_equals_pinocchio_fk(geom):
    pm = kin.build_model(geom)
    rng = np.random.default_rng(5)
    th = rng.uniform(-0.25, 0.25, 50)
    R = tilt_rotation(th, "roll")
    T = np.broadcast_to(geom.home_translation, (50, 3)).copy()
    L = geom.leg_lengths(T + rng.normal(0, 2e-3, (50, 3)), R @ tilt_rotation(rng.normal(0, 5e-3, 50), "pitch"))
    Tb, Rb, J, _ = forward_kinematics_batch(geom, L, T, R)
    for k in range(50):
        fk = kin.forward_kinematics(pm, L[k], guess=(T[k], R[k]))
        assert np.max(np.abs(fk.translation - Tb[k])) < 1e-10 and np.max(np.abs(fk.rotation - Rb[k])) < 1e-10
        assert np.max(np.abs(J[k] - kin._leg_jacobian_local(pm, kin._configuration(Tb[k], Rb[k])))) < 1e-12


def test_leg_forces_match_pinocchio_dynamics(geom):
    # the Jacobian-transpose Newton-Euler forces of the stage vs Pinocchio's rnea on the free flyer
    from tiltmpc.platform.execution import _leg_forces
    pm = kin.build_model(geom)
    rng = np.random.default_rng(6)
    th = rng.uniform(-0.2, 0.2, 8)
    R = tilt_rotation(th, "roll")
    T = np.broadcast_to(geom.home_translation, (8, 3)).copy()
    xi, xid = rng.normal(0, 0.2, (8, 6)), rng.normal(0, 2.0, (8, 6))
    _, _, J, _ = forward_kinematics_batch(geom, geom.leg_lengths(T, R), T, R)
    f = _leg_forces(geom, R, xi, xid, J)
    f_pin = kin.leg_forces_along(pm, T, R, xi, xid)
    assert np.max(np.abs(f - f_pin)) < 1e-8
    # at rest at home: the closed-chain statics, m g L0 / (6 h0) ~ 525 N for 300 kg
    f0 = _leg_forces(geom, np.eye(3)[None], np.zeros((1, 6)), np.zeros((1, 6)), J[:1] * 0 +
                     forward_kinematics_batch(geom, [np.full(6, geom.home_length)], geom.home_translation[None],
                                              np.eye(3)[None])[2])
    assert np.allclose(f0[0], kin.static_leg_forces(geom), rtol=1e-10) and f0[0, 0] == pytest.approx(525, abs=1)


def test_leg_force_limit_makes_status_violates_limits(tmp_path):
    from tiltmpc.platform.execution import attach
    from tiltmpc.solution import solve
    pr = load_problem(THESIS / "exp1_benchmark.toml")
    r = solve(pr, "baseline", execute=False)
    weak = replace(pr, platform=replace(pr.platform, name="weak_legs", max_leg_force=500.0))
    out = attach(r, weak)
    assert out.status == "violates_limits" and any("leg force" in w for w in out.warnings)
    assert out.execution.leg_force_max_n > 500.0
    assert attach(r, pr).status == r.status


def test_angular_caps_keep_leg_caps(geom):
    w, a, j = angular_caps(geom, "roll", math.radians(15), math.radians(6), math.radians(100))
    assert w == pytest.approx(math.radians(6)) and 0 < a <= math.radians(100) and j > 0
    # a smooth tilt at those caps passes the execution stage's leg caps unchanged (no jerk clipping)
    t = np.arange(0, 6 + DT / 2, DT)
    om = w * 0.9 * np.sin(0.5 * t) ** 2
    from scipy.integrate import cumulative_trapezoid
    th = cumulative_trapezoid(om, t, initial=0.0)
    al = np.gradient(om, t)
    ex = execute(TiltTrajectory(t, th, om, al), np.zeros_like(t), geom)
    assert ex.rates[2] < geom.max_leg_jerk


def _measured_on_sim_clock(pr, sp, phase_s=0.0):
    """(RMS, max, RMS LP, max LP) [g] the noise-free virtual controller (drivers.virtual, simulated
    clock) measures under setpoints ``sp`` received on time (``phase_s``: their phase against the
    accelerometer's 10 ms windows), the head accelerometer read as drivers.run reads it."""
    from tiltmpc_drivers.run_scoring import sensor_on_grid
    from tiltmpc_drivers.sim_measure import measure_stream
    from tiltmpc.metrics.cue_error import error_metrics

    m = measure_stream(pr.platform, sp, phase_s=phase_s)
    return error_metrics(pr.signal.a, sensor_on_grid(m.t_stamp, m.accel[:, 1], pr.signal.t), pr.signal.dt)


def test_executed_predicts_noise_free_virtual_platform():
    """For exp1-3 the executed error predicts what the noise-free virtual platform measures within 10 %:
    the controller of drivers.virtual on a simulated clock, setpoints received on time, the head
    accelerometer read as drivers.run reads it."""
    from tiltmpc_drivers.run import fit_problem
    from tiltmpc.solution import solve

    for name in ("exp1_benchmark", "exp2_roundabout", "exp3_drift"):
        pr = fit_problem(load_problem(THESIS / f"{name}.toml"), "physical")
        r = solve(pr, "baseline")
        meas = _measured_on_sim_clock(pr, r.execution.setpoints)
        m = r.execution.metrics
        assert m.rms_error_g == pytest.approx(meas[0], rel=0.10), name
        assert m.rms_error_g_lowpass == pytest.approx(meas[2], rel=0.10), name


def test_executed_predicts_the_smooth_fit_off_the_sensor_phase():
    # exp1's NLP fit sits at the execution floor (4.4e-4 g low-passed), where a sensor that projects
    # gravity with the rotation at its window's end (5 ms late: g omega 5 ms) measured 1.11-1.13x
    # the prediction at every phase; the seat frame of the window's mean rotation measures 1.02-1.03x
    from tiltmpc_drivers.run import fit_problem
    from tiltmpc.solution import solve

    pr = fit_problem(load_problem(THESIS / "exp1_benchmark.toml"), "physical")
    r = solve(pr, "nlp")
    m = r.execution.metrics
    meas = _measured_on_sim_clock(pr, r.execution.setpoints, 0.006)   # 0 / 2 / 4 / 8 ms measured alike
    assert m.rms_error_g == pytest.approx(meas[0], rel=0.10)
    assert m.rms_error_g_lowpass == pytest.approx(meas[2], rel=0.05)


def test_legs_braking_into_the_stroke_are_scaled_inside_it(monkeypatch):
    # a reference that brakes into the stroke's edge within one period (legs 1-3 to the top, 4-6 to
    # the bottom): Ruckig under the jerk cap overshoots it; the excursion is scaled until the run is
    # inside, and the scale returned is the one the run was made with
    import tiltmpc.platform.execution as ex
    g = load_platform()
    rate, n = 20.0, 60
    tk = np.arange(n + 1) / rate
    s = np.clip((tk - 0.5) / 1.0, 0.0, 1.0)                      # 0 -> 1 over a second, then held
    sign = np.array([1, 1, 1, -1, -1, -1], float)
    reach = np.where(sign > 0, g.leg_max - g.home_length, g.home_length - g.leg_min)
    L = g.home_length + sign * reach * s[:, None]
    Ld = np.gradient(L, tk, axis=0)
    Ldd = np.zeros_like(L)
    caps = [np.full(6, c) for c in (g.max_leg_speed, g.max_leg_accel, g.max_leg_jerk)]
    idx = np.minimum(np.arange(n) + 1, n)
    run, c = ex._track_inside(L, Ld, Ldd, g, caps, tk, idx)
    assert c < 1.0
    assert run.position.max() <= g.leg_max and run.position.min() >= g.leg_min
    monkeypatch.setattr(ex, "INSET_ROUNDS", 0)
    run0, c0 = ex._track_inside(L, Ld, Ldd, g, caps, tk, idx)
    assert c0 == 1.0 and (run0.position.max() > g.leg_max or run0.position.min() < g.leg_min)


def _cone_bound_rig():
    """A platform whose joint cones (50 deg) end the roll before its stroke does (a rig builder's:
    wide base, small top, low home; tests' own numbers)."""
    from tiltmpc.model.platform_file import load_platform, platform_from_dict
    return platform_from_dict({"name": "cone_rig", "base_radius_m": 0.60, "top_radius_m": 0.40,
                               "base_separation_deg": 24.0, "top_separation_deg": 16.0, "home_height_m": 0.65,
                               "stroke_m": 0.25, "max_cone_angle_deg": 50.0, "max_leg_speed_m_s": 0.15,
                               "max_leg_accel_m_s2": 0.6, "max_leg_jerk_m_s3": 6.0, "head_height_m": 0.8}, "tests",
                              base=load_platform())


@pytest.mark.parametrize("method", ["freeform", "nlp", "mpc", "classic"])
def test_the_joint_cones_bound_every_fit_and_the_executed_motion(method):
    # rig-builder report: `tiltmpc platform` said "max roll 18.15 deg (limited by the joint cone)", but
    # the fits knew the stroke alone: a free form fitted 20 deg, the run sent it ("completed") and a top
    # joint reached 51.96 deg against its 50.  Each fit's tilt now stays inside the cones, and the
    # execution stage checks the joints of the poses the legs really reach
    import math
    from tiltmpc.model.geometry import CONE_MARGIN
    from tiltmpc.problem import Limits, Problem
    from tiltmpc.signals.signal import Signal
    from tiltmpc.solution import solve
    rig = _cone_bound_rig()
    lo, hi = rig.tilt_range("roll")
    stroke_only = next(th for th in np.radians(np.arange(18.0, 30.0, 0.01))
                       if np.any(rig.leg_lengths_tilt(th)[0] > rig.leg_max) or np.any(rig.leg_lengths_tilt(th)[0] < rig.leg_min))
    assert hi < stroke_only - math.radians(0.5)                  # the cones bind first on this rig
    t = np.arange(0.0, 9.0, 0.02)
    sig = Signal(t, 0.34 * 9.80665 * np.clip(t - 0.5, 0, 1) * np.clip(8.0 - t, 0, 1))   # past the reach
    r = solve(Problem("cone", sig, Limits(max_rate=math.radians(6.0), max_tilt=math.radians(20.0)), platform=rig), method)
    assert np.max(np.abs(r.trajectory.theta)) <= hi + 1e-9
    assert r.status == "out_of_reach" and r.execution is not None
    assert math.degrees(r.execution.cone_angle_max_rad) <= 50.0
    assert r.execution.cone_angle_max_rad > rig.max_cone_angle - 3 * CONE_MARGIN     # it goes to the edge


def test_an_executed_joint_past_its_cone_is_violates_limits():
    from dataclasses import replace as rep
    import math
    from tiltmpc.platform.execution import limit_problems
    rig = _cone_bound_rig()

    class Ex:                                   # the figures limit_problems reads
        leg_force_max_n, tracking_error_m, cone_angle_max_rad, stroke_excess_m = 0.0, 0.0, math.radians(50.5), 0.0
    assert any("cone angle of 50.50 deg, past max_cone_angle_deg 50.00 deg" in p for p in limit_problems(Ex(), rig))
    Ex.cone_angle_max_rad = math.radians(49.9)
    assert limit_problems(Ex(), rig) == [] and rep(rig) == rig


def test_an_executed_tilt_rate_past_the_cap_is_not_optimal():
    # numeric review: a 0.2 g step fitted at exactly the 6 deg/s cap executed at 9.5 deg/s (the
    # jerk-limited legs lag where the fit's acceleration steps, then catch up), status optimal.  Past
    # the cap by more than 20 % (period mean) it is suboptimal, with the figure; a jerk cap on the fit
    # keeps the legs with it
    import math
    from tiltmpc.platform.execution import EXECUTED_RATE_TOL
    from tiltmpc.problem import Limits, Problem
    from tiltmpc.signals.signal import Signal
    from tiltmpc.solution import solve
    t = np.arange(0.0, 6.0, 0.01)
    sig = Signal(t, 0.2 * 9.80665 * (t >= 1.0))
    cap = math.radians(6.0)
    r = solve(Problem("step", sig, Limits(max_rate=cap)), "freeform")
    w = r.execution.tilt_rates
    assert np.max(np.abs(r.trajectory.omega)) <= cap * (1 + 1e-6) < w.max() / (1 + EXECUTED_RATE_TOL)
    assert r.status == "suboptimal"
    assert any(x.startswith(f"execution: the platform's tilt rate reaches {math.degrees(w.max()):.3g} deg/s")
               for x in r.warnings), r.warnings
    smooth = solve(Problem("step", sig, Limits(max_rate=cap, max_jerk=math.radians(100.0))), "freeform")
    assert smooth.execution.tilt_rates.max() < w.max()
    # a signal shorter than two setpoint periods has no setpoints, said (it was an IndexError)
    short = solve(Problem("short", Signal(t[:10], 0.5 * np.ones(10)), Limits(max_rate=cap)), "baseline")
    assert short.execution is None and "shorter than two setpoint periods" in short.setpoints_error


def test_the_executed_legs_past_the_stroke_are_said_and_past_the_end_stops_refused():
    # numeric review: the setpoints stay inside the stroke, but the drives' 30 ms lag carried the
    # legs 0.9 mm past it (4 mm past the end of a fit that ran into it), status optimal, no word
    from tiltmpc.platform.execution import limit_problems

    class Ex:
        leg_force_max_n, tracking_error_m, cone_angle_max_rad, stroke_excess_m = 0.0, 0.0, 0.0, 0.0025
    from tiltmpc.model.platform_file import load_platform
    geom = load_platform()
    assert any("2.50 mm past the stroke, past the end stops 2 mm" in p for p in limit_problems(Ex(), geom))
    Ex.stroke_excess_m = 0.0015
    assert limit_problems(Ex(), geom) == []


def test_a_stroke_clamp_that_breaks_the_jerk_cap_says_why():
    # numeric review: a fit within every cap riding the stroke's edge (a 20 g trapezoid) had "no
    # setpoints: leg jerk 4.009 m/s^3 exceeds max_leg_jerk 4", read as the fit's fault
    import math
    from tiltmpc.problem import Limits, Problem
    from tiltmpc.signals.signal import Signal
    from tiltmpc.solution import solve
    t = np.round(np.arange(0.0, 6.0, 0.01), 2)
    a = 9.80665 * np.clip(np.minimum((t - 1.0), (4.0 - t)) * 40.0, 0.0, 20.0)      # the review's case
    r = solve(Problem("edge", Signal(t, a), Limits(max_rate=math.radians(6.0), max_tilt=math.radians(20.0))), "freeform")
    assert r.execution is None and r.status == "violates_limits"
    assert "stroke clamp" in r.setpoints_error and "lower max_tilt_deg" in r.setpoints_error, r.setpoints_error
