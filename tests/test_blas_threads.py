"""Importing tiltmpc limits BLAS to one thread, unless the user chose a count (tiltmpc.blas_threads).

Checked in fresh interpreters (a thread count is per process): threadpoolctl's own report of the
loaded BLAS libraries is the reference.
"""
import json
import os
import subprocess
import sys

REPORT = ("import numpy, tiltmpc, threadpoolctl, json; "
          "print(json.dumps([i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas']))")


def _threads(**env) -> list[int]:
    clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", REPORT], env={**clean, **env}, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_limits_blas_to_one_thread_even_after_numpy():
    counts = _threads()
    assert counts and all(n == 1 for n in counts)


def test_a_thread_count_the_user_chose_is_kept():
    assert all(n == 2 for n in _threads(OPENBLAS_NUM_THREADS="2"))
