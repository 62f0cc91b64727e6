"""``comparison.md`` and ``comparison.png`` of a :class:`tiltmpc.batch.compare.Comparison`.

Both are table-driven: rows and bars come from the comparison's methods and metrics, and the
columns of the tables from ``SHORT_COLUMNS`` / ``DETAIL_COLUMNS`` (a new column is one line).
Errors are in mg (1 mg = 0.001 g = 9.80665 mm/s^2).
"""
from __future__ import annotations

import math

from tiltmpc.batch.results import metric_figure, to_float
from tiltmpc.metrics.cue_error import VIOLATION_TOL
from pathlib import Path

NOT_SOLVED = ("error", "skipped")


def _mg(v) -> str:
    x = to_float(v)
    return f"{1e3 * x:.3g}" if math.isfinite(x) else "—"


def _x(v) -> str:
    x = to_float(v)
    return f"{x:.3g}" if math.isfinite(x) else "—"


def status_text(row) -> str:
    """The status, with the limit a result exceeds (and by how much of its cap)."""
    s = str(row.get("status", ""))
    wv = to_float(row.get("worst_violation"))
    if s not in NOT_SOLVED and wv > VIOLATION_TOL:
        lim = row.get("worst_violation_limit")
        s += f"; exceeds {f'the {lim} cap' if lim else 'a limit'} by {100 * wv:.2g} %"
    return s


def _metric_key(comp, name: str) -> str:
    return dict(comp.metrics)[name]


#: the leading table, one row per (problem, method): (header, cell(comp, entry, method, row))
SHORT_COLUMNS = [
    ("problem", lambda c, e, m, r: e["problem"]),
    ("method", lambda c, e, m, r: m),
    # two-channel problems: over both channels, sqrt(lat^2 + long^2), as they are ranked
    ("RMS [mg]", lambda c, e, m, r: _mg(metric_figure(r, _metric_key(c, "rms"), False))
     if r["status"] not in NOT_SOLVED else "—"),
    ("executed RMS [mg]", lambda c, e, m, r: _mg(metric_figure(r, _metric_key(c, "rms"), True))
     if r["status"] not in NOT_SOLVED else "—"),
    ("max [mg]", lambda c, e, m, r: _mg(metric_figure(r, _metric_key(c, "max"), False))
     if r["status"] not in NOT_SOLVED else "—"),
    ("× bound", lambda c, e, m, r: _x(e.get(f"{m}_rms_xbound"))),
    ("status", lambda c, e, m, r: status_text(r)),
]

#: the detailed table below it: (header, cell(comp, entry, method, row), results.csv column it needs)
DETAIL_COLUMNS = [
    ("RMS [g]", lambda c, e, m, r: _g(r.get("rms_error_g")), "rms_error_g"),
    ("max [g]", lambda c, e, m, r: _g(r.get("max_abs_error_g")), "max_abs_error_g"),
    ("executed RMS [g]", lambda c, e, m, r: _g(r.get("executed_rms_error_g")), "executed_rms_error_g"),
    ("executed max [g]", lambda c, e, m, r: _g(r.get("executed_max_abs_error_g")), "executed_max_abs_error_g"),
    ("RMS / baseline", lambda c, e, m, r: _x(e.get(f"{m}_rms_ratio")), "rms_error_g"),
    ("max / baseline", lambda c, e, m, r: _x(e.get(f"{m}_max_ratio")), "max_abs_error_g"),
    ("max × bound", lambda c, e, m, r: _x(e.get(f"{m}_max_xbound")), "max_abs_error_g"),
    ("RMS 1 Hz LP [g]", lambda c, e, m, r: _g(r.get("rms_error_g_lowpass")), "rms_error_g_lowpass"),
    ("perceived RMS [g]", lambda c, e, m, r: _g(r.get("perceived_rms_error_g")), "perceived_rms_error_g"),
    ("rate > 3°/s [s]", lambda c, e, m, r: _x(r.get("time_above_rotation_threshold_s")),
     "time_above_rotation_threshold_s"),
    ("MPC no-preview / full RMS", lambda c, e, m, r: _nopreview(r), "mpc_nopreview_rms_error_g"),
    ("MPC no-preview / classic RMS", lambda c, e, m, r: _x(_causal_vs_classic(e["methods"])) if m == "mpc" else "—",
     "mpc_nopreview_rms_error_g"),
    ("solve [s]", lambda c, e, m, r: _x(r.get("solve_time_s")), "solve_time_s"),
]


