"""acados SQP-RTI on vservo's free-camera MPC problem (run in the ACADOS venv, /work/acados-venv).

    /work/acados-venv/bin/python benchmarks/acados_peer/acados_rti.py [--data benchmarks/acados_peer/data]
        [--reference pose] [--inputs chart|twists] [--horizons 10,20,40]
        [--qp PARTIAL_CONDENSING_HPIPM,FULL_CONDENSING_HPIPM,...]
        [--repeat 5] [--json OUT.json]

Reads the steps ``export.py`` wrote (``<data>/rotz90_<reference>_N<N>.npz``) and builds, per horizon and QP
route, the same OCP with acados_template:

- ``--inputs twists`` (``free_inputs = "twists"``): state x = the target points in the camera frame (3n = 12),
  input u = the camera twist (6); discrete dynamics x_(k+1) = R^T (P - t) per point, (R, t) the SE(3)
  exponential of (Tp v, Tp w) (the formula of ``vservo.casadi_kinematics.se3_exp``, re-implemented in acados'
  own CasADi);
- ``--inputs chart`` (vservo's default, ``controllers/mpc/free_chart.py``): state x = the camera's exponential
  coordinates about its pose now (6, zero at stage 0), input u their rate, x_(k+1) = x_k + Tp u_k; the points
  now P0 are a stage parameter, seen from Exp(x) (the same exponential); everything below reads the points
  seen at x where it reads the points x of the twists' OCP;
- NONLINEAR_LS cost y = (xy(x), u): W = diag(w I, r I) on stages 1..N-1, diag(0, r I) on stage 0, W_e = P_T on
  the normalised projections of x_N (acados' 0.5·||y - yref||²_W is vservo's cost, which is halved in its QP
  too); tf = N so that acados' cost scaling by the time step is 1; r is set per step (vservo's r changes);
- nonlinear constraints h = (the 8 pixel rows, mean depth, view-angle cosine) of the points moved by the
  twist s·u: s = dt on stage 0 (vservo evaluates stage 1's image rows after one control period, its
  ``first_period_rows``, from the points now), s = 0 on stages 1..N-1, and h_e on x_N; stage 1's bounds
  are left open (vservo replaces its rows with the first period's); hard bounds (vservo solves the hard
  QP first and relaxes only when it is infeasible);
- SQP_RTI, GAUSS_NEWTON, one iteration per step, warm-started from the previous solution shifted by one
  control period as vservo shifts its inputs (u_k <- (1-a) u_k + a u_(k+1), a = dt/Tp; states alike).

Times solver.solve() (perf_counter, and acados' own time_tot) and the whole step (setting x0, yref and W for
every stage, solve, reading the solution and shifting the warm start). Checks the row expressions against
vservo's (g at P0), and the first input against vservo's u0 two ways: in closed-loop tracking (acados' own
warm start) and from vservo's own linearisation point (its warm start U and the states it implies).
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import os
import shutil
import sys
import time
from pathlib import Path

import acados  # the comma-deps-acados wheel: libraries, headers, t_renderer and acados_template inside it
import numpy as np

os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
sys.path.insert(0, os.path.dirname(acados.TEMPLATE_DIR))
# the wheel's libraries are not on the loader's path: load them (global symbols) before the generated solver
import ctypes  # noqa: E402

for _lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
    ctypes.CDLL(os.path.join(acados.LIB_DIR, _lib), mode=ctypes.RTLD_GLOBAL)

import casadi as cs  # noqa: E402 (acados' vendored CasADi)
from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver  # noqa: E402

HERE = Path(__file__).resolve().parent
# Open bounds: HPIPM here (this acados has no bound masks) ran into its 100-iteration cap on every QP with
# +-1e9 (acados' own infinity) and the default tolerance; a few 1e3 keeps it at ~10 iterations. The rows are
# pixels (image 640x480), the mean depth (m) and a cosine, so 1e3 on their open sides is vacuous; stage 1's
# rows, left open as vservo's are, get +-OPEN_STAGE1.
OPEN = float(os.environ.get("ACADOS_PEER_OPEN", "1e3"))
OPEN_STAGE1 = float(os.environ.get("ACADOS_PEER_OPEN_STAGE1", "1e4"))
# the cost is O(1e-3) in normalised image units; HPIPM's tolerances are absolute: a constant factor on W and W_e
# (the optimum is unchanged) lets its default stopping reach vservo's DAQP solution more closely
COST_SCALE = float(os.environ.get("ACADOS_PEER_COST_SCALE", "1"))
QP_TOL = float(os.environ["ACADOS_PEER_QP_TOL"]) if os.environ.get("ACADOS_PEER_QP_TOL") else None


def se3_exp(v, w):  # noqa: ANN001, ANN201 (vservo.casadi_kinematics.se3_exp)
    th2 = cs.dot(w, w)
    small = th2 < 1e-6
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


def move(x, u, s, n):  # noqa: ANN001, ANN201
    """The points x (3n) seen from the camera moved by the twist s·u: R^T (P - t) per point."""
    R, t = se3_exp(s * u[:3], s * u[3:])
    return cs.vec(R.T @ (cs.reshape(x, 3, n) - cs.repmat(t, 1, n)))


def xy_of(x, n):  # noqa: ANN001, ANN201
    P = cs.reshape(x, 3, n)
    return cs.vec(cs.vertcat(P[0, :] / P[2, :], P[1, :] / P[2, :]))


def rows_of(x, d):  # noqa: ANN001, ANN201
    """vservo's stage rows: pixels (u, v) per point, mean depth, view-angle cosine."""
    n = int(d["n"])
    fx, fy, cx, cy = (float(v) for v in d["cam"][:4])
    P = cs.reshape(x, 3, n)
    xy = xy_of(x, n)
    pix = xy * cs.DM(np.tile([fx, fy], n)) + cs.DM(np.tile([cx, cy], n))
    meanZ = cs.sum2(P[2, :]) / n
    a, b, c = (P[:, int(i)] for i in d["view_tri"])
    normal = float(d["view_sign"]) * cs.cross(b - a, c - a)
    centre = cs.sum2(P) / n
    cosv = -cs.dot(normal, centre) / (cs.norm_2(normal) * cs.norm_2(centre))
    return cs.vertcat(pix, meanZ, cosv)


