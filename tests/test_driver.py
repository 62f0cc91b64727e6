"""drivers.driver against the fake transport (real clock, in-memory link) and faults."""
import json
import threading

import numpy as np
import pytest

from drivers import protocol as p
from drivers.driver import EXIT_ABORTED, EXIT_FAULT, EXIT_LINK_LOST, EXIT_OK, DriverConfig, drive
from drivers.transport import FakeTransport, TransportError, open_transport
from drivers.virtual import AccelerometerModel, Controller, VirtualConfig
from tiltmpc.cue import TiltTrajectory
from tiltmpc.geometry import PlatformGeometry
from tiltmpc.setpoints import Setpoints, make_setpoints

GEOM = PlatformGeometry()
FAST = DriverConfig(move_speed=0.08, move_accel=0.8, move_jerk=8.0, home_timeout=3.0)


def hump(duration=1.5, peak=0.06):
    t = np.arange(0, duration + 1e-9, 0.01)
    th = peak * np.sin(np.pi * t / duration) ** 2
    om = np.gradient(th, t)
    return TiltTrajectory(t, th, om, np.gradient(om, t))


def controller(watchdog_max: float = 0.15):
    return Controller(VirtualConfig(start_at_home=True, accel=AccelerometerModel(seed=1),
                                    watchdog_max=watchdog_max))


# tests of the host's own behaviour (not of the controller watchdog) give the emulated controller a
# 0.5 s setpoint validity, so a scheduling stall of the test process cannot fault it mid-test
LENIENT = 0.5


def frames_written(raw):
    return [p.decode(f) for f in bytes(raw).split(b"\x00") if f]


def read_log(path):
    return [json.loads(line) for line in open(path)]


def test_complete_run_and_log(tmp_path):
    c = controller(LENIENT)
    tr = FakeTransport(c)
    sp = make_setpoints(hump(), GEOM, 20.0)
    res = drive(tr, sp, GEOM, tmp_path / "log.jsonl", FAST)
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
    # functional bound only (a loaded CI machine can delay a thread); the 2 ms p99 target is
    # measured in benchmarks/bench_driver.py
    assert np.median(res.lateness_s) < 0.005 and np.percentile(res.lateness_s, 99) < 0.05


def test_out_of_stroke_setpoint_never_sent(tmp_path):
    c = controller(LENIENT)
    tr = FakeTransport(c)
    sp = make_setpoints(hump(), GEOM, 20.0)
    bad_L = sp.lengths.copy()
    bad_L[10, 4] = GEOM.leg_max + 0.005          # one target 5 mm beyond the stroke
    bad = Setpoints(sp.t, bad_L, sp.velocities, sp.rate_hz, sp.platform)
    res = drive(tr, bad, GEOM, tmp_path / "log.jsonl", FAST)
    assert res.exit_code == EXIT_ABORTED and "leg 5" in res.reason and "stroke" in res.reason
    assert not [f for f in frames_written(tr.written) if f.type == p.SETPOINT]
    assert read_log(res.log_path)[-1]["kind"] == "summary"


def test_port_disappears_mid_run(tmp_path):
    c = controller()
    tr = FakeTransport(c, fail_at=1.0)
    res = drive(tr, make_setpoints(hump(), GEOM, 20.0), GEOM, tmp_path / "log.jsonl", FAST)
    assert res.exit_code == EXIT_LINK_LOST and "link lost" in res.reason
    recs = read_log(res.log_path)
    assert recs[-1]["kind"] == "summary" and recs[-1]["exit_code"] == EXIT_LINK_LOST
    assert any(r["kind"] == "event" and "link lost" in r["text"] for r in recs)


def test_interrupt_returns_home(tmp_path):
    c = controller(LENIENT)
    stop = threading.Event()
    threading.Timer(1.0, stop.set).start()       # Ctrl-C / SIGTERM handler sets this event
    res = drive(FakeTransport(c), make_setpoints(hump(3.0), GEOM, 20.0), GEOM, tmp_path / "l.jsonl", FAST, stop)
    assert res.exit_code == EXIT_ABORTED and res.reason == "interrupted"
    assert c.state == p.READY and np.allclose(c.L, GEOM.home_length, atol=1e-3)


