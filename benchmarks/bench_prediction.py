"""Does the execution stage predict what the platform does?  `tiltmpc run PROBLEM --virtual
--noise-free` (the virtual platform on a pty in its own process, ideal accelerometer, real time)
against the prediction the run carries (`executed_rms_error_g[_lowpass]` of the execution stage),
for exp1-3, physical cue model (target: within 10 %, issue 13).

Each run is also replayed on the simulated clock with the setpoints received when that run sent
them (drivers/sim_measure.py): "at the run's send times" is what the model gives for the run's
actual timing, so measured / that separates the model from the host's lateness.

Run: .venv/bin/python benchmarks/bench_prediction.py [--runs N] [--method nlp] [--realtime]
(about 1 min per run; writes the RESULTS.md section "execution prediction (noise-free virtual
platform[, SCHED_FIFO])"; ``--realtime`` asks SCHED_FIFO for the runs, drivers/realtime.py)
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc.metrics.cue_error import error_metrics  # noqa: E402
from tiltmpc.problem_file import load_problem  # noqa: E402
from tiltmpc_drivers.realtime import realtime_priority  # noqa: E402
from tiltmpc_drivers.run import execute  # noqa: E402
from tiltmpc_drivers.run_scoring import sensor_on_grid  # noqa: E402
from tiltmpc_drivers.sim_measure import measure_stream  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CASES = ["exp1_benchmark", "exp2_roundabout", "exp3_drift"]


def at_send_times(problem, run) -> tuple[float, float]:
    """(RMS, RMS LP) [g] of the noise-free controller on the simulated clock, each trajectory
    setpoint received when ``run`` (a drivers.run result) sent it."""
    recs = [json.loads(line) for line in open(run.drive.log_path)]
    t0 = next(r["traj_start"] for r in recs if r["kind"] == "summary")
    sent = [r["t"] - t0 for r in recs if r["kind"] == "setpoint" and r.get("phase") == "trajectory"]
    sp = run.setpoints
    m = measure_stream(problem.platform, sp, sent[:len(sp)])
    e = error_metrics(problem.signal.a, sensor_on_grid(m.t_stamp, m.accel[:, 1], problem.signal.t), problem.signal.dt)
    return e[0], e[2]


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
                run = execute(pr, Path(tmp) / f"{name}{k}", virtual=True, noise_free=True, method=args.method)
                s = run.summary
                pred, pred_lp = s.get("executed_rms_error_g"), s.get("executed_rms_error_g_lowpass")
                meas, meas_lp = s.get("rms_error_g_raw"), s.get("rms_error_g_lowpass")
                sent, sent_lp = at_send_times(pr, run) if s["exit_code"] == 0 else (None, None)
                ratio = lambda a, b: f"{a / b:.2f}" if a and b else "-"
                g = lambda v, spec=".3e": "-" if v is None else format(v, spec)
                rows.append(f"| {name} | {k + 1} | {s['reason'].split(';')[0]} | {g(pred)} | {g(meas)} | "
                            f"{ratio(meas, pred)} | {ratio(meas, sent)} | {g(pred_lp)} | {g(meas_lp)} | "
                            f"{ratio(meas_lp, pred_lp)} | {ratio(meas_lp, sent_lp)} | "
                            f"{g(s['lateness_p99_ms'], '.2f')} | {os.getloadavg()[0]:.2f} |")
                print(rows[-1], flush=True)
    sched = f"SCHED_FIFO ({rt.summary()})" if args.realtime else "default scheduling"
    md = (f"`tiltmpc run PROBLEM --virtual --noise-free --method {args.method}` (physical cue model, {sched}): "
          "predicted = the execution stage's `executed_rms_error_g[_lowpass]` in run_summary.json, measured = "
          "the ideal head accelerometer of the virtual platform (`rms_error_g_raw`, `_lowpass`). Lateness = "
          "setpoint send time - deadline. meas/sent = measured over the same controller on the simulated "
          "clock with each setpoint received when this run sent it (drivers/sim_measure.py): the model at the "
          "run's own timing. Load = 1-min load average after the run.\n\n"
          "| problem | run | result | predicted RMS [g] | measured RMS [g] | meas/pred | meas/sent | "
          "predicted LP [g] | measured LP [g] | meas/pred | meas/sent | setpoint lateness p99 [ms] | load |\n"
          "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n" + "\n".join(rows)
          + f"\n\nLoad average (1 / 5 min) at start {load0[0]:.2f} / {load0[1]:.2f}, at end "
          f"{os.getloadavg()[0]:.2f} / {os.getloadavg()[1]:.2f} on {os.cpu_count()} cores.")
    print(md)
    write_section("execution prediction (noise-free virtual platform" + (", SCHED_FIFO)" if args.realtime else ")"), md)


if __name__ == "__main__":
    main()
