"""Batch: rows, error rows, resumability, local processes vs Dask, comparison totals."""
import csv
import shutil
from pathlib import Path

import pytest

from tiltmpc.batch.compare import compare, write_comparison
from tiltmpc.batch.results import summary_markdown
from tiltmpc.batch.runner import discover, input_hash, run_batch
from tiltmpc.cli import main
from tiltmpc.errors import ProblemError

ROOT = Path(__file__).resolve().parents[1]

SHORT = """name = "{name}"
provenance = "test: synthesized speed event"
axis = "pitch"
[signal]
kind = "speed_event"
speed_kmh = [[0.0, 0.0], [{t}, 30.0]]
onset_s = 0.3
lead_s = 0.5
tail_s = 1.0
rate_hz = 50.0
[limits]
max_rate_deg_s = 6.0
"""


@pytest.fixture
def lib(tmp_path):
    d = tmp_path / "lib"
    d.mkdir()
    (d / "a.toml").write_text(SHORT.format(name="a", t=3.0))
    (d / "b.toml").write_text(SHORT.format(name="b", t=4.0))
    (d / "broken.toml").write_text("[signal]\nkind = 'nonsense'\n")
    (d / "missing_log.toml").write_text('provenance = "test"\n[signal]\nkind = "csv"\nformat = "can"\n'
                                        'path = "no/such/log.csv"\ncolumn = "Lateral Gs"\n')
    (d / "platform.toml").write_text('name = "p"\nbase_radius_m = 0.45\n')   # not a problem: skipped
    return d


def _rows(out):
    with (out / "results.csv").open() as fh:
        return list(csv.DictReader(fh))


def _rows_of(text: str) -> list[dict]:
    import io
    return list(csv.DictReader(io.StringIO(text)))


def test_batch_rows_errors_and_resume(lib, tmp_path):
    out = tmp_path / "out"
    res = run_batch([lib], ["baseline"], out, jobs=1, progress=False)
    rows = {r["problem"]: r for r in _rows(out)}
    assert set(rows) == {"a", "b", "broken", "missing_log"}
    # the baseline's rate corners execute past the rate cap (the execution stage says so: suboptimal)
    assert rows["a"]["status"] in ("optimal", "suboptimal") and float(rows["a"]["rms_error_g"]) > 0
    assert float(rows["a"]["worst_violation"]) == 0.0
    assert rows["broken"]["status"] == "error" and "nonsense" in rows["broken"]["message"]
    # a recorded log absent from this machine is skipped (the bundled library stays usable), not failed
    assert rows["missing_log"]["status"] == "skipped" and "log.csv" in rows["missing_log"]["message"]
    assert {r["problem"] for r in res.failed} == {"broken"}
    assert (out / "a" / "baseline" / "plot.png").is_file() and (out / "summary.md").is_file()
    assert "error 1" in (out / "summary.md").read_text() and "skipped 1" in (out / "summary.md").read_text()
    # rerun: everything reused
    again = run_batch([lib], ["baseline"], out, jobs=1, progress=False)
    assert again.computed == 0 and again.reused == 4
    # change one problem: only it is recomputed
    (lib / "b.toml").write_text(SHORT.format(name="b", t=5.0))
    third = run_batch([lib], ["baseline"], out, jobs=1, progress=False)
    assert third.computed == 1
    # deleting a result's files forces it to be recomputed too
    shutil.rmtree(out / "a")
    assert run_batch([lib], ["baseline"], out, jobs=1, progress=False).computed == 1


def test_hash_covers_the_signal_data_file(tmp_path):
    log = tmp_path / "log.csv"
    log.write_text("Seconds,Lateral Gs\n0,0\n0.1,0.1\n0.2,0.1\n")
    prob = tmp_path / "p.toml"
    prob.write_text('[signal]\nkind = "csv"\nformat = "can"\npath = "log.csv"\n')
    h1 = input_hash(prob, "nlp")
    assert input_hash(prob, "baseline") != h1
    log.write_text("Seconds,Lateral Gs\n0,0\n0.1,0.2\n0.2,0.1\n")
    assert input_hash(prob, "nlp") != h1


def test_jobs_two_matches_jobs_one(lib, tmp_path):
    files = [lib / "a.toml", lib / "b.toml"]
    r1 = run_batch(files, ["baseline"], tmp_path / "o1", jobs=1, progress=False, plot=False)
    r2 = run_batch(files, ["baseline"], tmp_path / "o2", jobs=2, progress=False, plot=False)
    k = lambda rs: {(r["problem"], r["method"]): round(float(r["rms_error_g"]), 12) for r in rs}
    assert k(r1.rows) == k(r2.rows) and len(r1.rows) == 2


