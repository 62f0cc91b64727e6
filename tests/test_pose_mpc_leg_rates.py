"""The pose MPC's leg acceleration and leg-jerk caps (``[settings] leg_accel_jerk_caps``, the pose
free form's caps): the plans' exact leg accelerations against the platform's caps, the previous
behaviour without them, and what they buy after the execution stage (Ruckig in leg space)."""
import math
from dataclasses import replace

import numpy as np

import tiltmpc
from tiltmpc.methods import pose_mpc
from tiltmpc.methods.dispatch import fit
from tiltmpc.methods.mpc import preview_window
from tiltmpc.methods.pose_fit import LEG_RATE_MARGIN
from tiltmpc.methods.pose_mpc import build_pose_mpc
from tiltmpc.model.pose import COORDINATES, leg_acceleration_terms, pose_rotation
from tiltmpc.problem import Limits, Problem, Settings
from tiltmpc.signals.maneuvers import double_lane_change

FD_STEP = 1e-4      # [s] central differences of the closed-form legs: O(FD_STEP^2) + 1e-8 m/s^2 round-off


def _lane_change(caps: bool = True) -> Problem:
    """A double lane change of our own (65 km/h, 3.2 m offset, short sections), scaled 0.13, roll
    and sway.  40 Hz: two cells per 20 Hz controller period, so the sampled pose is the controller's
    exact piecewise-jerk motion (on a grid that splits periods, the execution stage's reference is
    resampled, which is another error)."""
    sig = double_lane_change(speed_kmh=65.0, offset_m=3.2, sections_m=(12.0, 26.0, 20.0, 22.0, 15.0), lead_s=0.5,
                             tail_s=1.5, rate_hz=40.0)
    sig = replace(sig, a=sig.a * 0.13)
    return Problem("lane_change", sig, limits=Limits(max_rate=math.radians(6.0), max_tilt=math.radians(18.0)),
                   settings=Settings(cue_model="rigid-body", motion="tilt+translation", leg_accel_jerk_caps=caps),
                   method="mpc")


def _leg_accels_fd(geom, coords, states, jerks) -> np.ndarray:
    """(n, 6) leg accelerations [m/s^2] at the start of each interval (state (n, nc, 3), jerk (n, nc)):
    central second differences of the closed-form leg lengths (PlatformGeometry.leg_lengths) along
    the interval's exact cubic, evaluated at s = -FD_STEP, 0, FD_STEP (the acceleration is continuous
    at a knot, so the interval's own cubic has the true L'' there)."""
    out = []
    for s in (-FD_STEP, 0.0, FD_STEP):
        q = states[..., 0] + states[..., 1] * s + states[..., 2] * s * s / 2 + jerks * s ** 3 / 6
        full = {c: q[:, coords.index(c)] if c in coords else 0 * q[:, 0] for c in COORDINATES}
        T = geom.home_translation + np.stack([full["surge"], full["sway"], 0 * full["roll"]], axis=1)
        out.append(geom.leg_lengths(T, pose_rotation(full["roll"], full["pitch"])))
    return (out[0] - 2 * out[1] + out[2]) / FD_STEP ** 2


def test_plans_keep_the_leg_acceleration_and_jerk_caps():
    pr = _lane_change()
    geom, sig = pr.platform, pr.signal
    ctrl = build_pose_mpc(pr)
    cfg, h = ctrl.config, ctrl.dt
    a_cap, j_cap = LEG_RATE_MARGIN * geom.max_leg_accel, LEG_RATE_MARGIN * geom.max_leg_jerk
    x = np.zeros((ctrl.nc, 3))
    first, plan_worst, applied = [], 0.0, [np.zeros(6)]
    for k in range(int(sig.t[-1] * cfg.rate_hz)):
        cmd = ctrl.step(x, preview_window(sig.t, sig.a, k * h, cfg))
        assert cmd.status == "solved"
        X, U = cmd.plan_states, cmd.plan_jerk
        Ldd = _leg_accels_fd(geom, ctrl.coords, X[1:-1], U[1:])          # plan knots 1..N-1
        first.append(np.abs(Ldd[0]).max())
        plan_worst = max(plan_worst, float(np.abs(Ldd).max()))
        x = cmd.next_state
        applied.append(_leg_accels_fd(geom, ctrl.coords, x[None], np.zeros((1, ctrl.nc)))[0])
    # the knot the applied jerk reaches is linearised about the last plan's: measured 2.5e-4 above
    # the shrunk cap here; the rest of the plan about a plan a step older: within the 2 % margin
    # (measured 0.397 m/s^2 against 0.4)
    assert max(first) <= a_cap * (1 + 2e-3)
    assert plan_worst <= geom.max_leg_accel
    assert max(first) > 0.97 * a_cap                                   # the cap binds on this case
    # the executed (closed-loop) motion: the mean leg jerk of every period (the free form's rows)
    A = np.array(applied)
    np.testing.assert_allclose(A[-1], np.stack(leg_acceleration_terms(
        geom, *[[x[ctrl.coords.index(c), j] if c in ctrl.coords else 0.0 for c in COORDINATES]
                for j in range(3)])), atol=1e-5)                     # FD against the analytic formula
    assert np.abs(np.diff(A, axis=0)).max() / h <= j_cap * (1 + 2e-3)


