"""The watchdog promise of PROTOCOL.md §3, end to end on a real pty (drivers/probe.py).

Outcome-based and load-tolerant: latencies are read on the controller's own timestamps (its
physics runs in simulated steps whatever the load, and frames delayed by a stall of the emulator
are dated at their send time), so the bound below holds on a busy machine; the distribution over
>= 200 trials is measured in benchmarks/bench_watchdog.py.
"""
import numpy as np

from tiltmpc_drivers.probe import watchdog_trials
from tiltmpc_drivers.run import start_virtual
from tiltmpc_drivers.transport import open_transport
from tiltmpc.model.platform_file import load_platform

GEOM = load_platform()
BRAKE = 4.0             # [m/s^2] ActuatorModel.brake_decel (PROTOCOL.md §3 FAULT)
DETECT = 0.001          # [s] one 1 kHz physics step past the validity
SAMPLE = 0.010          # [s] telemetry period: the host sees an event in the next frame
LINK = 0.004            # [s] pty + two 2 ms service ticks of the emulator


def test_watchdog_stops_the_actuators_within_validity_detection_and_braking():
    proc, dev = start_virtual(seed=6)
    try:
        tr = open_transport(dev)
        # worst case: validity 150 ms (the cap), last period as long, legs at v_max when it trips
        res, spoiled = watchdog_trials(tr, GEOM, 8, valid=0.15, speed=GEOM.max_leg_speed, last_period=0.15)
        tr.close()
    finally:
        proc.kill()
        proc.wait(5)
    assert len(res) >= 4, f"{spoiled} of 8 trials spoiled by a late host"
    fault = np.array([r.fault_s for r in res])
    stop = np.array([r.stop_s for r in res])
    brake = GEOM.max_leg_speed / BRAKE                        # 25 ms from 0.1 m/s
    bound_fault = 0.15 + DETECT + SAMPLE + LINK
    bound_stop = bound_fault + brake + 0.001                  # + 1 ms: braking in 1 ms steps
    # never before the validity ran out (5 ms: the host<->controller time mapping by the
    # least-delayed telemetry frame is good to a pty latency plus a 2 ms service tick)
    assert np.all(fault >= 0.15 - 0.005)
    assert np.all(stop >= fault)
    # the promise, on the median trial; every trial within one more telemetry period plus a 50 ms
    # scheduling allowance (the distribution over >= 200 trials: benchmarks/bench_watchdog.py)
    assert np.median(fault) <= bound_fault and np.median(stop) <= bound_stop, (fault, stop)
    assert np.all(stop <= bound_stop + SAMPLE + 0.05), stop
