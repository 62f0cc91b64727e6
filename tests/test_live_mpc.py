"""drivers.live_mpc: the MPC computed online inside the driver loop."""
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tiltmpc_drivers import protocol as p
from e2e_checks import completed_or_timing_abort
from tiltmpc_drivers.driver import EXIT_ABORTED, EXIT_OK, DriverConfig, drive
from tiltmpc_drivers.live_mpc import LiveMpcConfig, SignalFeed, build_live, leg_capped
from tiltmpc_drivers.clock import SimClock
from tiltmpc_drivers.transport import SimTransport
from tiltmpc_drivers.virtual import AccelerometerModel, Controller, VirtualConfig
from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError, TiltMpcError
from tiltmpc.methods.mpc_qp import config_from_problem
from tiltmpc.methods.mpc import preview_window, run_mpc
from tiltmpc.problem_file import load_problem
from tiltmpc.signals.signal import Signal, smoothstep

ROOT = Path(__file__).resolve().parent.parent
EXP2 = ROOT / "problems" / "thesis" / "exp2_roundabout.toml"
FAST = DriverConfig(move_speed=0.08, move_accel=0.8, move_jerk=8.0, home_timeout=3.0)


def short_problem(duration=1.5, seed=0, preview="full", level=0.08):
    """A smooth lateral step of ``level`` g starting at 0.3 s, 100 Hz, seeded noise."""
    t = np.arange(0.0, duration + 1e-9, 0.01)
    a = level * G * smoothstep((t - 0.3) / 0.8) + np.random.default_rng(seed).normal(0, 0.002 * G, t.size)
    base = load_problem(EXP2)
    return replace(base, name="step", signal=Signal(t, a, "step"),
                   settings=replace(base.settings, mpc_preview=preview), method="mpc")


def sim_link(live=None):
    """(controller, clock, transport) on a simulated clock; the live source's step timer reads it
    too, so an MPC step takes no simulated time unless a test makes it (deterministic)."""
    c = Controller(VirtualConfig(start_at_home=True, accel=AccelerometerModel(seed=1)))
    clk = SimClock()
    if live is not None:
        live.timer = clk.now
        live.ctrl.sleep = clk.sleep
    return c, clk, SimTransport(c, clk)


def setpoints_sent(tr):
    return [f.message for f in (p.decode(x) for x in bytes(tr.written).split(b"\x00") if x) if f.type == p.SETPOINT]


def read_log(path):
    return [json.loads(line) for line in open(path)]


class SpyController:
    """Delegates to a real MpcController; records (wall time, preview) and can fail on chosen ticks."""

    def __init__(self, ctrl, fail=(), slow=(), slow_s=0.0, wild=()):
        self.ctrl, self.config, self.Ad, self.Bd = ctrl, ctrl.config, ctrl.Ad, ctrl.Bd
        self.build_time_s = ctrl.build_time_s
        self.fail, self.slow, self.slow_s, self.wild = set(fail), set(slow), slow_s, set(wild)
        self.calls = []
        self.sleep, self.clock = time.sleep, time.monotonic

    def step(self, state, preview):
        k = len(self.calls)
        self.calls.append((self.clock(), np.array(preview)))
        if k in self.fail:
            raise RuntimeError(f"injected failure at step {k}")
        cmd = self.ctrl.step(state, preview)
        if k in self.slow:
            self.sleep(self.slow_s)
        if k in self.wild:          # a wild jerk: its next tilt would leave the stroke within one period
            cmd = replace(cmd, jerk=1e6)
        return cmd


def frozen(live):
    """Logic tests: the MPC step takes no time (a frozen step timer), whatever the machine's load;
    lateness is injected explicitly (SpyController.slow, tick's late_s)."""
    live.timer = lambda: 0.0
    return live


def logic_live(problem, live_cfg=LiveMpcConfig()):
    """A live source for logic tests: no OSQP wall-time limit (a loaded machine would cut solves
    short and change the numbers) and a frozen step timer."""
    cfg = config_from_problem(problem, rate_hz=float(problem.settings.controller_rate_hz))
    return frozen(build_live(problem, config=live_cfg, mpc_config=cfg))


def spy_live(problem, live_cfg=LiveMpcConfig(), **spy):
    live = logic_live(problem, live_cfg)
    live.ctrl = SpyController(live.ctrl, **spy)
    return live


