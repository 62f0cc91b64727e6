"""Receding-horizon tilt MPC on OSQP (the only module that imports osqp).

Model (exact discretisation of a triple integrator, jerk ``u`` held over each
controller period ``h = 1 / rate_hz``)::

    x = (theta, omega, alpha)        [rad, rad/s, rad/s^2]
    theta+ = theta + h omega + h^2/2 alpha + h^3/6 u
    omega+ = omega + h alpha + h^2/2 u
    alpha+ = alpha + h u

Cue (thesis Eq. 4) linearised about the previous plan ``theta_bar`` (the last
solution shifted one step; re-linearised every step)::

    y_k = g cos(theta_bar_k) theta_k + r alpha_k + g (sin(theta_bar_k) - theta_bar_k cos(theta_bar_k))

QP over ``z = (x_0..x_N, u_0..u_{N-1}, y_1..y_N)``::

    min  h sum_k [ w_cue (y_k - a_ref_k)^2 + w_rate omega_k^2 + w_accel alpha_k^2 + w_jerk u_k^2 ]
         + w_wash_tilt theta_N^2 + w_wash_rate omega_N^2 + w_wash_accel alpha_N^2   (terminal washout)
    s.t. x_0 = measured state, dynamics, the cue rows above,
         |theta| <= max_tilt, |omega| <= max_rate, |alpha| <= max_accel, |u| <= max_jerk
         (caps shrunk by cap_margin), |omega_k + h alpha_k / 2| <= max_rate (the rate between
         instants, see below),
         leg_min + margin <= L_i(theta_bar_k) + L_i'(theta_bar_k) (theta_k - theta_bar_k) <= leg_max - margin

The cue output ``y`` is a variable so that ``P`` never changes: a step updates
``q`` (reference), ``l``/``u`` (state, offsets, stroke bounds) and the
linearisation values in ``A`` through ``update(Ax=..., Ax_idx=...)`` (the sparsity
is fixed at build), then warm-starts from the shifted previous primal and dual
solution.  Variables are normalised (see ``_dsc``) because ADMM needs it.

When ``limits.max_jerk`` is None the jerk cap defaults to ``max_accel / 0.1 s``
(the acceleration cap reached in 0.1 s).  Preview: ``"full"`` (the whole signal
is known, a replayed library), a preview time in seconds (known up to
``t + preview``) or ``"none"`` (known up to now — a live driver); past what is
known the reference is continued by ``config.predictor`` (:mod:`tiltmpc.methods.predict`:
the last value held, decayed, a damped trend or an AR model).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError, SolverError
from tiltmpc.methods.predict import Predictor
from tiltmpc.model.geometry import PlatformGeometry, leg_lengths_and_slopes, tilt_leg_terms

DEFAULT_JERK_TIME = 0.1      # [s] default jerk cap = max_accel / DEFAULT_JERK_TIME
_OK = ("solved",)
_USABLE = ("solved", "solved inaccurate", "maximum iterations reached", "run time limit reached")


@dataclass(frozen=True)
class MpcConfig:
    """Settings of the MPC (weights are per second of horizon; SI units)."""

    horizon_s: float = 2.0           # [s]
    rate_hz: float = 20.0            # [Hz] controller rate
    preview_s: float = math.inf      # [s] inf = full preview, 0 = none (current value held)
    w_cue: float = 1.0               # [1/(m/s^2)^2 /s] cue tracking
    w_jerk: float = 1e-6             # [1/(rad/s^3)^2 /s]
    w_rate: float = 0.0              # [1/(rad/s)^2 /s] running rate penalty
    w_accel: float = 0.0             # [1/(rad/s^2)^2 /s] running angular-acceleration penalty
    w_wash_tilt: float = 1e-2        # [1/rad^2] terminal washout toward neutral tilt
    w_wash_rate: float = 1e-2        # [1/(rad/s)^2]
    w_wash_accel: float = 1e-5       # [1/(rad/s^2)^2]
    constrained: bool = True         # False: no caps, no stroke rows (the LQR case)
    stroke: bool = True              # linearised leg-stroke rows
    stroke_margin: float = 5e-4      # [m] kept from each end of the stroke
    cap_margin: float = 5e-3         # caps of tilt/rate/accel shrunk by this fraction (QP tolerance)
    linearize: bool = True           # False: fix the cue linearisation at theta_bar = 0
    eps_abs: float = 1e-3            # OSQP tolerances in the normalised variables; 1e-4 changed the
    eps_rel: float = 1e-3            # thesis RMS errors by < 2e-5 g at 5x the p99 iterations (bench)
    max_iter: int = 4000
    time_limit_s: float = 0.0        # OSQP wall-time limit per step [s]; 0 = none (set it when live)
    predictor: Predictor = Predictor()   # how the reference continues past the preview (tiltmpc.methods.predict)

    def __post_init__(self):
        if not (math.isfinite(self.rate_hz) and 10.0 <= self.rate_hz <= 500.0):
            raise ProblemError(f"settings.mpc_rate_hz = {self.rate_hz!r} Hz must lie in [10, 500] Hz")
        if not (math.isfinite(self.horizon_s) and self.horizon_s > 0):
            raise ProblemError(f"settings.mpc_horizon_s = {self.horizon_s!r} s must be > 0 s")
        n = self.steps
        if not 2 <= n <= 5000:
            raise ProblemError(f"MPC horizon {self.horizon_s} s at {self.rate_hz} Hz gives {n} steps; "
                               "need 2..5000 (change mpc_horizon_s or mpc_rate_hz)")
        if not (self.preview_s >= 0):
            raise ProblemError(f"MPC preview = {self.preview_s!r} s must be >= 0 s, 'full' or 'none'")
        for key in ("w_cue", "w_jerk", "w_rate", "w_accel", "w_wash_tilt", "w_wash_rate", "w_wash_accel",
                    "stroke_margin", "cap_margin"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ProblemError(f"MPC {key} = {v!r} must be a finite number >= 0")
        if self.w_jerk <= 0:
            raise ProblemError(f"MPC w_jerk = {self.w_jerk!r} must be > 0 (it keeps the QP strictly convex)")
        if self.cap_margin >= 1:
            raise ProblemError(f"MPC cap_margin = {self.cap_margin!r} must be < 1 (a fraction of each cap)")
        if not (self.time_limit_s >= 0 and self.max_iter >= 1):
            raise ProblemError(f"MPC time_limit_s = {self.time_limit_s!r} s must be >= 0 s and max_iter = "
                               f"{self.max_iter!r} >= 1")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def steps(self) -> int:
        return int(round(self.horizon_s * self.rate_hz))


def parse_preview(value) -> float:
    """``"full"`` -> inf, ``"none"`` -> 0, ``"<seconds>"`` or a number -> seconds [s]."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        s = float(value)
    else:
        text = str(value).strip().lower()
        if text == "full":
            return math.inf
        if text == "none":
            return 0.0
        try:
            s = float(text.removesuffix("s"))
        except ValueError:
            raise ProblemError(f"settings.mpc_preview = {value!r} must be 'full', 'none' or a preview "
                               "time in seconds (e.g. '0.5')") from None
    if not (s >= 0):
        raise ProblemError(f"settings.mpc_preview = {value!r} must be >= 0 s")
    return s


