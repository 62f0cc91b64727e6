"""Signals: CSV loading and its errors, resampling, the Butterworth low-pass, generators."""
import math
import re

import numpy as np
import pytest

from tiltmpc.model.cue import G, cue
from tiltmpc.errors import ProblemError, SignalError
from tiltmpc.signals.csv_signal import load_csv
from tiltmpc.signals.signal import lowpass, resample
from tiltmpc.signals.thesis_signals import drift, roundabout, trapezoid_cue
from tiltmpc.model.trapezoid import Segment, segments_to_profile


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
    warns = []
    t, a = resample([0, 0.01, 0.01, 0.02], [0, 1.0, 3.0, 2.0], 100.0, warnings=warns)
    assert a == pytest.approx([0, 2.0, 2.0])
    # values that differ at one time are a logging fault worth saying; identical repeats are not
    assert len(warns) == 1 and "1 timestamp(s) repeated with different values, from 0.01 s (line 2)" in warns[0]
    quiet = []
    resample([0, 0.01, 0.01, 0.02], [0, 1.0, 1.0, 2.0], 100.0, warnings=quiet)
    resample([0, 0.01, 0.01, 0.01, 0.02], [0, 0.1, 0.1, 0.1, 2.0], 100.0, warnings=quiet)   # mean 0.1 + 1 ulp
    assert quiet == []


