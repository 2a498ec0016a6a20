"""Every controller works on the features it has (docs/perception.md; issue 11.9, issue 12.3).

A frame with NaN pixel rows gives the controller only the usable features (``ServoState.index``);
ibvs, partitioned, pbvs and qp command a finite velocity from them (ibvs and qp: the command of the
same problem with those target points alone), stop the robot below ``MIN_FEATURES`` usable points,
recover on the next good frame, and a closed loop with a feature hidden for a while still converges.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vservo import load_problem, make_controller, simulate
from vservo.problem import Problem, problem_from_dict
from vservo.sensing import IdealSensor, Measurement
from vservo.state import MIN_FEATURES

ROOT = Path(__file__).resolve().parents[1]
FREE = load_problem(ROOT / "problems/visp/complex.toml")
PANDA = problem_from_dict({
    "robot": {"type": "example-robot-data", "name": "panda", "camera_frame": "panda_hand_tcp",
              "q0": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8], "locked_joints": ["panda_finger_joint1",
                                                                           "panda_finger_joint2"]},
    "target": {"points": [[0.45, -0.05, 0.0], [0.55, -0.05, 0.0], [0.55, 0.05, 0.0], [0.45, 0.05, 0.0]]},
    "goal": {"q": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 1.0]},
    "limits": {"image_margin_px": 5.0, "retreat_max_m": 0.1},
}, name="panda-missing")
PROBLEMS = {"free": FREE, "panda": PANDA}
CONTROLLERS = ("ibvs", "partitioned", "pbvs", "qp")
#: the controllers' parameters that leave their step on the image alone (qp: no rotation rows, whose pose estimate
#: of the goal comes from every goal point)
IMAGE_ONLY: dict[str, dict[str, Any]] = {"qp": {"rotation_weight": 0.0}}


def _controller(name: str, problem: Problem, **params: Any):
    c = make_controller(name, **params)
    c.reset(problem)
    return c


def _subset(problem: Problem, keep: list[int]) -> Problem:
    """The same problem with only the target points ``keep`` (in order)."""
    data = copy.deepcopy(problem.data)
    data["target"]["points"] = [data["target"]["points"][i] for i in keep]
    return problem_from_dict(data, name=f"{problem.name}-subset")


def _hidden(problem: Problem, rows: list[int]) -> tuple[np.ndarray, np.ndarray]:
    px, d = problem.measure(problem.q0)
    px[rows] = np.nan
    return px, d


@pytest.mark.parametrize("pname", PROBLEMS)
@pytest.mark.parametrize("name", CONTROLLERS)
def test_one_missing_feature_gives_a_finite_command(name: str, pname: str) -> None:
    problem = PROBLEMS[pname]
    c = _controller(name, problem)
    px, d = _hidden(problem, [1])
    u = c.step(px, problem.q0, d)
    assert u.shape == (problem.robot.nv,)
    assert np.all(np.isfinite(u)) and np.linalg.norm(u) > 0
    assert not c.last_info.failed and not c.last_info.unusable, c.last_info.message


@pytest.mark.parametrize("pname", PROBLEMS)
@pytest.mark.parametrize("name", ["ibvs", "qp"])
@pytest.mark.parametrize("missing", [0, 1, 2, 3])
def test_the_command_is_that_of_the_subset_alone(name: str, pname: str, missing: int) -> None:
    problem = PROBLEMS[pname]
    keep = [i for i in range(4) if i != missing]
    px, d = _hidden(problem, [missing])
    # qp's rotation rows estimate the goal pose from the whole goal image, which a subset problem cannot
    params = IMAGE_ONLY.get(name, {})
    u = _controller(name, problem, **params).step(px, problem.q0, d)
    sub = _subset(problem, keep)
    px_s, d_s = sub.measure(sub.q0)
    u_s = _controller(name, sub, **params).step(px_s, sub.q0, d_s)
    np.testing.assert_allclose(px_s, px[keep], atol=1e-9)
    np.testing.assert_allclose(u, u_s, rtol=1e-5, atol=1e-7 * max(1.0, float(np.abs(u_s).max())))


def test_qp_visibility_rows_bind_on_the_usable_features_only() -> None:
    """A 70 px margin: at the start points 2 and 3 are 65 px from the bottom. With point 2 lost, the
    bound binds on point 3 and not on the missing point (whose last position would violate it)."""
    problem = FREE.with_overrides({"limits.image_margin_px": 70.0})
    assert np.all(problem.camera.margins_px(problem.measure(problem.q0)[0])[2:] < 70.0)
    px, d = _hidden(problem, [2])
    c = _controller("qp", problem, **IMAGE_ONLY["qp"])
    u = c.step(px, problem.q0, d)
    assert np.all(np.isfinite(u)) and not c.last_info.failed, c.last_info.message
    assert "visibility[p3.bottom]" in c.last_info.active
    assert not any("[p2." in r for r in c.last_info.active + list(c.last_info.relaxed))
    sub = _subset(problem, [0, 1, 3])
    px_s, d_s = sub.measure(sub.q0)
    u_s = _controller("qp", sub, **IMAGE_ONLY["qp"]).step(px_s, sub.q0, d_s)
    np.testing.assert_allclose(u, u_s, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("pname", PROBLEMS)
@pytest.mark.parametrize("name", CONTROLLERS)
@pytest.mark.parametrize("hidden", [[0, 2], [0, 1, 3]], ids=["two", "three"])
def test_below_min_features_the_robot_stops(name: str, pname: str, hidden: list[int]) -> None:
    # MIN_FEATURES = 3 (three points fix the camera's six degrees of freedom): with two or fewer of
    # four the frame is unusable and the command is zero.
    assert 4 - len(hidden) < MIN_FEATURES
    problem = PROBLEMS[pname]
    c = _controller(name, problem)
    px, d = _hidden(problem, hidden)
    u = c.step(px, problem.q0, d)
    assert np.all(u == 0.0) and c.last_info.unusable
    assert f"{4 - len(hidden)} of 4 features" in c.last_info.message


@pytest.mark.parametrize("pname", PROBLEMS)
@pytest.mark.parametrize("name", CONTROLLERS)
def test_a_good_frame_after_bad_ones_gives_the_good_command(name: str, pname: str) -> None:
    problem = PROBLEMS[pname]
    c = _controller(name, problem)
    px, d = problem.measure(problem.q0)
    u_one = c.step(_hidden(problem, [3])[0], problem.q0, d)  # one missing: usable
    assert np.all(np.isfinite(u_one)) and not c.last_info.unusable
    c.step(_hidden(problem, [0, 1, 3])[0], problem.q0, d)  # unusable
    assert c.last_info.unusable
    u = c.step(px, problem.q0, d)
    u_ref = _controller(name, problem).step(px, problem.q0, d)
    assert np.all(np.isfinite(u)) and not c.last_info.unusable and not c.last_info.failed
    np.testing.assert_allclose(u, u_ref, rtol=1e-4, atol=1e-6 * max(1.0, float(np.abs(u_ref).max())))


class HidingSensor:
    """The ideal sensor, with target point ``row`` not found in frames ``start`` … ``start + frames - 1``."""

    def __init__(self, problem: Problem, row: int, start: int = 5, frames: int = 20) -> None:
        self.inner = IdealSensor(problem)
        self.row, self.start, self.frames = row, start, frames
        self.reset()

    def reset(self) -> None:
        self.inner.reset()
        self.k = 0
        self.hidden = 0

    def measure(self, oMc: Any, twist: np.ndarray) -> Measurement:
        meas = self.inner.measure(oMc, twist)
        if self.start <= self.k < self.start + self.frames:
            meas.pixels = meas.pixels.copy()
            meas.pixels[self.row] = np.nan
            self.hidden += 1
        self.k += 1
        return meas


@pytest.mark.parametrize("pname", PROBLEMS)
@pytest.mark.parametrize("name", ["ibvs", "qp"])
def test_a_loop_with_a_feature_hidden_for_twenty_frames_converges(name: str, pname: str) -> None:
    problem = PROBLEMS[pname]
    sensor = HidingSensor(problem, row=2)
    traj = simulate(problem, make_controller(name), sensor=sensor)
    assert sensor.hidden == 20
    assert np.isnan(traj.measured_pixels[5:25, 2]).all()  # the run recorded what the controller was given
    assert traj.metrics.status == "converged", traj.metrics.to_dict()
    assert traj.metrics.converged
