"""Pinocchio kinematics: closed form vs free-flyer vs closed chain vs casadi, FK, Jacobians, statics."""
import math
from pathlib import Path
from dataclasses import replace

import numpy as np
import pytest

from tiltmpc.platform import kinematics as kin
from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError, SolverError, WorkspaceError
from tiltmpc.model.geometry import tilt_rotation
from tiltmpc.model.platform_file import load_platform


@pytest.fixture(scope="module")
def geom():
    return load_platform("thesis_6upu")


@pytest.fixture(scope="module")
def pm(geom):
    return kin.build_model(geom)


def rpy_matrix(r, p, y):
    """R = Rz Ry Rx (the convention of pin.rpy.rpyToMatrix and tiltmpc.methods.casadi_nlp)."""
    cr, sr, cp, sp, cy, sy = map(float, (np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)))
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def random_poses(geom, n, seed, dt=0.04, dang=0.2):
    rng = np.random.default_rng(seed)
    ts = geom.home_translation + rng.uniform(-dt, dt, (n, 3))
    rpys = rng.uniform(-dang, dang, (n, 3))
    return ts, rpys, np.array([rpy_matrix(*a) for a in rpys])


def test_home_numbers_match_reference(geom, pm):
    # thesis_6upu geometry (20 deg separations, h0 = 0.76 m): home leg ~0.8132 m, stroke [0.713, 0.913] m; cone angle at home = acos(h0 / L0)
    L = kin.inverse_kinematics(pm, geom.home_translation, np.eye(3))
    assert np.allclose(L, 0.8132, atol=5e-5)
    rep = kin.check_workspace(pm, geom.home_translation, np.eye(3))
    assert np.allclose(rep.base_cone_angles, math.acos(0.76 / L[0]), atol=1e-12)
    assert 1.0 <= rep.condition < 10


def test_three_models_and_casadi_agree(geom, pm):
    ts, rpys, Rs = random_poses(geom, 25, seed=1)
    closed = geom.leg_lengths(ts, Rs)
    cc = kin.build_closed_chain(geom)
    from tiltmpc.methods.casadi_nlp import casadi_leg_lengths_pose
    for t, a, R, Lc in zip(ts, rpys, Rs, closed):
        L_pin = kin.inverse_kinematics(pm, t, R)
        L_cc = kin.closed_chain_leg_lengths(cc, t, R)
        L_ca = np.array(casadi_leg_lengths_pose(geom, t, a), float).ravel()
        assert np.max(np.abs(L_pin - Lc)) < 1e-12
        assert np.max(np.abs(L_cc - Lc)) < 1e-12
        assert np.max(np.abs(L_ca - L_pin)) < 1e-12
    assert np.max(np.abs(kin.inverse_kinematics_batch(pm, ts, Rs) - closed)) == 0.0


def test_leg_velocities_match_finite_differences(geom, pm):
    # central differences along t(s) = t + s v, R(s) = exp(s [w]x) R: error O(h^2) ~ 1e-10
    from scipy.spatial.transform import Rotation  # exp map of the perturbation, independent of pinocchio
    rng = np.random.default_rng(2)
    ts, _, Rs = random_poses(geom, 10, seed=3)
    vs, ws = rng.normal(0, 0.1, (10, 3)), rng.normal(0, 0.3, (10, 3))
    h = 1e-5
    batch = kin.leg_velocities_batch(pm, ts, Rs, vs, ws)
    for t, R, v, w, Lb in zip(ts, Rs, vs, ws, batch):
        Lp = kin.inverse_kinematics(pm, t + h * v, Rotation.from_rotvec(h * w).as_matrix() @ R)
        Lm = kin.inverse_kinematics(pm, t - h * v, Rotation.from_rotvec(-h * w).as_matrix() @ R)
        fd = (Lp - Lm) / (2 * h)
        Ld = kin.leg_velocities(pm, t, R, v, w)
        assert np.max(np.abs(Ld - fd)) < 1e-6
        assert np.max(np.abs(Lb - Ld)) < 1e-12


def test_forward_kinematics_round_trip(geom, pm):
    ts, _, Rs = random_poses(geom, 20, seed=4)
    for t, R in zip(ts, Rs):
        L = geom.leg_lengths(t, R)
        fk = kin.forward_kinematics(pm, L)          # Newton from home
        assert np.max(np.abs(fk.translation - t)) < 1e-9
        assert np.max(np.abs(fk.rotation - R)) < 1e-9
        assert fk.iterations <= 5
        # from the previous pose 10 ms earlier (the virtual platform's case): Newton needs 2-4 iterations
        near = kin.forward_kinematics(pm, L, guess=(t + 1e-3, tilt_rotation(0.01, "roll") @ R))
        assert near.iterations <= 3 and np.max(np.abs(near.translation - t)) < 1e-9


