"""The pose MPC's quadratic program: roll, pitch, surge, sway together (matrices only, no solver here).

Coordinates as the pose free form (:func:`tiltmpc.methods.pose_fit.active_coordinates`): each
active coordinate c is a triple integrator (value q, rate v, acceleration a) driven by its jerk
u held over the controller period ``h`` (exact discretisation, :func:`tiltmpc.methods.mpc_qp.discrete_model`).

Cue: the rigid-body specific force of :mod:`tiltmpc.model.pose` linearised about the predicted
plan s_bar (the previous plan shifted one step; re-linearised every step)::

    y_k = f(s_bar_k) + grad f(s_bar_k) . (s_k - s_bar_k),   f = f_y (lateral), f_x (longitudinal)

with s = (roll, roll', roll'', pitch, pitch', pitch'', surge'', sway'') (:data:`CUE_STATE`).

QP over ``z = (x_0..x_N, u_0..u_{N-1}, y_lat_1..y_lat_N[, y_long_1..y_long_N])``::

    min  h sum_k [ c_k (w_lat (y_lat_k - a_lat_k)^2 + w_long (y_long_k - a_long_k)^2) + w_jerk |u_k|^2
                   + w_rate |tilt rate|^2 + w_accel |tilt accel|^2 ]  (w_* times the config's w_cue;
                   c_k: MpcConfig.cue_weights, below 1 on the forecast part when it is discounted)
         + terminal washout toward home: tilts (w_wash_tilt, w_wash_rate, w_wash_accel),
           translations (w_wash_translation [1/m^2], w_wash_translation_rate [1/(m/s)^2],
           w_wash_translation_accel [1/(m/s^2)^2])
    s.t. x_0 = measured, dynamics, the cue rows,
         tilts: |q| <= max_tilt, |v| <= max_rate (also between instants: the middle Bernstein
         point v_k + a_k h / 2), |a| <= max_accel, |u| <= max_jerk;
         translations: |a| <= max_linear_accel (platform), |u| <= max_linear_jerk, |q| <= max_translation
         (when set); caps shrunk by cap_margin;
         every leg in the stroke: leg_min + margin <= L(p_bar_k) + J(p_bar_k) (p_k - p_bar_k) <= leg_max - margin,
         and its speed: |J(p_bar_k) v_k| <= v_max and |J(p_bar_k) (v_k + a_k h / 2)| <= v_max
         (v_max = max_leg_speed (1 - LEG_SPEED_MARGIN)),

The translations' terminal rate weight is large (10 [1/(m/s)^2]: a sway still moving at
0.03 m/s at the horizon's end costs as much as a second of 0.095 m/s^2 cue error), a soft terminal
rest: a plan that ends at rest could be continued at rest, inside the stroke, by the next step.
Being a cost and not a constraint it does not guarantee the next QP is feasible, but it keeps
the plans from building translation speed they cannot stop within the stroke once the horizon
moves on (with the tilts' small weights, a causal plan on 0.5 m/s legs did, and its QP turned
infeasible: tests/test_pose_mpc.py).  A weight on the terminal acceleration as well cost OSQP
10 % more iterations for 1-2 % on the cue.

and, with ``leg_accel_jerk_caps`` (the problem's ``[settings] leg_accel_jerk_caps``, default on:
the pose free form's caps, the platform file's ``max_leg_accel_m_s2`` / ``max_leg_jerk_m_s3``
with its margin :data:`tiltmpc.methods.pose_fit.LEG_RATE_MARGIN`), every leg's acceleration at
the knots and its step over each period (the mean leg jerk times h, the free form's rows)::

    |J(p_bar_k) a_k + c_k| <= 0.98 max_leg_accel                          (k = 1..N)
    |J(p_bar_k+1) a_k+1 + c_k+1 - J(p_bar_k) a_k - c_k| <= 0.98 max_leg_jerk h   (k = 0..N-1)

from ``L'' = J(p) p'' + c(p, p')`` (:func:`tiltmpc.model.pose.leg_acceleration_terms`), with the
velocity product ``c = p'^T H(p) p'`` frozen on the predicted plan (p_bar_k, v_bar_k) and the
measured state's own at k = 0 (exact there): only ``J a`` is in the variables.  Throughout,
p = (roll, pitch, surge, sway) is the pose and J = dL/dp (:func:`tiltmpc.model.pose.pose_legs_and_jacobian`).
With J frozen over a period the leg speed is quadratic in time, inside the hull of those two
Bernstein points and the next knot's, so the speed cap holds between the instants too (and so
on any sampling of them: a difference quotient is a mean of the speed).  The margin covers the
change of J over a period.  The leg acceleration rows' 2 % covers what freezing J and c on the
predicted plan leaves (the plan moves little between steps with a known preview) and the motion
between the knots (with J frozen the leg acceleration is linear over a period, so its knots bound
it); the first knot, the one the applied jerk reaches, is linearised about the last plan's and
stays within the shrunk cap to a few 1e-4 of it.  When ``max_jerk`` / ``max_linear_jerk`` is None
the jerk caps default to the acceleration caps reached in 0.1 s, as the tilt MPC's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from tiltmpc.methods.mpc_qp import DEFAULT_JERK_TIME, MpcConfig, _scaled, _Triplets, discrete_model, tilt_jerk_cap, \
    prediction_matrices
from tiltmpc.model.pose import CUE_STATE
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry
    from tiltmpc.problem import Limits

TILTS = ("roll", "pitch")
POSITIONS = ("roll", "pitch", "surge", "sway")      # the columns of the leg Jacobian
LEG_SPEED_MARGIN = 0.02     # leg-speed cap shrunk by this fraction (J changes over a period)
# OSQP meets each row to eps_abs in the row's own units: the leg rows are written in 10 um (stroke)
# and 1 mm/s (speed), so that its tolerance is far inside the stroke margin and the speed margin
STROKE_ROW_SCALE = 1e2      # [1/m]
SPEED_ROW_SCALE = 1e1       # [s/m]
# and the leg acceleration and its step per period in 0.1 mm/s^2 (0.03 % of a 0.4 m/s^2 cap)
ACCEL_ROW_SCALE = 1e1       # [s^2/m]
#: the state entry (coordinate, 0 value / 1 rate / 2 acceleration) of each CUE_STATE name
CUE_ENTRY = {"roll": ("roll", 0), "roll_rate": ("roll", 1), "roll_accel": ("roll", 2), "pitch": ("pitch", 0),
             "pitch_rate": ("pitch", 1), "pitch_accel": ("pitch", 2), "surge_accel": ("surge", 2),
             "sway_accel": ("sway", 2)}
#: entries whose partial derivative is identically 0 (d f_y / d roll', d f_y / d pitch''; d f_x / d roll'', d sway'')
_ZERO = {"lat": ("roll_rate", "pitch_accel"), "long": ("roll_accel", "sway_accel")}


@dataclass(frozen=True)
class PoseCaps:
    """Per-coordinate caps (SI) of the pose MPC, in the order of ``coords``."""

    coords: tuple[str, ...]
    value: np.ndarray        # [rad | m]; inf = uncapped (the legs bound it)
    rate: np.ndarray         # [rad/s | m/s]
    accel: np.ndarray        # [rad/s^2 | m/s^2]
    jerk: np.ndarray         # [rad/s^3 | m/s^3]


def pose_caps(coords: tuple[str, ...], limits: Limits, geometry: PlatformGeometry) -> PoseCaps:
    """The caps of the module doc (default jerk caps: acceleration cap / DEFAULT_JERK_TIME)."""
    val, rate, acc, jerk = [], [], [], []
    for c in coords:
        if c in TILTS:
            j = tilt_jerk_cap(limits)
            val.append(limits.max_tilt), rate.append(limits.max_rate), acc.append(limits.max_accel), jerk.append(j)
        else:
            a = geometry.max_linear_accel
            j = limits.max_linear_jerk if limits.max_linear_jerk is not None else a / DEFAULT_JERK_TIME
            val.append(limits.max_translation or np.inf), rate.append(np.inf), acc.append(a), jerk.append(j)
    return PoseCaps(coords, *(np.array(v, float) for v in (val, rate, acc, jerk)))


@dataclass
class PoseQp:
    """The QP of one horizon: scaled matrices and vectors, the layout and where a step writes.

    ``z``: states from 0 (step k, coordinate i, entry j at ``3 nc k + 3 i + j``), jerks from ``iu``
    (``nc k + i``), the cue outputs of ``channels`` from ``iy`` (N each: lateral, then
    longitudinal).  ``var_pos`` (positions in ``A.data`` of the linearisation entries, in the order
    the step writes them: cue gradients, stroke, leg speed at knots, at the middle points) and
    ``ax_order`` / ``ax_idx`` (sorted for OSQP), then with leg rates (``row_leg_accel`` not None)
    the leg acceleration rows (6 per k = 1..N) and the leg-jerk rows (6 per period k = 0..N-1:
    entries on a_k+1, then on a_k).  ``blocks``: (first row, rows per step, steps)."""

    coords: tuple[str, ...]
    N: int
    dt: float
    two_channel: bool
    channels: tuple          # the cue rows' channels in z order: ("lat",), ("long",) or ("lat", "long")
    caps: PoseCaps
    Ad: np.ndarray
    Bd: np.ndarray
    Sx: np.ndarray
    Su: np.ndarray
    nx: int
    iu: int
    iy: int
    nz: int
    m: int
    row_out: int
    row_stroke: int | None
    cue_cols: dict           # channel -> (CUE_STATE indices, state entry per index) of its row entries
    pos_cols: list           # (Jacobian column, coordinate index) of the active pose coordinates
    blocks: list
    A: sp.csc_matrix
    P: sp.csc_matrix
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    dsc: np.ndarray
    ax_order: np.ndarray
    ax_idx: np.ndarray
    leg_lo: float
    leg_hi: float            # [m] stroke bounds with the margin (the rows are these times STROKE_ROW_SCALE)
    leg_speed: float         # [m/s] the shrunk cap of the speed rows
    row_leg_accel: int | None = None   # first leg acceleration row (None: no leg acceleration / jerk caps)
    leg_accel: float = np.inf          # [m/s^2] the shrunk cap of the leg acceleration rows
    leg_jerk: float = np.inf           # [m/s^3] the shrunk cap of the leg jerk (the step rows hold it times h)

    def state_index(self, k, i, j):
        return 3 * len(self.coords) * np.asarray(k) + 3 * np.asarray(i) + np.asarray(j)


def _dynamics(tr: _Triplets, Ad, Bd, N: int, nc: int, iu: int) -> int:
    """x_0 = measured (3 nc rows), x_{k+1} - A x_k - B u_k = 0 per coordinate; returns the next row."""
    ns = 3 * nc
    tr.add(np.arange(ns), np.arange(ns), 1.0)
    K = np.arange(N)
    for i in range(nc):
        for j in range(3):
            rj = ns + ns * K + 3 * i + j
            tr.add(rj, ns * (K + 1) + 3 * i + j, 1.0)
            for l_ in range(3):
                if Ad[j, l_] != 0.0:
                    tr.add(rj, ns * K + 3 * i + l_, -Ad[j, l_])
            tr.add(rj, iu + nc * K + i, -Bd[j])
    return ns + ns * N


def _cue_rows(tr: _Triplets, row: int, N: int, coords, iy: int, channels) -> tuple[dict, list]:
    """y_k - grad . s_k = offset_k for each channel (k = 1..N); returns (cue_cols, entry ids)."""
    ns, K1 = 3 * len(coords), np.arange(1, N + 1)
    cols, ids = {}, []
    for c_i, ch in enumerate(channels):
        names = [n for n in CUE_STATE if CUE_ENTRY[n][0] in coords and n not in _ZERO[ch]]
        gi = np.array([CUE_STATE.index(n) for n in names])
        st = np.array([3 * coords.index(CUE_ENTRY[n][0]) + CUE_ENTRY[n][1] for n in names])
        r = row + c_i * N + K1 - 1
        tr.add(r, iy + c_i * N + K1 - 1, 1.0)
        ids.append(tr.add(r[:, None], ns * K1[:, None] + st[None, :], 1e-12))
        cols[ch] = (gi, st)
    return cols, ids


def _boxes(tr: _Triplets, row: int, N: int, caps: PoseCaps, iu: int, h: float, margin: float):
    """State boxes with finite caps (k = 1..N, grouped by step), jerk boxes, tilt rate between
    instants (k = 1..N-1); returns (next row, bounds, blocks)."""
    nc, ns = len(caps.coords), 3 * len(caps.coords)
    K1, Km = np.arange(1, N + 1), np.arange(1, N)
    ent = [(3 * i + j, cap) for i in range(nc) for j, cap in
           enumerate((caps.value[i], caps.rate[i], caps.accel[i])) if np.isfinite(cap)]
    w = len(ent)
    for e, (col, _) in enumerate(ent):
        tr.add(row + w * (K1 - 1) + e, ns * K1 + col, 1.0)
    bound = [np.tile([c for _, c in ent], N)]
    blocks = [(row, w, N)]
    row += w * N
    for i in range(nc):
        tr.add(row + nc * np.arange(N) + i, iu + nc * np.arange(N) + i, 1.0)
    bound.append(np.tile(caps.jerk, N))
    blocks.append((row, nc, N))
    row += nc * N
    tilts = [i for i, c in enumerate(caps.coords) if c in TILTS]
    for e, i in enumerate(tilts):
        r = row + len(tilts) * (Km - 1) + e
        tr.add(r, ns * Km + 3 * i + 1, 1.0)
        tr.add(r, ns * Km + 3 * i + 2, h / 2)
    bound.append(np.tile(caps.rate[tilts], N - 1))
    blocks.append((row, len(tilts), N - 1))
    row += len(tilts) * (N - 1)
    return row, np.concatenate(bound) * (1.0 - margin), blocks


def _leg_rows(tr: _Triplets, row: int, N: int, coords, h: float) -> tuple[int, list, list, list]:
    """Stroke rows (6 per k = 1..N, on the pose values), leg speed at the knots (on the rates) and
    at the middle points (k = 1..N-1, rates and accelerations h / 2); returns (next row, pos_cols,
    entry ids, blocks)."""
    ns = 3 * len(coords)
    pos = [(POSITIONS.index(c), coords.index(c)) for c in POSITIONS if c in coords]
    ci = np.array([i for _, i in pos])
    K1, Km, six = np.arange(1, N + 1), np.arange(1, N), np.arange(6)
    ids, blocks = [], []
    for j in (0, 1):                                    # stroke (values), speed at knots (rates)
        r = row + 6 * (K1[:, None, None] - 1) + six[None, :, None]
        ids.append(tr.add(r, ns * K1[:, None, None] + 3 * ci[None, None, :] + j, 1e-12))
        blocks.append((row, 6, N))
        row += 6 * N
    r = row + 6 * (Km[:, None, None] - 1) + six[None, :, None]
    for j in (1, 2):                                    # middle Bernstein point v + a h / 2
        ids.append(tr.add(r, ns * Km[:, None, None] + 3 * ci[None, None, :] + j, 1e-12))
    blocks.append((row, 6, N - 1))
    return row + 6 * (N - 1), pos, ids, blocks


def _leg_rate_rows(tr: _Triplets, row: int, N: int, coords) -> tuple[int, list, list]:
    """Leg acceleration rows (6 per k = 1..N, on the accelerations) and their steps over each period
    (6 per k = 0..N-1, on a_k+1 and a_k); returns (next row, entry ids, blocks)."""
    ns = 3 * len(coords)
    ci = np.array([coords.index(c) for c in POSITIONS if c in coords])
    K1, K0, six = np.arange(1, N + 1), np.arange(N), np.arange(6)
    r = row + 6 * (K1[:, None, None] - 1) + six[None, :, None]
    ids = [tr.add(r, ns * K1[:, None, None] + 3 * ci[None, None, :] + 2, 1e-12)]
    blocks = [(row, 6, N)]
    row += 6 * N
    r = row + 6 * K0[:, None, None] + six[None, :, None]
    for k in (K0 + 1, K0):
        ids.append(tr.add(r, ns * k[:, None, None] + 3 * ci[None, None, :] + 2, 1e-12))
    blocks.append((row, 6, N))
    return row + 6 * N, ids, blocks


def _variable_scale(nz: int, N: int, caps: PoseCaps, iu: int, h: float, reach: float) -> np.ndarray:
    """Normalised units as the tilt MPC's: values by their cap (a translation's by its reach),
    accelerations by their cap, rates and jerks by what one period at that cap does."""
    nc = len(caps.coords)
    dsc = np.ones(nz)
    for i, c in enumerate(caps.coords):
        a = caps.accel[i]
        val = caps.value[i] if np.isfinite(caps.value[i]) else reach
        dsc[3 * i:iu:3 * nc], dsc[3 * i + 1:iu:3 * nc], dsc[3 * i + 2:iu:3 * nc] = val, a * h, a
        dsc[iu + i:iu + nc * N:nc] = a / h
    return dsc


def _cost(config: MpcConfig, nz: int, N: int, coords, iu: int, iy: int, h: float, weights, dsc) -> sp.csc_matrix:
    """Diagonal P of 1/2 z' P z in the scaled variables (module doc)."""
    nc, ns = len(coords), 3 * len(coords)
    pd = np.zeros(nz)
    pd[iu:iu + nc * N] = 2 * h * config.w_jerk
    for c_i, w in enumerate(weights):
        pd[iy + c_i * N:iy + (c_i + 1) * N] = 2 * h * config.w_cue * w * config.cue_weights()
    for i, c in enumerate(coords):
        if c in TILTS:
            pd[ns + 3 * i + 1:ns * (N + 1):ns] += 2 * h * config.w_rate
            pd[ns + 3 * i + 2:ns * (N + 1):ns] += 2 * h * config.w_accel
        wash = (config.w_wash_tilt, config.w_wash_rate, config.w_wash_accel) if c in TILTS else \
            (config.w_wash_translation, config.w_wash_translation_rate, config.w_wash_translation_accel)
        pd[ns * N + 3 * i:ns * N + 3 * i + 3] += 2 * np.array(wash)
    pd *= dsc ** 2
    nzp = np.flatnonzero(pd)
    return sp.csc_matrix((pd[nzp], (nzp, nzp)), shape=(nz, nz))


