"""Live MPC inside the driver loop: each setpoint is computed at its own deadline.

At tick ``i`` (trajectory time ``t_i = t0 + i T``, T the controller period) :class:`LiveMpc`

1. takes the acceleration *known at t_i*: the samples with ``t <= t_i + preview`` only
   (:class:`SignalFeed`; "full" preview = a replayed library, "none" = the current value held,
   as a live driver with a person driving would have);
2. calls :meth:`tiltmpc.methods.osqp_mpc.MpcController.step` from the tilt state it commanded last
   (the controller's own predicted state, see "State" below), with OSQP's time limit set to a
   fraction of the period;
3. turns the next tilt into the six leg targets and mean leg rates of the period as
   :func:`tiltmpc.platform.setpoints.tilt_period_setpoints` does (the conversion of ``make_setpoints``) and
   checks them against stroke and speed (the checks of :func:`tiltmpc.platform.setpoints.check_setpoints`);
4. returns them to the streamer, which checks them once more and sends them.

With live input (drivers.live_input) the tick starts on the input's packets, not at its bare
deadline (:meth:`LiveMpc.pace`, drivers.pacing); the miss rules below count from the deadline.

Misses.  A step that raises, that OSQP could not solve (status "fallback"), whose setpoint
fails the check, or whose result comes later than ``budget_fraction`` of the period after the
deadline is a *miss*: the tick then follows the previous accepted plan (its next planned jerk,
source "plan"); if that plan is exhausted or its setpoint fails the check, the platform *holds*
its last target with zero velocity (source "hold"; always inside the stroke since that target
was checked).  After ``max_misses`` consecutive misses the tick raises ``TiltMpcError`` and the
driver returns the platform home.  A tick that starts later than the budget (the host stalled)
does not call the MPC at all.

State.  The MPC starts from the commanded state (theta, omega, alpha), not from telemetry:
the platform is position-controlled on end-of-period targets, so the commanded tilt is the
best estimate of where it is asked to be, while a tilt from the measured leg lengths lags by
the actuators' time constant (30 ms on the virtual platform) and feeding it back would make
the MPC chase its own actuator lag.  The telemetry still guards the run (host watchdog,
controller faults); with no misses the live commands equal ``tiltmpc.methods.osqp_mpc.run_mpc`` exactly.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.errors import ProblemError, TiltMpcError, WorkspaceError
from tiltmpc.methods.mpc import piecewise_jerk, pose_from_jerks, preview_window, step_stats
from tiltmpc.methods.mpc_qp import MpcConfig, config_from_problem, parse_preview, tilt_jerk_cap
from tiltmpc.methods.osqp_mpc import FALLBACK, SOLVED, build_mpc
from tiltmpc.model.geometry import check_cones, check_leg_speed, check_stroke, leg_lengths_and_slopes, tilt_leg_terms, tilt_rotation
from tiltmpc.model.pose import pose_rotation
from tiltmpc.platform.setpoints import Setpoints, check_setpoints, setpoint_rates, tilt_period_setpoints
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.model.geometry import PlatformGeometry
    from tiltmpc.problem import Problem

# The default OSQP time limit per step, as a fraction of the period.  The warm-started tilt QP's
# iterate is usable long before OSQP's stopping test passes: on two recorded laps without preview a
# few steps ran 1000-1900 iterations (up to 16 ms); stopped at 2 ms, the 19 bundled problems without
# preview kept their RMS within -0.9 % / +0.2 % (3 ms: +-0.2 %), and the slow steps stay inside the
# latency budget.  The pose QP (four coordinates, the legs' rows) costs about 4x as much per
# iteration: at 3 ms its full-preview runs lost 3-5 % of their RMS, so it keeps 0.3.  The jerk is
# clipped to the caps whatever the iterate.
SOLVER_FRACTION = {"tilt": 0.04, "pose": 0.3}


@dataclass(frozen=True)
class LiveMpcConfig:
    budget_fraction: float = 0.5   # a result later than this fraction of the period after its deadline is a miss
    # OSQP time limit per step, as a fraction of the period; None: the controller's default
    # (SOLVER_FRACTION: the tilt MPC 0.04, 2 ms at 20 Hz; the pose MPC 0.3), at most the budget
    solver_fraction: float | None = None
    max_misses: int = 3            # consecutive misses before the run aborts (and returns home)

    def __post_init__(self):
        solver_ok = self.solver_fraction is None or 0 < self.solver_fraction <= self.budget_fraction
        if not (0 < self.budget_fraction <= 2.0 and solver_ok):
            raise ProblemError(f"live MPC budget_fraction = {self.budget_fraction!r} must lie in (0, 2] periods "
                               f"and solver_fraction = {self.solver_fraction!r} in (0, budget_fraction]")
        if not (isinstance(self.max_misses, int) and self.max_misses >= 1):
            raise ProblemError(f"live MPC max_misses = {self.max_misses!r} must be an integer >= 1")


class SignalFeed:
    """The reference acceleration as known at a given time: samples with ``t <= t_now + preview_s``.

    ``known_until`` is the latest time ever handed out (tests check it against the clock).
    """

    def __init__(self, t: ArrayLike, a: ArrayLike, preview_s: float):
        self.t, self.a = np.asarray(t, float), np.asarray(a, float)
        if self.t.ndim != 1 or self.t.shape != self.a.shape or self.t.size < 2:
            raise ProblemError(f"live signal needs matching 1-D t and a of >= 2 samples; got {self.t.shape}, "
                               f"{self.a.shape}")
        if not preview_s >= 0:
            raise ProblemError(f"live MPC preview = {preview_s!r} s must be >= 0 s")
        self.preview_s = float(preview_s)
        self.known_until = -math.inf

    def known(self, t_now: float) -> tuple[np.ndarray, np.ndarray]:
        """(t, a) of the samples known at ``t_now`` [s] (at least the first one)."""
        m = max(1, int(np.searchsorted(self.t, t_now + self.preview_s + 1e-9, side="right")))
        self.known_until = max(self.known_until, float(self.t[m - 1]))
        return self.t[:m], self.a[:m]

    def window(self, t_now: float, config: MpcConfig) -> np.ndarray:
        """The controller's reference a(t_now + k dt), k = 1..N, from known samples only [m/s^2]."""
        t, a = self.known(t_now)
        return preview_window(t, a, t_now, config)


