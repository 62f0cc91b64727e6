"""The generic CSV format: one acceleration column of a CSV onto a uniform grid, and the writer.

:func:`load_csv` is the ``generic`` ``[signal] format`` (``--format generic``): a time column
(given or detected) or a given sample rate, an acceleration column and its unit.
:func:`write_csv` writes a signal as a ``t,a`` CSV.  The log importers
(:mod:`tiltmpc.signals.importers`) share the cleaning and resampling step :func:`prepare` and
the time-base check :func:`check_time_base`; files are read through
:mod:`tiltmpc.signals.tables` (strict numbers, bounded size, no content in errors).

Units other than SI are accepted only at this edge (g, mg; ms, us, ns): everything returned is
``Signal.t`` [s] starting at 0 and ``Signal.a`` [m/s^2].  A median time step of at least
``SLOWEST_STEP_S`` or under ``FASTEST_STEP_S`` is refused as a unit mistake.
"""
from __future__ import annotations

import csv
import difflib
import math
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import SignalError
from tiltmpc.signals.signal import DEFAULT_RATE_HZ, Signal, check_rate, max_samples, resample, unit_factor
from tiltmpc.signals.tables import TIME_NAMES, column_indices, describe_header, detect_time_column, head, lines_text, number, read_columns, recognisable_header, sniff_racechrono, unit_in_name
from tiltmpc.units import TIME_UNITS, accel_factor, accel_unit, time_factor, time_unit as _time_unit, unit_plausibility

#: a time step at least this long [s] is not a driving signal's (likely ms read as s)
SLOWEST_STEP_S = 1.0
#: a time step shorter than this [s] (above 10 kHz) is not a driving log's either (s read as ms)
FASTEST_STEP_S = 1e-4


def check_time_base(t_s, column: str, unit: str, where: str) -> None:
    """Refuse a time axis whose median step is >= 1 s: a driving log is sampled faster, and such a
    step is nearly always milliseconds (or a sample counter) read as seconds; likewise a step
    under 0.1 ms (seconds read as ms or us).  The error names the likely unit."""
    t_s = np.asarray(t_s, float)
    d = np.diff(t_s[np.isfinite(t_s)])
    d = d[d > 0]
    if d.size == 0:
        return
    step = float(np.median(d))
    cur = time_factor(unit)
    if step < FASTEST_STEP_S:
        bigger = next((u for u, f in sorted(TIME_UNITS.items(), key=lambda x: x[1])
                       if f > cur and FASTEST_STEP_S <= step / cur * f < SLOWEST_STEP_S), None)
        fix = (f"it looks like {bigger}: pass --time-unit {bigger} (time_unit = \"{bigger}\" in the problem's "
               "[signal])" if bigger else "no time unit makes it a plausible step: check the time column")
        raise SignalError(f"{where}: time column {column!r} read in {unit} has a median step of {step / cur:g} "
                          f"{unit}: {1 / step:.0f} Hz is faster than any driving log; {fix}")
    if step < SLOWEST_STEP_S:
        return
    raw = step / cur
    integer = bool(np.all(t_s[np.isfinite(t_s)] == np.round(t_s[np.isfinite(t_s)])))
    likely = next((u for u, f in sorted(TIME_UNITS.items(), key=lambda x: -x[1])
                   if f < cur and 1e-4 <= raw * f < SLOWEST_STEP_S), None)
    kind = "whole numbers stepping by " if integer else "a median step of "
    msg = (f"{where}: time column {column!r} read in {unit} has {kind}{raw:g} {unit}: {1 / step:.3g} Hz is "
           "too slow for a driving signal")
    if likely:
        msg += (f"; it looks like {likely} ({1 / (raw * TIME_UNITS[likely]):.4g} Hz): pass --time-unit "
                f"{likely} (time_unit = \"{likely}\" in the problem's [signal])")
    if integer and raw == 1:
        msg += "; if it counts samples, give their rate instead (--rate-hz N) and name no time column"
    raise SignalError(msg)


