"""Equal physical limits in the suites, the delayed loop's stability bound, and no actuator faults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import PROBLEMS
from vservo import make_controller, simulate
from vservo.problem import load_problem, problem_from_dict
from vservo.suites import FREE_CAMERA_LIMITS, load_suite, overrides_for, suite_files, suite_overrides


def test_physical_suites_set_the_clip_actuator_and_the_free_cameras_limits():
    free = load_problem(PROBLEMS / "seed" / "rotz-90.toml")
    arm = load_problem(PROBLEMS / "arms" / "panda-rotz.toml")
    assert overrides_for("standard", free.data) == {"plant.actuator": "clip", **FREE_CAMERA_LIMITS}
    assert overrides_for("standard", arm.data) == {"plant.actuator": "clip"}  # the arm keeps its data sheet
    assert overrides_for("seed", free.data) == {}
    own = free.with_overrides({"plant.actuator": "ideal", "robot.velocity_max": [1.0] * 6})
    accel = FREE_CAMERA_LIMITS["robot.acceleration_max"]
    assert overrides_for("latency", own.data) == {"robot.acceleration_max": accel}
    per_file = suite_overrides("standard", PROBLEMS)
    assert set(per_file) == set(suite_files("standard", PROBLEMS))
    assert per_file[PROBLEMS / "seed" / "rotz-90.toml"] == overrides_for("standard", free.data)
    assert suite_overrides("seed", PROBLEMS) == {}
    problems = load_suite("standard", PROBLEMS)
    assert len(problems) == len(suite_files("standard", PROBLEMS))
    for p in problems:
        assert p.plant.actuator == "clip"
        assert np.all(np.isfinite(p.actuator_limits.velocity))
        if p.robot.is_free and "acceleration_max" not in p.data.get("robot", {}):  # a file's own limits stay
            np.testing.assert_array_equal(p.actuator_limits.acceleration, FREE_CAMERA_LIMITS["robot.acceleration_max"])


def test_latency_suite_is_30_hz_with_2_to_4_frames_of_delay():
    problems = load_suite("latency", PROBLEMS)
    assert len(problems) >= 4
    assert {p.plant.latency_steps for p in problems} == {2, 3, 4}
    for p in problems:
        assert p.sim.dt == pytest.approx(1 / 30)
        assert p.plant.actuator == "clip"


# -- the discrete delayed loop e_{k+1} = e_k - lambda dt e_{k-d} -----------------------------------------
DT = 1 / 30


def _translation(delay: int):
    """A 2 cm translation parallel to a 0.5 m square at 2 m, ideal plant, image delayed by ``delay`` periods."""
    return problem_from_dict({
        "camera": {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0},
        "robot": {"type": "free"},
        "target": {"points": [[-0.25, -0.25, 0.0], [0.25, -0.25, 0.0], [0.25, 0.25, 0.0], [-0.25, 0.25, 0.0]]},
        "start": {"camera": {"xyz": [0.02, 0.0, -2.0], "rpy": [0.0, 0.0, 0.0]}},
        "goal": {"camera": {"xyz": [0.0, 0.0, -2.0], "rpy": [0.0, 0.0, 0.0]}},
        # never "converged": an oscillating error passes through zero, so only its envelope tells
        "sim": {"dt": DT, "t_max": 600 * DT, "tol_px": 1e-9},
        "plant": {"actuator": "ideal", "latency_steps": delay}}, name=f"trans-d{delay}")


def _stable(problem, gain: float) -> bool:
    """Whether the classic law (desired L: the loop is exactly linear here) brings the error down."""
    traj = simulate(problem, make_controller("ibvs", gain=gain, interaction="desired"))
    if traj.status == "converged":  # down to rounding (tol_px 1e-9)
        return True
    if traj.status != "timeout":  # the growing oscillation took a feature out of the image
        return False
    err = traj.error_px.max(axis=1)
    return bool(err[-50:].max() < err[:50].max())


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_delayed_loop_stability_bound_found_from_runs(delay):
    expected = 2.0 * math.sin(math.pi / (2 * (2 * delay + 1))) / DT  # lambda at the bound, 1/s
    problem = _translation(delay)
    lo, hi = 0.5 * expected, 1.5 * expected
    assert _stable(problem, lo) and not _stable(problem, hi)
    for _ in range(9):  # bisection on the gain: [lo, hi] brackets the bound to 1/512 of the start
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _stable(problem, mid) else (lo, mid)
    found = 0.5 * (lo + hi)
    assert found == pytest.approx(expected, rel=0.05)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["ibvs", "partitioned", "pbvs", "qp", "mpc"])
def test_no_controller_faults_on_the_standard_suite(controller):
    """Every controller keeps its commands within the robot's limits: the fault actuator never trips."""
    for p in load_suite("standard", PROBLEMS):
        traj = simulate(p.with_overrides({"plant.actuator": "fault"}), make_controller(controller))
        assert traj.status != "actuator_fault", f"{p.name}: {traj.message}"