class LiveMpc:
    """The per-tick trajectory source for ``drivers.driver.drive(..., live=...)``."""

    def __init__(self, controller, feed: SignalFeed, geometry: PlatformGeometry, axis: str, n: int, t0: float = 0.0,
                 config: LiveMpcConfig = LiveMpcConfig()):
        if not (isinstance(n, int) and n >= 1):
            raise ProblemError(f"live MPC needs n >= 1 ticks; got {n!r}")
        self.ctrl, self.feed, self.g, self.axis, self.n, self.t0 = controller, feed, geometry, axis, n, float(t0)
        self.cfg = config
        self.timer = time.perf_counter       # [s] times the MPC step (a simulated clock's now() in tests)
        self.rate_hz = float(controller.config.rate_hz)
        self.T = 1.0 / self.rate_hz
        self.budget_s = config.budget_fraction * self.T
        self.first_target = tilt_period_setpoints([0.0, 0.0], geometry, axis, self.rate_hz)[0][0]
        self._terms = tilt_leg_terms(geometry, axis)
        self.x = np.zeros(3)                 # commanded (theta, omega, alpha) at the current tick
        self._no_jerk = 0.0
        self.ref_next: tuple = (None, None)  # (lateral, longitudinal) reference the last step aimed at [m/s^2]
        self._plan: np.ndarray | None = None  # jerks of the last accepted plan, from its first tick
        self._plan_at = 0                     # tick the plan was made at
        self._misses = 0
        self.starts, self.jerks = [], []      # per tick: start state (3,), jerk held [rad/s^3]
        self.targets, self.velocities = [], []
        self.step_ms, self.iterations, self.statuses, self.sources, self.missed = [], [], [], [], []
        self.pacer = None                    # live input: ticks start on its packets (drivers.pacing)
        if hasattr(feed, "snapshot"):
            from .pacing import InputPacer
            wait = feed.cfg.tick_wait_s
            if wait >= self.budget_s:
                raise ProblemError(f"live input tick_wait_s = {wait} s must be shorter than the MPC's budget "
                                   f"{self.budget_s} s (budget_fraction x period)")
            self.pacer = InputPacer(feed, self.T, wait)

    def pace(self, deadline: float, clock, sleep_until) -> float:
        """Wait for the tick's start (drivers.driver calls it before :meth:`tick`); returns its
        deadline [s, host].  With live input the pacer starts it on the input's packets and may
        lock the grid on them while at rest (the ticks' trajectory times move with it).  Before
        waiting, the controller computes what its next step needs of the state alone (its
        ``prepare``), so that the tick after the packet has the references and the solve left."""
        prepare = getattr(self.ctrl, "prepare", None)
        if prepare is not None:
            try:
                prepare(self.x)
            except Exception:             # a bad state: the step does all of the work and reports it
                pass
        if self.pacer is None:
            return sleep_until(deadline)
        moved = self.pacer.start(deadline, clock, sleep_until, at_rest=not np.any(self.x))
        self.t0 += moved - deadline
        return moved

    # -- one tick ---------------------------------------------------------------------------
    def tick(self, i: int, late_s: float = 0.0):
        """(target (6,) [m], velocity (6,) [m/s], log fields) of tick ``i``; raises TiltMpcError
        after ``max_misses`` consecutive misses."""
        t_now = self.t0 + i * self.T
        wall0 = self.timer()
        cmd, status, why = None, "skipped", ""
        self.ref_next = (None, None)
        poll = getattr(self.feed, "poll", None)
        if poll is not None and not np.any(self.x) and poll() == "waiting":
            return self._idle(i)          # a live input that has not started: stay home, no MPC
        if late_s <= self.budget_s:
            try:
                cmd = self._step(t_now)
                status = cmd.status
            except Exception as exc:         # a failing step must not stop the loop unsafely
                status, why = "error", f"{type(exc).__name__}: {exc}"
        else:
            why = f"tick started {late_s * 1e3:.1f} ms late"
        step_s = self.timer() - wall0
        theta0 = self.x[0]
        chosen = None
        if cmd is not None and status != FALLBACK:
            if late_s + step_s > self.budget_s:
                why = f"step took {step_s * 1e3:.2f} ms, {(late_s + step_s) * 1e3:.2f} ms after the deadline " \
                      f"(budget {self.budget_s * 1e3:.1f} ms)"
            else:
                chosen = self._candidate("mpc", cmd.jerk, theta0)
                if chosen is None:
                    why = "MPC setpoint failed the stroke/speed check"
        elif cmd is not None:
            why = "OSQP found no usable solution"
        missed = chosen is None
        if missed:
            chosen = self._fallback(i, theta0)
        else:
            self._plan, self._plan_at = np.asarray(cmd.plan_jerk, float).copy(), i
        source, u, x_start, target, vel = chosen
        self._misses = self._misses + 1 if missed else 0
        if self._misses >= self.cfg.max_misses:      # this tick is not sent: nothing of it is recorded
            raise TiltMpcError(f"MPC missed {self._misses} consecutive steps (last: {why}); stopping the "
                               "trajectory and returning home")
        self.starts.append(x_start)
        self.jerks.append(u)
        self.targets.append(target)
        self.velocities.append(vel)
        self.step_ms.append(step_s * 1e3)
        self.iterations.append(cmd.iterations if cmd is not None else 0)
        self.statuses.append(status)
        self.sources.append(source)
        self.missed.append(missed)
        self.x = self._advance(x_start, u)
        fields = {"mpc_ms": round(step_s * 1e3, 3), "mpc_status": status, "mpc_source": source, **self._log_fields()}
        if hasattr(self.feed, "state"):      # live input: waiting / live / stale
            fields["input"] = self.feed.state
        if missed:
            fields["mpc_miss"] = why
        return target, vel, fields

    def _idle(self, i: int):
        """Hold the neutral pose (the feed is waiting for its first packet); not a miss."""
        idle = getattr(self.feed, "idle_tick", None)
        if idle is not None:
            idle()
        tg, v = tilt_period_setpoints([0.0, 0.0], self.g, self.axis, self.rate_hz)
        for lst, val in ((self.starts, np.zeros_like(self.x)), (self.jerks, self._no_jerk), (self.targets, tg[0]),
                         (self.velocities, v[0]), (self.step_ms, 0.0), (self.iterations, 0),
                         (self.statuses, "waiting"), (self.sources, "hold"), (self.missed, False)):
            lst.append(val)
        self._misses = 0
        return tg[0], v[0], {"mpc_ms": 0.0, "mpc_status": "waiting", "mpc_source": "hold", "theta": 0.0,
                             "input": "waiting"}

    def _step(self, t_now: float):
        """The controller's step at ``t_now`` from the commanded state and the known reference."""
        ref = self.feed.window(t_now, self.ctrl.config)
        self.ref_next = (float(ref[0]), None)
        return self.ctrl.step(self.x, ref)

    def _log_fields(self) -> dict:
        """What a tick's setpoint record adds: the tilt it commands, and the reference its step
        aimed at for the period's end [m/s^2] (the known signal, or past the newest sample its
        forecast) - what the platform was asked to render."""
        out = {"theta": round(self.theta, 7)}
        lat, lon = self.ref_next
        if lat is not None:
            out["a_ref"] = round(lat, 6)
        if lon is not None:
            out["a_ref_long"] = round(lon, 6)
        return out

    def _advance(self, x_start, u):
        """The commanded state one period on from ``x_start`` under jerk ``u`` (the exact model)."""
        return self.ctrl.Ad @ x_start + self.ctrl.Bd * u

    @property
    def theta(self) -> float:
        """The commanded tilt now [rad] (logged per tick)."""
        return float(self.x[0])

    def _candidate(self, source: str, u: float, theta0: float, x_start=None):
        """(source, jerk, start state, target, velocity) if its setpoint passes the check, else None."""
        x_start = self.x if x_start is None else x_start
        theta1 = float((self.ctrl.Ad @ x_start + self.ctrl.Bd * u)[0])
        # the legs of tilt_period_setpoints by the closed form's precomputed terms (equal to 1e-15 m;
        # a quarter of its time, and this runs every tick)
        L = leg_lengths_and_slopes(self.g, [theta0, theta1], self.axis, self._terms)[0]
        tg, v = L[1], (L[1] - L[0]) * self.rate_hz
        try:                                 # stroke (non-finite counts as outside), leg speed, joint cones
            check_stroke(tg, self.g)
            check_leg_speed(v, self.g.max_leg_speed)
            check_cones(*self.g.cone_angles(self.g.home_translation, tilt_rotation(np.array([theta1]), self.axis)[0]),
                        self.g)
        except (WorkspaceError, ProblemError):
            return None
        return source, float(u), np.asarray(x_start, float).copy(), tg, v

    def _fallback(self, i: int, theta0: float):
        """Follow the previous accepted plan one more tick, else hold the last target."""
        k = i - self._plan_at
        if self._plan is not None and 0 < k < self._plan.size:
            c = self._candidate("plan", float(self._plan[k]), theta0)
            if c is not None:
                return c
        tg, v = tilt_period_setpoints([theta0, theta0], self.g, self.axis, self.rate_hz)
        self._plan = None
        return "hold", 0.0, np.array([theta0, 0.0, 0.0]), tg[0], v[0]

    @property
    def finished(self) -> bool:
        """True once a live input has ended (the driver then returns home); a signal never ends early."""
        return bool(getattr(self.feed, "finished", False))

    def sent(self, i: int, t_written: float) -> None:
        """The driver wrote tick ``i``'s setpoint frame at host time ``t_written`` (latency of live input)."""
        hook = getattr(self.feed, "sent", None)
        if hook is not None:
            hook(i, t_written)

    # -- after the run ----------------------------------------------------------------------
    def setpoints(self) -> Setpoints:
        """The setpoints of the ticks that ran (send times on the trajectory's clock)."""
        k = len(self.targets)
        return Setpoints(self.t0 + np.arange(k) * self.T, np.array(self.targets).reshape(k, 6),
                         np.array(self.velocities).reshape(k, 6), self.rate_hz, self.g.name,
                         self.g.leg_min, self.g.leg_max)

    def trajectory(self, t_grid: ArrayLike, r: float) -> TiltTrajectory:
        """The commanded tilt on ``t_grid``: tick i applies jerk u_i from its start state (a hold
        restarts from rest); after the last tick the state coasts with zero jerk
        (:func:`tiltmpc.methods.mpc.piecewise_jerk`)."""
        return piecewise_jerk(t_grid, self.T, self.starts + [self.x], self.jerks + [0.0], r, self.axis, self.t0)

    def stats(self) -> dict:
        """run_summary.json keys of the live MPC (step times [ms], misses by kind)."""
        ms = np.array(self.step_ms, float)
        src = list(self.sources)
        called = np.array([s not in ("skipped", "waiting") for s in self.statuses])
        median, p99, worst = step_stats(ms[called]) if called.any() else (None, None, None)
        v, a, j = setpoint_rates(self.setpoints()) if self.targets else (0.0, 0.0, 0.0)
        return {"mpc_live": True, "mpc_steps": len(ms),
                # what the stream asked of the legs (no execution stage runs live; PROTOCOL.md's caps)
                "setpoint_max_leg_speed_m_s": v, "setpoint_max_leg_accel_m_s2": a, "setpoint_max_leg_jerk_m_s3": j,
                "mpc_step_ms_median": median, "mpc_step_ms_p99": p99, "mpc_step_ms_max": worst,
                "mpc_iterations_median": float(np.median(np.array(self.iterations)[called])) if called.any()
                else None,
                "mpc_missed_steps": int(sum(self.missed)), "mpc_plan_steps": src.count("plan"),
                "mpc_hold_steps": sum(s == "hold" and st != "waiting" for s, st in zip(src, self.statuses)),
                "mpc_waiting_steps": self.statuses.count("waiting"),
                "mpc_inaccurate_steps": int(sum(s not in (SOLVED, FALLBACK, "error", "skipped", "waiting")
                                                for s in self.statuses)),
                "mpc_budget_ms": self.budget_s * 1e3, "mpc_rate_hz": self.rate_hz,
                "mpc_horizon_s": self.ctrl.config.horizon_s,
                "mpc_preview_s": self.feed.preview_s if math.isfinite(self.feed.preview_s) else "full",
                **(self.feed.stats() if hasattr(self.feed, "stats") else {}),
                **(self.pacer.stats() if self.pacer is not None else {})}


