"""``MujocoBody``: the plant's ``Body`` (docs/plant.md) on MuJoCo rigid-body dynamics.

An arm tracks the commanded joint velocities through the joint-space PD with gravity compensation
of ``twin.model`` (gains ``kp``, ``kd`` per joint, stated there), physics in substeps of at most
1 ms (``PHYSICS_STEP_S``), joint ranges enforced by MuJoCo's joint limits and by clamping the
integrated reference (a joint driven into its limit at speed overshoots it by about 0.01 rad before
the limit stops it: the loop reports ``joint_limit`` as on the kinematic plant), torques bounded by
the URDF's effort limits. The velocity, acceleration and
jerk limits of ``problem.actuator_limits`` are applied to the command before it reaches the body
(the plant's ``Actuator``). The camera sits at the problem's true mount (the controller sees the
mount error, the twin does not).

The free camera is a floating rigid body (a MuJoCo mocap body) whose twist follows the command
through a first-order lag of ``VELOCITY_TIME_CONSTANT_S``, integrated on SE(3) every substep.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin

from ..errors import ProblemError
from ..problem import Problem
from ..robots import ArmCamera, FreeCamera
from .model import (
    PHYSICS_STEP_S,
    VELOCITY_TIME_CONSTANT_S,
    add_velocity_servo,
    arm_spec,
    gains_from_inertia,
    require_mujoco,
    set_servo_gains,
)
from .scene import CAMERA_NAME, CV_TO_GL, TextureFn, add_camera, add_environment, camera_window

FREE_BODY_NAME = "vservo_free_camera"
SERVO_VELOCITY_MARGIN = 0.01  # the leashed catch-up aims this fraction below each velocity limit


class MujocoBody:
    """The robot as MuJoCo simulates it: ``q``, ``velocity``, ``reset(q0)``, ``advance(command, dt)``.

    ``q`` (the configuration, Pinocchio's order) and ``velocity`` (the mean velocity executed over the
    last ``advance``) are refreshed by ``reset`` and ``advance``; edit them through those only.

    ``texture`` replaces the perception stream's target drawing (tests); the scene holds the target
    plane, floor and lights, so ``sensor()`` can render what the camera sees, arm included.
    """

    def __init__(self, problem: Problem, texture: TextureFn | None = None) -> None:
        mj = require_mujoco(problem.source)
        plant = problem.plant
        if plant.tracking_time_constant_s > 0 or plant.substeps != 1:
            key = "plant.tracking_time_constant_s" if plant.tracking_time_constant_s > 0 else "plant.substeps"
            raise ProblemError(problem.source, key, "the MuJoCo twin has its own velocity loop (about 15 ms) and "
                                                    "physics steps (<= 1 ms); expected the default with "
                                                    "plant.model = 'mujoco'")
        self.problem = problem
        self.window = camera_window(problem)
        self.is_free = problem.robot.is_free
        arm = problem.robot if isinstance(problem.robot, ArmCamera) else None
        if arm is None:
            spec = mj.MjSpec()
            spec.modelname = "vservo_free_camera"
            body = spec.worldbody.add_body(name=FREE_BODY_NAME, mocap=True)
            add_camera(spec, body, pin.SE3.Identity(), self.window)
            names: list[str] = []
        else:
            spec, names = arm_spec(problem)
            effort = np.where(arm.model.effortLimit > 0, arm.model.effortLimit, np.inf)
            add_velocity_servo(spec, names, np.asarray(effort, dtype=float))
        add_environment(spec, problem, texture)
        spec.option.timestep = PHYSICS_STEP_S
        spec.option.integrator = mj.mjtIntegrator.mjINT_IMPLICITFAST
        self.joint_names = names
        if arm is not None:
            model = spec.compile()
            self._index(model)
            data = mj.MjData(model)
            self._set_q(model, data, problem.q0)
            mj.mj_forward(model, data)
            self.kp, self.kd = gains_from_inertia(model, data, self._dof)
            # The camera rides on the body that the camera frame's joint moves (the world if none).
            cam_joint = arm.model.frames[arm.frame_id].parentJoint
            body_id = int(model.jnt_bodyid[self._jid[cam_joint - 1]]) if cam_joint > 0 else 0
            oMb = pin.SE3(data.xmat[body_id].reshape(3, 3).copy(), data.xpos[body_id].copy())
            bMc = oMb.actInv(arm.camera_pose(problem.q0))  # the true mount (the problem's eMc)
            add_camera(spec, spec.body(model.body(body_id).name), bMc, self.window)
        else:
            self.kp = self.kd = np.zeros(0)
        self.spec = spec
        self.model = spec.compile()
        self.data = mj.MjData(self.model)
        if not self.is_free:
            self._index(self.model)
            set_servo_gains(self.model, self.kp, self.kd)
        self._cam = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        self._sensor: Any = None
        self.reset(problem.q0)

    # -- the Body protocol --------------------------------------------------------------------
    def _read_q(self) -> np.ndarray:
        """Configuration in the Pinocchio model's order (nq,); the free camera: xyz + quaternion xyzw."""
        if self.is_free:
            return FreeCamera.configuration(self._free_pose)
        return self.data.qpos[self._qadr].copy()

    def reset(self, q0: np.ndarray) -> None:
        """At rest at ``q0``, the velocity reference zero and the position reference at ``q0``."""
        mj = require_mujoco()
        mj.mj_resetData(self.model, self.data)
        q0 = np.asarray(q0, dtype=float)
        self.velocity = np.zeros(self.problem.robot.nv)
        if self.is_free:
            self._free_pose = FreeCamera().camera_pose(q0)
            self._twist = np.zeros(6)
            self._write_mocap()
        else:
            self._set_q(self.model, self.data, q0)
            self.data.act[:] = q0  # intvelocity actuators: their activation is the position reference
        mj.mj_forward(self.model, self.data)
        self.q = self._read_q()

    def advance(self, command: np.ndarray, dt: float) -> None:
        """Hold ``command`` (nv,) for ``dt`` s in equal physics substeps of at most ``PHYSICS_STEP_S``."""
        mj = require_mujoco()
        command = np.asarray(command, dtype=float)
        if command.shape != (self.problem.robot.nv,) or not np.all(np.isfinite(command)):
            raise ValueError(f"MujocoBody.advance: expected {self.problem.robot.nv} finite velocities, got {command!r}")
        if not dt > 0:
            raise ValueError(f"MujocoBody.advance: dt must be > 0, got {dt!r}")
        n = max(1, math.ceil(dt / PHYSICS_STEP_S - 1e-9))
        h = dt / n
        if self.is_free:
            start = self._free_pose
            a = h / (VELOCITY_TIME_CONSTANT_S + h)  # implicit Euler step of the first-order lag
            for _ in range(n):
                self._twist += a * (command - self._twist)
                self._free_pose = self._free_pose * pin.exp6(pin.Motion(self._twist * h))
            self._write_mocap()
            mj.mj_forward(self.model, self.data)
            self.q = self._read_q()
            self.velocity = pin.log6(start.actInv(self._free_pose)).vector / dt
            return
        self._servo(np.tile(command, (n, 1)), dt)

    def advance_profile(self, profile: np.ndarray, dt: float) -> None:
        """Follow ``profile`` (periods, nv) over ``dt`` s: one velocity per robot period of ``dt / periods``
        (the plant's ramp at ``plant.robot_rate_hz``), each in physics substeps of at most ``PHYSICS_STEP_S``."""
        profile = np.asarray(profile, dtype=float)
        if profile.ndim != 2 or profile.shape[1] != self.problem.robot.nv or not np.all(np.isfinite(profile)):
            raise ValueError(f"MujocoBody.advance_profile: expected (periods, {self.problem.robot.nv}) finite "
                             f"velocities, got shape {profile.shape}")
        if self.is_free:  # the free camera's lag has no robot rate: hold the period's mean
            self.advance(profile.mean(axis=0), dt)
            return
        sub = max(1, math.ceil(dt / profile.shape[0] / PHYSICS_STEP_S - 1e-9))
        self._servo(np.repeat(profile, sub, axis=0), dt)

    def _servo(self, rows: np.ndarray, dt: float) -> None:
        """Physics steps of ``dt / len(rows)`` s, each tracking its row of velocity references.

        Before each step the velocity servo's integrated position reference is leashed (anti-windup): the
        catch-up it adds to the reference, ``kp / kd`` times the position error, may not ask a joint for more
        than its velocity limit, so a joint that lagged while accelerating does not overshoot the data sheet.
        """
        mj = require_mujoco()
        q_start = self.q
        self.model.opt.timestep = dt / len(rows)
        n_j = len(self._qadr)
        cap = (1.0 - SERVO_VELOCITY_MARGIN) * np.asarray(self.problem.actuator_limits.velocity, dtype=float)
        catch_up = self.kp / self.kd
        for row in rows:
            self.data.ctrl[:n_j] = row
            self.data.ctrl[n_j:2 * n_j] = row
            q = self.data.qpos[self._qadr]
            ref = self.data.act[:n_j]
            lo = q + (-cap - row) / catch_up
            hi = q + (cap - row) / catch_up
            self.data.act[:n_j] = np.clip(ref, lo, hi)
            mj.mj_step(self.model, self.data)
        mj.mj_forward(self.model, self.data)  # camera and geoms at the final state, for rendering
        self.q = self._read_q()
        self.velocity = (self.q - q_start) / dt

    # -- what tests, sensors and reports read -------------------------------------------------
    @property
    def joint_velocity(self) -> np.ndarray:
        """Instantaneous joint velocities (nv,) of an arm (the free camera: its current twist)."""
        return self._twist.copy() if self.is_free else self.data.qvel[self._dof].copy()

    @property
    def torque(self) -> np.ndarray:
        """Joint torques the velocity servo applied in the last substep, gravity compensation included."""
        return self.data.qfrc_actuator[self._dof].copy()

    @property
    def camera_pose(self) -> pin.SE3:
        """oMc of the MuJoCo camera, in vservo's camera convention (z forward, y down)."""
        R = self.data.cam_xmat[self._cam].reshape(3, 3).copy()
        return pin.SE3(R, self.data.cam_xpos[self._cam].copy()) * CV_TO_GL

    def sensor(self, detector: Any = None) -> Any:
        """The twin's Sensor rendering this body's scene (one per body; see ``vservo.twin.TwinSensor``)."""
        from .sensor import TwinSensor

        if self._sensor is None or detector is not None:
            self._sensor = TwinSensor(self, detector=detector)
        return self._sensor

    # -- internals ----------------------------------------------------------------------------
    def _index(self, model: Any) -> None:
        mj = require_mujoco()
        self._jid = np.array([mj.mj_name2id(model, mj.mjtObj.mjOBJ_JOINT, n) for n in self.joint_names], dtype=int)
        self._qadr = model.jnt_qposadr[self._jid].astype(int)
        self._dof = model.jnt_dofadr[self._jid].astype(int)

    def _set_q(self, model: Any, data: Any, q: np.ndarray) -> None:
        data.qpos[self._qadr] = q

    def _write_mocap(self) -> None:
        q = pin.Quaternion(self._free_pose.rotation)
        self.data.mocap_pos[0] = self._free_pose.translation
        self.data.mocap_quat[0] = [q.w, q.x, q.y, q.z]
