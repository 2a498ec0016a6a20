"""QP controller: the image error's least-squares rate under joint, velocity, visibility and retreat bounds.

Each step solves, over u (q̇ for an arm, the camera twist for the free camera)::

    minimise  ½‖L J u + gain·e‖² + ½·damping·‖u‖²
    s.t.      G u <= h          (the rows of every constraint object, vservo.constraints)
              lb <= u <= ub     (the box constraints: joint position, velocity and acceleration, camera twist)

Without constraints the minimiser is the damped least-squares IBVS law, so the comparison with
``ibvs`` is like for like. When that (hard) problem is infeasible, the soft constraints
(visibility, retreat) get one slack each (``G u − unit·s <= h``, ``s >= 0``, penalty
``slack_weight·(s² + s)``) and the step records, per relaxed row, by how much the linearised bound
is exceeded (``StepInfo.relaxed``, in the row's units: px, m). Joint limits stay hard. A failed solve
commands zero velocity and sets ``StepInfo.failed``; the simulator ends the run after
``max_failures`` consecutive failures (an argument of ``simulate``).

Under the robot's acceleration limits (``[robot] acceleration_max``, the data sheets' defaults) the
``joint_acceleration`` rows bound the change of the command from the last one sent,
``|u − u_prev| <= a·dt``. A one-step bound then comes too late to stop in time, so with those rows
the joint-position rows also bound the approach by the braking distance, and the visibility and
retreat rows become velocity dampers with time constant ``damper_time_s`` (a feature, or the mean
depth, closes at most ``dt / damper_time_s`` of its distance to the bound per step).

Backends: every ``qpsolvers.available_solvers`` entry through ``qpsolvers.solve_qp`` (warm-started
from the previous step's solution where the backend takes a start), plus ``osqp-native`` (OSQP's
own persistent interface: set up once with a fixed sparsity pattern, updated and warm-started each
step) and ``daqp-native`` (DAQP's dense call without the qpsolvers conversion layer, warm-started
from the previous active set). The solution is finally projected onto the box bounds, so the hard
joint and twist bounds hold exactly whatever the backend's tolerance.

Per step: the matrices are filled in place (each constraint writes its rows into views of one
stacked G, h), so the work is a handful of small numpy operations plus the backend's solve.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, ClassVar

import numpy as np

from ..constraints import (
    CONSTRAINT_TYPES,
    BoxConstraint,
    Constraint,
    JointAccelerationLimit,
    VisibilityLimit,
    constraints_for,
    image_jacobian,
)
from ..state import ServoState
from . import register
from .base import Controller, Param, StepInfo

try:  # qpsolvers is a dependency, but keep the module importable without it for a clear error
    import qpsolvers

    QPSOLVERS_BACKENDS: tuple[str, ...] = tuple(qpsolvers.available_solvers)
except ImportError:  # pragma: no cover
    qpsolvers = None
    QPSOLVERS_BACKENDS = ()


def _has(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


NATIVE_BACKENDS: tuple[str, ...] = tuple(n for n, m in (("osqp-native", "osqp"), ("daqp-native", "daqp")) if _has(m))
SOLVERS: tuple[str, ...] = (*QPSOLVERS_BACKENDS, *NATIVE_BACKENDS)
# Backends whose qpsolvers interface uses a primal start (the others ignore or warn about it).
_WARM_START = {"osqp", "proxqp", "daqp", "qpoases", "highs", "piqp", "qpalm", "scs"}
# Fastest first, as measured with `vservo bench` on the development machine (2 cores): the default is
# the first one installed.
_PREFERENCE = ("daqp-native", "daqp", "proxqp", "osqp-native", "osqp", "clarabel")
DEFAULT_SOLVER = next((s for s in _PREFERENCE if s in SOLVERS), SOLVERS[0] if SOLVERS else "daqp")

# qpsolvers backends that expect scipy.sparse matrices.
_SPARSE = {"osqp", "clarabel", "scs", "qpalm", "piqp", "highs", "mosek", "gurobi", "ecos", "cvxopt"}
# OSQP accuracy, without polishing (its C code prints a line each step it finds nothing to polish,
# whatever `verbose` says).
_OSQP_SETTINGS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": False, "max_iter": 20000}
# Infinite bounds are passed as this (some backends reject inf); far beyond any physical bound.
BIG = 1e20
#: the constraints qp can be asked for: the whole registry
CONSTRAINT_CHOICES: tuple[str, ...] = tuple(CONSTRAINT_TYPES)


class _Backend:
    """Solve min ½zᵀPz + qᵀz s.t. Gz <= h, lb <= z <= ub; returns z or None when no solution was found."""

    def solve(self, P, q, G, h, lb, ub) -> np.ndarray | None:  # pragma: no cover (interface)
        raise NotImplementedError


class _QpsolversBackend(_Backend):
    def __init__(self, solver: str, warm: bool = True) -> None:
        self.solver = solver
        self.warm = warm and solver in _WARM_START
        self.x0: np.ndarray | None = None
        self.kwargs: dict[str, Any] = {}
        # Backends that take sparse matrices get CSC ones (a dense matrix makes qpsolvers convert and warn).
        self.sparse = solver in _SPARSE
        if solver == "osqp":
            self.kwargs = dict(_OSQP_SETTINGS)
        elif solver == "proxqp":
            self.kwargs = {"eps_abs": 1e-9}

    def solve(self, P, q, G, h, lb, ub):
        x0 = self.x0 if self.warm and self.x0 is not None and self.x0.size == q.size else None
        if self.sparse:
            from scipy import sparse

            P, G = sparse.csc_matrix(P), sparse.csc_matrix(G)
        with warnings.catch_warnings():
            # An infeasible hard problem is expected (the soft one follows): no warning per step.
            warnings.simplefilter("ignore")
            x = qpsolvers.solve_qp(P, q, G, h, lb=lb, ub=ub, solver=self.solver, initvals=x0, **self.kwargs)
        if x is not None:
            self.x0 = x
        return x


class _DaqpNative(_Backend):
    """DAQP's dense interface: bounds first (simple bounds on z), then the general rows.

    Warm start: DAQP is a dual active-set method, so it starts from the previous step's active set
    (sense flags ACTIVE, plus LOWER for a lower bound, read from the signs of the multipliers); a warm
    solve that fails is retried cold.
    """

    _ACTIVE, _LOWER = 1, 2

    def __init__(self, warm: bool = True) -> None:
        from ctypes import c_int

        import daqp

        self.warm = warm
        self._solve = daqp.solve
        self._c_int = c_int
        # Per problem shape (hard, soft): bound buffers [ub; h], [lb; -BIG], the working set, and
        # whether that working set is valid.
        self._buffers: dict[tuple[int, int], list] = {}

    def _buffer(self, nz: int, m: int) -> list:
        buf = self._buffers.get((nz, m))
        if buf is None:
            buf = self._buffers[(nz, m)] = [np.empty(nz + m), np.full(nz + m, -BIG),
                                            np.zeros(nz + m, dtype=self._c_int), False]
        return buf

    def solve(self, P, q, G, h, lb, ub):
        nz = q.size
        buf = self._buffer(nz, h.size)
        bu, bl, ws, warm = buf
        bu[:nz] = ub
        bu[nz:] = h
        bl[:nz] = lb
        if warm and self.warm:
            x, _, exitflag, info = self._solve(P, q, G, bu, bl, ws)  # the binding leaves sense unchanged
            if exitflag < 1:  # a stale working set can mislead DAQP: start cold once
                warm = False
        else:
            warm = False
        if not warm:
            ws.fill(0)
            x, _, exitflag, info = self._solve(P, q, G, bu, bl, ws)
        if exitflag < 1:
            buf[3] = False
            return None
        if self.warm:
            lam = info["lam"]
            ws[:] = lam != 0.0  # ACTIVE
            ws[lam < 0.0] = self._ACTIVE | self._LOWER
            buf[3] = True
        return x


class _OsqpNative(_Backend):
    """OSQP set up once per problem shape (dense sparsity pattern), then updated and warm-started each step."""

    def __init__(self, warm: bool = True) -> None:
        import osqp
        from scipy import sparse

        self.warm = warm
        self._osqp, self._sparse = osqp, sparse
        self._solvers: dict[tuple[int, int], Any] = {}

    def solve(self, P, q, G, h, lb, ub):
        nz, m = q.size, h.size
        A = np.vstack([np.eye(nz), G])
        l = np.concatenate([lb, np.full(m, -np.inf)])
        u = np.concatenate([ub, h])
        l = np.where(l <= -BIG, -np.inf, l)
        u = np.where(u >= BIG, np.inf, u)
        Pu = np.triu(P)
        key = (nz, m)
        entry = self._solvers.get(key)
        if entry is None:
            sp = self._sparse
            # Every entry is structural (ones pattern), so values can change freely without a new setup.
            P_pat = sp.csc_matrix(np.triu(np.ones((nz, nz))))
            A_pat = sp.csc_matrix(np.ones_like(A))
            P_pat.data = Pu.T[np.triu(np.ones((nz, nz), dtype=bool)).T]
            A_pat.data = A.T.ravel()
            solver = self._osqp.OSQP()
            solver.setup(P_pat, q, A_pat, l, u, verbose=False, warm_starting=self.warm, **_OSQP_SETTINGS)
            triu_idx = np.triu(np.ones((nz, nz), dtype=bool)).T  # column-major order of the upper triangle
            entry = self._solvers[key] = (solver, triu_idx)
        else:
            solver, triu_idx = entry
            solver.update(q=q, l=l, u=u, Px=Pu.T[triu_idx], Ax=A.T.ravel())
        res = solver.solve(raise_error=False)  # a failure is a status here, not an exception
        status = res.info.status
        if status not in ("solved", "solved inaccurate") or res.x is None or not np.all(np.isfinite(res.x)):
            return None
        return np.asarray(res.x)


def _make_backend(solver: str, warm: bool = True) -> _Backend:
    if solver == "osqp-native":
        return _OsqpNative(warm)
    if solver == "daqp-native":
        return _DaqpNative(warm)
    if qpsolvers is None:  # pragma: no cover
        raise ImportError("qpsolvers is not installed (pip install qpsolvers)")
    return _QpsolversBackend(solver, warm)


@register
class QP(Controller):
    """Constrained IBVS as a QP per step (module docstring)."""

    name = "qp"
    summary = "QP: min |L J u + gain e|^2 + damping |u|^2 s.t. joint, velocity, visibility and retreat bounds"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda, 1/s: the task asks for e' = -gain e", minimum=0.0),
        "solver": Param(DEFAULT_SOLVER, "QP backend (qpsolvers name, or osqp-native / daqp-native)",
                        choices=SOLVERS or None),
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
                "retreat": {"gain": damper}}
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
        names: list[str] = []
        self.row_views = []
        k = 0
        for c in general:
            sl = slice(k, k + c.n_rows)
            self.row_views.append((c, (self.G_all[sl], self.h_all[sl])))
            names.extend(c.row_names)
            k += c.n_rows
        self.box_views = []
        for c in self.boxes:
            n = c.index.size
            r = np.arange(n)
            self.G_all[k + r, c.index] = 1.0
            self.G_all[k + n + r, c.index] = -1.0
            full = bool(np.array_equal(c.index, np.arange(nv)))
            self.box_views.append((c, c.index, full, self.h_all[k:k + n], self.h_all[k + n:k + 2 * n]))
            names.extend(c.row_names)  # [upper..., lower...], as laid out here
            k += 2 * n
        self.row_names = np.array(names, dtype=object)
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
        self.eye = np.eye(nv)
        self.backend = _make_backend(p["solver"], p["warm_start"])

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
        for c, idx, full, h_up, h_lo in self.box_views:
            lo, hi = c.bounds(state, dt)
            h_up[:] = hi
            np.negative(lo, out=h_lo)
            if full:
                np.maximum(lb, lo, out=lb)
                np.minimum(ub, hi, out=ub)
            else:
                lb[idx] = np.maximum(lb[idx], lo)
                ub[idx] = np.minimum(ub[idx], hi)
        # Boxes of different constraints may cross (a joint far beyond its margin under a tight velocity
        # limit): the hard problem is then infeasible, which the solver reports as a failed step.
        return lb, ub

    def compute(self, state: ServoState) -> np.ndarray:
        p = self.params
        A = image_jacobian(state)
        P = A.T @ A
        P += p["damping"] * self.eye
        q = p["gain"] * (A.T @ state.e)
        relaxed_solve = False
        try:
            lb, ub = self._build(state)
            x = self.backend.solve(P, q, self.G, self.h, lb, ub)
            if x is None and self.ns:
                relaxed_solve = True
                x = self._solve_soft(P, q, lb, ub)
        except Exception as exc:  # noqa: BLE001 (a backend error becomes a failed step, never a crash)
            return self._fail(f"{p['solver']}: {type(exc).__name__}: {exc}")
        if x is None:
            what = "the relaxed problem" if relaxed_solve else "the problem"
            return self._fail(f"{p['solver']}: no solution of {what} (infeasible hard constraints or a solver "
                              f"failure)")
        u = np.asarray(x[: self.nv], dtype=float)
        if not np.all(np.isfinite(u)):
            return self._fail(f"{p['solver']}: non-finite solution")
        # First-order backends (OSQP) meet the box only to their tolerance: project onto it, so the hard
        # joint and twist bounds hold exactly whatever the backend (a change of the order of that tolerance).
        np.clip(u, lb, ub, out=u)
        self.last_info = self._info(u, relaxed_solve, x[self.nv:] if relaxed_solve else None)
        return u

    def _solve_soft(self, P, q, lb, ub) -> np.ndarray | None:
        """The problem with one slack per soft constraint: G u − unit·s <= h, s >= 0, + w (s² + s)."""
        w = self.params["slack_weight"]
        nv, ns = self.nv, self.ns
        Ps = np.zeros((nv + ns, nv + ns))
        Ps[:nv, :nv] = P
        Ps[nv:, nv:] = 2.0 * w * np.eye(ns)  # ½ sᵀ(2w I)s = w s²
        qs = np.concatenate([q, np.full(ns, w)])
        Gs = np.hstack([self.G, -self.E])
        lbs = np.concatenate([lb, np.zeros(ns)])
        ubs = np.concatenate([ub, np.full(ns, BIG)])
        return self.backend.solve(Ps, qs, Gs, self.h, lbs, ubs)

    def _fail(self, message: str) -> np.ndarray:
        self.last_info = StepInfo(failed=True, message=message)
        return np.zeros(self.nv)

    def _info(self, u: np.ndarray, relaxed_solve: bool, slack: np.ndarray | None) -> StepInfo:
        """Active rows (bound met within active_tol) and, after a relaxed solve, the exceeded soft rows."""
        tol = self.params["active_tol"]
        h = self.h_all
        r = h - self.G_all @ u  # >= 0 where the row holds
        band = tol * (1.0 + np.abs(h))
        mask = r <= band
        if self._inactive_possible:
            mask &= h < 0.5 * VisibilityLimit.INACTIVE
        active = self.row_names[mask].tolist() if mask.any() else []
        relaxed: dict[str, float] = {}
        extra: dict[str, Any] = {"soft_solve": relaxed_solve}
        if relaxed_solve:
            over = np.flatnonzero(-r[self.m_hard:self.m] > band[self.m_hard:self.m]) + self.m_hard
            relaxed = {self.row_names[i]: float(-r[i]) for i in over}
            extra["slack"] = {c.name: float(c.slack_unit * s_j) for c, s_j in zip(self.soft, slack, strict=True)}
        return StepInfo(active=active, relaxed=relaxed, extra=extra)
