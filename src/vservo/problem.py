"""Problem files (docs/problem-files.md): load, validate, resolve the robot, the start and the goal."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .camera import PinholeCamera
from .datasheets import datasheet_for
from .errors import ProblemError
from .pose import estimate_pose
from .problem_checks import (  # noqa: F401 (the caps are part of vservo.problem's interface)
    MAX_INTEGRATIONS,
    MAX_STEPS,
    MAX_TRAJECTORY_BYTES,
    check_feasible,
    check_q,
    check_same_side,
    check_task,
    in_front,
)
from .robots import ArmCamera, FreeCamera, Robot
from .schema import (
    ROBOT_CLASSES,
    ErdRobot,
    FreeRobot,
    Limits,
    PerceptionSettings,
    PlantSettings,
    Pose,
    ProblemFile,
    SimSettings,
    TaskSettings,
    UrdfRobot,
    check_value,
    choices,
    key_kind,
    schema_table,
    validate_file,
)

__all__ = ["CHOICES", "SCHEMA", "ActuatorLimits", "Limits", "PerceptionSettings", "PlantSettings", "Pose", "Problem",
           "SimSettings", "apply_overrides", "check_value", "find_problems", "key_kind", "load_problem",
           "problem_from_dict", "read_toml"]

# --- schema: declared once, in schema.py ------------------------------------------------------
# SCHEMA: every key by section ("" = top level) with its expectation in words; CHOICES: string keys
# with a fixed set of values. Both are derived from the model, for listings and tests.
SCHEMA: dict[str, dict[str, str]] = schema_table()
CHOICES: dict[str, tuple[str, ...]] = choices()
ROBOT_TYPES = tuple(ROBOT_CLASSES)
DEPTH_POLICIES = CHOICES["sim.depth"]
ACTUATOR_MODES = CHOICES["plant.actuator"]
PLANT_MODELS = CHOICES["plant.model"]
PERCEPTION_MODES = CHOICES["perception.mode"]
PATTERNS = CHOICES["perception.pattern"]
DETECTORS = CHOICES["perception.detector"]


@dataclass(frozen=True)
class ActuatorLimits:
    """Per velocity component limits the plant enforces and the controllers respect (inf: unbounded).

    ``source`` says where the defaults came from (URDF, data sheet, the problem file).
    """

    velocity: np.ndarray  # (nv,) rad/s or m/s, rad/s
    acceleration: np.ndarray  # (nv,) per s
    jerk: np.ndarray  # (nv,) per s^2
    source: str = ""
    #: the hand's (camera frame's) speed limits: translation m/s, rotation rad/s (inf: unbounded)
    cartesian: np.ndarray = field(default_factory=lambda: np.full(2, np.inf))
    #: the robot's own rate (Hz): the plant filters and checks the command at this rate (inf: the control rate)
    rate_hz: float = math.inf

    @property
    def bounded(self) -> bool:
        return bool(np.isfinite(self.velocity).any() or np.isfinite(self.acceleration).any()
                    or np.isfinite(self.jerk).any() or np.isfinite(self.cartesian).any())

    def robot_periods(self, dt: float) -> int:
        """Robot periods per control period ``dt`` (1: the robot runs at the control rate)."""
        if not math.isfinite(self.rate_hz):
            return 1
        return max(1, int(round(self.rate_hz * dt)))


@dataclass
class Problem:
    """One visual-servoing scenario, resolved: camera, robot, target, start and goal."""

    name: str
    description: str
    tags: list[str]
    path: Path | None
    data: dict  # the validated file contents (for overrides and hashing)
    camera: PinholeCamera
    robot: Robot
    target_points: np.ndarray  # (n, 3) world frame
    q0: np.ndarray
    goal_pose: pin.SE3  # oMc*
    goal_q: np.ndarray | None
    goal_pixels: np.ndarray  # (n, 2) true camera
    goal_depth: np.ndarray  # (n,)
    limits: Limits
    sim: SimSettings
    actuator_limits: ActuatorLimits
    plant: PlantSettings = field(default_factory=PlantSettings)
    perception: PerceptionSettings = field(default_factory=PerceptionSettings)
    task: TaskSettings = field(default_factory=TaskSettings)
    _controller_robot: Robot | None = field(default=None, repr=False)

    def _repr_html_(self) -> str:
        from .notebook import problem_html

        return problem_html(self)

    @property
    def n_points(self) -> int:
        return len(self.target_points)

    @property
    def start_pose(self) -> pin.SE3:
        return self.robot.camera_pose(self.q0)

    @property
    def start_depth(self) -> np.ndarray:
        return self.camera.transform(self.start_pose, self.target_points)[:, 2]

    @property
    def retreat_reference_m(self) -> float:
        """max(mean Z(0), mean Z*): the mean depth above which the camera has retreated."""
        return float(max(self.start_depth.mean(), self.goal_depth.mean()))

    @property
    def controller_camera(self) -> PinholeCamera:
        """The intrinsics the controller believes (with the problem's calibration error)."""
        s = self.sim
        if s.focal_error == 0.0 and s.principal_error_px == (0.0, 0.0):
            return self.camera
        return self.camera.with_errors(1.0 + s.focal_error, s.principal_error_px)

    @property
    def controller_robot(self) -> Robot:
        """The robot model the controller believes (with the problem's hand-eye error)."""
        if self._controller_robot is None:
            err = self.sim.mount_error
            if err is None or self.robot.is_free:
                self._controller_robot = self.robot
            else:
                assert isinstance(self.robot, ArmCamera)
                self._controller_robot = self.robot.with_mount(self.robot.eMc * err.se3)
        return self._controller_robot

    def measure(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pixels (n, 2), depths (n,)) of the target seen by the true camera at configuration ``q``.

        Exact pinhole projection (NaN pixels for points behind the camera); what a controller is fed
        in a loop of your own: ``pixels, depth = problem.measure(q); controller.step(pixels, q, depth)``.
        """
        proj = self.camera.project(self.robot.camera_pose(q), self.target_points)
        return self.camera.to_pixels(proj.xy), proj.depth

    def content_hash(self) -> str:
        """Stable hash of the problem's content (not of its path)."""
        text = json.dumps(self.data, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def with_overrides(self, overrides: dict[str, Any]) -> Problem:
        """A copy with dotted keys replaced, validated like a file (``{"limits.retreat_max_m": 0.1}``)."""
        return problem_from_dict(apply_overrides(self.data, overrides, self.source), self.path,
                                 name=None if "name" not in self.data else self.data["name"])

    @property
    def source(self) -> str:
        return str(self.path) if self.path else f"<problem {self.name}>"


def apply_overrides(data: dict, overrides: dict[str, Any], file: str | None = None) -> dict:
    """Copy of ``data`` with dotted keys set; each key and value checked against the schema."""
    out = copy.deepcopy(data)
    for dotted, value in overrides.items():
        checked = check_value(dotted, value, file)
        if isinstance(checked, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)  # stored as the file would hold it (stable hashes)
        section, _, key = dotted.rpartition(".")
        if section and not isinstance(out.setdefault(section, {}), dict):
            raise ProblemError(file, section, "expected a table")
        (out[section] if section else out)[key] = value
    return out


# --- loading ------------------------------------------------------------------------------------
def _decode(raw: bytes, path: Path, error: type[ProblemError]) -> str:
    """UTF-8 (a byte-order mark is accepted); a bad byte is reported with its line, column and offset."""
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        start = exc.start
        line = raw.count(b"\n", 0, start) + 1
        column = start - (raw.rfind(b"\n", 0, start) + 1) + 1
        raise error(str(path), None, f"not UTF-8: byte 0x{raw[start]:02x} at line {line}, column {column} "
                                     f"(byte offset {start}); expected UTF-8 text") from None


def read_toml(path: Path, error: type[ProblemError] = ProblemError, what: str = "the file") -> dict:
    """Parse a UTF-8 TOML file; an unreadable, undecodable or invalid file raises ``error`` naming it."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise error(str(path), None, f"cannot read {what} ({exc.strerror or exc})") from exc
    text = _decode(raw, path, error)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(str(path), None, f"not valid TOML: {exc}") from exc


def load_problem(path: str | Path, overrides: dict[str, Any] | None = None) -> Problem:
    """Load and validate a problem file; ``overrides`` are dotted keys applied before validation."""
    path = Path(path)
    data = read_toml(path)
    if overrides:
        data = apply_overrides(data, overrides, str(path))
    return problem_from_dict(data, path)


def validate_structure(data: dict, file: str) -> ProblemFile:
    """Unknown sections and keys, values of the wrong kind or out of range (the declarative model)."""
    return validate_file(data, file)


@lru_cache(maxsize=32)
def _erd_arm(name: str, frame: str, mount: tuple, locked: tuple) -> ArmCamera:
    return ArmCamera.from_example_robot_data(name, frame, pin.XYZQUATToSE3(np.array(mount)), list(locked))


@lru_cache(maxsize=32)
def _urdf_arm(path: str, frame: str, mount: tuple, locked: tuple) -> ArmCamera:
    return ArmCamera.from_urdf(path, frame, pin.XYZQUATToSE3(np.array(mount)), list(locked))


def _known_erd_robots() -> list[str]:
    try:
        import example_robot_data.robots_loader as rl

        return sorted(getattr(rl, "ROBOTS", {}).keys())
    except Exception:  # noqa: BLE001 (only used to phrase an error)
        return []


def _build_robot(r: FreeRobot | ErdRobot | UrdfRobot, file: str, base: Path | None) -> Robot:
    if isinstance(r, FreeRobot):
        return FreeCamera()
    frame = r.camera_frame
    mount = tuple(pin.SE3ToXYZQUAT(r.camera_mount.se3))
    dupes = sorted({j for j in r.locked_joints if r.locked_joints.count(j) > 1})
    if dupes:
        raise ProblemError(file, "robot.locked_joints", f"expected each joint once, got {', '.join(dupes)} twice")
    locked = tuple(r.locked_joints)
    if isinstance(r, ErdRobot):
        known = _known_erd_robots()
        if known and r.name not in known:
            raise ProblemError(file, "robot.name", f"unknown example-robot-data robot {r.name!r}")
        loader = _erd_arm
        args: tuple = (r.name,)
    else:
        urdf = Path(r.urdf)
        if not urdf.is_absolute() and base is not None:
            urdf = base / urdf
        if not urdf.is_file():
            raise ProblemError(file, "robot.urdf", f"no such file: {urdf}")
        loader, args = _urdf_arm, (str(urdf.resolve()),)
    try:
        robot = loader(*args, frame, mount, locked)
    except KeyError as exc:
        name = exc.args[0]
        if name == frame:
            raise ProblemError(file, "robot.camera_frame", f"no frame named {frame!r} in the model") from None
        raise ProblemError(file, "robot.locked_joints", f"no joint named {name!r} in the model") from None
    except ProblemError:
        raise
    except Exception as exc:  # loaders raise assorted errors on a bad model or name
        key = "robot.urdf" if isinstance(r, UrdfRobot) else "robot.name"
        raise ProblemError(file, key, f"could not load the robot model: {exc}") from exc
    if robot.nv == 0:
        raise ProblemError(file, "robot.locked_joints", "locks every joint; expected at least one joint to move")
    return robot


def _camera(c: Any, file: str) -> PinholeCamera:
    cx = c.cx if c.cx is not None else c.width / 2
    cy = c.cy if c.cy is not None else c.height / 2
    for key, v, size in (("cx", cx, c.width), ("cy", cy, c.height)):
        if not 0.0 <= v <= size:
            raise ProblemError(file, f"camera.{key}", f"expected a principal point inside the image "
                                                      f"(0 <= {key} <= {size}), got {v!r}")
    return PinholeCamera(c.width, c.height, float(c.fx), float(c.fy), float(cx), float(cy),
                         tuple(float(x) for x in c.distortion))


def problem_from_dict(data: dict, path: Path | None = None, name: str | None = None) -> Problem:
    """Validate a problem's contents (as parsed from TOML) and resolve it."""
    file = str(path) if path else "<problem>"
    f = validate_file(data, file)
    base = path.parent if path else None
    camera = _camera(f.camera, file)
    robot = _build_robot(f.robot, file, base)
    points = np.asarray(f.target.points, dtype=float)
    spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if spread[1] < 1e-6 * max(1.0, spread[0]):  # coincident or collinear: no pose, no full-rank L
        raise ProblemError(file, "target.points", "expected at least 3 distinct, non-collinear points")

    if robot.is_free:
        if f.start.camera is None:
            raise ProblemError(file, "start.camera", "required for the free camera: the initial oMc")
        q0 = FreeCamera.configuration(f.start.camera.se3)
    else:
        if f.start.camera is not None:
            raise ProblemError(file, "start.camera", "only for the free camera; an arm starts at robot.q0")
        assert isinstance(f.robot, ErdRobot | UrdfRobot)
        q0 = check_q(robot, f.robot.q0, file, "robot.q0")
    in_front(camera, robot.camera_pose(q0), points, file, "robot.q0" if not robot.is_free else "start.camera")

    goal = f.goal
    given = [k for k in ("camera", "q", "pixels") if getattr(goal, k) is not None]
    if len(given) != 1:
        raise ProblemError(file, "goal", f"expected exactly one of goal.camera, goal.q, goal.pixels; "
                                         f"got {len(given)}" + (f" ({', '.join(given)})" if given else ""))
    goal_q = None
    if goal.camera is not None:
        goal_pose = goal.camera.se3
    elif goal.q is not None:
        if robot.is_free:
            raise ProblemError(file, "goal.q", "only for arms; the free camera's goal is goal.camera")
        goal_q = check_q(robot, goal.q, file, "goal.q")
        goal_pose = robot.camera_pose(goal_q)
    else:
        uv = np.asarray(goal.pixels, dtype=float)
        if len(uv) != len(points):
            raise ProblemError(file, "goal.pixels", f"expected {len(points)} points (one per target point), "
                                                    f"got {len(uv)}")
        xy_goal = camera.to_normalised(uv)
        try:
            with np.errstate(all="ignore"):
                goal_pose = estimate_pose(xy_goal, points)
                residual = camera.project(goal_pose, points)
                bad_fit = (not residual.all_in_front
                           or not np.max(np.abs(camera.to_pixels(residual.xy) - uv)) <= 1.0)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            bad_fit = True
        if bad_fit:
            raise ProblemError(file, "goal.pixels", "no camera pose projects target.points onto these pixels "
                                                    "(within 1 px); expected the image of the target at the goal, one "
                                                    "pixel per target point in [target] order")
    goal_depth = in_front(camera, goal_pose, points, file, f"goal.{given[0]}")
    check_same_side(points, robot.camera_pose(q0), goal_pose, file, f"goal.{given[0]}")
    goal_pixels = (np.asarray(goal.pixels, dtype=float) if goal.pixels is not None
                   else camera.to_pixels(camera.project(goal_pose, points).xy))

    check_feasible(f, camera, robot, len(points), file)
    check_task(f, camera.to_normalised(goal_pixels), file)
    if robot.is_free:
        robot = FreeCamera(f.limits.v_max, f.limits.w_max)
    actuator_limits = _actuator_limits(robot, f.robot, file, f.plant.robot_rate_hz, f.sim.dt)
    perception = f.perception
    if perception.distortion is None:  # the true lens defaults to the calibration
        perception = dataclasses.replace(perception, distortion=camera.distortion)
    return Problem(
        name=name or f.name or (path.stem if path else "problem"),
        description=f.description, tags=list(f.tags), path=path, data=data,
        camera=camera, robot=robot, target_points=points, q0=q0, goal_pose=goal_pose, goal_q=goal_q,
        goal_pixels=goal_pixels, goal_depth=goal_depth, limits=f.limits, sim=f.sim,
        actuator_limits=actuator_limits, plant=f.plant, perception=perception, task=f.task)


def _actuator_limits(robot: Robot, r: FreeRobot | ErdRobot | UrdfRobot, file: str, rate_hz: float | None = None,
                     dt: float = 0.0) -> ActuatorLimits:
    """[robot] velocity_max / acceleration_max / jerk_max / cartesian_velocity_max and the robot's rate
    (plant.robot_rate_hz), defaulting to the URDF and the data sheets; inconsistent values raise naming the key."""
    nv = robot.nv
    sheet = None if robot.is_free else datasheet_for(robot.joint_names())
    sources = []
    resolved: dict[str, Any] = {}
    for key, attr in (("velocity_max", "velocity"), ("acceleration_max", "acceleration"), ("jerk_max", "jerk")):
        values = getattr(r, key)
        if values is not None:
            if len(values) != nv:
                what = "vx vy vz wx wy wz" if robot.is_free else f"one per joint: {', '.join(robot.joint_names())}"
                raise ProblemError(file, f"robot.{key}", f"expected {nv} values ({what}), got {len(values)}")
            resolved[attr] = np.asarray(values, dtype=float)
            sources.append(f"{attr}: problem file")
        elif attr == "velocity" and not robot.is_free:
            resolved[attr] = np.asarray(robot.velocity_limit, dtype=float).copy()
            sources.append("velocity: URDF")
        elif sheet is not None and getattr(sheet, attr) is not None:
            resolved[attr] = np.asarray(getattr(sheet, attr), dtype=float)
            sources.append(f"{attr}: {sheet.source}")
        else:
            resolved[attr] = np.full(nv, np.inf)
    if r.cartesian_velocity_max is not None:
        resolved["cartesian"] = np.asarray(r.cartesian_velocity_max, dtype=float)
        sources.append("cartesian: problem file")
    elif sheet is not None and sheet.cartesian is not None:
        resolved["cartesian"] = np.asarray(sheet.cartesian, dtype=float)
        sources.append(f"cartesian: {sheet.source}")
    control_hz = 1.0 / dt if dt > 0 else math.inf
    if rate_hz is not None:
        # the robot cannot take commands slower than they come (1e-9: 1 / dt's rounding)
        if rate_hz < control_hz * (1.0 - 1e-9):
            raise ProblemError(file, "plant.robot_rate_hz", f"expected a rate at least the control rate 1 / sim.dt "
                                                            f"= {control_hz:g} Hz, got {rate_hz:g} Hz")
        resolved["rate_hz"] = float(rate_hz)
    elif sheet is not None and sheet.rate_hz is not None and sheet.rate_hz >= control_hz * (1.0 - 1e-9):
        resolved["rate_hz"] = float(sheet.rate_hz)
    return ActuatorLimits(**resolved, source="; ".join(sources) or "unbounded")


def find_problems(root: str | Path) -> list[Path]:
    """Problem files under a folder (recursively), sorted."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*.toml") if "generate" not in p.parts)
