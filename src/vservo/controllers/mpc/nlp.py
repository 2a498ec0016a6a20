"""The MPC through CasADi's ``nlpsol`` (ipopt, or sqpmethod with a conic backend) on the SQP path's NLP.

The cost is multiplied by a per-step factor that gives its Hessian a unit mean diagonal on the
frozen model (in normalised image units it is O(1e-3): absolute tolerances and an identity
initial Hessian would be meaningless), and both solvers get the Gauss–Newton Hessian of the
residuals as ``hess_lag`` (the exact Hessian is indefinite away from the optimum and needs the
kinematics' second derivatives). Their functions (cost and rows with derivatives, the Hessian) are
MX graphs over one stage's SX function (:meth:`PredictionModel.horizon_mx`), compiled and cached
like the ``sqp`` path's. When the iteration limit is hit (or the step vanishes), the last iterate
is used only if it is finite, within every bound and lowers the cost of the warm start.

Two NLPs are kept, without and with the slacks of the soft constraints; after a step that needed
slack the soft one goes first, since its ℓ1 penalty is exact and an NLP solver is slow to prove
infeasibility.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import casadi as cs
import numpy as np

from ...constraints import image_jacobian
from ...mpc_codegen import load_or_compile, structure_key
from ...qpsolve import slack_rows
from ...state import ServoState
from ..base import StepInfo
from .damper import SoftDamper
from .models import BIG, PredictionModel
from .rates import InputRates
from .sqp import Weights

NLP_TOL_PR = 1e-6  # primal feasibility of nlpsol solutions, in the rows' units (px, m, rad)
IPOPT_ITER_PER_SQP_ITER = 10  # ipopt's iteration budget per unit of max_iter (interior point takes more)
#: nlpsol statuses after which the last iterate may still be used (see MPC._usable)
INEXACT_OK = ("Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small")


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


def _returning(fn: cs.Function) -> Callable[[], cs.Function]:
    """A builder for ``load_or_compile`` that returns the function already built."""
    return lambda: fn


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


@dataclass
class NlpProblem:
    """One nlpsol problem of the MPC and its numeric data."""

    solver: cs.Function
    eval: cs.Function  # (x, p) -> (cost, stage rows)
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    ns: int  # slack variables
    n_soft_rows: int  # lower rows appended for the soft rows with a lower bound
    lam: tuple[np.ndarray, np.ndarray] | None = None  # warm start (lam_x, lam_g)


class NlpSolver:
    """The hard and the soft NLP of the horizon for ``casadi.nlpsol`` (module docstring)."""

    def __init__(self, model: PredictionModel, backend: str, params: dict[str, Any],
                 rates: InputRates | None = None) -> None:
        self.model = model
        self.rates = rates if rates is not None and rates.rows else None
        self.rows = model.rows
        self.params = params
        self.qp_backend = backend
        self.Tp = model.Tp
        self.codegen: dict[str, Any] = {"status": "none", "compile_time_s": 0.0, "build_time_s": 0.0,
                                        "functions": {}}
        self.problems = {"hard": self._make_nlp(soft=False)}
        if self.rows.soft_cons:
            self.problems["soft"] = self._make_nlp(soft=True)
        order = ("interpreted", "compiled", "cached", "memory")  # the set's status: its least ready function
        self.codegen["status"] = min((f["status"] for f in self.codegen["functions"].values()), key=order.index)
        self.codegen["message"] = f"{params['solver']} through casadi.nlpsol, Gauss-Newton Hessian"
        self._glo, self._ghi = np.tile(self.rows.g_lo, model.N), np.tile(self.rows.g_hi, model.N)
        self._soft_first = False
        self._c_prints = params["solver"] == "sqpmethod" and backend == "osqp"

    def _make_nlp(self, soft: bool) -> NlpProblem:
        """One NLP: the ``sqp`` path's cost and rows, scaled, with a Gauss–Newton Hessian, its functions
        generated as C and compiled (cached on disk like the ``sqp`` path's).

        - The cost is multiplied by a per-step factor ``c`` (a parameter, :meth:`scale`) that gives its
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
        S, R = self.model, self.rows
        p = self.params
        solver = p["solver"]
        N, nv, n = S.N, S.nv, S.n
        ns = len(R.soft_cons) if soft else 0
        nU = N * nv
        npar = S.n_params + 2 * n * N + 1 + 4 * n * n + 2 * n + 1 + 1
        x = cs.MX.sym("x", nU + ns)
        par = cs.MX.sym("p", npar)
        U, s = cs.reshape(x[:nU], nv, N), x[nU:]
        o = S.n_params
        P, ref = par[:o], cs.reshape(par[o:o + 2 * n * N], 2 * n, N)  # the reference features, stage by stage
        o += 2 * n * N
        sw = par[o]  # √(stage weight)
        Ph = cs.reshape(par[o + 1:o + 1 + 4 * n * n], 2 * n, 2 * n)  # √(terminal weight matrix)
        sf = par[o + 1 + 4 * n * n:o + 1 + 4 * n * n + 2 * n]  # √(each feature coordinate's weight)
        sr, c = par[npar - 2], par[npar - 1]  # √(input weight), cost scale
        xs, gs = S.horizon_mx(U, P)
        damper = SoftDamper.make(S, self.rates, p)
        if damper is not None:  # the sqp path's velocity dampers on the soft rows
            gs = damper.apply_mx(gs)
        E = xs - ref
        # ½|res|² is the sqp path's cost: (w Σ_{k<N} |e_k|²_F + e_Nᵀ P_T e_N + r |U|²) / 2.
        res = cs.vertcat(sw * cs.vec(E[:, :-1] * cs.repmat(sf, 1, N - 1)), Ph @ E[:, -1], sr * cs.vec(U))
        sweight = p["slack_weight"]
        f = c * (0.5 * cs.sumsqr(res) + sweight * (cs.sumsqr(s) + cs.sum1(s)))
        gv = cs.vec(gs)
        glo, ghi = np.tile(R.g_lo, N), np.tile(R.g_hi, N)
        cols = np.tile(R.slack_col, N)
        units = np.tile(R.slack_unit, N)
        gc = gv
        if damper is not None:  # each damped row divided by 1 + τ (bounds and slack units alike): the plain scale
            sc = 1.0 / damper.row_scale()
            gc = gv * cs.DM(sc)
            glo = np.where(glo <= -BIG, glo, glo * sc)
            ghi = np.where(ghi >= BIG, ghi, ghi * sc)
            units = units * sc
        n_low = 0
        if soft and ns:
            Es, low, lbg, ubg = slack_rows(glo, ghi, cols, units, ns)
            loosen = cs.DM(Es) @ s
            g = cs.vertcat(gc - loosen, (gc + loosen)[low.tolist()])
            n_low = int(low.size)
        else:
            g, lbg, ubg = gc, glo.copy(), ghi.copy()
        n_rate = self.rates.rows if self.rates is not None else 0
        if self.rates is not None and n_rate:  # the rate rows (hard), their bounds set each step
            g = cs.vertcat(g, cs.DM(self.rates.D) @ x[:nU])
            lbg, ubg = np.concatenate([lbg, np.zeros(n_rate)]), np.concatenate([ubg, np.zeros(n_rate)])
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
            cf = load_or_compile(fn.name(), key, _returning(fn), compile=p["compile"])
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
        lbx = np.concatenate([np.tile(R.lb_u, N), np.zeros(ns)])
        ubx = np.concatenate([np.tile(R.ub_u, N), np.full(ns, np.inf)])
        lbx[lbx <= -BIG] = -np.inf
        ubx[ubx >= BIG] = np.inf
        return NlpProblem(solver_fn, ready["eval"], lbx, ubx, lbg, ubg, ns, n_low)

    def scale(self, state: ServoState, weights: Weights) -> float:
        """Factor giving the cost's Gauss–Newton Hessian a mean diagonal of one on the frozen model.

        With s_k ≈ s_0 + Tp B Σ_{j<k} u_j (B = L J), trace(JᵣᵀJᵣ) has a closed form:
        stages w Tp² |B|²_F N(N−1)/2 (B's rows weighted by the features' weights), terminal N Tp² tr(Bᵀ P_T B),
        inputs r N nv. ``state`` has every target point (``MPC.complete``).
        """
        w, PT, r = weights.stage, weights.terminal, weights.input
        S = self.model
        N = S.N
        B = image_jacobian(state)
        Bw = B if weights.feature is None else B * np.sqrt(weights.feature)[:, None]
        Tp2 = self.Tp * self.Tp
        trace = (w * Tp2 * float(np.sum(Bw * Bw)) * N * (N - 1) / 2 + N * Tp2 * float(np.sum(B * (PT @ B)))
                 + r * N * S.nv)
        return N * S.nv / trace if trace > 0 and np.isfinite(trace) else 1.0

    def parameters(self, state: ServoState, P: np.ndarray, ref: np.ndarray, weights: Weights
                   ) -> tuple[np.ndarray, float]:
        """The NLP's parameter vector of this step (model parameters P, reference (N, 2n), weights, scale)
        and the scale."""
        w, PT, r = weights.stage, weights.terminal, weights.input
        d, V = np.linalg.eigh(0.5 * (PT + PT.T))
        Ph = (V * np.sqrt(np.maximum(d, 0.0))) @ V.T
        c = self.scale(state, weights)
        sf = np.ones(2 * self.model.n) if weights.feature is None else np.sqrt(weights.feature)
        return np.concatenate([P, np.asarray(ref, dtype=float).reshape(-1), [np.sqrt(w)], Ph.ravel(order="F"),
                               sf, [np.sqrt(r)], [c]]), c

    def solve(self, state: ServoState, U: np.ndarray, P: np.ndarray, ref: np.ndarray, weights: Weights,
              rate_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> StepInfo:
        """Solve from U (N, nv), updated in place on success, towards the features ref (N, 2n)."""
        S, R = self.model, self.rows
        N, nv = S.N, S.nv
        nU = N * nv
        pvec, c = self.parameters(state, P, ref, weights)
        if self.rates is not None and rate_bounds is not None:
            for nlp in self.problems.values():
                nlp.lbg[-self.rates.rows:], nlp.ubg[-self.rates.rows:] = rate_bounds
        solver = self.params["solver"]
        tried = []
        # After a step that needed slack, the soft NLP goes first: its ℓ1 penalty is exact, so it returns
        # the hard solution once that exists, and an NLP solver spends many iterations proving infeasibility.
        order = ("soft", "hard") if self._soft_first else ("hard", "soft")
        for tag in order:
            if tag not in self.problems:
                continue
            nlp = self.problems[tag]
            x0 = np.concatenate([U.reshape(-1), np.zeros(nlp.ns)])
            warm = {} if nlp.lam is None else {"lam_x0": nlp.lam[0], "lam_g0": nlp.lam[1]}
            with _quiet_fd1() if self._c_prints else contextlib.nullcontext():
                sol = nlp.solver(x0=x0, p=pvec, lbx=nlp.lbx, ubx=nlp.ubx, lbg=nlp.lbg, ubg=nlp.ubg, **warm)
            stats = nlp.solver.stats()
            status, iters = stats.get("return_status", ""), int(stats.get("iter_count", 0))
            tried.append(f"{tag}: {status} after {iters} iterations")
            usable = self.usable(nlp, sol, stats, x0, pvec)
            if not usable:
                nlp.lam = None
                continue
            xopt = np.asarray(sol["x"]).reshape(-1)
            U[:] = xopt[:nU].reshape(N, nv)
            nlp.lam = self._shift_multipliers(nlp, np.asarray(sol["lam_x"]).reshape(-1),
                                              np.asarray(sol["lam_g"]).reshape(-1))
            relaxed: dict[str, float] = {}
            for j, cn in enumerate(R.soft_cons[:nlp.ns]):
                if xopt[nU + j] > 1e-9:
                    relaxed[cn.name] = float(xopt[nU + j] * cn.slack_unit)
            self._soft_first = bool(relaxed)
            g_stage = np.asarray(nlp.eval(xopt, pvec)[1]).reshape(-1)
            active = R.active(N, g_stage, xopt[:nU], self.params["active_tol"])
            return StepInfo(active=active, relaxed=relaxed,
                            extra={"iterations": iters, "soft_solve": tag == "soft", "return_status": status,
                                   "inexact": not stats["success"], "cost": float(sol["f"]), "cost_scale": c,
                                   "codegen": self.codegen["status"]})
        return StepInfo(failed=True, message=f"mpc/{solver}: " + "; ".join(tried))

    def usable(self, nlp: NlpProblem, sol: Mapping[str, Any], stats: Mapping[str, Any], x0: np.ndarray,
                pvec: np.ndarray) -> bool:
        """A converged solution or, after an iteration limit or a vanishing step, a finite iterate within the
        bounds that lowers the cost of the warm start (or is feasible where the warm start is not, or, after a
        vanishing step, does not raise it)."""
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
        if stats.get("return_status", "") == "Search_Direction_Becomes_Too_Small" and f_x[0] <= f0[0]:
            return True  # no step left from a feasible point: the warm start was already the solution
        return bool(f_x[0] < f0[0]) or self._violation(nlp, x0, g0) > NLP_TOL_PR

    def _violation(self, nlp: NlpProblem, x: np.ndarray, g_stage: np.ndarray) -> float:
        """Largest bound violation of x: boxes, and stage rows (soft rows loosened by their slack)."""
        S, R = self.model, self.rows
        nU = S.N * S.nv
        v = max(float(np.max(nlp.lbx - x, initial=0.0)), float(np.max(x - nlp.ubx, initial=0.0)))
        if g_stage.size:
            loosen = np.zeros(g_stage.size)
            if nlp.ns:
                cols = np.tile(R.slack_col, S.N)
                rows = cols >= 0
                loosen[rows] = x[nU:][cols[rows]] * np.tile(R.slack_unit, S.N)[rows]
            v = max(v, float(np.max(g_stage - self._ghi - loosen)), float(np.max(self._glo - g_stage - loosen)))
        if self.rates is not None:
            DU = self.rates.D @ x[:nU]
            lo, hi = nlp.lbg[-self.rates.rows:], nlp.ubg[-self.rates.rows:]
            v = max(v, float(np.max(DU - hi)), float(np.max(lo - DU)))
        return v

    def _shift_multipliers(self, nlp: NlpProblem, lam_x: np.ndarray, lam_g: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """The next step's warm-start multipliers: shifted by one stage like U, the last stage's kept."""
        S = self.model
        N, nv, m = S.N, S.nv, S.m
        if round(S.Tp / S.dt) != 1:  # a stage of several control periods: the shift is partial
            return lam_x, lam_g
        lx = lam_x.copy()
        lx[:(N - 1) * nv] = lam_x[nv:N * nv]
        lg = lam_g.copy()
        lg[:(N - 1) * m] = lam_g[m:N * m]  # one row per stage row, stage-major
        ms = nlp.n_soft_rows // N  # then the lower rows of the soft ones, stage-major
        lg[N * m:N * m + (N - 1) * ms] = lam_g[N * m + ms:N * m + N * ms]
        return lx, lg
