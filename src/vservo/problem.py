"""Problem files (DESIGN §3): load, validate, resolve the robot, the start and the goal."""

from __future__ import annotations

import copy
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
from .robots import ArmCamera, FreeCamera, Robot, se3_from_xyz_rpy

# --- schema -------------------------------------------------------------------------------------
# Each key maps to a kind checked by _check. "pose" is a table {xyz = [3], rpy = [3] | rpy_deg = [3]}.
SCHEMA: dict[str, dict[str, str]] = {
    "": {"name": "str", "description": "str", "tags": "str_list"},
    "camera": {"width": "pos_int", "height": "pos_int", "fx": "pos_float", "fy": "pos_float",
               "cx": "float", "cy": "float", "distortion": "float5"},
    "robot": {"type": "str", "name": "str", "urdf": "str", "camera_frame": "str", "camera_mount": "pose",
              "q0": "float_list", "locked_joints": "str_list", "velocity_max": "pos_float_list",
              "acceleration_max": "pos_float_list", "jerk_max": "pos_float_list"},
    "target": {"points": "points3"},
    "start": {"camera": "pose"},
    "goal": {"camera": "pose", "q": "float_list", "pixels": "points2"},
    "limits": {"image_margin_px": "nonneg_float", "retreat_max_m": "nonneg_float",
               "joint_margin_rad": "nonneg_float", "v_max": "pos_float", "w_max": "pos_float"},
    "sim": {"dt": "pos_float", "t_max": "pos_float", "tol_px": "pos_float", "noise_px": "nonneg_float",
            "depth": "str", "seed": "int", "focal_error": "float", "principal_error_px": "float2",
            "mount_error": "pose", "max_missing_frames": "pos_int"},
    "plant": {"actuator": "str", "latency_steps": "nonneg_int", "tracking_time_constant_s": "nonneg_float",
              "substeps": "pos_int", "model": "str"},
    "perception": {"mode": "str", "pattern": "str", "dictionary": "str", "marker_id": "nonneg_int",
                   "dot_radius_m": "pos_float", "detector": "str", "image_noise": "nonneg_float",
                   "blur_px": "nonneg_float", "exposure_s": "nonneg_float", "distortion": "float5"},
}
ROBOT_TYPES = ("free", "example-robot-data", "urdf")
DEPTH_POLICIES = ("current", "desired", "estimated")
ACTUATOR_MODES = ("ideal", "clip", "fault")
PLANT_MODELS = ("kinematic", "mujoco")
PERCEPTION_MODES = ("ideal", "rendered")
PATTERNS = ("aruco", "dots")
DETECTORS = ("aruco", "dots", "corners")
# Choices of string keys, checked at load time with the allowed values in the message.
CHOICES: dict[str, tuple[str, ...]] = {
    "sim.depth": DEPTH_POLICIES, "plant.actuator": ACTUATOR_MODES, "plant.model": PLANT_MODELS,
    "perception.mode": PERCEPTION_MODES, "perception.pattern": PATTERNS, "perception.detector": DETECTORS,
}
_KIND_TEXT = {
    "str": "a string", "str_list": "a list of strings", "pos_int": "a positive integer",
    "int": "an integer", "nonneg_int": "an integer >= 0", "float": "a number", "pos_float": "a positive number",
    "nonneg_float": "a number >= 0", "float_list": "a list of numbers", "float2": "a list of 2 numbers",
    "float5": "a list of 5 numbers", "pos_float_list": "a list of positive numbers (inf: unbounded)",
    "points3": "a list of [x, y, z] points (at least 3)", "points2": "a list of [u, v] pixel points",
    "pose": "a table {xyz = [x, y, z], rpy = [r, p, y]} (or rpy_deg)",
}


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check(kind: str, v: Any) -> bool:
    if kind == "str":
        return isinstance(v, str)
    if kind == "str_list":
        return isinstance(v, list) and all(isinstance(x, str) for x in v)
    if kind in ("int", "pos_int", "nonneg_int"):
        return isinstance(v, int) and not isinstance(v, bool) and (
            kind == "int" or (v > 0 if kind == "pos_int" else v >= 0))
    if kind in ("float", "pos_float", "nonneg_float"):
        if not _is_num(v):
            return kind == "nonneg_float" and v == math.inf
        return kind == "float" or (v > 0 if kind == "pos_float" else v >= 0)
    if kind == "float_list":
        return isinstance(v, list) and all(_is_num(x) for x in v)
    if kind in ("float2", "float5"):
        return isinstance(v, list) and len(v) == int(kind[-1]) and all(_is_num(x) for x in v)
    if kind == "pos_float_list":
        return isinstance(v, list) and len(v) > 0 and all(
            isinstance(x, int | float) and not isinstance(x, bool) and not math.isnan(x) and x > 0 for x in v)
    if kind in ("points3", "points2"):
        d = 3 if kind == "points3" else 2
        return (isinstance(v, list) and len(v) >= (3 if d == 3 else 1)
                and all(isinstance(p, list) and len(p) == d and all(_is_num(x) for x in p) for p in v))
    if kind == "pose":
        if not isinstance(v, dict) or set(v) - {"xyz", "rpy", "rpy_deg"} or ("rpy" in v and "rpy_deg" in v):
            return False
        return all(isinstance(v.get(k, [0, 0, 0]), list) and len(v.get(k, [0, 0, 0])) == 3
                   and all(_is_num(x) for x in v.get(k, [0, 0, 0])) for k in ("xyz", "rpy", "rpy_deg"))
    raise AssertionError(kind)


