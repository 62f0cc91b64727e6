"""Receding-horizon pose MPC (roll, pitch, surge, sway): the controller over :mod:`tiltmpc.methods.pose_mpc_qp`.

One QP is built once; a step writes the references into ``q``, the measured state, the cue
offsets and the stroke bounds into ``l``/``u``, and the linearisation (cue gradients, leg
Jacobians) into ``A``'s values, then warm-starts OSQP (through
:class:`tiltmpc.methods.osqp_mpc.QpWorkspace`, the only osqp user) from the shifted previous
primal and dual solution.  The linearisation point is the previous plan shifted one step (the
measured state held on the first step).  A QP OSQP cannot solve returns the previous plan shifted
(status FALLBACK, never "solved").  The applied jerks are clipped so that each coordinate's next
state keeps its true caps (the QP holds them to its tolerance only), a tilt's rate also ahead
(``brake_ahead``) and a translation's value too: the next state must still be able to stop inside
the translation cap under the acceleration and jerk caps (:func:`stop_ahead`).  The closed-loop runs are
:mod:`tiltmpc.methods.mpc`'s.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from tiltmpc.errors import ProblemError
from tiltmpc.methods.mpc_qp import MpcConfig, config_from_problem
from tiltmpc.methods.osqp_mpc import FALLBACK, QpSolution, QpWorkspace, brake_ahead, keep_within
from tiltmpc.methods.pose_mpc_qp import ACCEL_ROW_SCALE, CUE_ENTRY, SPEED_ROW_SCALE, STROKE_ROW_SCALE, TILTS, \
    build_pose_qp
from tiltmpc.model.pose import CUE_STATE, leg_acceleration_terms, pose_legs_and_jacobian, rigid_body_cue, \
    rigid_body_cue_gradient
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry
    from tiltmpc.problem import Limits, Problem

# OSQP tests for convergence every 25 iterations by default; warm-started from the shifted plan the
# pose QP meets its tolerance sooner (363 of 378 steps of a 19 s closed loop stopped at the first
# test), so testing every 10 iterations stops it ~15 iterations earlier at the same eps
CHECK_TERMINATION = 10

# OSQP refactors its KKT matrix whenever A's values change (0.7 ms of a ~3 ms step).  The
# linearisation's slopes (cue gradients, leg Jacobians) move slowly, so A keeps the slopes it was
# last factored with until one entry has moved by more than this fraction of A's largest entry; the
# bounds are then re-based so that each row is still exact at the new linearisation point (only its
# slope is stale: a second-order error in the plan's distance from that point).  Measured on the six
# translation problems: 62 of 378 steps refactor instead of 378, totals within OSQP's tolerance.
RELINEARIZE_TOL = 3e-2


@dataclass(frozen=True)
class PoseMpcCommand:
    """One step: the jerks to hold for one period (one per coordinate) and the plan they came from."""

    jerk: np.ndarray             # (nc,) [rad/s^3 | m/s^3]
    next_state: np.ndarray       # (nc, 3) predicted (value, rate, acceleration) at t + dt
    plan_states: np.ndarray      # (N + 1, nc, 3)
    plan_jerk: np.ndarray        # (N, nc)
    plan_cue: np.ndarray         # (N, channels) predicted linearised cue [m/s^2]: f_y[, f_x] (f_x alone: pitch)
    status: str
    iterations: int
    solve_time_s: float
    step_time_s: float


def cue_states(coords: tuple[str, ...], states: np.ndarray) -> np.ndarray:
    """(n, 8) rigid-body cue arguments (:data:`CUE_STATE`) of (n, nc, 3) coordinate states."""
    out = np.zeros((states.shape[0], len(CUE_STATE)))
    for e, name in enumerate(CUE_STATE):
        c, j = CUE_ENTRY[name]
        if c in coords:
            out[:, e] = states[:, coords.index(c), j]
    return out


class PoseMpcController:
    """The pose MPC's OSQP workspace and its last plan (build one per run)."""

    def __init__(self, config: MpcConfig, coords: tuple[str, ...], limits: Limits, geometry: PlatformGeometry,
                 head_height: float, two_channel: bool, weights=(1.0, 1.0), leg_accel_jerk_caps: bool = True,
                 axis: str = "roll"):
        t0 = time.perf_counter()
        self.config, self.coords, self.geometry, self.head_height = config, tuple(coords), geometry, float(head_height)
        self.weights = tuple(float(w) for w in weights)
        self.qp = qp = build_pose_qp(config, self.coords, limits, geometry, two_channel, self.weights,
                                     leg_accel_jerk_caps, axis)
        self.N, self.dt, self.nc, self.Ad, self.Bd = qp.N, qp.dt, len(self.coords), qp.Ad, qp.Bd
        self.channels = len(qp.channels)       # one channel: the lateral, or the longitudinal when axis = "pitch"
        self.axis = axis
        self.max_jerk = qp.caps.jerk
        self._cue_w = config.cue_weights()
        caps = qp.caps      # per coordinate: value, rate, acceleration, next middle rate (tilts only)
        mid = np.where([c in TILTS for c in self.coords], caps.rate, np.inf)
        self._caps4 = np.stack([caps.value, caps.rate, caps.accel, mid], axis=1)
        self._tilt_idx = [i for i, c in enumerate(self.coords) if c in TILTS]
        self._stop_idx = [i for i, c in enumerate(self.coords) if c not in TILTS and np.isfinite(caps.value[i])]
        # brake_ahead samples the period's rate at 33 points: the quadratic's peak between them is
        # up to |u| (h / 32)^2 / 8 higher (5e-5 of the rate cap at the default jerk cap and 20 Hz)
        self._rate_inside = caps.rate * (1.0 - 1e-4)
        # stop_ahead's target: 1e-4 inside the cap, so that the plant's rounding stays inside it
        self._value_inside = caps.value * (1.0 - 1e-4)
        self._ws = QpWorkspace(qp.P, qp.q, qp.A, qp.l, qp.u, config, CHECK_TERMINATION)
        self.relinearize_tol = RELINEARIZE_TOL     # 0: A's values sent (and factored) at every step
        cols = np.repeat(np.arange(qp.A.shape[1]), np.diff(qp.A.indptr))
        self._ax_rows, self._ax_cols = qp.A.indices[qp.ax_idx], cols[qp.ax_idx]
        self.build_time_s = time.perf_counter() - t0
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan (the next step linearises about the measured state)."""
        self._z = self._y = self._bar = None
        self._prepared = None        # (state, A's values, warm start) of prepare(), or None
        self._ax_sent = None         # A's values OSQP holds (None: send the next step's)
        self.refactorizations = 0    # steps that sent A's values (OSQP refactored its KKT matrix)

    def step(self, state, preview, preview_long=None) -> PoseMpcCommand:
        """Solve one horizon from ``state`` (nc, 3): each coordinate's (value, rate, acceleration).

        ``preview`` / ``preview_long`` hold the lateral / longitudinal reference [m/s^2] at
        t + dt .. t + N dt (shorter arrays are extended by holding their last value); with one
        channel ``preview`` is its reference (the longitudinal one on a pitch problem)."""
        t0 = time.perf_counter()
        x0, refs = self._checked(state, preview, preview_long)
        prepared, self._prepared = self._prepared, None
        ahead = prepared[1:] if prepared is not None and np.array_equal(prepared[0], x0) else None
        z, status, sol = self._solve(x0, refs, self._bar, self._z, ahead)
        u0 = self._applied(x0, z)
        if status != FALLBACK and self.config.constrained and not self._legs_inside(x0, u0):
            # the plan moved far from the one it was linearised about (a causal preview re-plans):
            # one more QP, linearised about this plan, before the jerk is applied
            X = z[:self.qp.nx].reshape(self.N + 1, self.nc, 3)
            z2, status2, sol2 = self._solve(x0, refs, X[1:], z, fresh=True)
            if status2 != FALLBACK:
                z, status, sol = z2, status2, QpSolution(sol2.x, sol2.y, sol2.status, sol.iterations + sol2.iterations,
                                                         sol.solve_time_s + sol2.solve_time_s)
                u0 = self._applied(x0, z)
        qp = self.qp
        self._z = z
        X = z[:qp.nx].reshape(self.N + 1, self.nc, 3)
        self._bar = np.concatenate([X[2:], X[-1:]]) if self.N > 1 else X[1:]
        U = z[qp.iu:qp.iu + self.nc * self.N].reshape(self.N, self.nc)
        nxt = x0 @ self.Ad.T + u0[:, None] * self.Bd[None, :]
        cue = z[qp.iy:qp.iy + self.channels * self.N].reshape(self.channels, self.N).T
        return PoseMpcCommand(jerk=u0, next_state=nxt, plan_states=X.copy(), plan_jerk=U.copy(), plan_cue=cue.copy(),
                              status=status, iterations=sol.iterations, solve_time_s=sol.solve_time_s,
                              step_time_s=time.perf_counter() - t0)

    def prepare(self, state) -> None:
        """Compute the part of the next step that needs only its ``state`` (nc, 3): the rows of the
        state, the cue offsets and the legs linearised about the predicted plan, and the warm
        start, so that :meth:`step` from that state has the references and the solve left (a live
        loop calls it before the next reference arrives).  Bit-identical steps with or without it
        (OSQP still gets one update, after the references: its cost scaling depends on them); a
        step from another state ignores it."""
        x0 = self._checked(state, [0.0], [0.0])[0]
        self._prepared = (x0.copy(), self._state_data(x0, self._bar), self._warm(x0, self._z))

    def _solve(self, x0: np.ndarray, refs, bar, z_prev, ahead=None, fresh=False):
        """(plan z in SI, status, QpSolution) of the QP linearised about ``bar`` (None: the measured
        state), warm-started from ``z_prev`` shifted (``ahead``: both as prepare() computed them);
        an unusable solve gives the shifted previous plan.  ``fresh``: send A's values whatever
        their change (see :data:`RELINEARIZE_TOL`)."""
        qp = self.qp
        axv, warm = ahead if ahead is not None else (self._state_data(x0, bar), self._warm(x0, z_prev))
        q = self._reference_q(refs)
        sent = self._ax_sent
        if fresh or sent is None or np.max(np.abs(axv - sent)) > self.relinearize_tol * np.max(np.abs(sent)):
            self._ws.update(q=q, l=qp.l, u=qp.u, Ax=axv, Ax_idx=qp.ax_idx)
            self._ax_sent = axv
            self.refactorizations += 1
        else:
            shift = self._rebase(sent - axv, x0, self._linearization_point(x0, bar))
            self._ws.update(q=q, l=qp.l + shift, u=qp.u + shift)
        if warm is not None:
            self._ws.warm_start(*warm)
        sol = self._ws.solve()
        if sol.usable:
            self._y = sol.y
            return sol.x * qp.dsc, sol.status, sol
        z = self._shifted(z_prev, x0) if z_prev is not None else self._rollout(x0, np.zeros((self.N, self.nc)))
        return z, FALLBACK, sol

    def _applied(self, x0: np.ndarray, z: np.ndarray) -> np.ndarray:
        u = z[self.qp.iu:self.qp.iu + self.nc]
        return self._admissible(x0, u) if self.config.constrained else u.copy()

    def _legs_inside(self, x0: np.ndarray, u0: np.ndarray) -> bool:
        """The exact legs at the middle and the end of the coming period inside the stroke less half
        the QP's margin (the QP's legs are linearised: far from their point they err)."""
        qp, h = self.qp, self.dt
        p = np.zeros((2, 4))
        for jc, i in qp.pos_cols:
            q, v, a = x0[i]
            for r, s in enumerate((h / 2, h)):
                p[r, jc] = q + v * s + a * s * s / 2 + u0[i] * s ** 3 / 6
        L, _ = pose_legs_and_jacobian(self.geometry, *p.T)
        half = self.config.stroke_margin / 2
        return bool(np.all(L >= self.geometry.leg_min + half) and np.all(L <= self.geometry.leg_max - half))

    # ------------------------------------------------------------------------------------
    def _checked(self, state, preview, preview_long):
        x0 = np.asarray(state, float)
        if x0.size != 3 * self.nc or not np.all(np.isfinite(x0)):
            raise ProblemError(f"pose MPC state must be {self.nc} x 3 finite numbers (value, rate, acceleration "
                               f"of {', '.join(self.coords)}); got {np.shape(state)}")
        refs = []
        names = {"lat": "lateral", "long": "longitudinal"}
        for name, p in zip((names[ch] for ch in self.qp.channels), (preview, preview_long)):
            ref = np.asarray(p if p is not None else [0.0], float).reshape(-1)
            if ref.size == 0 or not np.all(np.isfinite(ref)):
                raise ProblemError(f"pose MPC {name} preview must hold at least one finite acceleration [m/s^2]")
            if ref.size < self.N:
                ref = np.concatenate([ref, np.full(self.N - ref.size, ref[-1])])
            refs.append(ref[:self.N])
        return x0.reshape(self.nc, 3), refs

    def _warm(self, x0: np.ndarray, z_prev):
        """(x, y) to warm-start OSQP from (``z_prev`` shifted, scaled), or None."""
        if z_prev is None:
            return None
        return (self._shifted(z_prev, x0) / self.qp.dsc, self._shift_dual(self._y) if self._y is not None else None)

    def _reference_q(self, refs) -> np.ndarray:
        """The cost's linear term with the step's references (the cue outputs' entries)."""
        qp, N = self.qp, self.N
        for c_i, ch in enumerate(qp.channels):
            out = slice(qp.iy + c_i * N, qp.iy + (c_i + 1) * N)
            qp.q[out] = -2 * self.dt * self.config.w_cue * self.weights[ch == "long"] * self._cue_w * refs[c_i] \
                * qp.dsc[out]
        return qp.q

    def _linearization_point(self, x0: np.ndarray, bar) -> np.ndarray:
        """(N, nc, 3) states at k = 1..N the step linearises about: ``bar``, or the measured state held
        where there is no plan (a zero state without ``config.linearize``)."""
        if bar is not None and self.config.linearize:
            return bar
        return np.broadcast_to(x0 if self.config.linearize else 0 * x0, (self.N, self.nc, 3))

    def _rebase(self, d_ax: np.ndarray, x0: np.ndarray, bar: np.ndarray) -> np.ndarray:
        """The rows' bound shift that keeps OSQP's A values (``d_ax`` = those - the new ones, in
        ``ax_idx`` order) exact at the linearisation point: each row a z <= b linearised about z_bar
        becomes a_old z <= b + (a_old - a) z_bar.  z_bar: the measured state at k = 0, ``bar`` after
        it (the rows' entries are on states only), in the QP's scaled variables."""
        qp = self.qp
        z_bar = np.concatenate([x0[None], bar]).ravel() / qp.dsc[:qp.nx]
        return np.bincount(self._ax_rows, weights=d_ax * z_bar[self._ax_cols], minlength=qp.m)

    def _state_data(self, x0: np.ndarray, bar) -> np.ndarray:
        """Write the measured state, the cue offsets and the leg rows' bounds into l/u, linearised
        about ``bar`` (N, nc, 3) (None: the measured state held); return A's new values."""
        qp, N = self.qp, self.N
        bar = self._linearization_point(x0, bar)
        S = cue_states(self.coords, bar)
        f = rigid_body_cue(*S.T, self.head_height)
        grads = rigid_body_cue_gradient(*S.T, self.head_height)
        ax = []
        for c_i, ch in enumerate(qp.channels):
            gi, st = qp.cue_cols[ch]
            g, fv = (grads[1], f[1]) if ch == "lat" else (grads[0], f[0])
            ax.append(-g[:, gi] * qp.dsc[st])
            rows = slice(qp.row_out + c_i * N, qp.row_out + (c_i + 1) * N)
            qp.l[rows] = qp.u[rows] = fv - np.sum(g[:, gi] * S[:, gi], axis=1)
        ns = 3 * self.nc
        qp.l[:ns] = qp.u[:ns] = x0.ravel()
        if qp.row_stroke is not None:
            ax += self._leg_values(bar, x0)
        axv = np.concatenate([a.ravel() for a in ax])
        return np.where(axv == 0.0, 1e-12, axv)[qp.ax_order]

    def _leg_values(self, bar: np.ndarray, x0: np.ndarray) -> list:
        """Stroke and leg-rate bounds (into l/u) and the Jacobian entries of the stroke, leg-speed
        and leg acceleration / jerk rows (about ``bar`` (N, nc, 3); the measured ``x0`` at k = 0)."""
        qp, N = self.qp, self.N
        S = np.concatenate([x0[None], bar])                        # (N + 1, nc, 3): k = 0..N
        pva = np.zeros((3, N + 1, 4))
        for jc, i in qp.pos_cols:
            pva[:, :, jc] = S[:, i, :].T
        L, J = pose_legs_and_jacobian(self.geometry, *pva[0].T)
        jcols = [jc for jc, _ in qp.pos_cols]
        ci = np.array([i for _, i in qp.pos_cols])
        J0 = J[:, :, jcols]                                        # (N + 1, 6, npos)
        Jc, p = J0[1:], pva[0, 1:]
        base = np.einsum("nij,nj->ni", Jc, p[:, jcols]) - L[1:]
        rs = qp.row_stroke
        ks, kv = STROKE_ROW_SCALE, SPEED_ROW_SCALE
        qp.l[rs:rs + 6 * N] = ((qp.leg_lo + base) * ks).ravel()
        qp.u[rs:rs + 6 * N] = ((qp.leg_hi + base) * ks).ravel()
        d = [qp.dsc[3 * ci + j] for j in range(3)]
        out = [Jc * (d[0] * ks), Jc * (d[1] * kv), Jc[:-1] * (d[1] * kv), Jc[:-1] * (self.dt / 2 * kv) * d[2]]
        if qp.row_leg_accel is not None:
            out += self._leg_rate_values(J0, pva, d[2])
        return out

    def _leg_rate_values(self, J0: np.ndarray, pva: np.ndarray, d_acc: np.ndarray) -> list:
        """Bounds of the leg acceleration and leg-jerk rows (into l/u) and their entries: L'' = J a + c
        with J (N + 1, 6, npos) and the velocity product c at k = 0..N (``pva``: (value, rate,
        acceleration) x (N + 1, 4) of the pose coordinates) frozen; the rows hold J a."""
        qp, N, ka = self.qp, self.N, ACCEL_ROW_SCALE
        c = np.stack(leg_acceleration_terms(self.geometry, pva[0].T, pva[1].T, np.zeros((4, N + 1))), axis=1)
        ra, rj = qp.row_leg_accel, qp.row_leg_accel + 6 * N
        qp.l[ra:rj] = ((-qp.leg_accel - c[1:]) * ka).ravel()
        qp.u[ra:rj] = ((qp.leg_accel - c[1:]) * ka).ravel()
        dc, step = c[1:] - c[:-1], qp.leg_jerk * self.dt
        qp.l[rj:rj + 6 * N] = ((-step - dc) * ka).ravel()
        qp.u[rj:rj + 6 * N] = ((step - dc) * ka).ravel()
        Ja = J0 * (d_acc * ka)
        return [Ja[1:], Ja[1:], -Ja[:-1]]

    def _admissible(self, x0: np.ndarray, u0: np.ndarray) -> np.ndarray:
        """The jerks (one per coordinate) clipped so each next state keeps the true caps (value,
        rate, acceleration; a tilt's next middle Bernstein rate too) and the jerk caps."""
        c = x0 @ self.Ad.T                                       # (nc, 3) next state at zero jerk
        b = np.asarray(self.Bd, float)
        h2 = self.dt / 2
        c = np.concatenate([c, (c[:, 1] + c[:, 2] * h2)[:, None]], axis=1)
        b = np.append(b, b[1] + b[2] * h2)
        with np.errstate(invalid="ignore"):                      # inf caps give +-inf bounds
            a1, a2 = (-self._caps4 - c) / b, (self._caps4 - c) / b
        lo = np.maximum(-self.max_jerk, np.max(np.minimum(a1, a2), axis=1))
        hi = np.minimum(self.max_jerk, np.min(np.maximum(a1, a2), axis=1))
        bad = lo > hi                                            # no jerk keeps every cap: the one
        lo2, hi2 = np.where(bad, np.minimum(lo, hi), lo), np.where(bad, np.maximum(lo, hi), hi)   # violating least
        u = np.clip(u0, lo2, hi2)
        for i in self._tilt_idx:           # a tilt's rate cap within the period and ahead (the tilt MPC's rule)
            if not bad[i]:
                u[i] = brake_ahead(float(u[i]), float(lo[i]), float(hi[i]), x0[i], c[i], b, self._rate_inside[i],
                                   float(self.max_jerk[i]), self.dt)
        for i in self._stop_idx:           # a translation's cap within the period and ahead (stop_ahead)
            if not bad[i]:
                u[i] = stop_ahead(float(u[i]), float(lo[i]), float(hi[i]), x0[i], c[i], b, self._value_inside[i],
                                  float(self._caps4[i, 2]), float(self.max_jerk[i]), self.dt)
        return u

    def _rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Primal vector of the plan that applies jerks ``U`` (N, nc) from ``x0`` (nc, 3)."""
        qp, N = self.qp, self.N
        z = np.zeros(qp.nz)
        X = np.stack([(qp.Sx @ x0[i] + qp.Su @ U[:, i]).reshape(N + 1, 3) for i in range(self.nc)], axis=1)
        z[:qp.nx] = X.ravel()
        z[qp.iu:qp.iu + self.nc * N] = U.ravel()
        fx, fy, _ = rigid_body_cue(*cue_states(self.coords, X[1:]).T, self.head_height)
        for c_i, ch in enumerate(qp.channels):
            z[qp.iy + c_i * N:qp.iy + (c_i + 1) * N] = fy if ch == "lat" else fx
        return z

    def _shifted(self, z: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """The previous plan moved one period on (last jerks 0), re-rolled from ``x0``."""
        qp, N = self.qp, self.N
        U = z[qp.iu:qp.iu + self.nc * N].reshape(N, self.nc)
        return self._rollout(x0, np.concatenate([U[1:], np.zeros((1, self.nc))]))

    def _shift_dual(self, y: np.ndarray) -> np.ndarray:
        out = y.copy()
        for start, w, n in self.qp.blocks:
            out[start:start + w * (n - 1)] = y[start + w:start + w * n]
        return out


def _cubic_max(v: float, a: float, u: float, h: float) -> float:
    """max over s in [0, h] of v s + a s^2 / 2 + u s^3 / 6: the ends and where the rate
    v + a s + u s^2 / 2 is 0 (the quadratic's roots in the cancellation-free form, and -v / a,
    which a jerk of round-off size, u ~ 1e-16, would otherwise lose)."""
    cands = [0.0, h]
    if a != 0.0:
        cands.append(-v / a)
    if u != 0.0:
        disc = a * a - 2.0 * u * v
        if disc >= 0.0:
            qq = -0.5 * (a + math.copysign(math.sqrt(disc), a))
            cands.append(qq / (u / 2))
            if qq != 0.0:
                cands.append(v / qq)
    return max(v * s + a * s * s / 2 + u * s ** 3 / 6 for s in cands if 0.0 <= s <= h)


def excursion(v: float, a: float, amax: float, jm: float, h: float) -> float:
    """[m] How much further in +direction a translation at rate ``v`` [m/s] and acceleration
    ``a`` [m/s^2] travels when braked as a controller holding its jerk over periods of ``h`` [s]
    can: each period u = max(-jm, (-amax - a) / h) (the acceleration to -amax as fast as the jerk
    cap ``jm`` allows, never past it), until the rate is <= 0 and the acceleration too (from
    then on it moves back).  The peak within each period is exact (:func:`_cubic_max`); the brake
    ends within the time :func:`_excursion_bound` allows (its value if it did not)."""
    V, T = _brake_reach(v, a, amax, jm, h)
    q, top = 0.0, 0.0
    for _ in range(int(min((T + V / amax) / h, 1e5)) + 3):
        if v <= 0.0 and a <= 0.0:
            return top
        u = max(-jm, (-amax - a) / h)
        top = max(top, q + _cubic_max(v, a, u, h))
        q, v, a = q + v * h + a * h * h / 2 + u * h ** 3 / 6, v + a * h + u * h * h / 2, a + u * h
    return V * T + V * V / (2.0 * amax)


def _brake_reach(v: float, a: float, amax: float, jm: float, h: float) -> tuple[float, float]:
    """(V, T) of the brake of :func:`excursion`: its rate never exceeds V = v+ + a+^2 / (2 jm) + a+ h
    [m/s], and it reaches -amax within T = (a+ + amax) / jm + 2 h [s] (it stops V / amax later)."""
    vp, ap = max(v, 0.0), max(a, 0.0)
    return vp + ap * ap / (2.0 * jm) + ap * h, (ap + amax) / jm + 2.0 * h


def _excursion_bound(v: float, a: float, amax: float, jm: float, h: float) -> float:
    """[m] An upper bound of :func:`excursion` in closed form (most steps are far from the cap):
    V T while the brake builds up, then V^2 / (2 amax) (:func:`_brake_reach`)."""
    V, T = _brake_reach(v, a, amax, jm, h)
    return V * T + V * V / (2.0 * amax)


def stop_ahead(u: float, lo: float, hi: float, x0, c, b, qcap: float, amax: float, jm: float, dt: float) -> float:
    """The jerk ``u`` within [lo, hi] moved (least) so that a translation stays within +-``qcap``
    [m] over the period and can still stop inside it afterwards under its acceleration and jerk
    caps, held over periods of ``dt`` (:func:`excursion` from the next state (c + b u)).  The next
    state's value, rate and acceleration grow with u and so does each extreme: the admissible bound
    is bisected (:func:`tiltmpc.methods.osqp_mpc.keep_within`, as for a tilt's rate).  Where no
    jerk in [lo, hi] can (a state already past the cap, or unable to stop before it), the hardest
    brake toward the inside.  A plan OSQP met only to
    its tolerance may otherwise run past the cap where the jerk-limited brake cannot catch it."""
    q0, v0, a0 = (float(x) for x in x0)

    def extreme(w, sign):
        """The highest (sign > 0) / lowest value within the period and while braking after it."""
        q, v, a = sign * (c[0] + b[0] * w), sign * (c[1] + b[1] * w), sign * (c[2] + b[2] * w)
        inside = sign * q0 + _cubic_max(sign * v0, sign * a0, sign * w, dt)
        ahead = q + _excursion_bound(v, a, amax, jm, dt)
        if ahead > qcap:
            ahead = q + excursion(v, a, amax, jm, dt)
        return sign * max(inside, ahead)

    up = extreme(u, 1.0) > qcap
    if not up and extreme(u, -1.0) >= -qcap:
        return u
    if up and extreme(lo, 1.0) > qcap:        # no jerk stops it inside: the hardest brake
        return lo
    if not up and extreme(hi, -1.0) < -qcap:
        return hi
    return keep_within(u, lo, hi, extreme, qcap, 24)


def build_pose_mpc(problem: Problem, config: MpcConfig | None = None) -> PoseMpcController:
    """The pose MPC of ``problem``: its active coordinates, limits, platform, head height, the
    channel weights (settings.lateral_weight / longitudinal_weight) and the leg acceleration and
    jerk caps (settings.leg_accel_jerk_caps, as the pose free form); a one-channel pitch problem's
    channel is the longitudinal one."""
    from tiltmpc.methods.pose_fit import active_coordinates

    cfg = config if config is not None else config_from_problem(problem)
    st = problem.settings
    return PoseMpcController(cfg, active_coordinates(problem), problem.limits, problem.platform, problem.head_height,
                             problem.two_channel, (st.lateral_weight, st.longitudinal_weight),
                             st.leg_accel_jerk_caps, problem.axis)
