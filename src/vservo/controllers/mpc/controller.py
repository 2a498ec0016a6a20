"""The ``mpc`` controller: parameters, weights, the warm start, and one step."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections import deque
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np

from ...constraints import constraints_for, image_jacobian
from ...constraints.feasible import CommandBoxes
from ...constraints.joints import JointPositionLimit
from ...errors import ParameterError
from ...features import TASK_FEATURES, interaction_matrix, solve_least_squares
from ...qpsolve import UnknownBackend, make_backend
from ...robots import Robot
from ...state import ServoState
from .. import register
from ..base import Controller, Param, StepInfo, task_scaling
from .free_chart import FreeChart
from .local_model import Local
from .models import ArmGlobal, FreeGlobal, Prediction, PredictionModel, StageRows
from .nlp import NlpSolver
from .pose_path import PosePath
from .rates import InputRates
from .sqp import SqpSolver, Weights
from .task_map import TaskMap

SQP_DEFAULT_QP = "daqp-native"
SPARSE_DEFAULT_QP = "piqp-native"
#: the native backends that take the stage form's sparse matrices
SPARSE_NATIVE_QP = ("piqp-native",)
#: the input regularisation relative to the weakest image direction (see MPC.weights)
INPUT_REGULARISATION = 1e-3
# sqpmethod's conic backends for the condensed (dense) QP; hpipm is absent: CasADi's interface takes only
# QPs with an optimal-control (multiple-shooting) structure.
SQPMETHOD_QP_SOLVERS = ("qpoases", "osqp", "daqp", "qrqp")


@register
class MPC(Controller):
    """Predictive IBVS over a horizon, under the joint, velocity, visibility and retreat constraints.

    Public seams: ``model`` (the :class:`~vservo.controllers.mpc.models.PredictionModel`),
    :meth:`predict`, :meth:`weights`, ``optimizer`` (the SQP or the nlpsol solver), ``codegen``.
    """

    name = "mpc"
    TASKS: ClassVar[tuple[str, ...]] = TASK_FEATURES
    summary = "model predictive IBVS (CasADi, compiled Gauss-Newton SQP / RTI, or ipopt) under the qp constraints"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda, 1/s: the image error is to decay as exp(-gain t) (package docstring)",
                      minimum=1e-6),
        "horizon": Param(10, "prediction horizon N: the number of decision intervals (stages)", minimum=1),
        "horizon_s": Param(1.0, "look-ahead in seconds, at most sim.t_max (the default is shortened to a shorter "
                                "sim.t_max): with period_steps = 0 each of the N inputs is held for "
                                "Tp = ceil(horizon_s / (N dt)) control periods (move blocking), so the look-ahead N Tp "
                                "is horizon_s or up to one period per stage more (reported as lookahead_s)"),
        "period_steps": Param(0, "prediction period Tp as a multiple of the control period; 0: from horizon_s, "
                                 "> 0: this Tp whatever horizon_s (look-ahead N Tp)", minimum=0),
        "model": Param("global", "prediction model", ("global", "local")),
        "free_inputs": Param("chart", "free camera, global model: the inputs are the rates of the camera's exponential "
                                      "coordinates about its pose now (chart: the first is its twist, and the model "
                                      "has an arm's stage form, so qp_form = banded applies, linear in the horizon; "
                                      "mpc.free_chart) or the body twists of every stage, chained (twists: a dense "
                                      "condensed Hessian)", ("chart", "twists")),
        "solver": Param("sqp", "sqp (compiled Gauss-Newton SQP), ipopt, or CasADi's sqpmethod",
                        ("sqp", "ipopt", "sqpmethod")),
        "qp_solver": Param("", f"QP backend: sqp: any of vservo.qpsolve ({SQP_DEFAULT_QP} by default); "
                               f"sqpmethod: {', '.join(SQPMETHOD_QP_SOLVERS)} (the first by default)"),
        "qp_form": Param("banded", "sqp: the QP over the inputs only through its banded Hessian by a dual active "
                                   "set (banded: arm models and the local model; qp_solver when many constraints "
                                   "are active, where it hands over, for the relaxed QPs and the free camera's "
                                   "global model), the same QP dense (condensed: qp_solver), or in stage form "
                                   "(sparse; global model, a sparse qp_solver such as piqp)",
                         ("condensed", "banded", "sparse")),
        "qp_warm_start": Param(False, "sqp: start each QP from the previous one's active set (DAQP) or solution"),
        "rti": Param(False, "real-time iteration: one SQP iteration per control step (solver=sqp)"),
        "max_iter": Param(10, "SQP iterations per step when rti is false", minimum=1),
        "tol": Param(1e-6, "SQP stops when max |dU| < tol", minimum=0.0),
        "input_weight": Param(1.0, "scale of the input regularisation r (package docstring)", minimum=0.0),
        "terminal_weight": Param(1.0, "scale of the terminal weight w_T = terminal_weight / (2 gain)", minimum=0.0),
        "latency_compensation": Param(True, "predict from the commands sent over problem.plant.latency_steps"),
        "slack_weight": Param(1e6, "penalty on a soft constraint's slack (px, or mm for the retreat)", minimum=0.0),
        "damper_time_s": Param(0.2, "with acceleration rows: the visibility and retreat rows let a feature or the "
                                    "mean depth approach its bound at most at room / damper_time_s (a velocity "
                                    "damper, solver=sqp condensed; the qp's damper_time_s); 0: off", minimum=0.0),
        "compile": Param(True, "generate C code and compile it (cached); false: interpreted CasADi"),
        "active_tol": Param(1e-6, "a row is active when its bound is met within active_tol (1 + |bound|)",
                            minimum=0.0),
        "reference": Param("pose", "what the horizon tracks: pose, the image of the camera's straight path to the goal "
                                   "(estimated from the image; it leaves the points' stationary points: a turn by pi, "
                                   "large 3-D rotations; mpc.pose_path), or image, the straight line in feature "
                                   "space s* + e h(t)", ("pose", "image")),
        "scale_task": Param("auto", "on: where the classic law's command now exceeds the velocity limits by 1/s, the "
                                    "reference decays at the rate s·gain·|e| until it meets the exponential (the "
                                    "saturated classic path, a straight line in task space) instead of at gain·|e|, "
                                    "which only a detour could follow; auto: on for the polar and moments tasks "
                                    "and for the pose reference (an arm's under the hand's Cartesian limits), off "
                                    "for the points' image line (MPC.task_progress)",
                            ("auto", "on", "off")),
    }

    model: PredictionModel
    optimizer: SqpSolver | NlpSolver

    @classmethod
    def bench_variants(cls) -> dict[str, dict[str, Any]]:
        return {"mpc": {}, "mpc-rti": {"rti": True}}

    # -- set-up -----------------------------------------------------------------------------------
    def setup(self) -> None:
        p = self.params
        if p["rti"] and p["solver"] != "sqp":
            raise ParameterError(self.name, "rti", f"real-time iteration needs solver='sqp', got {p['solver']!r}")
        if p["qp_form"] == "sparse" and (p["solver"] != "sqp" or p["model"] != "global"):
            raise ParameterError(self.name, "qp_form", "the sparse stage form needs solver='sqp' and model='global'")
        task = self.problem.task.features
        if task != "points" and p["solver"] != "sqp":
            # Tried: the polar residual as a CasADi graph (angles by atan2 of the turn from the reference) stalled
            # sqpmethod with qpOASES at its first QP and left ipopt's plans 0.57 px short on seed/rotz-90.
            raise ParameterError(self.name, "solver", f"[task] features = {task!r} needs solver='sqp' (the nlpsol "
                                                      f"paths track the points only), got {p['solver']!r}; "
                                                      f"expected 'sqp', or features = 'points'")
        if p["solver"] == "sqp":
            default = SPARSE_DEFAULT_QP if p["qp_form"] == "sparse" else SQP_DEFAULT_QP
            self.qp_backend = p["qp_solver"] or default
            if p["qp_form"] == "sparse" and self.qp_backend.endswith("-native") \
                    and self.qp_backend not in SPARSE_NATIVE_QP:
                raise ParameterError(self.name, "qp_solver", f"the sparse stage form needs piqp-native or a qpsolvers "
                                                             f"backend (e.g. piqp, clarabel, osqp), got "
                                                             f"{self.qp_backend!r}")
            try:
                backend = make_backend(self.qp_backend, warm=p["qp_warm_start"])
            except UnknownBackend as exc:
                raise ParameterError(self.name, "qp_solver", str(exc)) from exc
        else:
            self.qp_backend = p["qp_solver"] or SQPMETHOD_QP_SOLVERS[0]
            if p["solver"] != "ipopt" and self.qp_backend not in SQPMETHOD_QP_SOLVERS:
                raise ParameterError(self.name, "qp_solver", f"with solver={p['solver']!r} expected one of "
                                                             f"{', '.join(SQPMETHOD_QP_SOLVERS)}, got "
                                                             f"{self.qp_backend!r}")
        self.dt = self.ctx.dt
        self.Tp = self.dt * self.period_steps()
        #: the prediction's span (s): the run metric lookahead_s
        self.lookahead_s = p["horizon"] * self.Tp
        limits = self.problem.actuator_limits
        # with acceleration limits every predicted state must keep a way to stop inside (viability)
        brake = bool(np.isfinite(limits.acceleration).any())
        self.constraints = constraints_for(self.problem, options={"joint_position": {"brake": brake}})
        self.command_boxes = CommandBoxes.from_problem(self.problem)
        rows = StageRows(self.name, self.robot, self.constraints, self.ctx.n)
        self.model = make_model(p["model"], self.name, self.robot, rows, p["horizon"], self.Tp, self.dt,
                                free_inputs=p["free_inputs"])
        if self.problem.task.features != "points":
            self.model.task = TaskMap(self.ctx.task, self.ctx.n)
        nv = self.robot.nv
        self.U = np.zeros((p["horizon"], nv))
        self.rates = InputRates(p["horizon"], nv, self.dt, self.Tp, limits.acceleration, limits.jerk,
                                _velocity_labels(self.robot), self.command_boxes.robot_dt)
        #: per component, the rate a joint beyond its margin comes back at (inf: no such joint)
        self.recovery_level = np.full(nv, np.inf)
        for c in rows.stage_cons:
            if isinstance(c, JointPositionLimit):
                self.recovery_level[c.index] = np.minimum(self.recovery_level[c.index], c.recovery_rate)
        self.latency = int(self.problem.plant.latency_steps) if p["latency_compensation"] else 0
        #: the commands sent, newest last: the delay's (latency compensation) and the two the rate rows need
        self.sent: deque[np.ndarray] = deque([np.zeros(nv)] * max(self.latency, 2), maxlen=max(self.latency, 2))
        self.xy_star = self.ctx.s_star
        self._ones = np.ones(self.model.ns)
        self._decay: np.ndarray | None = None
        self.path = PosePath(self.ctx, self.problem.target_points, self.problem.limits.image_margin_px) \
            if p["reference"] == "pose" else None
        self._scale_task = task_scaling(self) or (p["scale_task"] == "auto" and self.path is not None)
        t0 = time.perf_counter()
        if self.rates.rows and rows.nc:  # stage_params calls InputRates.extremes every step
            self.rates.build(p["compile"])
        if p["solver"] == "sqp":
            cf = self.model.build(p["compile"])
            self.codegen: dict[str, Any] = {"status": cf.status, "compile_time_s": cf.compile_time_s,
                                            "build_time_s": cf.build_time_s, "key": cf.key,
                                            "path": str(cf.path or ""), "message": cf.message}
            self.optimizer = SqpSolver(self.model, backend, p, self.rates)
        else:
            self.optimizer = NlpSolver(self.model, self.qp_backend, p, self.rates)
            self.codegen = self.optimizer.codegen
        self.codegen["setup_time_s"] = time.perf_counter() - t0
        # The banded route has no product large enough for BLAS's threads; switching them off and on again
        # around each step then costs more (~0.2 ms here) than it saves.
        self._dense_products = not (isinstance(self.optimizer, SqpSolver) and self.optimizer.banded
                                    and isinstance(self.model, ArmGlobal))

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        #: horizon_s set by the caller (else the default, shortened to a problem's shorter sim.t_max)
        self.horizon_s_given = "horizon_s" in params

    def period_steps(self) -> int:
        """Control periods per prediction stage: ``period_steps``, or when 0 the fewest (at least 1) that make the
        look-ahead ``N Tp`` at least ``horizon_s``, one fewer where that would pass ``sim.t_max``. The default
        ``horizon_s`` is shortened to a shorter ``sim.t_max``; a ``horizon_s`` given that is not positive or
        longer than ``sim.t_max``, or a look-ahead ``N Tp`` longer than it, raises ParameterError."""
        p, t_max, dt = self.params, float(self.problem.sim.t_max), float(self.ctx.dt)
        h, N = float(p["horizon_s"]), int(p["horizon"])
        if not self.horizon_s_given:
            h = min(h, t_max)
        if not (h > 0.0 and h <= t_max):
            raise ParameterError(self.name, "horizon_s", f"expected a look-ahead in seconds > 0 and <= sim.t_max "
                                                         f"({t_max:g} s), got {p['horizon_s']!r}")
        m = int(p["period_steps"])
        if not m:  # the fewest whole periods per stage that look at least horizon_s ahead
            m = max(1, math.ceil(h / (N * dt) * (1.0 - 1e-9)))
            if N * m * dt > t_max * (1.0 + 1e-9):  # rounded up past the run's end: one period less per stage
                m = max(1, m - 1)
        if N * m * dt > t_max * (1.0 + 1e-9):
            key = "period_steps" if p["period_steps"] else "horizon"
            raise ParameterError(self.name, key, f"the look-ahead horizon x period_steps x sim.dt = "
                                                 f"{N * m * dt:g} s is longer than sim.t_max ({t_max:g} s)")
        return m

    def assume_moving(self, u: np.ndarray) -> None:
        super().assume_moving(u)
        v = np.array(u, dtype=float)
        for _ in range(self.sent.maxlen or 2):
            self.sent.append(v.copy())
        self.U[:] = v

    # -- public seams -------------------------------------------------------------------------------
    def predict(self, state: ServoState, U: np.ndarray) -> Prediction:
        """The horizon the model predicts from ``state`` under inputs U (N, nv), with its Jacobians
        (needs ``solver = "sqp"``, whose compiled per-stage functions it calls)."""
        if not isinstance(self.optimizer, SqpSolver):
            raise ParameterError(self.name, "solver", "predict() needs solver='sqp'")
        full, _ = self.complete(state)
        return self.model.evaluate(np.asarray(U, dtype=float), self.model.params(full, self.history(),
                                                                                 self.stage_params()))

    def complete(self, state: ServoState) -> tuple[ServoState, np.ndarray]:
        """The state over every target point, and the cost's weight (2n,) of each feature coordinate: 1 for the
        features measured (``state.index``), 0 for the missing ones, which the models still predict (the
        visibility and retreat rows read every point): their camera-frame points are those of the target
        model (``problem.target_points``) moved by the rigid transform that best fits the usable points
        (xy·Z, Z). A full frame is returned as it is."""
        n = self.ctx.n
        if state.index.size == n:
            return state, self._ones
        idx = state.index
        Pm = np.column_stack([state.xy * state.depth[:, None], state.depth])
        X = np.asarray(self.problem.target_points, dtype=float)
        R, t = rigid_fit(X[idx], Pm)
        Pc = X @ R.T + t
        Pc[idx] = Pm
        Z = np.maximum(Pc[:, 2], MIN_DEPTH)
        xy = Pc[:, :2] / Z[:, None]
        full = dataclasses.replace(state, pixels=self.ctx.camera.to_pixels(xy), xy=xy, depth=Z,
                                   L=interaction_matrix(xy, Z), e=(xy - self.ctx.xy_star).ravel(), index=np.arange(n))
        mask = np.zeros((n, 2))
        mask[idx] = 1.0
        return full, mask.ravel()

    def stage_params(self) -> np.ndarray | None:
        """The constraints' stage parameters (N, nc) of this step (``StageRows.stage_values``): a joint beyond
        its margin is asked to come back no faster than the rate rows allow from the commands sent (the
        most recovering sequence of :meth:`InputRates.extremes`); None: their defaults."""
        if not (self.rates.rows and self.model.rows.nc):
            return None
        down, up = self.rates.extremes(self.sent[-1], self.sent[-2], self.recovery_level)
        return self.model.rows.stage_values(self.params["horizon"], down, up)

    def history(self) -> np.ndarray:
        """The commands sent over the latency (latency_steps, nv), oldest first: they move the robot
        after the image the controller gets was taken."""
        d = self.latency
        return np.array(list(self.sent)[-d:]) if d else np.zeros((0, self.robot.nv))

    def reference(self, xy_now: np.ndarray, decay: np.ndarray | None = None, pose: bool = False) -> np.ndarray:
        """The task features (N, ns) the horizon tracks, h = ``decay`` (N,) (:meth:`task_progress`; None:
        exp(−gain·t_k)) at t_k = k Tp: with ``pose`` the task of the points along the camera's straight path
        to the goal, a fraction 1 − h of the way at stage k (``pose_path``, after its ``update`` this step);
        otherwise s* + e·h(t_k), e the task's error now from the points the model sees now ``xy_now`` (2n,).
        Angles are on the branch of their values now (``TaskMap``): the reference runs from s to s − e."""
        if decay is None:
            if self._decay is None:  # exp(−gain t_k), constant over a run
                t = self.Tp * np.arange(1, self.params["horizon"] + 1)
                self._decay = np.exp(-self.params["gain"] * t)
            decay = self._decay
        if pose:
            assert self.path is not None
            points = self.path.reference(xy_now, 1.0 - decay)
            if self.model.task is None:
                return points
            self.model.task.now(xy_now)
            return self.model.task.apply(points)[0]
        h = decay[:, None]
        if self.model.task is None:
            e = xy_now - self.xy_star
            return self.xy_star[None, :] + h * e[None, :]
        s, e = self.model.task.now(xy_now)
        return (s - e)[None, :] + h * e[None, :]

    def task_progress(self, state: ServoState, pose: bool = False) -> np.ndarray | None:
        """The saturated classic path's h(t_k) (N,) (``scale_task``; None when the task is not scaled or nothing
        saturates): the task's error e·h(t), h = 1 − p, its progress p moving stage by stage (held as the inputs
        are) at ṗ = min(gain (1 − p), ṗ_max, ṗ_now + p̈_max t) (the exponential's rate over a stage), where the
        classic law's direction d = (L J)⁺ e (the command per unit of ṗ) meets the velocity limits at
        ṗ_max = min |v_max / d| and the acceleration limits at p̈_max; ṗ_now is the last command's component
        along d. The horizon then asks for what the robot can follow along the straight
        line in task space, where the exponential alone asks for more than the limits give and only a detour
        could lower the residual (1.2 m of lateral path on a polar-task turn by 3 rad). With ``pose`` the path is
        the camera's straight one (:meth:`reference`), d = −J⁺ ξ with ξ its twist per unit of progress."""
        if not self._scale_task:
            return None
        lim = self.problem.actuator_limits
        assert state.task_e is not None
        g = float(self.params["gain"])
        now = self.sent[-1]
        if pose and not self.robot.is_free:  # the hand's twist along the path, under the Cartesian limits
            assert self.path is not None
            d = -self.path.twist()
            now = state.J @ now
            with np.errstate(divide="ignore", invalid="ignore"):
                v_max = float(min(lim.cartesian[0] / np.linalg.norm(d[:3]), lim.cartesian[1] / np.linalg.norm(d[3:])))
            a_max = math.inf
        else:
            if pose:  # the free camera's command is the twist
                assert self.path is not None
                d = -self.path.twist()
            else:
                d = solve_least_squares(state.task_LJ, state.task_e)
            with np.errstate(divide="ignore", invalid="ignore"):
                v_max = float(np.min(np.where(d != 0, lim.velocity / np.abs(d), np.inf)))
                a_max = float(np.min(np.where(d != 0, lim.acceleration / np.abs(d), np.inf)))
        if not v_max < g and not np.isfinite(a_max):
            return None
        dd = float(d @ d)
        rate = max(0.0, float(-now @ d) / dd) if dd > 0 else 0.0
        out = np.empty(int(self.params["horizon"]))
        p_, tp = 0.0, self.Tp
        shrink = -math.expm1(-g * tp) / tp  # the exponential's rate over one stage, per unit of error left
        for k in range(out.size):  # stage by stage, as the inputs are held: u_0 changes over dt, later ones over Tp
            rate = min(shrink * (1.0 - p_), v_max, rate + a_max * (self.dt if k == 0 else tp))
            p_ += rate * tp
            out[k] = 1.0 - p_
        return out

    def weights(self, state: ServoState, feature: np.ndarray | None = None) -> Weights:
        """The cost weights of this step: ``Tp`` per stage, ``terminal_weight / (2 gain)`` on the last
        stage (the cost-to-go of an error decaying at ``gain`` beyond the horizon), and the input
        regularisation ``r = input_weight · 1e-3 · σ² · Tp`` with σ the smallest of ``L J``'s leading
        singular values over the features of ``state`` (small: it only picks the least motion among
        equal image paths). ``feature`` (ns,): each feature coordinate's weight (:meth:`complete`; None: all 1)."""
        p = self.params
        B = image_jacobian(state) if self.model.task is None else state.task_LJ
        sv = np.linalg.svd(B, compute_uv=False)
        rank = min(B.shape[0], B.shape[1], 6)
        sigma = max(float(sv[rank - 1]), 1e-3 * float(sv[0]))
        r = p["input_weight"] * INPUT_REGULARISATION * sigma * sigma
        wf = self._ones if feature is None else np.asarray(feature, dtype=float)
        PT = p["terminal_weight"] / (2.0 * p["gain"]) * np.diag(wf)
        return Weights(self.Tp, PT, r * self.Tp, None if feature is None else wf)

    # -- one step ---------------------------------------------------------------------------------
    def _shift(self) -> None:
        m = round(self.Tp / self.dt)
        U = self.U
        if m == 1:
            U[:-1] = U[1:].copy()
        else:  # shift by one control period = 1/m of a stage
            a = 1.0 / m
            U[:-1] = (1 - a) * U[:-1] + a * U[1:]

    def step(self, pixels: np.ndarray, q: np.ndarray, depths: np.ndarray | None = None) -> np.ndarray:
        """``Controller.step``; a frame it cannot use (the robot stopped) counts among the commands sent, which
        the rate rows and the latency compensation start from."""
        u = super().step(pixels, q, depths)
        if self.last_info.unusable:
            self.sent.append(np.array(u, dtype=float))
        return u

    def compute(self, state: ServoState) -> np.ndarray:
        if not self._dense_products:
            return self._compute(state)
        with single_thread_blas():
            return self._compute(state)

    def _compute(self, state: ServoState) -> np.ndarray:
        try:
            self._shift()
            full, mask = self.complete(state)  # the features missing from this frame weigh nothing
            P = self.model.params(full, self.history(), self.stage_params())
            pose = self.path is not None and self.path.update(state)
            ref = self.reference(self.model.features(P), self.task_progress(state, pose), pose)
            # the moments of every predicted point have no per-feature mask
            partial = state.index.size < self.ctx.n and self.model.ns == mask.size
            weights = self.weights(state, mask if partial else None)
            rate_bounds = self.rates.bounds(self.sent[-1], self.sent[-2]) if self.rates.rows else None
            if isinstance(self.optimizer, SqpSolver):
                info = self.optimizer.solve(self.U, P, ref, weights, rate_bounds)
                info.extra["codegen"] = self.codegen["status"]
            else:
                info = self.optimizer.solve(full, self.U, P, ref, weights, rate_bounds)
        except Exception as exc:  # noqa: BLE001 (a solver error becomes a failed step, never a crash)
            info = StepInfo(failed=True, message=f"mpc/{self.params['solver']}: {type(exc).__name__}: {exc}")
        u = self.U[0].copy()
        if info.failed or not np.all(np.isfinite(u)):
            if not info.failed:
                info = StepInfo(failed=True, message="mpc: non-finite solution")
            self.U[:] = 0.0
            u = self.stop_command(state.J)  # stop as fast as the hard boxes allow, as the simulator does
            self.U[0] = u
        else:  # onto the robot's hard boxes with a margin rounding cannot eat (constraints.feasible)
            u, projection = self.command_boxes.project(u, self.sent[-1], self.sent[-2], state.J,
                                                       self.model.rows.lb_u, self.model.rows.ub_u)
            info.extra["projection"] = projection.as_dict()
            self.U[0] = u
        self.sent.append(u.copy())
        self.last_info = info
        return u


def make_model(kind: str, controller: str, robot: Robot, rows: StageRows, horizon: int, Tp: float, dt: float,
               free_inputs: str = "chart") -> PredictionModel:
    """The prediction model ``kind`` ("global" | "local") for this robot; ``free_inputs`` ("chart" | "twists"):
    the free camera's global model (the ``free_inputs`` parameter)."""
    if not robot.is_free and robot.nq != robot.nv:
        raise ParameterError(controller, "model", f"the MPC predicts q_(k+1) = q_k + Tp u_k, which needs nq == nv; "
                                                  f"this arm has nq={robot.nq}, nv={robot.nv} (continuous or "
                                                  f"floating joints)")
    if kind == "local":
        return Local(robot, rows, horizon, Tp, dt)
    if kind == "global":
        if not robot.is_free:
            return ArmGlobal(robot, rows, horizon, Tp, dt)
        return (FreeChart if free_inputs == "chart" else FreeGlobal)(robot, rows, horizon, Tp, dt)
    raise ParameterError(controller, "model", f"expected 'global' or 'local', got {kind!r}")


#: the least depth (m) a missing feature's point is given in front of the camera (MPC.complete)
MIN_DEPTH = 1e-3


def rigid_fit(X: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising Σ|R X_i + t − P_i|² over rotations (Kabsch), for points X, P (m, 3), m >= 3."""
    xc, pc = X.mean(axis=0), P.mean(axis=0)
    Uh, _, Vt = np.linalg.svd((X - xc).T @ (P - pc))
    d = np.sign(np.linalg.det(Vt.T @ Uh.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ Uh.T
    return R, pc - R @ xc


_BLAS: list[Any] | None = None


@contextlib.contextmanager
def single_thread_blas() -> Iterator[None]:
    """BLAS on one thread meanwhile. The condensed QP's products (N·2n × N·nv) cross OpenBLAS's threshold for
    threads between horizons 10 and 20; on a loaded machine its threads then cost 10–70× the product itself
    (issue 14's jump). A few µs per step (threadpoolctl's handles, found once)."""
    global _BLAS
    if _BLAS is None:
        try:
            from threadpoolctl import ThreadpoolController

            _BLAS = [lc for lc in ThreadpoolController().lib_controllers if lc.user_api == "blas"]
        except Exception:  # noqa: BLE001 (no threadpoolctl, or a library it cannot drive: leave BLAS as it is)
            _BLAS = []
    saved = [lc.get_num_threads() for lc in _BLAS]
    for lc in _BLAS:
        lc.set_num_threads(1)
    try:
        yield
    finally:
        for lc, n in zip(_BLAS, saved, strict=True):
            lc.set_num_threads(n)


def _velocity_labels(robot: Robot) -> list[str]:
    """One label per velocity component: the joint names of an arm, vx … wz for the free camera."""
    if robot.is_free:
        return ["vx", "vy", "vz", "wx", "wy", "wz"]
    names = list(robot.joint_names())
    return names if len(names) == robot.nv else [f"v{j}" for j in range(robot.nv)]