def key_kind(dotted: str) -> str | None:
    """Schema kind of a dotted problem key (``limits.retreat_max_m``), None if there is no such key."""
    section, _, key = dotted.rpartition(".")
    return SCHEMA.get(section, {}).get(key)


def check_value(dotted: str, value: Any, file: str | None = None) -> None:
    """Raise ProblemError unless ``value`` fits the schema at ``dotted``."""
    kind = key_kind(dotted)
    if kind is None:
        raise ProblemError(file, dotted, "unknown key")
    if not _check(kind, value):
        raise ProblemError(file, dotted, f"expected {_KIND_TEXT[kind]}, got {value!r}")


def _pose(v: dict) -> pin.SE3:
    rpy = v.get("rpy", [math.radians(a) for a in v.get("rpy_deg", [0.0, 0.0, 0.0])])
    return se3_from_xyz_rpy(v.get("xyz", [0.0, 0.0, 0.0]), rpy)


# --- settings -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Limits:
    """The bounds every controller is judged by (DESIGN §3 [limits])."""

    image_margin_px: float = 0.0
    retreat_max_m: float = math.inf
    joint_margin_rad: float = 0.0
    v_max: float = math.inf
    w_max: float = math.inf


@dataclass(frozen=True)
class SimSettings:
    """Closed-loop settings (DESIGN §3 [sim]) plus calibration errors seen only by the controller."""

    dt: float = 0.01
    t_max: float = 10.0
    tol_px: float = 0.5
    noise_px: float = 0.0
    depth: str = "current"
    seed: int = 0
    focal_error: float = 0.0  # relative error of the controller's fx, fy
    principal_error_px: tuple[float, float] = (0.0, 0.0)
    mount_error: pin.SE3 | None = None  # the controller believes eMc * mount_error
    max_missing_frames: int = 10  # consecutive unusable frames that end a run as feature_lost


@dataclass(frozen=True)
class PlantSettings:
    """How the simulated robot executes commands (DESIGN §3b [plant])."""

    actuator: str = "clip"  # "ideal" | "clip" | "fault"
    latency_steps: int = 0
    tracking_time_constant_s: float = 0.0
    substeps: int = 1
    model: str = "kinematic"  # "kinematic" | "mujoco"


