"""Reading CSV files safely: line numbers, strict numbers, bounded size, no content in errors.

Every reader of a log goes through :func:`rows` (decoding and CSV errors become a
:class:`SignalError` naming the file and the line) and :func:`read_columns` (only the
columns asked for are kept, as floats, so a large file costs two floats per row; more than
``max_rows`` data rows is an error before anything is built).  Numbers are parsed strictly
(:func:`number`): ``1_0`` or ``0x1A``, which Python's ``float``/``int`` accept, are not numbers
in a log.  Errors never quote a line of the file, except a header that looks like one
(:func:`recognisable_header`): a file that is not a CSV log (a password file, a binary)
must not have its content copied into messages, results and reports.
"""
from __future__ import annotations

import csv
import re
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from numpy.typing import ArrayLike

from tiltmpc.errors import SignalError
from tiltmpc.units import time_unit

#: time names recognised as the time column (case-insensitive, a unit in brackets allowed), in order
TIME_NAMES = ("t", "time", "time_s", "t_s", "elapsed_time", "elapsed", "seconds", "secs", "sec",
              "timestamp", "time_stamp")
_NAME = re.compile(r"[^\W\d][\w .()\[\]/%°²^*#+\-]{0,47}")


def number(text: str) -> float | None:
    """``text`` as a float (empty -> NaN), or None if it is not a plain decimal number."""
    s = text.strip()
    if not s:
        return float("nan")
    if "_" in s or not s.isascii():        # float() takes '1_0' and non-ASCII digits: a log does not
        return None
    try:
        return float(s)
    except ValueError:
        return None


def not_a_number(text: str) -> str:
    """Why ``text`` is not a number, without quoting it."""
    s = text.strip()
    if "_" in s and number(s.replace("_", "")) is not None:
        return "not a number (digit separators '_' are not accepted)"
    if s.count(",") == 1 and number(s.replace(",", ".")) is not None:
        return "not a number (a decimal comma; write a point)"
    return f"not a number ({len(s)} characters, not shown)"


def recognisable_header(fields) -> bool:
    """True when ``fields`` look like column names (so quoting them in a message is safe)."""
    names = [f.strip() for f in fields if f.strip()]
    if not names or not all(_NAME.fullmatch(n) for n in names):
        return False
    return len(names) > 1 or " " not in names[0]


def column_indices(header, names, where) -> list[int]:
    """The field index of each of ``names`` (all in ``header``); an error where the header names one
    of them more than once, or two of them are the same column (which one is meant would be a guess)."""
    if len(set(names)) < len(names):
        raise SignalError(f"{where}: the same column {names[0]!r} is asked for as two quantities "
                          f"({', '.join(repr(n) for n in names)}): name each quantity's own column")
    out = []
    for name in names:
        hits = [i for i, h in enumerate(header) if h == name]
        if len(hits) > 1:
            raise SignalError(f"{where}: the header names column {name!r} {len(hits)} times (fields "
                              f"{', '.join(str(i + 1) for i in hits)}): rename all but one")
        out.append(hits[0])
    return out


def describe_header(fields, line: int = 1) -> str:
    """``columns are [...]`` for a header, else a sentence naming the line without showing it."""
    if recognisable_header(fields):
        return f"columns are {[f.strip() for f in fields if f.strip()]}"
    sep = next((name for ch, name in ((";", "semicolons"), ("\t", "tabs")) if len(fields) == 1 and ch in fields[0]), None)
    hint = f"; it looks separated by {sep}: tiltmpc reads comma-separated files, save it as CSV with commas" if sep else ""
    return f"its header, line {line}, is not a list of column names (not shown){hint}"


def lines_text(lines, limit: int = 8) -> str:
    """``lines 5, 9-12, 40`` (ranges merged; at most ``limit`` items, then the count)."""
    lines = sorted(int(x) for x in lines)
    parts: list[str] = []
    i = 0
    while i < len(lines) and len(parts) < limit:
        j = i
        while j + 1 < len(lines) and lines[j + 1] == lines[j] + 1:
            j += 1
        parts.append(str(lines[i]) if i == j else f"{lines[i]}-{lines[j]}")
        i = j + 1
    more = " ..." if i < len(lines) else ""
    return f"line{'s' if len(lines) > 1 else ''} {', '.join(parts)}{more}"


def _bad_utf8_line(p: Path) -> int:
    with p.open("rb") as fh:
        for k, raw in enumerate(fh, 1):
            try:
                raw.decode("utf-8")
            except UnicodeDecodeError:
                return k
    return 0


