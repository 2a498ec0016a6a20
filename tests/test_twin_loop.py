"""Closed loops on the twin through vservo.simulate: detected features drive the MuJoCo arm; the README loop."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest

import vservo
from test_twin_support import ROOT, small_problem
from vservo.twin import MujocoBody
from vservo.twin.loop import run_twin

pytestmark = pytest.mark.slow


def _final_error_px(traj) -> float:
    return float(np.max(np.linalg.norm(traj.pixels[-1] - traj.problem.goal_pixels, axis=1)))


@pytest.mark.parametrize("name, controller", [("panda-look-down", "ibvs"), ("ur5-approach", "ibvs"),
                                              ("panda-rotz-90", "qp")])
@pytest.mark.usefixtures("offscreen_gl")
def test_controller_drives_the_twin_to_the_goal(name: str, controller: str) -> None:
    problem = small_problem(name)  # [plant] model = "mujoco", [perception] mode = "rendered"
    run = run_twin(problem, vservo.make_controller(controller, gain=2.0))  # the perception stream's detector
    traj = run.trajectory
    assert isinstance(traj, vservo.Trajectory)
    assert traj.status == "converged", (traj.status, traj.message, _final_error_px(traj))
    assert traj.metrics.final_error_px <= problem.sim.tol_px
    assert traj.metrics.frames_missing == 0
    assert traj.t[-1] < problem.sim.t_max
    # the arm lags its command: executed velocities differ from the commands, most at the start
    lag = np.max(np.abs(traj.qdot_executed - traj.qdot), axis=1)
    assert lag[0] > 0.05 * np.max(np.abs(traj.qdot[0]))
    # the detections agree with the true projections all along
    assert traj.metrics.detection_error_px["max"] < 0.5
    n = len(traj.t)
    assert set(run.frames) == {0, n // 2, n - 1}
    assert all(f.shape == (240, 320) and f.dtype == np.uint8 for f in run.frames.values())
    assert run.frame_strip().shape == (240, 3 * 320 + 2 * 4)
    assert run.wall_s > run.sensor_s > 0 and run.real_time_factor > 0


@pytest.mark.usefixtures("offscreen_gl")
def test_simulate_runs_the_twin_from_the_problem_alone() -> None:
    """One loop: vservo.simulate on a mujoco/rendered problem is the twin run (run_twin only keeps frames)."""
    problem = small_problem("panda-look-down", **{"sim.t_max": 0.5})
    traj = vservo.simulate(problem, vservo.make_controller("ibvs", gain=2.0))
    run = run_twin(problem, vservo.make_controller("ibvs", gain=2.0))
    assert traj.status == run.status == "timeout"
    assert np.array_equal(traj.q, run.trajectory.q)  # deterministic physics, rendering and detection
    assert np.array_equal(traj.measured_pixels, run.trajectory.measured_pixels, equal_nan=True)
    # the same Trajectory and metrics as the kinematic plant
    kin = vservo.simulate(problem.with_overrides({"plant.model": "kinematic", "perception.mode": "ideal"}),
                          vservo.make_controller("ibvs", gain=2.0))
    assert type(kin) is type(traj)
    assert set(kin.metrics.to_dict()) == set(traj.metrics.to_dict())
    assert kin.q.shape[1:] == traj.q.shape[1:] and kin.qdot.shape[1:] == traj.qdot.shape[1:]
    # the twin's velocity loop lags the command; the kinematic body follows what its actuator passes on
    ideal = problem.with_overrides({"plant.model": "kinematic", "perception.mode": "ideal", "plant.actuator": "ideal"})
    exact = vservo.simulate(ideal, vservo.make_controller("ibvs", gain=2.0))
    assert np.max(np.abs(exact.qdot_executed - exact.qdot)) < 1e-9
    assert np.max(np.abs(traj.qdot_executed - traj.qdot)) > 1e-2


@pytest.mark.usefixtures("offscreen_gl")
def test_frame_hook_keeps_one_image_per_step_only_when_asked() -> None:
    problem = small_problem("panda-look-down", **{"sim.t_max": 0.2})
    body = MujocoBody(problem)
    sensor = body.sensor()
    traj = vservo.simulate(problem, vservo.make_controller("ibvs", gain=2.0), body=body, sensor=sensor)
    assert sensor.frames == [] and sensor.first_middle_last() == {}
    sensor.keep_frames = True
    traj = vservo.simulate(problem, vservo.make_controller("ibvs", gain=2.0), body=body, sensor=sensor)
    assert len(sensor.frames) == len(traj.t)
    assert not np.array_equal(sensor.frames[0], sensor.frames[-1])  # the camera moved
    assert set(sensor.first_middle_last()) == {0, len(traj.t) // 2, len(traj.t) - 1}


@pytest.mark.usefixtures("offscreen_gl")
def test_lost_target_stops_the_arm_and_ends_the_run() -> None:
    # the camera on the hand's axis: the fingers hide the marker from the first frame
    problem = small_problem("panda-look-down", **{"robot.camera_mount": {"xyz": [0.0, 0.0, 0.0]},
                                                 "sim.max_missing_frames": 3})
    traj = vservo.simulate(problem, vservo.make_controller("ibvs", gain=2.0))
    assert traj.status == "feature_lost" and traj.metrics.frames_missing == 3
    assert np.all(traj.qdot == 0.0)
    assert np.max(np.abs(traj.q - problem.q0)) < 1e-3  # stopped: the arm held still


README_BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


@pytest.mark.usefixtures("offscreen_gl")
def test_readme_real_robot_loop_runs_against_the_twin() -> None:
    """The README's real-robot snippet, as written, then its loop continued with the twin's image and joints."""
    block = next(b for b in README_BLOCKS if "controller.step(" in b and "controller.reset(" in b)
    problem = small_problem("panda-look-down")
    namespace: dict = {"vservo": vservo, "problem": problem}
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        exec(compile(block, "README.md", "exec"), namespace)
    finally:
        os.chdir(cwd)
    controller, qdot = namespace["controller"], namespace["qdot"]
    assert qdot.shape == (problem.robot.nv,)
    body = MujocoBody(problem)
    sensor = body.sensor()
    errors = []
    for _ in range(45):  # 1.5 s at 30 Hz
        body.advance(qdot, problem.sim.dt)  # the robot executes the command for one period
        q = body.q  # read the joint encoders
        m = sensor.measure(problem.robot.camera_pose(q), np.zeros(6))  # grab and detect a frame
        pixels, depths = m.pixels, m.depth  # depths: e.g. from a depth camera
        qdot = controller.step(pixels, q, depths)
        errors.append(np.max(np.linalg.norm(m.true_pixels - problem.goal_pixels, axis=1)))
    assert errors[-1] < 0.5 * errors[0]
    assert np.all(np.diff(errors[5:]) < 0.5)  # the error keeps falling once the arm is moving


@pytest.mark.usefixtures("offscreen_gl")
def test_twin_beside_the_kinematic_plant() -> None:
    from vservo.twin.report import compare_plants

    problem = small_problem("ur5-approach")
    c = compare_plants(problem, "ibvs", gain=2.0)
    assert c.status == ("converged", "converged")
    kin_t, twin_t = c.time_to_converge_s
    assert kin_t is not None and twin_t is not None
    assert abs(twin_t - kin_t) < 0.5  # same law, same gain: the twin's lag and detection change little
    assert c.peak_joint_speed[0] > 0 and c.peak_joint_speed[1] > 0
    assert 0 < c.tracking_error_rms[1] <= c.tracking_error_max[1]
    assert c.tracking_error_max[0] < c.tracking_error_max[1]  # the kinematic plant tracks without lag
    assert c.kinematic.problem.plant.model == "kinematic" and c.twin.trajectory.problem.plant.model == "mujoco"
    assert len(c.frames) == 3 and all(f.shape == (240, 320) for f in c.frames.values())
    assert set(c.as_dict()) >= {"time_to_converge_s_kinematic", "time_to_converge_s_twin", "tracking_error_max_twin",
                                "peak_joint_speed_kinematic", "status_twin", "frame_steps"}
