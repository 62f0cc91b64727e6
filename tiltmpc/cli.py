"""The ``tiltmpc`` command (composition root: the only tiltmpc module that may import drivers).

Subcommands register themselves in :func:`build_parser`; each handler returns an exit code.
Errors of tiltmpc (bad input) print one clear line and exit 2, never a traceback.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from tiltmpc.blas_threads import limit_blas_threads
from tiltmpc.arguments import SEED, whole_number
from tiltmpc.errors import TiltMpcError
from tiltmpc.problem import METHODS


def _add_solve_parser(sub) -> None:
    p = sub.add_parser("solve", help="fit a tilt trajectory to one problem or an ad hoc CSV signal")
    p.add_argument("problem", nargs="?", help="problem TOML file")
    p.add_argument("--method", choices=METHODS, default=None, help="fit method (default: the problem's)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--quiet", action="store_true", help="no progress lines and notes (warnings still print)")
    p.add_argument("--no-plot", action="store_true", help="skip plot.png")
    a = p.add_argument_group("ad hoc signal (instead of a problem file)")
    a.add_argument("--signal", help="CSV file with the acceleration")
    a.add_argument("--format", choices=("auto", "generic", "racechrono", "can"), default="auto",
                   help="CSV format (default auto: RaceChrono when the file says so, else generic)")
    a.add_argument("--column", help="acceleration column (default: lateral_acc for RaceChrono, "
                   "'Lateral Gs' for can; required for generic)")
    a.add_argument("--unit", default=None, help="unit of the column: g, mg or m/s2, any case (default: the "
                   "RaceChrono units row, the column name's unit, else g)")
    a.add_argument("--time-column", help="time column (default: detected: t, time, elapsed_time, timestamp, "
                   "Seconds ... any case, or the only increasing column; can: Seconds, else a time name)")
    a.add_argument("--time-unit", default=None, help="unit of the time column: s, ms, us (default s)")
    a.add_argument("--rows-after-header", type=whole_number("--rows-after-header", 0, 1000), default=None,
                   metavar="N", help="generic CSV: rows under the header that are no data (a units row: 1)")
    a.add_argument("--rate-hz", type=float, default=None, help="resampling rate [Hz] (default 100); the "
                   "sample rate of a file without a time column (never assumed)")
    a.add_argument("--lap", type=int, default=None, help="RaceChrono: keep only this lap_number")
    a.add_argument("--source", default=None, help="RaceChrono: the source of a repeated column (e.g. calc)")
    a.add_argument("--t-start", type=float, default=None, help="keep the signal from this time [s] "
                   "(seconds from its start, after --lap)")
    a.add_argument("--t-end", type=float, default=None, help="keep the signal up to this time [s]")
    a.add_argument("--scale", type=float, default=1.0, help="scale factor of the signal")
    a.add_argument("--lowpass-hz", type=float, default=None, help="Butterworth low-pass cutoff [Hz]")
    a.add_argument("--max-rate-deg", type=float, default=3.0, help="tilt-rate cap [deg/s]")
    a.add_argument("--max-accel-deg", type=float, default=None,
                   help="angular-acceleration cap [deg/s^2] (default 100, or the platform's spec where lower)")
    a.add_argument("--max-tilt-deg", type=float, default=20.0, help="tilt cap [deg]")
    a.add_argument("--platform", default=None, help="platform name or TOML (default thesis_6upu)")
    a.add_argument("--axis", default="roll", choices=("roll", "pitch"), help="tilt axis")
    a.add_argument("--longitudinal-column", default=None, metavar="NAME",
                   help="longitudinal acceleration column (same unit and time base as --column): two channels, "
                   "roll and pitch (fits the rigid-body cue)")
    a.add_argument("--negate", action="store_true", help="flip the sign of --column (a logger that records "
                   "right, or back, as positive; tiltmpc reads ISO 8855: lateral positive left, longitudinal forward)")
    a.add_argument("--negate-longitudinal", action="store_true", help="flip the sign of --longitudinal-column")
    a.add_argument("--motion", choices=("tilt", "tilt+translation"), default="tilt",
                   help="degrees of freedom: tilt alone, or tilt with sway/surge (fits the rigid-body cue)")
    a.add_argument("--cue-model", choices=("eq4", "rigid-body"), default=None,
                   help="thesis Eq. 4 (g sin + r theta'', one axis; the default) or the rigid-body head cue "
                   "(tiltmpc.model.pose; the default with --longitudinal-column or --motion tilt+translation)")
    p.set_defaults(handler=_cmd_solve)


#: ad hoc flags that take a value; a problem file sets these in its TOML
_ADHOC_VALUE_FLAGS = ("signal", "column", "unit", "time_column", "time_unit", "rate_hz", "lap", "source", "rows_after_header",
                      "t_start", "t_end", "lowpass_hz", "platform", "longitudinal_column")
_ADHOC_DEFAULT_FLAGS = (("format", "auto"), ("scale", 1.0), ("max_rate_deg", 3.0), ("max_accel_deg", None),
                        ("max_tilt_deg", 20.0), ("axis", "roll"), ("motion", "tilt"), ("cue_model", None),
                        ("negate", False), ("negate_longitudinal", False))


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


class _Say:
    """Progress lines on stderr while on a terminal; notes unless --quiet."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.progress = not quiet and sys.stderr.isatty()

    def step(self, msg: str) -> None:
        if self.progress:
            print(f"tiltmpc solve: {msg}", file=sys.stderr, flush=True)

    def note(self, msg: str) -> None:
        if not self.quiet:
            print(f"note: {msg}", file=sys.stderr, flush=True)


