"""The closed loop: trajectory layout, physical stops, failing controllers, seeded noise, metrics."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from vservo import make_controller, simulate
from vservo.controllers.base import Controller, Param, StepInfo
from vservo.metrics import Metrics
from vservo.problem import load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
ROTZ = ROOT / "problems/seed/rotz-90.toml"


class Constant(Controller):
    """Test double: a constant velocity, optionally failing or raising after some steps."""

    name = "constant"
    PARAMS: ClassVar[dict[str, Param]] = {}

    def __init__(self, u, fail_after: int | None = None, raise_after: int | None = None, **params) -> None:
        super().__init__(**params)
        self.u, self.fail_after, self.raise_after, self.calls = np.asarray(u, dtype=float), fail_after, raise_after, 0

    def compute(self, state) -> np.ndarray:
        self.calls += 1
        if self.raise_after is not None and self.calls > self.raise_after:
            raise RuntimeError("boom")
        failed = self.fail_after is not None and self.calls > self.fail_after
        self.last_info = StepInfo(failed=failed, message="no solution" if failed else "")
        return self.u.copy()


def _short(path: Path = ROTZ, **sim) -> object:
    return load_problem(path, {f"sim.{k}": v for k, v in sim.items()})


def _layout_ok(traj) -> None:
    n = traj.steps
    assert len(traj.t) == len(traj.q) == len(traj.oMc) == len(traj.pixels) == len(traj.depth) == n + 1
    assert len(traj.qdot) == len(traj.twist) == len(traj.step_time_us) == len(traj.step_info) == n
    assert len(traj.measured_pixels) == len(traj.depth_used) == n


def test_timeout_run_layout_and_metrics() -> None:
    p = _short(t_max=0.2)
    traj = simulate(p, make_controller("ibvs"))
    assert traj.status == "timeout" and traj.steps == 20
    _layout_ok(traj)
    m = traj.metrics
    assert set(m.to_dict()) == set(Metrics.keys())
    assert m.time_to_converge_s is None and not m.converged
    np.testing.assert_allclose(traj.t, np.arange(21) * 0.01)
    # retreat as docs/conventions.md: mean depth above max(mean Z(0), mean Z*)
    ref = max(traj.depth[0].mean(), p.goal_depth.mean())
    np.testing.assert_allclose(traj.retreat_m, np.maximum(0, traj.depth.mean(axis=1) - ref))
    assert m.max_retreat_m == pytest.approx(traj.retreat_m.max())


def test_a_raising_controller_stops_the_robot_as_solver_failed() -> None:
    traj = simulate(_short(), Constant(np.full(6, 0.01), raise_after=3))
    assert traj.status == "solver_failed" and "boom" in traj.message
    _layout_ok(traj)
    assert np.allclose(traj.qdot[-1], 0.0) and np.allclose(traj.q[-1], traj.q[-2])
    assert traj.step_info[-1]["failed"]


def test_consecutive_failed_steps_end_the_run_and_stop_the_robot() -> None:
    ctrl = Constant(np.full(6, 0.01), fail_after=2)
    traj = simulate(_short(), ctrl, max_failures=3)
    assert traj.status == "solver_failed" and "3 consecutive failed steps" in traj.message
    _layout_ok(traj)
    assert traj.steps == 5
    assert np.allclose(traj.qdot[2:], 0.0) and not np.allclose(traj.qdot[:2], 0.0)


def test_non_finite_command_stops_the_robot_as_failed_steps() -> None:
    # Controller.step never returns a non-finite command (issue 11.9): it stops the robot and counts
    # the step as failed, so the run ends as solver_failed after max_failures such steps
    traj = simulate(_short(), Constant([np.nan, 0, 0, 0, 0, 0]))
    assert traj.status == "solver_failed" and "non-finite command" in traj.message
    assert np.all(np.isfinite(traj.qdot)) and np.allclose(traj.qdot, 0.0)
    _layout_ok(traj)


def test_a_feature_leaving_the_image_is_feature_lost() -> None:
    traj = simulate(_short(), Constant([0.5, 0, 0, 0, 0, 0]))  # slides sideways until a point leaves
    assert traj.status == "feature_lost"
    assert traj.metrics.min_image_margin_px < 0 and traj.metrics.visibility_violation_px > 10.0


def test_joint_limit_stops_an_arm() -> None:
    from vservo.robots import ArmCamera

    q0 = [0.0, -1.2, 1.5, -1.9, -1.57, 6.2]  # the last wrist joint 0.08 rad inside its +2 pi limit
    arm = ArmCamera.from_example_robot_data("ur5", "tool0")
    oMc = arm.camera_pose(np.array(q0))
    square = [[-0.05, -0.05, 0.5], [0.05, -0.05, 0.5], [0.05, 0.05, 0.5], [-0.05, 0.05, 0.5]]
    data = {
        "robot": {"type": "example-robot-data", "name": "ur5", "camera_frame": "tool0", "q0": q0},
        "target": {"points": [oMc.act(np.array(c)).tolist() for c in square]},
        "goal": {"q": q0[:5] + [6.0]},
    }
    p = problem_from_dict(data)
    u = np.zeros(6)
    u[5] = 1.0  # turns about the optical axis until the joint passes its limit
    traj = simulate(p, Constant(u))
    assert traj.status == "joint_limit" and "wrist_3" in traj.message
    assert traj.steps == 9
    assert traj.metrics.joint_limit_violation_rad > 0
    _layout_ok(traj)


def test_noise_is_seeded() -> None:
    a = simulate(_short(t_max=0.1, noise_px=1.0, seed=3), make_controller("ibvs"))
    b = simulate(_short(t_max=0.1, noise_px=1.0, seed=3), make_controller("ibvs"))
    c = simulate(_short(t_max=0.1, noise_px=1.0, seed=4), make_controller("ibvs"))
    np.testing.assert_array_equal(a.measured_pixels, b.measured_pixels)
    assert not np.allclose(a.measured_pixels, c.measured_pixels)
    assert np.std(a.measured_pixels - a.pixels[:-1]) == pytest.approx(1.0, rel=0.3)


@pytest.mark.slow
def test_limit_violation_makes_a_converged_run_not_converged() -> None:
    traj = simulate(load_problem(ROTZ), make_controller("ibvs"))  # retreats 0.42 m, the bound is 0.1 m
    m = traj.metrics
    assert m.status == "converged" and not m.converged
    assert m.retreat_violation_m == pytest.approx(m.max_retreat_m - 0.1)
    assert m.final_error_px <= 0.5 and m.time_to_converge_s == pytest.approx(traj.t[-1])


def test_controller_works_outside_the_simulator() -> None:
    """A user's own loop: reset from a problem, then pixels + q (+ depths) in, velocity out."""
    p = _short()
    ctrl = make_controller("ibvs", gain=2.0)
    ctrl.reset(p)
    q = p.q0.copy()
    for _ in range(50):
        pixels, depth = p.measure(q)
        u = ctrl.step(pixels, q, depth)
        q = p.robot.integrate(q, u, 0.01)
    err = np.linalg.norm(p.measure(q)[0] - p.goal_pixels, axis=1)
    start = np.linalg.norm(p.measure(p.q0)[0] - p.goal_pixels, axis=1)
    assert np.all(err < 0.5 * start)
