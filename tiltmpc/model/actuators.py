"""The actuator plant of a velocity-commanded leg, under the controller semantics of PROTOCOL.md.

One model, two users: the virtual platform (drivers/virtual.py, one step at a time on its
clock) and the execution stage (:mod:`tiltmpc.platform.execution`, a whole setpoint stream at once).

Setpoint k (leg velocity v_k, end-of-period target L*_k, period P) received at t_k; with
tau = t - t_k the controller commands (PROTOCOL.md, "RUNNING: tracking and watchdog")::

    L_ref(tau) = L*_k - v_k (P - min(tau, 1.5 P))        (clamped to the stroke once past P)
    u          = (v_k if tau < 1.5 P else 0) + kp (L_ref - L),     |u| <= v_max

(the half period past P is the grace a late next setpoint gets: the line goes on instead of the
drive stopping and restarting; a leg whose coasting reference reaches the stroke's end stops there;
a setpoint arriving in the grace, late by d, starts its period d before it arrived:
:func:`period_start`, so tau runs on the host's schedule; the watchdog counts from the arrival)

and each physics step dt (1 kHz) the drive follows u with a first-order velocity lag::

    v <- v + (clip(u, +-v_max) - v) (1 - exp(-dt / lag))        (u held over the step)
    L <- L + v dt

Without the clip this is a linear time-invariant recurrence in (L, v) driven by
w = v_k + kp L_ref(tau): :func:`simulate_stream` evaluates it with ``scipy.signal.lfilter``
and falls back to the step loop (:func:`step`) wherever the speed clip is active.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import ProblemError


GRACE = 0.5    # a late setpoint: the line goes on for this fraction of a period (PROTOCOL.md)


@dataclass(frozen=True)
class ActuatorModel:
    lag: float = 0.03               # [s] first-order velocity lag of the drive
    kp: float = 8.0                 # [1/s] position-correction gain toward the setpoint target
    brake_decel: float = 4.0        # [m/s^2] deceleration when stopping on a fault
    homing_speed: float = 0.05      # [m/s] HOMING / PARKING speed
    endstop_margin: float = 0.002   # [m] mechanical end stops beyond the soft stroke
    tracking_tolerance: float = 0.02  # [m] |L_ref - L| beyond this latches TRACKING


@dataclass(frozen=True)
class StreamMotion:
    """Leg motion under a setpoint stream, at every physics step."""

    t: np.ndarray          # (M + 1,) [s] from the first setpoint's receipt
    lengths: np.ndarray    # (M + 1, 6) [m] leg lengths at t
    velocities: np.ndarray  # (M + 1, 6) [m/s] leg rate over the step ending at t (row 0: initial)
    tracking_error: float  # [m] max |L_ref - L| over the stream
    speed_clipped: bool    # the drive's speed limit was active somewhere (exact loop used)


def tracking_command(velocity, target: ArrayLike, period: float, tau: float, lengths: ArrayLike, kp: float,
                     stroke: tuple[float, float] | None = None):
    """(u (6,), L_ref (6,)): the commanded leg rate [m/s] and reference [m] at tau [s] into a setpoint.

    Past the period the line goes on for ``GRACE`` periods (a next setpoint a little late costs no
    stop-and-go), a leg's coasting reference stopping at the end of ``stroke`` (lo, hi) [m]."""
    velocity = np.broadcast_to(np.asarray(velocity, float), np.shape(target))
    end = period * (1.0 + GRACE)
    ref = target + velocity * (min(tau, end) - period)
    feed = np.full(np.shape(target), tau < end)
    if stroke is not None and tau >= period:
        lo, hi = stroke
        low, high = (velocity < 0) & (ref <= lo), (velocity > 0) & (ref >= hi)
        ref = np.where(low, lo, np.where(high, hi, ref))
        feed &= ~(low | high)
    return np.where(feed, velocity, 0.0) + kp * (ref - lengths), ref


def period_start(now: float, previous: tuple[float, float] | None) -> float:
    """When a setpoint received at ``now`` [s] starts its period, given the active one's (start,
    period) [s]: one that arrives during that one's grace, late by d, starts d ago, so the line
    stays on the host's schedule (its reference picks up where the coasting legs are) and a late
    host costs nothing; one arriving early or after the grace starts now."""
    if previous is None:
        return now
    late = now - previous[0] - previous[1]
    return now - late if 0.0 < late < GRACE * previous[1] else now


