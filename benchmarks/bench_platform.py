"""Platform benchmarks: IK throughput, FK, setpoint generation, jerk limiting (section "platform").

Run: /tmp/venv/bin/python benchmarks/bench_platform.py
Target: vectorised IK >= 50 000 poses/s; a 60 s trajectory -> 20 Hz setpoints < 1 s.
Target: the execution stage (Ruckig in leg space, Pinocchio IK, plant, FK, forces) for a
60 s result < 0.2 s.
"""
from __future__ import annotations

import math
import time

import numpy as np
from common import median_cpu_time, median_time, write_section  # benchmarks/ is on sys.path when run as a script

from tiltmpc.platform import kinematics as kin
from tiltmpc.platform.execution import execute
from tiltmpc.model.platform_file import load_platform
from tiltmpc.platform.jerk import jerk_limit, move_legs
from tiltmpc.platform.setpoints import make_setpoints
from tiltmpc.model.trapezoid import Segment, segments_to_profile

DT = 0.01  # [s] 100 Hz signal grid


def sixty_second_trajectory():
    """60 s of thesis-like trapezoids (experiment 3 segments repeated, 100 Hz)."""
    exp3 = [(1.9, 1.33, 0, 0.085), (0.4, 0.12, 0.12, -0.085), (1, 0, 0.4, 0.085), (1.7, 0.34, 0.34, -0.085),
            (0.2, 0, 0, 0.085), (0.8, 0, 0.44, -0.085)]
    segs = []
    sign = 1.0
    while sum(s.T for s in segs) < 58.0:
        segs += [Segment(T, ta, td, sign * w) for T, ta, td, w in exp3]
        sign = -sign
    prof = segments_to_profile(segs, 0.5)
    return prof.sample(np.arange(0, 60.0 + DT / 2, DT))


