"""drivers.driver against the fake transport (real clock, in-memory link) and faults."""
import json
import os
import signal
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from tiltmpc_drivers import protocol as p
from tiltmpc_drivers.driver import EXIT_ABORTED, EXIT_FAULT, EXIT_LINK_LOST, EXIT_OK, DriverConfig, drive
from tiltmpc_drivers.clock import SimClock
from tiltmpc_drivers.transport import SimTransport, TransportError, open_transport
from tiltmpc_drivers.virtual import AccelerometerModel, ActuatorModel, Controller, VirtualConfig
from e2e_checks import completed_or_timing_abort
from tiltmpc.model.cue import TiltTrajectory
from tiltmpc.model.platform_file import load_platform
from tiltmpc.platform.setpoints import Setpoints, make_setpoints

GEOM = load_platform()
FAST = DriverConfig(move_speed=0.08, move_accel=0.8, move_jerk=8.0, home_timeout=3.0)


def hump(duration=1.5, peak=0.06):
    t = np.arange(0, duration + 1e-9, 0.01)
    th = peak * np.sin(np.pi * t / duration) ** 2
    om = np.gradient(th, t)
    return TiltTrajectory(t, th, om, np.gradient(om, t))


def controller(watchdog_max: float = 0.15):
    return Controller(VirtualConfig(start_at_home=True, accel=AccelerometerModel(seed=1),
                                    watchdog_max=watchdog_max))


def sim(c=None, **faults):
    """(controller, clock, transport) on a simulated clock: the host logic runs deterministically,
    whatever the machine's load (real-time behaviour is measured in benchmarks/)."""
    c = c or controller()
    clk = SimClock()
    return c, clk, SimTransport(c, clk, **faults)


def run_sim(sp, path, cfg=FAST, stop_at=None, c=None, **faults):
    c, clk, tr = sim(c, **faults)
    stop = threading.Event()
    if stop_at is not None:                          # Ctrl-C / SIGTERM at a simulated instant
        clk.add_hook(lambda: clk.now() >= stop_at and stop.set())
    return c, tr, drive(tr, sp, GEOM, path, cfg, stop, clock=clk)


def frames_written(raw):
    return [p.decode(f) for f in bytes(raw).split(b"\x00") if f]


def read_log(path):
    return [json.loads(line) for line in open(path)]


def test_complete_run_and_log(tmp_path):
    sp = make_setpoints(hump(), GEOM, 20.0)
    c, tr, res = run_sim(sp, tmp_path / "log.jsonl")
    assert res.exit_code == EXIT_OK, res.reason
    recs = read_log(res.log_path)
    kinds = [r["kind"] for r in recs]
    assert kinds[0] == "header" and kinds[-1] == "summary"
    phases = [r["phase"] for r in recs if r["kind"] == "setpoint"]
    assert phases.count("trajectory") == len(sp)
    assert phases[0] == "return_home" or "soft_start" in phases or phases[0] == "trajectory"
    assert kinds.count("telemetry") > 100 and res.telemetry == kinds.count("telemetry")
    # every setpoint written to the wire is inside the stroke
    sent = [f.message for f in frames_written(tr.written) if f.type == p.SETPOINT]
    assert len(sent) == res.sent
    L = np.array([s.targets for s in sent])
    assert L.min() >= GEOM.leg_min and L.max() <= GEOM.leg_max
    # ends at home, READY
    assert c.state == p.READY and np.allclose(c.L, GEOM.home_length, atol=1e-3)
    assert res.counters["telemetry_lost"] == 0 and res.counters["naks"] == 0
    # simulated clock: every setpoint on its deadline (real-time lateness: benchmarks/bench_driver.py)
    assert np.all(res.lateness_s == 0.0)
    assert res.final_state == "ready" and res.home_distance_m < 1e-3 and res.outcome.startswith("at home")
    # a normal end is no recovery (every run read "(recovered: running [] 0.1 mm from home: disable)"),
    # and each phase starts once in the log (the return home's hold periods logged a second start)
    events = [r["text"] for r in recs if r["kind"] == "event"]
    assert res.recovery == () and "recovered" not in res.outcome, res.outcome
    assert events.count("return_home starts") == 1 and any(e.startswith("end of run: ") for e in events)


def test_out_of_stroke_setpoint_never_sent(tmp_path):
    sp = make_setpoints(hump(), GEOM, 20.0)
    bad_L = sp.lengths.copy()
    bad_L[10, 4] = GEOM.leg_max + 0.005          # one target 5 mm beyond the stroke
    bad = Setpoints(sp.t, bad_L, sp.velocities, sp.rate_hz, sp.platform)
    c, tr, res = run_sim(bad, tmp_path / "log.jsonl")
    assert res.exit_code == EXIT_ABORTED and "leg 5" in res.reason and "stroke" in res.reason
    assert not [f for f in frames_written(tr.written) if f.type == p.SETPOINT]
    assert read_log(res.log_path)[-1]["kind"] == "summary"


def test_port_disappears_mid_run(tmp_path):
    c, tr, res = run_sim(make_setpoints(hump(), GEOM, 20.0), tmp_path / "log.jsonl", fail_at=1.0)
    assert res.exit_code == EXIT_LINK_LOST and "link lost" in res.reason
    recs = read_log(res.log_path)
    assert recs[-1]["kind"] == "summary" and recs[-1]["exit_code"] == EXIT_LINK_LOST
    assert any(r["kind"] == "event" and "link lost" in r["text"] for r in recs)


