"""Output files and figures (the only matplotlib importer).

``write_solution`` writes the CLI's contract files for one fit:

- ``trajectory.csv`` — header exactly ``t,a_ref,theta,omega,alpha,a_cue`` (s, m/s^2, rad, rad/s,
  rad/s^2, m/s^2);
- ``summary.json`` — ``method``, ``status``, ``rms_error_g``, ``max_abs_error_g``, ``solve_time_s``,
  ``limits`` {``max_rate_rad_s``, ``max_accel_rad_s2``, ``max_tilt_rad``}, ``segments`` (trapezoid
  methods) and more;
- ``setpoints.csv`` — leg lengths and rates at the controller rate (when inside the stroke);
- ``plot.png`` — reference vs cue, the cue error in mg, tilt and rate with the limit lines;
- ``manifest.json`` — written last: size and SHA-256 of each file above (a completion marker).

Every file is written to a temporary name and renamed into place (:mod:`tiltmpc.outdir`).
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from .cue import G
from .outdir import atomic_path, drop_manifest, remove_stale_temporaries, write_manifest, write_text

TRAJECTORY_HEADER = ["t", "a_ref", "theta", "omega", "alpha", "a_cue"]
SOLUTION_FILES = ("trajectory.csv", "setpoints.csv", "plot.png", "summary.json")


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


def summary_dict(result, problem) -> dict:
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
        "axis": problem.axis,
        "head_lever_m": problem.r,
        "signal_duration_s": problem.signal.duration,
        "signal_rate_hz": 1.0 / problem.signal.dt,
        "warnings": list(result.warnings),
    }
    if result.segments is not None:
        d["segments"] = [s.as_dict() for s in result.segments]
    if problem.reference is not None and problem.reference.segments:
        from .fit import evaluate_segments
        ref = evaluate_segments(problem, problem.reference.segments, problem.reference.t_start)
        d["reference"] = {"source": problem.reference.source,
                          "segments": [s.as_dict() for s in problem.reference.segments],
                          "rms_error_g": ref.metrics.rms_error_g,
                          "max_abs_error_g": ref.metrics.max_abs_error_g,
                          "measured": problem.reference.measured}
    d.update(result.extra)
    return _jsonable(d)


def write_trajectory_csv(path, result) -> None:
    tr = result.trajectory
    cols = [tr.t, result.a_ref, tr.theta, tr.omega, tr.alpha, tr.a_cue]
    with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRAJECTORY_HEADER)
        for row in zip(*cols):
            w.writerow([f"{v:.10g}" for v in row])


def write_solution(result, problem, out_dir, plot: bool = True, manifest: bool = True) -> dict:
    """Write trajectory.csv, setpoints.csv, plot.png and summary.json into ``out_dir``, each
    atomically, then (``manifest``) ``manifest.json`` last; return the summary.

    The manifest is dropped first, so a folder interrupted while being rewritten is never taken
    for a complete result; files of an earlier run that this one does not write are removed."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    drop_manifest(out)
    remove_stale_temporaries(out)
    write_trajectory_csv(out / "trajectory.csv", result)
    summary = summary_dict(result, problem)
    summary.update(write_setpoints_for(result, problem, out))   # setpoints.csv + platform keys
    if plot:
        plot_solution(result, problem, out / "plot.png")
    else:
        (out / "plot.png").unlink(missing_ok=True)
    write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    if manifest:
        write_manifest(out, solution_files(out), problem=problem.name, method=result.method)
    return summary


def solution_files(out_dir) -> list[str]:
    """The contract files present in a solution folder (after :func:`write_solution`)."""
    return [n for n in SOLUTION_FILES if (Path(out_dir) / n).is_file()]


def pyplot():
    """matplotlib.pyplot on the Agg backend (this module is the only matplotlib importer)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path, dpi: int = 110) -> None:
    """PNG written atomically (temporary file + rename)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight")