def build_pose_qp(config: MpcConfig, coords: tuple[str, ...], limits: Limits, geometry: PlatformGeometry,
                  two_channel: bool, weights=(1.0, 1.0), leg_accel_jerk_caps: bool = True,
                  axis: str = "roll") -> PoseQp:
    """The QP of the module doc for the active ``coords`` (``weights``: lateral, longitudinal; the leg
    acceleration and jerk rows with ``leg_accel_jerk_caps``, which need the stroke rows' Jacobians).
    One channel: the lateral one, or the longitudinal one when ``axis`` is "pitch"."""
    from tiltmpc.methods.pose_fit import LEG_RATE_MARGIN

    N, h, nc = config.steps, config.dt, len(coords)
    caps = pose_caps(coords, limits, geometry)
    Ad, Bd = discrete_model(h)
    Sx, Su = prediction_matrices(Ad, Bd, N)
    channels = ("lat", "long") if two_channel else ("long",) if axis == "pitch" else ("lat",)
    nx = 3 * nc * (N + 1)
    iu = nx
    iy = iu + nc * N
    nz = iy + len(channels) * N
    tr = _Triplets()
    row_out = _dynamics(tr, Ad, Bd, N, nc, iu)
    cue_cols, ids = _cue_rows(tr, row_out, N, coords, iy, channels)
    row = row_out + len(channels) * N
    blocks = [(3 * nc, 3 * nc, N)] + [(row_out + c * N, 1, N) for c in range(len(channels))]
    l_parts, u_parts, row_stroke, pos_cols, row_leg_accel = [np.zeros(row)], [np.zeros(row)], None, [], None
    leg_lo, leg_hi = geometry.leg_min + config.stroke_margin, geometry.leg_max - config.stroke_margin
    v_cap = geometry.max_leg_speed * (1.0 - LEG_SPEED_MARGIN)
    if config.constrained:
        row, bound, b = _boxes(tr, row, N, caps, iu, h, config.cap_margin)
        blocks += b
        l_parts.append(-bound), u_parts.append(bound)
        if config.stroke:
            row_stroke = row
            row, pos_cols, leg_ids, b = _leg_rows(tr, row, N, coords, h)
            ids += leg_ids
            blocks += b
            l_parts.append(np.zeros(6 * N)), u_parts.append(np.zeros(6 * N))   # written every step
            sp_n = 6 * N + 6 * (N - 1)
            v_row = v_cap * SPEED_ROW_SCALE
            l_parts.append(np.full(sp_n, -v_row)), u_parts.append(np.full(sp_n, v_row))
            if leg_accel_jerk_caps:
                row_leg_accel = row
                row, acc_ids, b = _leg_rate_rows(tr, row, N, coords)
                ids += acc_ids
                blocks += b
                l_parts.append(np.zeros(12 * N)), u_parts.append(np.zeros(12 * N))   # written every step
    reach = geometry.stroke / 2
    dsc = _variable_scale(nz, N, caps, iu, h, reach)
    A, pos = _scaled(tr, row, nz, dsc)
    var_pos = np.concatenate([pos[i].ravel() for i in ids])
    ax_order = np.argsort(var_pos)
    return PoseQp(coords=coords, N=N, dt=h, two_channel=two_channel, channels=channels, caps=caps, Ad=Ad, Bd=Bd,
                  Sx=Sx, Su=Su, nx=nx, iu=iu, iy=iy, nz=nz, m=row, row_out=row_out, row_stroke=row_stroke,
                  cue_cols=cue_cols, pos_cols=pos_cols, blocks=blocks, A=A,
                  P=_cost(config, nz, N, coords, iu, iy, h, [weights[ch == "long"] for ch in channels], dsc),
                  q=np.zeros(nz), l=np.concatenate(l_parts), u=np.concatenate(u_parts), dsc=dsc, ax_order=ax_order,
                  ax_idx=var_pos[ax_order], leg_lo=leg_lo, leg_hi=leg_hi, leg_speed=v_cap,
                  row_leg_accel=row_leg_accel, leg_accel=geometry.max_leg_accel * LEG_RATE_MARGIN,
                  leg_jerk=geometry.max_leg_jerk * LEG_RATE_MARGIN)
