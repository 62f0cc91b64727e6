"""The ``tiltmpc`` command (composition root: the only tiltmpc module that may import drivers).

Subcommands register themselves in :func:`build_parser`; each handler returns an exit code.
Errors of tiltmpc (bad input) print one clear line and exit 2, never a traceback.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .errors import TiltMpcError
from .problem import METHODS


def _add_solve_parser(sub) -> None:
    p = sub.add_parser("solve", help="fit a tilt trajectory to one problem or an ad hoc CSV signal")
    p.add_argument("problem", nargs="?", help="problem TOML file")
    p.add_argument("--method", choices=METHODS, default=None, help="fit method (default: the problem's)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--signal", help="ad hoc: CSV file with the acceleration")
    p.add_argument("--column", help="ad hoc: acceleration column name")
    p.add_argument("--unit", default="g", help="ad hoc: unit of the column, g or m/s2 (default g)")
    p.add_argument("--time-column", help="ad hoc: time column name [s] (default: t/time, else 100 Hz)")
    p.add_argument("--scale", type=float, default=1.0, help="ad hoc: scale factor of the signal")
    p.add_argument("--lowpass-hz", type=float, default=None, help="ad hoc: Butterworth low-pass cutoff")
    p.add_argument("--max-rate-deg", type=float, default=3.0, help="ad hoc: tilt-rate cap [deg/s]")
    p.add_argument("--max-accel-deg", type=float, default=100.0, help="ad hoc: angular-acceleration cap [deg/s^2]")
    p.add_argument("--max-tilt-deg", type=float, default=20.0, help="ad hoc: tilt cap [deg]")
    p.add_argument("--platform", default=None, help="ad hoc: platform name or TOML (default thesis_6upu)")
    p.add_argument("--axis", default="roll", choices=("roll", "pitch"), help="ad hoc: tilt axis")
    p.add_argument("--no-plot", action="store_true", help="skip plot.png")
    p.set_defaults(handler=_cmd_solve)


def _adhoc_problem(args):
    from .errors import ProblemError
    from .geometry import load_platform
    from .problem import Limits, Problem
    from .signals import load_csv

    if not args.signal or not args.column:
        raise ProblemError("give a PROBLEM.toml, or --signal FILE.csv together with --column NAME")
    for name, v in (("--max-rate-deg", args.max_rate_deg), ("--max-accel-deg", args.max_accel_deg),
                    ("--max-tilt-deg", args.max_tilt_deg)):
        if not v > 0:
            raise ProblemError(f"{name} = {v} must be > 0 (a cap is a magnitude)")
    sig = load_csv(args.signal, args.column, args.unit, args.time_column)
    if args.lowpass_hz:
        sig = sig.lowpassed(args.lowpass_hz)
    if args.scale != 1.0:
        sig = sig.scaled(args.scale)
    limits = Limits(max_rate=math.radians(args.max_rate_deg), max_accel=math.radians(args.max_accel_deg),
                    max_tilt=math.radians(args.max_tilt_deg))
    return Problem(name=Path(args.signal).stem, signal=sig, limits=limits,
                   platform=load_platform(args.platform), axis=args.axis, method=args.method or "nlp",
                   provenance=sig.provenance)


def _cmd_solve(args) -> int:
    from .fit import solve
    from .problem import load_problem
    from .report import write_solution

    if args.problem:
        given = [f for f, v in (("--signal", args.signal), ("--column", args.column),
                                ("--time-column", args.time_column), ("--lowpass-hz", args.lowpass_hz),
                                ("--platform", args.platform)) if v is not None]
        given += [f for f, v, d in (("--scale", args.scale, 1.0), ("--max-rate-deg", args.max_rate_deg, 3.0),
                                    ("--max-accel-deg", args.max_accel_deg, 100.0),
                                    ("--max-tilt-deg", args.max_tilt_deg, 20.0), ("--unit", args.unit, "g"),
                                    ("--axis", args.axis, "roll")) if v != d]
        if given:
            from .errors import ProblemError
            raise ProblemError(f"{', '.join(given)} only apply to an ad hoc --signal; a problem file sets "
                               "these in its TOML")
    problem = load_problem(args.problem) if args.problem else _adhoc_problem(args)
    result = solve(problem, args.method)
    summary = write_solution(result, problem, args.out, plot=not args.no_plot)
    print(f"{problem.name}: {result.method} {result.status}  RMS {summary['rms_error_g']:.3e} g  "
          f"max {summary['max_abs_error_g']:.3e} g  ({result.solve_time_s:.3f} s) -> {args.out}")
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return 0 if result.ok else 1


def _add_platform_parser(sub) -> None:
    p = sub.add_parser("platform", help="workspace report of a platform: leg limits, reachable tilt, leg force")
    p.add_argument("platform", nargs="?", default=None, help="platform name or TOML (default thesis_6upu)")
    p.add_argument("--out", default=".", help="directory for reachable_tilt.png and platform.json (default .)")
    p.add_argument("--directions", type=int, default=72, help="tilt-axis directions to scan (default 72)")
    p.add_argument("--no-plot", action="store_true", help="skip reachable_tilt.png")
    p.set_defaults(handler=_cmd_platform)


def _cmd_platform(args) -> int:
    import json

    from .errors import ProblemError
    from .geometry import load_platform
    from .kinematics import workspace_summary

    if not 4 <= args.directions <= 3600:
        raise ProblemError(f"--directions = {args.directions} must lie in [4, 3600]")
    geom = load_platform(args.platform)
    s = workspace_summary(geom, args.directions)
    print(f"platform {s['platform']}")
    print(f"  home leg length      {s['home_leg_length_m']:.4f} m")
    print(f"  leg length limits    [{s['leg_min_m']:.4f}, {s['leg_max_m']:.4f}] m (stroke {geom.stroke:.3f} m)")
    print(f"  max roll             +-{math.degrees(s['max_roll_rad']):.2f} deg")
    print(f"  max pitch            +-{math.degrees(s['max_pitch_rad']):.2f} deg")
    print(f"  max tilt, any axis   {math.degrees(s['max_tilt_any_direction_rad']):.2f} deg")
    print(f"  static leg force     {s['static_leg_force_n']:.1f} N (payload {geom.payload_mass:g} kg at home)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in s.items()}
    (out / "platform.json").write_text(json.dumps(data, indent=2) + "\n")
    if not args.no_plot:
        from .report import plot_reachable_tilt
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
    p.add_argument("--cue-model", choices=("physical", "eq4"), default="physical",
                   help="fit for what a head accelerometer measures (physical) or thesis Eq. 4 as written")
    p.add_argument("--seed", type=int, default=0, help="virtual accelerometer noise seed")
    p.add_argument("--preview", default=None, help="live MPC (--method mpc) preview: full, none or seconds "
                   "(default: the problem's settings.mpc_preview)")
    p.set_defaults(handler=lambda a: __import__("drivers.run", fromlist=["run_command"]).run_command(
        a.problem, a.out, port=a.port, virtual=a.virtual, yes=a.yes, cue_model=a.cue_model,
        method=a.method, seed=a.seed, preview=a.preview, firmware=a.firmware))
    v = sub.add_parser("virtual-platform", help="start the virtual platform alone (prints its device path)")
    from drivers.virtual import add_arguments, run_from_args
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
    from .batch import run_batch, write_comparison

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    res = run_batch(args.paths, methods, args.out, jobs=args.jobs, dask=args.dask, force=args.force,
                    plot=not args.no_plot, progress=not args.quiet)
    print(f"{len(res.rows)} results ({res.computed} computed, {res.reused} reused) in {res.wall_time_s:.1f} s "
          f"-> {Path(args.out) / 'results.csv'}")
    for r in res.failed:
        print(f"failed: {r['problem']} {r['method']}: {r['status']} {r.get('message') or ''}"[:300], file=sys.stderr)
    if args.compare:
        _print_totals(write_comparison(args.out, plot=not args.no_plot), args.out)
    return 1 if res.failed else 0


def _print_totals(comp, out) -> None:
    for m, t in comp.totals.items():
        print(f"{m} vs baseline: better on {t['wins']}/{t['compared']} problems, worse on {len(t['losses'])}, "
              f"median RMS factor {t['median_factor']:.2f}")
    print(f"-> {Path(out) / 'comparison.md'}")


def _cmd_compare(args) -> int:
    from .batch import write_comparison

    _print_totals(write_comparison(args.dir, plot=not args.no_plot), args.dir)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tiltmpc", description=__doc__.splitlines()[0])
    from . import __version__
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
    try:
        return int(args.handler(args) or 0)
    except TiltMpcError as exc:
        print(f"tiltmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