def solution_figure(result, problem):
    """Reference vs cue [g], cue error [mg], tilt [deg] and tilt rate [deg/s] with every limit
    line labelled: tilt cap and stroke-limited tilt, rate cap, and the 3 deg/s perception
    threshold of tilt rate (Groen & Bles 2004, thesis sec. I.3)."""
    from .vestibular import ROTATION_THRESHOLD

    plt = pyplot()
    tr, m, lim = result.trajectory, result.metrics, problem.limits
    fig, ax = plt.subplots(4, 1, figsize=(9.5, 9.5), sharex=True, height_ratios=[3, 2, 2, 2])
    ax[0].plot(tr.t, result.a_ref / G, "k-", lw=1.2, label="reference")
    ax[0].plot(tr.t, tr.a_cue / G, "C1-", lw=1.0, label=f"cue ({result.method})")
    ax[0].set_ylabel("acceleration [g]")
    ax[0].set_title(f"{problem.name}: {result.method} ({result.status}), RMS error "
                    f"{1e3 * m.rms_error_g:.3g} mg, max {1e3 * m.max_abs_error_g:.3g} mg")
    ax[1].plot(tr.t, 1e3 * (tr.a_cue - result.a_ref) / G, "C3-", lw=1.0, label="cue − reference")
    ax[1].axhline(0.0, color="k", lw=0.5)
    ax[1].set_ylabel("error [mg]")
    ax[2].plot(tr.t, np.degrees(tr.theta), "C0-", label="tilt")
    _limit_lines(ax[2], math.degrees(lim.max_tilt), "r", ":", f"tilt cap ±{math.degrees(lim.max_tilt):.3g}°")
    lo, hi = problem.platform.tilt_range(problem.axis)
    if min(-lo, hi) < lim.max_tilt:
        ax[2].axhline(math.degrees(hi), color="m", ls="--", lw=0.8, label="stroke limit")
        ax[2].axhline(math.degrees(lo), color="m", ls="--", lw=0.8)
    ax[2].set_ylabel("tilt [deg]")
    ax[3].plot(tr.t, np.degrees(tr.omega), "C2-", label="tilt rate")
    _limit_lines(ax[3], math.degrees(lim.max_rate), "r", ":", f"rate cap ±{math.degrees(lim.max_rate):.3g}°/s")
    th = math.degrees(ROTATION_THRESHOLD)
    _limit_lines(ax[3], th, "0.4", "--", f"perception threshold ±{th:.3g}°/s")
    ax[3].set_ylabel("tilt rate [deg/s]")
    ax[3].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    fig.tight_layout()
    return fig


def _limit_lines(ax, value: float, color, ls, label: str) -> None:
    ax.axhline(value, color=color, ls=ls, lw=0.9, label=label)
    ax.axhline(-value, color=color, ls=ls, lw=0.9)


def plot_solution(result, problem, path) -> None:
    plt = pyplot()
    fig = solution_figure(result, problem)
    save_figure(fig, path)
    plt.close(fig)


def write_setpoints_for(result, problem, out_dir) -> dict:
    """Write ``setpoints.csv`` (problem's controller rate) and return the summary keys ``platform``,
    ``leg_min_m``, ``leg_max_m`` (+ ``setpoints_rate_hz``); if the trajectory leaves the stroke or
    the leg speed limit, no CSV is written and the error goes under ``setpoints_error``."""
    from .errors import ProblemError, WorkspaceError
    from .setpoints import make_setpoints, setpoints_summary, write_setpoints_csv

    path = Path(out_dir) / "setpoints.csv"
    d = setpoints_summary(problem.platform)
    try:
        sp = make_setpoints(result.trajectory, problem.platform, problem.settings.controller_rate_hz)
    except (WorkspaceError, ProblemError) as exc:
        path.unlink(missing_ok=True)   # never leave a stale file from an earlier run
        d["setpoints_error"] = str(exc)
        return d
    with atomic_path(path) as tmp:
        write_setpoints_csv(tmp, sp)
    d["setpoints_rate_hz"] = sp.rate_hz
    return d


def plot_reachable_tilt(directions, tilts, path, title: str = "reachable tilt") -> None:
    """Polar plot of the largest tilt [rad] about each horizontal axis direction [rad from +x]."""
    plt = pyplot()
    d = np.append(np.asarray(directions, float), directions[0])
    r = np.degrees(np.append(np.asarray(tilts, float), tilts[0]))
    fig = plt.figure(figsize=(5.5, 5.5))
    ax = fig.add_subplot(projection="polar")
    ax.plot(d, r, "C0-", lw=1.5)
    ax.fill(d, r, "C0", alpha=0.15)
    ax.set_title(f"{title} [deg] (tilt axis azimuth from +x)")
    ax.set_rlim(0, max(r) * 1.1)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_run(t, a_ref, a_measured, dt, path, title: str = "live run") -> None:
    """Reference vs measured head acceleration of a live run (raw and 1 Hz low-passed), in g."""
    from .signals import lowpass

    plt = pyplot()
    a_ref, a_m = np.asarray(a_ref, float) / G, np.asarray(a_measured, float) / G
    a_lp = lowpass(a_m, dt, 1.0)
    fig, (ax, ae) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax.plot(t, a_m, "C7", lw=0.6, label="measured (raw)")
    ax.plot(t, a_lp, "C1", lw=1.5, label="measured, 1 Hz low-pass")
    ax.plot(t, a_ref, "C0--", lw=1.5, label="reference")
    ax.set_ylabel("acceleration [g]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ae.plot(t, a_lp - a_ref, "C3", lw=1.2)
    ae.set_ylabel("LP error [g]")
    ae.set_xlabel("t [s]")
    for a in (ax, ae):
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
