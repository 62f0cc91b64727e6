"""Scoring a run: the head accelerometer's cue from the run log on the trajectory's grid, the errors
against the reference (the file's signal, or the signal received live), ``run_summary.json``'s
fields, the live MPC's commanded trajectory as a fit, and the thesis-style table.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import ProblemError
from tiltmpc.io.plots import plot_run
from tiltmpc.methods.result import FitResult, finish
from tiltmpc.metrics.cue_error import error_metrics
from tiltmpc.problem import Problem

SENSOR_WINDOW = 0.010   # [s] the accel value is the mean over the 10 ms before its timestamp (PROTOCOL.md)


def measured_cue(log_path: str | Path, traj_start: float, t0_traj: float, t_grid: ArrayLike, axis: str = "roll") -> np.ndarray:
    """Head specific force along the cue axis from the run log, on the trajectory's grid.

    Controller timestamps (unwrapped 32-bit microseconds) are mapped to host time by the
    smallest observed (receive - timestamp) offset, i.e. the least-delayed frame.
    """
    recs = [json.loads(line) for line in open(log_path)]
    host_t0 = recs[0]["host_t0_monotonic"]
    tel = [r for r in recs if r["kind"] == "telemetry"]
    if len(tel) < 2:
        raise ProblemError(f"run log {log_path} holds {len(tel)} telemetry frames; nothing measured")
    ts = np.unwrap(np.array([r["ts_us"] for r in tel], float) * 1e-6, period=2 ** 32 * 1e-6)
    rx = np.array([r["rx"] for r in tel]) + host_t0
    col = 1 if axis == "roll" else 0
    a = np.array([r["accel"][col] for r in tel])
    return sensor_on_grid(ts + np.min(rx - ts) - traj_start + t0_traj, a, t_grid, f"run log {log_path}")


PHASES = ("soft_start", "trajectory", "return_home")


def sent_leg_rates(log_path: str | Path) -> dict:
    """What every setpoint sent asked of the legs, per phase of the run (``PHASES``): max |v|
    [m/s], |a| [m/s^2], |j| [m/s^3] of the stream's velocities, v_k, a_k = (v_k - v_{k-1}) / T,
    j_k = (a_k - a_{k-1}) / T over the whole stream from rest (as :func:`setpoint_rates`; a phase's
    first values come from the phase before it, T the deadline grid's spacing of the two at the
    log header's ``rate_hz``)."""
    recs = [json.loads(line) for line in open(log_path)]
    rate_hz = float(recs[0]["rate_hz"])
    sp = sorted((r for r in recs if r.get("kind") == "setpoint"), key=lambda r: r["seq"])
    out = {}
    if not sp:
        return out
    V = np.vstack([np.zeros((1, 6)), np.array([r["v"] for r in sp], float)])
    k = np.array([sp[0]["k"] - 1] + [r["k"] for r in sp], float)
    dt = np.maximum(np.diff(k), 1.0) / rate_hz
    A = np.diff(V, axis=0) / dt[:, None]
    J = np.vstack([A[:1] * rate_hz, np.diff(A, axis=0) / dt[1:, None]])
    phase = np.array([r.get("phase", "") for r in sp])
    for ph in PHASES:
        m = phase == ph
        if m.any():
            out[ph] = {"speed_m_s": float(np.max(np.abs(V[1:][m]))), "accel_m_s2": float(np.max(np.abs(A[m]))),
                       "jerk_m_s3": float(np.max(np.abs(J[m])))}
    return out


def sensor_on_grid(t_stamp: ArrayLike, accel: ArrayLike, t_grid: ArrayLike, source: str = "the samples") -> np.ndarray:
    """Accelerometer samples stamped ``t_stamp`` [s, trajectory time] on the grid ``t_grid``.

    Each sample is the mean over the ``SENSOR_WINDOW`` before its stamp (PROTOCOL.md), so it
    stands at the window's middle.  Only windows inside the grid's span count: one reaching past
    the end averages the return home in, and the zero-phase low-pass of the metrics carries that
    last sample a second back.  Grid points beyond the outermost window hold its value.
    """
    t_stamp, accel, t_grid = (np.asarray(x, float) for x in (t_stamp, accel, t_grid))
    inside = (t_stamp - SENSOR_WINDOW >= t_grid[0] - 1e-4) & (t_stamp <= t_grid[-1] + 1e-4)
    if np.count_nonzero(inside) < 2:
        raise ProblemError(f"{source} holds {np.count_nonzero(inside)} accelerometer windows within the "
                           f"trajectory's {t_grid[0]:g}-{t_grid[-1]:g} s; nothing measured")
    return np.interp(t_grid, t_stamp[inside] - SENSOR_WINDOW / 2, accel[inside])


#: [s] the shortest overlap of the received signal with a live-input run that is scored
MIN_SCORED_S = 1.0


def summarize(problem: Problem, cue_model: str, fit, sp, res, live, feed, input_url, out: Path, where: str):
    """(run_summary.json's dict, the measured cue on the signal's grid [m/s^2]); writes run_plot.png
    when the run completed."""
    t = problem.signal.t
    summary = {"problem": problem.name, "cue_model": cue_model, "method": fit.method, "exit_code": res.exit_code,
               "reason": res.reason, "setpoints_sent": res.sent, "telemetry_frames": res.telemetry,
               "counters": res.counters, "wall_time_s": res.wall_time_s, "driver_cpu_time_s": res.cpu_time_s,
               "lateness_p99_ms": float(np.percentile(res.lateness_s, 99) * 1e3) if res.lateness_s.size else None,
               "fit_rms_error_g": fit.metrics.rms_error_g, "controller_final_state": res.final_state,
               "final_home_distance_mm": None if res.home_distance_m is None else res.home_distance_m * 1e3,
               "outcome": res.outcome, "recovery": list(res.recovery),
               **(live.stats() if live is not None else {}), **predicted(fit)}
    summary["platform"] = problem.platform.name
    g = problem.platform
    summary["leg_caps"] = {"speed_m_s": g.max_leg_speed, "accel_m_s2": g.max_leg_accel, "jerk_m_s3": g.max_leg_jerk}
    if res.log_path is not None and Path(res.log_path).is_file():
        summary["sent_leg_rates"] = sent_leg_rates(res.log_path)
    if input_url is not None:
        summary["input"] = input_url
        summary["input_scale"] = feed.cfg.scale if feed is not None else None   # on every reading
    a_meas = np.full_like(t, np.nan)
    if res.traj_start_host is None or res.exit_code != 0:
        summary.update(rms_error_g_raw=None, rms_error_g_lowpass=None, max_abs_error_g_raw=None,
                       max_abs_error_g_lowpass=None)
        return summary, a_meas
    if feed is not None:
        why = unscored(feed, float(t[-1] - t[0]), summary.get("input_clock_ratio"))
        summary["scored_span_s"] = 0.0 if feed.sample_span_host() is None else float(t[-1] - t[0])
        if why:
            summary.update(rms_error_g_raw=None, rms_error_g_lowpass=None, max_abs_error_g_raw=None,
                           max_abs_error_g_lowpass=None, scored_note=f"not scored: {why}")
            return summary, a_meas
    t0_traj = 0.0 if feed is not None else float(t[0] if live else sp.t[0])
    a_meas = measured_cue(res.log_path, res.traj_start_host, t0_traj, t, problem.axis)
    rms, mx, rms_lp, mx_lp = error_metrics(problem.signal.a, a_meas, problem.signal.dt)
    summary.update(rms_error_g_raw=rms, rms_error_g_lowpass=rms_lp, max_abs_error_g_raw=mx,
                   max_abs_error_g_lowpass=mx_lp)
    if problem.two_channel:       # the head's f_x against the longitudinal channel
        a_long = measured_cue(res.log_path, res.traj_start_host, t0_traj, t, "pitch")
        rl, ml, rll, mll = error_metrics(problem.signal.a_long, a_long, problem.signal.dt)
        summary.update(rms_error_g_long_raw=rl, rms_error_g_long_lowpass=rll, max_abs_error_g_long_raw=ml,
                       max_abs_error_g_long_lowpass=mll, rms_error_g_total_raw=float(np.hypot(rms, rl)))
    if problem.reference is not None:
        summary["thesis_measured"] = problem.reference.measured
    plot_run(t, problem.signal.a, a_meas, problem.signal.dt, out / "run_plot.png", f"{problem.name}: measured on {where}")
    return summary, a_meas



def unscored(feed, span_s: float, clock_ratio: float | None) -> str | None:
    """Why a live-input run is not scored, or None: no packet at all (its span was scored
    against zeros and the run reported an error figure), an overlap under ``MIN_SCORED_S``, a
    sender clock far from one second per second (ms read as s: most packets were dropped)."""
    if feed.sample_span_host() is None:
        n = feed.stats()["input_datagrams"]
        return ("no packet was received (nothing to score the platform's motion against)" if not n else
                f"none of the {n} datagrams received held a usable reading (see the input_* counters)")
    if clock_ratio is not None and clock_ratio > 2.0:
        return (f"the sender's clock ran {clock_ratio:.3g} s per second of this host's (a time not in seconds?): "
                "the packets it sent were mostly dropped as jumps ahead")
    if span_s < MIN_SCORED_S:
        return (f"the received signal overlapped the run for {span_s:.2f} s (under {MIN_SCORED_S:g} s: a burst of "
                "old packets, or a sender time not in seconds)")
    return None


def received_problem(problem: Problem, feed, live, traj_start) -> Problem:
    """``problem`` with the received signal on a 100 Hz grid of trajectory time, over the span the
    signal is known: from its first sample (or the trajectory start) to its last sample (or the
    last tick).  Past the last packet the signal is unknown, not zero: the ticks the run still
    made there (until the input went stale or the duration ended) are not scored."""
    from tiltmpc.signals.signal import Signal

    end = max(len(live.targets), 3) * live.T
    start = 0.0
    span = feed.sample_span_host()
    if traj_start is not None and span is not None:
        end = min(end, max(span[1] - traj_start, 0.03))
        start = min(max(0.0, span[0] - traj_start), max(end - 0.03, 0.0))
    t = start + np.arange(0.0, end - start + 1e-9, 0.01)
    if t.size < 3:
        t = start + np.arange(3) * 0.01
    a = feed.reference(t + traj_start) if traj_start is not None else np.zeros_like(t)
    a_long = None
    if problem.two_channel:
        a_long = feed.reference(t + traj_start, longitudinal=True) if traj_start is not None else np.zeros_like(t)
    return replace(problem, signal=Signal(t, a, f"live input ({feed.kind})", "received during the run", a_long=a_long))



def predicted(fit: FitResult) -> dict:
    """What the execution stage predicted for this run (noise-free sensor), beside the measurement."""
    ex = getattr(fit, "execution", None)      # a live run's fit has no execution stage
    if ex is None:
        return {}
    m = ex.metrics
    return {"executed_rms_error_g": m.rms_error_g, "executed_rms_error_g_lowpass": m.rms_error_g_lowpass,
            "executed_max_abs_error_g": m.max_abs_error_g, "executed_max_abs_error_g_lowpass": m.max_abs_error_g_lowpass,
            "executed_rms_error_g_long": ex.metrics_long[0], "executed_rms_error_g_long_lowpass": ex.metrics_long[2],
            "leg_force_max_n": ex.leg_force_max_n}


def live_fit(problem: Problem, live) -> FitResult:
    """The live run's commanded trajectory scored like a fit (method "mpc", live step stats)."""
    st = live.stats()
    short = st["mpc_steps"] < live.n and not live.finished      # a live input ends when it ends
    bad = st["mpc_missed_steps"] or st["mpc_inaccurate_steps"] or short
    warns = [f"live MPC ran {st['mpc_steps']} of {live.n} steps"] if short else []
    if st["mpc_missed_steps"]:
        warns.append(f"live MPC missed {st['mpc_missed_steps']} steps ({st['mpc_plan_steps']} followed the "
                     f"previous plan, {st['mpc_hold_steps']} held)")
    g = live.g
    for name, key, cap, unit in (("acceleration", "setpoint_max_leg_accel_m_s2", g.max_leg_accel, "m/s^2"),
                                 ("jerk", "setpoint_max_leg_jerk_m_s3", g.max_leg_jerk, "m/s^3")):
        if st[key] > cap * (1 + 1e-6):       # a hold stops the legs within one period
            warns.append(f"the setpoint stream asked the legs for {st[key]:.3g} {unit} of {name}, over the "
                         f"platform's {cap:.3g} {unit}" + (" (the holds after missed steps)" if st["mpc_hold_steps"]
                                                             else ""))
    return finish(problem, "mpc", "suboptimal" if bad else "optimal", live.trajectory(problem.signal.t, problem.r),
                  solve_time_s=float(sum(live.step_ms)) / 1e3, build_time_s=live.ctrl.build_time_s,
                  iterations=int(sum(live.iterations)), warnings=warns)


def table(summary: dict) -> str:
    """The thesis-style table (Tables II.2 / II.4 / II.6) of one run."""
    rows = [("RMS error", "rms_error_g_raw", "rms_error_g_lowpass"),
            ("max abs error", "max_abs_error_g_raw", "max_abs_error_g_lowpass")]
    if "rms_error_g_long_raw" in summary:     # a two-channel run: the longitudinal channel too
        rows += [("RMS error long", "rms_error_g_long_raw", "rms_error_g_long_lowpass"),
                 ("max abs long", "max_abs_error_g_long_raw", "max_abs_error_g_long_lowpass")]
    ref = summary.get("thesis_measured", {})
    f = lambda v: "   -    " if v is None else f"{v:.2E}"
    lines = [f"{summary['problem']} ({summary['cue_model']} cue model, {summary['method']}): "
             f"{summary['reason']}", f"{'':16s}{'raw [g]':>10s}{'1 Hz LP [g]':>13s}{'thesis LP [g]':>15s}"]
    for name, raw, lp in rows:
        lines.append(f"{name:16s}{f(summary.get(raw)):>10s}{f(summary.get(lp)):>13s}{f(ref.get(lp)):>15s}")
    return "\n".join(lines)
