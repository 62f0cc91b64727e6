"""Log importers: synthetic files with known content, then the real logs (skipped if absent)."""
import os
from pathlib import Path

import numpy as np
import pytest

from tiltmpc.model.cue import G
from tiltmpc.errors import SignalError
from tiltmpc.signals.importers import DATA_ENV, data_file, load_can, load_racechrono, racechrono_columns, resolve_data_path
from tiltmpc.problem_file import load_problem

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get(DATA_ENV, ROOT.parent / "shared" / "data"))
RC_LOG = DATA / "racechrono_tianma_lap9.csv"
CAN_LOG = DATA / "can_bmw_m235i_austin.csv"


def _racechrono(tmp_path, n=200, dt=0.02, laps=None):
    """A RaceChrono v9 export: preamble, header, units, source rows; 'speed' twice."""
    lines = ["This file is created using RaceChrono Pro v9.1.3 ( http://racechrono.com/ ).", "Format,3",
             'Session title,"Test"', "Session type,Lap timing", 'Track name,"Test"', "Driver name,",
             "Created,31/12/2025,02:54", "Note,", "",
             "timestamp,lap_number,elapsed_time,speed,lateral_acc,longitudinal_acc,speed",
             "unix time,,s,m/s,G,G,m/s",
             ",,,100: gps,calc,calc,200: obd"]
    t = 100.0 + dt * np.arange(n)
    for i, tt in enumerate(t):
        lap = laps[i] if laps is not None else 9
        lines.append(f"{1.7e9 + tt:.2f},{lap},{tt:.2f},{20 + i * 0.01:.3f},{0.5 * np.sin(tt):.5f},"
                     f"{0.01 * (tt - 100):.5f},{21:.1f}")
    p = tmp_path / "rc.csv"
    p.write_text("\n".join(lines) + "\n")
    return p, t


def test_racechrono_parses_preamble_units_and_sources(tmp_path):
    p, t = _racechrono(tmp_path)
    cols = racechrono_columns(p)
    assert ("speed", "m/s", "200: obd") in cols and ("lateral_acc", "G", "calc") in cols
    sig = load_racechrono(p, "lateral_acc", rate_hz=50)
    assert sig.duration == pytest.approx(t[-1] - t[0], abs=1e-6)
    # G -> m/s^2 and the time axis re-based to 0 (values of 0.5 sin(t) at t = t0 + tau)
    assert np.allclose(sig.a, 0.5 * G * np.sin(t[0] + sig.t), atol=0.5 * G * 0.02 ** 2)


def test_racechrono_duplicate_names_need_a_source(tmp_path):
    p, _ = _racechrono(tmp_path)
    with pytest.raises(SignalError, match=r"appears 2 times.*100: gps.*200: obd"):
        load_racechrono(p, "speed", unit="m/s2")
    sig = load_racechrono(p, "speed", source="200: obd", unit="m/s2")
    assert np.allclose(sig.a, 21.0)
    with pytest.raises(SignalError, match="no source 'calc'"):
        load_racechrono(p, "speed", source="calc")
    with pytest.raises(SignalError, match="unit 'm/s'.*not an acceleration"):
        load_racechrono(p, "speed", source="100: gps")


def test_racechrono_lap_filter_and_errors(tmp_path):
    laps = [8] * 20 + [9] * 150 + [10] * 30
    p, t = _racechrono(tmp_path, laps=laps)
    sig = load_racechrono(p, lap=9, rate_hz=50)
    assert sig.duration == pytest.approx(149 * 0.02, abs=1e-6)
    with pytest.raises(SignalError, match=r"laps present are \[8, 9, 10\]"):
        load_racechrono(p, lap=3)
    with pytest.raises(SignalError, match="no column 'yaw'"):
        load_racechrono(p, "yaw")
    bad = tmp_path / "plain.csv"
    bad.write_text("t,a\n0,1\n1,2\n")
    with pytest.raises(SignalError, match="not a RaceChrono"):
        load_racechrono(bad)


def _can(tmp_path, rows, header="Time,Seconds,Lateral Gs,Acceleration Gs"):
    p = tmp_path / "can.csv"
    p.write_text(header + "\n" + "\n".join(rows) + "\n")
    return p


