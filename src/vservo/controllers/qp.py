"""QP controller: the image error's least-squares rate under joint, velocity, visibility and retreat bounds.

Each step solves, over u (q̇ for an arm, the camera twist for the free camera)::

    minimise  ½‖L J u + gain·e‖² + ½‖A_θ u + gain·e_θ‖² + ½·damping·‖u‖²
              (L, e: the task's features, [task] features; A_θ, e_θ: the camera's rotation error, below)
    s.t.      G u <= h          (the rows of every constraint object, vservo.constraints)
              lb <= u <= ub     (the box constraints: joint position, velocity and acceleration, camera twist)

Without constraints and with ``rotation_weight = 0`` the minimiser is the damped least-squares IBVS law, so
the comparison with ``ibvs`` is like for like. The rotation rows (``rotation_weight``, default 1;
``controllers.rotation_rows``) add the rotation error θu of the camera, estimated from the image by PnP as
``pbvs`` does, weighted as the arc the points sweep: the points' error alone has stationary points away from
the goal (the π turn's saddle, the local minima of large 3-D rotations), which they lead the law out of. On the
standard suite's limits they took qp from 17/18 to 18/18 (seed/rotz-180: 0.198 m of camera path, the retreat
bound's 0.1 m out and back) and from 1/12 to 12/12 on ``benchmarks/large_rotations.py``.

When the (hard) problem is infeasible, the soft constraints (visibility, retreat) get one slack each
(``G u − unit·s <= h``, ``s >= 0``, penalty ``slack_weight·(s² + s)``) and the step records, per relaxed row,
by how much the linearised bound is exceeded (``StepInfo.relaxed``, in the row's units: px, m). Joint
limits stay hard. A failed solve brakes (``Controller.stop_command``) and sets ``StepInfo.failed``; the
simulator ends the run after ``max_failures`` consecutive failures (an argument of ``simulate``).

Under the robot's acceleration limits (``[robot] acceleration_max``, the data sheets' defaults) the
``joint_acceleration`` rows bound the change of the command from the last one sent,
``|u − u_prev| <= a·dt``. A one-step bound then comes too late to stop in time, so with those rows
the joint-position rows also bound the approach by the braking distance, and the visibility and
retreat rows become velocity dampers with time constant ``damper_time_s`` (a feature, or the mean
depth, closes at most ``dt / damper_time_s`` of its distance to the bound per step).

Backends: any of ``vservo.qpsolve`` (``daqp-native``, ``osqp-native`` and the installed
``qpsolvers`` backends), warm-started from the previous step's solution or active set where the
backend takes one. The solution is finally projected onto the box bounds, so the hard joint and
twist bounds hold exactly whatever the backend's tolerance; under the robot's acceleration limits
onto the robot's hard boxes (``constraints.feasible``: velocity, acceleration, jerk at the robot's
rate, Cartesian speeds) shrunk by a margin rounding cannot eat, and ``StepInfo.extra["projection"]``
says whether and by how much that changed the solver's answer. The active rows are those at their
bound with a nonzero multiplier, where the backend gives duals.

Saturation (``scale_task``): where the actuator's boxes (velocity, acceleration; not the joint-position
rows) cut the command, the least squares trades the saturated components for others that still lower
the residual: on a polar-task turn in place by 3 rad under a 1.5 rad/s limit, a lateral detour of 0.84 m.
With ``scale_task`` each step first solves the QP without those boxes (every other row kept), then the
full QP for the task's rate scaled by the largest s in (0, 1] for which s times that command fits (the
task slowed down, its direction kept; 0.000 m on that turn): one more small solve. ``auto`` (the default)
scales the polar and moments tasks, whose straight line in feature space is the path wanted, and not the
points task, whose straight line through the image centre on a large turn is what the QP must leave: on
the standard suite's panda-rotz the scaled points task stalls at the retreat bound (64 px left at 10 s;
unscaled it converges in 6.9 s).

Per step: the matrices are filled in place (each constraint writes its rows into views of one
stacked G, h), so the work is a handful of small numpy operations plus the backend's solve.

Missing features (docs/perception.md): the step's state holds the m usable features; the image jacobian and
error are over those, the visibility rows of a missing feature are inactive (zero, a large bound:
the row count, and so the solver's sparsity, never changes) and the retreat row averages the usable
features' depths. A frame with every feature takes the unchanged fast path.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from ..constraints import (
    CONSTRAINT_TYPES,
    BoxConstraint,
    CameraTwistLimit,
    Constraint,
    JointAccelerationLimit,
    JointVelocityLimit,
    VisibilityLimit,
    constraints_for,
)
from ..constraints.feasible import CommandBoxes
from ..errors import SolverError
from ..features import TASK_FEATURES
from ..qpsolve import BIG, QPSolution, UnknownBackend, available_backends, make_backend, with_slack
from ..qpsolve import QP as QPProblem
from ..state import ServoState
from . import register
from .base import Controller, Param, StepInfo, task_scaling
from .rotation_rows import RotationRows, stacked_task

SOLVERS: tuple[str, ...] = available_backends()
NATIVE_BACKENDS: tuple[str, ...] = tuple(s for s in SOLVERS if s.endswith("-native"))
# Fastest first, as measured with `vservo bench` on the development machine (2 cores): the default is
# the first one installed.
_PREFERENCE = ("daqp-native", "daqp", "proxqp", "osqp-native", "osqp", "clarabel")
DEFAULT_SOLVER = next((s for s in _PREFERENCE if s in SOLVERS), SOLVERS[0] if SOLVERS else "daqp-native")
#: the constraints qp can be asked for: the whole registry
CONSTRAINT_CHOICES: tuple[str, ...] = tuple(CONSTRAINT_TYPES)


@register
class QP(Controller):
    """Constrained IBVS as a QP per step (module docstring)."""

    name = "qp"
    TASKS: ClassVar[tuple[str, ...]] = TASK_FEATURES
    summary = "QP: min |L J u + gain e|^2 + damping |u|^2 s.t. joint, velocity, visibility and retreat bounds"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda, 1/s: the task asks for e' = -gain e", minimum=0.0),
        "solver": Param(DEFAULT_SOLVER, f"QP backend (vservo.qpsolve; installed: {', '.join(SOLVERS)})"),
        "damping": Param(1e-5, "weight of |u|^2 (regularises redundant arms and singular L)", minimum=0.0),
        "slack_weight": Param(1e3, "penalty on a soft constraint's slack (px, or mm for the retreat)",
                              minimum=0.0),
        "constraints": Param("all", f"comma-separated subset of {', '.join(CONSTRAINT_CHOICES)} (or 'all')"),
        "joint_gain": Param(1.0, "velocity-damper gain in (0, 1] of the joint-position rows"),
        "damper_time_s": Param(0.2, "with acceleration rows: the visibility and retreat rows let a feature or the "
                                    "mean depth close its distance to the bound with this time constant (a velocity "
                                    "damper: the robot cannot stop at once); 0: within one step", minimum=0.0),
        "visibility_activation_px": Param(0.0, "visibility rows only for features closer than this to a border "
                                               "(0: always; finite so JSON records stay standard)", minimum=0.0),
        "warm_start": Param(True, "start each solve from the previous step's solution (OSQP, ProxQP) or active "
                                  "set (DAQP)"),
        "active_tol": Param(1e-6, "a row is active when its bound is met within active_tol (1 + |h|)",
                            minimum=0.0),
        "rotation_weight": Param(1.0, "weight w of the rows w r theta u of the camera's rotation error (estimated from "
                                      "the image, as pbvs) below the task, r the goal points' spread: they lead the "
                                      "law out of the points' stationary points (a turn by pi, large 3-D rotations; "
                                      "controllers.rotation_rows); 0: the task alone", minimum=0.0),
        "scale_task": Param("auto", "on: slow the task's rate e' = -gain e down until the command the QP gives "
                                    "without the actuator's boxes fits them (velocity; acceleration, with its rows), "
                                    "keeping a saturated command's direction; auto: on for the polar and moments "
                                    "tasks, off for points (module docstring)", ("auto", "on", "off")),
    }

    @classmethod
    def bench_variants(cls) -> dict[str, dict[str, Any]]:
        rows: dict[str, dict[str, Any]] = {"qp": {}}
        for s in SOLVERS:
            rows[f"qp-{s}"] = {"solver": s}
        return rows

    # -- set-up -----------------------------------------------------------------------------------
    def _constraint_names(self) -> list[str]:
        spec = self.params["constraints"].strip()
        if spec == "all":
            return list(CONSTRAINT_CHOICES)
        names = [s.strip() for s in spec.split(",") if s.strip()]
        bad = [s for s in names if s not in CONSTRAINT_CHOICES]
        if bad:
            from ..errors import ParameterError

            raise ParameterError(self.name, "constraints", f"unknown constraint(s) {', '.join(bad)} (expected "
                                                           f"'all' or some of: {', '.join(CONSTRAINT_CHOICES)})")
        return names

    def setup(self) -> None:
        from ..errors import ParameterError

        p = self.params
        if not 0.0 < p["joint_gain"] <= 1.0:
            raise ParameterError(self.name, "joint_gain", f"expected a value in (0, 1], got {p['joint_gain']!r}")
        names = self._constraint_names()
        # Joint-position rows that know the acceleration limit brake in time and never ask for more
        # than the acceleration rows allow (constraints.joints: the hard boxes stay feasible together).
        brake = "joint_acceleration" in names and JointAccelerationLimit.applies_to(self.problem)
        # Under acceleration limits a one-step bound on the soft rows comes too late to stop in time.
        damper = min(1.0, self.ctx.dt / p["damper_time_s"]) if brake and p["damper_time_s"] > 0 else 1.0
        opts = {"joint_position": {"gain": p["joint_gain"], "brake": brake},
                "visibility": {"activation_px": p["visibility_activation_px"] or math.inf,
                               "gain": damper},
                "retreat": {"gain": damper}, "view_angle": {"gain": damper}}
        cons = constraints_for(self.problem, names, options=opts)
        self.constraints: list[Constraint] = cons
        self.boxes: list[BoxConstraint] = [c for c in cons if isinstance(c, BoxConstraint)]
        self.hard = [c for c in cons if not isinstance(c, BoxConstraint) and not c.soft]
        self.soft = [c for c in cons if not isinstance(c, BoxConstraint) and c.soft]
        nv = self.nv = self.robot.nv
        self.dt = self.ctx.dt
        general = self.hard + self.soft
        m = self.m = sum(c.n_rows for c in general)
        self.m_hard = sum(c.n_rows for c in self.hard)
        # One stacked row set for bookkeeping: the general rows G u <= h (what the solver gets as G, h),
        # then every box written as rows [I; -I] u <= [hi; -lo] (what the solver gets as lb, ub).
        k_box = sum(c.index.size for c in self.boxes)
        self.G_all = np.zeros((m + 2 * k_box, nv))
        self.h_all = np.zeros(m + 2 * k_box)
        self.G, self.h = self.G_all[:m], self.h_all[:m]
        row_names: list[str] = []
        self.row_views = []
        k = 0
        for c in general:
            sl = slice(k, k + c.n_rows)
            self.row_views.append((c, (self.G_all[sl], self.h_all[sl])))
            row_names.extend(c.row_names)
            k += c.n_rows
        self.box_views = []
        for c in self.boxes:
            n = c.index.size
            r = np.arange(n)
            self.G_all[k + r, c.index] = 1.0
            self.G_all[k + n + r, c.index] = -1.0
            full = bool(np.array_equal(c.index, np.arange(nv)))
            self.box_views.append((c, c.index, full, self.h_all[k:k + n], self.h_all[k + n:k + 2 * n]))
            row_names.extend(c.row_names)  # [upper..., lower...], as laid out here
            k += 2 * n
        self.row_names = np.array(row_names, dtype=object)
        self._inactive_possible = any(isinstance(c, VisibilityLimit) and math.isfinite(c.activation)
                                      for c in general)
        # Soft rows: constraint j's rows get slack column j, in the constraint's slack unit.
        self.ns = len(self.soft)
        self.E = np.zeros((m, self.ns))
        k = self.m_hard
        for j, c in enumerate(self.soft):
            self.E[k:k + c.n_rows, j] = c.slack_unit
            k += c.n_rows
        self.lb = np.empty(nv)
        self.ub = np.empty(nv)
        # the boxes without the actuator's (the task scaling's first solve)
        self.lb_task, self.ub_task = np.empty(nv), np.empty(nv)
        self._actuator_box = [isinstance(c, JointVelocityLimit | JointAccelerationLimit | CameraTwistLimit)
                              for c in self.boxes]
        self.eye = np.eye(nv)
        try:
            self.backend = make_backend(p["solver"], p["warm_start"])
            self.task_backend = make_backend(p["solver"], p["warm_start"]) if task_scaling(self) else None
        except UnknownBackend as exc:
            raise ParameterError(self.name, "solver", str(exc)) from exc
        self._no_rows = np.full(m, -BIG)
        weight = p["rotation_weight"]
        self.rotation = RotationRows(self.ctx, self.problem.target_points, weight) if weight > 0 else None
        # The robot's hard boxes (velocity, acceleration, jerk at its rate, Cartesian): in the QP's bounds and
        # the final projection (constraints.feasible); with the acceleration rows only (as asked for).
        self.command_boxes = CommandBoxes.from_problem(self.problem) if brake else None
        self._u2 = np.zeros(nv)  # the command before the last one (the jerk box)
        self._u1 = np.zeros(nv)

    def assume_moving(self, u: np.ndarray) -> None:
        super().assume_moving(u)
        self._u1 = np.array(u, dtype=float)
        self._u2 = self._u1.copy()

    # -- one step ---------------------------------------------------------------------------------
    def _build(self, state: ServoState) -> tuple[np.ndarray, np.ndarray]:
        """Fill G, h (general rows) and return lb, ub (the intersection of the boxes) for this state."""
        dt = self.dt
        prev = self.last_command if self.last_command is not None else np.zeros(self.nv)
        for c in self.constraints:
            c.set_previous(prev)
        for c, out in self.row_views:
            c.rows(state, dt, out=out)
        lb, ub = self.lb, self.ub
        lb.fill(-BIG)
        ub.fill(BIG)
        scaling = self.task_backend is not None
        lbt, ubt = self.lb_task, self.ub_task
        if scaling:
            lbt.fill(-BIG)
            ubt.fill(BIG)
        for (c, idx, full, h_up, h_lo), actuator in zip(self.box_views, self._actuator_box, strict=True):
            lo, hi = c.bounds(state, dt)
            h_up[:] = hi
            np.negative(lo, out=h_lo)
            if full:
                np.maximum(lb, lo, out=lb)
                np.minimum(ub, hi, out=ub)
            else:
                lb[idx] = np.maximum(lb[idx], lo)
                ub[idx] = np.minimum(ub[idx], hi)
            if scaling and not actuator:
                lbt[idx] = np.maximum(lbt[idx], lo)
                ubt[idx] = np.minimum(ubt[idx], hi)
        if self.command_boxes is not None:  # the rate boxes win where the others leave them (feasible.py)
            lo, hi = self.command_boxes.box(prev, self._u2, lb, ub)
            lb[:], ub[:] = lo, hi
        # Boxes of different constraints may cross (a joint far beyond its margin under a tight velocity
        # limit): the hard problem is then infeasible, which the solver reports as a failed step.
        return lb, ub

    def compute(self, state: ServoState) -> np.ndarray:
        p = self.params
        # the cost is the task's ([task] features) and the rotation rows; the image rows stay on the points
        A, e = stacked_task(state, self.rotation)
        P = A.T @ A
        P += p["damping"] * self.eye
        q = p["gain"] * (A.T @ e)
        relaxed_solve = False
        prev = self.last_command if self.last_command is not None else np.zeros(self.nv)
        self._u2, self._u1 = self._u1, prev.copy()  # one compute per step: the commands sent, newest first
        lb, ub = self._build(state)
        if self.task_backend is not None:
            q *= self._task_scale(P, q, prev)
        hard = QPProblem(P, q, self.G, self._no_rows, self.h, lb, ub)
        try:
            try:
                sol = self.backend.solve(hard)
            except SolverError:
                if not self.ns:
                    raise
                relaxed_solve = True
                sol = self.backend.solve(self._soft_problem(hard))
        except SolverError as exc:
            what = "the relaxed problem" if relaxed_solve else "the problem"
            return self._fail(f"{p['solver']}: no solution of {what} (infeasible hard constraints or a solver "
                              f"failure: {exc})")
        x = sol.x
        u = np.asarray(x[: self.nv], dtype=float)
        # First-order backends (OSQP) meet the box only to their tolerance: project onto it, so the hard
        # joint and twist bounds hold exactly whatever the backend (a change of the order of that tolerance).
        projection = None
        if self.command_boxes is not None:  # onto the hard boxes with a margin rounding cannot eat
            u, projection = self.command_boxes.project(u, self._u1, self._u2, state.J, lb, ub)
        else:
            np.clip(u, lb, ub, out=u)
        partial = state.index.size != self.ctx.n  # missing features: their visibility rows are inactive
        self.last_info = self._info(u, relaxed_solve, x[self.nv:] if relaxed_solve else None,
                                    None if relaxed_solve else sol, partial)
        if projection is not None:
            self.last_info.extra["projection"] = projection.as_dict()
        return u

    def _task_scale(self, P: np.ndarray, q: np.ndarray, prev: np.ndarray) -> float:
        """The task rate's scale (module docstring): the largest s in (0, 1] for which s·u0 is within the velocity
        limits and, with acceleration rows, this step's acceleration box around the last command, u0 the QP's
        command without those boxes (every other row kept; 1 when that QP fails: the full QP decides). A
        component whose box excludes zero (a command that cannot reverse in one step) is left to the QP."""
        assert self.task_backend is not None
        try:
            u0 = self.task_backend.solve(QPProblem(P, q, self.G, self._no_rows, self.h, self.lb_task,
                                                   self.ub_task)).x[:self.nv]
        except SolverError:
            return 1.0
        lim = self.problem.actuator_limits
        lo, hi = -lim.velocity, lim.velocity
        if self.command_boxes is not None:
            step = lim.acceleration * self.dt
            lo, hi = np.maximum(lo, prev - step), np.minimum(hi, prev + step)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(u0 > 0, hi / u0, np.where(u0 < 0, lo / u0, np.inf))
        ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
        return float(min(1.0, ratio.min())) if ratio.size else 1.0

    def _soft_problem(self, hard: QPProblem) -> QPProblem:
        """The problem with one slack per soft constraint: G u − unit·s <= h, s >= 0, + w (s² + s)."""
        col = np.full(self.m, -1)
        unit = np.zeros(self.m)
        rows, cols = np.nonzero(self.E)
        col[rows], unit[rows] = cols, self.E[rows, cols]
        return with_slack(hard, col, unit, self.ns, self.params["slack_weight"])

    def _fail(self, message: str) -> np.ndarray:
        self.last_info = StepInfo(failed=True, message=message)
        state = self.last_state
        return self.stop_command(None if state is None else state.J)  # as fast as the hard boxes allow

    def _info(self, u: np.ndarray, relaxed_solve: bool, slack: np.ndarray | None, sol: QPSolution | None,
              partial: bool = False) -> StepInfo:
        """Active rows and, after a relaxed solve, the exceeded soft rows.

        A row is active when its bound is met within active_tol and, where the backend gives duals, its
        multiplier is nonzero (boxes: the multiplier of that side of the combined bound)."""
        tol = self.params["active_tol"]
        h = self.h_all
        r = h - self.G_all @ u  # >= 0 where the row holds
        band = tol * (1.0 + np.abs(h))
        mask = r <= band
        signs = sol.active() if sol is not None else None
        if signs is not None:
            box, rows = signs
            dual = np.zeros(mask.size, dtype=bool)
            dual[:self.m] = rows > 0
            k = self.m
            for _c, idx, *_ in self.box_views:
                n = idx.size
                dual[k:k + n] = box[idx] > 0
                dual[k + n:k + 2 * n] = box[idx] < 0
                k += 2 * n
            mask &= dual
        if self._inactive_possible or partial:
            mask &= h < 0.5 * VisibilityLimit.INACTIVE
        active = self.row_names[mask].tolist() if mask.any() else []
        relaxed: dict[str, float] = {}
        extra: dict[str, Any] = {"soft_solve": relaxed_solve}
        if relaxed_solve:
            over = np.flatnonzero(-r[self.m_hard:self.m] > band[self.m_hard:self.m]) + self.m_hard
            relaxed = {self.row_names[i]: float(-r[i]) for i in over}
            if slack is not None:
                extra["slack"] = {c.name: float(c.slack_unit * s_j) for c, s_j in zip(self.soft, slack, strict=True)}
        return StepInfo(active=active, relaxed=relaxed, extra=extra)

