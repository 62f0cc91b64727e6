"""Live input (drivers.outsim, drivers.live_input, drivers.replay): decoding, packet-time handling,
stale washout, and live runs fed over loopback UDP."""
import json
import math
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tiltmpc_drivers import protocol as p
from tiltmpc_drivers.driver import EXIT_OK, DriverConfig, drive
from tiltmpc_drivers.live_input import LiveInputConfig, LiveInputFeed, open_input
from tiltmpc_drivers.live_mpc import LiveMpcConfig, build_live
from tiltmpc_drivers.outsim import OSO_HEADER, OSO_MAIN, OSO_TIME, PacketError, car_specific_force, decode_lines, decode_outsim, encode_line, encode_outsim, parse_url
from tiltmpc_drivers.replay import Track, line_packets, load_track, outsim_packets, send
from tiltmpc_drivers.transport import FakeTransport
from tiltmpc_drivers.virtual import AccelerometerModel, Controller, VirtualConfig
from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError
from tiltmpc.methods.mpc_qp import config_from_problem
from tiltmpc.methods.mpc import preview_window
from tiltmpc.problem_file import load_problem
from tiltmpc.signals.csv_signal import load_csv

ROOT = Path(__file__).resolve().parent.parent
EXP2 = ROOT / "problems" / "thesis" / "exp2_roundabout.toml"
FAST = DriverConfig(move_speed=0.08, move_accel=0.8, move_jerk=8.0, home_timeout=3.0)
# real-clock runs test the input path, not the timing: a loaded 2-core machine may delay ticks, so
# misses (which follow the previous plan) are allowed longer before the run is aborted
TOLERANT = LiveMpcConfig(budget_fraction=2.0, solver_fraction=0.5, max_misses=40)
SLACK = DriverConfig(move_speed=0.08, move_accel=0.8, move_jerk=8.0, valid_periods=10.0,
                     telemetry_timeout=1.0)      # longer host watchdog; the controller caps validity itself


def circle_packet(t, v, R, left=True, **kw):
    """OutSim of a car on a circle of radius R [m] at speed v [m/s], built from the kinematics alone:
    position R (cos phi, sin phi), phi = +-v t / R; the velocity is tangent, the acceleration v^2/R
    toward the centre (world frame, gravity not included, as LFS sends it)."""
    s = 1.0 if left else -1.0
    phi = s * v * t / R
    pos = R * np.array([math.cos(phi), math.sin(phi), 0.0])
    vel = s * v * np.array([-math.sin(phi), math.cos(phi), 0.0])
    acc = -v * v / R * np.array([math.cos(phi), math.sin(phi), 0.0])
    heading = math.atan2(-vel[0], vel[1])          # LFS: heading h faces (-sin h, cos h)
    return encode_outsim(int(round(t * 1000)), acc, heading=heading, vel=vel, pos=pos, **kw)


# -- decoding -----------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["pack", "pack+id", "lfst+id", "lfst"])
def test_steady_left_turn_reads_plus_v2_over_r(fmt):
    # reference: a_lat = v^2 / R toward the centre, i.e. +y (left, ISO 8855) in a left turn
    v, R = 50 / 3.6, 40.0
    kw = {"pack": {}, "pack+id": {"ident": 7}, "lfst+id": {"header": True, "ident": 7},
          "lfst": {"header": True}}[fmt]
    opts = OSO_HEADER | OSO_TIME | OSO_MAIN if fmt == "lfst" else None
    for t in np.linspace(0.0, 2 * math.pi * R / v, 13):          # every heading of the circle
        r = decode_outsim(circle_packet(t, v, R, **kw), opts)
        assert r.a_lat == pytest.approx(v * v / R, rel=1e-5)
        assert abs(r.a_long) < 1e-5 * v * v / R
        assert r.t == pytest.approx(round(t * 1000) / 1000)
        right = decode_outsim(circle_packet(t, v, R, left=False, **kw), opts)
        assert right.a_lat == pytest.approx(-v * v / R, rel=1e-5)
    assert len(circle_packet(0, v, R)) == 64 and len(circle_packet(0, v, R, ident=1)) == 68


def test_braking_and_gravity_in_the_car_frame():
    # braking at 6 m/s^2 with heading 1 rad: a_long = -6; a car at rest rolled by 0.1 rad reads
    # g sin(0.1) toward its raised (left) side, the tilt-coordination principle
    h = 1.0
    fwd = np.array([-math.sin(h), math.cos(h), 0.0])
    lat, lon = car_specific_force(-6.0 * fwd, h, 0.0, 0.0)
    assert lon == pytest.approx(-6.0) and abs(lat) < 1e-12
    lat, lon = car_specific_force(np.zeros(3), 0.3, 0.0, 0.1)
    assert lat == pytest.approx(G * math.sin(0.1)) and abs(lon) < 1e-12
    lat, _ = car_specific_force(np.array([0.0, 0.0, G]), 0.3, 0.0, 0.1, gravity_included=True)
    assert lat == pytest.approx(G * math.sin(0.1))