def _old_translation_washout(monkeypatch):
    """The translations' terminal weights before they had their own (the tilts' 1e-2, 1e-2, 1e-5)."""
    from tiltmpc.methods import mpc as mpc_module
    make = mpc_module.config_from_problem
    monkeypatch.setattr(mpc_module, "config_from_problem", lambda p, **kw: replace(
        make(p, **kw), w_wash_translation=1e-2, w_wash_translation_rate=1e-2, w_wash_translation_accel=1e-5))


def test_without_the_caps_the_pose_mpc_is_unchanged(monkeypatch):
    pr = _lane_change(caps=False)
    res = fit(pr, "mpc")
    # reference: A's values kept while their slopes move less than RELINEARIZE_TOL (recorded when
    # that came in: 1.2e-5 relative from the fit that sends them every step, below)
    assert math.isclose(res.metrics.rms_error_g, 0.019445139405559583, rel_tol=1e-9)
    assert math.isclose(float(np.abs(res.trajectory.sway).max()), 0.13019476107153805, rel_tol=1e-9)
    assert res.iterations == 3860
    monkeypatch.setattr(pose_mpc, "RELINEARIZE_TOL", 0.0)
    res = fit(pr, "mpc")
    # the same fit with the translations' near-rest terminal weight (10; recorded when they came
    # in, the fit otherwise as below)
    assert math.isclose(res.metrics.rms_error_g, 0.01944490059383497, rel_tol=1e-9)
    assert math.isclose(float(np.abs(res.trajectory.sway).max()), 0.13053070988197202, rel_tol=1e-9)
    assert res.iterations == 3490
    # with the tilts' terminal weights on the translations: OSQP testing convergence every
    # CHECK_TERMINATION = 10 iterations (recorded when that setting came in)
    _old_translation_washout(monkeypatch)
    res = fit(pr, "mpc")
    assert math.isclose(res.metrics.rms_error_g, 0.020124927353820567, rel_tol=1e-9)
    assert math.isclose(float(np.abs(res.trajectory.sway).max()), 0.19254447718996712, rel_tol=1e-9)
    assert res.iterations == 3840
    # with OSQP's default test interval (25): the pose MPC before it had leg acceleration rows (commit 859928f)
    monkeypatch.setattr(pose_mpc, "CHECK_TERMINATION", None)
    res = fit(pr, "mpc")
    assert math.isclose(res.metrics.rms_error_g, 0.02000817967720001, rel_tol=1e-9)
    assert math.isclose(float(np.abs(res.trajectory.sway).max()), 0.1736327976628317, rel_tol=1e-9)
    assert res.iterations == 5400
    off, on = build_pose_mpc(pr).qp, build_pose_mpc(_lane_change()).qp
    assert off.row_leg_accel is None and on.m == off.m + 12 * on.N and on.nz == off.nz


def test_leg_caps_close_the_gap_between_executed_and_fitted_error():
    got = {}
    for caps in (True, False):
        sol = tiltmpc.solve(_lane_change(caps), "mpc")
        assert sol.ok
        Ldd = leg_acceleration_terms(sol.problem.platform, *[[sol.trajectory.coordinate(c)[k] for c in COORDINATES]
                                                             for k in range(3)])
        got[caps] = (sol.metrics.rms_error_g, sol.execution.metrics.rms_error_g, float(np.abs(np.stack(Ldd)).max()))
    (fit_on, exe_on, acc_on), (fit_off, exe_off, acc_off) = got[True], got[False]
    a_max = _lane_change().platform.max_leg_accel
    # without the caps the fit asks for too much (measured 0.472 m/s^2 against 0.4: the
    # translations' near-rest terminal weight ends the sway's plans gently, so the excess is small)
    assert acc_off > 1.1 * a_max and acc_on <= a_max
    # measured: fitted 19.6 / 19.4 mg, executed 18.3 / 66.5 mg (caps on / off)
    assert abs(exe_on - fit_on) < 0.1 * (exe_off - fit_off)
    assert exe_on < 0.5 * exe_off
    assert fit_on <= 1.05 * fit_off                           # the caps cost the fit little
