"""Importers of real driving logs: RaceChrono CSV exports and CAN-log style CSVs.

Each importer returns a :class:`tiltmpc.signals.signal.Signal` (SI, uniform grid from 0 s) and is
registered in ``problem_file.CSV_FORMATS`` under the ``[signal] format`` name of ``IMPORTERS``
(the plain ``generic`` format is :func:`tiltmpc.signals.csv_signal.load_csv`: a time column, an
acceleration column and its unit).

Where the logs live
-------------------
Problem files name a log by a path relative to the problem file (``problems/logs/*.toml``
use ``../../../shared/data/<file>``, i.e. ``shared/data`` beside the repository).  When the
environment variable ``TILTMPC_DATA`` is set, ``$TILTMPC_DATA/<file name>`` is tried first,
so a log folder elsewhere needs no edit of the problems.  A log that is in neither place is
a :class:`SignalError` naming both (a batch records it in that problem's row).
"""
from __future__ import annotations

import math
import os
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from tiltmpc.errors import DataMissingError, SignalError
from tiltmpc.signals.csv_signal import prepare
from tiltmpc.signals.signal import DEFAULT_RATE_HZ, Signal, max_samples
from tiltmpc.signals.tables import TIME_NAMES, column_indices, describe_header, head, number, read_columns, sniff_racechrono
from tiltmpc.units import accel_factor, accel_unit, time_factor, time_unit as _time_unit

DATA_ENV = "TILTMPC_DATA"
#: ``[signal] format`` / ``--format`` names; ``auto`` reads the file's first lines to choose
FORMATS = ("auto", "generic", "racechrono", "can")


def resolve_data_path(path: str | Path) -> Path:
    """The log file a problem names: ``$TILTMPC_DATA/<name>`` if that exists, else ``path``."""
    p = Path(path)
    env = os.environ.get(DATA_ENV)
    if env:
        cand = Path(env) / p.name
        if cand.is_file():
            return cand
    if p.is_file():
        return p
    if p.exists():
        raise SignalError(f"log file {str(p)!r} is not a regular file")
    where = f" or {Path(env) / p.name}" if env else f" (set {DATA_ENV} to the folder holding the logs)"
    raise DataMissingError(f"log file {p.name!r} not found at {p}{where}")


def detect_format(path: str | Path) -> str:
    """``racechrono`` when the file says it is a RaceChrono export (first line or header), else
    ``generic`` (a CAN-log style CSV with a numeric time column is read fine as generic)."""
    try:
        p = resolve_data_path(path)
    except DataMissingError:
        return "generic"          # its loader says the file does not exist
    return "racechrono" if sniff_racechrono(head(p, 100)) else "generic"


def _unit_key(unit: str, column: str, path: str | Path) -> str:
    try:
        return accel_unit(unit)
    except SignalError:
        raise SignalError(f"{path}: column {column!r} has unit {unit[:20]!r}, not an acceleration unit "
                          "(g, mg, m/s2); pass unit = 'g' or 'm/s2' to override") from None


# --------------------------------------------------------------------------------------
# RaceChrono
# --------------------------------------------------------------------------------------
def racechrono_columns(path: str | Path) -> list[tuple[str, str, str]]:
    """``(name, unit, source)`` of every column of a RaceChrono v9 CSV export (format 3)."""
    header, units, sources, _ = _racechrono_parts(resolve_data_path(path))
    return list(zip(header, units, sources))


def _racechrono_parts(p: Path):
    """Header, units row, sources row and the line of the first data row."""
    rows = head(p, 110)
    h = next((i for i, (_, r) in enumerate(rows[:100]) if r and r[0].strip() == "timestamp"
              and "elapsed_time" in [c.strip() for c in r]), None)
    if h is None:
        raise SignalError(f"{p}: not a RaceChrono CSV export: no header row starting with 'timestamp' "
                          "and holding 'elapsed_time' in the first 100 lines")
    header = [c.strip() for c in rows[h][1]]
    k = h + 1
    meta = []
    while k < len(rows) and len(meta) < 2 and not all(number(c) is not None for c in rows[k][1]):
        meta.append([c.strip() for c in rows[k][1]] + [""] * (len(header) - len(rows[k][1])))
        k += 1
    units = meta[0] if meta else [""] * len(header)
    sources = meta[1] if len(meta) > 1 else [""] * len(header)
    first = rows[k][0] if k < len(rows) else rows[-1][0] + 1
    return header, units, sources, (rows[h][0], first)


