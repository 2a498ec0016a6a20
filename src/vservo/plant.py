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
                 rotational: np.ndarray | None = None, robot_periods: int = 1,
                 cartesian: np.ndarray | None = None) -> None:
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
        self.cartesian = np.full(2, np.inf) if cartesian is None else np.asarray(cartesian, dtype=float)
        self._has_c = bool(np.isfinite(self.cartesian).any())
        if robot_periods < 1:
            raise ValueError(f"Actuator: robot_periods must be >= 1, got {robot_periods!r}")
        #: robot periods per control period, and the robot's period (s)
        self.periods = int(robot_periods)
        self.h = self.dt / self.periods
        self._vref = np.where(np.isfinite(self.v_max), self.v_max, np.nan)
        self.reset()

    @classmethod
    def from_problem(cls, problem: Problem) -> Actuator:
        """The actuator of ``problem.plant.actuator`` under ``problem.actuator_limits``, one period ``sim.dt``."""
        robot = problem.robot
        rot = np.array([False, False, False, True, True, True]) if robot.is_free else None
        lim = problem.actuator_limits
        return cls(problem.plant.actuator, lim, problem.sim.dt, robot.joint_names(), rot,
                   lim.robot_periods(problem.sim.dt), lim.cartesian)

    def reset(self) -> None:
        nv = self.v_max.size
        self.previous = np.zeros(nv)  # last command passed on, (nv,)
        self._last_change = np.zeros(nv)  # its change over the last period
        self.saturated = False
        self.fault: ActuatorFault | None = None
        self._vel = np.zeros(nv)  # robot rate: the velocity the robot executes, and its acceleration
        self._acc = np.zeros(nv)
        self.profile = np.zeros((1, nv))  # the velocity of each robot period of the last control period
        self.clipped_periods = 0  # robot periods of the last control period in which clip changed the command
        self.clip_excess = 0.0  # the largest change clip made to a component, relative to its limit

    def apply(self, command: np.ndarray, J: np.ndarray | None = None) -> np.ndarray:
        """The velocity the robot tracks this period for the controller's ``command`` (nv,).

        ``J`` (6, nv): the camera Jacobian, for the Cartesian limits (None: not checked). At a robot rate
        above the control rate (``periods`` > 1) the ``clip`` and ``fault`` actuators ramp the command from
        the last one over the period, one value per robot period (``profile``); ``clip`` rate-limits each
        joint at every robot period, ``fault`` checks each one. Returns the period's last velocity.
        """
        u = np.asarray(command, dtype=float)
        self.saturated = False
        self.fault = None
        self.clipped_periods = 0
        self.clip_excess = 0.0
        if self.mode == "ideal":
            out = u.copy()
        elif self.mode == "fault":
            self.fault = self._check(u, J)
            out = np.zeros_like(u) if self.fault is not None else u.copy()
        elif self.periods == 1:
            out = self._clip(u, J)
            self.saturated = bool((np.abs(out - u) - FAULT_TOLERANCE * np.abs(u)).max() > FAULT_TOLERANCE)
            if self.saturated:
                self.clipped_periods, self.clip_excess = 1, self._excess(out, u)
        else:
            out = self._clip_at_robot_rate(u, J)
        if self.periods > 1 and self.mode != "ideal":
            if self.mode == "fault":
                self.profile = self._ramp(self.previous, out)
        else:
            self.profile = out[None, :]
        if self._has_j or self.mode == "fault" or self.periods > 1:
            self._last_change = out - self.previous
        self.previous = out
        return out

    def _ramp(self, start: np.ndarray, end: np.ndarray) -> np.ndarray:
        """(periods, nv): the command ramped from ``start`` to ``end`` over the robot periods of one control period."""
        f = (np.arange(1, self.periods + 1) / self.periods)[:, None]
        return start[None, :] + f * (end - start)[None, :]

    def _excess(self, out: np.ndarray, asked: np.ndarray) -> float:
        """The largest |out − asked| of a component relative to its velocity limit (to |asked|_inf where unbounded)."""
        d = np.abs(out - asked)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = d / self._vref
        fin = np.isfinite(r)
        ref = float(np.max(np.abs(asked))) or 1.0
        return float(max(np.max(r[fin]) if fin.any() else 0.0, np.max(d[~fin]) / ref if (~fin).any() else 0.0))

    def _cartesian_scale(self, u: np.ndarray, J: np.ndarray | None) -> float:
        """max(|J_v u| / c_v, |J_w u| / c_w) (0 without Cartesian limits or J)."""
        if not self._has_c or J is None:
            return 0.0
        tw = J @ u
        return float(max(np.linalg.norm(tw[:3]) / self.cartesian[0], np.linalg.norm(tw[3:]) / self.cartesian[1]))

    def _clip_at_robot_rate(self, u: np.ndarray, J: np.ndarray | None) -> np.ndarray:
        """Scale to the velocity and Cartesian limits, ramp from the last command, and at each robot period
        limit each joint's velocity, acceleration and jerk against what it executed the period before
        (libfranka's ``limitRate``)."""
        worst = max(float((np.abs(u) * self._inv_v).max()), self._cartesian_scale(u, J))
        target = u / worst if worst > 1.0 else u
        ramp, asked = self._ramp(self.previous, target), self._ramp(self.previous, u)
        h = self.h
        v, acc = self._vel, self._acc
        jh, a, vmax = self.j_max * h, self.a_max, self.v_max
        out = np.empty_like(ramp)
        clipped, excess = 0, 0.0
        for i in range(self.periods):
            want = ramp[i]
            new_acc = (want - v) / h
            np.minimum(new_acc, acc + jh, out=new_acc)
            np.maximum(new_acc, acc - jh, out=new_acc)
            np.minimum(new_acc, a, out=new_acc)
            np.maximum(new_acc, -a, out=new_acc)
            nv_ = np.minimum(np.maximum(v + new_acc * h, -vmax), vmax)
            acc = (nv_ - v) / h
            v = nv_
            out[i] = v
            d = np.abs(v - asked[i])
            if float((d - FAULT_TOLERANCE * np.abs(asked[i])).max()) > FAULT_TOLERANCE:
                clipped += 1
                excess = max(excess, self._excess(v, asked[i]))
        self._vel, self._acc = v, acc
        self.profile = out
        self.clipped_periods = min(clipped, self.periods)
        self.clip_excess = excess
        self.saturated = self.clipped_periods > 0
        # the next ramp starts from the command the robot was asked for (the user's stream, as libfranka sees it)
        return target.copy() if not self.saturated else out[-1].copy()

    def assume_moving(self, u: np.ndarray) -> None:
        """After :meth:`reset`: the robot already moves at ``u`` (nv,), steadily (no acceleration)."""
        v = np.array(u, dtype=float)
        self.previous = v.copy()
        self._vel = v.copy()
        self._last_change = np.zeros_like(v)
        self._acc = np.zeros_like(v)

    @property
    def previous_rate(self) -> np.ndarray:
        """The last command's change per second (its acceleration) over the last period."""
        return self._last_change / self.dt

    def _unit(self, i: int, per: str) -> str:
        base = "rad" if self._rot[i] else "m"
        return f"{base}/{per}"

    def _check(self, u: np.ndarray, J: np.ndarray | None = None) -> ActuatorFault | None:
        """The first limit the command breaks (velocity, acceleration, jerk, then the Cartesian speeds), if any.

        The command is ramped over the period at the robot's rate: its acceleration is the change over
        the period, and its jerk the change of that acceleration within one robot period ``h``."""
        rate = (u - self.previous) / self.dt
        jerk = (rate - self.previous_rate) / self.h
        for what, value, bound, per in (("velocity", u, self.v_max, "s"), ("acceleration", rate, self.a_max, "s^2"),
                                        ("jerk", jerk, self.j_max, "s^3")):
            excess = np.abs(value) - bound * (1.0 + FAULT_TOLERANCE) - 1e-12
            bad = np.flatnonzero(excess > 0)
            if bad.size:
                i = int(bad[np.argmax(excess[bad])])
                return ActuatorFault(self.labels[i], what, float(abs(value[i])), float(bound[i]), self._unit(i, per))
        if self._has_c and J is not None:
            tw = J @ u
            for part, name, unit, bound in ((slice(0, 3), "hand translation", "m/s", self.cartesian[0]),
                                            (slice(3, 6), "hand rotation", "rad/s", self.cartesian[1])):
                speed = float(np.linalg.norm(tw[part]))
                if speed - bound * (1.0 + FAULT_TOLERANCE) - 1e-12 > 0:
                    return ActuatorFault(name, "Cartesian speed", speed, float(bound), unit)
        return None

    def _clip(self, u: np.ndarray, J: np.ndarray | None = None) -> np.ndarray:
        """Scale to the velocity limits (direction kept), then rate-limit per component (jerk, acceleration).

        Written with in-place ufuncs (``np.clip`` costs a few µs per call on arrays this small).
        """
        worst = float((np.abs(u) * self._inv_v).max())
        if self._has_c:
            worst = max(worst, self._cartesian_scale(u, J))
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


