"""Receding-horizon tilt MPC on OSQP (the only module that imports osqp).

The QP (model, cue linearisation, caps, stroke rows, scaling) is built once by
:func:`tiltmpc.methods.mpc_qp.build_qp`; see that module for the maths.  A step updates
``q`` (reference), ``l``/``u`` (state, offsets, stroke bounds) and the linearisation values in
``A`` through ``update(Ax=..., Ax_idx=...)``, then warm-starts from the shifted previous primal
and dual solution.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from numpy.typing import ArrayLike
import osqp

from tiltmpc.errors import ProblemError, SolverError
from tiltmpc.methods.mpc_qp import MpcConfig, build_qp, config_from_problem
from tiltmpc.model.geometry import PlatformGeometry, leg_lengths_and_slopes
from tiltmpc.units import G
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.problem import Limits
    from tiltmpc.problem import Problem

# OSQP statuses whose iterate is used; the others fall back to the previous plan
_USABLE = ("solved", "solved inaccurate", "maximum iterations reached", "run time limit reached")
SOLVED = "solved"             # the step met OSQP's tolerance (any other usable status is inaccurate)
FALLBACK = "fallback"         # the previous plan was reused


@dataclass(frozen=True)
class MpcCommand:
    """One controller step: the jerk to hold for one period and the plan it came from."""

    jerk: float                  # [rad/s^3] u_0, held over [t, t + dt)
    next_state: np.ndarray       # predicted (theta, omega, alpha) at t + dt
    plan_theta: np.ndarray       # [rad] predicted tilt x_0..x_N
    plan_cue: np.ndarray         # [m/s^2] predicted (linearised) cue y_1..y_N
    plan_jerk: np.ndarray        # [rad/s^3] planned u_0..u_{N-1}
    status: str                  # OSQP status text (SOLVED or an inaccurate one), or FALLBACK
    iterations: int
    solve_time_s: float          # OSQP's own solve time
    step_time_s: float           # wall time of the whole step (updates + solve)


class MpcController:
    """One OSQP workspace built once; ``step`` only updates vectors and ``A`` values.

    This is the one stateful object of tiltmpc (it owns a solver handle and the
    last plan for warm starts and re-linearisation); build one per run.
    """

    def __init__(self, config: MpcConfig, limits: Limits, geometry: PlatformGeometry, axis: str, r: float):
        t0 = time.perf_counter()
        self.config, self.limits, self.geometry, self.axis, self.r = config, limits, geometry, axis, float(r)
        self._cue_w = config.cue_weights()
        self.qp = qp = build_qp(config, limits, geometry, axis, float(r))
        self.N, self.dt, self.max_jerk, self.Ad, self.Bd = qp.N, qp.dt, qp.max_jerk, qp.Ad, qp.Bd
        self.nz, self.m = qp.nz, qp.m
        self._solver = osqp.OSQP()
        try:
            self._solver.setup(qp.P, qp.q, qp.A, qp.l, qp.u, verbose=False,
                               eps_abs=config.eps_abs, eps_rel=config.eps_rel, max_iter=config.max_iter,
                               polishing=False, warm_starting=True,
                               **({"time_limit": config.time_limit_s} if config.time_limit_s > 0 else {}))
        except Exception as exc:  # osqp raises ValueError/RuntimeError on bad data
            raise SolverError(f"OSQP setup of the MPC failed: {exc}", "setup") from None
        self.build_time_s = time.perf_counter() - t0
        self.reset()

    # ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous plan (the next step linearises about the measured tilt)."""
        self._z = None
        self._y = None
        self._theta_bar = None
        self._prepared = None        # (state, A's values, warm start) of prepare(), or None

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
        A QP OSQP cannot solve returns the previous plan shifted (status FALLBACK).
        """
        t0 = time.perf_counter()
        x0, ref = self._checked(state, preview)
        prepared = self._prepared
        self._prepared = None
        if prepared is not None and np.array_equal(prepared[0], x0):
            axv, warm = prepared[1:]                 # l, u hold the prepared state's rows
        else:
            axv, warm = self._state_data(x0), self._warm(x0)
        qp = self.qp
        q = self._reference_q(ref)
        if valid_qp_data(q, qp.l, qp.u, axv):
            self._solver.update(q=q, l=qp.l, u=qp.u, Ax=axv, Ax_idx=qp.ax_idx)
            if warm is not None:
                self._solver.warm_start(*warm)
            res = self._solver.solve(raise_error=False)
        else:                # OSQP would refuse the data and solve the previous step's: a fallback
            res = _INVALID
        z, status = self._plan(res, x0)
        self._z = z
        qp, N = self.qp, self.N
        th = z[0:qp.nx:3]
        self._theta_bar = np.concatenate([th[2:], th[-1:]]) if N > 1 else th[1:]
        u0 = float(z[qp.iu])
        if self.config.constrained:
            u0 = float(np.clip(u0, -self.max_jerk, self.max_jerk))
            u0 = self._keep_next_state_inside(x0, u0)
        return MpcCommand(jerk=u0, next_state=self.Ad @ x0 + self.Bd * u0, plan_theta=th.copy(),
                          plan_cue=z[qp.iy:qp.iy + N].copy(), plan_jerk=z[qp.iu:qp.iu + N].copy(), status=status,
                          iterations=int(res.info.iter), solve_time_s=float(res.info.solve_time),
                          step_time_s=time.perf_counter() - t0)

    def _checked(self, state, preview) -> tuple[np.ndarray, np.ndarray]:
        """(x0, the reference over the horizon: a short preview held at its last value)."""
        x0 = np.asarray(state, float).reshape(-1)
        if x0.size != 3 or not np.all(np.isfinite(x0)):
            raise ProblemError(f"MPC state {state!r} must be 3 finite numbers (theta [rad], omega [rad/s], "
                               "alpha [rad/s^2])")
        ref = np.asarray(preview, float).reshape(-1)
        if ref.size == 0 or not np.all(np.isfinite(ref)):
            raise ProblemError(f"MPC preview must hold at least one finite acceleration [m/s^2]; got {ref.size} "
                               "values" + ("" if ref.size == 0 else " with NaN/inf"))
        if ref.size < self.N:
            ref = np.concatenate([ref, np.full(self.N - ref.size, ref[-1])])
        return x0, ref[:self.N]

    def prepare(self, state) -> None:
        """Compute the part of the next step that needs only its ``state``: the measured state's
        and the cue offsets' rows, the linearisation about the previous plan shifted (A's values,
        the stroke rows) and the warm start, so that :meth:`step` from that state has the
        reference and the solve left.  A live loop calls it before the next reference arrives.
        The step is bit-identical with or without it (OSQP gets the same one update: its cost
        scaling depends on the reference, so the update itself waits for it); ``step`` from
        another state ignores it."""
        x0 = self._checked(state, [0.0])[0]
        self._prepared = (x0.copy(), self._state_data(x0), self._warm(x0))

    def _warm(self, x0: np.ndarray):
        """(x, y) to warm-start OSQP from (the previous plan shifted, scaled), or None."""
        if self._z is None:
            return None
        return (self._shifted(self._z, x0) / self.qp.dsc,
                self._shift_dual(self._y) if self._y is not None else None)

    def _reference_q(self, ref: np.ndarray) -> np.ndarray:
        """The cost's linear term with the step's reference (the cue outputs' entries)."""
        qp, N = self.qp, self.N
        qp.q[qp.iy:qp.iy + N] = -2 * self.dt * self.config.w_cue * self._cue_w * ref * qp.dsc[qp.iy:qp.iy + N]
        return qp.q

    def _state_data(self, x0: np.ndarray) -> np.ndarray:
        """Fill l and u (measured state, cue offsets, stroke rows) and return A's new values."""
        qp, N, cfg = self.qp, self.N, self.config
        if not cfg.linearize:
            theta_bar = np.zeros(N)
        elif self._theta_bar is None:
            theta_bar = np.full(N, x0[0])
        else:
            theta_bar = self._theta_bar
        c, d = self._linearisation(theta_bar)
        d_th = qp.dsc[0]
        ax = [-c * d_th]
        qp.l[:3] = x0
        qp.u[:3] = x0
        qp.l[qp.row_out:qp.row_out + N] = d
        qp.u[qp.row_out:qp.row_out + N] = d
        if qp.stroke_pos is not None:
            L, s = leg_lengths_and_slopes(self.geometry, theta_bar, self.axis, qp.leg_terms)
            base = s * theta_bar[:, None] - L
            rs = qp.row_stroke
            qp.l[rs:rs + 6 * N] = (qp.leg_lo + base).ravel()
            qp.u[rs:rs + 6 * N] = (qp.leg_hi + base).ravel()
            ax.append(np.where(s == 0.0, 1e-12, s).ravel() * d_th)
        return np.concatenate(ax)[qp.ax_order]

    def _plan(self, res, x0: ArrayLike) -> tuple[np.ndarray, str]:
        """(the plan z in SI, its status): OSQP's iterate when usable, else the previous plan
        shifted (or, on the first step, zero jerk from x0) with status FALLBACK."""
        status = str(res.info.status)
        if status in _USABLE and res.x is not None and np.all(np.isfinite(res.x)):
            self._y = np.asarray(res.y, float).copy()
            return np.asarray(res.x, float) * self.qp.dsc, status
        if self._z is not None:
            return self._shifted(self._z, x0), FALLBACK
        return self._rollout(x0, np.zeros(self.N)), FALLBACK

    def _keep_next_state_inside(self, x0: ArrayLike, u0: float) -> float:
        """Clip the applied jerk so the next state keeps the true caps (the QP holds them only to
        its tolerance, which showed as a 0.2 % rate overshoot); a no-op when the plan is inside."""
        c = self.Ad @ np.asarray(x0, float)
        b = np.ravel(self.Bd)
        h2 = self.config.dt / 2
        # rows: theta, omega, alpha of the next state, and the next period's middle Bernstein rate
        # omega + alpha h / 2 (which caps the rate between the next two instants)
        c = np.append(c, c[1] + c[2] * h2)
        b = np.append(b, b[1] + b[2] * h2)
        los = np.append(self.qp.next_lo, self.qp.next_lo[1])
        his = np.append(self.qp.next_hi, self.qp.next_hi[1])
        lo, hi = -self.max_jerk, self.max_jerk
        for ci, bi, l, h in zip(c, b, los, his):
            if abs(bi) < 1e-15:
                continue
            a1, a2 = (l - ci) / bi, (h - ci) / bi
            lo, hi = max(lo, min(a1, a2)), min(hi, max(a1, a2))
        if lo > hi:                 # no jerk keeps every cap: take the one that violates least
            return float(np.clip(u0, min(lo, hi), max(lo, hi)))
        u = float(np.clip(u0, lo, hi))
        return brake_ahead(u, lo, hi, x0, c, b, self.qp.next_hi[1], self.max_jerk, self.config.dt)

    def _rollout(self, x0: ArrayLike, u) -> np.ndarray:
        """Primal vector of the plan that applies jerks ``u`` from ``x0``."""
        N = self.N
        qp = self.qp
        z = np.empty(qp.nz)
        z[:qp.nx] = qp.Sx @ np.asarray(x0, float) + qp.Su @ u
        z[qp.iu:qp.iu + N] = u
        th, al = z[3:qp.nx:3], z[5:qp.nx:3]
        z[qp.iy:qp.iy + N] = G * np.sin(th) + self.r * al
        if qp.i_slack is not None:
            z[qp.i_slack:] = np.maximum(np.abs(z[4:qp.nx:3]) - self.config.rate_threshold, 0.0)
        return z

    def _shift_dual(self, y) -> np.ndarray:
        """Constraint multipliers moved one period on (the last step's kept)."""
        out = y.copy()
        for start, w, n in self.qp.blocks:
            out[start:start + w * (n - 1)] = y[start + w:start + w * n]
        return out

    def _shifted(self, z, x0: ArrayLike) -> np.ndarray:
        """The previous plan moved one period on (last jerk 0), re-rolled from ``x0``."""
        u = np.concatenate([z[self.qp.iu + 1:self.qp.iu + self.N], [0.0]])
        return self._rollout(x0, u)


def brake_ahead(u: float, lo: float, hi: float, x0, c, b, wcap: float, jm: float, dt: float) -> float:
    """The jerk ``u`` within [lo, hi] moved (least) so a tilt keeps its rate cap ``wcap`` between
    instants and ahead.  Within the period the rate is omega0 + alpha0 tau + u tau^2 / 2, and
    braking at the jerk cap ``jm`` from the next (omega, alpha) = (c[1] + b[1] u, c[2] + b[2] u)
    peaks at omega + alpha |alpha| / (2 jm); both extremes grow with u, so the largest (smallest)
    admissible u is bisected.  ``x0`` = (theta, omega, alpha) now."""
    tau = np.linspace(0.0, dt, 33)
    w0, a0 = float(x0[1]), float(x0[2])

    def extreme(v, sign):
        inside = w0 + a0 * tau + v * tau ** 2 / 2
        w, a = c[1] + b[1] * v, c[2] + b[2] * v
        ahead = w + sign * max(sign * a, 0.0) ** 2 / (2 * jm)
        return max(inside.max(), ahead) if sign > 0 else min(inside.min(), ahead)

    return keep_within(u, lo, hi, extreme, wcap, 40)


def keep_within(u: float, lo: float, hi: float, extreme, cap: float, iters: int) -> float:
    """``u`` moved (least) within [lo, hi] so that ``extreme(u, +1) <= cap`` and
    ``extreme(u, -1) >= -cap``, both extremes growing with u: the admissible end bisected
    ``iters`` times from the side that holds; ``u`` unchanged when it holds or no u in [lo, hi] does."""
    if extreme(u, 1.0) > cap and extreme(lo, 1.0) <= cap:
        a_, b_ = lo, u
        for _ in range(iters):
            m = 0.5 * (a_ + b_)
            a_, b_ = (m, b_) if extreme(m, 1.0) <= cap else (a_, m)
        u = a_
    elif extreme(u, -1.0) < -cap and extreme(hi, -1.0) >= -cap:
        a_, b_ = u, hi
        for _ in range(iters):
            m = 0.5 * (a_ + b_)
            a_, b_ = (a_, m) if extreme(m, -1.0) >= -cap else (m, b_)
        u = b_
    return u


def valid_qp_data(q, l, u, ax) -> bool:
    """Data OSQP accepts in an update: q and A's values finite, l <= u (None: not updated)."""
    if any(v is not None and not np.all(np.isfinite(v)) for v in (q, ax)):
        return False
    return l is None or u is None or not bool(np.any(np.asarray(l) > np.asarray(u)))


# an OSQP result stand-in for a step whose data OSQP would refuse (no iterate: the MPC falls back)
_INVALID = SimpleNamespace(x=None, y=None, info=SimpleNamespace(status="invalid data", iter=0, solve_time=0.0))


@dataclass(frozen=True)
class QpSolution:
    """One OSQP solve: the primal and dual iterates (None when unusable), OSQP's status text."""

    x: np.ndarray | None
    y: np.ndarray | None
    status: str
    iterations: int
    solve_time_s: float

    @property
    def usable(self) -> bool:
        return self.status in _USABLE and self.x is not None and bool(np.all(np.isfinite(self.x)))


class QpWorkspace:
    """An OSQP workspace set up once with the MPC's options (``config``: an MpcConfig); the pose
    MPC (:mod:`tiltmpc.methods.pose_mpc`) drives it through ``update``, ``warm_start`` and ``solve``.
    ``check_termination``: how often OSQP evaluates its stopping test (None: OSQP's default, every
    25 iterations); the test itself (``eps_abs``, ``eps_rel``) is the config's."""

    def __init__(self, P, q, A, l, u, config: MpcConfig, check_termination: int | None = None):
        self._solver = osqp.OSQP()
        self._invalid = False
        try:
            self._solver.setup(P, q, A, l, u, verbose=False, eps_abs=config.eps_abs, eps_rel=config.eps_rel,
                               max_iter=config.max_iter, polishing=False, warm_starting=True,
                               **({"time_limit": config.time_limit_s} if config.time_limit_s > 0 else {}),
                               **({"check_termination": check_termination} if check_termination else {}))
        except Exception as exc:  # osqp raises ValueError/RuntimeError on bad data
            raise SolverError(f"OSQP setup of the MPC failed: {exc}", "setup") from None

    def update(self, **data) -> None:
        """New q, l, u and A values (``Ax``, ``Ax_idx``); the sparsity stays.  Data OSQP would refuse
        (it prints an error and keeps the previous data, returning nothing) is not sent: the next
        :meth:`solve` is then unusable ("invalid data"), so the MPC falls back and counts it."""
        self._invalid = not valid_qp_data(data.get("q"), data.get("l"), data.get("u"), data.get("Ax"))
        if not self._invalid:
            self._solver.update(**data)

    def warm_start(self, x=None, y=None) -> None:
        self._solver.warm_start(x=x, y=y)

    def solve(self) -> QpSolution:
        if getattr(self, "_invalid", False):
            return QpSolution(None, None, "invalid data", 0, 0.0)
        res = self._solver.solve(raise_error=False)
        x = None if res.x is None else np.asarray(res.x, float).copy()
        y = None if res.y is None else np.asarray(res.y, float).copy()
        return QpSolution(x, y, str(res.info.status), int(res.info.iter), float(res.info.solve_time))


def build_mpc(problem: Problem, config: MpcConfig | None = None) -> MpcController:
    """Build the QP of ``problem`` once (its limits, platform, axis and cue lever)."""
    cfg = config if config is not None else config_from_problem(problem)
    return MpcController(cfg, problem.limits, problem.platform, problem.axis, problem.r)


# the closed-loop runs live in mpc_run.py; re-exported here for the callers of tiltmpc.methods.osqp_mpc
