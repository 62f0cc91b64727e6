"""Golden test: exp1–3 with every method give the numbers recorded in tests/golden/golden.json.

The record was made from the code before the package was restructured (behaviour unchanged is the
rule of that change); a later change that moves these numbers on purpose regenerates it with
``python tests/golden/fingerprint.py`` and says why. Tolerance 1e-9 relative (1e-15 g absolute for
values that are zero up to round-off)."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
from fingerprint import GOLDEN, METHODS, PROBLEMS, solve_and_fingerprint  # noqa: E402

REL, ABS = 1e-9, 1e-15
RECORD = json.loads(GOLDEN.read_text())


def _differences(got, want, path=""):
    if isinstance(want, dict):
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
            if not math.isclose(g, w, rel_tol=REL, abs_tol=ABS):
                yield f"{path}[{i}]: {g!r} != {w!r}"
    elif isinstance(want, float) and isinstance(got, (int, float)):
        if not math.isclose(got, want, rel_tol=REL, abs_tol=ABS):
            yield f"{path}: {got!r} != {want!r}"
    elif got != want:
        yield f"{path}: {got!r:.120} != {want!r:.120}"


@pytest.mark.parametrize("problem", PROBLEMS)
@pytest.mark.parametrize("method", METHODS)
def test_thesis_problem_matches_the_golden_record(problem, method):
    got = solve_and_fingerprint(problem, method)
    diffs = list(_differences(got, RECORD[f"{problem}/{method}"]))
    assert not diffs, "\n".join(diffs[:20])