def test_malformed_packets_are_errors_and_lines_parse():
    good = circle_packet(0.5, 10.0, 20.0)
    for bad in (b"", b"abc", good[:40], good + b"\x00" * 9, b"LFST" + good[:20]):
        with pytest.raises(PacketError):
            decode_outsim(bad)
    nan = bytearray(good)
    nan[28:32] = struct.pack("<f", float("nan"))          # Accel.x
    with pytest.raises(PacketError):
        decode_outsim(bytes(nan))
    huge = bytearray(good)
    huge[16:20] = struct.pack("<f", 1e30)                 # Heading: no angle (adversarial pass)
    with pytest.raises(PacketError, match="angle"):
        decode_outsim(bytes(huge))
    rs, bad = decode_lines(b"0.10,1.5\n0.11,1.6,-0.2\nfoo\n0.12,nan\n1,2,3,4\n\n")
    assert [(r.t, r.a_lat) for r in rs] == [(0.10, 1.5), (0.11, 1.6)] and math.isnan(rs[0].a_long)
    assert rs[1].a_long == -0.2 and bad == 3
    assert decode_lines(encode_line(1.25, -0.5, 0.25))[0][0].a_long == 0.25
    assert decode_lines(b"\xff\xfe")[1] == 1
    # past any car's 20 g (a unit or sensor fault, which a problem file is refused for): malformed
    rs, bad = decode_lines(b"0.1,196.0\n0.2,197.0\n0.3,1.0,-197.0\n")
    assert [r.a_lat for r in rs] == [196.0] and bad == 2
    with pytest.raises(PacketError, match="exceeds any car's 20 g"):
        decode_outsim(circle_packet(0.5, 45.0, 10.0))                     # v^2 / R = 202.5 m/s^2
    assert decode_outsim(circle_packet(0.5, 44.0, 10.0)).a_lat == pytest.approx(193.6, rel=1e-6)
    with pytest.raises(ProblemError, match="outsim://HOST:PORT"):
        parse_url("tcp://127.0.0.1:4")
    with pytest.raises(ProblemError, match="port"):
        parse_url("outsim://127.0.0.1")
    for odd in ("udp://user@127.0.0.1:4001", "udp://127.0.0.1:4001/path", "outsim://127.0.0.1:4001#x"):
        with pytest.raises(ProblemError, match="has no user, path or fragment"):
            parse_url(odd)
    assert parse_url("outsim://127.0.0.1:4123?opts=d&gravity=included")[3] == {"opts": 0xD, "gravity_included": True}


def test_replay_packets_reproduce_the_signal():
    # the synthesised car's OutSim packets decode back to the signal sent (float32 precision)
    tr = load_track(EXP2, rate_hz=50.0)
    pk = outsim_packets(tr, speed=15.0, header=True, ident=3)
    back = np.array([decode_outsim(x).a_lat for x in pk])
    np.testing.assert_allclose(back, tr.a_lat, atol=1e-5)
    assert [decode_outsim(x).t for x in pk[:3]] == [0.0, 0.02, 0.04]


# -- packet time, staleness (simulated clock) ----------------------------------------------
class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def line(t, a):
    return encode_line(t, a)


def test_buffer_orders_by_packet_time():
    clk = Clock()
    f = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=clk)
    for t in (20.00, 20.01, 20.03, 20.02, 20.03, 20.04):     # 20.02 late, 20.03 twice
        f.ingest(line(t, t - 20), clk.now)
        clk.now += 0.01
    f.ingest(b"garbage,,", clk.now)
    f.ingest(line(5.0, 1.0), clk.now)       # 15 s in the past while live: older than the 12 s history
    b = f.buf
    np.testing.assert_allclose(b.t, [20.0, 20.01, 20.02, 20.03, 20.04])
    np.testing.assert_allclose(b.a, b.t - 20, atol=1e-12)
    c = b.counts
    assert (c["accepted"], c["reordered"], c["duplicate"], c["malformed"]) == (4, 1, 1, 1)
    assert c["old"] == 1 and c["restarts"] == 0
    # a restart of the sender's clock after the input went stale starts a new session
    clk.now += 1.0
    f.ingest(line(0.0, 2.0), clk.now)
    assert b.counts["restarts"] == 1 and b.t.tolist() == [0.0] and b.sessions == 2


def test_stale_input_washes_out_and_resumes_then_ends():
    clk = Clock()
    cfg = LiveInputConfig(stale_s=0.2, end_after_s=1.0, wait_s=2.0)
    f = LiveInputFeed("udp", "roll", cfg, clock=clk)
    pr = load_problem(EXP2)
    mc = config_from_problem(replace(pr, settings=replace(pr.settings, mpc_preview="none")), rate_hz=20.0)
    assert f.poll() == "waiting" and not f.finished
    for k in range(30):
        f.ingest(line(k * 0.01, 1.0 + 0.1 * k * 0.01), clk.now)
        clk.now += 0.01
    w = f.window(0.0, mc)
    assert f.state == "live"
    # the window is the predictor run on what was received, at the sender time now
    np.testing.assert_allclose(w, preview_window(f.buf.t, f.buf.a, clk.now - f.buf.offset, mc))
    clk.now += 0.25
    np.testing.assert_array_equal(f.window(0.0, mc), np.zeros(mc.steps))
    assert f.state == "stale" and f.stale_episodes == 1 and not f.finished
    f.ingest(line(0.6, 1.2), clk.now)                    # input returns
    assert f.poll() == "live"
    clk.now += 1.1
    assert f.poll() == "stale" and f.finished and "input ended" in f.end_reason
    never = LiveInputFeed("outsim", "roll", cfg, clock=clk)
    clk.now += 2.5
    assert never.poll() == "waiting" and never.finished and "no input" in never.end_reason


def _ticks_on_simulated_clock(packets_at, n_ticks, cfg=LiveInputConfig(stale_s=0.2, end_after_s=5.0)):
    """Run the live MPC tick by tick on a simulated clock; ``packets_at(k)`` -> datagrams arriving in
    tick k's period."""
    from tiltmpc_drivers.run import fit_problem
    clk = Clock()
    pr = fit_problem(load_problem(EXP2), "physical")       # what `tiltmpc run` fits: a = g sin - h theta''
    pr = replace(pr, settings=replace(pr.settings, mpc_preview="none"))
    feed = LiveInputFeed("outsim", "roll", cfg, clock=clk)
    # simulated clock: no OSQP wall-time limit and no miss budget, so a loaded machine changes nothing
    live = build_live(pr, feed=feed, max_s=n_ticks / 20, mpc_config=config_from_problem(pr, rate_hz=20.0))
    live.budget_s = math.inf
    for k in range(n_ticks):
        for data in packets_at(k):
            feed.ingest(data, clk.now)
        tg, v, _ = live.tick(k)
        assert np.all(tg >= pr.platform.leg_min) and np.all(tg <= pr.platform.leg_max)
        clk.now += 0.05
    return live, feed, pr


