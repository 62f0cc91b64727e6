"""Importers of real driving logs: RaceChrono CSV exports and CAN-log style CSVs.

Each importer returns a :class:`tiltmpc.signals.Signal` (SI, uniform grid from 0 s) and is
registered in ``problem.CSV_FORMATS`` under the ``[signal] format`` name of ``IMPORTERS``
(the plain ``generic`` format is :func:`tiltmpc.signals.load_csv`: a time column, an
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

import csv
import math
import os
from datetime import datetime
from pathlib import Path

import numpy as np

from .errors import DataMissingError, SignalError
from .signals import DEFAULT_RATE_HZ, Signal, resample, unit_factor

DATA_ENV = "TILTMPC_DATA"

#: unit spellings of log exports -> keys of ``signals.UNITS``
_UNIT_ALIASES = {"g": "g", "G": "g", "gs": "g", "Gs": "g", "m/s2": "m/s2", "m/s^2": "m/s2",
                 "m/s²": "m/s2", "ms-2": "m/s2"}


def resolve_data_path(path) -> Path:
    """The log file a problem names: ``$TILTMPC_DATA/<name>`` if that exists, else ``path``."""
    p = Path(path)
    env = os.environ.get(DATA_ENV)
    if env:
        cand = Path(env) / p.name
        if cand.is_file():
            return cand
    if p.is_file():
        return p
    where = f" or {Path(env) / p.name}" if env else f" (set {DATA_ENV} to the folder holding the logs)"
    raise DataMissingError(f"log file {p.name!r} not found at {p}{where}")


def _rows(path: Path) -> list[list[str]]:
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            return list(csv.reader(fh))
    except UnicodeDecodeError as exc:
        raise SignalError(f"{path}: not a UTF-8 text CSV ({exc.reason} at byte {exc.start})") from None


def _number(v: str) -> float:
    v = v.strip()
    return float(v) if v else math.nan


def _column(rows, j: int, name: str, path) -> np.ndarray:
    out = np.empty(len(rows))
    for i, r in enumerate(rows):
        try:
            out[i] = _number(r[j]) if j < len(r) else math.nan
        except ValueError:
            raise SignalError(f"{path}: column {name!r} data row {i + 1} value {r[j]!r} is not a number") from None
    return out


def _unit_key(unit: str, column: str, path) -> str:
    key = _UNIT_ALIASES.get(unit.strip())
    if key is None:
        raise SignalError(f"{path}: column {column!r} has unit {unit!r}, not an acceleration unit "
                          f"({sorted(set(_UNIT_ALIASES))}); pass unit = 'g' or 'm/s2' to override")
    return key


# --------------------------------------------------------------------------------------
# RaceChrono
# --------------------------------------------------------------------------------------
def racechrono_columns(path) -> list[tuple[str, str, str]]:
    """``(name, unit, source)`` of every column of a RaceChrono v9 CSV export (format 3)."""
    header, units, sources, _ = _racechrono_parts(resolve_data_path(path))
    return list(zip(header, units, sources))


def _racechrono_parts(p: Path):
    rows = _rows(p)
    h = next((i for i, r in enumerate(rows[:100]) if r and r[0].strip() == "timestamp"
              and "elapsed_time" in [c.strip() for c in r]), None)
    if h is None:
        raise SignalError(f"{p}: not a RaceChrono CSV export: no header row starting with 'timestamp' "
                          "and holding 'elapsed_time' in the first 100 lines")
    header = [c.strip() for c in rows[h]]
    k = h + 1
    meta = []
    while k < len(rows) and len(meta) < 2 and not all(_is_number(c) for c in rows[k]):
        meta.append([c.strip() for c in rows[k]] + [""] * (len(header) - len(rows[k])))
        k += 1
    units = meta[0] if meta else [""] * len(header)
    sources = meta[1] if len(meta) > 1 else [""] * len(header)
    body = [r for r in rows[k:] if any(c.strip() for c in r)]
    if not body:
        raise SignalError(f"{p}: RaceChrono export has a header but no data rows")
    return header, units, sources, body


def _is_number(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return v.strip() == ""


def load_racechrono(path, column: str = "lateral_acc", source: str | None = None,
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
    header, units, sources, body = _racechrono_parts(p)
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
                          f"{[sources[j] for j in idx]}); choose one with source = ...")
    j = idx[0]
    ukey = _unit_key(unit if unit is not None else units[j], column, p)
    if lap is not None:
        if "lap_number" not in header:
            raise SignalError(f"{p}: lap = {lap} given but the export has no 'lap_number' column")
        jl = header.index("lap_number")
        laps = _column(body, jl, "lap_number", p)
        body = [r for r, n in zip(body, laps) if n == lap]
        if len(body) < 2:
            have = sorted({int(n) for n in laps if math.isfinite(n)})
            raise SignalError(f"{p}: lap {lap} has {len(body)} rows; laps present are {have}")
    t = _column(body, header.index("elapsed_time"), "elapsed_time", p)
    a = _column(body, j, column, p) * unit_factor(ukey)
    tu, au = resample(t, a, rate_hz, max_gap_s, name=f"{p.name}:{column}")
    src = f", source {sources[j]!r}" if sources[j] else ""
    return Signal(tu, au, name=p.stem, provenance=f"RaceChrono export {p.name}, column {column!r} "
                  f"[{ukey}]{src}" + (f", lap {lap}" if lap is not None else ""))


# --------------------------------------------------------------------------------------
# CAN-log style CSV
# --------------------------------------------------------------------------------------
def _times(values, name: str, p: Path) -> np.ndarray:
    """Seconds from numbers, or from ISO date-times (``2018-04-08 10:31:37.005628``)."""
    try:
        return np.array([_number(v) for v in values])
    except ValueError:
        pass
    out = np.empty(len(values))
    for i, v in enumerate(values):
        try:
            out[i] = datetime.fromisoformat(v.strip()).timestamp() if v.strip() else math.nan
        except ValueError:
            raise SignalError(f"{p}: time column {name!r} row {i + 1} value {v!r} is neither seconds "
                              "nor an ISO date-time") from None
    return out


def load_can(path, column: str = "Lateral Gs", time_column: str = "Seconds", unit: str = "g",
             time_unit: str = "s", rate_hz: float = DEFAULT_RATE_HZ, max_gap_s: float = 1.0) -> Signal:
    """One channel of a CAN-log style CSV (one header row, irregular timestamps) on a uniform grid.

    CAN loggers stamp each frame when it arrives, so samples come at irregular, sometimes
    repeated times (repeats are averaged) and values are quantized (0.01 g on the BMW log);
    the signal is linearly interpolated to ``rate_hz``.  ``time_column`` holds seconds
    (``time_unit`` ``s``/``ms``/``us``) or ISO date-times.  Gaps over ``max_gap_s`` are errors.
    """
    p = resolve_data_path(path)
    rows = _rows(p)
    if not rows:
        raise SignalError(f"{p}: empty CSV")
    header = [c.strip() for c in rows[0]]
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    if not body:
        raise SignalError(f"{p}: CSV has a header but no data rows")
    for name in (column, time_column):
        if name not in header:
            raise SignalError(f"{p}: no column {name!r}; columns are {header}")
    if time_unit not in ("s", "ms", "us"):
        raise SignalError(f"time_unit {time_unit!r} is not one of ['ms', 's', 'us']")
    jt = header.index(time_column)
    t = _times([r[jt] if jt < len(r) else "" for r in body], time_column, p)
    t = t * {"s": 1.0, "ms": 1e-3, "us": 1e-6}[time_unit]
    a = _column(body, header.index(column), column, p) * unit_factor(_unit_key(unit, column, p))
    tu, au = resample(t, a, rate_hz, max_gap_s, name=f"{p.name}:{column}")
    return Signal(tu, au, name=p.stem, provenance=f"CAN log {p.name}, column {column!r} [{unit}], "
                  f"{len(body)} frames over {np.nanmax(t) - np.nanmin(t):.1f} s resampled to {rate_hz:g} Hz")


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


#: ``[signal] format`` names of this module, merged into ``problem.CSV_FORMATS``.
IMPORTERS = {"racechrono": load_racechrono, "can": load_can}
