"""CasADi camera kinematics against Pinocchio's own forward kinematics and frame Jacobians."""

from __future__ import annotations

from pathlib import Path

import casadi as cs
import example_robot_data as erd
import numpy as np
import pinocchio as pin
import pytest

from vservo.casadi_kinematics import (
    UnsupportedJointError,
    camera_pose_expr,
    camera_pose_function,
    camera_twist_jacobian_function,
)

DATA = Path(__file__).parent / "data"
N_CONFIGS = 100
EMC = pin.SE3(pin.rpy.rpyToMatrix(0.1, -0.2, 0.3), np.array([0.02, -0.01, 0.05]))

# Continuous joints (nq=2): one aligned with z (RUBZ), one unaligned (RevoluteUnboundedUnaligned).
CONTINUOUS_URDF = """<?xml version="1.0"?>
<robot name="continuous_arm">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="cam"/>
  <joint name="c1" type="continuous">
    <parent link="base"/><child link="l1"/><origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="r2" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0.1 0 0.1" rpy="0 0.5 0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="c3" type="continuous">
    <parent link="l2"/><child link="l3"/><origin xyz="0.3 0 0" rpy="0.2 0 0.1"/><axis xyz="0.48 0.6 0.64"/>
  </joint>
  <joint name="cam_joint" type="fixed">
    <parent link="l3"/><child link="cam"/><origin xyz="0.05 0.02 0" rpy="0 -1.2 0"/>
  </joint>
</robot>
"""


