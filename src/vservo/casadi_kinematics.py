"""CasADi forward kinematics of a camera frame, built from a Pinocchio model.

The ``pin`` wheel ships without ``pinocchio.casadi``, so the chain from a frame to the root
is rebuilt here symbolically (in SX) from the model's joint placements, joint types and axes.

Supported joints: revolute about X/Y/Z or an unaligned axis, prismatic along X/Y/Z or an
unaligned axis, unbounded (continuous) revolute about X/Y/Z or an unaligned axis (nq=2,
``q = (cos, sin)``) and the free-flyer (``q = (x, y, z, qx, qy, qz, qw)``). Other joint types
raise :class:`UnsupportedJointError` when they lie on the chain of the requested frame.
"""

from __future__ import annotations

from typing import Any, cast

import casadi as cs
import numpy as np
import pinocchio as pin

from vservo.errors import VservoError

__all__ = [
    "UnsupportedJointError",
    "camera_pose_expr",
    "camera_pose_function",
    "camera_twist_jacobian_function",
    "project_points",
    "se3_exp",
]

_E = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}
_REVOLUTE = {f"JointModelR{k}": v for k, v in _E.items()}
_PRISMATIC = {f"JointModelP{k}": v for k, v in _E.items()}
_UNBOUNDED = {f"JointModelRUB{k}": v for k, v in _E.items()}
_REVOLUTE_UNALIGNED = "JointModelRevoluteUnaligned"
_PRISMATIC_UNALIGNED = "JointModelPrismaticUnaligned"
_UNBOUNDED_UNALIGNED = "JointModelRevoluteUnboundedUnaligned"
_FREE_FLYER = "JointModelFreeFlyer"

SUPPORTED_JOINT_TYPES: tuple[str, ...] = (
    *_REVOLUTE,
    _REVOLUTE_UNALIGNED,
    *_PRISMATIC,
    _PRISMATIC_UNALIGNED,
    *_UNBOUNDED,
    _UNBOUNDED_UNALIGNED,
    _FREE_FLYER,
)


class UnsupportedJointError(VservoError, ValueError):
    """A joint on the kinematic chain has a type this module cannot express in CasADi.

    Attributes ``joint_name``, ``joint_id`` and ``joint_type`` (Pinocchio short name) identify it.
    """

    def __init__(self, joint_name: str, joint_id: int, joint_type: str) -> None:
        self.joint_name = joint_name
        self.joint_id = joint_id
        self.joint_type = joint_type
        super().__init__(
            f"joint '{joint_name}' (id {joint_id}) has unsupported type {joint_type}; "
            f"supported types: {', '.join(SUPPORTED_JOINT_TYPES)}"
        )


# ---------------------------------------------------------------------------- helpers


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _axis_rotation(axis: tuple[float, ...] | np.ndarray, c: cs.SX, s: cs.SX) -> cs.SX:
    """Rotation about a unit ``axis`` by the angle whose cosine and sine are ``c``, ``s``."""
    a = np.asarray(axis, dtype=float)
    rows: list[list[Any]]
    if tuple(a) == _E["X"]:
        rows = [[1, 0, 0], [0, c, -s], [0, s, c]]
    elif tuple(a) == _E["Y"]:
        rows = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    elif tuple(a) == _E["Z"]:
        rows = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    else:
        # Rodrigues: c I + s [a]x + (1 - c) a a^T
        return c * cs.DM.eye(3) + s * cs.DM(_skew(a)) + (1 - c) * cs.DM(np.outer(a, a))
    return cast(cs.SX, cs.vertcat(*[cs.horzcat(*r) for r in rows]))