def test_sender_stopping_washes_the_tilt_out_within_the_caps():
    tr = Track(np.arange(0, 12, 0.01), np.full(1200, 0.15 * G), np.zeros(1200))   # a sustained 0.15 g turn
    pk = outsim_packets(tr)
    # the sender stops at 4 s and comes back at 8 s (its clock ran on: the same session)
    live, feed, pr = _ticks_on_simulated_clock(lambda k: pk[5 * k:5 * k + 5] if k < 80 or k >= 160 else [], 230)
    th = np.array(live.starts)[:, 0]
    assert th[79] > 0.6 * math.asin(0.15)                 # it followed the turn
    assert abs(th[159]) < 2e-3                            # came home once the sender stopped
    assert th[-1] > 0.6 * math.asin(0.15)                 # and follows again when it is back
    traj = live.trajectory(np.arange(0, 11.5, 0.01), pr.r)
    assert np.max(np.abs(traj.omega)) <= pr.limits.max_rate * (1 + 1e-6)
    assert np.max(np.abs(traj.alpha)) <= pr.limits.max_accel * (1 + 1e-6)
    assert feed.stale_episodes == 1 and live.sources.count("mpc") == 230 and feed.buf.sessions == 1


def test_faulty_stream_gives_the_clean_run():
    # reordered within a tick, duplicated and garbage packets: the same commands as the clean stream
    tr = load_track(EXP2, rate_hz=100.0)
    pk = outsim_packets(tr)
    clean, _, _ = _ticks_on_simulated_clock(lambda k: pk[5 * k:5 * k + 5], 200)

    def faulty(k):
        chunk = pk[5 * k:5 * k + 5]
        return chunk[::-1] + chunk[:2] + [b"\xff" * 64, b"LFST", chunk[0][:30]]   # NaN floats, short

    bad, feed, _ = _ticks_on_simulated_clock(faulty, 200)
    np.testing.assert_allclose(bad.jerks, clean.jerks, rtol=1e-9, atol=1e-9)
    c = feed.buf.counts
    assert c["malformed"] == 3 * 200 and c["duplicate"] == 2 * 200 and c["reordered"] == 4 * 200


def test_burst_of_1000_packets_is_absorbed():
    tr = load_track(EXP2, rate_hz=100.0)
    pk = outsim_packets(tr)
    live, feed, pr = _ticks_on_simulated_clock(lambda k: pk[:1000] if k == 3 else [], 60)
    assert feed.buf.counts["accepted"] == 1000
    traj = live.trajectory(np.arange(0, 3.0, 0.01), pr.r)
    assert np.max(np.abs(traj.omega)) <= pr.limits.max_rate * (1 + 1e-6)


# -- tick pacing on the packets (drivers.pacing), whole runs on a simulated clock ------------
def _paced_run(tmp_path, arrival, n_packets=400, cfg=LiveInputConfig(end_after_s=0.5, wait_s=5.0), pr=None,
               packets=None, kind="outsim"):
    """A whole live run (drive, virtual controller) on a simulated clock, fed by exp2's first
    ``n_packets`` 100 Hz OutSim packets (or ``packets`` of ``kind`` for problem ``pr``): packet k
    arrives at host time start + ``arrival(k)`` [s], start = 35 ms after the first trajectory tick
    (so the grid's phase is not the packets')."""
    from tiltmpc_drivers.clock import SimClock
    from tiltmpc_drivers.run import fit_problem
    from tiltmpc_drivers.transport import SimTransport
    pr = fit_problem(load_problem(EXP2) if pr is None else pr, "physical")
    pr = replace(pr, settings=replace(pr.settings, mpc_preview="none"))
    clk = SimClock(step=2.5e-4)
    feed = LiveInputFeed(kind, "roll", cfg, clock=clk.now, two_channel=pr.two_channel)
    mc = config_from_problem(pr, rate_hz=20.0)          # simulated time: no OSQP wall-time limit
    live = build_live(pr, feed=feed, max_s=30.0, mpc_config=mc)
    live.timer = clk.now                                # an MPC step takes no simulated time
    pk = outsim_packets(load_track(EXP2, rate_hz=100.0))[:n_packets] if packets is None else packets
    rel = np.array([arrival(k) for k in range(len(pk))])
    order = np.argsort(rel, kind="stable")
    sender = {"start": None, "j": 0}

    def deliver():
        if sender["start"] is None:
            if not live.targets:
                return
            sender["start"] = clk.now() + 0.035
        while sender["j"] < len(order) and sender["start"] + rel[order[sender["j"]]] <= clk.now():
            k = order[sender["j"]]
            feed.ingest(pk[k], sender["start"] + rel[k])
            sender["j"] += 1

    clk.add_hook(deliver)
    c = Controller(VirtualConfig(start_at_home=True, accel=AccelerometerModel(seed=1)))
    res = drive(SimTransport(c, clk), None, pr.platform, tmp_path / "log.jsonl", FAST, live=live, clock=clk)
    rows = [r for r in map(json.loads, open(res.log_path)) if r["kind"] == "setpoint" and r["phase"] == "trajectory"]
    return res, live, feed, rows, pr, mc, c


def test_ticks_start_on_their_packets_and_command_what_the_file_would(tmp_path):
    # 100 Hz packets, 0.3 ms delay +- 0.2 ms jitter: after locking on the first packet every tick
    # starts when the packet carrying its time is in, so the newest packet a setpoint used is
    # < 1 ms old when its frame is written (on the grid's own phase it would be 5 ms: 35 ms mod 10),
    # and the ticks see the signal at the same sender times as a run fed from the file: the same
    # commands (up to OutSim's float32, the sub-ms extrapolation to the tick's start and OSQP)
    jitter = np.random.default_rng(3).uniform(-2e-4, 2e-4, 400)
    res, live, feed, rows, pr, mc, c = _paced_run(tmp_path, lambda k: 0.01 * k + 3e-4 + jitter[k])
    assert res.exit_code == EXIT_OK, res.reason
    st = live.stats()
    assert "input ended" in st["input_end_reason"]
    # 4 s of input = 80 ticks, the lock's and 79 on their packet; only the ticks after the last
    # packet, until the input is stale (0.2 s), wait for one in vain
    assert st["input_ticks_lock"] == 1 and st["input_ticks_packet"] >= 79
    assert st["input_ticks_waited_out"] <= feed.cfg.stale_s / live.T + 1
    # every packet a setpoint used reached the platform within 1 ms, but the last: the sender
    # ended, and the tick that would have carried the next packet waited tick_wait_s for it
    lat = np.array(feed.latency_ms)
    assert np.percentile(lat[:-1], 99) < 1.0 and lat[-1] <= 10.0 + feed.cfg.tick_wait_s * 1e3 + 1.0, lat
    j = live.statuses.index(next(s for s in live.statuses if s != "waiting"))   # the lock tick
    file_fed = build_live(pr, mpc_config=mc)
    file_fed.timer = lambda: 0.0
    for i in range(78):
        file_fed.tick(i)
    th_live = np.array(live.starts)[j:j + 78, 0]
    th_file = np.array(file_fed.starts)[:78, 0]
    # measured offline (the file-fed loop with its signal known 0.5 / 5 / 20 / 50 ms late): the
    # commanded tilt differs by 0.26 / 0.34 / 1.1 / 2.8 % of its peak; ticks off the packet
    # times by 20 ms or more would fail this
    assert np.max(np.abs(th_live - th_file)) < 5e-3 * np.max(np.abs(th_file))
    assert c.state == p.READY and np.allclose(c.L, pr.platform.home_length, atol=1e-3)


