
"""A live run: fit -> setpoints -> drive (real port or a virtual platform on a pty) ->
measured head acceleration -> the thesis' error table, ``run_summary.json``, log and plot (the
scoring: :mod:`drivers.run_scoring`).

Cue model of the fit (``cue_model``): a real accelerometer at the head measures
``g sin(theta) - h theta''`` (rigid body, head h above the tilt centre), while the thesis'
Eq. 4 (tiltmpc.model.cue) writes ``+ r theta''``.  ``"physical"`` (default) fits the rigid-body cue
(``settings.cue_model = "rigid-body"``, tiltmpc.model.pose) so
that what the platform renders *as measured* matches the reference; ``"eq4"`` fits the
problem as written (the thesis' own trajectory), and the measured error then carries the
2 h theta'' difference.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tiltmpc.errors import ProblemError, WorkspaceError
from tiltmpc.methods.result import FitResult
from tiltmpc.solution import solve
from tiltmpc.problem import Problem
from tiltmpc.problem_file import load_problem
from tiltmpc.interrupts import interruptible
from tiltmpc.io.outdir import FolderLock
from tiltmpc.model.platform_file import platform_toml
from tiltmpc.platform.setpoints import Setpoints

from .driver import DriverConfig, DriveResult, drive
from .run_scoring import live_fit, received_problem, summarize, table
from .transport import TransportError, open_transport

#: "physical" / "rigid-body" (the same): fit what a head accelerometer measures; "eq4": the
#: problem as written (its own settings.cue_model, the thesis' Eq. 4 unless it says otherwise)
CUE_MODELS = ("physical", "rigid-body", "eq4")


@dataclass(frozen=True)
class RunResult:
    problem: str
    cue_model: str
    fit: FitResult
    setpoints: Setpoints
    drive: DriveResult
    t: np.ndarray             # [s] the signal's grid
    a_ref: np.ndarray         # [m/s^2]
    a_measured: np.ndarray    # [m/s^2] head lateral (roll) / longitudinal (pitch) specific force
    summary: dict


def prepare(problem: Problem, cue_model: str = "physical", method: str | None = None):
    """(fit, setpoints) for a live run: the execution stage's jerk-limited setpoints (stroke, speed,
    acceleration and jerk checked); a fit without them raises its setpoints error, and so does a fit
    whose status forbids sending it (``violates_limits``: e.g. a leg force over the actuators' rating
    in the executed motion; ``failed``), with the reasons it gives."""
    problem = fit_problem(problem, cue_model)
    fit = solve(problem, method)
    if fit.execution is None:
        raise WorkspaceError(f"no setpoints for {problem.name}: {fit.setpoints_error}")
    if not fit.status.usable:
        why = "; ".join(w for w in fit.warnings if "must not be sent" in w) or "; ".join(fit.warnings)
        raise WorkspaceError(f"{problem.name}: the {fit.method} fit is {fit.status} and is not sent to the "
                             f"platform: {why or 'see summary.json'}")
    return fit, fit.execution.setpoints


def fit_problem(problem: Problem, cue_model: str = "physical") -> Problem:
    """The problem the fit (or the live MPC) solves under ``cue_model`` (see the module docstring)."""
    if cue_model not in CUE_MODELS:
        raise ProblemError(f"cue_model {cue_model!r} is not one of {CUE_MODELS}")
    if cue_model in ("physical", "rigid-body"):
        problem = replace(problem, settings=replace(problem.settings, cue_model="rigid-body"))
    return problem


def start_virtual(seed: int = 0, platform: str | None = None, timeout: float = 10.0, noise_free: bool = False,
                  extra: list[str] | None = None):
    """Start ``python -m tiltmpc_drivers.virtual`` on a pty (``extra``: more of its options); returns
    (process, device path)."""
    # -P: the current folder is not put on the child's import path - from the folder that holds a
    # clone named `tiltmpc` that clone was imported as a namespace package and the child crashed
    cmd = [sys.executable, "-P", "-m", "tiltmpc_drivers.virtual", "--seed", str(seed),
           "--parent-pid", str(os.getpid())]
    cmd += (["--noise-free"] if noise_free else []) + list(extra or [])
    if platform:
        cmd += ["--platform", platform]
    # its own session: a terminal Ctrl-C reaches the driver only, which then brings the platform
    # home before execute() terminates this process (sharing the group, it died mid-trajectory)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, start_new_session=True)
    end = time.monotonic() + timeout
    line = ""
    while not line and time.monotonic() < end and proc.poll() is None:
        line = proc.stdout.readline().strip()
    if not line:
        proc.kill()
        raise TransportError("the virtual platform did not report its device path")
    return proc, line


def execute(problem: Problem, out_dir: str | Path, port: str | None = None, virtual: bool = False,
            cue_model: str = "physical", method: str | None = None, seed: int = 0,
            cfg: DriverConfig = DriverConfig(), on_started=None, preview=None, live_config=None,
            input_url: str | None = None, input_config=None, status: bool = False,
            noise_free: bool = False, firmware: str | None = None) -> RunResult:
    """Fit, stream and measure one problem; writes run_log.jsonl, run_summary.json, run_plot.png.

    ``method`` "mpc" runs the MPC live (drivers.live_mpc: one step per setpoint, computed at its
    deadline from the signal known so far plus ``preview`` or settings.mpc_preview).
    ``firmware`` "host" | "avr" runs the C firmware (drivers/firmware) instead of the virtual platform.
    ``input_url`` (outsim://HOST:PORT or udp://HOST:PORT, drivers.live_input) replaces the
    problem's signal by live input (live MPC, no preview); the problem still gives the limits,
    platform, axis and settings, by default the duration (``input_config.duration_s``) and the
    ``[signal] scale`` on every reading (``input_config.scale``); the errors are then measured
    against the signal received (scaled).  ``status``: show the live status
    line (drivers.status) when stdout is a terminal (not with live input: its error so far
    would be measured against a signal not yet received).  ``firmware`` "host" | "avr": run
    against the C firmware (drivers/firmware) instead of the virtual platform."""
    if [port is not None, virtual, firmware is not None].count(True) != 1:
        raise ProblemError("give exactly one of port=DEVICE, virtual=True or firmware='host'|'avr'")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ProblemError(f"cannot create the output directory {str(out)!r}: {exc.strerror}") from None
    # one run per folder: a second run into it truncated this one's log mid-run and the first
    # then lost its record and summary (a solve or batch holds the same lock)
    with FolderLock(out, "tiltmpc run, solve or batch", remove=True):
        if firmware is not None:                  # a missing toolchain is named before the fit runs
            from .firmware import build
            build(firmware)
        planned = []
        try:
            with interruptible():     # a Ctrl-C Ipopt swallowed during the fit: nothing moves
                planned.append(_plan(problem, cue_model, method, preview, input_url, input_config, live_config))
            fit_pr, fit, sp, live, feed, receiver = planned[0]
            proc, port = _start_controller(problem, out, port, virtual, firmware, seed, noise_free)
            meta = {"problem": problem.name, "port": port, "cue_model": cue_model,
                    "method": "mpc" if live else fit.method}
            show = status and feed is None
            res = _stream(port, proc, sp, problem, out, cfg, meta, live, on_started,
                          (lambda: _status_line(problem, fit, live)) if show else None)
        finally:                      # the live input's receiver, however the run ended
            if planned and planned[0][5] is not None:
                planned[0][5].close()
        if feed is not None:              # score against what was received, from its first sample on
            problem = fit_pr = received_problem(fit_pr, feed, live, res.traj_start_host)
        if live is not None:
            fit, sp = live_fit(fit_pr, live), live.setpoints()
        where = "virtual platform" if virtual else f"{firmware} firmware" if firmware else port
        summary, a_meas = summarize(problem, cue_model, fit, sp, res, live, feed, input_url, out, where)
        # the cue model fitted, as solve and the problem files name it ("physical" is run's rigid-body)
        summary["fit_cue_model"] = fit_problem(problem, cue_model).settings.cue_model
        if firmware == "avr" and (out / "simavr_stats.json").exists():   # real-time factor, cycles per tick
            summary["simavr"] = json.loads((out / "simavr_stats.json").read_text())
        (out / "run_summary.json").write_text(json.dumps(summary, indent=2, default=float))
        return RunResult(problem.name, cue_model, fit, sp, res, problem.signal.t, problem.signal.a, a_meas, summary)


def _plan(problem: Problem, cue_model: str, method: str, preview, input_url, input_config, live_config):
    """(the problem as fitted, the fit and its setpoints — None for the live MPC —, the live MPC,
    the live input's feed and receiver) of a run."""
    live = feed = receiver = None
    if input_url is not None:
        live, feed, receiver = _live_input(problem, cue_model, method, preview, input_url, input_config,
                                           live_config)
        return fit_problem(problem, cue_model), None, None, live, feed, receiver
    if (method or problem.method) == "mpc":
        from .live_mpc import LiveMpcConfig, build_live
        fit_pr = fit_problem(problem, cue_model)
        return fit_pr, None, None, build_live(fit_pr, preview, live_config or LiveMpcConfig()), None, None
    if preview is not None:
        raise ProblemError(f"preview = {preview!r} applies to the live MPC only (method 'mpc'), not to "
                           f"method {method or problem.method!r}")
    fit, sp = prepare(problem, cue_model, method)
    return problem, fit, sp, None, None, None


def _start_controller(problem: Problem, out: Path, port, virtual: bool, firmware, seed: int, noise_free: bool):
    """(controller process or None, serial device): the virtual platform or the firmware started
    on a pty, or the given port of a real controller."""
    if virtual:
        # the platform itself, not its name: a lab's own file or a problem's inline table is no
        # shipped name the child could look up (it crashed on every platform not shipped)
        f = out / "run_platform.toml"
        f.write_text(platform_toml(problem.platform), encoding="utf-8")
        return start_virtual(seed, str(f), noise_free=noise_free)
    if firmware is not None:
        from .firmware import start as start_firmware
        return start_firmware(firmware, seed, problem.platform,
                              extra=["--stats", str(out / "simavr_stats.json")] if firmware == "avr" else None)
    return None, port


def _stream(port, proc, sp, problem: Problem, out: Path, cfg, meta: dict, live, on_started, status_line) -> DriveResult:
    """Drive the run on ``port`` (Ctrl-C and SIGTERM stop it safely: the driver takes the platform
    home), with the live status line ``status_line()`` when given, then stop the controller process."""
    stop = threading.Event()
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        tr = open_transport(port)
        if on_started:
            on_started(proc, port)
        line = status_line() if status_line else None
        try:
            return drive(tr, sp, problem.platform, out / "run_log.jsonl", cfg, stop, meta=meta, live=live,
                         on_send=line.update if line else None)
        finally:
            tr.close()
            if line is not None:
                line.close()
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        if proc is not None:
            proc.terminate()
            proc.wait(5)


def _live_input(problem: Problem, cue_model: str, method: str, preview, url, input_config, live_config):
    """(live MPC, feed, receiver) of a run fed by live input on ``url``."""
    from .live_input import LiveInputConfig, open_input
    from .live_mpc import LiveMpcConfig, build_live

    if (method or "mpc") != "mpc":
        why = ("is causal, but its natural frequency is chosen by a sweep over the whole signal and it is run "
               "offline (its setpoints go through the execution stage): compare it with `tiltmpc solve --method "
               "classic` or a run of the problem's signal" if method == "classic" else "needs the whole signal in advance")
        raise ProblemError(f"--input drives the live MPC (method 'mpc') only; method {method!r} {why}")
    if preview not in (None, "none"):
        raise ProblemError(f"--input has no preview (nothing of the future is known); got preview = {preview!r}")
    icfg = input_config or LiveInputConfig(duration_s=problem.signal.duration)
    if icfg.scale is None:                    # the problem's [signal] scale, on the simulator's readings
        icfg = replace(icfg, scale=problem.signal.scale)
    fit_pr = fit_problem(problem, cue_model)
    fit_pr = replace(fit_pr, settings=replace(fit_pr.settings, mpc_preview="none"))
    feed, receiver = open_input(url, problem.axis, icfg, two_channel=problem.two_channel)
    try:
        limit = icfg.wait_s + (icfg.duration_s or 24 * 3600.0) + icfg.end_after_s + 1.0
        live = build_live(fit_pr, "none", live_config or LiveMpcConfig(), feed=feed, max_s=limit)
    except BaseException:
        receiver.close()
        raise
    return live, feed, receiver


def _status_line(problem: Problem, fit, live):
    from .status import StatusLine
    sig = problem.signal
    tilt_at = (lambda t: live.theta) if live is not None else \
        (lambda t: float(np.interp(t, fit.trajectory.t, fit.trajectory.theta)))
    return StatusLine(sig.t, sig.a, problem.axis, problem.platform, float(sig.t[-1] - sig.t[0]), tilt_at)


def run_command(problem_path, out_dir: str | Path, port=None, virtual=False, yes=False, cue_model: str = "physical",
                method: str | None = None, seed=0, confirm=input, preview=None, input_url=None, stale_s=None,
                end_after_s=None, duration=None, quiet=False, noise_free=False, firmware=None,
                realtime=False, wait_s=None) -> int:
    """CLI body of ``tiltmpc run``: returns the exit code (``realtime``: SCHED_FIFO, drivers.realtime)."""
    problem = load_problem(problem_path)
    input_config = None
    if input_url is not None:
        from .live_input import LiveInputConfig
        if duration is not None and not (duration >= 0):
            raise ProblemError(f"--duration = {duration} s must be >= 0 s (0 = until the input ends)")
        timing = {k: v for k, v in (("stale_s", stale_s), ("end_after_s", end_after_s), ("wait_s", wait_s))
                  if v is not None}
        input_config = LiveInputConfig(**timing,
                                       duration_s=problem.signal.duration if duration is None else (duration or None))
    else:
        given = [flag for flag, v in (("--duration", duration), ("--stale-s", stale_s), ("--end-after-s", end_after_s),
                                      ("--wait-s", wait_s)) if v is not None]
        if given:
            raise ProblemError(f"{', '.join(given)} only apply to a run fed by live input (--input URL); a run of the "
                               "problem's signal lasts as long as the signal")
    if port is not None and not yes:
        try:
            ans = confirm(f"About to move the platform on {port} ({problem.name}). Clear the platform and "
                          "type 'yes' to continue: ")
        except EOFError:          # no terminal to answer: not confirmed
            ans = ""
        if ans.strip().lower() != "yes":
            print("not confirmed; nothing sent")
            return 1
    if noise_free and not virtual:
        raise ProblemError("--noise-free applies to the virtual platform only (--virtual)")
    if cue_model != "eq4" and problem.settings.cue_model != "rigid-body":
        print(f"note: run fits the rigid-body cue (what the head accelerometer measures); the problem's cue "
              f"model is {problem.settings.cue_model}, which `tiltmpc solve` fits (--cue-model eq4: fit it as "
              "written)", file=sys.stderr)
    if input_config is not None:      # said even with --quiet: a script needs to know when to start its sender
        print(f"note: live input on {input_url}: the platform holds home until the first packet (none within "
              f"{input_config.wait_s:g} s ends the run)", file=sys.stderr, flush=True)
    from .realtime import realtime_priority
    with realtime_priority(realtime) as rt:
        r = execute(problem, out_dir, port=port, virtual=virtual, cue_model=cue_model, method=method, seed=seed,
                    preview=preview, input_url=input_url, input_config=input_config, status=not quiet,
                    noise_free=noise_free, firmware=firmware)
    r.summary.update(rt.summary())
    (Path(out_dir) / "run_summary.json").write_text(json.dumps(r.summary, indent=2, default=float))
    if realtime and not rt.granted:
        print(f"warning: --realtime: {rt.reason}", file=sys.stderr)
    s = r.summary
    if s.get("rms_error_g_raw") is not None:        # a run that measured nothing has no table to show
        print(table(s))
    f = lambda v: "-" if v is None else f"{v:.2f}"
    if s.get("mpc_live"):
        print(f"live MPC: {s['mpc_steps']} steps, step time median {f(s['mpc_step_ms_median'])} ms, p99 "
              f"{f(s['mpc_step_ms_p99'])} ms, max {f(s['mpc_step_ms_max'])} ms (budget {s['mpc_budget_ms']:.1f} ms); "
              f"missed {s['mpc_missed_steps']} (plan {s['mpc_plan_steps']}, hold {s['mpc_hold_steps']}); "
              f"preview {s['mpc_preview_s']}")
    if s.get("input"):
        print(f"input {s['input']}: {s['input_datagrams']} datagrams, {s['input_accepted']} accepted, "
              f"{s['input_reordered']} reordered, {s['input_duplicate']} duplicates, {s['input_malformed']} "
              f"malformed; {s['input_stale_episodes']} stale episodes; latency p50 {f(s['input_latency_ms_p50'])} "
              f"ms, p99 {f(s['input_latency_ms_p99'])} ms; "
              f"{s['input_end_reason'] or ('ran to the end' if r.drive.exit_code == 0 else 'the run ended first')}")
        if s.get("input_future"):
            print(f"warning: {s['input_future']} packet(s) jumped more than 1 s ahead of the sender's clock so far and "
                  "were dropped: an absurd time, or a sender time not in seconds (the live input reads packet times "
                  "in s)?", file=sys.stderr)
        ratio = s.get("input_clock_ratio")
        if ratio is not None and not 0.5 <= ratio <= 2.0:
            print(f"warning: the sender's clock ran {ratio:.3g} s per second of this host's: is its time in "
                  "seconds? (the live input reads packet times in s)", file=sys.stderr)
        if s.get("scored_note"):
            print(f"warning: {s['scored_note']}", file=sys.stderr)
    print(f"log: {r.drive.log_path}   summary: {Path(out_dir) / 'run_summary.json'}")
    if r.drive.exit_code:
        print(f"run ended early: {r.drive.reason}", file=sys.stderr)
    return r.drive.exit_code


def _main_virtual(argv=None) -> int:   # pragma: no cover - thin alias
    from .virtual import main
    return main(argv)


if __name__ == "__main__":   # pragma: no cover
    sys.exit(_main_virtual())