def _pick_racechrono(p, header, sources, column, source: str) -> int:
    idx = [j for j, h in enumerate(header) if h == column]
    if not idx:
        raise SignalError(f"{p}: no column {column!r}; columns are {sorted(set(header) - {''})}")
    if source is not None:
        idx = [j for j in idx if sources[j] == source]
        if not idx:
            have = [sources[j] for j, h in enumerate(header) if h == column]
            raise SignalError(f"{p}: column {column!r} has no source {source!r}; sources are {have}")
    if len(idx) > 1:
        raise SignalError(f"{p}: column {column!r} appears {len(idx)} times (sources "
                          f"{[sources[j] for j in idx]}); choose one with source = ... (--source)")
    return idx[0]


def load_racechrono(path: str | Path, column: str = "lateral_acc", source: str | None = None,
                    unit: str | None = None, lap: int | None = None, rate_hz: float = DEFAULT_RATE_HZ,
                    max_gap_s: float = 1.0) -> Signal:
    """One acceleration channel of a RaceChrono CSV export on a uniform grid (SI).

    The export has a preamble (title, format, session ...), a header row, a units row and a
    source row (``100: gps``, ``calc``, ``200: obd`` ...).  Column names repeat across
    sources (``speed`` three times): ``source`` picks one; a repeated name without it is an
    error listing the sources.  ``unit`` overrides the units row; ``lap`` keeps only the
    rows of that ``lap_number``.  Time is ``elapsed_time`` [s]; duplicate timestamps are
    averaged, irregular ones interpolated.
    """
    p = resolve_data_path(path)
    header, units, sources, (header_line, first) = _racechrono_parts(p)
    j = _pick_racechrono(p, header, sources, column, source)
    ukey = _unit_key(unit if unit is not None else units[j], column, p)
    picks = {"elapsed_time": header.index("elapsed_time"), column: j}
    if lap is not None:
        if "lap_number" not in header:
            raise SignalError(f"{p}: lap = {lap} given but the export has no 'lap_number' column")
        picks["lap_number"] = header.index("lap_number")
    cols = read_columns(p, header_line, len(header), picks, max_samples(), first_line=first)
    if cols.lines.size == 0:
        raise SignalError(f"{p}: RaceChrono export has a header but no data rows")
    keep = np.ones(cols.lines.size, bool)
    if lap is not None:
        laps = cols.values["lap_number"]
        keep = laps == lap
        if keep.sum() < 2:
            have = sorted({int(n) for n in laps if math.isfinite(n)})
            raise SignalError(f"{p}: lap {lap} has {int(keep.sum())} rows; laps present are {have}")
    t = cols.values["elapsed_time"][keep]
    a = cols.values[column][keep] * accel_factor(ukey)
    tu, au, warns, offset = prepare(t, a, cols.lines[keep], where=p.name, column=column, time_column="elapsed_time",
                                    time_unit="s", unit=ukey, rate_hz=rate_hz, max_gap_s=max_gap_s,
                                    ragged=cols.ragged, width=cols.width)
    src = f", source {sources[j]!r}" if sources[j] else ""
    return Signal(tu, au, name=p.stem, warnings=warns, offset_s=offset,
                  provenance=f"RaceChrono export {p.name}, column {column!r} [{ukey}]{src}"
                             + (f", lap {lap}" if lap is not None else "")
                             + f", time 'elapsed_time' [s], {tu[-1]:.2f} s at {rate_hz:g} Hz")


