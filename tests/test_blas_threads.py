"""tiltmpc's work runs with one BLAS thread; the caller's own linear algebra keeps its threads
(tiltmpc.blas_threads).

Checked in fresh interpreters (a thread count is per process, and the default count depends on
the machine, so a count of 2 is set first where the test needs more than one): threadpoolctl's
own report of the loaded BLAS libraries is the reference.
"""
import json
import os
import subprocess
import sys

_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "GOTO_NUM_THREADS", "BLIS_NUM_THREADS")
REPORT = """
import json, numpy, threadpoolctl
threadpoolctl.threadpool_limits(2, user_api="blas")       # the caller's own choice of two threads
import tiltmpc
from tiltmpc.blas_threads import one_blas_thread, limit_blas_threads
blas = lambda: [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
out = {"after_import": blas()}
with one_blas_thread():
    out["inside"] = blas()
out["after_block"] = blas()
out["process_limited"] = limit_blas_threads()
out["after_limit"] = blas()
print(json.dumps(out))
"""


def _report(**env) -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in _VARS}
    out = subprocess.run([sys.executable, "-c", REPORT], env={**clean, **env}, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_one_thread_inside_tiltmpc_work_only_and_for_the_whole_cli_process():
    r = _report()
    assert r["after_import"] and all(n == 2 for n in r["after_import"])     # importing changes nothing
    assert all(n == 1 for n in r["inside"])
    assert all(n == 2 for n in r["after_block"])                            # the caller's count is back
    assert r["process_limited"] and all(n == 1 for n in r["after_limit"])   # what the tiltmpc command does


def test_a_thread_count_the_user_chose_in_the_environment_is_kept():
    r = _report(OPENBLAS_NUM_THREADS="2")
    assert r["inside"] and all(n == 2 for n in r["inside"])
    assert r["process_limited"] is False and all(n == 2 for n in r["after_limit"])
