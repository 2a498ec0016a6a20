"""The routes to an MPC step linear in the horizon, measured side by side (issue 14).

    OMP_NUM_THREADS=... .venv/bin/python benchmarks/mpc_routes.py [--problem PATH] [--steps 60]
        [--horizons 10,20,40] [--json OUT.json]

Three parts, each timed in one run so that the ratios hold on a loaded machine:

1. ``blas``: the condensed QP's Hessian product (JᵀJ with J of N·2n × N·nv) at each horizon, with
   OpenBLAS's own threads and with one thread (what the MPC step now enforces): the jump between
   horizons 10 and 20 was OpenBLAS starting its threads on this product.
2. ``routes``: the mpc and mpc-rti rows at each horizon for each QP route: the condensed dense QP
   (DAQP, cold and warm-started from the previous active set), the sparse stage form (piqp, clarabel,
   OSQP, qpalm through qpsolvers), interleaved on the same recorded states (``vservo.bench``).
   Every route already evaluates all stage linearisations in one compiled CasADi call (``map`` /
   ``mapaccum``) and starts from the solution shifted by one stage.
3. ``hpipm``: CasADi's HPIPM interface on a textbook OCP QP laid out as its documentation asks.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from vservo.bench import DEFAULT_BENCH_PROBLEM, record_states, time_controllers
from vservo.problem import load_problem

ROUTES: dict[str, dict[str, Any]] = {
    "condensed-daqp": {"qp_form": "condensed", "qp_solver": "daqp-native"},
    "condensed-daqp-warm": {"qp_form": "condensed", "qp_solver": "daqp-native", "qp_warm_start": True},
    "banded": {"qp_form": "banded"},
    "sparse-piqp": {"qp_form": "sparse", "qp_solver": "piqp"},
    "sparse-clarabel": {"qp_form": "sparse", "qp_solver": "clarabel"},
    "sparse-osqp": {"qp_form": "sparse", "qp_solver": "osqp"},
    "sparse-qpalm": {"qp_form": "sparse", "qp_solver": "qpalm"},
}


def blas_part(horizons: list[int], n: int = 4, nv: int = 7, repeat: int = 30) -> dict[str, Any]:
    """Median time (µs) of JᵀJ at each horizon, with the library's threads and with one."""
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    out: dict[str, Any] = {}
    for h in horizons:
        J = rng.standard_normal((2 * n * h, nv * h))
        row: dict[str, float] = {}
        for label, limit in (("default_threads", None), ("one_thread", 1)):
            times = []
            with threadpool_limits(limits=limit, user_api="blas"):
                for _ in range(repeat):
                    t0 = time.perf_counter_ns()
                    J.T @ J
                    times.append((time.perf_counter_ns() - t0) / 1e3)
            row[label] = float(np.median(times))
        out[str(h)] = row
    return out


def routes_part(problem_path: Path, horizons: list[int], steps: int, only: list[str] | None) -> dict[str, Any]:
    problem = load_problem(problem_path)
    states = record_states(problem, steps)
    rows: dict[str, tuple[str, dict[str, Any]]] = {"ibvs": ("ibvs", {})}
    for route, params in ROUTES.items():
        if only and route not in only:
            continue
        for rti in (False, True):
            for h in horizons:
                rows[f"{route}/{'rti' if rti else 'full'}@{h}"] = ("mpc", {**params, "rti": rti, "horizon": h})
    timed = time_controllers(problem, rows, states)
    base = timed["ibvs"].get("median_us")
    for name, r in timed.items():
        if "median_us" not in r:
            continue
        r["ratio_to_ibvs"] = r["median_us"] / base if base else None
        if "@" in name:
            first = timed.get(f"{name.split('@')[0]}@{horizons[0]}", {}).get("median_us")
            r["ratio_to_first_horizon"] = r["median_us"] / first if first else None
    return {"problem": problem.name, "states": len(states), "rows": timed}


def hpipm_part(N: int = 5, nx: int = 2, nu: int = 1) -> dict[str, Any]:
    """Build CasADi's hpipm conic on a double integrator, [x0 u0 x1 u1 … xN], rows [gap0 lincon0 gap1 …]."""
    import casadi as cs

    nz = N * (nx + nu) + nx
    Ad, Bd = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]])
    rows = []
    for k in range(N + 1):
        xk = k * (nx + nu)
        if k < N:
            gap = np.zeros((nx, nz))
            gap[:, xk:xk + nx], gap[:, xk + nx:xk + nx + nu] = Ad, Bd
            gap[:, xk + nx + nu:xk + 2 * nx + nu] = -np.eye(nx)
            rows.append(gap)
        con = np.zeros((1, nz))
        con[0, xk] = 1.0
        if k < N:
            con[0, xk + nx] = 1.0
        rows.append(con)
    A = np.vstack(rows)
    opts = {"N": N, "nx": [nx] * (N + 1), "nu": [nu] * N + [0], "ng": [1] * (N + 1)}
    try:
        cs.conic("hp", "hpipm", {"h": cs.DM(np.eye(nz)).sparsity(), "a": cs.DM(A).sparsity()}, opts)
        return {"casadi": cs.__version__, "status": "built"}
    except RuntimeError as exc:
        return {"casadi": cs.__version__, "status": "asserted", "message": str(exc).splitlines()[-1][:300]}


def format_report(result: dict[str, Any]) -> str:
    lines = [f"BLAS threads (OMP_NUM_THREADS={result['omp_num_threads']}): JᵀJ of the condensed Hessian, median µs",
             f"{'horizon':>8}{'default':>12}{'1 thread':>12}"]
    for h, r in result["blas"].items():
        lines.append(f"{h:>8}{r['default_threads']:>12.1f}{r['one_thread']:>12.1f}")
    routes = result["routes"]
    lines += ["", f"routes on {routes['problem']} ({routes['states']} recorded states), median µs "
                  f"(x ibvs, x first horizon)"]
    for name, r in routes["rows"].items():
        if "error" in r:
            lines.append(f"{name:<36}  {r['error'][:80]}")
        else:
            first = r.get("ratio_to_first_horizon")
            lines.append(f"{name:<36}{r['median_us']:>11.1f}{r['ratio_to_ibvs'] or 0:>9.1f}"
                         f"{first if first is not None else float('nan'):>8.2f}")
    hp = result["hpipm"]
    lines += ["", f"hpipm (CasADi {hp['casadi']}): {hp['status']} {hp.get('message', '')}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problem", type=Path, default=DEFAULT_BENCH_PROBLEM)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--horizons", default="10,20,40")
    ap.add_argument("--only", nargs="*", choices=list(ROUTES))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    horizons = [int(h) for h in args.horizons.split(",")]
    result = {"omp_num_threads": os.environ.get("OMP_NUM_THREADS", "unset"), "blas": blas_part(horizons),
              "routes": routes_part(args.problem, horizons, args.steps, args.only), "hpipm": hpipm_part()}
    print(format_report(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