@pytest.mark.parametrize("content, kwargs, match", [
    ("", {}, "empty CSV"),
    ("t,ay\n", {}, "no data rows"),
    ("t,ay\n0,\n0.01,nan\n", {}, "no numeric values"),
    ("t,ay\n0,1\n0.01,2\n", {"column": "lat"}, r"no column 'lat'; columns are \['t', 'ay'\]"),
    ("t,ay\n0,1\n0.02,2\n0.01,3\n", {}, "time is not monotonic: line 4 at 0.01 s"),
    ("t,ay\n0,1\n0.01,x\n", {}, "line 3, column 'ay': not a number"),
    ("t,ay\n0,1\n0.01,2\n", {"unit": "furlongs"}, "unit 'furlongs' is not an acceleration unit"),
    ("t,ay\n0,1\n0.1,1\n0.2,1\n0.3,1\n5,2\n", {}, r"gap of 4.700 s between 0.300 s and 5.000 s \(lines 5-6\)"),
    ("t,ay,ay\n0,1,2\n0.01,2,3\n", {}, r"the header names column 'ay' 2 times \(fields 2, 3\)"),
    ("t,ay\n0,1\n0.01,2\n", {"time_column": "ay"}, "the same column 'ay' is asked for as two quantities"),
    ("t,ay\n0,1\n0.01,2\n", {"rate_hz": 0.0}, r"rate_hz = 0.0 Hz must lie in \[5, 1000\] Hz"),
    ("ay\n1\n2\n", {"rate_hz": 2000.0}, r"rate_hz = 2000.0 Hz must lie in \[5, 1000\] Hz"),
    ("t;ay\n0;1\n0.01;2\n", {}, "it looks separated by semicolons: tiltmpc reads comma-separated files"),
    ("t,ay\n0,1\n0.00000001,2\n0.00000002,2\n", {}, "faster than any driving log; no time unit makes it a plausible"),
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


# --------------------------------------------------------------------------------------
# Time bases, damaged rows, bounded size, no file content in errors
# --------------------------------------------------------------------------------------
def _ramp_csv(path, t, header="t,ay", fmt="{t},{a}"):
    a = 0.01 * np.arange(len(t))
    path.write_text(header + "\n" + "\n".join(fmt.format(t=x, a=y) for x, y in zip(t, a)) + "\n")
    return path


def test_ms_time_column_at_1khz_is_refused_with_the_fix(tmp_path):
    # 10 s at 1 kHz stamped in ms: read as s it would be a 10 000 s signal of 1 M samples
    p = _ramp_csv(tmp_path / "ms.csv", np.arange(10001))
    with pytest.raises(SignalError, match=r"whole numbers stepping by 1 s.*looks like ms \(1000 Hz\): "
                                          r"pass --time-unit ms \(time_unit = \"ms\""):
        load_csv(p, "ay")
    s = load_csv(p, "ay", time_unit="ms")
    assert s.duration == pytest.approx(10.0)
    # a 100 Hz ms column (steps of 10) is named the same way, not reported as a 10 s gap
    p2 = _ramp_csv(tmp_path / "ms100.csv", np.arange(0, 5000, 10))
    with pytest.raises(SignalError, match=r"step of 10 s|stepping by 10 s"):
        load_csv(p2, "ay")
    assert load_csv(p2, "ay", time_unit="MS").duration == pytest.approx(4.99)
    # the reverse: a seconds column at 50 Hz declared as ms would be a 15 kHz, 0.1 s signal
    p4 = _ramp_csv(tmp_path / "s.csv", np.round(np.arange(0, 5, 0.02), 2))
    with pytest.raises(SignalError, match=r"50000 Hz is faster than any driving log; it looks like s: "
                                          r"pass --time-unit s"):
        load_csv(p4, "ay", time_unit="ms")
    # the unit a column name carries is used: 'time (ms)'
    p3 = _ramp_csv(tmp_path / "named.csv", np.arange(0, 5000, 10), header="time (ms),ay")
    assert load_csv(p3, "ay").duration == pytest.approx(4.99)


def test_sample_counter_hint(tmp_path):
    p = _ramp_csv(tmp_path / "n.csv", np.arange(500), header="t,ay")
    with pytest.raises(SignalError, match=r"if it counts samples, give their rate instead \(--rate-hz N\)"):
        load_csv(p, "ay")


def test_damaged_rows_are_warnings_with_line_numbers(tmp_path):
    t = np.round(np.arange(0, 3, 0.01), 2)
    lines = [f"{x:.2f},{0.1 * x:.4f}" for x in t]
    lines[10] = "0.10,"                  # empty cell         -> file line 12
    lines[20] = "0.20,nan"               # NaN                -> line 22
    lines[30] = "0.30,0.03,7"            # ragged (3 fields)  -> line 32
    lines[40] = "inf,0.04"               # infinite timestamp -> line 42
    del lines[100:160]                   # a 0.61 s hole, bridged: lines 101 and 102 border it
    p = tmp_path / "d.csv"
    p.write_text("t,ay\n" + "\n".join(lines) + "\n")
    s = load_csv(p, "ay")
    text = " | ".join(s.warnings)
    assert "column 'ay' is empty, NaN or infinite in 2 row(s) (lines 12, 22)" in text
    assert "1 row(s) with a field count other than the header's 2 were skipped (line 32)" in text
    assert "time column 't' is empty, NaN or infinite in 1 row(s) (line 42)" in text
    assert "1 gap(s) in time, up to 0.610 s, bridged by linear interpolation (after line 101)" in text
    # the bridged data are still the linear ramp (interpolation is exact on it)
    assert s.a == pytest.approx(0.1 * G * s.t, abs=1e-9)


def test_a_clean_file_has_no_warnings(tmp_path):
    p = _ramp_csv(tmp_path / "c.csv", np.round(np.arange(0, 2, 0.02), 2))
    assert load_csv(p, "ay").warnings == ()


@pytest.mark.parametrize("cell, match", [("1_0", "digit separators '_' are not accepted"),
                                         ("0x1A", r"4 characters, not shown\)"),
                                         ("1,5", None)])
def test_numbers_are_parsed_strictly(tmp_path, cell, match):
    # Python's float() reads '1_0' as 10: a log cell like that is an error naming the line
    body = "t,ay\n0,1\n0.01,2\n" + f'0.02,"{cell}"\n' + "0.03,1\n"
    p = write(tmp_path / "n.csv", body)
    if match is None:
        match = "a decimal comma"
    with pytest.raises(SignalError, match=f"line 4, column 'ay': not a number \\({match}"):
        load_csv(p, "ay")


def test_encoding_and_huge_fields_are_clear_errors(tmp_path):
    p = tmp_path / "latin1.csv"
    p.write_bytes(b"t,ay\n0,1\n0.01,2\n0.02,\xe9\n")
    with pytest.raises(SignalError, match="line 4 is not UTF-8 text"):
        load_csv(p, "ay")
    big = tmp_path / "big.csv"
    big.write_text("t,ay\n0,1\n0.01," + "9" * 200_000 + "\n")
    with pytest.raises(SignalError, match="line 3: a field longer than"):
        load_csv(big, "ay")


SECRET = "root:$6$s3cr3tSalt$Xy9hashHASHhash:19700:0:99999:7:::"


def test_errors_never_echo_a_line_that_is_not_a_header(tmp_path):
    # a problem pointed at a password-like file: the message names file and line, not content
    p = write(tmp_path / "shadow", SECRET + "\ndaemon:*:19700:0:99999:7:::\n")
    for kwargs in ({"column": "ay"}, {"column": "ay", "time_column": "t"}, {"column": "ay", "rate_hz": 50.0}):
        with pytest.raises(SignalError) as e:
            load_csv(p, **kwargs)
        assert "s3cr3t" not in str(e.value) and "daemon" not in str(e.value)
        assert str(p) in str(e.value) and "line 1" in str(e.value)
    # a data cell that is not a number is not quoted either
    q = write(tmp_path / "cell.csv", "t,ay\n0,1\n0.01,s3cr3tvalue\n")
    with pytest.raises(SignalError, match="line 3") as e:
        load_csv(q, "ay")
    assert "s3cr3t" not in str(e.value)


def test_sample_limit_is_checked_before_building(tmp_path, monkeypatch):
    # generators: the implied duration x rate is checked first (no allocation of 1e9 samples)
    with pytest.raises(SignalError, match=r"more than the limit of 4000000 \(set TILTMPC_MAX_SAMPLES"):
        roundabout(rate_hz=1000.0, hold_s=7200.0)
    with pytest.raises(SignalError, match=r"rate_hz = 1000000.0 Hz must lie in \[5, 1000\] Hz"):
        roundabout(rate_hz=1e6, hold_s=3600.0)
    with pytest.raises(SignalError, match=r"rate_hz = -5.0 Hz must lie in \[5, 1000\] Hz"):
        drift(rate_hz=-5.0)
    # CSV rows: beyond the limit is an error; the limit is overridable by the environment
    p = _ramp_csv(tmp_path / "rows.csv", np.round(np.arange(0, 30, 0.01), 2))
    monkeypatch.setenv("TILTMPC_MAX_SAMPLES", "1000")
    with pytest.raises(SignalError, match=r"rows.csv: 3000 lines after the header .*more than the limit of 1000 data rows"):
        load_csv(p, "ay")
    with pytest.raises(SignalError, match="more than the limit of 1000"):
        trapezoid_cue([Segment(6, 1.5, 4.5, 0.09)], 1.0, 20.0)
    monkeypatch.setenv("TILTMPC_MAX_SAMPLES", "10000")
    assert load_csv(p, "ay").t.size == 3000
    monkeypatch.setenv("TILTMPC_MAX_SAMPLES", "lots")
    with pytest.raises(SignalError, match="TILTMPC_MAX_SAMPLES = 'lots' must be a whole number"):
        load_csv(p, "ay")


@pytest.mark.parametrize("header, column, used", [
    ("Elapsed_Time,ay", "ay", "Elapsed_Time"),           # a time name, any case
    ("ay,TIMESTAMP", "ay", "TIMESTAMP"),
    ("Seconds,ay", "ay", "Seconds"),
    ("clock2,ay", "ay", "clock2"),                        # no time name: the only increasing column
])
def test_time_column_detection(tmp_path, header, column, used):
    t = np.round(np.arange(0, 2, 0.02), 2) + 5.0
    names = header.split(",")
    rows = [",".join(f"{x:.2f}" if n == used else f"{0.01 * i:.3f}" for n in names) for i, x in enumerate(t)]
    p = write(tmp_path / "d.csv", header + "\n" + "\n".join(rows) + "\n")
    s = load_csv(p, column)
    assert s.duration == pytest.approx(1.98)
    assert f"time {used!r} [s] (auto-detected)" in s.provenance
    # a pick by the values alone is a guess: a warning (kept in summary.json), not a note
    assert any("is the only column whose values increase" in w for w in s.warnings) == (used == "clock2")


@pytest.mark.parametrize("name", ["dist_m", "Distance (km)", "frame", "sample_count", "odometer"])
def test_an_increasing_column_named_as_no_time_is_not_the_time_base(tmp_path, name):
    # adversarial report: `dist_m,lat_g` (10 s at 100 Hz, 25 m/s) was read with dist_m as time in
    # seconds: a 250 s log, `optimal`, and with --quiet no sign of it
    rows = [f"{25.0 * k / 100:.2f},{0.01 * (k % 50):.3f}" for k in range(1001)]
    p = write(tmp_path / "d.csv", f"{name},lat_g\n" + "\n".join(rows) + "\n")
    with pytest.raises(SignalError, match=f"no time column found.*'{re.escape(name)}' increase.*but the name says"):
        load_csv(p, "lat_g")


@pytest.mark.parametrize("name", ["sample_time", "frame_time", "t_sample", "time_idx", "seq_time"])
def test_a_name_that_says_time_is_time_whatever_else_it_says(tmp_path, name):
    # review: sample_time, frame_time ... were taken for counters (their other word) and refused
    rows = [f"{0.01 * k:.2f},{0.01 * (k % 50):.3f}" for k in range(300)]
    p = write(tmp_path / "d.csv", f"{name},lat_g\n" + "\n".join(rows) + "\n")
    assert load_csv(p, "lat_g").duration == pytest.approx(2.99)


def test_a_blank_line_in_a_file_without_time_is_a_missing_sample_and_said(tmp_path):
    # adversarial report: a blank line added a sample without a word (10.01 s instead of 10.00 s);
    # review: taking it for no sample shifted every later one where it *is* one (pandas writes a
    # one-column NaN as a blank line, a row of empty cells is one too).  Its slot is kept, it is bridged,
    # and a warning names it; blank lines before and after the data are no samples
    rows = [f"{0.01 * k:.3f}" for k in range(1001)]
    p = write(tmp_path / "b.csv", "lat_g\n\n" + "\n".join(rows[:500]) + "\n\n" + "\n".join(rows[501:]) + "\n\n\n")
    s = load_csv(p, "lat_g", rate_hz=100.0)
    assert s.duration == pytest.approx(10.0)
    np.testing.assert_allclose(s.a, 0.01 * np.arange(1001) * G, atol=1e-9)      # the gap bridged in place
    assert any("1 blank line(s) inside the data (line 503) were read as missing samples" in w for w in s.warnings)
    for bad in ("1,2,3", ","):                     # a ragged row, a row of empty cells: a sample lost in place
        r = write(tmp_path / "r.csv", "lat_g,x\n" + "\n".join(f"{v},1" for v in rows[:500]) + f"\n{bad}\n"
                  + "\n".join(f"{v},1" for v in rows[501:]) + "\n")
        sr = load_csv(r, "lat_g", rate_hz=100.0)
        assert sr.duration == pytest.approx(10.0) and sr.warnings


def test_no_rate_is_assumed(tmp_path):
    p = write(tmp_path / "d.csv", "ay,k,n\n" + "\n".join(f"1,{i},{2 * i}" for i in range(50)) + "\n")
    with pytest.raises(SignalError, match=r"several columns increase monotonically \(\['k', 'n'\]\); say which"):
        load_csv(p, "ay")
    q = write(tmp_path / "e.csv", "ay,az\n" + "\n".join(f"{0.01 * (i % 7)},1" for i in range(50)) + "\n")
    with pytest.raises(SignalError, match=r"no time column found .*--rate-hz N"):
        load_csv(q, "ay")
    s = load_csv(q, "ay", rate_hz=50.0)
    assert s.duration == pytest.approx(49 / 50) and "rows at the given 50 Hz" in s.provenance


def test_unit_plausibility_warnings(tmp_path):
    t = np.round(np.arange(0, 2, 0.01), 2)
    p = write(tmp_path / "u.csv", "t,ay\n" + "\n".join(f"{x},{0.4 * math.sin(x)}" for x in t) + "\n")
    s = load_csv(p, "ay", unit="m/s2")
    assert any("read as m/s2 peaks at only 0.4 m/s2" in w and "pass unit g" in w for w in s.warnings)
    assert load_csv(p, "ay", unit="g").warnings == ()
    q = write(tmp_path / "v.csv", "t,ay\n" + "\n".join(f"{x},{6 * math.sin(x)}" for x in t) + "\n")
    assert any("read as g peaks at 6 g" in w and "unit m/s2" in w for w in load_csv(q, "ay", unit="G").warnings)


def test_date_time_column_gets_a_format_hint(tmp_path):
    p = write(tmp_path / "iso.csv", "Time,ay\n" + "\n".join(f"2026-01-01 10:00:0{i}.00,0.1" for i in range(5)) + "\n")
    with pytest.raises(SignalError, match=r"'Time' holds no plain numbers: for date-times use --format can"):
        load_csv(p, "ay")


def test_rows_at_a_given_rate_keep_the_slot_of_a_skipped_row(tmp_path):
    # no time column: row k is at k / rate; a skipped (ragged) row must not shift the rows after it
    rows = [f"{i % 2},7" for i in range(20)]
    rows[5] = "1,7,extra"                                   # file line 7
    p = write(tmp_path / "r.csv", "ay,flag\n" + "\n".join(rows) + "\n")
    s = load_csv(p, "ay", rate_hz=10.0)
    assert "rows at the given 10 Hz" in s.provenance
    assert s.duration == pytest.approx(1.9)                 # 20 rows at 10 Hz, not 19
    assert s.a[6] == pytest.approx(0.0) and s.a[7] == pytest.approx(G)   # row 6 is 0 g, row 7 is 1 g
    assert s.a[5] == pytest.approx(0.0)                     # the skipped row, bridged from its 0 g neighbours
    assert any("(line 7)" in w for w in s.warnings)


def test_a_signal_built_in_python_is_checked():
    # every method takes dt = t[1] - t[0]: a non-uniform t was fitted on the wrong times and its
    # trajectory.csv broke the rate cap 600x while reporting optimal
    from tiltmpc.signals.signal import Signal
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 5, 500)); t[0] = 0.0
    for tt, aa, match in ((t, np.zeros(500), r"t must be uniform and increasing; its steps run from"),
                          (np.arange(5.0) * 0.01, np.zeros(4), "of one length"),
                          (np.array([0, 0.01, np.nan]), np.zeros(3), "non-finite time"),
                          (np.array([0, 0.01, 0.01, 0.02]), np.zeros(4), "uniform and increasing"),
                          (np.array([0.02, 0.01, 0.0]), np.zeros(3), "uniform and increasing"),
                          (np.arange(5) * 100.0, np.zeros(5), r"rate_hz = 0.01 Hz must lie in \[5, 1000\] Hz"),
                          (np.arange(5) * 0.01, np.zeros((5, 2)), "1-D arrays")):
        with pytest.raises(SignalError, match=match):
            Signal(tt, aa)
    s = Signal(list(np.arange(3) * 0.01), [0, 1, 2])                   # lists become float arrays
    assert s.a.dtype == float and s.dt == pytest.approx(0.01)
    with pytest.raises(SignalError, match=r"a_long must have t's shape \(3,\)"):
        Signal(s.t, s.a, a_long=np.zeros(2))


