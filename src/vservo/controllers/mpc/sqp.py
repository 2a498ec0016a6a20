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

from ..base import StepInfo
from .models import BIG, PredictionModel


@dataclass(frozen=True)
class Weights:
    """The cost of one step: ``Σ_{k<N} w|e_k|² + e_Nᵀ P_T e_N + r|U|²`` (halved in the QP)."""

    stage: float
    terminal: np.ndarray  # (2n, 2n)
    input: float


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


class SqpSolver:
    """Gauss–Newton SQP over a prediction model (module docstring)."""

    def __init__(self, model: PredictionModel, backend: str, params: dict[str, Any]) -> None:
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
            dU = _qp_solve(self.backend, H, f, Jg, lo, hi, lb, ub)
            soft_solve = False
            if dU is None and self.rows.soft_cons:
                dU, relaxed = self._solve_soft(H, f, Jg, lo, hi, lb, ub)
                soft_solve = True
            if dU is None:
                return StepInfo(failed=True, message=f"mpc/sqp: the {self.backend} QP failed (iteration {it})")
            dU = dU[:nU]
            U += dU.reshape(U.shape)
            if np.max(np.abs(dU)) < p["tol"]:
                break
        # Active rows at the linearised solution of the last QP.
        active = self.rows.active(model.N, g + Jg @ dU if Jg.size else g, U.reshape(-1), p["active_tol"])
        return StepInfo(active=active, relaxed=relaxed,
                        extra={"iterations": it, "soft_solve": soft_solve, "predicted_xy": xy})

    def _solve_soft(self, H: np.ndarray, f: np.ndarray, Jg: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray | None, dict[str, float]]:
        soft_cons = self.rows.soft_cons
        ns = len(soft_cons)
        w = self.params["slack_weight"]
        nU = H.shape[0]
        Hs = np.zeros((nU + ns, nU + ns))
        Hs[:nU, :nU] = H
        Hs[nU:, nU:] = 2.0 * w * np.eye(ns)
        fs = np.concatenate([f, np.full(ns, w)])
        soft = self.soft_rows >= 0
        # A soft two-sided row becomes two one-sided rows, each loosened by unit·s.
        E = np.zeros((Jg.shape[0], ns))
        rows = np.flatnonzero(soft)
        E[rows, self.soft_rows[rows]] = self.units[rows]
        A = np.vstack([np.hstack([Jg, -E]), np.hstack([Jg[soft], E[soft]])])
        hi2 = np.concatenate([hi, np.full(rows.size, BIG)])
        lo2 = np.concatenate([np.where(soft, -BIG, lo), lo[soft]])
        x = _qp_solve(self.backend, Hs, fs, A, lo2, hi2, np.concatenate([lb, np.zeros(ns)]),
                      np.concatenate([ub, np.full(ns, BIG)]))
        if x is None:
            return None, {}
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
