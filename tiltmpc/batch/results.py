"""The batch results table: its columns, reading and atomic writing, merging, summary.md.

``results.csv`` holds one row per result folder (``result_dir``, relative to the batch
folder); its columns (``RESULT_COLUMNS``) are a contract: only ever appended to.
"""
from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

from tiltmpc.errors import ProblemError
from tiltmpc.metrics.cue_error import VIOLATION_TOL
from tiltmpc.io.outdir import write_text

RESULT_COLUMNS = ["problem", "method", "status", "rms_error_g", "max_abs_error_g", "rms_error_g_lowpass",
                  "max_abs_error_g_lowpass", "solve_time_s", "build_time_s", "wall_time_s",
                  "worst_violation", "worst_violation_limit", "violation_rate_deg_s",
                  "violation_accel_deg_s2", "violation_tilt_deg", "violation_stroke_mm", "axis",
                  "duration_s", "samples", "n_warnings", "message", "problem_path", "input_hash",
                  # perceived motion (tiltmpc.metrics.vestibular) and MPC step statistics (columns are
                  # only ever appended, so these come after the first ones)
                  "perceived_rms_error_g", "time_above_rotation_threshold_s", "time_above_canal_threshold_s",
                  "mpc_step_ms_median", "mpc_step_ms_p99", "mpc_nopreview_rms_error_g",
                  "result_dir",   # the result's folder relative to the batch folder (one row per folder)
                  # the execution stage (tiltmpc.platform.execution): what the platform does with the setpoints
                  "executed_rms_error_g", "executed_max_abs_error_g", "executed_rms_error_g_lowpass",
                  "executed_max_abs_error_g_lowpass", "executed_rms_error_g_long", "executed_gap_rms_g",
                  "leg_force_max_n",
                  # two channels and translation (tiltmpc.model.pose)
                  "rms_error_g_long", "max_abs_error_g_long", "rms_error_g_total", "motion", "cue_model",
                  "max_translation_m", "mpc_nopreview_rms_error_g_total",
                  "problem_hash",  # the inputs less the method: one problem's rows must share it
                  "head_height_m"]  # the cue's head point above the plate [m] (the rigid-body cue's lever)
EXECUTED_COLUMNS = RESULT_COLUMNS[RESULT_COLUMNS.index("executed_rms_error_g"):RESULT_COLUMNS.index("leg_force_max_n") + 1]
POSE_COLUMNS = RESULT_COLUMNS[RESULT_COLUMNS.index("rms_error_g_long"):RESULT_COLUMNS.index("max_translation_m") + 1]
#: columns that differ between two runs of the same inputs (everything else is reproducible)
TIMING_COLUMNS = ("solve_time_s", "build_time_s", "wall_time_s", "mpc_step_ms_median", "mpc_step_ms_p99")


