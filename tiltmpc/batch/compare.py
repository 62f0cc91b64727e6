"""Compare the methods of a batch per problem: error ratios to the baseline, win counts on RMS
and on max error, median and worst factors (``compare``), and the report files
``comparison.md`` / ``comparison.png`` (``write_comparison``; rendering in :mod:`tiltmpc.io.files`).

Table-driven: the methods come from the rows (in ``METHODS`` order, then any other), and the
figures ranked are ``COMPARE_METRICS``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from tiltmpc.errors import ProblemError
from tiltmpc.io.outdir import write_text
from tiltmpc.problem import METHODS
from tiltmpc.batch.results import metric_figure, path_key, read_results, to_float
from tiltmpc.metrics.cue_error import VIOLATION_TOL

#: the figures methods are ranked on: (name, results.csv column)
COMPARE_METRICS = (("rms", "rms_error_g"), ("max", "max_abs_error_g"))
BASELINE = "baseline"
BOUND = "freeform"          # the free-form optimum: no profile under the same limits does better
NOT_SOLVED = ("error", "skipped")
#: errors below this are shown at this value [g] in "x bound" and the figure: 1 mg is half the
#: lowest linear-acceleration perception threshold (2-27 mg, Benson 1990 as quoted by the thesis),
#: and the free form fits some problems to ~1e-17 g, which as a divisor says nothing
FLOOR_G = 1e-3


@dataclass(frozen=True)
class Comparison:
    """Per problem: each method's row and ratios to the baseline; per method: totals.

    ``problems[i]``: {"problem", "methods": {method: row}, "<m>_rms_ratio", "<m>_max_ratio"}
    (method / baseline, < 1 is better) and "<m>_<metric>_xbound": the error over the free-form
    bound's on that problem, both clipped below at ``floor_g`` (1 = as good as any profile).
    ``totals[m]``: "compared", and per metric name of
    ``COMPARE_METRICS`` a dict {"wins", "ties", "losses": {problem: ratio}, "median_factor",
    "worst_factor", "worst_problem"} (factor = baseline / method, > 1 is better; worst = the
    smallest); the RMS figures are also at the top level ("wins", "median_factor", ...)."""

    problems: tuple[dict, ...]
    methods: tuple[str, ...]
    totals: dict
    baseline: str = BASELINE
    bound: str | None = BOUND       # None when no free-form rows were run
    floor_g: float = FLOOR_G
    metrics: tuple = COMPARE_METRICS
    motion_pairs: tuple = ()        # :func:`motion_pairs`: tilt vs tilt+translation of the same signal


def _ratio(rows, method: str, key: str) -> float:
    """method / baseline of ``key``, on the executed figure (``executed_`` + key) where both rows have it."""
    b, m = rows.get(BASELINE), rows.get(method)
    if b is None or m is None or b.get("status") in NOT_SOLVED or m.get("status") in NOT_SOLVED:
        return math.nan
    vb, vm = _figures(b, m, key)
    return vm / vb if vb > 0 else (1.0 if vm == vb else math.inf)


def _figures(a, b, key: str) -> tuple[float, float]:
    """(a's, b's) ``key`` as ranked: the executed figure where both rows have it, and the RMS over
    both channels on a two-channel problem (:func:`tiltmpc.batch.results.rms_figure`)."""
    ea, eb = metric_figure(a, key, True), metric_figure(b, key, True)
    return (ea, eb) if math.isfinite(ea) and math.isfinite(eb) else (metric_figure(a, key, False),
                                                                     metric_figure(b, key, False))


def method_order(rows) -> list[str]:
    """Methods present in the rows: those of ``METHODS`` in its order, then any other."""
    seen = list(dict.fromkeys(r["method"] for r in rows))
    return [m for m in METHODS if m in seen] + [m for m in seen if m not in METHODS]


def violates(row) -> bool:
    return to_float(row.get("worst_violation")) > VIOLATION_TOL or row.get("status") == "violates_limits"


def compare(rows_or_dir) -> Comparison:
    """Every method against the baseline per problem, and totals per method (see Comparison)."""
    rows = read_results(rows_or_dir) if isinstance(rows_or_dir, (str, Path)) else list(rows_or_dir)
    if not rows:
        raise ProblemError(f"no results to compare in {rows_or_dir!s} (run `tiltmpc batch` first)")
    order = method_order(rows)
    labels = problem_labels(rows)
    by: dict[str, dict] = {}
    for r in rows:
        by.setdefault(labels[_problem_key(r)], {})[r["method"]] = r
    for name, rs in by.items():
        _same_inputs(name, rs)
    problems = []
    for name, rs in by.items():
        e = {"problem": name, "methods": rs}
        for m in order:
            for metric, key in COMPARE_METRICS:
                if m != BASELINE:
                    e[f"{m}_{metric}_ratio"] = _ratio(rs, m, key)
                e[f"{m}_{metric}_xbound"] = _xbound(rs, m, key)
        problems.append(e)
    totals = {m: _totals(problems, m) for m in order if m != BASELINE}
    return Comparison(tuple(problems), tuple(order), totals, bound=BOUND if BOUND in order else None,
                      motion_pairs=motion_pairs(rows))


def _same_inputs(name: str, rows: dict) -> None:
    """One problem's rows must come from one set of inputs (their ``problem_hash``; a batch drops
    the rows its changed inputs made stale, so this catches a results.csv put together by hand)."""
    hashes = {m: r.get("problem_hash") for m, r in rows.items() if r.get("problem_hash")}
    if len(set(hashes.values())) > 1:
        which = ", ".join(f"{m} {h}" for m, h in hashes.items())
        raise ProblemError(f"results.csv: the rows of {name} were computed from different inputs (problem_hash: "
                           f"{which}); rerun `tiltmpc batch` with all their methods")


def _problem_key(row) -> str:
    """A result's problem: its problem file (two files may share a ``name``; the path normalised, so
    that a relative and an absolute spelling are one file), else its name."""
    return path_key(row.get("problem_path")) or row["problem"]


def problem_labels(rows) -> dict[str, str]:
    """Each problem's label in the tables: its name, or where several problem files share that
    name, the name with as many of the file's folders as tell them apart (``braking_stop (two_axis)``)."""
    files: dict[str, set] = {}
    for r in rows:
        files.setdefault(r["problem"], set()).add(_problem_key(r))
    out = {}
    for name, keys in files.items():
        if len(keys) == 1:
            out.update({k: name for k in keys})
            continue
        parts = {k: Path(k).parent.parts for k in keys}
        depth = next((d for d in range(1, max(map(len, parts.values())) + 1)
                      if len({p[-d:] for p in parts.values()}) == len(keys)), None)
        for k, p in parts.items():
            out[k] = f"{name} ({'/'.join(p[-depth:]) if depth else k})"
    return out