def main() -> None:
    g = load_platform()
    pm = kin.build_model(g)
    traj = sixty_second_trajectory()
    n = len(traj.t)
    ts, Rs = kin.tilt_poses(g, traj.theta, traj.axis)

    t_batch = median_time(lambda: kin.inverse_kinematics_batch(pm, ts, Rs), repeat=7)
    m = 600
    t_pin = median_time(lambda: [kin.inverse_kinematics(pm, ts[i], Rs[i]) for i in range(m)], repeat=3)
    w = np.zeros((n, 3))
    w[:, 0] = traj.omega
    t_vel = median_time(lambda: kin.leg_velocities_batch(pm, ts, Rs, np.zeros((n, 3)), w), repeat=7)

    # FK from the previous pose (virtual platform case) and from home
    L = kin.inverse_kinematics_batch(pm, ts, Rs)
    idx = np.arange(1, n, 10)
    iters, t0 = [], time.perf_counter()
    for i in idx:
        iters.append(kin.forward_kinematics(pm, L[i], guess=(ts[i - 1], Rs[i - 1])).iterations)
    t_fk = (time.perf_counter() - t0) / len(idx)
    iters_home = [kin.forward_kinematics(pm, L[i]).iterations for i in idx[::10]]

    t_sp = median_time(lambda: make_setpoints(traj, g, 20.0), repeat=5)
    sp = make_setpoints(traj, g, 20.0)
    t_sp200 = median_time(lambda: make_setpoints(traj, g, 200.0), repeat=3)
    t_jerk = median_time(lambda: jerk_limit(traj, 0.1, 1.0, 5.0, rate_hz=20.0), repeat=3)
    jr = jerk_limit(traj, 0.1, 1.0, 5.0, rate_hz=20.0, a_ref=traj.a_cue)
    t_move = median_time(lambda: move_legs(np.full(6, g.leg_min + 0.01), np.zeros(6), np.full(6, g.home_length),
                                           g.max_leg_speed, g.max_leg_accel, 2.0, 20.0, geometry=g), repeat=5)
    a_ref = traj.a_cue
    t_exec = median_time(lambda: execute(traj, a_ref, g, 20.0), repeat=7)
    cpu_exec = median_cpu_time(lambda: execute(traj, a_ref, g, 20.0), repeat=7)
    runs = [execute(traj, a_ref, g, 20.0) for _ in range(5)]
    ex = runs[-1]
    stages = "; ".join(f"{name} {1e3 * float(np.median([dict(r.stage_times_s)[name] for r in runs])):.0f} ms"
                       for name, _ in ex.stage_times_s)
    # the Pinocchio pass of the stage (1201 poses: frame placements) beside the per-pose frame Jacobians
    tk = np.arange(0, 60.0 + 1e-9, 0.05)
    tr, Rr = kin.tilt_poses(g, np.interp(tk, traj.t, traj.theta), traj.axis)
    wk = np.zeros((len(tk), 3))
    wk[:, 0] = np.interp(tk, traj.t, traj.omega)
    t_along = median_time(lambda: kin.legs_along(pm, tr, Rr, np.zeros_like(wk), wk), repeat=5)
    t_jac = median_time(lambda: [kin.leg_jacobian(pm, tr[k], Rr[k]) @ np.r_[0, 0, 0, wk[k]] for k in range(len(tk))],
                        repeat=3)
    t_summary = median_time(lambda: kin.workspace_summary(g), repeat=1)
    s = kin.workspace_summary(g)

    rows = [
        ("IK, vectorised closed form (60 s at 100 Hz)", f"{n / t_batch:,.0f} poses/s", ">= 50 000 poses/s",
         f"{n} poses in {t_batch * 1e3:.2f} ms"),
        ("IK, Pinocchio frames, one pose per call", f"{m / t_pin:,.0f} poses/s", "-", "validation path"),
        ("leg velocities, vectorised", f"{n / t_vel:,.0f} poses/s", "-", ""),
        ("FK Newton from previous pose", f"{t_fk * 1e6:.0f} us/pose", "-",
         f"iterations median {int(np.median(iters))}, max {max(iters)}"),
        ("FK Newton from home", "-", "-", f"iterations max {max(iters_home)}"),
        ("60 s trajectory -> 20 Hz setpoints", f"{t_sp * 1e3:.1f} ms", "< 1 s", f"{len(sp)} setpoints"),
        ("60 s trajectory -> 200 Hz setpoints", f"{t_sp200 * 1e3:.1f} ms", "-", ""),
        ("jerk_limit 60 s at 20 Hz (Ruckig update loop)", f"{t_jerk * 1e3:.1f} ms", "-",
         f"{jr.steps} updates; cue moved by {jr.cue_change.rms_error_g:.4f} g RMS"),
        ("move_legs to home (plan + sample)", f"{t_move * 1e3:.2f} ms", "-", ""),
        ("execution stage, 60 s result (20 Hz setpoints, 100 Hz executed motion)", f"{t_exec * 1e3:.0f} ms",
         "< 200 ms", f"CPU {cpu_exec * 1e3:.0f} ms; {t_exec / t_sp:.1f}x the closed-form setpoints; stages (wall): "
         f"{stages}; executed RMS {ex.metrics.rms_error_g:.4f} g vs own cue; peak leg force {ex.leg_force_max_n:.0f} N"),
        ("its Pinocchio pass: legs_along, 1201 poses (frame placements)", f"{t_along * 1e3:.1f} ms", "-",
         f"per-pose frame Jacobians instead: {t_jac * 1e3:.1f} ms ({t_jac / t_along:.1f}x)"),
        ("workspace_summary (72 directions)", f"{t_summary:.2f} s", "-", ""),
    ]
    md = ["| measurement | result | target | note |", "|---|---|---|---|"]
    md += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    md.append("")
    md.append(f"Thesis platform: home leg {s['home_leg_length_m']:.4f} m, stroke [{s['leg_min_m']:.4f}, "
              f"{s['leg_max_m']:.4f}] m, max roll {math.degrees(s['max_roll_rad']):.2f} deg, max pitch "
              f"{math.degrees(s['max_pitch_rad']):.2f} deg, any direction {math.degrees(s['max_tilt_any_direction_rad']):.2f}"
              f" deg, static leg force {s['static_leg_force_n']:.1f} N (300 kg).")
    text = "\n".join(md)
    print(text)
    write_section("platform", text)


if __name__ == "__main__":
    main()