def to_float(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def two_channel(row) -> bool:
    """A row of a problem with a longitudinal channel beside its lateral one (roll axis, a fitted
    longitudinal error: one-channel roll rows have 0 there, pitch rows their one channel)."""
    return row.get("axis") == "roll" and to_float(row.get("rms_error_g_long")) > 0


def rms_figure(row, executed: bool) -> float:
    """The RMS error a row is ranked on [g]: over both channels, sqrt(lat^2 + long^2), on a
    two-channel problem (the lateral alone once ranked braking into a curve); else its channel's.
    ``executed``: of the execution stage's motion (nan where the row has none)."""
    if not executed:
        lat, total = to_float(row.get("rms_error_g")), to_float(row.get("rms_error_g_total"))
        if not two_channel(row):
            return lat
        return total if math.isfinite(total) else math.hypot(lat, to_float(row.get("rms_error_g_long")))
    lat = to_float(row.get("executed_rms_error_g"))
    return math.hypot(lat, to_float(row.get("executed_rms_error_g_long"))) if two_channel(row) else lat


def metric_figure(row, key: str, executed: bool) -> float:
    """A results.csv figure as compared: ``key`` (its ``executed_`` column with ``executed``), the RMS
    over both channels of a two-channel problem (:func:`rms_figure`); nan where the row lacks it."""
    if key == "rms_error_g":
        return rms_figure(row, executed)
    return to_float(row.get("executed_" + key if executed else key))


def cut_text(msg: str, n: int = 500) -> str:
    """At most ``n`` characters, cut at a word boundary (a number is never cut in two)."""
    if len(msg) <= n:
        return msg
    return msg[:n - 1].rsplit(" ", 1)[0] + " …"


def read_results(out_dir: str | Path, drop_damaged: bool = False) -> list[dict]:
    """The rows of a batch folder's results.csv ([] without one).  A damaged row (cut short, or
    with cells beyond the header) is an error, or with ``drop_damaged`` left out: a batch rerun
    rebuilds its rows from the result folders."""
    p = Path(out_dir) / "results.csv"
    if not p.is_file():
        return []
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ProblemError(f"{p} is unreadable ({type(exc).__name__}: {exc}); move it away to start afresh") from None
    width = len(reader.fieldnames or ())
    good = []
    for i, r in enumerate(rows):
        # a row cut short (an interrupted copy) leaves fields None; one with extra cells keys them None
        n = sum(v is not None for k, v in r.items() if k is not None)
        if n == width and None not in r:
            good.append(r)
        elif not drop_damaged:
            raise ProblemError(f"{p}: data row {i + 1} has {n + len(r.get(None) or ())} of the header's {width} "
                               "fields (a truncated or damaged file); rerun the batch to rewrite it, or move it away")
    return good


def merge_rows(tasks, rows: dict, kept: list[dict]) -> list[dict]:
    """This batch's rows in plan order, then the earlier rows it did not recompute (cross-checked)."""
    return cross_check([rows[t.result_dir] for t in tasks if t.result_dir in rows] + kept)


BOUND_FACTOR = 10.0      # "orders of magnitude": a result this many times the free form's RMS ...
BOUND_EXCESS_G = 1e-3    # ... and this far above it [g] (half the lowest otolith threshold, 2 mg)


def cross_check(rows: list[dict]) -> list[dict]:
    """No ``optimal`` row that the free form of the same problem beats by orders of magnitude.

    Where a problem's free-form row (the bound on any profile under the same limits) ran, a
    row of another method whose RMS is more than BOUND_FACTOR x and BOUND_EXCESS_G above it is
    reported ``suboptimal`` with the reason in its message (copies; summary.json of that result
    keeps the method's own status)."""
    bound = {r.get("problem_path"): to_float(r.get("rms_error_g")) for r in rows
             if r.get("method") == "freeform" and r.get("status") in ("optimal", "suboptimal", "out_of_reach")}
    out = []
    for r in rows:
        ff = bound.get(r.get("problem_path"), math.nan)
        rms = to_float(r.get("rms_error_g"))
        if (r.get("status") == "optimal" and r.get("method") != "freeform" and math.isfinite(ff)
                and rms > BOUND_FACTOR * ff and rms - ff > BOUND_EXCESS_G):
            note = (f"the free form on this problem reaches {ff:.3g} g RMS, {rms / max(ff, 1e-300):.3g}x "
                    f"better: not optimal")
            r = {**r, "status": "suboptimal", "message": f"{note}; {r.get('message') or ''}".rstrip("; ")}
        out.append(r)
    return out


def kept_rows(previous: list[dict], tasks) -> list[dict]:
    """Rows of earlier batches that no task of this one replaces (other methods or problems): not
    of a folder this batch writes, nor of a (problem file, method) it solves, whatever folder the
    earlier row had (a file whose folder name changed left its old row beside the new one)."""
    dirs = {t.result_dir for t in tasks}
    pairs = {(path_key(t.problem_path), t.method) for t in tasks}
    return [r for r in previous if r.get("result_dir") not in dirs
            and (path_key(r.get("problem_path")), r.get("method")) not in pairs]


def path_key(path) -> str | None:
    """A problem file's path normalised (a relative and an absolute spelling are one file)."""
    return os.path.normpath(os.path.abspath(path)) if path else None


def write_tables(out: Path, rows) -> None:
    write_results(out, rows)
    write_text(out / "summary.md", summary_markdown(rows))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else ""
    return "" if v is None else str(v)


def write_results(out_dir: str | Path, rows) -> None:
    """``results.csv`` replaced atomically (a reader never sees it empty or truncated)."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, RESULT_COLUMNS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: _fmt(r.get(k)) for k in RESULT_COLUMNS})
    write_text(Path(out_dir) / "results.csv", buf.getvalue())


def summary_markdown(rows) -> str:
    """Markdown: status counts, one line per (problem, method), then every message in full."""
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    lines = ["# Batch summary", "", "Status counts: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())), "",
             "| problem | method | status | RMS [g] | max [g] | worst violation | solve [s] | note |",
             "|---|---|---|---:|---:|---:|---:|---|"]
    notes = []
    for r in rows:
        wv = to_float(r.get("worst_violation"))
        wv_s = "—" if not math.isfinite(wv) else ("none" if wv <= VIOLATION_TOL else
                                                   f"{100 * wv:.2g} % ({r.get('worst_violation_limit')})")
        msg = str(r.get("message") or "").replace("|", "/").strip()
        note = ""
        if msg:
            notes.append(f"{len(notes) + 1}. **{r['problem']} {r['method']}**: {msg}")
            note = f"{cut_text(msg, 80)} [{len(notes)}]"
        lines.append(f"| {r['problem']} | {r['method']} | {r['status']} | {_g(r.get('rms_error_g'))} | "
                     f"{_g(r.get('max_abs_error_g'))} | {wv_s} | {_g(r.get('solve_time_s'), 2)} | {note} |")
    if notes:
        lines += ["", "## Messages", "", *notes]
    return "\n".join(lines) + "\n"


def _g(v, digits: int = 3) -> str:
    x = to_float(v)
    return "—" if not math.isfinite(x) else (f"{x:.{digits}f}" if digits <= 2 else f"{x:.{digits}e}")
