"""The two-axis pose and its rigid-body cue (tiltmpc.model.pose)."""
import math

import numpy as np
import pytest

from tiltmpc.model.geometry import tilt_rotation
from tiltmpc.model.platform_file import load_platform
from tiltmpc.model.pose import PoseTrajectory, pose_rotation, rigid_body_cue, world_angular_velocity
from tiltmpc.units import G

kin = pytest.importorskip("tiltmpc.platform.kinematics")


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def test_rotation_is_ry_pitch_rx_roll():
    R = pose_rotation(0.2, -0.15)
    assert R == pytest.approx(_ry(-0.15) @ _rx(0.2), abs=1e-15)
    # ISO 8855 signs (REFERENCE: positive roll raises the left side, positive pitch lowers the nose)
    assert (pose_rotation(0.1, 0.0) @ [0, 1, 0])[2] > 0
    assert (pose_rotation(0.0, 0.1) @ [1, 0, 0])[2] < 0
    # the one-axis roll tilt is the same rotation; the one-axis pitch tilt (about -y) is pitch = -theta
    assert pose_rotation(0.3, 0.0) == pytest.approx(tilt_rotation(0.3, "roll"), abs=1e-15)
    assert pose_rotation(0.0, -0.3) == pytest.approx(tilt_rotation(0.3, "pitch"), abs=1e-15)


def test_rigid_body_cue_equals_pinocchio():
    """f = R^T (p_head'' + g e_z) in closed form = Pinocchio's head frame (classical acceleration
    minus gravity, in the frame) to 1e-9, on random poses with every coordinate moving."""
    geom = load_platform()
    pm = kin.build_model(geom)
    h = geom.head_height
    rng = np.random.default_rng(7)
    for _ in range(50):
        r, p = rng.uniform(-0.3, 0.3, 2)
        rd, pd, rdd, pdd = rng.uniform(-2, 2, 4)
        xd, yd, xdd, ydd = rng.uniform(-1, 1, 4)
        R = pose_rotation(r, p)
        w = world_angular_velocity(np.array([r]), np.array([rd]), np.array([p]), np.array([pd]))[0]
        # d/dt (pitch' e_y + Ry(pitch) roll' e_x)
        ex_w = _ry(p) @ [1, 0, 0]
        dw = pdd * np.array([0, 1, 0]) + rdd * ex_w + rd * np.cross(pd * np.array([0, 1, 0]), ex_w)
        t = geom.home_translation + [0.02, -0.03, 0.0]
        f_pin = kin.head_specific_force(pm, t, R, [xd, yd, 0.0], w, [xdd, ydd, 0.0], dw)
        f = rigid_body_cue(r, rd, rdd, p, pd, pdd, xdd, ydd, h)
        assert np.array(f) == pytest.approx(f_pin, abs=1e-9)


def test_one_axis_without_translation_is_g_sin_minus_h_accel():
    th = np.linspace(-0.3, 0.3, 7)
    om, al = np.cos(th), 3 * th
    z = np.zeros_like(th)
    h = 0.7
    fx, fy, _ = rigid_body_cue(th, om, al, z, z, z, z, z, h)
    assert fy == pytest.approx(G * np.sin(th) - h * al, abs=1e-12)
    assert fx == pytest.approx(0.0, abs=1e-15)
    # pitch: the longitudinal cue of the one-axis pitch tilt theta = -pitch is g sin(theta) - h theta''
    fx, _, _ = rigid_body_cue(z, z, z, -th, -om, -al, z, z, h)
    assert fx == pytest.approx(G * np.sin(th) - h * al, abs=1e-12)
    # sway adds y'' cos(roll) (REFERENCE)
    _, fy2, _ = rigid_body_cue(th, om, al, z, z, z, z, 0.3 + z, h)
    assert fy2 - fy == pytest.approx(0.3 * np.cos(th), abs=1e-12)


def test_pose_trajectory_reads_as_lateral_tilt_and_has_exact_legs():
    geom = load_platform()
    n = 5
    t = np.arange(n) * 0.01
    z = np.zeros(n)
    roll = np.full(n, 0.1)
    pt = PoseTrajectory(t, roll, z, z + 1.0, z + 0.05, z, z, z + 0.01, z, z, z - 0.02, z, z + 0.2, head_height=0.7)
    assert pt.theta is pt.roll and pt.r == -0.7 and pt.dt == pytest.approx(0.01)
    assert pt.a_cue == pytest.approx(rigid_body_cue(roll, z, z + 1.0, z + 0.05, z, z, z, z + 0.2, 0.7)[1])
    L = pt.leg_lengths(geom)
    T = geom.home_translation + np.array([0.01, -0.02, 0.0])
    assert L[0] == pytest.approx(geom.leg_lengths(T, _ry(0.05) @ _rx(0.1)), abs=1e-14)
