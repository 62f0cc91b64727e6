"""Shared by the pose tests: a problem made from a TOML-like dict with one motion, and the free
form of both motions solved and written (each test module brings its own manoeuvre)."""
import json

import tiltmpc
from tiltmpc.problem_file import problem_from_dict


def with_motion(base: dict, motion: str, **settings):
    """``base`` (a problem as a dict) with ``[settings] motion`` and ``settings`` set."""
    d = json.loads(json.dumps(base))
    d["settings"].update(motion=motion, **settings)
    return problem_from_dict(d)


def solved_both_motions(make_problem, tmp_path_factory) -> dict:
    """motion -> (free-form Solution, folder it was written to), for tilt and tilt+translation."""
    out = {}
    for motion in ("tilt", "tilt+translation"):
        sol = tiltmpc.solve(make_problem(motion), "freeform")
        d = tmp_path_factory.mktemp(motion.replace("+", "_"))
        sol.write(d, plot=False)
        out[motion] = (sol, d)
    return out
