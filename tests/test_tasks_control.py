"""Every controller on the task's features ([task] features): a turn about the optical axis in place
with polar and moment features, refusals that name the key, and the classic law at a singular L
(the MPC's tasks: tests/test_tasks_mpc.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vservo.controllers import make_controller
from vservo.errors import ProblemError
from vservo.problem import load_problem
from vservo.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
ROTZ_180 = ROOT / "problems/seed/rotz-180.toml"
ROTZ_1 = ROOT / "problems/rotz/rotz-1p0.toml"
RECTANGLE = [[-0.15, -0.075, 0.0], [0.15, -0.075, 0.0], [0.15, 0.075, 0.0], [-0.15, 0.075, 0.0]]


def test_polar_features_turn_ibvs_about_the_axis_instead_of_retreating() -> None:
    points = simulate(load_problem(ROTZ_180), make_controller("ibvs")).metrics
    polar = simulate(load_problem(ROTZ_180, {"task.features": "polar"}), make_controller("ibvs")).metrics
    assert points.max_retreat_m > 1.0  # the classic law on the points: straight lines through the centre
    assert polar.status == "converged" and polar.converged
    assert polar.max_retreat_m < 1e-3 and polar.camera_path_m < 1e-3  # a turn in place
    assert polar.peak_angular_speed_rad_s == pytest.approx(np.pi, rel=0.01)  # w_z = gain * pi at the start


@pytest.mark.parametrize("controller", ["qp", "partitioned"])
def test_qp_and_partitioned_servo_on_polar_features(controller: str) -> None:
    m = simulate(load_problem(ROTZ_180, {"task.features": "polar"}), make_controller(controller)).metrics
    assert m.status == "converged" and m.converged
    assert m.max_retreat_m < 1e-3 and m.camera_path_m < 1e-2


@pytest.mark.parametrize("controller", ["ibvs", "qp"])
def test_moment_features_turn_a_rectangle_in_place(controller: str) -> None:
    problem = load_problem(ROTZ_1, {"target.points": RECTANGLE, "task.features": "moments"})
    points = simulate(load_problem(ROTZ_1, {"target.points": RECTANGLE}), make_controller(controller)).metrics
    m = simulate(problem, make_controller(controller)).metrics
    assert m.status == "converged" and m.converged
    assert m.max_retreat_m < 1e-3 and m.camera_path_m < 1e-2
    assert points.camera_path_m > 0.1  # on the points both laws move the camera (ibvs back, qp along the bound)


def test_controller_state_carries_the_task() -> None:
    problem = load_problem(ROTZ_1, {"target.points": RECTANGLE, "task.features": "moments"})
    c = make_controller("ibvs")
    c.reset(problem)
    pixels, depth = problem.measure(problem.q0)
    c.step(pixels, problem.q0, depth)
    st = c.last_state
    assert st is not None and st.task_L is not None and st.task_e is not None
    assert st.task_L.shape == (4, 6) and st.L.shape == (8, 6)  # the points' L stays for the image rows
    # the goal camera is turned by +1 rad about its axis, so the goal image is turned by -1 rad: alpha - alpha* = 1
    assert st.task_e[3] == pytest.approx(1.0, abs=1e-9)


def test_moments_on_an_isotropic_target_and_partitioned_on_moments_are_refused() -> None:
    with pytest.raises(ProblemError, match="task.features.*isotropic"):
        load_problem(ROTZ_180, {"task.features": "moments"})  # a square: alpha is undefined
    problem = load_problem(ROTZ_1, {"target.points": RECTANGLE, "task.features": "moments"})
    with pytest.raises(ProblemError, match="task.features.*'partitioned'.*points, polar"):
        make_controller("partitioned").reset(problem)


def test_mpc_on_another_task_needs_its_own_sqp() -> None:
    from vservo.errors import ParameterError

    with pytest.raises(ParameterError, match="solver.*'polar'.*'sqp'"):
        make_controller("mpc", solver="ipopt").reset(load_problem(ROTZ_180, {"task.features": "polar"}))


def test_pbvs_accepts_every_task() -> None:  # its error is the pose, whatever the features
    m = simulate(load_problem(ROTZ_180, {"task.features": "polar"}), make_controller("pbvs")).metrics
    assert m.status == "converged"


def test_an_unknown_feature_type_exits_2_naming_the_key_and_the_choices(tmp_path: Path) -> None:
    text = ROTZ_180.read_text().replace("[sim]", '[task]\nfeatures = "lines"\n\n[sim]')
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    out = subprocess.run([sys.executable, "-m", "vservo.cli", "run", str(bad), "-c", "ibvs"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "task.features" in out.stderr and "'points', 'polar', 'moments'" in out.stderr


def test_mean_interaction_matrix_singular_at_pi_stops_and_says_why() -> None:
    # at a turn by pi the mean L loses its v_z and w_z columns and e lies outside its range
    c = make_controller("ibvs", interaction="mean")
    traj = simulate(load_problem(ROTZ_180), c)
    assert traj.metrics.status == "solver_failed"
    assert float(np.max(np.abs(traj.qdot))) == 0.0  # never a large command: the robot was stopped
    assert "singular interaction matrix" in c.last_info.message
    assert c.last_info.extra["singular"] and c.last_info.extra["rank"] == 4


def test_singular_mean_matrix_with_progress_is_reported_not_stopped() -> None:
    # at a turn by pi/2 the mean L is singular too, but its range holds part of e: the law proceeds
    c = make_controller("ibvs", interaction="mean")
    problem = load_problem(ROOT / "problems/seed/rotz-90.toml")
    c.reset(problem)
    pixels, depth = problem.measure(problem.q0)
    u = c.step(pixels, problem.q0, depth)
    assert not c.last_info.failed and c.last_info.extra["singular"] and c.last_info.extra["rank"] == 4
    assert np.linalg.norm(u) > 0.1