def test_a_faster_file_is_low_passed_before_it_is_resampled():
    # 1 kHz samples with a 5 g spike at 3.003 s, between two 100 Hz grid points: point sampling lost
    # it (and aliases noise in general); the low-pass first keeps its area, and says so
    t = np.arange(0, 5.0 + 1e-9, 0.001)
    a = np.zeros_like(t)
    a[3003] = 5 * G
    warns = []
    tu, au = resample(t, a, 100.0, warnings=warns)
    assert np.sum(au) * 0.01 == pytest.approx(5 * G * 0.001, rel=0.02)      # the impulse's area [m/s]
    assert len(warns) == 1 and "sampled at 1000 Hz, resampled to 100 Hz after a 25 Hz low-pass" in warns[0]
    # a file at the grid's rate (or slower) is interpolated as before, without a filter or a word
    quiet = []
    t2 = np.arange(0, 5.0 + 1e-9, 0.01)
    _, a2 = resample(t2, np.sin(t2), 100.0, warnings=quiet)
    assert quiet == [] and a2 == pytest.approx(np.sin(t2), abs=1e-12)


def test_a_units_row_is_named_and_a_marker_row_is_a_damaged_row(tmp_path):
    # new-user report: a logger's units row under the header gave a wrong hint ('for date-times use
    # --format can'); it is named with its fix.  Review: only the columns read count - a marker row
    # with those cells empty (`,,start`) is a damaged row, skipped and bridged, as before
    from tiltmpc.signals.csv_signal import load_csv
    rows = "".join(f"{0.01 * k:.2f},{0.1 + 0.001 * k:.4f},x\n" for k in range(50))
    units = tmp_path / "units.csv"
    units.write_text("t,a_lat,note\ns,g,-\n" + rows)
    with pytest.raises(SignalError, match=r"line 2 under the header holds no numbers \(g\): a units row\? skip "
                                          r"it with --rows-after-header 1"):
        load_csv(units, "a_lat")
    assert load_csv(units, "a_lat", rows_after_header=1).t.size > 10
    marker = tmp_path / "marker.csv"
    marker.write_text("t,a_lat,note\n,,start\n" + rows)
    sig = load_csv(marker, "a_lat")
    assert sig.t.size > 10 and any("skipped and bridged" in w for w in sig.warnings)


