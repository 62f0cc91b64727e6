"""The pose free form's data, free of casadi (the transcription is in :mod:`tiltmpc.methods.casadi_nlp`).

Coordinates: roll renders the lateral channel, pitch the longitudinal one (when the signal has
it); ``motion = "tilt+translation"`` adds sway (lateral) and surge (longitudinal).  A one-channel
problem with ``axis = "pitch"`` has the longitudinal channel only: pitch (and surge) render it.  Each active
coordinate q is a jerk-driven triple integrator on the signal's grid (exact discretisation,
piecewise-constant jerk u_k)::

    q_k+1 = q_k + v_k h + a_k h^2/2 + u_k h^3/6,  v_k+1 = v_k + a_k h + u_k h^2/2,  a_k+1 = a_k + u_k h

Constraints (exactly these; leg acceleration and jerk belong to the execution stage): per tilt
axis |q| <= max_tilt, |v| <= max_rate at the samples and between them (the rate's middle
Bernstein point v_k + a_k h/2), |a| <= max_accel, |u| <= max_jerk when set; per translation
axis |a| <= the platform's max_linear_accel (and, when set, |u| <= ``[limits] max_linear_jerk_m_s3``
and |q| <= ``[limits] max_translation_m``); every leg's exact length of the full pose within
the stroke at every sample and |L_i(t_k+1) - L_i(t_k)| <= max_leg_speed h between samples;
start at home at rest; with ``end_at_home`` also end there.

Leg acceleration and jerk (``[settings] leg_accel_jerk_caps = true``, the default): the execution
stage runs every leg jerk-limited under the platform file's ``max_leg_accel_m_s2`` and
``max_leg_jerk_m_s3``; a fit that asks for more is rendered late (the sway's onsets, whose cue is
y'' itself, by tens of mg).  So the fit keeps them too, exactly at the samples::

    |L_i''(t_k)| <= 0.98 max_leg_accel,   |L_i''(t_k+1) - L_i''(t_k)| <= 0.98 max_leg_jerk h,
    |L_i(t_k+1) - L_i(t_k)| <= 0.98 max_leg_speed h
    L_i'' = J_i(q) q'' + q'^T H_i(q) q'   (J, H: gradient and Hessian of the exact leg length)

(the second row is the mean leg jerk over the interval; the 2 % margin, :data:`LEG_RATE_MARGIN`,
also on the leg-speed rows, keeps the continuous motion between samples within the caps, so Ruckig
follows it without lag;
no row where the pose is held at home at rest).  They are generated where needed: the fit is
solved with the rows of the samples that exceed them (first none), re-solved from its solution
with more rows until no sample does (:func:`leg_rate_excess`) — the optimum of the full row set,
at the cost of the unconstrained one where the caps do not bind.  ``leg_accel_jerk_caps = false`` drops them: the free form then has exactly the issue's constraint set above, the one an independent
transcription without the execution stage's caps reproduces.  Objective::

    (w_lat sum (f_y - a_lat)^2 + w_long sum (f_x - a_long)^2 + w_j sum u^2) h / T

with f the rigid-body cue of :mod:`tiltmpc.model.pose`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tiltmpc.model.pose import COORDINATES, PoseTrajectory
from tiltmpc.problem import Problem
from tiltmpc.units import G

TILTS = ("roll", "pitch")
MARGIN = 1 - 1e-6      # caps are met from inside, so round-off never reads as a violation
LEG_STEP_MARGIN_M = 5e-8   # [m] absolute margin of the leg-length steps (see pose_bounds)
# the leg acceleration and jerk rows hold at the samples and on interval means; between samples the
# continuous values exceed them by O(jerk change x h) (0.2 % at 50 Hz), and a reference over Ruckig's
# caps is tracked late (12 mm on the double lane change): the fit keeps 98 % of each cap
LEG_RATE_MARGIN = 0.98


def active_coordinates(problem: Problem) -> tuple[str, ...]:
    """The coordinates the fit moves, in :data:`tiltmpc.model.pose.COORDINATES` order."""
    lat, long = problem.axis == "roll", problem.two_channel or problem.axis == "pitch"
    trans = problem.settings.motion == "tilt+translation"
    on = {"roll": lat, "pitch": long, "surge": long and trans, "sway": lat and trans}
    return tuple(c for c in COORDINATES if on[c])


def references(problem: Problem) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(lateral, longitudinal) references [m/s^2] on the signal's grid, None where absent (a
    one-channel pitch problem's signal is the longitudinal one)."""
    if problem.axis == "pitch":
        return None, problem.signal.a
    return problem.signal.a, problem.signal.a_long


