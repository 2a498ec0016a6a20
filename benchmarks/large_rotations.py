"""Large 3-D rotations of the free camera: where the image-based laws stop short of the goal, side by side.

    .venv/bin/python benchmarks/large_rotations.py [--cases 12] [--seed 7] [--controllers ibvs,qp,mpc,pbvs]

Each case moves the camera, 1 m from a 0.2 m square and looking at its centre, to a goal seen from a
direction tilted by 15-40 deg, turned about its optical axis by 100-160 deg (seeded), under the standard
suite's free-camera limits and the clip actuator. Prints each controller's status and final error per case;
a controller is ``name`` or ``name:key=value:...``.

Measured here (seed 7, one run each, ``--controllers ibvs,pbvs,qp:rotation_weight=0,qp,mpc:reference=image,mpc``):
ibvs converges on 0 of 12, the image error alone (qp with ``rotation_weight = 0``, mpc with ``reference =
"image"``) on 1 of 12, all three stopping at the same 7-13 px on the others: a stationary point of the points'
error (L+ e = 0 with e != 0) that the MPC's 1 s look-ahead does not leave either. pbvs, which servoes on the
pose, converges on 9 (it loses the features on 3). With their defaults qp (the camera's rotation error as
rows below the task) and mpc (the reference along the camera's straight path, the centroid on the image line)
converge on 12 of 12.
"""

from __future__ import annotations

import argparse
import ast
from typing import Any

import numpy as np
import pinocchio as pin

from vservo import make_controller, simulate
from vservo.problem import problem_from_dict
from vservo.suites import FREE_CAMERA_LIMITS


def looking_at(centre: np.ndarray, roll: float) -> np.ndarray:
    """The rotation of a camera at ``centre`` whose optical axis meets the origin, turned by ``roll`` about it."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z]) @ pin.rpy.rpyToMatrix(0.0, 0.0, roll)


def case(rng: np.random.Generator) -> tuple[dict[str, Any], float, float]:
    """One problem (as a problem file's dict), its turn and its tilt (deg)."""
    turn, tilt, azimuth = np.radians(rng.uniform(100, 160)), np.radians(rng.uniform(15, 40)), rng.uniform(0, 2 * np.pi)
    start = np.array([0.0, 0.0, -1.0])
    goal = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
    pose = {k: {"camera": {"xyz": c.tolist(), "rpy": pin.rpy.matrixToRpy(looking_at(c, r)).tolist()}}
            for k, c, r in (("start", start, 0.0), ("goal", goal, turn))}
    data = {"description": "large 3-D rotation (benchmarks/large_rotations.py)",
            "camera": {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0},
            "robot": {"type": "free", "velocity_max": FREE_CAMERA_LIMITS["robot.velocity_max"],
                      "acceleration_max": FREE_CAMERA_LIMITS["robot.acceleration_max"]},
            "plant": {"actuator": "clip"},
            "target": {"points": [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]},
            **pose, "limits": {"image_margin_px": 10.0, "retreat_max_m": 0.3},
            "sim": {"dt": 0.01, "t_max": 15.0, "tol_px": 0.5}}
    return data, float(np.degrees(turn)), float(np.degrees(tilt))


def controller_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``name`` or ``name:key=value:key=value`` (values as Python literals, else strings) -> (name, params)."""
    name, *pairs = spec.split(":")
    params: dict[str, Any] = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        try:
            params[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            params[key] = value
    return name, params


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--controllers", default="ibvs,qp,mpc,pbvs",
                    help="comma-separated: name or name:key=value:... (e.g. qp:rotation_weight=0)")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    specs = a.controllers.split(",")
    names = specs
    print("| case | turn (deg) | tilt (deg) | " + " | ".join(names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    for i in range(a.cases):
        data, turn, tilt = case(rng)
        problem = problem_from_dict(data)
        cells = []
        for spec in specs:
            name, params = controller_spec(spec)
            m = simulate(problem, make_controller(name, **params)).metrics
            cells.append(f"{m.status} {m.final_error_px:.1f} px")
        print(f"| {i} | {turn:.0f} | {tilt:.0f} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
