"""Platform kinematics with Pinocchio (the only module that imports pinocchio).

Two models of the same :class:`~tiltmpc.model.geometry.PlatformGeometry`:

* the **free-flyer model** (:func:`build_model`): the top plate is a free-flyer body with six
  anchor frames ``top_anchor_1..6`` (at p_i in the plate frame) and a ``head`` frame at
  ``(0, 0, head_height)``.  Inverse kinematics reads the anchor frames, leg rates come from
  their frame Jacobians (LOCAL_WORLD_ALIGNED), forward kinematics is Newton on the six
  lengths with ``pin.integrate``.
* the **closed-chain model** (:func:`build_closed_chain`): the plate plus six legs, each a
  universal joint (revolute x, revolute y) at its base anchor and a prismatic joint whose
  coordinate *is* the leg length; each leg tip is tied to its plate anchor by a
  ``PointAnchorConstraintModel``.  It validates the first model in tests and gives the static
  actuator forces of the payload (:func:`static_leg_forces`).

Maths (closed form, shared with :mod:`tiltmpc.model.geometry`)::

    l_i = t + R p_i - b_i,   L_i = |l_i|,   u_i = l_i / L_i
    dL_i/dt = u_i . v + ((R p_i) x u_i) . omega        (v, omega in the base frame)

Frames: base frame at the centre of the base anchor plane (z up); the plate frame at the
centre A of the top anchor plane; twists are given in the base ("world") frame and converted
to the free-flyer's LOCAL velocity here.  The payload's centre of mass is taken at A (the
static leg forces at home do not depend on its height; off home they do, slightly).

``PlatformModel`` holds a Pinocchio ``Data`` (scratch memory): one model per thread.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
import pinocchio as pin

from tiltmpc.model.cue import G
from tiltmpc.errors import ProblemError, SolverError, WorkspaceError
from tiltmpc.model.geometry import MAX_CONDITION, PlatformGeometry, check_stroke, tilt_rotation

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_I3 = np.eye(3)


@dataclass(frozen=True)
class PlatformModel:
    """Free-flyer Pinocchio model of the top plate (``data`` is scratch memory)."""

    geometry: PlatformGeometry
    model: object            # pin.Model
    data: object             # pin.Data (mutable scratch)
    anchor_frames: tuple     # six frame ids, top_anchor_1..6
    head_frame: int
    base_anchors: np.ndarray  # (6, 3) [m] in the base frame
    top_anchors: np.ndarray   # (6, 3) [m] in the plate frame


@dataclass(frozen=True)
class FKResult:
    translation: np.ndarray  # (3,) [m] plate centre A in the base frame
    rotation: np.ndarray     # (3, 3) plate-to-base rotation
    iterations: int
    residual_m: float        # max |L(pose) - L_target| [m]


@dataclass(frozen=True)
class WorkspaceReport:
    """Margins of one pose that passed :func:`check_workspace`."""

    lengths: np.ndarray          # (6,) [m]
    base_cone_angles: np.ndarray  # (6,) [rad] leg vs base normal
    top_cone_angles: np.ndarray   # (6,) [rad] leg vs plate normal
    condition: float              # scaled leg-Jacobian condition number [-]


# -- model building ---------------------------------------------------------------------------
def _payload_inertia(geometry: PlatformGeometry):
    """The payload as one rigid body: mass at the plate centre A, principal moments along the plate axes."""
    return pin.Inertia(geometry.payload_mass, np.zeros(3), np.diag(np.asarray(geometry.payload_inertia, float)))


def _configuration(translation: ArrayLike, rotation: ArrayLike) -> np.ndarray:
    R = np.asarray(rotation, float)
    if R.shape != (3, 3):
        raise ProblemError(f"rotation must be a 3x3 rotation matrix; got shape {R.shape}")
    err = float(np.max(np.abs(R.T @ R - _I3)))
    if not err <= 1e-9:
        raise ProblemError(f"rotation is not orthonormal: max |R^T R - I| = {err:.3g} > 1e-9")
    t = np.asarray(translation, float).reshape(3)
    return pin.SE3ToXYZQUAT(pin.SE3(R, t))


@functools.lru_cache(maxsize=16)
def build_model(geometry: PlatformGeometry) -> PlatformModel:
    """Free-flyer model of ``geometry`` (cached per geometry); raises ProblemError if it cannot work at home."""
    model = pin.Model()
    model.name = geometry.name
    model.gravity = pin.Motion(np.array([0.0, 0.0, -G, 0.0, 0.0, 0.0]))
    jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "plate")
    model.appendBodyToJoint(jid, _payload_inertia(geometry), pin.SE3.Identity())
    fid_plate = model.addFrame(pin.Frame("plate_body", jid, 0, pin.SE3.Identity(), pin.FrameType.BODY))
    anchors = []
    for i, p in enumerate(geometry.top_anchors):
        anchors.append(model.addFrame(pin.Frame(f"top_anchor_{i + 1}", jid, fid_plate,
                                                pin.SE3(np.eye(3), p), pin.FrameType.OP_FRAME)))
    head = model.addFrame(pin.Frame("head", jid, fid_plate, pin.SE3(np.eye(3), np.array([0, 0, geometry.head_height])),
                                    pin.FrameType.OP_FRAME))
    pm = PlatformModel(geometry, model, model.createData(), tuple(anchors), head,
                       np.array(geometry.base_anchors), np.array(geometry.top_anchors))
    # a platform that cannot work even at home is a bad geometry, not a bad pose
    try:
        check_workspace(pm, geometry.home_translation, np.eye(3))
    except WorkspaceError as exc:
        raise ProblemError(f"platform {geometry.name!r} cannot assemble at home: {exc}") from None
    return pm


# -- inverse kinematics -----------------------------------------------------------------------
def _anchor_positions(pm: PlatformModel, q) -> np.ndarray:
    pin.framesForwardKinematics(pm.model, pm.data, q)
    return np.array([pm.data.oMf[f].translation for f in pm.anchor_frames])


def inverse_kinematics(pm: PlatformModel, translation: ArrayLike, rotation: ArrayLike) -> np.ndarray:
    """(6,) leg lengths [m] of one pose, through the Pinocchio anchor frames."""
    q = _configuration(translation, rotation)
    return np.linalg.norm(_anchor_positions(pm, q) - pm.base_anchors, axis=1)


def inverse_kinematics_batch(pm: PlatformModel, translations: ArrayLike, rotations: ArrayLike) -> np.ndarray:
    """(N, 6) leg lengths of N poses (vectorised closed form, held equal to Pinocchio in tests)."""
    t = np.asarray(translations, float)
    R = np.asarray(rotations, float)
    if t.ndim != 2 or t.shape[1] != 3 or R.shape != (t.shape[0], 3, 3):
        raise ProblemError(f"expected translations (N, 3) and rotations (N, 3, 3); got {t.shape} and {R.shape}")
    return pm.geometry.leg_lengths(t, R)


def leg_jacobian(pm: PlatformModel, translation: ArrayLike, rotation: ArrayLike) -> np.ndarray:
    """(6, 6) d L / d (v_world, omega_world) from the frame Jacobians (rows = legs)."""
    q = _configuration(translation, rotation)
    return _leg_jacobian_local(pm, q) @ _world_to_local(q)


def _leg_jacobian_local(pm: PlatformModel, q) -> np.ndarray:
    """(6, 6) d L / d v_local (free-flyer LOCAL velocity), frames already placed by q."""
    return _anchors_and_jacobian(pm, q)[1]


def _anchors_and_jacobian(pm: PlatformModel, q) -> tuple[np.ndarray, np.ndarray]:
    """(leg lengths (6,), d L / d v_local (6, 6)) at q: anchor frame placements and frame Jacobians."""
    pin.computeJointJacobians(pm.model, pm.data, q)
    pin.updateFramePlacements(pm.model, pm.data)
    oMf = pm.data.oMf
    l = np.array([oMf[f].translation for f in pm.anchor_frames]) - pm.base_anchors
    L = np.sqrt((l * l).sum(axis=1))
    Jf = np.array([pin.getFrameJacobian(pm.model, pm.data, f, LWA)[:3] for f in pm.anchor_frames])
    return L, ((l / L[:, None])[:, :, None] * Jf).sum(axis=1)


def _leg_jacobian_local_closed(top_anchors, R: ArrayLike, u) -> np.ndarray:
    """Closed-form twin of :func:`_leg_jacobian_local` (held equal in tests): the anchor moves by
    R (v_l + w_l x p_i), so dL_i/dv_l = (R^T u_i)^T and dL_i/dw_l = (p_i x R^T u_i)^T."""
    ul = u @ R                                          # rows R^T u_i
    p = top_anchors
    pxu = np.empty_like(ul)                             # p_i x (R^T u_i), written out (np.cross is slow)
    pxu[:, 0] = p[:, 1] * ul[:, 2] - p[:, 2] * ul[:, 1]
    pxu[:, 1] = p[:, 2] * ul[:, 0] - p[:, 0] * ul[:, 2]
    pxu[:, 2] = p[:, 0] * ul[:, 1] - p[:, 1] * ul[:, 0]
    return np.hstack([ul, pxu])


def _world_to_local(q) -> np.ndarray:
    """(6, 6) map (v_world, omega_world) -> free-flyer LOCAL velocity (R^T v, R^T omega)."""
    R = pin.XYZQUATToSE3(q).rotation
    T = np.zeros((6, 6))
    T[:3, :3] = R.T
    T[3:, 3:] = R.T
    return T


def leg_velocities(pm: PlatformModel, translation: ArrayLike, rotation: ArrayLike, v_world: ArrayLike, omega_world: ArrayLike) -> np.ndarray:
    """(6,) leg rates [m/s] for the plate centre velocity v and angular velocity omega (base frame)."""
    return leg_jacobian(pm, translation, rotation) @ np.concatenate([np.asarray(v_world, float).reshape(3),
                                                                     np.asarray(omega_world, float).reshape(3)])


def leg_velocities_batch(pm: PlatformModel, translations: ArrayLike, rotations: ArrayLike, v_world: ArrayLike, omega_world: ArrayLike) -> np.ndarray:
    """(N, 6) leg rates along a trajectory: L_dot_i = u_i.v + ((R p_i) x u_i).omega (closed form)."""
    g = pm.geometry
    t = np.asarray(translations, float)
    R = np.asarray(rotations, float)
    rp = np.einsum("njk,ik->nij", R, g.top_anchors)
    l = t[:, None, :] + rp - g.base_anchors
    u = l / np.linalg.norm(l, axis=-1, keepdims=True)
    v = np.asarray(v_world, float)[:, None, :]
    w = np.asarray(omega_world, float)[:, None, :]
    return np.sum(u * v, axis=-1) + np.sum(np.cross(rp, u) * w, axis=-1)


def legs_along(pm: PlatformModel, translations: ArrayLike, rotations: ArrayLike, v_world: ArrayLike, omega_world: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(lengths (N, 6) [m], rates (N, 6) [m/s]) along N poses: the execution stage's path.

    Per pose one Pinocchio frame pass (``framesForwardKinematics``) places the six anchor frames
    o_i; L_i = |o_i - b_i|.  The rates are the anchor frames' LOCAL_WORLD_ALIGNED velocity
    projected on the legs, written out for all poses at once::

        dL_i/dt = u_i . (v + omega x (o_i - t)),   u_i = (o_i - b_i) / L_i

    (the frame Jacobian of a free-flyer frame; held equal to ``pin.getFrameJacobian`` in tests).
    :meth:`PlatformGeometry.leg_lengths` and :func:`leg_velocities_batch` are the closed-form twins."""
    t = np.asarray(translations, float)
    R = np.asarray(rotations, float)
    model, data, frames = pm.model, pm.data, pm.anchor_frames
    o = np.empty((len(t), 6, 3))
    for k in range(len(t)):
        pin.framesForwardKinematics(model, data, pin.SE3ToXYZQUAT(pin.SE3(R[k], t[k])))
        placed = data.oMf.tolist()          # one conversion, then plain attribute reads
        o[k] = [placed[f].translation for f in frames]
    l = o - pm.base_anchors
    L = np.sqrt(np.einsum("nij,nij->ni", l, l))
    v = np.asarray(v_world, float)[:, None, :] + np.cross(np.asarray(omega_world, float)[:, None, :],
                                                           o - t[:, None, :])
    return L, np.einsum("nij,nij->ni", l, v) / L


