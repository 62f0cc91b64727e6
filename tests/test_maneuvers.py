"""Maneuver generators: closed-form plateaus, geometric invariants, and the bundled library."""
import math
from pathlib import Path

import numpy as np
import pytest

from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError, SignalError
from tiltmpc.signals.maneuvers import MANEUVERS, PathPiece, double_lane_change, path_signal, piece_from_dict, roundabout_pass, sine_with_dwell, slalom, speed_event, steady_circle
from tiltmpc.problem_file import load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]


def _integral(y, dt):
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * dt)])


def test_arc_plateau_and_duration_closed_form():
    # a = v^2 / R on an arc; time = lead + L / v + tail (constant speed)
    v_kmh, R = 54.0, 60.0
    sig = path_signal([PathPiece(100.0, 1 / R, 1 / R)], v_kmh, lead_s=1.0, tail_s=1.0, rate_hz=100)
    v = v_kmh / 3.6
    assert sig.duration == pytest.approx(2.0 + 100.0 / v, abs=0.011)
    mid = (sig.t > 2.0) & (sig.t < 1.0 + 100 / v - 1.0)
    assert np.allclose(sig.a[mid], v * v / R, rtol=1e-9)
    assert np.all(sig.a[sig.t < 0.99] == 0.0)


def test_steady_circle_iso4138_plateau():
    sig = steady_circle(radius_m=40.0, speed_kmh=40.0, entry_m=20.0, turn_deg=360.0)
    v = 40 / 3.6
    assert sig.a.max() == pytest.approx(v * v / 40.0, rel=1e-9)   # a_y = v^2 / R (ISO 4138)
    # total heading change = integral of kappa ds = integral a / v dt = 360 deg
    assert _integral(sig.a / v, sig.dt)[-1] == pytest.approx(2 * math.pi, rel=2e-3)


def test_double_lane_change_offset_and_return():
    # ISO 3888-1: y reaches the 3.5 m offset and comes back; heading returns to 0
    v = 80 / 3.6
    sig = double_lane_change(speed_kmh=80.0, offset_m=3.5, rate_hz=200)
    psi = _integral(sig.a / v, sig.dt)          # heading [rad] = integral kappa v dt
    y = _integral(v * psi, sig.dt)              # small-angle lateral offset [m]
    assert abs(psi[-1]) < 1e-3
    assert y.max() == pytest.approx(3.5, rel=0.01)
    assert abs(y[-1]) < 0.04
    assert sig.a.max() > 0 > sig.a.min()


def test_slalom_peak_and_symmetry():
    v, d, A = 50 / 3.6, 18.0, 1.0
    sig = slalom(speed_kmh=50.0, cone_spacing_m=d, offset_m=A, cones=6)
    assert np.abs(sig.a).max() == pytest.approx(v * v * A * (math.pi / d) ** 2, rel=1e-4)   # y'' of A sin(pi s/d)
    assert abs(_integral(sig.a / v, sig.dt)[-1]) < 1e-3


def test_sine_with_dwell_shape():
    sig = sine_with_dwell(peak_g=0.5, freq_hz=0.7, dwell_s=0.5, rate_hz=100)
    assert sig.a.max() == pytest.approx(0.5 * G, rel=1e-3)
    held = np.isclose(sig.a, -0.5 * G)
    assert held.sum() == pytest.approx(0.5 * 100, abs=2)      # the 0.5 s dwell
    assert sig.duration == pytest.approx(1.0 + 1 / 0.7 + 0.5 + 3.0, abs=0.011)


def test_roundabout_pass_is_bidirectional_and_turns_as_built():
    sig = roundabout_pass(deflect_deg=30.0, circulate_deg=180.0)
    big = np.abs(sig.a) > 0.05 * G
    signs = np.sign(sig.a[big])
    changes = np.count_nonzero(np.diff(signs))
    assert signs[0] < 0 and changes == 2                        # right - left - right
    # ring plateau: v^2 / R at the circulating speed
    assert sig.a.max() == pytest.approx((22 / 3.6) ** 2 / 15.0, rel=1e-6)


def test_speed_event_conserves_delta_v():
    sig = speed_event([[0, 100], [4, 0]], onset_s=0.4, rate_hz=100)
    dv = _integral(sig.a, sig.dt)[-1]
    assert dv == pytest.approx(-100 / 3.6, rel=1e-3)              # integral of dv/dt = Delta v
    assert sig.a.min() == pytest.approx(-100 / 3.6 / 4, rel=1e-6)  # constant deceleration plateau


def test_speed_profile_along_path():
    # v^2 kappa with v linear in s from 20 to 40 km/h on a 40 m circle: the peak at the end
    sig = path_signal([PathPiece(200.0, 1 / 40, 1 / 40)], [[0, 20], [200, 40]], lead_s=0, tail_s=0)
    assert sig.a[0] == pytest.approx((20 / 3.6) ** 2 / 40, rel=1e-6)
    assert sig.a.max() == pytest.approx((40 / 3.6) ** 2 / 40, rel=1e-3)


@pytest.mark.parametrize("d, match", [({"length_m": 5, "bogus": 1}, "unknown path piece key .bogus.; the valid keys of path piece are: kappa_end, "),
                                      ({"length_m": 5, "radius": 1}, r"\(did you mean .radius_m.\?\)"),
                                      ({"length_m": 5, "radius_m": 10, "kappa_start": 0.1}, "not both"),
                                      ({"radius_m": 10}, "exactly one"),
                                      ({"turn_deg": 90}, "curved piece"),
                                      ({"length_m": -1}, "length_m")])
def test_piece_errors(d, match):
    with pytest.raises(SignalError, match=match):
        piece_from_dict(d)


def test_bad_speed_profile():
    with pytest.raises(SignalError, match="km/h"):
        path_signal([PathPiece(10.0)], [[0, 30], [5, 0]])


def test_registered_in_problem_loader():
    p = problem_from_dict({"signal": {"kind": "path", "speed_kmh": 36.0, "lead_s": 0.0, "tail_s": 0.0,
                                      "pieces": [{"turn_deg": 90.0, "radius_m": 20.0}]}})
    assert p.signal.a.max() == pytest.approx(100 / 20.0)         # (10 m/s)^2 / 20 m
    assert set(MANEUVERS) >= {"path", "steady_circle", "speed_event"}
    with pytest.raises(ProblemError, match=r"unknown \[signal\] key 'cone_gap'"):
        problem_from_dict({"signal": {"kind": "slalom", "cone_gap": 3}})


def _library():
    return sorted(f for f in (ROOT / "problems").rglob("*.toml") if "platforms" not in f.parts)


def test_library_size_and_provenance():
    files = _library()
    assert len(files) >= 15
    import tomllib
    for f in files:
        d = tomllib.loads(f.read_text())
        assert d.get("provenance"), f"{f.name} has no provenance"


def test_synthesized_problems_fit_the_platform():
    # every maneuver is scaled to a sensible cueing problem: peak within g sin(max_tilt) (+2 %)
    for f in sorted((ROOT / "problems" / "maneuvers").glob("*.toml")):
        p = load_problem(f)
        reach = G * math.sin(p.limits.max_tilt)
        assert np.abs(p.signal.a).max() <= 1.02 * reach, f.name
        assert p.signal.duration <= 300.0
        assert p.axis == ("pitch" if "brak" in f.stem or "accel" in f.stem else "roll")
