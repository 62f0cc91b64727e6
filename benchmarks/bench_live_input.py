"""Live input over loopback UDP: `tiltmpc replay` (OutSim, real time, 100 Hz) into a live run on the
virtual platform, against the same run fed from the file without preview.  Measured errors (head
accelerometer vs the reference: the file's signal / the signal received), their ratio (target
<= 1.2), and the end-to-end latency packet received -> setpoint frame written (target p99 < 5 ms).

Run: .venv/bin/python benchmarks/bench_live_input.py [--repeat N] [--noise-free] [--realtime] [--cases thesis/exp2_roundabout,...]
(about 2 min per pair set; writes the RESULTS.md section "live input (OutSim replay)"; the real log
rows need ../shared/data or $TILTMPC_DATA)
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
from tiltmpc_drivers.realtime import realtime_priority  # noqa: E402
from tiltmpc_drivers.run import execute  # noqa: E402
from tiltmpc.errors import DataMissingError  # noqa: E402
from tiltmpc.problem_file import load_problem  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CASES = ["thesis/exp2_roundabout", "logs/racechrono_tianma_corners"]
# the runs measure the input path, not the host's timing: on a loaded machine the default budget
# (a step later than half a period is a miss, 3 in a row abort) and the 0.25 s host watchdog stop
# runs for reasons unrelated to the input, so both runs (file and live) get the same slack; the
# OSQP time limit is the default one (it is part of the latency measured)
TOLERANT = LiveMpcConfig(budget_fraction=2.0, max_misses=40)
SLACK = DriverConfig(valid_periods=10.0, telemetry_timeout=1.0)


def _default_scheduling() -> None:
    """The sender is the simulator: its own process at normal priority, even when the run (and so
    the thread that starts it) is under SCHED_FIFO (``--realtime``)."""
    if hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def live_run(pr, path, out: Path, noise_free: bool = False):
    port = free_port()
    log = out / "run_log.jsonl"

    procs = []

    def sender():        # `tiltmpc replay` in its own process, as a simulator would be
        end = time.monotonic() + 60
        while time.monotonic() < end and not (log.exists() and "trajectory starts" in log.read_text()):
            time.sleep(0.02)
        procs.append(subprocess.Popen([sys.executable, "-m", "tiltmpc.cli", "replay", str(path), "--to",
                                       f"outsim://127.0.0.1:{port}", "--rate-hz", "100", "--realtime"],
                                      stdout=subprocess.DEVNULL, preexec_fn=_default_scheduling))

    th = threading.Thread(target=sender, daemon=True)
    th.start()
    r = execute(pr, out, virtual=True, input_url=f"outsim://127.0.0.1:{port}",
                input_config=LiveInputConfig(duration_s=pr.signal.duration), live_config=TOLERANT, cfg=SLACK,
                noise_free=noise_free)
    th.join(5)
    for pr_ in procs:                 # a run that ended early (a timing stop) leaves the sender going
        try:
            pr_.wait(10)
        except subprocess.TimeoutExpired:
            pr_.kill()
            pr_.wait()
    return r


def f(v, spec=".2E"):
    return "-" if v is None else format(v, spec)


def ratio(lr: dict, fr: dict, key: str):
    return lr[key] / fr[key] if fr.get(key) and lr.get(key) else None


def row(name: str, k: int, fr: dict, lr: dict) -> str:
    ms = lambda key: f"{f(lr.get(key + '_p50'), '.2f')} / {f(lr.get(key + '_p99'), '.2f')} / {f(lr.get(key + '_max'), '.2f')}"
    starts = " / ".join(str(lr.get(f"input_ticks_{x}", "-")) for x in ("lock", "packet", "waited_out", "grid"))
    return (f"| {name} #{k + 1} | {fr['reason'].split(';')[0]} / {lr['reason'].split(';')[0]} | {f(fr['rms_error_g_raw'])} | "
            f"{f(lr['rms_error_g_raw'])} | {f(fr['rms_error_g_lowpass'])} | {f(lr['rms_error_g_lowpass'])} | "
            f"{f(ratio(lr, fr, 'rms_error_g_raw'), '.2f')} / {f(ratio(lr, fr, 'rms_error_g_lowpass'), '.2f')} | "
            f"{lr['input_accepted']} / {lr['input_datagrams']} | {ms('input_latency_ms')} | {ms('input_processing_ms')} | "
            f"{ms('input_processing_cpu_ms')} | "
            f"{f(lr.get('input_age_ms_p50'), '.2f')} / {f(lr.get('input_age_ms_p99'), '.2f')} | {starts} | "
            f"{f(fr.get('lateness_p99_ms'), '.1f')} / {f(lr.get('lateness_p99_ms'), '.1f')} | "
            f"{fr.get('mpc_missed_steps')} / {lr.get('mpc_missed_steps')} | {os.getloadavg()[0]:.2f} |")


def sensor_spread(pr, seeds: int = 12):
    """The measured-error spread the virtual accelerometer alone makes: the file-fed loop's setpoints
    (offline, every step on time) through the execution stage's plant, then the sensor model of
    drivers.virtual (white noise 4 mg, 18 mg/digit) with ``seeds`` noise realisations; (min, max)
    of the RMS error [g], raw and low-passed, and the ideal sensor's."""
    import numpy as np
    from dataclasses import replace
    from tiltmpc.metrics.cue_error import error_metrics
    from tiltmpc.methods.mpc_qp import config_from_problem
    from tiltmpc.model.actuators import ActuatorModel
    from tiltmpc.model.cue import G
    from tiltmpc.platform.execution import _executed
    from tiltmpc_drivers.live_mpc import build_live
    from tiltmpc_drivers.run import fit_problem
    from tiltmpc_drivers.virtual import AccelerometerModel

    fp = fit_problem(pr, "physical")
    fp = replace(fp, settings=replace(fp.settings, mpc_preview="none"))
    live = build_live(fp, mpc_config=config_from_problem(fp, rate_hz=float(fp.settings.controller_rate_hz)))
    live.timer = lambda: 0.0
    for i in range(live.n):
        live.tick(i)
    s = fp.signal
    mot, *_ = _executed(live.trajectory(s.t, fp.r), fp.platform, live.setpoints(),
                        np.full(6, fp.platform.home_length), ActuatorModel(), s.a)
    m = AccelerometerModel()
    lsb = m.lsb_g * G
    out = np.array([error_metrics(s.a, np.round((mot.a_cue + np.random.default_rng(k).normal(0, m.noise_g * G, s.t.size))
                                                / lsb) * lsb, s.dt) for k in range(seeds)])
    ideal = error_metrics(s.a, mot.a_cue, s.dt)
    return out[:, 0].min(), out[:, 0].max(), out[:, 2].min(), out[:, 2].max(), ideal[0], ideal[2]


