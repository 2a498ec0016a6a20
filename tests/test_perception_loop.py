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
    lost_view_deg: float | None  # at the first frame with a feature missing: optical axis vs the target's normal


def view_angle_deg(problem: Problem, oMc) -> float:
    """Angle between the camera's optical axis and the target plane's normal (0: facing it, 90: edge-on)."""
    pts = problem.target_points - problem.target_points.mean(axis=0)
    normal = np.linalg.svd(pts)[2][2]
    return float(np.degrees(np.arccos(min(1.0, abs(float(oMc.rotation[:, 2] @ normal))))))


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
    lost_view: float | None = None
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
            if lost_view is None:
                lost_view = view_angle_deg(problem, oMc)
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
    return LoopResult(status, k, err, sensor.frames_missing, sensor.detection_error_px(), lost_view)


def _ideal(problem: Problem) -> Problem:
    return problem.with_overrides({"perception.mode": "ideal"})


# Where qp's path (found with exact features) turns the target nearly edge-on to the camera, no marker
# detector sees it: the run ends feature_lost there. Known on rotz-180 (the free camera swings to within
# 0.1 m of the target's plane, looking across it at ~84 deg).
GRAZING_DEG = 75.0


@pytest.mark.slow
def test_qp_converges_on_the_perception_suite_as_on_ideal_perception():
    files = suite_files("perception")
    assert len(files) >= 10
    rows = []
    for path in files:
        problem = load_problem(path)
        ideal = simulate(_ideal(problem), make_controller("qp")).metrics.status
        rows.append((problem.name, ideal, rendered_loop(problem, "qp")))
    table = "\n".join(f"{name:34s} ideal {ideal:13s} rendered {r.status:13s} final {r.final_error_px:.3f} px "
                      f"missing {r.frames_missing} lost at {r.lost_view_deg} deg, detection {r.detection_error_px}"
                      for name, ideal, r in rows)
    ideal_ok = {name for name, ideal, _ in rows if ideal == "converged"}
    rendered_ok = {name for name, _, r in rows if r.status == "converged"}
    assert len(ideal_ok) >= 10, table
    assert rendered_ok <= ideal_ok, table
    for name, _, r in rows:
        if name in ideal_ok and name not in rendered_ok:  # only lost where the target was edge-on
            assert r.status == "feature_lost" and r.lost_view_deg is not None and r.lost_view_deg > GRAZING_DEG, table
        if r.status == "converged":  # a corner of a marker seen at ~75 deg may be reported missing now and then
            assert r.frames_missing <= 0.02 * r.steps and r.detection_error_px is not None, table
            assert r.detection_error_px["median"] < 0.1, table
    assert len(ideal_ok - rendered_ok) <= 1, table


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


@pytest.mark.slow
def test_qp_converges_through_the_harsh_camera():
    """Noise 8, a 10 ms exposure while turning, a strong lens whose calibration is 5 % off."""
    problem = load_problem(suite_files("perception-harsh")[0].parent / "rotz-90-harsh.toml")
    assert problem.perception.exposure_s > 0 and problem.camera.distortion != problem.perception.distortion
    result = rendered_loop(problem, "qp")
    assert result.status == "converged", result
    assert result.detection_error_px is not None and result.detection_error_px["median"] < 0.3