def test_a_window_past_the_signal_says_so():
    # new-user recheck: t_end_s = 30 on a 20 s signal was clipped with no word and the provenance
    # still said "window [13, 30] s"; the window counts from the file's first sample (README)
    from tiltmpc.signals.signal import Signal
    t = np.arange(0.0, 20.0 + 1e-9, 0.01)
    w = Signal(t, np.sin(t), "s").window(13.0, 30.0)
    assert w.duration == pytest.approx(7.0) and "window [13, 20] s" in w.provenance
    assert any("window end 30 s is past the signal's 20 s" in x for x in w.warnings)
    assert not Signal(t, np.sin(t), "s").window(2.0, 12.0).warnings


def test_negate_reads_a_right_positive_logger_into_iso_8855(tmp_path):
    # a logger recording right (and back) as positive had no way in but editing the file: `negate`
    # flips a column's sign; ISO 8855 reads a left turn +v^2/R and braking negative
    from tiltmpc.problem_file import load_problem
    t = np.arange(0.0, 6.0, 0.01)
    lat = 0.3 * np.clip(t - 1.0, 0.0, 1.0) * np.clip(5.0 - t, 0.0, 1.0)   # a left turn [g]
    lon = -0.2 * np.clip(t - 2.0, 0.0, 1.0) * np.clip(4.0 - t, 0.0, 1.0)  # braking [g]
    (tmp_path / "iso.csv").write_text("t,lat,lon\n" + "".join(f"{a:.2f},{b:.6f},{c:.6f}\n" for a, b, c in zip(t, lat, lon)))
    (tmp_path / "rp.csv").write_text("t,lat,lon\n" + "".join(f"{a:.2f},{-b:.6f},{-c:.6f}\n" for a, b, c in zip(t, lat, lon)))
    body = ('provenance = "tests"\n[settings]\ncue_model = "rigid-body"\n[signal]\npath = "{f}"\ncolumn = "lat"\n'
            'longitudinal_column = "lon"\nunit = "g"\n{extra}')
    for name, f, extra in (("iso", "iso.csv", ""), ("rp", "rp.csv", "negate = true\nnegate_longitudinal = true\n")):
        (tmp_path / f"{name}.toml").write_text(body.format(f=f, extra=extra))
    iso, rp = (load_problem(tmp_path / f"{n}.toml").signal for n in ("iso", "rp"))
    np.testing.assert_allclose(rp.a, iso.a, atol=1e-12)
    np.testing.assert_allclose(rp.a_long, iso.a_long, atol=1e-12)
    assert rp.scale == 1.0 and "sign flipped (negate)" in rp.provenance
    for extra, match in (("negate = 1\n", r"negate = 1 must be true or false"),):
        (tmp_path / "bad.toml").write_text(body.format(f="rp.csv", extra=extra))
        with pytest.raises(ProblemError, match=match):
            load_problem(tmp_path / "bad.toml")
    (tmp_path / "one.toml").write_text('provenance = "t"\n[signal]\npath = "rp.csv"\ncolumn = "lat"\nnegate_longitudinal = true\n')
    with pytest.raises(ProblemError, match="negate_longitudinal = true flips longitudinal_column"):
        load_problem(tmp_path / "one.toml")
    (tmp_path / "gen.toml").write_text('provenance = "t"\n[signal]\nkind = "roundabout"\nnegate = true\n')
    with pytest.raises(ProblemError, match="negate is for CSV signals"):
        load_problem(tmp_path / "gen.toml")


