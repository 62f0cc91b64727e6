"""Two-channel signals, the pose settings and the tilt vs tilt+translation comparison."""
import math
import os
from pathlib import Path

import numpy as np
import pytest

import tiltmpc
from tiltmpc.batch.compare import compare, motion_pairs
from tiltmpc.errors import ProblemError
from tiltmpc.model.platform_file import load_platform, platform_from_dict
from tiltmpc.problem_file import problem_from_dict
from tiltmpc.signals.importers import DATA_ENV, load_can, load_racechrono
from tiltmpc.signals.maneuvers import path_signal
from tiltmpc.units import G

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get(DATA_ENV, ROOT.parent / "shared" / "data"))
TWO_AXIS = ROOT / "problems" / "two_axis"


def test_path_longitudinal_is_dv_dt():
    # 20 -> 10 m/s over 100 m, linear in s: a_long = v dv/ds = -0.1 v; integrating it gives the speed drop
    # (the step at the knots smoothed over onset_s = 0.5 s keeps the speed drop)
    sig = path_signal([{"length_m": 100.0}], speed_kmh=[[0.0, 72.0], [100.0, 36.0]], lead_s=1.0, tail_s=1.0,
                      rate_hz=200.0, longitudinal=True)
    k = np.argmin(np.abs(sig.t - 1.0 - 10 * np.log(20 / 15)))     # v = 15 m/s: v(t) = 20 exp(-0.1 t)
    assert sig.a_long[k] == pytest.approx(-0.1 * 15.0, rel=1e-2)
    assert np.trapezoid(sig.a_long, sig.t) == pytest.approx(-10.0, rel=2e-3)
    # no step: a 2 m/s^2 step spread by a raised cosine of 0.5 s (peak density 2 / 0.5 s)
    assert np.max(np.abs(np.diff(sig.a_long))) * 200 <= 2.0 * 2 / 0.5 * 1.01
    assert path_signal([{"length_m": 100.0}], 50.0).a_long is None      # only when asked


def test_csv_two_columns_and_window_scale_lowpass(tmp_path):
    t = np.arange(0, 10, 0.01)
    f = tmp_path / "log.csv"
    np.savetxt(f, np.c_[t, 0.1 * np.sin(t), -0.2 * np.ones_like(t)], delimiter=",", header="t,ay,ax", comments="")
    d = {"signal": {"kind": "csv", "path": str(f), "column": "ay", "longitudinal_column": "ax", "unit": "g",
                    "t_start_s": 2.0, "scale": 0.5, "lowpass_hz": 2.0},
         "settings": {"cue_model": "rigid-body"}}
    pr = problem_from_dict(d)
    assert pr.two_channel and pr.pose_problem
    assert pr.signal.a_long == pytest.approx(-0.2 * 0.5 * G, rel=1e-9)
    assert pr.signal.a[0] == pytest.approx(0.05 * math.sin(2.0) * G, rel=1e-2)
    assert pr.signal.a_long.size == pr.signal.a.size
    with pytest.raises(ProblemError, match="two channels need"):
        problem_from_dict({**d, "settings": {}})
    with pytest.raises(ProblemError, match="no column 'az'"):
        problem_from_dict({**d, "signal": {**d["signal"], "longitudinal_column": "az"}})


def test_platform_linear_accel_key():
    assert load_platform().max_linear_accel == 0.4             # thesis sec. II.2.2: 0.4 m/s^2
    thesis = load_platform()      # a table that derives from the thesis platform, as a problem's does
    assert platform_from_dict({"max_linear_accel_m_s2": 0.8}, base=thesis).max_linear_accel == 0.8
    with pytest.raises(ProblemError, match="max_linear_accel"):
        platform_from_dict({"max_linear_accel_m_s2": -1.0}, base=thesis)
    with pytest.raises(ProblemError, match="lacks .*base_radius_m"):   # a table on its own gives every key
        platform_from_dict({"max_linear_accel_m_s2": 0.8})


