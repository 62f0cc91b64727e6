"""Causal MPC (no preview) against the best-tuned classical tilt channel, under the same limits.

For every bundled problem (``problems/``; logs where ``../shared/data`` is present) and for a
held-out set of manoeuvres generated here with other parameters (used to choose the predictor
and its time constant, never the bundled problems), both run with ``mpc_preview = "none"``:

* ``classic`` -- ``solve(problem, "classic")``: 2nd-order low-pass (zeta = 1) -> asin -> rate
  limiter -> acceleration limiter, its natural frequency swept for the lowest RMS on that problem;
* ``mpc`` with each predictor of :mod:`tiltmpc.methods.predict` (``hold``, ``decay``, ``trend``, ``ar``).

Ratio = MPC RMS / classic RMS (target <= 0.8).  Both keep every cap (tilt, stroke, rate, accel).

Run: .venv/bin/python benchmarks/bench_causal.py [--held-out-only] [--quick]
(about 10 min on 2 shared cores; writes the RESULTS.md section "causal MPC vs classic").
"""
from __future__ import annotations

import argparse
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
from tiltmpc.signals.maneuvers import double_lane_change, roundabout_pass, sine_with_dwell, slalom, speed_event, steady_circle, path_signal
from tiltmpc.problem import Limits, Problem, Settings, load_problem  # noqa: E402
from tiltmpc.signals.signal import add_noise, drift, roundabout  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PREDICTORS = ("hold", "decay", "trend", "ar")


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


def evaluate(problems, predictors=PREDICTORS, tau=None) -> list[dict]:
    rows = []
    for p in problems:
        t0 = time.perf_counter()
        c = solve(p, "classic")
        row = {"problem": p.name, "classic": c.metrics.rms_error_g, "wn": c.details.omega_n_rad_s,
               "ok": {"classic": not c.metrics.violations.any(1e-9)}}
        for k in predictors:
            m = solve(with_predictor(p, k, tau), "mpc")
            row[k] = m.metrics.rms_error_g
            row["ok"][k] = not m.metrics.violations.any(1e-9)
        row["time_s"] = time.perf_counter() - t0
        print(" ".join(f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
        rows.append(row)
    return rows


def table(rows, predictors) -> str:
    head = "| problem | classic RMS [g] | best wn [rad/s] | " + " | ".join(
        f"MPC {k} RMS [g] (ratio)" for k in predictors) + " |"
    lines = [head, "|" + "---|" * (3 + len(predictors))]
    for r in rows:
        cells = [f"{r[k]:.4f} ({r[k] / r['classic']:.2f})" + ("" if r["ok"][k] else " **violates**")
                 for k in predictors]
        lines.append(f"| {r['problem']} | {r['classic']:.4f} | {r['wn']:.2f} | " + " | ".join(cells) + " |")
    worst = {k: max(r[k] / r["classic"] for r in rows) for k in predictors}
    met = {k: sum(r[k] <= 0.8 * r["classic"] for r in rows) for k in predictors}
    lines.append("| **worst ratio / met (<= 0.8)** | | | " + " | ".join(
        f"{worst[k]:.2f} / {met[k]}/{len(rows)}" for k in predictors) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--held-out-only", action="store_true")
    ap.add_argument("--predictors", default=",".join(PREDICTORS))
    ap.add_argument("--tau", type=float, default=None, help="override mpc_predictor_tau_s")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    preds = tuple(args.predictors.split(","))
    t0 = time.perf_counter()
    ho = evaluate(held_out(), preds, args.tau)
    md = "### held-out manoeuvres (generated here; used to choose the predictor)\n\n" + table(ho, preds)
    if not args.held_out_only:
        bu = evaluate(bundled(), preds, args.tau)
        md += "\n\n### bundled problems (`problems/`, mpc_preview = \"none\")\n\n" + table(bu, preds)
    md = ("Causal MPC (`mpc_preview = \"none\"`, 20 Hz, 2 s horizon) vs the classical tilt channel "
          "(`--method classic`, wn swept per problem for its best), same caps (tilt, stroke, rate, accel); "
          "ratio = MPC / classic RMS cue error, target <= 0.8.\n\n" + md
          + f"\n\nWall time {time.perf_counter() - t0:.0f} s.")
    print(md)
    if not args.no_write:
        write_section("causal MPC vs classic", md)


if __name__ == "__main__":
    main()