def test_dask_local_cluster(lib, tmp_path):
    pytest.importorskip("distributed")
    r = run_batch([lib / "a.toml"], ["baseline"], tmp_path / "od", jobs=1, dask="local", progress=False, plot=False)
    local = run_batch([lib / "a.toml"], ["baseline"], tmp_path / "ol", jobs=1, progress=False, plot=False)
    assert r.rows[0]["status"] == local.rows[0]["status"] and r.rows[0]["status"] in ("optimal", "suboptimal")
    assert float(r.rows[0]["rms_error_g"]) == pytest.approx(float(local.rows[0]["rms_error_g"]), rel=1e-12)


def test_discover_and_bad_inputs(lib, tmp_path):
    names = {f.name for f in discover([lib, lib / "a.toml"])}
    assert names == {"a.toml", "b.toml", "broken.toml", "missing_log.toml"}
    with pytest.raises(ProblemError, match="neither a problem file nor a folder"):
        discover([tmp_path / "nope"])
    with pytest.raises(ProblemError, match="method 'magic'"):
        run_batch([lib], ["magic"], tmp_path / "o", progress=False)
    with pytest.raises(ProblemError, match="jobs"):
        run_batch([lib], ["baseline"], tmp_path / "o", jobs=0, progress=False)


def _row(problem, method, rms, mx, viol=0.0, status="optimal"):
    return {"problem": problem, "method": method, "status": status, "rms_error_g": str(rms),
            "max_abs_error_g": str(mx), "worst_violation": str(viol), "worst_violation_limit": "",
            "solve_time_s": "0.1"}


def test_compare_totals_by_hand():
    rows = [_row("p1", "baseline", 0.04, 0.1), _row("p1", "nlp", 0.01, 0.05), _row("p1", "freeform", 0.008, 0.04),
            _row("p2", "baseline", 0.02, 0.1), _row("p2", "nlp", 0.01, 0.1), _row("p2", "freeform", 0.01, 0.1),
            _row("p3", "baseline", 0.01, 0.1), _row("p3", "nlp", 0.02, 0.1, viol=0.01),
            _row("p4", "baseline", 0.01, 0.1), _row("p4", "nlp", 0.0, 0.0, status="error")]
    c = compare(rows)
    p1 = next(e for e in c.problems if e["problem"] == "p1")
    assert p1["nlp_rms_ratio"] == pytest.approx(0.25) and p1["nlp_max_ratio"] == pytest.approx(0.5)
    t = c.totals["nlp"]
    # factors baseline/nlp: 4, 2, 0.5 -> median 2; p4 errored and is not compared
    assert t["compared"] == 3 and t["wins"] == 2 and list(t["losses"]) == ["p3"]
    assert t["median_factor"] == pytest.approx(2.0)
    assert t["violations"] == ["p3"]
    assert c.totals["freeform"]["median_factor"] == pytest.approx(3.5)   # factors 0.04/0.008 = 5 and 2
    # max error: p1 0.05/0.1 better, p2 and p3 equal but p3 violates a limit (a loss)
    assert t["max"]["wins"] == 1 and t["max"]["ties"] == 1 and list(t["max"]["losses"]) == ["p3"]
    assert t["rms"]["worst_factor"] == pytest.approx(0.5) and t["rms"]["worst_problem"] == "p3"
    from tiltmpc.batch.compare_report import comparison_markdown
    md = comparison_markdown(c)
    # short table: mg (fitted, executed: none in these rows), x bound = RMS / free-form RMS (p1: 10 / 8 mg)
    assert "| p1 | nlp | 10 | — | 50 | 1.25 | optimal |" in md
    assert "| p3 | nlp | 20 | — | 100 | — | optimal; exceeds a limit by 1 % |" in md
    assert "RMS better on 2/3, equal on 0, worse on 1 (p3 (×2))" in md
    assert "MAX better on 1/3, equal on 1, worse on 1 (p3 (×1))" in md
    assert "median 2, worst 0.5 (p3)" in md and "range" not in md
    assert md.index("## Totals") < md.index("## Details")


