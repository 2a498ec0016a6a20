"""Closed loops on the twin: ibvs on rendered, detected features drives the MuJoCo arm; the README's loop."""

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


@pytest.mark.parametrize("name, controller", [("panda-look-down", "ibvs"), ("ur5-approach", "ibvs"),
                                              ("panda-rotz-90", "qp")])
def test_controller_drives_the_twin_to_the_goal(name: str, controller: str) -> None:
    problem = small_problem(name)
    run = run_twin(problem, vservo.make_controller(controller, gain=2.0))  # the perception stream's detector
    assert run.status == "converged", (run.status, run.final_error_px)
    assert run.final_error_px <= problem.sim.tol_px
    assert run.frames_missing == 0
    assert run.simulated_s < problem.sim.t_max
    # the arm lags its command: executed velocities differ from the commands, most at the start
    lag = np.max(np.abs(run.velocity - run.command), axis=1)
    assert lag[0] > 0.05 * np.max(np.abs(run.command[0]))
    # the detections agree with the true projections all along
    err = np.linalg.norm(run.pixels - run.true_pixels, axis=2)
    assert np.nanmax(err) < 0.5
    assert set(run.frames) == {0, len(run.t) // 2, len(run.t) - 1}
    assert all(f.shape == (240, 320) and f.dtype == np.uint8 for f in run.frames.values())
    assert run.frame_strip().shape == (240, 3 * 320 + 2 * 4)


def test_lost_target_stops_the_arm_and_ends_the_run() -> None:
    # the camera on the hand's axis: the fingers hide the marker from the first frame
    problem = small_problem("panda-look-down", **{"robot.camera_mount": {"xyz": [0.0, 0.0, 0.0]},
                                                 "sim.max_missing_frames": 3})
    run = run_twin(problem, vservo.make_controller("ibvs", gain=2.0))
    assert run.status == "feature_lost" and run.frames_missing == 3
    assert np.all(run.command == 0.0)
    assert np.max(np.abs(run.q - problem.q0)) < 1e-3  # stopped: the arm held still


README_BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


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


def test_twin_beside_the_kinematic_plant() -> None:
    from vservo.twin.report import compare_plants

    problem = small_problem("ur5-approach")
    c = compare_plants(problem, "ibvs", gain=2.0)
    assert c.status == ("converged", "converged")
    kin_t, twin_t = c.time_to_converge_s
    assert kin_t is not None and twin_t is not None
    assert abs(twin_t - kin_t) < 0.5  # same law, same gain: the twin's lag and detection change little
    assert c.peak_joint_speed[0] > 0 and c.peak_joint_speed[1] > 0
    assert 0 < c.tracking_error_rms <= c.tracking_error_max
    assert c.frames.shape == (240, 3 * 320 + 8) and c.frames.dtype == np.uint8
    assert set(c.as_dict()) >= {"time_to_converge_s_kinematic", "time_to_converge_s_twin", "tracking_error_max"}
