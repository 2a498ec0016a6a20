"""The twin's body: the MuJoCo arm agrees with Pinocchio, its velocity loop lags like a robot's, limits hold."""

from __future__ import annotations

import numpy as np
import pytest

from test_twin_support import aruco_texture, small_problem
from vservo.twin import MujocoBody
from vservo.twin.model import POSITION_CORNER_RAD_S, VELOCITY_TIME_CONSTANT_S

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def panda() -> MujocoBody:
    return MujocoBody(small_problem("panda-look-down"), texture=aruco_texture)


@pytest.fixture(scope="module")
def ur5() -> MujocoBody:
    return MujocoBody(small_problem("ur5-approach"), texture=aruco_texture)


@pytest.mark.parametrize("which", ["panda", "ur5"])
def test_camera_kinematics_agree_with_pinocchio(which: str, request: pytest.FixtureRequest) -> None:
    body: MujocoBody = request.getfixturevalue(which)
    robot = body.problem.robot
    rng = np.random.default_rng(3)
    lo, hi = robot.position_lower, robot.position_upper
    configurations = [body.problem.q0, body.problem.goal_q] + [rng.uniform(np.maximum(lo, -3), np.minimum(hi, 3))
                                                              for _ in range(4)]
    for q in configurations:
        body.reset(q)
        assert np.allclose(body.q, q, atol=1e-12)
        mj, ref = body.camera_pose, robot.camera_pose(q)
        assert np.max(np.abs(mj.homogeneous - ref.homogeneous)) < 1e-6


@pytest.mark.parametrize("which", ["panda", "ur5"])
def test_joint_ranges_and_torque_limits_are_the_urdf_s(which: str, request: pytest.FixtureRequest) -> None:
    body: MujocoBody = request.getfixturevalue(which)
    robot = body.problem.robot
    jid = body._jid
    assert np.all(body.model.jnt_limited[jid] == 1)
    assert np.allclose(body.model.jnt_range[jid, 0], robot.position_lower)
    assert np.allclose(body.model.jnt_range[jid, 1], robot.position_upper)
    assert np.allclose(body.model.jnt_actfrcrange[jid, 1], robot.model.effortLimit)
    assert body.model.opt.timestep <= 0.001


def test_locked_joints_and_mount_error_follow_the_problem() -> None:
    # the controller's believed mount is off by 1 cm; the twin's camera sits at the true mount
    problem = small_problem("panda-look-down", **{"sim.mount_error": {"xyz": [0.01, 0.0, 0.0]}})
    body = MujocoBody(problem, texture=aruco_texture)
    assert body.joint_names == problem.robot.joint_names()  # the fingers are welded, as Pinocchio locks them
    true, believed = problem.robot.camera_pose(problem.q0), problem.controller_robot.camera_pose(problem.q0)
    assert np.linalg.norm(true.translation - believed.translation) == pytest.approx(0.01, abs=1e-9)
    assert np.max(np.abs(body.camera_pose.homogeneous - true.homogeneous)) < 1e-6


def _time_constant(body: MujocoBody, joint: int, speed: float) -> tuple[float, np.ndarray]:
    """Time for the joint to reach 63.2 % of a commanded velocity step, and the velocity history (1 ms)."""
    body.reset(body.problem.q0)
    command = np.zeros(len(body.joint_names))
    command[joint] = speed
    history = []
    for _ in range(300):
        body.advance(command, 0.001)
        history.append(body.joint_velocity)
    v = np.array(history)
    k = int(np.argmax(v[:, joint] >= 0.632 * speed))
    assert v[k, joint] >= 0.632 * speed
    return 0.001 * (k + 1), v


@pytest.mark.parametrize("which", ["panda", "ur5"])
def test_velocity_loop_time_constant_is_10_to_30_ms(which: str, request: pytest.FixtureRequest) -> None:
    body: MujocoBody = request.getfixturevalue(which)
    taus = []
    for joint in range(len(body.joint_names)):
        tau, v = _time_constant(body, joint, 0.2)
        taus.append(tau)
        assert v[-1, joint] == pytest.approx(0.2, rel=0.03)  # tracks the command after 0.3 s
        assert np.max(v[:, joint]) < 0.2 * 1.15  # no large overshoot
    assert all(0.010 <= t <= 0.030 for t in taus), taus
    # the gains are the stated ones: Kd = M_ii / tau_v, Kp = Kd * corner
    assert np.allclose(body.kp, body.kd * POSITION_CORNER_RAD_S)
    assert VELOCITY_TIME_CONSTANT_S == 0.015


def test_joint_range_is_enforced(panda: MujocoBody) -> None:
    problem = panda.problem
    hi = problem.robot.position_upper
    panda.reset(problem.q0)
    command = np.zeros(7)
    command[6] = 2.0  # joint 7 towards its upper limit (2.9 rad), for 2.5 s: 5 rad asked
    for _ in range(75):
        panda.advance(command, 1 / 30)
    assert panda.q[6] <= hi[6] + 0.01
    assert panda.q[6] >= hi[6] - 0.05  # it got there and stopped
    assert abs(panda.velocity[6]) < 0.05


def test_torque_stays_within_the_effort_limit(panda: MujocoBody) -> None:
    effort = panda.problem.robot.model.effortLimit
    panda.reset(panda.problem.q0)
    command = np.array([2.0, -2.0, 2.0, 2.0, 2.5, -2.5, 2.5])  # a violent step on every joint
    peak = np.zeros(7)
    for _ in range(100):
        panda.advance(command, 0.001)
        peak = np.maximum(peak, np.abs(panda.torque))
    assert np.all(peak <= effort + 1e-9)
    assert np.any(peak >= effort - 1e-6)  # the step is large enough to saturate a joint


