"""Signals: CSV loading and its errors, resampling, the Butterworth low-pass, generators."""
import math

import numpy as np
import pytest

from tiltmpc.cue import G, cue
from tiltmpc.errors import SignalError
from tiltmpc.signals import drift, load_csv, lowpass, resample, roundabout, trapezoid_cue
from tiltmpc.trapezoid import Segment, segments_to_profile


def write(path, text):
    path.write_text(text)
    return path


def test_load_csv_units_and_irregular_time(tmp_path):
    # a = 0.1 g * t on irregular, duplicated timestamps: linear data survive resampling exactly
    t = np.array([0.0, 0.013, 0.013, 0.031, 0.05, 0.07, 0.1, 0.26, 0.3])
    rows = "\n".join(f"{ti},{0.1 * ti}" for ti in t)
    p = write(tmp_path / "s.csv", "time,ay\n" + rows + "\n")
    s = load_csv(p, "ay", unit="g", time_column="time", rate_hz=100.0)
    assert s.dt == pytest.approx(0.01)
    assert s.t[-1] == pytest.approx(0.3)
    assert s.a == pytest.approx(0.1 * G * s.t, abs=1e-12)
    s2 = load_csv(p, "ay", unit="m/s2", time_column="time")
    assert s2.a == pytest.approx(0.1 * s2.t, abs=1e-12)


def test_duplicate_timestamps_are_averaged():
    t, a = resample([0, 0.01, 0.01, 0.02], [0, 1.0, 3.0, 2.0], 100.0)
    assert a == pytest.approx([0, 2.0, 2.0])


@pytest.mark.parametrize("content, kwargs, match", [
    ("", {}, "empty CSV"),
    ("t,ay\n", {}, "no data rows"),
    ("t,ay\n0,\n0.01,nan\n", {}, "no numeric values"),
    ("t,ay\n0,1\n0.01,2\n", {"column": "lat"}, r"no column 'lat'; columns are \['t', 'ay'\]"),
    ("t,ay\n0,1\n0.02,2\n0.01,3\n", {}, "time is not monotonic: line 4 at 0.01 s"),
    ("t,ay\n0,1\n0.01,x\n", {}, "line 3, column 'ay': not a number"),
    ("t,ay\n0,1\n0.01,2\n", {"unit": "furlongs"}, "unit 'furlongs' is not an acceleration unit"),
    ("t,ay\n0,1\n0.1,1\n0.2,1\n0.3,1\n5,2\n", {}, r"gap of 4.700 s between 0.300 s and 5.000 s \(lines 5-6\)"),
])
def test_bad_csv(tmp_path, content, kwargs, match):
    p = write(tmp_path / "bad.csv", content)
    args = {"column": "ay", "unit": "g"} | kwargs
    with pytest.raises(SignalError, match=match):
        load_csv(p, **args)


def test_missing_file(tmp_path):
    with pytest.raises(SignalError, match="does not exist"):
        load_csv(tmp_path / "nope.csv", "a")


def test_lowpass_butterworth_gain():
    # 2nd-order Butterworth at 1 Hz: |H(f)|^2 = 1 / (1 + f^4); zero phase applies it twice.
    dt = 0.01
    t = np.arange(0, 60, dt)
    for f, gain in ((0.1, 1 / (1 + 0.1 ** 4)), (3.0, 1 / (1 + 3.0 ** 4))):
        y = lowpass(np.sin(2 * np.pi * f * t), dt, 1.0)
        mid = slice(1000, -1000)
        amp = np.sqrt(2 * np.mean(y[mid] ** 2))
        assert amp == pytest.approx(gain, rel=0.02)
        # zero phase: the filtered sine stays in phase with the input
        assert np.corrcoef(y[mid], np.sin(2 * np.pi * f * t)[mid])[0, 1] > 0.999
    with pytest.raises(SignalError, match="cutoff 80.0 Hz must lie in"):
        lowpass(t, dt, 80.0)


def test_trapezoid_cue_is_eq4():
    segs = [Segment(6, 1.5, 4.5, 0.09)]
    s = trapezoid_cue(segs, 1.0, 9.0)
    tr = segments_to_profile(segs, 1.0).sample(s.t)
    assert s.a == pytest.approx(cue(tr.theta, tr.alpha, 0.7))
    # holding the final tilt 0.27 rad: a = g sin(0.27) (thesis Figure II.7 ends near 0.27 g)
    assert s.a[-1] == pytest.approx(G * math.sin(0.27))


def test_roundabout_path_geometry():
    v, R = 25 / 3.6, 20.0
    s = roundabout(25.0, R, straight_s=1.5, transition_m=50.0, hold_s=3.0)
    assert s.a[s.t < 1.5] == pytest.approx(0.0)
    assert s.a[-1] == pytest.approx(v ** 2 / R)           # ISO 4138-style steady state a = v^2 / R
    # clothoid: kappa linear in arc length -> a linear in time at constant speed
    m = (s.t > 2.0) & (s.t < 1.5 + 50 / v - 0.5)
    slope = np.polyfit(s.t[m], s.a[m], 1)[0]
    assert slope == pytest.approx(v ** 3 / (R * 50.0), rel=1e-9)
    noisy = roundabout(noise_g=0.01, seed=3)
    assert noisy.a[-1] == pytest.approx(v ** 2 / R, abs=0.01 * G)


def test_drift_model_turns_ninety_degrees():
    s = drift()
    v, R = 50 / 3.6, 50.0
    # phase A is normal curving: a = v^2 / R (before the spin starts at 0.8 + 2.4 s)
    k = np.searchsorted(s.t, 2.9)
    assert s.a[k] == pytest.approx(v ** 2 / R, rel=0.02)
    assert abs(s.a[-1]) < 1e-6 and abs(s.a[0]) < 0.05 * G     # straight before and after
    with pytest.raises(SignalError, match="already turn"):
        drift(curve_deg=10.0)
