"""tiltmpc: optimal-control motion cueing by tilt coordination for Stewart platforms.

The public API::

    problem = tiltmpc.load_problem("problems/thesis/exp1_benchmark.toml")
    solution = tiltmpc.solve(problem, method="freeform")
    solution.write("out/exp1")

Importing the package loads neither casadi, osqp nor pinocchio: each loads when its stage runs.
``solve`` holds BLAS at one thread while it runs (see :mod:`tiltmpc.blas_threads`).
"""
from tiltmpc.errors import ProblemError, SignalError, SolverError, TiltMpcError, WorkspaceError
from tiltmpc.methods.dispatch import evaluate_segments
from tiltmpc.methods.result import FitResult
from tiltmpc.metrics.cue_error import Metrics, metrics
from tiltmpc.model.cue import TiltTrajectory, cue
from tiltmpc.model.geometry import PlatformGeometry
from tiltmpc.model.platform_file import load_platform
from tiltmpc.model.trapezoid import RateProfile, Segment, segments_to_profile
from tiltmpc.problem import Limits, Problem, Settings
from tiltmpc.problem_file import load_problem
from tiltmpc.signals.csv_signal import load_csv
from tiltmpc.signals.signal import Signal
from tiltmpc.solution import Solution, solve
from tiltmpc.units import G
from tiltmpc.version import __version__

__all__ = ["G", "Metrics", "TiltTrajectory", "cue", "metrics", "ProblemError", "SignalError",
           "SolverError", "TiltMpcError", "WorkspaceError", "FitResult", "Solution", "evaluate_segments",
           "solve", "PlatformGeometry", "load_platform", "Limits", "Problem", "Settings", "load_problem",
           "Signal", "load_csv", "RateProfile", "Segment", "segments_to_profile", "__version__"]
