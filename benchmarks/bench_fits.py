"""Fits side by side: baseline, chained-trapezoid NLP, free form and a plain Opti free form.

For every bundled problem (or those named), in one process: the median wall time of each method
over ``--repeat`` runs, its RMS error, the NLP's segment count and its ratio to the full free
form (and to the coarse free form it used as its target), and the free form's speed-up over the
plain CasADi Opti + Ipopt transcription of the same problem (benchmarks/plain_freeform.py).
Target: NLP time < free-form time; NLP <= 0.3 s per 10 s of signal; free form >= 2x
faster than the plain transcription; NLP RMS <= 1.2x the free form's.
Run: ``python benchmarks/bench_fits.py [--repeat N] [--problems a,b]``; writes the "fits" section
of RESULTS.md.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402
from plain_freeform import solve_plain  # noqa: E402

from tiltmpc import load_problem, solve  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def bundled(names=None) -> list[Path]:
    paths = sorted(p for p in (ROOT / "problems").rglob("*.toml") if p.parent.name != "platforms")
    return [p for p in paths if names is None or p.stem in names]


def timed(fn, repeat: int):
    ts, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--problems", default=None, help="comma-separated problem names (default: all bundled)")
    args = ap.parse_args()
    names = set(args.problems.split(",")) if args.problems else None
    rows = ["| problem | duration [s] | samples | baseline [s] | NLP [s] | free form [s] | plain Opti [s] | "
            "NLP per 10 s [s] | NLP / FF time | plain / FF time | NLP RMS [g] | FF RMS [g] | NLP / FF RMS | "
            "coarse FF / FF RMS | levels | segments | NLP status |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    agg = {"nlp_faster": 0, "per10": [], "plain_over_ff": [], "ratio": [], "n": 0}
    for path in bundled(names):
        p = load_problem(path)
        solve(p, "freeform")                                   # warm-up (plugin loads, caches)
        tb, _ = timed(lambda: solve(p, "baseline"), args.repeat)
        tn, rn = timed(lambda: solve(p, "nlp"), args.repeat)
        tf, rf = timed(lambda: solve(p, "freeform"), args.repeat)
        tp, rp = timed(lambda: solve_plain(p), args.repeat)
        per10 = tn * 10 / p.signal.duration
        ratio = rn.metrics.rms_error_g / rf.metrics.rms_error_g if rf.metrics.rms_error_g > 0 else float("nan")
        coarse = rn.details.free_form_rms_error_g / rf.metrics.rms_error_g if rf.metrics.rms_error_g > 0 else float("nan")
        agg["n"] += 1
        agg["nlp_faster"] += tn < tf
        agg["per10"].append(per10)
        agg["plain_over_ff"].append(tp / tf)
        agg["ratio"].append(ratio)
        rows.append(f"| {p.name} | {p.signal.duration:.1f} | {p.signal.t.size} | {tb:.2f} | {tn:.2f} | {tf:.2f} | "
                    f"{tp:.2f} | {per10:.2f} | {tn / tf:.2f} | {tp / tf:.2f} | {rn.metrics.rms_error_g:.2e} | "
                    f"{rf.metrics.rms_error_g:.2e} | {ratio:.2f} | {coarse:.2f} | {rn.details.levels} | "
                    f"{rn.details.n_segments} | {rn.status} |")
        print(rows[-1], flush=True)
    n = agg["n"]
    within = sum(r <= 1.2 for r in agg["ratio"])
    text = "\n".join(rows) + (
        f"\n\nMedian of {args.repeat} runs per cell, all in one process. Of {n} problems: NLP faster than the "
        f"free form on {agg['nlp_faster']}; NLP per 10 s of signal median {statistics.median(agg['per10']):.2f} s, "
        f"worst {max(agg['per10']):.2f} s (target <= 0.3 s); plain Opti / free-form time median "
        f"{statistics.median(agg['plain_over_ff']):.2f}x, worst {min(agg['plain_over_ff']):.2f}x (target >= 2x); "
        f"NLP RMS within 1.2x of the full free form on {within} of {n}. Load average (1 min) at the end: "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other work on the machine inflates and "
        "scatters these times; the ratios are measured side by side).\n")
    write_section("fits", text)
    print(text)


if __name__ == "__main__":
    main()