def _g(v) -> str:
    x = to_float(v)
    return f"{x:.3e}" if math.isfinite(x) else "—"


def _nopreview(row) -> str:
    full, none = to_float(row.get("rms_error_g")), to_float(row.get("mpc_nopreview_rms_error_g"))
    return f"{none / full:.3g}" if math.isfinite(none) and full > 0 else "—"


def _causal_vs_classic(rows) -> float:
    """MPC-without-preview RMS / classic RMS of one problem's rows (nan when either is missing), both
    channels together (sqrt(lat^2 + long^2)) where the rows have them."""
    c, m = rows.get("classic"), rows.get("mpc")
    if c is None or m is None or c.get("status") in NOT_SOLVED or m.get("status") in NOT_SOLVED:
        return math.nan
    vc, vm = to_float(c.get("rms_error_g_total")), to_float(m.get("mpc_nopreview_rms_error_g_total"))
    if not (math.isfinite(vc) and math.isfinite(vm)):     # rows written before the total columns
        vc, vm = to_float(c.get("rms_error_g")), to_float(m.get("mpc_nopreview_rms_error_g"))
    return vm / vc if vc > 0 and math.isfinite(vm) else math.nan


def _table(header, cells) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|",
            *("| " + " | ".join(str(x).replace("|", "/") for x in c) + " |" for c in cells)]


def _entries(comp):
    for e in comp.problems:
        for m in comp.methods:
            if m in e["methods"]:
                yield e, m, e["methods"][m]


def comparison_markdown(comp) -> str:
    """Short table first (problem, method, fitted and executed RMS and max [mg], × bound, status), then totals,
    skipped and failed rows, and the detailed table."""
    floor = f"{1e3 * comp.floor_g:g} mg"
    bound = (f"× bound: RMS error over the free-form bound's RMS on the same problem, both clipped "
             f"below at {floor} (half the lowest linear-acceleration perception threshold); 1 = as "
             "good as any profile under the same limits. RMS and max are the fitted trajectory's, "
             "executed RMS is what the platform does with its setpoints (the totals rank on the executed "
             "figures where a row has them); on a problem with two channels the RMS is over both, "
             "sqrt(lat² + long²), and max is the lateral channel's." if comp.bound else
             "× bound: — (no free-form results in this folder: run the batch with `freeform` too).")
    # rows not solved are listed under "Skipped and failed" below, not as rows of dashes first
    short = [[f(comp, e, m, r) for _, f in SHORT_COLUMNS] for e, m, r in _entries(comp)
             if r["status"] not in NOT_SOLVED]
    lines = ["# Comparison of the methods", "", "Errors in mg (1 mg = 0.001 g). " + bound, "",
             *_table([h for h, _ in SHORT_COLUMNS], short), "", "## Totals against the baseline", ""]
    lines += [_totals_line(m, t) for m, t in comp.totals.items()]
    lines += _mpc_line(comp)
    lines += _motion_lines(comp)
    odd = [(e["problem"], m, r) for e, m, r in _entries(comp) if r["status"] in NOT_SOLVED]
    if odd:
        lines += ["", "## Skipped and failed", ""]
        lines += [f"- {p} {m}: **{r['status']}** — {r.get('message') or ''}" for p, m, r in odd]
    present = {k for _, _, r in _entries(comp) for k, v in r.items() if str(v or "").strip()}
    cols = [(h, f) for h, f, need in DETAIL_COLUMNS if need in present]
    detail = [[e["problem"], m] + [f(comp, e, m, r) if r["status"] not in NOT_SOLVED else "—" for _, f in cols]
              for e, m, r in _entries(comp)]
    lines += ["", "## Details", "", "Ratios to the baseline: < 1 is better. Errors here in g.", "",
              *_table(["problem", "method"] + [h for h, _ in cols], detail)]
    return "\n".join(lines) + "\n"