def test_can_irregular_timestamps_are_interpolated(tmp_path):
    rng = np.random.default_rng(7)
    t = 50.0 + np.cumsum(rng.uniform(0.02, 0.15, 120))
    t = np.insert(t, 10, t[10])                       # a repeated timestamp, as CAN loggers do
    lat = 0.1 * (t - t[0])                            # linear: interpolation reproduces it exactly
    rows = [f"2018-04-08 10:31:{i % 60:02d}.0,{tt:.6f},{a:.6f},0.0" for i, (tt, a) in enumerate(zip(t, lat))]
    sig = load_can(_can(tmp_path, rows), rate_hz=20)
    assert sig.dt == pytest.approx(0.05)
    assert np.allclose(sig.a, 0.1 * G * sig.t, atol=1e-5 * G)


def test_can_iso_time_column_and_errors(tmp_path):
    rows = [f"2018-04-08 10:31:{37 + 0.1 * i:09.6f},{i * 0.1:.2f},{0.01 * i:.2f},0" for i in range(30)]
    p = _can(tmp_path, rows)
    sig = load_can(p, time_column="Time", rate_hz=10)
    assert sig.duration == pytest.approx(2.9, abs=1e-6)
    assert np.allclose(sig.a, 0.1 * G * sig.t, atol=1e-6)
    with pytest.raises(SignalError, match="no column 'Yaw'.*Lateral Gs"):
        load_can(p, column="Yaw")
    gap = _can(tmp_path, ["x,0.0,0.1,0", "x,0.1,0.1,0", "x,0.2,0.1,0", "x,0.3,0.1,0", "x,5.0,0.1,0"])
    with pytest.raises(SignalError, match="gap of 4.700 s"):
        load_can(gap)
    text = _can(tmp_path, ["x,0.0,abc,0", "x,0.1,0.1,0"])
    with pytest.raises(SignalError, match="line 2, column 'Lateral Gs': not a number"):
        load_can(text)


def test_data_env_variable_takes_precedence(tmp_path, monkeypatch):
    d = tmp_path / "logs"
    d.mkdir()
    (d / "x.csv").write_text("a\n")
    monkeypatch.setenv(DATA_ENV, str(d))
    assert resolve_data_path(tmp_path / "nowhere" / "x.csv") == d / "x.csv"
    assert data_file({"path": "../nowhere/x.csv"}, tmp_path) == d / "x.csv"
    with pytest.raises(SignalError, match=r"'y.csv' not found"):
        resolve_data_path(tmp_path / "y.csv")
    monkeypatch.delenv(DATA_ENV)
    with pytest.raises(SignalError, match=f"set {DATA_ENV}"):
        resolve_data_path(tmp_path / "y.csv")


needs_logs = pytest.mark.skipif(not (RC_LOG.is_file() and CAN_LOG.is_file()),
                                reason=f"real logs not found in {DATA} (set {DATA_ENV})")


@needs_logs
def test_real_racechrono_log():
    # the public export (killme2008/racechrono-lap-analyzer): 84 s at ~50 Hz, lateral up to +-1.3 g, laps 8-10 at the edges
    sig = load_racechrono(RC_LOG, "lateral_acc")
    assert sig.duration == pytest.approx(84.28, abs=0.01)
    assert np.abs(sig.a).max() / G == pytest.approx(1.32, abs=0.01)
    assert load_racechrono(RC_LOG, lap=9).duration < sig.duration
    assert ("speed", "m/s", "calc") in racechrono_columns(RC_LOG)


@needs_logs
def test_real_can_log():
    # the public CAN log (cloudpose/smartphone_driving_dataset): 342 s, ~12 Hz irregular, lateral quantized to 0.01 g
    sig = load_can(CAN_LOG, "Lateral Gs")
    assert sig.duration == pytest.approx(342.0, abs=0.1)
    assert np.abs(sig.a).max() / G == pytest.approx(0.33, abs=1e-9)
    lon = load_can(CAN_LOG, "Acceleration Gs")
    assert lon.a.min() / G == pytest.approx(-0.35, abs=1e-9)