def test_problems_that_share_a_name_are_compared_apart():
    # the bundled library has two "braking_stop" and two "roundabout_pass" (a one-channel manoeuvre
    # and its two-axis twin): compare keyed them by name and silently kept one of each pair
    rows = []
    for folder, k in (("maneuvers", 1.0), ("two_axis", 2.0)):
        for m, rms in (("baseline", 0.04), ("nlp", 0.02), ("freeform", 0.01)):
            rows.append(_row("braking_stop", m, k * rms, k * rms) | {"problem_path": f"problems/{folder}/braking_stop.toml"})
    tr = [_row("braking_stop_translation", m, rms, rms) | {"problem_path": "problems/two_axis/braking_stop_translation.toml",
                                                           "motion": "tilt+translation", "rms_error_g_total": str(rms)}
          for m, rms in (("baseline", 0.08), ("freeform", 0.005))]
    for r in rows:
        r.update(motion="tilt", rms_error_g_total=r["rms_error_g"])
    c = compare(rows + tr)
    names = [e["problem"] for e in c.problems]
    assert names[:2] == ["braking_stop (maneuvers)", "braking_stop (two_axis)"] and len(names) == 3
    e = c.problems[1]
    assert e["methods"]["freeform"]["rms_error_g"] == "0.02" and e["nlp_rms_ratio"] == pytest.approx(0.5)
    # the translation twin pairs with the file beside it, not with the one-channel manoeuvre
    pair = next(d for d in c.motion_pairs if d["method"] == "freeform")
    assert pair["problem"] == "braking_stop (two_axis)" and pair["tilt_rms_g"] == pytest.approx(0.02)
    assert pair["gain"] == pytest.approx(4.0)
    # one file spelt relative in one row and absolute in another is one problem; folders of one
    # name are told apart by as much of their path as it takes
    import os
    absolute = [dict(r, problem_path=os.path.abspath(r["problem_path"])) for r in tr]
    assert len(compare(rows + absolute).motion_pairs) == len(compare(rows + tr).motion_pairs) == 2
    from tiltmpc.batch.compare import problem_labels
    labels = problem_labels([{"problem": "p", "problem_path": "x/lib/p.toml"}, {"problem": "p", "problem_path": "y/lib/p.toml"}])
    assert sorted(labels.values()) == ["p (x/lib)", "p (y/lib)"]


def test_a_truncated_results_csv_is_refused_by_compare_and_rebuilt_by_batch(lib, tmp_path):
    # a results.csv cut mid-row was read with the missing cells as None and compared across problems
    from tiltmpc.batch.results import read_results
    from tiltmpc.errors import ProblemError
    out = tmp_path / "out"
    run_batch([lib], ["baseline"], out, jobs=1, progress=False)
    full = (out / "results.csv").read_text()
    (out / "results.csv").write_text(full.rstrip("\n")[:-40] + "\n")
    with pytest.raises(ProblemError, match=r"data row 4 has \d+ of the header's \d+ fields"):
        compare(out)
    assert len(read_results(out, drop_damaged=True)) == 3
    # a rerun rewrites it whole, the damaged row back from its result folder even where the rerun
    # does not include that problem (dropping it for good was the advice's cost)
    cut = next(r["problem"] for r in _rows_of(full) if r["problem"] not in
               {x["problem"] for x in read_results(out, drop_damaged=True)})
    others = [p for p in sorted(lib.glob("*.toml")) if p.stem not in (cut, "platform")][:1]
    run_batch(others, ["baseline"], out, jobs=1, progress=False)
    assert {r["problem"] for r in read_results(out)} == {r["problem"] for r in _rows_of(full)}


@pytest.mark.parametrize("methods, where, match", [
    (["freeform", "freeform"], "lib", r"method\(s\) \['freeform'\] given more than once"),
    ([], "lib", "no methods given"),
    (["baseline"], "empty", r"no problem files \(\*.toml with a \[signal\] table\)"),
])
def test_a_batch_with_nothing_to_do_or_a_method_twice_is_an_error(lib, tmp_path, methods, where, match):
    # each was "0 results" (exit 0) or duplicate rows
    from tiltmpc.errors import ProblemError
    (tmp_path / "empty").mkdir()
    with pytest.raises(ProblemError, match=match):
        run_batch([lib if where == "lib" else tmp_path / "empty"], methods, tmp_path / "out", progress=False)