def test_late_packets_bursts_and_a_stopped_sender_keep_the_tick_grid(tmp_path):
    # the packet of one tick 40 ms late (> tick_wait_s), 60 packets arriving at once, then the
    # sender stops: no tick waits longer than tick_wait_s past its deadline, none comes early
    # (a burst does not speed the loop up), the stale input washes out on the grid and the run
    # ends cleanly at home
    def arrival(k):
        if k == 100:
            return 0.01 * k + 0.040
        return 0.01 * 200 if 200 <= k < 260 else 0.01 * k
    res, live, feed, rows, pr, mc, c = _paced_run(tmp_path, arrival, n_packets=300,
                                                  cfg=LiveInputConfig(end_after_s=1.5, wait_s=5.0))
    assert res.exit_code == EXIT_OK, res.reason
    st = live.stats()
    wait = feed.cfg.tick_wait_s
    assert st["input_ticks_waited_out"] >= 1 and st["input_tick_wait_ms_max"] <= wait * 1e3 + 0.5
    live_rows = [r for r in rows if r.get("input") in ("live", "stale")]
    sent = np.array([r["t"] for r in live_rows])
    gaps = np.diff(sent[1:])                                     # after the lock tick
    T = live.T
    assert np.all(gaps >= T - wait - 5e-4) and np.all(gaps <= T + wait + 5e-4), (gaps.min(), gaps.max())
    stale = [r for r in live_rows if r["input"] == "stale"]
    assert stale and abs(live.x[0]) < 0.5 * max(abs(r["theta"]) for r in stale)
    assert "input ended" in st["input_end_reason"]
    assert c.state == p.READY and np.allclose(c.L, pr.platform.home_length, atol=1e-3)


# -- over loopback UDP, real clock ----------------------------------------------------------
def free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_loopback_fault_run_fake_platform(tmp_path):
    # a live run on the fake platform fed over loopback: a burst of 1000 packets, garbage, then the
    # sender stops; the platform washes out, the run ends cleanly by itself and returns home
    port = free_port()
    pr = load_problem(EXP2)
    pr = replace(pr, settings=replace(pr.settings, mpc_preview="none"))
    feed, rx = open_input(f"outsim://127.0.0.1:{port}", "roll", LiveInputConfig(end_after_s=1.5, wait_s=10.0))
    live = build_live(pr, "none", TOLERANT, feed=feed, max_s=30.0)
    c = Controller(VirtualConfig(start_at_home=True, accel=AccelerometerModel(seed=1)))
    tr = FakeTransport(c)
    n = 1050
    track = Track(np.arange(n) * 0.01, np.full(n, 0.1 * G), np.zeros(n))

    def sender():
        while feed.poll() == "waiting" and not live.targets:
            time.sleep(0.01)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for data in outsim_packets(Track(track.t[:1000], track.a_lat[:1000], track.a_long[:1000])):
            s.sendto(data, ("127.0.0.1", port))          # a burst of 1000 at once (the kernel may drop some)
        s.sendto(b"\x01\x02\x03", ("127.0.0.1", port))
        s.close()
        send(f"outsim://127.0.0.1:{port}", Track(track.t[1000:], track.a_lat[1000:], track.a_long[1000:]),
             realtime=True)

    th = threading.Thread(target=sender, daemon=True)
    th.start()
    try:
        res = drive(tr, None, pr.platform, tmp_path / "log.jsonl", SLACK, live=live)
        end_state, end_L = c.state, np.array(c.L)
    finally:
        rx.close()
    th.join(5)
    sent = np.array([f.message.targets for f in (p.decode(x) for x in bytes(tr.written).split(b"\x00") if x)
                     if f.type == p.SETPOINT]).reshape(-1, 6)
    assert np.all(sent >= pr.platform.leg_min) and np.all(sent <= pr.platform.leg_max)
    _skip_if_host_stalled(res)
    assert res.exit_code == EXIT_OK, res.reason
    st = feed.stats()
    assert "input ended" in st["input_end_reason"] and st["input_malformed"] >= 1
    assert st["input_accepted"] >= 50 and st["input_latency_ms_p50"] is not None
    rows = [r for r in map(json.loads, open(res.log_path)) if r["kind"] == "setpoint" and r["phase"] == "trajectory"]
    states = [r.get("input") for r in rows]
    assert "live" in states and states[-1] == "stale"
    # washing out while stale (how far it gets before the input is declared ended depends on the
    # tilt it started from), then the return home brings the platform READY at home
    th_stale = max(abs(r["theta"]) for r in rows if r.get("input") == "stale")
    assert abs(live.x[0]) < 0.5 * th_stale, (live.x[0], th_stale)
    assert end_state == p.READY and np.allclose(end_L, pr.platform.home_length, atol=1e-3), (end_state, end_L)


