"""Shared helpers of the benchmark scripts: machine description and RESULTS.md sections.

Each script owns one section of ``benchmarks/RESULTS.md`` (delimited by HTML comments) and
rewrites only that section, so scripts can run in any order.
"""
from __future__ import annotations

import os
import platform
import re
import statistics
import sys
import time
from importlib import metadata
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
PACKAGES = ("tiltmpc", "casadi", "numpy", "scipy", "pin", "osqp", "ruckig", "pyserial")


def machine() -> str:
    vers = []
    for p in PACKAGES:
        try:
            vers.append(f"{p} {metadata.version(p)}")
        except metadata.PackageNotFoundError:
            vers.append(f"{p} (not installed)")
    load = "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()) if hasattr(os, "getloadavg") else "load n/a"
    return (f"{platform.node()} · {platform.machine()} · {os.cpu_count()} cores · {load} · Python "
            f"{sys.version.split()[0]} · " + ", ".join(vers))


def median_cpu_time(fn, repeat: int = 5) -> float:
    """Median CPU time of ``fn()`` over ``repeat`` runs [s] (this process only: less disturbed by load)."""
    ts = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        ts.append(time.process_time() - t0)
    return statistics.median(ts)


def median_time(fn, repeat: int = 5) -> float:
    """Median wall time of ``fn()`` over ``repeat`` runs [s]."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def write_section(name: str, markdown: str) -> None:
    """Replace (or append) the section ``name`` of RESULTS.md, stamped with date and machine."""
    start, end = f"<!-- section:{name} -->", f"<!-- /section:{name} -->"
    stamp = time.strftime("%Y-%m-%d %H:%M")
    body = f"{start}\n## {name}\n\n_{stamp} · {machine()}_\n\n{markdown.strip()}\n{end}"
    text = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n\nWritten by the scripts in this folder; rerun them to refresh.\n"
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: body, text) if pattern.search(text) else text.rstrip() + "\n\n" + body + "\n"
    RESULTS.write_text(text)
