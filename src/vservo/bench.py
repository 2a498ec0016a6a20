"""Per-step compute time of every controller on the same recorded states, side by side in one process."""

from __future__ import annotations

import gc
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from .controllers import available_controllers, make_controller
from .errors import ParameterError
from .problem import Problem, load_problem
from .resources import bundled_problem
from .simulate import simulate

DEFAULT_BENCH_PROBLEM = bundled_problem("bench/panda-bench.toml")


def record_states(problem: Problem, steps: int, controller: str = "ibvs", params: dict[str, Any] | None = None
                  ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(pixels, q, depths) along a run of ``controller`` (default ``ibvs``) with ``params`` (None: its defaults):
    the states every controller is timed on."""
    traj = simulate(problem, make_controller(controller, **(params or {})), t_max=steps * problem.sim.dt)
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


def step_samples(problem: Problem, rows: dict[str, tuple[str, dict[str, Any]]], states: list, block: int = 20
                 ) -> tuple[dict[str, list[tuple[int, int]]], dict[str, dict[str, Any]]]:
    """One pass of every row over ``states``, taking turns in blocks of ``block`` consecutive states.

    A shared machine's speed drifts over seconds; taking turns block by block makes the drift hit
    every row alike, so the ratios between rows hold even when absolute times do not, while within a
    block a controller runs as in its own loop (warm caches); the garbage collector is off. Returns,
    per row, the (process CPU ns, wall ns) of each step, and the error of each row whose set-up or
    step raised (its samples are dropped).
    """
    live: dict[str, Any] = {}
    errors: dict[str, dict[str, Any]] = {}
    samples: dict[str, list[tuple[int, int]]] = {r: [] for r in rows}
    for row, (name, params) in rows.items():
        try:
            c = make_controller(name, **params)
            c.reset(problem)
            live[row] = c
        except Exception as exc:  # noqa: BLE001 (a missing backend must not hide the other rows)
            errors[row] = {"error": f"{type(exc).__name__}: {exc}"}
    gc.disable()
    try:
        for start in range(0, len(states), block):
            for row, c in list(live.items()):
                for pixels, q, depth in states[start:start + block]:
                    c0, w0 = time.process_time_ns(), time.perf_counter_ns()
                    try:
                        c.step(pixels, q, depth)
                    except Exception as exc:  # noqa: BLE001
                        errors[row] = {"error": f"{type(exc).__name__}: {exc}"}
                        del live[row]
                        break
                    w1, c1 = time.perf_counter_ns(), time.process_time_ns()
                    samples[row].append((c1 - c0, w1 - w0))
    finally:
        gc.enable()
    return {r: v for r, v in samples.items() if r not in errors}, errors


def time_controllers(problem: Problem, rows: dict[str, tuple[str, dict[str, Any]]], states: list, repeat: int = 1,
                     block: int = 20) -> dict[str, dict[str, Any]]:
    """Wall-clock step times of several controllers over ``repeat`` passes of :func:`step_samples`.

    A row whose set-up or step raises reports its error instead of times.
    """
    out: dict[str, dict[str, Any]] = {}
    times: dict[str, list[float]] = {r: [] for r in rows}
    for _ in range(repeat):
        samples, errors = step_samples(problem, {r: v for r, v in rows.items() if r not in out}, states, block)
        out.update(errors)
        for row, s in samples.items():
            times[row].extend(wall / 1e3 for _, wall in s)
    for row in rows:
        if row not in out:
            out[row] = _summary(times[row])
    return {row: out[row] for row in rows}


def bench_rows(params: dict[str, dict[str, Any]] | None = None, only: list[str] | None = None
               ) -> dict[str, tuple[str, dict[str, Any]]]:
    """Every registered controller's bench rows (row -> (controller, parameters)); ``params`` (controller ->
    parameters) applies to every row of that controller, e.g. ``{"mpc": {"horizon": 20}}`` to mpc and mpc-rti."""
    params = params or {}
    known = available_controllers()
    for name in params:
        if name not in known:
            raise ParameterError(name, None, f"--param names an unknown controller (available: {', '.join(known)})")
    wanted: dict[str, tuple[str, dict[str, Any]]] = {}
    for cls in known.values():
        for row, row_params in cls.bench_variants().items():
            if not only or row in only:
                wanted[row] = (cls.name, {**row_params, **params.get(cls.name, {})})
    return wanted


def parse_bench_params(items: list[tuple[str, Any]]) -> dict[str, dict[str, Any]]:
    """``[("mpc.horizon", 20), ...]`` -> ``{"mpc": {"horizon": 20}}`` (``--param NAME.KEY=VALUE``)."""
    out: dict[str, dict[str, Any]] = {}
    for dotted, value in items:
        name, sep, key = dotted.partition(".")
        if not sep or not key:
            raise ParameterError("?", dotted, "expected --param controller.key=value (e.g. mpc.horizon=20)")
        out.setdefault(name, {})[key] = value
    return out


def run_bench(problem_path: str | Path, steps: int = 300, only: list[str] | None = None, repeat: int = 1,
              params: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Time every registered controller's bench rows on one problem's recorded states, interleaved."""
    problem = load_problem(problem_path)
    states = record_states(problem, steps)
    rows = time_controllers(problem, bench_rows(params, only), states, repeat)
    _ratios(rows)
    return {"problem": problem.name, "states": len(states), "machine": platform.processor() or platform.machine(),
            "interleaved": True, "params": params or {}, "controllers": rows}


