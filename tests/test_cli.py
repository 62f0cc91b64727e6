"""The CLI's contract: output files, exact column names, summary keys, clear errors."""
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from tiltmpc.cli import main
from tiltmpc.model.cue import G

EXP1 = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"


def read_csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], float)


def test_solve_problem_writes_contract_files(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["solve", str(EXP1), "--method", "baseline", "--out", str(out)]) == 0
    header, data = read_csv(out / "trajectory.csv")
    assert header == ["t", "a_ref", "theta", "omega", "alpha", "a_cue", "pitch", "pitch_rate", "pitch_accel",
                      "surge", "sway", "a_ref_long", "a_cue_long"]     # columns are only ever appended
    s = json.loads((out / "summary.json").read_text())
    for key in ("method", "status", "rms_error_g", "max_abs_error_g", "solve_time_s", "limits", "segments"):
        assert key in s
    assert set(s["limits"]) >= {"max_rate_rad_s", "max_accel_rad_s2", "max_tilt_rad"}
    assert s["method"] == "baseline"
    assert set(s["segments"][0]) >= {"T", "t_acc", "t_dec", "omega_max"}
    assert (out / "plot.png").stat().st_size > 1000
    # the summary's error is the trajectory's: recompute from the CSV (SI columns)
    err = (data[:, 5] - data[:, 1]) / G
    assert s["rms_error_g"] == pytest.approx(math.sqrt(np.mean(err ** 2)), rel=1e-6)
    assert "exp1_benchmark: baseline" in capsys.readouterr().out