def test_forward_kinematics_failures(geom, pm):
    with pytest.raises(SolverError, match="did not converge"):
        kin.forward_kinematics(pm, np.full(6, geom.home_length) + 0.05 * np.arange(6), max_iter=3)
    with pytest.raises(ProblemError, match="six positive"):
        kin.forward_kinematics(pm, [0.8] * 5)


def test_workspace_checks_name_leg_and_bounds(geom, pm):
    with pytest.raises(WorkspaceError, match=r"leg \d length .* outside its stroke") as ei:
        kin.check_workspace(pm, geom.home_translation + [0, 0, 0.12], np.eye(3))
    assert ei.value.leg in range(1, 7) and ei.value.upper == pytest.approx(geom.leg_max)
    tight = replace(geom, max_cone_angle=math.radians(25.0), name="tight_cone")
    pmt = kin.build_model(tight)
    with pytest.raises(WorkspaceError, match="cone angle .* exceeds max_cone_angle 25.00 deg"):
        kin.check_workspace(pmt, tight.home_translation, tilt_rotation(math.radians(12), "roll"))
    with pytest.raises(WorkspaceError, match="condition number"):
        kin.check_workspace(pm, geom.home_translation, np.eye(3), max_condition=2.0)


def test_geometry_that_cannot_assemble_raises():
    with pytest.raises(ProblemError, match="stroke"):
        replace(load_platform(), stroke=0.0)
    with pytest.raises(ProblemError, match="top_radius"):
        replace(load_platform(), top_radius=-0.1)
    with pytest.raises(ProblemError, match="home leg length"):
        replace(load_platform(), leg_min_override=0.85, leg_max_override=0.95)
    # joints that cannot even sit at home: cone angle at home acos(0.76/0.8132) = 20.8 deg > 15 deg
    with pytest.raises(ProblemError, match="cannot assemble at home.*cone angle"):
        kin.build_model(replace(load_platform(), name="stiff", max_cone_angle=math.radians(15)))
    # values a platform file may not hold (each was accepted before: a negative head flipped the lever)
    for change, match in (({"head_height": -0.7}, r"head_height_m = -0.7 m must be a finite height >= 0 m"),
                          ({"head_height": math.nan}, r"head_height_m = nan m"),
                          ({"max_cone_angle": math.radians(1000)}, r"max_cone_angle_deg = 1000 deg must lie in \(0, 90\]"),
                          ({"leg_max_override": math.inf}, r"leg_max_m = inf m must be a finite length")):
        with pytest.raises(ProblemError, match=match):
            replace(load_platform(), **change)


def test_reachable_tilt_matches_reference(geom, pm):
    # thesis_6upu: pure roll about +-18.5 deg (the 0.2 m stroke binds before the +-20 deg spec); geometry.tilt_range is the stroke-only twin
    lo, hi = geom.tilt_range("roll")
    roll = kin.reachable_tilt(pm, [0.0, math.pi])
    assert roll == pytest.approx([hi, -lo], abs=1e-5)
    assert math.degrees(hi) == pytest.approx(18.5, abs=0.2)
    dirs = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    any_dir = kin.reachable_tilt(pm, dirs)
    assert 16.5 < math.degrees(any_dir.min()) < 18.0 and any_dir.min() <= roll.min()


def test_static_leg_forces(geom, pm):
    # thesis payload 300 kg: ~525 N per leg at home; closed form m g / (6 cos(cone)) = m g L0 / (6 h0)
    f = kin.static_leg_forces(geom)
    assert np.allclose(f, 300 * G * geom.home_length / (6 * 0.76), rtol=1e-10)
    assert f[0] == pytest.approx(525, abs=1)
    # off home: free-flyer statics J^T f = g(q) with the closed-form gravity wrench of a payload at the
    # plate centre, g(q) = (m g R^T e_z, 0) in the LOCAL frame, agree with the closed chain
    t, R = geom.home_translation + [0.02, -0.01, 0.03], rpy_matrix(0.1, -0.05, 0.2)
    f_cc = kin.static_leg_forces(geom, t, R)
    q = kin._configuration(t, R)
    grav = np.concatenate([300 * G * R.T @ [0, 0, 1.0], np.zeros(3)])
    f_ff = np.linalg.solve(kin._leg_jacobian_local(pm, q).T, grav)
    assert np.max(np.abs(f_cc - f_ff)) < 1e-8
    assert np.sum(f_cc * kin.leg_velocities(pm, t, R, [0, 0, 1.0], [0, 0, 0])) == pytest.approx(300 * G, rel=1e-10)


