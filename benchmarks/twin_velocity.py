"""Does the MuJoCo twin's velocity loop stay within the robot's data sheet?

    .venv/bin/python benchmarks/twin_velocity.py [--problem PATH ...] [--json OUT.json]

For each arm problem (default: the ``twin`` suite's arms) and each joint, from rest at ``q0``, the joint is
commanded at its velocity limit toward its farther position limit for 0.4 s, then to zero, through the
``clip`` actuator (so the command ramps at the robot's rate under its acceleration and jerk limits, as in a
run). The twin's instantaneous joint velocities are sampled every robot period; printed per joint: the
peak |velocity| over the velocity limit (above 1: the twin left the data sheet).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from vservo.twin.gl import choose_backend

choose_backend()  # before mujoco is imported: EGL, then OSMesa, unless MUJOCO_GL is set

from vservo.plant import Actuator  # noqa: E402
from vservo.problem import load_problem  # noqa: E402
from vservo.suites import suite_files  # noqa: E402
from vservo.twin import MujocoBody  # noqa: E402

HOLD_STEPS, STOP_STEPS = 40, 20


def peak_ratios(path: Path) -> list[float]:
    """Per joint: the peak |velocity| / velocity limit of the twin over a full-speed move and stop."""
    problem = load_problem(path, {"plant.actuator": "clip"})
    body = MujocoBody(problem)
    robot, dt = problem.robot, problem.sim.dt
    v_max = np.asarray(problem.actuator_limits.velocity, dtype=float)
    out = []
    for j in range(robot.nv):
        actuator = Actuator.from_problem(problem)
        body.reset(problem.q0)
        actuator.reset()
        up = robot.position_upper[j] - problem.q0[j] > problem.q0[j] - robot.position_lower[j]
        peak = 0.0
        for k in range(HOLD_STEPS + STOP_STEPS):
            command = np.zeros(robot.nv)
            if k < HOLD_STEPS:
                command[j] = v_max[j] if up else -v_max[j]
            actuator.apply(command)
            profile = actuator.profile
            for row in profile:  # one robot period at a time, to sample the velocity each period
                body.advance(row, dt / len(profile))
                peak = max(peak, float(abs(body.joint_velocity[j]) / v_max[j]))
        out.append(peak)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", action="append", type=Path, help="an arm problem (repeatable)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    paths = args.problem or [p for p in suite_files("twin") if "free" not in p.stem]
    results: dict[str, Any] = {}
    for path in paths:
        ratios = peak_ratios(path)
        results[path.stem] = ratios
        print(f"{path.stem:24s} peak |v| / v_max per joint: {' '.join(f'{r:.4f}' for r in ratios)}"
              f"   max {max(ratios):.4f}")
    worst = max(max(r) for r in results.values())
    print(f"worst over all joints: {worst:.4f} ({'within' if worst <= 1.0 else 'beyond'} the data sheet)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
