"""One QP backend layer, shared by the ``qp`` and ``mpc`` controllers.

Every QP here is::

    minimise  ½ xᵀ H x + fᵀ x
    s.t.      lo <= A x <= hi     (two-sided rows; ±BIG or ±inf for a missing side)
              lb <=   x <= ub

A backend is made by name from a registry (:func:`make_backend`): ``daqp-native`` (DAQP's dense
call, warm-started from the previous active set), ``osqp-native`` (OSQP set up once per shape, then
updated and warm-started), ``piqp-native`` (PIQP's sparse interior point with its multistage KKT solver,
set up once per sparsity pattern: the MPC's stage-form QP in time linear in the horizon), and every
``qpsolvers`` backend installed (through
``qpsolvers.solve_problem``, which also returns the duals). Optional backends register themselves
when their package imports; an unknown or missing name raises :class:`UnknownBackend`, whose
message lists the installed backends and says how to install the one asked for.

Failures are typed (the root is :class:`vservo.errors.SolverError`): :class:`QPInfeasible` when the
backend reports no feasible point (or finds none), :class:`QPFailed` for anything else, including
an exception raised inside the backend (kept as ``__cause__``). A backend's own exceptions never
leak. A :class:`QPSolution` carries the duals where the backend gives them (sign convention:
positive at an upper bound, negative at a lower one), from which :meth:`QPSolution.active` reads
the active set.

:func:`with_slack` builds the relaxed problem of a QP whose soft rows may each be loosened by a
slack of their constraint (one slack per soft constraint), used by both controllers.
"""

from __future__ import annotations

import functools
import importlib
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from .errors import SolverError

__all__ = ["BIG", "QP", "Backend", "QPFailed", "QPInfeasible", "QPSolution", "UnknownBackend", "available_backends",
           "make_backend", "register_backend", "slack_rows", "unregister_backend", "with_slack"]

BIG = 1e20  # stands for an infinite bound (some backends reject inf)
_FINITE = 1e19  # a bound at or beyond this is absent


class QPInfeasible(SolverError):
    """The backend found no point satisfying the constraints. ``status`` is the backend's own word for it."""

    def __init__(self, solver: str, status: str) -> None:
        self.status = status
        super().__init__(solver, f"infeasible ({status})")


class QPFailed(SolverError):
    """The backend failed for another reason (iteration limit, numerical trouble, an exception: ``__cause__``)."""

    def __init__(self, solver: str, status: str) -> None:
        self.status = status
        super().__init__(solver, status)


class UnknownBackend(SolverError):
    """No backend of this name is installed; ``available`` lists those that are, ``install`` how to get it."""

    def __init__(self, solver: str, available: tuple[str, ...], install: str | None) -> None:
        self.available = available
        self.install = install
        how = f"install it with `{install}`" if install else "it is not a QP backend vservo knows"
        super().__init__(solver, f"not installed: {how} (installed: {', '.join(available) or 'none'})")


@dataclass
class QP:
    """min ½xᵀHx + fᵀx s.t. lo <= A x <= hi, lb <= x <= ub (module docstring)."""

    H: np.ndarray
    f: np.ndarray
    A: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    Aeq: Any = None  # optional equality rows Aeq x = beq (qpsolvers backends)
    beq: np.ndarray | None = None


