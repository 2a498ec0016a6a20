"""The guarantee on whole suites: qp and mpc keep the robot's hard limits on the fault actuator, the lagged
plant and at the robot's own rate, and stop a joint that starts moving toward its limit.

Every assertion has a stated tolerance far above float rounding: the commands leave the controllers
inside boxes shrunk by 1e-6 relative (constraints.feasible), the fault actuator trips at 1e-6 beyond.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from vservo import make_controller, simulate
from vservo.metrics import JOINT_TOL_RAD
from vservo.suites import load_suite

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
sys.path.insert(0, str(ROOT / "benchmarks"))
import near_limit  # noqa: E402

#: a commanded ratio counts as within its limit up to this (the projection keeps 1e-6 inside)
RATIO_TOL = 1e-6


def _assert_kept(traj, what: str) -> None:
    m = traj.metrics
    assert traj.status not in ("actuator_fault", "joint_limit", "solver_failed"), f"{what}: {traj.message}"
    assert m.joint_limit_violation_rad <= JOINT_TOL_RAD, what
    for key in ("peak_velocity_ratio", "peak_acceleration_ratio", "peak_jerk_ratio", "peak_cartesian_ratio"):
        assert getattr(m, key) <= 1.0 + RATIO_TOL, (what, key, getattr(m, key))


@pytest.mark.slow
@pytest.mark.parametrize("suite", ["standard", "arms", "constrained"])
@pytest.mark.parametrize("controller", ["qp", "mpc"])
def test_the_fault_actuator_never_trips_under_qp_and_mpc(suite, controller):
    for p in load_suite(suite, PROBLEMS):
        traj = simulate(p.with_overrides({"plant.actuator": "fault"}), make_controller(controller))
        _assert_kept(traj, f"{suite}/{p.name}")


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["qp", "mpc"])
def test_the_clip_actuator_never_repairs_qp_and_mpc_on_the_arms(controller):
    """A bound holds because the controller kept it: on the clip plant at 1 kHz nothing is clipped."""
    for p in load_suite("arms", PROBLEMS):
        traj = simulate(p.with_overrides({"plant.actuator": "clip"}), make_controller(controller))
        _assert_kept(traj, p.name)
        assert traj.metrics.clipped_fraction == 0.0 and traj.metrics.max_clip_excess == 0.0, p.name


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["qp", "mpc"])
def test_a_50ms_velocity_lag_keeps_the_joint_bounds_on_the_arms(controller):
    for p in load_suite("arms", PROBLEMS):
        lagged = p.with_overrides({"plant.tracking_time_constant_s": 0.05})
        traj = simulate(lagged, make_controller(controller))
        assert traj.status != "joint_limit", f"{p.name}: {traj.message}"
        assert traj.metrics.joint_limit_violation_rad <= JOINT_TOL_RAD, p.name


def test_near_limit_starts_qp_and_mpc_stop_in_time_where_the_classic_law_crosses():
    """The reduced near-limit sweep: panda joints 2 and 4 at their full speed toward each limit."""
    rows = near_limit.sweep(("panda",), (1.0,), ("ibvs", "qp", "mpc"), joints=[1, 3])
    summary = near_limit.summary(rows)
    assert summary["qp"]["runs"] == summary["mpc"]["runs"] == 4
    assert summary["qp"]["crossings"] == 0 and summary["mpc"]["crossings"] == 0
    assert summary["qp"]["inconclusive"] == 0 and summary["mpc"]["inconclusive"] == 0
    assert summary["ibvs"]["crossings"] >= 1  # the sweep does test something