def test_replay_fed_run_is_scored_over_the_span_its_signal_is_known():
    # past the last packet the signal is unknown, not zero: ticks the run made after it (the input
    # not yet stale) are not scored, so a run that holds the last value there is not charged a
    # spurious error of that value
    from types import SimpleNamespace
    from tiltmpc_drivers.run_scoring import received_problem
    pr = load_problem(EXP2)
    feed = LiveInputFeed("udp", "roll", clock=lambda: 0.0)
    for k in range(101):                                   # 0..1 s of 2 m/s^2, arriving at 10 + t
        feed.ingest(encode_line(0.01 * k, 2.0), 10.0 + 0.01 * k)
    live = SimpleNamespace(targets=[None] * 30, T=0.05)    # 1.5 s of ticks from host time 10.2
    got = received_problem(pr, feed, live, 10.2).signal
    assert got.t[0] == pytest.approx(0.0) and got.t[-1] == pytest.approx(0.8, abs=1e-9)
    np.testing.assert_allclose(got.a, 2.0)
    early = received_problem(pr, feed, live, 9.7).signal  # the trajectory started before the input
    assert early.t[0] == pytest.approx(0.3) and early.t[-1] == pytest.approx(1.3, abs=1e-9)


def _skip_if_host_stalled(res, limit_s=0.15):
    """A host (or the virtual platform's process) stalled longer than the controller's watchdog by
    other jobs on a loaded machine ends a run by the safety layers: that outcome is safe (the callers
    check it first) but says nothing of the input path, so the test is skipped, saying why."""
    worst = float(res.lateness_s.max()) if res.lateness_s.size else 0.0   # a run stopped before streaming has none
    timing = ("watchdog", "did not enter RUNNING", "MPC missed")
    if res.exit_code != EXIT_OK and (worst > limit_s / 2 or any(k in res.reason for k in timing)):
        pytest.skip(f"timing stop under machine load (max lateness {worst * 1e3:.0f} ms): "
                    f"{res.reason}; the platform went home")


def test_e2e_replay_over_outsim_into_a_live_run_on_the_virtual_platform(tmp_path):
    # the replay sender into a live run on the virtual platform (pty), against the same run fed
    # from the file without preview: measured errors within 1.2x (thesis Table II.4 for scale).
    # Both with the ideal accelerometer (--noise-free): what differs is then the input path alone.
    # With the noisy one (4 mg white, 18 mg/digit) exp2's low-passed error is noise-limited: the
    # same on-time setpoints through 12 noise seeds score 3.2-4.0 mg (1.24x; benchmarks/RESULTS.md,
    # "live input (OutSim replay)"), which was the spread of the replay-fed / file-fed ratio
    from tiltmpc_drivers.run import execute
    pr = load_problem(EXP2)
    file_run = execute(pr, tmp_path / "file", virtual=True, method="mpc", preview="none", live_config=TOLERANT,
                       cfg=SLACK, noise_free=True)
    port = free_port()
    log = tmp_path / "live" / "run_log.jsonl"

    procs = []

    def sender():        # `tiltmpc replay` in its own process, as a simulator is
        end = time.monotonic() + 30
        while time.monotonic() < end:                      # start when the live trajectory has started
            if log.exists() and "trajectory starts" in log.read_text():
                break
            time.sleep(0.02)
        procs.append(subprocess.Popen([sys.executable, "-m", "tiltmpc.cli", "replay", str(EXP2), "--to",
                                       f"outsim://127.0.0.1:{port}", "--rate-hz", "100", "--realtime"],
                                      stdout=subprocess.DEVNULL))

    th = threading.Thread(target=sender, daemon=True)
    th.start()
    live_run = execute(pr, tmp_path / "live", virtual=True, input_url=f"outsim://127.0.0.1:{port}",
                       input_config=LiveInputConfig(duration_s=pr.signal.duration), live_config=TOLERANT,
                       cfg=SLACK, noise_free=True)
    th.join(5)
    codes = []
    for proc in procs:                # a run stopped early (see the skip below) leaves the sender going
        try:
            codes.append(proc.wait(10 if live_run.drive.exit_code == EXIT_OK else 0.1))
        except subprocess.TimeoutExpired:
            proc.kill()
            codes.append(proc.wait())
    s, f = live_run.summary, file_run.summary
    for r in (file_run, live_run):
        recs = [json.loads(x) for x in open(r.drive.log_path)]
        L = np.array([x["L"] for x in recs if x["kind"] == "setpoint"]).reshape(-1, 6)
        assert np.all(L >= pr.platform.leg_min) and np.all(L <= pr.platform.leg_max)
        if L.size:                                        # it moved: it went home afterwards
            assert any("home" in x.get("text", "") for x in recs if x["kind"] == "event")
        _skip_if_host_stalled(r.drive)
    assert live_run.drive.exit_code == EXIT_OK and file_run.drive.exit_code == EXIT_OK
    assert codes == [0]
    assert s["input_accepted"] >= 0.95 * pr.signal.duration * 100
    assert s["input_latency_ms_p99"] is not None and s["input_processing_ms_p99"] is not None
    saved = json.loads((tmp_path / "live" / "run_summary.json").read_text())
    assert saved["input"].startswith("outsim://") and "input_latency_ms_max" in saved
    # measured errors of the replay-fed run against the file-fed one, both scored over the span
    # their signal is known (the replay-fed run against the signal it received; a reference read as
    # 0 past the last packet gave 1.9x raw / 4.5x low-passed)
    ratios = {k: s[k] / f[k] for k in ("rms_error_g_raw", "rms_error_g_lowpass")}
    late = {"file": f["lateness_p99_ms"], "live": s["lateness_p99_ms"]}
    assert ratios["rms_error_g_lowpass"] <= 1.2, (ratios, late)
    # the raw error also carries the host's late setpoints (each stalls the legs: a spike at the
    # head), which a loaded machine deals out at random: at setpoint lateness p99 17-20 ms the
    # file-fed runs alone measured 7.2-8.6 mg raw (1.2x) while their low-passed error held to 1 %
    # (benchmarks/RESULTS.md); the raw ratio is the input path's only while the host is on time
    if max(late.values()) <= 2.0:
        assert ratios["rms_error_g_raw"] <= 1.2, (ratios, late)
    assert ratios["rms_error_g_raw"] <= 1.5, (ratios, late)