def config_from_problem(problem, **overrides) -> MpcConfig:
    """MpcConfig from a Problem's settings (mpc_horizon_s, mpc_rate_hz, mpc_preview, and
    jerk_weight when > 0: the free-form fit's regularisation, so both weigh jerk alike)."""
    s = problem.settings
    kw = dict(horizon_s=float(s.mpc_horizon_s), rate_hz=float(s.mpc_rate_hz),
              preview_s=parse_preview(s.mpc_preview))
    if s.jerk_weight > 0:
        kw["w_jerk"] = float(s.jerk_weight)
    kw["predictor"] = Predictor(kind=s.mpc_predictor, tau_s=float(s.mpc_predictor_tau_s))
    kw.update(overrides)
    return MpcConfig(**kw)


def discrete_model(h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact (A, B) of the triple integrator with jerk held over ``h`` seconds."""
    A = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    B = np.array([h ** 3 / 6, h * h / 2, h])
    return A, B


@dataclass(frozen=True)
class MpcCommand:
    """One controller step: the jerk to hold for one period and the plan it came from."""

    jerk: float                  # [rad/s^3] u_0, held over [t, t + dt)
    next_state: np.ndarray       # predicted (theta, omega, alpha) at t + dt
    plan_theta: np.ndarray       # [rad] predicted tilt x_0..x_N
    plan_cue: np.ndarray         # [m/s^2] predicted (linearised) cue y_1..y_N
    plan_jerk: np.ndarray        # [rad/s^3] planned u_0..u_{N-1}
    status: str                  # OSQP status text, or "fallback" when the previous plan was reused
    iterations: int
    solve_time_s: float          # OSQP's own solve time
    step_time_s: float           # wall time of the whole step (updates + solve)


class MpcController:
    """One OSQP workspace built once; ``step`` only updates vectors and ``A`` values.

    This is the one stateful object of tiltmpc (it owns a solver handle and the
    last plan for warm starts and re-linearisation); build one per run.
    """

    def __init__(self, config: MpcConfig, limits, geometry: PlatformGeometry, axis: str, r: float):
        t0 = time.perf_counter()
        self.config, self.limits, self.geometry, self.axis, self.r = config, limits, geometry, axis, float(r)
        self.N = N = config.steps
        self.dt = h = config.dt
        self.max_jerk = limits.max_jerk if limits.max_jerk is not None else limits.max_accel / DEFAULT_JERK_TIME
        self.Ad, self.Bd = discrete_model(h)
        # prediction matrices: (x_0..x_N) = Sx x_0 + Su (u_0..u_{N-1})
        self._Sx = np.zeros((3 * (N + 1), 3))
        self._Su = np.zeros((3 * (N + 1), N))
        self._Sx[:3] = np.eye(3)
        for k in range(N):
            self._Sx[3 * k + 3:3 * k + 6] = self.Ad @ self._Sx[3 * k:3 * k + 3]
            self._Su[3 * k + 3:3 * k + 6] = self.Ad @ self._Su[3 * k:3 * k + 3]
            self._Su[3 * k + 3:3 * k + 6, k] = self.Bd
        self._nx = 3 * (N + 1)
        self._iu = self._nx
        self._iy = self._nx + N
        nz = self._nx + 2 * N
        R, C, V = [], [], []                      # COO triplets of A, block by block

        def add(r_, c_, v_):
            """Append entries (broadcast); return their entry ids in order."""
            r_, c_, v_ = np.broadcast_arrays(np.asarray(r_), np.asarray(c_), np.asarray(v_, float))
            n0 = sum(x.size for x in R)
            R.append(r_.ravel())
            C.append(c_.ravel())
            V.append(v_.ravel())
            return np.arange(n0, n0 + r_.size)

        K, K1 = np.arange(N), np.arange(1, N + 1)
        add(np.arange(3), np.arange(3), 1.0)                      # x_0 = measured state
        for j in range(3):                                        # x_{k+1} - A x_k - B u_k = 0
            rj = 3 + 3 * K + j
            add(rj, 3 * (K + 1) + j, 1.0)
            for i in range(3):
                if self.Ad[j, i] != 0.0:
                    add(rj, 3 * K + i, -self.Ad[j, i])
            add(rj, self._iu + K, -self.Bd[j])
        row = self._row_out = 3 + 3 * N
        blocks = [(3, 3, N), (row, 1, N)]       # (first row, rows per step, steps) for dual shifts
        ro = row + K1 - 1                                         # y_k - c_k theta_k - r alpha_k = d_k
        add(ro, self._iy + K1 - 1, 1.0)
        cue_ids = add(ro, 3 * K1, -G)
        add(ro, 3 * K1 + 2, -self.r)
        row += N
        stroke_ids = None
        lo_box = np.zeros(0)
        if config.constrained:
            self._row_box = row
            blocks += [(row, 3, N), (row + 3 * N, 1, N), (row + 4 * N, 1, N - 1)]
            caps = np.array([limits.max_tilt, limits.max_rate, limits.max_accel]) * (1.0 - config.cap_margin)
            lo_t, hi_t = geometry.tilt_range(self.axis) if geometry is not None else (-np.inf, np.inf)
            # the true caps of the next state, enforced on the applied jerk (see step())
            self._next_lo = np.array([max(-limits.max_tilt, lo_t), -limits.max_rate, -limits.max_accel])
            self._next_hi = np.array([min(limits.max_tilt, hi_t), limits.max_rate, limits.max_accel])
            for j in range(3):                                    # state boxes, k = 1..N
                add(row + 3 * (K1 - 1) + j, 3 * K1 + j, 1.0)
            add(row + 3 * N + K, self._iu + K, 1.0)               # jerk box
            # rate between instants: omega is quadratic on each period, inside the hull of its
            # Bernstein coefficients (omega_k, omega_k + h alpha_k / 2, omega_k+1), so capping the
            # middle one caps the rate everywhere (k = 0 is fixed by the measured state: skipped)
            Km = np.arange(1, N)
            add(row + 4 * N + Km - 1, 3 * Km + 1, 1.0)
            add(row + 4 * N + Km - 1, 3 * Km + 2, h / 2)
            lo_box = -np.concatenate([np.tile(caps, N), np.full(N, self.max_jerk), np.full(N - 1, caps[1])])
            row += 5 * N - 1
            if config.stroke:
                self._row_stroke = row
                blocks.append((row, 6, N))
                self._leg_terms = tilt_leg_terms(geometry, axis)
                self._leg_lo = geometry.leg_min + config.stroke_margin     # [m]
                self._leg_hi = geometry.leg_max - config.stroke_margin     # [m]
                _, s0 = leg_lengths_and_slopes(geometry, np.zeros(1), axis, self._leg_terms)
                s0 = np.where(s0 == 0.0, 1e-12, s0)                        # keep the entry structural
                stroke_ids = add(row + 6 * (K1[:, None] - 1) + np.arange(6), 3 * K1[:, None], s0)
                row += 6 * N
        rows, cols, vals = np.concatenate(R), np.concatenate(C), np.concatenate(V)
        self._m = row
        self._blocks = blocks
        ids = np.arange(1, len(vals) + 1, dtype=float)
        A_ids = sp.csc_matrix((ids, (rows, cols)), shape=(row, nz))
        A_ids.sort_indices()
        if A_ids.nnz != len(vals):
            raise SolverError("MPC constraint matrix has duplicate entries (internal error)", "build")
        pos = np.empty(len(vals), dtype=np.int64)
        pos[A_ids.data.astype(np.int64) - 1] = np.arange(len(vals))
        # variables are solved in normalised units z = D z_scaled, ADMM converges only so: tilt and
        # acceleration by their caps, rate and jerk by what one period at the acceleration cap does
        # (max_accel h, max_accel / h), which balances the dynamics rows at any rate (tested: fewer
        # OSQP iterations at 20 and 100 Hz than scaling every variable by its own cap)
        dsc = np.ones(nz)
        dsc[0:self._nx:3] = limits.max_tilt
        dsc[1:self._nx:3] = limits.max_accel * h
        dsc[2:self._nx:3] = limits.max_accel
        dsc[self._iu:self._iu + N] = limits.max_accel / h
        self._dsc = dsc
        vals_sc = vals * dsc[cols]
        self._A = sp.csc_matrix((vals_sc[A_ids.data.astype(np.int64) - 1], A_ids.indices,
                                 A_ids.indptr), shape=(row, nz))
        self._cue_pos = pos[cue_ids]
        self._stroke_pos = pos[stroke_ids] if stroke_ids is not None else None
        var_pos = np.concatenate([self._cue_pos] + ([self._stroke_pos] if stroke_ids is not None else []))
        self._ax_order = np.argsort(var_pos)
        self._ax_idx = var_pos[self._ax_order]

        # cost 1/2 z' P z + q' z
        pdiag = np.zeros(nz)
        pdiag[self._iu:self._iu + N] = 2 * h * config.w_jerk
        pdiag[self._iy:self._iy + N] = 2 * h * config.w_cue
        pdiag[3 + 1:self._nx:3] += 2 * h * config.w_rate
        pdiag[3 + 2:self._nx:3] += 2 * h * config.w_accel
        pdiag[3 * N:3 * N + 3] += 2 * np.array([config.w_wash_tilt, config.w_wash_rate, config.w_wash_accel])
        pdiag *= dsc ** 2
        nzp = np.flatnonzero(pdiag)
        self._P = sp.csc_matrix((pdiag[nzp], (nzp, nzp)), shape=(nz, nz))
        self._q = np.zeros(nz)
        self._l = np.zeros(row)
        self._u = np.zeros(row)
        if config.constrained:
            self._l[self._row_box:self._row_box + lo_box.size] = lo_box
            self._u[self._row_box:self._row_box + lo_box.size] = -lo_box
        self._solver = osqp.OSQP()
        try:
            self._solver.setup(self._P, self._q, self._A, self._l, self._u, verbose=False,
                               eps_abs=config.eps_abs, eps_rel=config.eps_rel, max_iter=config.max_iter,
                               polishing=False, warm_starting=True,
                               **({"time_limit": config.time_limit_s} if config.time_limit_s > 0 else {}))
        except Exception as exc:  # osqp raises ValueError/RuntimeError on bad data
            raise SolverError(f"OSQP setup of the MPC failed: {exc}", "setup") from None
        self.nz, self.m = nz, row
        self.build_time_s = time.perf_counter() - t0
        self.reset()

    # ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous plan (the next step linearises about the measured tilt)."""
        self._z = None
        self._y = None
        self._theta_bar = None

    def _linearisation(self, theta_bar: np.ndarray):
        c = G * np.cos(theta_bar)
        d = G * np.sin(theta_bar) - c * theta_bar
        return c, d

    def step(self, state, preview) -> MpcCommand:
        """Solve one horizon from ``state`` = (theta, omega, alpha) [rad, rad/s, rad/s^2].

        ``preview`` holds the reference cue [m/s^2] at t + dt, ..., t + N dt; a
        shorter array (at least one value) is extended by holding its last value,
        so a live driver passes just the latest measured acceleration.  ``state``
        may be measured or the previous command's ``next_state`` (the model is exact).
        A QP OSQP cannot solve returns the previous plan shifted (status "fallback").
        """
        t0 = time.perf_counter()
        N = self.N
        x0 = np.asarray(state, float).reshape(-1)
        if x0.size != 3 or not np.all(np.isfinite(x0)):
            raise ProblemError(f"MPC state {state!r} must be 3 finite numbers (theta [rad], omega [rad/s], "
                               "alpha [rad/s^2])")
        ref = np.asarray(preview, float).reshape(-1)
        if ref.size == 0 or not np.all(np.isfinite(ref)):
            raise ProblemError(f"MPC preview must hold at least one finite acceleration [m/s^2]; got {ref.size} "
                               "values" + ("" if ref.size == 0 else " with NaN/inf"))
        if ref.size < N:
            ref = np.concatenate([ref, np.full(N - ref.size, ref[-1])])
        ref = ref[:N]
        cfg = self.config
        # linearisation point: previous plan shifted by one step (or the measured tilt)
        if not cfg.linearize:
            theta_bar = np.zeros(N)
        elif self._theta_bar is None:
            theta_bar = np.full(N, x0[0])
        else:
            theta_bar = self._theta_bar
        c, d = self._linearisation(theta_bar)
        d_th = self._dsc[0]
        ax = [-c * d_th]
        self._q[self._iy:self._iy + N] = -2 * self.dt * cfg.w_cue * ref * self._dsc[self._iy:]
        self._l[:3] = x0
        self._u[:3] = x0
        ro = self._row_out
        self._l[ro:ro + N] = d
        self._u[ro:ro + N] = d
        if self._stroke_pos is not None:
            L, s = leg_lengths_and_slopes(self.geometry, theta_bar, self.axis, self._leg_terms)
            base = s * theta_bar[:, None] - L
            rs = self._row_stroke
            self._l[rs:rs + 6 * N] = (self._leg_lo + base).ravel()
            self._u[rs:rs + 6 * N] = (self._leg_hi + base).ravel()
            ax.append(np.where(s == 0.0, 1e-12, s).ravel() * d_th)
        axv = np.concatenate(ax)[self._ax_order]
        self._solver.update(q=self._q, l=self._l, u=self._u, Ax=axv, Ax_idx=self._ax_idx)
        if self._z is not None:
            self._solver.warm_start(x=self._shifted(self._z, x0) / self._dsc,
                                    y=self._shift_dual(self._y) if self._y is not None else None)
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        iters = int(res.info.iter)
        solve_t = float(res.info.solve_time)
        if status in _USABLE and res.x is not None and np.all(np.isfinite(res.x)):
            z = np.asarray(res.x, float) * self._dsc
            self._y = np.asarray(res.y, float).copy()
        elif self._z is not None:
            z = self._shifted(self._z, x0)
            status = "fallback"
        else:
            z = self._rollout(x0, np.zeros(N))
            status = "fallback"
        self._z = z
        th = z[0:self._nx:3]
        self._theta_bar = np.concatenate([th[2:], th[-1:]]) if N > 1 else th[1:]
        u0 = float(z[self._iu])
        if cfg.constrained:
            u0 = float(np.clip(u0, -self.max_jerk, self.max_jerk))
            u0 = self._keep_next_state_inside(x0, u0)
        nxt = self.Ad @ x0 + self.Bd * u0
        return MpcCommand(jerk=u0, next_state=nxt, plan_theta=th.copy(), plan_cue=z[self._iy:].copy(),
                          plan_jerk=z[self._iu:self._iu + N].copy(),
                          status=status, iterations=iters, solve_time_s=solve_t,
                          step_time_s=time.perf_counter() - t0)

    def _keep_next_state_inside(self, x0, u0: float) -> float:
        """Clip the applied jerk so the next state keeps the true caps (the QP holds them only to
        its tolerance, which showed as a 0.2 % rate overshoot); a no-op when the plan is inside."""
        c = self.Ad @ np.asarray(x0, float)
        b = np.ravel(self.Bd)
        h2 = self.config.dt / 2
        # rows: theta, omega, alpha of the next state, and the next period's middle Bernstein rate
        # omega + alpha h / 2 (which caps the rate between the next two instants)
        c = np.append(c, c[1] + c[2] * h2)
        b = np.append(b, b[1] + b[2] * h2)
        los = np.append(self._next_lo, self._next_lo[1])
        his = np.append(self._next_hi, self._next_hi[1])
        lo, hi = -self.max_jerk, self.max_jerk
        for ci, bi, l, h in zip(c, b, los, his):
            if abs(bi) < 1e-15:
                continue
            a1, a2 = (l - ci) / bi, (h - ci) / bi
            lo, hi = max(lo, min(a1, a2)), min(hi, max(a1, a2))
        if lo > hi:                 # no jerk keeps every cap: take the one that violates least
            return float(np.clip(u0, min(lo, hi), max(lo, hi)))
        u = float(np.clip(u0, lo, hi))
        # the rate cap between instants and ahead: within this period the rate is
        # omega0 + alpha0 tau + u tau^2 / 2, and braking at the jerk cap from the next
        # (omega, alpha) peaks at omega + alpha |alpha| / (2 j_max); both extremes grow with u,
        # so bisect the largest (smallest) admissible u
        wcap, jm = self._next_hi[1], self.max_jerk
        tau = np.linspace(0.0, self.config.dt, 33)
        w0, a0 = float(x0[1]), float(x0[2])

        def extreme(v, sign):
            inside = w0 + a0 * tau + v * tau ** 2 / 2
            w, a = c[1] + b[1] * v, c[2] + b[2] * v
            ahead = w + sign * max(sign * a, 0.0) ** 2 / (2 * jm)
            return max(inside.max(), ahead) if sign > 0 else min(inside.min(), ahead)

        if extreme(u, 1.0) > wcap and extreme(lo, 1.0) <= wcap:
            a_, b_ = lo, u
            for _ in range(40):
                m = 0.5 * (a_ + b_)
                a_, b_ = (m, b_) if extreme(m, 1.0) <= wcap else (a_, m)
            u = a_
        elif extreme(u, -1.0) < -wcap and extreme(hi, -1.0) >= -wcap:
            a_, b_ = u, hi
            for _ in range(40):
                m = 0.5 * (a_ + b_)
                a_, b_ = (a_, m) if extreme(m, -1.0) >= -wcap else (m, b_)
            u = b_
        return u

    def _rollout(self, x0, u) -> np.ndarray:
        """Primal vector of the plan that applies jerks ``u`` from ``x0``."""
        N = self.N
        z = np.empty(self.nz)
        z[:self._nx] = self._Sx @ np.asarray(x0, float) + self._Su @ u
        z[self._iu:self._iu + N] = u
        th, al = z[3:self._nx:3], z[5:self._nx:3]
        z[self._iy:] = G * np.sin(th) + self.r * al
        return z

    def _shift_dual(self, y) -> np.ndarray:
        """Constraint multipliers moved one period on (the last step's kept)."""
        out = y.copy()
        for start, w, n in self._blocks:
            out[start:start + w * (n - 1)] = y[start + w:start + w * n]
        return out

    def _shifted(self, z, x0) -> np.ndarray:
        """The previous plan moved one period on (last jerk 0), re-rolled from ``x0``."""
        u = np.concatenate([z[self._iu + 1:self._iu + self.N], [0.0]])
        return self._rollout(x0, u)


def build_mpc(problem, config: MpcConfig | None = None) -> MpcController:
    """Build the QP of ``problem`` once (its limits, platform, axis and cue lever)."""
    cfg = config if config is not None else config_from_problem(problem)
    return MpcController(cfg, problem.limits, problem.platform, problem.axis, problem.r)


# the closed-loop runs live in mpc_run.py; re-exported here for the callers of tiltmpc.methods.osqp_mpc