def test_osqp_time_limit_defaults_per_controller():
    """The live OSQP time limit: SOLVER_FRACTION of the period for the controller's kind (the tilt
    MPC's 2 ms at 20 Hz), never more than the budget, and a fraction set explicitly wins."""
    from tiltmpc_drivers.live_mpc import SOLVER_FRACTION
    tilt = short_problem()
    pose = load_problem(ROOT / "problems" / "two_axis" / "roundabout_pass_translation.toml")
    for pr, kind in ((tilt, "tilt"), (pose, "pose")):
        rate = float(pr.settings.controller_rate_hz)
        assert build_live(pr).ctrl.config.time_limit_s == pytest.approx(SOLVER_FRACTION[kind] / rate)
        assert build_live(pr, config=LiveMpcConfig(budget_fraction=0.1)).ctrl.config.time_limit_s == \
            pytest.approx(min(SOLVER_FRACTION[kind], 0.1) / rate)
        assert build_live(pr, config=LiveMpcConfig(solver_fraction=0.2)).ctrl.config.time_limit_s == \
            pytest.approx(0.2 / rate)
    assert build_live(tilt).ctrl.config.time_limit_s == pytest.approx(0.002)    # 20 Hz
    with pytest.raises(ProblemError, match="solver_fraction"):
        LiveMpcConfig(budget_fraction=0.1, solver_fraction=0.2)


# -- the live source alone ---------------------------------------------------------------
@pytest.mark.parametrize("preview", ["full", "0.5", "none"])
def test_live_ticks_equal_offline_closed_loop(preview):
    # with no misses the live commands are the closed-loop run_mpc on the exact model (same QP, same
    # warm starts); preview 0.5 s ends on a sample, so truncating the signal changes nothing
    pr = short_problem(preview=preview)
    cfg = config_from_problem(pr, rate_hz=20.0)
    live = frozen(build_live(pr, mpc_config=cfg))
    for i in range(live.n):
        live.tick(i)
    off = run_mpc(leg_capped(pr), cfg)      # live, the tilt caps are lowered to the legs' caps
    assert live.sources == ["mpc"] * live.n
    np.testing.assert_allclose(live.jerks, off.jerks[:live.n], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.array(live.starts)[:, 0], off.states[:live.n, 0], atol=1e-12)
    # the commanded trajectory reproduces the per-tick tilt at the tick instants
    tr = live.trajectory(pr.signal.t, pr.r)
    k = np.searchsorted(pr.signal.t, np.arange(live.n) * 0.05 - 1e-9)
    np.testing.assert_allclose(tr.theta[k], np.array(live.starts)[:, 0], atol=1e-9)


def test_pace_prepares_the_next_step_and_the_ticks_are_unchanged():
    # the driver calls pace() before each tick: the tilt MPC prepares its step from the commanded
    # state there (before the reference of the tick is in), and the commands are the same numbers
    pr = short_problem(preview="none")
    plain, paced = logic_live(pr), logic_live(pr)
    for i in range(plain.n):
        plain.tick(i)
        paced.pace(float(i), SimClock(), lambda d: d)
        assert np.array_equal(paced.ctrl._prepared[0], paced.x)
        paced.tick(i)
        assert paced.ctrl._prepared is None                # used by the step
    assert np.array_equal(np.array(plain.jerks), np.array(paced.jerks))
    assert np.array_equal(np.array(plain.targets), np.array(paced.targets))


def test_no_peeking_future_changes_nothing_before_the_preview():
    # two signals equal up to tau and different after: every command with t_i + preview < tau must be
    # identical (causality); a later one differs (the test can see a difference)
    tau, prev = 1.0, 0.3
    pa = short_problem(duration=2.0, seed=4, preview=str(prev))
    t = pa.signal.t
    a_b = pa.signal.a.copy()
    a_b[t > tau] += np.random.default_rng(9).normal(0, 0.2, (t > tau).sum()) + 0.5
    pb = replace(pa, signal=Signal(t, a_b, "changed"))
    runs = []
    for pr in (pa, pb):
        live = logic_live(pr)
        for i in range(live.n):
            live.tick(i)
            assert live.feed.known_until <= i * 0.05 + prev + 1e-9
        runs.append(np.array(live.jerks))
    ti = np.arange(len(runs[0])) * 0.05
    before = ti + prev < tau - 1e-9
    np.testing.assert_array_equal(runs[0][before], runs[1][before])
    assert np.max(np.abs(runs[0][~before] - runs[1][~before])) > 1e-3