def _adhoc_signal(args, say: _Say):
    from tiltmpc.errors import ProblemError
    from tiltmpc.signals.importers import detect_format, load_can, load_racechrono
    from tiltmpc.signals.csv_signal import load_csv
    from tiltmpc.signals.signal import DEFAULT_RATE_HZ
    from tiltmpc.signals.tables import describe_header, head

    fmt = args.format
    if fmt == "auto":
        fmt = detect_format(args.signal)
        if fmt != "generic":
            say.note(f"{args.signal} says it is a RaceChrono export: read as --format {fmt}")
    wrong = [_flag(k) for k in ("lap", "source") if getattr(args, k) is not None and fmt != "racechrono"]
    wrong += [_flag(k) for k in ("time_column", "time_unit") if getattr(args, k) is not None and fmt == "racechrono"]
    wrong += [_flag("rows_after_header")] if args.rows_after_header is not None and fmt != "generic" else []
    if wrong:
        raise ProblemError(f"{', '.join(wrong)} do(es) not apply to a {fmt} CSV (RaceChrono exports have laps "
                           "and sources, their time is elapsed_time [s])")
    if fmt == "racechrono":
        return load_racechrono(args.signal, args.column or "lateral_acc", args.source, args.unit, args.lap,
                               DEFAULT_RATE_HZ if args.rate_hz is None else args.rate_hz)
    if fmt == "can":
        given = {k: getattr(args, k) for k in ("column", "time_column", "unit", "time_unit", "rate_hz")}
        return load_can(args.signal, **{k: v for k, v in given.items() if v is not None})
    if not args.column:
        first = head(args.signal, 1)
        cols = describe_header(first[0][1]) if first else "the file is empty"
        raise ProblemError(f"give the acceleration column with --column NAME; {cols}")
    return load_csv(args.signal, args.column, args.unit, args.time_column, args.rate_hz, time_unit=args.time_unit,
                    rows_after_header=args.rows_after_header or 0)


