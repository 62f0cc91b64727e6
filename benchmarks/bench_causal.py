"""Causal MPC (no preview) against the best-tuned classical tilt channel, under the same limits.

For every bundled problem (``problems/``; logs where ``../shared/data`` is present) and for a
held-out set of manoeuvres generated here with other parameters (used to choose the predictor
and its time constant, never the bundled problems), both run with ``mpc_preview = "none"``:

* ``classic`` -- ``solve(problem, "classic")``: 2nd-order low-pass (zeta = 1) -> asin -> rate
  limiter -> acceleration limiter, its natural frequency swept for the lowest RMS on that problem
  (on a two-channel problem a roll and a pitch channel, each swept);
* ``mpc`` with each predictor of :mod:`tiltmpc.methods.predict` (``hold``, ``decay``, ``trend``, ``ar``).

Ratio = MPC RMS / classic RMS (target <= 0.8), both channels together where there are two.  Both keep every cap (tilt, stroke, rate, accel).

Run: .venv/bin/python benchmarks/bench_causal.py [--held-out-only] [--no-bounds]
(about 5 min on 2 cores; writes the RESULTS.md section "causal MPC vs classic").
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc.batch.runner import discover  # noqa: E402
from tiltmpc.errors import DataMissingError  # noqa: E402
from tiltmpc.solution import solve  # noqa: E402
from tiltmpc.methods.classic import OMEGA_N_SWEEP  # noqa: E402
from tiltmpc.methods.mpc import fit_mpc  # noqa: E402
from tiltmpc.methods.mpc_qp import config_from_problem  # noqa: E402
from tiltmpc.units import G  # noqa: E402
from tiltmpc.signals.maneuvers import double_lane_change, roundabout_pass, sine_with_dwell, slalom, speed_event, steady_circle, path_signal
from tiltmpc.problem import Limits, Problem, Settings  # noqa: E402
from tiltmpc.problem_file import load_problem  # noqa: E402
from tiltmpc.signals.signal import add_noise  # noqa: E402
from tiltmpc.signals.thesis_signals import drift, roundabout  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PREDICTORS = ("hold", "decay", "trend", "ar")
THRESHOLD = math.radians(3.0)     # [rad/s] canal rotation threshold
CANAL_WEIGHT = 10.0               # w_rate_excess of the "canal term" column [1/(rad/s)^2 /s]


def held_out() -> list[Problem]:
    """Manoeuvres of the library's kinds with other parameters (6 deg/s, 18 deg, some noisy)."""
    lim = Limits(max_rate=math.radians(6.0), max_accel=math.radians(100.0), max_tilt=math.radians(18.0))
    sigs = [
        ("ho_roundabout_pass", roundabout_pass(radius_m=12.0, circulate_kmh=25.0, circulate_deg=220.0), "roll"),
        ("ho_lane_change", double_lane_change(speed_kmh=60.0).scaled(0.2), "roll"),
        ("ho_circle", steady_circle(radius_m=60.0, speed_kmh=45.0), "roll"),
        ("ho_slalom", slalom(speed_kmh=40.0, cone_spacing_m=30.0, offset_m=1.0).scaled(0.6), "roll"),
        ("ho_sine_dwell", sine_with_dwell(speed_kmh=60.0, peak_g=0.3, freq_hz=0.5), "roll"),
        ("ho_s_curve", path_signal([{"length_m": 40.0, "kappa_start": 0.0, "kappa_end": 0.01},
                                    {"turn_deg": 40.0, "radius_m": 100.0},
                                    {"length_m": 80.0, "kappa_start": 0.01, "kappa_end": -0.01},
                                    {"turn_deg": 40.0, "radius_m": -100.0},
                                    {"length_m": 40.0, "kappa_start": -0.01, "kappa_end": 0.0}],
                                   speed_kmh=55.0), "roll"),
        ("ho_braking", speed_event(speed_kmh=((0.0, 70.0), (4.0, 70.0), (8.0, 0.0)), onset_s=0.6).scaled(0.5),
         "pitch"),
        ("ho_roundabout_thesis", add_noise(roundabout(speed_kmh=30.0, radius_m=25.0), 0.005, seed=3), "roll"),
        ("ho_drift", add_noise(drift(speed_kmh=45.0, radius_m=40.0, curve_deg=120.0), 0.005, seed=4), "roll"),
    ]
    return [Problem(name, s, limits=lim, axis=axis, method="mpc", settings=Settings(mpc_preview="none"),
                    provenance="benchmarks/bench_causal.py held-out") for name, s, axis in sigs]


