"""The camera's rotation error as task rows (qp's ``rotation_weight``) and the MPC's pose-path reference
(``reference = "pose"``): what leads both out of the points' stationary points, the π turn about the optical axis
and the large 3-D rotations of ``benchmarks/large_rotations.py``."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from vservo.controllers import make_controller
from vservo.controllers.mpc.pose_path import PosePath
from vservo.controllers.rotation_rows import RotationRows
from vservo.problem import Problem, load_problem
from vservo.robots import FreeCamera
from vservo.simulate import simulate
from vservo.state import ServoContext, ServoState
from vservo.suites import FREE_CAMERA_LIMITS

ROOT = Path(__file__).resolve().parents[1]
ROTZ_180 = ROOT / "problems/seed/rotz-180.toml"
TURN_170 = ROOT / "problems/rotz/rotz-170-polar.toml"
LIMITED = {**FREE_CAMERA_LIMITS, "plant.actuator": "clip"}
sys.path.insert(0, str(ROOT / "benchmarks"))


def _state(problem: Problem, ctx: ServoContext, oMc: pin.SE3) -> ServoState:
    """The ideal sensor's state of a free camera at ``oMc``."""
    proj = problem.camera.project(oMc, problem.target_points)
    return ctx.observe(problem.camera.to_pixels(proj.xy), FreeCamera.configuration(oMc), proj.depth)


def _tilted(problem: Problem) -> pin.SE3:
    return problem.start_pose * pin.exp6(pin.Motion(np.array([0.05, -0.03, 0.02, 0.1, -0.15, 2.0])))


@pytest.fixture()
def turn_170() -> Problem:
    return load_problem(TURN_170, {"task.features": "points"})


def test_rotation_error_is_the_true_one_and_vanishes_at_the_goal(turn_170: Problem) -> None:
    ctx = ServoContext(turn_170)
    rows = RotationRows(ctx, turn_170.target_points, 1.0)
    oMc = _tilted(turn_170)
    A, e = rows.rows(_state(turn_170, ctx, oMc))
    true = pin.log3(turn_170.goal_pose.actInv(oMc).rotation)
    assert rows.theta_u is not None
    np.testing.assert_allclose(rows.theta_u, true, atol=1e-6)  # PnP on the ideal sensor's points
    assert np.linalg.norm(e) == pytest.approx(rows.scale * np.linalg.norm(true), rel=1e-6)
    _, e_goal = rows.rows(_state(turn_170, ctx, turn_170.goal_pose))
    assert np.linalg.norm(e_goal) < 1e-6 * rows.scale  # the law's fixed point is the goal image's


def test_rotation_rows_are_the_rate_of_their_error(turn_170: Problem) -> None:
    ctx = ServoContext(turn_170)
    rows = RotationRows(ctx, turn_170.target_points, 0.7)
    oMc = _tilted(turn_170)
    A, e = rows.rows(_state(turn_170, ctx, oMc))
    assert A.shape == (3, 6)
    u = np.array([0.2, -0.1, 0.05, 0.3, 0.2, -0.4])
    h = 1e-6
    moved = oMc * pin.exp6(pin.Motion(h * u))  # the twist in the camera frame
    _, e_h = rows.rows(_state(turn_170, ctx, moved))
    np.testing.assert_allclose((e_h - e) / h, A @ u, rtol=1e-4, atol=1e-7)


def test_rotation_rows_lose_no_run_when_the_pose_cannot_be_fixed(turn_170: Problem) -> None:
    ctx = ServoContext(turn_170)
    rows = RotationRows(ctx, turn_170.target_points, 1.0)
    state = _state(turn_170, ctx, _tilted(turn_170))
    few = ServoState(pixels=state.pixels[:2], xy=state.xy[:2], depth=state.depth[:2], q=state.q, oMc=state.oMc,
                     J=state.J, L=state.L[:4], e=state.e[:4], t=state.t, index=state.index[:2])
    assert rows.rows(few) is None and rows.theta_u is None


