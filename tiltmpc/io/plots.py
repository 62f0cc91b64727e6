"""Figures of a solution, a reachable-tilt map and a live run (the only matplotlib importer).

Accelerations are plotted in g and mg, angles in degrees; every figure is written atomically.
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from pathlib import Path

from tiltmpc.io.outdir import atomic_path
from tiltmpc.metrics.vestibular import ROTATION_THRESHOLD
from tiltmpc.signals.signal import lowpass
from tiltmpc.units import G
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # annotations only (no import at run time, no cycle)
    from tiltmpc.methods.result import FitResult
    from tiltmpc.problem import Problem


def pyplot():
    """matplotlib.pyplot on the Agg backend (this module is the only matplotlib importer)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: str | Path, dpi: int = 110) -> None:
    """PNG written atomically (temporary file + rename)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight")


def solution_figure(result: FitResult, problem: Problem):
    """Reference vs cue [g], cue error [mg], tilt [deg] and tilt rate [deg/s] with every limit
    line labelled: tilt cap and stroke-limited tilt, rate cap, and the 3 deg/s perception
    threshold of tilt rate (Groen & Bles 2004, thesis sec. I.3)."""
    plt = pyplot()
    tr, m, lim = result.trajectory, result.metrics, problem.limits
    fig, ax = plt.subplots(4, 1, figsize=(9.5, 9.5), sharex=True, height_ratios=[3, 2, 2, 2])
    ax[0].plot(tr.t, result.a_ref / G, "k-", lw=1.2, label="reference")
    ax[0].plot(tr.t, tr.a_cue / G, "C1-", lw=1.0, label=f"cue ({result.method})")
    ax[0].set_ylabel("acceleration [g]")
    ax[0].set_title(f"{problem.name}: {result.method} ({result.status}), {_error_text(m, problem.two_channel)}")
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
    if hasattr(tr, "a_cue_long"):
        _pose_lines(ax, tr, problem.signal.a_long, result.method)
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    fig.tight_layout()
    return fig


def _error_text(m, two_channel: bool) -> str:
    """The title's error figures [mg]: on a two-channel problem both channels and their total
    sqrt(lat^2 + long^2), the figure compare ranks on (the lateral alone understates it)."""
    if not two_channel:
        return f"RMS error {1e3 * m.rms_error_g:.3g} mg, max {1e3 * m.max_abs_error_g:.3g} mg"
    lat = m.rms_error_g if m.rms_error_g_lat is None else m.rms_error_g_lat
    return (f"RMS error {1e3 * m.rms_error_g_total:.3g} mg (lateral {1e3 * lat:.3g}, "
            f"longitudinal {1e3 * m.rms_error_g_long:.3g})")


def _pose_lines(ax, tr, a_long, method: str) -> None:
    """A pose fit's longitudinal channel, pitch and translation on the solution figure's panels
    (the lateral ones are the roll's)."""
    if a_long is not None:
        ax[0].plot(tr.t, a_long / G, "k--", lw=1.0, label="reference, longitudinal")
        ax[0].plot(tr.t, tr.a_cue_long / G, "C4--", lw=1.0, label=f"cue, longitudinal ({method})")
        ax[1].plot(tr.t, 1e3 * (tr.a_cue_long - a_long) / G, "C5--", lw=1.0, label="longitudinal error")
    ax[2].plot(tr.t, np.degrees(tr.pitch), "C0--", label="pitch (tilt above: roll)")
    ax[3].plot(tr.t, np.degrees(tr.pitch_rate), "C2--", label="pitch rate")
    if np.any(tr.surge) or np.any(tr.sway):
        tw = ax[2].twinx()
        tw.plot(tr.t, 100 * tr.sway, "C8-", lw=0.9, label="sway [cm]")
        tw.plot(tr.t, 100 * tr.surge, "C9-", lw=0.9, label="surge [cm]")
        tw.set_ylabel("translation [cm]")
        tw.legend(loc="lower left", bbox_to_anchor=(1.01, 0.0), fontsize=8, borderaxespad=0.0)


def _limit_lines(ax, value: float, color, ls, label: str) -> None:
    ax.axhline(value, color=color, ls=ls, lw=0.9, label=label)
    ax.axhline(-value, color=color, ls=ls, lw=0.9)


def plot_solution(result: FitResult, problem: Problem, path: str | Path) -> None:
    plt = pyplot()
    fig = solution_figure(result, problem)
    save_figure(fig, path)
    plt.close(fig)


def plot_reachable_tilt(directions: ArrayLike, tilts: ArrayLike, path: str | Path, title: str = "reachable tilt") -> None:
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


def plot_run(t: ArrayLike, a_ref: ArrayLike, a_measured: ArrayLike, dt: float, path: str | Path, title: str = "live run") -> None:
    """Reference vs measured head acceleration of a live run (raw and 1 Hz low-passed), in g."""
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