#: a problem named ``<base>`` + this suffix is ``<base>`` with ``motion = "tilt+translation"``
TRANSLATION_SUFFIX = "_translation"


def motion_pairs(rows) -> tuple[dict, ...]:
    """Tilt alone vs tilt+translation, per problem pair and method: the rows of ``<base>`` (motion
    ``tilt``) and ``<base>_translation`` (motion ``tilt+translation``) solved by the same method,
    with both total RMS errors [g] (sqrt(lat^2 + long^2); executed too where both have it) and the
    gain (tilt / tilt+translation, > 1: the translation helps)."""
    labels = problem_labels(rows)
    by = {(_problem_key(r), r["method"]): r for r in rows if solved(r)}
    out = []
    for (key, method), tr in by.items():
        name = tr["problem"]
        if not name.endswith(TRANSLATION_SUFFIX) or tr.get("motion") != "tilt+translation":
            continue
        ti = by.get((_base_key(tr), method))
        if ti is None or ti.get("motion") != "tilt":
            continue
        base = labels[_problem_key(ti)]
        a, b = to_float(ti.get("rms_error_g_total")), to_float(tr.get("rms_error_g_total"))
        # on a pitch problem the one channel is the longitudinal one: counted once
        ea, eb = (math.hypot(0.0 if r.get("axis") == "pitch" else to_float(r.get("executed_rms_error_g")),
                             to_float(r.get("executed_rms_error_g_long"))) for r in (ti, tr))
        out.append({"problem": base, "method": method, "tilt_rms_g": a, "translation_rms_g": b,
                    "gain": a / b if b > 0 else math.inf, "tilt_executed_rms_g": ea,
                    "translation_executed_rms_g": eb, "executed_gain": ea / eb if eb > 0 else math.nan,
                    "max_translation_m": to_float(tr.get("max_translation_m")),
                    "violates": violates(ti) or violates(tr)})
    return tuple(sorted(out, key=lambda d: (d["problem"], d["method"])))


