"""Rates at fixed knot times: Gauss-Newton on a small QP, its normal equations in O(N + n^2 K).

A continuous piecewise-linear rate through knots ``tk`` (at rest at both ends) is linear in its
n interior knot rates w.  On the N samples, with l(i) the piece holding sample i,

    theta(t_i) = Theta_(l(i)) + (B_loc w)_i,     Theta = P w (the tilt at the knots),
    alpha(t_i) = (D w)_i                          (mean acceleration over the sample's cell),

where B_loc (the tilt gained since the piece began) and D have at most two and four nonzeros a
row.  The tilt columns are cumulative (a knot's rate tilts every later sample), so the
Gauss-Newton Jacobian of the cue g sin(theta) + r alpha, J = diag(g cos theta) (B_loc + E P) + r D
with E the sample-to-piece indicator, is dense, but its normal matrix is not expensive:

    J'J = L'L + Q'P + P'Q + P' diag(q) P,   L = diag(g cos theta) B_loc + r D,
    Q = E' diag(g cos theta) L,             q = E' (g cos theta)^2,

costs O(N) for the sparse parts plus O(n^2 K) for the small dense ones, instead of O(N n^2).
Each step's QP is solved without a QP solver where the KKT conditions can be checked directly.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from tiltmpc.model.cue import G
from tiltmpc.model.trapezoid import RateProfile
from tiltmpc.problem import Problem


_DENSE_BELOW = 16    # knot counts up to this build the local Jacobian dense
_SHRINK = 1 - 1e-6   # caps shrunk so a solver's tolerance cannot leak past them
_ACTIVE_SET_ROUNDS = 8   # active-set corrections tried before a QP solver is called ..
_ACTIVE_SET_FAR = 8      # .. or fewer, where a correction after the first still leaves more caps violated


def _tilt_bounds(problem: Problem) -> tuple[float, float]:
    """The tilt interval [rad]: the tilt cap and the stroke's tilt range (a pure tilt about the plate centre)."""
    lo, hi = problem.platform.tilt_range(problem.axis)
    cap = problem.limits.max_tilt
    return max(-cap, lo) * _SHRINK, min(cap, hi) * _SHRINK


