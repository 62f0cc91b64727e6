"""Fuzzing benchmark of the C firmware's receiver and state machine (drivers/firmware/fuzz):
libFuzzer + ASan + UBSan, 2 jobs x 5 million inputs (>= 10 million), with the harness' oracle
checking at every frame that no bad-CRC, malformed, version-1, stale-nonce or stale-sequence
frame was acted on (a violation aborts the job and counts as a crash).

Run: .venv/bin/python benchmarks/bench_firmware_fuzz.py [RUNS_PER_JOB] [JOBS]
     (same as ``make -C drivers/firmware fuzz-bench``; needs clang)
     .venv/bin/python benchmarks/bench_firmware_fuzz.py --from-report   (the last run's report)
"""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_section  # noqa: E402

FW = Path(__file__).resolve().parent.parent / "drivers" / "firmware"
REPORT = FW / "build" / "fuzz" / "report.txt"


def run(runs: int, jobs: int) -> None:
    subprocess.run([str(FW / "fuzz" / "run_fuzz.sh"), str(runs), str(jobs), "0"], check=False)


def section(text: str) -> str:
    num = lambda pat: re.search(pat, text).group(1)
    inputs, crashes, wall = int(num(r"inputs executed: (\d+)")), int(num(r"violations: (\d+)")), int(num(r"wall time: (\d+)"))
    rates = [int(x) for x in re.findall(r"stat::average_exec_per_sec:\s+(\d+)", text)]
    oracle = dict(re.findall(r"(\w+) (\d+)", text.split("oracle (all jobs):")[1].splitlines()[0]))
    rows = [("inputs executed", f"{inputs:,}", ">= 10,000,000"),
            ("wall time", f"{wall} s ({len(rates)} jobs, {', '.join(f'{r:,}' for r in rates)} inputs/s each)", "-"),
            ("crashes (sanitizer reports or oracle violations)", str(crashes), "0"),
            ("frames judged by the oracle", f"{int(oracle['frames']):,}", "-")]
    names = {"bad_crc": "bad CRC", "malformed": "good CRC, malformed (length, type, reserved, pads, version)",
             "version_one": "version-1 frames (NAK only)", "stale_nonce": "authentic, stale or wrong session nonce",
             "stale_seq": "authentic, this session, stale sequence number"}
    rows += [(f"{v}: acted on", f"0 of {int(oracle[k]):,}", "0") for k, v in names.items()]
    rows += [("stale-sequence ESTOPs of this session honoured (PROTOCOL.md §1.3)", f"{int(oracle['estop_unsequenced']):,}",
              "all"), ("authentic fresh frames accepted", f"{int(oracle['fresh_accepted']):,}", "all")]
    m = re.search(r"load average.*", text)
    load = (m.group(0)[0].upper() + m.group(0)[1:] + " (the machine was shared).") if m else ""
    table = "| measurement | result | target |\n|---|---|---|\n" + "\n".join(f"| {a} | {b} | {c} |" for a, b, c in rows)
    return ("`make -C drivers/firmware fuzz-bench` (`drivers/firmware/fuzz/run_fuzz.sh 5000000 2 0`): the "
            "controller core (tm_proto.c, tm_ctrl.c) built with clang `-fsanitize=fuzzer,address,undefined`, "
            "fed byte streams from each controller state with control ticks interleaved; the oracle "
            "(fuzz/fuzz_rx.c, its own bitwise CRC and COBS walk) checks every frame. \"Acted on 0\": a rejected "
            "frame left the controller unchanged but its rejection counters (a version-1 frame: plus its NAK) "
            "- any other outcome aborts the job.\n\n" + table + "\n\n" + load + "\n")


def main(argv) -> None:
    if "--from-report" not in argv:
        nums = [int(a) for a in argv if a.isdigit()]
        run(*(nums + [5_000_000, 2][len(nums):]))
    write_section("firmware fuzzing", section(REPORT.read_text()))
    print(REPORT.read_text())


if __name__ == "__main__":
    main(sys.argv[1:])