def test_head_specific_force_pure_roll(geom, pm):
    # rigid body, head h above the rotation centre: f_y = g sin(th) - h th'', f_z = g cos(th) - h th'^2
    th, w, a = 0.12, 0.3, 2.0
    R = tilt_rotation(th, "roll")
    f = kin.head_specific_force(pm, geom.home_translation, R, np.zeros(3), [w, 0, 0], np.zeros(3), [a, 0, 0])
    h = geom.head_height
    assert f == pytest.approx([0.0, G * math.sin(th) - h * a, G * math.cos(th) - h * w ** 2], abs=1e-12)
    # translation only: f = R^T (a - g_vec)
    ta = np.array([0.3, -0.2, 0.1])
    f2 = kin.head_specific_force(pm, geom.home_translation, R, [0.1, 0, 0], np.zeros(3), ta, np.zeros(3))
    assert f2 == pytest.approx(R.T @ (ta + [0, 0, G]), abs=1e-12)


def test_workspace_summary(geom):
    s = kin.workspace_summary(geom, n_directions=12)
    assert s["platform"] == "thesis_6upu"
    assert s["home_leg_length_m"] == pytest.approx(0.8132, abs=5e-5)
    assert s["leg_max_m"] - s["leg_min_m"] == pytest.approx(0.2)
    assert s["max_tilt_any_direction_rad"] <= s["max_roll_rad"]
    assert s["static_leg_force_n"] == pytest.approx(525, abs=1)
    assert len(s["reachable_tilt_rad"]) == 12
    # lab report: `tiltmpc platform` did not say what ends the tilt (a longer stroke left it unchanged):
    # the stroke here; with twice the stroke the 45 deg joint cones (acos of the leg's tilt at 23.4 deg)
    assert s["max_roll_limited_by"] == s["max_pitch_limited_by"] == "stroke"
    wide = kin.workspace_summary(replace(geom, stroke=0.4), n_directions=4)
    assert wide["max_roll_limited_by"] == "joint cone"
    pm = kin.build_model(replace(geom, stroke=0.4))
    base, top = kin.cone_angles(pm, geom.home_translation, kin.axis_rotation(0.0, wide["max_roll_rad"]))
    assert max(base.max(), top.max()) == pytest.approx(geom.max_cone_angle, abs=1e-4)


def test_cli_platform_report(tmp_path, capsys):
    import json

    from tiltmpc.cli import main

    toml = tmp_path / "narrow.toml"
    toml.write_text('name = "narrow"\nbase_radius_m = 0.45\ntop_radius_m = 0.35\nhome_height_m = 0.76\n'
                    'stroke_m = 0.10\npayload_kg = 300.0\n')
    assert main(["platform", str(toml), "--out", str(tmp_path), "--directions", "12"]) == 0
    text = capsys.readouterr().out
    assert "home leg length      0.8132 m" in text and "static leg force     524.7 N" in text
    data = json.loads((tmp_path / "platform.json").read_text())
    # half the stroke: roughly half the reachable roll of the thesis platform (18.5 deg)
    assert 8.0 < math.degrees(data["max_roll_rad"]) < 10.0
    assert (tmp_path / "reachable_tilt.png").stat().st_size > 1000
    assert main(["platform", str(tmp_path / "missing.toml"), "--out", str(tmp_path)]) == 2


def test_closed_form_local_jacobian_equals_pinocchio(geom, pm):
    # the FK Newton step uses the closed form; Pinocchio's frame Jacobians are the reference
    ts, _, Rs = random_poses(geom, 8, seed=9)
    for t, R in zip(ts, Rs):
        q = kin._configuration(t, R)
        l = geom.leg_vectors(t, R)
        Jc = kin._leg_jacobian_local_closed(geom.top_anchors, R, l / np.linalg.norm(l, axis=1)[:, None])
        assert np.max(np.abs(Jc - kin._leg_jacobian_local(pm, q))) < 1e-13


def test_bad_pose_inputs(pm, geom):
    with pytest.raises(ProblemError, match="not orthonormal"):
        kin.inverse_kinematics(pm, geom.home_translation, np.ones((3, 3)))
    with pytest.raises(ProblemError, match="shape"):
        kin.inverse_kinematics(pm, geom.home_translation, np.eye(2))
    with pytest.raises(ProblemError, match=r"translations \(N, 3\)"):
        kin.inverse_kinematics_batch(pm, np.zeros((4, 2)), np.tile(np.eye(3), (4, 1, 1)))


