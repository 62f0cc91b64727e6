"""The tilt MPC's quadratic program: its configuration and its matrices, built once (no solver here).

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

    min  h sum_k [ w_cue c_k (y_k - a_ref_k)^2 + w_rate omega_k^2 + w_accel alpha_k^2 + w_jerk u_k^2
                   + w_rate_excess s_k^2 ]
         + w_wash_tilt theta_N^2 + w_wash_rate omega_N^2 + w_wash_accel alpha_N^2   (terminal washout)
    s.t. x_0 = measured state, dynamics, the cue rows above,
         |theta| <= max_tilt, |omega| <= max_rate, |alpha| <= max_accel, |u| <= max_jerk
         (caps shrunk by cap_margin), |omega_k + h alpha_k / 2| <= max_rate (the rate between
         instants, see below),
         leg_min + margin <= L_i(theta_bar_k) + L_i'(theta_bar_k) (theta_k - theta_bar_k) <= leg_max - margin

``c_k`` (:meth:`MpcConfig.cue_weights`) is 1 unless ``forecast_discount_s`` > 0: then the predicted
part of the horizon (past the preview) weighs less the farther out it lies.

Canal threshold (when ``w_rate_excess`` > 0): slacks ``s_1..s_N`` [rad/s] with ``s_k >= 0`` and
``|omega_k| - s_k <= rate_threshold`` (the semicircular canals' rotation threshold, 3 deg/s), so
only the rate *above* the threshold costs; the hard rate cap stays the problem's ``max_rate``.
It damps what the cue cannot see: with ``y = g theta + r alpha`` the motion
``theta'' = -(g / r) theta`` renders no cue, so without it a step can leave the tilt ringing at
sqrt(g / r) near the rate cap, perceived, and caught at the wrong phase by the next manoeuvre.

The cue output ``y`` is a variable so that ``P`` never changes: a step
(:class:`tiltmpc.methods.osqp_mpc.MpcController`) updates ``q`` (reference),
``l``/``u`` (state, offsets, stroke bounds) and the linearisation values in ``A``
(at the positions :class:`MpcQp` records; the sparsity is fixed at build).
Variables are normalised (``MpcQp.dsc``) because ADMM needs it.

When ``limits.max_jerk`` is None the jerk cap defaults to ``max_accel / 0.1 s``
(the acceleration cap reached in 0.1 s).  Preview: ``"full"`` (the whole signal
is known, a replayed library), a preview time in seconds (known up to
``t + preview``) or ``"none"`` (known up to now — a live driver); past what is
known the reference is continued by ``config.predictor`` (:mod:`tiltmpc.methods.predict`:
the last value held, decayed, a damped trend or an AR model).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from tiltmpc.errors import ProblemError, SolverError
from tiltmpc.methods.predict import Predictor
from tiltmpc.model.geometry import PlatformGeometry, leg_lengths_and_slopes, tilt_leg_terms
from tiltmpc.problem import MPC_RATE_RANGE_HZ
from tiltmpc.units import G
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.problem import Limits
    from tiltmpc.problem import Problem

DEFAULT_JERK_TIME = 0.1      # [s] default jerk cap = max_accel / DEFAULT_JERK_TIME


#: [s] the default discount of predicted cue errors with translation (MpcConfig.cue_weights): the
#: sway/surge's velocity change over a horizon must cancel (it ends nearly at rest), so a plan that
#: trusts a forecast far out spends it against the error now to render the forecast later - which
#: never comes; chosen on bench_causal.py's held-out manoeuvres (the sweep in bench_pose_mpc.py)
FORECAST_DISCOUNT_S = 1.0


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
    # the pose MPC's translations at the horizon's end: a plan that cannot stop its sway/surge
    # within the horizon may leave the next step no plan that keeps the legs in the stroke
    w_wash_translation: float = 1e-2         # [1/m^2] toward home
    w_wash_translation_rate: float = 10.0    # [1/(m/s)^2] nearly at rest (see pose_mpc_qp)
    w_wash_translation_accel: float = 1e-5   # [1/(m/s^2)^2]
    w_rate_excess: float = 0.0       # [1/(rad/s)^2 /s] rate above rate_threshold (0: no slack block)
    rate_threshold: float = math.radians(3.0)   # [rad/s] canal rotation threshold of that penalty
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
    forecast_limit: float = math.inf     # [m/s^2] predicted references clipped to +- this (mpc.preview_window)
    forecast_discount_s: float = 0.0     # [s] predicted cue errors weigh less the farther out (cue_weights); 0: off
    forecast_floor: float = 0.5          # the weight they tend to (cue_weights)

    def __post_init__(self):
        lo, hi = MPC_RATE_RANGE_HZ
        if not (math.isfinite(self.rate_hz) and lo <= self.rate_hz <= hi):
            raise ProblemError(f"settings.mpc_rate_hz = {self.rate_hz!r} Hz must lie in [{lo:g}, {hi:g}] Hz")
        if not (math.isfinite(self.horizon_s) and self.horizon_s > 0):
            raise ProblemError(f"settings.mpc_horizon_s = {self.horizon_s!r} s must be > 0 s")
        n = self.steps
        if not 2 <= n <= 5000:
            raise ProblemError(f"MPC horizon {self.horizon_s} s at {self.rate_hz} Hz gives {n} steps; "
                               "need 2..5000 (change mpc_horizon_s or mpc_rate_hz)")
        if not (self.preview_s >= 0):
            raise ProblemError(f"MPC preview = {self.preview_s!r} s must be >= 0 s, 'full' or 'none'")
        for key in ("w_cue", "w_jerk", "w_rate", "w_accel", "w_wash_tilt", "w_wash_rate", "w_wash_accel",
                    "w_wash_translation", "w_wash_translation_rate", "w_wash_translation_accel",
                    "stroke_margin", "cap_margin", "w_rate_excess", "rate_threshold", "forecast_discount_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ProblemError(f"MPC {key} = {v!r} must be a finite number >= 0")
        if not (0.0 <= self.forecast_floor <= 1.0):
            raise ProblemError(f"MPC forecast_floor = {self.forecast_floor!r} must lie in [0, 1]")
        if not (self.forecast_limit > 0):
            raise ProblemError(f"MPC forecast_limit = {self.forecast_limit!r} m/s^2 must be > 0 (inf: no clip)")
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

    def cue_weights(self) -> np.ndarray:
        """(N,) factors of the cue error's weight at k = 1..N: 1 where the reference is known, and
        past the preview ``f + (1 - f) exp(-(tau - preview_s) / forecast_discount_s)``
        (f = ``forecast_floor``; all 1 when ``forecast_discount_s`` is 0)."""
        if self.forecast_discount_s <= 0:
            return np.ones(self.steps)
        tau = self.dt * np.arange(1, self.steps + 1)
        past = np.maximum(tau - self.preview_s, 0.0)
        return self.forecast_floor + (1.0 - self.forecast_floor) * np.exp(-past / self.forecast_discount_s)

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


def sustained_cue(problem: Problem) -> float:
    """[m/s^2] The largest cue a tilt holds, g sin(theta_max), theta_max the tilt cap or the stroke's
    pure-tilt range when smaller (the larger of the channels' axes, an outer bound on two channels):
    translation only lends a transient onset."""
    axes = ("roll", "pitch") if problem.two_channel else (problem.axis,)
    reach = max(max(-lo, hi) for lo, hi in (problem.platform.tilt_range(ax) for ax in axes))
    return G * math.sin(min(problem.limits.max_tilt, reach))


def config_from_problem(problem: Problem, **overrides) -> MpcConfig:
    """MpcConfig from a Problem's settings (mpc_horizon_s, mpc_rate_hz, mpc_preview, and
    jerk_weight when > 0: the free-form fit's regularisation, so both weigh jerk alike)."""
    s = problem.settings
    kw = dict(horizon_s=float(s.mpc_horizon_s), rate_hz=float(s.mpc_rate_hz),
              preview_s=parse_preview(s.mpc_preview))
    if s.jerk_weight > 0:
        kw["w_jerk"] = float(s.jerk_weight)
    tau = None if s.mpc_predictor_tau_s is None else float(s.mpc_predictor_tau_s)
    kw["predictor"] = Predictor(kind=s.mpc_predictor, tau_s=tau)
    # both only with translation: they act on what its velocity budget trades (FORECAST_DISCOUNT_S);
    # on tilt alone the clip measured -2 .. +4 % (benchmarks/RESULTS.md pose MPC notes), so not used
    translation = s.motion == "tilt+translation"
    kw["forecast_limit"] = sustained_cue(problem) if translation else math.inf
    d = s.mpc_forecast_discount_s
    kw["forecast_discount_s"] = float(d) if d is not None else (FORECAST_DISCOUNT_S if translation else 0.0)
    kw.update(overrides)
    return MpcConfig(**kw)


def discrete_model(h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact (A, B) of the triple integrator with jerk held over ``h`` seconds."""
    A = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    B = np.array([h ** 3 / 6, h * h / 2, h])
    return A, B


class _Triplets:
    """COO triplets of the constraint matrix, appended block by block."""

    def __init__(self):
        self.rows, self.cols, self.vals, self.n = [], [], [], 0

    def add(self, r, c, v) -> np.ndarray:
        """Append entries (broadcast); return their entry ids in order."""
        r, c, v = np.broadcast_arrays(np.asarray(r), np.asarray(c), np.asarray(v, float))
        self.rows.append(r.ravel())
        self.cols.append(c.ravel())
        self.vals.append(v.ravel())
        self.n += r.size
        return np.arange(self.n - r.size, self.n)


@dataclass
class MpcQp:
    """The QP of one horizon, built once: scaled matrices and vectors, and where a step writes.

    Layout of ``z`` (``nz`` variables): states x_0..x_N from 0 (``nx`` = 3 (N + 1)), jerks from
    ``iu``, cue outputs from ``iy``, rate-excess slacks s_1..s_N from ``i_slack`` (when
    ``w_rate_excess`` > 0).  Rows: x_0 (3), dynamics (3 N), cue outputs from ``row_out`` (N), then
    when constrained the state/jerk/mid-rate boxes from ``row_box`` and the stroke rows from
    ``row_stroke`` (6 N), then the slack rows (3 N).  ``blocks`` lists (first row, rows per step, steps) for
    the dual warm start's shift.  ``cue_pos``/``stroke_pos`` are the positions in ``A.data`` of
    the linearisation entries a step updates (``ax_order``/``ax_idx`` sort them for OSQP)."""

    N: int
    dt: float
    max_jerk: float               # [rad/s^3]
    Ad: np.ndarray
    Bd: np.ndarray
    Sx: np.ndarray                # (x_0..x_N) = Sx x_0 + Su (u_0..u_{N-1})
    Su: np.ndarray
    nx: int
    iu: int
    iy: int
    nz: int
    m: int
    row_out: int
    row_box: int | None
    row_stroke: int | None
    blocks: list
    A: sp.csc_matrix              # in the scaled variables z / dsc
    P: sp.csc_matrix
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    dsc: np.ndarray               # variable scale: z = dsc * z_scaled
    cue_pos: np.ndarray
    stroke_pos: np.ndarray | None
    ax_order: np.ndarray
    ax_idx: np.ndarray
    next_lo: np.ndarray | None    # true caps of the next state (theta, omega, alpha)
    next_hi: np.ndarray | None
    leg_terms: tuple | None
    leg_lo: float | None          # [m] stroke bounds with the margin
    leg_hi: float | None
    i_slack: int | None = None    # first slack variable (None: no canal-threshold block)


def prediction_matrices(Ad, Bd, N: int) -> tuple[np.ndarray, np.ndarray]:
    """(Sx, Su) with (x_0..x_N) = Sx x_0 + Su (u_0..u_{N-1})."""
    Sx = np.zeros((3 * (N + 1), 3))
    Su = np.zeros((3 * (N + 1), N))
    Sx[:3] = np.eye(3)
    for k in range(N):
        Sx[3 * k + 3:3 * k + 6] = Ad @ Sx[3 * k:3 * k + 3]
        Su[3 * k + 3:3 * k + 6] = Ad @ Su[3 * k:3 * k + 3]
        Su[3 * k + 3:3 * k + 6, k] = Bd
    return Sx, Su


def _dynamics_and_cue(tr: _Triplets, Ad, Bd, N: int, iu: int, iy: int, r: float):
    """x_0 = measured, x_{k+1} - A x_k - B u_k = 0, y_k - c_k theta_k - r alpha_k = d_k;
    returns (first cue row, ids of the c_k entries)."""
    K, K1 = np.arange(N), np.arange(1, N + 1)
    tr.add(np.arange(3), np.arange(3), 1.0)
    for j in range(3):
        rj = 3 + 3 * K + j
        tr.add(rj, 3 * (K + 1) + j, 1.0)
        for i in range(3):
            if Ad[j, i] != 0.0:
                tr.add(rj, 3 * K + i, -Ad[j, i])
        tr.add(rj, iu + K, -Bd[j])
    row = 3 + 3 * N
    ro = row + K1 - 1
    tr.add(ro, iy + K1 - 1, 1.0)
    cue_ids = tr.add(ro, 3 * K1, -G)
    tr.add(ro, 3 * K1 + 2, -r)
    return row, cue_ids


def _boxes(tr: _Triplets, row: int, N: int, iu: int, h: float, caps, max_jerk: float) -> np.ndarray:
    """State boxes (k = 1..N), the jerk box, and the rate between instants: omega is quadratic
    on each period, inside the hull of its Bernstein coefficients (omega_k, omega_k + h
    alpha_k / 2, omega_k+1), so capping the middle one caps the rate everywhere (k = 0 is fixed
    by the measured state: skipped).  Returns the lower bounds (the upper are their negatives)."""
    K, K1, Km = np.arange(N), np.arange(1, N + 1), np.arange(1, N)
    for j in range(3):
        tr.add(row + 3 * (K1 - 1) + j, 3 * K1 + j, 1.0)
    tr.add(row + 3 * N + K, iu + K, 1.0)
    tr.add(row + 4 * N + Km - 1, 3 * Km + 1, 1.0)
    tr.add(row + 4 * N + Km - 1, 3 * Km + 2, h / 2)
    return -np.concatenate([np.tile(caps, N), np.full(N, max_jerk), np.full(N - 1, caps[1])])


def _rate_excess(tr: _Triplets, row: int, N: int, i_slack: int, threshold: float):
    """Rows omega_k - s_k <= thr, omega_k + s_k >= -thr, s_k >= 0 (k = 1..N): s_k >= |omega_k| - thr;
    returns their (lower, upper) bounds."""
    K1 = np.arange(1, N + 1)
    tr.add(row + K1 - 1, 3 * K1 + 1, 1.0)
    tr.add(row + K1 - 1, i_slack + K1 - 1, -1.0)
    tr.add(row + N + K1 - 1, 3 * K1 + 1, 1.0)
    tr.add(row + N + K1 - 1, i_slack + K1 - 1, 1.0)
    tr.add(row + 2 * N + K1 - 1, i_slack + K1 - 1, 1.0)
    inf = np.full(N, np.inf)
    lo = np.concatenate([-inf, np.full(N, -threshold), np.zeros(N)])
    hi = np.concatenate([np.full(N, threshold), inf, inf])
    return lo, hi


def _scaled(tr: _Triplets, m: int, nz: int, dsc: np.ndarray):
    """(A in the scaled variables, position in A.data of every entry id)."""
    rows, cols, vals = np.concatenate(tr.rows), np.concatenate(tr.cols), np.concatenate(tr.vals)
    ids = np.arange(1, len(vals) + 1, dtype=float)
    A_ids = sp.csc_matrix((ids, (rows, cols)), shape=(m, nz))
    A_ids.sort_indices()
    if A_ids.nnz != len(vals):
        raise SolverError("MPC constraint matrix has duplicate entries (internal error)", "build")
    order = A_ids.data.astype(np.int64) - 1
    pos = np.empty(len(vals), dtype=np.int64)
    pos[order] = np.arange(len(vals))
    vals_sc = vals * dsc[cols]
    return sp.csc_matrix((vals_sc[order], A_ids.indices, A_ids.indptr), shape=(m, nz)), pos


def _variable_scale(nz: int, nx: int, iu: int, N: int, limits: Limits, h: float) -> np.ndarray:
    """ADMM converges only in normalised units: tilt and acceleration by their caps, rate and
    jerk by what one period at the acceleration cap does (max_accel h, max_accel / h), which
    balances the dynamics rows at any rate (tested: fewer OSQP iterations at 20 and 100 Hz than
    scaling every variable by its own cap)."""
    dsc = np.ones(nz)
    dsc[0:nx:3] = limits.max_tilt
    dsc[1:nx:3] = limits.max_accel * h
    dsc[2:nx:3] = limits.max_accel
    dsc[iu:iu + N] = limits.max_accel / h
    dsc[iu + 2 * N:] = limits.max_accel * h          # rate-excess slacks, like the rates
    return dsc


def _cost(config: MpcConfig, nz: int, nx: int, iu: int, iy: int, N: int, h: float, dsc) -> sp.csc_matrix:
    """P of the cost 1/2 z' P z + q' z in the scaled variables (diagonal)."""
    pdiag = np.zeros(nz)
    pdiag[iu:iu + N] = 2 * h * config.w_jerk
    pdiag[iy:iy + N] = 2 * h * config.w_cue * config.cue_weights()
    pdiag[3 + 1:nx:3] += 2 * h * config.w_rate
    pdiag[3 + 2:nx:3] += 2 * h * config.w_accel
    pdiag[3 * N:3 * N + 3] += 2 * np.array([config.w_wash_tilt, config.w_wash_rate, config.w_wash_accel])
    if nz > iy + N:
        pdiag[iy + N:iy + 2 * N] = 2 * h * config.w_rate_excess
    pdiag *= dsc ** 2
    nzp = np.flatnonzero(pdiag)
    return sp.csc_matrix((pdiag[nzp], (nzp, nzp)), shape=(nz, nz))


def tilt_jerk_cap(limits: Limits) -> float:
    """The tilt's jerk cap [rad/s^3]: ``limits.max_jerk``, by default max_accel / DEFAULT_JERK_TIME."""
    return limits.max_jerk if limits.max_jerk is not None else limits.max_accel / DEFAULT_JERK_TIME


def build_qp(config: MpcConfig, limits: Limits, geometry: PlatformGeometry | None, axis: str, r: float) -> MpcQp:
    """The QP of the module doc for ``limits`` (a :class:`tiltmpc.problem.Limits`), the stroke
    of ``geometry`` along ``axis`` and the cue lever ``r`` [m]."""
    N, h = config.steps, config.dt
    max_jerk = tilt_jerk_cap(limits)
    Ad, Bd = discrete_model(h)
    Sx, Su = prediction_matrices(Ad, Bd, N)
    nx = 3 * (N + 1)
    iu, iy, nz = nx, nx + N, nx + 2 * N
    i_slack = nz if config.w_rate_excess > 0 else None
    nz += N if i_slack is not None else 0
    tr = _Triplets()
    row_out, cue_ids = _dynamics_and_cue(tr, Ad, Bd, N, iu, iy, float(r))
    row = row_out + N
    blocks = [(3, 3, N), (row_out, 1, N)]
    row_box = row_stroke = stroke_ids = next_lo = next_hi = leg_terms = leg_lo = leg_hi = None
    lo_box = np.zeros(0)
    if config.constrained:
        row_box = row
        blocks += [(row, 3, N), (row + 3 * N, 1, N), (row + 4 * N, 1, N - 1)]
        # the joint cones over the whole horizon (the stroke has its leg rows; a rig whose cones bind
        # first reached them between the next-state boxes)
        cone = min(-geometry.cone_tilt_range(axis)[0], geometry.cone_tilt_range(axis)[1]) if geometry is not None else np.inf
        caps = np.array([min(limits.max_tilt, cone), limits.max_rate, limits.max_accel]) * (1.0 - config.cap_margin)
        lo_t, hi_t = geometry.tilt_range(axis) if geometry is not None else (-np.inf, np.inf)
        next_lo = np.array([max(-limits.max_tilt, lo_t), -limits.max_rate, -limits.max_accel])
        next_hi = np.array([min(limits.max_tilt, hi_t), limits.max_rate, limits.max_accel])
        lo_box = _boxes(tr, row, N, iu, h, caps, max_jerk)
        row += 5 * N - 1
        if config.stroke:
            row_stroke = row
            blocks.append((row, 6, N))
            leg_terms = tilt_leg_terms(geometry, axis)
            leg_lo, leg_hi = geometry.leg_min + config.stroke_margin, geometry.leg_max - config.stroke_margin
            _, s0 = leg_lengths_and_slopes(geometry, np.zeros(1), axis, leg_terms)
            s0 = np.where(s0 == 0.0, 1e-12, s0)                        # keep the entry structural
            K1 = np.arange(1, N + 1)
            stroke_ids = tr.add(row + 6 * (K1[:, None] - 1) + np.arange(6), 3 * K1[:, None], s0)
            row += 6 * N
    if i_slack is not None:
        row_slack = row
        blocks += [(row, 1, N), (row + N, 1, N), (row + 2 * N, 1, N)]
        slack_lo, slack_hi = _rate_excess(tr, row, N, i_slack, config.rate_threshold)
        row += 3 * N
    dsc = _variable_scale(nz, nx, iu, N, limits, h)
    A, pos = _scaled(tr, row, nz, dsc)
    cue_pos = pos[cue_ids]
    stroke_pos = pos[stroke_ids] if stroke_ids is not None else None
    var_pos = np.concatenate([cue_pos] + ([stroke_pos] if stroke_pos is not None else []))
    ax_order = np.argsort(var_pos)
    l, u = np.zeros(row), np.zeros(row)
    if config.constrained:
        l[row_box:row_box + lo_box.size] = lo_box
        u[row_box:row_box + lo_box.size] = -lo_box
    if i_slack is not None:
        l[row_slack:row_slack + 3 * N], u[row_slack:row_slack + 3 * N] = slack_lo, slack_hi
    return MpcQp(N=N, dt=h, max_jerk=max_jerk, Ad=Ad, Bd=Bd, Sx=Sx, Su=Su, nx=nx, iu=iu, iy=iy, nz=nz, m=row,
                 row_out=row_out, row_box=row_box, row_stroke=row_stroke, blocks=blocks, A=A,
                 P=_cost(config, nz, nx, iu, iy, N, h, dsc), q=np.zeros(nz), l=l, u=u, dsc=dsc,
                 cue_pos=cue_pos, stroke_pos=stroke_pos, ax_order=ax_order, ax_idx=var_pos[ax_order],
                 next_lo=next_lo, next_hi=next_hi, leg_terms=leg_terms, leg_lo=leg_lo, leg_hi=leg_hi,
                 i_slack=i_slack)