def test_signal_feed_holds_last_known_value():
    t = np.arange(0, 1.0001, 0.01)
    feed = SignalFeed(t, t.copy(), 0.0)              # a(t) = t: the window must hold a(t_now)
    cfg = config_from_problem(short_problem(), rate_hz=20.0, horizon_s=0.5)
    np.testing.assert_allclose(feed.window(0.4, cfg), 0.4)
    assert feed.known_until == pytest.approx(0.4)
    full = SignalFeed(t, t.copy(), np.inf)
    np.testing.assert_allclose(full.window(0.4, cfg), preview_window(t, t, 0.4, replace(cfg, preview_s=np.inf)))
    with pytest.raises(ProblemError, match="preview"):
        SignalFeed(t, t, -1.0)
    with pytest.raises(ProblemError, match="budget_fraction"):
        LiveMpcConfig(budget_fraction=0.0)


def test_failed_step_follows_previous_plan_then_holds_then_aborts():
    pr = short_problem()
    live = spy_live(pr, fail={5, 6, 7})
    for i in range(5):
        live.tick(i)
    x5 = live.x.copy()
    plan = live.ctrl.ctrl._z[live.ctrl.ctrl.qp.iu:live.ctrl.ctrl.qp.iu + live.ctrl.ctrl.N].copy()
    _, _, f5 = live.tick(5)
    assert f5["mpc_source"] == "plan" and "injected failure" in f5["mpc_miss"]
    assert live.jerks[5] == pytest.approx(plan[1])           # the plan made at tick 4, one period on
    np.testing.assert_allclose(live.starts[5], x5)
    live.tick(6)
    with pytest.raises(TiltMpcError, match="3 consecutive"):
        live.tick(7)
    # a first step failing has no plan to follow: hold the home pose, zero velocity
    hold = spy_live(pr, fail={0})
    tg, v, f = hold.tick(0)
    assert f["mpc_source"] == "hold"
    np.testing.assert_allclose(tg, hold.first_target)
    np.testing.assert_array_equal(v, np.zeros(6))


def test_out_of_stroke_mpc_step_is_never_used():
    pr = short_problem()
    live = spy_live(pr, wild={6})
    fields = []
    for i in range(8):
        tg, v, f = live.tick(i)
        fields.append(f)
        assert np.all(tg >= pr.platform.leg_min) and np.all(tg <= pr.platform.leg_max)
    assert live.sources[6] == "plan" and "stroke" in fields[6]["mpc_miss"]
    assert live.sources[7] == "mpc" and "mpc_miss" not in fields[7]


# -- inside the driver loop, fake transport (real clock) ----------------------------------
def test_driver_loop_sees_only_signal_up_to_now_plus_preview(tmp_path):
    prev = 0.2
    pr = short_problem(duration=1.5, preview=str(prev))
    live = spy_live(pr)
    feed_calls = []
    orig = live.feed.known

    def known(t_now):                                  # record the wall clock of every signal access
        out = orig(t_now)
        feed_calls.append((clk.now(), float(out[0][-1])))
        return out

    live.feed.known = known
    c, clk, tr = sim_link(live)
    live.ctrl.clock = clk.now
    res = drive(tr, None, pr.platform, tmp_path / "log.jsonl", FAST, live=live, clock=clk)
    assert res.exit_code == EXIT_OK, res.reason
    assert len(feed_calls) == live.n == len(live.ctrl.calls)
    for wall, last in feed_calls:                      # host time since setpoint 0's deadline = signal time
        assert last <= (wall - res.traj_start_host) + prev + 1e-6
    for i, (_, ref) in enumerate(live.ctrl.calls):     # the preview equals the one from the truncated signal
        m = np.searchsorted(pr.signal.t, i * 0.05 + prev + 1e-9, side="right")
        np.testing.assert_allclose(ref, preview_window(pr.signal.t[:m], pr.signal.a[:m], i * 0.05,
                                                        live.ctrl.config))
    recs = read_log(res.log_path)
    traj = [r for r in recs if r["kind"] == "setpoint" and r["phase"] == "trajectory"]
    assert len(traj) == live.n and all(r["mpc_source"] == "mpc" and r["mpc_ms"] == 0.0 for r in traj)   # sim clock
    # lab report: the log did not say what the platform was asked to render: each record carries the
    # reference its step aimed at for the period's end (the window's first value), as the controller saw it
    np.testing.assert_allclose([r["a_ref"] for r in traj], [ref[0] for _, ref in live.ctrl.calls], atol=1e-6)
    assert recs[0]["live"] is True
    sent = np.array([s.targets for s in setpoints_sent(tr)])
    assert sent.min() >= pr.platform.leg_min and sent.max() <= pr.platform.leg_max
    assert c.state == p.READY and np.allclose(c.L, pr.platform.home_length, atol=1e-3)


