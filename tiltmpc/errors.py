"""Exception hierarchy of tiltmpc.

Invalid input raises one of these; algorithmic outcomes (a fit that did not
converge, a signal partly out of reach) are returned as a status instead.
Messages name the quantity, the value, the bound and the unit.
"""
from __future__ import annotations


class TiltMpcError(Exception):
    """Base class of every error tiltmpc raises on purpose."""


class ProblemError(TiltMpcError, ValueError):
    """A problem file, signal or setting is invalid (names quantity, value, expectation)."""


class SignalError(ProblemError):
    """A signal (CSV column, samples, time axis) is unusable."""


class DataMissingError(SignalError):
    """An external data file a problem names (a recorded log) is not on this machine.

    The batch records such a problem as ``skipped`` rather than failed: a bundled library of
    log problems is still usable where the logs are absent.
    """


class OutputError(TiltMpcError):
    """An output folder or file cannot be used (a file where a folder is needed, no write
    permission, a folder another batch is writing to)."""


class WorkspaceError(TiltMpcError, ValueError):
    """A pose or trajectory leaves the platform's workspace.

    Carries the leg index (1-based), the offending value and the bounds so that
    callers can report or react without parsing the message.
    """

    def __init__(self, message: str, leg: int | None = None, value: float | None = None,
                 lower: float | None = None, upper: float | None = None, time: float | None = None):
        super().__init__(message)
        self.leg = leg
        self.value = value
        self.lower = lower
        self.upper = upper
        self.time = time


class SolverError(TiltMpcError, RuntimeError):
    """A solver failed in a way that leaves no usable iterate (not a mere non-convergence)."""

    def __init__(self, message: str, status: str = "", stats: dict | None = None):
        super().__init__(message)
        self.status = status
        self.stats = stats or {}


def unknown_keys_message(table: str, unknown, valid) -> str:
    """``unknown [signal] key 'lowpas_hz' (did you mean 'lowpass_hz'?); valid keys: ...``.

    Lists every valid key of the table and suggests the closest spelling of each unknown one.
    """
    import difflib

    valid = sorted(set(valid))
    parts = []
    for k in sorted(map(str, unknown)):
        close = difflib.get_close_matches(k, valid, 1, 0.6)
        parts.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    s = "s" if len(parts) > 1 else ""
    return f"unknown {table} key{s} {', '.join(parts)}; the valid keys of {table} are: {', '.join(valid)}"
