"""Closed loop with rendered perception: qp converges on the perception suite as it does on ideal features.

``rendered_loop`` drives the loop itself (sensor.measure -> controller.step -> robot.integrate), so
the rendered sensor is tested whether or not ``vservo.simulate`` picks its sensor from
``perception.mode`` on this branch; ``test_simulate_runs_rendered_perception`` checks the simulator
once it does.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np
import pytest

from vservo import make_controller, simulate
from vservo.perception import RenderedSensor
from vservo.problem import Problem, load_problem
from vservo.suites import suite_files


@dataclass
class LoopResult:
    status: str
    steps: int
    final_error_px: float
    frames_missing: int
    detection_error_px: dict[str, float] | None


def rendered_loop(problem: Problem, controller_name: str, **params: float) -> LoopResult:
    """The kinematic loop of simulate.py with the rendered sensor in place of exact projections.

    A frame with a feature not found stops the robot for that step; ``sim.max_missing_frames`` such
    frames in a row end the run as ``feature_lost``.
    """
    sim, robot, camera = problem.sim, problem.robot, problem.camera
    controller = make_controller(controller_name, **params)
    controller.reset(problem)
    sensor = RenderedSensor(problem)
    q = problem.q0.copy()
    twist = np.zeros(6)
    missing_run = 0
    lo, hi = robot.position_lower, robot.position_upper
    n_steps = int(round(sim.t_max / sim.dt))
    status, err = "timeout", np.inf
    for k in range(n_steps + 1):
        oMc = robot.camera_pose(q)
        proj = camera.project(oMc, problem.target_points)
        uv = camera.to_pixels(proj.xy)
        err = float(np.max(np.linalg.norm(uv - problem.goal_pixels, axis=1))) if proj.all_in_front else np.inf
        if not proj.all_in_front or np.min(camera.margins_px(uv)) < 0.0:
            status = "feature_lost"
            break
        if err <= sim.tol_px:
            status = "converged"
            break
        if k == n_steps:
            break
        m = sensor.measure(oMc, twist)
        if not np.all(np.isfinite(m.pixels)):
            missing_run += 1
            if missing_run >= sim.max_missing_frames:
                status = "feature_lost"
                break
            u = np.zeros(robot.nv)
        else:
            missing_run = 0
            u = np.asarray(controller.step(m.pixels, q, m.depth), dtype=float)
            if controller.last_info.failed:
                u = np.zeros(robot.nv)
        twist = robot.camera_jacobian(q) @ u
        q = robot.integrate(q, u, sim.dt)
        if np.any((q < lo) | (q > hi)):
            status = "joint_limit"
            break
    return LoopResult(status, k, err, sensor.frames_missing, sensor.detection_error_px())


def _ideal(problem: Problem) -> Problem:
    return problem.with_overrides({"perception.mode": "ideal"})


@pytest.mark.slow
def test_qp_converges_on_the_perception_suite_as_on_ideal_perception():
    files = suite_files("perception")
    assert len(files) >= 10
    rows = []
    for path in files:
        problem = load_problem(path)
        ideal = simulate(_ideal(problem), make_controller("qp")).metrics.status
        rendered = rendered_loop(problem, "qp")
        rows.append((problem.name, ideal, rendered.status, rendered.final_error_px, rendered.frames_missing,
                     rendered.detection_error_px))
    table = "\n".join(f"{r[0]:34s} ideal {r[1]:13s} rendered {r[2]:13s} final {r[3]:.3f} px missing {r[4]} "
                      f"detection {r[5]}" for r in rows)
    ideal_ok = {r[0] for r in rows if r[1] == "converged"}
    rendered_ok = {r[0] for r in rows if r[2] == "converged"}
    assert ideal_ok, table
    assert rendered_ok == ideal_ok, table
    for r in rows:
        if r[2] == "converged":
            assert r[5] is not None and r[5]["median"] < 0.2, table


def test_rendered_loop_converges_on_a_rotation_with_every_frame_detected():
    problem = load_problem(suite_files("perception")[0].parent / "rotz-90-rendered.toml")
    result = rendered_loop(problem, "qp")
    assert result.status == "converged", result
    assert result.frames_missing == 0
    assert result.detection_error_px is not None and result.detection_error_px["median"] < 0.1


def test_simulate_runs_rendered_perception():
    """Once simulate.py takes its sensor from perception.mode (the plant stream's integration)."""
    from vservo.metrics import Metrics

    if "detection_error_px" not in inspect.signature(Metrics).parameters:
        pytest.skip("vservo.simulate does not run rendered perception on this branch (plant stream's sensor seam)")
    problem = load_problem(suite_files("perception")[0].parent / "rotz-90-rendered.toml")
    m = simulate(problem, make_controller("qp")).metrics
    assert m.status == "converged"
    assert m.frames_missing == 0
    assert m.detection_error_px["median"] < 0.1
