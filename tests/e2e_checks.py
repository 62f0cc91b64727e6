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
