"""The declarative model of problem files (docs/problem-files.md): every key, its type and range, once.

The sections are pydantic dataclasses: they validate the parsed TOML (unknown keys are refused,
``robot`` is a union on ``robot.type``), they are the settings objects a :class:`~vservo.problem.Problem`
holds (``problem.sim``, ``problem.limits``, ...), and they give the JSON Schema of problem files
(``vservo schema``). Errors name the dotted key (``sim.dt``) and the expectation.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from functools import cache
from typing import Annotated, Any, Literal

import pinocchio as pin
from pydantic import ConfigDict, Discriminator, Field, Strict, Tag, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass

from .errors import ProblemError

_CONFIG = ConfigDict(extra="forbid")


@dataclasses.dataclass(frozen=True)
class Expect:
    """Annotation marker: what a value must be, in words (used in error messages)."""

    text: str


F = Annotated[float, Strict(), Field(allow_inf_nan=False)]  # a finite number (an int is taken)
FI = Annotated[float, Strict()]  # a number, inf allowed (NaN fails every bound)
I = Annotated[int, Strict()]  # noqa: E741 (an integer, not a bool)
Str = Annotated[str, Strict(), Expect("a string")]
StrList = Annotated[list[Annotated[str, Strict()]], Expect("a list of strings")]
Coordinate = Annotated[float, Strict(), Field(allow_inf_nan=False, ge=-1e4, le=1e4)]
FloatList = Annotated[list[Annotated[float, Strict(), Field(allow_inf_nan=False, ge=-1e4, le=1e4)]],
                      Expect("a list of finite numbers (|x| <= 1e4)")]
PosFloatList = Annotated[list[Annotated[float, Strict(), Field(gt=0)]], Field(min_length=1),
                         Expect("a list of positive numbers (inf: unbounded)")]
CartesianMax = Annotated[tuple[Annotated[float, Strict(), Field(gt=0)], Annotated[float, Strict(), Field(gt=0)]],
                         Expect("two positive numbers [m/s, rad/s] (inf: unbounded)")]
Distortion = Annotated[tuple[Annotated[float, Strict(), Field(allow_inf_nan=False, ge=-1e3, le=1e3)], ...],
                       Field(min_length=5, max_length=5), Expect("a list of 5 numbers (k1 k2 p1 p2 k3, |k| <= 1e3)")]
Points3 = Annotated[list[tuple[Coordinate, Coordinate, Coordinate]], Field(min_length=3, max_length=10_000),
                    Expect("a list of [x, y, z] points (at least 3, |coordinate| <= 1e4 m)")]
Points2 = Annotated[list[tuple[Annotated[float, Strict(), Field(allow_inf_nan=False, ge=-1e7, le=1e7)],
                               Annotated[float, Strict(), Field(allow_inf_nan=False, ge=-1e7, le=1e7)]]],
                    Field(min_length=1), Expect("a list of [u, v] pixel points (finite)")]
Angle3 = Annotated[tuple[Annotated[float, Strict(), Field(allow_inf_nan=False, ge=-1e3, le=1e3)], ...],
                   Field(min_length=3, max_length=3)]
Xyz = Annotated[tuple[Coordinate, ...], Field(min_length=3, max_length=3)]
_POSE_TEXT = "a table {xyz = [x, y, z], rpy = [r, p, y]} (or rpy_deg; |xyz| <= 1e4 m, |angle| <= 1e3)"


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class Pose:
    """A rigid transform: ``xyz`` (m) and roll-pitch-yaw angles, ``rpy`` in rad or ``rpy_deg``."""

    xyz: Xyz = (0.0, 0.0, 0.0)
    rpy: Angle3 | None = None
    rpy_deg: Angle3 | None = None

    def __post_init__(self) -> None:
        if self.rpy is not None and self.rpy_deg is not None:
            raise ValueError("give rpy or rpy_deg, not both")

    @property
    def se3(self) -> pin.SE3:
        """The transform as a Pinocchio SE3."""
        from .pose import se3_from_xyz_rpy

        rpy = self.rpy if self.rpy is not None else [math.radians(a) for a in (self.rpy_deg or (0.0, 0.0, 0.0))]
        return se3_from_xyz_rpy(list(self.xyz), list(rpy))


PoseField = Annotated[Pose, Expect(_POSE_TEXT)]


def _doc(text: str, default: Any = dataclasses.MISSING, factory: Any = dataclasses.MISSING,
         expect: str | None = None) -> Any:
    """A field with its doc (for the JSON Schema) and, for numbers, its expectation in words (for errors)."""
    meta = {"doc": text} if expect is None else {"doc": text, "expect": expect}
    if factory is not dataclasses.MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


# --- sections -----------------------------------------------------------------------------------
@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class CameraSection:
    """[camera]: pinhole intrinsics in pixels and the lens calibration."""

    width: Annotated[I, Field(gt=0, le=100_000)] = _doc("image width, px", 640, expect="a positive integer (<= 100000)")
    height: Annotated[I, Field(gt=0, le=100_000)] = _doc(
        "image height, px", 480, expect="a positive integer (<= 100000)")
    fx: Annotated[F, Field(gt=0, le=1e7)] = _doc("focal length, px", 800.0, expect="a positive number (<= 1e7)")
    fy: Annotated[F, Field(gt=0, le=1e7)] = _doc("focal length, px", 800.0, expect="a positive number (<= 1e7)")
    cx: Annotated[F, Field(ge=0, le=100_000)] | None = _doc(
        "principal point, px (width / 2)", None, expect="a number inside the image: 0 <= cx <= width")
    cy: Annotated[F, Field(ge=0, le=100_000)] | None = _doc(
        "principal point, px (height / 2)", None, expect="a number inside the image: 0 <= cy <= height")
    distortion: Distortion = _doc("k1 k2 p1 p2 k3 (OpenCV order): the calibration", (0.0,) * 5)


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class _RobotLimits:
    velocity_max: PosFloatList | None = _doc("per velocity component, rad/s (arm) or vx..wz (free camera)", None)
    acceleration_max: PosFloatList | None = _doc("per velocity component, per s (default: data sheet)", None)
    jerk_max: PosFloatList | None = _doc("per velocity component, per s^2", None)
    cartesian_velocity_max: CartesianMax | None = _doc(
        "hand (camera frame) speed limits [m/s, rad/s] (default: data sheet, else unbounded)", None)


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class FreeRobot(_RobotLimits):
    """[robot] type = "free": a 6-DOF camera, started at [start] camera."""

    type: Literal["free"] = "free"


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class _Arm(_RobotLimits):
    camera_frame: Str = _doc("required for an arm: the frame the camera is mounted on")
    q0: FloatList = _doc("required for an arm: the initial joint configuration")
    camera_mount: PoseField = _doc("eMc: the camera in the mount frame", factory=Pose)
    locked_joints: StrList = _doc("joints held at their q0 value (removed from the model)", factory=list)


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class ErdRobot(_Arm):
    """[robot] type = "example-robot-data": an arm by name."""

    name: Str = _doc("required: an example-robot-data robot name (e.g. 'panda')")
    type: Literal["example-robot-data"] = "example-robot-data"


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class UrdfRobot(_Arm):
    """[robot] type = "urdf": an arm from a URDF file."""

    urdf: Str = _doc("required: a URDF path relative to the problem file")
    type: Literal["urdf"] = "urdf"


def _robot_tag(v: Any) -> str | None:
    if isinstance(v, dict):
        t = v.get("type", "free")
        return t if isinstance(t, str) else None
    return getattr(v, "type", None)


RobotSection = Annotated[Annotated[FreeRobot, Tag("free")] | Annotated[ErdRobot, Tag("example-robot-data")]
                         | Annotated[UrdfRobot, Tag("urdf")], Discriminator(_robot_tag)]
ROBOT_CLASSES: dict[str, type] = {"free": FreeRobot, "example-robot-data": ErdRobot, "urdf": UrdfRobot}


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class TargetSection:
    """[target]: the target points in the world frame."""

    points: Points3 = _doc("required: the target points in the world frame")


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class StartSection:
    """[start]: free camera only."""

    camera: PoseField | None = _doc("initial oMc of the free camera", None)


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class GoalSection:
    """[goal]: exactly one of camera, q, pixels."""

    camera: PoseField | None = _doc("desired oMc", None)
    q: FloatList | None = _doc("desired joint configuration (arms)", None)
    pixels: Points2 | None = _doc("desired pixels, one [u, v] per target point", None)


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class Limits:
    """The bounds every controller is judged by (docs/problem-files.md [limits])."""

    image_margin_px: Annotated[F, Field(ge=0)] = _doc(
        "visibility bound, px", 0.0, expect="a number >= 0, below half the image")
    retreat_max_m: Annotated[FI, Field(ge=0)] = _doc(
        "camera retreat bound, m", math.inf, expect="a number >= 0 (inf: unbounded)")
    joint_margin_rad: Annotated[F, Field(ge=0)] = _doc(
        "keep this far inside the model's position limits, rad", 0.0,
        expect="a number >= 0, below every joint's half-range")
    v_max: Annotated[FI, Field(gt=0)] = _doc(
        "free camera linear speed bound, m/s (free camera only)", math.inf,
        expect="a positive number (inf: unbounded)")
    w_max: Annotated[FI, Field(gt=0)] = _doc(
        "free camera angular speed bound, rad/s (free camera only)", math.inf,
        expect="a positive number (inf: unbounded)")
    view_angle_max_deg: Annotated[FI, Field(gt=0)] = _doc(
        "largest angle between the target plane's normal and the line of sight to the target's centroid, deg",
        math.inf, expect="a number of degrees in (0, 90) (inf: unbounded)")


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class SimSettings:
    """Closed-loop settings (docs/problem-files.md [sim]) plus calibration errors seen only by the controller."""

    dt: Annotated[F, Field(ge=1e-5, le=1e3)] = _doc("control period, s", 0.01, expect="a control period >= 1e-5 s")
    t_max: Annotated[F, Field(gt=0)] = _doc("run length, s", 10.0, expect="a positive number of seconds")
    tol_px: Annotated[F, Field(gt=0, le=1e4)] = _doc(
        "converged when every feature is within tol_px of its goal", 0.5, expect="a positive number (<= 1e4)")
    noise_px: Annotated[F, Field(ge=0, le=1e4)] = _doc(
        "Gaussian pixel noise, sigma in px", 0.0, expect="a number >= 0 (<= 1e4)")
    depth: Literal["current", "desired", "estimated"] = _doc("depth used in L", "current")
    seed: Annotated[I, Field(ge=0, le=2**63 - 1)] = _doc("random seed", 0, expect="an integer >= 0")
    focal_error: Annotated[F, Field(gt=-1.0, lt=1.0)] = _doc(
        "relative error of the controller's fx, fy", 0.0, expect="a relative error in (-1, 1)")
    principal_error_px: tuple[F, F] = _doc("error of the controller's (cx, cy), px", (0.0, 0.0))
    mount_error: PoseField | None = _doc("hand-eye error: the controller believes eMc * mount_error", None)
    max_missing_frames: Annotated[I, Field(gt=0, le=1_000_000)] = _doc(
        "consecutive unusable frames that end a run as feature_lost", 10, expect="a positive integer")


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class PlantSettings:
    """How the simulated robot executes commands (docs/plant.md [plant])."""

    actuator: Literal["ideal", "clip", "fault"] = _doc("ideal | clip | fault", "clip")
    latency_steps: Annotated[I, Field(ge=0, le=1000)] = _doc(
        "the image used at step k was taken at step k - latency_steps", 0, expect="an integer in [0, 1000]")
    tracking_time_constant_s: Annotated[F, Field(ge=0, le=1e3)] = _doc(
        "first-order lag of the robot's velocity loop, s", 0.0, expect="a number in [0, 1000]")
    substeps: Annotated[I, Field(gt=0, le=1000)] = _doc(
        "integration substeps per dt", 1, expect="an integer in [1, 1000]")
    model: Literal["kinematic", "mujoco"] = _doc("kinematic | mujoco", "kinematic")
    robot_rate_hz: Annotated[F, Field(gt=0, le=1e6)] | None = _doc(
        "the robot's own rate, Hz (default: its data sheet, else the control rate 1 / sim.dt)", None,
        expect="a positive number (<= 1e6)")


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class TaskSettings:
    """What the controllers servo on ([task]: the features and their interaction matrices)."""

    features: Literal["points", "polar", "moments"] = _doc(
        "points (image coordinates) | polar (rho, theta of each point) | moments (centroid, area, orientation "
        "of the point set)", "points")


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class PerceptionSettings:
    """How features are measured (docs/perception.md [perception]); ``distortion`` is the true lens."""

    mode: Literal["ideal", "rendered"] = _doc("ideal | rendered", "ideal")
    pattern: Literal["aruco", "dots"] = _doc("what the target looks like", "aruco")
    dictionary: Str = _doc("ArUco dictionary", "DICT_APRILTAG_36h11")
    marker_id: Annotated[I, Field(ge=0, le=1_000_000)] = _doc("marker id", 0, expect="an integer >= 0")
    dot_radius_m: Annotated[F, Field(gt=0, le=1e3)] = _doc("dot radius, m", 0.01, expect="a positive number (<= 1000)")
    detector: Literal["aruco", "dots", "corners"] = _doc("feature detector", "aruco")
    image_noise: Annotated[F, Field(ge=0, le=255)] = _doc(
        "sensor noise, grey levels", 0.0, expect="a number in [0, 255]")
    blur_px: Annotated[F, Field(ge=0, le=1e3)] = _doc("defocus blur sigma, px", 0.0, expect="a number in [0, 1000]")
    exposure_s: Annotated[F, Field(ge=0, le=10)] = _doc("motion blur exposure, s", 0.0, expect="a number in [0, 10]")
    distortion: Distortion | None = _doc("the true lens (default: camera.distortion)", None)


@dataclass(frozen=True, config=_CONFIG, kw_only=True)
class ProblemFile:
    """A problem file (docs/problem-files.md): one visual-servoing scenario."""

    target: TargetSection = _doc("required: the target points")
    name: Str | None = _doc("the problem's name (default: the file's stem)", None)
    description: Str = _doc("one line", "")
    tags: StrList = _doc("free-form tags", factory=list)
    camera: CameraSection = _doc("pinhole intrinsics", factory=CameraSection)
    robot: RobotSection = _doc("the robot: free camera or arm", factory=FreeRobot)
    start: StartSection = _doc("free camera only: the initial pose", factory=StartSection)
    goal: GoalSection = _doc("exactly one of camera, q, pixels", factory=GoalSection)
    limits: Limits = _doc("the bounds controllers respect", factory=Limits)
    sim: SimSettings = _doc("the closed loop", factory=SimSettings)
    plant: PlantSettings = _doc("the simulated robot", factory=PlantSettings)
    perception: PerceptionSettings = _doc("how features are measured", factory=PerceptionSettings)
    task: TaskSettings = _doc("the features every controller servoes on", factory=TaskSettings)


SECTIONS: dict[str, type] = {"camera": CameraSection, "target": TargetSection, "start": StartSection,
                             "goal": GoalSection, "limits": Limits, "sim": SimSettings, "plant": PlantSettings,
                             "perception": PerceptionSettings, "task": TaskSettings}
TOP_KEYS = ("name", "description", "tags")


# --- keys, expectations, single values ----------------------------------------------------------
def _fields(cls: type) -> dict[str, Any]:
    return dict(cls.__pydantic_fields__)  # type: ignore[attr-defined]


def _section_fields(section: str) -> dict[str, Any]:
    if section == "":
        return {k: v for k, v in _fields(ProblemFile).items() if k in TOP_KEYS}
    if section == "robot":  # the keys of every robot type
        return {k: v for cls in ROBOT_CLASSES.values() for k, v in _fields(cls).items()}
    return _fields(SECTIONS[section]) if section in SECTIONS else {}


def _expectation(info: Any, meta: Any = None) -> str:
    if meta is not None and "expect" in meta:
        return str(meta["expect"])
    for m in info.metadata:
        if isinstance(m, Expect):
            return m.text
    ann = info.annotation
    for arg in getattr(ann, "__args__", ()):  # Optional[Annotated[...]]
        for m in getattr(arg, "__metadata__", ()):
            if isinstance(m, Expect):
                return m.text
    for m in getattr(ann, "__metadata__", ()):
        if isinstance(m, Expect):
            return m.text
    literal = _literal_values(ann)
    if literal:
        return "one of " + ", ".join(literal)
    if ann in (Pose, PoseField):
        return _POSE_TEXT
    return "a list of 2 numbers" if "tuple" in str(ann) else "a value of type " + str(ann)


def _literal_values(ann: Any) -> tuple[str, ...]:
    if getattr(ann, "__origin__", None) is Literal:
        return tuple(ann.__args__)
    return ()


@cache
def schema_table() -> dict[str, dict[str, str]]:
    """Every key by section ("" for the top level): its expectation in words."""
    out = {}
    for section in ("", "camera", "robot", "target", "start", "goal", "limits", "sim", "plant", "perception",
                    "task"):
        classes = [ProblemFile] if not section else (
            list(ROBOT_CLASSES.values()) if section == "robot" else [SECTIONS[section]])
        meta = {f.name: f.metadata for cls in classes for f in dataclasses.fields(cls)}
        out[section] = {k: _expectation(v, meta.get(k)) for k, v in _section_fields(section).items()}
    out["robot"]["type"] = "one of " + ", ".join(ROBOT_CLASSES)
    return out


def choices() -> dict[str, tuple[str, ...]]:
    """String keys with a fixed set of values (``sim.depth`` -> ("current", ...))."""
    out = {}
    for section in SECTIONS:
        for k, info in _section_fields(section).items():
            vals = _literal_values(info.annotation)
            if vals:
                out[f"{section}.{k}"] = vals
    return out


def key_kind(dotted: str) -> str | None:
    """What the value of a dotted key must be, in words; None if the key does not exist."""
    section, _, key = dotted.rpartition(".")
    return schema_table().get(section, {}).get(key)


@cache
def _adapter(dotted: str) -> TypeAdapter:
    section, _, key = dotted.rpartition(".")
    info = _section_fields(section)[key]
    tp: Any = Annotated[(info.annotation, *info.metadata)] if info.metadata else info.annotation
    return TypeAdapter(tp)


def check_value(dotted: str, value: Any, file: str | None = None) -> Any:
    """Raise ProblemError unless ``value`` fits the schema at ``dotted``; return the validated value."""
    if key_kind(dotted) is None:
        raise ProblemError(file, dotted, "unknown key")
    if dotted == "robot.type":
        if value not in ROBOT_CLASSES:
            raise ProblemError(file, dotted, f"expected one of {', '.join(ROBOT_CLASSES)}, got {value!r}")
        return value
    try:
        return _adapter(dotted).validate_python(value)
    except ValidationError as exc:
        raise _problem_error(exc, file, prefix=tuple(dotted.split("."))) from None


# --- validation of a whole file -----------------------------------------------------------------
def validate_file(data: Any, file: str) -> ProblemFile:
    """Validate parsed TOML against the model; the first error becomes a ProblemError naming the key."""
    if not isinstance(data, dict):
        raise ProblemError(file, None, "expected a table of sections")
    try:
        return TypeAdapter(ProblemFile).validate_python(data)
    except ValidationError as exc:
        raise _problem_error(exc, file, data=data) from None


def _split(loc: tuple) -> tuple[str, str]:
    """(section, key) of an error location: the union's tag, list indices and deeper keys dropped."""
    parts: list[str] = []
    for i, p in enumerate(loc):
        if not isinstance(p, str):
            break
        if i == 1 and parts == ["robot"] and p in ROBOT_CLASSES:
            continue  # the union's tag
        parts.append(p)
    if parts and parts[0] in SECTIONS or parts[:1] == ["robot"]:
        return parts[0], parts[1] if len(parts) > 1 else ""
    return "", parts[0] if parts else ""