def leg_rate_caps(problem: Problem) -> tuple[float, float] | None:
    """(max leg acceleration [m/s^2], max leg jerk [m/s^3]) the fit keeps (the platform file's), or
    None when ``leg_accel_jerk_caps`` is off (module doc)."""
    geo = problem.platform
    return (geo.max_leg_accel, geo.max_leg_jerk) if problem.settings.leg_accel_jerk_caps else None


LEG_ROW_WINDOW = 5          # samples either side of a leg-rate excess that get rows (constraint generation)


def leg_row_sets(problem: Problem, rows) -> tuple[np.ndarray, np.ndarray]:
    """(samples with a leg-acceleration row, intervals with a leg-jerk row) of the sample set ``rows``
    (None: every sample but the rest ones at home): the intervals touching those samples."""
    N = problem.signal.t.size
    end = N - 1 if problem.settings.end_at_home else N
    S = np.arange(1, end) if rows is None else np.asarray(sorted(rows), int)
    J = np.unique(np.concatenate([S - 1, S])) if S.size else S
    return S, J[(J >= 0) & (J < N - 1)]


def leg_rate_excess(problem: Problem, pose: PoseTrajectory) -> np.ndarray:
    """Samples (with their :data:`LEG_ROW_WINDOW` neighbours, at rest samples excluded) where the
    pose's exact leg accelerations or their steps exceed the fit's caps (module doc)."""
    from tiltmpc.model.pose import leg_acceleration_terms

    a_cap, j_cap = leg_rate_caps(problem)
    N = pose.t.size
    A = np.stack(leg_acceleration_terms(problem.platform, *[[pose.coordinate(c)[k] for c in COORDINATES]
                                                             for k in range(3)]), axis=1)
    tol = 1 + 1e-6
    over = np.abs(A).max(axis=1) > a_cap * LEG_RATE_MARGIN * tol
    step = np.abs(np.diff(A, axis=0)).max(axis=1) > j_cap * LEG_RATE_MARGIN * pose.dt * tol
    over[:-1] |= step
    over[1:] |= step
    k = np.flatnonzero(over)
    near = (k[:, None] + np.arange(-LEG_ROW_WINDOW, LEG_ROW_WINDOW + 1)[None, :]).ravel()
    end = N - 1 if problem.settings.end_at_home else N
    return np.unique(near[(near >= 1) & (near < end)])


def jerk_caps(problem: Problem, coords: tuple[str, ...]) -> list[float | None]:
    """The jerk cap of each coordinate: ``max_jerk`` [rad/s^3] for the tilts, ``max_linear_jerk``
    [m/s^3] for the translations (None: uncapped, the default: the leg jerk is the execution stage's)."""
    lim = problem.limits
    return [lim.max_jerk if c in TILTS else lim.max_linear_jerk for c in coords]


@dataclass(frozen=True)
class PoseBounds:
    """Bounds of the transcription's variables and constraints, in its layout: states (3 nc, N)
    column-major (per sample: value, rate, acceleration of each coordinate; the jerk of an interval
    is the acceleration's step over h); constraints: dynamics (2 nc n: value and rate), tilt rate
    between samples (n per tilt), jerks (n per coordinate with a cap, :func:`jerk_caps`), leg lengths (6, N),
    leg-length steps (6, n), then with :func:`leg_rate_caps` leg accelerations at the samples of
    :func:`leg_row_sets` (never at the start, nor at the end with ``end_at_home``, where they are
    identically 0) and their steps over the intervals touching them (the mean leg jerks times h)."""

    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray


