"""Two axes and translation: the pose free form's time and optimum against a plain transcription,
and tilt alone vs tilt+translation on the problem pairs of ``problems/two_axis``.

1. Time: the two-axis + translation problem of 22 s at 100 Hz (``iso7975_braking_in_turn_translation``
   with its grid at 100 Hz and its tail stretched to 22 s: roll, pitch, surge, sway) solved by
   ``fit_freeform`` (median of 2) and by the plain Opti transcription of
   ``benchmarks/plain_pose_freeform.py`` (default Ipopt options), side by side in one run; the
   ratio of their times and of their optima (total RMS).  Target: the free form <= 10 s.
2. Gains: each pair ``<base>`` / ``<base>_translation`` solved by the free form with the
   execution stage (``tiltmpc.solve``): total RMS sqrt(lat^2 + long^2) fitted and executed, the
   executed gain (target > 1: the gain survives on the platform), the executed - fitted gap, the
   status of both (limits, leg force).  Targets (issue 12, on own cases of these kinds): double
   lane change >= 1.4x, roundabout pass >= 5x, braking into a curve >= 2.5x, nothing out of limits.

Run: .venv/bin/python benchmarks/bench_two_axis.py [--no-plain]  (about 3 min on 2 shared cores;
writes the RESULTS.md section "two axes and translation").
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

import tiltmpc  # noqa: E402
from tiltmpc.errors import DataMissingError, SignalError  # noqa: E402
from tiltmpc.methods.dispatch import fit  # noqa: E402
from tiltmpc.methods.pose_fit import active_coordinates  # noqa: E402
from tiltmpc.problem_file import problem_from_dict  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LIB = ROOT / "problems" / "two_axis"
PAIRS = ("double_lane_change", "roundabout_pass", "braking_into_curve", "iso7975_braking_in_turn",
         "racechrono_tianma_both", "can_austin_both", "braking_stop")
TARGETS = {"double_lane_change": 1.4, "roundabout_pass": 5.0, "braking_into_curve": 2.5}


def timing_problem():
    f = LIB / "iso7975_braking_in_turn_translation.toml"
    d = tomllib.loads(f.read_text())
    d["signal"].update(rate_hz=100.0, tail_s=5.2)
    return problem_from_dict(d, f.parent, str(f))


def time_section(plain: bool) -> list[str]:
    pr = timing_problem()
    coords = active_coordinates(pr)
    runs = []
    for _ in range(2):
        t0, c0 = time.perf_counter(), time.process_time()
        r = fit(pr, "freeform")
        runs.append((time.perf_counter() - t0, time.process_time() - c0, r))
    wall = statistics.median(w for w, _, _ in runs)
    cpu = statistics.median(c for _, c, _ in runs)
    r = runs[0][2]
    rows = [f"| pose free form (tiltmpc) | {wall:.2f} s | <= 10 s | CPU {cpu:.2f} s; {r.status}, {r.iterations} "
            f"iterations; total RMS {r.metrics.rms_error_g_total:.4e} g |"]
    if plain:
        from plain_pose_freeform import solve_plain_pose
        t0, c0 = time.perf_counter(), time.process_time()
        p = solve_plain_pose(pr, coords)
        pw, pc = time.perf_counter() - t0, time.process_time() - c0
        rows.append(f"| plain Opti transcription (default Ipopt) | {pw:.2f} s | - | CPU {pc:.2f} s; {p['status']}; "
                    f"total RMS {p['rms_total_g']:.4e} g |")
        rows.append(f"| ratio plain / tiltmpc | {pw / wall:.2f}x time | - | optimum ratio tiltmpc / plain "
                    f"{r.metrics.rms_error_g_total / p['rms_total_g']:.4f} |")
    return [f"Problem: {pr.name} at 100 Hz, {pr.signal.duration:.1f} s, {pr.signal.t.size} samples, "
            f"coordinates {', '.join(coords)}.", "",
            "| solve | wall | target | note |", "|---|---|---|---|", *rows]


def gains_section() -> list[str]:
    rows = []
    for base in PAIRS:
        out = {}
        try:
            for suffix in ("", "_translation"):
                s = tiltmpc.solve(tiltmpc.load_problem(LIB / f"{base}{suffix}.toml"), "freeform")
                ex = s.execution
                # on a pitch problem the one channel is the longitudinal one (metrics_long is it again)
                lat = ex.metrics.rms_error_g if ex is not None and s.problem.axis == "roll" else 0.0
                exe = float((lat ** 2 + ex.metrics_long[0] ** 2) ** 0.5) if ex is not None else float("nan")
                out[suffix] = (s.metrics.rms_error_g_total, exe, s.status, s.metrics.violations.any())
        except (DataMissingError, SignalError) as exc:
            rows.append(f"| {base} | skipped: {str(exc)[:80]} |||||||||")
            continue
        (a, ea, sa, va), (b, eb, sb, vb) = out[""], out["_translation"]
        target = TARGETS.get(base)
        met = "-" if target is None else (f">= {target:g}x: {'met' if a / b >= target else 'NOT met'}")
        exe = f"{ea / eb:.3g}x: {'met' if eb < ea else 'NOT met'}"
        rows.append(f"| {base} | {1e3 * a:.3g} | {1e3 * b:.3g} | {a / b:.3g}x | {met} | {1e3 * ea:.3g} | {1e3 * eb:.3g} | "
                    f"{exe} | {1e3 * (ea - a):+.3g} / {1e3 * (eb - b):+.3g} | "
                    f"{sa} / {sb}{' (fit limits exceeded)' if va or vb else ''} |")
    return ["Free form, total RMS sqrt(lat^2 + long^2) in mg; tilt alone (`<base>`) vs tilt with translation "
            "(`<base>_translation`), same cue model (rigid-body), caps and signal. Executed = the execution "
            "stage (20 Hz jerk-limited setpoints, leg caps, actuator plant); its status includes the leg-force check. "
            "Executed gain = executed tilt / executed tilt+translation (target > 1: the gain survives on the "
            "platform); gap = executed - fitted total RMS. The pose free form keeps the legs within the "
            "platform's leg acceleration and jerk caps (`leg_accel_jerk_caps`, default on).", "",
            "| problem | tilt [mg] | tilt+translation [mg] | gain | target | executed tilt [mg] | "
            "executed tilt+translation [mg] | executed gain (> 1) | gap tilt / tilt+translation [mg] | "
            "status tilt / tilt+translation |",
            "|---|---|---|---|---|---|---|---|---|---|", *rows]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-plain", action="store_true", help="skip the plain transcription (about a minute)")
    a = ap.parse_args()
    load0 = os.getloadavg()[0]
    md = time_section(not a.no_plain) + [""] + gains_section()
    md += ["", f"Load average (1 min) at start / end: {load0:.2f} / {os.getloadavg()[0]:.2f} on "
               f"{os.cpu_count()} cores (other jobs share the machine: the wall times are disturbed, the CPU times less)."]
    print("\n".join(md))
    write_section("two axes and translation", "\n".join(md))


if __name__ == "__main__":
    main()
