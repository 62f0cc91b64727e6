"""Golden test: exp1–3 with every method give the numbers recorded in tests/golden/golden.json.

The record was made from the code before the package was restructured (behaviour unchanged is the
rule of that change); a later change that moves these numbers on purpose regenerates it with
``python tests/golden/fingerprint.py`` and says why.

**Strict** where the record's environment (CPU model, family and vector instructions, BLAS kernels,
numerical libraries' versions; :func:`fingerprint.environment`) is this one:
1e-9 relative, 1e-15 absolute for values that are zero up to round-off; CSV columns are also
allowed their written resolution, ``CSV_ABS`` = 1e-9 SI per value (the setpoint file has 9
decimals), n of it in a column's sum and 2 sqrt(n sumsq) of it in its sum of squares.

**Portable** elsewhere: files, headers, keys, lengths, texts and integers exactly; numbers to
``PORTABLE_REL`` = 1e-3 relative with ``PORTABLE_ABS`` = 1e-6 absolute (SI, or g for errors), ratios
to 1e-3 and not at all where both are over ``NOISE_RATIO`` (two round-off-level errors), and a
solver's iteration count to 20 %.  Measured between two
machines (another CPU, newer numpy/scipy): the iterative fits land elsewhere within their
tolerances (exp1's exact NLP fit: segment times 9e-5 relative apart, RMS 8e-10 against 6e-11 g),
and the executed cue, second differences of iterated forward kinematics, moves 1e-6 relative
(3.5e-6 m/s^2 on 2.6); the MPC agrees to 1e-10.  A strict comparison there is of round-off.  The
model name alone does not tell machines apart: on an "AMD EPYC" of family 26 with AVX-512 a record
made on another "AMD EPYC" differed by 1e-8 relative in the executed cue and exp1's flat NLP valley.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
from fingerprint import GOLDEN, METHODS, PROBLEMS, environment, solve_and_fingerprint  # noqa: E402

REL, ABS = 1e-9, 1e-15
CSV_ABS = 1e-9
PORTABLE_REL, PORTABLE_ABS, NOISE_RATIO = 1e-3, 1e-6, 1e3
PORTABLE_ITERATIONS = 0.2          # a solver's iteration count, relative
COLUMN = {"n", "sum", "sumsq", "min", "max", "samples"}
RECORD = json.loads(GOLDEN.read_text())
STRICT = RECORD.get("environment") == environment()


def _close(g, w, abs_tol, path):
    if STRICT:
        return math.isclose(g, w, rel_tol=REL, abs_tol=abs_tol)
    if "ratio" in path.rsplit("/", 1)[-1]:       # of two errors: meaningless where either is round-off
        return min(abs(g), abs(w)) > NOISE_RATIO or math.isclose(g, w, rel_tol=PORTABLE_REL, abs_tol=PORTABLE_REL)
    return math.isclose(g, w, rel_tol=PORTABLE_REL, abs_tol=PORTABLE_ABS)


def _column_differences(got, want, path):
    """A CSV column's fingerprint (fingerprint._column), each statistic within its resolution bound."""
    n = want["n"]
    bound = {"sum": n * CSV_ABS, "sumsq": 2.0 * math.sqrt(n * want["sumsq"]) * CSV_ABS}
    if got.keys() != want.keys() or got["n"] != n or len(got["samples"]) != len(want["samples"]):
        yield f"{path}: {got!r:.80} != {want!r:.80}"
        return
    pairs = [(k, got[k], want[k]) for k in ("sum", "sumsq", "min", "max")]
    pairs += [(f"samples[{i}]", g, w) for i, (g, w) in enumerate(zip(got["samples"], want["samples"]))]
    for k, g, w in pairs:
        if not _close(g, w, bound.get(k, CSV_ABS), path):
            yield f"{path}/{k}: {g!r} != {w!r}"


def _differences(got, want, path=""):
    if isinstance(want, dict) and set(want) == COLUMN and isinstance(got, dict):
        yield from _column_differences(got, want, path)
    elif isinstance(want, dict):
        if set(got) != set(want):
            yield f"{path}: keys {sorted(set(got) ^ set(want))} differ"
        for k in set(got) & set(want):
            yield from _differences(got[k], want[k], f"{path}/{k}")
    elif isinstance(want, list) and not (want and isinstance(want[0], (int, float)) and not isinstance(want[0], bool)):
        if len(got) != len(want) or any(g != w for g, w in zip(got, want)):
            yield f"{path}: {got!r:.80} != {want!r:.80}"
    elif isinstance(want, list):
        if len(got) != len(want):
            yield f"{path}: length {len(got)} != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want)):
            if not _close(g, w, ABS, path):
                yield f"{path}[{i}]: {g!r} != {w!r}"
    elif isinstance(want, float) and isinstance(got, (int, float)):
        if not _close(got, want, ABS, path):
            yield f"{path}: {got!r} != {want!r}"
    elif path.endswith("/iterations") and not STRICT and isinstance(got, int):
        if abs(got - want) > PORTABLE_ITERATIONS * want:
            yield f"{path}: {got} != {want}"
    elif got != want:
        yield f"{path}: {got!r:.120} != {want!r:.120}"


@pytest.mark.parametrize("problem", PROBLEMS)
@pytest.mark.parametrize("method", METHODS)
def test_thesis_problem_matches_the_golden_record(problem, method):
    got = solve_and_fingerprint(problem, method)
    diffs = list(_differences(got, RECORD[f"{problem}/{method}"]))
    assert not diffs, "\n".join(diffs[:20])


def test_both_comparisons_catch_a_changed_result(monkeypatch):
    # the tolerances above must not hide a real change: 1 % on an RMS error is caught portably,
    # 1e-8 relative strictly; a CSV value one written digit off passes only by the resolution bound
    want = RECORD["exp1_benchmark/baseline"]
    got = json.loads(json.dumps(want))
    got["summary"]["/rms_error_g"] *= 1.01
    for strict in (True, False):
        monkeypatch.setattr(sys.modules[__name__], "STRICT", strict)
        assert any("/rms_error_g" in d for d in _differences(got, want))
    monkeypatch.setattr(sys.modules[__name__], "STRICT", True)
    got = json.loads(json.dumps(want))
    got["summary"]["/rms_error_g"] *= 1 + 1e-8
    assert any("/rms_error_g" in d for d in _differences(got, want))
    got = json.loads(json.dumps(want))
    col = got["csv"]["setpoints.csv"]["columns"]["L1"]
    col["samples"][3] += 1e-9
    assert not list(_differences(got, want))
    col["samples"][3] += 1e-8
    assert any("L1/samples[3]" in d for d in _differences(got, want))