def prepare(t: ArrayLike, a: ArrayLike, lines, *, where: str, column: str, time_column: str, time_unit: str, unit: str,
            rate_hz: float, max_gap_s: float, ragged=(), width: int = 0) -> tuple:
    """Clean loaded samples, check the time base, resample: ``(t, a, warnings, offset)`` (SI).

    Rows with an empty / NaN cell (or a non-finite time) are skipped and bridged by
    interpolation, ragged rows were skipped by the reader: each is a warning naming the
    lines.  An infinite acceleration is an error (a sensor fault, not a missing value).
    The grid keeps the file's time: its first data row is 0 s; a column whose first cells are
    empty starts on that grid at ``offset`` [s] (re-based to its own first value, it was shifted
    against the other column and against a window).
    """
    warns: list[str] = []
    if ragged:
        warns.append(f"{where}: {len(ragged)} row(s) with a field count other than the header's {width} "
                     f"were skipped ({lines_text(ragged)})")
    if np.any(np.isinf(a)):
        k = int(np.argmax(np.isinf(a)))
        raise SignalError(f"{where}: line {lines[k]}, column {column!r} is infinite; expected a finite acceleration")
    if not np.any(np.isfinite(a)):
        raise SignalError(f"{where}: column {column!r} has no numeric values (all empty or NaN)")
    ok, timed = np.isfinite(a) & np.isfinite(t), np.isfinite(t)
    # rows on the time axis before the column's first value or after its last: not bridged (there
    # is nothing on that side), the signal starts or ends there
    lead, trail = timed & ~ok & (np.cumsum(ok) == 0), timed & ~ok & (np.cumsum(ok[::-1])[::-1] == 0)
    for what, bad in ((f"column {column!r}", ~np.isfinite(a) & timed & ~lead & ~trail),
                      (f"time column {time_column!r}", ~timed)):
        if bad.any():
            warns.append(f"{where}: {what} is empty, NaN or infinite in {bad.sum()} row(s) ({lines_text(lines[bad])}); "
                         "they were skipped and bridged by linear interpolation")
    check_time_base(t, time_column, time_unit, where)
    origin = float(t[timed][0]) if timed.any() else 0.0
    offset = _grid_offset(origin, t[ok], rate_hz)
    for side, rows in (("first", lead), ("last", trail)):
        if rows.any():
            warns.append(f"{where}: column {column!r} has no value in the file's {side} {rows.sum()} row(s) "
                         f"({lines_text(lines[rows])}): the signal " +
                         (f"starts at {offset:.6g} s of the file's time" if side == "first" else
                          f"ends at its last value, {float(t[ok][-1]) - origin:.6g} s of the file's time"))
    tu, au = resample(t, a, rate_hz, max_gap_s, name=where, lines=lines, warnings=warns,
                      t_start=origin + offset if ok.any() else None)
    w = unit_plausibility(float(np.max(np.abs(au))), unit, column)
    if w:
        warns.append(f"{where}: {w}")
    return tu, au, tuple(warns), offset


def _grid_offset(origin: float, t_valid, rate_hz: float) -> float:
    """[s] the first point of the grid from ``origin`` at ``rate_hz`` at or after the first valid
    sample (0 where the first row holds a value)."""
    if t_valid.size == 0:
        return 0.0
    return math.ceil((float(t_valid[0]) - origin) * rate_hz - 1e-6) / rate_hz