def leg_forces_along(pm: PlatformModel, translations: ArrayLike, rotations: ArrayLike, v_local, a_local) -> np.ndarray:
    """(N, 6) actuator forces [N] (positive pushes the plate out) carrying the payload along a motion.

    Per pose, Pinocchio's inverse dynamics of the free-flyer plate (payload mass and inertia, COM at
    the plate centre) gives the wrench tau the legs must apply (LOCAL frame); the legs apply
    J_local^T f, so f = J_local^-T tau.  ``v_local`` / ``a_local`` (N, 6) are the free-flyer's
    LOCAL velocity and spatial acceleration.  At rest at home: m g / 6 / cos(cone) per leg.
    """
    t = np.asarray(translations, float)
    R = np.asarray(rotations, float)
    f = np.empty((len(t), 6))
    for k in range(len(t)):
        q = pin.SE3ToXYZQUAT(pin.SE3(R[k], t[k]))
        tau = pin.rnea(pm.model, pm.data, q, v_local[k], a_local[k])
        f[k] = np.linalg.solve(_leg_jacobian_local(pm, q).T, tau)
    return f


# -- forward kinematics -----------------------------------------------------------------------
def forward_kinematics(pm: PlatformModel, lengths: ArrayLike, guess=None, tol: float = 1e-12,
                       max_iter: int = 20) -> FKResult:
    """Pose from six leg lengths by Newton on L(q) = L_target (``guess`` = (translation, rotation)).

    Each step solves J dq = -(L(q) - L) with J = d L / d v_local (closed form, equal to the
    Pinocchio frame Jacobians) and moves q on SE(3) by pin.integrate.
    Raises SolverError with the residual if it has not converged after ``max_iter`` steps.
    """
    L = np.asarray(lengths, float).reshape(-1)
    if L.shape != (6,) or not np.all(np.isfinite(L)) or np.any(L <= 0):
        raise ProblemError(f"forward kinematics needs six positive finite leg lengths [m]; got {L!r}")
    t0, R0 = guess if guess is not None else (pm.geometry.home_translation, np.eye(3))
    q = _configuration(t0, R0)
    res = np.inf
    for it in range(max_iter + 1):
        M = pin.XYZQUATToSE3(q)
        R, t = M.rotation, M.translation
        rp = pm.top_anchors @ R.T                      # R p_i
        l = t + rp - pm.base_anchors
        Ln = np.linalg.norm(l, axis=1)
        r = Ln - L
        res = float(np.max(np.abs(r)))
        if res <= tol:
            return FKResult(np.array(t), np.array(R), it, res)
        if it == max_iter:
            break
        J = _leg_jacobian_local_closed(pm.top_anchors, R, l / Ln[:, None])
        try:
            dq = np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            dq = np.full(6, np.inf)
        if not np.all(np.isfinite(dq)) or np.max(np.abs(dq)) > 1.0:   # a 1 m / 1 rad Newton step
            cond = np.linalg.cond(J)
            if cond > 1e12:
                raise SolverError(f"forward kinematics hit a singular leg Jacobian (cond {cond:.3g}) "
                                  f"at iteration {it} for lengths {np.round(L, 6).tolist()} m",
                                  status="singular", stats={"iterations": it, "residual_m": res})
        q = pin.integrate(pm.model, q, -dq)
    raise SolverError(f"forward kinematics did not converge: residual {res:.3g} m > tol {tol:.3g} m after "
                      f"{max_iter} iterations for lengths {np.round(L, 6).tolist()} m",
                      status="max_iter", stats={"iterations": max_iter, "residual_m": res})