# --------------------------------------------------------------------------------------
# CAN-log style CSV
# --------------------------------------------------------------------------------------
def _seconds_or_iso(text: str) -> float | None:
    """Seconds from a number, or from an ISO date-time (``2018-04-08 10:31:37.005628``)."""
    v = number(text)
    if v is not None:
        return v
    try:
        d = datetime.fromisoformat(text.strip())
    except ValueError:
        return None
    # a stamp without a zone is read as UTC: in the machine's zone the same log gave other times
    # on another machine, and one spanning a daylight-saving change a 1 h gap (an error)
    return (d if d.tzinfo is not None else d.replace(tzinfo=timezone.utc)).timestamp()


def load_can(path: str | Path, column: str = "Lateral Gs", time_column: str | None = None, unit: str = "g",
             time_unit: str = "s", rate_hz: float = DEFAULT_RATE_HZ, max_gap_s: float = 1.0) -> Signal:
    """One channel of a CAN-log style CSV (one header row, irregular timestamps) on a uniform grid.

    CAN loggers stamp each frame when it arrives, so samples come at irregular, sometimes
    repeated times (repeats are averaged) and values are quantized (0.01 g on the BMW log);
    the signal is linearly interpolated to ``rate_hz``.  ``time_column`` holds seconds
    (``time_unit`` ``s``/``ms``/``us``) or ISO date-times (without a zone: UTC); None is the column
    named like time (``Seconds``, ``Time``, ``t`` ... any case).  Gaps over ``max_gap_s`` are errors.
    """
    p = resolve_data_path(path)
    first = head(p, 2)
    if not first:
        raise SignalError(f"{p}: empty CSV")
    header_line, header = first[0][0], [c.strip() for c in first[0][1]]
    if sniff_racechrono(head(p, 100)):
        raise SignalError(f"{p}: looks like a RaceChrono export: use --format racechrono "
                          "(format = \"racechrono\" in the problem's [signal])")
    if time_column is None:
        # the CAN logs' own "Seconds" first (they also carry a date-time "Time"), then any time name
        named = sorted((h for h in header if h.lower() in TIME_NAMES), key=lambda h: h != "Seconds")
        if not named:
            raise SignalError(f"{p}: no time column found (looked for {', '.join(TIME_NAMES)}, any case): name it "
                              f"with --time-column NAME (time_column in TOML); {describe_header(header, header_line)}")
        time_column = named[0]
    for name in (column, time_column):
        if name not in header:
            raise SignalError(f"{p}: no column {name!r}; {describe_header(header, header_line)}")
    tu_key = _time_unit(time_unit)
    ukey = _unit_key(unit, column, p)
    picks = dict(zip((time_column, column), column_indices(header, [time_column, column], p)))
    cols = read_columns(p, header_line, len(header), picks, max_samples(),
                        parsers={time_column: _seconds_or_iso})
    if cols.lines.size == 0:
        raise SignalError(f"{p}: CSV has a header but no data rows")
    t = cols.values[time_column] * time_factor(tu_key)
    a = cols.values[column] * accel_factor(ukey)
    tu, au, warns, offset = prepare(t, a, cols.lines, where=p.name, column=column, time_column=time_column,
                                    time_unit=tu_key, unit=ukey, rate_hz=rate_hz, max_gap_s=max_gap_s,
                                    ragged=cols.ragged, width=cols.width)
    span = float(np.nanmax(t) - np.nanmin(t))
    return Signal(tu, au, name=p.stem, warnings=warns, offset_s=offset,
                  provenance=f"CAN log {p.name}, column {column!r} [{ukey}], time {time_column!r} [{tu_key}], "
                             f"{cols.lines.size} frames over {span:.1f} s resampled to {rate_hz:g} Hz")


def data_file(signal_table: dict, base_dir) -> Path | None:
    """The data file a ``[signal]`` table reads (resolved like the importers do), or None."""
    if "path" not in signal_table:
        return None
    p = Path(str(signal_table["path"]))
    if not p.is_absolute():
        p = Path(base_dir) / p
    try:
        return resolve_data_path(p)
    except SignalError:
        return p


#: ``[signal] format`` names of this module, merged into ``problem_file.CSV_FORMATS``.
IMPORTERS = {"racechrono": load_racechrono, "can": load_can}