def _adhoc_problem(args, say: _Say):
    from tiltmpc.errors import ProblemError
    from tiltmpc.model.platform_file import load_platform
    from tiltmpc.problem import Limits, Problem, Settings

    if not args.signal:
        raise ProblemError("give a PROBLEM.toml, or --signal FILE.csv (with --column NAME for a generic CSV)")
    for name, v, unit in (("--max-rate-deg", args.max_rate_deg, "deg/s"),
                          ("--max-accel-deg", args.max_accel_deg, "deg/s^2"), ("--max-tilt-deg", args.max_tilt_deg, "deg")):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ProblemError(f"{name} = {v} {unit} must be a finite number > 0 {unit} (a cap is a magnitude)")
    say.step(f"loading {args.signal} ...")
    sig = _adhoc_signal(args, say)
    sig = sig.negated() if args.negate else sig
    if args.negate_longitudinal and not args.longitudinal_column:
        raise ProblemError("--negate-longitudinal flips --longitudinal-column, which is not given")
    if args.longitudinal_column:
        from argparse import Namespace

        from tiltmpc.problem_file import check_two_columns
        from tiltmpc.signals.importers import detect_format
        from tiltmpc.signals.signal import with_longitudinal
        fmt = detect_format(args.signal) if args.format == "auto" else args.format
        check_two_columns(fmt, args.column, args.longitudinal_column, "--longitudinal-column:")
        other = _adhoc_signal(Namespace(**{**vars(args), "column": args.longitudinal_column}), _Say(True))
        sig = with_longitudinal(sig, other.negated() if args.negate_longitudinal else other)
    if args.t_start is not None or args.t_end is not None:
        sig = sig.window(args.t_start, args.t_end)
    if args.lowpass_hz is not None:
        sig = sig.lowpassed(args.lowpass_hz)
    if args.scale != 1.0:
        sig = sig.scaled(args.scale)
    say.note(f"signal: {sig.provenance}")
    platform = load_platform(args.platform)
    accel = Limits.default_max_accel(platform) if args.max_accel_deg is None else math.radians(args.max_accel_deg)
    limits = Limits(max_rate=math.radians(args.max_rate_deg), max_accel=accel, max_tilt=math.radians(args.max_tilt_deg))
    cue = args.cue_model
    if cue is None:          # two channels and translation exist on the rigid-body cue only
        needs = "--longitudinal-column" if args.longitudinal_column else \
            "--motion tilt+translation" if args.motion == "tilt+translation" else None
        cue = "rigid-body" if needs else "eq4"
        if needs:
            say.note(f"{needs}: fitting the rigid-body cue (--cue-model rigid-body; Eq. 4 has one axis, no translation)")
    return Problem(name=Path(args.signal).stem, signal=sig, limits=limits,
                   settings=Settings(cue_model=cue, motion=args.motion),
                   platform=platform, axis=args.axis, method=args.method or "nlp", provenance=sig.provenance)


