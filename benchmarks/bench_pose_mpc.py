"""The pose MPC (roll, pitch, surge, sway): step time, distance to the free form, gain of translation,
and the causal pose MPC against the best classical tilt channel.

1. Step time: ``iso7975_braking_in_turn_translation`` (both channels, all four coordinates) at
   20 Hz with a 2 s horizon, the closed loop run twice; side by side, interleaved, the tilt MPC on
   the same lateral channel by roll alone (the one-axis problem).  Median and p99 of every step's
   wall time (update + OSQP + clipping); the machine may be loaded, so the ratio pose / tilt is
   given with the load average.  Targets: median < 3 ms, p99 < 8 ms.
2. Optimum: every problem of ``problems/two_axis`` by the MPC with full preview and by the free
   form (``fit``: the fitted trajectory, no execution stage); total RMS sqrt(lat^2 + long^2);
   target MPC <= 1.3x the free form.
3. Gain: tilt alone vs tilt+translation with the MPC on each pair.  Targets: double lane change
   >= 1.4x, roundabout pass >= 5x, braking into a curve >= 2.5x lower total RMS.
4. Leg acceleration and jerk caps (``[settings] leg_accel_jerk_caps``, default on): every
   ``*_translation`` problem of ``problems/two_axis`` by the pose MPC with the caps on and off in the
   same run, through ``tiltmpc.solve`` (execution stage: Ruckig in leg space under the platform's leg
   caps, 20 Hz setpoints, actuator plant); fitted and executed RMS (lateral ``executed_rms_error_g``
   and longitudinal ``executed_rms_error_g_long``) and the exact leg accelerations of the fitted pose
   at its samples.  The step-time ratio caps on / off is in section 1 (interleaved runs).
5. Causal (``mpc_preview = "none"``, trend predictor): the pose MPC with translation against the
   classical tilt channel at its best natural frequency (``--method classic``, swept with
   hindsight) on lateral manoeuvres made rigid-body with ``motion = "tilt+translation"`` (the
   classical channel cannot use the translation: it renders the tilt version): first the held-out
   manoeuvres of ``bench_causal.py`` (which chose the forecast's clip and discount), then the bundled
   ones; beside them the causal tilt MPC, the pose MPC on roll alone (the tilt MPC leaves the leg
   speed to the execution stage; the pose MPC caps it, so that column isolates what the translation
   adds) and the pose MPC with translation fed the forecast as predicted (no clip, no discount).
   Last, the discount's time constant and floor swept on the held-out set.

Run: .venv/bin/python benchmarks/bench_pose_mpc.py [--quick]   (writes the RESULTS.md section "pose MPC")
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

import tiltmpc  # noqa: E402
from tiltmpc.errors import DataMissingError  # noqa: E402
from tiltmpc.methods.dispatch import fit  # noqa: E402
from tiltmpc.methods.mpc import fit_pose_mpc, preview_window, step_stats  # noqa: E402
from tiltmpc.methods.mpc_qp import config_from_problem  # noqa: E402
from tiltmpc.methods.osqp_mpc import build_mpc  # noqa: E402
from tiltmpc.methods.pose_mpc import build_pose_mpc  # noqa: E402
from tiltmpc.problem_file import load_problem  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LIB = ROOT / "problems" / "two_axis"
PAIRS = ("double_lane_change", "roundabout_pass", "braking_into_curve", "iso7975_braking_in_turn",
         "racechrono_tianma_both", "can_austin_both")
TARGETS = {"double_lane_change": 1.4, "roundabout_pass": 5.0, "braking_into_curve": 2.5}
CAUSAL = ("iso3888_double_lane_change", "roundabout_pass", "roundabout_entry", "s_curve", "slalom",
          "urban_sequence", "highway_exit")


def _load(f: Path):
    try:
        return load_problem(f)
    except DataMissingError:
        return None


def _mg(x: float) -> str:
    return f"{x * 1e3:.3g}"


def _timed_run(ctrl, pr, cfg, pose: bool):
    """One closed loop (exact plant) with every step's wall and thread-CPU time [ms] and iterations
    (the CPU time is what a preempted step cost itself: the figure a loaded machine disturbs least)."""
    sig = pr.signal
    K = int(np.ceil((sig.t[-1] + sig.dt / 2) / cfg.dt - 1e-9)) + 1
    ctrl.reset()
    x = np.zeros((ctrl.nc, 3)) if pose else np.zeros(3)
    wall, cpu, iters, fallbacks = [], [], [], 0
    for k in range(K):
        lat = preview_window(sig.t, sig.a, k * cfg.dt, cfg)
        args = (x, lat, preview_window(sig.t, sig.a_long, k * cfg.dt, cfg)) if pose and sig.a_long is not None \
            else (x, lat)
        c0 = time.thread_time()
        cmd = ctrl.step(*args)
        cpu.append((time.thread_time() - c0) * 1e3)
        wall.append(cmd.step_time_s * 1e3)
        iters.append(cmd.iterations)
        fallbacks += cmd.status == "fallback"
        x = cmd.next_state
    return wall, cpu, iters, fallbacks


def timing_section() -> list[str]:
    pr = load_problem(LIB / "iso7975_braking_in_turn_translation.toml")
    sig = pr.signal
    tilt_pr = replace(pr, signal=replace(sig, a_long=None), settings=replace(pr.settings, motion="tilt"))
    cfg = config_from_problem(pr, rate_hz=20.0, horizon_s=2.0)
    off_pr = replace(pr, settings=replace(pr.settings, leg_accel_jerk_caps=False))
    pose_ctrl, tilt_ctrl, off_ctrl = build_pose_mpc(pr, cfg), build_mpc(tilt_pr, cfg), build_pose_mpc(off_pr, cfg)
    fresh_ctrl = build_pose_mpc(pr, cfg)
    fresh_ctrl.relinearize_tol = 0.0                  # A's values sent (OSQP refactors) at every step
    load0 = os.getloadavg()
    acc = {"pose": ([], [], []), "tilt": ([], [], []), "off": ([], [], []), "fresh": ([], [], [])}
    fallbacks, refactors = 0, 0
    for _ in range(3):                                # interleaved: all see the same load
        for key, ctrl, p in (("pose", pose_ctrl, pr), ("tilt", tilt_ctrl, tilt_pr), ("off", off_ctrl, off_pr),
                             ("fresh", fresh_ctrl, pr)):
            w, c, it, fb = _timed_run(ctrl, p, cfg, key != "tilt")
            for lst, v in zip(acc[key], (w, c, it)):
                lst += v
            fallbacks += fb if key == "pose" else 0
            refactors += pose_ctrl.refactorizations if key == "pose" else 0
    load1 = os.getloadavg()
    st = {k: (step_stats(w), step_stats(c), float(np.median(it))) for k, (w, c, it) in acc.items()}
    (pw, pc, pit), (tw, tc, tit), (ow, oc, oit), (fw, fc, fit_) = st["pose"], st["tilt"], st["off"], st["fresh"]
    qp, qo = pose_ctrl.qp, off_ctrl.qp

    def row(name, w, c, it, tgt):
        return f"| {name} | {len(acc['pose'][0])} | {w[0]:.2f} | {w[1]:.2f} | {c[0]:.2f} | {c[1]:.2f} | {it:.0f} | {tgt} |"

    verdict = lambda x: f"median < 3 ms: {'met' if x[0] < 3 else 'missed'}; p99 < 8 ms: {'met' if x[1] < 8 else 'missed'}"
    return [f"Problem `iso7975_braking_in_turn_translation` ({sig.duration:.1f} s), controller 20 Hz, horizon 2 s "
            f"({cfg.steps} steps), coordinates {', '.join(pose_ctrl.coords)}; pose QP {qp.nz} variables, "
            f"{qp.m} rows, {qp.A.nnz} nonzeros with the leg acceleration and jerk rows (without them {qo.m} rows, "
            f"{qo.A.nnz} nonzeros; tilt QP {tilt_ctrl.qp.nz}, {tilt_ctrl.qp.m}, {tilt_ctrl.qp.A.nnz}). "
            f"Three closed-loop runs each, interleaved; load average before {load0[0]:.2f}, after {load1[0]:.2f} "
            f"(1 min), {os.cpu_count()} cores. Wall = the step's wall time (update + OSQP + clipping); CPU = the "
            "thread's CPU time of the same step (what preemption on a loaded machine does not inflate).", "",
            "| controller | steps | wall median [ms] | wall p99 [ms] | CPU median [ms] | CPU p99 [ms] | OSQP iterations "
            "(median) | target |", "|---|---|---|---|---|---|---|---|",
            row("pose MPC (4 coordinates)", pw, pc, pit, f"wall: {verdict(pw)}; CPU: {verdict(pc)}"),
            row("tilt MPC (roll, same lateral channel)", tw, tc, tit, "-"),
            row("pose MPC, leg_accel_jerk_caps = false", ow, oc, oit, "-"),
            row("pose MPC, A's slopes sent every step (relinearize_tol = 0)", fw, fc, fit_, "-"),
            f"| ratio pose / tilt | | {pw[0] / tw[0]:.2f}x | {pw[1] / tw[1]:.2f}x | {pc[0] / tc[0]:.2f}x | "
            f"{pc[1] / tc[1]:.2f}x | | |",
            f"| ratio leg caps on / off | | {pw[0] / ow[0]:.2f}x | {pw[1] / ow[1]:.2f}x | {pc[0] / oc[0]:.2f}x | "
            f"{pc[1] / oc[1]:.2f}x | | |",
            f"| ratio slopes kept / sent every step | | {pw[0] / fw[0]:.2f}x | {pw[1] / fw[1]:.2f}x | "
            f"{pc[0] / fc[0]:.2f}x | {pc[1] / fc[1]:.2f}x | | |", "",
            f"Pose MPC fallback steps: {fallbacks}; steps that sent A's values (OSQP refactored): {refactors} "
            f"of {len(acc['pose'][0])} (`RELINEARIZE_TOL` {pose_ctrl.relinearize_tol:g})."]


def _row_fits(name: str, quick: bool):
    """(problem, MPC solution, free-form solution or None), both through the execution stage."""
    pr = _load(LIB / f"{name}.toml")
    if pr is None:
        return None
    mpc = tiltmpc.solve(pr, "mpc")
    ff = None if quick else tiltmpc.solve(pr, "freeform")
    return pr, mpc, ff


def _executed_total(pr, sol) -> float:
    """Total RMS [g] of the executed motion: sqrt(lat^2 + long^2) (a lateral-only problem's executed
    longitudinal cue is an error too), or the one channel's on a pitch problem."""
    ex = sol.execution
    e_lat, e_long = ex.metrics.rms_error_g, ex.metrics_long[0]
    if pr.axis == "pitch":                 # the one channel is the longitudinal one: counted once
        return e_long
    return float(np.hypot(e_lat, e_long))