def bundled() -> list[Problem]:
    out = []
    for f in discover([ROOT / "problems"]):
        try:
            p = load_problem(f)
        except DataMissingError:
            continue
        out.append(replace(p, settings=replace(p.settings, mpc_preview="none")))
    return out


def with_predictor(p: Problem, kind: str, tau: float | None = None) -> Problem:
    s = replace(p.settings, mpc_predictor=kind)
    if tau is not None:
        s = replace(s, mpc_predictor_tau_s=tau)
    return replace(p, settings=s)


def above_threshold_s(traj) -> float:
    """Seconds the tilt rate spends above the canals' threshold (3 deg/s)."""
    return float(np.sum(np.abs(traj.omega) > THRESHOLD) * (traj.t[1] - traj.t[0]))


def onset_bound(p: Problem) -> float:
    """RMS [g] (both channels: sqrt(lat^2 + long^2)) of the best trajectory that is at rest at home
    until the signal first leaves 0 (|a| > 1e-6 g in either channel) and knows the whole signal from
    then on (the free form on the rest of the signal, its own cue model).  A time-invariant causal
    controller at rest under zero input (the MPC, the classic channel) is still at rest at that
    instant, so none can do better; on a signal noisy from its first sample this is the plain
    free-form bound."""
    s = p.signal
    mag = np.abs(s.a) if s.a_long is None else np.hypot(s.a, s.a_long)
    k = max(int(np.argmax(mag > 1e-6 * G)) - 1, 0)
    if k == 0:
        return solve(p, "freeform").metrics.rms_error_g_total
    rest = solve(replace(p, signal=s.window(s.t[k], None)), "freeform")
    n = rest.trajectory.t.size
    before = float(np.sum(mag[:k] ** 2)) / G ** 2
    return float(np.sqrt((before + n * rest.metrics.rms_error_g_total ** 2) / (k + n)))


def _sweep_total(d) -> tuple[float, ...]:
    """The classic's RMS [g] at every swept wn: on two channels both at that wn, sqrt(roll^2 + pitch^2)
    of their one-axis sweeps (the rigid-body cross-axis terms left out: the fixed-wn column only)."""
    if d.pitch_omega_n_rad_s is None:
        return d.sweep_rms_g
    return tuple(float(x) for x in np.hypot(d.sweep_rms_g, d.pitch_sweep_rms_g))


def evaluate(problems, predictors=PREDICTORS, tau=None, bounds=False) -> list[dict]:
    rows = []
    for p in problems:
        t0 = time.perf_counter()
        c = solve(p, "classic")
        row = {"problem": p.name, "classic": c.metrics.rms_error_g_total, "wn": c.details.omega_n_rad_s,
               "sweep": _sweep_total(c.details), "ok": {"classic": not c.metrics.violations.any(1e-9)},
               "above": {"classic": above_threshold_s(c.trajectory)}}
        runs = [(k, with_predictor(p, k, tau), {}) for k in predictors]
        runs.append(("canal", with_predictor(p, "trend", tau), {"w_rate_excess": CANAL_WEIGHT}))
        for k, pk, over in runs:
            m = fit_mpc(pk, config_from_problem(pk, **over))
            row[k] = m.metrics.rms_error_g_total
            row["ok"][k] = not m.metrics.violations.any(1e-9)
            row["above"][k] = above_threshold_s(m.trajectory)
        if bounds:
            full = replace(p, settings=replace(p.settings, mpc_preview="full"))
            row["full"] = solve(full, "mpc").metrics.rms_error_g_total
            row["freeform"] = solve(p, "freeform").metrics.rms_error_g_total
            row["onset"] = onset_bound(p)
        row["time_s"] = time.perf_counter() - t0
        print(" ".join(f"{k}={v:.4f}" for k, v in row.items() if isinstance(v, float)), p.name, flush=True)
        rows.append(row)
    return rows


def fixed_wn(rows) -> int:
    """Index in the classic sweep of the one natural frequency best over ``rows`` (geometric mean)."""
    logs = np.array([np.log(np.maximum(r["sweep"], 1e-12)) for r in rows])
    return int(np.argmin(logs.mean(axis=0)))


def _ratio_cell(r, k) -> str:
    return f"{r[k]:.4f} ({r[k] / r['classic']:.2f})" + ("" if r["ok"].get(k, True) else " **violates**")


