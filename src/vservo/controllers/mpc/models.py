"""Prediction models of the MPC: each owns its parameters, stage function, condensing and graph.

Over inputs ``U = (u_0 … u_{N-1})`` held for ``Tp`` each, a model predicts the normalised features
``s_1 … s_N`` and every stage constraint row ``g_k = g(q_k, u_{k-1}, s_k, Z_k)``:

- :class:`ArmGlobal`: the target points in the world frame (rebuilt each step from the measured
  features and depths), seen from ``oMc(q_k)`` through the arm's CasADi kinematics,
  ``q_{k+1} = q_k + Tp u_k``; full perspective projection.
- :class:`FreeGlobal`: the points in the camera frame moved by the exact SE(3) exponential of each
  twist ``Tp u_k``; full perspective projection.
- ``local_model.Local``: the interaction matrix (and camera Jacobian) of the step frozen over the
  horizon, ``s_{k+1} = s_k + Tp L J u_k``, ``Z_{k+1} = Z_k + Tp Ż(u_k)``.

Each gives :meth:`~PredictionModel.params` (a step's parameter vector), :meth:`~PredictionModel.build`
then :meth:`~PredictionModel.evaluate` (compiled per-stage functions condensed into the horizon's
Jacobians, for the SQP; ``linearise``: the same in stage form) and ``horizon_mx`` (an MX graph, for nlpsol).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar, NamedTuple, cast

import casadi as cs
import numpy as np
import pinocchio as pin

from ...casadi_kinematics import camera_pose_expr, project_points, se3_exp
from ...mpc_codegen import BufferedCall, CompiledFunction, load_or_compile, structure_key
from ...robots import ArmCamera, Robot
from ...state import ServoState
from .rows import BIG, StageRows
from .task_map import TaskMap

__all__ = ["BIG", "ArmGlobal", "FreeGlobal", "Linearisation", "Prediction", "PredictionModel", "StageRows"]


class Prediction(NamedTuple):
    """The horizon at inputs U: task features (N, ns), their Jacobian (ns N, nv N), stage rows (mN,) and theirs
    (ns = 2n for the points task)."""

    xy: np.ndarray
    Jx: np.ndarray
    g: np.ndarray
    Jg: np.ndarray


class Linearisation(NamedTuple):
    """The horizon in stage form at inputs U: states x_(k+1) = x_k + δ with δx_(k+1) = A_k δx_k + B_k δu_k
    (A_k None: the identity), features xy_k + Cx_k δx_(k+1), stage rows g_k + Cg_k δx_(k+1) + Dg_k δu_k."""

    xy: np.ndarray  # (N, ns): the task features
    g: np.ndarray  # (N m,)
    A: np.ndarray | None  # (N, nx, nx)
    B: np.ndarray  # (N, nx, nv)
    Cx: np.ndarray  # (N, ns, nx)
    Cg: np.ndarray  # (N, m, nx)
    Dg: np.ndarray  # (N, m, nv)


class PredictionModel(ABC):
    """One prediction model over a horizon of N stages of ``Tp`` seconds (module docstring)."""

    #: "global" | "local": the controller's ``model`` parameter
    kind: ClassVar[str]

    def __init__(self, robot: Robot, rows: StageRows, horizon: int, Tp: float, dt: float) -> None:
        self.robot, self.rows = robot, rows
        self.n, self.N, self.nq, self.nv, self.m = rows.n, horizon, robot.nq, robot.nv, rows.m
        self.Tp, self.dt = Tp, dt
        self.mask = np.tril(np.ones((horizon, horizon)))  # stage k depends on u_0 … u_k (state k+1)
        self.compiled: CompiledFunction | None = None
        self._caller: BufferedCall | None = None
        self._first_rows: np.ndarray | None = None
        #: (m,) the stage rows at the current configuration, from the last linearise() that evaluates
        #: first_period_rows (None otherwise): the first period's velocity damper starts from them
        self.g_now: np.ndarray | None = None
        #: the task features the cost tracks, from the predicted points (None: the points themselves)
        self.task: TaskMap | None = None

    @property
    def ns(self) -> int:
        """Number of task features per stage (2n for points and polar, 4 for moments)."""
        return 2 * self.n if self.task is None else self.task.size

    def _task(self, xy: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The stages' task features and their Jacobian from the points ``xy`` (N, 2n) and theirs ``J`` (N, 2n, k)."""
        return (xy, J) if self.task is None else self.task.chain(xy, J)

    @property
    @abstractmethod
    def n_model_params(self) -> int:
        """Length of :meth:`model_params` (the head of :meth:`params`)."""

    @property
    def n_params(self) -> int:
        """Length of :meth:`params`: the model's own, then the stage parameters (N, nc) stage by stage."""
        return self.n_model_params + self.N * self.rows.nc

    def params(self, state: ServoState, history: np.ndarray | None = None, stage: np.ndarray | None = None
               ) -> np.ndarray:
        """The numeric parameter vector of this step: :meth:`model_params`, then the constraints' stage
        parameters ``stage`` (N, nc) (None: :meth:`StageRows.stage_values` without the rate rows)."""
        C = self.rows.stage_values(self.N) if stage is None else np.asarray(stage, dtype=float)
        if C.shape != (self.N, self.rows.nc):
            raise ValueError(f"stage parameters: expected shape {(self.N, self.rows.nc)}, got {C.shape}")
        return np.concatenate([self.model_params(state, history), C.ravel()])

    def stage_params(self, P: np.ndarray) -> np.ndarray:
        """The stage parameters (N, nc) of a parameter vector."""
        return P[self.n_model_params:].reshape(self.N, self.rows.nc)

    def _stage_params_mx(self, P: cs.MX) -> cs.MX:
        """The stage parameters (nc, N) of a symbolic parameter vector, one column per stage."""
        return cs.reshape(P[self.n_model_params:], self.rows.nc, self.N)

    @abstractmethod
    def model_params(self, state: ServoState, history: np.ndarray | None = None) -> np.ndarray:
        """The model's numeric parameters of this step.

        ``history`` (d, nv): the commands sent since the image of ``state`` was taken, oldest first, each
        held for one control period ``dt`` (latency compensation: the prediction starts from the robot's
        state now, the measurement being d periods old; ``state.q`` is current, as joint encoders are).
        """

    @abstractmethod
    def features(self, P: np.ndarray) -> np.ndarray:
        """The features (2n,) the model sees now, at parameters P (the start of the prediction)."""

    @abstractmethod
    def build(self, compile: bool) -> CompiledFunction:
        """Compile (or load from the cache) the per-stage functions :meth:`evaluate` calls.

        Only per-stage functions are compiled, mapped or accumulated over the horizon, never the
        whole horizon's Jacobian: that keeps the generated code, and the compile time, small."""

    @abstractmethod
    def evaluate(self, U: np.ndarray, P: np.ndarray) -> Prediction:
        """The horizon and its Jacobians at inputs U (N, nv), parameters P (after :meth:`build`)."""

    def evaluate_blocks(self, U: np.ndarray, P: np.ndarray) -> tuple[Prediction, np.ndarray | None]:
        """:meth:`evaluate`, and ``Js`` (N, 2n, nv) when the model has that structure: block (k, j) of ``Jx`` is
        ``Js[k]`` for every j <= k (zero above), so the Gauss–Newton Hessian costs O(N) products instead of
        O(N³) (``sqp.gauss_newton``); None otherwise."""
        return self.evaluate(U, P), None

    def linearise(self, U: np.ndarray, P: np.ndarray) -> Linearisation:
        """The horizon in stage form (for a structure-exploiting QP); the global models give it."""
        raise NotImplementedError(f"the {self.kind} model has no stage form")

    def linearise_size(self) -> int:
        """The state dimension nx of :meth:`linearise` (q for an arm, the 3n points for the free camera)."""
        raise NotImplementedError(f"the {self.kind} model has no stage form")

    @abstractmethod
    def horizon_mx(self, U: cs.MX, P: cs.MX) -> tuple[cs.MX, cs.MX]:
        """Predicted features (2n, N) and stage rows (m, N) as an MX graph over one stage's function."""

    def structure_parts(self) -> dict[str, Any]:
        """What the generated code depends on, for the compile cache's key."""
        return {"n": self.n, "N": self.N, "nq": self.nq, "nv": self.nv, "model": self.kind,
                "free": self.robot.is_free, "Tp": self.Tp, "cons": [c.name for c in self.rows.stage_cons],
                "m": self.m}

    def _call(self, *args: np.ndarray) -> list[np.ndarray]:
        """The compiled function on numpy arguments (each the transpose of its CasADi shape; outputs alike)."""
        assert self.compiled is not None, "call build() first"
        if self._caller is None or self._caller.f is not self.compiled.function:
            self._caller = BufferedCall(self.compiled.function)
        return self._caller(*args)

    @property
    def first_period_rows(self) -> np.ndarray:
        """(m,) the stage rows evaluated, at stage 1, at the end of the first control period instead of the first
        stage's (the image rows, soft, under move blocking: Tp > dt). Only that period of the plan is executed;
        checked at the block's end alone, a camera path that bends within the block passed the bound in the
        periods executed while every plan met it at the block's end (9 mm of retreat on the standard suite's
        panda-rotz at the 1 s look-ahead; 0.5-1.8 px of image margin on the constrained suite's free-camera turns).
        The joint rows, linear in q along a block, stay at its end."""
        if self._first_rows is None:
            soft = self.rows.slack_col >= 0
            self._first_rows = soft if self.Tp > self.dt * (1 + 1e-9) else np.zeros(self.m, dtype=bool)
        return self._first_rows

    def _cumsum_matrix(self) -> cs.DM:
        """(U @ acc)[:, k] = Σ_{j<=k} u_j, structurally sparse."""
        return cs.sparsify(cs.DM(np.triu(np.ones((self.N, self.N)))))