def test_telemetry_loss_returns_home_blind(tmp_path):
    c = controller()
    tr = FakeTransport(c, mute_controller_after=1.2)
    res = drive(tr, make_setpoints(hump(3.0), GEOM, 20.0), GEOM, tmp_path / "l.jsonl", FAST)
    assert res.exit_code == EXIT_ABORTED and res.reason.startswith("telemetry lost")
    phases = [r.get("phase") for r in read_log(res.log_path) if r["kind"] == "setpoint"]
    assert phases[-1] == "return_home"
    assert np.allclose(c.L, GEOM.home_length, atol=1e-3)      # the controller did get home


def test_host_silence_trips_controller_watchdog(tmp_path):
    c = controller()
    tr = FakeTransport(c, drop_host_after=1.2)
    res = drive(tr, make_setpoints(hump(3.0), GEOM, 20.0), GEOM, tmp_path / "l.jsonl",
                DriverConfig(move_speed=0.08, move_accel=0.8, move_jerk=8.0, home_timeout=0.5))
    assert res.exit_code == EXIT_FAULT and "watchdog" in res.reason
    assert c.faults & p.F_WATCHDOG and np.all(c.v == 0)


def test_open_missing_port_raises_transport_error():
    with pytest.raises(TransportError, match="cannot open port"):
        open_transport("/dev/does-not-exist-tiltmpc")


def test_loop_url_roundtrip():
    tr = open_transport("loop://")
    frame = p.encode(p.Heartbeat(), seq=1)
    tr.write(frame)
    assert tr.read() == frame
    tr.close()


# -- through a real pty, the virtual platform in its own process ---------------------------
def test_e2e_exp1_on_virtual_platform_pty(tmp_path):
    # thesis Table II.2: measured 0.3E-2 g RMS after the 1 Hz low-pass on the real platform
    from pathlib import Path
    from drivers.run import execute
    from tiltmpc.problem import load_problem

    path = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
    res = execute(load_problem(path), tmp_path, virtual=True)
    s = json.loads((tmp_path / "run_summary.json").read_text())
    assert res.drive.exit_code == EXIT_OK, res.drive.reason
    assert s["rms_error_g_lowpass"] <= 0.3e-2
    assert s["rms_error_g_raw"] >= s["rms_error_g_lowpass"]          # noise + 18 mg digits removed by LP
    assert s["max_abs_error_g_lowpass"] <= s["max_abs_error_g_raw"]
    assert s["counters"]["telemetry_lost"] == 0 and s["counters"]["naks"] == 0
    assert (tmp_path / "run_log.jsonl").exists() and (tmp_path / "run_plot.png").exists()


def test_pty_vanishes_mid_run(tmp_path):
    # the virtual platform process is killed 1 s into streaming: the pty goes away under the driver
    from drivers.run import start_virtual

    proc, dev = start_virtual(seed=3)
    try:
        tr = open_transport(dev)
        threading.Timer(3.5, proc.kill).start()          # homing takes ~2 s, then 1.5 s of streaming
        res = drive(tr, make_setpoints(hump(4.0), GEOM, 20.0), GEOM, tmp_path / "log.jsonl", FAST)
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
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    res = drive(FakeTransport(c), make_setpoints(hump(3.0), GEOM, 20.0), GEOM, tmp_path / "l.jsonl", FAST, stop)
    assert res.exit_code == EXIT_ABORTED and res.reason == "interrupted"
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
    from drivers.run import start_virtual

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
    assert res.exit_code == EXIT_OK, res.reason
    tel = [r for r in read_log(res.log_path) if r["kind"] == "telemetry"]
    assert line.echoed > 100                            # ~100 frames/s echoed for the whole run
    assert tel[-1]["rx_rejected"] >= line.echoed * 0.9  # ... and each one rejected (a few in flight)
    assert tel[-1]["rx_replayed"] == 0                  # no host frame was taken for a replay
    assert tel[-1]["state"] == "ready" and np.allclose(tel[-1]["L"], GEOM.home_length, atol=1e-3)
