"""The MPC's Gauss–Newton SQP: each iteration one dense QP over the condensed horizon.

The prediction model gives the features and stage rows with their Jacobians at the current
inputs; the QP minimises the Gauss–Newton model of the cost in the step ``dU`` under the
linearised rows and the input boxes. ``rti`` makes one iteration per control step (real-time
iteration, from the shifted previous solution); otherwise it iterates until ``max |dU| < tol``.
When the hard QP is infeasible the soft constraints get one slack each over the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import SolverError
from ...qpsolve import QP, Backend, with_slack
from ..base import StepInfo
from .models import PredictionModel


@dataclass(frozen=True)
class Weights:
    """The cost of one step: ``Σ_{k<N} w|e_k|² + e_Nᵀ P_T e_N + r|U|²`` (halved in the QP)."""

    stage: float
    terminal: np.ndarray  # (2n, 2n)
    input: float


class SqpSolver:
    """Gauss–Newton SQP over a prediction model (module docstring)."""

    def __init__(self, model: PredictionModel, backend: Backend, params: dict[str, Any]) -> None:
        self.model, self.rows = model, model.rows
        self.backend = backend
        self.params = params
        N = model.N
        self.lb, self.ub = np.tile(self.rows.lb_u, N), np.tile(self.rows.ub_u, N)
        self.glo, self.ghi = np.tile(self.rows.g_lo, N), np.tile(self.rows.g_hi, N)
        self.soft_rows = np.tile(self.rows.slack_col, N)
        self.units = np.tile(self.rows.slack_unit, N)
        self.row_names = [f"{nm}@{k + 1}" for k in range(N) for nm in self.rows.row_names]

    def solve(self, U: np.ndarray, P: np.ndarray, xy_star: np.ndarray, weights: Weights) -> StepInfo:
        """Iterate from U (N, nv), updated in place, at parameters P towards the features xy_star."""
        p, model = self.params, self.model
        w, PT, r = weights.stage, weights.terminal, weights.input
        n2 = 2 * model.n
        iters = 1 if p["rti"] else p["max_iter"]
        nU = U.size
        soft_solve = False
        relaxed: dict[str, float] = {}
        it = 0
        for it in range(1, iters + 1):  # noqa: B007 (it is reported)
            xy, Jx, g, Jg = model.evaluate(U, P)
            res = xy.reshape(-1) - np.tile(xy_star, model.N)
            Js, JN = Jx[:-n2], Jx[-n2:]
            PJ = PT @ JN
            H = w * (Js.T @ Js) + JN.T @ PJ
            H[np.diag_indices(nU)] += r
            f = w * (Js.T @ res[:-n2]) + PJ.T @ res[-n2:] + r * U.reshape(-1)
            Uf = U.reshape(-1)
            lb, ub = self.lb - Uf, self.ub - Uf
            lo, hi = self.glo - g, self.ghi - g
            qp = QP(H, f, Jg, lo, hi, lb, ub)
            duals = None
            try:
                sol = self.backend.solve(qp)
                dU, duals, soft_solve = sol.x, sol.active(), False
            except SolverError as exc:
                if not self.rows.soft_cons:
                    return StepInfo(failed=True, message=f"mpc/sqp: the QP failed (iteration {it}): {exc}")
                try:
                    dU, relaxed = self._solve_soft(qp)
                except SolverError as exc2:
                    return StepInfo(failed=True, message=f"mpc/sqp: the QP failed (iteration {it}): {exc}; "
                                                         f"relaxed: {exc2}")
                soft_solve = True
            dU = dU[:nU]
            U += dU.reshape(U.shape)
            if np.max(np.abs(dU)) < p["tol"]:
                break
        # Active rows at the linearised solution of the last QP (and a nonzero multiplier, from the hard QP).
        active = self.rows.active(model.N, g + Jg @ dU if Jg.size else g, U.reshape(-1), p["active_tol"], duals)
        return StepInfo(active=active, relaxed=relaxed,
                        extra={"iterations": it, "soft_solve": soft_solve, "predicted_xy": xy})

    def _solve_soft(self, qp: QP) -> tuple[np.ndarray, dict[str, float]]:
        """The QP with one slack per soft constraint over the horizon; raises SolverError when it fails too."""
        soft_cons = self.rows.soft_cons
        nU = qp.f.size
        x = self.backend.solve(with_slack(qp, self.soft_rows, self.units, len(soft_cons),
                                          self.params["slack_weight"])).x
        Jg, lo, hi = qp.A, qp.lo, qp.hi
        rows = np.flatnonzero(self.soft_rows >= 0)
        dU, s = x[:nU], x[nU:]
        relaxed: dict[str, float] = {}
        lin = Jg @ dU
        exceed = np.maximum(lin - hi, lo - lin)
        names = self.row_names
        for i in rows[exceed[rows] > 1e-9]:
            relaxed[names[i]] = max(relaxed.get(names[i], 0.0), float(exceed[i]))
        for j, c in enumerate(soft_cons):
            if s[j] > 1e-9 and not any(k.startswith(c.name) for k in relaxed):
                relaxed[c.name] = float(s[j] * c.slack_unit)
        return dU, relaxed
