"""What the plant costs per control step, and what the acceleration rows cost qp (issue 10, benchmarks).

Run from the repository root: ``python benchmarks/plant_bench.py [--steps 300] [--repeat 5] [--json]``.

1. Plant overhead with ``substeps = 1``: per step, the plant's path (``IdealSensor.measure`` +
   ``Actuator.apply`` + ``KinematicBody.advance``) against the textbook loop's (project the target,
   convert to pixels, ``Robot.integrate``), on the same configurations and commands, interleaved in
   blocks so the machine's drift hits both alike. Medians in µs and their difference.
2. ``qp`` with the acceleration rows (its default under the robot's data-sheet limits) against
   ``qp`` without them and ``ibvs``, on the same recorded states (``vservo.bench.time_controllers``).
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from vservo.bench import record_states, time_controllers
from vservo.plant import Actuator, KinematicBody
from vservo.problem import Problem, load_problem
from vservo.sensing import IdealSensor

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = {"panda-bench (7 joints)": ROOT / "problems/bench/panda-bench.toml",
            "rotz-90 (free camera)": ROOT / "problems/seed/rotz-90.toml"}
NO_ACCELERATION = "joint_position,joint_velocity,camera_twist,visibility,retreat"


def plant_overhead(problem: Problem, steps: int, repeat: int, block: int = 25) -> dict[str, Any]:
    """Median µs per step of the textbook path and of the plant's (ideal and clip actuators)."""
    rng = np.random.default_rng(0)
    robot, camera, points = problem.robot, problem.camera, problem.target_points
    states = record_states(problem, steps)
    qs = [s[1] for s in states]
    us = [rng.normal(0.0, 0.1, robot.nv) for _ in qs]
    dt = problem.sim.dt
    sensor = IdealSensor(problem)
    body = KinematicBody(robot)
    actuators = {mode: Actuator(mode, problem.actuator_limits, dt, robot.joint_names()) for mode in ("ideal", "clip")}

    def textbook(q: np.ndarray, u: np.ndarray) -> None:
        proj = camera.project(robot.camera_pose(q), points)
        camera.to_pixels(proj.xy)
        robot.integrate(q, u, dt)

    def plant(mode: str):
        act = actuators[mode]

        def run(q: np.ndarray, u: np.ndarray) -> None:
            sensor.measure(robot.camera_pose(q), np.zeros(6))
            body.q = q
            body.advance(act.apply(u), dt)
        return run

    paths = {"textbook loop": textbook, "plant, ideal actuator": plant("ideal"), "plant, clip actuator": plant("clip")}
    times: dict[str, list[float]] = {k: [] for k in paths}
    gc.disable()
    try:
        for _ in range(repeat):
            for start in range(0, len(qs), block):
                for name, fn in paths.items():
                    for q, u in zip(qs[start:start + block], us[start:start + block], strict=True):
                        t0 = time.perf_counter_ns()
                        fn(q, u)
                        times[name].append((time.perf_counter_ns() - t0) / 1e3)
    finally:
        gc.enable()
    med = {k: float(np.median(v)) for k, v in times.items()}
    base = med["textbook loop"]
    return {"median_us": med, "added_us": {k: v - base for k, v in med.items() if k != "textbook loop"},
            "samples": len(times["textbook loop"])}


def qp_rows(problem: Problem, steps: int, repeat: int) -> dict[str, Any]:
    states = record_states(problem, steps)
    rows = {"ibvs": ("ibvs", {}), "qp (acceleration rows)": ("qp", {}),
            "qp (no acceleration rows)": ("qp", {"constraints": NO_ACCELERATION})}
    res = time_controllers(problem, rows, states, repeat)
    base = res["ibvs"]["median_us"]
    for r in res.values():
        if "median_us" in r:
            r["ratio_to_ibvs"] = r["median_us"] / base
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out: dict[str, Any] = {"plant_overhead": {}, "qp_acceleration_rows": {}}
    for label, path in PROBLEMS.items():
        p = load_problem(path, {"plant.substeps": 1})
        out["plant_overhead"][label] = plant_overhead(p, args.steps, args.repeat)
    panda = load_problem(PROBLEMS["panda-bench (7 joints)"])
    out["qp_acceleration_rows"]["panda-bench (7 joints)"] = qp_rows(panda, args.steps, args.repeat)
    if args.json:
        print(json.dumps(out, indent=2))
        return
    for label, r in out["plant_overhead"].items():
        print(f"plant overhead, substeps = 1, on {label} ({r['samples']} steps per path)")
        for k, v in r["median_us"].items():
            extra = f"   added {r['added_us'][k]:+.1f} us" if k in r["added_us"] else ""
            print(f"  {k:<26}{v:>8.1f} us{extra}")
    for label, rows in out["qp_acceleration_rows"].items():
        print(f"controller step on {label}")
        for k, r in rows.items():
            print(f"  {k:<26}{r['median_us']:>8.1f} us  p99 {r['p99_us']:>7.1f}  x ibvs {r['ratio_to_ibvs']:.2f}")


if __name__ == "__main__":
    main()