def test_solve_ad_hoc_csv(tmp_path):
    t = np.arange(0, 6, 0.01)
    a = np.clip(t - 1, 0, 2) * 0.05                     # ramp to 0.1 g
    p = tmp_path / "sig.csv"
    p.write_text("time,lat\n" + "\n".join(f"{x:.2f},{y:.6f}" for x, y in zip(t, a)) + "\n")
    out = tmp_path / "o"
    rc = main(["solve", "--signal", str(p), "--column", "lat", "--unit", "g", "--time-column", "time",
               "--max-rate-deg", "3", "--method", "nlp", "--out", str(out), "--no-plot"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["limits"]["max_rate_rad_s"] == pytest.approx(math.radians(3))
    header, data = read_csv(out / "trajectory.csv")
    assert np.all(np.abs(data[:, 3]) <= math.radians(3) * (1 + 1e-9))
    assert s["rms_error_g"] < 0.01


@pytest.mark.parametrize("args, match", [
    (["--signal", "{csv}", "--column", "nope"], "no column 'nope'"),
    (["--signal", "{csv}", "--column", "lat", "--unit", "furlongs"], "unit 'furlongs'"),
    (["--signal", "{csv}", "--column", "lat", "--max-rate-deg", "-3"], "--max-rate-deg = -3.0 deg/s must be a finite number > 0 deg/s"),
    (["--signal", "{csv}", "--column", "lat", "--max-tilt-deg", "inf"], "--max-tilt-deg = inf deg must be a finite"),
    (["--signal", "{csv}", "--column", "lat", "--longitudinal-column", "lat"],
     "the longitudinal column 'lat' is the lateral column too"),
    (["--signal", "{csv}", "--column", "lat", "--rate-hz", "0"], "rate_hz = 0.0 Hz must lie in [5, 1000] Hz"),
    (["--signal", "{csv}", "--column", "lat", "--rate-hz", "0.5"], "rate_hz = 0.5 Hz must lie in [5, 1000] Hz"),
    (["--signal", "{csv}", "--column", "lat", "--lowpass-hz", "0"], "low-pass cutoff 0.0 Hz must lie in (0, 50) Hz"),
    (["{missing}"], "does not exist"),
    ([], "give a PROBLEM.toml"),
])
def test_bad_input_is_one_clear_line(tmp_path, capsys, args, match):
    p = tmp_path / "sig.csv"
    p.write_text("t,lat\n0,0\n0.01,0.01\n0.02,0.02\n")
    args = [a.format(csv=p, missing=tmp_path / "missing.toml") for a in args]
    assert main(["solve", *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert match in err
    assert "Traceback" not in err


def test_ad_hoc_flags_with_a_problem_file_are_refused(tmp_path, capsys):
    rc = main(["solve", str(EXP1), "--max-rate-deg", "1", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "--max-rate-deg: it applies to an ad hoc --signal only" in capsys.readouterr().err


def test_a_trajectory_beyond_its_limits_exits_non_zero(tmp_path, capsys):
    # the thesis baseline caps the rate only: with a 2 deg tilt cap it tilts past it
    t = np.arange(0, 8, 0.01)
    p = tmp_path / "sig.csv"
    p.write_text("t,lat\n" + "\n".join(f"{x:.2f},{0.1 if x > 1 else 0.0}" for x in t) + "\n")
    out = tmp_path / "o"
    rc = main(["solve", "--signal", str(p), "--column", "lat", "--max-tilt-deg", "2", "--method", "baseline",
               "--out", str(out), "--no-plot"])
    assert rc == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "violates_limits"
    assert s["violations"]["tilt_rad"] > 0


@pytest.mark.parametrize("method", ["nlp", "freeform"])
def test_trajectory_csv_respects_the_limits_when_recomputed(tmp_path, method):
    # every reported trajectory respects its limits, checked from trajectory.csv alone
    exp3 = EXP1.parent / "exp3_drift.toml"
    out = tmp_path / method
    assert main(["solve", str(exp3), "--method", method, "--out", str(out), "--no-plot"]) == 0
    s = json.loads((out / "summary.json").read_text())
    lim = s["limits"]
    _, d = read_csv(out / "trajectory.csv")
    t, theta, omega, alpha, a_cue = d[:, 0], d[:, 2], d[:, 3], d[:, 4], d[:, 5]
    tol = 1 + 1e-6
    assert np.max(np.abs(omega)) <= lim["max_rate_rad_s"] * tol
    assert np.max(np.abs(alpha)) <= lim["max_accel_rad_s2"] * tol
    assert np.max(np.abs(theta)) <= lim["max_tilt_rad"] * tol
    # the columns are consistent: theta integrates omega (trapezoidal rule), a_cue is Eq. 4 with r
    integrated = np.concatenate([[0.0], np.cumsum(np.diff(t) * (omega[1:] + omega[:-1]) / 2)])
    assert np.max(np.abs(integrated - theta)) < 2e-4
    assert a_cue == pytest.approx(G * np.sin(theta) + s["head_lever_m"] * alpha, abs=1e-8)
    # mean rate over each sample interval from theta alone stays within the cap too
    assert np.max(np.abs(np.diff(theta) / np.diff(t))) <= lim["max_rate_rad_s"] * tol
    # and the legs of the platform stay inside the stroke (setpoints were written)
    assert (out / "setpoints.csv").is_file()
    _, sp = read_csv(out / "setpoints.csv")
    assert sp[:, 1:7].min() >= s["leg_min_m"] - 1e-12 and sp[:, 1:7].max() <= s["leg_max_m"] + 1e-12


# --------------------------------------------------------------------------------------
# Ad hoc mode on real-looking logs: what a new user types and reads
# --------------------------------------------------------------------------------------
def _racechrono_export(path, n=1500, dt=0.04, laps=(7, 8, 9)):
    """A RaceChrono v9 export of three laps (title line, preamble, header, units, sources)."""
    lines = ["This file is created using RaceChrono Pro v9.1.3 ( http://racechrono.com/ ).", "Format,3",
             'Session title,"Club"', "Session type,Lap timing", 'Track name,"Home"', "Driver name,",
             "Created,01/06/2026,10:00", "Note,", "",
             "timestamp,lap_number,elapsed_time,speed,lateral_acc,longitudinal_acc",
             "unix time,,s,m/s,G,G", ",,,100: gps,calc,calc"]
    for i in range(n):
        t = 300.0 + dt * i
        lap = laps[min(3 * i // n, 2)]
        lines.append(f"{1.78e9 + t:.2f},{lap},{t:.2f},25.0,{0.12 * math.sin(t / 3):.5f},{0.05:.5f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _solve(args, capsys):
    rc = main(["solve", *args])
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    return rc, out.out, out.err


def test_elapsed_time_is_detected_and_said(tmp_path, capsys):
    # a 50 Hz log with an 'Elapsed_Time' column: never read at an assumed 100 Hz
    t = np.arange(0, 8, 0.02)
    p = tmp_path / "lap.csv"
    p.write_text("idx_speed,Elapsed_Time,lat\n" + "\n".join(f"{20 + 0.1 * math.sin(x):.3f},{x + 100:.2f},"
                                                       f"{0.05 * min(x, 2):.4f}" for x in t) + "\n")
    rc, out, err = _solve(["--signal", str(p), "--column", "lat", "--method", "baseline", "--out",
                           str(tmp_path / "o"), "--no-plot"], capsys)
    assert rc == 0
    assert "time 'Elapsed_Time' [s] (auto-detected)" in err
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["signal_duration_s"] == pytest.approx(7.98)


def test_no_time_column_needs_rate_hz(tmp_path, capsys):
    p = tmp_path / "n.csv"
    p.write_text("lat,other\n" + "\n".join(f"{0.01 * (i % 5)},{(i * 7) % 3}" for i in range(300)) + "\n")
    base = ["--signal", str(p), "--column", "lat", "--method", "baseline", "--no-plot"]
    rc, _, err = _solve(base + ["--out", str(tmp_path / "a")], capsys)
    assert rc == 2 and "no time column found" in err and "--rate-hz N" in err
    rc, _, err = _solve(base + ["--rate-hz", "50", "--out", str(tmp_path / "b")], capsys)
    assert rc == 0 and "no time column: rows at the given 50 Hz" in err
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["signal_duration_s"] == pytest.approx(299 / 50)


def test_racechrono_export_ad_hoc(tmp_path, capsys):
    p = _racechrono_export(tmp_path / "session.csv")
    out = str(tmp_path / "o")
    rc, stdout, err = _solve(["--signal", str(p), "--lap", "8", "--t-start", "2", "--t-end", "12",
                              "--method", "baseline", "--out", out, "--no-plot"], capsys)
    assert rc == 0, err
    assert "says it is a RaceChrono export: read as --format racechrono" in err
    assert "column 'lateral_acc' [g], source 'calc', lap 8" in err and "window [2, 12] s" in err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["signal_duration_s"] == pytest.approx(10.0)
    # forced generic: the error says what it saw and what to type
    rc, _, err = _solve(["--signal", str(p), "--format", "generic", "--column", "lateral_acc", "--out", out], capsys)
    assert rc == 2 and "looks like a RaceChrono export: use --format racechrono" in err
    rc, _, err = _solve(["--signal", str(p), "--lap", "3", "--out", out], capsys)
    assert rc == 2 and "lap 3 has 0 rows; laps present are [7, 8, 9]" in err
    plain = tmp_path / "plain.csv"
    plain.write_text("t,lat\n0,0\n0.01,0\n0.02,0\n")
    rc, _, err = _solve(["--signal", str(plain), "--column", "lat", "--lap", "2", "--out", out], capsys)
    assert rc == 2 and "--lap do(es) not apply to a generic CSV" in err


def test_can_style_csv_ad_hoc(tmp_path, capsys):
    rng = np.random.default_rng(3)
    ts = 700 + np.cumsum(rng.uniform(0.05, 0.11, 120))
    p = tmp_path / "can.csv"
    p.write_text("Time,Seconds,Speed (MPH),Lateral Gs\n" + "\n".join(
        f"2026-05-01 09:{int(x // 60) % 60:02d}:{x % 60:09.6f},{x:.6f},30,{0.1 * min(max(x - 702, 0), 1):.2f}"
        for x in ts) + "\n")
    out = str(tmp_path / "o")
    rc, _, err = _solve(["--signal", str(p), "--out", out], capsys)
    assert rc == 2 and "--column NAME; columns are ['Time', 'Seconds', 'Speed (MPH)', 'Lateral Gs']" in err
    rc, _, err = _solve(["--signal", str(p), "--column", "Lateral Gs", "--method", "baseline", "--out", out,
                         "--no-plot"], capsys)
    assert rc == 0 and "column 'Lateral Gs' [g, from its name], time 'Seconds' [s] (auto-detected)" in err
    rc, _, err = _solve(["--signal", str(p), "--format", "can", "--time-column", "Time", "--method", "baseline",
                         "--out", out, "--no-plot"], capsys)
    assert rc == 0 and "CAN log can.csv, column 'Lateral Gs' [g], time 'Time' [s]" in err


@pytest.mark.parametrize("unit, factor", [("G", G), ("g", G), ("m/s^2", 1.0), ("M/S2", 1.0), ("mg", G / 1000)])
def test_unit_spellings_on_the_command_line(tmp_path, capsys, unit, factor):
    p = tmp_path / "u.csv"
    p.write_text("t,lat\n" + "\n".join(f"{0.01 * i:.2f},{0.1 if i > 100 else 0}" for i in range(400)) + "\n")
    rc, _, err = _solve(["--signal", str(p), "--column", "lat", "--unit", unit, "--method", "baseline",
                         "--out", str(tmp_path / "o"), "--no-plot", "--max-tilt-deg", "80"], capsys)
    assert rc in (0, 1), err
    _, d = read_csv(tmp_path / "o" / "trajectory.csv")
    assert d[:, 1].max() == pytest.approx(0.1 * factor)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    if unit.lower() in ("m/s^2", "m/s2"):        # 0.1 m/s2 peak: the unit is doubted in the summary
        assert any("read as m/s2 peaks at only 0.1 m/s2" in w for w in s["warnings"])


def test_load_warnings_reach_the_output_and_summary(tmp_path, capsys):
    rows = [f"{0.01 * i:.2f},{0.05 if i > 100 else 0}" for i in range(400)]
    rows[200] = "2.00,nan"
    rows[250] = "2.50,0.05,9"
    p = tmp_path / "w.csv"
    p.write_text("t,lat\n" + "\n".join(rows) + "\n")
    rc, _, err = _solve(["--signal", str(p), "--column", "lat", "--method", "baseline",
                         "--out", str(tmp_path / "o"), "--no-plot"], capsys)
    assert rc == 0
    w = json.loads((tmp_path / "o" / "summary.json").read_text())["warnings"]
    assert any("in 1 row(s) (line 202)" in x for x in w) and any("skipped (line 252)" in x for x in w)
    assert "warning: w.csv: column 'lat' is empty, NaN or infinite in 1 row(s) (line 202)" in err


def test_unknown_key_message_at_the_cli(tmp_path, capsys):
    p = tmp_path / "p.toml"
    p.write_text('[signal]\nkind = "roundabout"\nlowpas_hz = 1.0\n')
    rc, _, err = _solve([str(p), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2
    assert "unknown [signal] key 'lowpas_hz' (did you mean 'lowpass_hz'?)" in err
    for key in ("lowpass_hz", "scale", "t_start_s", "t_end_s", "radius_m", "speed_kmh"):
        assert key in err


@pytest.mark.parametrize("make, match", [
    (lambda d: (d / "p.toml").write_bytes(b'name = "\xff"\n[signal]\nkind = "roundabout"\n') and d / "p.toml",
     "p.toml: line 1 is not UTF-8 text"),
    (lambda d: (d / "s.csv").write_bytes(b"t,lat\n0,0\n0.01,\xe9\n") and d / "s.csv", "s.csv: line 3 is not UTF-8"),
    (lambda d: (d / "s.csv").write_text("t,lat\n0,0\n0.01," + "1" * 200_000 + "\n") and d / "s.csv",
     "line 3: a field longer than"),
])
def test_unreadable_inputs_are_one_line_no_traceback(tmp_path, capsys, make, match):
    f = make(tmp_path)
    args = [str(f)] if f.suffix == ".toml" else ["--signal", str(f), "--column", "lat"]
    rc, _, err = _solve(args + ["--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and match in err and len(err.strip().splitlines()) == 1


def test_a_problem_pointed_at_a_secret_file_does_not_leak_it(tmp_path, capsys):
    secret = tmp_path / "shadow"
    secret.write_text("root:$6$s3cr3tSalt$hash:19700:0:99999:7:::\n" * 3)
    p = tmp_path / "lib" / "leak.toml"
    p.parent.mkdir()
    p.write_text(f'name = "leak"\n[signal]\nkind = "csv"\npath = "{secret}"\ncolumn = "lat"\n')
    rc, out, err = _solve([str(p), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and str(secret) in err and "s3cr3t" not in err + out
    out_dir = tmp_path / "b"
    main(["batch", str(p.parent), "--methods", "baseline", "--out", str(out_dir), "--no-plot", "--quiet"])
    captured = capsys.readouterr()
    for f in out_dir.rglob("*"):
        if f.is_file():
            assert "s3cr3t" not in f.read_text(errors="replace"), f.name
    assert "s3cr3t" not in captured.out + captured.err


def test_solve_says_what_it_is_doing_on_a_terminal_only(tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "o")
    import sys

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    rc, _, err = _solve([str(EXP1), "--method", "baseline", "--out", out, "--no-plot"], capsys)
    assert rc == 0
    assert f"tiltmpc solve: loading {EXP1} ..." in err
    assert "tiltmpc solve: solving exp1_benchmark with method baseline (901 samples, 9.0 s) ..." in err
    assert f"tiltmpc solve: writing {out} ..." in err
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    rc, _, err = _solve([str(EXP1), "--method", "baseline", "--out", out, "--no-plot", "--quiet"], capsys)
    assert rc == 0 and "tiltmpc solve:" not in err and "note:" not in err    # warnings may still print
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)
    rc, stdout, err = _solve([str(EXP1), "--method", "baseline", "--out", out, "--no-plot"], capsys)
    assert rc == 0 and "tiltmpc solve:" not in err and "exp1_benchmark: baseline" in stdout


def test_ms_time_column_at_the_cli(tmp_path, capsys):
    # 6 s at 1 kHz stamped in whole milliseconds: refused as seconds, accepted with --time-unit ms
    p = tmp_path / "ms.csv"
    p.write_text("time,lat\n" + "\n".join(f"{i},{0.05 if i > 1000 else 0}" for i in range(6001)) + "\n")
    base = ["--signal", str(p), "--column", "lat", "--method", "baseline", "--no-plot"]
    rc, _, err = _solve(base + ["--out", str(tmp_path / "a")], capsys)
    assert rc == 2 and "looks like ms (1000 Hz): pass --time-unit ms (time_unit = \"ms\"" in err
    rc, _, err = _solve(base + ["--time-unit", "ms", "--out", str(tmp_path / "b")], capsys)
    assert rc == 0 and "time 'time' [ms]" in err
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["signal_duration_s"] == pytest.approx(6.0)


@pytest.mark.parametrize("argv, match", [
    (["virtual-platform", "--seed", "-1"], "--seed -1 must be a whole number >= 0"),
    (["virtual-platform", "--tcp", "70000"], r"--tcp 70000 must lie in \[0, 65535\]"),
    (["virtual-platform", "--tcp", "x"], "--tcp 'x' is not a whole number"),
    (["run", "{exp1}", "--virtual", "--seed", "-1", "--out", "{out}"], "--seed -1 must be a whole number >= 0"),
    (["replay", "{exp1}", "--to", "outsim://127.0.0.1:47500", "--id", "99999999999"],
     r"--id 99999999999 must lie in \[-2147483648, 2147483647\]"),
])
def test_bad_arguments_are_usage_errors_not_tracebacks(tmp_path, capsys, argv, match):
    # each gave a traceback before (numpy's seed, struct's int32), in the command or in its child
    import re
    exp1 = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
    with pytest.raises(SystemExit) as e:
        main([a.format(exp1=exp1, out=tmp_path / "o") for a in argv])
    err = capsys.readouterr().err
    assert e.value.code == 2 and re.search(match, err) and "Traceback" not in err


def test_a_bad_boot_counter_file_is_one_clear_line(tmp_path, capsys):
    from tiltmpc_drivers.nonce import next_boot_counter
    from tiltmpc.errors import ProblemError
    with pytest.raises(ProblemError, match="cannot be read"):
        next_boot_counter(tmp_path)                     # a directory
    (tmp_path / "boot").write_text("many\n")
    with pytest.raises(ProblemError, match="does not hold a whole number"):
        next_boot_counter(tmp_path / "boot")
    (tmp_path / "boot").write_text("41\n")
    assert next_boot_counter(tmp_path / "boot") == 42 and (tmp_path / "boot").read_text() == "42\n"


def test_a_solve_into_a_folder_another_writes_is_refused(tmp_path, capsys):
    # two solves into one --out mixed their files under a manifest that matched them all
    from tiltmpc.io.outdir import FolderLock
    exp1 = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"
    out = tmp_path / "o"
    out.mkdir()
    with FolderLock(out, "tiltmpc solve or batch"):
        assert main(["solve", str(exp1), "--method", "baseline", "--out", str(out), "--no-plot"]) == 2
    err = capsys.readouterr().err
    assert "is in use by another tiltmpc solve or batch (pid" in err and "Traceback" not in err
    assert main(["solve", str(exp1), "--method", "baseline", "--out", str(out), "--no-plot"]) == 0
    assert (out / "manifest.json").exists() and not (out / ".tiltmpc.lock").exists()