def rows(path: str | Path) -> Iterator[tuple[int, list[str]]]:
    """``(line number, fields)`` of each CSV row of ``path`` (UTF-8, BOM allowed)."""
    p = Path(path)
    if not p.is_file():
        raise SignalError(f"signal file {str(p)!r} does not exist" if not p.exists()
                          else f"signal file {str(p)!r} is not a regular file")
    try:
        fh = p.open(newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise SignalError(f"{p}: cannot be read ({exc.strerror})") from None
    with fh:
        reader = csv.reader(fh)
        while True:
            try:
                row = next(reader)
            except StopIteration:
                return
            except UnicodeDecodeError:
                raise SignalError(f"{p}: line {_bad_utf8_line(p)} is not UTF-8 text; a log must be "
                                  "a UTF-8 (or ASCII) CSV") from None
            except csv.Error as exc:
                why = str(exc)
                if "field larger" in why:
                    why = f"a field longer than {csv.field_size_limit()} characters (not a CSV log)"
                raise SignalError(f"{p}: line {reader.line_num}: {why}") from None
            yield reader.line_num, row


def head(path: str | Path, n: int = 200) -> list[tuple[int, list[str]]]:
    """The first ``n`` rows of :func:`rows`."""
    out = []
    for item in rows(path):
        out.append(item)
        if len(out) >= n:
            break
    return out


@dataclass(frozen=True)
class Columns:
    """Picked columns of a CSV's data rows as floats (NaN where empty), with their line numbers."""

    values: dict[str, np.ndarray]
    lines: np.ndarray                 # file line number of each kept row
    ragged: tuple[int, ...]           # lines skipped because their field count differs from the header's
    width: int                        # the header's field count
    rows: np.ndarray | None = None    # each kept row's index among all rows, blank lines counted (a sample slot each)
    blank: tuple[int, ...] = ()       # blank lines between the first and the last data row


def count_lines(path: str | Path, chunk: int = 1 << 20) -> int:
    """Number of lines of a file, counted in binary chunks (about 0.1 s per 100 MB, no decoding)."""
    n, last = 0, b"\n"
    with Path(path).open("rb") as fh:
        while block := fh.read(chunk):
            n += block.count(b"\n")
            last = block[-1:]
    return n + (last != b"\n")


def read_columns(path: str | Path, header_line: int, width: int, picks: dict[str, int], max_rows: int,
                 first_line: int | None = None,
                 parsers: dict[str, Callable[[str], float | None]] | None = None) -> Columns:
    """Stream the rows after ``header_line`` (from ``first_line``) and keep columns ``picks``.

    ``picks`` maps a column name to its field index; ``parsers`` may replace :func:`number`
    for some names (e.g. date-times).  Blank lines are skipped (those inside the data are listed:
    in a file without time each is a sample slot); a row whose field count is not ``width``
    (trailing empty fields aside) is ragged: skipped and reported by line.
    """
    start = header_line + 1 if first_line is None else first_line
    parsers = parsers or {}
    n_lines = count_lines(path) - start + 1
    if n_lines > max_rows:
        raise SignalError(f"{path}: {n_lines} lines after the header ({Path(path).stat().st_size / 1e6:.0f} MB), "
                          f"more than the limit of {max_rows} data rows (set TILTMPC_MAX_SAMPLES to raise it, "
                          "or cut the log)")
    vals = {k: array("d") for k in picks}
    lines, index = array("l"), array("l")
    ragged = []
    k_row = -1
    blank = []
    for ln, row in rows(path):
        if ln < start:
            continue
        if not any(c.strip() for c in row):
            if len(lines) or ragged:     # inside the data: a row without values (pandas writes NaN so)
                blank.append(ln)
                k_row += 1
            continue
        k_row += 1                       # a ragged row is a sample lost too
        n = len(row)
        while n > width and not row[n - 1].strip():
            n -= 1
        if n != width:
            ragged.append(ln)
            continue
        if len(lines) >= max_rows:
            raise SignalError(f"{path}: more than {max_rows} data rows, the limit (set TILTMPC_MAX_SAMPLES "
                              "to raise it, or cut the log)")
        for k, j in picks.items():
            v = parsers.get(k, number)(row[j])
            if v is None:
                raise SignalError(f"{path}: line {ln}, column {k!r}: {not_a_number(row[j])}")
            vals[k].append(v)
        lines.append(ln)
        index.append(k_row)
    last = lines[-1] if len(lines) else 0
    return Columns({k: np.frombuffer(v, float).copy() if len(v) else np.empty(0) for k, v in vals.items()},
                   np.array(lines, int), tuple(ragged), width, np.array(index, int), tuple(b for b in blank if b < last))


def sniff_racechrono(first_rows) -> bool:
    """Whether the first rows are a RaceChrono export (its title line, or its header)."""
    for k, (_, r) in enumerate(first_rows):
        if k == 0 and r and "racechrono" in r[0].lower():
            return True
        if r and r[0].strip() == "timestamp" and "elapsed_time" in [c.strip() for c in r]:
            return True
    return False


def _base_name(name: str) -> tuple[str, str | None]:
    """``'Time (ms)'`` -> (``'time'``, ``'ms'``): a column name and the unit it carries, if any."""
    s = name.strip()
    unit = None
    for o, c in (("(", ")"), ("[", "]")):
        if s.endswith(c) and o in s:
            unit = s[s.rindex(o) + 1:-1].strip()
            s = s[:s.rindex(o)].strip()
    return s.lower(), unit


def unit_in_name(name: str, convert) -> str | None:
    """The unit a column name carries (``ay [m/s2]``, ``Lateral Gs``) as ``convert`` spells it, or None."""
    base, unit = _base_name(name)
    for cand in ([unit] if unit else []) + [base.replace("_", " ").split()[-1] if base.split() else ""]:
        try:
            return convert(cand)
        except SignalError:
            continue
    return None


def _numeric(values: ArrayLike) -> bool:
    return any(v.strip() for v in values) and all(number(v) is not None for v in values)


def _numeric_increasing(values: ArrayLike) -> bool:
    x = [number(v) for v in values]
    if len(x) < 3 or any(v is None for v in x):
        return False
    x = np.array(x, float)
    x = x[np.isfinite(x)]
    return x.size >= 3 and bool(np.all(np.diff(x) >= 0)) and x[-1] > x[0]


#: units a column name may carry that say it is no time (a distance, a speed, an angle, a count)
_NON_TIME_UNITS = {"m", "km", "mm", "cm", "ft", "mi", "m/s", "km/h", "kmh", "kph", "mph", "deg", "rad", "g",
                   "mg", "m/s2", "m/s^2", "%", "n", "hz", "rpm"}
#: words of a column name that say it is time, whatever else it says (``sample_time``, ``t_frame``)
_TIME_WORDS = {"t", "ts", "time", "times", "timestamp", "elapsed", "sec", "secs", "seconds", "clock"}
#: words of a column name that say it is no time: an increasing distance or counter is no time base
_NON_TIME_WORDS = ("dist", "odo", "pos", "speed", "vel", "lap", "index", "idx", "count", "frame", "sample",
                   "seq", "id")


def not_time(name: str) -> bool:
    """A column name that says it holds no time (``dist_m``, ``Distance (km)``, ``frame``): such a
    column is never taken for the time base because its values increase (``dist_m`` at 25 m/s made
    a 10 s log 250 s long)."""
    base, unit = _base_name(name)
    words = re.split(r"[\s_\-.]+", base)
    if any(w in _TIME_WORDS for w in words):      # sample_time, frame_time, t_sample: time after all
        return False
    cand = unit if unit else (words[-1] if len(words) > 1 else None)
    if cand is not None:
        if cand.lower() in _NON_TIME_UNITS:
            return True
        if _is_time_unit(cand):
            return False
    return any(w.startswith(p) for w in words for p in _NON_TIME_WORDS)


def _is_time_unit(word: str) -> bool:
    try:
        time_unit(word)
    except SignalError:
        return False
    return True


def detect_time_column(header, data_rows, exclude: str) -> tuple[str | None, str, list[str]]:
    """The time column of a generic CSV, how it was found (``'named'``/``'monotonic'``) and the
    increasing columns passed over for their names.

    A column named like time (:data:`TIME_NAMES`, case-insensitive) holding increasing numbers
    in the first rows, else the only other column whose values increase and whose name does not
    say it holds something else (:func:`not_time`).  None if neither.
    """
    cols = {h: [r[j] if j < len(r) else "" for r in data_rows] for j, h in enumerate(header) if h}
    by_base = {}
    for h in cols:
        by_base.setdefault(_base_name(h)[0], h)
    for n in TIME_NAMES:
        h = by_base.get(n)
        if h is not None and h != exclude and _numeric(cols[h]):
            return h, "named", []
    rising = [h for h in cols if h != exclude and _numeric_increasing(cols[h])]
    mono = [h for h in rising if not not_time(h)]
    if len(mono) > 1:
        raise SignalError(f"several columns increase monotonically ({mono}); say which one is time "
                          "with --time-column NAME (time_column in TOML)")
    passed = [h for h in rising if h not in mono]
    return (mono[0], "monotonic", passed) if mono else (None, "", passed)
