"""Batch results are work: recorded as each finishes, reused only when complete, merged, locked,
written atomically, and an unusable --out is refused before anything is solved."""
import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import tiltmpc.solution
from tiltmpc.batch.results import TIMING_COLUMNS
from tiltmpc.batch.runner import run_batch
from tiltmpc.cli import main
from tiltmpc.errors import OutputError
from tiltmpc.io.outdir import LOCK_NAME, FolderLock, atomic_path, write_text

ROOT = Path(__file__).resolve().parents[1]

SHORT = """name = "{name}"
provenance = "test: synthesized speed event"
axis = "pitch"
[signal]
kind = "speed_event"
speed_kmh = [[0.0, 0.0], [{t}, 10.0]]
onset_s = 0.3
lead_s = 0.5
tail_s = {tail}
rate_hz = 20.0
[limits]
max_rate_deg_s = 6.0
"""


def _lib(d: Path, n: int, tail: float = 1.0) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        (d / f"p{k:02d}.toml").write_text(SHORT.format(name=f"p{k:02d}", t=3.0 + 0.25 * k, tail=tail))
    return d


def _rows(out: Path) -> list[dict]:
    with (out / "results.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def _stable(rows) -> list[dict]:
    """The columns that two runs of the same inputs must agree on."""
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


# ------------------------------------------------------------------------------------------
# item 6: reuse only complete results
# ------------------------------------------------------------------------------------------
def test_damaged_results_are_recomputed(tmp_path):
    lib, out = _lib(tmp_path / "lib", 1), tmp_path / "out"
    batch = lambda plot=False, **kw: run_batch([lib], ["baseline"], out, progress=False, plot=plot, **kw)
    assert batch().computed == 1
    a = out / "p00" / "baseline"
    for f in ("trajectory.csv", "summary.json", "setpoints.csv", "manifest.json"):
        assert (a / f).is_file(), f
    assert batch().computed == 0
    # a truncated summary.json (still a file, wrong content) is not a result
    raw = (a / "summary.json").read_bytes()
    (a / "summary.json").write_bytes(raw[: len(raw) // 2])
    assert batch().computed == 1
    assert json.loads((a / "summary.json").read_text())["method"] == "baseline"   # whole again
    # a truncated trajectory.csv
    traj = (a / "trajectory.csv").read_text().splitlines()
    (a / "trajectory.csv").write_text("\n".join(traj[:5]) + "\n")
    assert batch().computed == 1
    assert len((a / "trajectory.csv").read_text().splitlines()) == len(traj)
    # a deleted setpoints.csv
    (a / "setpoints.csv").unlink()
    assert batch().computed == 1 and (a / "setpoints.csv").is_file()
    # no manifest (a task interrupted before its end)
    (a / "manifest.json").unlink()
    assert batch().computed == 1
    # a plot asked for but not made by the earlier run
    assert not (a / "plot.png").exists()
    assert batch(plot=True).computed == 1 and (a / "plot.png").is_file()
    assert batch(plot=True).computed == 0
    assert not list(out.rglob("*.tmp"))


# ------------------------------------------------------------------------------------------
# item 7: merged rows, atomic files, one batch per folder
# ------------------------------------------------------------------------------------------
def test_later_batches_merge_their_rows(tmp_path):
    lib, out = _lib(tmp_path / "lib", 2), tmp_path / "out"
    run_batch([lib / "p00.toml"], ["baseline", "freeform"], out, progress=False, plot=False)
    ff = next(r for r in _rows(out) if r["method"] == "freeform")
    # a later batch with a subset of the methods keeps the free-form row as it was
    run_batch([lib / "p00.toml"], ["baseline"], out, progress=False, plot=False, force=True)
    rows = _rows(out)
    assert [(r["problem"], r["method"]) for r in rows] == [("p00", "baseline"), ("p00", "freeform")]
    assert next(r for r in rows if r["method"] == "freeform") == ff
    # and a batch of another problem adds its row
    run_batch([lib / "p01.toml"], ["baseline"], out, progress=False, plot=False)
    assert {(r["problem"], r["method"]) for r in _rows(out)} == {("p00", "baseline"), ("p00", "freeform"),
                                                                 ("p01", "baseline")}
    assert "p00" in (out / "summary.md").read_text() and "p01" in (out / "summary.md").read_text()


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    p = tmp_path / "results.csv"
    write_text(p, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("half a fi")
            raise RuntimeError("disk full")
    assert p.read_text() == "old\n" and sorted(os.listdir(tmp_path)) == ["results.csv"]


_HOLDER = ("import sys\nfrom tiltmpc.io.outdir import FolderLock\nFolderLock(sys.argv[1]).__enter__()\n"
           "print('locked', flush=True)\nsys.stdin.read()\n")


def test_second_batch_on_one_folder_is_refused_and_a_dead_holder_is_no_lock(tmp_path, capsys):
    lib, out = _lib(tmp_path / "lib", 1), tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "locked"
        code = main(["batch", str(lib), "--methods", "baseline", "--out", str(out), "--quiet", "--no-plot"])
        err = capsys.readouterr().err
        assert code == 2
        assert f"is in use by another tiltmpc batch (pid {holder.pid} on" in err
        assert "wait for it to finish or choose another --out" in err
        assert not (out / "results.csv").exists()
    finally:
        holder.kill()          # dies holding the lock: its file stays, naming a dead pid
        holder.wait()
    assert f"pid {holder.pid}" in (out / LOCK_NAME).read_text()
    assert main(["batch", str(lib), "--methods", "baseline", "--out", str(out), "--quiet", "--no-plot"]) == 0
    assert len(_rows(out)) == 1
    with FolderLock(out):      # released after the batch
        pass


# ------------------------------------------------------------------------------------------
# item 8: an unusable --out is refused before solving (batch, solve, platform)
# ------------------------------------------------------------------------------------------
def _no_solving(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("solved although --out is unusable")
    monkeypatch.setattr(tiltmpc.solution, "solve", boom)


@pytest.mark.parametrize("kind", ["file", "under_a_file"])
def test_unusable_out_is_refused_before_solving(tmp_path, monkeypatch, capsys, kind):
    lib = _lib(tmp_path / "lib", 1)
    f = tmp_path / "a_file"
    f.write_text("not a folder\n")
    out = f if kind == "file" else f / "sub"
    want = "is a file, not a folder" if kind == "file" else "cannot be written (Not a directory)"
    _no_solving(monkeypatch)
    for argv in (["batch", str(lib), "--methods", "baseline", "--quiet"],
                 ["solve", str(lib / "p00.toml"), "--method", "baseline"],
                 ["platform", "--directions", "8"]):
        assert main(argv + ["--out", str(out)]) == 2, argv
        err = capsys.readouterr().err
        assert f"tiltmpc {argv[0]}: error: --out {str(out)!r} {want}" in err, err
    assert f.read_text() == "not a folder\n"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_read_only_out_is_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(OutputError, match="cannot be written"):
            run_batch([_lib(tmp_path / "lib", 1)], ["baseline"], ro / "out", progress=False)
    finally:
        ro.chmod(0o700)


# ------------------------------------------------------------------------------------------
# item 5: Ctrl-C keeps what finished, cancels the rest at once; the rerun reuses it
# ------------------------------------------------------------------------------------------
K = 6   # with n <= K - 4, four results are still to come when the interrupt is sent (a loaded
        # machine must not finish them between two polls of results.csv)


_CLI_WITH_DEFAULT_SIGINT = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
                            "sys.argv[0] = 'tiltmpc'; runpy.run_module('tiltmpc.cli', run_name='__main__')")


@pytest.fixture(scope="module")
def sigint_lib(tmp_path_factory):
    """K problems and the rows of their uninterrupted batch."""
    d = tmp_path_factory.mktemp("sigint")
    lib = _lib(d / "lib", K, tail=5.0)
    full = run_batch([lib], ["baseline"], d / "ref", jobs=1, progress=False, plot=False)
    assert full.computed == K
    return lib, _rows(d / "ref")


@pytest.mark.parametrize("jobs,dask,seed", [(1, None, 11), (2, None, 12), (2, "local", 13)])
def test_sigint_after_n_results_then_rerun_equals_uninterrupted(sigint_lib, tmp_path, jobs, dask, seed):
    if dask:
        pytest.importorskip("distributed")
    lib, reference = sigint_lib
    n = random.Random(seed).randint(1, K - 4)         # interrupt after n results
    out = tmp_path / "out"
    # Python's own Ctrl-C handler, as in a terminal: a runner started in the background (nohup, `cmd &`)
    # hands SIGINT down ignored, and the batch rightly keeps that
    cmd = [sys.executable, "-c", _CLI_WITH_DEFAULT_SIGINT, "batch", str(lib), "--methods", "baseline",
           "--jobs", str(jobs), "--out", str(out), "--quiet", "--no-plot"] + (["--dask", dask] if dask else [])
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)   # its own process group, as a terminal's Ctrl-C
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "results.csv").is_file() and len(_rows(out)) >= n:
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the batch ended before it could be interrupted"
        t_int = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        latency = time.monotonic() - t_int
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    kept = _rows(out)
    m = len(kept)
    assert proc.returncode == 130, err
    assert f"tiltmpc batch: interrupted: {m} of {K} results recorded in" in err
    assert "rerun the same command to continue" in err
    assert n <= m < K                         # the queued work was cancelled, what finished kept
    assert latency < (20 if dask else 5), latency
    rerun = run_batch([lib], ["baseline"], out, jobs=1, progress=False, plot=False)
    if jobs > 1 and dask:
        # Dask cancels asynchronously: until the client's cancel reaches the scheduler, a worker that
        # finishes a task gets the next queued one (and holds two at a time), so how many finish after
        # the interrupt is Dask's timing, not a rule of the batch (beside 2 hogs: interrupted at 2 of 6,
        # 3 more finished during the teardown).  What the batch owes: each such result is whole
        # (folder and manifest), so the rerun reuses it rather than computing it again
        assert m <= rerun.reused and rerun.reused + rerun.computed == K
    elif jobs > 1:   # the process pool terminates its workers: one may complete its running task
        # while the pool shuts down, after results.csv was saved; at most one per worker
        assert m <= rerun.reused <= m + jobs and rerun.reused + rerun.computed == K
    else:
        assert (rerun.reused, rerun.computed) == (m, K - m)
    final = _rows(out)
    assert _stable(final) == _stable(reference)          # exactly the rows of an uninterrupted batch
    by_dir = {r["result_dir"]: r for r in final}
    assert all(by_dir[r["result_dir"]] == r for r in kept)  # the finished ones reused as they were
    assert not list(out.rglob("*.tmp"))


def test_code_version_covers_every_source_file_and_the_solver_libraries(tmp_path):
    # adversarial report: the hash covered tiltmpc/batch/*.py alone; a changed default in
    # tiltmpc/problem.py reused the results of the old one ("0 computed, 1 reused")
    import shutil

    import tiltmpc
    from tiltmpc.batch import runner
    root = tmp_path / "tiltmpc"
    shutil.copytree(Path(tiltmpc.__file__).resolve().parent, root,
                    ignore=shutil.ignore_patterns("__pycache__"))
    before = runner.source_digest(root)
    assert runner.source_digest(root) == before                  # deterministic
    (root / "__pycache__").mkdir(exist_ok=True)
    (root / "__pycache__" / "x.pyc").write_bytes(b"cache")        # caches are no source
    assert runner.source_digest(root) == before
    f = root / "problem.py"
    f.write_text(f.read_text().replace("jerk_weight", "jerk_weight ", 1))
    assert runner.source_digest(root) != before
    assert "casadi" in runner._SOLVER_PACKAGES and "osqp" in runner._SOLVER_PACKAGES


def test_code_version_changes_with_a_file_outside_the_batch_package(tmp_path, monkeypatch):
    # the version itself (not only the digest) must move when tiltmpc/problem.py does
    import shutil

    import tiltmpc
    from tiltmpc.batch import runner
    root = tmp_path / "tiltmpc"
    shutil.copytree(Path(tiltmpc.__file__).resolve().parent, root, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(tiltmpc, "__file__", str(root / "__init__.py"))
    monkeypatch.setattr(runner, "_CODE_VERSION", None)
    v1 = runner.code_version()
    f = root / "problem.py"
    f.write_text(f.read_text() + "\n# changed\n")
    monkeypatch.setattr(runner, "_CODE_VERSION", None)
    assert runner.code_version() != v1


def test_problem_files_whose_names_collide_once_made_safe_keep_their_own_results(tmp_path):
    # adversarial report: `a b.toml` and `a_b.toml` both wrote `a_b/`: two identical rows of one
    # problem in results.csv, the other's result lost, and every rerun recomputed one of them
    from tiltmpc.batch.runner import plan
    lib = tmp_path / "lib"
    lib.mkdir()
    body = ('name = "{n}"\nprovenance = "t"\n[signal]\nkind = "roundabout"\nscale = {s}\n')
    (lib / "a b.toml").write_text(body.format(n="A", s=1.0))
    (lib / "a_b.toml").write_text(body.format(n="B", s=0.3))
    (lib / "c.toml").write_text(body.format(n="C", s=0.5))
    tasks = plan([lib], ["baseline"], tmp_path / "out", plot=False)
    folders = [Path(t.out_dir).parent.name for t in tasks]
    assert len(set(folders)) == 3 and "c" in folders                 # an unambiguous name is kept
    assert all(f.startswith("a_b-") for f in folders if f != "c")
    run_batch([lib], ["baseline"], tmp_path / "out", jobs=1, plot=False, progress=False)
    with (tmp_path / "out" / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["problem"] for r in rows) == ["A", "B", "C"]
    assert len({r["rms_error_g"] for r in rows}) == 3
    again = run_batch([lib], ["baseline"], tmp_path / "out", jobs=1, plot=False, progress=False)
    assert (again.reused, again.computed) == (3, 0)                # they overwrote each other: 1 reused
    # review: a colliding file added later renamed the first one's folder and its old row stayed:
    # two rows of one (problem, method)
    late = tmp_path / "late"
    late.mkdir()
    (late / "a_b.toml").write_text(body.format(n="B", s=0.3))
    run_batch([late], ["baseline"], tmp_path / "out2", jobs=1, plot=False, progress=False)
    (late / "a b.toml").write_text(body.format(n="A", s=1.0))
    run_batch([late], ["baseline"], tmp_path / "out2", jobs=1, plot=False, progress=False)
    with (tmp_path / "out2" / "results.csv").open() as fh:
        assert sorted(r["problem"] for r in csv.DictReader(fh)) == ["A", "B"]
    # and by case alone (a macOS or Windows disk)
    case = tmp_path / "case"
    case.mkdir()
    (case / "Lap.toml").write_text(body.format(n="L1", s=1.0))
    (case / "lap.toml").write_text(body.format(n="L2", s=0.5))
    assert len({Path(t.out_dir).parent.name.casefold() for t in plan([case], ["baseline"], tmp_path / "o3", plot=False)}) == 2


def test_rows_of_changed_inputs_are_dropped_and_comparison_md_follows_the_results(tmp_path, capsys):
    # adversarial report: a free-form row of scale 1 was compared beside a baseline row of scale 0.3
    # (the baseline "beat the bound"), and a rerun without --compare left comparison.md at old figures
    lib = tmp_path / "lib"
    lib.mkdir()
    p = lib / "p.toml"
    p.write_text('provenance = "t"\n[signal]\nkind = "roundabout"\n')
    (lib / "q.toml").write_text('provenance = "t"\n[signal]\nkind = "roundabout"\nscale = 0.5\n')
    out = tmp_path / "out"
    assert main(["batch", str(lib), "--methods", "baseline,classic", "--no-plot", "--quiet", "--compare",
                 "--out", str(out)]) == 0
    before = (out / "comparison.md").read_text()
    p.write_text('provenance = "t"\n[signal]\nkind = "roundabout"\nscale = 0.3\n')
    capsys.readouterr()
    assert main(["batch", str(lib), "--methods", "baseline", "--no-plot", "--quiet", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "dropped 1 earlier result(s)" in err and "p classic" in err and "comparison.md updated" in err
    with (out / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert sorted((r["problem"], r["method"]) for r in rows) == [("p", "baseline"), ("q", "baseline"), ("q", "classic")]
    assert len({r["problem_hash"] for r in rows if r["problem"] == "q"}) == 1
    assert (out / "comparison.md").read_text() != before
    # a results.csv assembled by hand from two versions of a problem is refused by compare
    rows[0]["problem_hash"], rows[1]["problem_hash"] = "aaaa", "bbbb"
    rows[1]["problem"], rows[1]["problem_path"] = rows[0]["problem"], rows[0]["problem_path"]
    rows[1]["method"] = "classic"
    with (out / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, list(rows[0]))
        w.writeheader()
        w.writerows(rows[:2])
    assert main(["compare", str(out), "--no-plot"]) == 2
    assert "were computed from different inputs" in capsys.readouterr().err


def test_results_csv_has_the_head_height_the_readme_promises(tmp_path):
    # docs check: the README says results.csv appends head_height_m; it had no such column
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "p.toml").write_text('provenance = "t"\n[signal]\nkind = "roundabout"\n')
    run_batch([lib], ["baseline"], tmp_path / "out", jobs=1, plot=False, progress=False)
    with (tmp_path / "out" / "results.csv").open() as fh:
        row = next(csv.DictReader(fh))
    assert float(row["head_height_m"]) == pytest.approx(0.7)
