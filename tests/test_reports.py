"""What a user reads: the reach hint, summary files, plot.png, comparison.md/.png, the batch's
closing lines and `tiltmpc platform` without --out."""
import csv
import json
import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tiltmpc.cli import main
from tiltmpc.batch.compare import compare
from tiltmpc.batch.compare_report import comparison_bars, comparison_figure, comparison_markdown
from tiltmpc.model.cue import G, TiltTrajectory
from tiltmpc.methods.result import final_state
from tiltmpc.methods.targets import reach_tilt
from tiltmpc.solution import solve
from tiltmpc.problem_file import problem_from_dict
from tiltmpc.batch.results import summary_markdown

ROOT = Path(__file__).resolve().parents[1]


def _bump_csv(path: Path, peak_g: float, hold_to_end: bool = False, duration: float = 20.0) -> None:
    """t [s] at 50 Hz and a [g]: a smooth rise to peak_g, held, then (unless hold_to_end) back to 0."""
    t = np.arange(0.0, duration, 0.02)
    s = lambda x: np.clip(x, 0, 1) ** 2 * (3 - 2 * np.clip(x, 0, 1))
    a = peak_g * s((t - 2.0) / 3.0)
    if not hold_to_end:
        a = a - peak_g * s((t - 10.0) / 3.0)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "a"])
        w.writerows(zip(t, a))


def _solve_cli(tmp_path, csv_path, scale, out="o", capsys=None):
    code = main(["solve", "--signal", str(csv_path), "--column", "a", "--time-column", "t", "--scale", str(scale),
                 "--method", "baseline", "--no-plot", "--out", str(tmp_path / out)])
    return code, capsys.readouterr() if capsys else None


# ------------------------------------------------------------------------------------------
# the hint is the absolute scale to pass
# ------------------------------------------------------------------------------------------
def test_reach_hint_is_the_absolute_scale_accounting_for_the_one_applied(tmp_path, capsys):
    f = tmp_path / "lap.csv"
    _bump_csv(f, 1.5)                           # a track lap's 1.5 g: needs downscaling
    code, cap = _solve_cli(tmp_path, f, 0.25, capsys=capsys)
    m = re.search(r"try scale <= ([0-9.]+) \(the scale applied now is 0\.25\)", cap.err)
    assert m, cap.err
    hint = float(m.group(1))
    # reach of the thesis platform about roll: g sin(theta_max); expected 0.25 * a_max / (0.25 * 1.5 g)
    prob = problem_from_dict({"provenance": "t", "signal": {"kind": "csv", "path": str(f), "column": "a",
                                                            "time_column": "t"}})
    a_max = math.sin(reach_tilt(prob))          # [g]
    assert hint == pytest.approx(a_max / 1.5, rel=5e-3) and hint <= a_max / 1.5
    assert 0.15 < hint < 0.25                   # absolute (~0.21), not the relative factor (~0.85)
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert any(f"try scale <= {m.group(1)}" in w for w in summary["warnings"])
    # passing the hint brings the whole signal within reach
    code, cap = _solve_cli(tmp_path, f, hint, out="o2", capsys=capsys)
    assert "exceeds the largest renderable" not in cap.err
    # summary.md keeps the number whole, however long the message
    row = {"problem": "lap", "method": "nlp", "status": "out_of_reach",
           "message": "x " * 80 + f"try scale <= {hint:.3g} (the scale applied now is 0.25)"}
    md = summary_markdown([row])
    assert f"try scale <= {hint:.3g} (the scale applied now is 0.25)" in md


