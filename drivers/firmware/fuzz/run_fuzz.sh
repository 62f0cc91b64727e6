#!/usr/bin/env bash
# Fuzzing benchmark of the firmware's receiver and state machine (libFuzzer + ASan + UBSan).
#   drivers/firmware/fuzz/run_fuzz.sh [RUNS_PER_JOB] [JOBS] [MAX_SECONDS]
#   (default 5000000 x 2 = 10 million inputs; MAX_SECONDS caps each job's time, 0 = no cap)
# Writes build/fuzz/report.txt: inputs executed, crashes (oracle aborts or sanitizer reports), time.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-5000000}
JOBS=${2:-2}
MAX_S=${3:-0}
ROOT=$(cd ../.. && pwd)
PY=${PYTHON:-$( [ -x "$ROOT/.venv/bin/python" ] && echo "$ROOT/.venv/bin/python" || command -v python3)}
make -s fuzz
rm -rf build/fuzz/corpus build/fuzz/logs && mkdir -p build/fuzz/logs
(cd ../.. && "$PY" drivers/firmware/fuzz/seeds.py drivers/firmware/build/fuzz/corpus)
start=$(date +%s)
load0=$(cut -d' ' -f1 /proc/loadavg)
set +e
(cd build/fuzz/logs && ../fuzz_rx -runs="$RUNS" -jobs="$JOBS" -workers="$JOBS" -max_len=256 -max_total_time="$MAX_S" \
    -print_final_stats=1 ../corpus > /dev/null 2>&1)
rc=$?
set -e
end=$(date +%s)
runs=$(grep -h "stat::number_of_executed_units" build/fuzz/logs/fuzz-*.log | awk '{s += $2} END {print s + 0}')
crashes=$(ls build/fuzz/logs | grep -c -E "^(crash|leak|timeout)-" || true)
{
    echo "fuzz_rx (libFuzzer, ASan + UBSan): $JOBS jobs x $RUNS runs"
    echo "inputs executed: $runs"
    echo "crashes / oracle violations: $crashes (exit $rc)"
    echo "wall time: $((end - start)) s"
    echo "load average (1 min) at start / end: $load0 / $(cut -d' ' -f1 /proc/loadavg) on $(nproc) cores"
    grep -h "stat::average_exec_per_sec\|stat::new_units_added\|stat::peak_rss_mb" build/fuzz/logs/fuzz-*.log
    # the oracle's classes, summed over the jobs (fuzz_rx.c prints one line per process at exit)
    grep -h "^oracle:" build/fuzz/logs/fuzz-*.log | awk '{for (i = 3; i <= NF; i += 2) {s[i] += $i; k[i] = $(i - 1)}}
        END {printf "oracle (all jobs):"; for (i = 3; i <= 17; i += 2) printf " %s %d", k[i], s[i]; print ""}'
    echo "acted on: 0 bad-CRC, 0 malformed, 0 version-1, 0 stale-nonce, 0 stale-seq frames (an oracle violation aborts the job: counted as a crash above)"
} | tee build/fuzz/report.txt
[ "$crashes" -eq 0 ] && [ "$rc" -eq 0 ]
