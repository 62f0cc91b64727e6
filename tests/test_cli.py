"""The CLI's contract: output files, exact column names, summary keys, clear errors."""
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from tiltmpc.cli import main
from tiltmpc.cue import G

EXP1 = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp1_benchmark.toml"


def read_csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], float)


def test_solve_problem_writes_contract_files(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["solve", str(EXP1), "--method", "baseline", "--out", str(out)]) == 0
    header, data = read_csv(out / "trajectory.csv")
    assert header == ["t", "a_ref", "theta", "omega", "alpha", "a_cue"]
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
    (["--signal", "{csv}", "--column", "lat", "--max-rate-deg", "-3"], "--max-rate-deg = -3.0 must be > 0"),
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
    assert "--max-rate-deg only apply to an ad hoc --signal" in capsys.readouterr().err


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
    # issue 2: every reported trajectory respects its limits, checked from trajectory.csv alone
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
