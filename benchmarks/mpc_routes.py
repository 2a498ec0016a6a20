"""The routes to an MPC step linear in the horizon, measured side by side (issue 14).

    OMP_NUM_THREADS=... .venv/bin/python benchmarks/mpc_routes.py [--problem PATH] [--steps 60]
        [--horizons 10,20,40] [--record-with ibvs|mpc] [--json OUT.json]

Three parts, each timed in one run so that the ratios hold on a loaded machine:

1. ``blas``: the condensed QP's Hessian product (JᵀJ with J of N·2n × N·nv) at each horizon, with
   OpenBLAS's own threads and with one thread (what the MPC step now enforces): the jump between
   horizons 10 and 20 was OpenBLAS starting its threads on this product.
2. ``routes``: the mpc and mpc-rti rows at each horizon for each QP route: the condensed dense QP
   (DAQP, cold and warm-started from the previous active set), the sparse stage form (piqp, clarabel,
   OSQP, qpalm through qpsolvers), interleaved on the same recorded states (``vservo.bench``).
   Every route already evaluates all stage linearisations in one compiled CasADi call (``map`` /
   ``mapaccum``) and starts from the solution shifted by one stage.
   ``banded`` is the condensed QP through its banded Hessian (``controllers/mpc/banded.py``).
3. ``hpipm``: CasADi's HPIPM interface. It asserted because the QP's sparsity came from a dense numpy
   matrix: a DM made from it keeps every zero as a structural entry, so A's pattern is not the OCP
   block pattern. Built from the true pattern it solves, linear in the horizon, but the BLASFEO in
   CasADi's wheel is its generic C target (no AVX kernels), so one QP of the panda MPC's stage size
   costs milliseconds: far above the condensed routes at these horizons.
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
    # the free camera's inputs as chained body twists (free_inputs = "twists"; the default chart has an arm's
    # stage form, so the rows above are its banded and condensed routes): measured on a free camera only
    "twists-condensed-daqp": {"free_inputs": "twists", "qp_form": "condensed", "qp_solver": "daqp-native"},
    "twists-sparse-piqp-native": {"free_inputs": "twists", "qp_form": "sparse", "qp_solver": "piqp-native"},
    "sparse-piqp-native": {"qp_form": "sparse", "qp_solver": "piqp-native"},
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


def routes_part(problem_path: Path, horizons: list[int], steps: int, only: list[str] | None,
                record_with: str = "ibvs", common: dict[str, Any] | None = None) -> dict[str, Any]:
    """The routes' rows; ``common``: mpc parameters every row gets (``--params``), the recording too."""
    problem = load_problem(problem_path)
    common = dict(common or {})
    states = record_states(problem, steps, record_with, common if record_with == "mpc" else None)
    rows: dict[str, tuple[str, dict[str, Any]]] = {"ibvs": ("ibvs", {})}
    for route, params in ROUTES.items():
        if (only and route not in only) or (route.startswith("twists-") and not problem.robot.is_free):
            continue
        for rti in (False, True):
            for h in horizons:
                rows[f"{route}/{'rti' if rti else 'full'}@{h}"] = ("mpc", {**common, **params, "rti": rti,
                                                                            "horizon": h})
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


def _ocp_pattern(N: int, nx: int, nu: int, ng: int) -> tuple[np.ndarray, np.ndarray, list[int], list[int]]:
    """Dense-block patterns of an OCP QP in HPIPM's layout: variables [u0 | x1 u1 | … | xN] (x0 eliminated:
    nx[0] = 0), rows [gap0 con0 | gap1 con1 | …]; returns (A pattern, H pattern, nx per stage, ng per stage)."""
    nxs, nus, ngs = [0] + [nx] * N, [nu] * N + [0], [ng] * N + [0]
    nz, na = sum(nxs) + sum(nus), sum(nxs[1:]) + sum(ngs)
    A, H = np.zeros((na, nz), bool), np.zeros((nz, nz), bool)
    r = c = 0
    for k in range(N):
        w = nxs[k] + nus[k]
        A[r:r + nxs[k + 1], c:c + w] = True  # A_k, B_k
        A[r:r + nxs[k + 1], c + w:c + w + nxs[k + 1]] = np.eye(nxs[k + 1], dtype=bool)  # −I on x_(k+1)
        A[r + nxs[k + 1]:r + nxs[k + 1] + ngs[k], c:c + w] = True  # C_k, D_k
        H[c:c + w, c:c + w] = True
        r, c = r + nxs[k + 1] + ngs[k], c + w
    H[c:, c:] = True
    return A, H, nxs, ngs


def _sparsity(pattern: np.ndarray) -> Any:
    """A CasADi sparsity with exactly the pattern's entries: a dense numpy matrix made a DM keeps its zeros as
    structural entries, which is what broke HPIPM's structure check."""
    import casadi as cs
    from scipy import sparse

    m = sparse.csc_matrix(pattern.astype(float))
    return cs.Sparsity(m.shape[0], m.shape[1], m.indptr.tolist(), m.indices.tolist())


