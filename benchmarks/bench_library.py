"""Benchmark of the problem library: per-method solve times, batch throughput --jobs 1 vs 2,
and how NLP / free-form solve time grows with signal length (fitted exponent).

Run: /tmp/venv/bin/python benchmarks/bench_library.py [--skip-throughput] [--lengths 10,30,100,300]
Writes the ``library`` section of benchmarks/RESULTS.md (via benchmarks/common.py).
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc.batch.runner import run_batch  # noqa: E402
from tiltmpc.solution import solve  # noqa: E402
from tiltmpc.signals.maneuvers import PathPiece, path_signal  # noqa: E402
from tiltmpc.problem import Limits, Problem  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("baseline", "nlp", "freeform")


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def per_method_table(rows) -> str:
    out = ["| method | problems | ok | median solve [s] | max solve [s] | total solve [s] | slowest |",
           "|---|---:|---:|---:|---:|---:|---|"]
    for m in METHODS:
        rs = [r for r in rows if r["method"] == m]
        ts = [_num(r.get("solve_time_s")) for r in rs if r["status"] != "error"]
        ts = [t for t in ts if math.isfinite(t)]
        ok = sum(r["status"] in ("optimal", "suboptimal", "out_of_reach") for r in rs)   # FitResult.ok
        slow = max(rs, key=lambda r: _num(r.get("solve_time_s")) if r["status"] != "error" else -1)
        out.append(f"| {m} | {len(rs)} | {ok} | {statistics.median(ts):.2f} | {max(ts):.2f} | {sum(ts):.1f} | "
                   f"{slow['problem']} ({_num(slow.get('solve_time_s')):.1f} s) |")
    return "\n".join(out)


def length_problem(duration_s: float, rate_hz: float = 50.0) -> Problem:
    """A seeded sequence of curves (R 80-250 m, at most 0.25 g, both ways, clothoid transitions) at 50 km/h,
    cut to ``duration_s``: the same kind of content at every length."""
    rng = np.random.default_rng(2024)
    v = 50 / 3.6
    pieces, total = [], 0.0
    while total < v * (duration_s + 5):
        k = rng.choice([-1, 1]) / rng.uniform(80.0, 250.0)
        arc = rng.uniform(20.0, 80.0)
        straight = rng.uniform(20.0, 120.0)
        pieces += [PathPiece(30.0, 0.0, k), PathPiece(arc, k, k), PathPiece(30.0, k, 0.0), PathPiece(straight)]
        total += 60.0 + arc + straight
    sig = path_signal(pieces, 50.0, lead_s=1.0, tail_s=0.0, rate_hz=rate_hz).window(0.0, duration_s)
    return Problem(name=f"curves_{duration_s:g}s", signal=sig, limits=Limits(max_rate=math.radians(6.0),
                   max_tilt=math.radians(18.0)))


def scaling(lengths) -> tuple[str, dict]:
    rows, times = [], {m: [] for m in ("nlp", "freeform")}
    for L in lengths:
        p = length_problem(L)
        cells = [f"{L:g}", str(p.signal.t.size)]
        for m in ("nlp", "freeform"):
            r = solve(p, m)
            times[m].append(r.solve_time_s)
            cells.append(f"{r.solve_time_s:.2f} ({r.status}, RMS {r.metrics.rms_error_g:.2e} g)")
            print(f"  length {L:g} s {m}: {r.solve_time_s:.2f} s {r.status}", flush=True)
        rows.append("| " + " | ".join(cells) + " |")
    exps = {m: float(np.polyfit(np.log(lengths), np.log(ts), 1)[0]) for m, ts in times.items()}
    md = ["| length [s] | samples (50 Hz) | NLP solve [s] | free-form solve [s] |", "|---:|---:|---|---|", *rows, "",
          f"Fitted exponent (solve time ~ length^k, least squares in log-log over {list(lengths)} s): "
          f"NLP k = {exps['nlp']:.2f}, free-form k = {exps['freeform']:.2f}."]
    return "\n".join(md), exps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--lengths", default="10,30,100,300")
    args = ap.parse_args(argv)
    lengths = [float(x) for x in args.lengths.split(",")]
    parts = []
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_throughput:
            walls, loads = {}, {}
            for jobs in (2, 1):
                loads[jobs] = os.getloadavg()[0]
                t0 = time.perf_counter()
                res = run_batch([ROOT / "problems"], METHODS, Path(tmp) / f"j{jobs}", jobs=jobs, force=True,
                                progress=False)
                walls[jobs] = time.perf_counter() - t0
                print(f"batch --jobs {jobs}: {walls[jobs]:.1f} s, {len(res.failed)} failed", flush=True)
                if jobs == 1:
                    rows = list(res.rows)
            n_prob = len({r['problem'] for r in rows})
            parts += ["### Per-method solve times on the bundled library (batch --jobs 1)", "",
                      per_method_table(rows), "",
                      "### Batch throughput", "",
                      f"Whole library ({n_prob} problems x {len(METHODS)} methods, with plots, fresh run): "
                      f"`--jobs 1` {walls[1]:.1f} s, `--jobs 2` {walls[2]:.1f} s; "
                      f"throughput ratio jobs2/jobs1 = {walls[1] / walls[2]:.2f}x (1-min load average "
                      f"before each run: {loads[1]:.1f} / {loads[2]:.1f}; other work on this 2-core machine "
                      "lowers the ratio). "
                      "Rerun of the unchanged batch: {:.2f} s ({} results recomputed).".format(*rerun(tmp)), ""]
        md, _ = scaling(lengths)
        parts += ["### Solve time vs signal length", "", md]
    write_section("library", "\n".join(parts))
    print("\n".join(parts))
    return 0


def rerun(tmp) -> tuple[float, int]:
    t0 = time.perf_counter()
    res = run_batch([ROOT / "problems"], METHODS, Path(tmp) / "j1", jobs=1, progress=False)
    return time.perf_counter() - t0, res.computed


if __name__ == "__main__":
    sys.exit(main())
