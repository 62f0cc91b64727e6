"""Does the execution stage predict what the platform does?  `tiltmpc run PROBLEM --virtual
--noise-free` (the virtual platform on a pty in its own process, ideal accelerometer, real time)
against the prediction the run carries (`executed_rms_error_g[_lowpass]` of the execution stage),
for exp1-3, physical cue model (target: within 10 %, issue 13).

Run: .venv/bin/python benchmarks/bench_prediction.py [--runs N] [--method nlp] [--realtime]
(about 1 min per run; writes the RESULTS.md section "execution prediction (noise-free virtual
platform)"; ``--realtime`` asks SCHED_FIFO for the runs, drivers/realtime.py)
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc.problem import load_problem  # noqa: E402
from tiltmpc_drivers.realtime import realtime_priority  # noqa: E402
from tiltmpc_drivers.run import execute  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CASES = ["exp1_benchmark", "exp2_roundabout", "exp3_drift"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--method", default="nlp")
    ap.add_argument("--realtime", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp, realtime_priority(args.realtime) as rt:
        for name in CASES:
            pr = load_problem(ROOT / "problems" / "thesis" / f"{name}.toml")
            for k in range(args.runs):
                s = execute(pr, Path(tmp) / f"{name}{k}", virtual=True, noise_free=True, method=args.method).summary
                pred, pred_lp = s.get("executed_rms_error_g"), s.get("executed_rms_error_g_lowpass")
                meas, meas_lp = s.get("rms_error_g_raw"), s.get("rms_error_g_lowpass")
                ratio = lambda a, b: f"{a / b:.2f}" if a and b else "-"
                g = lambda v, spec=".3e": "-" if v is None else format(v, spec)
                rows.append(f"| {name} | {k + 1} | {s['reason'].split(';')[0]} | {g(pred)} | {g(meas)} | "
                            f"{ratio(meas, pred)} | {g(pred_lp)} | {g(meas_lp)} | {ratio(meas_lp, pred_lp)} | "
                            f"{g(s['lateness_p99_ms'], '.2f')} | {os.getloadavg()[0]:.2f} |")
                print(rows[-1], flush=True)
    sched = f"SCHED_FIFO ({rt.summary()})" if args.realtime else "default scheduling"
    md = (f"`tiltmpc run PROBLEM --virtual --noise-free --method {args.method}` (physical cue model, {sched}): "
          "predicted = the execution stage's `executed_rms_error_g[_lowpass]` in run_summary.json, measured = "
          "the ideal head accelerometer of the virtual platform (`rms_error_g_raw`, `_lowpass`). Lateness = "
          "setpoint send time - deadline. Load = 1-min load average after the run.\n\n"
          "| problem | run | result | predicted RMS [g] | measured RMS [g] | meas/pred | predicted LP [g] | "
          "measured LP [g] | meas/pred | setpoint lateness p99 [ms] | load |\n"
          "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n" + "\n".join(rows)
          + f"\n\nLoad average (1 / 5 min) at start {load0[0]:.2f} / {load0[1]:.2f}, at end "
          f"{os.getloadavg()[0]:.2f} / {os.getloadavg()[1]:.2f} on {os.cpu_count()} cores.")
    print(md)
    write_section("execution prediction (noise-free virtual platform)", md)


if __name__ == "__main__":
    main()