class ArmGlobal(PredictionModel):
    """Arm, global model: world points seen from the predicted configurations (module docstring)."""

    kind = "global"

    def linearise_size(self) -> int:
        return self.nq

    @property
    def n_model_params(self) -> int:
        return self.nq + 3 * self.n

    def model_params(self, state: ServoState, history: np.ndarray | None = None) -> np.ndarray:
        Pc = np.column_stack([state.xy * state.depth[:, None], state.depth])  # (n, 3) in the camera frame
        oMc = state.oMc
        if history is not None and history.size:  # the camera where the image was taken
            oMc = self.robot.camera_pose(state.q - self.dt * history.sum(axis=0))
        Pw = Pc @ oMc.rotation.T + oMc.translation  # the same points in the world frame
        return np.concatenate([state.q, Pw.ravel()])

    def features(self, P: np.ndarray) -> np.ndarray:
        oMc = self.robot.camera_pose(P[:self.nq])
        Pc = (P[self.nq:self.n_model_params].reshape(self.n, 3) - oMc.translation) @ oMc.rotation
        return (Pc[:, :2] / Pc[:, 2:3]).ravel()

    def rows_q(self, q: cs.SX) -> cs.SX:
        """What the stage rows read as the robot's configuration at the model's configuration q."""
        return q

    def observe(self, q: cs.SX, Pw: cs.SX) -> tuple[cs.SX, cs.SX]:
        """Features and depths at configuration q of world points Pw (3n, 1)."""
        robot = self.robot
        assert isinstance(robot, ArmCamera)
        # an SX q gives SX expressions (camera_pose_expr's union covers MX and numeric q too)
        R, p = cast(tuple[cs.SX, cs.SX], camera_pose_expr(robot.model, robot.frame_id, None, q))
        return project_points(in_frame(R, p, Pw, self.n))

    def build(self, compile: bool) -> CompiledFunction:
        # Per stage: q_k enters linearly in U (q_k = q_0 + Tp Σ u_j), so the Jacobians wrt q_k and
        # u_{k-1} of one stage suffice; the map evaluates all stages in one call, numpy condenses.
        n, N, nq, nv = self.n, self.N, self.nq, self.nv
        q, u, Pw = cs.SX.sym("q", nq), cs.SX.sym("u", nv), cs.SX.sym("Pw", 3 * n)
        c = cs.SX.sym("c", self.rows.nc)
        xy, Z = self.observe(q, Pw)
        g = self.rows.stage(self.rows_q(q), u, xy, Z, c)
        base = cs.Function("mpc_stage", [q, u, Pw, c], [xy, g])
        key = structure_key({**self.structure_parts(), "form": "stage", "f": base.serialize()})

        def builder() -> cs.Function:
            outs = [xy, g, cs.jacobian(xy, q), cs.jacobian(g, q), cs.jacobian(g, u)]
            f = cs.Function("mpc_stage_jac", [q, u, Pw, c], [cs.densify(o) for o in outs])
            fm = f.map(N, "serial")
            Q, Us, Pm = cs.MX.sym("Q", nq, N), cs.MX.sym("U", nv, N), cs.MX.sym("Pw", 3 * n)
            Cs = cs.MX.sym("C", self.rows.nc, N)
            return cs.Function("mpc_stage_map", [Q, Us, Pm, Cs], _outputs(fm(Q, Us, cs.repmat(Pm, 1, N), Cs)))

        self.compiled = load_or_compile("mpc_stage_map", key, builder, compile=compile)
        return self.compiled

    def linearise(self, U: np.ndarray, P: np.ndarray) -> Linearisation:
        n, N, nq, nv, m = self.n, self.N, self.nq, self.nv, self.m
        Q = P[:nq][None, :] + self.Tp * np.cumsum(U, axis=0)  # q_1 … q_N
        out = self._call(Q, U, P[nq:self.n_model_params], self.stage_params(P))
        xy = out[0]  # (N, 2n)
        g = out[1].reshape(-1)  # (N m,)
        Jxq = out[2].T.reshape(2 * n, N, nq).transpose(1, 0, 2)  # (N, 2n, nq)
        Jgq = out[3].T.reshape(m, N, nq).transpose(1, 0, 2)
        Jgu = out[4].T.reshape(m, N, nv).transpose(1, 0, 2)
        sel = self.first_period_rows
        if sel.any():  # those rows of stage 1 at the end of the executed period: q_0 + dt u_0
            Q1 = Q.copy()
            Q1[0] = P[:nq] + self.dt * U[0]
            if N > 1:  # the same call gives those rows now, at q_0 (they depend on q only: image rows)
                Q1[1] = P[:nq]
            o1 = self._call(Q1, U, P[nq:self.n_model_params], self.stage_params(P))
            self.g_now = o1[1][1].copy() if N > 1 else None
            g = g.copy()
            g[:m][sel] = o1[1][0, sel]  # stage 1's rows are the first m of g
            Jgq[0, sel] = (self.dt / self.Tp) * o1[3].T.reshape(m, N, nq).transpose(1, 0, 2)[0, sel]
            Jgu[0, sel] = o1[4].T.reshape(m, N, nv).transpose(1, 0, 2)[0, sel]
        B = np.broadcast_to(self.Tp * np.eye(nq, nv), (N, nq, nv))
        xy, Jxq = self._task(xy, Jxq)
        return Linearisation(xy, g, None, B, Jxq, Jgq, Jgu)

    def evaluate(self, U: np.ndarray, P: np.ndarray) -> Prediction:
        return self.evaluate_blocks(U, P)[0]

    def evaluate_blocks(self, U: np.ndarray, P: np.ndarray) -> tuple[Prediction, np.ndarray | None]:
        N, nv, m = self.N, self.nv, self.m
        xy, g, _, _, Jxq, Jgq, Jgu = self.linearise(U, P)
        mask = self.mask[:, None, :, None]
        Js = self.Tp * Jxq  # (N, ns, nq = nv): q_k moves by Tp with each earlier input
        Jx = (Js[:, :, None, :] * mask).reshape(N * self.ns, N * nv)
        Jg4 = self.Tp * Jgq[:, :, None, :] * mask
        idx = np.arange(N)
        Jg4[idx, :, idx, :] += Jgu
        return Prediction(xy, Jx, g, Jg4.reshape(N * m, N * nv)), Js

    def horizon_mx(self, U: cs.MX, P: cs.MX) -> tuple[cs.MX, cs.MX]:
        n, N, nq, nv = self.n, self.N, self.nq, self.nv
        q, u, Pw = cs.SX.sym("q", nq), cs.SX.sym("u", nv), cs.SX.sym("Pw", 3 * n)
        c = cs.SX.sym("c", self.rows.nc)
        xy, Z = self.observe(q, Pw)
        F = cs.Function("mpc_nlp_stage", [q, u, Pw, c], [xy, self.rows.stage(self.rows_q(q), u, xy, Z, c)])
        Q = cs.repmat(P[:nq], 1, N) + self.Tp * (U @ self._cumsum_matrix())  # q_1 … q_N
        xs, gs = F.map(N)(Q, U, cs.repmat(P[nq:self.n_model_params], 1, N), self._stage_params_mx(P))
        return xs, gs


