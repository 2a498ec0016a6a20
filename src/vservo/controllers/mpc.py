"""Model predictive visual servoing: predicted image trajectories under the QP's constraint objects.

Each control step solves, over the inputs ``U = (u_0 … u_{N-1})`` held over prediction periods of
``Tp = period_steps·dt`` (q̇ for an arm, the camera twist for the free camera)::

    minimise  Σ_{k=1}^{N-1} Tp‖s_k − s*‖² + w_T‖s_N − s*‖² + Σ_{k=0}^{N-1} Tp·r‖u_k‖²
    s.t.      every constraint of vservo.constraints at every stage k = 1 … N
              (``expr(q_k, u_{k-1}, {"xy": s_k, "depth": Z_k})``), the velocity boxes on every u_k

with ``s`` the normalised features. Prediction models (``model``):

- ``global``: the target points in the camera frame are rebuilt each step from the measured
  features and the controller's depths, ``P_c0 = Z (x, y, 1)``; an arm moves them through its CasADi
  kinematics (``c0Mck = oMc(q_0)⁻¹ oMc(q_k)``, ``q_{k+1} = q_k + Tp u_k``), the free camera
  through the exact SE(3) exponential of the twist; then the full perspective projection.
- ``local``: the interaction matrix (and the camera Jacobian) of the current step frozen over the
  horizon: ``s_{k+1} = s_k + Tp L J u_k``, ``Z_{k+1} = Z_k + Tp Ż(u_k)``.

Weights (LQR-consistent, so that ``gain`` keeps its meaning of a rate in 1/s): the error costs
``Tp`` per stage, the terminal weight ``w_T = terminal_weight / gain`` is the cost-to-go of an
error decaying at ``gain``, and the input weight ``r = input_weight·σ²/gain²``, with σ the smallest
leading singular value of the current ``L J`` (floored at 1e-3 of the largest); without constraints
that error mode then decays at about ``gain`` and stiffer modes faster, so ``mpc`` converges sooner
than the classic laws at the same ``gain`` (raise ``input_weight`` to slow it down).

Solvers (``solver``):

- ``sqp`` (default): a Gauss–Newton SQP written here. CasADi builds the prediction and every
  constraint row with their Jacobians, generated as C and compiled (``vservo.mpc_codegen``, cached
  on disk by the problem's structure); each iteration is one small dense QP (``qp_solver``: DAQP by
  default). ``rti = true`` makes one iteration per control step from the shifted previous solution
  (real-time iteration, as acados does); otherwise it iterates to convergence (``max_iter``, ``tol``).
- ``ipopt`` and ``sqpmethod`` (CasADi's own SQP with a conic backend ``qp_solver``: qpOASES by
  default, OSQP, DAQP or qrqp): CasADi's ``nlpsol`` on the same NLP, from the shifted solution
  (sqpmethod also from the shifted multipliers; ipopt starts cold, its warm starts did not pay).
  The cost is multiplied by a per-step factor that gives its Hessian a unit mean diagonal on the
  frozen model (in normalised image units it is O(1e-3): absolute tolerances and an identity
  initial Hessian would be meaningless), and both solvers get the Gauss–Newton Hessian of the
  residuals as ``hess_lag`` (the exact Hessian is indefinite away from the optimum and needs the
  kinematics' second derivatives). Their functions (cost and rows with derivatives, the Hessian)
  are MX graphs over one stage's SX function, compiled and cached like the ``sqp`` path's. When the
  iteration limit is hit (or the step vanishes), the last iterate is used only if it is finite,
  within every bound and lowers the cost of the warm start (``StepInfo.extra["inexact"]``).

Feasibility as for ``qp``: the hard problem first; when it is infeasible, the soft constraints
(visibility, retreat) get one slack each over the whole horizon (``unit·s``, penalty
``slack_weight·(s² + s)``) and ``StepInfo.relaxed`` records by how much each row is exceeded. (The
nlpsol paths keep two NLPs, without and with the slacks; after a step that needed slack the soft
one goes first, since its ℓ1 penalty is exact and an NLP solver is slow to prove infeasibility.) A
failure of the solver commands zero velocity with ``StepInfo(failed=True)``; nothing raises.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import casadi as cs
import numpy as np

from ..casadi_kinematics import camera_pose_expr
from ..constraints import Constraint, constraints_for, image_jacobian
from ..errors import ParameterError
from ..mpc_codegen import CompiledFunction, load_or_compile, structure_key
from ..robots import ArmCamera
from ..state import ServoState
from . import register
from .base import Controller, Param, StepInfo

BIG = 1e20  # stands for an infinite bound in the QP (some backends reject inf)
SQP_QP_SOLVERS = ("daqp", "osqp", "proxqp", "clarabel")
# sqpmethod's conic backends for the condensed (dense) QP; hpipm is absent: CasADi's interface takes only
# QPs with an optimal-control (multiple-shooting) structure.
SQPMETHOD_QP_SOLVERS = ("qpoases", "osqp", "daqp", "qrqp")


# ------------------------------------------------------------------------------------------------ prediction
def _se3_exp(v: cs.SX, w: cs.SX) -> tuple[cs.SX, cs.SX]:
    """(R, t) of exp6((v, w)): Rodrigues, with Taylor series of the coefficients near zero."""
    th2 = cs.dot(w, w)
    small = th2 < 1e-6
    # Derivatives flow through both branches of if_else: evaluate the closed forms at a safe angle
    # when the series is the one used, or their gradients at w = 0 are NaN.
    th2s = cs.if_else(small, 1.0, th2)
    th = cs.sqrt(th2s)
    a = cs.if_else(small, 1 - th2 / 6 + th2 * th2 / 120, cs.sin(th) / th)
    b = cs.if_else(small, 0.5 - th2 / 24 + th2 * th2 / 720, (1 - cs.cos(th)) / th2s)
    c = cs.if_else(small, 1.0 / 6 - th2 / 120 + th2 * th2 / 5040, (th - cs.sin(th)) / (th2s * th))
    W = cs.skew(w)
    W2 = W @ W
    R = cs.SX.eye(3) + a * W + b * W2
    V = cs.SX.eye(3) + b * W + c * W2
    return R, V @ v


def _project(P: cs.SX) -> tuple[cs.SX, cs.SX]:
    """Points (3, n) in the camera frame -> stacked normalised features (2n, 1) and depths (n, 1)."""
    Z = P[2, :]
    xy = cs.vertcat(P[0, :] / Z, P[1, :] / Z)  # (2, n): column i = (x_i, y_i)
    return cs.vec(xy), Z.T


class _Structure:
    """The symbolic MPC of one problem: parameters, predicted features, stage constraint rows."""

    def __init__(self, ctrl: MPC) -> None:
        self.ctrl = ctrl
        robot = ctrl.robot
        self.n = ctrl.ctx.n
        self.N = ctrl.params["horizon"]
        self.nv, self.nq = robot.nv, robot.nq
        self.free = robot.is_free
        self.model = ctrl.params["model"]
        if not self.free and self.nq != self.nv:
            raise ParameterError(ctrl.name, "model", f"the MPC predicts q_(k+1) = q_k + Tp u_k, which needs nq == nv; "
                                                     f"this arm has nq={self.nq}, nv={self.nv} (continuous or "
                                                     f"floating joints)")
        # Split the constraints: boxes on u alone become simple bounds; the rest are stage rows.
        self.stage_cons: list[Constraint] = []
        self.lb_u = np.full(self.nv, -BIG)
        self.ub_u = np.full(self.nv, BIG)
        self.box_cons: list[Constraint] = []
        q, u = cs.SX.sym("q", self.nq), cs.SX.sym("u", self.nv)
        xy, Z = cs.SX.sym("xy", 2 * self.n), cs.SX.sym("Z", self.n)
        for c in ctrl.constraints:
            g, lo, hi = c.expr(q, u, {"xy": xy, "depth": Z})
            if c.is_box and not cs.depends_on(g, cs.vertcat(q, xy, Z)):
                idx = np.asarray(c.index, dtype=int)
                self.lb_u[idx] = np.maximum(self.lb_u[idx], lo)
                self.ub_u[idx] = np.minimum(self.ub_u[idx], hi)
                self.box_cons.append(c)
                continue
            if self.free and cs.depends_on(g, q):
                raise ParameterError(ctrl.name, "constraints", f"constraint '{c.name}' reads q_k, which the free "
                                                               f"camera's MPC does not predict")
            self.stage_cons.append(c)
        names, lo_all, hi_all, soft_of, unit = [], [], [], [], []
        for j, c in enumerate(self.stage_cons):
            g, lo, hi = c.expr(q, u, {"xy": xy, "depth": Z})
            names += c.expr_names
            lo_all.append(np.asarray(lo, dtype=float))
            hi_all.append(np.asarray(hi, dtype=float))
            soft_of += [j if c.soft else -1] * int(g.numel())
            unit += [getattr(c, "slack_unit", 1.0)] * int(g.numel())
        self.m = len(names)
        self.row_names = names
        self.g_lo = np.clip(np.concatenate(lo_all) if lo_all else np.zeros(0), -BIG, BIG)
        self.g_hi = np.clip(np.concatenate(hi_all) if hi_all else np.zeros(0), -BIG, BIG)
        self.soft_of = np.asarray(soft_of, dtype=int)
        self.slack_unit = np.asarray(unit, dtype=float)
        self.soft_cons = [c for c in self.stage_cons if c.soft]
        # Map constraint index -> soft slack index.
        soft_index = {j: i for i, j in enumerate(j for j, c in enumerate(self.stage_cons) if c.soft)}
        self.slack_col = np.array([soft_index.get(j, -1) for j in self.soft_of], dtype=int)
        self.np_ = self._n_params()

    # -- parameters -------------------------------------------------------------------------------
    def _n_params(self) -> int:
        n, nq, nv = self.n, self.nq, self.nv
        if self.model == "global":
            return (0 if self.free else nq) + 3 * n
        return (0 if self.free else nq) + 2 * n + n + 2 * n * nv + n * nv

    def params(self, state: ServoState) -> np.ndarray:
        """The numeric parameter vector of this step (see ``_horizon``)."""
        xy, Z = state.xy, state.depth
        Pc = np.column_stack([xy * Z[:, None], Z])  # (n, 3) points in the current camera frame
        if self.model == "global":
            if self.free:
                return Pc.ravel()
            Pw = Pc @ state.oMc.rotation.T + state.oMc.translation  # the same points in the world frame
            return np.concatenate([state.q, Pw.ravel()])
        B = image_jacobian(state)  # (2n, nv)
        x, y = xy[:, 0], xy[:, 1]
        D6 = np.zeros((self.n, 6))  # Z' = -v_z - Z (w_x y - w_y x)
        D6[:, 2] = -1.0
        D6[:, 3] = -Z * y
        D6[:, 4] = Z * x
        D = D6 @ state.J
        head = [] if self.free else [state.q]
        return np.concatenate([*head, xy.ravel(), Z, B.ravel(order="F"), D.ravel(order="F")])

    # -- symbolic prediction ----------------------------------------------------------------------
    def stage(self, q: cs.SX, u: cs.SX, xy: cs.SX, Z: cs.SX) -> cs.SX:
        """Stacked stage rows g_k (m, 1) of every stage constraint."""
        gs = [c.expr(q, u, {"xy": xy, "depth": Z})[0] for c in self.stage_cons]
        return cs.vertcat(*gs) if gs else cs.SX(0, 1)

    def arm_stage_pred(self, q: cs.SX, Pw: cs.SX) -> tuple[cs.SX, cs.SX]:
        """Arm, global model: features and depths at configuration q of world points Pw (3n, 1)."""
        robot = self.ctrl.robot
        assert isinstance(robot, ArmCamera)
        R, p = camera_pose_expr(robot.model, robot.frame_id, None, q)
        P = R.T @ (cs.reshape(Pw, 3, self.n) - cs.repmat(p, 1, self.n))
        return _project(P)

    def horizon(self, U: cs.SX, P: cs.SX) -> tuple[cs.SX, cs.SX]:
        """Predicted features (2n, N) and stage rows (m, N) for inputs U (nv, N) and parameters P."""
        n, N, nq, nv = self.n, self.N, self.nq, self.nv
        Tp = self.ctrl.Tp
        xs, gs = [], []
        if self.model == "global" and not self.free:
            q = P[:nq]
            Pw = P[nq:]
            for k in range(N):
                q = q + Tp * U[:, k]
                xy, Z = self.arm_stage_pred(q, Pw)
                xs.append(xy)
                gs.append(self.stage(q, U[:, k], xy, Z))
        elif self.model == "global":
            Pc = cs.reshape(P, 3, n)
            dummy_q = cs.SX.zeros(nq)
            for k in range(N):
                R, t = _se3_exp(Tp * U[:3, k], Tp * U[3:, k])
                Pc = R.T @ (Pc - cs.repmat(t, 1, n))
                xy, Z = _project(Pc)
                xs.append(xy)
                gs.append(self.stage(dummy_q, U[:, k], xy, Z))
        else:
            o = 0 if self.free else nq
            q = cs.SX.zeros(nq) if self.free else P[:nq]
            xy = P[o:o + 2 * n]
            Z = P[o + 2 * n:o + 3 * n]
            B = cs.reshape(P[o + 3 * n:o + 3 * n + 2 * n * nv], 2 * n, nv)
            D = cs.reshape(P[o + 3 * n + 2 * n * nv:], n, nv)
            for k in range(N):
                if not self.free:
                    q = q + Tp * U[:, k]
                xy = xy + Tp * (B @ U[:, k])
                Z = Z + Tp * (D @ U[:, k])
                xs.append(xy)
                gs.append(self.stage(q, U[:, k], xy, Z))
        return cs.horzcat(*xs), cs.horzcat(*gs)

    # -- compiled evaluators ----------------------------------------------------------------------
    def structure_parts(self) -> dict[str, Any]:
        return {"n": self.n, "N": self.N, "nq": self.nq, "nv": self.nv, "model": self.model, "free": self.free,
                "Tp": self.ctrl.Tp, "cons": [c.name for c in self.stage_cons], "m": self.m}

    def build_evaluator(self, compile: bool) -> tuple[CompiledFunction, str]:
        """The compiled function of the SQP step and its form: "stage" (arm, global model: one stage's
        Jacobians mapped over the horizon), "accum" (free camera, global: a stage recursion) or
        "local" (the stage rows' Jacobians mapped; the frozen linear prediction is chained in numpy).

        Only per-stage functions are compiled, never the whole horizon's Jacobian: that keeps the
        generated code, and the compile time, small (under a second here)."""
        n, N, nq, nv = self.n, self.N, self.nq, self.nv
        if self.model == "global" and not self.free:
            # Per stage: q_k enters linearly in U (q_k = q_0 + Tp Σ u_j), so the Jacobians wrt q_k and
            # u_{k-1} of one stage suffice; the map evaluates all stages in one call, numpy condenses.
            q, u, Pw = cs.SX.sym("q", nq), cs.SX.sym("u", nv), cs.SX.sym("Pw", 3 * n)
            xy, Z = self.arm_stage_pred(q, Pw)
            g = self.stage(q, u, xy, Z)
            base = cs.Function("mpc_stage", [q, u, Pw], [xy, g])
            key = structure_key({**self.structure_parts(), "form": "stage", "f": base.serialize()})

            def builder() -> cs.Function:
                outs = [xy, g, cs.densify(cs.jacobian(xy, q)), cs.densify(cs.jacobian(g, q)),
                        cs.densify(cs.jacobian(g, u))]
                f = cs.Function("mpc_stage_jac", [q, u, Pw], [cs.densify(o) for o in outs])
                fm = f.map(N, "serial")
                Q, Us, Pm = cs.MX.sym("Q", nq, N), cs.MX.sym("U", nv, N), cs.MX.sym("Pw", 3 * n)
                return cs.Function("mpc_stage_map", [Q, Us, Pm], fm(Q, Us, cs.repmat(Pm, 1, N)))

            return load_or_compile("mpc_stage_map", key, builder, compile=compile), "stage"
        if self.model == "global":
            # Free camera: the points' recursion P_(k+1) = f(P_k, u_k) per stage with its Jacobians,
            # accumulated over the horizon in one call (mapaccum); numpy chains the sensitivities.
            Pk, u = cs.SX.sym("P", 3 * n), cs.SX.sym("u", nv)
            R, t = _se3_exp(self.ctrl.Tp * u[:3], self.ctrl.Tp * u[3:])
            Pn = cs.vec(R.T @ (cs.reshape(Pk, 3, n) - cs.repmat(t, 1, n)))
            Pn_s = cs.SX.sym("Pn", 3 * n)
            xy, Z = _project(cs.reshape(Pn_s, 3, n))
            g = self.stage(cs.SX.zeros(nq), u, xy, Z)
            obs = cs.Function("obs", [Pn_s, u], [xy, g, cs.jacobian(xy, Pn_s), cs.jacobian(g, Pn_s),
                                                 cs.jacobian(g, u)])
            o = obs(Pn, u)
            base = cs.Function("mpc_free_stage", [Pk, u], [Pn, o[0], o[1]])
            key = structure_key({**self.structure_parts(), "form": "accum", "f": base.serialize()})

            def builder_a() -> cs.Function:
                outs = [Pn, o[0], o[1], cs.jacobian(Pn, Pk), cs.jacobian(Pn, u), o[2], o[3], o[4]]
                f = cs.Function("mpc_free_jac", [Pk, u], [cs.densify(e) for e in outs])
                fa = f.mapaccum("mpc_free_acc", N)
                P0, Us = cs.MX.sym("P0", 3 * n), cs.MX.sym("U", nv, N)
                return cs.Function("mpc_free_acc_h", [Us, P0], fa(P0, Us))

            return load_or_compile("mpc_free_acc_h", key, builder_a, compile=compile), "accum"
        if self.model == "local":
            # Linear prediction: only the stage rows need CasADi (their Jacobians wrt q, u, xy, Z),
            # mapped over the horizon; numpy chains them with the frozen L J.
            q, u = cs.SX.sym("q", nq), cs.SX.sym("u", nv)
            xy, Z = cs.SX.sym("xy", 2 * n), cs.SX.sym("Z", n)
            g = self.stage(q, u, xy, Z)
            base = cs.Function("mpc_local_stage", [q, u, xy, Z], [g])
            key = structure_key({**self.structure_parts(), "form": "local", "f": base.serialize()})

            def builder_l() -> cs.Function:
                outs = [g, cs.jacobian(g, q), cs.jacobian(g, u), cs.jacobian(g, xy), cs.jacobian(g, Z)]
                f = cs.Function("mpc_local_jac", [q, u, xy, Z], [cs.densify(e) for e in outs])
                fm = f.map(N, "serial")
                ins = [cs.MX.sym(nm, d, N) for nm, d in (("Q", nq), ("U", nv), ("XY", 2 * n), ("Z", n))]
                return cs.Function("mpc_local_map", ins, fm(*ins))

            return load_or_compile("mpc_local_map", key, builder_l, compile=compile), "local"
        raise AssertionError(self.model)  # pragma: no cover (the Param choices are global | local)



# ------------------------------------------------------------------------------------------------ QP backends
def _qp_solve(backend: str, H: np.ndarray, f: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              lb: np.ndarray, ub: np.ndarray) -> np.ndarray | None:
    """min ½xᵀHx + fᵀx s.t. lo <= A x <= hi, lb <= x <= ub; None when infeasible or failed."""
    if backend == "daqp":
        import daqp

        bu = np.concatenate([ub, hi])
        bl = np.concatenate([lb, lo])
        x, _, flag, _ = daqp.solve(H, f, A, bu, bl, np.zeros(bu.size, dtype=np.int32))
        return np.asarray(x) if flag >= 1 else None
    import qpsolvers

    big = 1e19
    up, dn = hi < big, lo > -big
    G = np.vstack([A[up], -A[dn]])
    h = np.concatenate([hi[up], -lo[dn]])
    x = qpsolvers.solve_qp(H, f, G, h, lb=np.maximum(lb, -big), ub=np.minimum(ub, big), solver=backend)
    return None if x is None else np.asarray(x)


# ------------------------------------------------------------------------------------------------ nlpsol
NLP_TOL_PR = 1e-6  # primal feasibility of nlpsol solutions, in the rows' units (px, m, rad)
IPOPT_ITER_PER_SQP_ITER = 10  # ipopt's iteration budget per unit of max_iter (interior point takes more)
#: nlpsol statuses after which the last iterate may still be used (see MPC._usable)
INEXACT_OK = ("Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small")


def _horizon_mx(S: _Structure, U: cs.MX, P: cs.MX) -> tuple[cs.MX, cs.MX]:
    """``S.horizon`` as an MX graph over one stage's SX function, mapped over the stages (arm, local
    model) or accumulated (free camera, global): predicted features (2n, N), stage rows (m, N)."""
    n, N, nq, nv = S.n, S.N, S.nq, S.nv
    Tp = S.ctrl.Tp
    acc = cs.sparsify(cs.DM(np.triu(np.ones((N, N)))))  # (U @ acc)[:, k] = Σ_{j<=k} u_j (structurally)
    if S.model == "global" and not S.free:
        q, u, Pw = cs.SX.sym("q", nq), cs.SX.sym("u", nv), cs.SX.sym("Pw", 3 * n)
        xy, Z = S.arm_stage_pred(q, Pw)
        F = cs.Function("mpc_nlp_stage", [q, u, Pw], [xy, S.stage(q, u, xy, Z)])
        Q = cs.repmat(P[:nq], 1, N) + Tp * (U @ acc)  # q_1 … q_N
        xs, gs = F.map(N)(Q, U, cs.repmat(P[nq:], 1, N))
        return xs, gs
    if S.model == "global":
        Pk, u = cs.SX.sym("P", 3 * n), cs.SX.sym("u", nv)
        R, t = _se3_exp(Tp * u[:3], Tp * u[3:])
        Pn = cs.vec(R.T @ (cs.reshape(Pk, 3, n) - cs.repmat(t, 1, n)))
        xy, Z = _project(cs.reshape(Pn, 3, n))
        F = cs.Function("mpc_nlp_step", [Pk, u], [Pn, xy, S.stage(cs.SX.zeros(nq), u, xy, Z)])
        _, xs, gs = F.mapaccum(N)(P, U)
        return xs, gs
    o = 0 if S.free else nq
    xy0, Z0 = P[o:o + 2 * n], P[o + 2 * n:o + 3 * n]
    B = cs.reshape(P[o + 3 * n:o + 3 * n + 2 * n * nv], 2 * n, nv)
    D = cs.reshape(P[o + 3 * n + 2 * n * nv:], n, nv)
    cum = Tp * (U @ acc)
    xs = cs.repmat(xy0, 1, N) + B @ cum
    Zs = cs.repmat(Z0, 1, N) + D @ cum
    q, u, xy, Z = cs.SX.sym("q", nq), cs.SX.sym("u", nv), cs.SX.sym("xy", 2 * n), cs.SX.sym("Z", n)
    if S.free:
        F = cs.Function("mpc_nlp_local", [u, xy, Z], [S.stage(cs.SX.zeros(nq), u, xy, Z)])
        return xs, F.map(N)(U, xs, Zs)
    F = cs.Function("mpc_nlp_local", [q, u, xy, Z], [S.stage(q, u, xy, Z)])
    return xs, F.map(N)(cs.repmat(P[:nq], 1, N) + cum, U, xs, Zs)


def _conic_options(backend: str) -> dict[str, Any]:
    """Options of sqpmethod's QP backend: silent, and accurate enough for the SQP's tolerances."""
    if backend == "qpoases":
        # Stage-1 joint rows are parallel to the velocity boxes: without the hardened linear-independence
        # tests qpOASES divides by zero when both enter its working set (arms at their velocity limits).
        return {"printLevel": "none", "enableFullLITests": True, "error_on_fail": False}
    if backend == "osqp":
        # ADMM is slow to high accuracy here; polishing makes the solution exact once the active set is right.
        return {"osqp": {"verbose": False, "eps_abs": 1e-5, "eps_rel": 1e-5, "max_iter": 4000, "polish": True},
                "warm_start_primal": True, "warm_start_dual": True, "error_on_fail": False}
    if backend == "qrqp":
        return {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
    return {"error_on_fail": False}


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Discard what CasADi's plugins print (it goes through Python's sys.stdout)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


@contextlib.contextmanager
def _quiet_fd1() -> Iterator[None]:
    """Discard what C code prints to file descriptor 1 meanwhile (OSQP prints a polishing note with
    ``verbose`` off). Process-wide: another thread's output to fd 1 in this window is lost too."""
    import ctypes

    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        libc.fflush(None)  # what the C code buffered goes to /dev/null, not to the restored stdout
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)