def _quat_rotation(x: cs.SX, y: cs.SX, z: cs.SX, w: cs.SX) -> cs.SX:
    """Rotation matrix of a unit quaternion (same formula as Eigen's toRotationMatrix)."""
    return cs.vertcat(
        cs.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        cs.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        cs.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def _joint_axis(model: pin.Model, jid: int) -> np.ndarray:
    """Axis of an unaligned joint, read from its motion subspace (not all types expose ``axis``)."""
    jmodel = model.joints[jid]
    jdata = jmodel.createData()
    jmodel.calc(jdata, pin.neutral(model))
    S = np.asarray(jdata.S).reshape(6)
    return S[3:].copy() if jmodel.shortname() != _PRISMATIC_UNALIGNED else S[:3].copy()


def _check_frame(model: pin.Model, frame_id: int) -> None:
    if not isinstance(frame_id, int | np.integer) or not 0 <= int(frame_id) < model.nframes:
        raise ValueError(f"frame_id {frame_id!r} is not a valid frame index (model has {model.nframes})")


def _chain(model: pin.Model, frame_id: int) -> list[int]:
    """Joint ids from the root to the frame's parent joint (universe excluded), types checked."""
    jid = model.frames[frame_id].parentJoint
    chain: list[int] = []
    while jid > 0:
        jtype = model.joints[jid].shortname()
        if jtype not in SUPPORTED_JOINT_TYPES:
            raise UnsupportedJointError(model.names[jid], jid, jtype)
        chain.append(jid)
        jid = model.parents[jid]
    return chain[::-1]


def _joint_motion(model: pin.Model, jid: int, q: cs.SX) -> tuple[cs.SX | None, cs.SX | None]:
    """Joint transform (R, p) for joint ``jid``; ``None`` stands for identity / zero."""
    jmodel = model.joints[jid]
    jtype = jmodel.shortname()
    i = jmodel.idx_q
    if jtype in _REVOLUTE:
        return _axis_rotation(_REVOLUTE[jtype], cs.cos(q[i]), cs.sin(q[i])), None
    if jtype == _REVOLUTE_UNALIGNED:
        return _axis_rotation(_joint_axis(model, jid), cs.cos(q[i]), cs.sin(q[i])), None
    if jtype in _UNBOUNDED:
        return _axis_rotation(_UNBOUNDED[jtype], q[i], q[i + 1]), None
    if jtype == _UNBOUNDED_UNALIGNED:
        return _axis_rotation(_joint_axis(model, jid), q[i], q[i + 1]), None
    if jtype in _PRISMATIC:
        return None, cs.DM(_PRISMATIC[jtype]) * q[i]
    if jtype == _PRISMATIC_UNALIGNED:
        return None, cs.DM(_joint_axis(model, jid)) * q[i]
    if jtype == _FREE_FLYER:
        return _quat_rotation(q[i + 3], q[i + 4], q[i + 5], q[i + 6]), q[i : i + 3]
    raise UnsupportedJointError(model.names[jid], jid, jtype)  # pragma: no cover


def _joint_tangent(model: pin.Model, jid: int, q: cs.SX) -> cs.SX | None:
    """d(q ⊕ v)/dv at v = 0 for joint ``jid`` (nq_j × nv_j); ``None`` when it is the identity."""
    jmodel = model.joints[jid]
    jtype = jmodel.shortname()
    i = jmodel.idx_q
    if jtype in _UNBOUNDED or jtype == _UNBOUNDED_UNALIGNED:
        return cs.vertcat(-q[i + 1], q[i])
    if jtype == _FREE_FLYER:
        x, y, z, w = q[i + 3], q[i + 4], q[i + 5], q[i + 6]
        R = _quat_rotation(x, y, z, w)
        vec = cs.vertcat(x, y, z)
        dquat = 0.5 * cs.vertcat(w * cs.SX.eye(3) + cs.skew(vec), -vec.T)
        return cs.diagcat(R, dquat)
    return None


def _pose_sx(model: pin.Model, frame_id: int, eMc: pin.SE3, q: cs.SX) -> tuple[cs.SX, cs.SX]:
    R: cs.SX | cs.DM = cs.DM.eye(3)
    p: cs.SX | cs.DM = cs.DM.zeros(3, 1)
    for jid in _chain(model, frame_id):
        placement = model.jointPlacements[jid]
        Rl: cs.SX | cs.DM = cs.DM(placement.rotation)
        pl: cs.SX | cs.DM = cs.DM(placement.translation)
        Rj, pj = _joint_motion(model, jid, q)
        # oMi = oMparent * placement * joint motion
        if pj is not None:
            pl = pl + Rl @ pj
        if Rj is not None:
            Rl = Rl @ Rj
        p = p + R @ pl
        R = R @ Rl
    fMc = model.frames[frame_id].placement * eMc
    p = p + R @ cs.DM(fMc.translation)
    R = R @ cs.DM(fMc.rotation)
    return cs.SX(R), cs.SX(p)


def _default_eMc(eMc: pin.SE3 | None) -> pin.SE3:
    if eMc is None:
        return pin.SE3.Identity()
    if not isinstance(eMc, pin.SE3):
        raise TypeError(f"eMc must be a pinocchio.SE3 or None, got {type(eMc).__name__}")
    return eMc


# ---------------------------------------------------------------------------- public API


def camera_pose_expr(
    model: pin.Model, frame_id: int, eMc: pin.SE3 | None, q: cs.SX | cs.MX
) -> tuple[cs.SX | cs.MX, cs.SX | cs.MX]:
    """Expressions ``(R, p)`` of the camera pose oMc = oMf(q) * eMc on a given ``q`` (nq × 1).

    With an SX ``q`` the chain is expanded inline; with an MX ``q`` (or a numeric one) the
    SX function of :func:`camera_pose_function` is called on it, which keeps the MX graph small.
    """
    _check_frame(model, frame_id)
    eMc = _default_eMc(eMc)
    if not isinstance(q, cs.SX | cs.MX | cs.DM):
        q = cs.DM(np.asarray(q, dtype=float).reshape(-1, 1))
    if q.numel() != model.nq or min(q.shape) > 1:
        raise ValueError(f"q must be {model.nq}x1, got {q.shape[0]}x{q.shape[1]}")
    if isinstance(q, cs.SX):
        return _pose_sx(model, frame_id, eMc, q.reshape((model.nq, 1)))
    R, p = camera_pose_function(model, frame_id, eMc)(q)
    return R, p


def camera_pose_function(
    model: pin.Model, frame_id: int, eMc: pin.SE3 | None = None, name: str = "oMc"
) -> cs.Function:
    """CasADi function ``q (nq×1) -> (R (3×3), p (3×1))``, the camera pose in the world frame.

    oMc = oMf(q) * eMc, with oMf the placement of ``model.frames[frame_id]`` (its placement on
    its parent joint included). Only the joints from the frame's parent joint to the root are
    used; an unsupported one raises :class:`UnsupportedJointError`.
    """
    _check_frame(model, frame_id)
    eMc = _default_eMc(eMc)
    q = cs.SX.sym("q", model.nq)
    R, p = _pose_sx(model, frame_id, eMc, q)
    return cs.Function(name, [q], [R, p], ["q"], ["R", "p"])


def camera_twist_jacobian_function(
    model: pin.Model, frame_id: int, eMc: pin.SE3 | None = None, name: str = "J_camera"
) -> cs.Function:
    """CasADi function ``q (nq×1) -> J (6×nv)`` mapping joint velocity to the camera twist.

    The twist is expressed in the camera frame, linear part first (Pinocchio's LOCAL Jacobian of
    a frame at the camera). Obtained by differentiating the pose: ``v = Rᵀ dp``, ``[ω]x = Rᵀ dR``,
    with dq = T(q) v for joints whose nq != nv (unbounded revolute, free-flyer).
    """
    _check_frame(model, frame_id)
    eMc = _default_eMc(eMc)
    q = cs.SX.sym("q", model.nq)
    R, p = _pose_sx(model, frame_id, eMc, q)
    dp = cs.jacobian(p, q)
    dR = cs.jacobian(cs.vec(R), q)

    # Tangent map T (nq × nv), only for joints on the chain (other columns are zero anyway).
    T = cs.SX.zeros(model.nq, model.nv)
    identity_tangent = True
    for jid in _chain(model, frame_id):
        jm = model.joints[jid]
        Tj = _joint_tangent(model, jid, q)
        if Tj is None:
            T[jm.idx_q, jm.idx_v] = 1
        else:
            identity_tangent = False
            T[jm.idx_q : jm.idx_q + jm.nq, jm.idx_v : jm.idx_v + jm.nv] = Tj
    if not (identity_tangent and all(j.nq == j.nv for j in model.joints)):
        dp = dp @ T
        dR = dR @ T

    lin = R.T @ dp
    cols = []
    for k in range(model.nv):
        dRk = cs.reshape(dR[:, k], 3, 3)
        W = R.T @ dRk
        cols.append(0.5 * cs.vertcat(W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]))
    ang = cs.horzcat(*cols) if cols else cs.SX.zeros(3, 0)
    J = cs.vertcat(lin, ang)
    return cs.Function(name, [q], [J], ["q"], ["J"])


