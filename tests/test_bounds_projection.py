"""The hard boxes on one command and the projection shared by qp and mpc (vservo.constraints.feasible)."""

from __future__ import annotations

import numpy as np
import pytest

from vservo.constraints.feasible import EPSILON, SHRINK, CommandBoxes
from vservo.plant import Actuator
from vservo.problem import ActuatorLimits

DT, H = 0.01, 0.001
V = np.array([2.0, 1.0, 3.0])
A = np.array([10.0, 5.0, 20.0])
J = np.array([5000.0, 2500.0, 1e4])


def boxes(**kw):
    args = {"velocity": V, "acceleration": A, "jerk": J, "dt": DT, "robot_dt": H} | kw
    return CommandBoxes(**args)


def random_history(rng, b):
    """Two last commands the robot could have followed (within the boxes from rest)."""
    u2 = rng.uniform(-0.5, 0.5, 3) * V
    d = rng.uniform(-1, 1, 3) * b.a_step
    return u2 + d, u2


def test_projected_command_is_inside_every_box_with_the_margin():
    rng = np.random.default_rng(0)
    b = boxes()
    for _ in range(500):
        u1, u2 = random_history(rng, b)
        u = rng.normal(0.0, 3.0, 3)
        out, proj = b.project(u, u1, u2)
        assert np.all(np.abs(out) <= V * (1 - SHRINK) + 1e-15)
        # the acceleration and jerk boxes, each shrunk: what the fault actuator checks holds with room to spare
        assert np.all(np.abs(out - u1) <= A * DT * (1 - SHRINK) - EPSILON + 1e-15)
        assert np.all(np.abs(out - 2 * u1 + u2) <= J * DT * H * (1 - SHRINK) - EPSILON + 1e-15) or \
            np.any(np.abs(u1 - u2) > A * DT)  # only a history outside the rates may leave the jerk box
        assert proj.changed == bool(np.any(out != u))
        assert proj.max_change == pytest.approx(float(np.max(np.abs(out - u))), abs=0.0)


def test_a_command_inside_the_boxes_is_not_changed():
    b = boxes()
    u1 = np.array([0.1, -0.2, 0.3])
    out, proj = b.project(u1 + 1e-4, u1, u1)
    np.testing.assert_array_equal(out, u1 + 1e-4)
    assert not proj.changed and proj.max_change == 0.0 and proj.relative_change == 0.0


def test_projected_commands_never_trip_the_fault_actuator():
    """A run of random solver answers, each projected, passes the fault actuator's checks at the robot's rate."""
    rng = np.random.default_rng(1)
    limits = ActuatorLimits(V, A, J)
    act = Actuator("fault", limits, DT, robot_periods=round(DT / H))
    b = boxes()
    u1 = u2 = np.zeros(3)
    for _ in range(400):
        # answers near the bounds, as a solver gives them: on a bound to within 1e-5 relative
        target = u1 + rng.choice([-1.0, 1.0], 3) * b.a_step * (1 + rng.uniform(-1e-5, 1e-5, 3))
        out, _ = b.project(target, u1, u2)
        act.apply(out)
        assert act.fault is None, act.fault.message
        u2, u1 = u1, out


def test_the_velocity_box_is_approached_no_faster_than_the_jerk_lets_the_acceleration_die_out():
    """Driving toward the velocity limit at full acceleration, the projected commands never overshoot it."""
    b = boxes()
    u1 = u2 = np.zeros(3)
    for _ in range(200):
        out, _ = b.project(u1 + 10.0, u1, u2)
        lo, hi = b.box(out, u1)
        assert np.all(lo <= hi + 1e-15)  # the next box still contains a feasible command
        assert np.all(out <= V * (1 - SHRINK))
        u2, u1 = u1, out
    np.testing.assert_allclose(u1, V * (1 - SHRINK) - EPSILON, rtol=1e-3)  # and it gets there


def test_cartesian_limits_scale_the_command_back_toward_the_box():
    b = boxes(cartesian=np.array([0.5, 1.0]))
    Jc = np.zeros((6, 3))
    Jc[0, 0] = Jc[1, 1] = 1.0  # two joints move the hand along x and y
    Jc[5, 2] = 1.0  # the third turns it about z
    out, proj = b.project(np.array([0.06, 0.05, 0.0]), np.zeros(3), np.zeros(3), Jc)
    tw = Jc @ out
    assert np.linalg.norm(tw[:3]) <= 0.5 * (1 - SHRINK) + 1e-12
    assert proj.changed
    # the rate boxes around the last command still hold
    assert np.all(np.abs(out) <= A * DT)
    u1 = np.array([0.3, 0.3, 0.95])
    out, proj = b.project(u1 + np.array([0.05, 0.05, 0.05]), u1, u1, Jc)
    tw = Jc @ out
    assert np.linalg.norm(tw[:3]) <= 0.5 * (1 - SHRINK) + 1e-12 and abs(tw[5]) <= 1.0 * (1 - SHRINK) + 1e-12
    assert 0.0 <= proj.cartesian_scale < 1.0


def test_rate_box_is_never_empty():
    rng = np.random.default_rng(2)
    b = boxes()
    for _ in range(200):
        u1, u2 = rng.normal(0, 2, 3), rng.normal(0, 2, 3)  # any history, the robot's or not
        lo, hi = b.box(u1, u2)
        assert np.all(lo <= hi)


def test_bad_boxes_are_refused():
    with pytest.raises(ValueError, match="dt"):
        CommandBoxes(V, A, J, 0.0)
    with pytest.raises(ValueError, match="robot_dt"):
        CommandBoxes(V, A, J, DT, 2 * DT)