def test_cli_replay_sends_lines_and_bad_inputs_exit_2(tmp_path, capsys):
    from tiltmpc.cli import main
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    port = s.getsockname()[1]
    csv = tmp_path / "sig.csv"
    csv.write_text("t,a_lat\n" + "".join(f"{k * 0.1:.1f},{0.1 * k:.2f}\n" for k in range(11)))
    assert main(["replay", str(csv), "--to", f"udp://127.0.0.1:{port}", "--rate-hz", "10", "--unit", "m/s2"]) == 0
    got = [decode_lines(s.recv(256))[0][0] for _ in range(11)]
    assert [round(r.t, 3) for r in got] == [round(0.1 * k, 3) for k in range(11)]
    np.testing.assert_allclose([r.a_lat for r in got], 0.1 * np.arange(11), atol=1e-6)
    # without --unit a name without one is read as g, as solve reads the same file (it was m/s^2)
    assert main(["replay", str(csv), "--to", f"udp://127.0.0.1:{port}", "--rate-hz", "10"]) == 0
    got = [decode_lines(s.recv(256))[0][0] for _ in range(11)]
    s.close()
    np.testing.assert_allclose([r.a_lat for r in got], 0.1 * np.arange(11) * G, atol=1e-5)
    assert load_csv(csv, "a_lat").provenance.startswith(f"{csv} column 'a_lat' [g, default")
    capsys.readouterr()
    assert main(["replay", str(EXP2), "--to", "http://x:1"]) == 2
    assert "outsim://HOST:PORT" in capsys.readouterr().err
    assert main(["run", str(EXP2), "--virtual", "--out", str(tmp_path / "o"), "--input",
                 f"udp://127.0.0.1:{port}", "--method", "baseline"]) == 2
    assert "live MPC" in capsys.readouterr().err
    assert main(["run", str(EXP2), "--virtual", "--out", str(tmp_path / "o"), "--input",
                 f"udp://127.0.0.1:{port}", "--preview", "full"]) == 2
    assert "no preview" in capsys.readouterr().err
    assert main(["run", str(EXP2), "--virtual", "--out", str(tmp_path / "o"), "--duration", "3"]) == 2
    assert "--duration only apply to a run fed by live input" in capsys.readouterr().err     # was ignored
    # what replay's flags cannot mean, a unit in doubt, a signal no car produces (each was silent)
    for argv, match in ((["--header"], "--header do(es) not apply here (line packets have no header or ID)"),
                        (["--column", "a_lat", "--unit", "g", "--id", "3"], "--id do(es) not apply"),):
        assert main(["replay", str(csv), "--to", f"udp://127.0.0.1:{port}", *argv]) == 2
        assert match in capsys.readouterr().err
    assert main(["replay", str(EXP2), "--column", "x", "--to", f"outsim://127.0.0.1:{port}"]) == 2
    assert "--column do(es) not apply here (a problem file names its signal)" in capsys.readouterr().err
    assert main(["replay", str(csv), "--to", f"udp://127.0.0.1:{port}", "--rate-hz", "10", "--unit", "m/s2"]) == 0
    assert "peaks at only 1 m/s2" in capsys.readouterr().err
    assert main(["replay", str(csv), "--unit", "mg", "--to", f"udp://127.0.0.1:{port}"]) == 0
    big = tmp_path / "big.csv"
    big.write_text("t,a_lat\n" + "".join(f"{k * 0.1:.1f},{30.0 * (k % 2):.2f}\n" for k in range(11)))
    assert main(["replay", str(big), "--unit", "g", "--to", f"udp://127.0.0.1:{port}"]) == 2
    assert "above any car's 20 g: check --unit (read as g)" in capsys.readouterr().err


def test_two_channel_live_input_renders_both_channels_as_the_file_would(tmp_path):
    # braking into a curve (both channels), sent as `t,a_lat,a_long` lines at 100 Hz into a live run on
    # a simulated clock: the pose MPC gets the longitudinal reference from the packets too (it was
    # refused: "live input carries the lateral channel only"), and its commanded roll and pitch are
    # the file-fed run's without preview (up to the sub-ms extrapolation to the tick's start and OSQP)
    from tiltmpc.problem_file import problem_from_dict
    d = {"name": "brake_into_curve_live",
         "signal": {"kind": "path", "longitudinal": True, "rate_hz": 100.0, "lead_s": 0.5, "tail_s": 0.5,
                    "speed_kmh": [[0.0, 50.0], [30.0, 30.0], [60.0, 30.0]],
                    "pieces": [{"length_m": 30.0}, {"length_m": 10.0, "kappa_start": 0.0, "kappa_end": 1 / 30},
                               {"turn_deg": 20.0, "radius_m": 30.0}], "scale": 0.5},
         "limits": {"max_rate_deg_s": 6.0}, "settings": {"cue_model": "rigid-body"}}
    sig = problem_from_dict(d).signal
    assert sig.a_long is not None and np.max(np.abs(sig.a_long)) > 1.0
    pk = line_packets(Track(sig.t, sig.a, sig.a_long))
    res, live, feed, rows, pr, mc, c = _paced_run(tmp_path, lambda k: 0.01 * k + 3e-4, pr=problem_from_dict(d),
                                                  packets=pk, kind="udp")
    assert res.exit_code == EXIT_OK, res.reason
    st = live.stats()
    assert st["input_accepted"] == len(pk) and st["input_no_channel"] == 0
    j = live.statuses.index(next(s for s in live.statuses if s != "waiting"))
    file_fed = build_live(pr, mpc_config=mc)
    file_fed.timer = lambda: 0.0
    n = int(sig.duration * 20) - 4
    for i in range(n):
        file_fed.tick(i)
    got, want = np.array(live.starts)[j:j + n], np.array(file_fed.starts)[:n]
    roll, pitch = (list(live.coords).index(axis) for axis in ("roll", "pitch"))
    for k in (roll, pitch):
        assert np.max(np.abs(want[:, k, 0])) > np.radians(0.5)           # both axes move
        assert np.max(np.abs(got[:, k, 0] - want[:, k, 0])) < 2e-2 * np.max(np.abs(want[:, k, 0]))
    # both channels of a tick see the same packets: one filed between the two reads is the next tick's
    clock = {"now": 10.0}
    two = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=lambda: clock["now"], two_channel=True)
    for k in range(50):
        two.ingest(encode_line(0.01 * k, 1.0, 1.0), 9.5 + 0.01 * k)
    cfg = config_from_problem(pr, rate_hz=20.0)
    lat = two.window(0.0, cfg)
    two.ingest(encode_line(0.5, 9.0, 9.0), 10.0)
    lon = two.longitudinal().window(0.0, cfg)
    assert np.allclose(lat, 1.0) and np.allclose(lon, 1.0), (lat[:3], lon[:3])
    # a reading without the longitudinal value is no sample of a two-channel input, and the end says why
    lone = LiveInputFeed("udp", "roll", LiveInputConfig(wait_s=0.1), clock=lambda: 1.0, two_channel=True)
    lone.ingest(b"0.0,1.0\n0.01,1.0\n", 0.5)
    assert lone.buf.counts["no_channel"] == 2 and lone.buf.counts["accepted"] == 0
    lone.poll(10.0)
    assert "packet(s) carried no value" in lone.end_reason and "t,a_lat,a_long" in lone.end_reason