def test_interrupt_returns_home(tmp_path):
    c, tr, res = run_sim(make_setpoints(hump(3.0), GEOM, 20.0), tmp_path / "l.jsonl", stop_at=1.0)
    assert res.exit_code == EXIT_ABORTED and res.reason.startswith("interrupted; at home")
    assert c.state == p.READY and np.allclose(c.L, GEOM.home_length, atol=1e-3)


def test_telemetry_loss_returns_home_blind(tmp_path):
    c, tr, res = run_sim(make_setpoints(hump(3.0), GEOM, 20.0), tmp_path / "l.jsonl", mute_controller_after=1.2)
    assert res.exit_code == EXIT_ABORTED and res.reason.startswith("telemetry lost")
    phases = [r.get("phase") for r in read_log(res.log_path) if r["kind"] == "setpoint"]
    assert phases[-1] == "return_home"
    assert np.allclose(c.L, GEOM.home_length, atol=1e-3)      # the controller did get home
    # ... but the host cannot know it: it says so instead of claiming "returned home"
    assert "home not confirmed" in res.reason and "before the link failed" in res.outcome
    assert not any(r["kind"] == "event" and r["text"] == "returned home" for r in read_log(res.log_path))


def test_host_silence_trips_controller_watchdog(tmp_path):
    c, tr, res = run_sim(make_setpoints(hump(3.0), GEOM, 20.0), tmp_path / "l.jsonl",
                         DriverConfig(move_speed=0.08, move_accel=0.8, move_jerk=8.0, home_timeout=0.5),
                         drop_host_after=1.2)
    assert res.exit_code == EXIT_FAULT and "watchdog" in res.reason
    assert c.faults & p.F_WATCHDOG and np.all(c.v == 0)
    assert res.final_state == "fault" and "not home: controller in fault" in res.reason


def test_open_missing_port_raises_transport_error():
    with pytest.raises(TransportError, match="cannot open port"):
        open_transport("/dev/does-not-exist-tiltmpc")


def test_loop_url_roundtrip():
    tr = open_transport("loop://")
    frame = p.encode(p.Heartbeat(), seq=1)
    tr.write(frame)
    got, end = b"", time.monotonic() + 5.0           # a loaded machine may hand it over in pieces
    while len(got) < len(frame) and time.monotonic() < end:
        got += tr.read()
    assert got == frame
    tr.close()


@pytest.mark.parametrize("fault", [{"blackouts": [(1.0, 1.4)]}, {"pauses": [(1.0, 2.0)]}],
                         ids=["blackout_0.4s", "controller_paused_1s"])
def test_fault_after_blackout_or_pause_is_cleared_and_homed(tmp_path, fault):
    # issue: after a 0.4 s blackout (or a 1 s controller stall) the driver streamed its return home
    # into a faulted controller, ignored the bad_state NAKs and logged "returned home" 29 mm off home
    c, tr, res = run_sim(make_setpoints(hump(3.0), GEOM, 20.0), tmp_path / "l.jsonl", **fault)
    recs = read_log(res.log_path)
    texts = [r["text"] for r in recs if r["kind"] == "event"]
    assert c.faults == 0 and any("watchdog" in x for x in texts if x.startswith("recovery: controller in fault"))
    assert any(x.endswith(": clear_fault") for x in texts) and any(x.endswith(": home") for x in texts)
    assert res.exit_code == EXIT_ABORTED and res.reason.startswith("telemetry lost")
    # what the log and the result say is what the telemetry shows
    assert c.state == p.READY and np.allclose(c.L, GEOM.home_length, atol=1e-3)
    assert res.final_state == "ready" and res.home_distance_m <= 1e-3 and "at home" in res.reason
    assert recs[-1]["controller_final_state"] == "ready" and recs[-1]["final_home_distance_mm"] <= 1.0
    # no setpoint streamed into the faulted controller once the host had fresh telemetry saying so
    naks = [r for r in recs if r["kind"] == "reply" and r["type"] == "nak"]
    assert len(naks) <= 2


def test_not_home_is_never_reported_as_home(tmp_path):
    # the controller cannot home (homing slower than the host waits): the host says where it is
    slow = Controller(VirtualConfig(start_at_home=True, accel=AccelerometerModel(seed=1),
                                    actuator=replace(ActuatorModel(), homing_speed=0.002)))
    c, tr, res = run_sim(make_setpoints(hump(3.0), GEOM, 20.0), tmp_path / "l.jsonl",
                         replace(FAST, home_timeout=1.0), c=slow, blackouts=[(1.0, 1.4)])
    texts = [r["text"] for r in read_log(res.log_path) if r["kind"] == "event"]
    assert "returned home" not in texts and res.final_state in ("homing", "ready")
    d = float(np.max(np.abs(c.L - GEOM.home_length)))
    assert d > 1e-3 and res.home_distance_m == pytest.approx(d, abs=1e-3)
    assert res.exit_code == EXIT_ABORTED and f"{res.home_distance_m * 1e3:.1f} mm from home" in res.reason