class FreeGlobal(PredictionModel):
    """Free camera, global model: the points moved by the SE(3) exponential of each twist."""

    kind = "global"

    def linearise_size(self) -> int:
        return 3 * self.n

    @property
    def n_model_params(self) -> int:
        return 3 * self.n

    def model_params(self, state: ServoState, history: np.ndarray | None = None) -> np.ndarray:
        return points_now(state, history, self.dt).ravel()

    def features(self, P: np.ndarray) -> np.ndarray:
        Pc = P[:3 * self.n].reshape(self.n, 3)
        return (Pc[:, :2] / Pc[:, 2:3]).ravel()

    def _step(self) -> tuple[cs.SX, cs.SX, cs.SX]:
        """Symbols (P_k, u_k) and the next points P_{k+1} (3n, 1)."""
        n = self.n
        Pk, u = cs.SX.sym("P", 3 * n), cs.SX.sym("u", self.nv)
        R, t = se3_exp(self.Tp * u[:3], self.Tp * u[3:])
        return Pk, u, cs.vec(in_frame(R, t, Pk, n))

    def build(self, compile: bool) -> CompiledFunction:
        # The points' recursion P_(k+1) = f(P_k, u_k) per stage with its Jacobians, accumulated over
        # the horizon in one call (mapaccum); numpy chains the sensitivities.
        n, N = self.n, self.N
        Pk, u, Pn = self._step()
        Pn_s = cs.SX.sym("Pn", 3 * n)
        c = cs.SX.sym("c", self.rows.nc)
        xy, Z = project_points(cs.reshape(Pn_s, 3, n))
        g = self.rows.stage(cs.SX.zeros(self.nq), u, xy, Z, c)
        obs = cs.Function("obs", [Pn_s, u, c], [xy, g, cs.jacobian(xy, Pn_s), cs.jacobian(g, Pn_s),
                                                cs.jacobian(g, u)])
        o = obs(Pn, u, c)
        base = cs.Function("mpc_free_stage", [Pk, u, c], [Pn, o[0], o[1]])
        key = structure_key({**self.structure_parts(), "form": "accum", "f": base.serialize()})

        def builder() -> cs.Function:
            outs = [Pn, o[0], o[1], cs.jacobian(Pn, Pk), cs.jacobian(Pn, u), o[2], o[3], o[4]]
            f = cs.Function("mpc_free_jac", [Pk, u, c], [cs.densify(e) for e in outs])
            fa = f.mapaccum("mpc_free_acc", N)
            P0, Us = cs.MX.sym("P0", 3 * n), cs.MX.sym("U", self.nv, N)
            Cs = cs.MX.sym("C", self.rows.nc, N)
            return cs.Function("mpc_free_acc_h", [Us, P0, Cs], _outputs(fa(P0, Us, Cs)))

        self.compiled = load_or_compile("mpc_free_acc_h", key, builder, compile=compile)
        if self.first_period_rows.any():  # stage 1's image rows after one control period (first_period_rows)
            R1, t1 = se3_exp(self.dt * u[:3], self.dt * u[3:])
            xy1, Z1 = project_points(in_frame(R1, t1, Pk, n))
            g1 = self.rows.stage(cs.SX.zeros(self.nq), u, xy1, Z1, c)
            self._first = cs.Function("mpc_free_first", [Pk, u, c], [g1, cs.jacobian(g1, u)])
        return self.compiled

    def linearise(self, U: np.ndarray, P: np.ndarray) -> Linearisation:
        n, N, nv, m = self.n, self.N, self.nv, self.m
        out = self._call(U, P[:self.n_model_params], self.stage_params(P))
        n3 = 3 * n
        xy = out[1]
        g = out[2].reshape(-1)
        A = out[3].T.reshape(n3, N, n3).transpose(1, 0, 2)
        Bm = out[4].T.reshape(n3, N, nv).transpose(1, 0, 2)
        Cx = out[5].T.reshape(2 * n, N, n3).transpose(1, 0, 2)
        Cg = out[6].T.reshape(m, N, n3).transpose(1, 0, 2)
        Dg = out[7].T.reshape(m, N, nv).transpose(1, 0, 2)
        sel = self.first_period_rows
        if sel.any():  # those rows depend on u_0 alone (the points now are a parameter): all in Dg
            P0, c0 = P[:self.n_model_params], self.stage_params(P)[0]
            g1, J1 = self._first(P0, U[0], c0)
            now, _ = self._first(P0, np.zeros(nv), c0)  # at the points now: the first period's damper
            self.g_now = np.asarray(now, dtype=float).reshape(-1)
            g = g.copy()
            g[:m][sel] = np.asarray(g1, dtype=float).reshape(-1)[sel]
            Cg, Dg = Cg.copy(), Dg.copy()
            Cg[0, sel] = 0.0
            Dg[0, sel] = np.asarray(J1, dtype=float)[sel]
        xy, Cx = self._task(xy, Cx)
        return Linearisation(xy, g, A, Bm, Cx, Cg, Dg)

    def evaluate(self, U: np.ndarray, P: np.ndarray) -> Prediction:
        n, N, nv, m = self.n, self.N, self.nv, self.m
        n3 = 3 * n
        xy, g, A, Bm, Cx, Cg, Dg = self.linearise(U, P)
        assert A is not None
        Sens = np.zeros((n3, N * nv))  # d P_(k+1) / d U
        ns = self.ns
        Jx = np.zeros((N * ns, N * nv))
        Jg = np.zeros((N * m, N * nv))
        for k in range(N):
            Sens = A[k] @ Sens
            Sens[:, k * nv:(k + 1) * nv] += Bm[k]
            Jx[k * ns:(k + 1) * ns] = Cx[k] @ Sens
            Jg[k * m:(k + 1) * m] = Cg[k] @ Sens
            Jg[k * m:(k + 1) * m, k * nv:(k + 1) * nv] += Dg[k]
        return Prediction(xy, Jx, g, Jg)

    def horizon_mx(self, U: cs.MX, P: cs.MX) -> tuple[cs.MX, cs.MX]:
        Pk, u, Pn = self._step()
        c = cs.SX.sym("c", self.rows.nc)
        xy, Z = project_points(cs.reshape(Pn, 3, self.n))
        F = cs.Function("mpc_nlp_step", [Pk, u, c], [Pn, xy, self.rows.stage(cs.SX.zeros(self.nq), u, xy, Z, c)])
        _, xs, gs = F.mapaccum(self.N)(P[:self.n_model_params], U, self._stage_params_mx(P))
        return xs, gs


def in_frame(R: cs.SX, t: cs.SX, P: cs.SX, n: int) -> cs.SX:
    """The points ``P`` (3n, 1), point by point, expressed in the frame of rotation R and origin t: (3, n)."""
    return R.T @ (cs.reshape(P, 3, n) - cs.repmat(t, 1, n))


def points_now(state: ServoState, history: np.ndarray | None, dt: float) -> np.ndarray:
    """The free camera's target points (n, 3) in its frame now: those of the image moved by the twists
    ``history`` (d, 6) sent since it was taken, each held for ``dt`` (latency compensation)."""
    Pc = np.column_stack([state.xy * state.depth[:, None], state.depth])
    for u in history if history is not None else ():
        M = pin.exp6(pin.Motion(dt * np.asarray(u, dtype=float)))
        Pc = (Pc - M.translation) @ M.rotation
    return Pc


def _outputs(res: Any) -> Sequence[cs.MX]:
    """The outputs of a multi-output Function called on MX arguments (a tuple; the stubs say one MX)."""
    return cast(Sequence[cs.MX], res)
