"""Tests of tiltmpc.mpc: the QP against LQR, the exact resampling, caps, preview modes."""
import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from tiltmpc.cue import G
from tiltmpc.errors import ProblemError
from tiltmpc.fit import solve
from tiltmpc.geometry import PlatformGeometry
from tiltmpc.mpc import (MpcConfig, MpcController, build_mpc, config_from_problem, discrete_model,
                         jerk_to_trajectory, leg_lengths_and_slopes, parse_preview, preview_window)
from tiltmpc.problem import Limits, Problem, Settings
from tiltmpc.signals import roundabout, trapezoid_cue
from tiltmpc.trapezoid import Segment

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
    ctrl = MpcController(cfg, Limits(), PlatformGeometry(), "roll", R_HEAD)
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
    ctrl = MpcController(cfg, Limits(), PlatformGeometry(), "roll", R_HEAD)
    x0 = np.array([0.03, -0.02, 0.1])
    cmd = ctrl.step(x0, [0.0])
    assert cmd.jerk == pytest.approx(float(-(K @ x0)[0]), rel=1e-4)