def test_pose_path_runs_from_the_image_now_to_the_goal_image(turn_170: Problem) -> None:
    ctx = ServoContext(turn_170)
    path = PosePath(ctx, turn_170.target_points)
    state = _state(turn_170, ctx, _tilted(turn_170))
    assert path.update(state)
    now = state.xy.ravel()
    ref = path.reference(now, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(ref[0], now, atol=1e-12)
    np.testing.assert_allclose(ref[2], ctx.s_star, atol=1e-12)
    centre = ref[1].reshape(-1, 2).mean(axis=0)  # the centroid halfway on the straight image line
    np.testing.assert_allclose(centre, 0.5 * (state.xy.mean(axis=0) + ctx.xy_star.mean(axis=0)), atol=1e-12)


def test_pose_path_of_a_turn_about_the_optical_axis_is_the_turned_image(turn_170: Problem) -> None:
    ctx = ServoContext(turn_170)
    path = PosePath(ctx, turn_170.target_points)
    state = _state(turn_170, ctx, turn_170.start_pose)
    assert path.update(state)
    half = path.reference(state.xy.ravel(), np.array([0.5]))[0].reshape(-1, 2)
    c, s = np.cos(np.radians(85.0)), np.sin(np.radians(85.0))
    turned = state.xy @ np.array([[c, s], [-s, c]])  # by half of 170 deg, one way or the other
    other = state.xy @ np.array([[c, -s], [s, c]])
    assert min(np.abs(half - turned).max(), np.abs(half - other).max()) < 1e-6


@pytest.mark.slow
def test_qp_and_mpc_turn_by_pi_on_the_points_with_their_defaults() -> None:
    problem = load_problem(ROTZ_180, LIMITED)
    for name in ("qp", "mpc"):
        m = simulate(problem, make_controller(name)).metrics
        assert m.status == "converged" and m.converged, name
        assert m.camera_path_m <= 0.3, name
    # the points' error alone: the saddle at pi (qp orbits at the view bound, short of the goal)
    alone = simulate(problem, make_controller("qp", rotation_weight=0.0)).metrics
    assert not alone.converged


@pytest.mark.slow
def test_a_turn_by_170_deg_costs_under_0_3_m_on_the_points(turn_170: Problem) -> None:
    problem = load_problem(TURN_170, {**LIMITED, "task.features": "points"})
    for name in ("qp", "mpc"):
        m = simulate(problem, make_controller(name)).metrics
        assert m.converged and m.camera_path_m <= 0.3, (name, m.camera_path_m)
    image = simulate(problem, make_controller("mpc", reference="image")).metrics
    assert image.camera_path_m > 1.0  # the straight image line: a detour round the retreat bound


@pytest.mark.slow
def test_a_large_3d_rotation_is_no_longer_a_local_minimum() -> None:
    import large_rotations

    from vservo.problem import problem_from_dict

    data, _, _ = large_rotations.case(np.random.default_rng(7))  # 138 deg about the axis, seen 37 deg off
    problem = problem_from_dict(data)
    stuck = simulate(problem, make_controller("qp", rotation_weight=0.0)).metrics
    assert stuck.status == "timeout" and stuck.final_error_px > 5.0  # the points' error alone stops there
    for name in ("qp", "mpc"):
        m = simulate(problem, make_controller(name)).metrics
        assert m.converged, name


def test_the_unconstrained_qp_step_is_the_least_squares_of_task_and_rotation_rows(turn_170: Problem) -> None:
    c = make_controller("qp", constraints="camera_twist", gain=0.7, rotation_weight=1.5)
    c.reset(turn_170)
    state = _state(turn_170, c.ctx, _tilted(turn_170))
    u = c.compute(state)
    A_rot, e_rot = RotationRows(c.ctx, turn_170.target_points, 1.5).rows(state)
    A = np.vstack([state.LJ, A_rot])
    e = np.concatenate([state.e, e_rot])
    expected = -np.linalg.solve(A.T @ A + c.params["damping"] * np.eye(6), 0.7 * A.T @ e)
    np.testing.assert_allclose(u, expected, rtol=0.0, atol=1e-5 * np.abs(expected).max())
    alone = make_controller("qp", constraints="camera_twist", gain=0.7, rotation_weight=0.0)
    alone.reset(turn_170)
    assert np.abs(alone.compute(state) - u).max() > 1e-3 * np.abs(u).max()  # the rows do change the step


def test_pose_path_backs_off_where_a_turn_in_place_would_leave_the_image() -> None:
    from vservo.report.breaking import _square_px
    from vservo.suites import FREE_CAMERA_LIMITS

    border = ROOT / "problems/constrained/free-border-turn-100.toml"
    problem = load_problem(border, {**FREE_CAMERA_LIMITS, "target.points": _square_px(258.0)})  # -28 px of room
    ctx = ServoContext(problem)
    path = PosePath(ctx, problem.target_points, problem.limits.image_margin_px)
    state = _state(problem, ctx, problem.start_pose)
    assert path.update(state)
    ref = path.reference(state.xy.ravel(), np.linspace(0.0, 1.0, 21)).reshape(21, -1, 2)
    lo, hi = path.inside
    assert np.all(ref >= lo - 1e-12) and np.all(ref <= hi + 1e-12)  # every stage inside the margin
    radius = np.linalg.norm(ref, axis=2).max(axis=1)
    assert radius[10] < 0.97 * radius[0]  # mid-turn the corners are pulled in: the image of backing off
    np.testing.assert_allclose(ref[-1].ravel(), ctx.s_star, atol=1e-12)  # and the goal image is reached


@pytest.mark.slow
def test_mpc_turns_with_a_back_off_where_the_margin_blocks_a_turn_in_place() -> None:
    from vservo.report.breaking import _square_px

    border = ROOT / "problems/constrained/free-border-turn-100.toml"
    problem = load_problem(border, {**LIMITED, "target.points": _square_px(258.0)})
    m = simulate(problem, make_controller("mpc")).metrics
    assert m.converged and m.max_retreat_m > 0.05  # it backs off to the 0.15 m bound (measured)


def test_pose_path_keeps_its_ends_where_they_lie_beyond_the_margin(turn_170: Problem) -> None:
    ctx = ServoContext(turn_170)
    wide = 0.5 * turn_170.camera.height - 5.0  # a margin the goal image and the start both lie beyond
    path = PosePath(ctx, turn_170.target_points, wide)
    state = _state(turn_170, ctx, turn_170.start_pose)
    assert path.update(state)
    ref = path.reference(state.xy.ravel(), np.array([0.0, 1.0]))
    np.testing.assert_allclose(ref[0], state.xy.ravel(), atol=1e-12)
    np.testing.assert_allclose(ref[1], ctx.s_star, atol=1e-12)
