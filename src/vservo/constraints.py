"""Constraint objects shared by the QP and MPC controllers (DESIGN §5).

Every constraint is built from a :class:`~vservo.problem.Problem` (its ``[limits]`` and the
controller's robot model) and gives two views of the same bound:

**QP view (one control step).** ``rows(state, dt) -> (G, h)``: linear rows ``G @ u <= h`` in the
decision variable ``u`` (joint velocities q̇ for an arm, the camera twist (v, w) for the free
camera), built from the step's :class:`~vservo.state.ServoState` by vectorised numpy, in the
bounded quantity's own units (rad for joints, rad/s for joint rates, px for visibility, m for
retreat, m/s or rad/s for the twist), so a slack on a row is read in those units.
``row_names`` names the rows (fixed in number and order for a problem, so a solver's sparsity
pattern never changes); ``rows(state, dt, out=(G, h))`` writes into given arrays (views of a
controller's stacked matrices) instead of allocating. Constraints that only bound ``u``
component-wise (``is_box = True``) also give ``bounds(state, dt) -> (lo, hi)`` over ``u[index]``
and ``box(state, dt) -> (lb, ub)`` over the whole of ``u`` (±inf where unbounded); their ``rows``
are the same bounds written as ``[I; -I]`` rows (joint positions: scaled by dt, so in rad).
``image_jacobian(state)`` (``L @ J``, cached on the state) is shared by the rows and the cost.

**MPC view (one prediction stage).** ``expr(q_k, u_k, pred) -> (g, lower, upper)`` with

- ``q_k``: CasADi column (nq, 1), the predicted configuration at stage k (the free camera: its
  xyz + quaternion, unused by the constraints here);
- ``u_k``: CasADi column (nv, 1), the velocity applied over stage k;
- ``pred``: a mapping of the stage's predicted quantities, CasADi columns:
  ``"xy"`` (2n, 1) normalised feature coordinates stacked (x0, y0, x1, y1, …) as in
  ``ServoState.e``; ``"depth"`` (n, 1) point depths, m. Constraints read only the keys they
  need (``VisibilityLimit``: ``xy``; ``RetreatLimit``: ``depth``; the others: none);
- returns ``g`` a CasADi column (m, 1) of the same symbolic type as the inputs and numpy
  ``lower``/``upper`` (m,) (±inf where one side is unbounded), meaning ``lower <= g <= upper``;
  ``expr_names`` names those m entries.

``slack_unit`` (rows' unit per unit of slack) lets one slack weight serve every soft constraint.
``soft`` says whether a controller may relax the bound with a slack when the hard problem is
infeasible: visibility and retreat are soft, joint position and velocity (and the camera twist
bound) are hard.

Linearisations of the QP rows (each keeps the *next* measured state inside the bound to first order):

- ``JointPositionLimit``: the one-step form ``gain·(lower + margin − q) <= dt·q̇ <= gain·(upper − margin − q)``,
  so ``q + dt·q̇`` stays inside (``gain`` < 1 makes it a velocity damper); when ``q`` already lies
  beyond the margin the bound on the way back is capped at ``recovery`` × the velocity limit, so
  the hard rows stay feasible together with ``JointVelocityLimit``.
- ``VisibilityLimit``: ``uv_{k+1} ≈ uv + dt·diag(fx, fy)·(L J u)`` per feature, kept
  ``image_margin_px`` inside every border (intrinsics of the controller's camera model).
- ``RetreatLimit``: ``mean Z_{k+1} ≈ mean Z + dt·mean(Ż)``, ``Ż = −v_z − Z (w_x y − w_y x)``,
  ``v = J u``, on the controller's depths (``state.depth``), below ``reference + retreat_max_m``
  with reference = max(mean start depth, mean goal depth) (DESIGN §2).

Use :func:`constraints_for` to get the applicable set for a problem.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

import numpy as np

from .camera import PinholeCamera
from .problem import Problem
from .robots import Robot
from .state import ServoState

__all__ = [
    "CONSTRAINT_TYPES",
    "CameraTwistLimit",
    "Constraint",
    "JointPositionLimit",
    "JointVelocityLimit",
    "RetreatLimit",
    "VisibilityLimit",
    "constraints_for",
    "image_jacobian",
]


def image_jacobian(state: ServoState) -> np.ndarray:
    """``L @ J`` (2n, nv): the feature velocities per unit ``u`` (``ServoState.LJ``, computed once per state)."""
    return state.LJ


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


class Constraint(ABC):
    """A bound on the servo loop: linear rows for the QP, CasADi expressions for the MPC (module docstring)."""

    #: short name, the key used by :func:`constraints_for` and the prefix of every row name
    name: ClassVar[str]
    #: may be relaxed with a slack when the hard problem is infeasible
    soft: ClassVar[bool] = False
    #: bounds u component-wise (box(state, dt) available)
    is_box: ClassVar[bool] = False
    #: a soft constraint's slack is counted in this unit of its rows (1 px; 1 mm for the retreat), so one
    #: slack weight treats a pixel of visibility and a millimetre of retreat alike
    slack_unit: ClassVar[float] = 1.0

    nv: int

    @classmethod
    @abstractmethod
    def from_problem(cls, problem: Problem, **options: Any) -> Constraint:
        """Build from a problem's ``[limits]`` and the controller's robot and camera models."""

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        """Whether the problem has this bound at all (e.g. joint limits only for arms)."""
        return True

    @property
    @abstractmethod
    def row_names(self) -> list[str]:
        """Names of the rows of ``rows()``, in order."""

    @property
    def n_rows(self) -> int:
        return len(self.row_names)

    @abstractmethod
    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """(G (m, nv), h (m,)): ``G @ u <= h`` keeps the bounded quantity inside over the next step.

        ``out``: optional (G, h) arrays of those shapes (e.g. views into a controller's stacked
        matrices) written in place and returned, which saves a copy per step.
        """

    def box(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(lb, ub) (nv,) for box constraints, ±inf off ``index``; the same bounds as ``rows``."""
        raise NotImplementedError(f"{self.name} is not a box constraint")

    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) over ``u[index]`` only, for box constraints (the cheap form of ``box``; do not modify)."""
        raise NotImplementedError(f"{self.name} is not a box constraint")

    @property
    @abstractmethod
    def expr_names(self) -> list[str]:
        """Names of the entries of ``expr()``'s ``g``, in order."""

    @abstractmethod
    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        """(g, lower, upper) over one MPC stage's predicted quantities (module docstring)."""


