"""Solve a library of problems with several methods: a pure, resumable map over (problem, method).

``run_batch(paths, methods, out_dir, jobs=N)`` expands folders into problem files, runs every
(problem, method) task in local processes (``concurrent.futures``) or on a Dask distributed
cluster (``dask="local"`` or a scheduler address; this module is the only dask importer),
and writes

- ``out_dir/results.csv`` — one row per problem and method (``RESULT_COLUMNS``), rewritten
  (atomically) as each result finishes; rows of earlier batches into the same folder that this
  batch does not recompute (other methods, other problems) are kept;
- ``out_dir/summary.md``  — the same as a Markdown table, with status counts;
- ``out_dir/<problem>/<method>/`` — ``report.write_solution`` files (trajectory, summary,
  setpoints, plot) and ``manifest.json``, written last: the files' sizes and SHA-256, the
  input hash and the row.

A task that fails (problem file that does not load, missing log, solver exception) becomes a
row with status ``error`` and its message; the batch goes on.  Each row stores the hash of its
inputs (problem file bytes, signal data file bytes, method, code version = hash of the
tiltmpc sources); a rerun reuses a result only when its manifest holds the same hash and
every file still matches its checksum (a truncated or deleted file means recomputing).

Ctrl-C stops at once: queued tasks are cancelled, running workers stopped, finished results
stay recorded, and the rerun continues from them.  One batch at a time may write into a
folder (``outdir.FolderLock``); an unusable ``--out`` is refused before anything is solved.
"""
from __future__ import annotations

import contextlib
import hashlib
import math
import time
import tomllib
import traceback
from dataclasses import dataclass
from pathlib import Path

from tiltmpc.errors import DataMissingError, ProblemError, TiltMpcError
from tiltmpc.io.outdir import FolderLock, check_out_dir, drop_manifest, verify_manifest, write_manifest
from tiltmpc.batch.pool import Progress, execute
from tiltmpc.model.platform_file import platform_file
from tiltmpc.problem_file import platform_path
from tiltmpc.problem import METHODS
from tiltmpc.batch.results import (cross_check, cut_text, EXECUTED_COLUMNS, POSE_COLUMNS, kept_rows, merge_rows, path_key, read_results, to_float, write_results, write_tables)
from tiltmpc.metrics.cue_error import VIOLATION_TOL

@dataclass(frozen=True)
class Task:
    problem_path: str
    method: str
    out_dir: str           # where this task's files go
    input_hash: str
    plot: bool = True
    result_dir: str = ""   # out_dir relative to the batch folder (the row's key)
    problem_hash: str = ""  # input_hash less the method (problem_hash())


class BatchInterrupted(KeyboardInterrupt):
    """Ctrl-C during a batch, after the finished results were recorded (the message says how many)."""


@dataclass(frozen=True)
class BatchResult:
    rows: tuple[dict, ...]
    out_dir: str
    wall_time_s: float
    reused: int            # rows taken from a previous run
    computed: int
    dropped: tuple[str, ...] = ()   # earlier rows of these problems from other inputs ("problem method")

    @property
    def failed(self) -> list[dict]:
        """Rows that errored, did not solve, or (NLP/free-form/MPC) violate a limit."""
        # (the thesis baseline caps the rate only: its violations are findings, reported, not failures)
        return [r for r in self.rows if r["status"] in ("error", "failed") or
                (r["method"] != "baseline" and (r["status"] == "violates_limits"
                                                or to_float(r.get("worst_violation")) > VIOLATION_TOL))]


