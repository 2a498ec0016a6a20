"""Boxes on the velocity command: joint positions, velocities, accelerations, and the free camera's twist.

All four are hard. They stay feasible together by construction (each bound is an interval that
meets every other one; in one dimension pairwise overlap is enough):

- the velocity box ``[-v, v]`` and the twist box contain 0;
- the acceleration box ``[u_prev - a·dt, u_prev + a·dt]`` contains the previous command, which
  the controller kept inside the velocity box (widened to touch the velocity box if it was not);
- the joint-position bound asks a joint beyond its margin to come back, but no faster than
  ``recovery`` × its velocity limit, and (when it knows the acceleration limit) never slower than
  the acceleration box allows: ``hi >= u_prev - a·dt``, ``lo <= u_prev + a·dt``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from .base import BoxConstraint, frozen

if TYPE_CHECKING:
    from ..problem import Problem
    from ..robots import Robot
    from ..state import ServoState

# Stand-in for an unbounded rate inside CasADi expressions (fmin/fmax with it are the identity).
_BIG = 1e20


class JointPositionLimit(BoxConstraint):
    """Joint positions within the model's limits less ``joint_margin_rad`` (hard).

    QP form, per bounded joint (``Robot.bounded_joints``): ``dt·q̇ <= gain·(upper − margin − q)`` and
    ``dt·q̇ >= gain·(lower + margin − q)``, so ``q + dt·q̇`` stays inside (``gain`` < 1: a velocity
    damper). Beyond the margin the bound asks to come back, capped at ``recovery`` × the velocity
    limit. With ``acceleration`` (the robot's limits, given when the controller also bounds the
    acceleration) the approach speed is also bounded by the braking distance,
    ``dt·q̇ + q̇²/(2a) <= upper − margin − q``, and the bound never asks for a change of velocity the
    acceleration box forbids. The one-step travel is the plant's (``plant.period_response``: the ramp at the
    robot's rate and the velocity loop's lag ``plant.tracking_time_constant_s``), from the last command and
    the executed velocity the same model predicts from the commands sent; under a lag the bound also
    counts the loop's run-on ``τ·v`` after the step, so a joint that still moves after a stop command stops
    inside.

    MPC form (the same meaning at gain 1, stage by stage): ``q_k <= upper`` or ``u_k <= −recovery·v``
    (and the mirror for the lower bound), written ``fmin((q_k − upper)/dt, u_k + recovery·v) <= 0``:
    a stage may end beyond the margin only while it comes back at the recovery rate. A controller
    that bounds the change of its commands gives each stage its own recovery bounds instead
    (``pred["recovery"]``, (2k,): the ceilings of u on the upper side, then the floors on the lower
    side; :meth:`recovery_bounds`), so that the return never asks for more than the acceleration
    limits allow from the commands last sent.
    """

    stage_param_key: ClassVar[str | None] = "recovery"

    @property
    def n_stage_params(self) -> int:
        return 2 * int(self.index.size)

    @property
    def recovery_rate(self) -> np.ndarray:
        """The rate (k,) at which a joint beyond its margin comes back: ``recovery`` × its velocity limit."""
        return self._recovery_rate.copy()

    def recovery_bounds(self, down: np.ndarray | None = None, up: np.ndarray | None = None) -> np.ndarray:
        """Per stage (N, 2k) the MPC form's ``pred["recovery"]``: on the upper side ``max(−recovery·v, down)``,
        on the lower side ``min(recovery·v, up)``, with ``down`` / ``up`` (N, nv) a feasible sequence of
        commands, the most recovering the acceleration (and jerk) rows allow; None: the plain recovery rate."""
        rate = self._finite_recovery_rate
        ceil = -rate if down is None else np.maximum(-rate, np.asarray(down, dtype=float)[:, self.index])
        floor = rate if up is None else np.minimum(rate, np.asarray(up, dtype=float)[:, self.index])
        ceil, floor = np.atleast_2d(ceil), np.atleast_2d(floor)
        return np.hstack([ceil, floor])

    name = "joint_position"

    def __init__(self, robot: Robot, margin_rad: float = 0.0, gain: float = 1.0, recovery: float = 0.5,
                 velocity: np.ndarray | None = None, acceleration: np.ndarray | None = None,
                 jerk: np.ndarray | None = None, ramp_periods: int = 1, lag_s: float = 0.0,
                 substeps: int = 1) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"JointPositionLimit: gain must be in (0, 1], got {gain!r}")
        if not 0.0 < recovery <= 1.0:
            raise ValueError(f"JointPositionLimit: recovery must be in (0, 1], got {recovery!r}")
        iq, iv = robot.bounded_joints
        self.nv = robot.nv
        self.iq, self.index = np.asarray(iq, dtype=int), np.asarray(iv, dtype=int)
        self.lower = robot.position_lower[self.iq] + margin_rad
        self.upper = robot.position_upper[self.iq] - margin_rad
        if np.any(self.lower > self.upper):
            raise ValueError(f"JointPositionLimit: joint_margin_rad={margin_rad} leaves no room for some joint")
        self.gain, self.recovery = float(gain), float(recovery)
        vlim = np.asarray(robot.velocity_limit if velocity is None else velocity, dtype=float)[self.index]
        self._recovery_rate = self.recovery * vlim  # inf where the joint has no velocity limit
        self._neg_recovery_rate = -self._recovery_rate
        self._finite_recovery_rate = np.where(np.isfinite(self._recovery_rate), self._recovery_rate, _BIG)
        self.acceleration = None if acceleration is None else np.asarray(acceleration, dtype=float)[self.index]
        # The jerk at the robot's rate (jerk x robot period per control period, rad/s^3 as the acceleration
        # builds up over the control periods): it delays full braking by up to t_r = 2a/J (from +a to −a).
        self.jerk = None if jerk is None else np.asarray(jerk, dtype=float)[self.index]
        if ramp_periods < 1:
            raise ValueError(f"JointPositionLimit: ramp_periods must be >= 1, got {ramp_periods!r}")
        #: the plant ramps each command over this many robot periods (1: the command is held over dt)
        self.ramp_periods = int(ramp_periods)
        if not lag_s >= 0.0:
            raise ValueError(f"JointPositionLimit: lag_s must be >= 0, got {lag_s!r}")
        #: the robot's velocity loop lags the command by this time constant: braking, it runs on τ·v farther
        #: than the command (∫(command − velocity) dt = −τ·v for a first-order lag that comes to rest)
        self.lag_s = float(lag_s)
        if substeps < 1:
            raise ValueError(f"JointPositionLimit: substeps must be >= 1, got {substeps!r}")
        self.substeps = int(substeps)
        self._response: tuple[float, np.ndarray] | None = None
        #: the robot's executed velocity at the step's start, as the plant model predicts it from the commands
        #: sent (None until the run's first step); it matters only under a lag
        self._v_est: np.ndarray | None = None
        self._brake_dt: float | None = None
        self._brake: tuple = ()
        self._prev = np.zeros(self.index.size)
        labels = robot.velocity_labels()
        self.labels = [labels[int(v)] for v in self.index]
        self.dt = 0.0  # the stage length of the MPC form when pred has no "dt" (from_problem: sim.dt)

    @classmethod
    def from_problem(cls, problem: Problem, *, brake: bool = False, **options: Any) -> JointPositionLimit:
        """``brake``: also bound the approach by the braking distance under the robot's acceleration limits
        (and its jerk limits at the robot's rate); the rows plan with the plant's ramp of the command."""
        lim = problem.actuator_limits
        dt = problem.sim.dt
        m = lim.robot_periods(dt) if problem.plant.actuator != "ideal" else 1
        jerk = None
        if brake and np.isfinite(lim.jerk).any():
            jerk = np.asarray(lim.jerk, dtype=float) * (dt / lim.robot_periods(dt)) / dt
        con = cls(problem.controller_robot, problem.limits.joint_margin_rad, velocity=lim.velocity,
                  acceleration=lim.acceleration if brake else None, jerk=jerk, ramp_periods=m,
                  lag_s=problem.plant.tracking_time_constant_s, substeps=problem.plant.substeps, **options)
        con.dt = dt
        return con

    def response(self, dt: float) -> np.ndarray:
        """(2, 3): one period's travel and end velocity as coefficients of (u, u_prev, executed velocity at
        the start): the plant's ramp over ``ramp_periods`` robot periods and its lag (``plant.period_response``)."""
        if self._response is None or self._response[0] != dt:
            from ..plant import period_response

            self._response = (dt, period_response(self.ramp_periods, self.substeps, self.lag_s, dt))
        return self._response[1]

    def hold(self, dt: float) -> float:
        """How far (s) the new command moves a joint over one period: ``Δq = hold·u + carry`` (hold = dt: held
        without lag), the rest coming from the last command and the velocity the robot still has."""
        return float(self.response(dt)[0, 0])

    def brake_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a, t_r, dv) per joint: the braking acceleration, the time to reach it under the jerk limit (2a/J) plus
        the velocity loop's lag τ, and a speed allowance dv (0, see below); the braking distance from speed v
        is w·t_r + w²/(2a), w = v + dv."""
        a = self.acceleration
        assert a is not None
        lag = np.full_like(a, self.lag_s)
        if self.jerk is None:
            return a, lag, np.zeros_like(a)
        J = self.jerk
        fin = np.isfinite(J) & np.isfinite(a)
        tr = np.where(fin, 2.0 * a / np.where(fin, J, 1.0), 0.0)
        # No speed allowance: counting the rise a²/(2J) of a joint still accelerating at +a kept every joint
        # a few mrad off its margin at rest (the MPC stalled 20 px short on panda-rotz); that rise's travel,
        # 2a³/(3J²) (5 mrad on the panda's wrist), stays well inside joint_margin_rad.
        return a, tr + lag, np.zeros_like(a)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        return (not problem.controller_robot.is_free) and problem.controller_robot.bounded_joints[0].size > 0

    def set_previous(self, u_prev: np.ndarray) -> None:
        u = np.asarray(u_prev, dtype=float)[self.index]
        if self._v_est is None or self.lag_s == 0.0 or self.dt <= 0.0:
            self._v_est = u.copy()  # a run's first step: at rest, or moving at u (assume_moving); no lag: u
        else:  # the velocity loop's state after the period in which u was executed (ramped from _prev)
            r = self.response(self.dt)[1]
            self._v_est = r[0] * u + r[1] * self._prev + r[2] * self._v_est
        self._prev = u

    def _braking(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Per-dt constants of the braking bound: (a dt, (a dt)^2, 2 a, a dt or inf), a mask of finite a."""
        if self._brake_dt != dt:
            a = self.acceleration
            assert a is not None
            fin = np.isfinite(a)
            af = np.where(fin, a, 0.0)
            ad = af * dt
            self._brake = (ad, ad * ad, 2.0 * af, np.where(fin, ad, np.inf), None if fin.all() else fin)
            self._brake_dt = dt
        return self._brake[0], self._brake[1], self._brake[2], self._brake[3], self._brake[4]

    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        q = state.q[self.iq]
        (c, b, e), (cv, bv, ev) = self.response(dt)
        v0 = self._prev if self._v_est is None else self._v_est
        carry = b * self._prev + e * v0  # what the ramp from the last command and the lag move whatever u is
        room_up, room_dn = self.upper - q, q - self.lower
        up = (self.gain * room_up - carry) / c
        dn = -(self.gain * room_dn + carry) / c
        if self.lag_s > 0.0:  # the lagging loop runs on τ·v_end after any stop command: count it (linear in u)
            run_on = self.lag_s * (bv * self._prev + ev * v0)
            c_lag = c + self.lag_s * cv
            up = np.minimum(up, (self.gain * room_up - carry - run_on) / c_lag)
            dn = np.maximum(dn, -(self.gain * room_dn + carry + run_on) / c_lag)
        if self.acceleration is not None:
            _, _, _, reach, fin = self._braking(dt)
            a = self.acceleration
            af = np.where(np.isfinite(a), a, 1.0)
            tr = self.brake_terms()[1] - self.lag_s  # the jerk's delay; the lag is counted from the end velocity
            # Travel this period, then braking from u (u·t_r + u²/(2a)), then the lag's run-on τ·v_end with
            # v_end = cv·u + bv·u_prev + ev·v0:  u²/(2a) + u (c + t_r + τ cv) <= room − carry − τ (bv u_prev + ev v0)
            run_on = self.lag_s * (bv * self._prev + ev * v0)
            k = af * (tr + c + self.lag_s * cv)
            brake_up = np.sqrt(k * k + 2.0 * af * np.maximum(room_up - carry - run_on, 0.0)) - k
            brake_dn = np.sqrt(k * k + 2.0 * af * np.maximum(room_dn + carry + run_on, 0.0)) - k
            if fin is None:
                up = np.minimum(up, brake_up)
                dn = np.maximum(dn, -brake_dn)
            else:
                up = np.where(fin, np.minimum(up, brake_up), up)
                dn = np.where(fin, np.maximum(dn, -brake_dn), dn)
        # Beyond the margin the bound asks to come back, but no faster than recovery x the velocity limit.
        hi = np.maximum(up, self._neg_recovery_rate, out=up)
        lo = np.minimum(dn, self._recovery_rate, out=dn)
        if self.acceleration is not None:  # ... nor faster than the acceleration limit allows from the last command
            np.maximum(hi, self._prev - reach, out=hi)
            np.minimum(lo, self._prev + reach, out=lo)
        return lo, hi

    def _row_scale(self, dt: float) -> float:
        return self.hold(dt)  # rows in rad: hold·q̇ <= (upper − q)·gain − (dt − hold)·u_prev

    @property
    def expr_names(self) -> list[str]:
        return [f"{self.name}[{s}.upper]" for s in self.labels] + [f"{self.name}[{s}.lower]" for s in self.labels]

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        import casadi as cs

        k = self.index.size
        q = q_k[self.iq.tolist()]
        u = u_k[self.index.tolist()]
        if "recovery" in pred:  # the stage's own recovery bounds (recovery_bounds)
            ceil, floor = pred["recovery"][:k], pred["recovery"][k:]
        else:
            rate = cs.DM(np.where(np.isfinite(self._recovery_rate), self._recovery_rate, _BIG))
            ceil, floor = -rate, rate
        # Both sides in rad/s: the position excess per stage length. Which side is the smaller one depends
        # only on where the stage starts (q_k - dt u_k), so a linearisation (the MPC's SQP) keeps the side
        # that is feasible: the position bound within recovery·dt of the margin, the recovery rate beyond.
        dt = float(pred.get("dt", self.dt))
        inv_dt = 1.0 / dt if dt > 0 else 1.0
        q_up, q_dn = q, q
        if self.acceleration is not None:  # viability: from every stage the joint can still stop inside
            a, tr, dv = self.brake_terms()
            fin = np.isfinite(a)
            af = cs.DM(np.where(fin, a, 1.0))
            on = cs.DM(fin.astype(float))
            w_up = cs.fmax(u + cs.DM(dv), 0.0)
            w_dn = cs.fmax(-u + cs.DM(dv), 0.0)
            q_up = q + on * (w_up * cs.DM(tr) + w_up * w_up / (2.0 * af))
            q_dn = q - on * (w_dn * cs.DM(tr) + w_dn * w_dn / (2.0 * af))
        upper = cs.fmin((q_up - cs.DM(self.upper)) * inv_dt, u - ceil)  # <= 0: inside, or coming back down
        lower = cs.fmax((q_dn - cs.DM(self.lower)) * inv_dt, u - floor)  # >= 0: inside, or coming back up
        return (cs.vertcat(upper, lower), np.concatenate([np.full(k, -np.inf), np.zeros(k)]),
                np.concatenate([np.zeros(k), np.full(k, np.inf)]))