def test_replay_sends_both_channels_of_a_two_channel_problem():
    path = ROOT / "problems" / "two_axis" / "braking_into_curve.toml"
    pr, tr = load_problem(path), load_track(path, rate_hz=100.0)
    t = tr.t + pr.signal.t[0]
    assert np.max(np.abs(tr.a_long)) > 1.0
    # the car's acceleration, before the problem's scale (0.5 here), as a simulator sends it
    k0 = pr.signal.scale
    assert k0 == 0.5
    assert tr.a_lat == pytest.approx(np.interp(t, pr.signal.t, pr.signal.a) / k0, abs=1e-12)
    assert tr.a_long == pytest.approx(np.interp(t, pr.signal.t, pr.signal.a_long) / k0, abs=1e-12)
    r = decode_outsim(outsim_packets(tr)[len(tr.t) // 2])      # OutSim carries both, in the car frame
    k = len(tr.t) // 2
    assert (r.a_lat, r.a_long) == (pytest.approx(tr.a_lat[k], abs=1e-4), pytest.approx(tr.a_long[k], abs=1e-4))


def test_the_senders_clock_rate_is_measured():
    # sender time in ms read as s runs 1000 s per host second; a sender in seconds about 1
    for unit, want in ((1.0, 1.0), (3.0, 3.0)):
        feed = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=lambda: 0.0)
        for k in range(300):                       # 100 packets per second of host time, 3 s
            feed.ingest(encode_line(0.01 * k * unit, 0.5), 10.0 + 0.01 * k)
        assert feed.stats()["input_clock_ratio"] == pytest.approx(want, rel=1e-9)
    # ms read as s: each packet 10 s ahead of the last within 10 ms of host time, a jump; dropped
    # (counted `future`) while live, each stale spell a new session of one packet
    feed = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=lambda: 0.0)
    for k in range(300):
        feed.ingest(encode_line(0.01 * k * 1000.0, 0.5), 10.0 + 0.01 * k)
    st = feed.stats()
    assert st["input_future"] > 0.9 * 300 and st["input_accepted"] < 0.1 * 300
    # lab report: no session spanned a second, so the ratio was None and its warning never came;
    # it is read over all the packets of a clock that never went back
    assert st["input_clock_ratio"] == pytest.approx(1000.0, rel=1e-6)
    from tiltmpc_drivers.run_scoring import unscored
    assert "ran 1e+03 s per second" in unscored(feed, 3.0, st["input_clock_ratio"])
    restarted = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=lambda: 0.0)
    for k in range(300):                       # ms again, the sender restarting its clock half-way
        restarted.ingest(encode_line(0.01 * (k % 150) * 1000.0, 0.5), 10.0 + 0.01 * k)
    assert restarted.stats()["input_clock_ratio"] == pytest.approx(1000.0, rel=1e-6)
    # review: a sender paused 25 s (a game paused: clock frozen, nothing sent) read 0.375 over the
    # session and the run went unscored "mostly dropped"; the pause is no step of its clock
    paused = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=lambda: 0.0)
    for k in range(1500):
        host = 10.0 + 0.01 * k + (25.0 if k >= 1000 else 0.0)
        paused.ingest(encode_line(0.01 * k, 0.5), host)
    assert paused.stats()["input_clock_ratio"] == pytest.approx(1.0, rel=1e-9)
    assert unscored(paused, 15.0, paused.stats()["input_clock_ratio"]) is None
    short = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=lambda: 0.0)
    short.ingest(encode_line(0.0, 0.5), 1.0)
    assert short.stats()["input_clock_ratio"] is None          # under a second of host time: no figure


def test_live_input_applies_the_problems_scale(tmp_path):
    # new-user report: a simulator sends the car's whole acceleration, and a live run rendered it
    # whole: the problem's [signal] scale (x0.4 there) was dropped, 242 mg RMS against 69 mg; a
    # replayed problem hid it (replay sent the scaled signal).  The feed scales every reading (both
    # channels) and replay sends the signal before the scale: a replay-fed run renders the problem
    clock = {"now": 0.0}
    f = LiveInputFeed("udp", "roll", LiveInputConfig(scale=0.4), clock=lambda: clock["now"], two_channel=True)
    f.ingest(encode_line(0.0, 5.0, -2.0) + encode_line(0.01, 5.0, -2.0), 0.0)
    assert f.buf.a.tolist() == [2.0, 2.0] and f.buf_long.a.tolist() == pytest.approx([-0.8, -0.8])
    with pytest.raises(ProblemError, match="scale = -1"):
        LiveInputConfig(scale=-1)
    # `tiltmpc run` takes the problem's scale when the config leaves it open
    from tiltmpc_drivers.run import _live_input
    pr = load_problem(ROOT / "problems" / "two_axis" / "braking_into_curve.toml")
    live, feed, receiver = _live_input(pr, "physical", "mpc", None, f"udp://127.0.0.1:{free_port()}",
                                       LiveInputConfig(), None)
    receiver.close()
    assert feed.cfg.scale == 0.5
    tr = load_track(ROOT / "problems" / "two_axis" / "braking_into_curve.toml", rate_hz=100.0)
    for pkt in line_packets(tr)[:50]:
        feed.ingest(pkt, 0.0)
    np.testing.assert_allclose(feed.buf.a, np.interp(tr.t[:50] + pr.signal.t[0], pr.signal.t, pr.signal.a),
                               atol=1e-9)


