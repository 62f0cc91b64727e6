"""Run a command (default: the whole test suite) several times beside N CPU-bound processes, and
report each run's result and duration (issue: real-time tests must hold on a loaded 2-core machine).

    .venv/bin/python benchmarks/hogs.py --hogs 2 --runs 10                 # the suite, 10 x, 2 hogs
    .venv/bin/python benchmarks/hogs.py --hogs 0 --runs 10                 # ... quiet
    .venv/bin/python benchmarks/hogs.py --hogs 2 --runs 3 -- tests/test_driver.py tests/test_live_mpc.py

Arguments after ``--`` go to pytest.  Each hog is a busy loop in its own process (pure Python,
no I/O), started before the first run and killed after the last.  Linux's scheduler autogroups
(``/proc/sys/kernel/sched_autogroup_enabled`` = 1) share the CPU per terminal session, not per
process: the hogs then only compete with the suite; the script says so when they are on.  Exit status 0 if every run
passed.  One line per run: index, pytest exit code, duration, load average, last pytest line.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _hog() -> None:                       # pragma: no cover - runs in a child process
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes beside the runs (default 2)")
    ap.add_argument("--runs", type=int, default=10, help="runs in a row (default 10)")
    ap.add_argument("--log-dir", default=None, help="write each failed run's whole pytest output here (run_N.txt)")
    ap.add_argument("pytest_args", nargs="*", help="pytest arguments (default: -q, the whole suite)")
    a = ap.parse_args(argv)
    if a.hogs < 0 or a.runs < 1:
        ap.error(f"--hogs {a.hogs} must be >= 0 and --runs {a.runs} >= 1")
    hogs = [mp.Process(target=_hog, daemon=True) for _ in range(a.hogs)]
    for h in hogs:
        h.start()
    autogroup = Path("/proc/sys/kernel/sched_autogroup_enabled")
    if autogroup.exists() and autogroup.read_text().strip() == "1":
        print("# note: scheduler autogroups are on: other sessions' work shares the CPU by session, "
              "not by process (echo 0 > /proc/sys/kernel/sched_autogroup_enabled as root)", flush=True)
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *a.pytest_args]
    print(f"# {a.runs} runs of {' '.join(cmd[2:])} beside {a.hogs} CPU hogs on {os.cpu_count()} cores", flush=True)
    results = []
    try:
        for i in range(1, a.runs + 1):
            t0 = time.monotonic()
            r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            dt = time.monotonic() - t0
            last = (r.stdout.strip().splitlines() or [""])[-1]
            results.append(r.returncode)
            print(f"run {i:2d}: exit {r.returncode}  {dt:6.1f} s  load {os.getloadavg()[0]:5.2f}  {last}", flush=True)
            if r.returncode:
                fails = [ln for ln in r.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))]
                print("\n".join(f"         {ln}" for ln in fails), flush=True)
                if a.log_dir:
                    Path(a.log_dir).mkdir(parents=True, exist_ok=True)
                    (Path(a.log_dir) / f"run_{i}.txt").write_text(r.stdout + r.stderr)
    finally:
        for h in hogs:
            h.terminate()
            h.join(2)
    print(f"# {results.count(0)}/{len(results)} runs passed", flush=True)
    return 0 if all(r == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
