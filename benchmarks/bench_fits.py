"""Fits side by side: baseline, chained-trapezoid NLP, free form and a plain Opti free form.

For every bundled problem (or those named), in one process: the median wall time of each method
over ``--repeat`` runs, its RMS error, the NLP's segment count and its ratio to the full free
form (and to the coarse free form it used as its target), and the free form's speed-up over the
plain CasADi Opti + Ipopt transcription of the same problem (benchmarks/plain_freeform.py).
Target: NLP time < free-form time; NLP <= 0.3 s per 10 s of signal; free form >= 2x
faster than the plain transcription; NLP RMS <= 1.2x the free form's.
Each time is the method's fit alone (``solve(..., execute=False)``: the execution stage is
benchmarked in bench_platform.py), in CPU seconds of this process (``time.process_time``: the machine is shared, and CPU time
is what load disturbs least; the wall time of the whole run is given too), median of ``--repeat``.
Beside the bundled problems: held-out signals made here (``held_out``), never bundled or tuned to.
``--scaling 10,30,100,300`` also times NLP, free form and the plain transcription on one kind of
content (seeded curves at 100 Hz) at those lengths and fits the exponent k of time ~ length^k.
Run: ``python benchmarks/bench_fits.py [--repeat N] [--problems a,b] [--no-bundled] [--scaling L,..]``;
writes the "fits" section of RESULTS.md.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402
from plain_freeform import solve_plain  # noqa: E402

import numpy as np  # noqa: E402

from tiltmpc import load_problem, solve  # noqa: E402
from tiltmpc.problem import Limits, Problem  # noqa: E402
from tiltmpc.signals.maneuvers import PathPiece, path_signal  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def bundled(names=None) -> list[Path]:
    paths = sorted(p for p in (ROOT / "problems").rglob("*.toml") if p.parent.name != "platforms")
    return [p for p in paths if names is None or p.stem in names]


def timed(fn, repeat: int):
    """(median CPU time [s], last result) of ``fn()`` over ``repeat`` runs."""
    ts, out = [], None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        ts.append(time.process_time() - t0)
    return statistics.median(ts), out


def _curves(seed: int, duration_s: float, speed_kmh: float, rate_hz: float, radii=(60.0, 300.0)):
    """Seeded left and right curves with clothoid transitions, cut to ``duration_s``."""
    rng = np.random.default_rng(seed)
    v, pieces, total = speed_kmh / 3.6, [], 0.0
    while total < v * (duration_s + 5):
        k = rng.choice([-1, 1]) / rng.uniform(*radii)
        arc, trans, straight = rng.uniform(15.0, 90.0), rng.uniform(15.0, 50.0), rng.uniform(10.0, 100.0)
        pieces += [PathPiece(trans, 0.0, k), PathPiece(arc, k, k), PathPiece(trans, k, 0.0), PathPiece(straight)]
        total += 2 * trans + arc + straight
    return path_signal(pieces, speed_kmh, lead_s=1.0, tail_s=0.0, rate_hz=rate_hz).window(0.0, duration_s)


def held_out() -> list[Problem]:
    """Signals of the kinds the issue names, made here (100 Hz): a motorway curve entered at speed
    that tightens while braking, hairpins at town speed, an S through a braking zone, a long drive."""
    merge = path_signal([PathPiece(60.0), PathPiece(120.0, 0.0, 1 / 400), PathPiece(150.0, 1 / 400, 1 / 400),
                         PathPiece(80.0, 1 / 400, 1 / 220), PathPiece(100.0, 1 / 220, 1 / 220),
                         PathPiece(90.0, 1 / 220, 0.0), PathPiece(60.0)],
                        [[0.0, 110.0], [250.0, 100.0], [500.0, 75.0]], lead_s=1.0, tail_s=1.0, rate_hz=100.0)
    hairpins = path_signal([PathPiece(20.0), PathPiece(12.0, 0.0, 1 / 22), PathPiece(30.0, 1 / 22, 1 / 22),
                            PathPiece(12.0, 1 / 22, 0.0), PathPiece(25.0), PathPiece(12.0, 0.0, -1 / 28),
                            PathPiece(35.0, -1 / 28, -1 / 28), PathPiece(12.0, -1 / 28, 0.0), PathPiece(20.0)],
                           [[0.0, 32.0], [100.0, 25.0], [178.0, 35.0]], lead_s=1.0, tail_s=1.0, rate_hz=100.0)
    chicane = path_signal([PathPiece(40.0), PathPiece(25.0, 0.0, -1 / 70), PathPiece(20.0, -1 / 70, 1 / 45),
                           PathPiece(25.0, 1 / 45, 1 / 45), PathPiece(20.0, 1 / 45, 0.0), PathPiece(50.0)],
                          [[0.0, 75.0], [60.0, 60.0], [180.0, 40.0]], lead_s=1.0, tail_s=1.0, rate_hz=100.0)
    drive = _curves(7, 90.0, 60.0, 100.0)
    mk = lambda name, sig, scale, rate: Problem(name, sig.scaled(scale), Limits(max_rate=math.radians(rate)))
    return [mk("held_motorway_tightening_6dps_x0.5", merge, 0.5, 6.0),
            mk("held_motorway_tightening_3dps_x1", merge, 1.0, 3.0),
            mk("held_hairpins_6dps_x0.5", hairpins, 0.5, 6.0),
            mk("held_chicane_braking_3dps_x0.6", chicane, 0.6, 3.0),
            mk("held_drive_90s_6dps_x0.5", drive, 0.5, 6.0)]


def scaling(lengths, repeat: int) -> str:
    """CPU time of NLP, free form and the plain transcription against signal length (100 Hz)."""
    rows, times = [], {"nlp": [], "freeform": [], "plain": []}
    for L in lengths:
        p = Problem(f"curves_{L:g}s", _curves(2025, L, 50.0, 100.0), Limits(max_rate=math.radians(6.0)))
        tn, rn = timed(lambda: solve(p, "nlp", execute=False), repeat)
        tf, rf = timed(lambda: solve(p, "freeform", execute=False), repeat)
        tp, _ = timed(lambda: solve_plain(p), repeat)
        for k, v in (("nlp", tn), ("freeform", tf), ("plain", tp)):
            times[k].append(v)
        rows.append(f"| {L:g} | {p.signal.t.size} | {tn:.2f} ({rn.details.levels} levels, {rn.status}) | {tf:.2f} | "
                    f"{tp:.2f} | {tn * 10 / L:.2f} | {tp / tf:.2f} | {rn.metrics.rms_error_g / rf.metrics.rms_error_g:.2f} |")
        print(rows[-1], flush=True)
    k = {m: float(np.polyfit(np.log(lengths), np.log(ts), 1)[0]) for m, ts in times.items()}
    return "\n".join(["| length [s] | samples (100 Hz) | NLP [s CPU] | free form [s CPU] | plain Opti [s CPU] | "
                      "NLP per 10 s [s] | plain / FF | NLP / FF RMS |", "|---:|---:|---|---:|---:|---:|---:|---:|", *rows, "",
                      f"Exponent k of CPU time ~ length^k (log-log least squares over {list(lengths)} s): NLP "
                      f"k = {k['nlp']:.2f}, free form k = {k['freeform']:.2f}, plain Opti k = {k['plain']:.2f} "
                      "(target: NLP and free form <= 1.2)."])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--problems", default=None, help="comma-separated problem names (default: all bundled)")
    ap.add_argument("--no-bundled", action="store_true", help="only the held-out signals (and --scaling)")
    ap.add_argument("--scaling", default="", help="comma-separated lengths [s] for the scaling table")
    args = ap.parse_args()
    wall0 = time.perf_counter()
    names = set(args.problems.split(",")) if args.problems else None
    rows = ["| problem | duration [s] | samples | baseline [s] | NLP [s] | free form [s] | plain Opti [s] | "
            "NLP per 10 s [s] | NLP / FF time | plain / FF time | NLP RMS [g] | FF RMS [g] | NLP / FF RMS | "
            "coarse FF / FF RMS | levels | tried | segments | NLP: coarse FF [s] | NLP: baseline run | NLP status |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    agg = {"nlp_faster": 0, "per10": [], "plain_over_ff": [], "ratio": [], "n": 0}
    problems = [] if args.no_bundled else [load_problem(path) for path in bundled(names)]
    # single-axis tilt problems only: the two-channel and pose ones are benchmarked in bench_two_axis.py
    problems = [p for p in problems if not (p.two_channel or p.pose_problem)]
    for p in problems + (held_out() if names is None else []):
        solve(p, "freeform", execute=False)                                   # warm-up (plugin loads, caches)
        tb, _ = timed(lambda: solve(p, "baseline", execute=False), args.repeat)
        tn, rn = timed(lambda: solve(p, "nlp", execute=False), args.repeat)
        tf, rf = timed(lambda: solve(p, "freeform", execute=False), args.repeat)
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
                    f"{len(rn.details.levels_tried)} | {rn.details.n_segments} | {rn.details.free_form_time_s:.2f} | "
                    f"{'no' if rn.details.baseline_rms_error_g is None else 'yes'} | {rn.status} |")
        print(rows[-1], flush=True)
    n = agg["n"]
    within = sum(r <= 1.2 for r in agg["ratio"])
    if not n:
        write_section("fits scaling", scaling([float(x) for x in args.scaling.split(",")], args.repeat))
        return
    text = "\n".join(rows) + (
        f"\n\nMedian of {args.repeat} runs per cell, all in one process. Of {n} problems: NLP faster than the "
        f"free form on {agg['nlp_faster']}; NLP per 10 s of signal median {statistics.median(agg['per10']):.2f} s, "
        f"worst {max(agg['per10']):.2f} s (target <= 0.3 s); plain Opti / free-form time median "
        f"{statistics.median(agg['plain_over_ff']):.2f}x, worst {min(agg['plain_over_ff']):.2f}x (target >= 2x); "
        f"NLP RMS within 1.2x of the full free form on {within} of {n}. Load average (1 min) at the end: "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other work on the machine inflates and "
        "scatters these times; the ratios are measured side by side). Times in CPU seconds; the whole run took "
        f"{time.perf_counter() - wall0:.0f} s of wall time.\n")
    write_section("fits", text)
    print(text)
    if args.scaling:
        write_section("fits scaling", scaling([float(x) for x in args.scaling.split(",")], args.repeat))


if __name__ == "__main__":
    main()