@dataclass(frozen=True)
class PerceptionSettings:
    """How features are measured (DESIGN §3c [perception]); ``distortion`` is the true lens."""

    mode: str = "ideal"  # "ideal" | "rendered"
    pattern: str = "aruco"
    dictionary: str = "DICT_APRILTAG_36h11"
    marker_id: int = 0
    dot_radius_m: float = 0.01
    detector: str = "aruco"
    image_noise: float = 0.0
    blur_px: float = 0.0
    exposure_s: float = 0.0
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ActuatorLimits:
    """Per velocity component limits the plant enforces and the controllers respect (inf: unbounded).

    ``source`` says where the defaults came from (URDF, data sheet, the problem file).
    """

    velocity: np.ndarray  # (nv,) rad/s or m/s, rad/s
    acceleration: np.ndarray  # (nv,) per s
    jerk: np.ndarray  # (nv,) per s^2
    source: str = ""

    @property
    def bounded(self) -> bool:
        return bool(np.isfinite(self.velocity).any() or np.isfinite(self.acceleration).any()
                    or np.isfinite(self.jerk).any())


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
                self._controller_robot = self.robot.with_mount(self.robot.eMc * err)
        return self._controller_robot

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
        if isinstance(value, int) and not isinstance(value, bool) and key_kind(dotted) in (
                "float", "pos_float", "nonneg_float"):
            value = float(value)
        check_value(dotted, value, file)
        section, _, key = dotted.rpartition(".")
        (out.setdefault(section, {}) if section else out)[key] = value
    return out


