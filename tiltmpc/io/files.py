"""The output files of one solution (figures: :mod:`tiltmpc.io.plots`).

``write_solution`` writes the CLI's contract files for one fit:

- ``trajectory.csv`` — header exactly ``t,a_ref,theta,omega,alpha,a_cue,pitch,pitch_rate,pitch_accel,
  surge,sway,a_ref_long,a_cue_long`` (s, m/s^2, rad, rad/s, rad/s^2, m/s^2, rad, rad/s, rad/s^2, m, m,
  m/s^2, m/s^2; :func:`trajectory_columns`);
- ``summary.json`` — ``method``, ``status``, ``rms_error_g``, ``max_abs_error_g``, ``solve_time_s``,
  ``limits`` {``max_rate_rad_s``, ``max_accel_rad_s2``, ``max_tilt_rad``}, ``segments`` (trapezoid
  methods) and more;
- ``setpoints.csv`` — leg lengths and rates at the controller rate (when inside the stroke);
- ``plot.png`` — reference vs cue, the cue error in mg, tilt and rate with the limit lines;
- ``manifest.json`` — written last: size and SHA-256 of each file above (a completion marker).

Every file is written to a temporary name and renamed into place (:mod:`tiltmpc.io.outdir`).
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from tiltmpc.errors import ProblemError, WorkspaceError
from tiltmpc.io.outdir import atomic_path, check_out_dir, drop_manifest, remove_stale_temporaries, write_manifest, write_text
from tiltmpc.io.plots import plot_solution
from tiltmpc.methods.dispatch import evaluate_segments
from tiltmpc.methods.settings_use import ignored_settings
from tiltmpc.model.pose import PoseTrajectory
from tiltmpc.platform.execution import execute, summary_keys, write_executed_csv
from tiltmpc.platform.setpoints import setpoints_summary, write_setpoints_csv
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.methods.result import FitResult
    from tiltmpc.model.cue import TiltTrajectory
    from tiltmpc.problem import Problem

TRAJECTORY_HEADER = ["t", "a_ref", "theta", "omega", "alpha", "a_cue",
                     "pitch", "pitch_rate", "pitch_accel", "surge", "sway", "a_ref_long", "a_cue_long"]
SOLUTION_FILES = ("trajectory.csv", "setpoints.csv", "executed.csv", "plot.png", "summary.json")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def _max_translation(traj: TiltTrajectory) -> float:
    """Largest plate-centre offset from home [m] (0 for a pure tilt)."""
    if not isinstance(traj, PoseTrajectory):
        return 0.0
    return float(np.max(np.hypot(traj.surge, traj.sway)))


def summary_dict(result: FitResult, problem: Problem) -> dict:
    m = result.metrics
    d = {
        "problem": problem.name,
        "method": result.method,
        "status": result.status,
        "rms_error_g": m.rms_error_g,
        "max_abs_error_g": m.max_abs_error_g,
        "rms_error_g_lowpass": m.rms_error_g_lowpass,
        "max_abs_error_g_lowpass": m.max_abs_error_g_lowpass,
        "solve_time_s": result.solve_time_s,
        "build_time_s": result.build_time_s,
        "iterations": result.iterations,
        "limits": problem.limits.as_dict(),
        "violations": m.violations.as_dict(),
        "rms_error_g_long": m.rms_error_g_long,
        "max_abs_error_g_long": m.max_abs_error_g_long,
        "rms_error_g_total": m.rms_error_g_total,
        "axis": problem.axis,
        "motion": problem.settings.motion,
        "cue_model": problem.settings.cue_model,
        "head_height_m": problem.head_height,
        "head_lever_m": problem.r,
        "max_translation_m": _max_translation(result.trajectory),
        "signal_duration_s": problem.signal.duration,
        "signal_rate_hz": round(1.0 / problem.signal.dt, 9),     # 1 / dt of a 100 Hz grid is 100.00000000000213
        # what was fitted: the source, column, units, time base, window, low-pass and scale, as loaded
        "signal_provenance": problem.signal.provenance,
        "signal_scale": problem.signal.scale,
        "warnings": list(result.warnings),
        # settings given for other methods (a problem's settings serve every method that fits it)
        "settings_not_used": ignored_settings(problem, result.method),
    }
    if result.segments is not None:
        d["segments"] = [s.as_dict() for s in result.segments]
    if problem.reference is not None and problem.reference.segments:
        ref = evaluate_segments(problem, problem.reference.segments, problem.reference.t_start)
        d["reference"] = {"source": problem.reference.source,
                          "segments": [s.as_dict() for s in problem.reference.segments],
                          "rms_error_g": ref.metrics.rms_error_g,
                          "max_abs_error_g": ref.metrics.max_abs_error_g,
                          "measured": problem.reference.measured}
    d.update(result.summary_keys())
    return _jsonable(d)


def trajectory_columns(result: FitResult, a_ref_long=None) -> list:
    """The columns of trajectory.csv (:data:`TRAJECTORY_HEADER`).  ``theta, omega, alpha`` are the
    roll of a pose, or the one tilt axis (as in the thesis problems); ``a_cue`` the lateral cue (the
    sway's contribution included), or the one axis' cue.  ``pitch`` is the pose's pitch
    (R = Ry(pitch) Rx(roll): positive lowers the nose), so on a one-axis pitch problem it is
    -theta (that axis is a rotation about -y); ``a_ref_long``/``a_cue_long`` the longitudinal
    reference and cue (on a one-axis pitch problem the signal and the cue; zeros when absent)."""
    tr = result.trajectory
    z = np.zeros(len(tr.t))
    if isinstance(tr, PoseTrajectory):
        pose = [tr.pitch, tr.pitch_rate, tr.pitch_accel, tr.surge, tr.sway, tr.a_cue_long]
    elif tr.axis == "pitch":
        pose = [-tr.theta, -tr.omega, -tr.alpha, z, z, tr.a_cue]
    else:
        pose = [z, z, z, z, z, z]
    if tr.axis == "pitch":
        ref_long = result.a_ref
    else:
        ref_long = z if a_ref_long is None else a_ref_long
    return [tr.t, result.a_ref, tr.theta, tr.omega, tr.alpha, tr.a_cue, *pose[:5], ref_long, pose[5]]


def write_trajectory_csv(path: str | Path, result: FitResult, a_ref_long=None) -> None:
    cols = trajectory_columns(result, a_ref_long)
    with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRAJECTORY_HEADER)
        for row in zip(*cols):
            w.writerow([f"{v:.10g}" for v in row])


def write_solution(result: FitResult, problem: Problem, out_dir: str | Path, plot: bool = True, manifest: bool = True) -> dict:
    """Write trajectory.csv, setpoints.csv, plot.png and summary.json into ``out_dir``, each
    atomically, then (``manifest``) ``manifest.json`` last; return the summary.

    The manifest is dropped first, so a folder interrupted while being rewritten is never taken
    for a complete result; files of an earlier run that this one does not write are removed."""
    out = check_out_dir(out_dir)          # created here; a folder that cannot be is an OutputError
    drop_manifest(out)
    remove_stale_temporaries(out)
    write_trajectory_csv(out / "trajectory.csv", result, problem.signal.a_long)
    summary = summary_dict(result, problem)
    summary.update(write_setpoints_for(result, problem, out))   # setpoints.csv, executed.csv, their keys
    if plot:
        plot_solution(result, problem, out / "plot.png")
    else:
        (out / "plot.png").unlink(missing_ok=True)
    write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    if manifest:
        write_manifest(out, solution_files(out), problem=problem.name, method=result.method)
    return summary


def solution_files(out_dir: str | Path) -> list[str]:
    """The contract files present in a solution folder (after :func:`write_solution`)."""
    return [n for n in SOLUTION_FILES if (Path(out_dir) / n).is_file()]


def write_setpoints_for(result: FitResult, problem: Problem, out_dir: str | Path) -> dict:
    """Write ``setpoints.csv`` and ``executed.csv`` of the result's execution stage (computed here if
    the result has none) and return the summary keys ``platform``, ``leg_min_m``, ``leg_max_m``,
    ``setpoints_rate_hz`` and the executed figures (:func:`tiltmpc.platform.execution.summary_keys`); if the
    trajectory has no valid setpoints, neither CSV is written and the error goes under
    ``setpoints_error``."""
    out = Path(out_dir)
    d = setpoints_summary(problem.platform)
    ex = getattr(result, "execution", None)
    err = getattr(result, "setpoints_error", None)
    if ex is None and err is None:
        try:
            a_ref = getattr(result, "a_ref", None)
            ex = execute(result.trajectory, np.zeros(len(result.trajectory.t)) if a_ref is None else a_ref,
                         problem.platform, problem.settings.controller_rate_hz,
                         a_ref_long=getattr(getattr(problem, "signal", None), "a_long", None))
        except (WorkspaceError, ProblemError) as exc:
            err = str(exc)
    if ex is None:
        for name in ("setpoints.csv", "executed.csv"):
            (out / name).unlink(missing_ok=True)   # never leave a stale file from an earlier run
        d["setpoints_error"] = err
        return d
    with atomic_path(out / "setpoints.csv") as tmp:
        write_setpoints_csv(tmp, ex.setpoints)
    with atomic_path(out / "executed.csv") as tmp:
        write_executed_csv(tmp, ex)
    d["setpoints_rate_hz"] = ex.setpoints.rate_hz
    metrics = getattr(result, "metrics", None)
    if metrics is not None:
        d.update(summary_keys(ex, metrics))
    return d