def library_sections(quick: bool) -> tuple[list[str], list[str]]:
    rows = ["| problem | coordinates | MPC total [mg] | free form total [mg] | ratio MPC / free form | target "
            "| executed MPC / free form [mg] | ratio executed | target on the executed motion "
            "| MPC status | MPC fallback steps |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    totals = {}
    for base in PAIRS:
        for name in (base, f"{base}_translation"):
            got = _row_fits(name, quick)
            if got is None:
                rows.append(f"| {name} | data missing | | | | | | | | | |")
                continue
            pr, mpc, ff = got
            tr = mpc.trajectory
            coords = [c for c in ("roll", "pitch", "surge", "sway") if hasattr(tr, c) and np.any(getattr(tr, c))] \
                if hasattr(tr, "sway") else ["roll (tilt MPC)"]
            m = mpc.metrics.rms_error_g_total
            totals[name] = (m, mpc.status)
            if ff is not None:
                f = ff.metrics.rms_error_g_total
                ratio = m / f if f > 0 else float("inf")
                fcol, rcol = _mg(f), f"{ratio:.3g}x"
                tcol = "<= 1.3x: " + ("met" if ratio <= 1.3 else "missed")
                xm, xf = _executed_total(pr, mpc), _executed_total(pr, ff)
                xr = xm / xf if xf > 0 else float("inf")
                xcols = f"{_mg(xm)} / {_mg(xf)} | {xr:.3g}x | <= 1.3x: " + ("met" if xr <= 1.3 else "missed")
            else:
                fcol = rcol = tcol = "-"
                xcols = "- | - | -"
            fb = mpc.details.fallback_steps if mpc.details is not None else 0
            rows.append(f"| {name} | {', '.join(coords)} | {_mg(m)} | {fcol} | {rcol} | {tcol} | {xcols} | "
                        f"{mpc.status} | {fb} |")
    gains = ["| problem | MPC tilt [mg] | MPC tilt+translation [mg] | gain | target | status tilt / tilt+translation |",
             "|---|---|---|---|---|---|"]
    for base in PAIRS:
        if base not in totals or f"{base}_translation" not in totals:
            continue
        (a, sa), (b, sb) = totals[base], totals[f"{base}_translation"]
        g = a / b if b > 0 else float("inf")
        tgt = TARGETS.get(base)
        tcol = f">= {tgt:g}x: " + ("met" if g >= tgt else "missed") if tgt else "-"
        gains.append(f"| {base} | {_mg(a)} | {_mg(b)} | {g:.3g}x | {tcol} | {sa} / {sb} |")
    return rows, gains


def _leg_accel_max(pr, traj) -> float:
    """Largest exact |L_i''| [m/s^2] of a pose trajectory at its samples (tiltmpc.model.pose)."""
    from tiltmpc.model.pose import COORDINATES, leg_acceleration_terms

    A = leg_acceleration_terms(pr.platform, *[[traj.coordinate(c)[k] for c in COORDINATES] for k in range(3)])
    return float(np.abs(np.stack(A)).max())


def leg_caps_section() -> list[str]:
    rows = ["| problem | leg caps | fitted lat / long [mg] | executed lat / long [mg] | executed total [mg] "
            "| gap executed - fitted total [mg] | max fitted L'' [m/s^2] | setpoint max accel / jerk | status |",
            "|---|---|---|---|---|---|---|---|---|"]
    tot = {}
    for f in sorted(LIB.glob("*_translation.toml")):
        pr0 = _load(f)
        if pr0 is None:
            rows.append(f"| {f.stem} | data missing | | | | | | | |")
            continue
        for caps in (True, False):
            pr = replace(pr0, settings=replace(pr0.settings, leg_accel_jerk_caps=caps))
            s = tiltmpc.solve(pr, "mpc")
            m, ex = s.metrics, s.execution
            e_lat, e_long = ex.metrics.rms_error_g, ex.metrics_long[0]
            one = pr.axis == "pitch"          # the one channel is the longitudinal one: counted once
            e_tot = _executed_total(pr, s)
            tot[(f.stem, caps)] = e_tot
            lat = ("-", "-") if one else (_mg(m.rms_error_g), _mg(e_lat))
            rows.append(f"| {f.stem} | {'on' if caps else 'off'} | {lat[0]} / {_mg(m.rms_error_g_long)} | "
                        f"{lat[1]} / {_mg(e_long)} | {_mg(e_tot)} | {_mg(e_tot - m.rms_error_g_total)} | "
                        f"{_leg_accel_max(pr, s.trajectory):.3f} | {ex.rates[1]:.3f} / {ex.rates[2]:.2f} | {s.status} |")
    names = sorted({n for n, _ in tot})
    ratios = [tot[(n, False)] / tot[(n, True)] for n in names if tot[(n, True)] > 0]
    geo = load_problem(LIB / "double_lane_change_translation.toml").platform
    rows += ["", f"Platform caps: leg acceleration {geo.max_leg_accel:g} m/s^2, leg jerk {geo.max_leg_jerk:g} m/s^3 "
             f"(the MPC holds 98 %: {0.98 * geo.max_leg_accel:.3f} m/s^2). Executed total RMS caps off / on: "
             + ", ".join(f"{n.removesuffix('_translation')} {r:.2f}x" for n, r in zip(names, ratios)) + "."]
    return rows


def _causal_pair(pr):
    """The tilt and the tilt+translation version of ``pr`` without preview, rigid-body cue."""
    st = replace(pr.settings, cue_model="rigid-body", mpc_preview="none")
    return replace(pr, settings=replace(st, motion="tilt")), replace(pr, settings=replace(st, motion="tilt+translation"))


def _causal_rows(problems) -> tuple[list[str], list[float]]:
    """Per problem: the classic (best wn), the causal tilt MPC, the pose MPC on roll alone, and the
    pose MPC with translation by default (forecast clipped and discounted) and with neither."""
    rows, ratios = [], []
    for pr in problems:
        tilt, trans = _causal_pair(pr)
        c = fit(tilt, "classic").metrics.rms_error_g_total
        mt = fit(tilt, "mpc").metrics.rms_error_g_total
        pt = fit_pose_mpc(tilt)                   # the pose MPC on roll alone: the same leg-speed rows
        res = fit(trans, "mpc")
        raw = fit_pose_mpc(trans, config_from_problem(trans, forecast_limit=float("inf"), forecast_discount_s=0.0))
        mp, mr = res.metrics.rms_error_g_total, raw.metrics.rms_error_g_total
        ratios.append(mp / c)
        cell = lambda x: f"{_mg(x)} ({x / c:.2f})"   # noqa: E731
        rows.append(f"| {pr.name} | {_mg(c)} | {cell(mt)} | {cell(pt.metrics.rms_error_g_total)} | {cell(mr)} | "
                    f"{cell(mp)} | {pt.status} / {res.status} |")
    return rows, ratios


def _causal_table(problems) -> list[str]:
    head = ["| problem | classic tilt, best wn [mg] | causal tilt MPC [mg] (ratio) | causal pose MPC, tilt only "
            "[mg] (ratio) | with translation, forecast as predicted [mg] (ratio) | with translation (default: "
            "forecast clipped, discounted) [mg] (ratio) | status (pose tilt / with translation) |",
            "|---|---|---|---|---|---|---|"]
    rows, r = _causal_rows(problems)
    return head + rows + [f"| **worst ratio with translation (default) / met (<= 0.8)** | | | | | {max(r):.2f} / "
                          f"{sum(w <= 0.8 for w in r)}/{len(r)} | |"]


def _held_out():
    from bench_causal import held_out
    return [p for p in held_out() if p.axis == "roll"]


def discount_sweep() -> list[str]:
    """The forecast discount (T, floor) on the held-out manoeuvres (where the default was chosen)."""
    probs = [_causal_pair(p)[1] for p in _held_out()]
    classic = [fit(replace(p, settings=replace(p.settings, motion="tilt")), "classic").metrics.rms_error_g_total
               for p in probs]
    rows = ["| forecast clipped | T [s] | floor | worst ratio | geometric mean ratio | met (<= 0.8) |", "|---|---|---|---|---|---|"]
    for clip, T, f in ((False, 0.0, 0.5), (True, 0.0, 0.5), (True, 0.25, 0.5), (True, 0.5, 0.5), (True, 1.0, 0.5),
                       (True, 0.5, 0.3), (True, 1.0, 0.3), (True, 2.0, 0.2)):
        r = []
        for p, c in zip(probs, classic):
            cfg = config_from_problem(p, forecast_discount_s=T, forecast_floor=f,
                                      **({} if clip else {"forecast_limit": float("inf")}))
            r.append(fit_pose_mpc(p, cfg).metrics.rms_error_g_total / c)
        r = np.array(r)
        rows.append(f"| {'yes' if clip else 'no'} | {T:g} | {f:g} | {r.max():.2f} | {np.exp(np.mean(np.log(r))):.3f} | "
                    f"{int(np.sum(r <= 0.8))}/{r.size} |")
    return rows


def causal_section() -> list[str]:
    bundled = [p for p in (_load(ROOT / "problems" / "maneuvers" / f"{n}.toml") for n in CAUSAL)
               if p is not None and p.axis == "roll"]
    return (["Held-out manoeuvres (`benchmarks/bench_causal.py`'s, roll; they chose the forecast settings):", ""]
            + _causal_table(_held_out()) + ["", "Bundled lateral manoeuvres:", ""] + _causal_table(bundled)
            + ["", "Forecast discount on the held-out set (pose MPC with translation; T = 0: no discount):", ""]
            + discount_sweep())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="no free form (gains and timing only), no causal table")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    md = ["### step time (20 Hz, 2 s horizon)", ""] + timing_section()
    lib, gains = library_sections(args.quick)
    md += ["", "### MPC (full preview) vs the free form, `problems/two_axis`", "",
           "Total RMS sqrt(lat^2 + long^2) of the fitted trajectory (no execution stage). One-channel tilt "
           "problems are the tilt MPC's (the same rigid-body cue, roll alone); all others the pose MPC.", ""] + lib
    md += ["", "### tilt vs tilt+translation, MPC with full preview", ""] + gains
    md += ["", "### leg acceleration and jerk caps on vs off, executed (`tiltmpc.solve`, pose MPC, full preview)", ""] \
        + leg_caps_section()
    if not args.quick:
        md += ["", "### causal MPC (`mpc_preview = \"none\"`) with translation vs the classical tilt channel", "",
               "Lateral manoeuvres with `cue_model = \"rigid-body\"`; ratio = RMS / the classic's at its best wn "
               "(hindsight sweep). The classical channel renders tilt only.", ""] + causal_section()
    md += ["", f"Wall time {time.perf_counter() - t0:.0f} s. Command: `.venv/bin/python benchmarks/bench_pose_mpc.py"
           f"{' --quick' if args.quick else ''}`."]
    text = "\n".join(md)
    print(text)
    write_section("pose MPC", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
