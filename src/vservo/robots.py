"""Robots carrying the camera: a free-flying 6-DOF camera and Pinocchio arms (eye-in-hand)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv as _dposv

from .pose import se3_from_xyz_rpy  # noqa: F401 (also vservo.robots.se3_from_xyz_rpy)

CAMERA_FRAME_NAME = "vservo_camera"


class Robot(ABC):
    """What a controller and the simulator need of the robot that carries the camera.

    Configurations ``q`` live in the robot's configuration space (nq), velocities in its tangent
    space (nv). For the free camera q = (xyz, quaternion xyzw) of oMc and the velocity is the camera
    twist itself, so the camera Jacobian is the identity.
    """

    nq: int
    nv: int
    is_free: bool

    @abstractmethod
    def camera_pose(self, q: np.ndarray) -> pin.SE3:
        """oMc(q)."""

    @abstractmethod
    def camera_jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, nv): velocity -> camera twist (v, w) in the camera frame."""

    def pose_and_jacobian(self, q: np.ndarray) -> tuple[pin.SE3, np.ndarray]:
        """Both at once (arms compute the kinematics once)."""
        return self.camera_pose(q), self.camera_jacobian(q)

    @abstractmethod
    def integrate(self, q: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """Configuration after moving with velocity ``v`` for ``dt``."""

    @property
    @abstractmethod
    def velocity_limit(self) -> np.ndarray:
        """(nv,) symmetric bound on |v| (inf where unbounded)."""

    @property
    def position_lower(self) -> np.ndarray:
        return np.full(self.nq, -np.inf)

    @property
    def position_upper(self) -> np.ndarray:
        return np.full(self.nq, np.inf)

    @property
    def bounded_joints(self) -> tuple[np.ndarray, np.ndarray]:
        """(q indices, v indices) of the one-dimensional joints with finite position limits."""
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)

    def joint_names(self) -> list[str]:
        return []

    def velocity_labels(self) -> list[str]:
        """(nv,) a name per velocity component: the joint's name (``name.k`` for a multi-DOF joint's k-th)."""
        return [f"v{i}" for i in range(self.nv)]

    def twist_to_velocity(self, q: np.ndarray, twist: np.ndarray, damping: float = 1e-3,
                          jacobian: np.ndarray | None = None) -> np.ndarray:
        """Joint velocities realising a camera twist: damped pseudo-inverse J^T (J J^T + d^2 I)^-1 twist."""
        J = self.camera_jacobian(q) if jacobian is None else jacobian
        A = J @ J.T
        A[np.diag_indices(6)] += damping * damping
        _, y, info = _dposv(A, twist)
        if info != 0:  # singular without damping: minimum-norm least squares
            return np.linalg.lstsq(J, twist, rcond=None)[0]
        return J.T @ y


def _unit_quaternion(q: np.ndarray) -> np.ndarray:
    """q = (xyz, quaternion xyzw) with the quaternion scaled to unit norm, in place."""
    q[3:] /= np.linalg.norm(q[3:])
    return q