@needs_logs
def test_log_problems_load_with_sensible_size():
    files = sorted((ROOT / "problems" / "logs").glob("*.toml"))
    assert len(files) >= 4
    for f in files:
        p = load_problem(f)
        assert 5.0 <= p.signal.duration <= 60.0
        assert np.abs(p.signal.a).max() <= G * np.sin(p.limits.max_tilt) * 1.02, f.name


def test_racechrono_damaged_rows_are_reported_by_line(tmp_path):
    p, t = _racechrono(tmp_path)
    lines = p.read_text().splitlines()
    # data start at file line 13; damage lines 20 (empty cell), 30 (ragged), 40 (1_0)
    f = lines[19].split(",")
    f[4] = ""
    lines[19] = ",".join(f)
    lines[29] = ",".join(lines[29].split(",")[:5])
    p.write_text("\n".join(lines) + "\n")
    sig = load_racechrono(p, "lateral_acc", rate_hz=50)
    text = " | ".join(sig.warnings)
    assert "column 'lateral_acc' is empty, NaN or infinite in 1 row(s) (line 20)" in text
    assert "1 row(s) with a field count other than the header's 7 were skipped (line 30)" in text
    f = lines[39].split(",")
    f[4] = "1_0"
    lines[39] = ",".join(f)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(SignalError, match=r"line 40, column 'lateral_acc': not a number \(digit separators"):
        load_racechrono(p, "lateral_acc")


def test_format_detection_and_hint(tmp_path):
    from tiltmpc.signals.importers import detect_format
    from tiltmpc.signals.csv_signal import load_csv

    p, _ = _racechrono(tmp_path)
    assert detect_format(p) == "racechrono"
    plain = tmp_path / "plain.csv"
    plain.write_text("t,a\n0,1\n0.01,2\n")
    assert detect_format(plain) == "generic"
    for load in (lambda: load_csv(p, "lateral_acc"), lambda: load_can(p)):
        with pytest.raises(SignalError, match=r"looks like a RaceChrono export: use --format racechrono"):
            load()


def test_can_time_base_in_ms(tmp_path):
    rows = [f"x,{10 * i},{0.01 * i:.2f},0" for i in range(300)]      # 100 Hz stamped in ms
    p = _can(tmp_path, rows)
    with pytest.raises(SignalError, match=r"time column 'Seconds' read in s .* pass --time-unit ms"):
        load_can(p)
    assert load_can(p, time_unit="ms").duration == pytest.approx(2.99)


def test_log_errors_do_not_echo_content(tmp_path):
    secret = tmp_path / "shadow"
    secret.write_text("root:$6$s3cr3tSalt$hash:19700:0:99999:7:::\nbin:*:19700:0:99999:7:::\n")
    for load in (load_can, load_racechrono):
        with pytest.raises(SignalError) as e:
            load(secret)
        assert "s3cr3t" not in str(e.value) and str(secret) in str(e.value)


def test_can_time_column_is_found_by_its_name_and_naive_stamps_are_utc(tmp_path, monkeypatch):
    # docs check: a CAN log without a "Seconds" column was refused ("no column 'Seconds'") although
    # the README says the time column is detected; adversarial report: naive date-times were read in
    # the machine's zone: a log across a daylight-saving change (America/Chicago) had a 1 h gap
    import time as _time
    p = tmp_path / "dst.csv"
    stamps = [f"2023-11-05 01:59:{30 + 0.1 * i:04.1f}" if 30 + 0.1 * i < 60 else
              f"2023-11-05 02:00:{0.1 * i - 30:04.1f}" for i in range(600)]
    p.write_text("Time,Lateral Gs,Acceleration Gs\n" + "".join(f"{s},{0.001 * i:.3f},0\n" for i, s in enumerate(stamps)))
    if not hasattr(_time, "tzset"):
        pytest.skip("no time.tzset here")
    durations = []
    for tz in ("UTC", "America/Chicago"):
        monkeypatch.setenv("TZ", tz)
        _time.tzset()
        durations.append(load_can(p, rate_hz=10).duration)
    monkeypatch.delenv("TZ")
    _time.tzset()
    assert durations == [pytest.approx(59.9, abs=1e-6)] * 2
    q = tmp_path / "none.csv"
    q.write_text("Clock,Lateral Gs\n1,0\n2,0\n")
    with pytest.raises(SignalError, match="no time column found"):
        load_can(q)
