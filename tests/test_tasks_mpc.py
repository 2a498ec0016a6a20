"""The MPC on the polar and moments tasks (controllers/mpc/task_map.py), and qp and mpc under saturation
(``scale_task``): a turn about the optical axis in place under the standard suite's velocity and
acceleration limits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vservo.controllers import make_controller
from vservo.controllers.mpc.task_map import TaskMap
from vservo.problem import load_problem
from vservo.simulate import simulate
from vservo.state import Task
from vservo.suites import FREE_CAMERA_LIMITS

ROOT = Path(__file__).resolve().parents[1]
ROTZ_180 = ROOT / "problems/seed/rotz-180.toml"
ROTZ_1 = ROOT / "problems/rotz/rotz-1p0.toml"
TURN_170 = ROOT / "problems/rotz/rotz-170-polar.toml"
RECTANGLE = [[-0.15, -0.075, 0.0], [0.15, -0.075, 0.0], [0.15, 0.075, 0.0], [-0.15, 0.075, 0.0]]
#: the standard suite's free camera: 0.5 m/s, 1.5 rad/s, 2 m/s^2, 6 rad/s^2, clipped
LIMITED = {**FREE_CAMERA_LIMITS, "plant.actuator": "clip"}


def _points(rng: np.random.Generator, n: int = 5) -> np.ndarray:
    return rng.uniform(-0.4, 0.4, size=(n, 2)) + np.array([0.05, -0.03])


@pytest.mark.parametrize("kind", ["polar", "moments"])
def test_task_map_jacobian_matches_finite_differences(kind: str) -> None:
    rng = np.random.default_rng(3)
    goal = _points(rng)
    tm = TaskMap(Task(kind, goal, np.full(len(goal), 1.2)), len(goal))
    xy = np.stack([_points(rng).ravel() for _ in range(3)])  # three stages
    tm.now(xy[0])
    s, D = tm.apply(xy)
    assert D is not None and s.shape == (3, tm.size) and D.shape == (3, tm.size, xy.shape[1])
    h = 1e-7
    for k in range(3):
        fd = np.empty((tm.size, xy.shape[1]))
        for j in range(xy.shape[1]):
            up, dn = xy.copy(), xy.copy()
            up[k, j] += h
            dn[k, j] -= h
            fd[:, j] = (tm.apply(up)[0][k] - tm.apply(dn)[0][k]) / (2 * h)
        np.testing.assert_allclose(D[k], fd, rtol=1e-5, atol=1e-6)


def test_task_map_angles_stay_on_the_branch_of_now_across_pi() -> None:
    goal = np.array([[0.2, 0.1], [-0.1, 0.2], [-0.2, -0.1], [0.15, -0.2]])
    tm = TaskMap(Task("polar", goal, np.ones(4)), 4)
    start = np.array([[-0.3, 0.01]])  # theta just below pi
    turned = []  # the point turned on across theta = pi (atan2 jumps to -pi there)
    for a in np.linspace(0.0, 0.5, 6):
        c, si = np.cos(a), np.sin(a)
        turned.append(start @ np.array([[c, si], [-si, c]]))
    xy = np.zeros((6, 8))
    xy[:, :2] = np.concatenate(turned)
    xy[:, 2:] = goal[1:].ravel()
    tm.now(xy[0])
    theta = tm.apply(xy)[0][:, 1]
    assert np.all(np.diff(theta) > 0) and theta[-1] > np.pi  # continuous, past pi, no jump of 2 pi
    np.testing.assert_allclose(np.diff(theta), 0.1, atol=1e-9)


def test_task_now_gives_the_wrapped_error_and_the_points_task_is_the_identity() -> None:
    goal = np.array([[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0], [0.0, -0.2]])
    polar = TaskMap(Task("polar", goal, np.ones(4)), 4)
    s, e = polar.now(-goal.ravel())  # every point turned by pi
    np.testing.assert_allclose(np.abs(e[1::2]), np.pi, atol=1e-12)
    assert len(set(np.sign(e[1::2]))) == 1  # one common branch: all turn the same way
    points = TaskMap(Task("points", goal, np.ones(4)), 4)
    xy = np.ones((2, 8))
    out, D = points.apply(xy)
    assert out is xy and D is None and points.size == 8


@pytest.mark.slow
@pytest.mark.parametrize("rti", [False, True])
def test_mpc_turns_in_place_on_polar_features(rti: bool) -> None:
    problem = load_problem(ROTZ_180, {"task.features": "polar"})
    m = simulate(problem, make_controller("mpc", rti=rti)).metrics
    assert m.status == "converged" and m.converged
    assert m.max_retreat_m < 1e-3 and m.camera_path_m < 1e-2
    assert m.lookahead_s == pytest.approx(1.0)


def test_mpc_turns_a_rectangle_in_place_on_moments() -> None:
    problem = load_problem(ROTZ_1, {"target.points": RECTANGLE, "task.features": "moments"})
    m = simulate(problem, make_controller("mpc", rti=True)).metrics
    assert m.status == "converged" and m.converged
    assert m.max_retreat_m < 1e-3 and m.camera_path_m < 1e-2


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["qp", "mpc"])
def test_a_170_degree_turn_costs_little_camera_path_under_the_standard_limits(controller: str) -> None:
    """The issue's bound: at most 0.3 m of camera path (0.000 m measured for both) on problems/rotz/rotz-170-polar."""
    limited = simulate(load_problem(TURN_170, LIMITED), make_controller(controller)).metrics
    assert limited.status == "converged" and limited.converged
    assert limited.camera_path_m < 0.3 and limited.max_retreat_m < 0.01
    assert limited.peak_angular_speed_rad_s <= 1.5 * (1 + 1e-6)  # the velocity limit held, by the controller
    # qp's rotation rows alone keep it turning in place (0.000 m unscaled): the scaling is shown without them
    alone = {"rotation_weight": 0.0} if controller == "qp" else {}
    unscaled = simulate(load_problem(TURN_170, LIMITED),
                        make_controller(controller, scale_task="off", **alone)).metrics
    assert unscaled.camera_path_m > 0.5  # without scaling: a lateral detour of about a metre


def test_scale_task_auto_leaves_the_points_task_alone() -> None:
    problem = load_problem(ROTZ_1, LIMITED)
    auto = simulate(problem, make_controller("qp")).metrics
    off = simulate(problem, make_controller("qp", scale_task="off")).metrics
    assert auto.camera_path_m == off.camera_path_m and auto.steps == off.steps