# ------------------------------------------------------------------------------------------
# discovery and hashing
# ------------------------------------------------------------------------------------------
def discover(paths) -> list[Path]:
    """Problem files named directly, plus every ``*.toml`` with a ``[signal]`` table under folders."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            for f in sorted(p.rglob("*.toml")):
                if _is_problem_file(f):
                    out.append(f)
        elif p.suffix == ".toml" or p.exists():
            out.append(p)            # named explicitly: attempted even if broken (error row)
        else:
            raise ProblemError(f"batch input {str(p)!r} is neither a problem file nor a folder")
    seen, unique = set(), []
    for f in out:
        key = str(f.resolve())
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return unique


def _is_problem_file(f: Path) -> bool:
    """Folder members: problems have [signal]; platform files and the like are skipped.
    A file that is not valid TOML is kept, so that its row reports why."""
    try:
        return "signal" in tomllib.loads(f.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError):
        return True


_CODE_VERSION: str | None = None


#: the libraries a result's numbers depend on (a solver upgrade changes them)
_SOLVER_PACKAGES = ("casadi", "osqp", "ruckig", "pin", "numpy", "scipy")


def source_digest(root: Path) -> str:
    """SHA-256 of every file of the package under ``root`` (sources and bundled data, by their
    path from ``root``; caches left out): what a cached result must have been computed with."""
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts
                    and p.suffix not in (".pyc", ".pyo")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
    return h.hexdigest()


def code_version() -> str:
    """tiltmpc version plus a hash of all its files and of its solver libraries' versions (any
    change invalidates results; the hash covered tiltmpc/batch alone, and a changed default in
    tiltmpc/problem.py reused results of the old one)."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        from importlib import metadata
        import tiltmpc
        from tiltmpc.version import __version__
        h = hashlib.sha256(__version__.encode())
        h.update(source_digest(Path(tiltmpc.__file__).resolve().parent).encode())
        for name in _SOLVER_PACKAGES:
            try:
                h.update(f"{name}={metadata.version(name)}".encode())
            except metadata.PackageNotFoundError:
                h.update(f"{name}=none".encode())
        _CODE_VERSION = f"{__version__}+{h.hexdigest()[:12]}"
    return _CODE_VERSION


def input_hash(problem_path, method: str, problem_digest: str | None = None) -> str:
    """Hash of what a result depends on: the method and :func:`problem_hash` (``problem_digest``:
    that hash, where the caller has it: it reads the problem's files)."""
    ph = problem_hash(problem_path) if problem_digest is None else problem_digest
    return hashlib.sha256(f"{method}\0{ph}".encode()).hexdigest()[:16]


def problem_hash(problem_path) -> str:
    """Hash of what every method's result of a problem depends on: problem bytes, signal data
    bytes, platform file bytes, code version (rows of one problem with different ones were
    computed from different inputs, and are not compared)."""
    from tiltmpc.signals.importers import data_file

    p = Path(problem_path)
    h = hashlib.sha256(f"{code_version()}\0".encode())
    try:
        raw = p.read_bytes()
    except OSError:
        return h.hexdigest()[:16] + "-missing"
    h.update(raw)
    plat = None
    try:
        data = tomllib.loads(raw.decode())
        sig = data.get("signal", {})
        f = data_file(sig, p.parent) if isinstance(sig, dict) else None
        plat = data.get("platform")
    except (tomllib.TOMLDecodeError, UnicodeDecodeError):
        f = None
    if f is not None:
        h.update(str(f.name).encode())
        h.update(f.read_bytes() if f.is_file() else b"<missing>")
    # the platform file a problem names (its stroke and speed limits change the results too)
    if plat is None or isinstance(plat, str):
        try:
            h.update(platform_file(platform_path(plat, p.parent)).read_bytes())
        except ProblemError:
            h.update(b"<no platform file>")
    return h.hexdigest()[:16]


# ------------------------------------------------------------------------------------------
# one task (runs in a worker: a pure function of its Task)
# ------------------------------------------------------------------------------------------
def run_task(task: Task) -> dict:
    """Load, solve and write one (problem, method); never raises, an error is a row.

    The folder's manifest is dropped first and written last (with the row), so only a task
    that ran to its end leaves a result a rerun may reuse."""
    t0 = time.perf_counter()
    row = {"problem": Path(task.problem_path).stem, "method": task.method, "status": "error",
           "problem_path": task.problem_path, "input_hash": task.input_hash, "message": "",
           "result_dir": task.result_dir, "problem_hash": task.problem_hash}
    files: list[str] = []
    try:
        drop_manifest(task.out_dir)
        files = _solve_into(task, row)
    except DataMissingError as exc:      # a recorded log absent from this machine: not a failure
        row["status"] = "skipped"
        row["message"] = cut_text(f"{type(exc).__name__}: {exc}")
    except TiltMpcError as exc:
        row["message"] = cut_text(f"{type(exc).__name__}: {exc}")
    except Exception as exc:   # a bug or a library failure: record it, keep the batch going
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        row["message"] = cut_text(f"{type(exc).__name__}: {exc} (at {Path(tb.filename).name}:{tb.lineno})")
    row["wall_time_s"] = time.perf_counter() - t0
    try:
        Path(task.out_dir).mkdir(parents=True, exist_ok=True)
        write_manifest(task.out_dir, files, input_hash=task.input_hash, row=row)
    except OSError as exc:      # the row is still reported; without a manifest it is not reused
        row["message"] = cut_text(f"{row['message']} | result not recorded: {exc}".lstrip(" |"))
    return row