def pose_bounds(problem: Problem, coords: tuple[str, ...], leg_rows=None) -> PoseBounds:
    """The bounds of :mod:`tiltmpc.methods.casadi_nlp`'s pose transcription (module doc); the leg
    acceleration and jerk rows on the samples ``leg_rows`` (:func:`leg_row_sets`)."""
    lim, geo, sig = problem.limits, problem.platform, problem.signal
    N, m = sig.t.size, MARGIN
    n = N - 1
    hi = []
    for c in coords:
        reach = lim.max_translation * m if lim.max_translation else np.inf
        hi += [lim.max_tilt * m, lim.max_rate * m, lim.max_accel * m] if c in TILTS else \
              [reach, np.inf, geo.max_linear_accel * m]
    hs = np.tile(np.array(hi)[:, None], (1, N))
    hs[:, 0] = 0.0                                      # start at home, at rest
    if problem.settings.end_at_home:
        hs[:, -1] = 0.0
    ubx = hs.ravel(order="F")
    n_tilt = sum(c in TILTS for c in coords)
    caps = [np.zeros(2 * len(coords) * n), np.full(n_tilt * n, lim.max_rate * m)]
    caps += [np.full(n, j * m) for j in jerk_caps(problem, coords) if j is not None]
    cap = np.concatenate(caps)
    half = 0.5e-6 * (geo.leg_max - geo.leg_min)
    # Ipopt relaxes every bound by 1e-8 absolute (bound_relax_factor): a step of a few mm needs an
    # absolute margin on top of the relative one to stay within VIOLATION_TOL of the speed cap
    legs = leg_rate_caps(problem)
    # with the leg acceleration and jerk rows, the speed keeps their margin too: a leg riding the
    # speed cap exceeds it between samples (0.04 %), and Ruckig, held at the cap, falls behind for good
    step = geo.max_leg_speed * sig.dt * m * (LEG_RATE_MARGIN if legs else 1.0) - LEG_STEP_MARGIN_M
    ub = np.concatenate([cap, np.full(6 * N, geo.leg_max - half), np.full(6 * n, step)])
    lbg = np.concatenate([-cap, np.full(6 * N, geo.leg_min + half), np.full(6 * n, -step)])
    if legs is not None:
        S, J = leg_row_sets(problem, leg_rows)
        rates = LEG_RATE_MARGIN * np.concatenate([np.full(6 * S.size, legs[0]), np.full(6 * J.size, legs[1] * sig.dt)])
        ub, lbg = np.concatenate([ub, rates]), np.concatenate([lbg, -rates])
    ubg = ub
    return PoseBounds(-ubx, ubx, lbg, ubg)


def initial_guess(problem: Problem, coords: tuple[str, ...], bounds: PoseBounds) -> np.ndarray:
    """Start: the tilts that hold each channel statically (asin(a/g), positive pitch renders a
    negative f_x), their rates by differences; translation at home; jerks 0; clipped to the bounds."""
    sig, lim = problem.signal, problem.limits
    a_lat, a_long = references(problem)
    s = math.sin(lim.max_tilt * 0.99)
    zero = np.zeros(sig.t.size)
    implied = {"roll": np.arcsin(np.clip((zero if a_lat is None else a_lat) / G, -s, s)),
               "pitch": -np.arcsin(np.clip((zero if a_long is None else a_long) / G, -s, s))}
    rows = []
    for c in coords:
        q = implied.get(c, zero)
        v = np.clip(np.gradient(q, sig.dt), -lim.max_rate * 0.99, lim.max_rate * 0.99) if c in TILTS else 0 * q
        rows += [q, v, np.zeros_like(q)]
    return np.clip(np.array(rows).ravel(order="F"), bounds.lbx, bounds.ubx)


def pose_from_solution(problem: Problem, coords: tuple[str, ...], x: np.ndarray) -> PoseTrajectory:
    """The :class:`PoseTrajectory` of a solution vector (inactive coordinates zero)."""
    sig = problem.signal
    N, nc = sig.t.size, len(coords)
    X = x[:3 * nc * N].reshape(3 * nc, N, order="F")
    U = np.diff(X[2::3], axis=1) / sig.dt
    z = np.zeros(N)
    cols, jerks = {}, []
    for c in COORDINATES:
        i = coords.index(c) if c in coords else None
        cols[c], cols[f"{c}_rate"], cols[f"{c}_accel"] = (z, z, z) if i is None else tuple(X[3 * i:3 * i + 3])
        jerks.append(None if i is None else U[i])
    return PoseTrajectory(t=sig.t, head_height=problem.head_height, jerk=tuple(jerks), axis=problem.axis, **cols)
