"""Controller interface, parameters and the shared step bookkeeping."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..errors import InsufficientFeatures, ParameterError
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


COMMON_PARAMS: dict[str, Param] = {
    "max_failures": Param(5, "consecutive failed steps after which the run ends as solver_failed", minimum=1),
}


class Controller(ABC):
    """A visual servo controller.

    Use: ``c = make_controller("ibvs", gain=1.0); c.reset(problem)``; then each period
    ``u = c.step(pixels, q, depths)`` returns joint velocities (the camera twist for the free camera).
    """

    name: ClassVar[str]
    summary: ClassVar[str] = ""
    PARAMS: ClassVar[dict[str, Param]] = {}

    def __init__(self, **params: Any) -> None:
        spec = self.param_spec()
        for key in params:
            if key not in spec:
                raise ParameterError(self.name, key, f"unknown parameter (expected one of: {', '.join(spec)})")
        self.params: dict[str, Any] = {k: p.coerce(self.name, k, params.get(k, p.default)) for k, p in spec.items()}
        self.last_info = StepInfo()
        self.ctx: ServoContext | None = None

    @classmethod
    def param_spec(cls) -> dict[str, Param]:
        return {**cls.PARAMS, **COMMON_PARAMS}

    @classmethod
    def bench_variants(cls) -> dict[str, dict[str, Any]]:
        """Rows this controller adds to ``vservo bench``: row name -> parameters."""
        return {cls.name: {}}

    def reset(self, problem: Problem) -> None:
        """Set up for a problem (robot, camera, goal, limits); clears any internal state."""
        self.problem = problem
        self.ctx = ServoContext(problem)
        self.robot = self.ctx.robot
        self.last_info = StepInfo()
        self.setup()

    def setup(self) -> None:  # noqa: B027 (optional hook)
        """Hook run by reset() once the context exists."""

    def step(self, pixels: np.ndarray, q: np.ndarray, depths: np.ndarray | None = None) -> np.ndarray:
        """One control period: measured pixels (n, 2), configuration q, optional depths -> velocity (nv,)."""
        if self.ctx is None:
            raise RuntimeError(f"controller '{self.name}': call reset(problem) before step()")
        try:
            state = self.ctx.observe(pixels, q, depths)
        except InsufficientFeatures as exc:  # stop the robot for this frame
            self.last_info = StepInfo(unusable=True, message=str(exc))
            return np.zeros(self.robot.nv)
        u = np.asarray(self.compute(state), dtype=float)
        if not np.all(np.isfinite(u)):  # never command a non-finite velocity: stop, count as failed
            self.last_info = StepInfo(failed=True, message=f"non-finite command {u.tolist()}; stopped")
            u = np.zeros(self.robot.nv)
        self.ctx.commanded(state.J @ u)
        return u

    @abstractmethod
    def compute(self, state: ServoState) -> np.ndarray:
        """Velocity command (nv,) for this state; sets ``self.last_info``."""


class TwistController(Controller):
    """A law that computes a camera twist; arms realise it through the camera Jacobian."""

    PARAMS: ClassVar[dict[str, Param]] = {
        "joint_damping": Param(1e-3, "damping of the pseudo-inverse mapping the twist to the joints", minimum=0.0),
    }

    @classmethod
    def param_spec(cls) -> dict[str, Param]:
        return {**cls.PARAMS, **TwistController.PARAMS, **COMMON_PARAMS}

    def compute(self, state: ServoState) -> np.ndarray:
        twist = self.twist(state)
        self.last_info = StepInfo(extra={"twist": twist})
        if self.robot.is_free:
            return twist
        return self.robot.twist_to_velocity(state.q, twist, self.params["joint_damping"], state.J)

    @abstractmethod
    def twist(self, state: ServoState) -> np.ndarray:
        """Camera twist (6,) in the camera frame."""