def test_cli_negate_flips_the_ad_hoc_columns(tmp_path, capsys):
    from tiltmpc.cli import main
    t = np.arange(0.0, 4.0, 0.01)
    (tmp_path / "rp.csv").write_text("t,lat\n" + "".join(f"{a:.2f},{-0.1 * np.sin(a):.6f}\n" for a in t))
    assert main(["solve", "--signal", str(tmp_path / "rp.csv"), "--column", "lat", "--negate", "--method",
                 "baseline", "--no-plot", "--quiet", "--out", str(tmp_path / "o")]) == 0
    import json
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert "sign flipped (negate)" in s["signal_provenance"]
    assert main(["solve", "--signal", str(tmp_path / "rp.csv"), "--column", "lat", "--negate-longitudinal",
                 "--no-plot", "--out", str(tmp_path / "o2")]) == 2
    assert "--negate-longitudinal flips --longitudinal-column" in capsys.readouterr().err


def _peaks_file(path, lead_empty_s: float = 0.0, trail_empty_s: float = 0.0):
    """Both columns peak at 5 s of a 10 s file at 100 Hz; the longitudinal one's cells are empty for
    its first ``lead_empty_s`` and last ``trail_empty_s`` seconds (a channel that starts late)."""
    t = np.round(np.arange(0.0, 10.0 + 1e-9, 0.01), 2)
    bump = 0.3 * np.exp(-((t - 5.0) / 0.3) ** 2)
    rows = [f"{x:.2f},{b:.6f}," + ("" if x < lead_empty_s - 1e-9 or x > 10.0 - trail_empty_s + 1e-9 else f"{-b:.6f}")
            for x, b in zip(t, bump)]
    path.write_text("t,lat_g,long_g\n" + "\n".join(rows) + "\n")