class KnotMap:
    """The linear map from interior knot rates to tilt and mean acceleration on the samples."""

    def __init__(self, tk: np.ndarray, t: np.ndarray, dt: float):
        K, n = tk.size, tk.size - 2
        self.n, self.K = n, K
        d = np.diff(tk)
        L, j = np.arange(K)[:, None], np.arange(n)[None, :]
        # hat j (knot j + 1) adds d_j / 2 to the tilt from knot j + 1 on and d_(j+1) / 2 from knot j + 2 on
        self.P = np.where(L >= j + 1, d[j] / 2, 0.0) + np.where(L >= j + 2, d[j + 1] / 2, 0.0)
        self.piece = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, K - 1)
        # tilt since the piece began: w_l (u - u^2 / 2d) + w_(l+1) u^2 / 2d (samples after the last knot: none)
        rows, cols, vals = self._local(tk, d, t, lambda u, dl: (u - u ** 2 / (2 * dl), u ** 2 / (2 * dl)))
        self.B_loc = (rows, cols, vals)
        # rate at x: w_l (1 - s) + w_(l+1) s, s = (x - t_l) / d_l; alpha = (rate(t + dt/2) - rate(t - dt/2)) / dt
        ra, ca, va = self._local(tk, d, t + dt / 2, lambda u, dl: (1 - u / dl, u / dl))
        rb, cb, vb = self._local(tk, d, t - dt / 2, lambda u, dl: (1 - u / dl, u / dl))
        self.D = (np.concatenate([ra, rb]), np.concatenate([ca, cb]), np.concatenate([va, -vb]) / dt)
        self.N = t.size

    def _local(self, tk, d, x, weights):
        """(rows, hat columns, values) of a quantity of the piece holding each x, as weights of
        the piece's two end knots (interior knots only: the ends are at rest)."""
        K = tk.size
        l = np.searchsorted(tk, x, side="right") - 1
        inside = (l >= 0) & (l <= K - 2) & (x < tk[-1])
        l, xi = l[inside], x[inside]
        rows = np.flatnonzero(inside)
        dl = d[l]
        wl, wr = weights(xi - tk[l], dl)
        left_ok, right_ok = l >= 1, l + 1 <= K - 2
        return (np.concatenate([rows[left_ok], rows[right_ok]]),
                np.concatenate([l[left_ok] - 1, l[right_ok]]),
                np.concatenate([wl[left_ok], wr[right_ok]]))

    def tilt(self, w: np.ndarray) -> np.ndarray:
        rows, cols, vals = self.B_loc
        return (self.P @ w)[self.piece] + np.bincount(rows, vals * w[cols], minlength=self.N)

    def normal_equations(self, gc: np.ndarray, r: float, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J'J, J'b) of J = diag(gc) (B_loc + E P) + r D (see the module docstring)."""
        (rb, cb, vb), (rd, cd, vd) = self.B_loc, self.D
        rows, cols = np.concatenate([rb, rd]), np.concatenate([cb, cd])
        vals = np.concatenate([gc[rb] * vb, r * vd])
        n, K = self.n, self.K
        Q = np.bincount(self.piece[rows] * n + cols, gc[rows] * vals, minlength=K * n).reshape(K, n)
        if n <= _DENSE_BELOW:      # a dense L costs less than building a sparse one
            Lm = np.bincount(rows * n + cols, vals, minlength=self.N * n).reshape(self.N, n)
            LtL = Lm.T @ Lm
        else:
            Lm = sp.csr_matrix((vals, (rows, cols)), shape=(self.N, n))
            LtL = (Lm.T @ Lm).toarray()
        q = np.bincount(self.piece, gc * gc, minlength=K)
        PtQ = self.P.T @ Q
        H = LtL + PtQ + PtQ.T + self.P.T @ (q[:, None] * self.P)
        Jtb = Lm.T @ b + self.P.T @ np.bincount(self.piece, gc * b, minlength=self.K)
        return H, Jtb


def rates_at_knots(problem: Problem, tk: np.ndarray, w0: np.ndarray, qp, theta_final: float | None = None,
                   iterations: int = 4) -> RateProfile:
    """Best knot rates for fixed knot times ``tk`` (ends at rest): Gauss-Newton, each step a QP.

    With theta = B w and alpha = D w (exact for a piecewise-linear rate), the cue is linearised in
    sin(theta) about the current rates and

        min |J w - b|^2 / N  [+ w_f g^2 (theta(T) - theta*)^2]
        s.t. |w_j| <= omega_max,  |w_j - w_(j-1)| <= a_max (t_j - t_(j-1)),
             theta at the knots and at the tilt's Bernstein midpoints within the tilt interval

    is solved by :func:`qp_without_solver` where it can be (no cap binds, or the last step's caps
    bind again), else by ``qp(H, g, A, lba, uba, lbx, ubx)`` (a convex QP solver supplied by the
    caller, returning None on failure: the previous rates are kept, and the caller checks the limits).
    """
    sig, lim = problem.signal, problem.limits
    km = KnotMap(np.asarray(tk, float), sig.t, sig.dt)
    n, Kn = km.n, km.P
    dtk = np.diff(tk)
    S = np.zeros((tk.size - 1, n))                  # w_j - w_(j-1) over each piece
    S[np.arange(n), np.arange(n)] += 1.0
    S[np.arange(1, n + 1), np.arange(n)] -= 1.0
    E = np.zeros((tk.size, n)); E[1:-1] = np.eye(n)  # rate at each knot
    mid = Kn[:-1] + E[:-1] * dtk[:, None] / 2
    lo, hi = _tilt_bounds(problem)
    amax, wmax = lim.max_accel * _SHRINK, lim.max_rate * _SHRINK
    A = np.vstack([S, Kn[1:], mid])
    lba = np.concatenate([-amax * dtk, np.full(Kn.shape[0] - 1 + mid.shape[0], lo)])
    uba = np.concatenate([amax * dtk, np.full(Kn.shape[0] - 1 + mid.shape[0], hi)])
    w = np.clip(np.asarray(w0, float), -wmax, wmax)
    wf = problem.settings.final_tilt_weight if theta_final is not None else 0.0
    N = sig.t.size
    for it in range(iterations):
        th = km.tilt(w)
        c, s_ = np.cos(th), np.sin(th)
        JtJ, Jtb = km.normal_equations(G * c, problem.r, sig.a - G * s_ + G * c * th)
        H, g = 2 * JtJ / N, -2 * Jtb / N
        if wf > 0:
            H += 2 * wf * G ** 2 * np.outer(Kn[-1], Kn[-1])
            g -= 2 * wf * G ** 2 * Kn[-1] * theta_final
        lbx, ubx = np.full(n, -wmax), np.full(n, wmax)
        # the last step's active caps are the likely ones of this step (at the first, w0 is no QP's
        # solution: the caps the unconstrained step violates are the guess)
        w_new = qp_without_solver(H, g, A, lba, uba, lbx, ubx, w if it > 0 else None)
        if w_new is None:
            w_new = qp(H, g, A, lba, uba, lbx, ubx)
        if w_new is None:                      # keep the last step's rates (checked by the caller)
            break
        step = float(np.max(np.abs(w_new - w))) if n else 0.0
        w = w_new
        if step < 1e-9 * wmax:
            break
    return RateProfile(tk, np.concatenate([[0.0], w, [0.0]]))


def qp_without_solver(H, g, A, lba, uba, lbx, ubx, hint: np.ndarray | None = None,
                      rounds: int = _ACTIVE_SET_ROUNDS) -> np.ndarray | None:
    """The solution of min 1/2 x'Hx + g'x s.t. lba <= Ax <= uba, lbx <= x <= ubx (H positive
    definite) where it needs no QP solver, else None (then a QP solver is needed).

    The unconstrained minimiser where it meets every constraint (most Gauss-Newton steps have no
    active cap); else a guessed active set - the caps active at ``hint`` (consecutive steps share
    them), or without a hint those the unconstrained minimiser violates - is held as equalities
    and corrected for at most ``rounds`` rounds (primal-dual active set: violated caps join, caps
    whose multiplier has the wrong sign leave).  A point is returned only where it meets the KKT
    conditions: feasible, and its multipliers of the right signs."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    n = H.shape[0]
    H = (H + H.T) / 2
    g = np.asarray(g, float)
    Af, lf, uf = np.vstack([A, np.eye(n)]), np.concatenate([lba, lbx]), np.concatenate([uba, ubx])
    slack = _per_side(lf, 1e-12), _per_side(uf, 1e-12)
    try:
        x = cho_solve(cho_factor(H), -g)
    except (LinAlgError, ValueError):
        return None
    if not np.all(np.isfinite(x)):
        return None
    below, above = _violated(Af @ x, lf, uf, slack)
    if below.size + above.size == 0:
        return x
    if hint is not None:
        ah = Af @ hint
        lo = np.flatnonzero(ah <= lf + _per_side(lf, 1e-6))
        up = np.flatnonzero(ah >= uf - _per_side(uf, 1e-6))
    else:
        lo, up = below, above
    seen = set()
    for k in range(rounds):
        key = (lo.tobytes(), up.tobytes())
        if lo.size + up.size == 0 or np.intersect1d(lo, up).size or key in seen:
            return None
        seen.add(key)
        sol = _equality_qp(H, g, Af, lf, uf, lo, up)
        if sol is None:
            return None
        x, lam = sol
        # a dependent cap that x does not hold as an equality is inactive there: its zero multiplier is right
        below, above = _violated(Af @ x, lf, uf, slack)
        tol = _sign_tol(lam, g, H @ x)
        # an upper cap pushes down (lam >= 0), a lower one up (lam <= 0)
        keep_lo, keep_up = lam[:lo.size] <= tol, lam[lo.size:] >= -tol
        if below.size + above.size == 0 and keep_lo.all() and keep_up.all():
            return x                     # the KKT conditions hold
        if k >= 1 and below.size + above.size > _ACTIVE_SET_FAR:
            return None                  # far from the solution's active set: the QP solver is cheaper
        # violated caps join, a cap pushing the wrong way leaves
        lo = np.union1d(np.setdiff1d(lo[keep_lo], above), below)
        up = np.union1d(np.setdiff1d(up[keep_up], below), above)
    return None