def test_cli_batch_and_compare(lib, tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(["batch", str(lib / "a.toml"), str(lib / "broken.toml"), "--methods", "baseline,nlp",
                 "--out", str(out), "--quiet", "--compare", "--no-plot"])
    assert code == 1                                   # broken.toml failed: the exit code says so
    assert "failed: broken" in capsys.readouterr().err
    rows = _rows(out)
    ok = [r for r in rows if r["problem"] == "a"]
    assert {r["method"] for r in ok} == {"baseline", "nlp"}
    nlp = next(r for r in ok if r["method"] == "nlp")
    assert float(nlp["worst_violation"]) <= 1e-6
    assert float(nlp["rms_error_g"]) <= float(next(r for r in ok if r["method"] == "baseline")["rms_error_g"]) + 1e-12
    assert main(["compare", str(out)]) == 0
    assert (out / "comparison.md").is_file() and (out / "comparison.png").is_file()
    assert main(["compare", str(tmp_path / "empty")]) == 2
    assert "no results to compare" in capsys.readouterr().err
    assert "| a |" in summary_markdown(rows)
    write_comparison(out, plot=False)


def test_same_file_name_in_two_folders_gets_two_output_dirs(tmp_path):
    from tiltmpc.batch.runner import plan
    for sub in ("x", "y"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "p.toml").write_text(SHORT.format(name=sub, t=3.0))
    tasks = plan([tmp_path / "x", tmp_path / "y"], ["baseline"], tmp_path / "out")
    assert len({t.out_dir for t in tasks}) == 2


def test_gappy_signal_and_wrong_columns_are_row_errors(tmp_path):
    (tmp_path / "gap.csv").write_text("Seconds,Lateral Gs\n0,0\n0.1,0.1\n3.0,0.1\n3.1,0\n")
    (tmp_path / "gap.toml").write_text('provenance = "t"\n[signal]\nkind = "csv"\nformat = "can"\n'
                                       'path = "gap.csv"\n')
    (tmp_path / "cols.toml").write_text('provenance = "t"\n[signal]\nkind = "csv"\nformat = "can"\n'
                                        'path = "gap.csv"\ncolumn = "Yaw"\n')
    res = run_batch([tmp_path / "gap.toml", tmp_path / "cols.toml"], ["baseline"], tmp_path / "o",
                    progress=False, plot=False)
    msg = {r["problem"]: r["message"] for r in res.rows}
    assert "gap of 2.900 s" in msg["gap"]
    assert "no column 'Yaw'" in msg["cols"]
    assert len(res.failed) == 2


def test_perception_and_mpc_columns(lib, tmp_path):
    # perceived-motion metrics in every row; MPC rows carry step times and the no-preview loss
    out = tmp_path / "o"
    run_batch([lib / "a.toml"], ["baseline", "mpc"], out, jobs=1, plot=False, progress=False)
    rows = {r["method"]: r for r in _rows(out)}
    for r in rows.values():
        assert float(r["perceived_rms_error_g"]) >= 0
        assert float(r["time_above_rotation_threshold_s"]) >= 0
    mpc = rows["mpc"]
    assert float(mpc["mpc_step_ms_p99"]) >= float(mpc["mpc_step_ms_median"]) > 0
    # holding the current value can only lose against knowing the signal (same controller otherwise)
    assert float(mpc["mpc_nopreview_rms_error_g"]) >= float(mpc["rms_error_g"]) * 0.999
    write_comparison(out, plot=False)
    text = (out / "comparison.md").read_text()
    assert "mpc without preview" in text and "perceived RMS [g]" in text and "MPC no-preview / full RMS" in text


def test_hash_covers_the_platform_file(tmp_path):
    # a changed stroke must not reuse results computed for the old one (review finding)
    plat = tmp_path / "plat.toml"
    plat.write_text("stroke_m = 0.2\n")
    prob = tmp_path / "p.toml"
    prob.write_text(f'platform = "{plat}"\n' + SHORT.format(name="p", t=3.0))
    h1 = input_hash(prob, "baseline")
    plat.write_text("stroke_m = 0.05\n")
    assert input_hash(prob, "baseline") != h1


def test_no_optimal_row_that_the_free_form_beats_by_orders_of_magnitude():
    # the slow-ramp failure: a trapezoid method said "optimal" at 0.0745 g where the free form
    # reached 7.7e-7 g on the same problem; the batch must not report that as optimal
    from tiltmpc.batch.results import cross_check
    rows = [{"problem_path": "a.toml", "method": "freeform", "status": "optimal", "rms_error_g": "7.7e-07"},
            {"problem_path": "a.toml", "method": "baseline", "status": "optimal", "rms_error_g": "0.0745",
             "message": ""},
            {"problem_path": "a.toml", "method": "nlp", "status": "optimal", "rms_error_g": "9e-4"},  # < 1 mg over
            {"problem_path": "b.toml", "method": "baseline", "status": "optimal", "rms_error_g": "0.5"}]  # no bound
    out = cross_check(rows)
    assert [r["status"] for r in out] == ["optimal", "suboptimal", "optimal", "optimal"]
    assert out[1]["message"].startswith("the free form on this problem reaches 7.7e-07 g RMS")
    assert rows[1]["status"] == "optimal"          # the inputs are not modified
    assert cross_check(out) == out                 # idempotent (rows are re-checked at every write)
