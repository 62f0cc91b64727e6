"""Solve times of baseline, NLP and free form on the thesis problems (issue 2's benchmark).

Median of several runs per problem and method, in one process (ratios within one run are what
counts on these noisy machines). Target: the NLP under 0.5 s per 10 s of signal at 100 Hz.
Run: ``python benchmarks/bench_fits.py [--repeat N]``; writes the "fits" section of RESULTS.md.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import median_time, write_section  # noqa: E402

from tiltmpc import load_problem, solve  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ("exp1_benchmark", "exp2_roundabout", "exp3_drift")
METHODS = ("baseline", "nlp", "freeform")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    rows = ["| problem | duration [s] | method | median solve [s] | per 10 s of signal [s] | RMS error [g] | status |",
            "|---|---|---|---|---|---|---|"]
    nlp_per10 = []
    for name in PROBLEMS:
        p = load_problem(ROOT / "problems" / "thesis" / f"{name}.toml")
        for m in METHODS:
            solve(p, m)                                     # warm-up (imports, casadi plugin load)
            holder = {}
            t = median_time(lambda: holder.setdefault("r", solve(p, m)), args.repeat)
            r = holder["r"]
            per10 = t * 10.0 / p.signal.duration
            if m == "nlp":
                nlp_per10.append(per10)
            rows.append(f"| {name} | {p.signal.duration:.1f} | {m} | {t:.3f} | {per10:.3f} | "
                        f"{r.metrics.rms_error_g:.3e} | {r.status} |")
    worst = max(nlp_per10)
    load = os.getloadavg()[0]
    text = "\n".join(rows) + (
        f"\n\nNLP worst case {worst:.3f} s per 10 s of signal (target < 0.5 s): "
        f"{'met' if worst < 0.5 else 'NOT met'}. Load average at the end of the run: {load:.2f} "
        f"on {os.cpu_count()} cores (other work on the machine inflates these times).\n")
    write_section("fits", text)
    print(text)


if __name__ == "__main__":
    main()
