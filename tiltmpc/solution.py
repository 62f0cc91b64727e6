"""``solve``: fit a problem with one method, then run the execution stage; the public entry point.

A :class:`Solution` is the method's :class:`~tiltmpc.methods.result.FitResult` with its
execution stage attached (Ruckig-limited setpoints, the executed motion and its error, leg
forces) and the problem it solves, so that ``solution.write(out_dir)`` writes the CLI's files.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from tiltmpc.blas_threads import one_blas_thread
from tiltmpc.io.files import write_solution
from tiltmpc.methods.dispatch import fit
from tiltmpc.methods.result import FitResult
from tiltmpc.platform.execution import Execution, attach
from tiltmpc.problem import Problem


@dataclass(frozen=True)
class Solution(FitResult):
    """A fit result with its execution stage and the problem it solves (``None`` only when built
    by hand); ``status`` and ``warnings`` are those after the execution stage."""

    problem: Problem | None = None
    execution: Execution | None = None   # setpoints and the executed motion
    setpoints_error: str | None = None   # why there are no setpoints (the trajectory leaves the stroke)

    def summary_keys(self) -> dict:
        d = super().summary_keys()
        if self.setpoints_error is not None:
            d["setpoints_error"] = self.setpoints_error
        return d

    def write(self, out_dir: str | Path, plot: bool = True) -> dict:
        """Write trajectory.csv, setpoints.csv, executed.csv, plot.png (``plot``), summary.json and
        manifest.json into ``out_dir``; return the summary."""
        return write_solution(self, self.problem, out_dir, plot=plot)


def solve(problem: Problem, method: str | None = None, execute: bool = True) -> Solution:
    """Fit ``problem`` with ``method`` (default: the problem's); with ``execute`` attach the
    execution stage (:func:`tiltmpc.platform.execution.attach`), which may set the status to
    ``violates_limits`` when the executed motion would overload a leg."""
    result = fit(problem, method)                 # fit holds BLAS at one thread itself
    own = {f.name: getattr(result, f.name) for f in fields(FitResult)}
    if not execute:
        return Solution(**own, problem=problem)
    with one_blas_thread():
        stage = attach(result, problem)
    own.update(status=stage.status, warnings=stage.warnings)
    return Solution(**own, problem=problem, execution=stage.execution, setpoints_error=stage.setpoints_error)
