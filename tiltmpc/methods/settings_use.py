"""Which ``[settings]`` each method reads: a setting given for another method is said, not ignored.

A problem file's settings are shared by every method that fits it (a batch runs several), so a
setting that the method at hand does not read is no error, nor a warning on the result; but a
user who set ``lateral_weight`` for a one-channel free form, or ``max_iter`` for the MPC, saw
the default result and no word of why.  :func:`ignored_settings` names each such setting with
the methods (and problems) it applies to: ``summary.json``'s ``settings_not_used``, and a note
of ``tiltmpc solve``.
"""
from __future__ import annotations

from tiltmpc.problem import Problem, Settings

#: setting -> the methods that read it (on every problem)
READ_BY = {
    "segments": ("baseline", "nlp"),
    "nlp_target_ratio": ("nlp",),
    "final_tilt_weight": ("baseline", "nlp", "freeform"),
    "jerk_weight": ("nlp", "freeform", "mpc"),
    "max_iter": ("nlp", "freeform"),
    "mpc_horizon_s": ("mpc",),
    "mpc_rate_hz": ("mpc",),
    "mpc_preview": ("mpc",),
    "mpc_predictor": ("mpc",),
    "mpc_predictor_tau_s": ("mpc",),
    "mpc_forecast_discount_s": ("mpc",),
    "quad_nodes": (),
}
#: settings of the pose fits only (two channels or translation), read by these methods
POSE_READ_BY = {
    "lateral_weight": ("freeform", "mpc"),
    "longitudinal_weight": ("freeform", "mpc"),
    "leg_accel_jerk_caps": ("freeform", "mpc"),
}
#: read by the one-axis tilt free form but not by the pose free form
TILT_ONLY = {"final_tilt_weight": ("freeform",)}


def ignored_settings(problem: Problem, method: str) -> list[str]:
    """A line for each setting given (other than its default) that ``method`` does not read on
    ``problem``."""
    st, default = problem.settings, Settings()
    out = []
    for key in READ_BY | POSE_READ_BY:
        value = getattr(st, key)
        if value == getattr(default, key):
            continue
        why = _why_unread(key, method, problem.pose_problem)
        if why:
            out.append(f"settings.{key} = {value!r} is not used by the {method} fit: {why}")
    return out


def _why_unread(key: str, method: str, pose: bool) -> str | None:
    if key in POSE_READ_BY:
        if pose and method in POSE_READ_BY[key]:
            return None
        return "it applies to the free form and the MPC of a two-channel or translation problem"
    if pose and method in TILT_ONLY.get(key, ()):
        return "the pose free form (two channels or translation) has no end-tilt term"
    readers = READ_BY[key]
    if method in readers:
        return None
    if not readers:
        return "no method reads it any more (the NLP has no quadrature phases)"
    return f"it applies to {' and '.join(readers)}"