def is_chart(d) -> bool:  # noqa: ANN001
    return str(d.get("free_inputs", "twists")) == "chart"


def row_bounds(d):  # noqa: ANN001, ANN201
    lo = np.clip(np.asarray(d["g_lo"], dtype=float), -OPEN, OPEN)
    hi = np.clip(np.asarray(d["g_hi"], dtype=float), -OPEN, OPEN)
    return lo, hi


def build(d, qp: str, cond_n: int | None, tag: str, hpipm_mode: str, interface: str = "ctypes"  # noqa: ANN001
          ) -> AcadosOcpSolver:
    n, N, Tp, dt = int(d["n"]), int(d["N"]), float(d["Tp"]), float(d["dt"])
    chart = is_chart(d)
    nx, nu = (6 if chart else 3 * n), 6
    x, u, s = cs.SX.sym("x", nx), cs.SX.sym("u", nu), cs.SX.sym("s", 1)
    model = AcadosModel()
    model.name = f"vs_{tag}"
    if chart:  # the points now are a parameter, seen from Exp(x)
        Pn = cs.SX.sym("Pn", 3 * n)
        model.p = cs.vertcat(s, Pn)
        seen, seen_next = move(Pn, x, 1.0, n), move(Pn, x + s * u, 1.0, n)
        model.disc_dyn_expr = x + Tp * u
    else:
        model.p = s
        seen, seen_next = x, move(x, u, s, n)
        model.disc_dyn_expr = move(x, u, Tp, n)
    model.x, model.u = x, u
    model.cost_y_expr = cs.vertcat(xy_of(seen, n), u)
    model.cost_y_expr_e = xy_of(seen, n)
    model.con_h_expr = rows_of(seen_next, d)
    model.con_h_expr_e = rows_of(seen, d)
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.solver_options.tf = float(N)  # time steps of 1: acados scales the stage cost by them
    ocp.solver_options.integrator_type = "DISCRETE"
    ocp.solver_options.nlp_solver_type = "SQP_RTI"
    ocp.solver_options.hessian_approx = "GAUSS_NEWTON"
    ocp.solver_options.qp_solver = qp
    ocp.solver_options.hpipm_mode = hpipm_mode
    if cond_n is not None:
        ocp.solver_options.qp_solver_cond_N = cond_n
    ocp.solver_options.qp_solver_iter_max = 100
    if QP_TOL is not None:
        ocp.solver_options.qp_tol = QP_TOL
    ocp.solver_options.print_level = 0
    ny = 2 * n + nu
    ocp.cost.cost_type = "NONLINEAR_LS"
    ocp.cost.cost_type_e = "NONLINEAR_LS"
    ocp.cost.W = np.eye(ny)
    ocp.cost.W_e = np.eye(2 * n)
    ocp.cost.yref = np.zeros(ny)
    ocp.cost.yref_e = np.zeros(2 * n)
    lo, hi = row_bounds(d)
    ocp.constraints.lh, ocp.constraints.uh = lo, hi
    ocp.constraints.lh_e, ocp.constraints.uh_e = lo, hi
    ocp.constraints.x0 = np.zeros(6) if chart else np.asarray(d["P0"][0], dtype=float)
    ocp.parameter_values = np.zeros(1 + (3 * n if chart else 0))
    out = HERE / "_build" / tag
    shutil.rmtree(out, ignore_errors=True)
    ocp.code_export_directory = str(out / "c_generated_code")
    if interface == "cython":  # acados' Cython wrapper (needs cython; see README)
        os.environ["PATH"] = os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")
        json_file = str(out / "ocp.json")
        AcadosOcpSolver.generate(ocp, json_file=json_file)
        AcadosOcpSolver.build(ocp.code_export_directory, with_cython=True, verbose=False)
        so = next(Path(ocp.code_export_directory).glob("acados_ocp_solver_pyx*.so"))
        spec = importlib.util.spec_from_file_location("acados_ocp_solver_pyx", so)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        solver = mod.AcadosOcpSolverCython(model.name, "SQP_RTI", N)
    else:
        solver = AcadosOcpSolver(ocp, json_file=str(out / "ocp.json"), verbose=False)
    P0 = np.asarray(d["P0"][0], dtype=float) if chart else np.zeros(0)
    solver.set(0, "p", np.concatenate([[dt], P0]))
    for k in range(1, N + 1):
        solver.set(k, "p", np.concatenate([[0.0], P0]))
    solver.constraints_set(1, "lh", np.full(lo.size, -OPEN_STAGE1))  # stage 1: vservo's rows are the first period's
    solver.constraints_set(1, "uh", np.full(hi.size, OPEN_STAGE1))
    return solver