def test_a_column_with_empty_first_cells_keeps_the_files_time(tmp_path):
    # adversarial report: a longitudinal column empty for its first second was re-based to its own
    # first value: both columns peak at 5 s of the file, the loaded longitudinal peak sat at 4 s,
    # and a window [4, 6] s put the file's 5 s peak at 0 s instead of 1 s
    from tiltmpc.signals.signal import with_longitudinal
    f = tmp_path / "lead.csv"
    _peaks_file(f, lead_empty_s=1.0)
    lat, lon = load_csv(f, "lat_g"), load_csv(f, "long_g")
    assert lat.offset_s == 0.0 and lon.offset_s == pytest.approx(1.0)
    assert any("no value in the file's first 100 row(s)" in w and "starts at 1 s" in w for w in lon.warnings)
    assert lon.t[np.argmin(lon.a)] + lon.offset_s == pytest.approx(5.0)
    both = with_longitudinal(lat, lon)
    assert both.t[np.argmax(both.a)] == pytest.approx(both.t[np.argmin(both.a_long)])     # in step
    assert both.t[np.argmax(both.a)] + both.offset_s == pytest.approx(5.0)
    assert any("both cut to the span they share, [1.000, 10.000] s" in w for w in both.warnings)
    win = both.window(4.0, 6.0)
    assert win.t[np.argmax(win.a)] == pytest.approx(1.0) and win.t[np.argmin(win.a_long)] == pytest.approx(1.0)
    assert lon.window(4.0, 6.0).t[np.argmin(lon.window(4.0, 6.0).a)] == pytest.approx(1.0)
    assert any("window start 0 s is before the signal's first value at 1 s" in w for w in lon.window(0.0, 6.0).warnings)


