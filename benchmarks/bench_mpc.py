"""MPC benchmark: per-step solve time (20 Hz / 2 s, and the 100 Hz horizon that fits 5 ms p99),
and accuracy against the free-form optimum for each preview mode on the thesis problems.

Run:  /tmp/venv/bin/python benchmarks/bench_mpc.py      (writes the "mpc" section of RESULTS.md)

Step times are measured around ``MpcController.step`` (vector/Ax updates + warm-started OSQP
solve) as wall time and as this thread's CPU time; the difference is time the OS gave to other
processes (the machine is shared), so the CPU-time column is the controller's own cost.
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

from tiltmpc.solution import solve  # noqa: E402
from tiltmpc.methods.mpc_qp import MpcConfig
from tiltmpc.methods.osqp_mpc import build_mpc
from tiltmpc.methods.mpc import preview_window  # noqa: E402
from tiltmpc.problem_file import load_problem  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
NAMES = ("exp1_benchmark", "exp2_roundabout", "exp3_drift")
REPEATS = 3


def step_times(problem, cfg: MpcConfig, repeats: int = REPEATS):
    """Wall and CPU times [ms] and OSQP iterations of every closed-loop step, over ``repeats`` runs."""
    ctrl = build_mpc(problem, cfg)
    t, a = problem.signal.t, problem.signal.a
    K = int(math.ceil((t[-1] + 0.005) / cfg.dt)) + 1
    wall, cpu, its = [], [], []
    for _ in range(repeats):
        ctrl.reset()
        x = np.zeros(3)
        for k in range(K):
            win = preview_window(t, a, k * cfg.dt, cfg)
            w0, c0 = time.perf_counter(), time.thread_time()
            cmd = ctrl.step(x, win)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - w0)
            its.append(cmd.iterations)
            x = cmd.next_state
    return np.array(wall) * 1e3, np.array(cpu) * 1e3, np.array(its)


def stats(x):
    return float(np.median(x)), float(np.percentile(x, 99))


def main() -> None:
    probs = {n: load_problem(ROOT / "problems" / "thesis" / f"{n}.toml") for n in NAMES}
    load0 = os.getloadavg()[0]
    lines = ["### Step time, 2 s horizon at 20 Hz (40 steps), full preview, default settings (eps 1e-3)",
             f"{REPEATS} closed-loop runs per problem; times per `step()` call [ms].", "",
             "| problem | steps | wall median | wall p99 | CPU median | CPU p99 | OSQP iter median / p99 / max |",
             "|---|---|---|---|---|---|---|"]
    all_wall, all_cpu = [], []
    for n, p in probs.items():
        cfg = MpcConfig(horizon_s=2.0, rate_hz=20.0)
        w, c, it = step_times(p, cfg)
        all_wall.append(w)
        all_cpu.append(c)
        lines.append(f"| {n} | {w.size} | {stats(w)[0]:.2f} | {stats(w)[1]:.2f} | {stats(c)[0]:.2f} | "
                     f"{stats(c)[1]:.2f} | {np.median(it):.0f} / {np.percentile(it, 99):.0f} / {it.max()} |")
    w, c = np.concatenate(all_wall), np.concatenate(all_cpu)
    lines.append(f"| **all** | {w.size} | **{stats(w)[0]:.2f}** | **{stats(w)[1]:.2f}** | **{stats(c)[0]:.2f}** | "
                 f"**{stats(c)[1]:.2f}** | |")
    lines += ["", "Target: median < 2 ms, p99 < 5 ms.", "",
              "### 100 Hz: step time against the horizon (all three problems pooled, CPU time [ms])", "",
              "OSQP tolerances eps_abs = eps_rel in the normalised variables (default 1e-3); exp3's "
              "rate-saturated stretches dominate the p99.", "",
              "| horizon [s] | steps | eps | OSQP time limit | wall median | wall p99 | CPU median | CPU p99 | "
              "exp3 CPU p99 | iter p99 |", "|---|---|---|---|---|---|---|---|---|---|"]
    fits, fits_cpu = {}, {}
    for eps, tl in ((1e-3, 0.0), (1e-4, 0.0), (1e-3, 0.002)):
        for hs in (0.1, 0.25, 0.5, 1.0, 2.0):
            cfg = MpcConfig(horizon_s=hs, rate_hz=100.0, eps_abs=eps, eps_rel=eps, time_limit_s=tl)
            ws, cs, its = [], [], []
            for p in probs.values():
                w, c, it = step_times(p, cfg, repeats=1)
                ws.append(w)
                cs.append(c)
                its.append(it)
            w, c = np.concatenate(ws), np.concatenate(cs)
            lines.append(f"| {hs} | {cfg.steps} | {eps:g} | {f'{tl * 1e3:g} ms' if tl else 'none'} | {stats(w)[0]:.2f} | {stats(w)[1]:.2f} | {stats(c)[0]:.2f} | "
                         f"{stats(c)[1]:.2f} | {stats(cs[-1])[1]:.2f} | {np.percentile(np.concatenate(its), 99):.0f} |")
            key = f"eps {eps:g}" + (f", {tl * 1e3:g} ms limit" if tl else "")
            if stats(w)[1] < 5.0:
                fits[key] = max(fits.get(key, 0.0), hs)
            if max(stats(x)[1] for x in cs) < 5.0:
                fits_cpu[key] = max(fits_cpu.get(key, 0.0), hs)
    fits_wall = "; ".join(f"{k}: {h} s" for k, h in fits.items()) or "none of the tested horizons"
    fits_cpu = "; ".join(f"{k}: {h} s" for k, h in fits_cpu.items()) or "none of the tested horizons"
    lines += ["", f"Longest tested horizon at 100 Hz with pooled wall p99 < 5 ms: **{fits_wall}**; "
              f"with CPU p99 < 5 ms on every problem: **{fits_cpu}**.",
              "", "### Accuracy against the free-form optimum (preview: full, a time in s, or none)", "",
              "RMS cue error [g] (raw, 1 Hz low-passed) and perceived RMS error [g] (otolith, unit static gain);",
              "ratio = MPC raw RMS / free-form raw RMS.", "",
              "| problem | method / preview | rms | rms low-passed | perceived rms | ratio | time above 3 deg/s [s] |",
              "|---|---|---|---|---|---|---|"]
    for n, p in probs.items():
        ff = solve(p, "freeform")
        e0 = ff.metrics.rms_error_g
        lines.append(f"| {n} | freeform | {e0:.5f} | {ff.metrics.rms_error_g_lowpass:.5f} | "
                     f"{ff.perception.perceived_rms_error_g:.5f} | 1 | {ff.perception.time_above_rotation_threshold_s:.2f} |")
        for prev, hz, hs in (("full", 20, 2.0), ("1.0", 20, 2.0), ("0.5", 20, 2.0), ("none", 20, 2.0),
                             ("full", 100, 0.5), ("full", 100, 2.0)):
            r = solve(replace(p, settings=replace(p.settings, mpc_preview=prev, mpc_horizon_s=hs,
                                                  mpc_rate_hz=float(hz))), "mpc")
            if hz == 100 and hs == 2.0:   # and the same with a 2 ms OSQP deadline per step
                from tiltmpc.methods.mpc_qp import config_from_problem
                from tiltmpc.methods.mpc import fit_mpc
                pp = replace(p, settings=replace(p.settings, mpc_horizon_s=hs, mpc_rate_hz=100.0))
                rl = fit_mpc(pp, config_from_problem(pp, time_limit_s=0.002))
                lines.append(f"| {n} | mpc 100 Hz 2.0 s / full, 2 ms OSQP limit | {rl.metrics.rms_error_g:.5f} | "
                             f"{rl.metrics.rms_error_g_lowpass:.5f} | {rl.perception.perceived_rms_error_g:.5f} | "
                             + (f"{rl.metrics.rms_error_g / e0:.2f}" if e0 > 1e-5 else "n/a (optimum 0)")
                             + f" | {rl.perception.time_above_rotation_threshold_s:.2f} |")
            ratio = f"{r.metrics.rms_error_g / e0:.2f}" if e0 > 1e-5 else "n/a (optimum 0)"
            lines.append(f"| {n} | mpc {hz} Hz {hs} s / {prev} | {r.metrics.rms_error_g:.5f} | {r.metrics.rms_error_g_lowpass:.5f} | "
                         f"{r.perception.perceived_rms_error_g:.5f} | {ratio} | "
                         f"{r.perception.time_above_rotation_threshold_s:.2f} |")
    lines += ["", f"Load average (1 min) at start / end: {load0:.2f} / {os.getloadavg()[0]:.2f} "
              f"on {os.cpu_count()} cores (other jobs share this machine)."]
    md = "\n".join(lines)
    write_section("mpc", md)
    print(md)


if __name__ == "__main__":
    main()
