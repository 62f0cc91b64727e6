"""The banded interior point that solves the tilt free form.

References: a dense assembly of the same KKT matrix (its band storage must hold every entry),
finite differences of the objective, and Ipopt on the casadi transcription of the same problem
(casadi_nlp.build_freeform_nlp), whose optimum the interior point must reach.
"""
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tiltmpc import load_problem, solve
from tiltmpc.methods import casadi_nlp, freeform_ipm as fi
from tiltmpc.methods.coarse_grid import coarse_problem
from tiltmpc.methods.baseline import implied_tilt
from tiltmpc.model.cue import G
from tiltmpc.problem import Limits, Problem
from tiltmpc.signals.signal import Signal

THESIS = Path(__file__).resolve().parent.parent / "problems" / "thesis"


def _held_out_signal(seed: int = 7, duration: float = 12.0, rate_hz: float = 100.0) -> Signal:
    """A seeded smooth lateral signal (sum of low-frequency sines, up to ~0.3 g), never bundled."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate_hz)
    a = sum(rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * rng.uniform(0.05, 0.6) * t + rng.uniform(0, 6))
            for _ in range(4))
    a *= 0.3 * G / np.max(np.abs(a)) * np.clip(t / 1.5, 0, 1)
    return Signal(t, a, f"held_out_{seed}")


def _dense_kkt(spec, L, q, diag, th_al, sigma):
    nx, nc = L.nx, 3 * L.N
    H = np.diag(diag)
    H[L.th, L.al] = H[L.al, L.th] = th_al
    Gm = np.zeros((q.lo.size, nx))
    Gm[np.arange(q.nb), q.vb] = 1.0
    k = np.arange(L.N - 1)
    Gm[q.nb + k, L.om[:-1]] = 1.0
    Gm[q.nb + k, L.al[:-1]] = spec.h / 2
    E = np.zeros((nc, nx))
    E[L.e_rows, L.e_cols] = L.e_vals
    K = np.block([[H + Gm.T @ np.diag(sigma) @ Gm, E.T], [E, np.zeros((nc, nc))]])
    perm = np.concatenate([L.pos_x, L.c_pos])
    out = np.zeros_like(K)
    out[np.ix_(perm, perm)] = K
    return out, E


def test_band_storage_holds_the_whole_kkt_matrix_and_the_step_solves_it():
    p = load_problem(THESIS / "exp3_drift.toml")
    spec = replace(fi.spec_of(p), a=p.signal.a[::70][:12].copy())
    L = fi._layout(12, spec.h)
    q = fi._inequalities(spec, L)
    rng = np.random.default_rng(0)
    x = rng.normal(size=L.nx) * 0.01
    _, grad, diag, th_al = fi._objective(spec, L, x)
    sigma = rng.uniform(0.1, 10.0, size=q.lo.size)
    K, E = _dense_kkt(spec, L, q, diag, th_al, sigma)
    # the time-ordered matrix is banded: nothing outside the half-bandwidths
    i, j = np.nonzero(K)
    assert np.max(j - i) <= fi.KU and np.max(i - j) <= fi.KL
    fac = fi._kkt(L, q, diag, th_al, sigma)
    rx, rc = rng.normal(size=L.nx), rng.normal(size=3 * L.N)
    dx, dlam = fi._solve(L, fac, rx, rc)
    sol = np.zeros(L.n)
    sol[L.pos_x], sol[L.c_pos] = dx, dlam
    rhs = np.zeros(L.n)
    rhs[L.pos_x], rhs[L.c_pos] = rx, rc
    # the band LU solves the dense matrix (up to its 1e-14 relative regularisation)
    assert np.max(np.abs(K @ sol - rhs)) < 1e-8 * np.max(np.abs(rhs)) * np.max(np.abs(K))
    assert np.allclose(fi._eq_residual(L, x), E @ x, atol=1e-15)


def test_gradient_matches_finite_differences():
    p = load_problem(THESIS / "exp2_roundabout.toml")
    spec = replace(fi.spec_of(p), a=p.signal.a[:20].copy(), final_weight=3.0, theta_final=0.05)
    L = fi._layout(20, spec.h)
    x = np.random.default_rng(1).normal(size=L.nx) * 0.05
    _, grad, _, _ = fi._objective(spec, L, x)
    eps = 1e-7
    fd = np.array([(fi._objective(spec, L, x + eps * e)[0] - fi._objective(spec, L, x - eps * e)[0]) / (2 * eps)
                   for e in np.eye(L.nx)])
    assert np.max(np.abs(fd - grad)) < 1e-6 * max(1.0, np.max(np.abs(grad)))


def _feasible(spec, r) -> None:
    """Every cap strictly (the interior point never reaches a bound) and the dynamics exactly."""
    h = spec.h
    th, om, al, u = r.theta, r.omega, r.alpha, r.jerk
    assert max(abs(th[0]), abs(om[0]), abs(al[0])) < 1e-10            # starts level, at rest
    assert np.all((th > spec.theta_lo) & (th < spec.theta_hi))
    assert np.all(np.abs(om) < spec.max_rate)
    assert np.all(np.abs(om[:-1] + al[:-1] * h / 2) < spec.max_rate)
    assert np.all(np.abs(al) < spec.max_accel)
    assert np.all(np.abs(u) < spec.max_jerk)                           # inf where uncapped
    # the exact triple integrator between samples
    assert np.max(np.abs(th[1:] - (th[:-1] + om[:-1] * h + al[:-1] * h * h / 2 + u * h ** 3 / 6))) < 1e-10
    assert np.max(np.abs(om[1:] - (om[:-1] + al[:-1] * h + u * h * h / 2))) < 1e-10
    assert np.max(np.abs(al[1:] - (al[:-1] + u * h))) < 1e-10


def _strict_ipopt(p):
    """Ipopt on the casadi transcription with its bounds honoured exactly (no 1e-8 relaxation)
    and a tight tolerance: the reference optimum."""
    orig = casadi_nlp.ca.nlpsol

    def nlpsol(name, solver, nlp, opts):
        return orig(name, solver, nlp, {**opts, "ipopt.bound_relax_factor": 0.0, "ipopt.tol": 1e-12})

    casadi_nlp.ca.nlpsol = nlpsol
    try:
        return casadi_nlp._solve_freeform_ipopt(p, np.clip(implied_tilt(p), -0.3, 0.3), "ipopt")
    finally:
        casadi_nlp.ca.nlpsol = orig


def _objective_of(spec, th, al, u) -> float:
    e = G * np.sin(th) + spec.r * al - spec.a
    return float(e @ e + spec.jerk_weight * (u @ u) + spec.final_weight * (th[-1] - spec.theta_final) ** 2)


CASES = {
    "exp2_roundabout": lambda: load_problem(THESIS / "exp2_roundabout.toml"),
    "exp3_drift": lambda: load_problem(THESIS / "exp3_drift.toml"),
    # held out: a seeded signal at 6 deg/s with a final-tilt term and a jerk cap, and one at 3 deg/s
    "held_out_6dps_jerk_cap": lambda: Problem("h6", _held_out_signal(7),
                                              Limits(max_rate=math.radians(6), max_jerk=2.0)),
    "held_out_3dps": lambda: Problem("h3", _held_out_signal(11, 20.0, 50.0), Limits(max_rate=math.radians(3))),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_reaches_the_ipopt_optimum_of_the_same_transcription(name):
    p = CASES[name]()
    spec = fi.spec_of(p)
    r = fi.solve_ipm(spec, implied_tilt(p))
    assert r.converged, r.reason
    _feasible(spec, r)
    ip = _strict_ipopt(p)
    assert ip.status == "optimal"
    f_ip = _objective_of(spec, ip.theta, ip.alpha, ip.jerk)
    # both are feasible (checked above for the interior point): never more than 1e-8 above the
    # reference, and below it by no more than Ipopt's own stopping tolerance leaves (exp2: 1.8e-8)
    assert f_ip * (1 - 1e-6) <= r.objective <= f_ip * (1 + 1e-8)
    assert np.max(np.abs(r.theta - ip.theta)) < 1e-3 * max(spec.theta_hi, -spec.theta_lo)


def test_degenerate_signals_converge_to_what_they_must():
    # a signal of zeros: the level pose at rest is the optimum (F = 0)
    z = Problem("zeros", Signal(np.arange(0, 3, 0.01), np.zeros(300), "zeros"), Limits())
    r = fi.solve_ipm(fi.spec_of(z))
    assert r.converged and r.objective < 1e-20 and np.max(np.abs(r.theta)) < 1e-10
    # three samples (the shortest signal): converged and feasible
    t3 = Problem("three", Signal(np.array([0.0, 0.01, 0.02]), np.array([0.0, 0.5, 1.0]), "three"), Limits())
    r3 = fi.solve_ipm(fi.spec_of(t3))
    assert r3.converged
    _feasible(fi.spec_of(t3), r3)


def test_the_free_form_says_which_solver_ran_and_never_optimal_when_it_gave_up():
    p = load_problem(THESIS / "exp2_roundabout.toml")
    res = solve(p, "freeform", execute=False)
    assert res.status == "optimal" and res.details.solver == "banded-ipm"
    # two iterations are not enough for either solver: the fallback runs, says why, and the
    # result is not called optimal
    p2 = replace(p, settings=replace(p.settings, max_iter=2))
    res2 = solve(p2, "freeform", execute=False)
    assert res2.details.solver.startswith("ipopt (banded interior point: not converged in 2 iterations")
    assert res2.status != "optimal"


@pytest.mark.parametrize("duration", [60.0, 60.03])     # 60.03 s: the coarse grid is not a sub-grid
def test_a_warm_start_from_the_coarse_grid_reaches_the_same_optimum_in_fewer_iterations(duration):
    # a held-out signal at 100 Hz: the coarse (20 Hz) optimum evaluated on the fine grid starts
    # the fine solve; the result is the cold start's optimum (both converged to 1e-10) and feasible
    p = Problem("h60", _held_out_signal(5, duration, 100.0), Limits(max_rate=math.radians(6)))
    spec = fi.spec_of(p)
    cold = fi.solve_ipm(spec, implied_tilt(p))
    warm_states = casadi_nlp._coarse_start(p)
    assert warm_states is not None
    warm = fi.solve_ipm(spec, implied_tilt(p), warm=warm_states)
    assert cold.converged and warm.converged
    _feasible(spec, warm)
    assert warm.objective == pytest.approx(cold.objective, rel=1e-9)
    assert np.max(np.abs(warm.theta - cold.theta)) < 1e-6
    assert warm.iterations < cold.iterations
    # the free form method uses it on this grid (5 fine samples per coarse one) and says the same
    res = solve(p, "freeform", execute=False)
    assert res.status == "optimal" and res.details.solver == "banded-ipm" and res.iterations == warm.iterations


def test_a_warm_start_outside_the_caps_is_ignored():
    # states over the rate cap even after the pull toward rest: the cold start runs, bit for bit
    p = Problem("h12", _held_out_signal(7), Limits(max_rate=math.radians(6)))
    spec = fi.spec_of(p)
    n = p.signal.t.size
    over = (np.zeros(n), np.full(n, 2 * spec.max_rate), np.zeros(n))
    cold = fi.solve_ipm(spec, implied_tilt(p))
    ignored = fi.solve_ipm(spec, implied_tilt(p), warm=over)
    assert ignored.iterations == cold.iterations and np.array_equal(ignored.theta, cold.theta)
    # a 50 Hz signal has too few samples per 20 Hz cell for the coarse start to pay: none is made
    assert casadi_nlp._coarse_start(Problem("h50", _held_out_signal(11, 20.0, 50.0), Limits())) is None


def test_a_warm_start_that_fails_falls_back_to_the_cold_one(monkeypatch):
    p = Problem("h30", _held_out_signal(3, 30.0, 100.0), Limits(max_rate=math.radians(6)))
    cold = fi.solve_ipm(fi.spec_of(p), implied_tilt(p))
    real = casadi_nlp.solve_ipm
    calls = []

    def failing_when_warm(spec, theta0=None, max_iter=100, tol=1e-10, warm=None):
        calls.append(warm is not None)
        r = real(spec, theta0, max_iter=max_iter, tol=tol, warm=warm)
        return replace(r, converged=False, reason="made to fail") if warm is not None and spec.a.size == p.signal.t.size else r

    monkeypatch.setattr(casadi_nlp, "solve_ipm", failing_when_warm)
    res = solve(p, "freeform", execute=False)
    assert calls.count(True) == 1                   # the fine solve from the warm start, then the cold one
    assert res.status == "optimal" and res.details.solver == "banded-ipm" and res.iterations == cold.iterations


def test_short_signals_at_high_rates_solve_without_a_coarse_start():
    # fewer samples than a 20 Hz grid of 3 needs: no coarse start (it would be no problem at all)
    for hz, n, coarse in ((100.0, 3, False), (100.0, 6, False), (1000.0, 30, False), (1000.0, 51, False),
                          (80.0, 5, False), (80.0, 6, True)):   # 80 Hz: 4 samples a cell; 6 give 3 coarse ones
        t = np.arange(n) / hz
        p = Problem("short", Signal(t, np.full(n, 0.5)), Limits())
        assert (casadi_nlp._coarse_start(p) is not None) == coarse, (hz, n)
        assert solve(p, "freeform", execute=False).status == "optimal"
        # the NLP's bound on such a signal is the free form on the signal's own grid (its 20 Hz
        # grid would have fewer than the 3 samples a signal needs)
        r = solve(p, "nlp", execute=False)
        assert r.status in ("optimal", "suboptimal") and (coarse or r.details.free_form_rate_hz == hz)


def test_slacks_inconsistent_with_the_point_are_not_called_converged(monkeypatch):
    # the failure a warm start must not have: slacks widened at a point on its caps (not moved
    # with it) converge outside the caps; the convergence test checks the caps on x itself
    p = Problem("h12", _held_out_signal(7), Limits(max_rate=math.radians(6)))
    spec = fi.spec_of(p)
    first = fi._first_iterate

    def widened(spec_, L, q, theta0, warm=None):
        it = first(spec_, L, q, theta0, warm)
        return fi._Iterate(it.x, it.lam, it.sl + 0.05, it.su + 0.05, it.zl, it.zu)

    monkeypatch.setattr(fi, "_first_iterate", widened)
    r = fi.solve_ipm(spec, implied_tilt(p))
    assert not r.converged and "outside the caps" in r.reason


@pytest.mark.parametrize("hz", [50.0, 80.0, 100.0, 40.0])
def test_the_coarse_reference_is_the_cell_mean_centred_on_its_sample(hz):
    # a ramp's mean over a cell centred on t is its value at t (exact for a linear function, any
    # cell width): 50 Hz and 80 Hz cells are an even number of samples wide (2, 4), where a plain
    # k-sample box centres half a sample late (the 50 Hz bound of s_curve was 1.16x the full free
    # form's with it, 1.001x centred)
    t = np.arange(0.0, 6.0 + 1e-9, 1.0 / hz)
    p = Problem("ramp", Signal(t, 0.3 * t), Limits())
    pc = coarse_problem(p)
    assert pc.signal.t.size < t.size                        # a coarser grid was made
    inner = (pc.signal.t > 0.2) & (pc.signal.t < t[-1] - 0.2)   # away from the padded ends
    np.testing.assert_allclose(pc.signal.a[inner], 0.3 * pc.signal.t[inner], rtol=0, atol=1e-12)