def _cmd_solve(args) -> int:
    from tiltmpc.solution import solve
    from tiltmpc.io.outdir import check_out_dir
    from tiltmpc.problem_file import load_problem
    from tiltmpc.io.files import write_solution

    say = _Say(args.quiet)
    check_out_dir(args.out, create=False)      # refused before anything is solved
    if args.problem:
        given = [_flag(k) for k in _ADHOC_VALUE_FLAGS if getattr(args, k) is not None]
        given += [_flag(k) for k, d in _ADHOC_DEFAULT_FLAGS if getattr(args, k) != d]
        if given:
            from tiltmpc.errors import ProblemError
            raise ProblemError(f"{', '.join(given)}: {'these apply' if len(given) > 1 else 'it applies'} to an "
                               "ad hoc --signal only; a problem file sets this in its TOML (copy the file to "
                               "change it)")
        say.step(f"loading {args.problem} ...")
        problem = load_problem(args.problem)
        say.note(f"signal: {problem.signal.provenance}")
    else:
        problem = _adhoc_problem(args, say)
    method = args.method or problem.method
    sig = problem.signal
    say.step(f"solving {problem.name} with method {method} ({sig.t.size} samples, {sig.duration:.1f} s) ...")
    # one writer per folder: two solves into one --out mixed their files under a valid manifest
    from tiltmpc.io.outdir import FolderLock
    from tiltmpc.interrupts import interruptible
    with FolderLock(check_out_dir(args.out), "tiltmpc solve or batch", remove=True):
        with interruptible():         # a Ctrl-C Ipopt swallowed: nothing is written
            result = solve(problem, method)
        say.step(f"writing {args.out} ...")
        summary = write_solution(result, problem, args.out, plot=not args.no_plot)
    both = (f"  longitudinal RMS {summary['rms_error_g_long']:.3e} g  total {summary['rms_error_g_total']:.3e} g"
            if problem.pose_problem else "")
    # what the platform will do: the executed motion's error beside the fit's (none without setpoints)
    executed = (f"  executed RMS {summary['executed_rms_error_g']:.3e} g" +
                (f" (longitudinal {summary['executed_rms_error_g_long']:.3e} g)" if problem.two_channel else "")
                if summary.get("executed_rms_error_g") is not None else "")
    # the NLP's "optimal" is relative: within nlp_target_ratio of the free-form bound (not better than every method)
    status = str(result.status) + _bound_ratios(result.details)
    print(f"{problem.name}: {result.method} {status}  RMS {summary['rms_error_g']:.3e} g  "
          f"max {summary['max_abs_error_g']:.3e} g{both}{executed}  ({result.solve_time_s:.3f} s) -> {args.out}")
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    for n in summary.get("settings_not_used", ()):
        say.note(n)
    return 0 if result.ok else 1


def _bound_ratios(details) -> str:
    """' (1.15x the free-form bound)' of an NLP fit (per axis on two channels: roll, pitch), else ''."""
    axes = [("", details)] if not hasattr(details, "pitch") else \
        [("roll ", getattr(details, "roll", None)), ("pitch ", getattr(details, "pitch", None))]
    parts = [f"{name}{r:.3g}x" for name, d in axes if d is not None
             for r in [getattr(d, "ratio_to_free_form", None)] if r is not None and math.isfinite(r)]
    return f" ({', '.join(parts)} the free-form bound)" if parts else ""


def _add_platform_parser(sub) -> None:
    p = sub.add_parser("platform", help="workspace report of a platform: leg limits, reachable tilt, leg force")
    p.add_argument("platform", nargs="?", default=None, help="platform name or TOML (default thesis_6upu)")
    p.add_argument("--out", default=None, help="also write platform.json and reachable_tilt.png into this "
                   "directory (default: print only, write nothing)")
    p.add_argument("--directions", type=int, default=72, help="tilt-axis directions to scan (default 72)")
    p.add_argument("--no-plot", action="store_true", help="skip reachable_tilt.png")
    p.set_defaults(handler=_cmd_platform)


