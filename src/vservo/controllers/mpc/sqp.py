"""The MPC's Gauss–Newton SQP: each iteration one dense QP over the condensed horizon.

The prediction model gives the features and stage rows with their Jacobians at the current
inputs; the QP minimises the Gauss–Newton model of the cost in the step ``dU`` under the
linearised rows and the input boxes. ``rti`` makes one iteration per control step (real-time
iteration, from the shifted previous solution); otherwise it iterates until ``max |dU| < tol``.
When the hard QP is infeasible the soft constraints get one slack each over the horizon, the rate
rows kept hard; only when that is infeasible too do the rate rows get a slack of their own.

Under acceleration rows the soft rows (visibility, retreat) are velocity dampers from the second stage on
(``damper.SoftDamper``): a horizon of 0.1 s is shorter than the acceleration limit needs to stop, so a bound
met at each stage alone can be reached at a speed the next horizons cannot brake from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import SolverError
from ...qpsolve import QP, Backend, QPInfeasible, QPSolution, with_slack
from ..base import StepInfo
from .banded import BandedHessian, CondensedRows, StructuredFallback, active_constraints, solve_dual_active_set
from .damper import SoftDamper
from .models import ArmGlobal, PredictionModel
from .rates import InputRates
from .sparse import SparseForm

RATE_SLACK_UNIT = 1e-3  # the rate rows' slack unit (rad/s or m/s per unit of slack)
_EMPTY = np.zeros((0, 0))  # a QP's Hessian not assembled yet (the banded route needs only its stage blocks)


#: slack units (px, mm) of stage-row violation beyond which the SQP's final iterate gives way to a better one
ITERATE_VIOLATION = 0.1


@dataclass(frozen=True)
class Weights:
    """The cost of one step: ``Σ_{k<N} w|e_k|²_F + e_Nᵀ P_T e_N + r|U|²`` (halved in the QP), ``F`` the
    diagonal of ``feature`` (each feature coordinate's weight; None: all 1; 0 for a feature missing
    from the frame, whose ``P_T`` rows are zero too)."""

    stage: float
    terminal: np.ndarray  # (2n, 2n)
    input: float
    feature: np.ndarray | None = None  # (2n,)


def gauss_newton_blocks(Js: np.ndarray, res: np.ndarray, weights: Weights) -> tuple[np.ndarray, np.ndarray]:
    """Stage blocks (N, nv, nv) of the tracking cost's Hessian and its gradient (N nv,) (no input term) when
    block (k, j) of the features' Jacobian is ``Js[k]`` (N, 2n, nv) for j <= k: ``H_k = Js_kᵀ W_k Js_k``
    (``W_k`` the stage weight, ``P_T`` on the last stage), entry j of the gradient the sum over k >= j of
    ``Js_kᵀ W_k res_k`` (``res`` (N, 2n)): O(N) products. :func:`condensed_hessian` assembles the Hessian."""
    WJ = weights.stage * (Js if weights.feature is None else Js * weights.feature[None, :, None])
    WJ[-1] = weights.terminal @ Js[-1]
    Hk = np.einsum("kai,kaj->kij", Js, WJ)  # Js_kᵀ W_k Js_k (W_k symmetric)
    gk = np.einsum("kai,ka->ki", WJ, res)
    return Hk, np.cumsum(gk[::-1], axis=0)[::-1].reshape(-1)


def condensed_hessian(Hk: np.ndarray) -> np.ndarray:
    """The dense Hessian (N nv, N nv) of stage blocks Hk: block (i, j) is the sum of H_k over k >= max(i, j)."""
    N, nv, _ = Hk.shape
    S = np.cumsum(Hk[::-1], axis=0)[::-1]  # S[m] = Σ_{k>=m} H_k
    idx = np.arange(N)
    return S[np.maximum.outer(idx, idx)].transpose(0, 2, 1, 3).reshape(N * nv, N * nv)


def gauss_newton(Js: np.ndarray, res: np.ndarray, weights: Weights) -> tuple[np.ndarray, np.ndarray]:
    """The dense Hessian and the gradient of :func:`gauss_newton_blocks`."""
    Hk, f = gauss_newton_blocks(Js, res, weights)
    return condensed_hessian(Hk), f


#: without a warm start the banded route is tried while the last hard QP had at most this many active constraints:
#: beyond, its Python-level iterations (one per constraint) cost more than DAQP's; warm-started from the last
#: QP's active set it takes any number (banded.solve_dual_active_set)
BANDED_ACTIVE_LIMIT = 8
#: QPs after a hand-over during which the banded route is not warm-started (only tried under BANDED_ACTIVE_LIMIT):
#: where the dual active set keeps handing over (ill-conditioned active sets, its caps), each try costs a failed
#: solve before the dense one (2.3-2.6 ms at N = 40 with some 40 active rows when it ran into its cap, measured)
WARM_COOLDOWN = 20


def _active_count(sol: QPSolution) -> int:
    """The number of constraints with a nonzero multiplier (0 without duals)."""
    if sol.lam_box is None or sol.lam_rows is None:
        return 0
    return int(np.count_nonzero(sol.lam_box) + np.count_nonzero(sol.lam_rows))


@dataclass
class IterationQP:
    """One SQP iteration's QP: ``hard`` (the rate rows the others imply left out; its Hessian left empty when
    the stage blocks ``Hk`` stand for it), and on demand its dense form and the form with every rate row."""

    hard: QP
    Hk: np.ndarray | None
    r: float
    #: (D, lo, hi) of the QP with every rate row, when ``hard`` leaves some out
    all_rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    #: the stage rows in stage form, when ``hard.A``'s stage rows are not written yet
    rows: CondensedRows | None = None

    def dense(self, qp: QP) -> QP:
        """``qp`` with its dense Hessian, assembled from the stage blocks (once) when it has none, and the hard
        QP's stage rows written (once) when they are kept in stage form."""
        if self.rows is not None:
            self.rows.dense(self.hard.A[:self.rows.N * self.rows.m])
            self.rows = None
        if qp.H is _EMPTY:
            if self.hard.H is _EMPTY:
                assert self.Hk is not None
                H = condensed_hessian(self.Hk)
                H[np.diag_indices(H.shape[0])] += self.r
                self.hard.H = H
            qp.H = self.hard.H
        return qp

    def full(self) -> QP:
        """The QP with every rate row (the relaxed forms put a slack on each), dense."""
        if self.all_rows is None:
            return self.dense(self.hard)
        D, lo, hi = self.all_rows
        mN = lo.size - D.shape[0]
        q = self.dense(self.hard)
        return self.dense(QP(q.H, q.f, np.vstack([q.A[:mN], D]), lo, hi, q.lb, q.ub))