def _motion_lines(comp) -> list[str]:
    """Tilt alone vs tilt+translation side by side (problem pairs ``<base>`` / ``<base>_translation``)."""
    if not comp.motion_pairs:
        return []
    cells = [[d["problem"], d["method"], _mg(d["tilt_rms_g"]), _mg(d["translation_rms_g"]), _x(d["gain"]),
              _mg(d["tilt_executed_rms_g"]), _mg(d["translation_executed_rms_g"]), _x(d["executed_gain"]),
              f"{100 * d['max_translation_m']:.3g}" if math.isfinite(d["max_translation_m"]) else "—",
              "yes" if d["violates"] else "no"]
             for d in comp.motion_pairs]
    return ["", "## Tilt alone vs tilt+translation", "",
            "Total RMS error sqrt(lat^2 + long^2) in mg, fitted and executed, of each problem pair "
            "`<base>` (motion tilt) and `<base>_translation`; gain = tilt / tilt+translation (> 1: the "
            "translation helps).", "",
            *_table(["problem", "method", "tilt [mg]", "tilt+translation [mg]", "gain ×", "executed tilt [mg]",
                     "executed tilt+translation [mg]", "executed gain ×", "max translation [cm]",
                     "a limit exceeded"], cells)]


def _totals_line(m: str, t: dict) -> str:
    parts = []
    for metric in ("rms", "max"):
        x = t.get(metric)
        if not x:
            continue
        worse = ", ".join(f"{p} (×{r:.3g})" for p, r in x["losses"].items()) or "none"
        parts.append(f"{metric.upper()} better on {x['wins']}/{x['compared']}, equal on {x['ties']}, worse on "
                     f"{len(x['losses'])} ({worse}); improvement factor baseline/{m}: median "
                     f"{x['median_factor']:.3g}, worst {x['worst_factor']:.3g}"
                     + (f" ({x['worst_problem']})" if x["worst_problem"] else ""))
    viol = ", ".join(t["violations"]) or "none"
    return f"- **{m}**: " + "; ".join(parts) + f"; a limit exceeded on: {viol}."


def _mpc_line(comp) -> list[str]:
    loss = sorted(to_float(r.get("mpc_nopreview_rms_error_g")) / to_float(r.get("rms_error_g"))
                  for _, m, r in _entries(comp) if m == "mpc" and to_float(r.get("rms_error_g")) > 0
                  and math.isfinite(to_float(r.get("mpc_nopreview_rms_error_g"))))
    if not loss:
        return []
    out = [f"- **mpc without preview** (a live driver, the coming acceleration predicted) vs full preview: RMS "
           f"×{loss[len(loss) // 2]:.3g} median, worst ×{loss[-1]:.3g}, on {len(loss)} problems."]
    cc = sorted(x for x in (_causal_vs_classic(e["methods"]) for e in comp.problems) if math.isfinite(x))
    if cc:
        out.append(f"- **mpc without preview vs classic** (the classical tilt channel, causal, its natural frequency "
                   f"tuned per problem): RMS ×{cc[len(cc) // 2]:.3g} median, worst ×{cc[-1]:.3g}; <= ×0.8 on "
                   f"{sum(x <= 0.8 for x in cc)} of {len(cc)} problems.")
    return out


