"""The tilt free form by a banded primal-dual interior point (numpy and LAPACK; no casadi).

Problem (the one :func:`tiltmpc.methods.casadi_nlp.build_freeform_nlp` gives Ipopt; SI units)::

    min F = sum_k e_k^2 + w sum_k u_k^2 + c_f (theta_(N-1) - theta_f)^2
        e_k = g sin(theta_k) + r alpha_k - a_k            [m/s^2]
    s.t. x_(k+1) = A x_k + B u_k,  x_0 = 0                (x = [theta, omega, alpha], jerk u)
         |omega_k|, |omega_k + alpha_k h/2| <= omega_max,  |alpha_k| <= alpha_max,
         theta_lo <= theta_k <= theta_hi,  |u_k| <= u_max

with the exact triple-integrator step A = [[1, h, h^2/2], [0, 1, h], [0, 0, 1]],
B = [h^3/6, h^2/2, h].  F is the casadi objective times T/h (the same optimum); c_f = W_f g^2 T/h.

Why a solver of its own: ordered in time, [lambda_init, (x_0, u_0), lambda_0, (x_1, u_1),
lambda_1, ...], the Newton (KKT) matrix is banded with half-bandwidth 4 (A is upper
triangular, so a dynamics row reaches back at most to its own step's tilt), and each step is one
LAPACK band LU of 7N - 1 unknowns, O(N), where a general sparse factorisation of the same matrix
costs several times more.

Method: Mehrotra predictor-corrector on the perturbed KKT conditions, one factorisation per
iteration for both solves; a Gauss-Newton Hessian that keeps the -2 e g sin(theta) curvature only
where it is positive (so each Newton model is convex); the fraction-to-boundary rule sets one
step length for the primal variables (x, multipliers, slacks) and one for the bound duals.  It
stops when the equality residual, the Lagrangian's gradient (relative to the objective's) and
the mean complementarity are all below their tolerances, and says ``converged = False``
otherwise (the caller then uses Ipopt).  Iterations from the implied tilt: 5-16 on the bundled
problems, 20-23 on 100-300 s signals (Ipopt on the same transcription: 10-24); each costs about
5 us per sample.
Gondzio's centrality correctors cut the iterations but not the time (benchmarks/RESULTS.md).
A warm start (``solve_ipm(..., warm=)``: the optimum of a coarser grid evaluated on this one)
starts near the optimum with a barrier 100x smaller: 3-11 iterations instead of 5-23 from the
implied tilt (benchmarks/RESULTS.md, "fits notes").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from tiltmpc.model.cue import G
from tiltmpc.methods.targets import final_tilt_target
from tiltmpc.problem import Problem

KL = KU = 4                 # half-bandwidths of the time-ordered KKT matrix
_MARGIN = 1 - 1e-6          # caps shrunk as the Ipopt transcription shrinks them
_MU0 = 1e-2                 # first barrier parameter, relative to the largest gradient entry
_MU0_WARM = 1e-4            # .. from a warm start (a point near the optimum: a smaller barrier)
_PULL = 1e-2                # a warm start is pulled this fraction toward the level rest pose
_TAU_MIN = 0.99             # fraction to the boundary: early iterations ...
_TAU_MAX = 0.9999           # ... and late ones (never onto the boundary)


@dataclass(frozen=True)
class FreeFormSpec:
    """One tilt free form: the reference on a uniform grid and every cap (SI, margins applied)."""

    a: np.ndarray            # reference specific force [m/s^2], one per sample
    h: float                 # sample step [s]
    r: float                 # cue lever: e = g sin(theta) + r alpha - a [m]
    jerk_weight: float       # w [s^6 m^2/s^4]
    final_weight: float      # c_f = W_f g^2 T / h [m^2/s^4 / rad^2]
    theta_final: float       # [rad]
    theta_lo: float          # [rad]
    theta_hi: float          # [rad]
    max_rate: float          # [rad/s]
    max_accel: float         # [rad/s^2]
    max_jerk: float          # [rad/s^3], inf when uncapped


def spec_of(problem: Problem) -> FreeFormSpec:
    """The free form of a single-axis tilt ``problem`` (the stroke as the tilt interval: for a pure
    tilt about the plate centre the six leg constraints hold exactly on ``tilt_range``)."""
    sig, lim, st = problem.signal, problem.limits, problem.settings
    h = sig.dt
    T = max(sig.duration, h)
    lo, hi = problem.platform.tilt_range(problem.axis)
    wf = st.final_tilt_weight
    return FreeFormSpec(
        a=np.asarray(sig.a, float), h=h, r=problem.r, jerk_weight=st.jerk_weight,
        final_weight=wf * G ** 2 * T / h, theta_final=final_tilt_target(problem) if wf > 0 else 0.0,
        theta_lo=max(-lim.max_tilt, lo) * _MARGIN, theta_hi=min(lim.max_tilt, hi) * _MARGIN,
        max_rate=lim.max_rate * _MARGIN, max_accel=lim.max_accel * _MARGIN,
        max_jerk=lim.max_jerk * _MARGIN if lim.max_jerk else np.inf)


@dataclass(frozen=True)
class IpmResult:
    """States on the grid, the jerk of each interval, and how the solve ended."""

    theta: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    jerk: np.ndarray
    converged: bool
    iterations: int
    objective: float         # F at the result
    reason: str              # why it stopped


# ------------------------------------------------------------------------------------------
# structure: indices of the variables, the constraints and the band storage
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Layout:
    N: int
    nx: int                  # 4N - 1 variables: (theta, omega, alpha, u)_k, last block without u
    n: int                   # 7N - 1 KKT unknowns
    pos_x: np.ndarray        # KKT position of each variable
    th: np.ndarray           # variable indices of theta_k, omega_k, alpha_k, u_k
    om: np.ndarray
    al: np.ndarray
    u: np.ndarray
    e_rows: np.ndarray       # equality Jacobian E (3N x nx) as COO: row, column, value
    e_cols: np.ndarray
    e_vals: np.ndarray
    c_pos: np.ndarray        # KKT position of each equality row
    template: np.ndarray     # band storage holding E and E^T (the constant part of the KKT)


_LDAB = 2 * KL + KU + 1      # rows of LAPACK band storage (KL of them for the LU's fill-in)


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """a . b without BLAS: a threaded BLAS dot (numpy's @ and np.dot of long vectors) waits
    milliseconds for its threads on a loaded 2-core machine, 100x the arithmetic."""
    return float(np.einsum("i,i->", a, b))


def _flat(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Flat index of matrix entry (i, j) in LAPACK band storage (_LDAB, n), column-major
    (Fortran order, so that LAPACK gets it without a copy)."""
    return j * _LDAB + (KL + KU + i - j)


def _layout(N: int, h: float) -> _Layout:
    nx, n = 4 * N - 1, 7 * N - 1
    idx = np.arange(nx)
    pos_x = 3 + 7 * (idx // 4) + idx % 4
    k = np.arange(N)
    th, om, al, u = 4 * k, 4 * k + 1, 4 * k + 2, 4 * k[:-1] + 3
    A = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    B = np.array([h ** 3 / 6, h * h / 2, h])
    rows, cols, vals = [np.arange(3)], [np.arange(3)], [np.ones(3)]          # x_0 = 0
    kk = np.arange(N - 1)
    for i in range(3):                      # x_(k+1)[i] - A[i] x_k - B[i] u_k = 0
        r = 3 + 3 * kk + i
        rows.append(r), cols.append(4 * (kk + 1) + i), vals.append(np.ones(N - 1))
        for j in range(3):
            if A[i, j]:
                rows.append(r), cols.append(4 * kk + j), vals.append(np.full(N - 1, -A[i, j]))
        rows.append(r), cols.append(4 * kk + 3), vals.append(np.full(N - 1, -B[i]))
    er, ec, ev = (np.concatenate(v) for v in (rows, cols, vals))
    rr = np.arange(3 * N)          # x_0 = 0 first, then dynamics row (k, i) right after (x_k, u_k)
    c_pos = np.where(rr < 3, rr, 3 + 7 * ((rr - 3) // 3) + 4 + (rr - 3) % 3)
    template = np.zeros(_LDAB * n)
    template[_flat(n, c_pos[er], pos_x[ec])] = ev
    template[_flat(n, pos_x[ec], c_pos[er])] = ev
    return _Layout(N, nx, n, pos_x, th, om, al, u, er, ec, ev, c_pos, template)


# ------------------------------------------------------------------------------------------
# inequalities: bounds on single variables and the mid-interval rate
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Ineq:
    vb: np.ndarray           # bounded variable of each bound row
    lo: np.ndarray           # lower and upper bound of every row (bounds, then mid-interval rates)
    hi: np.ndarray
    nb: int                  # number of bound rows
    half_h: float


def _inequalities(spec: FreeFormSpec, L: _Layout) -> _Ineq:
    N = L.N
    vb = [L.th, L.om, L.al]
    lo = [np.full(N, spec.theta_lo), np.full(N, -spec.max_rate), np.full(N, -spec.max_accel)]
    hi = [np.full(N, spec.theta_hi), np.full(N, spec.max_rate), np.full(N, spec.max_accel)]
    if np.isfinite(spec.max_jerk):
        vb.append(L.u), lo.append(np.full(N - 1, -spec.max_jerk)), hi.append(np.full(N - 1, spec.max_jerk))
    vb = np.concatenate(vb)
    lo.append(np.full(N - 1, -spec.max_rate)), hi.append(np.full(N - 1, spec.max_rate))
    return _Ineq(vb, np.concatenate(lo), np.concatenate(hi), vb.size, spec.h / 2)


def _gx(q: _Ineq, L: _Layout, x: np.ndarray) -> np.ndarray:
    """Every inequality row's value G x."""
    return np.concatenate([x[q.vb], x[L.om[:-1]] + q.half_h * x[L.al[:-1]]])


def _gty(q: _Ineq, L: _Layout, y: np.ndarray) -> np.ndarray:
    """G^T y in variable space (the bounded variables are distinct)."""
    out = np.zeros(L.nx)
    out[q.vb] = y[:q.nb]
    ym = y[q.nb:]
    out[L.om[:-1]] += ym
    out[L.al[:-1]] += q.half_h * ym
    return out


# ------------------------------------------------------------------------------------------
# objective
# ------------------------------------------------------------------------------------------
def _objective(spec: FreeFormSpec, L: _Layout, x: np.ndarray):
    """F, its gradient and the convexified Hessian's (diagonal, theta-alpha) parts."""
    th, al, u = x[L.th], x[L.al], x[L.u]
    s, c = np.sin(th), np.cos(th)
    e = G * s + spec.r * al - spec.a
    dth = th[-1] - spec.theta_final
    F = float(_dot(e, e) + spec.jerk_weight * _dot(u, u) + spec.final_weight * dth * dth)
    grad = np.zeros(L.nx)
    grad[L.th] = 2 * e * G * c
    grad[L.th[-1]] += 2 * spec.final_weight * dth
    grad[L.al] = 2 * e * spec.r
    grad[L.u] = 2 * spec.jerk_weight * u
    diag = np.zeros(L.nx)
    diag[L.th] = 2 * (G * G * c * c - np.minimum(e * G * s, 0.0))   # -e g sin kept where positive
    diag[L.th[-1]] += 2 * spec.final_weight
    diag[L.al] = 2 * spec.r ** 2
    diag[L.u] = 2 * spec.jerk_weight
    return F, grad, diag, 2 * G * c * spec.r


# ------------------------------------------------------------------------------------------
# the interior point
# ------------------------------------------------------------------------------------------
def _start(spec: FreeFormSpec, L: _Layout, theta0: np.ndarray | None) -> np.ndarray:
    """A point strictly inside every inequality (the equalities need not hold yet)."""
    x = np.zeros(L.nx)
    if theta0 is not None:
        th = np.clip(np.asarray(theta0, float), 0.9 * spec.theta_lo, 0.9 * spec.theta_hi)
        x[L.th] = th
        x[L.om] = np.clip(np.gradient(th, spec.h), -0.9 * spec.max_rate, 0.9 * spec.max_rate)
    x[L.th[0]] = x[L.om[0]] = 0.0
    return x


def _kkt(L: _Layout, q: _Ineq, diag: np.ndarray, th_al: np.ndarray, sigma: np.ndarray):
    """Band LU of [[H + G^T Sigma G, E^T], [E, 0]] (None if singular)."""
    # a tiny regularisation relative to the objective's curvature (not the barrier's, which is
    # 1e10 and more near the end and would then bias the steps) keeps the x block regular
    d = diag + 1e-14 * max(1.0, float(np.max(diag)))
    d[q.vb] += sigma[:q.nb]
    sm = sigma[q.nb:]
    d[L.om[:-1]] += sm
    d[L.al[:-1]] += q.half_h ** 2 * sm
    ab = L.template.copy()
    n, px = L.n, L.pos_x
    ab[_flat(n, px, px)] = d
    for i_idx, j_idx, v in ((L.th, L.al, th_al), (L.om[:-1], L.al[:-1], q.half_h * sm)):
        ab[_flat(n, px[i_idx], px[j_idx])] = v
        ab[_flat(n, px[j_idx], px[i_idx])] = v
    lu, piv, info = lapack.dgbtrf(ab.reshape((_LDAB, n), order="F"), KL, KU, overwrite_ab=1)
    return (lu, piv) if info == 0 else None


def _solve(L: _Layout, fac, rx: np.ndarray, rc: np.ndarray):
    """Solve K [dx; dlambda] = [rx; rc] (rc indexed by constraint row)."""
    b = np.zeros(L.n)
    b[L.pos_x] = rx
    b[L.c_pos] = rc
    sol = lapack.dgbtrs(fac[0], KL, KU, b[:, None], fac[1])[0][:, 0]
    return sol[L.pos_x], sol[L.c_pos]


def _eq_residual(L: _Layout, x: np.ndarray) -> np.ndarray:
    return np.bincount(L.e_rows, weights=L.e_vals * x[L.e_cols], minlength=3 * L.N)


def _et(L: _Layout, lam: np.ndarray) -> np.ndarray:
    return np.bincount(L.e_cols, weights=L.e_vals * lam[L.e_rows], minlength=L.nx)


def _max_step(v: np.ndarray, dv: np.ndarray, tau: float) -> float:
    neg = dv < 0
    return float(min(1.0, np.min(-tau * v[neg] / dv[neg]))) if np.any(neg) else 1.0


@dataclass
class _Iterate:
    """Primal x, equality multipliers, slacks to the lower and upper bounds and their duals."""

    x: np.ndarray
    lam: np.ndarray
    sl: np.ndarray
    su: np.ndarray
    zl: np.ndarray
    zu: np.ndarray

    def mu(self) -> float:
        return float((_dot(self.sl, self.zl) + _dot(self.su, self.zu)) / (2 * self.sl.size))

    def moved(self, a: float, d: "_Iterate", a_dual: float | None = None) -> "_Iterate":
        """The iterate moved by ``a`` (the bound duals by ``a_dual``, default ``a``)."""
        ad = a if a_dual is None else a_dual
        return _Iterate(*(v + b * dv for v, dv, b in zip(self.fields(), d.fields(), (a, a, a, a, ad, ad))))

    def fields(self):
        return self.x, self.lam, self.sl, self.su, self.zl, self.zu


def _warm_point(spec: FreeFormSpec, L: _Layout, warm) -> np.ndarray:
    """The primal point of the states ``warm`` = (theta, omega, alpha) on the grid (the jerks their
    differences), pulled ``_PULL`` toward the level rest pose: an optimum on a coarse grid sits on
    its active caps to the solver's tolerance, and the pull moves it strictly inside them (every
    inequality is linear and holds strictly at rest; x_0 = 0 holds at both)."""
    th, om, al = (np.asarray(v, float) for v in warm)
    x = np.zeros(L.nx)
    x[L.th], x[L.om], x[L.al] = th, om, al
    x[L.u] = np.diff(al) / spec.h
    return (1.0 - _PULL) * x


def _first_iterate(spec: FreeFormSpec, L: _Layout, q: _Ineq, theta0, warm=None) -> _Iterate:
    """The first iterate: from ``warm`` (states on the grid) where that point is strictly inside
    every inequality, with the smaller first barrier; else from ``theta0`` (or level)."""
    if warm is not None:
        x = _warm_point(spec, L, warm)
        c = _gx(q, L, x)
        sl, su = c - q.lo, q.hi - c
        if np.all(sl > 0) and np.all(su > 0):
            mu0 = _MU0_WARM * max(1.0, float(np.max(np.abs(_objective(spec, L, x)[1]))))
            return _Iterate(x, np.zeros(3 * L.N), sl, su, mu0 / sl, mu0 / su)
    x = _start(spec, L, theta0)
    c = _gx(q, L, x)
    sl, su = c - q.lo, q.hi - c
    mu0 = _MU0 * max(1.0, float(np.max(np.abs(_objective(spec, L, x)[1]))))
    return _Iterate(x, np.zeros(3 * L.N), sl, su, mu0 / sl, mu0 / su)


def _direction(L, q, fac, it: _Iterate, rd, rp, rcl, rcu) -> _Iterate:
    """Newton direction for the complementarity residuals rcl = sl zl - target (and rcu); the
    bound duals are eliminated: dz = (-rc - z ds) / s."""
    rx = -rd - _gty(q, L, rcl / it.sl - rcu / it.su)
    dx, dlam = _solve(L, fac, rx, -rp)
    dc = _gx(q, L, dx)
    return _Iterate(dx, dlam, dc, -dc, (-rcl - it.zl * dc) / it.sl, (-rcu + it.zu * dc) / it.su)


def _step_length(it: _Iterate, d: _Iterate, tau: float) -> float:
    return min(_max_step(v, dv, tau) for v, dv in zip(it.fields()[2:], d.fields()[2:]))


def _mehrotra(L, q, fac, it: _Iterate, rd, rp, mu_floor: float) -> _Iterate:
    """Predictor (affine) and corrector directions; the corrector's target mu is
    (mu_aff / mu)^3 mu, never below ``mu_floor``."""
    aff = _direction(L, q, fac, it, rd, rp, it.sl * it.zl, it.su * it.zu)
    a = _step_length(it, aff, 1.0)
    mu_aff = it.moved(a, aff).mu()
    mu = it.mu()
    target = max((mu_aff / mu) ** 3 * mu, mu_floor)
    return _direction(L, q, fac, it, rd, rp, it.sl * it.zl + aff.sl * aff.zl - target,
                      it.su * it.zu + aff.su * aff.zu - target)


def solve_ipm(spec: FreeFormSpec, theta0: np.ndarray | None = None, max_iter: int = 100,
              tol: float = 1e-10, warm=None) -> IpmResult:
    """Solve the free form ``spec`` from the start tilt ``theta0`` (or level), or from ``warm`` =
    (theta, omega, alpha) on the grid [rad, rad/s, rad/s^2] (a coarser grid's optimum; used where
    it is strictly inside the caps once pulled toward rest, else ignored).

    Converged when |E x| <= tol, |grad L| <= 1e-9 max(1, |grad F|) and mean(s z) <= tol
    max(1, |grad F|) (max norms).
    """
    L = _layout(spec.a.size, spec.h)
    q = _inequalities(spec, L)
    it = _first_iterate(spec, L, q, theta0, warm)
    for k in range(max_iter + 1):
        F, grad, diag, th_al = _objective(spec, L, it.x)
        rd = grad + _et(L, it.lam) - _gty(q, L, it.zl - it.zu)
        rp = _eq_residual(L, it.x)
        scale = max(1.0, float(np.max(np.abs(grad))))
        mu = it.mu()
        if np.max(np.abs(rp)) <= tol and np.max(np.abs(rd)) <= 1e-9 * scale and mu <= tol * scale:
            # the slacks track G x only through the steps: a start whose slacks did not match
            # its point would converge outside the caps, so the caps are checked on x itself
            if not _inside(q, L, it.x):
                return _result(L, it, F, False, k, "converged outside the caps (slacks inconsistent with x)")
            return _result(L, it, F, True, k, "converged")
        if k == max_iter:
            break
        if not (np.isfinite(F) and np.all(np.isfinite(rd))):
            return _result(L, it, F, False, k, "non-finite iterate")
        fac = _kkt(L, q, diag, th_al, it.zl / it.sl + it.zu / it.su)
        if fac is None:
            return _result(L, it, F, False, k, "singular KKT matrix")
        # the target mu never goes below a tenth of the tolerance: on the degenerate faces (the
        # rate at its cap at the samples and between them) the multipliers are not unique, and a
        # barrier driven to 1e-20 jams the steps there instead of converging grad L
        d = _mehrotra(L, q, fac, it, rd, rp, 0.1 * tol * scale)
        # primal (x, lambda, slacks) and bound-dual step lengths apart, as Ipopt does: one
        # bound dual near zero would otherwise shorten the primal step too
        tau = min(max(_TAU_MIN, 1 - mu / scale), _TAU_MAX)
        it = it.moved(min(_max_step(it.sl, d.sl, tau), _max_step(it.su, d.su, tau)), d,
                      min(_max_step(it.zl, d.zl, tau), _max_step(it.zu, d.zu, tau)))
    return _result(L, it, F, False, max_iter,
                   f"not converged in {max_iter} iterations (|Ex| {np.max(np.abs(rp)):.1e}, "
                   f"|grad L| {np.max(np.abs(rd)) / scale:.1e}, mu {mu / scale:.1e} relative)")


def _inside(q: _Ineq, L: _Layout, x: np.ndarray) -> bool:
    """Every inequality lo <= G x <= hi holds at ``x`` to 1e-9 (relative to the bound)."""
    c = _gx(q, L, x)
    slack = 1e-9 * (1.0 + np.minimum(np.abs(q.lo), np.abs(q.hi)))
    return bool(np.all(c >= q.lo - slack) and np.all(c <= q.hi + slack))


def _result(L: _Layout, it: _Iterate, F: float, converged: bool, k: int, reason: str) -> IpmResult:
    x = it.x
    return IpmResult(x[L.th], x[L.om], x[L.al], x[L.u], converged, k, F, reason)
