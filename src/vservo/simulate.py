"""The closed loop (seed §11.5): sensor -> controller -> actuator -> body, once per ``sim.dt``.

Each period the sensor measures the target from the body's true pose; the controller gets the
measurement of ``plant.latency_steps`` periods ago (the first frame until the delay has passed) and
the current joint configuration; the actuator turns its command into what the robot executes
(ideal, clip or fault, docs/plant.md); the body integrates it over the period.
"""

from __future__ import annotations

import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .camera import MIN_DEPTH_M
from .constraints.feasible import CommandBoxes
from .controllers.base import Controller
from .errors import ProblemError
from .plant import Actuator, Body, KinematicBody
from .problem import Problem
from .sensing import IdealSensor, Measurement, Sensor
from .trajectory import Trajectory

# A state this far from the target, or a command this large, counts as diverged.
DIVERGED_DISTANCE_M = 1e3
DIVERGED_COMMAND = 1e4



def make_body(problem: Problem) -> Body:
    """The body of ``problem.plant.model``: kinematic, or the MuJoCo twin (needs ``vservo.twin`` and mujoco)."""
    plant = problem.plant
    if plant.model == "kinematic":
        return KinematicBody(problem.robot, plant.tracking_time_constant_s, plant.substeps)
    if plant.model == "mujoco":
        from .errors import require_extra

        require_extra("mujoco", "twin", f"{problem.source or '<problem>'}: plant.model = 'mujoco'")
        from .twin.body import MujocoBody  # the twin picks MuJoCo's GL backend before mujoco is imported
        body: Body = MujocoBody(problem)  # raises ProblemError naming plant.model without mujoco
        return body
    raise ProblemError(problem.source, "plant.model", f"expected one of kinematic, mujoco, got {plant.model!r}")


def make_sensor(problem: Problem) -> Sensor:
    """The sensor of ``problem.perception.mode``: ideal, or the rendered sensor of ``vservo.perception``."""
    if problem.perception.mode == "rendered":
        from .errors import require_extra

        for module in ("cv2", "numba"):  # checked first: the error names the extra, not an import chain
            require_extra(module, "perception", f"{problem.source or '<problem>'}: perception.mode = 'rendered'")
        from .perception import RenderedSensor  # type: ignore[import-not-found,attr-defined,unused-ignore]

        sensor: Sensor = RenderedSensor(problem)
        return sensor
    return IdealSensor(problem)


@dataclass
class _Record:
    """The per-step lists a run fills (states: one row more than commands)."""

    qs: list = field(default_factory=list)
    poses: list = field(default_factory=list)
    pixels: list = field(default_factory=list)
    depths: list = field(default_factory=list)
    measured: list = field(default_factory=list)
    used: list = field(default_factory=list)
    qdots: list = field(default_factory=list)
    twists: list = field(default_factory=list)
    detected: list = field(default_factory=list)
    executed: list = field(default_factory=list)
    executed_twists: list = field(default_factory=list)
    saturated: list = field(default_factory=list)
    clipped: list = field(default_factory=list)  # per step: the share of its robot periods clip changed
    clip_excess: list = field(default_factory=list)  # per step: the largest relative change clip made
    perception_us: list = field(default_factory=list)
    times: list = field(default_factory=list)
    infos: list = field(default_factory=list)

    def state(self, q: np.ndarray, oMc: Any, meas: Measurement) -> None:
        self.qs.append(q.copy())
        self.poses.append(oMc.homogeneous)
        self.pixels.append(meas.true_pixels)
        self.depths.append(meas.depth)

    def command(self, given: Measurement, depth_used: np.ndarray, u: np.ndarray, executed: np.ndarray,
                J: np.ndarray, saturated: bool, fresh: Measurement) -> None:
        self.measured.append(given.pixels)
        self.detected.append(fresh.pixels)
        self.used.append(depth_used)
        self.qdots.append(u)
        self.twists.append(J @ u)
        self.executed.append(executed)
        self.executed_twists.append(J @ executed)
        self.saturated.append(saturated)
        self.perception_us.append(fresh.time_us)

    def stopped(self, given: Measurement, depth_used: np.ndarray, u: np.ndarray, J: np.ndarray, q: np.ndarray,
                oMc: Any, meas: Measurement) -> None:
        """The last command of a run that ends with the robot stopped where it is (nothing executed)."""
        self.command(given, depth_used, u, np.zeros_like(u), J, False, meas)
        self.state(q, oMc, meas)


