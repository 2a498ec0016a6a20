"""The robot as it executes commands (docs/plant.md): actuator limits, velocity-loop lag, substeps.

One control period of the plant: the controller's command goes through the :class:`Actuator`
(``ideal``: as given; ``clip``: scaled down as a whole to the velocity limits, then its change
rate-limited per component to the acceleration and jerk limits, as libfranka's ``limitRate`` does on
a Franka; ``fault``: a command beyond a limit stops the robot, as Franka's reflexes do), and the
:class:`Body` integrates what the actuator passes on. The kinematic body here follows that
velocity with a first-order lag (``tracking_time_constant_s``) over ``substeps`` integration
steps; the MuJoCo twin (``vservo.twin.MujocoBody``) implements the same protocol with rigid-body
dynamics. Latency (the image of step k - d) is the simulator's measurement buffer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .problem import ACTUATOR_MODES

if TYPE_CHECKING:
    from .problem import ActuatorLimits, Problem
    from .robots import Robot

# A command counts as beyond a limit only past this relative excess (rounding of a command scaled to it).
FAULT_TOLERANCE = 1e-6


class Body(Protocol):
    """The robot's state under a held velocity command."""

    q: np.ndarray  # current configuration (nq,)
    velocity: np.ndarray  # velocity actually executed over the last period (nv,)

    def reset(self, q0: np.ndarray) -> None: ...

    def advance(self, command: np.ndarray, dt: float) -> None:
        """Hold ``command`` (nv,) for ``dt`` seconds (in the plant's substeps)."""
        ...


@dataclass(frozen=True)
class ActuatorFault:
    """Why the ``fault`` actuator stopped the robot: which component, which limit, by how much."""

    component: str  # joint name (or vx … wz for the free camera)
    limit: str  # "velocity" | "acceleration" | "jerk"
    value: float  # commanded magnitude
    bound: float  # the robot's limit
    unit: str

    @property
    def message(self) -> str:
        return (f"actuator fault: {self.component} commanded {self.limit} {self.value:.4g} {self.unit} exceeds "
                f"its limit {self.bound:.4g} {self.unit}")


class Actuator:
    """The robot's own command handling: ``ideal``, ``clip`` or ``fault`` (docs/plant.md).

    ``apply(command)`` returns the velocity the robot is asked to track this period and sets
    ``saturated`` (clip changed the command) and ``fault`` (an :class:`ActuatorFault`, fault mode).
    The previous command and its rate start at rest after ``reset()``.
    """

    def __init__(self, mode: str, limits: ActuatorLimits, dt: float, labels: list[str] | None = None,
                 rotational: np.ndarray | None = None) -> None:
        if mode not in ACTUATOR_MODES:
            raise ValueError(f"Actuator: mode must be one of {', '.join(ACTUATOR_MODES)}, got {mode!r}")
        if not dt > 0:
            raise ValueError(f"Actuator: dt must be > 0, got {dt!r}")
        self.mode, self.dt = mode, float(dt)
        self.v_max = np.asarray(limits.velocity, dtype=float)
        self.a_max = np.asarray(limits.acceleration, dtype=float)
        self.j_max = np.asarray(limits.jerk, dtype=float)
        nv = self.v_max.size
        self.labels = list(labels) if labels and len(labels) == nv else [f"v{i}" for i in range(nv)]
        self._rot = np.ones(nv, dtype=bool) if rotational is None else np.asarray(rotational, dtype=bool)
        # Precomputed for the per-step path: 1 / v_max (0 where unbounded), a_max dt, j_max dt.
        self._inv_v = np.where(np.isfinite(self.v_max), 1.0 / self.v_max, 0.0)
        self._a_dt = self.a_max * self.dt
        self._jj = self.j_max * self.dt * self.dt
        self._neg_a_dt = -self._a_dt
        self._neg_v = -self.v_max
        self._has_a = bool(np.isfinite(self.a_max).any())
        self._has_j = bool(np.isfinite(self.j_max).any())
        self.reset()

    @classmethod
    def from_problem(cls, problem: Problem) -> Actuator:
        """The actuator of ``problem.plant.actuator`` under ``problem.actuator_limits``, one period ``sim.dt``."""
        robot = problem.robot
        rot = np.array([False, False, False, True, True, True]) if robot.is_free else None
        return cls(problem.plant.actuator, problem.actuator_limits, problem.sim.dt, robot.joint_names(), rot)

    def reset(self) -> None:
        nv = self.v_max.size
        self.previous = np.zeros(nv)  # last command passed on, (nv,)
        self._last_change = np.zeros(nv)  # its change over the last period
        self.saturated = False
        self.fault: ActuatorFault | None = None

    def apply(self, command: np.ndarray) -> np.ndarray:
        """The velocity the robot tracks this period for the controller's ``command`` (nv,)."""
        u = np.asarray(command, dtype=float)
        self.saturated = False
        self.fault = None
        if self.mode == "ideal":
            out = u.copy()
        elif self.mode == "fault":
            self.fault = self._check(u)
            out = np.zeros_like(u) if self.fault is not None else u.copy()
        else:
            out = self._clip(u)
            self.saturated = bool((np.abs(out - u) - FAULT_TOLERANCE * np.abs(u)).max() > FAULT_TOLERANCE)
        if self._has_j or self.mode == "fault":
            self._last_change = out - self.previous
        self.previous = out
        return out

    @property
    def previous_rate(self) -> np.ndarray:
        """The last command's change per second (its acceleration) over the last period."""
        return self._last_change / self.dt

    def _unit(self, i: int, per: str) -> str:
        base = "rad" if self._rot[i] else "m"
        return f"{base}/{per}"

    def _check(self, u: np.ndarray) -> ActuatorFault | None:
        """The first limit the command breaks (velocity, then acceleration, then jerk), if any."""
        rate = (u - self.previous) / self.dt
        jerk = (rate - self.previous_rate) / self.dt
        for what, value, bound, per in (("velocity", u, self.v_max, "s"), ("acceleration", rate, self.a_max, "s^2"),
                                        ("jerk", jerk, self.j_max, "s^3")):
            excess = np.abs(value) - bound * (1.0 + FAULT_TOLERANCE) - 1e-12
            bad = np.flatnonzero(excess > 0)
            if bad.size:
                i = int(bad[np.argmax(excess[bad])])
                return ActuatorFault(self.labels[i], what, float(abs(value[i])), float(bound[i]), self._unit(i, per))
        return None

    def _clip(self, u: np.ndarray) -> np.ndarray:
        """Scale to the velocity limits (direction kept), then rate-limit per component (jerk, acceleration).

        Written with in-place ufuncs (``np.clip`` costs a few µs per call on arrays this small).
        """
        worst = float((np.abs(u) * self._inv_v).max())
        out = u / worst if worst > 1.0 else u.copy()
        if not (self._has_a or self._has_j):
            return out
        change = np.subtract(out, self.previous, out=out)  # per period
        if self._has_j:  # the change may differ from the last period's by at most j_max dt^2
            last = self._last_change
            np.minimum(change, last + self._jj, out=change)
            np.maximum(change, last - self._jj, out=change)
        np.minimum(change, self._a_dt, out=change)
        np.maximum(change, self._neg_a_dt, out=change)
        out = np.add(self.previous, change, out=change)
        if self._has_j:  # a jerk-limited change can overshoot the velocity box
            np.minimum(out, self.v_max, out=out)
            np.maximum(out, self._neg_v, out=out)
        return out