def test_legs_along_equals_frame_jacobians_and_closed_form(geom, pm):
    # the execution stage's path (Pinocchio frame placements, the frame-velocity formula written
    # out) against Pinocchio's own frame Jacobians pose by pose, and against the closed forms
    ts, _, Rs = random_poses(geom, 12, seed=11)
    rng = np.random.default_rng(12)
    vs, ws = rng.normal(0, 0.1, (12, 3)), rng.normal(0, 0.3, (12, 3))
    L, Ld = kin.legs_along(pm, ts, Rs, vs, ws)
    for k in range(12):
        Ld_jac = kin.leg_jacobian(pm, ts[k], Rs[k]) @ np.concatenate([vs[k], ws[k]])   # pin.getFrameJacobian
        assert np.max(np.abs(Ld[k] - Ld_jac)) < 1e-12
        assert np.max(np.abs(L[k] - kin.inverse_kinematics(pm, ts[k], Rs[k]))) < 1e-15
    assert np.max(np.abs(L - geom.leg_lengths(ts, Rs))) < 1e-12
    assert np.max(np.abs(Ld - kin.leg_velocities_batch(pm, ts, Rs, vs, ws))) < 1e-12


def test_derived_platform_does_not_share_the_tilt_range_cache():
    """A platform made with dataclasses.replace computes its own tilt range: the thesis platform
    is loaded once and cached, so a shared memo would give a short-stroke copy the long stroke's range."""
    base = load_platform()
    long_range = replace(base, stroke=0.4).tilt_range()
    short = replace(base, stroke=0.12)
    assert short.tilt_range()[1] < long_range[1]
    # the range is the largest tilt whose legs stay inside the (short) stroke
    assert short.leg_lengths_tilt(short.tilt_range()[1]).max() <= short.leg_max + 1e-9


def test_platform_files_that_are_not_one():
    # a problem file given as a platform read as "unknown [platform] key 'axis'"; a name with terminal
    # escapes reached the terminal raw
    from tiltmpc.model.platform_file import platform_from_dict
    root = Path(__file__).resolve().parent.parent
    with pytest.raises(ProblemError, match="is a problem file, not a platform file; its platform is 'thesis_6upu'"):
        load_platform(str(root / "problems" / "thesis" / "exp1_benchmark.toml"))
    with pytest.raises(ProblemError, match="must be printable text"):
        platform_from_dict({"name": "bad\x1b[31m"}, "<t>", base=load_platform())


def test_closed_form_leg_jacobian_equals_pinocchios(geom, pm):
    # the home-condition check of every platform uses the closed form (no Pinocchio at load time)
    rng = np.random.default_rng(5)
    for _ in range(20):
        R = tilt_rotation(np.array([rng.uniform(-0.2, 0.2)]), "roll")[0] @ tilt_rotation(np.array([rng.uniform(-0.2, 0.2)]), "pitch")[0]
        t = geom.home_translation + rng.uniform(-0.03, 0.03, 3)
        np.testing.assert_allclose(geom.leg_jacobian(t, R), kin.leg_jacobian(pm, t, R), atol=1e-12)
    assert geom.home_condition() == pytest.approx(kin.scaled_condition(pm, geom.home_translation, np.eye(3)), rel=1e-12)


def test_a_platform_singular_or_stuck_at_home_is_refused_when_loaded(tmp_path):
    # adversarial report: base and top separations of 60 deg (condition number 4.9e16) were refused
    # by `tiltmpc platform` but fitted by `solve` ("cannot assemble at home" only afterwards); a home at
    # the stroke's end was fitted too (out_of_reach / violates_limits, "try scale <= 5e-15")
    from tiltmpc.model.platform_file import load_platform as load
    (tmp_path / "sing.toml").write_text("base_separation_deg = 60.0\ntop_separation_deg = 60.0\n")
    with pytest.raises(ProblemError, match="near a singular pose at home: scaled leg-Jacobian condition number"):
        load(str(tmp_path / "sing.toml"))
    g = load_platform()
    with pytest.raises(ProblemError, match=r"is 0.00 mm from an end of the leg limits .* could not move from home"):
        replace(g, leg_min_override=g.home_length, leg_max_override=g.home_length + 0.2)
    # stroke_m with one end alone: centred on home the other end is not the one given + the stroke
    (tmp_path / "one.toml").write_text("stroke_m = 0.2\nleg_min_m = 0.8032\n")
    with pytest.raises(ProblemError, match=r"stroke_m = 0.2 m with leg_min_m = 0.8032 m alone is ambiguous: give "
                                           r"leg_max_m too \(leg_max_m = 1.0032 m"):
        load(str(tmp_path / "one.toml"))
    h = replace(g, leg_min_override=g.home_length - 0.07)                # Python: the other end from the stroke
    assert (h.leg_min, h.leg_max) == pytest.approx((g.home_length - 0.07, g.home_length + 0.1))
    assert replace(h, stroke=0.3).leg_max == pytest.approx(g.home_length + 0.15)     # review: not ignored
