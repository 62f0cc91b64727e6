"""Live MPC on the virtual platform (real pty, real time): each setpoint computed online in the
20 Hz driver loop.  Measured error (thesis table form), the MPC's model-predicted error, step
times, misses and send lateness, for experiment 2 with full / 0.5 s / no preview and
experiments 1 and 3 with the problems' own preview.

Run: /tmp/venv/bin/python benchmarks/bench_live_mpc.py   (about 1.5 min; writes RESULTS.md section)
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc_drivers.run import execute  # noqa: E402
from tiltmpc.problem_file import load_problem  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RUNS = [("exp2_roundabout", "full"), ("exp2_roundabout", "0.5"), ("exp2_roundabout", "none"),
        ("exp1_benchmark", None), ("exp3_drift", None)]


def fmt(v, spec=".2E"):
    return "-" if v is None else format(v, spec)


def main() -> None:
    rows = []
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        for name, preview in RUNS:
            pr = load_problem(ROOT / "problems" / "thesis" / f"{name}.toml")
            r = execute(pr, Path(tmp) / f"{name}_{preview}", virtual=True, method="mpc", preview=preview)
            s = r.summary
            lat = r.drive.lateness_s * 1e3
            ref = s.get("thesis_measured", {})
            rows.append(f"| {name} | {s['mpc_preview_s']} | {s['reason']} | {fmt(s['fit_rms_error_g'])} | "
                        f"{fmt(s['rms_error_g_raw'])} | {fmt(s['rms_error_g_lowpass'])} | "
                        f"{fmt(s['max_abs_error_g_lowpass'])} | {fmt(ref.get('rms_error_g_lowpass'))} | "
                        f"{s['mpc_steps']} | {fmt(s['mpc_step_ms_median'], '.2f')} | "
                        f"{fmt(s['mpc_step_ms_p99'], '.2f')} | {fmt(s['mpc_step_ms_max'], '.2f')} | "
                        f"{s['mpc_missed_steps']} | {np.percentile(lat, 99):.2f} |")
            print(rows[-1], flush=True)
    md = ("`tiltmpc run PROBLEM --method mpc --virtual` (physical cue model, 20 Hz, 2 s horizon, OSQP time "
          "limit 15 ms, miss budget 25 ms after the deadline). *model* = RMS error of the commanded tilt "
          "through the cue model; *measured* = head accelerometer of the virtual platform vs the reference "
          "(raw / 1 Hz low-passed), as the thesis' Tables II.2/II.4/II.6. Step = the whole MPC step (OSQP "
          "update + solve); lateness = send time after the deadline, step included.\n\n"
          "| problem | preview [s] | result | model RMS [g] | measured RMS raw [g] | measured RMS LP [g] | "
          "max abs LP [g] | thesis RMS LP [g] | steps | step p50 [ms] | step p99 [ms] | step max [ms] | "
          "missed | lateness p99 [ms] |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
          + "\n".join(rows)
          + f"\n\nLoad average (1 min) at start / end: {load0:.2f} / {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores (other jobs share the machine; step-time tails and misses grow with load).")
    write_section("live MPC (driver loop)", md)


if __name__ == "__main__":
    main()