def velocity_scale(u: np.ndarray, v_max: np.ndarray) -> float:
    """The largest s in (0, 1] with |s u_i| <= v_max_i for every component (1 when within the limits)."""
    ratio = np.abs(u) / v_max  # limits are > 0 (inf: unbounded, ratio 0)
    worst = float(ratio.max()) if ratio.size else 0.0
    return 1.0 / worst if worst > 1.0 else 1.0


def rate_scale(u: np.ndarray, previous: np.ndarray, max_change: np.ndarray) -> float:
    """The largest s in (0, 1] with |s (u - previous)_i| <= max_change_i (the change's direction kept)."""
    return velocity_scale(np.asarray(u) - np.asarray(previous), max_change)


class KinematicBody:
    """Integrates the executed joint velocity; the robot's velocity loop is a first-order lag.

    Each of ``substeps`` integration steps of ``dt / substeps`` moves the executed velocity toward the
    held command, ``v += (command - v) (1 - exp(-h / tau))`` (exactly ``v = command`` when
    ``tau = 0``), then integrates ``q`` with it. ``velocity`` is the mean velocity over the period.
    """

    def __init__(self, robot: Robot, tracking_time_constant_s: float = 0.0, substeps: int = 1) -> None:
        if tracking_time_constant_s < 0:
            raise ValueError(f"KinematicBody: tracking_time_constant_s must be >= 0, got {tracking_time_constant_s}")
        if substeps < 1:
            raise ValueError(f"KinematicBody: substeps must be >= 1, got {substeps}")
        self.robot = robot
        self.tau = float(tracking_time_constant_s)
        self.substeps = int(substeps)
        self.q = np.zeros(robot.nq)
        self.velocity = np.zeros(robot.nv)
        self._v = np.zeros(robot.nv)  # the velocity loop's state

    def reset(self, q0: np.ndarray) -> None:
        self.q = np.array(q0, dtype=float)
        self.velocity = np.zeros(self.robot.nv)
        self._v = np.zeros(self.robot.nv)

    def advance(self, command: np.ndarray, dt: float) -> None:
        command = np.asarray(command, dtype=float)
        if self.tau == 0.0 and self.substeps == 1:  # the textbook loop, bit for bit
            self.q = self.robot.integrate(self.q, command, dt)
            self.velocity = self._v = command
            return
        h = dt / self.substeps
        alpha = 1.0 if self.tau == 0.0 else 1.0 - math.exp(-h / self.tau)
        total = np.zeros_like(command)
        for _ in range(self.substeps):
            self._v = self._v + alpha * (command - self._v)
            self.q = self.robot.integrate(self.q, self._v, h)
            total += self._v
        self.velocity = total / self.substeps
