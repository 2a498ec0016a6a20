"""The arm as a MuJoCo model, built from the same URDF as the problem's Pinocchio model.

``arm_spec(problem)`` reads the URDF (an example-robot-data robot or a file), drops its visual
meshes (Collada, which MuJoCo cannot read; the STL collision meshes are drawn instead), rewrites
``package://`` mesh paths to files, welds the problem's locked joints at the values Pinocchio fixed
them at, and adds the joint velocity interface of a real arm controller (``add_velocity_servo``):

    tau = Kp (q_ref - q) + Kd (q_dot_cmd - q_dot) + g(q),   q_ref = integral of q_dot_cmd

with gravity compensation ``g`` computed by MuJoCo (body ``gravcomp``, routed through the
actuators so the joint torque limit bounds it too), the torque clamped to the URDF's effort limits,
``q_ref`` clamped to the joint range. Gains per joint from the joint-space inertia at the start
configuration: ``Kd = M_ii / VELOCITY_TIME_CONSTANT_S``, ``Kp = Kd * POSITION_CORNER_RAD_S``, so
each joint's velocity loop is close to a first-order lag of 15 ms (measured in tests/test_twin_body.py).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from ..errors import ProblemError
from ..problem import Problem
from ..robots import ArmCamera
from .gl import choose_backend

choose_backend()  # before mujoco is imported: MuJoCo reads MUJOCO_GL once

try:
    import mujoco
except ImportError:  # pragma: no cover (the error below names the fix)
    mujoco = None

# The velocity loop (see the module docstring); stated here, used by add_velocity_servo.
VELOCITY_TIME_CONSTANT_S = 0.015  # Kd = M_ii / this: the velocity loop's time constant
POSITION_CORNER_RAD_S = 5.0  # Kp = Kd * this: how fast the integrated position error is removed
ARMATURE_KG_M2 = 0.1  # reflected rotor inertia added to every arm joint (URDFs leave it out)
PHYSICS_STEP_S = 0.001  # largest physics substep; a control period is split into equal substeps <= this


def require_mujoco(file: str | None = None) -> Any:
    """The ``mujoco`` module, or ProblemError naming ``file``, ``plant.model`` and how to install it."""
    if mujoco is None:
        raise ProblemError(file, "plant.model", "'mujoco' needs the mujoco package: pip install mujoco "
                                                "(or pip install 'vservo[twin]')")
    return mujoco


@dataclass
class ArmSource:
    """Where the arm comes from: its URDF, the package directories for its meshes, locked joint values."""

    urdf: Path
    package_dirs: list[Path]
    locked: dict[str, float]  # joint name -> value Pinocchio fixed it at


@lru_cache(maxsize=16)
def _full_model(kind: str, ident: str) -> tuple[Path, list[Path], pin.Model, np.ndarray]:
    """URDF, mesh package directories, full Pinocchio model and reference configuration of an arm.

    Cached: example-robot-data's loader reads every mesh, which takes seconds.
    """
    if kind == "example-robot-data":
        import example_robot_data as erd

        wrapper = erd.load(ident)
        urdf = Path(wrapper.urdf).resolve()
        # the loader's package dir: <share>/example-robot-data/robots/... -> <share>
        package_dirs = [p.parent for p in urdf.parents if p.name == "example-robot-data"]
        return urdf, package_dirs, wrapper.model, np.array(wrapper.q0)
    urdf = Path(ident)
    full = pin.buildModelFromUrdf(str(urdf))
    return urdf, list(urdf.parents), full, pin.neutral(full)


def arm_source(problem: Problem) -> ArmSource:
    """The URDF behind ``problem.robot`` and the values of its locked joints (as Pinocchio fixed them)."""
    robot = problem.robot
    if not isinstance(robot, ArmCamera):
        raise ProblemError(problem.source, "robot.type", "the arm twin needs an arm (the free camera has its own)")
    rdata = problem.data.get("robot", {})
    locked_names = list(rdata.get("locked_joints", []))
    kind, _, ident = robot.source.partition(":")
    if kind not in ("example-robot-data", "urdf"):
        raise ProblemError(problem.source, "robot.type", f"no URDF behind robot source {robot.source!r}")
    urdf, package_dirs, full, q_ref = _full_model(kind, ident)
    locked = {}
    for name in locked_names:
        j = full.getJointId(name)
        if full.nqs[j] != 1:
            raise ProblemError(problem.source, "robot.locked_joints", f"joint {name!r}: the twin locks only "
                                                                      "1-DOF joints")
        locked[name] = float(q_ref[full.idx_qs[j]])
    return ArmSource(urdf, package_dirs, locked)


def _resolve_mesh(filename: str, urdf: Path, package_dirs: list[Path]) -> Path | None:
    if filename.startswith("package://"):
        rest = filename[len("package://"):]
        for d in package_dirs:
            if (d / rest).is_file():
                return d / rest
            pkg, _, tail = rest.partition("/")
            if d.name == pkg and (d / tail).is_file():
                return d / tail
        return None
    path = Path(filename[len("file://"):] if filename.startswith("file://") else filename)
    path = path if path.is_absolute() else urdf.parent / path
    return path if path.is_file() else None


def urdf_for_mujoco(src: ArmSource) -> str:
    """The URDF text MuJoCo can compile: collision meshes only, resolved paths, static links kept."""
    try:
        root = ET.parse(src.urdf).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ProblemError(str(src.urdf), "robot.urdf", f"cannot read the URDF for the twin: {exc}") from exc
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
        for col in link.findall("collision"):
            for mesh in col.iter("mesh"):
                path = _resolve_mesh(mesh.get("filename", ""), src.urdf, src.package_dirs)
                if path is None or path.suffix.lower() not in (".stl", ".obj", ".msh"):
                    link.remove(col)  # a mesh MuJoCo cannot load: the link keeps its inertia, drawn without it
                    break
                mesh.set("filename", str(path))
    for tag in root.findall("mujoco"):
        root.remove(tag)
    ext = ET.SubElement(root, "mujoco")
    ET.SubElement(ext, "compiler", {"strippath": "false", "fusestatic": "false", "discardvisual": "false",
                                    "balanceinertia": "true"})
    return ET.tostring(root, encoding="unicode")


def _weld(spec: Any, joint: Any, value: float) -> None:
    """Remove ``joint`` from the spec, its body fixed where the joint at ``value`` put it."""
    body = joint.parent
    place = pin.SE3(pin.Quaternion(*body.quat).matrix(), np.array(body.pos))  # MuJoCo quat is w x y z
    axis = np.array(joint.axis, dtype=float)
    axis /= np.linalg.norm(axis)
    if joint.type == mujoco.mjtJoint.mjJNT_HINGE:
        p = np.array(joint.pos, dtype=float)
        R = pin.AngleAxis(value - float(joint.ref), axis).matrix()
        motion = pin.SE3(R, p - R @ p)
    elif joint.type == mujoco.mjtJoint.mjJNT_SLIDE:
        motion = pin.SE3(np.eye(3), axis * (value - float(joint.ref)))
    else:
        raise ProblemError(None, "robot.locked_joints", f"joint {joint.name!r}: only hinge and slide joints lock")
    new = place * motion
    qt = pin.Quaternion(new.rotation)
    body.pos = new.translation
    body.quat = [qt.w, qt.x, qt.y, qt.z]
    spec.delete(joint)


def arm_spec(problem: Problem) -> tuple[Any, list[str]]:
    """The arm's MjSpec (locked joints welded) and its joint names in the Pinocchio model's order."""
    mj = require_mujoco(problem.source)
    src = arm_source(problem)
    try:
        spec = mj.MjSpec.from_string(urdf_for_mujoco(src))
    except ValueError as exc:
        raise ProblemError(str(src.urdf), "plant.model", f"MuJoCo cannot compile this URDF: {exc}") from exc
    for eq in list(spec.equalities):  # URDF mimic joints; the locked ones disappear below
        if eq.name1 in src.locked or eq.name2 in src.locked:
            spec.delete(eq)
    for joint in list(spec.joints):
        if joint.name in src.locked:
            _weld(spec, joint, src.locked[joint.name])
    robot = problem.robot
    assert isinstance(robot, ArmCamera)
    names = robot.joint_names()
    multi = [names[j - 1] for j in range(1, robot.model.njoints) if robot.model.nqs[j] != 1]
    if multi:
        raise ProblemError(problem.source, "robot.urdf", f"the twin handles 1-DOF joints (revolute with limits, "
                                                         f"prismatic); these are not: {', '.join(multi)}")
    have = {j.name for j in spec.joints}
    missing = [n for n in names if n not in have]
    extra = sorted(have - set(names))
    if missing or extra:
        raise ProblemError(problem.source, "robot.locked_joints", f"the MuJoCo model's joints differ from "
                                                                  f"Pinocchio's (missing {missing}, extra {extra})")
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0  # gravity compensation, as the arm's own controller applies it
    for geom in spec.geoms:  # no self-collision inside the arm (its collision meshes overlap at the joints)
        geom.contype, geom.conaffinity = 2, 0
    return spec, names


def add_velocity_servo(spec: Any, names: list[str], effort: np.ndarray) -> None:
    """Per joint: an integrated-velocity position actuator (Kp) and a velocity actuator (Kd), gains set later.

    ``effort`` (n,) bounds the total joint torque, gravity compensation included (inf: unbounded).
    The integrated reference is clamped to the joint's range.
    """
    mj = require_mujoco()
    joints = {j.name: j for j in spec.joints}
    for name, tau in zip(names, effort, strict=True):
        j = joints[name]
        j.armature = ARMATURE_KG_M2
        j.actgravcomp = True
        j.damping = [0.0, 0.0, 0.0]  # the URDF's viscous terms are the vendor's controller's business, modelled by Kd
        j.frictionloss = 0.0
        if np.isfinite(tau) and tau > 0:
            j.actfrclimited = mj.mjtLimited.mjLIMITED_TRUE
            j.actfrcrange = [-float(tau), float(tau)]
        a = spec.add_actuator(name=f"{name}_pos", target=name, trntype=mj.mjtTrn.mjTRN_JOINT)
        a.set_to_intvelocity(kp=1.0, inheritrange=True)
    for name in names:
        v = spec.add_actuator(name=f"{name}_vel", target=name, trntype=mj.mjtTrn.mjTRN_JOINT)
        v.set_to_velocity(kv=1.0)


def set_servo_gains(model: Any, kp: np.ndarray, kd: np.ndarray) -> None:
    """Write the gains into the compiled model (actuators 0..n-1 position, n..2n-1 velocity)."""
    n = len(kp)
    model.actuator_gainprm[:n, 0] = kp
    model.actuator_biasprm[:n, 1] = -kp
    model.actuator_gainprm[n:2 * n, 0] = kd
    model.actuator_biasprm[n:2 * n, 2] = -kd


def gains_from_inertia(model: Any, data: Any, dof: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Kp, Kd) per joint from the diagonal of the joint-space inertia in ``data`` (see the module docstring)."""
    mj = require_mujoco()
    M = np.zeros((model.nv, model.nv))
    mj.mj_fullM(model, data, M)
    m_ii = np.diag(M)[dof]
    kd = m_ii / VELOCITY_TIME_CONSTANT_S
    return kd * POSITION_CORNER_RAD_S, kd
