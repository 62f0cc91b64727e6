"""Outcome checks shared by the real-time end-to-end tests (real pty, real clock).

On a loaded machine a real-time run can legitimately miss a deadline: a host or emulator stall
longer than the setpoint validity (125 ms) trips the controller's watchdog, a starved host
leaves READY silent for the 500 ms link timer, a late MPC step falls back.  These tests then
assert what the system must do (end READY at home, say why it stopped), not that it never
happens; a timing abort is reported as a warning so it stays visible.  Latency itself is
measured in benchmarks/ (bench_driver.py, bench_watchdog.py).
"""
import os
import warnings

TIMING_REASONS = ("watchdog", "telemetry lost", "did not enter RUNNING", "MPC missed")


def assert_ends_home_safely(s):
    """The run ended READY at home by telemetry; NAKs only when a recovery was needed."""
    assert s["controller_final_state"] == "ready" and s["final_home_distance_mm"] <= 1.0, s["outcome"]
    if s["recovery"]:
        assert "recovered" in s["reason"], s["reason"]
    else:
        assert s["counters"]["naks"] == 0


def completed_or_timing_abort(s) -> bool:
    """True if the run completed; else it must be a timing abort that ended home (warned)."""
    assert_ends_home_safely(s)
    if s["exit_code"] == 0:
        return True
    assert any(k in s["reason"] for k in TIMING_REASONS), s["reason"]
    warnings.warn(f"real-time run cut short on a loaded machine (load {os.getloadavg()[0]:.1f}): {s['reason']}")
    return False


def refused_stream_returns_home(start_controller, tmp_path, late: bool = False):
    """A host whose platform file has a wider stroke than the controller's (same home length):
    the first setpoint the controller refuses as out of its stroke aborts the trajectory, the host
    disables at once and the controller homes itself within its own calibration (no stream home:
    its lines would start where the controller will not go), READY, no watchdog fault (rig-builder
    report: the host streamed on past the NAKs, the controller ran out its last line and faulted
    125.5 mm from home).  ``late``: only the trajectory's last setpoint is outside, so the refusal
    is heard after the trajectory has ended (review: the host then streamed home, was refused again
    and the controller faulted, exit 0 "completed").  ``start_controller(geometry)`` -> (process, device)."""
    from dataclasses import replace

    import numpy as np

    from tiltmpc.model.cue import TiltTrajectory
    from tiltmpc.model.platform_file import load_platform
    from tiltmpc.platform.setpoints import make_setpoints
    from tiltmpc_drivers import protocol as p
    from tiltmpc_drivers.driver import EXIT_ABORTED, DriverConfig, drive
    from tiltmpc_drivers.transport import open_transport

    host = load_platform()                                       # stroke 0.2 m
    ctrl = replace(host, name="narrow", stroke=0.12)             # same home, +-60 mm
    t = np.arange(0, 3.0 + 1e-9, 0.01)
    th = np.radians(14.0) * np.sin(np.pi * t / 3.0) ** 2         # ~75 mm of leg travel at its peak
    if late:      # a 2 deg/s ramp that leaves the controller's stroke in its last period only
        edge = ctrl.tilt_range("roll")[1]
        t = np.arange(0, (edge + np.radians(0.05)) / np.radians(2.0) + 1e-9, 0.01)
        th = np.radians(2.0) * t
    om = np.gradient(th, t)
    sp = make_setpoints(TiltTrajectory(t, th, om, np.gradient(om, t)), host, 20.0)
    proc, dev = start_controller(ctrl)
    try:
        tr = open_transport(dev)
        res = drive(tr, sp, host, tmp_path / "log.jsonl", DriverConfig(home_timeout=15.0))
        tr.close()
    finally:
        proc.terminate()
        proc.wait(10)
    import json
    recs = [json.loads(x) for x in open(res.log_path)]
    assert res.exit_code == EXIT_ABORTED and "controller refused setpoint seq" in res.reason, res.reason
    assert "out_of_stroke" in res.reason and "disagree" in res.reason
    tel = [r for r in recs if r["kind"] == "telemetry"]
    events = [r["text"] for r in recs if r["kind"] == "event"]
    assert not any(r["faults"] & p.F_WATCHDOG for r in tel), events          # disabled before it ran out
    assert any("disable" in e for e in events), events
    assert late or not any("return_home starts" in e for e in events), events
    assert tel[-1]["state"] == "ready" and max(abs(x - ctrl.home_length) for x in tel[-1]["L"]) <= 1e-3, events
    # the trajectory stops at the first refusal the host hears of (a period or two of round trip)
    first_nak = next(i for i, r in enumerate(recs) if r["kind"] == "reply" and r["type"] == "nak")
    after = [r for r in recs[first_nak:] if r["kind"] == "setpoint" and r["phase"] in ("trajectory", "return_home")]
    assert len(after) <= 3, len(after)
    L = np.array([x for r in tel for x in r["L"]])
    assert L.min() >= ctrl.leg_min - 1e-3 and L.max() <= ctrl.leg_max + 1e-3