def se3_exp(v: cs.SX, w: cs.SX) -> tuple[cs.SX, cs.SX]:
    """``(R, t)`` of the SE(3) exponential of the twist ``(v, w)`` (Rodrigues' formula).

    Near ``w = 0`` the coefficients use their Taylor series; derivatives flow through both branches
    of ``if_else``, so the closed forms are evaluated at a safe angle there (their gradients at
    ``w = 0`` would be NaN otherwise).
    """
    th2 = cs.dot(w, w)
    small = th2 < 1e-6
    th2s = cs.if_else(small, 1.0, th2)
    th = cs.sqrt(th2s)
    a = cs.if_else(small, 1 - th2 / 6 + th2 * th2 / 120, cs.sin(th) / th)
    b = cs.if_else(small, 0.5 - th2 / 24 + th2 * th2 / 720, (1 - cs.cos(th)) / th2s)
    c = cs.if_else(small, 1.0 / 6 - th2 / 120 + th2 * th2 / 5040, (th - cs.sin(th)) / (th2s * th))
    W = cs.skew(w)
    W2 = W @ W
    R = cs.SX.eye(3) + a * W + b * W2
    V = cs.SX.eye(3) + b * W + c * W2
    return R, V @ v


def project_points(P: cs.SX) -> tuple[cs.SX, cs.SX]:
    """Points ``P`` (3, n) in the camera frame -> stacked normalised features (2n, 1) (x_i, y_i
    point by point) and depths (n, 1)."""
    Z = P[2, :]
    xy = cs.vertcat(P[0, :] / Z, P[1, :] / Z)  # (2, n): column i = (x_i, y_i)
    return cs.vec(xy), Z.T