def _cmd_platform(args) -> int:
    import json

    from tiltmpc.errors import ProblemError
    from tiltmpc.model.platform_file import load_platform
    from tiltmpc.platform.kinematics import workspace_summary

    if not 4 <= args.directions <= 3600:
        raise ProblemError(f"--directions = {args.directions} must lie in [4, 3600]")
    if args.out is not None:
        from tiltmpc.io.outdir import check_out_dir
        check_out_dir(args.out, create=False)
    geom = load_platform(args.platform)
    s = workspace_summary(geom, args.directions)
    print(f"platform {s['platform']}")
    print(f"  home leg length      {s['home_leg_length_m']:.4f} m")
    print(f"  leg length limits    [{s['leg_min_m']:.4f}, {s['leg_max_m']:.4f}] m "
          f"(stroke {s['leg_max_m'] - s['leg_min_m']:.3f} m)")
    bound = lambda b: "the search's 60 deg end" if b == "none" else f"the {b}"   # noqa: E731
    for ax in ("roll", "pitch"):
        a, b = (math.degrees(x) for x in s[f"{ax}_range_rad"])
        span = f"+-{min(a, b):.2f} deg" if abs(a - b) < 0.01 else f"+-{min(a, b):.2f} deg ({a:.2f} one way, {b:.2f} the other)"
        print(f"  max {ax:<17}{span} (the least limited by {bound(s[f'max_{ax}_limited_by'])})")
    print(f"  max tilt, any axis   {math.degrees(s['max_tilt_any_direction_rad']):.2f} deg (the least over "
          f"{args.directions} sampled axes: an upper bound, which more --directions lower)")
    print(f"  static leg force     {s['static_leg_force_n']:.1f} N (payload {geom.payload_mass:g} kg at home)")
    if args.out is None:
        print("(printed only; give --out DIR to also write platform.json and reachable_tilt.png)")
        return 0
    from tiltmpc.io.outdir import check_out_dir, write_text
    out = check_out_dir(args.out)
    data = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in s.items()}
    write_text(out / "platform.json", json.dumps(data, indent=2) + "\n")
    print(f"  -> {out / 'platform.json'}")
    if not args.no_plot:
        from tiltmpc.io.plots import plot_reachable_tilt
        plot_reachable_tilt(s["directions_rad"], s["reachable_tilt_rad"], out / "reachable_tilt.png",
                            title=f"{s['platform']} reachable tilt")
        print(f"  -> {out / 'reachable_tilt.png'}")
    return 0


