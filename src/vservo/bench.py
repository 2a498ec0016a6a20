"""Per-step compute time of every controller on the same recorded states, side by side in one process."""

from __future__ import annotations

import gc
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from .controllers import available_controllers, make_controller
from .problem import Problem, load_problem
from .simulate import simulate

DEFAULT_BENCH_PROBLEM = Path(__file__).resolve().parents[2] / "problems" / "bench" / "panda-bench.toml"


def record_states(problem: Problem, steps: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(pixels, q, depths) along an ``ibvs`` run: the states every controller is timed on."""
    traj = simulate(problem, make_controller("ibvs"), t_max=steps * problem.sim.dt)
    n = min(steps, traj.steps)
    return [(traj.measured_pixels[k], traj.q[k], traj.depth[k]) for k in range(n)]


def time_controller(problem: Problem, name: str, params: dict[str, Any], states: list, repeat: int = 1
                    ) -> dict[str, float]:
    """Median, p99 and mean of the step time (us) of one controller over the recorded states."""
    times = []
    for _ in range(repeat):
        c = make_controller(name, **params)
        c.reset(problem)
        gc.disable()
        try:
            for pixels, q, depth in states:
                t0 = time.perf_counter_ns()
                c.step(pixels, q, depth)
                times.append((time.perf_counter_ns() - t0) / 1e3)
        finally:
            gc.enable()
    a = np.asarray(times)
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "mean_us": float(a.mean()),
            "steps": int(a.size)}


def run_bench(problem_path: str | Path, steps: int = 300, only: list[str] | None = None, repeat: int = 1
              ) -> dict[str, Any]:
    """Time every registered controller's bench rows on one problem's recorded states."""
    problem = load_problem(problem_path)
    states = record_states(problem, steps)
    rows: dict[str, dict[str, float]] = {}
    for cls in available_controllers().values():
        for row, params in cls.bench_variants().items():
            if only and row not in only:
                continue
            try:
                rows[row] = time_controller(problem, cls.name, params, states, repeat)
            except Exception as exc:  # noqa: BLE001 (a missing backend must not hide the other rows)
                rows[row] = {"error": f"{type(exc).__name__}: {exc}"}
    base = rows.get("ibvs", {}).get("median_us")
    if base:
        for r in rows.values():
            if "median_us" in r:
                r["ratio_to_ibvs"] = r["median_us"] / base
    return {"problem": problem.name, "states": len(states), "machine": platform.processor() or platform.machine(),
            "controllers": rows}


def format_table(result: dict[str, Any]) -> str:
    lines = [f"bench on {result['problem']} ({result['states']} recorded states)",
             f"{'controller':<18}{'median us':>12}{'p99 us':>12}{'x ibvs':>10}"]
    for name, r in result["controllers"].items():
        if "error" in r:
            lines.append(f"{name:<18}  {r['error']}")
        else:
            lines.append(f"{name:<18}{r['median_us']:>12.1f}{r['p99_us']:>12.1f}{r.get('ratio_to_ibvs', 0):>10.2f}")
    return "\n".join(lines)
