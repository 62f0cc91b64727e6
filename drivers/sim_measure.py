"""What the noise-free virtual platform measures under a setpoint stream, on a simulated clock.

The controller of :mod:`tiltmpc_drivers.virtual` (its state machine, tracking law, actuator plant
and head accelerometer, ideal: no noise, no quantisation) is driven frame by frame: HOME, ENABLE,
then setpoint k received at ``start + send_offsets[k]`` (``k * period`` unless given).  Given the
send times of a real run (its log's ``setpoint`` records), this separates what the host's
lateness did from what the execution stage's model predicts (benchmarks/bench_prediction.py);
with on-time setpoints it is the stage's own assumption (tests/test_execution.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.model.geometry import PlatformGeometry
from tiltmpc.platform.setpoints import Setpoints

from . import protocol as p
from . import receiver as rx
from .virtual import AccelerometerModel, Controller, VirtualConfig

START = 0.3          # [s] controller time of setpoint 0 (HOME at 0.1 s, ENABLE at 0.2 s)


@dataclass(frozen=True)
class Measured:
    """The head accelerometer's samples: each the mean over the 10 ms before its stamp."""

    t_stamp: np.ndarray   # (M,) [s] trajectory time of each sample's stamp (setpoint 0 at sp.t[0])
    accel: np.ndarray     # (M, 3) [m/s^2] specific force, seat frame (x forward, y left, z up)


def measure_stream(geometry: PlatformGeometry, sp: Setpoints, send_offsets: ArrayLike | None = None,
                   phase_s: float = 0.0) -> Measured:
    """Run the stream ``sp`` through the noise-free controller; ``send_offsets`` [s] (len(sp)) are
    the receipt times after setpoint 0's nominal instant, ``phase_s`` shifts the whole stream
    against the accelerometer's 10 ms windows."""
    off = np.arange(len(sp)) * sp.period if send_offsets is None else np.asarray(send_offsets, float)
    if off.shape != (len(sp),) or np.any(np.diff(off) <= 0.0):
        raise ValueError(f"send_offsets must be {len(sp)} increasing times [s], got shape {off.shape}")
    c = Controller(VirtualConfig(geometry=geometry, start_at_home=True,
                                 accel=AccelerometerModel(noise_g=0.0, lsb_g=0.0)))
    dec, tel, seq = rx.Decoder(p.FROM_CONTROLLER), [], 0

    def take(data: bytes):
        for fr in dec.feed(data):
            if fr.type == p.TELEMETRY:
                tel.append((fr.timestamp_us * 1e-6, fr.message.accel))

    def send(msg, now):
        nonlocal seq
        seq += 1
        take(c.receive(p.encode(msg, seq, nonce=c.nonce), now))      # echoes the session nonce

    send(p.Command(p.CMD_HOME), 0.1)
    send(p.Command(p.CMD_ENABLE), 0.2)
    t0 = START + phase_s
    for k in range(len(sp)):
        send(p.Setpoint(velocities=tuple(sp.velocities[k]), targets=tuple(sp.lengths[k]), period=sp.period,
                        valid=2.5 * sp.period), t0 + off[k])
    take(c.advance_to(t0 + off[-1] + 1.5 * sp.period))      # the last window ends past the stream
    if c.state != p.RUNNING:
        raise RuntimeError(f"the simulated controller left RUNNING: {c.events[-3:]}")
    return Measured(np.array([x[0] for x in tel]) - t0 + sp.t[0], np.array([x[1] for x in tel]))
