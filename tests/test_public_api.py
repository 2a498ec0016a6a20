"""A controller of your own through the public names only (issue 9.7): vservo.Controller, ServoState,
constraints_for, problem_from_dict, Sensor, Measurement, registered with vservo.controllers.register."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import pytest

import vservo
import vservo.controllers

PUBLIC = ("Controller", "ServoState", "ServoContext", "constraints_for", "problem_from_dict", "Sensor", "Measurement",
          "Param", "StepInfo", "InsufficientFeatures")


def test_the_names_a_custom_controller_needs_are_exported() -> None:
    for name in PUBLIC:
        assert name in vservo.__all__ and getattr(vservo, name) is not None


class ClippedIBVS(vservo.Controller):
    """Damped least-squares IBVS on the joint velocities, clipped to the problem's box bounds."""

    name = "test-clipped-ibvs"
    summary = "a user's controller (tests/test_public_api.py)"
    PARAMS: ClassVar[dict[str, vservo.Param]] = {"gain": vservo.Param(1.0, "lambda, 1/s", minimum=0.0)}

    def setup(self) -> None:
        self.boxes = [c for c in vservo.constraints_for(self.problem) if c.is_box]
        self.seen: list[int] = []

    def compute(self, state: vservo.ServoState) -> np.ndarray:
        A = state.LJ
        u = -self.params["gain"] * np.linalg.solve(A.T @ A + 1e-6 * np.eye(A.shape[1]), A.T @ state.e)
        for c in self.boxes:
            lb, ub = c.box(state, self.ctx.dt)
            u = np.clip(u, lb, ub)
        self.seen.append(int(state.index.size))
        self.last_info = vservo.StepInfo(extra={"features": int(state.index.size)})
        return u


class ExactSensor:
    """A Sensor of one's own: the exact projections as a Measurement (feature 0 lost in frames 3..7)."""

    def __init__(self, problem: vservo.Problem) -> None:
        self.problem = problem
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def measure(self, oMc: Any, twist: np.ndarray) -> vservo.Measurement:
        cam, pts = self.problem.camera, self.problem.target_points
        proj = cam.project(oMc, pts)
        true = cam.to_pixels(proj.xy)
        given = true.copy()
        if 3 <= self.k < 8:
            given[0] = np.nan
        self.k += 1
        return vservo.Measurement(pixels=given, true_pixels=true, depth=proj.depth)


@pytest.fixture
def registered() -> Iterator[str]:
    vservo.controllers.register(ClippedIBVS)
    try:
        yield ClippedIBVS.name
    finally:
        vservo.controllers._REGISTRY.pop(ClippedIBVS.name, None)  # leave the registry as it was


@pytest.mark.parametrize("robot", ["free", "panda"])
def test_a_custom_controller_runs_through_simulate(registered: str, robot: str) -> None:
    data: dict[str, Any] = {
        "camera": {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0},
        "target": {"points": [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]},
        "limits": {"image_margin_px": 5.0},
        "sim": {"dt": 0.01, "t_max": 6.0, "tol_px": 0.5},
    }
    if robot == "free":
        data |= {"robot": {"type": "free"}, "start": {"camera": {"xyz": [0.05, 0.0, -1.0], "rpy": [0.0, 0.0, 0.0]}},
                 "goal": {"camera": {"xyz": [0.0, 0.0, -0.8], "rpy": [0.0, 0.0, 0.3]}}}
    else:
        data |= {"robot": {"type": "example-robot-data", "name": "panda", "camera_frame": "panda_hand_tcp",
                           "q0": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8],
                           "locked_joints": ["panda_finger_joint1", "panda_finger_joint2"]},
                 "target": {"points": [[0.45, -0.05, 0.0], [0.55, -0.05, 0.0], [0.55, 0.05, 0.0],
                                       [0.45, 0.05, 0.0]]},
                 "goal": {"q": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 1.0]}}
    problem = vservo.problem_from_dict(data, name=f"custom-{robot}")
    assert registered in vservo.available_controllers()
    controller = vservo.make_controller(registered, gain=2.0)
    assert isinstance(controller, ClippedIBVS)
    traj = vservo.simulate(problem, controller, sensor=ExactSensor(problem))
    assert traj.metrics.status == "converged", traj.metrics.to_dict()
    assert traj.metrics.controller == registered
    assert controller.seen[3:8] == [3] * 5 and controller.seen[0] == 4  # it worked on what it had