needs_logs = pytest.mark.skipif(not (DATA / "racechrono_tianma_lap9.csv").is_file()
                                or not (DATA / "can_bmw_m235i_austin.csv").is_file(),
                                reason=f"real logs not found in {DATA} (set {DATA_ENV})")


@needs_logs
def test_log_problems_read_both_channels():
    rc = tiltmpc.load_problem(TWO_AXIS / "racechrono_tianma_both.toml")
    lat = load_racechrono(DATA / "racechrono_tianma_lap9.csv", "lateral_acc", rate_hz=50.0).window(40.0, 60.0)
    lon = load_racechrono(DATA / "racechrono_tianma_lap9.csv", "longitudinal_acc", rate_hz=50.0).window(40.0, 60.0)
    assert rc.signal.t.size == lat.t.size
    # scaled 0.18 and low-passed at 1 Hz: compare the means, which the low-pass keeps
    assert np.mean(rc.signal.a_long) == pytest.approx(0.18 * np.mean(lon.a), rel=0.05)
    assert np.mean(rc.signal.a) == pytest.approx(0.18 * np.mean(lat.a), rel=0.05)
    can = tiltmpc.load_problem(TWO_AXIS / "can_austin_both.toml")
    lon = load_can(DATA / "can_bmw_m235i_austin.csv", "Acceleration Gs", rate_hz=50.0).window(15.0, 45.0)
    assert np.mean(can.signal.a_long) == pytest.approx(0.5 * np.mean(lon.a), rel=0.05)


def test_library_pairs_differ_only_by_motion():
    import tomllib
    names = sorted(p.stem for p in TWO_AXIS.glob("*.toml"))
    bases = [n for n in names if not n.endswith("_translation")]
    assert len(bases) >= 6 and all(f"{b}_translation" in names for b in bases)
    two_channel = 0
    for b in bases:
        d0 = tomllib.loads((TWO_AXIS / f"{b}.toml").read_text())
        d1 = tomllib.loads((TWO_AXIS / f"{b}_translation.toml").read_text())
        assert d0["signal"] == d1["signal"] and d0["limits"] == d1["limits"]
        assert d0["settings"] == {"cue_model": "rigid-body", "motion": "tilt"}
        assert d1["settings"] == {"cue_model": "rigid-body", "motion": "tilt+translation"}
        assert d0["provenance"] and d0["name"] == b and d1["name"] == f"{b}_translation"
        two_channel += bool(d0["signal"].get("longitudinal") or d0["signal"].get("longitudinal_column"))
    assert two_channel >= 4


def test_motion_pairs_side_by_side():
    def row(problem, motion, total, method="freeform"):
        return {"problem": problem, "method": method, "status": "optimal", "motion": motion,
                "rms_error_g_total": str(total), "rms_error_g": str(total), "max_abs_error_g": str(2 * total),
                "executed_rms_error_g": str(total), "executed_rms_error_g_long": "0", "max_translation_m": "0.1",
                "worst_violation": "0"}
    rows = [row("a", "tilt", 0.02), row("a_translation", "tilt+translation", 0.005),
            row("b", "tilt", 0.01), row("baseline_only", "tilt", 0.01, "baseline")]
    pairs = motion_pairs(rows)
    assert len(pairs) == 1 and pairs[0]["problem"] == "a" and pairs[0]["gain"] == pytest.approx(4.0)
    from tiltmpc.batch.compare_report import comparison_markdown
    md = comparison_markdown(compare(rows))
    assert "## Tilt alone vs tilt+translation" in md and "| a | freeform | 20 | 5 | 4 |" in md
    # a pitch problem's one channel is the longitudinal one: its executed total counts it once
    pitch = [dict(row("p", "tilt", 0.02), axis="pitch", executed_rms_error_g_long="0.02"),
             dict(row("p_translation", "tilt+translation", 0.01), axis="pitch", executed_rms_error_g_long="0.01")]
    (pp,) = motion_pairs(pitch)
    assert pp["tilt_executed_rms_g"] == pytest.approx(0.02) and pp["executed_gain"] == pytest.approx(2.0)