def table(rows, predictors, i_fixed: int) -> str:
    extra = [k for k in ("full", "freeform", "onset") if k in rows[0]]
    names = {"full": "MPC full preview", "freeform": "free form (knows all)",
             "onset": "bound: at rest until onset"}
    cols = [f"MPC {k}" for k in predictors] + ["MPC trend + canal term", "MPC best of these (hindsight)"] + \
        [names[k] for k in extra]
    head = (f"| problem | classic RMS [g] (best wn, hindsight) | best wn [rad/s] | classic at wn = "
            f"{OMEGA_N_SWEEP[i_fixed]:.2f} [g] (ratio to best) | " + " | ".join(f"{c} [g] (ratio)" for c in cols) + " |")
    lines = [head, "|" + "---|" * (4 + len(cols))]
    keys = list(predictors) + ["canal", "best"] + extra
    for r in rows:
        r["best"] = min(r[k] for k in list(predictors) + ["canal"])
        fx = r["sweep"][i_fixed]
        lines.append(f"| {r['problem']} | {r['classic']:.4f} | {r['wn']:.2f} | {fx:.4f} ({fx / r['classic']:.2f}) | "
                     + " | ".join(_ratio_cell(r, k) for k in keys) + " |")
    worst = {k: max(r[k] / r["classic"] for r in rows) for k in keys}
    met = {k: sum(r[k] <= 0.8 * r["classic"] for r in rows) for k in keys}
    lines.append("| **worst ratio / met (<= 0.8)** | | | | " + " | ".join(
        f"{worst[k]:.2f} / {met[k]}/{len(rows)}" for k in keys) + " |")
    above = " | ".join(f"{k} {sum(r['above'][k] for r in rows):.1f} s" for k in ["classic", "trend", "canal"])
    lines.append(f"\nTime with the tilt rate above 3 deg/s, summed over these problems: {above}.")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--held-out-only", action="store_true")
    ap.add_argument("--predictors", default=",".join(PREDICTORS))
    ap.add_argument("--tau", type=float, default=None, help="override mpc_predictor_tau_s")
    ap.add_argument("--no-bounds", action="store_true", help="skip the full-preview MPC and the free-form bounds")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--rows-json", default=None, help="also write the rows (all figures) to this JSON file")
    args = ap.parse_args()
    preds = tuple(args.predictors.split(","))
    t0 = time.perf_counter()
    ho = evaluate(held_out(), preds, args.tau)
    i_fixed = fixed_wn(ho)
    md = "### held-out manoeuvres (generated here; used to choose the predictor and the fixed wn)\n\n" + \
        table(ho, preds, i_fixed)
    if not args.held_out_only:
        bu = evaluate(bundled(), preds, args.tau, bounds=not args.no_bounds)
        md += "\n\n### bundled problems (`problems/`, mpc_preview = \"none\")\n\n" + table(bu, preds, i_fixed)
    md = ("Causal MPC (`mpc_preview = \"none\"`, 20 Hz, 2 s horizon) vs the classical tilt channel "
          "(`--method classic`), same caps (tilt, stroke, rate, accel); ratio = RMS cue error (both channels, sqrt(lat^2 + long^2), on the two-channel problems of "
          "`problems/two_axis`, where the classic runs a roll and a pitch channel) / the classic's "
          "at its best wn for that problem (swept with hindsight, 41 values 0.3-30 rad/s; the MPC gets no "
          "per-problem tuning); target <= 0.8. *classic at wn =*: one wn for all, the best on the held-out set. "
          f"*canal term*: trend with `w_rate_excess = {CANAL_WEIGHT:g}` (rate above 3 deg/s costed; the hard cap "
          "unchanged). *best of these*: the MPC column best on that problem, a per-problem choice with "
          "hindsight like the classic's wn. *free form*: the best trajectory knowing the whole signal (no controller, causal or "
          "not, does better under these caps). *at rest until onset*: the free form made to wait for the "
          "signal's first departure from 0 (see `onset_bound`).\n\n" + md
          + f"\n\nWall time {time.perf_counter() - t0:.0f} s.")
    print(md)
    if args.rows_json:
        Path(args.rows_json).write_text(json.dumps({"held_out": ho, "bundled": [] if args.held_out_only else bu},
                                                   default=float))
    if not args.no_write:
        write_section("causal MPC vs classic", md)


if __name__ == "__main__":
    main()