def period_response(periods: int, substeps: int, tau: float, dt: float) -> np.ndarray:
    """How one control period of :class:`KinematicBody` moves a joint, as a linear map (2, 3).

    Row 0 is the travel, row 1 the velocity at the period's end, each as coefficients of (the command
    ``u``, the previous command, the executed velocity at the period's start): the actuator's ramp from the
    previous command to ``u`` over ``periods`` robot periods (held when 1), then the velocity loop's
    first-order lag ``tau`` in the body's own substeps. The controllers plan with it (the plant they are
    told about is the plant they plan with); the body is linear, so three unit runs give it exactly.
    """
    out = np.zeros((2, 3))
    for col, (u, prev, v) in enumerate(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))):
        rows = [prev + (i + 1) / periods * (u - prev) for i in range(periods)] if periods > 1 else [u]
        sub = max(1, -(-substeps // len(rows))) if periods > 1 else substeps
        h = dt / (len(rows) * sub)
        alpha = 1.0 if tau == 0.0 else 1.0 - math.exp(-h / tau)
        travel = 0.0
        for row in rows:
            for _ in range(sub):
                v = v + alpha * (row - v)
                travel += h * v
        out[:, col] = travel, v
    return out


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

    def assume_moving(self, u: np.ndarray) -> None:
        """After :meth:`reset`: the body already moves at ``u`` (nv,)."""
        self._v = np.array(u, dtype=float)
        self.velocity = self._v.copy()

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

    def advance_profile(self, profile: np.ndarray, dt: float) -> None:
        """Follow ``profile`` (periods, nv), one velocity per robot period of ``dt / periods``, through the
        velocity loop (``substeps`` integration steps per dt in all, at least one per robot period)."""
        profile = np.asarray(profile, dtype=float)
        m = profile.shape[0]
        h = dt / m
        sub = max(1, -(-self.substeps // m))
        hs = h / sub
        alpha = 1.0 if self.tau == 0.0 else 1.0 - math.exp(-hs / self.tau)
        total = np.zeros(profile.shape[1])
        for row in profile:
            for _ in range(sub):
                self._v = row.copy() if alpha == 1.0 else self._v + alpha * (row - self._v)
                self.q = self.robot.integrate(self.q, self._v, hs)
                total += self._v
        self.velocity = total / (m * sub)