def step(lengths: ArrayLike, velocities: ArrayLike, command, dt: float, lag: float, v_max: float):
    """One physics step of the drives: (lengths, velocities) after ``dt`` [s] under ``command`` [m/s]."""
    u = np.clip(command, -v_max, v_max)
    v = velocities + (u - velocities) * (1.0 - math.exp(-dt / lag))
    return lengths + v * dt, v


def simulate_stream(start_lengths: ArrayLike, targets: ArrayLike, velocities: ArrayLike, rate_hz: float, v_max: float,
                    model: ActuatorModel = ActuatorModel(), physics_hz: float = 1000.0) -> StreamMotion:
    """Legs from rest at ``start_lengths`` under setpoints (targets, velocities) (n, 6), each received
    on time at k / rate_hz; the physics rate must be a multiple of the setpoint rate."""
    steps = physics_hz / rate_hz
    m = int(round(steps))
    if m < 1 or abs(steps - m) > 1e-9:
        raise ProblemError(f"physics rate {physics_hz:g} Hz is not a multiple of the setpoint rate {rate_hz:g} Hz")
    tg = np.asarray(targets, float)
    vel = np.asarray(velocities, float)
    x0 = np.asarray(start_lengths, float).reshape(6)
    n = len(tg)
    dt, period = 1.0 / physics_hz, 1.0 / rate_hz
    tau = np.arange(m) * dt                                   # step start times within a period
    ref = (tg[:, None, :] - vel[:, None, :] * (period - tau)[None, :, None]).reshape(n * m, 6)
    ff = np.repeat(vel, m, axis=0)
    L, v = _linear_response(x0, ff + model.kp * ref, dt, model)
    err = ref - L[:-1]
    clipped = bool(np.any(np.abs(ff + model.kp * err) > v_max))
    if clipped:
        L, v = _loop(x0, ff, ref, dt, model, v_max)
        err = ref - L[:-1]
    track = float(np.max(np.abs(err))) if n else 0.0
    return StreamMotion(np.arange(n * m + 1) * dt, L, v, track, clipped)


def _linear_response(x0: ArrayLike, w, dt: float, model: ActuatorModel):
    """(L (M + 1, 6), v (M + 1, 6)) of the unclipped recurrence from rest at x0 under w = ff + kp ref.

    v' = (1 - c) v + c (w - kp L),  L' = L + dt v'  (c = 1 - exp(-dt / lag)); from rest at x0 the
    state is the steady state of the constant input kp x0: in deviations from it the filter starts at zero."""
    from scipy.signal import lfilter

    c, kp = 1.0 - math.exp(-dt / model.lag), model.kp
    # z-transform: (z - 1) L = dt z V,  (z - (1 - c)) V = c (W - kp L)
    # => L / W = c dt z / ((z - 1)(z - 1 + c) + c kp dt z); the rate is v' = (L' - L) / dt
    a = np.array([1.0, c - 2.0 + c * kp * dt, 1.0 - c])
    bL = np.array([c * dt, 0.0, 0.0])
    out_L = np.empty((len(w) + 1, 6))
    out_v = np.empty((len(w) + 1, 6))
    out_L[0], out_v[0] = x0, 0.0
    # in deviations from rest at x0 (zero initial state; small numbers keep the differences exact)
    dL = lfilter(bL, a, w - kp * x0, axis=0)
    out_L[1:] = x0 + dL
    out_v[1] = dL[0] / dt
    np.subtract(dL[1:], dL[:-1], out=out_v[2:])
    out_v[2:] /= dt
    return out_L, out_v


def _loop(x0: ArrayLike, ff, ref, dt: float, model: ActuatorModel, v_max: float):
    """The same motion step by step (exact where the speed clip acts)."""
    L = np.empty((len(ff) + 1, 6))
    v = np.empty((len(ff) + 1, 6))
    L[0], v[0] = x0, 0.0
    for i in range(len(ff)):
        L[i + 1], v[i + 1] = step(L[i], v[i], ff[i] + model.kp * (ref[i] - L[i]), dt, model.lag, v_max)
    return L, v
