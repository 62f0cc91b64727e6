"""tiltmpc: optimal-control motion cueing by tilt coordination for Stewart platforms."""
from .cue import G, Metrics, TiltTrajectory, cue, metrics
from .errors import ProblemError, SignalError, SolverError, TiltMpcError, WorkspaceError
from .fit import FitResult, evaluate_segments, solve
from .geometry import PlatformGeometry, load_platform
from .problem import Limits, Problem, Settings, load_problem
from .signals import Signal, load_csv
from .trapezoid import RateProfile, Segment, segments_to_profile

__version__ = "0.1.0"

__all__ = ["G", "Metrics", "TiltTrajectory", "cue", "metrics", "ProblemError", "SignalError",
           "SolverError", "TiltMpcError", "WorkspaceError", "FitResult", "evaluate_segments", "solve",
           "PlatformGeometry", "load_platform", "Limits", "Problem", "Settings", "load_problem",
           "Signal", "load_csv", "RateProfile", "Segment", "segments_to_profile", "__version__"]
