"""Live runs on the virtual platform (real pty, real time): the 20 Hz loop's lateness, the
driver's CPU use, and the thesis' measured-error tables for experiments 1-3.

Run: /tmp/venv/bin/python benchmarks/bench_driver.py   (about 1.5 min; writes RESULTS.md section)
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc_drivers.run import execute  # noqa: E402
from tiltmpc.problem_file import load_problem  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RUNS = [("exp1_benchmark", "physical"), ("exp1_benchmark", "eq4"), ("exp2_roundabout", "physical"),
        ("exp3_drift", "physical")]


def fmt(v):
    return "-" if v is None else f"{v:.2E}"


def main() -> None:
    rows, lat_all = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name, model in RUNS:
            pr = load_problem(ROOT / "problems" / "thesis" / f"{name}.toml")
            r = execute(pr, Path(tmp) / f"{name}_{model}", virtual=True, cue_model=model)
            s, d = r.summary, r.drive
            lat = d.lateness_s * 1e3
            lat_all.append(lat)
            ref = s.get("thesis_measured", {})
            rows.append(f"| {name} | {model} | {s['method']} | {s['reason']} | {fmt(s['rms_error_g_raw'])} | "
                        f"{fmt(s['rms_error_g_lowpass'])} | {fmt(ref.get('rms_error_g_lowpass'))} | "
                        f"{fmt(s['max_abs_error_g_raw'])} | {fmt(s['max_abs_error_g_lowpass'])} | "
                        f"{fmt(ref.get('max_abs_error_g_lowpass'))} | {np.percentile(lat, 50):.3f} | "
                        f"{np.percentile(lat, 99):.3f} | {lat.max():.2f} | "
                        f"{100 * d.cpu_time_s / d.wall_time_s:.1f} % | {s['counters']['telemetry_lost']} |")
            print(rows[-1], flush=True)
    lat = np.concatenate(lat_all)
    md = ["Each run: fit (method of the problem), `python -m tiltmpc_drivers.virtual` on a pty in its own process, "
          "the driver streaming at 20 Hz on absolute deadlines (HOME, soft start, trajectory, return home). "
          "Errors in g, measured head specific force vs reference; LP = 1 Hz 2nd-order Butterworth on the "
          "measured signal (thesis method). Lateness = send time - deadline. CPU = driver process CPU time "
          "(both threads) / wall time of the run (the virtual platform runs in another process). "
          "`physical` fits r = -h (what a head accelerometer measures); `eq4` fits the thesis' Eq. 4 as written.",
          "",
          "| problem | cue model | method | end | RMS raw | RMS LP | thesis RMS LP | max raw | max LP | "
          "thesis max LP | late p50 [ms] | late p99 [ms] | late max [ms] | driver CPU | telemetry lost |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|", *rows, "",
          f"All {lat.size} setpoints: lateness p50 {np.percentile(lat, 50):.3f} ms, p99 "
          f"{np.percentile(lat, 99):.3f} ms, max {lat.max():.2f} ms (target p99 < 2 ms)."]
    write_section("driver", "\n".join(md))
    print(md[-1])


if __name__ == "__main__":
    main()
