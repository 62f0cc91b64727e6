"""Watchdog latency of the virtual platform over a real pty (PROTOCOL.md §3 "RUNNING: tracking
and watchdog"): host's last setpoint -> controller FAULT(watchdog) -> actuators at rest, as the
host sees it in telemetry (drivers/probe.py).  Two cases, N trials each:

* host default: 20 Hz, validity 2.5 periods = 125 ms, last period 50 ms, legs at 0.1 m/s;
* worst case: validity capped at 150 ms and a last period of 150 ms, so the legs still move at
  0.1 m/s (v_max) when the watchdog trips and must brake (4 m/s^2: 25 ms).

Run: .venv/bin/python benchmarks/bench_watchdog.py [N]   (default 200; ~2 s per trial)
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc_drivers.probe import watchdog_trials  # noqa: E402
from tiltmpc_drivers.run import start_virtual  # noqa: E402
from tiltmpc_drivers.transport import open_transport  # noqa: E402
from tiltmpc.model.platform_file import load_platform  # noqa: E402

CASES = [("host default", 0.125, None), ("worst case", 0.15, 0.15)]


def stats(x) -> str:
    x = np.asarray(x) * 1e3
    return f"{np.percentile(x, 50):.1f} | {np.percentile(x, 99):.1f} | {x.max():.1f} | {x.min():.1f}"


def main(n: int = 200) -> None:
    geom = load_platform()
    rows, load0 = [], os.getloadavg()[0]
    for name, valid, last in CASES:
        proc, dev = start_virtual(seed=2)
        try:
            tr = open_transport(dev)
            res, spoiled = watchdog_trials(tr, geom, n, valid=valid, speed=geom.max_leg_speed, last_period=last,
                                           log_path=f"/tmp/bench_watchdog_{valid * 1e3:.0f}ms.jsonl")
            tr.close()
        finally:
            proc.kill()
            proc.wait(5)
        f, s = [r.fault_s for r in res], [r.stop_s for r in res]
        rows.append(f"| {name} | {valid * 1e3:.0f} | {res[0].period_s * 1e3:.0f} | {len(res)} | {spoiled} | fault | "
                    f"{stats(f)} |")
        rows.append(f"| {name} | {valid * 1e3:.0f} | {res[0].period_s * 1e3:.0f} | {len(res)} | {spoiled} | at rest | "
                    f"{stats(s)} |")
        print(rows[-2], rows[-1], sep="\n", flush=True)
    md = ("`drivers/probe.py` against `python -m tiltmpc_drivers.virtual` on a pty: per trial HOME, ENABLE, four "
          "20 Hz setpoints ramping every leg to 0.1 m/s, then silence. Latency from the host's send of the "
          "last setpoint to the first telemetry frame in FAULT(watchdog) / with every leg velocity 0, on the "
          "controller's timestamps mapped to host time by the least-delayed frame. Telemetry is 100 Hz, so "
          "each figure includes up to 10 ms of sampling. *Spoiled*: trials where the host itself was late (the "
          "controller faulted on an earlier setpoint's expiry), not counted in the figures.\n\n"
          "| case | validity [ms] | last period [ms] | trials | spoiled | event | p50 [ms] | p99 [ms] | max [ms] | "
          "min [ms] |\n|---|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows)
          + f"\n\nLoad average (1 min) at start / end: {load0:.2f} / {os.getloadavg()[0]:.2f} on {os.cpu_count()} "
          "cores (the machine was shared).")
    write_section("watchdog latency (pty)", md)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 200)
