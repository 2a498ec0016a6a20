"""One meaning of ``gain`` (docs/conventions.md): the image error decays at λ while no constraint is active.

Free camera, ideal actuator, small unconstrained motions: a pure translation and a small rotation.
"""

from __future__ import annotations

import numpy as np
import pytest

from vservo.controllers import make_controller
from vservo.problem import problem_from_dict
from vservo.simulate import simulate

GAIN = 1.5
CONTROLLERS = [("ibvs", {}), ("qp", {}), ("mpc", {}), ("mpc", {"rti": True})]


def small_motion(goal: dict, name: str) -> object:
    """A 0.4 m square 1 m ahead; the goal view after a small motion; no bound near."""
    return problem_from_dict({
        "camera": {"width": 640, "height": 480, "fx": 600.0, "fy": 600.0},
        "robot": {"type": "free"},
        "target": {"points": [[-0.2, -0.2, 0.0], [0.2, -0.2, 0.0], [0.2, 0.2, 0.0], [-0.2, 0.2, 0.0]]},
        "start": {"camera": {"xyz": [0.0, 0.0, -1.0], "rpy": [0.0, 0.0, 0.0]}},
        "goal": {"camera": goal},
        "limits": {"image_margin_px": 5.0, "retreat_max_m": 0.5},
        "plant": {"actuator": "ideal"},
        "sim": {"dt": 0.01, "t_max": 2.0, "tol_px": 0.01}}, name=name)


PROBLEMS = {
    "translation": lambda: small_motion({"xyz": [0.05, -0.03, -1.0], "rpy": [0.0, 0.0, 0.0]}, "trans"),
    "rotation": lambda: small_motion({"xyz": [0.0, 0.0, -1.0], "rpy": [0.03, -0.02, 0.08]}, "rot"),
}


def error_px(traj) -> np.ndarray:
    """Norm of the stacked pixel error at every step."""
    return np.linalg.norm((traj.pixels - traj.problem.goal_pixels).reshape(len(traj.pixels), -1), axis=1)


def decay_rate(traj) -> float:
    """λ fitted to ln|e(t)| = ln|e(0)| − λ t over the time the error takes to fall to 5% of its start."""
    e = error_px(traj)
    t = traj.t[:e.size]
    keep = e >= 0.05 * e[0]
    slope = np.polyfit(t[keep], np.log(e[keep]), 1)[0]
    return float(-slope)


@pytest.mark.parametrize("case", list(PROBLEMS))
@pytest.mark.parametrize(("name", "params"), CONTROLLERS, ids=["ibvs", "qp", "mpc", "mpc-rti"])
def test_the_error_decays_at_the_gain(case, name, params):
    problem = PROBLEMS[case]()
    traj = simulate(problem, make_controller(name, gain=GAIN, **params))
    assert not any(i["failed"] for i in traj.step_info)
    rate = decay_rate(traj)
    assert abs(rate - GAIN) <= 0.1 * GAIN, (name, case, rate)


@pytest.mark.parametrize("case", list(PROBLEMS))
def test_the_first_mpc_command_is_the_classic_one(case):
    problem = PROBLEMS[case]()
    proj = problem.camera.project(problem.start_pose, problem.target_points)
    px = problem.camera.to_pixels(proj.xy)
    u = {}
    for name in ("ibvs", "mpc"):
        c = make_controller(name, gain=GAIN)
        c.reset(problem)
        u[name] = c.step(px, problem.q0, proj.depth)
    assert np.linalg.norm(u["ibvs"]) > 0.01
    assert np.linalg.norm(u["mpc"] - u["ibvs"]) <= 0.2 * np.linalg.norm(u["ibvs"]), u