def test_a_column_with_empty_last_cells_is_not_held_at_its_last_value(tmp_path):
    # adversarial report: the longitudinal column's empty last 2 s were filled with its last value
    from tiltmpc.signals.signal import with_longitudinal
    f = tmp_path / "trail.csv"
    _peaks_file(f, trail_empty_s=2.0)
    lat, lon = load_csv(f, "lat_g"), load_csv(f, "long_g")
    assert lon.duration == pytest.approx(8.0) and any("no value in the file's last 200 row(s)" in w for w in lon.warnings)
    both = with_longitudinal(lat, lon)
    assert both.duration == pytest.approx(8.0) and both.offset_s == 0.0


def test_a_file_sampled_at_1_khz_or_faster_is_low_passed_not_refused(tmp_path):
    # docs check: an exact 1000 Hz file (and 2 kHz) was refused "rate_hz = 1000.0000000001 Hz must lie
    # in [5, 1000] Hz", a rate the user never gave; the README says it is low-passed to the grid
    for rate in (1000.0, 2000.0):
        t = np.arange(0, int(2 * rate) + 1) / rate
        f = tmp_path / f"f{int(rate)}.csv"
        f.write_text("t,ay\n" + "".join(f"{x:.4f},{0.1 * np.sin(x):.6f}\n" for x in t))
        sig = load_csv(f, "ay")
        assert sig.dt == pytest.approx(0.01) and any("resampled to 100 Hz after a" in w for w in sig.warnings)


