"""Step time of the MPC's solvers side by side with ibvs and qp, on the same recorded states, in one process.

    .venv/bin/python benchmarks/mpc_bench.py [--problem PATH] [--steps 300] [--repeat 1] [--json OUT.json]

Rows: ``ibvs``, ``qp``, ``mpc`` (the compiled Gauss–Newton SQP, full solve), ``mpc-rti`` (one SQP
iteration per step), ``mpc-ipopt`` and ``mpc-sqpmethod-<backend>`` (CasADi's nlpsol on the same NLP).
Each row is timed with ``vservo.bench.time_controller`` on the states ``vservo.bench.record_states``
recorded along an ``ibvs`` run. Every controller is set up once before it is timed, so that code
generation and compilation (reported from ``controller.codegen``: status, compile time of this run,
set-up time) stay out of the step times; a ``cached`` status means an earlier run compiled it.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

from vservo.bench import DEFAULT_BENCH_PROBLEM, record_states, time_controller
from vservo.controllers import make_controller
from vservo.problem import load_problem

ROWS: dict[str, tuple[str, dict[str, Any]]] = {
    "ibvs": ("ibvs", {}),
    "qp": ("qp", {}),
    "mpc": ("mpc", {}),
    "mpc-rti": ("mpc", {"rti": True}),
    "mpc-ipopt": ("mpc", {"solver": "ipopt"}),
    "mpc-sqpmethod-qpoases": ("mpc", {"solver": "sqpmethod", "qp_solver": "qpoases"}),
    "mpc-sqpmethod-osqp": ("mpc", {"solver": "sqpmethod", "qp_solver": "osqp"}),
    "mpc-sqpmethod-daqp": ("mpc", {"solver": "sqpmethod", "qp_solver": "daqp"}),
}


def bench(problem_path: Path, steps: int, repeat: int, only: list[str] | None = None) -> dict[str, Any]:
    """Time every row (or those in ``only``); compile information of the MPC rows alongside."""
    problem = load_problem(problem_path)
    states = record_states(problem, steps)
    rows: dict[str, dict[str, Any]] = {}
    for row, (name, params) in ROWS.items():
        if only and row not in only:
            continue
        try:
            c = make_controller(name, **params)
            t0 = time.perf_counter()
            c.reset(problem)  # compiles (or loads the cache) now, outside the timed steps
            setup = time.perf_counter() - t0
            info = dict(getattr(c, "codegen", {}))
            r: dict[str, Any] = dict(time_controller(problem, name, params, states, repeat))
            r.update({"setup_s": setup, "codegen": info.get("status", ""),
                      "compile_time_s": float(info.get("compile_time_s", 0.0))})
            failed = 0
            for pixels, q, depth in states:  # how often the solver failed on these states (untimed)
                c.step(pixels, q, depth)
                failed += bool(c.last_info.failed)
            r["failed_steps"] = failed
            rows[row] = r
        except Exception as exc:  # noqa: BLE001 (a missing backend must not hide the other rows)
            rows[row] = {"error": f"{type(exc).__name__}: {exc}"}
    base = rows.get("ibvs", {}).get("median_us")
    for r in rows.values():
        if base and "median_us" in r:
            r["ratio_to_ibvs"] = r["median_us"] / base
    return {"problem": problem.name, "states": len(states), "machine": platform.processor() or platform.machine(),
            "python": sys.version.split()[0], "rows": rows}


def format_table(result: dict[str, Any]) -> str:
    lines = [f"mpc bench on {result['problem']} ({result['states']} recorded states, {result['machine']})",
             f"{'row':<24}{'median us':>11}{'p99 us':>11}{'x ibvs':>9}{'failed':>8}  {'codegen':<12}"
             f"{'compile s':>10}{'setup s':>9}"]
    for name, r in result["rows"].items():
        if "error" in r:
            lines.append(f"{name:<24}  {r['error']}")
            continue
        lines.append(f"{name:<24}{r['median_us']:>11.1f}{r['p99_us']:>11.1f}{r.get('ratio_to_ibvs', 0):>9.1f}"
                     f"{r['failed_steps']:>8d}  {r['codegen'] or '-':<12}{r['compile_time_s']:>10.2f}"
                     f"{r['setup_s']:>9.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problem", type=Path, default=DEFAULT_BENCH_PROBLEM, help="problem file (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=300, help="recorded states to time each row on")
    ap.add_argument("--repeat", type=int, default=1, help="timed passes over the states per row")
    ap.add_argument("--only", nargs="*", choices=list(ROWS), help="rows to run (default: all)")
    ap.add_argument("--json", type=Path, help="also write the result as JSON here")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeat < 1:
        ap.error("--steps and --repeat must be >= 1")
    if not args.problem.is_file():
        ap.error(f"--problem: no such file {args.problem}")
    result = bench(args.problem, args.steps, args.repeat, args.only)
    print(format_table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