class JointVelocityLimit(BoxConstraint):
    """|u_i| <= scale × the robot's velocity limit, for every component with a finite limit (hard).

    The limits are the robot's (``problem.actuator_limits.velocity``: the URDF's, or ``[robot]
    velocity_max``; for the free camera its twist components when given).
    """

    name = "joint_velocity"

    def __init__(self, robot: Robot, scale: float = 1.0, limit: np.ndarray | None = None) -> None:
        if not scale > 0.0:
            raise ValueError(f"JointVelocityLimit: scale must be > 0, got {scale!r}")
        self.nv = robot.nv
        vlim = np.asarray(robot.velocity_limit if limit is None else limit, dtype=float) * scale
        self.index = np.flatnonzero(np.isfinite(vlim))
        self.limit = vlim
        labels = robot.velocity_labels()
        self.labels = [labels[int(v)] for v in self.index]
        self._ub = np.where(np.isfinite(vlim), vlim, np.inf)
        self._lb = -self._ub
        self._lo, self._hi = frozen(self._lb[self.index]), frozen(self._ub[self.index])

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> JointVelocityLimit:
        return cls(problem.controller_robot, limit=problem.actuator_limits.velocity, **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        return bool(np.any(np.isfinite(problem.actuator_limits.velocity)))

    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return self._lo, self._hi

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        return u_k[self.index.tolist()], self._lb[self.index], self._ub[self.index]


class JointAccelerationLimit(BoxConstraint):
    """|u − u_prev|_i <= a_i·dt: the command changes no faster than the robot's acceleration limits (hard).

    ``u_prev`` is the command sent the period before (``set_previous``; zero, the robot at rest, until
    then). The box is widened, if needed, to touch the velocity box, so the two always overlap even
    after a command outside the velocity limits. MPC form: ``u_k − pred["u_prev"]`` within
    ``±a·pred["dt"]`` (the stage length; ``sim.dt`` by default). Not in the default set of
    ``constraints_for``: a controller asks for it by name (it needs the previous command).
    """

    name = "joint_acceleration"
    reads: ClassVar[frozenset[str]] = frozenset({"u_prev"})
    default: ClassVar[bool] = False

    def __init__(self, robot: Robot, limit: np.ndarray, dt: float, velocity: np.ndarray | None = None) -> None:
        a = np.asarray(limit, dtype=float)
        if a.shape != (robot.nv,) or np.any(a <= 0):
            raise ValueError(f"JointAccelerationLimit: expected {robot.nv} limits > 0, got {limit!r}")
        if not dt > 0:
            raise ValueError(f"JointAccelerationLimit: dt must be > 0, got {dt!r}")
        self.nv, self.dt = robot.nv, float(dt)
        self.index = np.flatnonzero(np.isfinite(a))
        self.limit = a
        labels = robot.velocity_labels()
        self.labels = [labels[int(v)] for v in self.index]
        v = np.asarray(robot.velocity_limit if velocity is None else velocity, dtype=float)[self.index]
        self._v = np.where(np.isfinite(v), v, np.inf)
        self._a = a[self.index]
        self._neg_v = -self._v
        self._step_dt: float | None = None
        self._step = self._a
        self._prev = np.zeros(self.index.size)

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> JointAccelerationLimit:
        lim = problem.actuator_limits
        return cls(problem.controller_robot, lim.acceleration, problem.sim.dt, velocity=lim.velocity, **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        return bool(np.any(np.isfinite(problem.actuator_limits.acceleration)))

    def set_previous(self, u_prev: np.ndarray) -> None:
        self._prev = np.asarray(u_prev, dtype=float)[self.index]

    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self._step_dt != dt:
            self._step, self._step_dt = self._a * dt, dt
        lo = np.subtract(self._prev, self._step)
        np.minimum(lo, self._v, out=lo)
        hi = np.add(self._prev, self._step)
        np.maximum(hi, self._neg_v, out=hi)
        return lo, hi

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        idx = self.index.tolist()
        step = self._a * float(pred.get("dt", self.dt))
        return u_k[idx] - pred["u_prev"][idx], -step, step.copy()


class CameraTwistLimit(BoxConstraint):
    """Free camera: |v_i| <= v_max and |w_i| <= w_max component-wise (``[limits]``, hard)."""

    name = "camera_twist"

    def __init__(self, v_max: float = np.inf, w_max: float = np.inf) -> None:
        self.nv = 6
        lim = np.array([v_max] * 3 + [w_max] * 3, dtype=float)
        if np.any(lim <= 0):
            raise ValueError(f"CameraTwistLimit: v_max and w_max must be > 0, got {v_max!r}, {w_max!r}")
        self.index = np.flatnonzero(np.isfinite(lim))
        self.labels = [["vx", "vy", "vz", "wx", "wy", "wz"][i] for i in self.index]
        self._ub = lim
        self._lb = -lim
        self._lo, self._hi = frozen(self._lb[self.index]), frozen(self._ub[self.index])

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> CameraTwistLimit:
        return cls(problem.limits.v_max, problem.limits.w_max, **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        lim = problem.limits
        return problem.controller_robot.is_free and bool(np.isfinite(lim.v_max) or np.isfinite(lim.w_max))

    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return self._lo, self._hi

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        return u_k[self.index.tolist()], self._lb[self.index], self._ub[self.index]