def _base_key(tr) -> str:
    """The problem key of a ``<base>_translation`` row's ``<base>``: the file beside it, named
    without the suffix (else, without a path, the name)."""
    path = tr.get("problem_path")
    if not path:
        return tr["problem"][:-len(TRANSLATION_SUFFIX)]
    p = Path(_problem_key(tr))
    stem = p.stem[:-len(TRANSLATION_SUFFIX)] if p.stem.endswith(TRANSLATION_SUFFIX) else p.stem
    return str(p.with_name(stem + p.suffix))


def solved(row) -> bool:
    return row is not None and row.get("status") not in NOT_SOLVED


def _xbound(rows, method: str, key: str) -> float:
    m, b = rows.get(method), rows.get(BOUND)
    if not (solved(m) and solved(b)):
        return math.nan
    vm, vb = metric_figure(m, key, False), metric_figure(b, key, False)
    return max(vm, FLOOR_G) / max(vb, FLOOR_G) if math.isfinite(vm) and math.isfinite(vb) else math.nan


def _totals(problems, m: str) -> dict:
    # a result that violates a limit must not be sent to a platform: it wins nothing (a loss)
    bad = {e["problem"] for e in problems if m in e["methods"] and violates(e["methods"][m])}
    t: dict = {"violations": [e["problem"] for e in problems if m in e["methods"]
                              and to_float(e["methods"][m].get("worst_violation")) > VIOLATION_TOL]}
    for metric, _ in COMPARE_METRICS:
        ratios = [(e["problem"], e[f"{m}_{metric}_ratio"]) for e in problems
                  if math.isfinite(e[f"{m}_{metric}_ratio"])]
        factors = sorted((1 / r if r > 0 else math.inf, p) for p, r in ratios)
        t[metric] = {"compared": len(ratios),
                     "wins": len([p for p, r in ratios if r < 1 - 1e-6 and p not in bad]),
                     "ties": len([p for p, r in ratios if abs(r - 1) <= 1e-6 and p not in bad]),
                     "losses": {p: r for p, r in ratios if r > 1 + 1e-6 or p in bad},
                     "median_factor": _median([f for f, _ in factors]),
                     "worst_factor": factors[0][0] if factors else math.nan,
                     "worst_problem": factors[0][1] if factors else "",
                     "best_factor": factors[-1][0] if factors else math.nan}
    rms = t[COMPARE_METRICS[0][0]]
    t.update(compared=rms["compared"], wins=rms["wins"], ties=rms["ties"], losses=rms["losses"],
             median_factor=rms["median_factor"], min_factor=rms["worst_factor"], max_factor=rms["best_factor"])
    return t


def _median(xs) -> float:
    xs = sorted(xs)
    if not xs:
        return math.nan
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def write_comparison(out_dir: str | Path, plot: bool = True) -> Comparison:
    """``out_dir/comparison.md`` (and ``comparison.png``) from ``out_dir/results.csv``."""
    from tiltmpc.batch.compare_report import comparison_markdown, plot_comparison

    comp = compare(out_dir)
    write_text(Path(out_dir) / "comparison.md", comparison_markdown(comp))
    if plot:
        plot_comparison(comp, Path(out_dir) / "comparison.png")
    return comp
