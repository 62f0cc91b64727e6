"""The NLP's fast paths against their plain definitions.

References: the tilt and mean acceleration of a piecewise-linear rate are those of
:class:`tiltmpc.model.trapezoid.RateProfile` (closed-form integrals, tested in test_trapezoid.py);
a QP's solution is characterised by its KKT conditions, checked here against DAQP's.
"""
import numpy as np
import pytest

from tiltmpc.methods.casadi_nlp import _dense_qp
from tiltmpc.methods.knot_rates import KnotMap, qp_without_solver
from tiltmpc.methods.trapezoid_fit import Chain, _knots, tilt_and_accel
from tiltmpc.model.cue import G
from tiltmpc.model.trapezoid import RateProfile, tilt_and_mean_accel

DT = 0.01
T = np.arange(0.0, 12.0, DT)


def _random_knots(rng, n):
    idx = np.sort(rng.choice(np.arange(1, T.size - 1), n, replace=False))
    return T[np.concatenate([[0], idx, [T.size - 1]])]


@pytest.mark.parametrize("n", [1, 4, 20, 40])
def test_knot_map_normal_equations_equal_the_dense_jacobian(n):
    rng = np.random.default_rng(n)
    tk = _random_knots(rng, n)
    km = KnotMap(tk, T, DT)
    # dense columns from the definition: the profile with rate 1 at one interior knot
    cols = [RateProfile(tk, np.eye(n + 2)[j + 1]) for j in range(n)]
    B = np.stack([p.tilt(T) for p in cols], axis=1)
    D = np.stack([p.mean_accel(T, DT) for p in cols], axis=1)
    w = rng.uniform(-0.05, 0.05, n)
    np.testing.assert_allclose(km.tilt(w), B @ w, atol=1e-15)
    np.testing.assert_allclose(km.P, np.stack([p.tilt(tk) for p in cols], axis=1), atol=1e-15)
    gc, b = G * np.cos(B @ w), rng.normal(size=T.size)
    J = gc[:, None] * B + 0.7 * D
    H, Jtb = km.normal_equations(gc, 0.7, b)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-12, atol=1e-12 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(Jtb, J.T @ b, rtol=1e-12, atol=1e-12 * np.abs(J.T @ b).max())


def test_batched_tilt_equals_rate_profile_row_by_row_with_jumps():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.0, 12.0, (5, 6)), axis=1)
    t[:, 1] = t[:, 0]                         # a jump at the start, a repeated knot at the end
    t[:, 4] = t[:, 3]
    w = rng.uniform(-0.1, 0.1, (5, 6))
    th, al = tilt_and_mean_accel(t, w, 0.02, T, DT)
    for b in range(5):
        p = RateProfile(t[b], w[b], 0.02)
        assert np.array_equal(th[b], p.tilt(T)) and np.array_equal(al[b], p.mean_accel(T, DT))


def test_batched_chain_knots_and_cue_equal_the_single_profile():
    rng = np.random.default_rng(4)
    M = 3
    Z = np.array([np.concatenate([[1.0], rng.uniform(-0.05, 0.05, M), rng.uniform(0, 1, M + 1), rng.uniform(0, 1, M)])
                  for _ in range(4)])
    Z[0, 1 + M:] = 0.0                        # no extra ramp time, no holds
    tk, wk = _knots(Z, M, 1.5)
    th, al = tilt_and_accel(tk, wk, T, DT)
    for b in range(4):
        p = Chain.from_vector(Z[b], M).profile(1.5)
        np.testing.assert_array_equal(tk[b], p.t)
        np.testing.assert_array_equal(wk[b], p.omega)
        np.testing.assert_allclose(th[b], p.tilt(T), atol=1e-15)
        np.testing.assert_allclose(al[b], p.mean_accel(T, DT), atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_qp_without_solver_is_the_qp_solution_or_declines(seed):
    rng = np.random.default_rng(seed)
    n = 8
    M = rng.normal(size=(20, n))
    H, g = M.T @ M + 0.1 * np.eye(n), rng.normal(size=n) * 5
    A = rng.normal(size=(6, n))
    lba, uba = -np.ones(6), np.ones(6)
    lbx, ubx = -0.5 * np.ones(n), 0.5 * np.ones(n)
    x_ref = _dense_qp(H, g, A, lba, uba, lbx, ubx)
    # from the solution's own active set it must return the solution; from none it may decline
    x = qp_without_solver(H, g, A, lba, uba, lbx, ubx, x_ref)
    assert x is not None
    np.testing.assert_allclose(x, x_ref, atol=1e-6)
    x0 = qp_without_solver(H, g, A, lba, uba, lbx, ubx, np.zeros(n))
    assert x0 is None or np.allclose(x0, x_ref, atol=1e-6)
