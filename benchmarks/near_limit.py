"""Near-limit sweep: does each controller stop a joint that starts moving toward its limit?

For each arm (panda, ur5, xarm7), each bounded joint and each side, the run starts with that joint
moving toward the limit at a fraction of its velocity limit, as far from the model's position limit
as the robot needs to stop (braking as hard as its acceleration and jerk limits allow, under the
plant's ramp at its rate) plus ``--slack`` rad. The goal is the camera pose with that joint 0.3 rad
beyond its limit (the task pulls it through the wall), with a target placed in front of the camera at
the start. A controller that sees the wall only
within its horizon (or one step ahead) brakes too late and crosses the model's limit; one that keeps
a braking-distance bound (viability) stops in time. Prints the crossings per controller (and per
arm), and how many runs were inconclusive (the run ended, e.g. a feature left the image, before the
joint had stopped).

    PYTHONPATH=src python benchmarks/near_limit.py [--robots panda,ur5,xarm7] [--speeds 0.5,1.0] [--json]
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

import vservo
from vservo.constraints.feasible import CommandBoxes
from vservo.errors import ProblemError
from vservo.problem import Problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
BASES = {robot: ROOT / "problems" / "arms-extra" / f"{robot}-joint-limit.toml" for robot in ("panda", "ur5", "xarm7")}
CONTROLLERS = ("ibvs", "qp", "mpc")


@dataclass
class Row:
    """One run of the sweep."""

    robot: str
    joint: str
    side: str
    speed: float  # fraction of the joint's velocity limit
    controller: str
    status: str
    crossed: bool  # the joint went beyond the model's position limit
    excess_rad: float  # how far beyond (0: never)
    stopped: bool  # the joint stopped (or turned back) before the run ended: the result is conclusive


def braking_distance(problem: Problem, joint: int, v0: float) -> float:
    """How far joint ``joint`` (a velocity index) moving at ``v0`` > 0 travels before it stops, braking as hard
    as the hard boxes allow from rest of the acceleration (constraints.feasible), under the plant's ramp."""
    boxes = CommandBoxes.from_problem(problem)
    nv = problem.robot.nv
    m = problem.actuator_limits.robot_periods(problem.sim.dt)
    dt = problem.sim.dt
    u1 = np.zeros(nv)
    u1[joint] = v0
    u2 = u1.copy()
    dist = 0.0
    for _ in range(100_000):
        lo, _ = boxes.box(u1, u2)
        u = max(float(lo[joint]), 0.0)
        w = (np.arange(1, m + 1) / m) if m > 1 else np.ones(1)
        dist += dt / m * float(np.sum(u1[joint] + w * (u - u1[joint])))
        u2, u1 = u1.copy(), u1.copy()
        u1[joint] = u
        if u <= 0.0:
            return dist
    return dist


def _square_in_front(problem: Problem, q: np.ndarray, depth: float = 0.4, half: float = 0.06) -> list[list[float]]:
    """A square target ``depth`` m ahead of the camera at configuration q, in the world frame."""
    oMc = problem.robot.camera_pose(q)
    pts = np.array([[-half, -half, depth], [half, -half, depth], [half, half, depth], [-half, half, depth]])
    world = (oMc.rotation @ pts.T).T + oMc.translation
    return [[round(float(x), 6) for x in p] for p in world]


def cases(robot: str, speeds: tuple[float, ...], slack: float = 0.01, joints: list[int] | None = None,
          sides: tuple[str, ...] = ("upper", "lower")):
    """Yield (joint name, side, speed, problem, initial velocity) for the sweep (a case whose start or goal is
    not a valid problem, e.g. the target behind the camera, is left out)."""
    import tomllib

    base_data = tomllib.loads(BASES[robot].read_text())
    base = problem_from_dict(copy.deepcopy(base_data), BASES[robot])
    rob = base.robot
    iq, iv = rob.bounded_joints
    names = rob.joint_names()
    vmax = base.actuator_limits.velocity
    for k, (jq, jv) in enumerate(zip(iq, iv, strict=True)):
        if joints is not None and k not in joints:
            continue
        lo, hi = float(rob.position_lower[jq]), float(rob.position_upper[jq])
        for side in sides:
            sign = 1.0 if side == "upper" else -1.0
            limit = hi if side == "upper" else lo
            for f in speeds:
                v = f * float(vmax[jv]) if np.isfinite(vmax[jv]) else f
                d = braking_distance(base, int(jv), v) + slack
                q0 = np.array(base.q0, dtype=float)
                q0[jq] = limit - sign * d
                if not lo < q0[jq] < hi:
                    continue
                goal = q0.copy()
                goal[jq] = limit + sign * 0.3  # the task pulls the joint through its hard limit
                oMg = rob.camera_pose(goal)
                data = copy.deepcopy(base_data)
                data["robot"]["q0"] = [float(x) for x in q0]
                rpy = [float(x) for x in pin.rpy.matrixToRpy(oMg.rotation)]
                data["goal"] = {"camera": {"xyz": [float(x) for x in oMg.translation], "rpy": rpy}}
                data["target"] = {"points": _square_in_front(base, q0)}
                data["camera"].update(fx=300.0, fy=300.0)  # a wide view: the target stays in sight longer
                data["sim"].update(t_max=1.5, tol_px=1e-9)  # run the whole span: the joint must stop
                data.setdefault("plant", {})["actuator"] = "clip"
                try:
                    problem = problem_from_dict(data, BASES[robot], name=f"{robot}-{names[jq]}-{side}-{f:g}")
                except ProblemError:
                    continue
                v0 = np.zeros(rob.nv)
                v0[jv] = sign * v
                yield names[jq], side, f, problem, v0