def simulate(problem: Problem, controller: Controller, *, t_max: float | None = None, max_failures: int = 5,
             sensor: Sensor | None = None, body: Body | None = None,
             on_step: Callable[[int, int], bool | None] | None = None,
             initial_velocity: np.ndarray | None = None) -> Trajectory:
    """Run ``controller`` on ``problem`` until convergence, ``t_max`` or a physical failure.

    Never raises for a controller's failure: an exception inside the controller stops the robot and
    ends the run as ``solver_failed``; so do ``max_failures`` consecutive failed steps. A failed step
    brakes as fast as the robot's hard boxes allow from the last two commands (``constraints.feasible``;
    at once where the limits are unbounded), whatever the controller returned; the built-in controllers
    return that same stop (``Controller.stop_command``).
    ``sim.max_missing_frames`` consecutive frames the controller could not use end it as
    ``feature_lost``; a command the ``fault`` actuator rejects ends it as ``actuator_fault``.
    ``sensor`` and ``body`` default to the problem's (``[perception] mode``, ``[plant] model``).
    ``on_step(k, n_steps)`` is called before each step (progress); returning False ends the run there
    as ``interrupted`` (the CLI's Ctrl-C), with the steps run so far.
    ``initial_velocity`` (nv,): the run starts with the robot moving at it, as if it had been commanded so far
    (a kinematic body only).
    """
    if max_failures < 1:
        raise ValueError(f"simulate: max_failures must be >= 1, got {max_failures!r}")
    sim = problem.sim
    robot, camera = problem.robot, problem.camera
    goal_px = problem.goal_pixels
    n_steps = int(round((sim.t_max if t_max is None else t_max) / sim.dt))
    lo, hi = robot.position_lower, robot.position_upper
    centre = problem.target_points.mean(axis=0)
    body = make_body(problem) if body is None else body
    if sensor is None:  # the MuJoCo twin renders its own scene; otherwise the problem's perception mode
        own = getattr(body, "sensor", None)
        sensor = own() if callable(own) and problem.perception.mode == "rendered" else make_sensor(problem)
    actuator = Actuator.from_problem(problem)
    delay = problem.plant.latency_steps

    controller.reset(problem)
    sensor.reset()
    body.reset(problem.q0)
    if initial_velocity is not None:
        v0 = np.asarray(initial_velocity, dtype=float)
        if v0.shape != (robot.nv,):
            raise ValueError(f"simulate: initial_velocity must have shape ({robot.nv},), got {v0.shape}")
        moving = getattr(body, "assume_moving", None)
        if moving is None:
            raise ValueError("simulate: initial_velocity needs a body that can start in motion (the kinematic one)")
        moving(v0)
        actuator.assume_moving(v0)
        controller.assume_moving(v0)
    frames: deque[Measurement] = deque(maxlen=delay + 1)
    rec = _Record()
    status, message = "timeout", ""
    failures = missing = 0
    zero = np.zeros(robot.nv)
    # the last two commands given, from which a failed step brakes (the robot's hard boxes, built when needed)
    sent = [zero.copy(), zero.copy()] if initial_velocity is None else [np.array(v0), np.array(v0)]
    stop_boxes: CommandBoxes | None = None
    twist_now = np.zeros(6)

    for k in range(n_steps + 1):
        q = np.array(body.q, dtype=float)
        oMc = robot.camera_pose(q)
        meas = sensor.measure(oMc, twist_now)
        rec.state(q, oMc, meas)
        if on_step is not None and on_step(k, n_steps) is False:
            status, message = "interrupted", f"stopped by the user at t = {k * sim.dt:.2f} s"
            break
        in_front = bool(np.all(meas.depth > MIN_DEPTH_M))
        if not in_front or np.min(camera.margins_px(meas.true_pixels)) < 0.0:
            status, message = "feature_lost", ("a feature went behind the camera" if not in_front
                                               else "a feature left the image")
            break
        if np.max(np.linalg.norm(meas.true_pixels - goal_px, axis=1)) <= sim.tol_px:
            status = "converged"
            break
        if k == n_steps:
            status = "timeout"
            break
        frames.append(meas)
        given = frames[0]  # the frame of step k - delay (the first one until then)

        J = robot.camera_jacobian(q)
        t0 = time.perf_counter_ns()
        try:
            u = controller.step(given.pixels, q, given.depth)
        except Exception as exc:  # noqa: BLE001 (a failing controller must not crash the run)
            rec.times.append((time.perf_counter_ns() - t0) / 1e3)
            status, message = "solver_failed", f"{type(exc).__name__}: {exc}"
            rec.infos.append({"failed": True, "message": message, "traceback": traceback.format_exc(limit=3)})
            rec.stopped(given, given.depth, zero, J, q, oMc, meas)
            break
        rec.times.append((time.perf_counter_ns() - t0) / 1e3)
        info = asdict(controller.last_info)
        extra = info.pop("extra", None) or {}
        if "projection" in extra:  # what the final projection changed of the solver's answer
            info["projection"] = extra["projection"]
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)) or np.max(np.abs(u)) > DIVERGED_COMMAND:
            status, message = "diverged", "non-finite or exploding command"
            rec.infos.append(info)
            rec.stopped(given, given.depth, zero, J, q, oMc, meas)
            break
        rec.infos.append(info)
        if controller.last_info.failed:  # brake as fast as the robot's hard boxes allow from the last commands
            failures += 1
            if stop_boxes is None:
                stop_boxes = CommandBoxes.from_problem(problem)
            u = stop_boxes.project(zero, sent[0], sent[1], J)[0]
        else:
            failures = 0
        sent = [u.copy(), sent[0]]
        missing = missing + 1 if controller.last_info.unusable else 0
        depth_used = controller.depth_used
        used = given.depth if depth_used is None else depth_used
        executed = actuator.apply(u, J)
        if actuator.fault is not None:
            rec.infos[-1] = {**info, "fault": actuator.fault.message}
            status, message = "actuator_fault", actuator.fault.message
            rec.stopped(given, used, u, J, q, oMc, meas)
            break
        if failures >= max_failures or missing >= sim.max_missing_frames:
            if failures >= max_failures:
                status = "solver_failed"
                message = f"{failures} consecutive failed steps: {controller.last_info.message}"
            else:
                status = "feature_lost"
                message = f"{missing} consecutive frames with too few features: {controller.last_info.message}"
            rec.stopped(given, used, u, J, q, oMc, meas)
            break
        profile = actuator.profile
        if profile.shape[0] > 1 and hasattr(body, "advance_profile"):  # the robot's own rate (docs/plant.md)
            body.advance_profile(profile, sim.dt)
        else:
            body.advance(executed, sim.dt)
        rec.command(given, used, u, np.asarray(body.velocity, dtype=float).copy(), J, actuator.saturated, meas)
        rec.clipped.append(actuator.clipped_periods / actuator.periods)
        rec.clip_excess.append(actuator.clip_excess)
        twist_now = rec.executed_twists[-1]
        q = np.array(body.q, dtype=float)
        if not np.all(np.isfinite(q)) or np.linalg.norm(robot.camera_pose(q).translation - centre) > \
                DIVERGED_DISTANCE_M:
            _final_state(rec, robot, q, sensor, twist_now)
            status, message = "diverged", "the camera ran away"
            break
        out = np.flatnonzero((q < lo) | (q > hi))
        if out.size:
            _final_state(rec, robot, q, sensor, twist_now)
            names = robot.joint_names()
            status = "joint_limit"
            message = "joint(s) " + ", ".join(names[i] if i < len(names) else str(i) for i in out) + \
                " passed the model's position limit"
            break

    nv, n = robot.nv, problem.n_points
    return Trajectory(
        problem=problem, controller=controller.name, params=dict(controller.params),
        t=np.arange(len(rec.qs)) * sim.dt, q=np.array(rec.qs), oMc=np.array(rec.poses),
        pixels=np.array(rec.pixels), measured_pixels=np.array(rec.measured).reshape(-1, n, 2),
        depth=np.array(rec.depths), depth_used=np.array(rec.used).reshape(-1, n),
        qdot=np.array(rec.qdots).reshape(-1, nv), twist=np.array(rec.twists).reshape(-1, 6),
        step_time_us=np.array(rec.times), step_info=rec.infos, status=status, message=message,
        qdot_executed=np.array(rec.executed).reshape(-1, nv),
        twist_executed=np.array(rec.executed_twists).reshape(-1, 6),
        saturated=np.array(rec.saturated, dtype=bool), perception_time_us=np.array(rec.perception_us, dtype=float),
        detected_pixels=np.array(rec.detected).reshape(-1, n, 2),
        clipped=_padded(rec.clipped, len(rec.qdots)), clip_excess=_padded(rec.clip_excess, len(rec.qdots)),
        lookahead_s=getattr(controller, "lookahead_s", None))


def _padded(values: list, n: int) -> np.ndarray:
    """(n,) floats: ``values`` then zeros for the steps that ended the run without executing a command."""
    out = np.zeros(n)
    out[:len(values)] = values
    return out


def _final_state(rec: _Record, robot: Any, q: np.ndarray, sensor: Sensor, twist: np.ndarray) -> None:
    """The state a run ended in, after the last command (its pose may be non-finite)."""
    try:
        oMc = robot.camera_pose(q)
        rec.state(q, oMc, sensor.measure(oMc, twist))
    except Exception:  # noqa: BLE001 (a non-finite configuration: record it without a measurement)
        n = len(rec.pixels[-1])
        rec.qs.append(q.copy())
        rec.poses.append(np.full((4, 4), np.nan))
        rec.pixels.append(np.full((n, 2), np.nan))
        rec.depths.append(np.full(n, np.nan))