class FreeCamera(Robot):
    """A 6-DOF camera flying freely; the twist is integrated on SE(3) by the exponential map."""

    is_free = True
    nq = 7
    nv = 6

    def __init__(self, v_max: float = np.inf, w_max: float = np.inf) -> None:
        self.v_max, self.w_max = float(v_max), float(w_max)

    @staticmethod
    def configuration(oMc: pin.SE3) -> np.ndarray:
        return _unit_quaternion(pin.SE3ToXYZQUAT(oMc).copy())

    def camera_pose(self, q: np.ndarray) -> pin.SE3:
        # XYZQUATToSE3 does not normalise: a quaternion off the unit sphere gives a non-orthonormal R
        return pin.XYZQUATToSE3(_unit_quaternion(np.array(q, dtype=float)))

    def camera_jacobian(self, q: np.ndarray) -> np.ndarray:
        return np.eye(6)

    def integrate(self, q: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        # Renormalised every step: the SE3 <-> XYZQUAT round trip amplifies a quaternion's norm error
        # (from rounding to percent level within a few hundred steps once the rotation passes ~pi/2).
        oMc = self.camera_pose(q) * pin.exp6(pin.Motion(np.asarray(v, dtype=float) * dt))
        return _unit_quaternion(pin.SE3ToXYZQUAT(oMc).copy())

    @property
    def velocity_limit(self) -> np.ndarray:
        return np.array([self.v_max] * 3 + [self.w_max] * 3)

    def twist_to_velocity(self, q, twist, damping: float = 0.0, jacobian=None) -> np.ndarray:
        return np.asarray(twist, dtype=float).copy()

    def joint_names(self) -> list[str]:
        return ["vx", "vy", "vz", "wx", "wy", "wz"]

    def velocity_labels(self) -> list[str]:
        return self.joint_names()


class ArmCamera(Robot):
    """A camera mounted (eMc) on a frame of a Pinocchio arm model.

    A frame named ``vservo_camera`` is added at ``frame * eMc``, so the camera pose and its LOCAL
    Jacobian (the camera twist in the camera frame, seed §11.6) come straight from Pinocchio.
    """

    is_free = False

    def __init__(self, model: pin.Model, camera_frame: str, eMc: pin.SE3 | None = None,
                 source: str = "") -> None:
        self.source = source
        self.model = model.copy()
        if not self.model.existFrame(camera_frame):
            raise KeyError(camera_frame)
        self.mount_frame = camera_frame
        self.eMc = pin.SE3.Identity() if eMc is None else eMc.copy()
        parent_id = self.model.getFrameId(camera_frame)
        parent = self.model.frames[parent_id]
        frame = pin.Frame(CAMERA_FRAME_NAME, parent.parentJoint, parent_id, parent.placement * self.eMc,
                          pin.FrameType.OP_FRAME)
        self.frame_id = self.model.addFrame(frame, False)
        self.data = self.model.createData()
        self.nq, self.nv = self.model.nq, self.model.nv
        self._vlim = np.where(self.model.velocityLimit > 0, self.model.velocityLimit, np.inf)
        iq, iv = [], []
        for j in range(1, self.model.njoints):
            if self.model.nqs[j] == 1 and self.model.nvs[j] == 1:
                k = self.model.idx_qs[j]
                lo, hi = self.model.lowerPositionLimit[k], self.model.upperPositionLimit[k]
                if np.isfinite(lo) and np.isfinite(hi) and hi > lo and hi - lo < 1e10:
                    iq.append(k)
                    iv.append(self.model.idx_vs[j])
        self._bounded = (np.array(iq, dtype=int), np.array(iv, dtype=int))

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_example_robot_data(cls, name: str, camera_frame: str, eMc: pin.SE3 | None = None,
                                locked_joints: list[str] | None = None,
                                locked_q: np.ndarray | None = None) -> ArmCamera:
        import example_robot_data as erd

        robot = erd.load(name)
        model = _reduce(robot.model, locked_joints or [], robot.q0 if locked_q is None else locked_q)
        return cls(model, camera_frame, eMc, source=f"example-robot-data:{name}")

    @classmethod
    def from_urdf(cls, path: str | Path, camera_frame: str, eMc: pin.SE3 | None = None,
                  locked_joints: list[str] | None = None) -> ArmCamera:
        model = pin.buildModelFromUrdf(str(path))
        model = _reduce(model, locked_joints or [], pin.neutral(model))
        return cls(model, camera_frame, eMc, source=f"urdf:{path}")

    def with_mount(self, eMc: pin.SE3) -> ArmCamera:
        """The same arm with another camera mount (e.g. a hand-eye calibration error)."""
        base = self.model.copy()
        return ArmCamera(_without_camera_frame(base), self.mount_frame, eMc, self.source)

    # -- kinematics ---------------------------------------------------------------------------
    # No caching on q: Pinocchio's full Jacobian pass (~1 us) is cheaper than comparing configurations.
    def camera_pose(self, q: np.ndarray) -> pin.SE3:
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.frame_id).copy()

    def camera_jacobian(self, q: np.ndarray) -> np.ndarray:
        return pin.computeFrameJacobian(self.model, self.data, q, self.frame_id, pin.LOCAL)

    def pose_and_jacobian(self, q: np.ndarray) -> tuple[pin.SE3, np.ndarray]:
        pin.computeJointJacobians(self.model, self.data, q)
        oMc = pin.updateFramePlacement(self.model, self.data, self.frame_id).copy()
        return oMc, pin.getFrameJacobian(self.model, self.data, self.frame_id, pin.LOCAL)

    def integrate(self, q: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        return pin.integrate(self.model, q, np.asarray(v, dtype=float) * dt)

    @property
    def velocity_limit(self) -> np.ndarray:
        return self._vlim

    @property
    def position_lower(self) -> np.ndarray:
        return self.model.lowerPositionLimit.copy()

    @property
    def position_upper(self) -> np.ndarray:
        return self.model.upperPositionLimit.copy()

    @property
    def bounded_joints(self) -> tuple[np.ndarray, np.ndarray]:
        return self._bounded

    def joint_names(self) -> list[str]:
        return [self.model.names[j] for j in range(1, self.model.njoints)]

    def velocity_labels(self) -> list[str]:
        labels = [f"v{i}" for i in range(self.nv)]
        m = self.model
        for j in range(1, m.njoints):
            for k in range(m.nvs[j]):
                labels[m.idx_vs[j] + k] = m.names[j] if m.nvs[j] == 1 else f"{m.names[j]}.{k}"
        return labels


def _reduce(model: pin.Model, locked: list[str], q_ref: np.ndarray) -> pin.Model:
    if not locked:
        return model
    ids = []
    for name in locked:
        if not model.existJointName(name):
            raise KeyError(name)
        ids.append(model.getJointId(name))
    return pin.buildReducedModel(model, ids, q_ref)


def _without_camera_frame(model: pin.Model) -> pin.Model:
    # Rebuilding frames is not exposed; a model copy keeps the old camera frame under the same name,
    # so rename it out of the way: the new ArmCamera adds its own frame.
    for f in model.frames:
        if f.name == CAMERA_FRAME_NAME:
            f.name = CAMERA_FRAME_NAME + "_nominal"
    return model
