"""The kinematic closed loop (seed §11.5: the arm as a positioning device)."""

from __future__ import annotations

import time
import traceback
from dataclasses import asdict

import numpy as np

from .controllers.base import Controller
from .problem import Problem
from .trajectory import Trajectory

# A state this far from the target, or a command this large, counts as diverged.
DIVERGED_DISTANCE_M = 1e3
DIVERGED_COMMAND = 1e4


def simulate(problem: Problem, controller: Controller, *, t_max: float | None = None) -> Trajectory:
    """Run ``controller`` on ``problem`` until convergence, ``t_max`` or a physical failure.

    Never raises for a controller's failure: an exception inside the controller stops the robot and
    ends the run as ``solver_failed``; so does ``max_failures`` consecutive failed steps.
    """
    sim = problem.sim
    robot, camera = problem.robot, problem.camera
    points = problem.target_points
    goal_px = problem.goal_pixels
    rng = np.random.default_rng(sim.seed)
    n_steps = int(round((sim.t_max if t_max is None else t_max) / sim.dt))
    lo, hi = robot.position_lower, robot.position_upper
    max_failures = int(controller.params.get("max_failures", 5))
    centre = points.mean(axis=0)

    controller.reset(problem)
    q = problem.q0.copy()
    qs, poses, pixels, depths = [], [], [], []
    measured, used, qdots, twists, times, infos = [], [], [], [], [], []
    status, message = "timeout", ""
    failures = 0

    def record_state(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        oMc = robot.camera_pose(q)
        proj = camera.project(oMc, points)
        uv = camera.to_pixels(proj.xy)
        qs.append(q.copy())
        poses.append(oMc.homogeneous)
        pixels.append(uv)
        depths.append(proj.depth)
        return oMc.translation, uv, proj.depth, proj.all_in_front

    for k in range(n_steps + 1):
        position, uv, depth, in_front = record_state(q)
        if not in_front or np.min(camera.margins_px(uv)) < 0.0:
            status, message = "feature_lost", ("a feature went behind the camera" if not in_front
                                               else "a feature left the image")
            break
        if np.max(np.linalg.norm(uv - goal_px, axis=1)) <= sim.tol_px:
            status = "converged"
            break
        if k == n_steps:
            status = "timeout"
            break
        meas = uv + rng.normal(0.0, sim.noise_px, uv.shape) if sim.noise_px > 0 else uv
        t0 = time.perf_counter_ns()
        try:
            u = controller.step(meas, q, depth)
        except Exception as exc:  # noqa: BLE001 (a failing controller must not crash the run)
            times.append((time.perf_counter_ns() - t0) / 1e3)
            u = np.zeros(robot.nv)
            status = "solver_failed"
            message = f"{type(exc).__name__}: {exc}"
            infos.append({"failed": True, "message": message,
                          "traceback": traceback.format_exc(limit=3)})
            _append_command(measured, used, qdots, twists, meas, depth, u, robot, q)
            record_state(q)  # stopped for this step: states keep one row more than commands
            break
        times.append((time.perf_counter_ns() - t0) / 1e3)
        info = asdict(controller.last_info)
        info.pop("extra", None)
        infos.append(info)
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)) or np.max(np.abs(u)) > DIVERGED_COMMAND:
            status, message = "diverged", "non-finite or exploding command"
            _append_command(measured, used, qdots, twists, meas, depth, np.zeros(robot.nv), robot, q)
            record_state(q)
            break
        if controller.last_info.failed:
            failures += 1
            u = np.zeros(robot.nv)  # a failed step stops the robot
        else:
            failures = 0
        dep_used = controller.ctx.last_depth if controller.ctx.last_depth is not None else depth
        _append_command(measured, used, qdots, twists, meas, dep_used, u, robot, q)
        if failures >= max_failures:
            status = "solver_failed"
            message = f"{failures} consecutive failed steps: {controller.last_info.message}"
            record_state(q)
            break
        q = robot.integrate(q, u, sim.dt)
        if not np.all(np.isfinite(q)) or np.linalg.norm(robot.camera_pose(q).translation - centre) > \
                DIVERGED_DISTANCE_M:
            record_state(q)
            status, message = "diverged", "the camera ran away"
            break
        out = np.flatnonzero((q < lo) | (q > hi))
        if out.size:
            record_state(q)
            names = robot.joint_names()
            status = "joint_limit"
            message = "joint(s) " + ", ".join(names[i] if i < len(names) else str(i) for i in out) + \
                " passed the model's position limit"
            break

    nv = robot.nv
    n = problem.n_points
    return Trajectory(
        problem=problem, controller=controller.name, params=dict(controller.params),
        t=np.arange(len(qs)) * sim.dt, q=np.array(qs), oMc=np.array(poses), pixels=np.array(pixels),
        measured_pixels=np.array(measured).reshape(-1, n, 2), depth=np.array(depths),
        depth_used=np.array(used).reshape(-1, n), qdot=np.array(qdots).reshape(-1, nv),
        twist=np.array(twists).reshape(-1, 6), step_time_us=np.array(times), step_info=infos,
        status=status, message=message)


def _append_command(measured, used, qdots, twists, meas, depth, u, robot, q) -> None:
    measured.append(meas)
    used.append(depth)
    qdots.append(u)
    twists.append(robot.camera_jacobian(q) @ u)