def _ratios(rows: dict[str, dict[str, Any]]) -> None:
    base = rows.get("ibvs", {}).get("median_us")
    if base:
        for r in rows.values():
            if "median_us" in r:
                r["ratio_to_ibvs"] = r["median_us"] / base


def run_horizons(problem_path: str | Path, horizons: list[int], steps: int = 300, only: list[str] | None = None,
                 repeat: int = 1, params: dict[str, dict[str, Any]] | None = None, controller: str = "mpc"
                 ) -> dict[str, Any]:
    """The scaling table: every bench row of ``controller`` at every horizon (and ibvs), timed interleaved
    in one run, with each row's ratio to its time at the first horizon and to ibvs."""
    if not horizons or any(h < 1 for h in horizons):
        raise ParameterError(controller, "horizon", f"--horizons: expected positive integers, got {horizons}")
    problem = load_problem(problem_path)
    states = record_states(problem, steps)
    base_rows = bench_rows(params, None)
    variants = {r: v for r, v in base_rows.items() if v[0] == controller and (not only or r in only)}
    rows: dict[str, tuple[str, dict[str, Any]]] = {"ibvs": base_rows["ibvs"]} if "ibvs" in base_rows else {}
    for h in horizons:
        for row, (name, p) in variants.items():
            rows[f"{row}@{h}"] = (name, {**p, "horizon": h})
    timed = time_controllers(problem, rows, states, repeat)
    _ratios(timed)
    first = horizons[0]
    for row in variants:
        ref = timed.get(f"{row}@{first}", {}).get("median_us")
        for h in horizons:
            r = timed[f"{row}@{h}"]
            if ref and "median_us" in r:
                r["ratio_to_first_horizon"] = r["median_us"] / ref
    return {"problem": problem.name, "states": len(states), "machine": platform.processor() or platform.machine(),
            "interleaved": True, "params": params or {}, "horizons": horizons, "controllers": timed}


def add_perception_rows(result: dict[str, Any], frames: int = 300) -> dict[str, Any]:
    """Add ``result["perception"]``: render and detect times per detector (aruco, corners, dots) at
    640×480 (``vservo.perception_bench.perception_rows`` on its default problem), ``frames`` frames each.

    The controller rows are left as they are; needs OpenCV (ImportError otherwise).
    """
    from .perception_bench import perception_rows

    result["perception"] = perception_rows(frames=frames)
    return result


def format_perception(rows: list[dict[str, Any]]) -> str:
    """The perception rows as a text table (median and p99 of render, detect and their sum, in us)."""
    problem = rows[0]["problem"] if rows else "?"
    lines = [f"perception on {problem} (frames per row: {rows[0]['frames'] if rows else 0})",
             f"{'detector':<12}{'image':>10}{'render us':>12}{'detect us':>12}{'total us':>12}{'p99 us':>12}"
             f"{'missing':>9}"]
    for r in rows:
        lines.append(f"{r['detector']:<12}{r['image']:>10}{r['render']['median_us']:>12.1f}"
                     f"{r['detect']['median_us']:>12.1f}{r['total']['median_us']:>12.1f}"
                     f"{r['total']['p99_us']:>12.1f}{r['frames_missing']:>9d}")
    return "\n".join(lines)


def format_table(result: dict[str, Any]) -> str:
    """The bench result as a text table (with the ratio to the first horizon for a ``--horizons`` run, and
    the perception table after it when the result has ``perception`` rows)."""
    scaling = "horizons" in result
    head = f"{'controller':<22}{'median us':>12}{'p99 us':>12}{'x ibvs':>10}"
    if scaling:
        head += f"{'x h' + str(result['horizons'][0]):>10}"
    lines = [f"bench on {result['problem']} ({result['states']} recorded states)", head]
    for name, r in result["controllers"].items():
        if "error" in r:
            lines.append(f"{name:<22}  {r['error']}")
            continue
        line = f"{name:<22}{r['median_us']:>12.1f}{r['p99_us']:>12.1f}{r.get('ratio_to_ibvs', 0):>10.2f}"
        if scaling and "ratio_to_first_horizon" in r:
            line += f"{r['ratio_to_first_horizon']:>10.2f}"
        lines.append(line)
    if "perception" in result:
        lines += ["", format_perception(result["perception"])]
    return "\n".join(lines)
