"""Solve a library of problems with several methods: a pure, resumable map over (problem, method).

``run_batch(paths, methods, out_dir, jobs=N)`` expands folders into problem files, runs every
(problem, method) task in local processes (``concurrent.futures``) or on a Dask distributed
cluster (``dask="local"`` or a scheduler address; this module is the only dask importer),
and writes

- ``out_dir/results.csv`` — one row per problem and method (``RESULT_COLUMNS``);
- ``out_dir/summary.md``  — the same as a Markdown table, with status counts;
- ``out_dir/<problem>/<method>/`` — ``report.write_solution`` files (trajectory, summary, plot).

A task that fails (problem file that does not load, missing log, solver exception) becomes a
row with status ``error`` and its message; the batch goes on.  Each row stores the hash of its
inputs (problem file bytes, signal data file bytes, method, code version = hash of the
tiltmpc sources); a rerun reuses every row whose hash is unchanged and whose files exist.
"""
from __future__ import annotations

import csv
import hashlib
import math
import sys
import time
import tomllib
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from .errors import DataMissingError, ProblemError, TiltMpcError
from .problem import METHODS

RESULT_COLUMNS = ["problem", "method", "status", "rms_error_g", "max_abs_error_g", "rms_error_g_lowpass",
                  "max_abs_error_g_lowpass", "solve_time_s", "build_time_s", "wall_time_s",
                  "worst_violation", "worst_violation_limit", "violation_rate_deg_s",
                  "violation_accel_deg_s2", "violation_tilt_deg", "violation_stroke_mm", "axis",
                  "duration_s", "samples", "n_warnings", "message", "problem_path", "input_hash",
                  # perceived motion (tiltmpc.vestibular) and MPC step statistics, added later: columns
                  # are only ever appended
                  "perceived_rms_error_g", "time_above_rotation_threshold_s", "time_above_canal_threshold_s",
                  "mpc_step_ms_median", "mpc_step_ms_p99", "mpc_nopreview_rms_error_g",
                  # the execution stage (tiltmpc.execution): what the platform does with the setpoints
                  "executed_rms_error_g", "executed_max_abs_error_g", "executed_rms_error_g_lowpass",
                  "executed_max_abs_error_g_lowpass", "executed_rms_error_g_long", "executed_gap_rms_g",
                  "leg_force_max_n"]
EXECUTED_COLUMNS = RESULT_COLUMNS[RESULT_COLUMNS.index("executed_rms_error_g"):]
VIOLATION_TOL = 1e-6   # relative excess over a cap that counts as a violation


@dataclass(frozen=True)
class Task:
    problem_path: str
    method: str
    out_dir: str           # where this task's files go
    input_hash: str
    plot: bool = True


@dataclass(frozen=True)
class BatchResult:
    rows: tuple[dict, ...]
    out_dir: str
    wall_time_s: float
    reused: int            # rows taken from a previous run
    computed: int

    @property
    def failed(self) -> list[dict]:
        """Rows that errored, did not solve, or (NLP/free-form/MPC) violate a limit."""
        # (the thesis baseline caps the rate only: its violations are findings, reported, not failures)
        return [r for r in self.rows if r["status"] in ("error", "failed") or
                (r["method"] != "baseline" and (r["status"] == "violates_limits"
                                                or _num(r.get("worst_violation")) > VIOLATION_TOL))]


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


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