def _missing_column(path: str | Path, column: str, header, first, line: int) -> SignalError:
    if sniff_racechrono(first):
        return SignalError(f"{path}: looks like a RaceChrono export: use --format racechrono "
                           "(format = \"racechrono\" in the problem's [signal])")
    hint = ""
    if recognisable_header(header):
        close = difflib.get_close_matches(column, [h.strip() for h in header], 1, 0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
    return SignalError(f"{path}: no column {column!r}{hint}; {describe_header(header, line)}")


def _check_no_units_row(path, body, skipped: int, picks: list[int]) -> None:
    """Text in the columns read (``picks``: their indices) on the row under the header, above a row
    with numbers there (a logger's units or sources row, as ``s,g,g``), is named with how to skip it:
    it is not data, and not silently dropped either (a marker row with those cells empty is a
    damaged row as before).  ``skipped``: the rows under the header already skipped."""
    def cells(r):
        return [r[i].strip() for i in picks if i < len(r)]
    text = lambda r: any(c and number(c) is None for c in cells(r))
    numeric = lambda r: any(c and number(c) is not None for c in cells(r))
    if len(body) >= 2 and text(body[0][1]) and not numeric(body[0][1]) and numeric(body[1][1]):
        n = skipped + 1
        raise SignalError(f"{path}: line {body[0][0]} under the header holds no numbers "
                          f"({', '.join(c for c in cells(body[0][1]) if c)}): a units row? skip it with "
                          f"--rows-after-header {n} (rows_after_header = {n} in the [signal] table)")


def _generic_layout(path: str | Path, column: str, time_column: str | None, rate_hz: float, skip_rows: int,
                    rows_after_header: int) -> tuple:
    """Header line and names, first data line, and the time column (given, detected or None)."""
    first = head(path, skip_rows + rows_after_header + 201)
    if len(first) <= skip_rows:
        raise SignalError(f"{path}: empty CSV (no header row)")
    header_line, header = first[skip_rows]
    header = [h.strip() for h in header]
    body = first[skip_rows + 1 + rows_after_header:]
    if column not in header:
        raise _missing_column(path, column, header, first, header_line)
    if not any(any(c.strip() for c in r) for _, r in body):
        raise SignalError(f"{path}: CSV has a header but no data rows")
    _check_no_units_row(path, body, rows_after_header,
                        [header.index(c) for c in (column, time_column) if c is not None and c in header])
    how, passed = "given", []
    if time_column is None:
        time_column, how, passed = detect_time_column(header, [r for _, r in body], column)
    elif time_column not in header:
        raise SignalError(f"{path}: no time column {time_column!r}; {describe_header(header, header_line)}")
    if time_column is None and rate_hz is None:
        named = [h for h in header if h and h.lower() in TIME_NAMES]
        hint = (f"; {named[0]!r} holds no plain numbers: for date-times use --format can --time-column "
                f"{named[0]!r} (format = \"can\")" if named else "")
        if passed:                       # an increasing column passed over for its name
            hint += f"; {', '.join(repr(h) for h in passed)} increase(s) but the name says distance, speed or a count"
        raise SignalError(f"{path}: no time column found (looked for {', '.join(TIME_NAMES)}, case-insensitive, "
                          "and for a column of increasing numbers): name it with --time-column NAME "
                          f"(time_column in TOML) or give the sample rate with --rate-hz N (rate_hz){hint}")
    return header_line, header, body[0][0], time_column, how


def load_csv(path: str | Path, column: str, unit: str | None = None, time_column: str | None = None,
             rate_hz: float | None = None, skip_rows: int = 0, rows_after_header: int = 0,
             max_gap_s: float = 1.0, time_unit: str | None = None) -> Signal:
    """Load one acceleration column of a CSV onto a uniform grid (SI).

    ``time_column`` None means: detect it (:func:`detect_time_column`); if the file has none,
    the samples are taken at ``rate_hz``, which must then be given (never assumed).  With a
    time column ``rate_hz`` is the resampling rate (default 100 Hz).  ``unit`` None is the
    unit the column's name carries (``ay [m/s2]``, ``Lateral Gs``), else g; ``time_unit`` None
    likewise (``Time (ms)``), else s.  ``rows_after_header`` skips unit/source rows under the
    header.  What loading found is in ``Signal.warnings``; which time column and units were
    used is in ``Signal.provenance``.
    """
    if rate_hz is not None:
        check_rate(rate_hz, Path(path).name)
    for key, v in (("skip_rows", skip_rows), ("rows_after_header", rows_after_header)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= 10_000:
            raise SignalError(f"{Path(path).name}: {key} = {v!r} must be a whole number of rows in [0, 10000]")
    header_line, header, first_line, time_column, how = _generic_layout(path, column, time_column, rate_hz,
                                                                        skip_rows, rows_after_header)
    unit_how = "given" if unit is not None else "from its name"
    named = unit_in_name(column, accel_unit)
    unit = accel_unit(unit) if unit is not None else named
    clash = [] if named is None or named == unit else [
        f"{Path(path).name}: column {column!r} says {named} in its name; read as {unit}, the unit given"]
    if unit is None:
        unit, unit_how = "g", "default: pass --unit m/s2 if it is not g"
    names = [column] if time_column is None else [column, time_column]
    picks = dict(zip(names, column_indices(header, names, Path(path).name)))
    if time_column is not None:
        if time_unit is None:
            time_unit = unit_in_name(time_column, _time_unit)
        time_unit = _time_unit(time_unit or "s")
    cols = read_columns(path, header_line, len(header), picks, max_samples(), first_line=first_line)
    if cols.lines.size == 0:
        raise SignalError(f"{path}: CSV has a header but no data rows")
    a = cols.values[column] * accel_factor(unit)
    if time_column is not None:
        t = cols.values[time_column] * time_factor(time_unit)
        what = f"time {time_column!r} [{time_unit}] ({'auto-detected' if how != 'given' else 'given'})"
        rate = DEFAULT_RATE_HZ if rate_hz is None else rate_hz
    else:
        # rows at the given rate, counted by row: a skipped (ragged) row and a blank line inside the
        # data keep their time slot (pandas writes a one-column NaN as a blank line), said below
        t = (cols.rows - cols.rows[0]) / rate_hz
        time_column, time_unit, what, rate = "(row index)", "s", f"no time column: rows at the given {rate_hz:g} Hz", rate_hz
    tu, au, warns, offset = prepare(t, a, cols.lines, where=f"{Path(path).name}", column=column,
                                    time_column=time_column, time_unit=time_unit, unit=unit, rate_hz=rate,
                                    max_gap_s=max_gap_s, ragged=cols.ragged, width=cols.width)
    warns += tuple(clash)
    if time_column == "(row index)" and cols.blank:
        warns += (f"{Path(path).name}: {len(cols.blank)} blank line(s) inside the data ({lines_text(np.array(cols.blank))}) "
                  f"were read as missing samples at {rate_hz:g} Hz and bridged by interpolation (a file without "
                  "a time column counts its rows): delete them if they are no samples",)
    if how == "monotonic":     # a guess from the values alone: said where it is kept, not only noted
        warns += (f"{Path(path).name}: time column {time_column!r} is the only column whose values increase, "
                  f"its name no time name: confirm it with --time-column {time_column!r} (time_column in TOML)",)
    return Signal(tu, au, name=Path(path).stem, warnings=warns, offset_s=offset,
                  provenance=f"{path} column {column!r} [{unit}, {unit_how}], {what}, "
                             f"{tu[-1]:.2f} s at {rate:g} Hz")


def write_csv(path: str | Path, sig: Signal, unit: str = "m/s2") -> None:
    f = unit_factor(unit)
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "a"])
        for t, a in zip(sig.t, sig.a):
            w.writerow([f"{t:.6f}", f"{a / f:.9g}"])