def _panda() -> tuple[pin.Model, int]:
    model = erd.load("panda").model
    locked = [model.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    reduced = pin.buildReducedModel(model, locked, pin.neutral(model))
    return reduced, reduced.getFrameId("panda_hand")


def _ur5() -> tuple[pin.Model, int]:
    model = erd.load("ur5").model
    return model, model.getFrameId("tool0")


def _prismatic_arm() -> tuple[pin.Model, int]:
    model = pin.buildModelFromUrdf(str(DATA / "prismatic_arm.urdf"))
    return model, model.getFrameId("camera_link")


def _prismatic_arm_free_flyer() -> tuple[pin.Model, int]:
    model = pin.buildModelFromUrdf(str(DATA / "prismatic_arm.urdf"), pin.JointModelFreeFlyer())
    return model, model.getFrameId("camera_link")


def _continuous_arm() -> tuple[pin.Model, int]:
    model = pin.buildModelFromXML(CONTINUOUS_URDF)
    return model, model.getFrameId("cam")


MODELS = {
    "panda": _panda,
    "ur5": _ur5,
    "prismatic_arm": _prismatic_arm,
    "prismatic_arm_free_flyer": _prismatic_arm_free_flyer,
    "continuous_arm": _continuous_arm,
}


def _random_configuration(model: pin.Model, rng: np.random.Generator) -> np.ndarray:
    """Uniform within the position limits ([-pi, pi] where infinite), per joint type."""
    q = np.zeros(model.nq)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for joint in model.joints[1:]:
        i, kind = joint.idx_q, joint.shortname()
        if kind.startswith("JointModelRUB") or kind == "JointModelRevoluteUnboundedUnaligned":
            theta = rng.uniform(-np.pi, np.pi)
            q[i : i + 2] = np.cos(theta), np.sin(theta)
        elif kind == "JointModelFreeFlyer":
            q[i : i + 3] = rng.uniform(-np.pi, np.pi, 3)
            quat = rng.normal(size=4)
            q[i + 3 : i + 7] = quat / np.linalg.norm(quat)
        else:
            for k in range(i, i + joint.nq):
                a, b = lo[k], hi[k]
                if not (np.isfinite(a) and np.isfinite(b)) or max(abs(a), abs(b)) > 1e300:
                    a, b = -np.pi, np.pi
                q[k] = rng.uniform(a, b)
    return q


@pytest.fixture(params=list(MODELS), scope="module")
def robot(request: pytest.FixtureRequest) -> tuple[str, pin.Model, int]:
    model, frame_id = MODELS[request.param]()
    return request.param, model, frame_id


def test_models_cover_expected_joint_types() -> None:
    kinds = set()
    for build in MODELS.values():
        model, _ = build()
        kinds |= {j.shortname() for j in model.joints[1:]}
    for kind in (
        "JointModelRX",
        "JointModelRY",
        "JointModelRZ",
        "JointModelPX",
        "JointModelRevoluteUnaligned",
        "JointModelRUBZ",
        "JointModelRevoluteUnboundedUnaligned",
        "JointModelFreeFlyer",
    ):
        assert kind in kinds


def test_pose_matches_pinocchio(robot: tuple[str, pin.Model, int]) -> None:
    name, model, frame_id = robot
    data = model.createData()
    f = camera_pose_function(model, frame_id, EMC)
    rng = np.random.default_rng(0)
    for _ in range(N_CONFIGS):
        q = _random_configuration(model, rng)
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        expected = data.oMf[frame_id] * EMC
        R, p = f(q)
        np.testing.assert_allclose(np.asarray(R), expected.rotation, atol=1e-10, rtol=0, err_msg=name)
        np.testing.assert_allclose(
            np.asarray(p).ravel(), expected.translation, atol=1e-10, rtol=0, err_msg=name
        )


def test_pose_without_eMc_is_frame_pose(robot: tuple[str, pin.Model, int]) -> None:
    _, model, frame_id = robot
    data = model.createData()
    q = _random_configuration(model, np.random.default_rng(1))
    pin.framesForwardKinematics(model, data, q)
    R, p = camera_pose_function(model, frame_id)(q)
    np.testing.assert_allclose(np.asarray(R), data.oMf[frame_id].rotation, atol=1e-10, rtol=0)
    np.testing.assert_allclose(np.asarray(p).ravel(), data.oMf[frame_id].translation, atol=1e-10, rtol=0)


def test_jacobian_matches_pinocchio_local(robot: tuple[str, pin.Model, int]) -> None:
    name, model, frame_id = robot
    data = model.createData()
    jac = camera_twist_jacobian_function(model, frame_id, EMC)
    assert jac.size_out(0) == (6, model.nv)
    cXf = EMC.inverse().action
    rng = np.random.default_rng(2)
    for _ in range(N_CONFIGS):
        q = _random_configuration(model, rng)
        expected = cXf @ pin.computeFrameJacobian(model, data, q, frame_id, pin.LOCAL)
        np.testing.assert_allclose(np.asarray(jac(q)), expected, atol=1e-9, rtol=0, err_msg=name)


def test_pose_expr_on_sx_and_mx_symbols() -> None:
    model, frame_id = _panda()
    q_num = _random_configuration(model, np.random.default_rng(3))
    R_ref, p_ref = camera_pose_function(model, frame_id, EMC)(q_num)
    for sym in (cs.SX, cs.MX):
        q = sym.sym("q", model.nq)
        R, p = camera_pose_expr(model, frame_id, EMC, q)
        assert isinstance(R, sym) and isinstance(p, sym)
        assert R.shape == (3, 3) and p.shape == (3, 1)
        R_val, p_val = cs.Function("g", [q], [R, p])(q_num)
        np.testing.assert_allclose(np.asarray(R_val), np.asarray(R_ref), atol=1e-12, rtol=0)
        np.testing.assert_allclose(np.asarray(p_val), np.asarray(p_ref), atol=1e-12, rtol=0)
    # Numeric input works too.
    R_val, p_val = camera_pose_expr(model, frame_id, EMC, q_num)
    np.testing.assert_allclose(np.asarray(p_val), np.asarray(p_ref), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="q must be"):
        camera_pose_expr(model, frame_id, EMC, cs.SX.sym("q", model.nq + 1))


def test_sx_functions_evaluate_on_numeric_inputs() -> None:
    model, frame_id = _panda()
    f = camera_pose_function(model, frame_id, EMC, name="panda_oMc")
    jac = camera_twist_jacobian_function(model, frame_id, EMC)
    assert f.name() == "panda_oMc"
    assert f.name_in() == ["q"] and f.name_out() == ["R", "p"] and jac.name_out() == ["J"]
    assert f.is_a("SXFunction") and jac.is_a("SXFunction")
    q = cs.DM(_random_configuration(model, np.random.default_rng(4)))
    for _ in range(1000):
        R, p = f(q)
        J = jac(q)
    assert isinstance(R, cs.DM) and isinstance(J, cs.DM)
    assert R.shape == (3, 3) and p.shape == (3, 1) and J.shape == (6, model.nv)
    np.testing.assert_allclose(np.asarray(R.T @ R), np.eye(3), atol=1e-12)
    out = f.call({"q": q})
    np.testing.assert_allclose(np.asarray(out["p"]), np.asarray(p), atol=0)


def _arm_with(joint: pin.JointModel, name: str) -> tuple[pin.Model, int]:
    model = pin.Model()
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "base_yaw")
    j2 = model.addJoint(j1, joint, pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.3])), name)
    frame_id = model.addFrame(
        pin.Frame("cam", j2, pin.SE3(np.eye(3), np.array([0.1, 0.0, 0.0])), pin.FrameType.OP_FRAME)
    )
    return model, frame_id