def test_a_packet_far_ahead_is_dropped_while_live_and_starts_a_session_after_stale():
    # adversarial finding: one line `1e9,5.0` in a steady 3 m/s^2 input set the session's clock
    # offset (min(rx - t)), so the whole session was scored against 5.0 where 3.0 was received, and
    # the 19 good packets after it were `old` until a restart.  It is a jump now: dropped while live
    clk = Clock()
    host0 = clk.now
    f = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=clk)
    for k in range(150):
        f.ingest(line(0.01 * k, 3.0), clk.now)
        if k == 100:
            f.ingest(line(1e9, 5.0), clk.now)
        clk.now += 0.01
    c = f.buf.counts
    assert c["future"] == 1 and c["old"] == 0 and c["accepted"] == 150, c
    span = f.sample_span_host()
    assert span == (pytest.approx(host0), pytest.approx(host0 + 1.49))
    np.testing.assert_allclose(f.reference(host0 + np.linspace(0.1, 1.4, 50)), 3.0)
    # a burst (each packet a sample ahead of the last, all at once) is no jump
    g = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=clk)
    g.ingest(b"".join(line(0.01 * k, 1.0) for k in range(1000)), clk.now)
    assert g.buf.counts["accepted"] == 1000 and g.buf.counts["future"] == 0
    # a sender whose clock really jumped ahead: its packets are dropped until the input is stale,
    # then the next starts a new session
    for k in range(40):
        f.ingest(line(500.0 + 0.01 * k, 2.0), clk.now)
        clk.now += 0.01
    assert f.buf.counts["restarts"] == 1 and f.buf.newest == pytest.approx(500.39)
    assert 1 + 19 <= f.buf.counts["future"] <= 1 + 21     # the first 0.2 s (stale_s) of it


def test_replay_reads_a_csv_as_solve_does(tmp_path):
    # new-user report: replay read a `lat_g` column as m/s^2 (solve reads it as g), could not skip a
    # units row, and sent one channel of a two-channel CSV
    csv = tmp_path / "lap.csv"
    csv.write_text("elapsed_s,lat_g,long_g\ns,g,g\n" + "".join(f"{k * 0.1:.1f},{0.02 * k:.2f},{-0.01 * k:.2f}\n"
                                                             for k in range(21)))
    tr = load_track(csv, 10.0, "lat_g", None, "elapsed_s", "long_g", rows_after_header=1)
    np.testing.assert_allclose(tr.a_lat, 0.02 * np.arange(21) * G, atol=1e-9)
    np.testing.assert_allclose(tr.a_long, -0.01 * np.arange(21) * G, atol=1e-9)
    with pytest.raises(Exception, match="rows-after-header 1"):
        load_track(csv, 10.0, "lat_g", None, "elapsed_s")
    from tiltmpc.cli import main
    assert main(["replay", str(EXP2), "--unit", "g", "--to", "udp://127.0.0.1:9"]) == 2   # a problem's signal has its unit
    # a right/back-positive logger is read into ISO 8855 as solve reads it (--negate, --negate-longitudinal)
    flipped = load_track(csv, 10.0, "lat_g", None, "elapsed_s", "long_g", rows_after_header=1, negate=(True, True))
    np.testing.assert_allclose(flipped.a_lat, -tr.a_lat, atol=1e-12)
    np.testing.assert_allclose(flipped.a_long, -tr.a_long, atol=1e-12)
    assert main(["replay", str(csv), "--negate-longitudinal", "--column", "lat_g", "--time-column", "elapsed_s",
                 "--rows-after-header", "1", "--to", "udp://127.0.0.1:9"]) == 2
    assert main(["replay", str(EXP2), "--negate", "--to", "udp://127.0.0.1:9"]) == 2
    bare = tmp_path / "bare.csv"                  # no time column: replay's --rate-hz is no file rate
    bare.write_text("a_lat\n0.1\n0.2\n0.3\n")
    with pytest.raises(Exception, match="replay sends packets at the file's own times"):
        load_track(bare, 10.0)


def test_a_live_run_that_receives_no_packet_is_not_scored(tmp_path):
    # lab report: with no sender the run waited for input, ended "no input within 30 s" and still
    # reported `rms_error_g_raw` 0.0021 over a 25 s "scored span": the platform's motion was scored
    # against zeros.  --wait-s sets that wait; the run is not scored, and says why
    from tiltmpc_drivers.run import execute
    pr = load_problem(EXP2)
    r = execute(pr, tmp_path / "none", virtual=True, input_url=f"udp://127.0.0.1:{free_port()}",
                input_config=LiveInputConfig(wait_s=1.0, duration_s=5.0), live_config=TOLERANT, cfg=SLACK,
                noise_free=True)
    s = r.summary
    assert s["input_end_reason"].startswith("no input within 1 s")
    assert s["rms_error_g_raw"] is None and s["scored_span_s"] == 0.0
    assert s["scored_note"] == "not scored: no packet was received (nothing to score the platform's motion against)"
    assert r.drive.exit_code == EXIT_OK and s["final_home_distance_mm"] < 1.0


def test_the_input_counters_add_up():
    # lab report: input_accepted left reordered packets out, an empty datagram counted in no class,
    # a two-line datagram once: each sample is in exactly one class now (input_samples), an empty
    # datagram is malformed, and the ticks waiting for the first packet are counted
    feed = LiveInputFeed("udp", "roll", LiveInputConfig(), clock=lambda: 0.0)
    rx = 10.0
    for data in (encode_line(0.0, 1.0) + encode_line(0.01, 1.0), encode_line(0.03, 1.0), encode_line(0.02, 1.0),
                 encode_line(0.02, 1.0), b"", b"garbage\n", encode_line(50.0, 1.0), encode_line(0.04, 1.0)):
        feed.ingest(data, rx)
        rx += 0.01
    st = feed.stats()
    classes = ("accepted", "reordered", "duplicate", "old", "future", "no_channel")
    assert st["input_datagrams"] == 8 and st["input_samples"] == 7
    assert sum(st[f"input_{k}"] for k in classes) == st["input_samples"]
    assert (st["input_reordered"], st["input_duplicate"], st["input_future"], st["input_malformed"]) == (1, 1, 1, 2)
    feed.idle_tick()
    assert feed.stats()["input_waiting_ticks"] == 1
