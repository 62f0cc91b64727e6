"""The thesis' synthetic signals (Arenas Donoso, experiments 1-3) and their ``[signal] kind`` names.

* ``trapezoid_cue`` (experiment 1): the cue a trapezoid tilt profile renders,
  ``a = g sin(theta) + r theta''`` (thesis Eq. 4, :func:`tiltmpc.model.cue.cue`).
* ``roundabout`` (experiment 2): roundabout entry at constant speed ``v``: a straight, a
  clothoid whose curvature grows linearly with arc length to ``1/R``, the arc;
  ``a = v^2 kappa(s)``.
* ``drift`` (experiment 3): a kinematic drift model of a 90 deg curve in phases A-D,
  ``a_y = v chi' cos(beta) + d psi''`` at a head ``d`` ahead of the centre of gravity.

All are SI on a uniform grid from 0 s: ``t`` [s], ``a`` [m/s^2], at ``rate_hz`` (100 Hz by
default).  ``GENERATORS`` maps the ``[signal] kind`` names to generator functions whose keyword
arguments are the TOML keys; :mod:`tiltmpc.problem_file` merges it with the maneuver library
(:data:`tiltmpc.signals.maneuvers.MANEUVERS`).
"""
from __future__ import annotations

import math

import numpy as np

from tiltmpc.model.cue import cue
from tiltmpc.errors import SignalError
from tiltmpc.signals.signal import DEFAULT_RATE_HZ, Signal, add_noise, check_size, smoothstep


def _grid(duration: float, rate_hz: float, what: str = "signal") -> np.ndarray:
    check_size(duration, rate_hz, what)
    return np.arange(int(round(duration * rate_hz)) + 1) / rate_hz


def trapezoid_cue(segments, t_start: float = 1.0, duration: float = 9.0, rate_hz: float = DEFAULT_RATE_HZ,
                  r: float = 0.7) -> Signal:
    """Experiment 1: the cue a trapezoid profile renders (Table II.1 -> Figure II.7)."""
    from tiltmpc.model.trapezoid import segments_to_profile

    prof = segments_to_profile(segments, t_start)
    tr = prof.sample(_grid(duration, rate_hz, "trapezoid_cue"), r=r)
    return Signal(tr.t, cue(tr.theta, tr.alpha, r), name="trapezoid_cue",
                  provenance="cue of a thesis trapezoid profile (Eq. 4)")


def roundabout(speed_kmh: float = 25.0, radius_m: float = 20.0, straight_s: float = 1.5,
               transition_m: float = 50.0, hold_s: float = 3.0, rate_hz: float = DEFAULT_RATE_HZ,
               noise_g: float = 0.0, seed: int = 0, direction: float = 1.0) -> Signal:
    """Experiment 2: roundabout entry at constant speed.

    Straight (kappa = 0), a transition curve whose curvature grows linearly with
    arc length to 1/R (a clothoid), then the circular arc; a = v^2 kappa(s).
    """
    for name, v in (("speed_kmh", speed_kmh), ("radius_m", radius_m), ("transition_m", transition_m)):
        if not v > 0:
            raise SignalError(f"roundabout {name} = {v} must be > 0")
    v = speed_kmh / 3.6
    t_tr = transition_m / v
    t = _grid(straight_s + t_tr + hold_s, rate_hz, "roundabout")
    s = v * np.clip(t - straight_s, 0.0, None)
    kappa = np.clip(s / transition_m, 0.0, 1.0) / radius_m
    sig = Signal(t, direction * v ** 2 * kappa, name="roundabout",
                 provenance=f"roundabout entry: v = {speed_kmh} km/h, R = {radius_m} m, "
                            f"clothoid {transition_m} m")
    return add_noise(sig, noise_g, seed) if noise_g > 0 else sig


# drift phases: (name, duration [s], course-rate factor, target sideslip [deg])
DRIFT_PHASES = (("A", 2.4, 1.0, 0.0), ("B", 0.7, 1.0, 35.0), ("C", 2.0, 0.9, 35.0), ("D", 1.5, 0.45, 0.0))