@dataclass
class QPSolution:
    """A solution and, where the backend gives them, its duals (> 0 at an upper bound, < 0 at a lower one)."""

    x: np.ndarray
    lam_box: np.ndarray | None = None  # (n,) of lb <= x <= ub
    lam_rows: np.ndarray | None = None  # (m,) of lo <= A x <= hi

    @property
    def has_duals(self) -> bool:
        return self.lam_box is not None and self.lam_rows is not None

    def active(self, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
        """(box, rows) as int arrays: +1 where the upper bound is active, -1 the lower, 0 inactive
        (a multiplier of magnitude above ``tol``); None without duals."""
        if self.lam_box is None or self.lam_rows is None:
            return None
        return (np.sign(self.lam_box) * (np.abs(self.lam_box) > tol)).astype(int), \
            (np.sign(self.lam_rows) * (np.abs(self.lam_rows) > tol)).astype(int)


class Backend(ABC):
    """A QP solver by name; keeps what it warm-starts from between calls."""

    name: str

    @abstractmethod
    def _solve(self, qp: QP) -> QPSolution:
        """The backend's own call; raises QPInfeasible / QPFailed or anything (wrapped by solve)."""

    def solve(self, qp: QP) -> QPSolution:
        """Solve ``qp``; raises :class:`QPInfeasible` or :class:`QPFailed`, never the backend's exceptions."""
        try:
            sol = self._solve(qp)
        except SolverError:
            raise
        except Exception as exc:  # noqa: BLE001 (a backend's exception never leaks)
            raise QPFailed(self.name, f"{type(exc).__name__}: {exc}") from exc
        if sol.x is None or not np.all(np.isfinite(sol.x)):
            raise QPFailed(self.name, "non-finite solution")
        return sol


# ------------------------------------------------------------------------------------------------ DAQP
class DaqpNative(Backend):
    """DAQP's dense interface: bounds first (simple bounds on x), then the rows.

    Warm start: DAQP is a dual active-set method, so it starts from the previous solve's active set
    of the same shape (sense flags ACTIVE, plus LOWER at a lower bound, from the multipliers' signs);
    a warm solve that fails is retried cold.
    """

    name = "daqp-native"
    _ACTIVE, _LOWER = 1, 2
    _INFEASIBLE = -1

    def __init__(self, warm: bool = True) -> None:
        from ctypes import c_int

        import daqp

        self.warm = warm
        self._daqp = daqp.solve
        self._c_int = c_int
        self._sense: dict[tuple[int, int], np.ndarray] = {}  # per shape, a valid working set

    def _solve(self, qp: QP) -> QPSolution:
        if qp.Aeq is not None:
            raise QPFailed(self.name, "equality rows need a qpsolvers backend")
        nz, m = qp.f.size, qp.lo.size
        bu = np.concatenate([qp.ub, qp.hi])
        bl = np.concatenate([qp.lb, qp.lo])
        warm_ws = self._sense.pop((nz, m), None) if self.warm else None
        exitflag = -99
        if warm_ws is not None:  # the binding leaves sense unchanged
            x, _, exitflag, info = self._daqp(qp.H, qp.f, qp.A, bu, bl, warm_ws)
        ws: np.ndarray = warm_ws if warm_ws is not None and exitflag >= 1 else np.zeros(nz + m, dtype=self._c_int)
        if exitflag < 1:  # cold, or a stale working set misled DAQP: start cold once
            x, _, exitflag, info = self._daqp(qp.H, qp.f, qp.A, bu, bl, ws)
        if exitflag < 1:
            if exitflag == self._INFEASIBLE:
                raise QPInfeasible(self.name, f"exitflag {exitflag}")
            raise QPFailed(self.name, f"exitflag {exitflag}")
        lam = np.asarray(info["lam"], dtype=np.float64)
        if self.warm:
            ws[:] = lam != 0.0  # ACTIVE
            ws[lam < 0.0] = self._ACTIVE | self._LOWER
            self._sense[(nz, m)] = ws
        return QPSolution(np.asarray(x, dtype=float), lam[:nz].copy(), lam[nz:].copy())


# ------------------------------------------------------------------------------------------------ OSQP
# OSQP accuracy, without polishing (its C code prints a line each step it finds nothing to polish,
# whatever `verbose` says).
OSQP_SETTINGS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": False, "max_iter": 20000}


class OsqpNative(Backend):
    """OSQP set up once per problem shape (dense sparsity pattern), then updated and warm-started each call."""

    name = "osqp-native"

    def __init__(self, warm: bool = True) -> None:
        import osqp
        from scipy import sparse

        self.warm = warm
        self._osqp, self._sparse = osqp, sparse
        self._solvers: dict[tuple[int, int], Any] = {}

    def _solve(self, qp: QP) -> QPSolution:
        if qp.Aeq is not None:
            raise QPFailed(self.name, "equality rows need a qpsolvers backend")
        nz, m = qp.f.size, qp.lo.size
        A = np.vstack([np.eye(nz), qp.A])
        lo = np.concatenate([qp.lb, qp.lo])
        up = np.concatenate([qp.ub, qp.hi])
        lo = np.where(lo <= -_FINITE, -np.inf, lo)
        up = np.where(up >= _FINITE, np.inf, up)
        Pu = np.triu(qp.H)
        entry = self._solvers.get((nz, m))
        if entry is None:
            sp = self._sparse
            triu_idx = np.triu(np.ones((nz, nz), dtype=bool)).T  # column-major order of the upper triangle
            # Every entry is structural (ones pattern), so values can change freely without a new setup.
            P_pat = sp.csc_matrix(np.triu(np.ones((nz, nz))))
            A_pat = sp.csc_matrix(np.ones_like(A))
            P_pat.data = Pu.T[triu_idx]
            A_pat.data = A.T.ravel()
            solver = self._osqp.OSQP()
            solver.setup(P_pat, qp.f, A_pat, lo, up, verbose=False, warm_starting=self.warm, **OSQP_SETTINGS)
            entry = self._solvers[(nz, m)] = (solver, triu_idx)
        else:
            solver, triu_idx = entry
            solver.update(q=qp.f, l=lo, u=up, Px=Pu.T[triu_idx], Ax=A.T.ravel())
        res = solver.solve(raise_error=False)  # a failure is a status here, not an exception
        status = str(res.info.status)
        if "infeasible" in status:
            raise QPInfeasible(self.name, status)
        if status not in ("solved", "solved inaccurate") or res.x is None:
            raise QPFailed(self.name, status)
        y = np.asarray(res.y, dtype=float)
        return QPSolution(np.asarray(res.x, dtype=float), y[:nz].copy(), y[nz:].copy())


# ------------------------------------------------------------------------------------------------ PIQP
# (1e-8, 1e-9) left the free camera's first step in the exponential chart (mpc.free_chart, its states O(Tp u))
# 1.4e-4 m/s from DAQP's; 1e-10 meets it to 1e-6 at the same median step time at N = 40 (measured)
PIQP_SETTINGS: dict[str, float] = {"eps_abs": 1e-10, "eps_rel": 1e-11}


class PiqpNative(Backend):
    """PIQP's sparse interior point, set up once per sparsity pattern and then updated in place, with its multistage
    KKT solver: on a QP in stage form (the MPC's ``qp_form = "sparse"``: states and inputs, the dynamics as
    equality rows) the KKT matrix is block-banded and it factorises it in time linear in the horizon. Two-sided
    rows and boxes as they are (PIQP takes both); no warm start (an interior point starts from the centre)."""

    name = "piqp-native"

    def __init__(self, warm: bool = True) -> None:
        import piqp
        from scipy import sparse

        self._piqp, self._sparse = piqp, sparse
        self._solver: Any = None
        self._pattern: tuple[Any, ...] | None = None

    def _solve(self, qp: QP) -> QPSolution:
        sp = self._sparse
        P = sp.triu(sp.csc_matrix(qp.H), format="csc")  # PIQP reads the upper triangle
        G = sp.csc_matrix(qp.A)
        A = None if qp.Aeq is None else sp.csc_matrix(qp.Aeq)
        b = None if qp.beq is None else np.asarray(qp.beq, dtype=float)

        def inf(a: np.ndarray) -> np.ndarray:  # an absent bound as inf (PIQP fails on 1e20)
            a = np.asarray(a, dtype=float)
            return np.where(a <= -_FINITE, -np.inf, np.where(a >= _FINITE, np.inf, a))

        args = {"P": P, "c": np.asarray(qp.f, dtype=float), "A": A, "b": b, "G": G, "h_l": inf(qp.lo),
                "h_u": inf(qp.hi), "x_l": inf(qp.lb), "x_u": inf(qp.ub)}
        pattern = tuple((m.shape, m.indptr.tobytes(), m.indices.tobytes()) if m is not None else None
                        for m in (P, G, A))
        if self._solver is None or pattern != self._pattern:  # a new structure: set up (and analyse) again
            solver = self._piqp.SparseSolver()
            solver.settings.verbose = False
            multistage = getattr(self._piqp.KKTSolver, "sparse_multistage", None)  # PIQP >= 0.7
            if multistage is not None:
                solver.settings.kkt_solver = multistage
            for key, value in PIQP_SETTINGS.items():
                setattr(solver.settings, key, value)
            solver.setup(**args)
            self._solver, self._pattern = solver, pattern
        else:
            self._solver.update(**args)
        status = self._solver.solve()
        piqp = self._piqp
        if status in (piqp.PIQP_PRIMAL_INFEASIBLE, piqp.PIQP_DUAL_INFEASIBLE):
            raise QPInfeasible(self.name, str(status))
        if status != piqp.PIQP_SOLVED:
            raise QPFailed(self.name, str(status))
        r = self._solver.result
        lam_rows = np.asarray(r.z_u, dtype=float) - np.asarray(r.z_l, dtype=float)
        lam_box = np.asarray(r.z_bu, dtype=float) - np.asarray(r.z_bl, dtype=float)
        return QPSolution(np.array(r.x, dtype=float), lam_box, lam_rows)


# ------------------------------------------------------------------------------------------------ qpsolvers
# Backends whose qpsolvers interface uses a primal start (the others ignore or warn about it).
_WARM_START = {"osqp", "proxqp", "daqp", "qpoases", "highs", "piqp", "qpalm", "scs"}
# qpsolvers backends that expect scipy.sparse matrices.
_SPARSE = {"osqp", "clarabel", "scs", "qpalm", "piqp", "highs", "mosek", "gurobi", "ecos", "cvxopt"}
# piqp at its defaults (1e-8, 1e-9) stopped 2 % away on the MPC's stage-form QP with its variables stage by stage
_SETTINGS: dict[str, dict[str, Any]] = {"osqp": OSQP_SETTINGS, "proxqp": {"eps_abs": 1e-9},
                                      "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
                                      "qpalm": {"eps_abs": 1e-8, "eps_rel": 1e-8}}


class Qpsolvers(Backend):
    """A backend through ``qpsolvers.solve_problem``: one-sided rows, warm start where the backend takes one."""

    def __init__(self, solver: str, warm: bool = True) -> None:
        import qpsolvers

        self._qpsolvers = qpsolvers
        self.name = solver
        self.warm = warm and solver in _WARM_START
        self.sparse = solver in _SPARSE
        self.kwargs = dict(_SETTINGS.get(solver, {}))
        self.x0: np.ndarray | None = None

    def _solve(self, qp: QP) -> QPSolution:
        from scipy import sparse

        up, dn = qp.hi < _FINITE, qp.lo > -_FINITE
        if sparse.issparse(qp.A):
            A = sparse.csr_matrix(qp.A)
            G = sparse.vstack([A[np.flatnonzero(up)], -A[np.flatnonzero(dn)]], format="csc")
        else:
            G = np.vstack([qp.A[up], -qp.A[dn]])
        h = np.concatenate([qp.hi[up], -qp.lo[dn]])
        # An absent bound as inf: every backend takes it (piqp fails on 1e20, clarabel on 1e9).
        lb = np.where(qp.lb <= -_FINITE, -np.inf, qp.lb)
        ub = np.where(qp.ub >= _FINITE, np.inf, qp.ub)
        P, Aeq = qp.H, qp.Aeq
        if self.sparse:
            P, G = sparse.csc_matrix(P), sparse.csc_matrix(G)
            Aeq = None if Aeq is None else sparse.csc_matrix(Aeq)
        elif sparse.issparse(P):  # a dense backend given a sparse problem
            # (QP's fields are typed as arrays; here they hold scipy matrices, which mypy cannot narrow to)
            P, G = cast(Any, P).toarray(), cast(Any, G).toarray() if sparse.issparse(G) else G
            Aeq = None if Aeq is None else cast(Any, Aeq).toarray() if sparse.issparse(Aeq) else Aeq
        x0 = self.x0 if self.warm and self.x0 is not None and self.x0.size == qp.f.size else None
        problem = self._qpsolvers.Problem(P, qp.f, G if h.size else None, h if h.size else None, Aeq, qp.beq,
                                          lb=lb, ub=ub)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an infeasible hard problem is expected (the soft one follows)
            sol = self._qpsolvers.solve_problem(problem, solver=self.name, initvals=x0, **self.kwargs)
        if not sol.found or sol.x is None:
            raise QPInfeasible(self.name, "no solution found")
        self.x0 = np.asarray(sol.x, dtype=float)
        lam_rows = lam_box = None
        if sol.z is not None and sol.z_box is not None and h.size == np.size(sol.z):
            z = np.asarray(sol.z, dtype=float)
            nup = int(up.sum())
            lam_rows = np.zeros(qp.lo.size)
            lam_rows[up] += z[:nup]
            lam_rows[dn] -= z[nup:]
            lam_box = np.asarray(sol.z_box, dtype=float)
        elif sol.z_box is not None and h.size == 0:
            lam_rows, lam_box = np.zeros(0), np.asarray(sol.z_box, dtype=float)
        return QPSolution(self.x0.copy(), lam_box, lam_rows)


# ------------------------------------------------------------------------------------------------ registry
@dataclass(frozen=True)
class _Entry:
    factory: Callable[[bool], Backend]
    module: str  # the package that must import for the backend to be available


_REGISTRY: dict[str, _Entry] = {}
# pip commands of the backends vservo knows how to use (qpsolvers names, and the native ones).
INSTALL: dict[str, str] = {
    "daqp-native": "pip install daqp", "osqp-native": "pip install osqp", "piqp-native": "pip install piqp",
    "daqp": "pip install daqp",
    "osqp": "pip install osqp", "proxqp": "pip install proxsuite", "clarabel": "pip install clarabel",
    "piqp": "pip install piqp", "qpalm": "pip install qpalm", "highs": "pip install highspy",
    "scs": "pip install scs", "ecos": "pip install ecos", "cvxopt": "pip install cvxopt",
    "quadprog": "pip install quadprog", "qpoases": "pip install qpoases", "hpipm": "pip install hpipm_python",
    "gurobi": "pip install gurobipy", "mosek": "pip install mosek", "qpswift": "pip install qpSWIFT",
    "kvxopt": "pip install kvxopt", "sip": "pip install sip-python",
}


def register_backend(name: str, factory: Callable[[bool], Backend], module: str = "") -> None:
    """Make a backend available by name: ``factory(warm)`` builds it when ``module`` (if given) imports."""
    _REGISTRY[name] = _Entry(factory, module)


def unregister_backend(name: str) -> None:
    """Forget a backend registered by name (no error if absent)."""
    _REGISTRY.pop(name, None)


def _importable(module: str) -> bool:
    if not module:
        return True
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


def _qpsolvers_backend(name: str, warm: bool) -> Backend:
    """The qpsolvers backend ``name`` (the registry's factory, with the name bound)."""
    return Qpsolvers(name, warm)


register_backend("daqp-native", DaqpNative, "daqp")
register_backend("osqp-native", OsqpNative, "osqp")
register_backend("piqp-native", PiqpNative, "piqp")
try:
    import qpsolvers as _qps

    for _name in _qps.available_solvers:
        register_backend(_name, functools.partial(_qpsolvers_backend, _name), "qpsolvers")
except ImportError:  # pragma: no cover (qpsolvers is a dependency)
    pass


def available_backends() -> tuple[str, ...]:
    """Names of the installed backends, in registration order."""
    return tuple(n for n, e in _REGISTRY.items() if _importable(e.module))


def make_backend(name: str, warm: bool = True) -> Backend:
    """The backend ``name``, warm-starting between calls when ``warm``; :class:`UnknownBackend` if absent."""
    entry = _REGISTRY.get(name)
    if entry is None or not _importable(entry.module):
        raise UnknownBackend(name, available_backends(), INSTALL.get(name))
    return entry.factory(warm)


def slack_rows(lo: np.ndarray, hi: np.ndarray, slack_col: np.ndarray, unit: np.ndarray, n_slack: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows of a relaxed problem, for rows ``lo <= g <= hi`` of which the soft ones (``slack_col[i] >= 0``)
    may each be exceeded by ``unit[i]·s[slack_col[i]]``, ``s >= 0``.

    Returns ``(E, low, lo2, hi2)``: the relaxed rows are ``[g − E s; g[low] + E[low] s]`` within
    ``lo2 <= · <= hi2``: a soft row keeps its upper side loosened in the first block and, when it has a
    lower bound, gets a second one-sided row (``low``) for it; the hard rows stay as they are.
    """
    soft = slack_col >= 0
    rows = np.flatnonzero(soft)
    E = np.zeros((lo.size, n_slack))
    E[rows, slack_col[rows]] = unit[rows]
    low = rows[lo[rows] > -_FINITE]
    lo2 = np.concatenate([np.where(soft, -BIG, lo), lo[low]])
    hi2 = np.concatenate([hi, np.full(low.size, BIG)])
    return E, low, lo2, hi2


def with_slack(qp: QP, slack_col: np.ndarray, unit: np.ndarray, n_slack: int, weight: float) -> QP:
    """The relaxed QP of :func:`slack_rows` over variables ``(x, s)``, cost ``+ weight·(|s|² + Σ s)``."""
    nx, ns = qp.f.size, n_slack
    E, low, lo, hi = slack_rows(qp.lo, qp.hi, slack_col, unit, ns)
    H = np.zeros((nx + ns, nx + ns))
    H[:nx, :nx] = qp.H
    H[nx:, nx:] = 2.0 * weight * np.eye(ns)  # ½ sᵀ(2w I)s = w s²
    A = np.vstack([np.hstack([qp.A, -E]), np.hstack([qp.A[low], E[low]])])
    return QP(H, np.concatenate([qp.f, np.full(ns, weight)]), A, lo, hi, np.concatenate([qp.lb, np.zeros(ns)]),
              np.concatenate([qp.ub, np.full(ns, BIG)]))
