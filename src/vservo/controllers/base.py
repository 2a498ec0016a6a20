"""Controller interface, parameters and the shared step bookkeeping."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..errors import InsufficientFeatures, ParameterError, ProblemError
from ..features import TASK_FEATURES
from ..plant import rate_scale, velocity_scale
from ..problem import Problem
from ..state import ServoContext, ServoState
from ..values import check_param, value_expectation


@dataclass(frozen=True)
class Param:
    """A controller parameter: default, type, allowed values or range, and a one-line doc.

    A float parameter must be finite (NaN and inf are refused), and within [minimum, maximum].
    """

    default: Any
    doc: str
    choices: tuple | None = None
    minimum: float | None = None
    maximum: float | None = None

    def coerce(self, controller: str, key: str, value: Any) -> Any:
        """The validated value (an int is taken for a float); ParameterError says what was expected."""
        try:
            return check_param(self.default, value, self.choices, self.minimum, self.maximum)
        except ValueError as exc:
            raise ParameterError(controller, key, str(exc)) from None

    @property
    def expectation(self) -> str:
        """What a value must be, in words."""
        return value_expectation(self.default, self.choices, self.minimum, self.maximum)


@dataclass
class StepInfo:
    """What a controller reports of its last step (recorded per step by the simulator)."""

    failed: bool = False
    message: str = ""
    unusable: bool = False  # too few features in this frame: the controller stopped the robot
    active: list[str] = field(default_factory=list)
    relaxed: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


COMMON_PARAMS: dict[str, Param] = {}


class Controller(ABC):
    """A visual servo controller.

    Use: ``c = make_controller("ibvs", gain=1.0); c.reset(problem)``; then each period
    ``u = c.step(pixels, q, depths)`` returns joint velocities (the camera twist for the free camera).
    """

    name: ClassVar[str]
    summary: ClassVar[str] = ""
    PARAMS: ClassVar[dict[str, Param]] = {}
    #: the ``[task] features`` this controller servoes on (a problem with another task is refused)
    TASKS: ClassVar[tuple[str, ...]] = ("points",)
    #: why the other tasks are not supported (appended to the refusal)
    TASKS_WHY: ClassVar[str] = "not supported by this controller"

    def __init__(self, **params: Any) -> None:
        spec = self.param_spec()
        for key in params:
            if key not in spec:
                raise ParameterError(self.name, key, f"unknown parameter (expected one of: {', '.join(spec)})")
        self.params: dict[str, Any] = {k: p.coerce(self.name, k, params.get(k, p.default)) for k, p in spec.items()}
        self.last_info = StepInfo()
        self._ctx: ServoContext | None = None
        self.last_state: ServoState | None = None
        self.last_command: np.ndarray | None = None

    @classmethod
    def param_spec(cls) -> dict[str, Param]:
        return {**cls.PARAMS, **COMMON_PARAMS}

    @classmethod
    def bench_variants(cls) -> dict[str, dict[str, Any]]:
        """Rows this controller adds to ``vservo bench``: row name -> parameters."""
        return {cls.name: {}}

    @property
    def ctx(self) -> ServoContext:
        """The servo context of the problem given to :meth:`reset` (measurements -> ServoState)."""
        if self._ctx is None:
            raise RuntimeError(f"controller '{self.name}': call reset(problem) first")
        return self._ctx

    def reset(self, problem: Problem) -> None:
        """Set up for a problem (robot, camera, goal, limits); clears any internal state.

        A problem whose ``[task] features`` this controller cannot servo on raises ProblemError.
        """
        kind = problem.task.features
        if kind not in self.TASKS:
            others = [t for t in TASK_FEATURES if t not in self.TASKS]
            raise ProblemError(problem.source, "task.features",
                               f"controller '{self.name}' servoes on {' or '.join(map(repr, self.TASKS))} "
                               f"features only, got {kind!r} ({', '.join(others)}: {self.TASKS_WHY}; "
                               f"expected one of: {', '.join(self.TASKS)})")
        self.problem = problem
        self._ctx = ServoContext(problem)
        self.robot = self._ctx.robot
        self.last_info = StepInfo()
        self.last_state = None
        self.last_command = np.zeros(self.robot.nv)
        self.command_before = np.zeros(self.robot.nv)  # the command before the last one (the jerk)
        self._boxes: Any = None  # limit_command's hard boxes, built on first use
        self.setup()

    def assume_moving(self, u: np.ndarray) -> None:
        """After :meth:`reset`: the robot already moves at ``u`` (nv,), the command sent so far (a run that
        starts in motion, e.g. the near-limit benchmark)."""
        self.last_command = np.array(u, dtype=float)
        self.command_before = self.last_command.copy()

    def setup(self) -> None:  # noqa: B027 (optional hook)
        """Hook run by reset() once the context exists."""

    def step(self, pixels: np.ndarray, q: np.ndarray, depths: np.ndarray | None = None) -> np.ndarray:
        """One control period: measured pixels (n, 2), configuration q, optional depths -> velocity (nv,).

        A frame with too few usable features (``InsufficientFeatures``) stops the robot (braking within the
        acceleration limits of ``problem.actuator_limits``) and sets ``last_info.unusable``; the simulator
        ends the run after ``sim.max_missing_frames`` such frames.
        """
        if self._ctx is None:
            raise RuntimeError(f"controller '{self.name}': call reset(problem) before step()")
        try:
            state = self.ctx.observe(pixels, q, depths)
        except InsufficientFeatures as exc:  # stop the robot for this frame
            self.last_state = None
            self.last_info = StepInfo(unusable=True, message=str(exc))
            u = self.braking_command()
            if np.any(u):  # the depth estimate must know the robot still moves while it brakes
                self.ctx.commanded(self.robot.camera_jacobian(self.ctx.check_q(q)) @ u)
            self.last_command = u
            return u.copy()
        self.last_state = state
        u = np.asarray(self.compute(state), dtype=float)
        if not np.all(np.isfinite(u)):  # never command a non-finite velocity: brake, count as failed
            self.last_info = StepInfo(failed=True, message=f"non-finite command {u.tolist()}; stopped")
            u = self.stop_command(state.J)
        self.ctx.commanded(state.J @ u)
        self.command_before = self.last_command if self.last_command is not None else np.zeros_like(u)
        self.last_command = np.array(u, dtype=float)
        return u

    @property
    def depth_used(self) -> np.ndarray | None:
        """(n,) the depths the last step used in L, NaN for features it did not use (None before a step)."""
        state = self.last_state
        if state is None:
            return None
        index = getattr(state, "index", None)
        if index is None:
            return np.asarray(state.depth, dtype=float).copy()
        out = np.full(self.problem.n_points, np.nan)
        out[np.asarray(index, dtype=int)] = state.depth
        return out

    def braking_command(self) -> np.ndarray:
        """The stop for a frame without enough features: the last command brought to zero as fast as the
        acceleration limits allow (zero at once when they are unbounded), so that the command stays what
        the robot can do and the next frame starts from the velocity the robot really has."""
        prev = self.last_command if self.last_command is not None else np.zeros(self.robot.nv)
        acc = np.asarray(self.problem.actuator_limits.acceleration, dtype=float) * self.problem.sim.dt
        zero = np.zeros_like(prev)
        if prev.shape != acc.shape or not np.any(prev):
            return zero
        return prev + rate_scale(zero, prev, acc) * (zero - prev)

    def stop_command(self, J: np.ndarray | None = None) -> np.ndarray:
        """The stop after a failed step, as the simulator executes it: zero projected onto the robot's hard
        boxes from the last two commands (acceleration, jerk at its rate, Cartesian with ``J``;
        ``constraints.feasible``), so the controller's record of what it sent is what the robot got."""
        prev = self.last_command if self.last_command is not None else np.zeros(self.robot.nv)
        u, _ = self.hard_boxes().project(np.zeros_like(prev), prev, self.command_before, J)
        return u

    def hard_boxes(self) -> Any:
        """The robot's hard boxes on one command (``constraints.feasible.CommandBoxes``), built on first use."""
        if self._boxes is None:
            from ..constraints.feasible import CommandBoxes

            self._boxes = CommandBoxes.from_problem(self.problem)
        return self._boxes

    def limit_command(self, u: np.ndarray, J: np.ndarray | None = None) -> np.ndarray:
        """``u`` scaled as a whole to the robot's velocity limits, then its change since the last command
        scaled as a whole to the acceleration limits (ViSP's saturation; the direction of each is kept); under
        jerk limits then clipped per component into the robot's hard boxes (``constraints.feasible``: the jerk
        at the robot's rate lets no command change its acceleration at once).

        ``J`` (6, nv): the camera Jacobian; with it the command is first scaled to the hand's Cartesian limits.
        The limits come from ``problem.actuator_limits``; unbounded components never scale.
        """
        limits = self.problem.actuator_limits
        u = np.asarray(u, dtype=float)
        if J is not None and np.isfinite(limits.cartesian).any():  # the hand's speeds (camera frame)
            u = self._cartesian_scaled(u, J)
        s = velocity_scale(u, limits.velocity)
        if s < 1.0:
            u = u * s
        prev = self.last_command if self.last_command is not None else np.zeros_like(u)
        dt = self.problem.sim.dt
        a = rate_scale(u, prev, np.asarray(limits.acceleration) * dt)
        if a < 1.0:
            u = prev + a * (u - prev)
        if np.isfinite(limits.jerk).any():  # the jerk at the robot's rate: per component into the hard boxes
            u, _ = self.hard_boxes().project(u, prev, self.command_before, J)
        return u

    def _cartesian_scaled(self, u: np.ndarray, J: np.ndarray) -> np.ndarray:
        """``u`` scaled (direction kept) so that the hand's speeds stay within ``cartesian`` as the jerk lets
        them be approached: a speed s rising by d per period can shrink its rise by only about js per period
        (js: the joints' jerk steps j·dt·h seen through J, shared among them), so it is capped at
        s₁ − js + sqrt(js² + 2 js (c − s₁)) from the last command's s₁ (the velocity box's rule)."""
        from ..constraints.feasible import cartesian_ceiling

        limits = self.problem.actuator_limits
        dt = self.problem.sim.dt
        h = dt / limits.robot_periods(dt)
        jstep = np.where(np.isfinite(limits.jerk), limits.jerk * dt * h, np.inf)
        prev = self.last_command if self.last_command is not None else np.zeros_like(u)
        ceilings = cartesian_ceiling(J, prev, limits.cartesian, jstep)
        tw = J @ u
        worst = 0.0
        for i, part in enumerate((slice(0, 3), slice(3, 6))):
            if not np.isfinite(limits.cartesian[i]):
                continue
            ceiling = max(float(ceilings[i]), 1e-12) * (1.0 - 1e-6)
            worst = max(worst, float(np.linalg.norm(tw[part])) / ceiling)
        return u / worst if worst > 1.0 else u

    @abstractmethod
    def compute(self, state: ServoState) -> np.ndarray:
        """Velocity command (nv,) for this state; sets ``self.last_info``."""