def run_case(problem: Problem, v0: np.ndarray, controller: str, joint: str, side: str) -> tuple[str, bool, float,
                                                                                                  bool]:
    """(status, crossed, excess, stopped) of one run."""
    traj = vservo.simulate(problem, vservo.make_controller(controller), initial_velocity=v0)
    rob = problem.robot
    jq = rob.joint_names().index(joint)
    q = traj.q[:, jq]
    if side == "upper":
        excess = float(np.max(q - rob.position_upper[jq]))
    else:
        excess = float(np.max(rob.position_lower[jq] - q))
    jv = int(np.flatnonzero(v0)[0])
    sign = np.sign(v0[jv])
    stopped = bool(np.any(sign * traj.qdot_executed[:, jv] <= 0.0)) if len(traj.qdot_executed) else False
    crossed = excess > 0.0 or traj.status == "joint_limit"
    return traj.status, crossed, max(excess, 0.0), stopped or crossed


def sweep(robots: tuple[str, ...], speeds: tuple[float, ...], controllers: tuple[str, ...], slack: float = 0.01,
          joints: list[int] | None = None, sides: tuple[str, ...] = ("upper", "lower")) -> list[Row]:
    """Every case of every robot, every controller."""
    rows = []
    for robot in robots:
        for joint, side, f, problem, v0 in cases(robot, speeds, slack, joints, sides):
            for c in controllers:
                status, crossed, excess, stopped = run_case(problem, v0, c, joint, side)
                rows.append(Row(robot, joint, side, f, c, status, crossed, excess, stopped))
    return rows


def summary(rows: list[Row]) -> dict[str, dict[str, int]]:
    """Per controller: runs, crossings, inconclusive runs."""
    out: dict[str, dict[str, int]] = {}
    for r in rows:
        s = out.setdefault(r.controller, {"runs": 0, "crossings": 0, "inconclusive": 0})
        s["runs"] += 1
        s["crossings"] += int(r.crossed)
        s["inconclusive"] += int(not r.stopped)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="panda,ur5,xarm7")
    ap.add_argument("--speeds", default="0.25,0.5,0.75,1.0", help="fractions of each joint's velocity limit")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--slack", type=float, default=0.01, help="rad beyond the braking distance at the start")
    ap.add_argument("--json", action="store_true", help="print every run as JSON lines")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = sweep(tuple(args.robots.split(",")), tuple(float(x) for x in args.speeds.split(",")),
                 tuple(args.controllers.split(",")), args.slack)
    if args.json:
        for r in rows:
            print(json.dumps(asdict(r)))
    print(f"near-limit sweep: {len(rows)} runs in {time.perf_counter() - t0:.0f} s")
    print(f"{'controller':<12}{'runs':>6}{'crossings':>11}{'inconclusive':>14}")
    for c, s in summary(rows).items():
        print(f"{c:<12}{s['runs']:>6}{s['crossings']:>11}{s['inconclusive']:>14}")
    for robot in dict.fromkeys(r.robot for r in rows):
        per = summary([r for r in rows if r.robot == robot])
        print(f"  {robot}: " + ", ".join(f"{c} {s['crossings']}/{s['runs']}" for c, s in per.items()))
    worst = [r for r in rows if r.crossed]
    for r in sorted(worst, key=lambda r: -r.excess_rad)[:10]:
        print(f"  crossing: {r.controller} {r.robot} {r.joint} {r.side} at {r.speed:g} x v_max: "
              f"{r.excess_rad:.4f} rad ({r.status})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