def _solve_into(task: Task, row: dict) -> list[str]:
    """Solve the task, write its files, fill ``row``; return the names of the files written."""
    from tiltmpc.solution import solve
    from tiltmpc.problem_file import load_problem
    from tiltmpc.io.files import solution_files, write_solution

    problem = load_problem(task.problem_path)
    row["problem"] = problem.name
    row.update(axis=problem.axis, duration_s=problem.signal.duration, samples=problem.signal.t.size)
    result = solve(problem, task.method)
    m, v = result.metrics, result.metrics.violations
    worst, excess = v.worst()
    row.update(status=result.status, rms_error_g=m.rms_error_g, max_abs_error_g=m.max_abs_error_g,
               rms_error_g_lowpass=m.rms_error_g_lowpass, max_abs_error_g_lowpass=m.max_abs_error_g_lowpass,
               solve_time_s=result.solve_time_s, build_time_s=result.build_time_s,
               worst_violation=excess, worst_violation_limit=worst if v.any() else "",
               violation_rate_deg_s=math.degrees(v.rate_rad_s),
               violation_accel_deg_s2=math.degrees(v.accel_rad_s2),
               violation_tilt_deg=math.degrees(v.tilt_rad), violation_stroke_mm=1e3 * v.stroke_m,
               n_warnings=len(result.warnings), message=cut_text(" | ".join(result.warnings)))
    keys = result.summary_keys()
    for key in ("perceived_rms_error_g", "time_above_rotation_threshold_s", "time_above_canal_threshold_s",
                "mpc_step_ms_median", "mpc_step_ms_p99"):
        if key in keys:
            row[key] = keys[key]
    if task.method == "mpc":     # what a live driver without preview would lose
        from dataclasses import replace
        live = replace(problem, settings=replace(problem.settings, mpc_preview="none"))
        causal = solve(live, "mpc", execute=False).metrics
        row["mpc_nopreview_rms_error_g"] = causal.rms_error_g
        row["mpc_nopreview_rms_error_g_total"] = causal.rms_error_g_total
    summary = write_solution(result, problem, task.out_dir, plot=task.plot, manifest=False)
    row.update({k: summary[k] for k in EXECUTED_COLUMNS + POSE_COLUMNS + ["head_height_m"] if k in summary})
    return solution_files(task.out_dir)


# ------------------------------------------------------------------------------------------
# the batch
# ------------------------------------------------------------------------------------------
def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "problem"


def check_methods(methods) -> None:
    """A batch's methods: at least one, each known, none twice (it would write the same rows twice)."""
    if not methods:
        raise ProblemError(f"no methods given: name at least one of {METHODS}")
    for m in methods:
        if m not in METHODS:
            raise ProblemError(f"method {m!r} is not one of {METHODS}")
    twice = sorted({m for m in methods if list(methods).count(m) > 1})
    if twice:
        raise ProblemError(f"method(s) {twice} given more than once")


def plan(paths, methods, out_dir: str | Path, plot: bool = True) -> list[Task]:
    check_methods(methods)
    out = Path(out_dir)
    files = discover(paths)
    if not files:
        raise ProblemError(f"no problem files (*.toml with a [signal] table) in {[str(p) for p in paths]}")
    tasks = []
    for f, slug in zip(files, _folder_names(files)):
        ph = problem_hash(f)
        for m in methods:
            tasks.append(Task(str(f), m, str(out / slug / m), input_hash(f, m, ph), plot, f"{slug}/{m}", ph))
    return tasks


def _folder_names(files: list[Path]) -> list[str]:
    """Each problem file's result folder: its file name, with its folder's name where two files
    share a name, and a hash of its path where names still collide once made safe (`a b.toml` and
    `a_b.toml` both became `a_b/`, one result overwrote the other), case-insensitively (a macOS
    or Windows disk)."""
    stems = [f.stem for f in files]
    slugs = [_slug(f.stem if stems.count(f.stem) == 1 else f"{f.parent.name}_{f.stem}") for f in files]
    folded = [s.casefold() for s in slugs]
    return [s if folded.count(s.casefold()) == 1 else
            f"{s}-{hashlib.sha256(str(f.resolve()).encode()).hexdigest()[:6]}" for f, s in zip(files, slugs)]


def _reusable(task: Task) -> dict | None:
    """The recorded row of a complete result of the same inputs, else None.

    Complete: the manifest parses, names this input hash, and every file it lists has its
    recorded size and SHA-256; a solved result must list its trajectory and summary (and its
    plot when plots are asked for)."""
    m = verify_manifest(task.out_dir)
    if m is None or m.get("input_hash") != task.input_hash or not isinstance(m.get("row"), dict):
        return None
    row = dict(m["row"])
    need = {"summary.json", "trajectory.csv"} | ({"plot.png"} if task.plot else set())
    if row.get("status") not in ("error", "skipped") and not need <= set(m["files"]):
        return None
    row.update(problem_path=task.problem_path, result_dir=task.result_dir)
    return row