def test_a_python_signal_with_non_finite_accelerations_is_refused():
    # docs check: the README says a Signal built in Python is checked as a file's is (finite)
    from tiltmpc.signals.signal import Signal
    with pytest.raises(SignalError, match="a holds 10 non-finite sample"):
        Signal(t=np.arange(10) * 0.01, a=np.full(10, np.nan))


@pytest.mark.parametrize("key, value", [("rows_after_header", -1), ("rows_after_header", 1.5), ("skip_rows", -1),
                                        ("skip_rows", True)])
def test_row_counts_must_be_whole_numbers_of_rows(tmp_path, key, value):
    # adversarial report: -1 was accepted (and advised "--rows-after-header 0"), 1.5 a TypeError
    p = write(tmp_path / "d.csv", "t,ay\n" + "".join(f"{0.01 * k:.2f},0.1\n" for k in range(50)))
    with pytest.raises(SignalError, match=f"{key} = {value!r} must be a whole number of rows"):
        load_csv(p, "ay", **{key: value})


@pytest.mark.parametrize("t0, t1", [(-5.0, None), (None, -1.0), (float("nan"), None)])
def test_a_window_before_the_files_start_is_refused(t0, t1):
    # adversarial report: t_start_s = -5 was accepted without a word
    from tiltmpc.signals.signal import Signal
    sig = Signal(np.arange(200) * 0.01, np.zeros(200))
    with pytest.raises(SignalError, match="must be a finite time >= 0 s"):
        sig.window(t0, t1)


def test_a_unit_given_against_the_column_names_is_a_warning(tmp_path):
    # adversarial report: --unit g on `ay [m/s2]` was used without a word (peak 2: under the 2.5 g check)
    p = write(tmp_path / "d.csv", "t,ay [m/s2],lat_acc_ms2\n" + "".join(f"{0.01 * k:.2f},2.0,2.0\n" for k in range(50)))
    s = load_csv(p, "ay [m/s2]", unit="g")
    assert any("column 'ay [m/s2]' says m/s2 in its name; read as g, the unit given" in w for w in s.warnings)
    assert not any("says" in w for w in load_csv(p, "ay [m/s2]", unit="m/s2").warnings)
    assert load_csv(p, "lat_acc_ms2").a[0] == pytest.approx(2.0)          # `_ms2` is m/s^2, not g


def test_two_python_signals_that_do_not_start_at_zero_pair_by_their_own_times():
    # review: with_longitudinal took a signal's span as offset_s + duration, assuming t[0] = 0: lateral
    # 0..10 s and longitudinal 2..10 s were cut to [0, 8] and the longitudinal's start value held
    from tiltmpc.signals.signal import Signal, with_longitudinal
    t = np.round(np.arange(0.0, 10.0 + 1e-9, 0.01), 2)
    lat = Signal(t, np.sin(t))
    lon = Signal(t[200:], np.cos(t[200:]))
    both = with_longitudinal(lat, lon)
    assert both.offset_s == pytest.approx(2.0) and both.duration == pytest.approx(8.0)
    np.testing.assert_allclose(both.a_long, np.cos(both.t + 2.0), atol=1e-12)
    np.testing.assert_allclose(both.a, np.sin(both.t + 2.0), atol=1e-12)
    with pytest.raises(SignalError, match="a_long holds 1 non-finite"):
        Signal(t[:3], np.zeros(3), a_long=[0.0, np.nan, 0.0])
    with pytest.raises(SignalError, match="covers \\[2, 10\\] s of its file's time"):
        lon.window(0.0, 1.0)
