"""Trapezoid sets on roll and pitch together (tilt only): the baseline and the NLP on a problem with
a longitudinal channel.

Each channel is fitted by the one-axis method on its own tilt axis — the roll's trapezoids to the
lateral channel, the pitch's to the longitudinal one, each on the one-axis rigid-body cue
g sin(theta) - h theta'' under the problem's rate, acceleration and tilt caps — and the two rate
profiles run together as the pose R = Ry(pitch) Rx(roll), with pitch = -theta_pitch (the one-axis
pitch tilt's sign: positive theta renders a forward cue)::

    roll(t) = c theta_roll(t),   pitch(t) = -c theta_pitch(t)

The axes are coupled by the stroke: every leg's exact length of the combined pose must lie in the
stroke at every sample.  c = 1 where it does; otherwise c < 1 is the largest common factor of both
rate profiles that brings every leg inside (bisection on the exact legs of
:meth:`tiltmpc.model.pose.PoseTrajectory.leg_lengths`; tilts and angular accelerations scale with
the rates, so every cap still holds), and the result says so.  The combined pose is scored with the
full rigid-body cue (the cross-axis terms included) by :func:`tiltmpc.methods.result.finish`.
Translation is the free form's and the MPC's: with ``motion = "tilt+translation"`` these methods
render both channels by tilt alone and say so.

``summary.json`` of such a result: ``segments`` and the method's keys are the roll's (as on a
one-axis problem); ``pitch`` holds the pitch's (its ``segments`` among them) and ``stroke_scale`` is c.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from tiltmpc.methods.result import Details, FitResult, Status, end_warning, finish
from tiltmpc.methods.targets import axis_problem, reach_warning
from tiltmpc.model.pose import PoseTrajectory
from tiltmpc.model.trapezoid import RateProfile, Segment
from tiltmpc.problem import Problem

AXES = ("roll", "pitch")
_RANK = (Status.OPTIMAL, Status.SUBOPTIMAL, Status.OUT_OF_REACH, Status.FAILED)


@dataclass(frozen=True)
class TwoTiltDetails(Details):
    """The per-axis fits of a two-channel trapezoid result and the stroke's common scale c."""

    roll: Details | None
    pitch: Details | None
    pitch_segments: tuple[Segment, ...]
    stroke_scale: float

    def summary(self) -> dict:
        d = dict(self.roll.summary()) if self.roll is not None else {}
        pitch = dict(self.pitch.summary()) if self.pitch is not None else {}
        d["pitch"] = {**pitch, "segments": [s.as_dict() for s in self.pitch_segments]}
        d["stroke_scale"] = self.stroke_scale
        return d


def _combined(problem: Problem, profiles: dict, c: float) -> PoseTrajectory:
    t = problem.signal.t
    tr = {ax: RateProfile(p.t, np.asarray(p.omega, float) * c, p.theta0 * c).sample(t, r=problem.r, axis=ax)
          for ax, p in profiles.items()}
    return tilt_pose(t, tr["roll"], tr["pitch"], problem.head_height)


def tilt_pose(t: np.ndarray, roll, pitch, head_height: float) -> PoseTrajectory:
    """The pose of a roll and a pitch tilt run together (no translation): ``roll`` / ``pitch`` hold
    each axis's one-axis (theta, omega, alpha) [rad, rad/s, rad/s^2]; pose pitch = -theta_pitch."""
    z = np.zeros(np.size(t))
    return PoseTrajectory(t=t, roll=roll.theta, roll_rate=roll.omega, roll_accel=roll.alpha, pitch=-pitch.theta,
                          pitch_rate=-pitch.omega, pitch_accel=-pitch.alpha, surge=z, surge_rate=z, surge_accel=z,
                          sway=z, sway_rate=z, sway_accel=z, head_height=head_height)


def stroke_scale(problem: Problem, profiles: dict, steps: int = 40) -> float:
    """The largest c in [0, 1] whose combined pose keeps every leg in the stroke (module doc)."""
    geo = problem.platform
    half = 0.5e-6 * (geo.leg_max - geo.leg_min)

    def inside(c: float) -> bool:
        L = _combined(problem, profiles, c).leg_lengths(geo)
        return bool(L.min() >= geo.leg_min + half and L.max() <= geo.leg_max - half)

    return largest_scale(inside, steps)


def largest_scale(inside: Callable[[float], bool], steps: int = 40) -> float:
    """The largest c in [0, 1] with ``inside(c)`` (1 when it holds; else bisected ``steps`` times,
    ``inside`` assumed monotone: true below some c, false above)."""
    if inside(1.0):
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside(mid) else (lo, mid)
    return lo


def fit_two_tilts(problem: Problem, fit_one: Callable[[Problem], FitResult], method: str) -> FitResult:
    """``fit_one`` (a one-axis trapezoid method) on each tilt axis, run together (module doc)."""
    t0 = time.perf_counter()
    subs = {ax: axis_problem(problem, ax) for ax in AXES}
    res = {ax: fit_one(p) for ax, p in subs.items()}
    profiles = {ax: r.profile if r.profile is not None else RateProfile(np.array([0.0]), np.array([0.0]))
                for ax, r in res.items()}
    c = stroke_scale(problem, profiles)
    pose = _combined(problem, profiles, c)
    warns = []
    # said once, of the whole fit, by finish(): the signal's warnings, its reach, and how it ends (each
    # axis' own end warning repeated the pose's with an axis prefix)
    own = set(problem.signal.warnings) | {reach_warning(subs[ax]) for ax in AXES} | {
        end_warning(subs[ax], r.final_state) for ax, r in res.items() if r.final_state is not None}
    for ax, r in res.items():
        warns += [f"{ax}: {w}" for w in r.warnings if w not in own]
    if c < 1.0:
        warns.append(f"the roll and pitch profiles together leave the stroke: both rates scaled by {c:.4g} "
                     "so that every leg stays inside it")
    if problem.settings.motion != "tilt":
        warns.append(f"method {method} renders both channels by roll and pitch alone: translation (motion = "
                     f"{problem.settings.motion!r}) is fitted by the free form only")
    ranks = [_RANK.index(r.status) if r.status in _RANK else 0 for r in res.values()]
    status = _RANK[max(ranks)]

    def scaled(r: FitResult) -> tuple[Segment, ...]:
        return tuple(replace(s, omega_max=s.omega_max * c) for s in (r.segments or ()))

    details = TwoTiltDetails(res["roll"].details, res["pitch"].details, scaled(res["pitch"]), c)
    return finish(problem, method, status, pose, segments=scaled(res["roll"]), profile=None,
                  solve_time_s=time.perf_counter() - t0,
                  build_time_s=sum(r.build_time_s for r in res.values()),
                  iterations=sum(r.iterations for r in res.values()), warnings=warns, details=details)
