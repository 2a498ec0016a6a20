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


def _summary(times: list[float]) -> dict[str, float]:
    a = np.asarray(times)
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "mean_us": float(a.mean()),
            "steps": int(a.size)}


def time_controller(problem: Problem, name: str, params: dict[str, Any], states: list, repeat: int = 1
                    ) -> dict[str, float]:
    """Median, p99 and mean of the step time (us) of one controller over the recorded states."""
    return time_controllers(problem, {name: (name, params)}, states, repeat)[name]


def time_controllers(problem: Problem, rows: dict[str, tuple[str, dict[str, Any]]], states: list, repeat: int = 1,
                     block: int = 20) -> dict[str, dict[str, Any]]:
    """Step times of several controllers, interleaved in blocks of ``block`` consecutive states.

    A shared machine's speed drifts over seconds; taking turns block by block makes the drift hit
    every row alike, so the ratios between rows hold even when absolute times do not, while within a
    block a controller runs as in its own loop (warm caches). A row whose set-up or step raises
    reports its error instead of times.
    """
    out: dict[str, dict[str, Any]] = {}
    times: dict[str, list[float]] = {r: [] for r in rows}
    for _ in range(repeat):
        live: dict[str, Any] = {}
        for row, (name, params) in rows.items():
            if row in out:
                continue
            try:
                c = make_controller(name, **params)
                c.reset(problem)
                live[row] = c
            except Exception as exc:  # noqa: BLE001 (a missing backend must not hide the other rows)
                out[row] = {"error": f"{type(exc).__name__}: {exc}"}
        gc.disable()
        try:
            for start in range(0, len(states), block):
                for row, c in list(live.items()):
                    for pixels, q, depth in states[start:start + block]:
                        t0 = time.perf_counter_ns()
                        try:
                            c.step(pixels, q, depth)
                        except Exception as exc:  # noqa: BLE001
                            out[row] = {"error": f"{type(exc).__name__}: {exc}"}
                            del live[row]
                            break
                        times[row].append((time.perf_counter_ns() - t0) / 1e3)
        finally:
            gc.enable()
    for row in rows:
        if row not in out:
            out[row] = _summary(times[row])
    return {row: out[row] for row in rows}


def run_bench(problem_path: str | Path, steps: int = 300, only: list[str] | None = None, repeat: int = 1
              ) -> dict[str, Any]:
    """Time every registered controller's bench rows on one problem's recorded states, interleaved."""
    problem = load_problem(problem_path)
    states = record_states(problem, steps)
    wanted: dict[str, tuple[str, dict[str, Any]]] = {}
    for cls in available_controllers().values():
        for row, params in cls.bench_variants().items():
            if not only or row in only:
                wanted[row] = (cls.name, params)
    rows = time_controllers(problem, wanted, states, repeat)
    base = rows.get("ibvs", {}).get("median_us")
    if base:
        for r in rows.values():
            if "median_us" in r:
                r["ratio_to_ibvs"] = r["median_us"] / base
    return {"problem": problem.name, "states": len(states), "machine": platform.processor() or platform.machine(),
            "interleaved": True, "controllers": rows}


def format_table(result: dict[str, Any]) -> str:
    lines = [f"bench on {result['problem']} ({result['states']} recorded states)",
             f"{'controller':<18}{'median us':>12}{'p99 us':>12}{'x ibvs':>10}"]
    for name, r in result["controllers"].items():
        if "error" in r:
            lines.append(f"{name:<18}  {r['error']}")
        else:
            lines.append(f"{name:<18}{r['median_us']:>12.1f}{r['p99_us']:>12.1f}{r.get('ratio_to_ibvs', 0):>10.2f}")
    return "\n".join(lines)