class SqpSolver:
    """Gauss–Newton SQP over a prediction model (module docstring)."""

    def __init__(self, model: PredictionModel, backend: Backend, params: dict[str, Any],
                 rates: InputRates | None = None) -> None:
        self.model, self.rows = model, model.rows
        self.backend = backend
        self.params = params
        self.rates = rates if rates is not None and rates.rows else None
        N = model.N
        self.lb, self.ub = np.tile(self.rows.lb_u, N), np.tile(self.rows.ub_u, N)
        self.glo, self.ghi = np.tile(self.rows.g_lo, N), np.tile(self.rows.g_hi, N)
        self.row_names = [f"{nm}@{k + 1}" for k in range(N) for nm in self.rows.row_names]
        soft_rows, units = np.tile(self.rows.slack_col, N), np.tile(self.rows.slack_unit, N)
        self.soft_cons = [c.name for c in self.rows.soft_cons]
        #: the relaxed QPs, in the order tried: (slack column per row, units, slacks); the rate rows hard first
        self.relaxations: list[tuple[np.ndarray, np.ndarray, int]] = []
        if self.rates is not None:
            nr = self.rates.rows
            self.row_names += self.rates.names
            if self.soft_cons:
                self.relaxations.append((np.concatenate([soft_rows, np.full(nr, -1)]),
                                         np.concatenate([units, np.ones(nr)]), len(self.soft_cons)))
            # Then the rate rows share one slack, after the soft constraints', counted in mrad/s (mm/s):
            # a thousand times dearer than a pixel of visibility, so they give way last.
            soft_rows = np.concatenate([soft_rows, np.full(nr, len(self.soft_cons))])
            units = np.concatenate([units, np.full(nr, RATE_SLACK_UNIT)])
            self.soft_cons.append("input_rate")
        self.relaxations.append((soft_rows, units, len(self.soft_cons)))
        self.soft_rows, self.units = soft_rows, units
        #: the rows of the QP without slack: all stage rows and the rate rows the others do not imply (None: all)
        self._keep: np.ndarray | None = None
        if self.rates is not None and not self.rates.needed.all():
            self._keep = np.concatenate([np.ones(self.glo.size, dtype=bool), self.rates.needed])
        self._A: np.ndarray | None = None
        #: the condensed QP through its banded Hessian where the model has the structure (``qp_form="banded"``)
        self.banded = params.get("qp_form") == "banded"
        self.banded_fallbacks = 0  # steps the banded solver handed over to the dense backend
        self._last_active = 0  # active constraints at the last hard QP's solution (when known)
        #: the last hard QP's active set (banded.active_constraints): the banded route's warm start
        self._warm: list[tuple[int, int, int]] | None = None
        self._cooldown = 0  # QPs left without the warm start after a hand-over (WARM_COOLDOWN)
        self.soft_first = False  # the last step needed slack: start from the relaxed QP
        self.damper = SoftDamper.make(model, self.rates, params)
        self.sparse: SparseForm | None = None
        if params.get("qp_form") == "sparse":
            nx = model.linearise_size()
            self.sparse = SparseForm(N, model.nv, nx, model.m, None if self.rates is None else self.rates.D,
                                     None if self.damper is None else self.damper.matrix())

    def solve(self, U: np.ndarray, P: np.ndarray, ref: np.ndarray, weights: Weights,
              rate_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> StepInfo:
        """Iterate from U (N, nv), updated in place, at parameters P towards the features ref (N, 2n);
        ``rate_bounds``: the bounds of the rate rows this step (``InputRates.bounds``)."""
        p, model = self.params, self.model
        w, PT, r = weights.stage, weights.terminal, weights.input
        n2 = model.ns  # task features per stage
        iters = 1 if p["rti"] else p["max_iter"]
        nU = U.size
        mN = self.glo.size
        soft_solve = False
        relaxed: dict[str, float] = {}
        ref_f = np.asarray(ref, dtype=float).reshape(-1)
        it = 0
        # Without a line search the full steps can cycle: on ur5-joint-near-limit two iterates alternated, one
        # 0.56 px beyond the image margin at stage 1, the other inside it, and the 10th step ended on the first.
        # So when the iterations run out, the final iterate is evaluated too (_pick_iterate).
        iterates: list[tuple[float, float, np.ndarray]] = []
        final = iters > 1 and self.sparse is None
        for it in range(1, iters + 1 + final):  # noqa: B007 (it is reported)
            if self.sparse is not None:
                step = self._sparse_step(U, P, ref, weights, rate_bounds)
                if step is not None:  # else: the condensed QP, with its relaxed form
                    dU, g_lin, xy, duals = step
                    soft_solve, relaxed = False, {}
                    U += dU.reshape(U.shape)
                    if np.max(np.abs(dU)) < p["tol"]:
                        break
                    continue
            A = self._rows_buffer(nU)  # the hard QP's rows: the stage rows' Jacobian on top, written in place
            top = A[:mN]
            Jx_stage: np.ndarray | None
            ops: CondensedRows | None = None
            if self.banded and isinstance(model, ArmGlobal):  # the rows kept in stage form (dense on demand)
                lin = model.linearise(U, P)
                xy, Jx, Jx_stage = lin.xy, _EMPTY, model.Tp * lin.Cx
                ops = CondensedRows(lin.g, model.Tp * lin.Cg, lin.Dg, None if self.damper is None else
                                    (self.damper.tau, self.damper.cols), A[mN:])
                g = ops.g
            else:
                (xy, Jx, g, Jg), Jx_stage = model.evaluate_blocks(U, P)
                if self.damper is not None:
                    g, _ = self.damper.apply(g, Jg, out=top)
                else:
                    top[...] = Jg
            res = xy.reshape(-1) - ref_f
            Uf = U.reshape(-1)
            glo, ghi = self._stage_bounds()
            if final:
                iterates.append((*self._merit(res, Uf, g, glo, ghi, weights), U.copy()))
                if it > iters:  # the final iterate, evaluated only to be compared
                    it = iters
                    U[...] = self._pick_iterate(iterates)
                    break
            Hk: np.ndarray | None = None
            if Jx_stage is not None:
                Hk, f = gauss_newton_blocks(Jx_stage, res.reshape(model.N, n2), weights)
                H = _EMPTY  # assembled only for a dense solve (hessian())
            else:
                Js, JN = Jx[:-n2], Jx[-n2:]
                PJ = PT @ JN
                # the stages' Jacobian with each row weighted by its feature's weight
                Jw = Js if weights.feature is None else Js * np.tile(weights.feature, model.N - 1)[:, None]
                H = w * (Jw.T @ Js) + JN.T @ PJ
                H[np.diag_indices(nU)] += r
                f = w * (Jw.T @ res[:-n2]) + PJ.T @ res[-n2:]
            f += r * Uf
            lb, ub = self.lb - Uf, self.ub - Uf
            lo, hi = glo - g, ghi - g
            r_lo = r_hi = np.zeros(0)
            if self.rates is not None and rate_bounds is not None:
                DU = self.rates.D @ Uf
                r_lo, r_hi = rate_bounds[0] - DU, rate_bounds[1] - DU
            keep = self.rates.needed if self._keep is not None and self.rates is not None else slice(None)
            iqp = IterationQP(QP(H, f, A, np.concatenate([lo, r_lo[keep]]), np.concatenate([hi, r_hi[keep]]), lb, ub),
                              Hk, r, None if self._keep is None or self.rates is None else
                              (self.rates.D, np.concatenate([lo, r_lo]), np.concatenate([hi, r_hi])), ops)

            duals = None
            try:
                if self.soft_first and self.soft_cons:
                    # After a step that needed slack, the relaxed QP first: its ℓ1 penalty is exact (zero slack
                    # whenever the hard QP is feasible), and proving the hard one infeasible is DAQP's dearest case.
                    dU, relaxed = self._solve_soft(iqp.full())
                    soft_solve = True
                else:
                    sol = None
                    warm = bool(self._warm) and self._cooldown == 0
                    self._cooldown = max(0, self._cooldown - 1)
                    if self.banded and Hk is not None and (self._last_active <= BANDED_ACTIVE_LIMIT or warm):
                        sol = self._solve_banded(iqp.hard, Hk, r, ops)
                    if sol is None:
                        sol = self.backend.solve(iqp.dense(iqp.hard))
                    self._last_active = _active_count(sol)
                    self._warm = active_constraints(sol) if self.banded else None
                    dU, duals, soft_solve = sol.x, self._expand(sol.active()), False
            except SolverError as exc:
                failure = f"mpc/sqp: the QP failed (iteration {it}): {exc}"
                if self.soft_cons:
                    try:
                        dU, relaxed = self._solve_soft(iqp.full())
                    except SolverError as exc2:
                        failure += f"; relaxed: {exc2}"
                    else:
                        failure = ""
                if failure:
                    if it == 1:
                        return StepInfo(failed=True, message=failure)
                    # A later linearisation failed: keep the last iterate, the solution of the previous QP (it met
                    # that linearisation's rows, exact for the joint rows, which are linear along the plan).
                    self.soft_first = bool(relaxed)
                    return StepInfo(active=[], relaxed=relaxed, message=f"{failure}; kept iteration {it - 1}",
                                    extra={"iterations": it - 1, "soft_solve": soft_solve, "predicted_xy": xy,
                                           "qp_failed_at": it})
                soft_solve = True
            dU = dU[:nU]
            U += dU.reshape(U.shape)
            g_lin = g + (ops.matvec(dU)[:mN] if ops is not None else top @ dU) if mN else g
            if np.max(np.abs(dU)) < p["tol"]:
                break
        # Active rows at the linearised solution of the last QP (and a nonzero multiplier, from the hard QP).
        stage_duals = None if duals is None else (duals[0], duals[1][:mN])
        if duals is not None and not (duals[0].any() or duals[1].any()):  # no multiplier: nothing active
            active: list[str] = []
        else:
            active = self._active_names(g_lin, U, duals, stage_duals, rate_bounds)
        self.soft_first = bool(relaxed)
        return StepInfo(active=active, relaxed=relaxed,
                        extra={"iterations": it, "soft_solve": soft_solve, "predicted_xy": xy})

    def _merit(self, res: np.ndarray, Uf: np.ndarray, g: np.ndarray, glo: np.ndarray, ghi: np.ndarray,
               weights: Weights) -> tuple[float, float]:
        """(violation, cost) of an iterate: the slack units by which its first stage's rows (as the QP bounds them,
        dampers included) are violated beyond rounding, and the QP's cost (halved, as the QP's). The boxes and the
        rate rows are linear, so every iterate meets them."""
        n2 = self.model.ns
        head, tail = res[:-n2], res[-n2:]
        fw = head if weights.feature is None else head * np.tile(weights.feature, self.model.N - 1)
        cost = 0.5 * (weights.stage * float(fw @ head) + float(tail @ (weights.terminal @ tail))
                      + weights.input * float(Uf @ Uf))
        # stage 1's rows only: what the robot executes next (the later stages are re-planned, and a relaxed QP may
        # plan them beyond a soft bound on purpose)
        m = self.rows.m
        if not m:
            return 0.0, cost
        lo, hi, g1 = glo[:m], ghi[:m], g[:m]
        # a row counts beyond rounding only: active_tol (1 + |bound|), as for the active rows
        tol = self.params["active_tol"] * (1.0 + np.minimum(np.abs(lo), np.abs(hi)))
        over = np.maximum(np.maximum(lo - g1, g1 - hi) - tol, 0.0) / self.units[:m]
        return float(over.sum()), cost

    @staticmethod
    def _pick_iterate(iterates: list[tuple[float, float, np.ndarray]]) -> np.ndarray:
        """The iterate kept when the iterations run out: the final one unless its first stage's rows are violated
        by more than ITERATE_VIOLATION slack units (0.1 px, 0.1 mm): then the cheapest of those within it, or the least
        violating. Only stage 1 counts, and only beyond that threshold: an exact penalty with slack_weight over every
        stage made the iterates' second-order violations, and the later stages a relaxed QP plans beyond a soft
        bound, outweigh the cost; the pick then fired on 891 steps of arms/ur5-elbow-fold and the run stalled."""
        if iterates[-1][0] <= ITERATE_VIOLATION:
            return iterates[-1][2]
        within = [it for it in iterates if it[0] <= ITERATE_VIOLATION]
        if within:
            return min(within, key=lambda it: it[1])[2]
        return min(iterates, key=lambda it: it[0])[2]

    def _stage_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The stage rows' bounds (N m,) of this iteration. Under move blocking, with the damper, the damped rows of
        stage 1 (evaluated at the end of the first control period: ``PredictionModel.first_period_rows``) are damped
        against their value now, ``g_1 + τ₁ (g_1 − g_now)`` within the bounds with τ₁ = damper_time / dt, written as
        bounds on g_1: ``(b + τ₁ g_now) / (1 + τ₁)``. The stages' own damper starts only at stage 2, a block
        later: without this row the first period approached a bound at any speed the plan could brake from over
        the later blocks, and the robot, which executes that period, could not (the hard QP then infeasible)."""
        model, d = self.model, self.damper
        g_now = getattr(model, "g_now", None)
        if d is None or g_now is None:
            return self.glo, self.ghi
        sel = np.flatnonzero(model.first_period_rows & d.damped)
        if not sel.size:
            return self.glo, self.ghi
        tau1 = float(self.params.get("damper_time_s", 0.0)) / model.dt
        glo, ghi = self.glo.copy(), self.ghi.copy()
        glo[sel] = (glo[sel] + tau1 * g_now[sel]) / (1.0 + tau1)
        ghi[sel] = (ghi[sel] + tau1 * g_now[sel]) / (1.0 + tau1)
        return glo, ghi

    def _active_names(self, g_lin: np.ndarray, U: np.ndarray, duals: tuple[np.ndarray, np.ndarray] | None,
                      stage_duals: tuple[np.ndarray, np.ndarray] | None,
                      rate_bounds: tuple[np.ndarray, np.ndarray] | None) -> list[str]:
        """Names of the rows and boxes met at the last QP's solution (with a multiplier of that side, when the
        duals are known); the rate rows by their constraint name."""
        p, model, mN = self.params, self.model, self.glo.size
        active = self.rows.active(model.N, g_lin, U.reshape(-1), p["active_tol"], stage_duals)
        if self.rates is not None and rate_bounds is not None:
            DU = self.rates.D @ U.reshape(-1)
            tol = p["active_tol"] * (1 + self.rates.limit)
            at = (DU >= rate_bounds[1] - tol) | (DU <= rate_bounds[0] + tol)
            if duals is not None:
                at &= duals[1][mN:] != 0
            active = sorted({*active, *(self.rates.names[i].split("@")[0] for i in np.flatnonzero(at))})
        return active

    def _solve_banded(self, qp: QP, Hk: np.ndarray, r: float, rows: CondensedRows | None) -> QPSolution | None:
        """The hard QP through its banded Hessian (``banded``; ``rows``: its rows in stage form, else ``qp.A``);
        None when that solver hands over to the dense one. Raises QPInfeasible when the rows cannot all hold."""
        try:
            return solve_dual_active_set(qp, BandedHessian(Hk, r), rows=rows, warm=self._warm)
        except StructuredFallback:
            self.banded_fallbacks += 1
            self._cooldown = WARM_COOLDOWN
            return None
        except QPInfeasible:
            self._last_active = 0
            self._warm = None
            raise

    def _rows_buffer(self, nU: int) -> np.ndarray:
        """The hard QP's row matrix (N m + needed rate rows, nU), reused: the rate rows (constant) are written
        once below the stage rows, which each iteration overwrites."""
        if self._A is None:
            mN = self.glo.size
            D = np.zeros((0, nU)) if self.rates is None else self.rates.D[self.rates.needed]
            self._A = np.zeros((mN + D.shape[0], nU))
            self._A[mN:] = D
        return self._A

    def _expand(self, signs: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray] | None:
        """Dual signs of the hard QP's rows placed on the full row set (zero on the implied rows it left out)."""
        if signs is None or self._keep is None:
            return signs
        rows = np.zeros(self._keep.size)
        rows[self._keep] = signs[1]
        return signs[0], rows

    def _sparse_step(self, U: np.ndarray, P: np.ndarray, ref: np.ndarray, weights: Weights,
                     rate_bounds: tuple[np.ndarray, np.ndarray] | None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None] | None:
        """One iteration on the stage-form QP: (δU, linearised stage rows, features, dual signs), or None
        when it fails (the caller then takes the condensed QP and its relaxed form)."""
        assert self.sparse is not None
        lin = self.model.linearise(U, P)
        Uf = U.reshape(-1)
        glo, ghi = self._stage_bounds()
        qp = self.sparse.qp(lin, Uf, ref, weights.stage, weights.terminal, weights.input, self.lb, self.ub,
                            glo, ghi, rate_bounds, weights.feature)
        try:
            sol = self.backend.solve(qp)
        except SolverError:
            return None
        nU = Uf.size
        x = self.sparse.natural(sol.x)
        signs = sol.active()
        duals = None if signs is None else (self.sparse.natural(signs[0])[:nU], signs[1])
        return x[:nU], self.sparse.stage_rows(lin, x), lin.xy, duals

    def _solve_soft(self, qp: QP) -> tuple[np.ndarray, dict[str, float]]:
        """The QP with one slack per soft constraint, the rate rows hard; when that fails, with one slack for the
        rate rows too. Raises SolverError when both fail."""
        nU = qp.f.size
        x = None
        for i, (soft_rows, units_i, ns) in enumerate(self.relaxations):
            try:
                x = self.backend.solve(with_slack(qp, soft_rows, units_i, ns, self.params["slack_weight"])).x
                break
            except SolverError:
                if i == len(self.relaxations) - 1:
                    raise
        assert x is not None
        rows = np.flatnonzero(soft_rows >= 0)
        dU, s = x[:nU], x[nU:]
        relaxed: dict[str, float] = {}
        lin = qp.A @ dU
        exceed = np.maximum(lin - qp.hi, qp.lo - lin)
        names = self.row_names
        for i in rows[exceed[rows] > 1e-9]:
            relaxed[names[i]] = max(relaxed.get(names[i], 0.0), float(exceed[i]))
        units = {c.name: c.slack_unit for c in self.rows.soft_cons} | {"input_rate": RATE_SLACK_UNIT}
        for j, name in enumerate(self.soft_cons[:ns]):
            if s[j] > 1e-9 and not any(k.startswith(name) for k in relaxed):
                relaxed[name] = float(s[j] * units.get(name, 1.0))
        return dU, relaxed