def _add_run_parsers(sub) -> None:
    p = sub.add_parser("run", help="run a problem live on a platform (--port DEVICE) or the virtual one")
    p.add_argument("problem", help="problem TOML file")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", help="serial device or pyserial URL (socket://host:port, loop://)")
    where.add_argument("--virtual", action="store_true", help="start the virtual platform on a pty")
    where.add_argument("--firmware", choices=("host", "avr"), default=None,
                       help="start the C controller firmware on a pty: host build, or the AVR ELF under simavr "
                       "(built on demand)")
    p.add_argument("--out", required=True, help="output directory (run_log.jsonl, run_summary.json, plot)")
    p.add_argument("--yes", action="store_true", help="do not ask for confirmation before moving hardware")
    p.add_argument("--method", choices=METHODS, default=None, help="fit method (default: the problem's)")
    p.add_argument("--cue-model", choices=("physical", "rigid-body", "eq4"), default="physical",
                   help="fit what a head accelerometer measures (physical = rigid-body, the default), or the "
                   "problem as written (eq4: its own cue model, which `solve` fits)")
    p.add_argument("--seed", type=SEED, default=0, help="virtual accelerometer noise seed (>= 0)")
    p.add_argument("--noise-free", action="store_true", help="virtual platform with an ideal accelerometer "
                   "(no noise, no quantisation): measures what the execution stage predicts")
    p.add_argument("--preview", default=None, help="live MPC (--method mpc) preview: full, none or seconds "
                   "(default: the problem's settings.mpc_preview)")
    p.add_argument("--input", default=None, metavar="URL",
                   help="live input instead of the problem's signal: outsim://HOST:PORT (Live for Speed OutSim, "
                   "with or without LFST header/ID) or udp://HOST:PORT (lines t,a_lat[,a_long] in s, m/s^2); "
                   "runs the live MPC without preview")
    p.add_argument("--stale-s", type=float, default=None, help="live input: no packet for this long washes the "
                   "platform out to home until input returns (default 0.2 s)")
    p.add_argument("--end-after-s", type=float, default=None, help="live input: stale this long ends the run "
                   "(default 3 s)")
    p.add_argument("--wait-s", type=float, default=None, help="live input: no packet at all this long from the "
                   "start ends the run, unscored (default 30 s)")
    p.add_argument("--duration", type=float, default=None, help="live input: seconds of live input to run "
                   "(default: the problem's signal duration; 0 = until the input ends)")
    p.add_argument("--quiet", action="store_true", help="no live status line (none either when stdout is not a terminal)")
    p.add_argument("--realtime", action="store_true", help="run the driver (and the virtual platform) under "
                   "SCHED_FIFO so that setpoints leave on time on a loaded host; needs CAP_SYS_NICE, else a warning")
    p.set_defaults(handler=lambda a: __import__("tiltmpc_drivers.run", fromlist=["run_command"]).run_command(
        a.problem, a.out, port=a.port, virtual=a.virtual, yes=a.yes, cue_model=a.cue_model,
        method=a.method, seed=a.seed, preview=a.preview, input_url=a.input, stale_s=a.stale_s,
        end_after_s=a.end_after_s, duration=a.duration, quiet=a.quiet, wait_s=a.wait_s,
        noise_free=a.noise_free, firmware=a.firmware, realtime=a.realtime))
    r = sub.add_parser("replay", help="send a problem's signal (or a CSV) as OutSim / line UDP packets")
    r.add_argument("log", help="problem TOML (its signal) or CSV file")
    r.add_argument("--to", required=True, metavar="URL", help="outsim://HOST:PORT or udp://HOST:PORT")
    r.add_argument("--rate-hz", type=float, default=100.0, help="packet rate (default 100 Hz)")
    r.add_argument("--realtime", action="store_true", help="pace packets at the signal's time (default: a burst)")
    r.add_argument("--column", default=None, help="CSV: acceleration column (default a_lat)")
    r.add_argument("--unit", default=None, help="CSV: unit of the column, g, mg or m/s2 (default: as `solve` reads it: the unit its "
                   "name carries, else g)")
    r.add_argument("--time-column", default=None, help="CSV: time column [s] (default t/time)")
    r.add_argument("--longitudinal-column", default=None, metavar="NAME",
                   help="CSV: the longitudinal acceleration column too (same unit): both channels are sent")
    r.add_argument("--rows-after-header", type=whole_number("--rows-after-header", 0, 1000), default=0,
                   metavar="N", help="CSV: rows under the header that are no data (a units row: 1)")
    r.add_argument("--negate", action="store_true", help="CSV: flip the sign of --column (as `solve --negate`)")
    r.add_argument("--negate-longitudinal", action="store_true", help="CSV: flip the sign of --longitudinal-column")
    r.add_argument("--speed-kmh", type=float, default=72.0, help="OutSim: speed of the synthesised car (72 km/h)")
    r.add_argument("--header", action="store_true", help="OutSim: send OutSimPack2 with the LFST header")
    r.add_argument("--id", type=whole_number("--id", -2 ** 31, 2 ** 31 - 1, "OutSim's int32 ID"), default=None,
                   help="OutSim: add this OutSim ID to each packet "
                   "(a 32-bit signed integer)")
    r.set_defaults(handler=lambda a: __import__("tiltmpc_drivers.replay", fromlist=["replay_command"]).replay_command(
        a.log, a.to, a.rate_hz, a.realtime, a.column, a.unit, a.time_column, a.speed_kmh, a.header, a.id,
        a.longitudinal_column, a.rows_after_header, (a.negate, a.negate_longitudinal)))
    v = sub.add_parser("virtual-platform", help="start the virtual platform alone (prints its device path)")
    from tiltmpc_drivers.virtual import add_arguments, run_from_args
    add_arguments(v)
    v.set_defaults(handler=run_from_args)


def _add_batch_parsers(sub) -> None:
    p = sub.add_parser("batch", help="solve a library of problems with several methods (resumable)")
    p.add_argument("paths", nargs="*", default=["problems"], help="problem files or folders (default: problems)")
    p.add_argument("--methods", default="baseline,nlp,freeform", help="comma-separated methods")
    p.add_argument("--jobs", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--out", required=True, help="output directory (results.csv, summary.md, plots)")
    p.add_argument("--dask", default=None, metavar="ADDRESS", help="run on a Dask cluster: 'local' or a scheduler address")
    p.add_argument("--force", action="store_true", help="recompute every result (ignore the stored hashes)")
    p.add_argument("--no-plot", action="store_true", help="skip the per-problem plots")
    p.add_argument("--compare", action="store_true", help="also write comparison.md / comparison.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_cmd_batch)
    c = sub.add_parser("compare", help="baseline vs NLP vs free-form table and figure of a batch directory")
    c.add_argument("dir", help="a batch output directory (holding results.csv)")
    c.add_argument("--no-plot", action="store_true", help="skip comparison.png")
    c.set_defaults(handler=_cmd_compare)


def _cmd_batch(args) -> int:
    from tiltmpc.batch.compare import write_comparison
    from tiltmpc.batch.runner import run_batch

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    res = run_batch(args.paths, methods, args.out, jobs=args.jobs, dask=args.dask, force=args.force,
                    plot=not args.no_plot, progress=not args.quiet)
    print(f"{len(res.rows)} results ({res.computed} computed, {res.reused} reused) in {res.wall_time_s:.1f} s "
          f"-> {Path(args.out) / 'results.csv'}")
    for r in res.failed:
        print(f"failed: {r['problem']} {r['method']}: {r['status']} {r.get('message') or ''}"[:300], file=sys.stderr)
    _print_skipped(res.rows)
    if res.dropped:
        print(f"note: dropped {len(res.dropped)} earlier result(s) whose problem's inputs have changed since "
              f"(problem, log or platform file, tiltmpc): {', '.join(res.dropped)}; rerun with their methods to "
              "recompute them", file=sys.stderr)
    out = Path(args.out)
    stale = (res.computed or res.dropped) and (out / "comparison.md").exists()
    if args.compare or stale:
        # a comparison.md left from an earlier --compare showed results that results.csv no longer has
        comp = write_comparison(out, plot=not args.no_plot)
        if not args.compare:
            if args.no_plot:
                (out / "comparison.png").unlink(missing_ok=True)
            print("note: comparison.md updated to these results (an earlier comparison had written it)",
                  file=sys.stderr)
        _print_totals(comp, args.out)
    return 1 if res.failed else 0


def _print_skipped(rows) -> None:
    """One line per skipped problem: its methods and the reason (a log not on this machine)."""
    by: dict[str, tuple[list, str]] = {}
    for r in rows:
        if r["status"] == "skipped":
            by.setdefault(r["problem"], ([], r.get("message") or ""))[0].append(r["method"])
    if by:
        n = sum(len(ms) for ms, _ in by.values())
        print(f"skipped {n} results of {len(by)} problems (not counted in any total; see README, Real logs):")
    for p, (ms, why) in by.items():
        print(f"  skipped: {p} ({', '.join(ms)}): {why}")


def _print_totals(comp, out: str | Path) -> None:
    for m, t in comp.totals.items():
        r, x = t["rms"], t["max"]
        print(f"{m} vs baseline: RMS better on {r['wins']}/{r['compared']} problems (worse on {len(r['losses'])}), "
              f"max better on {x['wins']}/{x['compared']} (worse on {len(x['losses'])}); RMS factor median "
              f"{r['median_factor']:.3g}, worst {r['worst_factor']:.3g}")
    print(f"-> {Path(out) / 'comparison.md'}")


def _cmd_compare(args) -> int:
    from tiltmpc.batch.compare import write_comparison

    _print_totals(write_comparison(args.dir, plot=not args.no_plot), args.dir)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tiltmpc", description="optimal-control motion cueing by tilt "
                                     "coordination for Stewart-platform driving simulators")
    from tiltmpc.version import __version__
    parser.add_argument("--version", action="version", version=f"tiltmpc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_solve_parser(sub)
    _add_platform_parser(sub)
    _add_run_parsers(sub)
    _add_batch_parsers(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    limit_blas_threads()          # batch workers and live runs: every matrix here is small
    try:
        return int(args.handler(args) or 0)
    except TiltMpcError as exc:
        print(f"tiltmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"tiltmpc {args.command}: interrupted" + (f": {exc}" if str(exc) else ""), file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