def main(argv=None) -> None:
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1, help="file / live pairs per problem")
    ap.add_argument("--cases", default=",".join(CASES), help="problems (under problems/), comma separated")
    ap.add_argument("--noise-free", action="store_true", help="ideal virtual accelerometer in both runs")
    ap.add_argument("--realtime", action="store_true", help="both runs under SCHED_FIFO, as `tiltmpc run --realtime` "
                    "(drivers/realtime.py; the virtual platform and the replay sender started inside inherit it)")
    args = ap.parse_args(argv)
    rows, ratios, lat, spread = [], {}, {}, []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases.split(","):
            path = ROOT / "problems" / f"{name}.toml"
            try:
                pr = load_problem(path)
            except DataMissingError:
                rows.append(f"| {name} | log not on this machine |" + " |" * 14)
                continue
            sp = sensor_spread(pr)
            spread.append(f"| {name} | {f(sp[4])} / {f(sp[5])} | {f(sp[0])} - {f(sp[1])} ({sp[1] / sp[0]:.2f}x) | "
                          f"{f(sp[2])} - {f(sp[3])} ({sp[3] / sp[2]:.2f}x) |")
            for k in range(args.repeat):
                with realtime_priority(args.realtime) as rt:
                    fr = execute(pr, Path(tmp) / name / f"file{k}", virtual=True, method="mpc", preview="none",
                                 live_config=TOLERANT, cfg=SLACK, noise_free=args.noise_free).summary
                    lr = live_run(pr, path, Path(tmp) / name / f"live{k}", args.noise_free).summary
                if args.realtime and not rt.granted:
                    raise SystemExit(f"--realtime: {rt.reason}")
                ratios.setdefault(name, []).append((ratio(lr, fr, "rms_error_g_raw"),
                                                    ratio(lr, fr, "rms_error_g_lowpass")))
                lat.setdefault(name, []).append(lr.get("input_latency_ms_p99"))
                rows.append(row(name, k, fr, lr))
                print(rows[-1], flush=True)
    summary = []
    for name, rs in ratios.items():
        raw = [r[0] for r in rs if r[0] is not None]
        lp = [r[1] for r in rs if r[1] is not None]
        p99 = [x for x in lat[name] if x is not None]
        summary.append(f"| {name} | {len(rs)} | {f(min(raw, default=None), '.2f')} / {f(max(raw, default=None), '.2f')} | "
                       f"{f(min(lp, default=None), '.2f')} / {f(max(lp, default=None), '.2f')} | "
                       f"{f(min(p99, default=None), '.2f')} / {f(max(p99, default=None), '.2f')} |")
    md = ("`tiltmpc run PROBLEM --virtual --method mpc --preview none` (*file*) against `tiltmpc run PROBLEM "
          "--virtual --input outsim://127.0.0.1:PORT` fed by `tiltmpc replay PROBLEM --to outsim://... "
          "--realtime` at 100 Hz in its own process (*live*), started when the live trajectory starts; physical "
          "cue model, 20 Hz, " + ("ideal (`--noise-free`)" if args.noise_free else "noisy (seed 0)") + " virtual accelerometer"
          + (", both runs under SCHED_FIFO (`--realtime`)" if args.realtime else ", default scheduling") + ". Measured = head accelerometer of the virtual "
          "platform against the file's signal / the signal received, each over the span its signal is known. "
          "Latency = for each packet a setpoint used as its newest sample, its arrival (kernel receive "
          "timestamp) -> that setpoint's frame handed to the transport = its *age* when the tick starts + "
          "*processing* (tick start -> frame written: predictor, MPC step, setpoint checks, encoding; *of it CPU*: "
          "the controller thread's own CPU time, the rest is waiting for a CPU). Ticks "
          "start on their packets (drivers/pacing.py): *tick starts* counts the lock, the ticks started on "
          "their packet, those that waited `tick_wait_s` (10 ms) in vain, and those on the grid (before the "
          "first packet, stale). Both runs with the same timing slack (budget 2 periods, 40 misses, 1 s host "
          "watchdog). Load = 1-min load average after the pair.\n\n"
          "| problem | result file / live | RMS raw file [g] | RMS raw live [g] | RMS LP file [g] | RMS LP live [g] | "
          "live/file raw / LP | packets accepted / received | latency p50 / p99 / max [ms] | "
          "processing p50 / p99 / max [ms] | of it CPU p50 / p99 / max [ms] | age p50 / p99 [ms] | tick starts lock / packet / waited / grid | "
          "setpoint lateness p99 file / live [ms] | MPC misses file / live | load |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows)
          + "\n\n| problem | pairs | live/file raw min / max | live/file LP min / max | latency p99 min / max [ms] |\n"
          "|---|---|---|---|---|\n" + "\n".join(summary)
          + "\n\nThe spread the noisy virtual accelerometer alone makes (`sensor_spread`: the file-fed loop's "
          "setpoints offline, all on time, through the execution stage's plant, then the sensor model with 12 "
          "noise seeds):\n\n| problem | ideal sensor RMS raw / LP [g] | noisy RMS raw min - max [g] | "
          "noisy RMS LP min - max [g] |\n|---|---|---|---|\n" + "\n".join(spread)
          + f"\n\nLoad average (1 / 5 min) at start {load0[0]:.2f} / {load0[1]:.2f}, at end "
          f"{os.getloadavg()[0]:.2f} / {os.getloadavg()[1]:.2f} on {os.cpu_count()} cores (other jobs share the machine).")
    print(md)
    write_section("live input (OutSim replay)" + (" noise-free" if args.noise_free else "")
                  + (" SCHED_FIFO" if args.realtime else ""), md)


if __name__ == "__main__":
    main()