def task_scaling(controller: Controller) -> bool:
    """``scale_task`` of a controller on its problem (qp, mpc): on, off, or auto (on for the polar and moments
    tasks, whose straight line in feature space is the path wanted)."""
    mode = controller.params["scale_task"]
    return mode == "on" or (mode == "auto" and controller.problem.task.features != "points")


class TwistController(Controller):
    """A law that computes a camera twist; arms realise it through the camera Jacobian."""

    PARAMS: ClassVar[dict[str, Param]] = {
        "joint_damping": Param(1e-3, "damping of the pseudo-inverse mapping the twist to the joints", minimum=0.0),
        "saturate": Param(True, "scale the command to the robot's velocity limits and limit its change to the "
                                "acceleration limits, directions kept (the robot's [robot] limits)"),
    }

    @classmethod
    def param_spec(cls) -> dict[str, Param]:
        return {**cls.PARAMS, **TwistController.PARAMS, **COMMON_PARAMS}

    #: set by ``twist`` when the law has no command this step (e.g. a singular interaction matrix): the
    #: robot is stopped and the step counts as failed, with this message and data
    _stop: tuple[str, dict[str, Any]] | None = None
    #: set by ``twist``: data for this step's ``StepInfo.extra`` (e.g. a singular L that still made progress)
    _note: dict[str, Any] | None = None

    def compute(self, state: ServoState) -> np.ndarray:
        self._stop = self._note = None
        twist = self.twist(state)
        if self._stop is not None:
            message, extra = self._stop
            self.last_info = StepInfo(failed=True, message=message, extra=extra)
            return np.zeros(self.robot.nv)
        self.last_info = StepInfo(extra={"twist": twist, **(self._note or {})})
        if self.robot.is_free:
            u = twist
        else:
            u = self.robot.twist_to_velocity(state.q, twist, self.params["joint_damping"], state.J)
        return self.limit_command(u, state.J) if self.params["saturate"] else u

    @abstractmethod
    def twist(self, state: ServoState) -> np.ndarray:
        """Camera twist (6,) in the camera frame."""