# -- through a real pty, the virtual platform in its own process ---------------------------
def test_e2e_exp1_on_virtual_platform_pty(tmp_path):
    # thesis Table II.2: measured 0.3E-2 g RMS after the 1 Hz low-pass on the real platform
    from pathlib import Path
    from tiltmpc_drivers.run import execute
    from tiltmpc.problem_file import load_problem

    path = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
    pr = load_problem(path)
    r = execute(pr, tmp_path, virtual=True)
    s = json.loads((tmp_path / "run_summary.json").read_text())
    assert (tmp_path / "run_log.jsonl").exists()
    # lab report: only the live MPC's trajectory phase was reported, the return home not at all, and
    # no caps: every phase of what was sent, beside the platform's caps
    caps, rates = s["leg_caps"], s["sent_leg_rates"]
    assert caps == {"speed_m_s": pr.platform.max_leg_speed, "accel_m_s2": pr.platform.max_leg_accel,
                    "jerk_m_s3": pr.platform.max_leg_jerk}
    assert set(rates) == {"soft_start", "trajectory", "return_home"}
    for ph in rates.values():
        assert all(ph[k] <= caps[k] * (1 + 1e-6) + 1e-3 for k in caps), (ph, caps)   # the log's 1 um/s digits
    from tiltmpc.platform.setpoints import setpoint_rates
    v, _, _ = setpoint_rates(r.setpoints)                 # the trajectory phase is the fit's stream
    assert rates["trajectory"]["speed_m_s"] == pytest.approx(v, abs=1e-6)                # (logged to 1 um/s)
    if not completed_or_timing_abort(s):
        return
    assert s["rms_error_g_lowpass"] <= 0.3e-2
    assert s["rms_error_g_raw"] >= s["rms_error_g_lowpass"]          # noise + 18 mg digits removed by LP
    # the zero-phase low-pass reproduces an edge sample (odd padding), and the readings are whole mg:
    # where the last sample reads what the raw worst one did (-14.731 mg at 7.59 s and at 9.0 s, in
    # a run beside 2 hogs) the two maxima are that error, 4e-9 g apart
    assert s["max_abs_error_g_lowpass"] <= s["max_abs_error_g_raw"] + 1e-6
    assert s["counters"]["telemetry_lost"] == 0
    assert (tmp_path / "run_plot.png").exists()


