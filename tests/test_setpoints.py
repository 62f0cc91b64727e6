"""Setpoints: end-of-period targets, mean velocities, stroke/speed checks, CSV contract."""
import csv
from dataclasses import replace

import numpy as np
import pytest

from tiltmpc.errors import ProblemError, WorkspaceError
from tiltmpc.model.platform_file import load_platform
from tiltmpc.platform.kinematics import build_model, inverse_kinematics, leg_velocities_batch, tilt_poses
from tiltmpc.platform.setpoints import SETPOINT_HEADER, check_setpoints, make_setpoints, read_setpoints_csv, setpoints_summary, write_setpoints_csv
from tiltmpc.model.trapezoid import Segment, segments_to_profile

DT = 0.01


@pytest.fixture(scope="module")
def geom():
    return load_platform()


def exp1(axis="roll", scale=1.0):
    # thesis Table II.1: T = 6 s, t_acc = 1.5 s, t_dec = 4.5 s, omega_max = 0.09 rad/s, from t = 1 s
    prof = segments_to_profile([Segment(6.0, 1.5, 4.5, 0.09 * scale)], 1.0)
    return prof.sample(np.arange(0, 9.0 + DT / 2, DT), axis=axis)


@pytest.mark.parametrize("axis", ["roll", "pitch"])
@pytest.mark.parametrize("rate", [20.0, 50.0, 200.0])
def test_targets_and_velocities(geom, axis, rate):
    traj = exp1(axis)
    sp = make_setpoints(traj, geom, rate)
    T = 1 / rate
    assert sp.rate_hz == rate and sp.platform == "thesis_6upu" and len(sp) == round(9.0 * rate)
    assert np.allclose(np.diff(sp.t), T) and sp.t[0] == 0.0
    # end-of-period target = IK (Pinocchio) of the tilt at t + T; exact where t + T is a grid point
    pm = build_model(geom)
    step = max(1, round(rate * DT))   # setpoints per grid cell
    for k in (step - 1, step * (len(sp) // (3 * step)) - 1, len(sp) - 1):
        j = int(round((sp.t[k] + T) / DT))
        assert abs(sp.t[k] + T - traj.t[j]) < 1e-9
        t_h, R = tilt_poses(geom, [traj.theta[j]], axis)
        assert np.allclose(sp.lengths[k], inverse_kinematics(pm, t_h[0], R[0]), atol=1e-12)
    # holding v[k] for one period from the previous target lands on the next target
    L0 = geom.leg_lengths_tilt(traj.theta[0], axis)[0]
    integrated = L0 + np.cumsum(sp.velocities * T, axis=0)
    assert np.max(np.abs(integrated - sp.lengths)) < 1e-12
    # mean velocities approach the instantaneous Jacobian rates (rate jumps only at corners)
    th = np.interp(sp.t + T / 2, traj.t, traj.theta)
    w = np.interp(sp.t + T / 2, traj.t, traj.omega)
    t_h, R = tilt_poses(geom, th, axis)
    axis_vec = np.array([1.0, 0, 0]) if axis == "roll" else np.array([0, -1.0, 0])
    inst = leg_velocities_batch(pm, t_h, R, np.zeros_like(t_h), w[:, None] * axis_vec)
    assert np.median(np.abs(inst - sp.velocities)) < 1e-5


def test_out_of_stroke_caught_before_any_setpoint(geom):
    traj = exp1(scale=4.0)   # 4x the thesis rate: final tilt 0.36 * 3 = 1.08 rad, far past +-18.5 deg
    with pytest.raises(WorkspaceError, match=r"leg \d length .* at t = .* outside its stroke .* by .* mm") as ei:
        make_setpoints(traj, geom)
    assert ei.value.leg in range(1, 7) and ei.value.time is not None and ei.value.time > 1.0
    assert ei.value.upper == pytest.approx(geom.leg_max)


def test_leg_speed_limit(geom):
    slow = replace(geom, name="slow_legs", max_leg_speed=0.01)
    with pytest.raises(WorkspaceError, match="speed .* exceeds max_leg_speed 0.0100 m/s") as ei:
        make_setpoints(exp1(), slow)
    assert ei.value.upper == pytest.approx(0.01)


def test_check_setpoints_rejects_bad_sets(geom):
    sp = make_setpoints(exp1(), geom)
    L = sp.lengths.copy()
    L[5, 2] = geom.leg_min - 0.002
    with pytest.raises(WorkspaceError, match="setpoint 5: leg 3 target length .* by 2.0 mm"):
        check_setpoints(replace(sp, lengths=L), geom)
    with pytest.raises(ProblemError, match="shape"):
        check_setpoints(replace(sp, lengths=L[:, :5]), geom)
    with pytest.raises(ProblemError, match="rate_hz"):
        make_setpoints(exp1(), geom, rate_hz=500.0)


def test_csv_round_trip_and_header(geom, tmp_path):
    sp = make_setpoints(exp1(), geom)
    path = tmp_path / "setpoints.csv"
    write_setpoints_csv(path, sp)
    with path.open() as fh:
        header = next(csv.reader(fh))
    assert header == SETPOINT_HEADER
    assert path.read_text().splitlines()[0] == "t,L1,L2,L3,L4,L5,L6,v1,v2,v3,v4,v5,v6"
    back = read_setpoints_csv(path, platform=geom.name)
    assert back.rate_hz == pytest.approx(20.0)
    assert np.max(np.abs(back.lengths - sp.lengths)) < 1e-9
    assert np.max(np.abs(back.velocities - sp.velocities)) < 1e-9
    (tmp_path / "bad.csv").write_text("t,L1\n0,1\n")
    with pytest.raises(ProblemError, match="header must be exactly"):
        read_setpoints_csv(tmp_path / "bad.csv")


def test_summary(geom):
    s = setpoints_summary(geom)
    assert s == {"platform": "thesis_6upu", "leg_min_m": geom.leg_min, "leg_max_m": geom.leg_max}
    assert s["leg_max_m"] - s["leg_min_m"] == pytest.approx(0.2)


def test_cli_solve_writes_setpoints_and_platform_keys(tmp_path):
    import json

    from tiltmpc.cli import main
    from tiltmpc.signals.csv_signal import write_csv
    from tiltmpc.signals.thesis_signals import trapezoid_cue

    sig = trapezoid_cue([Segment(6.0, 1.5, 4.5, 0.09)], t_start=1.0, duration=8.0)   # experiment 1
    write_csv(tmp_path / "exp1.csv", sig, unit="g")
    out = tmp_path / "out"
    rc = main(["solve", "--signal", str(tmp_path / "exp1.csv"), "--column", "a", "--method", "baseline",
               "--out", str(out), "--no-plot"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    g = load_platform()
    assert summary["platform"] == "thesis_6upu"
    assert summary["leg_min_m"] == pytest.approx(g.leg_min) and summary["leg_max_m"] == pytest.approx(g.leg_max)
    sp = read_setpoints_csv(out / "setpoints.csv")
    assert sp.rate_hz == pytest.approx(20.0) and len(sp) == 160
    assert np.all((sp.lengths >= g.leg_min) & (sp.lengths <= g.leg_max))
    assert np.max(np.abs(sp.lengths - g.home_length)) > 1e-3   # the platform does move


def test_solution_leaving_the_stroke_records_error_and_no_csv(tmp_path):
    from types import SimpleNamespace

    from tiltmpc.problem import Settings
    from tiltmpc.io.files import write_setpoints_for

    short = replace(load_platform(), name="short_stroke", stroke=0.02)
    (tmp_path / "setpoints.csv").write_text("stale\n")
    d = write_setpoints_for(SimpleNamespace(trajectory=exp1()), SimpleNamespace(platform=short, settings=Settings()),
                            tmp_path)
    assert d["platform"] == "short_stroke" and d["leg_max_m"] - d["leg_min_m"] == pytest.approx(0.02)
    assert "outside its stroke" in d["setpoints_error"] and "leg" in d["setpoints_error"]
    assert not (tmp_path / "setpoints.csv").exists()


def test_a_fit_the_platform_cannot_execute_is_not_reported_optimal(monkeypatch):
    # a pose the workspace check refuses (near singular): the fit is fine, the execution stage has
    # no setpoints; that is violates_limits with the reason, not "optimal".  A platform near singular
    # at home is refused when built now; the execution stage's refusal is injected
    import math
    import tiltmpc.platform.execution as execution
    from tiltmpc.errors import ProblemError, WorkspaceError
    from tiltmpc.problem import Limits, Problem
    from tiltmpc.signals.signal import Signal
    from tiltmpc.solution import solve

    t = np.arange(0, 6.0 + DT / 2, DT)
    sig = Signal(t, 0.5 * np.clip(t - 1.0, 0.0, 1.0))
    with pytest.raises(ProblemError, match="near a singular pose at home"):
        replace(load_platform(), name="tall", home_height=100.0)

    def refused(*args, **kwargs):
        raise WorkspaceError("leg Jacobian condition number 489 exceeds 50 (near a singular pose)")
    with monkeypatch.context() as m:
        m.setattr(execution, "execute", refused)
        r = solve(Problem("refused", sig, Limits(max_rate=math.radians(6))), "freeform")
    assert r.status == "violates_limits" and r.execution is None
    assert any("execution: no setpoints" in w and "condition number" in w for w in r.warnings), r.warnings
    # caps far below the motion (Ruckig answers with a code its Python enum lacks): executed, no traceback
    slow = replace(load_platform(), name="slow", max_leg_speed=1e-6)
    r = solve(Problem("slow", sig, Limits(max_rate=math.radians(6)), platform=slow), "freeform")
    assert r.execution is not None
    # and what the platform then renders is far from the fit: said, not only in summary.json
    assert r.execution.metrics.rms_error_g > 10 * r.metrics.rms_error_g + 1e-2
    assert any("execution: the platform renders" in w for w in r.warnings), r.warnings
    ok = solve(Problem("ok", sig, Limits(max_rate=math.radians(6))), "freeform")
    assert not any("the platform renders" in w for w in ok.warnings)