def forward(P0: np.ndarray, U: np.ndarray, Tp: float, n: int, chart: bool = False) -> np.ndarray:
    """The states x_0 … x_N under the inputs U (numpy, the same exponential; chart: the coordinates)."""
    if chart:
        return np.vstack([np.zeros(6), Tp * np.cumsum(U, axis=0)])
    X = [P0]
    for uk in U:
        v, w = Tp * uk[:3], Tp * uk[3:]
        th = np.linalg.norm(w)
        W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        if th < 1e-3:
            a, b, c = 1 - th**2 / 6, 0.5 - th**2 / 24, 1 / 6 - th**2 / 120
        else:
            a, b, c = np.sin(th) / th, (1 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3
        R = np.eye(3) + a * W + b * W @ W
        t = (np.eye(3) + b * W + c * W @ W) @ v
        X.append(((X[-1].reshape(n, 3) - t) @ R).ravel())
    return np.array(X)


class Runner:
    def __init__(self, solver: AcadosOcpSolver, d, consistent: bool = False) -> None:  # noqa: ANN001
        self.s, self.d = solver, d
        #: warm start the states as vservo's single shooting does: simulated from the new P0 under the shifted U
        self.consistent = consistent
        self.U: np.ndarray | None = None
        self.N, self.n = int(d["N"]), int(d["n"])
        self.chart = is_chart(d)
        self.a = float(d["dt"]) / float(d["Tp"])
        self.p = np.zeros(1 + 3 * self.n)  # the chart's stage parameter (s, P0)
        self.W0 = np.zeros((2 * self.n + 6, 2 * self.n + 6))
        self.W = np.zeros_like(self.W0)
        self.W[:2 * self.n, :2 * self.n] = COST_SCALE * float(d["w"][0]) * np.eye(2 * self.n)
        self.yref = np.zeros(2 * self.n + 6)

    def reset(self, P0: np.ndarray, U: np.ndarray | None = None) -> None:
        U = np.zeros((self.N, 6)) if U is None else U
        self.U = U.copy() if self.consistent else None
        X = forward(P0, U, float(self.d["Tp"]), self.n, self.chart)
        for k in range(self.N):
            self.s.set(k, "u", U[k])
        for k in range(self.N + 1):
            self.s.set(k, "x", X[k])

    def step(self, i: int) -> tuple[np.ndarray, int, int, float]:
        """One control step on exported step i: returns (u0, status, solve ns, acados time_tot s)."""
        s, d, N = self.s, self.d, self.N
        P0 = d["P0"][i]
        if self.chart:  # x0 = 0 always; the points now are every stage's parameter
            p = self.p
            p[1:] = P0
            p[0] = float(d["dt"])
            s.set(0, "p", p)
            p[0] = 0.0
            for k in range(1, N + 1):
                s.set(k, "p", p)
        else:
            s.constraints_set(0, "lbx", P0)
            s.constraints_set(0, "ubx", P0)
        if self.consistent and self.U is not None:
            X = forward(P0, self.U, float(d["Tp"]), self.n, self.chart)
            for k in range(N + 1):
                s.set(k, "x", X[k])
        else:
            s.set(0, "x", np.zeros(6) if self.chart else P0)
        r = float(d["r"][i]) * COST_SCALE
        W, W0 = self.W, self.W0
        idx = np.arange(2 * self.n, 2 * self.n + 6)
        W[idx, idx] = r
        W0[idx, idx] = r
        s.cost_set(0, "W", W0)
        ref = d["ref"][i]
        y = self.yref
        for k in range(1, N):
            s.cost_set(k, "W", W)
            y[:2 * self.n] = ref[k - 1]
            s.set(k, "yref", y)
        s.cost_set(N, "W", COST_SCALE * d["PT"][i])
        s.set(N, "yref", ref[N - 1])
        t0 = time.perf_counter_ns()
        status = s.solve()
        t1 = time.perf_counter_ns()
        return s.get(0, "u"), status, t1 - t0, float(np.ravel(s.get_stats("time_tot"))[0])

    def shift(self) -> None:
        s, N, a = self.s, self.N, self.a
        U = np.array([s.get(k, "u") for k in range(N)])
        U[:-1] = (1 - a) * U[:-1] + a * U[1:]
        for k in range(N):
            s.set(k, "u", U[k])
        if self.consistent:  # the states are simulated at the next step, from its P0
            self.U = U
            return
        X = np.array([s.get(k, "x") for k in range(N + 1)])
        X[:-1] = (1 - a) * X[:-1] + a * X[1:]
        for k in range(N + 1):
            s.set(k, "x", X[k])


def run(d, solver: AcadosOcpSolver, repeat: int, consistent: bool = False) -> dict:  # noqa: ANN001
    steps = d["P0"].shape[0]
    R = Runner(solver, d, consistent)
    # rows as vservo's at P0 (s = 0)
    x = cs.SX.sym("x", 3 * int(d["n"]))
    g = cs.Function("g", [x], [rows_of(x, d)])
    row_err = max(float(np.max(np.abs(np.asarray(g(d["P0"][i])).ravel() - d["g_P0"][i]))) for i in range(steps))
    # (a) from vservo's own linearisation point: the same QP as vservo's RTI step
    same_lin = []
    R0 = Runner(solver, d, False)
    for i in range(steps):
        R0.reset(d["P0"][i], d["U_ws"][i])
        u0, st, _, _ = R0.step(i)
        same_lin.append((np.max(np.abs(u0 - d["u0"][i])), st))
    # (b) closed-loop tracking of vservo's states with acados' own shifted warm start: timed
    solve_ns, step_ns, tot, errs, stats, qp_iter = [], [], [], [], [], []
    gc.disable()
    try:
        for _ in range(repeat):
            R.reset(d["P0"][0])
            for i in range(steps):
                t0 = time.perf_counter_ns()
                u0, st, ns, tt = R.step(i)
                R.shift()
                t1 = time.perf_counter_ns()
                qp_iter.append(float(np.ravel(solver.get_stats("qp_iter"))[-1]))
                solve_ns.append(ns)
                step_ns.append(t1 - t0)
                tot.append(tt)
                errs.append(np.max(np.abs(u0 - d["u0"][i])))
                stats.append(st)
    finally:
        gc.enable()
    return {"solve_median_us": float(np.median(solve_ns)) / 1e3,
            "solve_p90_us": float(np.percentile(solve_ns, 90)) / 1e3,
            "acados_time_tot_median_us": float(np.median(tot)) * 1e6,
            "step_median_us": float(np.median(step_ns)) / 1e3,
            "qp_iter_median": float(np.median(qp_iter)), "qp_iter_max": float(np.max(qp_iter)),
            "u0_maxdiff_tracking": float(np.max(errs)),
            "u0_maxabs_vservo": float(np.max(np.abs(d["u0"]))),
            "u0_maxdiff_same_linearisation": float(max(e for e, _ in same_lin)),
            "status_counts": {str(k): int(v) for k, v in zip(*np.unique(stats + [s for _, s in same_lin],
                                                                          return_counts=True), strict=True)},
            "row_maxdiff_vs_vservo": row_err, "samples": len(solve_ns)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=HERE / "data")
    ap.add_argument("--reference", default="pose")
    ap.add_argument("--inputs", default="chart", choices=("chart", "twists"),
                    help="the OCP exported with vservo's free_inputs: chart (its default) or twists")
    ap.add_argument("--horizons", default="10,20,40")
    ap.add_argument("--qp", default="PARTIAL_CONDENSING_HPIPM,FULL_CONDENSING_HPIPM,FULL_CONDENSING_QPOASES,"
                                    "FULL_CONDENSING_DAQP")
    ap.add_argument("--cond-n", type=int, default=None, help="qp_solver_cond_N for partial condensing (default N)")
    ap.add_argument("--hpipm-mode", default="BALANCE")
    ap.add_argument("--interface", default="ctypes", choices=("ctypes", "cython"),
                    help="acados' Python wrapper: ctypes (AcadosOcpSolver) or its Cython one (needs cython installed)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--warm", default="shift", choices=("shift", "consistent"),
                    help="shift: the previous states and inputs shifted (acados' usual warm start); consistent: the "
                         "shifted inputs, the states simulated from the new P0 (vservo's single-shooting point; "
                         "the numpy simulation counts in the step time)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    results = []
    for N in (int(h) for h in a.horizons.split(",")):
        d = dict(np.load(a.data / f"rotz90_{a.reference}{'_chart' if a.inputs == 'chart' else ''}_N{N}.npz"))
        for qp in a.qp.split(","):
            tag = f"{a.reference}{'_chart' if a.inputs == 'chart' else ''}_N{N}_{qp.lower()}"
            row = {"N": N, "qp": qp, "reference": a.reference, "inputs": a.inputs,
                   "ibvs_median_us(export)": float(d["ibvs_median_us"]),
                   "vservo_rti_median_us(export)": float(d["vservo_rti_median_us"])}
            try:
                solver = build(d, qp, a.cond_n, tag + ("_cy" if a.interface == "cython" else ""), a.hpipm_mode,
                               a.interface)
            except Exception as exc:  # noqa: BLE001 (a QP route missing from this build is a result)
                row["error"] = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc) else ''}"
                print(json.dumps(row), flush=True)
                results.append(row)
                continue
            row["warm"] = a.warm
            row["interface"] = a.interface
            row["cost_scale"] = COST_SCALE
            row.update(run(d, solver, a.repeat, a.warm == "consistent"))
            print(json.dumps(row), flush=True)
            results.append(row)
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