@pytest.mark.parametrize(
    "joint",
    [
        pin.JointModelRX(),
        pin.JointModelRY(),
        pin.JointModelRZ(),
        pin.JointModelPX(),
        pin.JointModelPY(),
        pin.JointModelPZ(),
        pin.JointModelRevoluteUnaligned(np.array([0.36, 0.0, 0.48]) / 0.6),
        pin.JointModelPrismaticUnaligned(np.array([0.6, -0.8, 0.0])),
        pin.JointModelRUBX(),
        pin.JointModelRUBY(),
        pin.JointModelRUBZ(),
        pin.JointModelFreeFlyer(),
    ],
    ids=lambda j: j.shortname(),
)
def test_each_supported_joint_type(joint: pin.JointModel) -> None:
    model, frame_id = _arm_with(joint, "wrist")
    data = model.createData()
    f = camera_pose_function(model, frame_id, EMC)
    jac = camera_twist_jacobian_function(model, frame_id, EMC)
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = _random_configuration(model, rng)
        pin.framesForwardKinematics(model, data, q)
        expected = data.oMf[frame_id] * EMC
        R, p = f(q)
        np.testing.assert_allclose(np.asarray(R), expected.rotation, atol=1e-10, rtol=0)
        np.testing.assert_allclose(np.asarray(p).ravel(), expected.translation, atol=1e-10, rtol=0)
        expected_J = EMC.inverse().action @ pin.computeFrameJacobian(model, data, q, frame_id, pin.LOCAL)
        np.testing.assert_allclose(np.asarray(jac(q)), expected_J, atol=1e-9, rtol=0)


@pytest.mark.parametrize(
    ("joint", "kind"),
    [(pin.JointModelSpherical(), "JointModelSpherical"), (pin.JointModelPlanar(), "JointModelPlanar")],
)
def test_unsupported_joint_raises(joint: pin.JointModel, kind: str) -> None:
    model, frame_id = _arm_with(joint, "odd_wrist")
    for build in (
        camera_pose_function,
        camera_twist_jacobian_function,
        lambda m, f: camera_pose_expr(m, f, None, cs.SX.sym("q", m.nq)),
    ):
        with pytest.raises(UnsupportedJointError, match="odd_wrist") as info:
            build(model, frame_id)
        assert kind in str(info.value)
        assert info.value.joint_name == "odd_wrist"
        assert isinstance(info.value, ValueError)


def test_unsupported_joint_off_chain_is_ignored() -> None:
    model, frame_id = _arm_with(pin.JointModelRY(), "wrist")
    model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "other_branch")
    data = model.createData()
    q = pin.neutral(model)
    q[0], q[1] = 0.4, -0.7
    pin.framesForwardKinematics(model, data, q)
    R, p = camera_pose_function(model, frame_id, EMC)(q)
    expected = data.oMf[frame_id] * EMC
    np.testing.assert_allclose(np.asarray(R), expected.rotation, atol=1e-12, rtol=0)
    np.testing.assert_allclose(np.asarray(p).ravel(), expected.translation, atol=1e-12, rtol=0)
    J = camera_twist_jacobian_function(model, frame_id, EMC)(q)
    expected_J = EMC.inverse().action @ pin.computeFrameJacobian(model, data, q, frame_id, pin.LOCAL)
    assert J.shape == (6, model.nv)
    np.testing.assert_allclose(np.asarray(J), expected_J, atol=1e-12, rtol=0)


def test_invalid_arguments() -> None:
    model, frame_id = _prismatic_arm()
    with pytest.raises(ValueError, match="frame_id"):
        camera_pose_function(model, model.nframes)
    with pytest.raises(TypeError, match="eMc"):
        camera_pose_function(model, frame_id, np.eye(4))  # type: ignore[arg-type]