def _recovered(out: Path, rows: list[dict]) -> list[dict]:
    """The rows of complete result folders (a valid manifest) that ``rows`` lack: a results.csv row
    that was damaged (and dropped) or lost comes back from its folder, whatever the batch now runs."""
    have = {r.get("result_dir") for r in rows}
    found = []
    for mf in sorted(out.glob("*/*/manifest.json")):
        rel = mf.parent.relative_to(out).as_posix()
        if rel in have:
            continue
        m = verify_manifest(mf.parent)
        if m is not None and isinstance(m.get("row"), dict):
            found.append({**m["row"], "result_dir": rel})
    return found


def run_batch(paths, methods=("baseline", "nlp", "freeform"), out_dir: str | Path = "batch_out", jobs: int = 1,
              dask: str | None = None, force: bool = False, plot: bool = True,
              progress: bool = True) -> BatchResult:
    """Solve every problem under ``paths`` with every method; record results.csv as each result
    finishes and summary.md at the end (also after a Ctrl-C, which raises BatchInterrupted)."""
    if not isinstance(jobs, int) or jobs < 1:
        raise ProblemError(f"jobs = {jobs!r} must be an integer >= 1")
    check_methods(list(methods))
    t0 = time.perf_counter()
    out = check_out_dir(out_dir)
    with FolderLock(out) as lock:
        tasks = plan(paths, list(methods), out, plot)
        previous = read_results(out, drop_damaged=True)
        previous += _recovered(out, previous)
        kept, dropped = _current_rows(kept_rows(previous, tasks), tasks)
        rows: dict[str, dict] = {}
        todo = []
        for t in tasks:
            old = None if force else _reusable(t)
            if old is not None:
                rows[t.result_dir] = old
            else:
                todo.append(t)
        todo.sort(key=_cost_guess(previous), reverse=True)   # longest first: a shorter tail
        bar = Progress(len(todo), progress and bool(todo))
        try:
            stream = execute(run_task, todo, jobs, dask, bar, keep_fd=lock.fd,
                             discard=lambda t: drop_manifest(t.out_dir))
            with contextlib.closing(stream):
                for row in stream:
                    rows[row["result_dir"]] = row
                    write_results(out, merge_rows(tasks, rows, kept))
        except KeyboardInterrupt:
            bar.stop()
            write_tables(out, merge_rows(tasks, rows, kept))
            raise BatchInterrupted(f"{len(rows)} of {len(tasks)} results recorded in "
                                   f"{out / 'results.csv'}; rerun the same command to continue") from None
        write_tables(out, merge_rows(tasks, rows, kept))
    ordered = cross_check([rows[t.result_dir] for t in tasks])
    return BatchResult(tuple(ordered), str(out), time.perf_counter() - t0, len(tasks) - len(todo), len(todo),
                       tuple(f"{r.get('problem')} {r.get('method')}" for r in dropped))


def _current_rows(kept: list[dict], tasks: list[Task]) -> tuple[list[dict], list[dict]]:
    """(rows to keep, rows dropped): an earlier row of a problem this batch solves whose inputs
    have changed since (problem, log or platform file, tiltmpc) is no result of this problem any
    more - kept, it was compared beside the new rows as if of the same inputs."""
    now = {path_key(t.problem_path): t.problem_hash for t in tasks}
    keep, drop = [], []
    for r in kept:
        path = r.get("problem_path")
        key = path_key(path)
        if key not in now:
            keep.append(r)
        elif r.get("problem_hash"):
            (keep if r["problem_hash"] == now[key] else drop).append(r)
        else:       # a row of a results.csv from before problem_hash: its method's input hash
            (keep if r.get("input_hash") == input_hash(path, str(r.get("method"))) else drop).append(r)
    return keep, drop


def _cost_guess(previous: list[dict]):
    """Sort key: a task's previous wall time where known, else a per-method guess [s]."""
    guess = {"baseline": 1.0, "freeform": 5.0, "nlp": 10.0, "mpc": 5.0, "classic": 1.0}
    old = {(r.get("problem_path"), r.get("method")): r for r in previous}

    def cost(t: Task) -> float:
        w = to_float(old.get((t.problem_path, t.method), {}).get("wall_time_s"))
        return w if math.isfinite(w) else guess.get(t.method, 5.0)
    return cost


