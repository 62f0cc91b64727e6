"""Output files and figures (the only matplotlib importer).

``write_solution`` writes the CLI's contract files for one fit:

- ``trajectory.csv`` — header exactly ``t,a_ref,theta,omega,alpha,a_cue`` (s, m/s^2, rad, rad/s,
  rad/s^2, m/s^2);
- ``summary.json`` — ``method``, ``status``, ``rms_error_g``, ``max_abs_error_g``, ``solve_time_s``,
  ``limits`` {``max_rate_rad_s``, ``max_accel_rad_s2``, ``max_tilt_rad``}, ``segments`` (trapezoid
  methods) and more;
- ``plot.png`` — reference vs cue, tilt and rate (thesis Figures II.12-II.16).
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from .cue import G

TRAJECTORY_HEADER = ["t", "a_ref", "theta", "omega", "alpha", "a_cue"]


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
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRAJECTORY_HEADER)
        for row in zip(*cols):
            w.writerow([f"{v:.10g}" for v in row])


def write_solution(result, problem, out_dir, plot: bool = True) -> dict:
    """Write trajectory.csv, summary.json and plot.png into ``out_dir``; return the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_trajectory_csv(out / "trajectory.csv", result)
    summary = summary_dict(result, problem)
    summary.update(write_setpoints_for(result, problem, out))   # setpoints.csv, executed.csv, their keys
    if plot:
        plot_solution(result, problem, out / "plot.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_solution(result, problem, path) -> None:
    plt = _pyplot()
    tr = result.trajectory
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax[0].plot(tr.t, result.a_ref / G, "k-", lw=1.2, label="reference")
    ax[0].plot(tr.t, tr.a_cue / G, "C1-", lw=1.0, label=f"cue ({result.method})")
    ax[0].set_ylabel("acceleration [g]")
    ax[0].legend(loc="best")
    ax[0].set_title(f"{problem.name}: {result.method}, RMS {result.metrics.rms_error_g:.2e} g, "
                    f"max {result.metrics.max_abs_error_g:.2e} g ({result.status})")
    ax[1].plot(tr.t, np.degrees(tr.theta), "C0-")
    ax[1].axhline(math.degrees(problem.limits.max_tilt), color="r", ls=":", lw=0.8)
    ax[1].axhline(-math.degrees(problem.limits.max_tilt), color="r", ls=":", lw=0.8)
    ax[1].set_ylabel("tilt [deg]")
    ax[2].plot(tr.t, np.degrees(tr.omega), "C2-")
    for s in (1, -1):
        ax[2].axhline(s * math.degrees(problem.limits.max_rate), color="r", ls=":", lw=0.8)
    ax[2].set_ylabel("tilt rate [deg/s]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_setpoints_for(result, problem, out_dir) -> dict:
    """Write ``setpoints.csv`` and ``executed.csv`` of the result's execution stage (computed here if
    the result has none) and return the summary keys ``platform``, ``leg_min_m``, ``leg_max_m``,
    ``setpoints_rate_hz`` and the executed figures (:func:`tiltmpc.execution.summary_keys`); if the
    trajectory has no valid setpoints, neither CSV is written and the error goes under
    ``setpoints_error``."""
    from .errors import ProblemError, WorkspaceError
    from .execution import execute, summary_keys, write_executed_csv
    from .setpoints import setpoints_summary, write_setpoints_csv

    out = Path(out_dir)
    d = setpoints_summary(problem.platform)
    ex = getattr(result, "execution", None)
    err = (getattr(result, "extra", None) or {}).get("setpoints_error")
    if ex is None and err is None:
        try:
            a_ref = getattr(result, "a_ref", None)
            ex = execute(result.trajectory, np.zeros(len(result.trajectory.t)) if a_ref is None else a_ref,
                         problem.platform, problem.settings.controller_rate_hz)
        except (WorkspaceError, ProblemError) as exc:
            err = str(exc)
    if ex is None:
        for name in ("setpoints.csv", "executed.csv"):
            (out / name).unlink(missing_ok=True)   # never leave a stale file from an earlier run
        d["setpoints_error"] = err
        return d
    write_setpoints_csv(out / "setpoints.csv", ex.setpoints)
    write_executed_csv(out / "executed.csv", ex)
    d["setpoints_rate_hz"] = ex.setpoints.rate_hz
    metrics = getattr(result, "metrics", None)
    if metrics is not None:
        d.update(summary_keys(ex, metrics))
    return d


def plot_reachable_tilt(directions, tilts, path, title: str = "reachable tilt") -> None:
    """Polar plot of the largest tilt [rad] about each horizontal axis direction [rad from +x]."""
    plt = _pyplot()
    d = np.append(np.asarray(directions, float), directions[0])
    r = np.degrees(np.append(np.asarray(tilts, float), tilts[0]))
    fig = plt.figure(figsize=(5.5, 5.5))
    ax = fig.add_subplot(projection="polar")
    ax.plot(d, r, "C0-", lw=1.5)
    ax.fill(d, r, "C0", alpha=0.15)
    ax.set_title(f"{title} [deg] (tilt axis azimuth from +x)")
    ax.set_rlim(0, max(r) * 1.1)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_run(t, a_ref, a_measured, dt, path, title: str = "live run") -> None:
    """Reference vs measured head acceleration of a live run (raw and 1 Hz low-passed), in g."""
    from .signals import lowpass

    plt = _pyplot()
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
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------
# batch comparison (tiltmpc.batch.compare): Markdown table and overview figure
# ------------------------------------------------------------------------------------------
def _cnum(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def comparison_markdown(comp) -> str:
    """Per problem: RMS / max error of each method, ratios to the baseline, violations, times."""
    from .batch import VIOLATION_TOL

    ms = list(comp.methods)
    others = [m for m in ms if m != "baseline"]

    def f(v, fmt):
        x = _cnum(v)
        return fmt.format(x) if math.isfinite(x) else "—"

    has_mpc = "mpc" in ms
    head = (["problem"] + [f"RMS {m} [g]" for m in ms] + [f"RMS {m}/base" for m in others]
            + [f"max {m}/base" for m in others] + ["violations"] + [f"t {m} [s]" for m in ms]
            + [f"perceived RMS {m} [g]" for m in ms] + (["MPC no-preview/full RMS"] if has_mpc else [])
            + [f"executed RMS {m} [g]" for m in ms])
    lines = ["# Comparison against the plain trapezoid baseline", "",
             "Ratios are method / baseline (< 1: better than the baseline) of the executed errors (what the "
             "platform does with the jerk-limited setpoints; the fitted errors where a row has none). Violations list the "
             f"methods whose worst limit excess is above {VIOLATION_TOL:g} of its cap.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" + "---:|" * (len(head) - 1)]
    for e in comp.problems:
        rs = e["methods"]
        cells = [e["problem"]]
        cells += [f(rs[m].get("rms_error_g"), "{:.2e}") if m in rs and rs[m]["status"] not in ("error", "skipped")
                  else (rs[m]["status"] if m in rs else "—") for m in ms]
        cells += [f(e.get(f"{m}_rms_ratio"), "{:.3f}") for m in others]
        cells += [f(e.get(f"{m}_max_ratio"), "{:.3f}") for m in others]
        viol = [f"{m} {100 * _cnum(rs[m].get('worst_violation')):.2g} % {rs[m].get('worst_violation_limit')}"
                for m in ms if m in rs and _cnum(rs[m].get("worst_violation")) > VIOLATION_TOL]
        cells.append(", ".join(viol) or "none")
        cells += [f(rs[m].get("solve_time_s"), "{:.2f}") if m in rs else "—" for m in ms]
        cells += [f(rs[m].get("perceived_rms_error_g"), "{:.2e}") if m in rs else "—" for m in ms]
        if has_mpc:
            mp = rs.get("mpc", {})
            full, none = _cnum(mp.get("rms_error_g")), _cnum(mp.get("mpc_nopreview_rms_error_g"))
            cells.append(f"{none / full:.2f}" if math.isfinite(none) and full > 0 else "—")
        cells += [f(rs[m].get("executed_rms_error_g"), "{:.2e}") if m in rs else "—" for m in ms]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Totals", ""]
    for m, t in comp.totals.items():
        losses = ", ".join(f"{p} (RMS x{r:.3f})" for p, r in t["losses"].items()) or "none"
        lines.append(f"- **{m}** vs baseline on {t['compared']} problems: better on {t['wins']}, equal on "
                     f"{t['ties']}, worse on {len(t['losses'])} ({losses}); RMS improvement factor "
                     f"baseline/{m}: median {t['median_factor']:.3g} (range {t['min_factor']:.3g} to "
                     f"{t['max_factor']:.3g}); problems with a limit violated: "
                     f"{', '.join(t['violations']) or 'none'}.")
    if has_mpc:
        loss = sorted(_cnum(e["methods"]["mpc"].get("mpc_nopreview_rms_error_g")) / _cnum(e["methods"]["mpc"].get("rms_error_g"))
                      for e in comp.problems if "mpc" in e["methods"]
                      and _cnum(e["methods"]["mpc"].get("rms_error_g")) > 0
                      and math.isfinite(_cnum(e["methods"]["mpc"].get("mpc_nopreview_rms_error_g"))))
        if loss:
            lines.append(f"- **mpc without preview** (a live driver holding the current value) vs full preview: "
                         f"RMS x{loss[len(loss) // 2]:.3g} median (range x{loss[0]:.3g} to x{loss[-1]:.3g}) "
                         f"on {len(loss)} problems.")
    return "\n".join(lines) + "\n"


def plot_comparison(comp, path) -> None:
    """One overview figure: RMS and max error per problem and method (log scale)."""
    plt = _pyplot()
    names = [e["problem"] for e in comp.problems]
    ms = list(comp.methods)
    x = np.arange(len(names))
    w = 0.8 / max(len(ms), 1)
    fig, ax = plt.subplots(2, 1, figsize=(max(8, 0.55 * len(names) + 2), 8), sharex=True)
    for k, key, label in ((0, "rms_error_g", "RMS error [g]"), (1, "max_abs_error_g", "max |error| [g]")):
        for j, m in enumerate(ms):
            vals = [_cnum(e["methods"].get(m, {}).get(key)) for e in comp.problems]
            vals = [v if math.isfinite(v) and v > 0 else np.nan for v in vals]
            ax[k].bar(x + (j - (len(ms) - 1) / 2) * w, vals, w, label=m)
        ax[k].set_yscale("log")
        ax[k].set_ylabel(label)
        ax[k].grid(alpha=0.3, axis="y")
    t = comp.totals.get("nlp")
    title = "cue error per problem and method"
    if t:
        title += f" — NLP better than baseline on {t['wins']}/{t['compared']}, median x{t['median_factor']:.2f}"
    ax[0].set_title(title)
    ax[0].legend(loc="best", fontsize=8)
    ax[1].set_xticks(x)
    ax[1].set_xticklabels(names, rotation=60, ha="right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