# -- workspace --------------------------------------------------------------------------------
def cone_angles(pm: PlatformModel, translation: ArrayLike, rotation: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(base, top) joint cone angles [rad]: each leg against the base normal and the plate normal
    (:meth:`PlatformGeometry.cone_angles`, closed form)."""
    return pm.geometry.cone_angles(translation, rotation)


def scaled_condition(pm: PlatformModel, translation: ArrayLike, rotation: ArrayLike) -> float:
    """Condition number of [J_v, J_omega / r_top]: the leg Jacobian made unit-free by the top radius."""
    J = leg_jacobian(pm, translation, rotation).copy()
    J[:, 3:] /= pm.geometry.top_radius
    return float(np.linalg.cond(J))


def check_workspace(pm: PlatformModel, translation: ArrayLike, rotation: ArrayLike, max_condition: float = MAX_CONDITION) -> WorkspaceReport:
    """Raise WorkspaceError (leg, value, bounds) if the pose leaves the stroke, the joint cones or
    the well-conditioned region; otherwise return its margins."""
    g = pm.geometry
    L = inverse_kinematics(pm, translation, rotation)
    check_stroke(L, g)
    base, top = cone_angles(pm, translation, rotation)
    for name, ang in (("base", base), ("top", top)):
        i = int(np.argmax(ang))
        if ang[i] > g.max_cone_angle:
            raise WorkspaceError(f"leg {i + 1} {name} joint cone angle {math.degrees(ang[i]):.2f} deg exceeds "
                                 f"max_cone_angle {math.degrees(g.max_cone_angle):.2f} deg", leg=i + 1,
                                 value=float(ang[i]), lower=0.0, upper=g.max_cone_angle)
    cond = scaled_condition(pm, translation, rotation)
    if not cond <= max_condition:
        raise WorkspaceError(f"leg Jacobian condition number {cond:.4g} exceeds {max_condition:.4g} "
                             "(near a singular pose)", value=cond, lower=1.0, upper=max_condition)
    return WorkspaceReport(L, base, top, cond)


def in_workspace(pm: PlatformModel, translation: ArrayLike, rotation: ArrayLike, max_condition: float = MAX_CONDITION) -> bool:
    try:
        check_workspace(pm, translation, rotation, max_condition)
    except WorkspaceError:
        return False
    return True


def axis_rotation(direction: float, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about the horizontal axis at azimuth ``direction`` (rad from +x)."""
    n = np.array([math.cos(direction), math.sin(direction), 0.0])
    return pin.exp3(n * angle)


def reachable_tilt(pm: PlatformModel, directions: ArrayLike, max_angle: float = math.radians(60), tol: float = 1e-6) -> np.ndarray:
    """Largest tilt [rad] about the plate centre at home height, about each horizontal axis in
    ``directions`` [rad from +x], inside the whole workspace (stroke, cones, conditioning).
    Bisection, assuming the reachable set is star-shaped around home along each axis."""
    t = pm.geometry.home_translation
    out = []
    for d in np.atleast_1d(np.asarray(directions, float)):
        lo, hi = 0.0, max_angle
        if in_workspace(pm, t, axis_rotation(d, hi)):
            out.append(hi)
            continue
        while hi - lo > tol:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if in_workspace(pm, t, axis_rotation(d, mid)) else (lo, mid)
        out.append(lo)
    return np.array(out)


def tilt_poses(geometry: PlatformGeometry, theta: ArrayLike, axis: str = "roll") -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) translations and (N, 3, 3) rotations of pure tilts about the plate centre at home."""
    R = tilt_rotation(np.atleast_1d(np.asarray(theta, float)), axis)
    return np.broadcast_to(geometry.home_translation, (R.shape[0], 3)).copy(), R


# -- head accelerometer -----------------------------------------------------------------------
def head_specific_force(pm: PlatformModel, translation: ArrayLike, rotation: ArrayLike, v_world: ArrayLike, omega_world: ArrayLike,
                        a_world, alpha_world) -> np.ndarray:
    """(3,) specific force [m/s^2] an accelerometer at the head point measures, in the plate (seat)
    frame: f = R^T (a_head - g_vec), g_vec = (0, 0, -g).

    Inputs are the plate centre's velocity and classical acceleration and the plate's angular
    velocity and acceleration, all in the base frame.  For a pure roll theta about A this gives
    f_y = g sin(theta) - h theta'' (h = head_height; compare the sign of r in tiltmpc.model.cue).
    """
    q = _configuration(translation, rotation)
    R = np.asarray(rotation, float)
    v_l = R.T @ np.asarray(v_world, float)
    w_l = R.T @ np.asarray(omega_world, float)
    # free-flyer acceleration is the spatial one in LOCAL: dv = a_classical - omega x v
    dv_l = R.T @ np.asarray(a_world, float) - np.cross(w_l, v_l)
    dw_l = R.T @ np.asarray(alpha_world, float)
    pin.forwardKinematics(pm.model, pm.data, q, np.concatenate([v_l, w_l]), np.concatenate([dv_l, dw_l]))
    pin.updateFramePlacements(pm.model, pm.data)
    a_head = pin.getFrameClassicalAcceleration(pm.model, pm.data, pm.head_frame, pin.ReferenceFrame.LOCAL).linear
    # the head frame is aligned with the plate, so LOCAL is the seat frame
    return np.array(a_head) + R.T @ np.array([0.0, 0.0, G])


# -- closed-chain model -----------------------------------------------------------------------
@dataclass(frozen=True)
class ClosedChainModel:
    """Plate + six universal-prismatic legs closed on the plate by point-anchor constraints."""

    geometry: PlatformGeometry
    model: object
    data: object
    constraints: tuple        # six pin.PointAnchorConstraintModel
    constraint_datas: tuple
    leg_q_index: tuple        # per leg: (idx_rx, idx_ry, idx_prismatic) in q
    leg_v_index: tuple        # per leg: same in v
    prismatic_v_index: tuple  # v index of each prismatic joint


def _frame_along(u) -> np.ndarray:
    """A rotation whose z axis is the unit vector u."""
    z = u / np.linalg.norm(u)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


@functools.lru_cache(maxsize=8)
def build_closed_chain(geometry: PlatformGeometry) -> ClosedChainModel:
    """Closed-chain model: leg i = RX, RY at b_i (axes of a frame whose z is the home leg), then a
    prismatic joint along the leg whose coordinate is the leg length L_i; massless legs."""
    model = pin.Model()
    model.gravity = pin.Motion(np.array([0.0, 0.0, -G, 0.0, 0.0, 0.0]))
    plate = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "plate")
    model.appendBodyToJoint(plate, _payload_inertia(geometry), pin.SE3.Identity())
    home_l = geometry.leg_vectors(geometry.home_translation, np.eye(3))
    cms, qi, vi, pv = [], [], [], []
    for i, (b, p) in enumerate(zip(geometry.base_anchors, geometry.top_anchors)):
        j1 = model.addJoint(0, pin.JointModelRX(), pin.SE3(_frame_along(home_l[i]), b), f"leg{i + 1}_rx")
        j2 = model.addJoint(j1, pin.JointModelRY(), pin.SE3.Identity(), f"leg{i + 1}_ry")
        j3 = model.addJoint(j2, pin.JointModelPZ(), pin.SE3.Identity(), f"leg{i + 1}_pz")
        cms.append(pin.PointAnchorConstraintModel(model, j3, pin.SE3.Identity(), plate, pin.SE3(np.eye(3), p)))
        js = [model.joints[j] for j in (j1, j2, j3)]
        qi.append(tuple(j.idx_q for j in js))
        vi.append(tuple(j.idx_v for j in js))
        pv.append(js[2].idx_v)
    return ClosedChainModel(geometry, model, model.createData(), tuple(cms),
                            tuple(c.createData() for c in cms), tuple(qi), tuple(vi), tuple(pv))


def _constraint_residual(cc: ClosedChainModel, q) -> tuple[np.ndarray, np.ndarray]:
    pin.forwardKinematics(cc.model, cc.data, q)
    pin.computeJointJacobians(cc.model, cc.data, q)
    errs, jacs = [], []
    for c, cd in zip(cc.constraints, cc.constraint_datas):
        c.calc(cc.model, cc.data, cd)
        errs.append(np.array(cd.constraint_position_error))
        jacs.append(pin.getConstraintJacobian(cc.model, cc.data, c, cd))
    return np.concatenate(errs), np.vstack(jacs)


def assemble_closed_chain(cc: ClosedChainModel, translation: ArrayLike, rotation: ArrayLike, tol: float = 1e-13,
                          max_iter: int = 30) -> np.ndarray:
    """Closed-chain configuration q with the plate at the pose: Newton on the 18 leg coordinates
    so that all six point-anchor constraints hold (the plate coordinates stay fixed)."""
    g = cc.geometry
    q = pin.neutral(cc.model)
    q[:7] = _configuration(translation, rotation)
    leg_q = [k for trip in cc.leg_q_index for k in trip]
    leg_v = [k for trip in cc.leg_v_index for k in trip]
    for i in range(6):
        q[cc.leg_q_index[i][2]] = g.home_length
    err = np.inf
    for it in range(max_iter):
        e, J = _constraint_residual(cc, q)
        err = float(np.max(np.abs(e)))
        if err <= tol:
            return q
        q[leg_q] -= np.linalg.lstsq(J[:, leg_v], e, rcond=None)[0]   # joints are all 1-dof, q and v align
    raise SolverError(f"closed-chain assembly did not converge: constraint error {err:.3g} m after "
                      f"{max_iter} iterations", status="max_iter", stats={"residual_m": err})


def closed_chain_leg_lengths(cc: ClosedChainModel, translation: ArrayLike, rotation: ArrayLike) -> np.ndarray:
    """(6,) leg lengths [m] read from the prismatic coordinates of the assembled closed chain."""
    q = assemble_closed_chain(cc, translation, rotation)
    return np.array([q[trip[2]] for trip in cc.leg_q_index])


def static_leg_forces(geometry: PlatformGeometry, translation: ArrayLike | None = None, rotation: ArrayLike | None = None) -> np.ndarray:
    """(6,) static actuator forces [N] (positive = pushing the plate up/out) holding the payload.

    From the closed chain: g(q) = S^T tau + J_c^T lambda (24 equations: 6 actuator forces tau and
    18 constraint forces lambda), with g(q) Pinocchio's generalised gravity and J_c the
    point-anchor constraint Jacobian.  The payload's centre of mass is at the plate centre.
    """
    t = geometry.home_translation if translation is None else translation
    R = np.eye(3) if rotation is None else rotation
    cc = build_closed_chain(geometry)
    q = assemble_closed_chain(cc, t, R)
    _, Jc = _constraint_residual(cc, q)
    grav = pin.computeGeneralizedGravity(cc.model, cc.data, q)
    S = np.zeros((6, cc.model.nv))
    for i, k in enumerate(cc.prismatic_v_index):
        S[i, k] = 1.0
    A = np.hstack([S.T, Jc.T])
    if np.linalg.cond(A) > 1e10:
        raise WorkspaceError("the closed-chain statics are singular at this pose (legs cannot hold the plate)")
    return np.linalg.solve(A, grav)[:6]


def tilt_limited_by(pm: PlatformModel, direction: float, angle: float, step: float = 1e-4) -> str:
    """Which workspace bound ends the tilt about ``direction`` just past ``angle`` [rad]: "stroke",
    "joint cone", "conditioning", or "none" (still inside: the search's own 60 deg end)."""
    try:
        check_workspace(pm, pm.geometry.home_translation, axis_rotation(direction, angle + step))
    except WorkspaceError as exc:
        msg = str(exc)
        return "joint cone" if "cone angle" in msg else "conditioning" if "condition number" in msg else "stroke"
    return "none"


def workspace_summary(geometry: PlatformGeometry, n_directions: int = 72) -> dict:
    """The numbers of ``tiltmpc platform``: home length, stroke, reachable tilts and the bound that
    ends each (stroke, joint cone, conditioning), static force (SI)."""
    pm = build_model(geometry)
    directions = np.linspace(0.0, 2 * math.pi, n_directions, endpoint=False)
    tilts = reachable_tilt(pm, directions)
    roll = [reachable_tilt(pm, [math.pi])[0], reachable_tilt(pm, [0.0])[0]]   # -theta about +x == +theta about -x
    pitch = [reachable_tilt(pm, [0.5 * math.pi])[0], reachable_tilt(pm, [1.5 * math.pi])[0]]
    bound = {"max_roll_limited_by": tilt_limited_by(pm, (math.pi, 0.0)[int(np.argmin(roll))], min(roll)),
             "max_pitch_limited_by": tilt_limited_by(pm, (0.5 * math.pi, 1.5 * math.pi)[int(np.argmin(pitch))],
                                                     min(pitch))}
    forces = static_leg_forces(geometry)
    return {"platform": geometry.name, "home_leg_length_m": geometry.home_length,
            "leg_min_m": geometry.leg_min, "leg_max_m": geometry.leg_max,
            "max_roll_rad": float(min(roll)), "max_pitch_rad": float(min(pitch)), **bound,
            # each sense apart (a platform's pitch range need not be symmetric): (about -axis, about +axis)
            "roll_range_rad": [float(roll[0]), float(roll[1])], "pitch_range_rad": [float(pitch[0]), float(pitch[1])],
            "max_tilt_any_direction_rad": float(np.min(tilts)),
            "static_leg_force_n": float(np.max(np.abs(forces))),
            "directions_rad": directions, "reachable_tilt_rad": tilts}