def test_a_fit_marked_violates_limits_is_never_sent(tmp_path, capsys):
    # the executed motion of exp1 needs ~530 N per leg; on a platform rated 100 N the solve marks it
    # violates_limits ("must not be sent to a platform"): `run` refuses it before any controller starts
    from pathlib import Path
    from tiltmpc.cli import main

    root = Path(__file__).resolve().parent.parent
    plat = tmp_path / "weak.toml"
    plat.write_text((root / "tiltmpc/data/platforms/thesis_6upu.toml").read_text()
                    .replace("max_leg_force_n = 1500.0", "max_leg_force_n = 100.0"))
    prob = tmp_path / "exp1_weak.toml"
    prob.write_text((root / "problems/thesis/exp1_benchmark.toml").read_text()
                    .replace('platform = "thesis_6upu"', f'platform = "{plat}"'))
    assert main(["run", str(prob), "--virtual", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "is violates_limits and is not sent to the platform" in err and "leg force" in err, err
    # exp1 is an eq4 problem: run says it fits the rigid-body cue instead (solve fits eq4)
    assert "note: run fits the rigid-body cue" in err and "--cue-model eq4" in err
    assert "Traceback" not in err and not (tmp_path / "o" / "run_log.jsonl").exists()


def test_pty_vanishes_mid_run(tmp_path):
    # the virtual platform process is killed 1 s into streaming: the pty goes away under the driver
    from tiltmpc_drivers.run import start_virtual

    proc, dev = start_virtual(seed=3)
    log = tmp_path / "log.jsonl"

    def kill_once_streaming():
        # 1 s after the first trajectory setpoint is logged (a fixed delay from the start let a
        # loaded machine still be homing at the kill, so nothing was streamed)
        end = time.monotonic() + 120
        while time.monotonic() < end:
            if log.exists() and '"phase": "trajectory"' in log.read_text():
                time.sleep(1.0)
                break
            time.sleep(0.02)
        proc.kill()

    try:
        tr = open_transport(dev)
        threading.Thread(target=kill_once_streaming, daemon=True).start()
        res = drive(tr, make_setpoints(hump(4.0), GEOM, 20.0), GEOM, log, FAST)
        tr.close()
    finally:
        proc.kill()
        proc.wait(5)
    assert res.exit_code == EXIT_LINK_LOST and "link lost" in res.reason
    recs = read_log(res.log_path)
    assert recs[-1]["kind"] == "summary" and any(r["kind"] == "setpoint" for r in recs)


def test_interrupt_while_homing_skips_the_trajectory(tmp_path):
    # review finding: a Ctrl-C during the initial homing was only seen once READY, then the run
    # went on to stream; now the interrupt is acted on at once, and homing is let finish (home)
    c = Controller(VirtualConfig(start_at_home=False, accel=AccelerometerModel(seed=1)))
    c, tr, res = run_sim(make_setpoints(hump(3.0), GEOM, 20.0), tmp_path / "l.jsonl", stop_at=0.3, c=c)
    assert res.exit_code == EXIT_ABORTED and res.reason.startswith("interrupted")
    phases = [r.get("phase") for r in read_log(res.log_path) if r["kind"] == "setpoint"]
    assert "trajectory" not in phases and "soft_start" not in phases
    assert c.state == p.READY and np.allclose(c.L, GEOM.home_length, atol=1e-3)


class EchoingLine:
    """A line that echoes every frame the controller sends back into the controller (a wiring
    fault), wrapping a real transport.  Whole frames: a byte-level mix would only corrupt frames
    (CRC rejections), which the other tests cover."""

    def __init__(self, tr):
        self.tr, self.echoed, self.pending = tr, 0, bytearray()

    def read(self, n=4096):
        data = self.tr.read(n)
        self.pending += data
        i = self.pending.rfind(0)
        if i >= 0:
            self.tr.write(bytes(self.pending[:i + 1]))
            self.echoed += self.pending[:i + 1].count(0)
            del self.pending[:i + 1]
        return data

    def write(self, data):
        self.tr.write(data)

    def close(self):
        self.tr.close()


def test_e2e_echoing_line_and_crafted_high_seq_frame_on_pty(tmp_path):
    # issue: an echoed TELEMETRY (or a crafted seq 0xFFFFFFF0 frame in IDLE) moved the controller's
    # replay baseline, after which HOME, setpoints and ESTOP were all dropped as replays
    from tiltmpc_drivers.run import start_virtual

    proc, dev = start_virtual(seed=4)
    try:
        tr = open_transport(dev)
        tel = p.Telemetry(p.IDLE, 0, 0, 0, 0, (0.8,) * 6, (0.0,) * 6, (0.0, 0.0, 9.8))
        tr.write(p.encode(tel, 0xFFFFFFF0))             # a controller-type frame, huge seq, while IDLE
        line = EchoingLine(tr)
        res = drive(line, make_setpoints(hump(1.0), GEOM, 20.0), GEOM, tmp_path / "log.jsonl", FAST)
        tr.close()
    finally:
        proc.kill()
        proc.wait(5)
    recs = read_log(res.log_path)
    completed_or_timing_abort(recs[-1])
    tel = [r for r in recs if r["kind"] == "telemetry"]
    assert line.echoed > 100                            # ~100 frames/s echoed for the whole run
    assert tel[-1]["rx_rejected"] >= line.echoed * 0.9  # ... and each one rejected (a few in flight)
    assert tel[-1]["rx_replayed"] == 0                  # no host frame was taken for a replay
    assert tel[-1]["state"] == "ready" and np.allclose(tel[-1]["L"], GEOM.home_length, atol=1e-3)


class FaultyLine:
    """A real transport with a fault ``at`` seconds after the first setpoint: a blackout of
    ``blackout`` s (every byte both ways dropped) or ``pause(start)`` called once."""

    def __init__(self, tr, at=1.0, blackout=0.0, pause=None):
        self.tr, self.at, self.blackout, self.pause = tr, at, blackout, pause
        self.t_first = None
        self.paused = False

    def _dark(self):
        if self.t_first is None:
            return False
        dt = time.monotonic() - self.t_first - self.at
        if self.pause is not None and dt >= 0 and not self.paused:
            self.paused = True
            self.pause()
        return 0 <= dt < self.blackout

    def read(self, n=4096):
        data = self.tr.read(n)
        return b"" if self._dark() else data

    def write(self, data):
        if self.t_first is None and any(p.decode(f).type == p.SETPOINT for f in data.split(b"\x00") if f):
            self.t_first = time.monotonic()
        if not self._dark():
            self.tr.write(data)

    def close(self):
        self.tr.close()


def _pause_for(proc, seconds):
    def pause():
        os.kill(proc.pid, signal.SIGSTOP)
        threading.Timer(seconds, os.kill, (proc.pid, signal.SIGCONT)).start()
    return pause


@pytest.mark.parametrize("kind", ["blackout_0.4s", "controller_paused_1s"])
def test_e2e_blackout_or_paused_controller_ends_home_and_says_so(tmp_path, kind):
    # issue: "returned home" was logged with the platform in FAULT 29 mm from home
    from tiltmpc_drivers.run import start_virtual

    proc, dev = start_virtual(seed=5)
    try:
        tr = open_transport(dev)
        line = FaultyLine(tr, blackout=0.4) if kind.startswith("blackout") else FaultyLine(tr, pause=_pause_for(proc, 1.0))
        res = drive(line, make_setpoints(hump(3.0), GEOM, 20.0), GEOM, tmp_path / "log.jsonl", FAST)
        tr.close()
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.kill()
        proc.wait(5)
    recs = read_log(res.log_path)
    tel = [r for r in recs if r["kind"] == "telemetry"]
    texts = [r["text"] for r in recs if r["kind"] == "event"]
    assert res.exit_code != EXIT_OK                    # the run was cut short, and it says why
    # the last telemetry is the truth: the platform did get home, and the log says what happened
    assert tel[-1]["state"] == "ready" and np.allclose(tel[-1]["L"], GEOM.home_length, atol=1e-3)
    # which states the recovery meets depends on when the controller took the queued DISABLE (before
    # or after its watchdog ran out during the pause); the rule holds either way: a FAULT seen is
    # cleared, a RUNNING one disabled, and something was recovered
    seen = {r["state"] for r in tel if r["t"] > res.traj_start_host - recs[0]["host_t0_monotonic"]} \
        if res.traj_start_host else set()
    assert res.recovery, texts
    if "fault" in seen:
        assert any(x.endswith(": clear_fault") for x in texts), texts
    assert any(x.endswith((": clear_fault", ": disable")) for x in texts), texts
    assert res.final_state == "ready" and res.home_distance_m <= 1e-3 and "at home" in res.reason
    assert recs[-1]["controller_final_state"] == "ready"


def _children(pid):
    try:
        return [int(x) for x in open(f"/proc/{pid}/task/{pid}/children").read().split()]
    except OSError:
        return []


def _alive(pid):
    try:
        return open(f"/proc/{pid}/stat").read().split(")")[1].split()[0] != "Z"
    except OSError:
        return False


def test_e2e_virtual_platform_exits_when_its_host_is_killed(tmp_path):
    # issue: kill -9 of a `tiltmpc run --virtual` host left the virtual platform running forever
    import subprocess
    import sys
    from pathlib import Path

    problem = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
    host = subprocess.Popen([sys.executable, "-m", "tiltmpc.cli", "run", str(problem), "--virtual",
                             "--out", str(tmp_path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 300                   # fit + start-up: slow on a loaded machine
        kids = []
        while not kids and time.monotonic() < end and host.poll() is None:
            kids = [k for k in _children(host.pid) if "tiltmpc_drivers.virtual" in open(f"/proc/{k}/cmdline").read()]
            time.sleep(0.05)
        assert kids, "the host never started its virtual platform"
        log = tmp_path / "run_log.jsonl"                # kill it while it drives (not during start-up)
        while time.monotonic() < end and not (log.exists() and '"telemetry"' in log.read_text()):
            time.sleep(0.05)
        assert log.exists(), "the host never started driving"
        host.kill()                                    # SIGKILL: the host runs no cleanup at all
        host.wait(5)
        t_kill = time.monotonic()
        while _alive(kids[0]) and time.monotonic() - t_kill < 10.0:
            time.sleep(0.01)
        gone_after = time.monotonic() - t_kill
    finally:
        host.kill()
        for k in kids:
            if _alive(k):
                os.kill(k, signal.SIGKILL)
    # the child polls its parent every 2 ms service tick (0.25 s measured on a quiet machine); the
    # 5 s bound leaves room for a machine loaded ~15 on 2 cores, where a process exit takes seconds
    assert not _alive(kids[0]) and gone_after < 5.0, gone_after


def test_status_line_shows_state_time_tilt_margin_error_and_late(tmp_path):
    import io
    from tiltmpc_drivers.status import StatusLine

    sp = make_setpoints(hump(), GEOM, 20.0)
    traj = hump()
    t = traj.t
    a_ref = 9.80665 * np.sin(traj.theta)           # what a static-tilt cue would be
    out = io.StringIO()
    line = StatusLine(t, a_ref, "roll", GEOM, float(t[-1]), lambda tt: float(np.interp(tt, t, traj.theta)),
                      stream=out, enabled=True)
    c, clk, tr = sim()
    res = drive(tr, sp, GEOM, tmp_path / "l.jsonl", FAST, clock=clk, on_send=line.update)
    line.close()
    assert res.exit_code == EXIT_OK
    shown = out.getvalue().split("\r")[1:]
    assert 5 <= len(shown) <= 5 * 6                   # throttled to 5 Hz over a few seconds
    mid = [s for s in shown if "trajectory" in s]
    assert mid and all(s.split()[0] in p.STATES for s in shown)
    last = mid[-1]
    assert "stroke margin" in last and " mm" in last and "error rms" in last and "late 0" in last
    tilt = float(last.split("tilt")[1].split("deg")[0])
    assert 0.0 <= tilt <= np.degrees(0.06) + 0.1       # the hump's commanded tilt, in degrees
    assert out.getvalue().endswith("\n")
    # not a terminal: silent
    quiet = io.StringIO()
    assert not StatusLine(t, a_ref, "roll", GEOM, 1.0, lambda tt: 0.0, stream=quiet).enabled


def test_session_taken_over_mid_run_is_a_lost_link(tmp_path):
    # PROTOCOL.md §1.1 step 5: a controller nonce that changes under the host (another host reset the
    # session, or the controller restarted) ends the run as a lost link: the host stops sending (its
    # frames, with the old nonce, would be rejected) and the controller's watchdog stops the legs
    c, clk, tr = sim()
    clk.add_hook(lambda: clk.now() >= 1.0 and c.dec.nonces.k == 1 and c.dec.nonces.advance())
    res = drive(tr, make_setpoints(hump(3.0), GEOM, 20.0), GEOM, tmp_path / "l.jsonl", FAST, clock=clk)
    assert res.exit_code == EXIT_LINK_LOST and "controller session changed" in res.reason, res.reason
    c.advance_to(clk.now() + 0.3)                       # the host is silent: within its validity + braking
    assert c.state == p.FAULT and c.faults & p.F_WATCHDOG and np.all(c.v == 0)
    assert any(r["kind"] == "event" and r["text"].startswith("session open") for r in read_log(res.log_path))


def test_realtime_priority_is_restored_or_refused_cleanly(monkeypatch):
    """``tiltmpc run --realtime``: SCHED_FIFO inside the block, the old policy after it; where the
    system refuses it the run goes on and says why."""
    import os
    from tiltmpc_drivers.realtime import realtime_priority

    with realtime_priority(False) as st:
        assert st.summary() == {"realtime_priority": False, "realtime_priority_note": "not requested"}
    if hasattr(os, "sched_setscheduler"):
        before = os.sched_getscheduler(0)
        with realtime_priority(True) as st:
            inside = os.sched_getscheduler(0)
        assert os.sched_getscheduler(0) == before
        assert (inside == os.SCHED_FIFO) == st.granted
        def refuse(*_):
            raise PermissionError(1, "Operation not permitted")
        monkeypatch.setattr(os, "sched_setscheduler", refuse)
        with realtime_priority(True) as st:
            pass
        assert not st.granted and "refused" in st.reason and "default scheduling" in st.reason


def test_homing_dropped_to_idle_by_the_link_timer_is_asked_again(tmp_path):
    # a host starved past the 0.5 s link timer just as homing ends (a blackout here, on the
    # simulated clock; homing from parked ends at ~2.25 s): READY without frames parks the legs
    # and drops to IDLE (PROTOCOL.md sec. 3); the host sends HOME again and the run completes
    # instead of timing out in IDLE (seen on a real pty at load ~7 on 2 cores)
    parked = Controller(VirtualConfig(start_at_home=False, accel=AccelerometerModel(seed=1)))
    c, tr, res = run_sim(make_setpoints(hump(), GEOM, 20.0), tmp_path / "l.jsonl",
                         replace(FAST, home_timeout=8.0), c=parked, blackouts=[(2.2, 2.9)])
    texts = [r["text"] for r in read_log(res.log_path) if r["kind"] == "event"]
    assert any("HOME sent again" in t for t in texts), texts
    assert res.exit_code == EXIT_OK, res.reason
    assert c.state == p.READY and np.allclose(c.L, GEOM.home_length, atol=1e-3)


def test_second_host_on_a_port_is_refused_and_the_first_run_goes_on(tmp_path, capsys):
    # adversarial finding: a second `tiltmpc run --port` on the port of an active run opened it too;
    # the two read each other's telemetry, the first lost its link mid-trajectory and the platform
    # stopped on a watchdog fault 30 mm from home.  The port is exclusive now: the second run is an
    # error before it sends anything, the first completes at home.
    from pathlib import Path
    from tiltmpc.cli import main
    from tiltmpc_drivers.run import start_virtual

    proc, dev = start_virtual(seed=4)
    log = tmp_path / "a.jsonl"
    out = {}

    def first():
        tr = open_transport(dev)
        try:
            out["res"] = drive(tr, make_setpoints(hump(3.0), GEOM, 20.0), GEOM, log, FAST)
        finally:
            tr.close()

    th = threading.Thread(target=first)
    th.start()
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not (log.exists() and '"phase": "trajectory"' in log.read_text()):
            time.sleep(0.02)
        exp1 = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
        code = main(["run", str(exp1), "--port", dev, "--yes", "--quiet", "--out", str(tmp_path / "b")])
        err = capsys.readouterr().err
        th.join(60)
    finally:
        proc.kill()
        proc.wait(5)
    assert code != 0 and "in use by another program" in err, err
    assert not (tmp_path / "b" / "run_log.jsonl").exists() or \
        not any(r["kind"] == "setpoint" for r in read_log(tmp_path / "b" / "run_log.jsonl"))
    assert out["res"].exit_code == EXIT_OK, out["res"].reason


def test_run_into_a_folder_in_use_is_refused_before_anything_starts(tmp_path, capsys):
    # adversarial finding: a second `tiltmpc run` into the --out of an active one truncated its
    # run_log.jsonl; the first then crashed reading its own log and left no run_summary.json.  A run
    # holds the folder's lock (as solve and batch do): the second is refused before any controller
    # starts, and the folder is left as the first has it.
    from pathlib import Path
    from tiltmpc.cli import main
    from tiltmpc.io.outdir import FolderLock

    exp1 = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
    folder = tmp_path / "busy"
    folder.mkdir()
    (folder / "run_log.jsonl").write_text('{"kind": "header"}\n')
    with FolderLock(folder, "tiltmpc run", remove=True):
        code = main(["run", str(exp1), "--virtual", "--quiet", "--out", str(folder)])
    err = capsys.readouterr().err
    assert code != 0 and "is in use by another tiltmpc run" in err, err
    assert (folder / "run_log.jsonl").read_text() == '{"kind": "header"}\n'
    assert not (folder / "run_summary.json").exists()


def test_run_on_the_virtual_platform_with_a_platform_of_ones_own(tmp_path, capsys):
    # new-user report: the virtual platform was handed the platform's name, so every platform not
    # shipped with the package (a lab's own file, a problem's inline [platform] table) crashed the
    # child ("platform 'custom' not found").  It now gets the platform itself (run_platform.toml);
    # a home 40 mm higher and a longer stroke than the thesis platform's: homed and run to the end
    import tomllib
    from pathlib import Path
    from tiltmpc.cli import main
    from tiltmpc.model.platform_file import platform_from_dict
    from tiltmpc.problem_file import load_problem

    root = Path(__file__).resolve().parent.parent
    prob = tmp_path / "exp1_mylab.toml"
    prob.write_text((root / "problems/thesis/exp1_benchmark.toml").read_text()
                    .replace('platform = "thesis_6upu"\n', "")
                    + '\n[platform]\nname = "mylab"\nhome_height_m = 0.80\nstroke_m = 0.25\n')
    assert main(["run", str(prob), "--virtual", "--quiet", "--noise-free", "--out", str(tmp_path / "o")]) == 0, \
        capsys.readouterr().err
    written = platform_from_dict(tomllib.loads((tmp_path / "o" / "run_platform.toml").read_text()), "run_platform")
    assert written == load_problem(prob).platform and written.name == "mylab"
    summary = json.loads((tmp_path / "o" / "run_summary.json").read_text())
    assert summary["exit_code"] == 0 and summary["final_home_distance_mm"] < 1.0
    assert summary["platform"] == "mylab" and summary["fit_cue_model"] == "rigid-body"


def test_run_cue_model_names():
    # `rigid-body` (solve's and the problem files' name) is accepted by run as its `physical`
    from pathlib import Path
    from tiltmpc_drivers.run import fit_problem
    from tiltmpc.problem_file import load_problem
    pr = load_problem(Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml")
    assert pr.settings.cue_model == "eq4"
    assert fit_problem(pr, "rigid-body") == fit_problem(pr, "physical")
    assert fit_problem(pr, "physical").settings.cue_model == "rigid-body" and fit_problem(pr, "eq4") == pr


def test_return_home_starts_from_the_legs_acceleration(tmp_path):
    # adversarial finding: the return home after an abort started from the last velocity at zero
    # acceleration, so the stream's acceleration dropped to 0 in one period: 4.07 m/s^3 of leg jerk
    # from 0.21 m/s^2 (the platform's cap is 4).  It starts from the last velocity and acceleration
    # now (the velocity half a period on: a setpoint's rate is its period's mean): the junction's
    # jerk is the return home's own (move_jerk 1 m/s^3), here 4.2 -> 0.17 m/s^3
    cfg = DriverConfig()
    sp = make_setpoints(hump(1.2, 0.06), GEOM, 20.0)
    c, tr, res = run_sim(sp, tmp_path / "l.jsonl", cfg=cfg, stop_at=1.3)
    recs = [r for r in read_log(res.log_path) if r["kind"] == "setpoint"]
    V, phases = np.array([r["v"] for r in recs]), [r["phase"] for r in recs]
    k = phases.index("return_home")
    assert 0 < phases.count("trajectory") < len(sp)
    A = np.diff(V, axis=0) * 20.0
    assert np.max(np.abs(A[k - 2])) > 0.2             # aborted while the legs accelerated
    junction_jerk = np.max(np.abs(A[k - 1] - A[k - 2])) * 20.0
    assert junction_jerk <= cfg.move_jerk * 1.05, junction_jerk
    assert res.exit_code == EXIT_ABORTED and np.allclose(c.L, GEOM.home_length, atol=1e-3)


def test_return_home_from_any_abort_instant_gets_home(tmp_path):
    # review finding: starting the return home from the legs' acceleration alone, a plan after an
    # abort near the speed cap passed it (0.103 m/s > 0.1: refused, the controller left running 25-35 mm
    # from home, then the watchdog): 7 of 32 instants of this hump.  The accelerated start is kept
    # only where it is no worse than the start from zero acceleration; every instant gets home
    cfg = DriverConfig()
    sp = make_setpoints(hump(1.6, 0.16), GEOM, 20.0)        # 0.097 m/s, 0.38 m/s^2, 3.6 m/s^3: all inside
    for k, stop_at in enumerate(np.arange(0.9, 2.5, 0.1)):
        c, tr, res = run_sim(sp, tmp_path / f"l{k}.jsonl", cfg=cfg, stop_at=float(stop_at))
        assert c.state == p.READY and np.allclose(c.L, GEOM.home_length, atol=1e-3), (stop_at, res.reason)
        V = np.array([r["v"] for r in read_log(res.log_path) if r["kind"] == "setpoint"])
        assert np.max(np.abs(V)) <= GEOM.max_leg_speed


def test_a_platform_file_that_does_not_match_the_controller_is_said_so(tmp_path):
    # new-user report: a run with a platform file 317 mm off the controller's home waited 15 s for
    # READY "at home", then retried HOME four times, and said "controller did not reach READY
    # (state ready)".  The controller homes its six legs to one length: READY there after HOMING is
    # the other platform's home, said at once, and the end of the run leaves it there
    from tiltmpc.model.platform_file import load_platform
    host_geom = replace(load_platform(), home_height=0.80)          # the lab's file; the controller is the thesis'
    c = Controller(VirtualConfig(start_at_home=False, accel=AccelerometerModel(seed=1)))
    c2, clk, tr = sim(c)
    t = make_setpoints(hump(), host_geom, 20.0)
    res = drive(tr, t, host_geom, tmp_path / "l.jsonl", DriverConfig(home_timeout=15.0), clock=clk)
    assert res.exit_code != EXIT_OK
    assert "does not describe this controller's platform" in res.reason, res.reason
    assert clk.now() < 15.0                           # said when homed, not after the timeout
    events = [r["text"] for r in read_log(res.log_path) if r["kind"] == "event"]
    assert not any(e.startswith("recovery") for e in events), events
    assert c.state == p.READY and np.allclose(c.L, GEOM.home_length, atol=1e-3)


def _swallowing(real):
    """``real`` (a fit) inside a library that catches the Ctrl-C pressed during it, as CasADi's
    Ipopt callbacks do: the interrupt is printed away and a result comes back."""
    def fit(*args, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            # until the handler has run: delivered to another thread (earlier tests leave some), it runs
            # when the main thread next checks, which a 50 ms sleep on a loaded machine did not always wait for
            end = time.monotonic() + 10.0
            while time.monotonic() < end:
                time.sleep(0.01)
            raise AssertionError(f"SIGINT was not delivered within 10 s (handler {signal.getsignal(signal.SIGINT)!r}, "
                                 f"blocked {signal.pthread_sigmask(signal.SIG_BLOCK, [])!r})")
        except KeyboardInterrupt:
            pass
        return real(*args, **kwargs)
    return fit


def test_ctrl_c_during_the_fit_is_not_swallowed(tmp_path, monkeypatch, capsys):
    # new-user recheck: Ctrl-C during the pose free form's Ipopt was swallowed by CasADi; `run` went on
    # and moved the platform ("completed"), `solve` wrote its result.  Both stop, nothing moves or is written
    from pathlib import Path
    import tiltmpc_drivers.run as run
    from tiltmpc.cli import main
    exp1 = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
    # a suite started in the background by a shell without job control inherits SIGINT ignored (POSIX),
    # and where it is ignored nothing is recorded (as in a batch's workers): a terminal's default here
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _ctrl_c_in_run_and_solve(tmp_path, monkeypatch, capsys, exp1, run, main)
    finally:
        signal.signal(signal.SIGINT, previous)


def _ctrl_c_in_run_and_solve(tmp_path, monkeypatch, capsys, exp1, run, main):
    import tiltmpc.solution
    monkeypatch.setattr(run, "solve", _swallowing(run.solve))
    code = main(["run", str(exp1), "--virtual", "--quiet", "--out", str(tmp_path / "r")])
    assert code == 130 and not (tmp_path / "r" / "run_log.jsonl").exists(), capsys.readouterr().err
    monkeypatch.setattr(tiltmpc.solution, "solve", _swallowing(tiltmpc.solution.solve))
    code = main(["solve", str(exp1), "--method", "baseline", "--out", str(tmp_path / "s"), "--quiet"])
    assert code == 130 and not (tmp_path / "s" / "summary.json").exists()


def test_the_virtual_platform_starts_beside_a_folder_named_tiltmpc(tmp_path, monkeypatch):
    # new-user recheck: from the folder that holds a clone named `tiltmpc`, the child `python -m
    # tiltmpc_drivers.virtual` imported that folder as a namespace package and crashed ("the virtual
    # platform did not report its device path"); the child no longer puts the current folder on its path
    from tiltmpc_drivers.run import start_virtual
    (tmp_path / "tiltmpc").mkdir()
    monkeypatch.chdir(tmp_path)
    proc, dev = start_virtual(seed=1)
    try:
        assert dev.startswith("/dev/")
    finally:
        proc.kill()
        proc.wait(5)


def test_e2e_a_setpoint_the_virtual_controller_refuses_aborts_and_returns_home(tmp_path):
    from e2e_checks import refused_stream_returns_home
    from tiltmpc.model.platform_file import platform_toml
    from tiltmpc_drivers.run import start_virtual

    def start(geometry):
        f = tmp_path / "ctrl.toml"
        f.write_text(platform_toml(geometry))
        return start_virtual(seed=6, platform=str(f))
    refused_stream_returns_home(start, tmp_path)


def test_e2e_a_refusal_heard_after_the_trajectory_still_disables_and_homes(tmp_path):
    from e2e_checks import refused_stream_returns_home
    from tiltmpc.model.platform_file import platform_toml
    from tiltmpc_drivers.run import start_virtual

    def start(geometry):
        f = tmp_path / "ctrl.toml"
        f.write_text(platform_toml(geometry))
        return start_virtual(seed=7, platform=str(f))
    refused_stream_returns_home(start, tmp_path, late=True)


def test_a_return_home_at_speed_near_a_cone_bound_tilt_keeps_the_joints_inside():
    # review: aborted at 17 deg moving 10 deg/s on a rig whose 50 deg cones end the roll at ~18 deg, the
    # return home braking at the move's soft caps (0.2 m/s^2) carried a joint to 51.3 deg; it brakes at
    # the platform's own leg caps where the soft plan would pass the cones
    import math
    from tiltmpc.model.geometry import forward_kinematics_batch
    from tiltmpc_drivers.homing import home_plan
    from test_execution import _cone_bound_rig
    rig = _cone_bound_rig()
    th, w = math.radians(17.0), math.radians(10.0)
    L0 = rig.leg_lengths_tilt(th)[0]
    v0 = (rig.leg_lengths_tilt(th + 1e-6)[0] - L0) / 1e-6 * w
    tg, _ = home_plan(L0, np.full(6, rig.home_length), 20.0, rig, DriverConfig(), v0, np.zeros(6))
    n = len(tg)
    Tp, Rp = forward_kinematics_batch(rig, tg, np.broadcast_to(rig.home_translation, (n, 3)),
                                      np.broadcast_to(np.eye(3), (n, 3, 3)), tol=1e-9)[:2]
    base, top = rig.cone_angles(Tp, Rp)
    assert max(base.max(), top.max()) <= rig.max_cone_angle + 1e-9
    assert np.allclose(tg[-1], rig.home_length, atol=1e-6)