# ------------------------------------------------------------------------------------------------ controller
@register
class MPC(Controller):
    """Predictive IBVS over a horizon, under the joint, velocity, visibility and retreat constraints."""

    name = "mpc"
    summary = "model predictive IBVS (CasADi, compiled Gauss-Newton SQP / RTI, or ipopt) under the qp constraints"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda, 1/s: sets the terminal and input weights (module docstring)", minimum=1e-6),
        "horizon": Param(10, "prediction horizon N (stages)", minimum=1),
        "period_steps": Param(1, "prediction period Tp as a multiple of the control period", minimum=1),
        "model": Param("global", "prediction model", ("global", "local")),
        "solver": Param("sqp", "sqp (compiled Gauss-Newton SQP), ipopt, or CasADi's sqpmethod",
                        ("sqp", "ipopt", "sqpmethod")),
        "qp_solver": Param("", "QP backend: sqp: daqp (default), osqp, proxqp, clarabel; sqpmethod: qpoases "
                               "(default), osqp, daqp, qrqp"),
        "rti": Param(False, "real-time iteration: one SQP iteration per control step (solver=sqp)"),
        "max_iter": Param(10, "SQP iterations per step when rti is false", minimum=1),
        "tol": Param(1e-6, "SQP stops when max |dU| < tol", minimum=0.0),
        "input_weight": Param(1.0, "scale of the input weight r (module docstring)", minimum=0.0),
        "terminal_weight": Param(1.0, "scale of the terminal weight w_T = terminal_weight / gain", minimum=0.0),
        "slack_weight": Param(1e6, "penalty on a soft constraint's slack (px, or mm for the retreat)", minimum=0.0),
        "compile": Param(True, "generate C code and compile it (cached); false: interpreted CasADi"),
        "active_tol": Param(1e-6, "a row is active when its bound is met within active_tol (1 + |bound|)",
                            minimum=0.0),
    }

    @classmethod
    def bench_variants(cls) -> dict[str, dict[str, Any]]:
        return {"mpc": {}, "mpc-rti": {"rti": True}}

    # -- set-up -----------------------------------------------------------------------------------
    def setup(self) -> None:
        p = self.params
        if p["rti"] and p["solver"] != "sqp":
            raise ParameterError(self.name, "rti", f"real-time iteration needs solver='sqp', got {p['solver']!r}")
        choices = SQP_QP_SOLVERS if p["solver"] == "sqp" else SQPMETHOD_QP_SOLVERS
        self.qp_backend = p["qp_solver"] or choices[0]
        if p["solver"] != "ipopt" and self.qp_backend not in choices:
            raise ParameterError(self.name, "qp_solver", f"with solver={p['solver']!r} expected one of "
                                                         f"{', '.join(choices)}, got {self.qp_backend!r}")
        if p["solver"] == "sqp" and self.qp_backend != "daqp":
            import qpsolvers

            if self.qp_backend not in qpsolvers.available_solvers:
                raise ParameterError(self.name, "qp_solver", f"backend {self.qp_backend!r} is not installed "
                                                             f"(available: {', '.join(qpsolvers.available_solvers)})")
        self.dt = self.ctx.dt
        self.Tp = self.dt * p["period_steps"]
        self.constraints = constraints_for(self.problem)
        self.S = _Structure(self)
        N, nv = self.S.N, self.S.nv
        self.U = np.zeros((N, nv))
        self.xy_star = self.ctx.s_star
        self.codegen: dict[str, Any] = {"status": "none", "compile_time_s": 0.0, "build_time_s": 0.0}
        t0 = time.perf_counter()
        if p["solver"] == "sqp":
            cf, self._form = self.S.build_evaluator(p["compile"])
            self._f = cf.function
            self.codegen = {"status": cf.status, "compile_time_s": cf.compile_time_s,
                            "build_time_s": cf.build_time_s, "key": cf.key, "path": str(cf.path or ""),
                            "message": cf.message}
            mask = np.tril(np.ones((N, N)))  # stage k depends on u_0 … u_k (state k+1)
            self._mask = mask
            self._lb = np.tile(self.S.lb_u, N)
            self._ub = np.tile(self.S.ub_u, N)
            self._glo = np.tile(self.S.g_lo, N)
            self._ghi = np.tile(self.S.g_hi, N)
            self._soft_rows = np.tile(self.S.slack_col, N)
            self._units = np.tile(self.S.slack_unit, N)
        else:
            self._build_nlp()
        self.codegen["setup_time_s"] = time.perf_counter() - t0

    # -- evaluation -------------------------------------------------------------------------------
    def _evaluate(self, U: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, ...]:
        """Predicted features (N, 2n), their Jacobian (2nN, nvN), stage rows (mN,), Jacobian (mN, nvN)."""
        S = self.S
        N, n, nv, m = S.N, S.n, S.nv, S.m
        if self._form == "accum":
            out = self._f(U.T, P)
            n3 = 3 * n
            xy = np.asarray(out[1]).T
            g = np.asarray(out[2]).T.reshape(-1)
            A = np.asarray(out[3]).reshape(n3, N, n3)
            Bm = np.asarray(out[4]).reshape(n3, N, nv)
            Cx = np.asarray(out[5]).reshape(2 * n, N, n3)
            Cg = np.asarray(out[6]).reshape(m, N, n3)
            Dg = np.asarray(out[7]).reshape(m, N, nv)
            Sens = np.zeros((n3, N * nv))  # d P_(k+1) / d U
            Jx = np.zeros((N * 2 * n, N * nv))
            Jg = np.zeros((N * m, N * nv))
            for k in range(N):
                Sens = A[:, k] @ Sens
                Sens[:, k * nv:(k + 1) * nv] += Bm[:, k]
                Jx[k * 2 * n:(k + 1) * 2 * n] = Cx[:, k] @ Sens
                Jg[k * m:(k + 1) * m] = Cg[:, k] @ Sens
                Jg[k * m:(k + 1) * m, k * nv:(k + 1) * nv] += Dg[:, k]
            return xy, Jx, g, Jg
        if self._form == "local":
            o = 0 if S.free else S.nq
            cum = self.Tp * np.cumsum(U, axis=0)  # (N, nv)
            xy0, Z0 = P[o:o + 2 * n], P[o + 2 * n:o + 3 * n]
            B = P[o + 3 * n:o + 3 * n + 2 * n * nv].reshape(nv, 2 * n).T
            D = P[o + 3 * n + 2 * n * nv:].reshape(nv, n).T
            xy = xy0[None, :] + cum @ B.T
            Zs = Z0[None, :] + cum @ D.T
            Q = np.zeros((N, S.nq)) if S.free else P[:S.nq][None, :] + cum
            out = self._f(Q.T, U.T, xy.T, Zs.T)
            g = np.asarray(out[0]).T.reshape(-1)
            Gq = np.asarray(out[1]).reshape(m, N, S.nq).transpose(1, 0, 2)
            Gu = np.asarray(out[2]).reshape(m, N, nv).transpose(1, 0, 2)
            Gx = np.asarray(out[3]).reshape(m, N, 2 * n).transpose(1, 0, 2)
            GZ = np.asarray(out[4]).reshape(m, N, n).transpose(1, 0, 2)
            Geff = self.Tp * (Gx @ B + GZ @ D + (0.0 if S.free else Gq))  # (N, m, nv)
            mask = self._mask[:, None, :, None]
            Jx = (self.Tp * np.broadcast_to(B, (N, 2 * n, nv))[:, :, None, :] * mask).reshape(N * 2 * n, N * nv)
            Jg4 = Geff[:, :, None, :] * mask
            idx = np.arange(N)
            Jg4[idx, :, idx, :] += Gu
            return xy, Jx, g, Jg4.reshape(N * m, N * nv)
        if self._form == "stage":
            nq = S.nq
            Q = P[:nq][None, :] + self.Tp * np.cumsum(U, axis=0)  # q_1 … q_N
            out = self._f(Q.T, U.T, P[nq:])
            xy = np.asarray(out[0]).T  # (N, 2n)
            g = np.asarray(out[1]).T.reshape(-1)  # (N m,)
            Jxq = np.asarray(out[2]).reshape(2 * n, N, nq).transpose(1, 0, 2)  # (N, 2n, nq)
            Jgq = np.asarray(out[3]).reshape(m, N, nq).transpose(1, 0, 2)
            Jgu = np.asarray(out[4]).reshape(m, N, nv).transpose(1, 0, 2)
            mask = self._mask[:, None, :, None]
            Jx = (self.Tp * Jxq[:, :, None, :] * mask).reshape(N * 2 * n, N * nv)
            Jg4 = self.Tp * Jgq[:, :, None, :] * mask
            idx = np.arange(N)
            Jg4[idx, :, idx, :] += Jgu
            return xy, Jx, g, Jg4.reshape(N * m, N * nv)
        raise AssertionError(self._form)  # pragma: no cover


    def _weights(self, state: ServoState) -> tuple[float, np.ndarray, float]:
        """(stage weight, terminal weight matrix (2n, 2n), input weight r) of this step.

        LQR of the frozen model e' = B u (B = L J) with costs |e|² and r|u|²: r = input_weight·σ²/gain²
        with σ the smallest of B's leading singular values (that mode then decays at ``gain``, stiffer
        ones faster), and the cost-to-go P = √r (B Bᵀ)^(-1/2) on the range of B (1/gain elsewhere).
        """
        p = self.params
        lam = p["gain"]
        B = image_jacobian(state)
        U_, sv, _ = np.linalg.svd(B, full_matrices=False)
        rank = min(B.shape[0], B.shape[1], 6)
        sv, U_ = sv[:rank], U_[:, :rank]
        sigma = max(float(sv[-1]), 1e-3 * float(sv[0]))
        r = p["input_weight"] * sigma * sigma / (lam * lam)
        inv = np.sqrt(r) / np.maximum(sv, sigma)
        P = (U_ * inv) @ U_.T + (np.eye(B.shape[0]) - U_ @ U_.T) / lam
        return self.Tp, p["terminal_weight"] * P, r * self.Tp

    def _shift(self) -> None:
        m = self.params["period_steps"]
        U = self.U
        if m == 1:
            U[:-1] = U[1:].copy()
        else:  # shift by one control period = 1/m of a stage
            a = 1.0 / m
            U[:-1] = (1 - a) * U[:-1] + a * U[1:]

    # -- one step ---------------------------------------------------------------------------------
    def compute(self, state: ServoState) -> np.ndarray:
        nv = self.S.nv
        try:
            self._shift()
            if self.params["solver"] == "sqp":
                info = self._solve_sqp(state)
            else:
                info = self._solve_nlp(state)
        except Exception as exc:  # noqa: BLE001 (a solver error becomes a failed step, never a crash)
            info = StepInfo(failed=True, message=f"mpc/{self.params['solver']}: {type(exc).__name__}: {exc}")
        u = self.U[0].copy()
        if info.failed or not np.all(np.isfinite(u)):
            if not info.failed:
                info = StepInfo(failed=True, message="mpc: non-finite solution")
            self.U[:] = 0.0
            u = np.zeros(nv)
        self.last_info = info
        return u

    def _solve_sqp(self, state: ServoState) -> StepInfo:
        p = self.params
        S = self.S
        P = S.params(state)
        w, PT, r = self._weights(state)
        n2 = 2 * S.n
        iters = 1 if p["rti"] else p["max_iter"]
        U = self.U
        nU = U.size
        soft_solve = False
        relaxed: dict[str, float] = {}
        it = 0
        for it in range(1, iters + 1):  # noqa: B007 (it is reported)
            xy, Jx, g, Jg = self._evaluate(U, P)
            res = (xy.reshape(-1) - np.tile(self.xy_star, S.N))
            Js, JN = Jx[:-n2], Jx[-n2:]
            PJ = PT @ JN
            H = w * (Js.T @ Js) + JN.T @ PJ
            H[np.diag_indices(nU)] += r
            f = w * (Js.T @ res[:-n2]) + PJ.T @ res[-n2:] + r * U.reshape(-1)
            Uf = U.reshape(-1)
            lb, ub = self._lb - Uf, self._ub - Uf
            lo, hi = self._glo - g, self._ghi - g
            dU = _qp_solve(self.qp_backend, H, f, Jg, lo, hi, lb, ub)
            soft_solve = False
            if dU is None and S.soft_cons:
                dU, relaxed = self._solve_soft_qp(H, f, Jg, lo, hi, lb, ub)
                soft_solve = True
            if dU is None:
                return StepInfo(failed=True, message=f"mpc/sqp: the {self.qp_backend} QP failed (iteration {it})")
            dU = dU[:nU]
            U += dU.reshape(U.shape)
            if np.max(np.abs(dU)) < p["tol"]:
                break
        # Active rows at the linearised solution of the last QP.
        active = self._active(g + Jg @ dU if Jg.size else g, U.reshape(-1))
        return StepInfo(active=active, relaxed=relaxed,
                        extra={"iterations": it, "soft_solve": soft_solve, "codegen": self.codegen["status"],
                               "predicted_xy": xy})

    def _solve_soft_qp(self, H, f, Jg, lo, hi, lb, ub) -> tuple[np.ndarray | None, dict[str, float]]:
        S = self.S
        ns = len(S.soft_cons)
        w = self.params["slack_weight"]
        nU = H.shape[0]
        Hs = np.zeros((nU + ns, nU + ns))
        Hs[:nU, :nU] = H
        Hs[nU:, nU:] = 2.0 * w * np.eye(ns)
        fs = np.concatenate([f, np.full(ns, w)])
        soft = self._soft_rows >= 0
        # A soft two-sided row becomes two one-sided rows, each loosened by unit·s.
        E = np.zeros((Jg.shape[0], ns))
        rows = np.flatnonzero(soft)
        E[rows, self._soft_rows[rows]] = self._units[rows]
        A = np.vstack([np.hstack([Jg, -E]), np.hstack([Jg[soft], E[soft]])])
        hi2 = np.concatenate([hi, np.full(rows.size, BIG)])
        lo2 = np.concatenate([np.where(soft, -BIG, lo), lo[soft]])
        x = _qp_solve(self.qp_backend, Hs, fs, A, lo2, hi2, np.concatenate([lb, np.zeros(ns)]),
                      np.concatenate([ub, np.full(ns, BIG)]))
        if x is None:
            return None, {}
        dU, s = x[:nU], x[nU:]
        relaxed: dict[str, float] = {}
        lin = Jg @ dU
        exceed = np.maximum(lin - hi, lo - lin)
        names = self._row_names()
        for i in rows[exceed[rows] > 1e-9]:
            relaxed[names[i]] = max(relaxed.get(names[i], 0.0), float(exceed[i]))
        for j, c in enumerate(S.soft_cons):
            if s[j] > 1e-9 and not any(k.startswith(c.name) for k in relaxed):
                relaxed[c.name] = float(s[j] * getattr(c, "slack_unit", 1.0))
        return dU, relaxed

    def _row_names(self) -> list[str]:
        if not hasattr(self, "_names"):
            self._names = [f"{nm}@{k + 1}" for k in range(self.S.N) for nm in self.S.row_names]
        return self._names

    def _active(self, g_lin: np.ndarray, Uf: np.ndarray) -> list[str]:
        tol = self.params["active_tol"]
        S = self.S
        active: set[str] = set()
        if g_lin.size:
            up = g_lin >= self._ghi - tol * (1 + np.abs(self._ghi))
            dn = g_lin <= self._glo + tol * (1 + np.abs(self._glo))
            names = np.tile(np.array(S.row_names, dtype=object), S.N)
            active.update(f"{nm}.upper" for nm in names[up])
            active.update(f"{nm}.lower" for nm in names[dn])
        for c in S.box_cons:
            idx = np.asarray(c.index, dtype=int)
            Uk = Uf.reshape(S.N, S.nv)[:, idx]
            for j, lab in enumerate(c.labels):
                if np.any(Uk[:, j] >= S.ub_u[idx[j]] - tol * (1 + abs(S.ub_u[idx[j]]))):
                    active.add(f"{c.name}[{lab}.upper]")
                if np.any(Uk[:, j] <= S.lb_u[idx[j]] + tol * (1 + abs(S.lb_u[idx[j]]))):
                    active.add(f"{c.name}[{lab}.lower]")
        return sorted(active)

    # -- CasADi nlpsol (ipopt, sqpmethod) ---------------------------------------------------------
    def _build_nlp(self) -> None:
        """Two NLPs of the horizon for ``casadi.nlpsol``: the hard one, solved every step, and the soft
        one (one slack per soft constraint), solved when the hard one is infeasible (module docstring)."""
        self.codegen = {"status": "none", "compile_time_s": 0.0, "build_time_s": 0.0, "functions": {}}
        self._nlps = {"hard": self._make_nlp(soft=False)}
        if self.S.soft_cons:
            self._nlps["soft"] = self._make_nlp(soft=True)
        order = ("interpreted", "compiled", "cached", "memory")  # the set's status: its least ready function
        self.codegen["status"] = min((f["status"] for f in self.codegen["functions"].values()), key=order.index)
        self.codegen["message"] = f"{self.params['solver']} through casadi.nlpsol, Gauss-Newton Hessian"
        self._glo, self._ghi = np.tile(self.S.g_lo, self.S.N), np.tile(self.S.g_hi, self.S.N)
        self._soft_first = False
        self._c_prints = self.params["solver"] == "sqpmethod" and self.qp_backend == "osqp"

    def _make_nlp(self, soft: bool) -> _Nlp:
        """One NLP: the ``sqp`` path's cost and rows, scaled, with a Gauss–Newton Hessian, its functions
        generated as C and compiled (cached on disk like the ``sqp`` path's).

        - The cost is multiplied by a per-step factor ``c`` (a parameter, ``_nlp_scale``) that gives its
          Hessian a mean diagonal of one on the frozen model of the step: in normalised image units the
          cost is O(1e-3), so absolute tolerances and an identity initial Hessian are meaningless.
        - The Hessian of the Lagrangian is the Gauss–Newton matrix ``c·JᵣᵀJᵣ`` of the least-squares
          residuals (``hess_lag``): positive definite, no second derivatives of the kinematics, the
          ``sqp`` path's local model. (The exact Hessian is indefinite away from the optimum and, with
          ``regularize``, sqpmethod's iterates crawl; for ipopt it costs far more per iteration.)
        - The prediction is an MX graph over one stage's SX function, mapped over the horizon (arms,
          local model) or accumulated (free camera), so the derivatives CasADi builds, and their
          generated code, keep the stage structure.
        - The hard NLP has no slack variables at all (fixing them at zero instead would leave QP
          multipliers of size ``slack_weight`` in the dual residual, which OSQP cannot resolve).
        """
        S = self.S
        p = self.params
        solver = p["solver"]
        N, nv, n, m = S.N, S.nv, S.n, S.m
        ns = len(S.soft_cons) if soft else 0
        nU = N * nv
        npar = S.np_ + 2 * n + 1 + 4 * n * n + 1 + 1
        x = cs.MX.sym("x", nU + ns)
        par = cs.MX.sym("p", npar)
        U, s = cs.reshape(x[:nU], nv, N), x[nU:]
        o = S.np_
        P, ref = par[:o], par[o:o + 2 * n]
        sw = par[o + 2 * n]  # √(stage weight)
        Ph = cs.reshape(par[o + 2 * n + 1:o + 2 * n + 1 + 4 * n * n], 2 * n, 2 * n)  # √(terminal weight matrix)
        sr, c = par[npar - 2], par[npar - 1]  # √(input weight), cost scale
        xs, gs = _horizon_mx(S, U, P)
        E = xs - cs.repmat(ref, 1, N)
        # ½|res|² is the sqp path's cost: (w Σ_{k<N} |e_k|² + e_Nᵀ P_T e_N + r |U|²) / 2.
        res = cs.vertcat(sw * cs.vec(E[:, :-1]), Ph @ E[:, -1], sr * cs.vec(U))
        sweight = p["slack_weight"]
        f = c * (0.5 * cs.sumsqr(res) + sweight * (cs.sumsqr(s) + cs.sum1(s)))
        gv = cs.vec(gs)
        glo, ghi = np.tile(S.g_lo, N), np.tile(S.g_hi, N)
        cols = np.tile(S.slack_col, N)
        soft_rows = np.flatnonzero(cols >= 0) if soft else np.zeros(0, dtype=int)
        if soft_rows.size:
            # lo - unit·s <= g <= hi + unit·s, as two one-sided rows (the lower ones appended).
            Es = np.zeros((N * m, ns))
            Es[soft_rows, cols[soft_rows]] = np.tile(S.slack_unit, N)[soft_rows]
            loosen = cs.DM(Es) @ s
            g = cs.vertcat(gv - loosen, (gv + loosen)[soft_rows.tolist()])
            lbg = np.concatenate([np.where(cols >= 0, -np.inf, glo), glo[soft_rows]])
            ubg = np.concatenate([ghi, np.full(soft_rows.size, np.inf)])
        else:
            g, lbg, ubg = gv, glo.copy(), ghi.copy()
        lbg[lbg <= -BIG] = -np.inf
        ubg[ubg >= BIG] = np.inf
        # Gauss–Newton Hessian (a tiny Levenberg term keeps the QP strictly convex when input_weight = 0).
        lam_f, lam_g = cs.MX.sym("lam_f"), cs.MX.sym("lam_g", g.numel())
        Jr = cs.jacobian(res, x)[:, :nU]
        H_U = c * (Jr.T @ Jr + 1e-9 * cs.MX.eye(nU))
        H = lam_f * (cs.diagcat(H_U, c * 2.0 * sweight * cs.MX.eye(ns)) if ns else H_U)
        if solver == "ipopt":
            H = cs.triu(H)  # ipopt takes the upper triangle
        tag = "soft" if soft else "hard"
        io_x = ["x", "p"]
        funcs = {
            "eval": cs.Function(f"mpc_nlp_{tag}_eval", [x, par], [f, gv], io_x, ["f", "g_stage"]),
            "hess": cs.Function(f"mpc_nlp_{tag}_hess", [x, par, lam_f, lam_g], [H], [*io_x, "lam_f", "lam_g"],
                                ["hess"]),
        }
        grad, jac = cs.gradient(f, x), cs.jacobian(g, x)
        if solver == "ipopt":
            funcs["grad_f"] = cs.Function(f"mpc_nlp_{tag}_grad_f", [x, par], [f, grad], io_x, ["f", "grad_f"])
            funcs["jac_g"] = cs.Function(f"mpc_nlp_{tag}_jac_g", [x, par], [g, jac], io_x, ["g", "jac_g"])
        else:
            funcs["jac_fg"] = cs.Function(f"mpc_nlp_{tag}_jac_fg", [x, par], [f, grad, g, jac], io_x,
                                          ["f", "grad_f", "g", "jac_g"])
        ready: dict[str, cs.Function] = {}
        for role, fn in funcs.items():
            key = structure_key({**S.structure_parts(), "form": "nlp", "solver": solver, "f": fn.serialize()})
            cf = load_or_compile(fn.name(), key, lambda fn=fn: fn, compile=p["compile"])
            ready[role] = cf.function
            self.codegen["compile_time_s"] += cf.compile_time_s
            self.codegen["build_time_s"] += cf.build_time_s
            self.codegen["functions"][fn.name()] = {"status": cf.status, "key": cf.key, "path": str(cf.path or ""),
                                                    "compile_time_s": cf.compile_time_s, "message": cf.message}
        common = {"print_time": False, "calc_lam_p": False, "error_on_fail": False, "hess_lag": ready["hess"]}
        if solver == "ipopt":
            opts = {**common, "grad_f": ready["grad_f"], "jac_g": ready["jac_g"],
                    "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": max(p["tol"], 1e-12),
                    # A cold start each step: interior-point warm starts took as many iterations here and
                    # failed on the soft NLP (slacks start at their bound, far from the relaxation needed).
                    "ipopt.max_iter": IPOPT_ITER_PER_SQP_ITER * p["max_iter"], "ipopt.mu_strategy": "adaptive"}
        else:
            opts = {**common, "jac_fg": ready["jac_fg"], "qpsol": self.qp_backend,
                    "qpsol_options": _conic_options(self.qp_backend),
                    "hessian_approximation": "exact", "convexify_strategy": "none",
                    "max_iter": p["max_iter"], "tol_du": max(p["tol"], 1e-12), "tol_pr": NLP_TOL_PR,
                    "print_header": False, "print_iteration": False, "print_status": False}
        oracle = cs.Function(f"mpc_nlp_{tag}", [x, par], [f, g], io_x, ["f", "g"])
        with _quiet():  # qpOASES prints its licence banner on every construction, whatever printLevel
            # The oracle stays symbolic (nlpsol differentiates it at set-up); the solves call the compiled
            # derivatives given in opts, and the oracle only for f and g.
            solver_fn = cs.nlpsol(f"mpc_nlp_{tag}", solver, oracle, opts)
        lbx = np.concatenate([np.tile(S.lb_u, N), np.zeros(ns)])
        ubx = np.concatenate([np.tile(S.ub_u, N), np.full(ns, np.inf)])
        lbx[lbx <= -BIG] = -np.inf
        ubx[ubx >= BIG] = np.inf
        return _Nlp(solver_fn, ready["eval"], lbx, ubx, lbg, ubg, ns, int(soft_rows.size))

    def _nlp_scale(self, state: ServoState, w: float, PT: np.ndarray, r: float) -> float:
        """Factor giving the cost's Gauss–Newton Hessian a mean diagonal of one on the frozen model.

        With s_k ≈ s_0 + Tp B Σ_{j<k} u_j (B = L J), trace(JᵣᵀJᵣ) has a closed form:
        stages w Tp² |B|²_F N(N−1)/2, terminal N Tp² tr(Bᵀ P_T B), inputs r N nv.
        """
        S = self.S
        N = S.N
        B = image_jacobian(state)
        Tp2 = self.Tp * self.Tp
        trace = (w * Tp2 * float(np.sum(B * B)) * N * (N - 1) / 2 + N * Tp2 * float(np.sum(B * (PT @ B)))
                 + r * N * S.nv)
        return N * S.nv / trace if trace > 0 and np.isfinite(trace) else 1.0

    def _solve_nlp(self, state: ServoState) -> StepInfo:
        S = self.S
        N, nv = S.N, S.nv
        nU = N * nv
        w, PT, r = self._weights(state)
        d, V = np.linalg.eigh(0.5 * (PT + PT.T))
        Ph = (V * np.sqrt(np.maximum(d, 0.0))) @ V.T
        c = self._nlp_scale(state, w, PT, r)
        pvec = np.concatenate([S.params(state), self.xy_star, [np.sqrt(w)], Ph.ravel(order="F"), [np.sqrt(r)], [c]])
        solver = self.params["solver"]
        tried = []
        # After a step that needed slack, the soft NLP goes first: its ℓ1 penalty is exact, so it returns
        # the hard solution once that exists, and an NLP solver spends many iterations proving infeasibility.
        order = ("soft", "hard") if self._soft_first else ("hard", "soft")
        for tag in order:
            if tag not in self._nlps:
                continue
            nlp = self._nlps[tag]
            x0 = np.concatenate([self.U.reshape(-1), np.zeros(nlp.ns)])
            warm = {} if nlp.lam is None else {"lam_x0": nlp.lam[0], "lam_g0": nlp.lam[1]}
            with _quiet_fd1() if self._c_prints else contextlib.nullcontext():
                sol = nlp.solver(x0=x0, p=pvec, lbx=nlp.lbx, ubx=nlp.ubx, lbg=nlp.lbg, ubg=nlp.ubg, **warm)
            stats = nlp.solver.stats()
            status, iters = stats.get("return_status", ""), int(stats.get("iter_count", 0))
            tried.append(f"{tag}: {status} after {iters} iterations")
            usable = self._usable(nlp, sol, stats, x0, pvec)
            if not usable:
                nlp.lam = None
                continue
            xopt = np.asarray(sol["x"]).reshape(-1)
            self.U[:] = xopt[:nU].reshape(N, nv)
            nlp.lam = self._shift_multipliers(nlp, np.asarray(sol["lam_x"]).reshape(-1),
                                              np.asarray(sol["lam_g"]).reshape(-1))
            relaxed: dict[str, float] = {}
            for j, cn in enumerate(S.soft_cons[:nlp.ns]):
                if xopt[nU + j] > 1e-9:
                    relaxed[cn.name] = float(xopt[nU + j] * getattr(cn, "slack_unit", 1.0))
            self._soft_first = bool(relaxed)
            g_stage = np.asarray(nlp.eval(xopt, pvec)[1]).reshape(-1)
            return StepInfo(active=self._active(g_stage, xopt[:nU]), relaxed=relaxed,
                            extra={"iterations": iters, "soft_solve": tag == "soft", "return_status": status,
                                   "inexact": not stats["success"], "cost": float(sol["f"]), "cost_scale": c,
                                   "codegen": self.codegen["status"]})
        return StepInfo(failed=True, message=f"mpc/{solver}: " + "; ".join(tried))

    def _usable(self, nlp: _Nlp, sol: Mapping[str, Any], stats: Mapping[str, Any], x0: np.ndarray,
                pvec: np.ndarray) -> bool:
        """A converged solution or, after an iteration limit or a vanishing step, a finite iterate within the
        bounds that lowers the cost of the warm start (or is feasible where the warm start is not)."""
        if stats["success"]:
            return True
        if stats.get("return_status", "") not in INEXACT_OK:
            return False
        x = np.asarray(sol["x"]).reshape(-1)
        if not np.all(np.isfinite(x)):
            return False
        f_x, g_x = (np.asarray(v).reshape(-1) for v in nlp.eval(x, pvec))
        if self._violation(nlp, x, g_x) > NLP_TOL_PR:
            return False
        f0, g0 = (np.asarray(v).reshape(-1) for v in nlp.eval(x0, pvec))
        return bool(f_x[0] < f0[0]) or self._violation(nlp, x0, g0) > NLP_TOL_PR

    def _violation(self, nlp: _Nlp, x: np.ndarray, g_stage: np.ndarray) -> float:
        """Largest bound violation of x: boxes, and stage rows (soft rows loosened by their slack)."""
        S = self.S
        nU = S.N * S.nv
        v = max(float(np.max(nlp.lbx - x, initial=0.0)), float(np.max(x - nlp.ubx, initial=0.0)))
        if g_stage.size:
            loosen = np.zeros(g_stage.size)
            if nlp.ns:
                cols = np.tile(S.slack_col, S.N)
                rows = cols >= 0
                loosen[rows] = x[nU:][cols[rows]] * np.tile(S.slack_unit, S.N)[rows]
            v = max(v, float(np.max(g_stage - self._ghi - loosen)), float(np.max(self._glo - g_stage - loosen)))
        return v

    def _shift_multipliers(self, nlp: _Nlp, lam_x: np.ndarray, lam_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next step's warm-start multipliers: shifted by one stage like U, the last stage's kept."""
        S = self.S
        N, nv, m = S.N, S.nv, S.m
        if self.params["period_steps"] != 1:
            return lam_x, lam_g
        lx = lam_x.copy()
        lx[:(N - 1) * nv] = lam_x[nv:N * nv]
        lg = lam_g.copy()
        lg[:(N - 1) * m] = lam_g[m:N * m]  # one row per stage row, stage-major
        ms = nlp.n_soft_rows // N  # then the lower rows of the soft ones, stage-major
        lg[N * m:N * m + (N - 1) * ms] = lam_g[N * m + ms:N * m + N * ms]
        return lx, lg


@dataclass
class _Nlp:
    """One nlpsol problem of the MPC and its numeric data."""

    solver: cs.Function
    eval: cs.Function  # (x, p) -> (cost, stage rows)
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    ns: int  # slack variables
    n_soft_rows: int  # lower rows appended for the soft rows
    lam: tuple[np.ndarray, np.ndarray] | None = None  # warm start (lam_x, lam_g)

def compile_info(controller: Controller) -> Mapping[str, Any]:
    """How an ``mpc`` controller got its compiled functions (status, compile and build times, key)."""
    return dict(getattr(controller, "codegen", {}))