def code_version() -> str:
    """tiltmpc version plus a hash of its source files (any code change invalidates results)."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        from . import __version__
        h = hashlib.sha256(__version__.encode())
        for f in sorted(Path(__file__).parent.glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
        _CODE_VERSION = f"{__version__}+{h.hexdigest()[:12]}"
    return _CODE_VERSION


def input_hash(problem_path, method: str) -> str:
    """Hash of what a result depends on: problem bytes, signal data bytes, method, code version."""
    from .importers import data_file

    p = Path(problem_path)
    h = hashlib.sha256(f"{method}\0{code_version()}\0".encode())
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
        from .geometry import DEFAULT_PLATFORM, PLATFORM_DIR
        q = Path(plat or DEFAULT_PLATFORM)
        q = q if q.suffix else PLATFORM_DIR / f"{q}.toml"
        h.update(q.read_bytes() if q.is_file() else b"<no platform file>")
    return h.hexdigest()[:16]


# ------------------------------------------------------------------------------------------
# one task (runs in a worker: a pure function of its Task)
# ------------------------------------------------------------------------------------------
def run_task(task: Task) -> dict:
    """Load, solve and write one (problem, method); never raises, an error is a row."""
    from .fit import solve
    from .problem import load_problem
    from .report import write_solution

    t0 = time.perf_counter()
    row = {"problem": Path(task.problem_path).stem, "method": task.method, "status": "error",
           "problem_path": task.problem_path, "input_hash": task.input_hash, "message": ""}
    try:
        problem = load_problem(task.problem_path)
        row["problem"] = problem.name
        row.update(axis=problem.axis, duration_s=problem.signal.duration, samples=problem.signal.t.size)
        result = solve(problem, task.method)
        summary = write_solution(result, problem, task.out_dir, plot=task.plot)
        row.update({k: summary[k] for k in EXECUTED_COLUMNS if k in summary})
        m, v, lim = result.metrics, result.metrics.violations, problem.limits
        stroke = problem.platform.leg_max - problem.platform.leg_min
        rel = {"rate": v.rate_rad_s / lim.max_rate, "accel": v.accel_rad_s2 / lim.max_accel,
               "tilt": v.tilt_rad / lim.max_tilt, "stroke": v.stroke_m / stroke}
        worst = max(rel, key=rel.get)
        row.update(status=result.status, rms_error_g=m.rms_error_g, max_abs_error_g=m.max_abs_error_g,
                   rms_error_g_lowpass=m.rms_error_g_lowpass, max_abs_error_g_lowpass=m.max_abs_error_g_lowpass,
                   solve_time_s=result.solve_time_s, build_time_s=result.build_time_s,
                   worst_violation=rel[worst], worst_violation_limit=worst if rel[worst] > VIOLATION_TOL else "",
                   violation_rate_deg_s=math.degrees(v.rate_rad_s),
                   violation_accel_deg_s2=math.degrees(v.accel_rad_s2),
                   violation_tilt_deg=math.degrees(v.tilt_rad), violation_stroke_mm=1e3 * v.stroke_m,
                   n_warnings=len(result.warnings), message=" | ".join(result.warnings)[:500])
        for key in ("perceived_rms_error_g", "time_above_rotation_threshold_s", "time_above_canal_threshold_s",
                    "mpc_step_ms_median", "mpc_step_ms_p99"):
            if key in result.extra:
                row[key] = result.extra[key]
        if task.method == "mpc":     # what a live driver without preview would lose (issue 6)
            from dataclasses import replace
            live = replace(problem, settings=replace(problem.settings, mpc_preview="none"))
            row["mpc_nopreview_rms_error_g"] = solve(live, "mpc", execute=False).metrics.rms_error_g
    except DataMissingError as exc:      # a recorded log absent from this machine: not a failure
        row["status"] = "skipped"
        row["message"] = f"{type(exc).__name__}: {exc}"[:500]
    except TiltMpcError as exc:
        row["message"] = f"{type(exc).__name__}: {exc}"[:500]
    except Exception as exc:   # a bug or a library failure: record it, keep the batch going
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        row["message"] = f"{type(exc).__name__}: {exc} (at {Path(tb.filename).name}:{tb.lineno})"[:500]
    row["wall_time_s"] = time.perf_counter() - t0
    return row


# ------------------------------------------------------------------------------------------
# the batch
# ------------------------------------------------------------------------------------------
def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "problem"


def plan(paths, methods, out_dir, plot: bool = True) -> list[Task]:
    for m in methods:
        if m not in METHODS:
            raise ProblemError(f"method {m!r} is not one of {METHODS}")
    out = Path(out_dir)
    files = discover(paths)
    stems = [f.stem for f in files]
    tasks = []
    for f in files:
        # two problems with one file name (in different folders) get their folder in the name
        slug = _slug(f.stem if stems.count(f.stem) == 1 else f"{f.parent.name}_{f.stem}")
        for m in methods:
            tasks.append(Task(str(f), m, str(out / slug / m), input_hash(f, m), plot))
    return tasks


def read_results(out_dir) -> list[dict]:
    p = Path(out_dir) / "results.csv"
    if not p.is_file():
        return []
    with p.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _reusable(task: Task, previous: dict) -> dict | None:
    row = previous.get((task.problem_path, task.method))
    if row is None or row.get("input_hash") != task.input_hash:
        return None
    if row.get("status") not in ("error", "skipped") and not (Path(task.out_dir) / "summary.json").is_file():
        return None
    return row


class Progress:
    """A one-line progress bar on stderr (no dependency); silent when disabled."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.total, self.done, self.enabled = total, 0, enabled
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()

    def update(self, label: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        frac = self.done / max(self.total, 1)
        bar = "#" * int(30 * frac)
        el = time.perf_counter() - self.t0
        self.stream.write(f"\r[{bar:<30}] {self.done}/{self.total} {el:6.1f} s  {label[:40]:<40}")
        if self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def _execute(tasks, jobs: int, dask, progress: Progress):
    if not tasks:
        return
    if dask:
        yield from _execute_dask(tasks, jobs, dask, progress)
        return
    if jobs <= 1:
        for t in tasks:
            row = run_task(t)
            progress.update(f"{row['problem']} {row['method']}")
            yield row
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futs = [pool.submit(run_task, t) for t in tasks]
        for f in as_completed(futs):
            row = f.result()
            progress.update(f"{row['problem']} {row['method']}")
            yield row


def _execute_dask(tasks, jobs: int, address: str, progress: Progress):
    try:
        from distributed import Client, LocalCluster, as_completed as dask_completed
    except ImportError:
        raise ProblemError("--dask needs the dask extra: pip install 'tiltmpc[dask]'") from None
    cluster = None
    try:
        if address == "local":
            cluster = LocalCluster(n_workers=max(jobs, 1), threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        else:
            client = Client(address, timeout=10)
    except OSError as exc:
        raise ProblemError(f"cannot reach the Dask scheduler at {address!r}: {exc}") from None
    try:
        futs = client.map(run_task, tasks, pure=False)
        for f in dask_completed(futs):
            row = f.result()
            progress.update(f"{row['problem']} {row['method']}")
            yield row
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_batch(paths, methods=("baseline", "nlp", "freeform"), out_dir="batch_out", jobs: int = 1,
              dask: str | None = None, force: bool = False, plot: bool = True,
              progress: bool = True) -> BatchResult:
    """Solve every problem under ``paths`` with every method; write results.csv and summary.md."""
    if not isinstance(jobs, int) or jobs < 1:
        raise ProblemError(f"jobs = {jobs!r} must be an integer >= 1")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tasks = plan(paths, list(methods), out, plot)
    previous = {} if force else {(r.get("problem_path"), r.get("method")): r for r in read_results(out)}
    rows: dict[tuple[str, str], dict] = {}
    todo = []
    for t in tasks:
        old = _reusable(t, previous)
        if old is not None:
            rows[(t.problem_path, t.method)] = old
        else:
            todo.append(t)
    # longest first (previous wall times where known, else a per-method guess): shorter tail
    guess = {"baseline": 1.0, "freeform": 5.0, "nlp": 10.0, "mpc": 5.0}
    old_rows = {(r.get("problem_path"), r.get("method")): r for r in read_results(out)}
    def cost(t):
        w = _num(old_rows.get((t.problem_path, t.method), {}).get("wall_time_s"))
        return w if math.isfinite(w) else guess.get(t.method, 5.0)
    todo.sort(key=cost, reverse=True)
    bar = Progress(len(todo), progress and bool(todo))
    for row in _execute(todo, jobs, dask, bar):
        rows[(row["problem_path"], row["method"])] = row
    ordered = [rows[(t.problem_path, t.method)] for t in tasks]
    write_results(out, ordered)
    (out / "summary.md").write_text(summary_markdown(ordered))
    return BatchResult(tuple(ordered), str(out), time.perf_counter() - t0, len(tasks) - len(todo), len(todo))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else ""
    return "" if v is None else str(v)


def write_results(out_dir, rows) -> None:
    with (Path(out_dir) / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, RESULT_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in RESULT_COLUMNS})


def summary_markdown(rows) -> str:
    """Markdown: status counts and one line per (problem, method)."""
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    lines = ["# Batch summary", "", "Status counts: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())), "",
             "| problem | method | status | RMS [g] | max [g] | worst violation | solve [s] | note |",
             "|---|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        wv = _num(r.get("worst_violation"))
        wv_s = "—" if not math.isfinite(wv) else ("none" if wv <= VIOLATION_TOL else
                                                   f"{100 * wv:.2g} % ({r.get('worst_violation_limit')})")
        note = str(r.get("message") or "").replace("|", "/")[:120]
        lines.append(f"| {r['problem']} | {r['method']} | {r['status']} | {_g(r.get('rms_error_g'))} | "
                     f"{_g(r.get('max_abs_error_g'))} | {wv_s} | {_g(r.get('solve_time_s'), 2)} | {note} |")
    return "\n".join(lines) + "\n"


def _g(v, digits: int = 3) -> str:
    x = _num(v)
    return "—" if not math.isfinite(x) else (f"{x:.{digits}f}" if digits <= 2 else f"{x:.{digits}e}")


# ------------------------------------------------------------------------------------------
# comparison against the baseline
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Comparison:
    """Per problem: each method's row; totals of the NLP (and free-form) against the baseline."""

    problems: tuple[dict, ...]      # {"problem", "methods": {method: row}, "nlp_rms_ratio", ...}
    methods: tuple[str, ...]
    totals: dict


def _ratio(rows, method: str, key: str) -> float:
    """method / baseline of ``key``, on the executed figure (``executed_`` + key) where both rows have it."""
    b, m = rows.get("baseline"), rows.get(method)
    if b is None or m is None or b.get("status") in ("error", "skipped") or m.get("status") in ("error", "skipped"):
        return math.nan
    ex = "executed_" + key
    if math.isfinite(_num(b.get(ex))) and math.isfinite(_num(m.get(ex))):
        key = ex
    vb, vm = _num(b.get(key)), _num(m.get(key))
    return vm / vb if vb > 0 else (1.0 if vm == vb else math.inf)


def compare(rows_or_dir) -> Comparison:
    """Baseline vs NLP vs free-form (vs MPC) per problem: error ratios (method / baseline, < 1 is
    better) of the executed errors (the fitted ones for rows without them), and totals: on how many problems the NLP beats the baseline and the median factor
    baseline RMS / NLP RMS."""
    rows = read_results(rows_or_dir) if isinstance(rows_or_dir, (str, Path)) else list(rows_or_dir)
    if not rows:
        raise ProblemError(f"no results to compare in {rows_or_dir!s} (run `tiltmpc batch` first)")
    order = [m for m in METHODS if any(r["method"] == m for r in rows)]
    by: dict[str, dict] = {}
    for r in rows:
        by.setdefault(r["problem"], {})[r["method"]] = r
    problems, totals = [], {}
    for name, rs in by.items():
        e = {"problem": name, "methods": rs}
        for m in order:
            if m != "baseline":
                e[f"{m}_rms_ratio"] = _ratio(rs, m, "rms_error_g")
                e[f"{m}_max_ratio"] = _ratio(rs, m, "max_abs_error_g")
        problems.append(e)
    for m in order:
        if m == "baseline":
            continue
        ratios = [(e["problem"], e[f"{m}_rms_ratio"]) for e in problems if math.isfinite(e[f"{m}_rms_ratio"])]
        # a result that violates a limit must not be sent to a platform: it wins nothing (a loss)
        bad = {e["problem"] for e in problems if m in e["methods"]
               and (_num(e["methods"][m].get("worst_violation")) > VIOLATION_TOL
                    or e["methods"][m].get("status") == "violates_limits")}
        wins = [p for p, r in ratios if r < 1 - 1e-6 and p not in bad]
        ties = [p for p, r in ratios if abs(r - 1) <= 1e-6 and p not in bad]
        losses = {p: r for p, r in ratios if r > 1 + 1e-6 or p in bad}
        factors = sorted(1 / r for _, r in ratios if r > 0)
        viol = [e["problem"] for e in problems if m in e["methods"]
                and _num(e["methods"][m].get("worst_violation")) > VIOLATION_TOL]
        totals[m] = {"compared": len(ratios), "wins": len(wins), "ties": len(ties), "losses": losses,
                     "median_factor": _median(factors), "min_factor": factors[0] if factors else math.nan,
                     "max_factor": factors[-1] if factors else math.nan, "violations": viol}
    return Comparison(tuple(problems), tuple(order), totals)


def _median(xs) -> float:
    if not xs:
        return math.nan
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def write_comparison(out_dir, plot: bool = True) -> Comparison:
    """``out_dir/comparison.md`` (and ``comparison.png``) from ``out_dir/results.csv``."""
    from .report import comparison_markdown, plot_comparison

    comp = compare(out_dir)
    (Path(out_dir) / "comparison.md").write_text(comparison_markdown(comp))
    if plot:
        plot_comparison(comp, Path(out_dir) / "comparison.png")
    return comp