# ------------------------------------------------------------------------------------------
# final_state
# ------------------------------------------------------------------------------------------
def test_final_state_says_whether_a_result_ends_at_rest(tmp_path, capsys):
    t = np.linspace(0, 2, 201)
    still = TiltTrajectory(t, np.zeros_like(t), np.zeros_like(t), np.zeros_like(t))
    fs = final_state(still)
    assert fs.at_rest is True and fs.at_home is True and fs.t_s == pytest.approx(2.0)
    moving = TiltTrajectory(t, np.full_like(t, math.radians(6)), np.full_like(t, math.radians(-6)),
                            np.zeros_like(t))
    fs = final_state(moving)
    assert fs.at_rest is False and fs.at_home is False and fs.tilt_rad == pytest.approx(math.radians(6))
    assert fs.rate_rad_s == pytest.approx(math.radians(-6))
    # a signal that ends at a sustained 0.1 g: the fit ends still, tilted by about asin(0.1) -
    # right for that signal, so said in final_state but not warned about
    f = tmp_path / "hold.csv"
    _bump_csv(f, 0.1, hold_to_end=True, duration=15.0)
    _, cap = _solve_cli(tmp_path, f, 1.0, capsys=capsys)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["final_state"]["at_rest"] is True and s["final_state"]["at_home"] is False
    assert math.degrees(s["final_state"]["tilt_rad"]) == pytest.approx(math.degrees(math.asin(0.1)), abs=0.5)
    assert set(s["final_state"]) >= {"tilt_rad", "rate_rad_s", "accel_rad_s2", "at_rest", "at_home", "t_s"}
    assert "the trajectory ends" not in cap.err       # holding the reference's last value is expected
    # a trajectory still moving at its end says so in its warnings
    from tiltmpc.methods.result import finish
    prob = problem_from_dict({"provenance": "t", "signal": {"kind": "speed_event", "speed_kmh": [[0.0, 0.0], [3.0, 10.0]],
                                                            "onset_s": 0.3, "lead_s": 0.5, "tail_s": 1.0, "rate_hz": 20.0},
                              "limits": {"max_rate_deg_s": 6.0}})
    tt = prob.signal.t
    w = math.radians(-3.0)
    traj = TiltTrajectory(tt, math.radians(6) + w * tt, np.full_like(tt, w), np.zeros_like(tt))
    res = finish(prob, "test", "optimal", traj)
    assert res.final_state.at_rest is False
    assert any(x.startswith(f"the trajectory ends away from rest at t = {tt[-1]:.3g} s: tilt ") and
               "rate -3.00 deg/s" in x for x in res.warnings), res.warnings


# ------------------------------------------------------------------------------------------
# plot.png
# ------------------------------------------------------------------------------------------
def _overlap(fig, legend, axes) -> bool:
    r = fig.canvas.get_renderer()
    lb = legend.get_window_extent(r)
    return any(lb.overlaps(a.get_window_extent(r)) for a in axes)


def test_solution_plot_has_error_trace_in_mg_and_labelled_limit_lines():
    from tiltmpc.io.plots import solution_figure
    prob = problem_from_dict({"provenance": "t", "axis": "pitch", "signal": {
        "kind": "speed_event", "speed_kmh": [[0.0, 0.0], [3.0, 10.0]], "onset_s": 0.3, "lead_s": 0.5,
        "tail_s": 1.0, "rate_hz": 20.0}, "limits": {"max_rate_deg_s": 6.0}})
    res = solve(prob, "baseline")
    fig = solution_figure(res, prob)
    ax = fig.axes
    assert [a.get_ylabel() for a in ax] == ["acceleration [g]", "error [mg]", "tilt [deg]", "tilt rate [deg/s]"]
    err = ax[1].get_lines()[0].get_ydata()
    assert np.allclose(err, 1e3 * (res.trajectory.a_cue - res.a_ref) / G)
    assert "mg" in ax[0].get_title()
    labels = [t.get_text() for t in ax[3].get_legend().get_texts()]
    assert "rate cap ±6°/s" in labels and "perception threshold ±3°/s" in labels
    three = [ln for ln in ax[3].get_lines() if np.allclose(np.abs(ln.get_ydata()), 3.0)]
    assert len(three) == 2                       # +-3 deg/s drawn
    assert any(t.get_text().startswith("tilt cap") for t in ax[2].get_legend().get_texts())
    fig.canvas.draw()
    assert not any(_overlap(fig, a.get_legend(), [a]) for a in ax)    # legends beside the data


# ------------------------------------------------------------------------------------------
# comparison.md and comparison.png
# ------------------------------------------------------------------------------------------
def _row(problem, method, rms, mx, status="optimal", msg=""):
    return {"problem": problem, "method": method, "status": status, "rms_error_g": str(rms),
            "max_abs_error_g": str(mx), "worst_violation": "0", "worst_violation_limit": "",
            "solve_time_s": "0.1", "message": msg}