class _BoxConstraint(Constraint):
    """Box on a subset ``index`` of u; rows = [upper rows; lower rows], named ``name[label.upper|lower]``.

    Subclasses implement ``bounds`` (over ``index``); ``row_scale`` converts the rows to the bounded
    quantity's unit (dt for the joint positions: rad rather than rad/s).
    """

    is_box: ClassVar[bool] = True
    index: np.ndarray
    labels: list[str]

    def _row_scale(self, dt: float) -> float:
        return 1.0

    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.bounds(state, dt)
        k = self.index.size
        G, h = out if out is not None else (np.empty((2 * k, self.nv)), np.empty(2 * k))
        c = self._row_scale(dt)
        G[:] = 0.0
        r = np.arange(k)
        G[r, self.index] = c
        G[k + r, self.index] = -c
        h[:k] = c * hi
        h[k:] = -c * lo
        return G, h

    def box(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.bounds(state, dt)
        lb = np.full(self.nv, -np.inf)
        ub = np.full(self.nv, np.inf)
        lb[self.index] = lo
        ub[self.index] = hi
        return lb, ub

    @property
    def row_names(self) -> list[str]:
        return [f"{self.name}[{s}.upper]" for s in self.labels] + [f"{self.name}[{s}.lower]" for s in self.labels]

    @property
    def expr_names(self) -> list[str]:
        return [f"{self.name}[{s}]" for s in self.labels]


class JointPositionLimit(_BoxConstraint):
    """Joint positions within the model's limits less ``joint_margin_rad`` (hard).

    One-step form: ``gain·(lower + margin − q) <= dt·q̇ <= gain·(upper − margin − q)`` for the
    one-dimensional joints with finite limits (``Robot.bounded_joints``), so the next configuration
    stays inside; ``gain`` in (0, 1] damps the approach.
    """

    name = "joint_position"

    def __init__(self, robot: Robot, margin_rad: float = 0.0, gain: float = 1.0, recovery: float = 0.5) -> None:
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
        vlim = robot.velocity_limit[self.index]
        self._recovery_rate = self.recovery * vlim  # inf where the joint has no velocity limit
        self._neg_recovery_rate = -self._recovery_rate
        names = robot.joint_names()
        by_v = {}
        model = getattr(robot, "model", None)
        if model is not None:  # map a velocity index to its joint name
            for j in range(1, model.njoints):
                by_v[model.idx_vs[j]] = model.names[j]
        self.labels = [by_v.get(int(v), names[i] if i < len(names) else f"v{v}") for i, v in enumerate(self.index)]

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> JointPositionLimit:
        return cls(problem.controller_robot, problem.limits.joint_margin_rad, **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        return (not problem.controller_robot.is_free) and problem.controller_robot.bounded_joints[0].size > 0

    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        q = state.q[self.iq]
        s = self.gain / dt
        # Beyond the margin the bound asks to come back, but no faster than recovery x the velocity limit.
        hi = np.maximum(s * (self.upper - q), self._neg_recovery_rate)
        lo = np.minimum(s * (self.lower - q), self._recovery_rate)
        return lo, hi

    def _row_scale(self, dt: float) -> float:
        return dt  # rows in rad: dt·q̇ <= (upper − q)·gain

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        return q_k[self.iq.tolist()], self.lower.copy(), self.upper.copy()


class JointVelocityLimit(_BoxConstraint):
    """|q̇_i| <= scale × the model's velocity limit, for every joint with a finite limit (hard)."""

    name = "joint_velocity"

    def __init__(self, robot: Robot, scale: float = 1.0) -> None:
        if not scale > 0.0:
            raise ValueError(f"JointVelocityLimit: scale must be > 0, got {scale!r}")
        self.nv = robot.nv
        vlim = np.asarray(robot.velocity_limit, dtype=float) * scale
        self.index = np.flatnonzero(np.isfinite(vlim))
        self.limit = vlim
        model = getattr(robot, "model", None)
        by_v = {}
        if model is not None:
            for j in range(1, model.njoints):
                for k in range(model.nvs[j]):
                    by_v[model.idx_vs[j] + k] = model.names[j] if model.nvs[j] == 1 else f"{model.names[j]}.{k}"
        self.labels = [by_v.get(int(v), f"v{v}") for v in self.index]
        self._ub = np.where(np.isfinite(vlim), vlim, np.inf)
        self._lb = -self._ub
        self._lo, self._hi = _frozen(self._lb[self.index]), _frozen(self._ub[self.index])

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> JointVelocityLimit:
        return cls(problem.controller_robot, **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        r = problem.controller_robot
        return (not r.is_free) and bool(np.any(np.isfinite(r.velocity_limit)))

    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return self._lo, self._hi

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        return u_k[self.index.tolist()], self._lb[self.index], self._ub[self.index]


class CameraTwistLimit(_BoxConstraint):
    """Free camera: |v_i| <= v_max and |w_i| <= w_max component-wise (hard)."""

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
        self._lo, self._hi = _frozen(self._lb[self.index]), _frozen(self._ub[self.index])

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> CameraTwistLimit:
        return cls(problem.limits.v_max, problem.limits.w_max, **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        lim = problem.limits
        return problem.controller_robot.is_free and (np.isfinite(lim.v_max) or np.isfinite(lim.w_max))

    def bounds(self, state: ServoState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return self._lo, self._hi

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        return u_k[self.index.tolist()], self._lb[self.index], self._ub[self.index]


class VisibilityLimit(Constraint):
    """Every feature stays ``margin_px`` inside the image over the next step (soft).

    Rows per feature i, in pixels: ``u_i + dt·fx·(L J u)_{x,i} <= width − margin`` (``right``),
    ``>= margin`` (``left``), and likewise ``bottom``/``top`` with fy and the height.
    ``activation_px``: a feature farther than this from every border gets its rows relaxed to a
    large finite bound (``INACTIVE``), which keeps the row count, and the solver's sparsity, fixed.
    """

    name = "visibility"
    soft = True
    #: right-hand side of an inactive row (finite: some QP backends reject inf in h)
    INACTIVE = 1e9

    def __init__(self, camera: PinholeCamera, n_points: int, nv: int, margin_px: float = 0.0,
                 activation_px: float = np.inf) -> None:
        if 2 * margin_px >= min(camera.width, camera.height):
            raise ValueError(f"VisibilityLimit: image_margin_px={margin_px} leaves no room in a "
                             f"{camera.width}x{camera.height} image")
        self.camera, self.n, self.nv = camera, int(n_points), int(nv)
        self.margin, self.activation = float(margin_px), float(activation_px)
        self._scale = np.tile([camera.fx, camera.fy], self.n)  # d pixel / d normalised, per row of L
        self._hi = np.tile([camera.width - margin_px, camera.height - margin_px], self.n)
        self._lo = np.full(2 * self.n, float(margin_px))
        self._c = np.tile([camera.cx, camera.cy], self.n)
        self._dt, self._dtscale = None, None

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> VisibilityLimit:
        return cls(problem.controller_camera, problem.n_points, problem.controller_robot.nv,
                   problem.limits.image_margin_px, **options)

    @property
    def row_names(self) -> list[str]:
        hi = [f"{self.name}[p{i}.{s}]" for i in range(self.n) for s in ("right", "bottom")]
        lo = [f"{self.name}[p{i}.{s}]" for i in range(self.n) for s in ("left", "top")]
        return hi + lo

    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        m = 2 * self.n
        G, h = out if out is not None else (np.empty((2 * m, self.nv)), np.empty(2 * m))
        if self._dt != dt:
            self._dt, self._dtscale = dt, (dt * self._scale)[:, None]
        np.multiply(self._dtscale, image_jacobian(state), out=G[:m])  # pixel motion over the step per unit u
        np.negative(G[:m], out=G[m:])
        uv = state.pixels.reshape(-1)
        np.subtract(self._hi, uv, out=h[:m])
        np.subtract(uv, self._lo, out=h[m:])
        if self.activation != np.inf:
            # A feature's rows count only within activation_px of a border.
            far = np.minimum(h[:m], h[m:]).reshape(-1, 2).min(axis=1) > self.activation - self.margin
            far2 = np.tile(np.repeat(far, 2), 2)
            h[far2] = self.INACTIVE
        return G, h

    @property
    def expr_names(self) -> list[str]:
        return [f"{self.name}[p{i}.{s}]" for i in range(self.n) for s in ("u", "v")]

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        # Pixels of the predicted normalised coordinates, elementwise: u = fx x + cx, v = fy y + cy.
        import casadi as cs

        g = pred["xy"] * cs.DM(self._scale) + cs.DM(self._c)
        return g, self._lo.copy(), self._hi.copy()


class RetreatLimit(Constraint):
    """The mean depth of the target points stays below ``reference + retreat_max_m`` (soft; DESIGN §2).

    ``reference`` = max(mean start depth, mean goal depth) of the problem. Row (m):
    ``dt·mean_i(a_i)·J u <= reference + retreat_max − mean Z`` with
    ``a_i = (0, 0, −1, −Z_i y_i, Z_i x_i, 0)`` (``Ż_i = a_i·ξ``).
    """

    name = "retreat"
    soft = True
    slack_unit = 1e-3

    def __init__(self, reference_m: float, retreat_max_m: float, nv: int) -> None:
        if not np.isfinite(retreat_max_m) or retreat_max_m < 0:
            raise ValueError(f"RetreatLimit: retreat_max_m must be finite and >= 0, got {retreat_max_m!r}")
        self.reference, self.retreat_max, self.nv = float(reference_m), float(retreat_max_m), int(nv)
        self.bound = self.reference + self.retreat_max
        self._a = np.zeros(6)

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> RetreatLimit:
        return cls(problem.retreat_reference_m, problem.limits.retreat_max_m, problem.controller_robot.nv,
                   **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        return bool(np.isfinite(problem.limits.retreat_max_m))

    @property
    def row_names(self) -> list[str]:
        return [self.name]

    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        Z = state.depth
        n = Z.shape[0]
        zxy = Z @ state.xy  # (sum Z x, sum Z y)
        s = dt / n
        G, h = out if out is not None else (np.empty((1, self.nv)), np.empty(1))
        # dt·mean(Ż) per unit twist: (0, 0, −dt, −dt·mean(Z y), dt·mean(Z x), 0); then through J.
        a = self._a
        a[2] = -dt
        a[3] = -s * float(zxy[1])
        a[4] = s * float(zxy[0])
        np.dot(a, state.J, out=G[0])
        h[0] = self.bound - float(Z.sum()) / n
        return G, h

    @property
    def expr_names(self) -> list[str]:
        return [self.name]

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        import casadi as cs  # only the MPC needs it

        d = pred["depth"]
        g = cs.sum1(d) / d.shape[0]
        return g, np.array([-np.inf]), np.array([self.bound])


CONSTRAINT_TYPES: dict[str, type[Constraint]] = {
    c.name: c for c in (JointPositionLimit, JointVelocityLimit, VisibilityLimit, RetreatLimit, CameraTwistLimit)
}


def constraints_for(problem: Problem, names: Iterable[str] | None = None,
                    options: Mapping[str, Mapping[str, Any]] | None = None) -> list[Constraint]:
    """The constraints that apply to ``problem`` (all of them, or those in ``names`` that apply).

    ``names``: keys of :data:`CONSTRAINT_TYPES` (``joint_position``, ``joint_velocity``, ``visibility``,
    ``retreat``, ``camera_twist``); ``options``: per-name keyword arguments of ``from_problem``.
    Returned hard constraints first, then soft ones.
    """
    options = dict(options or {})
    if names is None:
        wanted = list(CONSTRAINT_TYPES)
    else:
        wanted = list(names)
        unknown = [n for n in wanted if n not in CONSTRAINT_TYPES]
        if unknown:
            raise ValueError(f"constraints_for: unknown constraint name(s) {', '.join(map(repr, unknown))} "
                             f"(expected some of: {', '.join(CONSTRAINT_TYPES)})")
    bad = [k for k in options if k not in CONSTRAINT_TYPES]
    if bad:
        raise ValueError(f"constraints_for: options for unknown constraint(s) {', '.join(map(repr, bad))}")
    out = [CONSTRAINT_TYPES[n].from_problem(problem, **options.get(n, {}))
           for n in wanted if CONSTRAINT_TYPES[n].applies_to(problem)]
    return sorted(out, key=lambda c: c.soft)