# --- loading ------------------------------------------------------------------------------------
def read_toml(path: Path, error: type[ProblemError] = ProblemError, what: str = "the file") -> dict:
    """Parse a TOML file; an unreadable or invalid file raises ``error`` naming it."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise error(str(path), None, f"cannot read {what} ({exc.strerror or exc})") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(str(path), None, f"not valid TOML: {exc}") from exc


def load_problem(path: str | Path, overrides: dict[str, Any] | None = None) -> Problem:
    """Load and validate a problem file; ``overrides`` are dotted keys applied before validation."""
    path = Path(path)
    data = read_toml(path)
    if overrides:
        validate_structure(data, str(path))
        data = apply_overrides(data, overrides, str(path))
    return problem_from_dict(data, path)


def validate_structure(data: dict, file: str) -> None:
    """Unknown sections and keys, and values of the wrong kind."""
    for key, value in data.items():
        if key in SCHEMA[""]:
            check_value(key, value, file)
        elif key in SCHEMA and key != "":
            if not isinstance(value, dict):
                raise ProblemError(file, key, "expected a table")
            for sub, v in value.items():
                check_value(f"{key}.{sub}", v, file)
        else:
            raise ProblemError(file, key, f"unknown key (expected one of: {', '.join(k for k in SCHEMA if k)}"
                                          f", {', '.join(SCHEMA[''])})")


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


def _build_robot(r: dict, file: str, base: Path | None) -> Robot:
    rtype = r.get("type", "free")
    if rtype not in ROBOT_TYPES:
        raise ProblemError(file, "robot.type", f"expected one of {', '.join(ROBOT_TYPES)}, got {rtype!r}")
    if rtype == "free":
        for k in ("name", "urdf", "camera_frame", "camera_mount", "q0", "locked_joints"):
            if k in r:
                raise ProblemError(file, f"robot.{k}", "only for arms (robot.type is 'free')")
        return FreeCamera()
    frame = r.get("camera_frame")
    if frame is None:
        raise ProblemError(file, "robot.camera_frame", "required for an arm: the frame the camera is mounted on")
    mount = tuple(pin.SE3ToXYZQUAT(_pose(r.get("camera_mount", {}))))
    locked = tuple(r.get("locked_joints", []))
    if rtype == "example-robot-data":
        if "urdf" in r:
            raise ProblemError(file, "robot.urdf", "only with robot.type = 'urdf'")
        name = r.get("name")
        if name is None:
            raise ProblemError(file, "robot.name", "required: an example-robot-data robot name (e.g. 'panda')")
        known = _known_erd_robots()
        if known and name not in known:
            raise ProblemError(file, "robot.name", f"unknown example-robot-data robot {name!r}")
        loader = _erd_arm
        args: tuple = (name,)
    else:
        if "name" in r:
            raise ProblemError(file, "robot.name", "only with robot.type = 'example-robot-data'")
        if "urdf" not in r:
            raise ProblemError(file, "robot.urdf", "required: a URDF path relative to the problem file")
        urdf = Path(r["urdf"])
        if not urdf.is_absolute() and base is not None:
            urdf = base / urdf
        if not urdf.is_file():
            raise ProblemError(file, "robot.urdf", f"no such file: {urdf}")
        loader, args = _urdf_arm, (str(urdf.resolve()),)
    try:
        return loader(*args, frame, mount, locked)
    except KeyError as exc:
        name = exc.args[0]
        if name == frame:
            raise ProblemError(file, "robot.camera_frame", f"no frame named {frame!r} in the model") from None
        raise ProblemError(file, "robot.locked_joints", f"no joint named {name!r} in the model") from None
    except ProblemError:
        raise
    except Exception as exc:  # loaders raise assorted errors on a bad model or name
        key = "robot.urdf" if rtype == "urdf" else "robot.name"
        raise ProblemError(file, key, f"could not load the robot model: {exc}") from exc


def _in_front(camera: PinholeCamera, oMc: pin.SE3, points: np.ndarray, file: str, key: str) -> np.ndarray:
    z = camera.transform(oMc, points)[:, 2]
    bad = np.flatnonzero(z <= 1e-6)
    if bad.size:
        raise ProblemError(file, key, f"target point(s) {bad.tolist()} at or behind this camera "
                                      f"(depths {np.round(z[bad], 4).tolist()} m); expected depths > 0")
    return z


def _check_q(robot: Robot, q: list, file: str, key: str) -> np.ndarray:
    if len(q) != robot.nq:
        raise ProblemError(file, key, f"expected {robot.nq} values (the model's nq), got {len(q)}")
    qa = np.asarray(q, dtype=float)
    lo, hi = robot.position_lower, robot.position_upper
    out = np.flatnonzero((qa < lo - 1e-12) | (qa > hi + 1e-12))
    if out.size:
        names = robot.joint_names()
        j = int(out[0])
        raise ProblemError(file, key, f"joint {j} ({names[j] if j < len(names) else j}) = {qa[j]:.4f} is outside "
                                      f"the model's limits [{lo[j]:.4f}, {hi[j]:.4f}]")
    return qa


def problem_from_dict(data: dict, path: Path | None = None, name: str | None = None) -> Problem:
    """Validate a problem's contents (as parsed from TOML) and resolve it."""
    file = str(path) if path else "<problem>"
    validate_structure(data, file)
    base = path.parent if path else None
    cam_d = data.get("camera", {})
    width, height = cam_d.get("width", 640), cam_d.get("height", 480)
    camera = PinholeCamera(width, height, float(cam_d.get("fx", 800.0)), float(cam_d.get("fy", 800.0)),
                           float(cam_d.get("cx", width / 2)), float(cam_d.get("cy", height / 2)),
                           tuple(float(x) for x in cam_d.get("distortion", (0.0,) * 5)))
    robot = _build_robot(data.get("robot", {}), file, base)
    if "target" not in data or "points" not in data["target"]:
        raise ProblemError(file, "target.points", "required: the target points in the world frame")
    points = np.asarray(data["target"]["points"], dtype=float)
    spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if spread[1] < 1e-6:  # coincident or collinear: no pose, no interaction matrix of full rank
        raise ProblemError(file, "target.points", "expected at least 3 distinct, non-collinear points")

    start = data.get("start", {})
    if robot.is_free:
        if "camera" not in start:
            raise ProblemError(file, "start.camera", "required for the free camera: the initial oMc")
        q0 = FreeCamera.configuration(_pose(start["camera"]))
    else:
        if start:
            raise ProblemError(file, "start.camera", "only for the free camera; an arm starts at robot.q0")
        if "q0" not in data["robot"]:
            raise ProblemError(file, "robot.q0", "required for an arm: the initial joint configuration")
        q0 = _check_q(robot, data["robot"]["q0"], file, "robot.q0")
    _in_front(camera, robot.camera_pose(q0), points, file, "robot.q0" if not robot.is_free else "start.camera")

    goal = data.get("goal", {})
    given = [k for k in ("camera", "q", "pixels") if k in goal]
    if len(given) != 1:
        raise ProblemError(file, "goal", f"expected exactly one of goal.camera, goal.q, goal.pixels; "
                                         f"got {len(given)}" + (f" ({', '.join(given)})" if given else ""))
    goal_q = None
    if given[0] == "camera":
        goal_pose = _pose(goal["camera"])
    elif given[0] == "q":
        if robot.is_free:
            raise ProblemError(file, "goal.q", "only for arms; the free camera's goal is goal.camera")
        goal_q = _check_q(robot, goal["q"], file, "goal.q")
        goal_pose = robot.camera_pose(goal_q)
    else:
        uv = np.asarray(goal["pixels"], dtype=float)
        if len(uv) != len(points):
            raise ProblemError(file, "goal.pixels", f"expected {len(points)} points (one per target point), "
                                                    f"got {len(uv)}")
        xy_goal = camera.to_normalised(uv)
        try:
            goal_pose = estimate_pose(xy_goal, points)
            residual = camera.project(goal_pose, points)
            bad_fit = not residual.all_in_front or np.max(np.abs(camera.to_pixels(residual.xy) - uv)) > 1.0
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            bad_fit = True
        if bad_fit:
            raise ProblemError(file, "goal.pixels", "no camera pose projects target.points onto these pixels "
                                                    "(within 1 px); expected the image of the target at the goal")
    goal_depth = _in_front(camera, goal_pose, points, file, f"goal.{given[0]}")
    goal_pixels = (np.asarray(goal["pixels"], dtype=float) if given[0] == "pixels"
                   else camera.to_pixels(camera.project(goal_pose, points).xy))

    lim = data.get("limits", {})
    limits = Limits(**{k: float(v) for k, v in lim.items()})
    if robot.is_free:
        robot = FreeCamera(limits.v_max, limits.w_max)
    for dotted, allowed in CHOICES.items():
        section, key = dotted.split(".")
        value = data.get(section, {}).get(key)
        if value is not None and value not in allowed:
            raise ProblemError(file, dotted, f"expected one of {', '.join(allowed)}, got {value!r}")
    actuator_limits = _actuator_limits(robot, data.get("robot", {}), file)
    plant = PlantSettings(**{k: (float(v) if k == "tracking_time_constant_s" else v)
                             for k, v in data.get("plant", {}).items()})
    perc_d = dict(data.get("perception", {}))
    perc_d.setdefault("distortion", list(camera.distortion))  # the true lens defaults to the calibration
    perc_d["distortion"] = tuple(float(x) for x in perc_d["distortion"])
    for k in ("dot_radius_m", "image_noise", "blur_px", "exposure_s"):
        if k in perc_d:
            perc_d[k] = float(perc_d[k])
    perception = PerceptionSettings(**perc_d)
    sim_d = dict(data.get("sim", {}))
    if "principal_error_px" in sim_d:
        sim_d["principal_error_px"] = tuple(float(x) for x in sim_d["principal_error_px"])
    if "mount_error" in sim_d:
        sim_d["mount_error"] = _pose(sim_d["mount_error"])
    for k in ("dt", "t_max", "tol_px", "noise_px", "focal_error"):
        if k in sim_d:
            sim_d[k] = float(sim_d[k])
    sim = SimSettings(**sim_d)
    if sim.dt > sim.t_max:
        raise ProblemError(file, "sim.dt", f"expected dt <= t_max ({sim.t_max}), got {sim.dt}")
    if sim.focal_error <= -1.0:
        raise ProblemError(file, "sim.focal_error", "expected a relative error > -1")

    return Problem(
        name=name or data.get("name") or (path.stem if path else "problem"),
        description=data.get("description", ""), tags=list(data.get("tags", [])), path=path, data=data,
        camera=camera, robot=robot, target_points=points, q0=q0, goal_pose=goal_pose, goal_q=goal_q,
        goal_pixels=goal_pixels, goal_depth=goal_depth, limits=limits, sim=sim, actuator_limits=actuator_limits,
        plant=plant, perception=perception)


def _actuator_limits(robot: Robot, r: dict, file: str) -> ActuatorLimits:
    """[robot] velocity_max / acceleration_max / jerk_max, defaulting to the URDF and the data sheets."""
    nv = robot.nv
    sheet = None if robot.is_free else datasheet_for(robot.joint_names())
    sources = []
    resolved = {}
    for key, attr in (("velocity_max", "velocity"), ("acceleration_max", "acceleration"), ("jerk_max", "jerk")):
        if key in r:
            values = r[key]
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
    return ActuatorLimits(**resolved, source="; ".join(sources) or "unbounded")


def find_problems(root: str | Path) -> list[Path]:
    """Problem files under a folder (recursively), sorted."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*.toml") if "generate" not in p.parts)