def test_transient_failure_and_late_step_complete_the_run(tmp_path):
    pr = short_problem()
    live = spy_live(pr, fail={8}, slow={12}, slow_s=0.03)   # 30 ms > the 25 ms budget at 20 Hz
    c, clk, tr = sim_link(live)
    res = drive(tr, None, pr.platform, tmp_path / "log.jsonl", FAST, live=live, clock=clk)
    assert res.exit_code == EXIT_OK, res.reason
    # simulated clock: exactly the two injected misses, both following the previous plan
    assert [i for i, s in enumerate(live.sources) if s != "mpc"] == [8, 12]
    assert live.sources[8] == "plan" and live.sources[12] == "plan"
    recs = [r for r in read_log(res.log_path) if r["kind"] == "setpoint" and r["phase"] == "trajectory"]
    assert "injected failure" in recs[8]["mpc_miss"] and "budget" in recs[12]["mpc_miss"]
    assert live.stats()["mpc_missed_steps"] >= 2


def test_repeated_failure_returns_home(tmp_path):
    pr = short_problem(duration=2.0)
    live = spy_live(pr, fail=set(range(10, 100)))
    c, clk, tr = sim_link(live)
    res = drive(tr, None, pr.platform, tmp_path / "log.jsonl", FAST, live=live, clock=clk)
    assert res.exit_code == EXIT_ABORTED and "MPC missed 3 consecutive" in res.reason
    recs = read_log(res.log_path)
    phases = [r["phase"] for r in recs if r["kind"] == "setpoint"]
    assert phases.count("trajectory") == 12 and phases[-1] == "return_home"
    # what the run reports is what was sent: the tick that raised is in neither (it counted one
    # never sent: 13 steps, 3 missed, against 12 setpoints)
    st = live.stats()
    assert st["mpc_steps"] == 12 and len(live.setpoints().t) == 12 and st["mpc_missed_steps"] == 2
    sent = np.array([s.targets for s in setpoints_sent(tr)])
    assert sent.min() >= pr.platform.leg_min and sent.max() <= pr.platform.leg_max
    assert c.state == p.READY and np.allclose(c.L, pr.platform.home_length, atol=1e-3)


def test_preview_refused_for_offline_methods(tmp_path):
    from tiltmpc_drivers.run import execute
    with pytest.raises(ProblemError, match="live MPC only"):
        execute(load_problem(EXP2), tmp_path, virtual=True, method="baseline", preview="none")


# -- end to end through a real pty --------------------------------------------------------
def test_e2e_live_mpc_exp2_on_virtual_platform_pty(tmp_path):
    # thesis Table II.4 measured 1.1E-2 g RMS / 2.5E-2 g max (low-passed) on the real platform
    from tiltmpc_drivers.run import execute
    res = execute(load_problem(EXP2), tmp_path, virtual=True, method="mpc")
    s = json.loads((tmp_path / "run_summary.json").read_text())
    if not completed_or_timing_abort(s):
        return
    for k in ("rms_error_g_raw", "rms_error_g_lowpass", "max_abs_error_g_raw", "max_abs_error_g_lowpass"):
        assert s[k] is not None and s[k] > 0
    assert s["rms_error_g_lowpass"] <= 0.011 and s["max_abs_error_g_lowpass"] <= 0.025
    assert s["mpc_live"] and s["mpc_steps"] == len(res.setpoints) == int(np.floor(res.t[-1] * 20 + 1e-9))
    # a late step on a loaded machine falls back to the previous plan (asserted deterministically
    # above); here only that such fallbacks stay rare enough not to spoil the measured bounds
    assert s["mpc_missed_steps"] <= 0.05 * s["mpc_steps"] and s["mpc_hold_steps"] == 0
    assert s["counters"]["telemetry_lost"] == 0
    # the commanded model cue is better than the measured one (noise, actuator lag are not in the model)
    assert s["fit_rms_error_g"] < s["rms_error_g_raw"]


