"""Live input over loopback UDP: `tiltmpc replay` (OutSim, real time, 100 Hz) into a live run on the
virtual platform, against the same run fed from the file without preview.  Measured errors (head
accelerometer vs the reference: the file's signal / the signal received), their ratio (target
<= 1.2), and the end-to-end latency packet received -> setpoint frame written (target p99 < 5 ms).

Run: .venv/bin/python benchmarks/bench_live_input.py   (about 2 min; writes the RESULTS.md section
"live input (OutSim replay)"; the real log rows need ../shared/data or $TILTMPC_DATA)
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc_drivers.driver import DriverConfig  # noqa: E402
from tiltmpc_drivers.live_input import LiveInputConfig  # noqa: E402
from tiltmpc_drivers.live_mpc import LiveMpcConfig  # noqa: E402
from tiltmpc_drivers.run import execute  # noqa: E402
from tiltmpc.errors import DataMissingError  # noqa: E402
from tiltmpc.problem import load_problem  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CASES = ["thesis/exp2_roundabout", "logs/racechrono_tianma_corners"]
# the runs measure the input path, not the host's timing: on a loaded machine the default budget
# (a step later than half a period is a miss, 3 in a row abort) and the 0.25 s host watchdog stop
# runs for reasons unrelated to the input, so both runs (file and live) get the same slack
TOLERANT = LiveMpcConfig(budget_fraction=2.0, solver_fraction=0.5, max_misses=40)
SLACK = DriverConfig(valid_periods=10.0, telemetry_timeout=1.0)


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def live_run(pr, path, out: Path):
    port = free_port()
    log = out / "run_log.jsonl"

    procs = []

    def sender():        # `tiltmpc replay` in its own process, as a simulator would be
        end = time.monotonic() + 60
        while time.monotonic() < end and not (log.exists() and "trajectory starts" in log.read_text()):
            time.sleep(0.02)
        procs.append(subprocess.Popen([sys.executable, "-m", "tiltmpc.cli", "replay", str(path), "--to",
                                       f"outsim://127.0.0.1:{port}", "--rate-hz", "100", "--realtime"],
                                      stdout=subprocess.DEVNULL))

    th = threading.Thread(target=sender, daemon=True)
    th.start()
    r = execute(pr, out, virtual=True, input_url=f"outsim://127.0.0.1:{port}",
                input_config=LiveInputConfig(duration_s=pr.signal.duration), live_config=TOLERANT, cfg=SLACK)
    th.join(5)
    for pr_ in procs:
        pr_.wait(10)
    return r


def f(v, spec=".2E"):
    return "-" if v is None else format(v, spec)


def main() -> None:
    rows = []
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        for name in CASES:
            path = ROOT / "problems" / f"{name}.toml"
            try:
                pr = load_problem(path)
            except DataMissingError:
                rows.append(f"| {name} | log not on this machine | | | | | | | | | | |")
                continue
            fr = execute(pr, Path(tmp) / name / "file", virtual=True, method="mpc", preview="none",
                         live_config=TOLERANT, cfg=SLACK).summary
            lr = live_run(pr, path, Path(tmp) / name / "live").summary
            ratio = (lr["rms_error_g_raw"] / fr["rms_error_g_raw"]) if fr.get("rms_error_g_raw") and \
                lr.get("rms_error_g_raw") else None
            ratio_lp = (lr["rms_error_g_lowpass"] / fr["rms_error_g_lowpass"]) if fr.get("rms_error_g_lowpass") \
                and lr.get("rms_error_g_lowpass") else None
            rows.append(f"| {name} | {fr['reason']} / {lr['reason']} | {f(fr['rms_error_g_raw'])} | "
                        f"{f(lr['rms_error_g_raw'])} | {f(fr['rms_error_g_lowpass'])} | {f(lr['rms_error_g_lowpass'])} | "
                        f"{f(ratio, '.2f')} / {f(ratio_lp, '.2f')} | {lr['input_accepted']} / {lr['input_datagrams']} | "
                        f"{f(lr['input_latency_ms_p50'], '.2f')} / {f(lr['input_latency_ms_p99'], '.2f')} / "
                        f"{f(lr['input_latency_ms_max'], '.2f')} | {f(lr['input_processing_ms_p50'], '.2f')} / "
                        f"{f(lr['input_processing_ms_p99'], '.2f')} / {f(lr['input_processing_ms_max'], '.2f')} | "
                        f"{f(lr['input_age_ms_p50'], '.2f')} / {f(lr['input_age_ms_p99'], '.2f')} | "
                        f"{fr.get('mpc_missed_steps')} / {lr.get('mpc_missed_steps')} |")
            print(rows[-1], flush=True)
    md = ("`tiltmpc run PROBLEM --virtual --method mpc --preview none` (*file*) against `tiltmpc run PROBLEM "
          "--virtual --input outsim://127.0.0.1:PORT` fed by `tiltmpc replay PROBLEM --to outsim://... "
          "--realtime` at 100 Hz in its own process (*live*), started when the live trajectory starts; physical cue model, 20 Hz. "
          "Measured = head accelerometer of the virtual platform against the file's signal / the signal "
          "received, each over the span its signal is known. Latency = arrival of the newest packet a setpoint "
          "used (receiver thread) -> that setpoint's frame handed to the transport = its age when the 20 Hz "
          "tick starts (*age*: the ticks keep their own deadline grid, so up to one 10 ms input period) + "
          "*processing* (tick start -> frame written: predictor, MPC step, setpoint check, encoding). Both runs "
          "with the same timing slack (budget 2 periods, 40 misses, 1 s host watchdog): the machine is shared, "
          "and the default budget stops runs for the host's lateness, not the input's.\n\n"
          "| problem | result file / live | RMS raw file [g] | RMS raw live [g] | RMS LP file [g] | RMS LP live [g] | "
          "live/file raw / LP | packets accepted / received | latency p50 / p99 / max [ms] | "
          "processing p50 / p99 / max [ms] | age p50 / p99 [ms] | MPC misses file / live |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows)
          + f"\n\nLoad average (1 min) at start / end: {load0:.2f} / {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores (other jobs share the machine).")
    print(md)
    write_section("live input (OutSim replay)", md)


if __name__ == "__main__":
    main()