def drift(speed_kmh: float = 50.0, radius_m: float = 50.0, curve_deg: float = 90.0, lead_s: float = 0.8,
          tail_s: float = 1.0, head_ahead_m: float = 0.5, phases=DRIFT_PHASES, blend_s: float = 0.3,
          entry_s: float = 2.4, exit_s: float = 0.8, rate_hz: float = DEFAULT_RATE_HZ) -> Signal:
    """Experiment 3: kinematic drift model of a 90 deg curve (unscaled; the problem scales it).

    The course (velocity direction) chi turns at ``factor * v / R`` per phase and
    the heading psi = chi + beta carries a sideslip beta (spin in B, held in C,
    corrected in D); after D the car curves normally until the course has turned
    ``curve_deg``, then exits straight.  The interaural acceleration at a head
    ``head_ahead_m`` ahead of the centre of gravity is

        a_y = v chi' cos(beta) + d psi''.

    Phase changes are blended with raised-cosine steps of ``blend_s``; the curve's
    entry and exit (transition curves) with ``entry_s`` and ``exit_s``.
    """
    v = speed_kmh / 3.6
    w0 = v / radius_m
    # phase boundaries, plus the final normal-curving phase that completes the turn
    durs = [p[1] for p in phases]
    turned = sum(p[1] * p[2] for p in phases) * w0
    rest = math.radians(curve_deg) - turned
    if rest < 0:
        raise SignalError(f"drift phases already turn {math.degrees(turned):.1f} deg > {curve_deg} deg")
    durs.append(rest / w0)
    factors = [p[2] for p in phases] + [1.0]
    betas = [math.radians(p[3]) for p in phases] + [0.0]
    total = lead_s + sum(durs) + tail_s
    t = _grid(total, rate_hz, "drift")
    edges = lead_s + np.concatenate([[0.0], np.cumsum(durs)])
    # course-rate factor: piecewise constant, blended at each edge; 0 before/after the curve
    f = np.zeros_like(t)
    levels = [0.0] + factors + [0.0]
    for k, e in enumerate(edges):
        width = entry_s if k == 0 else exit_s if k == len(edges) - 1 else blend_s
        f += (levels[k + 1] - levels[k]) * smoothstep((t - e) / width + 0.5)
    # sideslip: moves to the phase's target over the phase (raised cosine)
    beta = np.zeros_like(t)
    prev = 0.0
    for k, b in enumerate(betas):
        beta += (b - prev) * smoothstep((t - edges[k]) / durs[k])
        prev = b
    chi_dot = w0 * f
    dt = 1.0 / rate_hz
    psi_dot = chi_dot + np.gradient(beta, dt)
    psi_ddot = np.gradient(psi_dot, dt)
    a = v * chi_dot * np.cos(beta) + head_ahead_m * psi_ddot
    return Signal(t, a, name="drift",
                  provenance=f"drift model: {curve_deg} deg curve, R = {radius_m} m, v = {speed_kmh} km/h, "
                             "phases A-D (thesis II.2.4.3)")


def _trapezoid_cue_from_toml(segments, lead_s: float = 1.0, duration_s: float = 9.0,
                             rate_hz: float = DEFAULT_RATE_HZ, r_m: float = 0.7) -> Signal:
    from tiltmpc.model.trapezoid import Segment

    segs = [Segment(**{k: float(v) for k, v in d.items()}) for d in segments]
    return trapezoid_cue(segs, lead_s, duration_s, rate_hz, r_m)


#: signal kinds a problem file may name in ``[signal] kind = ...``: generator functions whose
#: keyword arguments are the TOML keys (checked against the signature, unknown keys rejected).
GENERATORS = {
    "trapezoid_cue": _trapezoid_cue_from_toml,
    "roundabout": roundabout,
    "drift": drift,
}