class LivePoseMpc(LiveMpc):
    """The live MPC over the pose (roll, pitch, surge, sway: :mod:`tiltmpc.methods.pose_mpc`).

    As :class:`LiveMpc`, with the state (nc, 3) of every active coordinate, the longitudinal
    reference from ``feed_long`` (None: one channel), and each tick's setpoint the exact legs of
    the next pose, ``L(pose_{i+1})``, with the mean leg rates ``(L(pose_{i+1}) - L(pose_i)) / T``."""

    def __init__(self, controller, feed, feed_long, geometry: PlatformGeometry, n: int, t0: float = 0.0,
                 config: LiveMpcConfig = LiveMpcConfig()):
        super().__init__(controller, feed, geometry, controller.axis, n, t0, config)
        self.feed_long = feed_long
        self.coords = controller.coords
        self.x = np.zeros((controller.nc, 3))
        self._no_jerk = np.zeros(controller.nc)

    def _step(self, t_now: float):
        cfg = self.ctrl.config
        lat = self.feed.window(t_now, cfg)       # first: a live feed's longitudinal reads this tick's state
        lon = self.feed_long.window(t_now, cfg) if self.feed_long is not None else None
        self.ref_next = (float(lat[0]), None if lon is None else float(lon[0]))
        return self.ctrl.step(self.x, lat, lon)

    def _log_fields(self) -> dict:
        out = super()._log_fields()
        if "pitch" in self.coords and self.axis != "pitch":
            out["pitch"] = round(float(self.x[self.coords.index("pitch"), 0]), 7)
        return out

    def _advance(self, x_start, u):
        return np.asarray(x_start, float) @ self.ctrl.Ad.T + np.asarray(u, float)[:, None] * self.ctrl.Bd[None, :]

    @property
    def theta(self) -> float:
        """The one-axis view's tilt [rad]: the roll, or -pitch on a pitch problem (PoseTrajectory.theta)."""
        if self.axis == "pitch":
            return -float(self.x[self.coords.index("pitch"), 0])
        return float(self.x[self.coords.index("roll"), 0])

    def _pose(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(translation (3,) [m], rotation (3, 3)) of the pose of state ``x`` (nc, 3)."""
        q = {c: float(x[i, 0]) for i, c in enumerate(self.coords)}
        t = self.g.home_translation + np.array([q.get("surge", 0.0), q.get("sway", 0.0), 0.0])
        return t, pose_rotation(q.get("roll", 0.0), q.get("pitch", 0.0))

    def _legs(self, x) -> np.ndarray:
        """(6,) exact leg lengths [m] of the pose of state ``x`` (nc, 3)."""
        return self.g.leg_lengths(*self._pose(x))

    def _candidate(self, source: str, u, theta0=None, x_start=None):
        x_start = self.x if x_start is None else x_start
        x1 = self._advance(x_start, u)
        L0, L1 = self._legs(x_start), self._legs(x1)
        tg, v = L1[None, :], (L1 - L0)[None, :] * self.rate_hz
        try:
            check_setpoints(Setpoints(np.zeros(1), tg, v, self.rate_hz, self.g.name), self.g)
            check_cones(*self.g.cone_angles(*self._pose(x1)), self.g)
        except (WorkspaceError, ProblemError):
            return None
        return source, np.asarray(u, float).copy(), np.asarray(x_start, float).copy(), tg[0], v[0]

    def _fallback(self, i: int, theta0=None):
        k = i - self._plan_at
        if self._plan is not None and 0 < k < len(self._plan):
            c = self._candidate("plan", self._plan[k])
            if c is not None:
                return c
        self._plan = None
        held = np.zeros_like(self.x)
        held[:, 0] = self.x[:, 0]
        return "hold", self._no_jerk.copy(), held, self._legs(held), np.zeros(6)

    def trajectory(self, t_grid: ArrayLike, r: float = 0.0):
        """The commanded pose on ``t_grid`` (:func:`tiltmpc.methods.mpc.pose_from_jerks`; a hold
        restarts from rest, after the last tick the state coasts with zero jerk)."""
        return pose_from_jerks(t_grid, self.T, np.array(self.starts + [self.x]), np.array(self.jerks + [self._no_jerk]),
                               self.coords, self.ctrl.head_height, self.t0, self.axis)


def build_live(problem: Problem, preview=None, config: LiveMpcConfig = LiveMpcConfig(), mpc_config: MpcConfig | None = None,
               feed=None, max_s: float | None = None):
    """A :class:`LiveMpc` for ``problem`` at its controller rate (settings.controller_rate_hz).

    ``preview`` ("full", "none", seconds) overrides settings.mpc_preview.  The MPC runs at the
    controller rate (one step per setpoint); its OSQP time limit is ``solver_fraction`` of a period
    (default :data:`SOLVER_FRACTION`).
    ``feed`` replaces the problem's signal by a live source (drivers.live_input.LiveInputFeed, no
    preview); the run then lasts until the feed is finished, at most ``max_s`` seconds.
    """
    rate = float(problem.settings.controller_rate_hz)
    if mpc_config is None:
        fraction = config.solver_fraction if config.solver_fraction is not None else \
            min(SOLVER_FRACTION["pose" if problem.pose_problem else "tilt"], config.budget_fraction)
        over = {"rate_hz": rate, "time_limit_s": fraction / rate}
        if preview is not None:
            over["preview_s"] = parse_preview(preview)
        mpc_config = config_from_problem(problem, **over)
    elif abs(mpc_config.rate_hz - rate) > 1e-9:
        raise ProblemError(f"live MPC rate {mpc_config.rate_hz} Hz must equal settings.controller_rate_hz "
                           f"= {rate} Hz (one MPC step per setpoint)")
    sig = problem.signal
    if problem.pose_problem:
        return _build_live_pose(problem, mpc_config, config, feed, max_s, rate)
    ctrl = build_mpc(leg_capped(problem), replace(mpc_config))
    if feed is not None:
        if mpc_config.preview_s != 0:
            raise ProblemError(f"live input has no preview; got preview = {mpc_config.preview_s} s (use 'none')")
        n = int(math.ceil((max_s if max_s is not None else 24 * 3600.0) * rate))
        return LiveMpc(ctrl, feed, problem.platform, problem.axis, n, 0.0, config)
    n = int(math.floor((sig.t[-1] - sig.t[0]) * rate + 1e-9))
    return LiveMpc(ctrl, SignalFeed(sig.t, sig.a, mpc_config.preview_s), problem.platform, problem.axis, n,
                   float(sig.t[0]), config)


def leg_capped(problem: Problem) -> Problem:
    """The tilt problem with its rate, acceleration and jerk caps lowered to what keeps every leg
    within the platform's max_leg_speed / max_leg_accel / max_leg_jerk
    (:func:`tiltmpc.platform.execution.angular_caps`).  Offline the execution stage makes a fit's
    legs jerk-limited; live nothing stands between the MPC and the platform, so the tilt MPC keeps
    the legs' caps itself (the pose MPC has its own leg rows).  Its setpoints are window means of
    a motion inside the caps, so the stream is inside them too (on an extreme input the tilt MPC
    with the tilt caps alone sent 0.45 m/s^2 and 5.2 m/s^3 to legs capped at 0.4 and 4)."""
    from tiltmpc.platform.execution import angular_caps

    lim = problem.limits
    w, a, j = angular_caps(problem.platform, problem.axis, lim.max_tilt, lim.max_rate, lim.max_accel)
    return replace(problem, limits=replace(lim, max_rate=min(lim.max_rate, w), max_accel=min(lim.max_accel, a),
                                           max_jerk=min(tilt_jerk_cap(lim), j)))


def _build_live_pose(problem: Problem, mpc_config: MpcConfig, config: LiveMpcConfig, feed, max_s, rate: float):
    """:class:`LivePoseMpc` of a pose problem (two channels or translation)."""
    from tiltmpc.methods.pose_mpc import build_pose_mpc

    ctrl = build_pose_mpc(problem, replace(mpc_config))
    sig = problem.signal
    if feed is not None:
        if problem.two_channel and getattr(feed, "buf_long", None) is None:
            raise ProblemError("this live input carries one channel; a two-channel problem needs the "
                               "longitudinal too (open the input with two_channel=True)")
        if mpc_config.preview_s != 0:
            raise ProblemError(f"live input has no preview; got preview = {mpc_config.preview_s} s (use 'none')")
        n = int(math.ceil((max_s if max_s is not None else 24 * 3600.0) * rate))
        lon = feed.longitudinal() if problem.two_channel else None
        return LivePoseMpc(ctrl, feed, lon, problem.platform, n, 0.0, config)
    n = int(math.floor((sig.t[-1] - sig.t[0]) * rate + 1e-9))
    lon = SignalFeed(sig.t, sig.a_long, mpc_config.preview_s) if sig.a_long is not None else None
    return LivePoseMpc(ctrl, SignalFeed(sig.t, sig.a, mpc_config.preview_s), lon, problem.platform, n,
                       float(sig.t[0]), config)