def test_body_holds_still_at_rest(ur5: MujocoBody) -> None:
    # gravity compensation: a zero command keeps the arm where it is
    ur5.reset(ur5.problem.q0)
    for _ in range(30):
        ur5.advance(np.zeros(6), 1 / 30)
    assert np.max(np.abs(ur5.q - ur5.problem.q0)) < 1e-3
    assert np.max(np.abs(ur5.velocity)) < 1e-3


def test_free_camera_is_a_floating_body_following_the_twist() -> None:
    from vservo.problem import problem_from_dict

    problem = problem_from_dict({
        "camera": {"width": 320, "height": 240, "fx": 300.0, "fy": 300.0},
        "robot": {"type": "free"},
        "target": {"points": [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]},
        "start": {"camera": {"xyz": [0.0, 0.0, -1.0]}},
        "goal": {"camera": {"xyz": [0.0, 0.0, -0.8]}}})
    body = MujocoBody(problem, texture=aruco_texture)
    twist = np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.2])
    for _ in range(30):
        body.advance(twist, 1 / 30)
    assert np.allclose(body.velocity, twist, atol=1e-3)  # settled after 1 s
    pose = problem.robot.camera_pose(body.q)
    assert pose.translation[2] == pytest.approx(-1.0 + 0.1 * (1.0 - VELOCITY_TIME_CONSTANT_S), abs=2e-3)
    assert np.max(np.abs(body.camera_pose.homogeneous - pose.homogeneous)) < 1e-9


def test_arm_from_a_urdf_file_builds_with_its_meshes() -> None:
    import example_robot_data as erd

    from vservo.problem import problem_from_dict

    urdf = erd.load("ur5").urdf  # a URDF file with package:// mesh paths, named by path
    problem = small_problem("ur5-approach")
    data = dict(problem.data)
    data["robot"] = {k: v for k, v in data["robot"].items() if k != "name"} | {"type": "urdf", "urdf": urdf}
    p = problem_from_dict(data, problem.path)
    body = MujocoBody(p, texture=aruco_texture)
    assert body.model.nmesh > 0  # the collision meshes were found and loaded
    for q in (p.q0, p.goal_q):
        body.reset(q)
        assert np.max(np.abs(body.camera_pose.homogeneous - p.robot.camera_pose(q).homogeneous)) < 1e-6


@pytest.mark.parametrize("key, value", [("plant.tracking_time_constant_s", 0.05), ("plant.substeps", 4)])
def test_kinematic_plant_settings_are_refused(key: str, value: object) -> None:
    from vservo.errors import ProblemError

    with pytest.raises(ProblemError) as err:
        MujocoBody(small_problem("panda-look-down", **{key: value}), texture=aruco_texture)
    assert err.value.key == key and "own velocity loop" in str(err.value)


def test_advance_refuses_a_non_finite_or_misshapen_command(panda: MujocoBody) -> None:
    panda.reset(panda.problem.q0)
    with pytest.raises(ValueError, match="finite"):
        panda.advance(np.full(7, np.nan), 0.01)
    with pytest.raises(ValueError, match="7 finite"):
        panda.advance(np.zeros(6), 0.01)
    with pytest.raises(ValueError, match="dt"):
        panda.advance(np.zeros(7), 0.0)
    assert np.array_equal(panda.q, panda.problem.q0)  # nothing moved


@pytest.mark.parametrize("which", ["panda", "ur5"])
def test_a_joint_driven_at_its_velocity_limit_stays_within_it(which: str, request: pytest.FixtureRequest) -> None:
    """The velocity loop's catch-up is leashed: a joint that lags while accelerating to its limit does not
    overshoot the data sheet to make up the lag (it did by up to 8.7 % before the leash)."""
    from vservo.plant import Actuator

    body: MujocoBody = request.getfixturevalue(which)
    problem = body.problem.with_overrides({"plant.actuator": "clip"})
    v_max = np.asarray(problem.actuator_limits.velocity, dtype=float)
    robot, dt = problem.robot, problem.sim.dt
    for j in range(robot.nv):
        actuator = Actuator.from_problem(problem)
        body.reset(problem.q0)
        up = robot.position_upper[j] - problem.q0[j] > problem.q0[j] - robot.position_lower[j]
        peak = 0.0
        for k in range(40):
            command = np.zeros(robot.nv)
            command[j] = (v_max[j] if up else -v_max[j]) if k < 30 else 0.0
            actuator.apply(command)
            for row in actuator.profile:
                body.advance(row, dt / len(actuator.profile))
                peak = max(peak, abs(body.joint_velocity[j]) / v_max[j])
        assert 0.95 < peak <= 1.0, (body.joint_names[j], peak)  # reaches the limit, never beyond


def test_advance_profile_follows_each_robot_period(panda: MujocoBody) -> None:
    n = panda.problem.robot.nv
    ramp = np.linspace(0.0, 0.2, 10)[:, None] * np.ones(n)
    panda.reset(panda.problem.q0)
    panda.advance_profile(ramp, 0.01)
    q_profile = panda.q.copy()
    panda.reset(panda.problem.q0)
    for row in ramp:
        panda.advance(row, 0.001)
    assert np.allclose(q_profile, panda.q, atol=1e-9)  # the same physics, one period at a time
    panda.reset(panda.problem.q0)
    panda.advance(ramp[-1], 0.01)
    assert not np.allclose(q_profile, panda.q, atol=1e-5)  # holding the end of the ramp is not the ramp
    with pytest.raises(ValueError, match="periods"):
        panda.advance_profile(np.zeros((3, n - 1)), 0.01)