def test_two_channel_problems_are_ranked_on_both_channels():
    # new-user report: compare ranked a braking-into-a-curve fit on its lateral channel alone
    # (56.8 mg where rms_error_g_total was 88.2 mg); a two-channel row ranks on sqrt(lat^2 + long^2)
    def two(method, lat, lon, ex_lat, ex_lon):
        r = _row("brake_curve", method, lat, 0.1)
        r.update(axis="roll", rms_error_g_long=str(lon), rms_error_g_total=str(math.hypot(lat, lon)),
                 executed_rms_error_g=str(ex_lat), executed_rms_error_g_long=str(ex_lon))
        return r
    # the NLP is better on the lateral channel, much worse on the longitudinal
    rows = [two("baseline", 0.05, 0.01, 0.05, 0.01), two("nlp", 0.04, 0.08, 0.04, 0.08),
            two("freeform", 0.01, 0.01, 0.01, 0.01)]
    comp = compare(rows)
    e = comp.problems[0]
    assert e["nlp_rms_ratio"] == pytest.approx(math.hypot(0.04, 0.08) / math.hypot(0.05, 0.01))
    assert comp.totals["nlp"]["wins"] == 0
    md = comparison_markdown(comp)
    assert f"| brake_curve | nlp | {1e3 * math.hypot(0.04, 0.08):.3g} | {1e3 * math.hypot(0.04, 0.08):.3g} |" in md
    # a one-channel roll row keeps its channel (its executed longitudinal cue is cross-axis motion)
    one = _row("lane", "baseline", 0.05, 0.1)
    one.update(axis="roll", rms_error_g_long="0", rms_error_g_total="0.05", executed_rms_error_g="0.06",
               executed_rms_error_g_long="0.001")
    from tiltmpc.batch.results import rms_figure
    assert rms_figure(one, True) == 0.06 and rms_figure(one, False) == 0.05
    # cells missing (an older row): the total from the channels; no executed longitudinal figure
    # in one row ranks the pair on the fitted totals, not a nan ratio
    short = two("nlp", 0.04, 0.08, 0.04, 0.08)
    short["rms_error_g_total"] = ""
    assert rms_figure(short, False) == pytest.approx(math.hypot(0.04, 0.08))
    no_long = two("nlp", 0.04, 0.08, 0.04, 0.08)
    no_long["executed_rms_error_g_long"] = ""
    e = compare([two("baseline", 0.05, 0.01, 0.05, 0.01), no_long]).problems[0]
    assert e["nlp_rms_ratio"] == pytest.approx(math.hypot(0.04, 0.08) / math.hypot(0.05, 0.01))


ROWS = [_row("exact", "baseline", 0.002, 0.01), _row("exact", "nlp", 1e-9, 1e-8), _row("exact", "freeform", 1e-17, 1e-16),
        _row("hard", "baseline", 0.04, 0.10), _row("hard", "nlp", 0.02, 0.12), _row("hard", "freeform", 0.01, 0.05),
        _row("log", "baseline", "", "", "skipped", "DataMissingError: log file 'x.csv' not found"),
        _row("log", "nlp", "", "", "skipped", "DataMissingError: log file 'x.csv' not found")]


def test_comparison_md_leads_with_a_short_table_in_mg():
    md = comparison_markdown(compare(ROWS))
    head = md.split("## Totals")[0]
    assert "| problem | method | RMS [mg] | executed RMS [mg] | max [mg] | × bound | status |" in head
    # the bound of 'exact' is 1e-17 g: clipped at 1 mg, so the NLP's 1e-9 g is 1x, baseline 2x
    assert "| exact | baseline | 2 | — | 10 | 2 | optimal |" in head
    assert "| exact | nlp | 1e-06 | — | 1e-05 | 1 | optimal |" in head
    assert "| hard | nlp | 20 | — | 120 | 2 | optimal |" in head
    # a row not solved is listed under "Skipped and failed", not as a row of dashes up front
    assert "| log | nlp |" not in head
    assert "clipped below at 1 mg" in head
    assert "RMS better on 2/2" in md and "MAX better on 1/2, equal on 0, worse on 1 (hard (×1.2))" in md
    assert "median" in md and "worst" in md and "range" not in md
    assert "- log nlp: **skipped** — DataMissingError" in md
    assert md.index("## Totals") < md.index("## Details")
    assert max(len(ln.split("|")) for ln in head.splitlines()) - 2 == 7        # 7 columns up front
    # with the execution stage's figures the fitted and executed RMS stand side by side
    rows = [dict(r, executed_rms_error_g=str(2 * float(r["rms_error_g"] or 0) + 1e-3)) for r in ROWS[:6]]
    md2 = comparison_markdown(compare(rows))
    assert "| hard | nlp | 20 | 41 | 120 |" in md2 and "executed RMS [g]" in md2.split("## Details")[1]


