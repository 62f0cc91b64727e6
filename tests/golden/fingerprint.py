"""Fingerprints of a solution folder, for the golden test (tests/test_golden.py).

A fingerprint keeps what the CLI contract promises: every file's name, every CSV's header, and
for every column its length, sum, sum of squares, extremes and 25 evenly spaced values; every
numeric or text leaf of summary.json except wall-clock times (they differ between runs).
``python tests/golden/fingerprint.py`` rewrites ``golden.json`` from the current code: run it only
when a change of the numbers is intended, and say why in the commit.
"""
from __future__ import annotations

import csv
import json
import math
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
GOLDEN = HERE / "golden.json"
PROBLEMS = ("exp1_benchmark", "exp2_roundabout", "exp3_drift")
METHODS = ("baseline", "nlp", "freeform", "mpc", "classic")
CSVS = ("trajectory.csv", "setpoints.csv", "executed.csv")
SAMPLES = 25


def _is_time(key: str) -> bool:
    return key.endswith(("time_s", "elapsed_s")) or "_ms_" in key or key.endswith("_ms")


def _leaves(x, prefix=""):
    if isinstance(x, dict):
        for k in sorted(x):
            if not _is_time(k):
                yield from _leaves(x[k], f"{prefix}/{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _leaves(v, f"{prefix}[{i}]")
    else:
        yield prefix, x


def _column(values: list[float]) -> dict:
    n = len(values)
    idx = sorted({round(i * (n - 1) / (SAMPLES - 1)) for i in range(SAMPLES)}) if n else []
    return {"n": n, "sum": math.fsum(values), "sumsq": math.fsum(v * v for v in values),
            "min": min(values, default=0.0), "max": max(values, default=0.0),
            "samples": [values[i] for i in idx]}


def _csv(path: Path) -> dict:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    cols = {}
    for j, name in enumerate(header):
        try:
            cols[name] = _column([float(r[j]) for r in body])
        except ValueError:
            cols[name] = {"text": [r[j] for r in body]}
    return {"header": header, "columns": cols}


def fingerprint(out: Path) -> dict:
    """The fingerprint of one solution folder written by ``write_solution``."""
    summary = json.loads((out / "summary.json").read_text())
    return {"files": sorted(p.name for p in out.iterdir()),
            "summary": {k: v for k, v in _leaves(summary)},
            "csv": {name: _csv(out / name) for name in CSVS if (out / name).is_file()}}


def solve_and_fingerprint(problem_name: str, method: str) -> dict:
    from tiltmpc.cli import main
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        rc = main(["solve", str(ROOT / "problems" / "thesis" / f"{problem_name}.toml"), "--method", method,
                   "--out", str(out), "--no-plot", "--quiet"])
        assert rc == 0, (problem_name, method, rc)
        return fingerprint(out)


SIMD = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512vl", "avx512bw", "avx_vnni")


def _cpuinfo() -> dict:
    """The first processor's /proc/cpuinfo fields (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
    except OSError:
        return {}
    return {k.strip(): v.strip() for k, _, v in (ln.partition(":") for ln in text.splitlines())}


def environment() -> dict:
    """What the numbers depend on below the code: the CPU (its model, family and the vector
    instructions it has, which choose the BLAS and libm kernels: one "AMD EPYC" model name covers
    processors whose round-off differs), the BLAS kernels in use and the numerical libraries'
    versions.  A record made in another environment is compared portably (tests/test_golden.py)."""
    import platform
    from importlib.metadata import version

    from tiltmpc.blas_threads import blas_kernels

    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    return {"cpu": info.get("model name") or platform.processor() or platform.machine(),
            "cpu_family_model": f"{info.get('cpu family', '?')}/{info.get('model', '?')}",
            "simd": [f for f in SIMD if f in flags], "blas": blas_kernels(), "python": platform.python_version(),
            **{d: version(d) for d in ("numpy", "scipy", "casadi", "osqp", "pin", "ruckig")}}


def all_fingerprints() -> dict:
    return {"environment": environment(),
            **{f"{p}/{m}": solve_and_fingerprint(p, m) for p in PROBLEMS for m in METHODS}}


if __name__ == "__main__":
    GOLDEN.write_text(json.dumps(all_fingerprints(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}", file=sys.stderr)
