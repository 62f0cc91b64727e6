"""The NLP's fast paths against their plain definitions.

References: the tilt and mean acceleration of a piecewise-linear rate are those of
:class:`tiltmpc.model.trapezoid.RateProfile` (closed-form integrals, tested in test_trapezoid.py);
a QP's solution is characterised by its KKT conditions, checked here against DAQP's.
"""
import numpy as np
import pytest

from tiltmpc.methods.casadi_nlp import _dense_qp
from tiltmpc.methods.knot_rates import KnotMap, qp_without_solver
from tiltmpc.methods.trapezoid_fit import Chain, KnotPlacer, _knots, tilt_and_accel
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


def _random_qp(seed, n, m, box):
    """A strictly convex QP with m general rows in [-1, 1] and the box |x| <= box."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(2 * n + 4, n))
    H, g = M.T @ M + 0.1 * np.eye(n), rng.normal(size=n) * 5
    return H, g, rng.normal(size=(m, n)), -np.ones(m), np.ones(m), -box * np.ones(n), box * np.ones(n)


@pytest.mark.parametrize("seed", range(6))
def test_qp_without_solver_is_the_qp_solution_or_declines(seed):
    H, g, A, lba, uba, lbx, ubx = _random_qp(seed, 8, 6, 0.5)
    n = H.shape[0]
    x_ref = _dense_qp(H, g, A, lba, uba, lbx, ubx)
    # from the solution's own active set it must return the solution; from none it may decline
    x = qp_without_solver(H, g, A, lba, uba, lbx, ubx, x_ref)
    assert x is not None
    np.testing.assert_allclose(x, x_ref, atol=1e-6)
    x0 = qp_without_solver(H, g, A, lba, uba, lbx, ubx, np.zeros(n))
    assert x0 is None or np.allclose(x0, x_ref, atol=1e-6)


@pytest.mark.parametrize("seed", range(8))
def test_qp_without_solver_without_a_hint_is_the_qp_solution_or_declines(seed):
    # the first Gauss-Newton step has no hint: the caps the unconstrained step violates are the
    # guess and are corrected; whatever it returns must be DAQP's solution (the KKT point is unique)
    H, g, A, lba, uba, lbx, ubx = _random_qp(100 + seed, 12, 8, 0.3)
    x_ref = _dense_qp(H, g, A, lba, uba, lbx, ubx)
    x = qp_without_solver(H, g, A, lba, uba, lbx, ubx)
    assert x is None or np.allclose(x, x_ref, atol=1e-6)


def test_qp_without_solver_solves_a_box_qp_from_the_violated_caps():
    # H diagonal: the caps the unconstrained minimiser violates are exactly the active ones,
    # so the first guess is right and no QP solver is needed (solution: the clipped minimiser)
    rng = np.random.default_rng(7)
    n = 10
    d = rng.uniform(1.0, 3.0, n)
    g = rng.normal(size=n) * 4
    x = qp_without_solver(np.diag(d), g, np.zeros((0, n)), np.zeros(0), np.zeros(0), -np.ones(n), np.ones(n))
    assert x is not None
    np.testing.assert_allclose(x, np.clip(-g / d, -1.0, 1.0), atol=1e-12)
    assert np.any(np.abs(-g / d) > 1.0)          # some cap binds


def test_qp_without_solver_handles_coincident_caps():
    # the same cap written twice (as a knot's tilt and a midpoint can coincide): the KKT matrix with
    # both active is singular; x is still unique and must be found, from the hint and without one
    rng = np.random.default_rng(3)
    n = 6
    M = rng.normal(size=(20, n))
    H, g = M.T @ M + 0.1 * np.eye(n), rng.normal(size=n) * 5
    row = rng.normal(size=(1, n))
    A = np.vstack([row, row, rng.normal(size=(3, n))])
    lba, uba = -0.2 * np.ones(5), 0.2 * np.ones(5)
    lbx, ubx = -10 * np.ones(n), 10 * np.ones(n)
    x_ref = _dense_qp(H, g, A, lba, uba, lbx, ubx)
    assert np.isclose(abs(float((row @ x_ref)[0])), 0.2, atol=1e-6)      # the doubled cap binds
    x = qp_without_solver(H, g, A, lba, uba, lbx, ubx, x_ref)
    assert x is not None
    np.testing.assert_allclose(x, x_ref, atol=1e-6)
    x0 = qp_without_solver(H, g, A, lba, uba, lbx, ubx)
    assert x0 is None or np.allclose(x0, x_ref, atol=1e-6)


def _greedy_vertices(t, w, count):
    # the definition: each vertex added where the current piecewise-linear approximation deviates most
    w = np.asarray(w, float).copy()
    w[0] = w[-1] = 0.0
    idx = [0, t.size - 1]
    for _ in range(count):
        k = int(np.argmax(np.abs(w - np.interp(t, t[idx], w[idx]))))
        if k in idx:
            break
        idx = sorted(idx + [k])
    return t[idx]


def test_knot_placer_gives_every_count_the_greedy_knots_in_any_order():
    rng = np.random.default_rng(5)
    w = np.cumsum(rng.normal(size=T.size)) * 1e-3
    placer = KnotPlacer(T, w)
    for count in (7, 2, 40, 0, 13, 40, 3):        # out of order, repeated: one shared greedy run
        np.testing.assert_array_equal(placer.knot_times(count), _greedy_vertices(T, w, count))
    flat = KnotPlacer(T, np.zeros(T.size))          # nothing to place: the ends alone, for any count
    np.testing.assert_array_equal(flat.knot_times(5), T[[0, -1]])


def test_qp_without_solver_keeps_a_finite_side_of_a_one_sided_row():
    # "no bound" written as an infinite side must not switch off the other side's check
    # (review finding: the unconstrained minimiser x0 = 5 was returned against x0 <= 1)
    H, g = np.eye(2), np.array([-5.0, 0.0])
    x_ref = np.array([1.0, 0.0])                                 # closed form: x0 clipped at 1
    x = qp_without_solver(H, g, np.array([[1.0, 0.0]]), np.array([-np.inf]), np.array([1.0]),
                          np.full(2, -10.0), np.full(2, 10.0))
    assert x is None or np.allclose(x, x_ref, atol=1e-9)
    x = qp_without_solver(H, g, np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                          np.array([-np.inf, -1.0]), np.array([1.0, 1.0]), np.array([1.0, 0.0]))
    assert x is not None and np.allclose(x, x_ref, atol=1e-9)


@pytest.mark.parametrize("s", [1.0, 1e-9, 1e-12])
def test_qp_without_solver_decides_a_scaled_qp_alike(s):
    # H, g scaled by s have the same solution (1, 0.5): x0 <= 2 is inactive, x1 <= 0.5 active;
    # from a hint holding both, the wrong-signed multiplier of x0 <= 2 must not be accepted at any scale
    H, g = s * np.eye(2), s * np.array([-1.0, -1.0])
    x = qp_without_solver(H, g, np.array([[1.0, 0.0]]), np.array([-5.0]), np.array([2.0]),
                          np.full(2, -10.0), np.array([10.0, 0.5]), np.array([2.0, 0.5]))
    assert x is None or np.allclose(x, [1.0, 0.5], atol=1e-9)