def test_comparison_png_is_relative_to_the_bound_marks_skipped_and_keeps_the_legend_clear(tmp_path):
    comp = compare(ROWS)
    d = comparison_bars(comp)
    assert d["relative"] and d["methods"] == ["baseline", "nlp"]
    vals = [v for p in d["panels"].values() for vs in p.values() for v in vs if math.isfinite(v)]
    assert min(vals) >= 1.0 - 1e-12 and max(vals) < 1e3          # no 1e-17 or 1e13 on the axis
    assert d["panels"]["rms"]["baseline"][:2] == pytest.approx([2.0, 4.0])
    assert d["marked"] == {"log": "skipped"}
    fig = comparison_figure(comp)
    fig.canvas.draw()
    assert all(a.get_ylim()[0] >= 0.5 for a in fig.axes)
    assert not _overlap(fig, fig.legends[0], fig.axes)
    assert [t.get_text() for t in fig.axes[1].get_xticklabels()] == ["exact", "hard", "log (skipped)"]
    assert "free-form bound" in [t.get_text() for t in fig.legends[0].get_texts()]
    # without free-form rows: absolute mg with a stated floor
    d2 = comparison_bars(compare([r for r in ROWS if r["method"] != "freeform"]))
    assert not d2["relative"] and d2["floor"] == 1.0
    assert d2["panels"]["rms"]["nlp"][0] == pytest.approx(1.0)   # 1e-9 g shown at the 1 mg floor


# ------------------------------------------------------------------------------------------
# skipped rows at the end of a batch; no citation of files not in the repo
# ------------------------------------------------------------------------------------------
def test_batch_prints_skipped_rows_with_their_reason(tmp_path, capsys):
    (tmp_path / "missing_log.toml").write_text('provenance = "test"\n[signal]\nkind = "csv"\nformat = "can"\n'
                                               'path = "no/such/log.csv"\ncolumn = "Lateral Gs"\n')
    code = main(["batch", str(tmp_path / "missing_log.toml"), "--methods", "baseline,nlp", "--quiet",
                 "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 0
    assert "skipped 2 results of 1 problems" in out
    assert "  skipped: missing_log (baseline, nlp): DataMissingError: log file 'log.csv' not found" in out
    assert "TILTMPC_DATA" in out


def test_no_file_cites_a_document_outside_the_repository():
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    bad = []
    for f in files:
        p = ROOT / f
        if p.suffix in (".png", ".elf", ".bin") or not p.is_file():
            continue
        text = p.read_text(errors="replace")
        for word in ("REFERENCE.md", "DESIGN.md"):
            if word in text and f != "tests/test_reports.py":
                bad.append(f"{f}: {word}")
    assert not bad, bad


# ------------------------------------------------------------------------------------------
# `tiltmpc platform` without --out prints only
# ------------------------------------------------------------------------------------------
def test_platform_without_out_prints_only(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["platform", "--directions", "8"]) == 0
    out = capsys.readouterr().out
    assert "max roll" in out and "printed only; give --out DIR" in out
    assert list(tmp_path.iterdir()) == []
    assert main(["platform", "--directions", "8", "--out", "w"]) == 0
    assert f"-> {Path('w') / 'platform.json'}" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "w").iterdir()) == ["platform.json", "reachable_tilt.png"]


def test_two_channel_plot_title_gives_both_channels_and_their_total():
    # the title gave the lateral RMS alone on a braking-into-a-turn fit, whose error is mostly longitudinal
    from tiltmpc.io.plots import solution_figure
    from test_classic import _two_channel_problem
    prob = _two_channel_problem()
    res = solve(prob, "classic")
    m = res.metrics
    title = solution_figure(res, prob).axes[0].get_title()
    assert f"RMS error {1e3 * m.rms_error_g_total:.3g} mg" in title
    assert f"lateral {1e3 * m.rms_error_g:.3g}" in title and f"longitudinal {1e3 * m.rms_error_g_long:.3g})" in title
    assert m.rms_error_g_long > 0.0


def test_a_level_end_asked_for_by_end_at_home_is_no_surprise():
    # numeric review: with end_at_home = true the free form ended level and at rest as asked, and
    # was warned "ends at rest but not at the tilt that holds the reference's last value"
    from dataclasses import replace as rep
    from tiltmpc.methods.result import FinalState, end_warning
    prob = problem_from_dict({"provenance": "t", "signal": {"kind": "speed_event", "speed_kmh": [[0.0, 0.0], [3.0, 10.0]],
                                                            "onset_s": 0.3, "lead_s": 0.5, "tail_s": 0.0, "rate_hz": 20.0}})
    level = FinalState(t_s=4.0, tilt_rad=0.0, rate_rad_s=0.0, accel_rad_s2=0.0)
    assert abs(prob.signal.a[-1]) > 0.3 and end_warning(prob, level) is not None       # 2.7 deg held
    asked = rep(prob, settings=rep(prob.settings, end_at_home=True))
    assert end_warning(asked, level) is None