def test_live_tilt_mpc_keeps_the_legs_caps_on_an_extreme_input():
    # adversarial finding: live, no execution stage stands between the tilt MPC and the platform; on
    # a square wave at the input's 20 g bound the stream asked 0.45 m/s^2 and 5.2 m/s^3 of legs capped
    # at 0.4 and 4 (the tilt MPC kept only the tilt caps).  Its tilt caps are now the legs' caps
    # (angular_caps), so the stream the driver sends is within them (setpoint_rates: window means)
    from tiltmpc.platform.setpoints import setpoint_rates
    t = np.arange(0.0, 4.0 + 1e-9, 0.01)
    a = 19.9 * G * np.where(np.floor(t * 2) % 2 == 0, 1.0, -1.0)
    base = load_problem(ROOT / "problems" / "thesis" / "exp1_benchmark.toml")
    pr = replace(base, name="square", signal=Signal(t, a, "square"),
                 settings=replace(base.settings, mpc_preview="none"), method="mpc")
    live = logic_live(pr)
    for i in range(live.n):
        live.tick(i)
    assert live.sources.count("mpc") == live.n
    v, acc, jerk = setpoint_rates(live.setpoints())
    g = pr.platform
    assert acc <= g.max_leg_accel * (1 + 1e-6) and jerk <= g.max_leg_jerk * (1 + 1e-6), (acc, jerk)
    assert v <= g.max_leg_speed
    st = live.stats()
    assert st["setpoint_max_leg_accel_m_s2"] == acc and st["setpoint_max_leg_jerk_m_s3"] == jerk
    # the same controller with the problem's tilt caps alone breaks them (the defect this guards)
    from tiltmpc.methods.osqp_mpc import build_mpc
    raw = logic_live(pr)
    raw.ctrl = build_mpc(pr, raw.ctrl.config)
    for i in range(raw.n):
        raw.tick(i)
    _, acc_raw, jerk_raw = setpoint_rates(raw.setpoints())
    assert acc_raw > g.max_leg_accel or jerk_raw > g.max_leg_jerk


def test_a_watchdog_fault_from_a_late_host_says_so(tmp_path):
    # new-user recheck: a two-channel live run on a loaded machine ended "fault: controller in fault
    # (... ['watchdog'])" with neither the late setpoints nor a remedy named
    pr = short_problem(duration=2.0)
    live = spy_live(pr, slow={10}, slow_s=0.3)          # one MPC step stalls 300 ms (> the 125 ms validity)
    c, clk, tr = sim_link(live)
    res = drive(tr, None, pr.platform, tmp_path / "log.jsonl", FAST, live=live, clock=clk)
    assert "watchdog" in res.reason and "ms late (validity 125 ms): a loaded machine?" in res.reason, res.reason


def test_live_tilt_mpc_keeps_the_joint_cones_of_a_cone_bound_rig():
    # rig-builder report: only the stroke was kept; on a rig whose 50 deg joint cones end the roll at
    # 18.15 deg (its stroke at ~21 deg) a sustained 0.34 g was driven past them.  Every live tick's pose
    # is inside the cones (its steps' boxes and the per-tick check)
    import math
    from test_execution import _cone_bound_rig
    rig = _cone_bound_rig()
    t = np.arange(0.0, 8.0 + 1e-9, 0.01)
    a = 0.34 * G * np.clip(t - 0.5, 0, 1)
    base = load_problem(ROOT / "problems" / "thesis" / "exp1_benchmark.toml")
    pr = replace(base, name="cone", signal=Signal(t, a, "cone"), platform=rig,
                 limits=replace(base.limits, max_tilt=math.radians(20.0), max_accel=math.radians(50.0)),
                 settings=replace(base.settings, mpc_preview="none", head_height=0.8), method="mpc")
    live = logic_live(pr)
    for i in range(live.n):
        live.tick(i)
    theta = np.array([s[0] for s in live.starts] + [live.x[0]])
    assert np.max(np.abs(theta)) <= rig.tilt_range("roll")[1] + 1e-6
    assert np.max(np.abs(theta)) > rig.tilt_range("roll")[1] - math.radians(0.5)      # it went to the edge