def hpipm_part(horizons: list[int], nx: int = 21, nu: int = 7, ng: int = 30, repeat: int = 30) -> dict[str, Any]:
    """CasADi's hpipm conic: why it asserted, and its solve time on OCP QPs of the panda MPC's stage size.

    The MPC's stage form with its rate rows needs the last two inputs in the state: nx = 7 + 14, nu = 7,
    and per stage 23 stage rows plus the 7 acceleration rows the jerk rows do not imply (ng = 30). The data
    are random (feasible at zero, about a tenth of the rows active); what is measured is HPIPM's time at
    that size, linear in the horizon or not."""
    import casadi as cs

    out: dict[str, Any] = {"casadi": cs.__version__, "rows": {}}
    A_pat, _, nxs, ngs = _ocp_pattern(5, 2, 1, 1)
    try:  # the old failure: the sparsity of a dense DM (structural zeros) of a valid OCP layout
        cs.conic("hp", "hpipm", {"h": cs.DM(np.eye(A_pat.shape[1])).sparsity(), "a": cs.DM(A_pat.astype(float))
                                 .sparsity()}, {"N": 5, "nx": nxs, "nu": [1] * 5 + [0], "ng": ngs})
        out["dense_sparsity"] = "built"
    except RuntimeError as exc:
        out["dense_sparsity"] = "asserted: " + str(exc).splitlines()[-1][:160]
    rng = np.random.default_rng(0)
    for N in horizons:
        A_pat, H_pat, nxs, ngs = _ocp_pattern(N, nx, nu, ng)
        na, nz = A_pat.shape
        Asp, Hsp = _sparsity(A_pat), _sparsity(H_pat)
        solver = cs.conic("hp", "hpipm", {"h": Hsp, "a": Asp},
                          {"N": N, "nx": nxs, "nu": [nu] * N + [0], "ng": ngs, "error_on_fail": False})
        A, H = np.zeros((na, nz)), np.zeros((nz, nz))
        r = c = 0
        gap_rows = np.zeros(na, bool)
        for k in range(N):
            n0, n1 = nxs[k], nxs[k + 1]
            A[r:r + n1, c:c + n0] = np.eye(n1, n0)
            A[r:r + n1, c + n0:c + n0 + nu] = 0.1 * rng.standard_normal((n1, nu))
            A[r:r + n1, c + n0 + nu:c + n0 + nu + n1] = -np.eye(n1)
            A[r + n1:r + n1 + ng, c:c + n0 + nu] = rng.standard_normal((ng, n0 + nu))
            M = rng.standard_normal((n0, n0))
            H[c:c + n0, c:c + n0] = 0.01 * M @ M.T
            H[c + n0:c + n0 + nu, c + n0:c + n0 + nu] = np.eye(nu)
            gap_rows[r:r + n1] = True
            r, c = r + n1 + ng, c + n0 + nu
        H[c:, c:] = np.eye(nz - c)
        lba, uba = np.where(gap_rows, 0.0, -1.0), np.where(gap_rows, 0.0, 0.3)
        args = {"h": cs.DM(Hsp, H.T[H_pat.T]), "a": cs.DM(Asp, A.T[A_pat.T]), "g": rng.standard_normal(nz),
                "lba": lba, "uba": uba, "lbx": np.full(nz, -1e8), "ubx": np.full(nz, 1e8)}
        times, iters = [], []
        for _ in range(repeat):
            t0 = time.perf_counter_ns()
            solver(**args)
            times.append((time.perf_counter_ns() - t0) / 1e3)
            iters.append(int(solver.stats().get("iter_count", -1)))
        out["rows"][str(N)] = {"median_us": float(np.median(times)), "iterations": int(np.median(iters)),
                               "status": str(solver.stats().get("return_status"))}
    first = out["rows"][str(horizons[0])]["median_us"]
    for r in out["rows"].values():
        r["ratio_to_first_horizon"] = r["median_us"] / first
    return out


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
    lines += ["", f"hpipm (CasADi {hp['casadi']}), a dense DM's sparsity: {hp['dense_sparsity']}",
              "hpipm on OCP QPs of the panda MPC's stage size (nx 21, nu 7, ng 30), median µs (iterations, "
              "x first horizon)"]
    for h, r in hp["rows"].items():
        lines.append(f"{h:>8}{r['median_us']:>11.1f}{r['iterations']:>6}{r['ratio_to_first_horizon']:>8.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problem", type=Path, default=DEFAULT_BENCH_PROBLEM)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--horizons", default="10,20,40")
    ap.add_argument("--only", nargs="*", choices=list(ROUTES))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--params", nargs="*", default=[], metavar="KEY=VALUE",
                    help="mpc parameters every row gets (and the recording with --record-with mpc), e.g. "
                         "reference=image")
    ap.add_argument("--record-with", default="ibvs",
                    help="the controller whose closed-loop run gives the replayed states (mpc: its own states; on "
                         "an ibvs run the pose reference's plans depart from the recorded motion)")
    args = ap.parse_args(argv)
    horizons = [int(h) for h in args.horizons.split(",")]
    common: dict[str, Any] = {}
    for kv in args.params:
        key, sep, value = kv.partition("=")
        if not sep:
            ap.error(f"--params: expected KEY=VALUE, got {kv!r}")
        common[key] = json.loads(value) if value[:1] in "0123456789-[{" or value in ("true", "false") else value
    result = {"omp_num_threads": os.environ.get("OMP_NUM_THREADS", "unset"), "blas": blas_part(horizons),
              "params": common,
              "routes": routes_part(args.problem, horizons, args.steps, args.only, args.record_with, common),
              "hpipm": hpipm_part(horizons)}
    print(format_report(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
