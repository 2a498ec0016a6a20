"""Robots: the free camera on SE(3), and arms whose camera Jacobian is checked by finite differences."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vservo.robots import ArmCamera, FreeCamera, se3_from_xyz_rpy

MOUNT = se3_from_xyz_rpy([0.03, -0.05, 0.08], [0.3, -0.2, 1.1])  # a non-trivial eMc
ARMS = {
    "panda": ("panda_hand", ["panda_finger_joint1", "panda_finger_joint2"]),
    "ur5": ("tool0", []),
}


@pytest.fixture(scope="module", params=sorted(ARMS))
def arm(request) -> ArmCamera:
    frame, locked = ARMS[request.param]
    return ArmCamera.from_example_robot_data(request.param, frame, MOUNT, locked)


def _random_q(arm: ArmCamera, rng: np.random.Generator) -> np.ndarray:
    lo, hi = arm.position_lower, arm.position_upper
    return rng.uniform(np.maximum(lo, -3.0) + 0.05, np.minimum(hi, 3.0) - 0.05)


def test_camera_pose_is_the_mount_frame_times_emc(arm: ArmCamera) -> None:
    q = _random_q(arm, np.random.default_rng(0))
    pin.framesForwardKinematics(arm.model, arm.data, q)
    oMe = arm.data.oMf[arm.model.getFrameId(arm.mount_frame)]
    assert (oMe * MOUNT).isApprox(arm.camera_pose(q), 1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_camera_jacobian_matches_finite_differences(arm: ArmCamera, seed: int) -> None:
    """log6(oMc(q)^-1 oMc(q + h dq)) / h -> J dq: the camera twist in the camera frame."""
    rng = np.random.default_rng(seed)
    q = _random_q(arm, rng)
    J = arm.camera_jacobian(q)
    assert J.shape == (6, arm.nv)
    oMc = arm.camera_pose(q)
    h = 1e-6
    for _ in range(3):
        dq = rng.normal(size=arm.nv)
        plus = pin.log6(oMc.actInv(arm.camera_pose(arm.integrate(q, dq, h)))).vector
        minus = pin.log6(oMc.actInv(arm.camera_pose(arm.integrate(q, dq, -h)))).vector
        np.testing.assert_allclose(J @ dq, (plus - minus) / (2 * h), rtol=1e-5, atol=1e-7)
    pose, J2 = arm.pose_and_jacobian(q)
    assert pose.isApprox(oMc) and np.allclose(J2, J)


def test_twist_to_velocity_realises_the_twist(arm: ArmCamera) -> None:
    rng = np.random.default_rng(7)
    q = _random_q(arm, rng)
    J = arm.camera_jacobian(q)
    twist = rng.normal(size=6)
    u = arm.twist_to_velocity(q, twist, damping=1e-6)
    np.testing.assert_allclose(J @ u, twist, rtol=1e-4, atol=1e-6)
    if arm.nv > 6:  # redundant: the minimum-norm solution has no null-space component
        N = np.eye(arm.nv) - np.linalg.pinv(J) @ J
        np.testing.assert_allclose(N @ u, 0.0, atol=1e-5)


def test_limits_come_from_the_model(arm: ArmCamera) -> None:
    iq, iv = arm.bounded_joints
    assert len(iq) == len(iv) == arm.nv  # every joint of these arms is a bounded revolute joint
    assert np.all(arm.position_lower[iq] < arm.position_upper[iq])
    assert np.all(arm.velocity_limit > 0)
    assert len(arm.joint_names()) == arm.model.njoints - 1


def test_unknown_frame_or_joint_raises_keyerror() -> None:
    with pytest.raises(KeyError):
        ArmCamera.from_example_robot_data("ur5", "no_such_frame")
    with pytest.raises(KeyError):
        ArmCamera.from_example_robot_data("ur5", "tool0", locked_joints=["no_such_joint"])


def test_with_mount_changes_only_the_mount() -> None:
    arm = ArmCamera.from_example_robot_data("ur5", "tool0", MOUNT)
    other = arm.with_mount(MOUNT * se3_from_xyz_rpy([0.01, 0, 0], [0, 0, 0.1]))
    q = _random_q(arm, np.random.default_rng(2))
    delta = arm.camera_pose(q).actInv(other.camera_pose(q))
    np.testing.assert_allclose(delta.translation, [0.01, 0, 0], atol=1e-12)
    assert other.mount_frame == arm.mount_frame and other.nv == arm.nv


def test_free_camera_integrates_by_the_exponential_map() -> None:
    cam = FreeCamera()
    oMc = se3_from_xyz_rpy([0.1, -0.2, -1.0], [0.2, 0.1, -0.4])
    q = cam.configuration(oMc)
    twist = np.array([0.1, 0.2, -0.3, 0.4, -0.5, 0.6])
    expected = oMc * pin.exp6(pin.Motion(twist * 0.05))
    assert cam.camera_pose(cam.integrate(q, twist, 0.05)).isApprox(expected, 1e-12)
    assert np.array_equal(cam.camera_jacobian(q), np.eye(6))
    np.testing.assert_array_equal(cam.twist_to_velocity(q, twist), twist)


def test_free_camera_stays_on_se3_over_long_rotations() -> None:
    """Regression: the SE3 <-> XYZQUAT round trip once let the quaternion's norm drift (to 0.5 %
    after a 2 rad turn), so the realised rotation no longer followed the commanded twist."""
    cam = FreeCamera()
    q = cam.configuration(pin.SE3.Identity())
    twist = np.array([0, 0, 0.01, 0, 0, 0.5])
    for _ in range(2000):
        q = cam.integrate(q, twist, 0.01)
    assert abs(np.linalg.norm(q[3:]) - 1.0) < 1e-12
    R = cam.camera_pose(q).rotation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert pin.log3(R)[2] == pytest.approx(pin.log3(pin.exp3(np.array([0, 0, 10.0])))[2], abs=1e-9)


def test_free_camera_twist_bounds() -> None:
    np.testing.assert_array_equal(FreeCamera(0.5, 2.0).velocity_limit, [0.5] * 3 + [2.0] * 3)
    assert np.all(np.isinf(FreeCamera().position_upper))
