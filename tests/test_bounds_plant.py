"""The multi-rate plant (plant.robot_rate_hz), the Cartesian limits, and inconsistent limits refused."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from vservo.errors import ProblemError
from vservo.plant import FAULT_TOLERANCE, Actuator
from vservo.problem import ActuatorLimits, load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
PANDA = ROOT / "problems" / "arms" / "panda-rotz.toml"
DT, M = 0.01, 10
V = np.array([2.0, 1.0])
A = np.array([10.0, 5.0])
J = np.array([5000.0, 2500.0])


def test_clip_at_the_robot_rate_keeps_velocity_acceleration_and_jerk_every_robot_period():
    act = Actuator("clip", ActuatorLimits(V, A, J), DT, robot_periods=M)
    h = DT / M
    v_prev, a_prev = np.zeros(2), np.zeros(2)
    clipped = 0
    for u in ([5.0, -5.0], [5.0, -5.0], [-3.0, 0.2], [0.0, 0.0], [0.5, 0.5]):
        act.apply(np.array(u))
        assert act.profile.shape == (M, 2)
        for v in act.profile:
            acc = (v - v_prev) / h
            assert np.all(np.abs(v) <= V * (1 + 1e-12))
            assert np.all(np.abs(acc) <= A * (1 + 1e-9))
            # the velocity box may cut a jerk-limited change short, never the other way round
            jerk_ok = np.abs(acc - a_prev) <= J * (1 + 1e-9)
            assert np.all(jerk_ok | (np.abs(v) >= V * (1 - 1e-12)))
            v_prev, a_prev = v, acc
        clipped += act.clipped_periods
        assert 0 <= act.clipped_periods <= M
    assert clipped > 0 and act.saturated in (True, False)


def test_clip_at_the_robot_rate_passes_a_feasible_command_as_its_ramp():
    act = Actuator("clip", ActuatorLimits(V, A, J), DT, robot_periods=M)
    # changes of 0.01 rad/s per period: acceleration 1 rad/s^2, jerk step 1 / 1 ms = 1000 rad/s^3 < J
    u = np.zeros(2)
    for _ in range(5):
        prev = u.copy()
        u = u + 0.01
        out = act.apply(u)
        np.testing.assert_allclose(out, u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(act.profile, prev + np.outer(np.arange(1, M + 1) / M, u - prev), atol=1e-12)
        assert act.clipped_periods == 0 and act.clip_excess == 0.0 and not act.saturated


def test_fault_checks_the_jerk_at_the_robot_rate():
    """A change of acceleration that is within j dt^2 per control period trips the fault actuator at 1 kHz."""
    lim = ActuatorLimits(V, A, J)
    step = 0.8 * A[0] * DT  # within the acceleration limit, and within the jerk limit at the control rate
    for periods, tripped in ((1, False), (M, True)):
        act = Actuator("fault", lim, DT, robot_periods=periods)
        act.apply(np.array([step, 0.0]))
        assert (act.fault is not None) == tripped
        if tripped:
            assert act.fault.limit == "jerk" and act.fault.component == "v0"
    # within j dt h it passes
    act = Actuator("fault", lim, DT, robot_periods=M)
    act.apply(np.array([0.9 * J[0] * DT * DT / M, 0.0]))
    assert act.fault is None


def test_fault_checks_the_cartesian_speeds():
    lim = ActuatorLimits(np.full(2, np.inf), np.full(2, np.inf), np.full(2, np.inf), cartesian=np.array([1.0, 2.0]))
    Jc = np.zeros((6, 2))
    Jc[0, 0] = Jc[4, 1] = 1.0
    act = Actuator("fault", lim, DT, cartesian=lim.cartesian)
    act.apply(np.array([1.0 * (1 + 0.5 * FAULT_TOLERANCE), 0.0]), Jc)
    assert act.fault is None
    act.apply(np.array([0.0, 2.01]), Jc)
    assert act.fault is not None and act.fault.limit == "Cartesian speed" and act.fault.component == "hand rotation"
    clip = Actuator("clip", lim, DT, cartesian=lim.cartesian)
    out = clip.apply(np.array([3.0, 1.0]), Jc)
    assert np.linalg.norm(Jc[:3] @ out) <= 1.0 + 1e-12 and clip.saturated
    np.testing.assert_allclose(out / np.linalg.norm(out), np.array([3.0, 1.0]) / np.linalg.norm([3.0, 1.0]))


def test_panda_defaults_come_from_its_data_sheet():
    p = load_problem(PANDA)
    assert p.actuator_limits.rate_hz == 1000.0
    np.testing.assert_allclose(p.actuator_limits.cartesian, [1.7, 2.5])
    assert p.actuator_limits.robot_periods(p.sim.dt) == 10
    free = load_problem(ROOT / "problems" / "seed" / "rotz-90.toml")
    assert free.actuator_limits.robot_periods(free.sim.dt) == 1
    assert not np.isfinite(free.actuator_limits.cartesian).any()


def _panda_data() -> dict:
    return tomllib.loads(PANDA.read_text())


@pytest.mark.parametrize(("section", "key", "value", "named"), [
    ("plant", "robot_rate_hz", 50.0, "plant.robot_rate_hz"),
    ("plant", "robot_rate_hz", 0.0, "plant.robot_rate_hz"),
    ("robot", "acceleration_max", [0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], "robot.acceleration_max"),
    ("robot", "acceleration_max", [-1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], "robot.acceleration_max"),
    ("robot", "cartesian_velocity_max", [1.7, 0.0], "robot.cartesian_velocity_max"),
    ("robot", "cartesian_velocity_max", [1.7], "robot.cartesian_velocity_max"),
    ("robot", "q0", [0.0, -0.3, 0.0, -3.2, 0.0, 2.0, 0.8], "robot.q0"),
])
def test_inconsistent_limits_are_refused_naming_the_key(section, key, value, named):
    data = _panda_data()
    data.setdefault(section, {})[key] = value
    with pytest.raises(ProblemError) as err:
        problem_from_dict(data, PANDA)
    assert named in str(err.value)


def test_the_cli_exits_2_on_a_robot_slower_than_the_control_rate(tmp_path):
    text = PANDA.read_text() + "\n[plant]\nrobot_rate_hz = 20.0\n"
    bad = tmp_path / "slow-robot.toml"
    bad.write_text(text.replace('urdf = "', 'urdf = "' + str(PANDA.parent) + "/"))
    proc = subprocess.run([sys.executable, "-m", "vservo.cli", "run", str(bad), "--controller", "ibvs"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "plant.robot_rate_hz" in proc.stderr and "control rate" in proc.stderr


def test_a_faster_robot_rate_than_the_data_sheet_is_taken():
    data = _panda_data()
    data.setdefault("plant", {})["robot_rate_hz"] = 500.0
    p = problem_from_dict(data, PANDA)
    assert p.actuator_limits.robot_periods(p.sim.dt) == 5


@pytest.mark.parametrize("periods, substeps, tau", [(1, 1, 0.0), (10, 1, 0.0), (1, 4, 0.03), (10, 1, 0.05),
                                                    (5, 3, 0.02)])
def test_period_response_is_the_kinematic_body_s_motion(periods: int, substeps: int, tau: float) -> None:
    """The linear map the controllers plan with moves a joint as the body does (ramp, then lag)."""
    from vservo.plant import KinematicBody, period_response

    problem = load_problem(PANDA)
    body = KinematicBody(problem.robot, tau, substeps)
    R = period_response(periods, substeps, tau, DT)
    rng = np.random.default_rng(periods + substeps)
    for _ in range(5):
        u, prev, v0 = rng.uniform(-0.5, 0.5, size=(3, problem.robot.nv))
        body.reset(problem.q0)
        body.assume_moving(v0)
        if periods > 1:
            body.advance_profile(prev + (np.arange(1, periods + 1) / periods)[:, None] * (u - prev), DT)
        else:
            body.advance(u, DT)
        travel = body.q - problem.q0  # revolute joints: q moves by the integrated velocity
        assert np.allclose(travel, R[0, 0] * u + R[0, 1] * prev + R[0, 2] * v0, atol=1e-12)
        assert np.allclose(body._v, R[1, 0] * u + R[1, 1] * prev + R[1, 2] * v0, atol=1e-12)