def _dotted(loc: tuple) -> str:
    section, key = _split(loc)
    return f"{section}.{key}" if section and key else section or key


def _problem_error(exc: ValidationError, file: str | None, prefix: tuple = (), data: Any = None) -> ProblemError:
    err = exc.errors()[0]
    loc = tuple(prefix) + tuple(err["loc"])
    kind, value = err["type"], err.get("input")
    if kind == "union_tag_invalid" or (kind == "literal_error" and _dotted(loc) == "robot.type"):
        tag = value.get("type") if isinstance(value, dict) else value
        return ProblemError(file, "robot.type", f"expected one of {', '.join(ROBOT_CLASSES)}, got {tag!r}")
    if kind == "union_tag_not_found":
        return ProblemError(file, "robot.type", "expected a string")
    dotted = _dotted(loc)
    section, key = _split(loc)
    if not key and section:
        section, key = "", section
    if kind in ("unexpected_keyword_argument", "extra_forbidden"):
        if section == "" and key not in schema_table() and key not in TOP_KEYS:
            known = [k for k in schema_table() if k] + list(TOP_KEYS)
            return ProblemError(file, dotted, f"unknown key (expected one of: {', '.join(known)})")
        if section == "robot":
            rtype = loc[1] if len(loc) > 2 else "free"
            owners = [t for t, cls in ROBOT_CLASSES.items() if key in _fields(cls)]
            if owners:
                what = "arms" if set(owners) == {"example-robot-data", "urdf"} else f"robot.type = '{owners[0]}'"
                return ProblemError(file, dotted, f"only for {what} (robot.type is '{rtype}')")
        return ProblemError(file, dotted, f"unknown key (expected one of: {', '.join(schema_table()[section])})")
    if kind == "missing":
        if dotted == "target":
            return ProblemError(file, "target.points", "required: the target points in the world frame")
        text = _field_doc(section, key, loc)
        return ProblemError(file, dotted, text if text.startswith("required") else f"required: {text}")
    if kind in ("dataclass_type", "dataclass_args_type", "dict_type", "model_type") and key_kind(dotted) is None:
        return ProblemError(file, dotted, "expected a table")
    if kind == "literal_error":
        return ProblemError(file, dotted, f"expected one of {err['ctx']['expected'].replace(' or ', ', ')}, "
                                          f"got {value!r}")
    expect = key_kind(dotted) or "a valid value"
    if data is not None:
        value = _raw(data, dotted, value)
    detail = err["msg"].replace("Input should be ", "").replace("Value error, ", "")
    if kind.endswith(("_type", "_parsing")) and len(loc) <= 2:
        return ProblemError(file, dotted, f"expected {expect}, got {value!r}")
    return ProblemError(file, dotted, f"expected {expect}, got {value!r} ({detail})")


def _raw(data: Any, dotted: str, default: Any) -> Any:
    node = data
    for p in dotted.split("."):
        if not isinstance(node, dict) or p not in node:
            return default
        node = node[p]
    return node


def _field_doc(section: str, key: str, loc: tuple) -> str:
    if section == "robot" and len(loc) > 2 and loc[1] in ROBOT_CLASSES:
        flds = dataclasses.fields(ROBOT_CLASSES[loc[1]])
    else:
        flds = dataclasses.fields(SECTIONS[section]) if section in SECTIONS else dataclasses.fields(ProblemFile)
    for f in flds:
        if f.name == key:
            return str(f.metadata.get("doc", "required"))
    return "required"