def _violated(ax: np.ndarray, lf: np.ndarray, uf: np.ndarray, slack) -> tuple[np.ndarray, np.ndarray]:
    """Rows below their lower and above their upper bound, beyond the tolerances ``slack`` (per side)."""
    return np.flatnonzero(ax < lf - slack[0]), np.flatnonzero(ax > uf + slack[1])


def _per_side(bound: np.ndarray, rel: float) -> np.ndarray:
    """A tolerance per row relative to that side's own bound (an infinite side - no bound - gets
    ``rel``, not infinity, so the other side's check stays on)."""
    return rel * (1.0 + np.where(np.isfinite(bound), np.abs(bound), 0.0))


def _sign_tol(lam: np.ndarray, g: np.ndarray, Hx: np.ndarray) -> float:
    """How far a multiplier may be on the wrong side of zero: relative to the problem's own
    scale (the multipliers and the gradient's terms), so a scaled QP keeps the same decisions."""
    scale = max([float(np.max(np.abs(v))) for v in (lam, g, Hx) if v.size] or [0.0])
    return 1e-9 * scale


def _equality_qp(H, g, Af, lf, uf, lo, up):
    """(x, multipliers) of the QP with the caps ``lo`` (lower) and ``up`` (upper) held as
    equalities, the multipliers in that order; None where no such point exists to working precision."""
    from scipy.linalg import qr

    n = H.shape[0]
    idx = np.concatenate([lo, up])
    Aa, m = Af[idx], idx.size
    ba = np.concatenate([lf[lo], uf[up]])
    # caps that coincide make the KKT matrix singular (the tilt resting at its cap over several
    # knots holds more caps than rates there): x is still unique, the multipliers are not; the
    # caps independent of the others (a pivoted QR of Aa') carry multipliers, the rest get zero
    sol = _regular_kkt(H, g, Aa, ba) if m <= n else None
    keep = np.arange(m)
    if sol is None:
        _, R, piv = qr(Aa.T, mode="economic", pivoting=True)
        d = np.abs(np.diag(R)) if R.size else np.zeros(0)
        keep = np.sort(piv[:int(np.sum(d > 1e-10 * (d[0] if d.size else 1.0)))])
        sol = _regular_kkt(H, g, Aa[keep], ba[keep])
        if sol is None:
            return None
    lam = np.zeros(m)
    lam[keep] = sol[n:]
    return sol[:n], lam


def _regular_kkt(H, g, Aa, ba):
    """The solution of [[H, Aa'], [Aa, 0]] (x, lam) = (-g, ba), or None where that matrix is
    singular to working precision (its solve fails or does not reproduce the right-hand side)."""
    m = Aa.shape[0]
    kkt = np.block([[H, Aa.T], [Aa, np.zeros((m, m))]])
    rhs = np.concatenate([-g, ba])
    try:
        sol = np.linalg.solve(kkt, rhs)
    except np.linalg.LinAlgError:
        return None
    ok = np.all(np.isfinite(sol)) and np.linalg.norm(kkt @ sol - rhs) <= 1e-9 * (1.0 + np.linalg.norm(rhs))
    return sol if ok else None