# ------------------------------------------------------------------------------------------
# figure
# ------------------------------------------------------------------------------------------
def comparison_bars(comp) -> dict:
    """What comparison.png draws: per panel (RMS, max) and method, one value per problem —
    the error × the free-form bound (clipped at the floor) when the bound was run, else the
    error in mg clipped below at the floor; NaN where a problem has no solved result.
    ``marked``: problems with no solved result at all, with their status."""
    names = [e["problem"] for e in comp.problems]
    relative = comp.bound is not None
    shown = [m for m in comp.methods if not (relative and m == comp.bound)]
    panels = {}
    for metric, key in comp.metrics:
        vals = {}
        for m in shown:
            row_vals = []
            for e in comp.problems:
                r = e["methods"].get(m)
                if relative:
                    v = to_float(e.get(f"{m}_{metric}_xbound"))
                else:
                    v = to_float(r.get(key)) if r is not None and r["status"] not in NOT_SOLVED else math.nan
                    v = 1e3 * max(v, comp.floor_g) if math.isfinite(v) else math.nan
                row_vals.append(v)
            vals[m] = row_vals
        panels[metric] = vals
    marked = {}
    for e in comp.problems:
        st = {r["status"] for r in e["methods"].values()}
        if st <= set(NOT_SOLVED):
            marked[e["problem"]] = "error" if "error" in st else "skipped"
    return {"names": names, "methods": shown, "panels": panels, "marked": marked, "relative": relative,
            "floor": 1.0 if relative else 1e3 * comp.floor_g}


def comparison_figure(comp):
    """Two log panels (RMS and max) of the bars of :func:`comparison_bars`; problems without a
    solved result are a labelled grey slot; the legend sits above the panels."""
    import numpy as np

    from tiltmpc.io.plots import pyplot

    plt = pyplot()
    d = comparison_bars(comp)
    n, ms = len(d["names"]), d["methods"]
    x = np.arange(n)
    w = 0.8 / max(len(ms), 1)
    fig, ax = plt.subplots(2, 1, figsize=(max(8.0, 0.55 * n + 2), 8.5), sharex=True)
    unit = "× free-form bound" if d["relative"] else "[mg]"
    for k, (metric, _) in enumerate(comp.metrics):
        a = ax[k]
        for j, m in enumerate(ms):
            a.bar(x + (j - (len(ms) - 1) / 2) * w, d["panels"][metric][m], w, label=m, color=f"C{j}")
        a.set_yscale("log")
        top = max([v for vals in d["panels"][metric].values() for v in vals if math.isfinite(v)] or [10.0])
        a.set_ylim(d["floor"] * 0.8, max(top, d["floor"]) * 2.0)
        a.axhline(d["floor"], color="k", lw=0.8,
                  label="free-form bound" if d["relative"] else f"floor {d['floor']:g} mg (clipped)")
        a.set_ylabel(f"{metric.upper()} error {unit}")
        a.grid(alpha=0.3, axis="y")
        for i, name in enumerate(d["names"]):
            if name in d["marked"]:
                a.axvspan(i - 0.45, i + 0.45, color="0.85", zorder=0)
                a.text(i, d["floor"] * 1.1, d["marked"][name], rotation=90, ha="center", va="bottom", fontsize=8)
    note = (f"errors under {1e3 * comp.floor_g:g} mg counted as {1e3 * comp.floor_g:g} mg" if d["relative"]
            else "no free-form bound in this batch: absolute errors")
    ax[0].set_title(f"cue error per problem and method ({note})", fontsize=10)
    ax[1].set_xticks(x)
    ax[1].set_xticklabels([f"{s} ({d['marked'][s]})" if s in d["marked"] else s for s in d["names"]],
                          rotation=60, ha="right", fontsize=8)
    handles, labels = ax[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 6), fontsize=9,
               bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig


def plot_comparison(comp, path: str | Path) -> None:
    from tiltmpc.io.plots import pyplot, save_figure

    fig = comparison_figure(comp)
    save_figure(fig, path, dpi=100)
    pyplot().close(fig)
